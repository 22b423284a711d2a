"""The tables of a sweep: the paper's Tables 2 and 3 laid out per world and start, the means
per planner, and the totals over every run (``summary.md``).

Formatting only, from result rows (``results.csv`` / :func:`explore_slam.sweep.load_results`):
the sweep writes its ``summary.md`` with :func:`summary_markdown`, and ``explore-slam report``
(:mod:`explore_slam.report`) names and formats the same rows with the same helpers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from explore_slam.config import TREE_PLANNERS


class RunKey(Protocol):
    """What the tables need of a planned run (:class:`explore_slam.sweep.RunTask` has it)."""

    @property
    def world(self) -> str: ...

    @property
    def planner(self) -> str: ...

    @property
    def start(self) -> int: ...

    @property
    def seed(self) -> int: ...


@dataclass(frozen=True)
class _Key:
    world: str
    planner: str
    start: int
    seed: int


#: Rows of the paper's Tables 2 and 3: label, result key, format, DFS-only.
TABLE_ROWS: tuple[tuple[str, str, str, bool], ...] = (
    ("# of measurements", "n_measurements", "{:.0f}", False),
    ("Travel distance (cells)", "travel_distance_cells", "{:,.0f}", False),
    ("# of nodes", "n_nodes", "{:.0f}", True),
    ("Min. time (ms)", "decision_time_s.min", "ms", False),
    ("Max. time (ms)", "decision_time_s.max", "ms", False),
    ("Avg. time (ms)", "decision_time_s.mean", "ms", False),
    ("Avg. time: SLAM (ms)", "slam_time_s.mean", "ms", False),
    ("Avg. time: map (ms)", "map_time_s.mean", "ms", False),
    ("Avg. time: planning (ms)", "planning_time_s.mean", "ms", False),
    ("Avg. odometry time while driving (ms)", "odometry_time_s.mean", "ms", False),
    ("Coverage", "coverage", "{:.3f}", False),
    ("Map accuracy", "map_accuracy", "{:.3f}", False),
    ("Map accuracy, occupied", "map_accuracy_occupied", "{:.3f}", False),
    ("Map accuracy, free", "map_accuracy_free", "{:.3f}", False),
    ("ATE RMSE (m)", "ate_rmse_m", "{:.3f}", False),
)
#: Starts per table block; the paper's Table 2 shows 14 starts as two blocks of 7.
STARTS_PER_BLOCK = 7
#: Coverage a run should reach; the summary counts the runs below it, per planner.
COVERAGE_TARGET = 0.97


def mean_of(values: Sequence[Any]) -> float | None:
    vals = [float(v) for v in values if isinstance(v, int | float) and math.isfinite(float(v))]
    return sum(vals) / len(vals) if vals else None


def format_value(value: float | None, fmt: str) -> str:
    if value is None:
        return "–"
    if fmt == "ms":
        return f"{value * 1e3:.1f}"
    return fmt.format(value)


def planner_label(planner: str) -> str:
    return planner.upper()


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile of ``values`` (not empty), interpolated linearly between the
    two nearest ranks as ``numpy.percentile`` does by default."""
    v = sorted(values)
    pos = (len(v) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def planner_totals(rows: Sequence[dict[str, Any]], planner: str) -> dict[str, Any]:
    """Over every run of ``planner`` (failed ones included): ``runs``, ``complete_pct``
    (percent with status ``complete``), coverage ``coverage_min`` / ``coverage_p5`` /
    ``coverage_median`` over the runs that report a coverage (``None`` without any), and
    ``below_target``, how many of those have coverage under :data:`COVERAGE_TARGET`; over
    the runs that report them, ``travel_cells`` and ``measurements`` (totals),
    ``decision_median_s`` (the median of the runs' median decision times) and ``contacts``
    (total)."""
    mine = [r for r in rows if r.get("planner") == planner]

    def numbers(key: str) -> list[float]:
        vals = (r.get(key) for r in mine)
        return [
            float(v)
            for v in vals
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))
        ]

    cov = numbers("coverage")
    n_complete = sum(1 for r in mine if r.get("status") == "complete")
    medians = numbers("decision_time_s.median")
    return {
        "runs": len(mine),
        "complete_pct": 100.0 * n_complete / len(mine) if mine else None,
        "coverage_min": min(cov) if cov else None,
        "coverage_p5": percentile(cov, 5) if cov else None,
        "coverage_median": percentile(cov, 50) if cov else None,
        "below_target": sum(1 for c in cov if c < COVERAGE_TARGET),
        "travel_cells": sum(numbers("travel_distance_cells")) if mine else None,
        "measurements": sum(numbers("n_measurements")) if mine else None,
        "decision_median_s": percentile(medians, 50) if medians else None,
        "contacts": int(sum(numbers("contacts"))),
    }


