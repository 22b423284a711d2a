"""``explore-slam report``: on a small real sweep (corridor and hall, two starts each, two
seeds, DFS and SF, 12 steps a run), every file is written, every table cell equals what
``results.csv`` holds, the verdicts follow from the same numbers, every PNG is an image of
a sensible size, and bad input is one line with exit code 2."""

from __future__ import annotations

import csv
import math
import re
import shutil
import statistics
import sys
from pathlib import Path
from typing import Any

import cv2
import pytest

pytest.importorskip("matplotlib")

from explore_slam import report as rp
from explore_slam.cli import main
from explore_slam.sweep import SweepSpec, sweep

WORLDS = ("corridor", "hall")
PLANNERS = ("dfs", "sf")
#: Our rows of the per-start tables: label -> (results.csv column, scale to the cell's unit).
ROWS = {
    "# of measurements": ("n_measurements", 1.0),
    "Travel distance (cells)": ("travel_distance_cells", 1.0),
    "# of nodes": ("n_nodes", 1.0),
    "Min. time (ms)": ("decision_time_s.min", 1e3),
    "Max. time (ms)": ("decision_time_s.max", 1e3),
    "Avg. time (ms)": ("decision_time_s.mean", 1e3),
}


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "sweep"
    res = sweep(
        SweepSpec(
            worlds=list(WORLDS),
            starts=[1, 2],
            planners=list(PLANNERS),
            seeds=[0, 1],
            config_data={"explorer": {"max_steps": 12}},
            out=out,
            jobs=2,
        )
    )
    assert res.ok and len(res.rows) == 16
    return out


@pytest.fixture(scope="module")
def written(sweep_dir: Path) -> rp.Report:
    return rp.write_report(sweep_dir, sweep_dir.parent / "report")