def summary_markdown(
    rows: list[dict[str, Any]],
    tasks: Sequence[RunKey] | None = None,
    footer: str | None = None,
    title: str = "Sweep summary",
) -> str:
    """``summary.md``: per world, the paper's Table 2/3 layout (starts across, DFS beside SF,
    seeds averaged), then per planner the means over every finished run, then status counts;
    then per planner over every run of the sweep (:func:`planner_totals`: complete %,
    coverage min / p5 / median, runs below :data:`COVERAGE_TARGET`), and the sweep's wall
    time. Cells with no finished run show ``–``.

    ``tasks`` (the planned runs) fix the layout and the run count; without them (e.g. from
    :func:`~explore_slam.sweep.load_results` rows in a notebook) the rows' own worlds,
    starts and planners do.
    """
    if tasks is None:
        tasks = [_Key(r["world"], r["planner"], int(r["start"]), int(r["seed"])) for r in rows]
    by_key: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("status") != "error":
            by_key.setdefault((r["world"], r["planner"], int(r["start"])), []).append(r)
    worlds: list[str] = []
    planners: list[str] = []
    starts: dict[str, list[int]] = {}
    seeds: list[int] = []
    for t in tasks:
        if t.world not in worlds:
            worlds.append(t.world)
        if t.planner not in planners:
            planners.append(t.planner)
        if t.start not in starts.setdefault(t.world, []):
            starts[t.world].append(t.start)
        if t.seed not in seeds:
            seeds.append(t.seed)
    n_err = sum(1 for r in rows if r.get("status") == "error")
    n_done = len(rows) - n_err
    lines = [f"# {title}", ""]
    lines.append(
        f"{n_done} of {len(tasks)} runs finished, {n_err} failed; "
        f"seeds {', '.join(map(str, seeds))} averaged; times are decision times per step."
    )
    lines.append("")
    for world in worlds:
        lines.append(f"## {world}")
        lines.append("")
        ws = starts[world]
        for b in range(0, len(ws), STARTS_PER_BLOCK):
            block = ws[b : b + STARTS_PER_BLOCK]
            head = ["Starting position"]
            for s in block:
                head += [str(s)] + [""] * (len(planners) - 1)
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|")
            lines.append(
                "| Method | " + " | ".join(planner_label(p) for _ in block for p in planners) + " |"
            )
            for label, key, fmt, dfs_only in TABLE_ROWS:
                cells = [label]
                for s in block:
                    for p in planners:
                        runs = by_key.get((world, p, s), [])
                        if dfs_only and p not in TREE_PLANNERS:
                            cells.append("–")
                        else:
                            cells.append(format_value(mean_of([r.get(key) for r in runs]), fmt))
                lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
        # Means over every finished run of the world, per planner.
        lines.append(
            "| Mean over starts and seeds | " + " | ".join(map(planner_label, planners)) + " |"
        )
        lines.append("|---|" + "|".join(["---:"] * len(planners)) + "|")
        wrows = [r for r in rows if r["world"] == world and r.get("status") != "error"]
        for label, key, fmt, dfs_only in TABLE_ROWS:
            cells = [label]
            for p in planners:
                vals = [r.get(key) for r in wrows if r["planner"] == p]
                tree_only = dfs_only and p not in TREE_PLANNERS
                cells.append("–" if tree_only else format_value(mean_of(vals), fmt))
            lines.append("| " + " | ".join(cells) + " |")
        status_cells = ["Status"]
        for p in planners:
            counts: dict[str, int] = {}
            for r in rows:
                if r["world"] == world and r["planner"] == p:
                    counts[str(r["status"])] = counts.get(str(r["status"]), 0) + 1
            status_cells.append(", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "–")
        lines.append("| " + " | ".join(status_cells) + " |")
        lines.append("")
    lines.append("## Every run, per planner")
    lines.append("")
    lines.append(
        "| Method | Runs | Complete % | Coverage min | p5 | median "
        f"| Coverage < {COVERAGE_TARGET:g} | Travel (cells) | Measurements "
        "| Decision time, median (ms) | Contacts |"
    )
    lines.append("|---|" + "|".join(["---:"] * 10) + "|")
    for p in planners:
        tot = planner_totals(rows, p)
        lines.append(
            f"| {planner_label(p)} | {tot['runs']} | "
            f"{format_value(tot['complete_pct'], '{:.1f}')} | "
            + " | ".join(
                format_value(tot[k], "{:.4f}")
                for k in ("coverage_min", "coverage_p5", "coverage_median")
            )
            + f" | {tot['below_target']} | {format_value(tot['travel_cells'], '{:,.0f}')} | "
            f"{format_value(tot['measurements'], '{:.0f}')} | "
            f"{format_value(tot['decision_median_s'], 'ms')} | {tot['contacts']} |"
        )
    lines.append("")
    errors = [r for r in rows if r.get("status") == "error"]
    if errors:
        lines.append("## Failed runs")
        lines.append("")
        for r in errors:
            lines.append(f"- `{r['folder']}`: {r['error']}")
        lines.append("")
    run_s = mean_of([r.get("wall_time_s") for r in rows])
    total_run_s = sum(float(r.get("wall_time_s") or 0.0) for r in rows)
    lines.append(
        f"Runs' own wall time: {total_run_s:.1f} s in total, "
        f"{format_value(run_s, '{:.2f}')} s per run."
    )
    lines.append("")
    if footer:
        lines.append(footer)
        lines.append("")
    return "\n".join(lines)