def _results(sweep_dir: Path) -> list[dict[str, str]]:
    with open(sweep_dir / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _section(md: str, heading: str) -> str:
    """The text under ``heading`` up to the next heading of the same or a higher level."""
    level = heading.split(" ")[0]
    start = md.index(heading + "\n")
    rest = md[start + len(heading) + 1 :]
    m = re.search(rf"^#{{1,{len(level)}}} ", rest, flags=re.M)
    return rest[: m.start()] if m else rest


def _tables(text: str) -> list[list[list[str]]]:
    """Every markdown table in ``text`` as rows of cells (the separator row left out)."""
    tables: list[list[list[str]]] = []
    current: list[list[str]] = []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", c) for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def _per_start_cells(md: str, world: str) -> dict[tuple[str, int, str], str]:
    """(row label, start, planner) -> cell of a world's per-start tables."""
    md = _section(md, "## Tables 2 and 3: per start")
    heading = next(h for h in re.findall(r"^### .*$", md, flags=re.M) if h[4:].startswith(world))
    out: dict[tuple[str, int, str], str] = {}
    for table in _tables(_section(md, heading)):
        head, methods = table[0], table[1]
        if head[0] != "Starting position":
            continue  # the means beside the paper's (checked on their own)
        assert methods[0] == "Method"
        starts: list[int] = []
        for c in head[1:]:
            starts.append(int(c) if c else starts[-1])
        for row in table[2:]:
            for start, planner, cell in zip(starts, methods[1:], row[1:], strict=True):
                out[(row[0], start, planner.lower())] = cell
    return out


def test_report_writes_markdown_and_every_figure(written: rp.Report) -> None:
    assert written.markdown_path.is_file()
    assert set(written.figures) == {
        "decision_time",
        "map_corridor",
        "map_hall",
        "coverage",
        "accuracy",
    }
    md = written.markdown_path.read_text()
    for stem, path in written.figures.items():
        assert path.is_file() and path.parent == written.markdown_path.parent
        assert f"]({stem}.png)" in md
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        assert img is not None, path
        h, w = img.shape[:2]
        assert 250 <= h <= 3000 and 400 <= w <= 3000, (stem, img.shape)
        assert float(img.std()) > 5.0, stem  # drawn on, not a blank canvas


def test_tables_equal_results_csv(sweep_dir: Path, written: rp.Report) -> None:
    md = written.markdown_path.read_text()
    rows = _results(sweep_dir)
    for world in WORLDS:
        cells = _per_start_cells(md, world)
        for start in (1, 2):
            for planner in PLANNERS:
                runs = [
                    r
                    for r in rows
                    if r["world"] == world and r["planner"] == planner and int(r["start"]) == start
                ]
                assert len(runs) == 2
                for label, (key, scale) in ROWS.items():
                    cell = cells[(label, start, planner)]
                    if key == "n_nodes" and planner != "dfs":
                        assert cell == "–"
                        continue
                    vals = [scale * float(r[key]) for r in runs]
                    m = re.fullmatch(r"(-?[\d.]+) ± ([\d.]+)", cell)
                    assert m, cell
                    decimals = len(m.group(1).partition(".")[2])
                    tol = 0.5 * 10.0**-decimals + 1e-9
                    assert abs(float(m.group(1)) - statistics.mean(vals)) <= tol, (label, cell)
                    assert abs(float(m.group(2)) - statistics.stdev(vals)) <= tol, (label, cell)
        # The paper's rows only where the paper has numbers: Table 2, the corridor.
        has_paper = any(label.endswith(", paper") for label, _, _ in cells)
        assert has_paper == (world == "corridor")
    corridor = _per_start_cells(md, "corridor")
    # Table 2 as printed: start 1 travel DFS 913, SF 801; start 2 max time SF 11.18 s.
    assert corridor[("Travel distance (cells), paper", 1, "dfs")] == "913"
    assert corridor[("Travel distance (cells), paper", 1, "sf")] == "801"
    assert corridor[("Max. time (ms), paper", 2, "sf")] == "11180"
    assert corridor[("# of nodes, paper", 2, "sf")] == "–"
    # Means over the same starts, ours from results.csv beside the paper's.
    means = next(t for t in _tables(md) if t[0][0] == "Mean over starts 1, 2")
    assert means[0][1:] == ["DFS ours", "DFS paper", "SF ours", "SF paper"]
    travel = next(r for r in means if r[0] == "Travel distance (cells)")
    ours = statistics.mean(
        float(r["travel_distance_cells"])
        for r in rows
        if r["world"] == "corridor" and r["planner"] == "dfs"
    )
    assert travel[1] == f"{ours:.0f}" and travel[2] == f"{(913 + 1134) / 2:.0f}"


def test_paper_table2_agrees_with_the_papers_text() -> None:
    # Sec. 5.2: "the longest computation time required for the DFS method was 4.66 s; in
    # contrast, the longest computation time required for the SF method was 24.68 s".
    assert max(t[4] for t in rp.PAPER_TABLE2["dfs"]) == 4.66
    assert max(t[4] for t in rp.PAPER_TABLE2["sf"]) == 24.68
    assert all(len(v) == 14 for v in rp.PAPER_TABLE2.values())  # 14 starting positions
    for rows in rp.PAPER_TABLE2.values():
        for _, _, _, lo, hi, avg in rows:
            assert lo <= avg <= hi


def test_verdicts_follow_from_results_csv(sweep_dir: Path, written: rp.Report) -> None:
    rows = _results(sweep_dir)
    md = written.markdown_path.read_text()
    verdicts = _section(md, "## Verdicts")
    for world in WORLDS:
        mine = {v.claim: v for v in written.verdicts if v.world == world}
        assert len(mine) == 7

        def mean(key: str, planner: str, world: str = world) -> float:
            return statistics.mean(
                float(r[key]) for r in rows if r["world"] == world and r["planner"] == planner
            )

        travel = mine["DFS travels farther than SF"]
        expect = mean("travel_distance_cells", "dfs") / mean("travel_distance_cells", "sf")
        assert travel.value == pytest.approx(expect)
        assert travel.holds == (expect > 1.0)
        assert f"DFS travels {expect:.2f} x SF's distance" in verdicts
        meas = mine["DFS and SF take a similar number of measurements"]
        assert meas.value == pytest.approx(
            mean("n_measurements", "dfs") / mean("n_measurements", "sf")
        )
        longest = mine["DFS's longest decision is shorter than SF's"]
        dmax = {
            p: max(
                float(r["decision_time_s.max"])
                for r in rows
                if r["world"] == world and r["planner"] == p
            )
            for p in PLANNERS
        }
        assert longest.value == pytest.approx(dmax["dfs"] / dmax["sf"])
        assert longest.holds == (dmax["dfs"] < dmax["sf"])
        # 12-step runs end on the budget: no run is complete, so that claim stays open.
        assert mine["DFS completes the map with local information only"].holds is None
        for v in mine.values():
            word = {True: "holds", False: "does not hold", None: "undecided"}[v.holds]
            assert f"**{v.claim}**" in verdicts and v.markdown().endswith(f"*{word}*.")


def test_quarter_ratio_and_tree() -> None:
    assert rp.quarter_ratio([1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]) == pytest.approx(4.0)
    assert rp.quarter_ratio([1.0, 2.0]) is None
    # A start pose turned by 90 degrees: est (1, 0) in the start frame is (10, 21) in the world.
    steps: list[dict[str, Any]] = [
        {"node": 1, "decision": "down", "target": 2, "est_x": 0.0, "est_y": 0.0},
        {"node": 2, "decision": "up", "target": 1, "est_x": 1.0, "est_y": 0.0},
        {"node": 1, "decision": "down", "target": 3, "est_x": 0.0, "est_y": 0.0},
        {"node": 3, "decision": "goal", "target": "", "est_x": 0.0, "est_y": 2.0},
    ]
    nodes, edges = rp.tree_of(steps, (10.0, 20.0, math.pi / 2))
    assert nodes[2] == pytest.approx((10.0, 21.0))
    assert nodes[3] == pytest.approx((8.0, 20.0))
    assert edges == [(1, 2), (1, 3)]
    with_parent = [{**s, "parent": p} for s, p in zip(steps, ["", 1, "", 1], strict=True)]
    assert rp.tree_of(with_parent, (0.0, 0.0, 0.0))[1] == [(1, 2), (1, 3)]


def test_decision_time_parts_are_drawn_when_steps_carry_them(
    sweep_dir: Path, tmp_path: Path
) -> None:
    data = rp.load_sweep(sweep_dir)
    assert rp.decision_parts_present(data)
    fig = rp.figure_decision_time(data)
    assert len(fig.axes) == 2 * len(WORLDS)
    labels = {t.get_text() for ax in fig.axes for t in (ax.get_legend().get_texts())}
    assert {"DFS slam", "DFS map", "DFS planning", "SF planning"} <= labels
    # Steps without the parts (a sweep from before they were recorded): one panel a world.
    copy = tmp_path / "sweep"
    shutil.copytree(sweep_dir, copy, ignore=shutil.ignore_patterns("*.pgm"))
    parts = {"slam_time_s", "map_time_s", "planning_time_s"}
    for steps_csv in copy.glob("runs/*/*/start*/seed*/steps.csv"):
        with open(steps_csv, newline="") as f:
            steps = [{k: v for k, v in row.items() if k not in parts} for row in csv.DictReader(f)]
        with open(steps_csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(steps[0]))
            w.writeheader()
            w.writerows(steps)
    bare = rp.load_sweep(copy)
    assert not rp.decision_parts_present(bare)
    assert len(rp.figure_decision_time(bare).axes) == len(WORLDS)


def _cli(args: list[str], monkeypatch: pytest.MonkeyPatch) -> int:
    monkeypatch.setattr(sys, "argv", ["explore-slam", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    code = exc.value.code
    return 0 if code is None else int(code)


def test_cli_writes_the_report(
    sweep_dir: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(
        sys, "argv", ["explore-slam", "report", str(sweep_dir), "--out", str(tmp_path / "r")]
    )
    main()  # exit 0: returns
    assert (tmp_path / "r" / "report.md").is_file()
    assert len(list((tmp_path / "r").glob("*.png"))) == 5
    assert "claims:" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda d: d / "missing", "not found"),
        (lambda d: d, "not a sweep folder"),
        (lambda d: (d / "runs").mkdir() or d, "no finished run"),
        (lambda d: (d / "f.txt").write_text("x") and d / "f.txt", "not a sweep folder"),
    ],
    ids=["missing", "empty", "no-runs", "file"],
)
def test_cli_bad_input_is_one_line_exit_2(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    make: Any,
    words: str,
) -> None:
    target = make(tmp_path)
    assert _cli(["report", str(target)], monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], err


def test_cli_without_matplotlib_says_what_to_install(
    sweep_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(rp, "has_matplotlib", lambda: False)
    assert _cli(["report", str(sweep_dir)], monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: " + rp.INSTALL_HINT]
    assert not (sweep_dir / "report").exists()
