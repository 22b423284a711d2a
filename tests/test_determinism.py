"""Same config and seed, same run: result.json (timings aside), map.pgm byte for byte,
steps.csv (decision times aside) and config.yaml, for both planners with noise on, twice in
one process and in two separate processes (with different hash seeds, so nothing may depend
on the iteration order of a set or dict of strings). Another seed must change the run, or
these tests would pass with the noise switched off."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from explore_slam.config import build_config
from explore_slam.experiment import run, write_run_folder

#: result.json keys that are wall-clock measurements (DESIGN.md: "timings aside").
TIMING_KEYS = (
    "decision_time_s",
    "decision_times_s",
    "wall_time_s",
    "slam_time_s",
    "map_time_s",
    "planning_time_s",
    "odometry_time_s",
)
#: steps.csv columns that are wall-clock measurements.
TIMING_COLUMNS = (
    "decision_time_s",
    "slam_time_s",
    "map_time_s",
    "planning_time_s",
    "odometry_time_s",
)
#: tiny from start 1 with noise on: a loop the pose graph closes (dfs: 6 loop closures).
WORLD, START, SEED = "tiny", 1, 3
PLANNERS = ("dfs", "sf", "cost")


def fingerprint(folder: Path) -> dict[str, Any]:
    """Everything in a run folder that must repeat: the files, timings removed."""
    result = json.loads((folder / "result.json").read_text())
    rows = list(csv.DictReader(io.StringIO((folder / "steps.csv").read_text())))
    assert rows and all(c in rows[0] for c in TIMING_COLUMNS)
    return {
        "result": {k: v for k, v in result.items() if k not in TIMING_KEYS},
        "map.pgm": (folder / "map.pgm").read_bytes(),
        "map.yaml": (folder / "map.yaml").read_text(),
        "steps": [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows],
        "config.yaml": (folder / "config.yaml").read_text(),
    }


def assert_same(a: dict[str, Any], b: dict[str, Any], what: str) -> None:
    assert a.keys() == b.keys()
    ra, rb = a["result"], b["result"]
    differing = sorted(k for k in ra.keys() | rb.keys() if ra.get(k) != rb.get(k))
    assert not differing, f"{what}: result.json differs in {differing}"
    for k in ("map.pgm", "map.yaml", "config.yaml"):
        assert a[k] == b[k], f"{what}: {k} differs"
    for i, (sa, sb) in enumerate(zip(a["steps"], b["steps"], strict=True)):
        assert sa == sb, f"{what}: steps.csv row {i} differs"


def run_here(tmp: Path, planner: str, seed: int, name: str) -> dict[str, Any]:
    cfg = build_config(None, [], world=WORLD, start=START, planner=planner, seed=seed)
    folder = write_run_folder(run(cfg), tmp / name)
    return fingerprint(folder)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict[str, Any]]]:
    tmp = tmp_path_factory.mktemp("determinism")
    return {p: [run_here(tmp, p, SEED, f"{p}-{i}") for i in range(2)] for p in PLANNERS}


@pytest.mark.parametrize("planner", PLANNERS)
def test_same_seed_same_run_in_one_process(planner: str, in_process: Any) -> None:
    first, second = in_process[planner]
    r = first["result"]
    assert r["noise"] == "default" and r["seed"] == SEED and r["planner"] == planner
    assert r["odometry_ate_rmse_m"] > 0.0, "noise is on: odometry must drift"
    if planner == "dfs":
        assert r["n_loop_closures"] > 0, "the pose graph must be exercised"
    assert_same(first, second, f"{planner}, two runs in one process")


@pytest.mark.parametrize("planner", PLANNERS)
def test_same_seed_same_run_in_two_processes(planner: str, in_process: Any, tmp_path: Path) -> None:
    procs = []
    for hash_seed in ("1", "2"):
        out = tmp_path / f"run-{hash_seed}"
        cmd = [sys.executable, "-m", "explore_slam.cli", "run", "--world", WORLD]
        cmd += ["--start", str(START), "--planner", planner, "--seed", str(SEED)]
        cmd += ["--out", str(out), "--quiet"]
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        procs.append((out, subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)))
    prints = []
    for out, proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        prints.append(fingerprint(out))
    assert_same(prints[0], prints[1], f"{planner}, two processes")
    assert_same(prints[0], in_process[planner][0], f"{planner}, a process and this one")


@pytest.mark.parametrize("planner", PLANNERS)
def test_another_seed_changes_the_run(planner: str, in_process: Any, tmp_path: Path) -> None:
    other = run_here(tmp_path, planner, SEED + 1, "other")
    base = in_process[planner][0]["result"]
    assert other["result"]["odometry_ate_rmse_m"] != base["odometry_ate_rmse_m"]
    assert other["result"]["seed"] == SEED + 1


# ------------------------------------------------------- sweeps: jobs=1 vs jobs=2
#: Every start of tiny, both planners, seed SEED, noise default: 6 runs, so each of the two
#: workers of the jobs=2 sweep does several (state a worker kept from one run to the next,
#: e.g. a reused random generator, shows up as a run that differs from the jobs=1 sweep's).
SWEEP_STARTS = (1, 2, 3)


def _sweep(out: Path, jobs: int) -> Path:
    from explore_slam.sweep import SweepSpec, sweep

    spec = SweepSpec(
        worlds=[WORLD],
        starts=list(SWEEP_STARTS),
        planners=list(PLANNERS),
        seeds=[SEED],
        out=out,
        jobs=jobs,
    )
    res = sweep(spec)
    assert res.ok and res.n_run == len(SWEEP_STARTS) * len(PLANNERS), res.rows
    return out


def _is_timing(column: str) -> bool:
    """A results.csv column that is a wall-clock measurement (``decision_time_s.max`` ...)."""
    return column.split(".", 1)[0] in TIMING_KEYS


@pytest.fixture(scope="module")
def job_sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    tmp = tmp_path_factory.mktemp("job_sweeps")
    return {jobs: _sweep(tmp / f"jobs{jobs}", jobs) for jobs in (1, 2)}


def test_sweep_runs_do_not_depend_on_jobs(job_sweeps: dict[int, Path], in_process: Any) -> None:
    expected = {f"runs/{WORLD}/{p}/start{s}/seed{SEED}" for s in SWEEP_STARTS for p in PLANNERS}
    prints = {}
    for jobs, out in job_sweeps.items():
        folders = {str(p.parent.relative_to(out)) for p in out.glob("runs/*/*/*/*/result.json")}
        assert folders == expected, f"jobs={jobs}"
        prints[jobs] = {rel: fingerprint(out / rel) for rel in sorted(expected)}
    for rel in sorted(expected):
        assert_same(prints[1][rel], prints[2][rel], f"{rel}, sweeps with jobs=1 and jobs=2")
    # The runs really differ (noise on, distinct starts), and a sweep's run is the plain run.
    results = [prints[1][rel]["result"] for rel in sorted(expected)]
    assert all(r["noise"] == "default" and r["odometry_ate_rmse_m"] > 0 for r in results)
    assert len({r["odometry_ate_rmse_m"] for r in results}) == len(results)
    for p in PLANNERS:
        rel = f"runs/{WORLD}/{p}/start{START}/seed{SEED}"
        assert_same(prints[2][rel], in_process[p][0], f"{rel}, a sweep and a plain run")


def _without_times(md: str) -> list[str]:
    out: list[str] = []
    column = None
    for ln in md.splitlines():
        cells = ln.split("|")
        if column is None and any("Decision time" in c for c in cells):
            column = next(i for i, c in enumerate(cells) if "Decision time" in c)
            continue
        if "time" in ln.lower():
            continue
        if column is not None and len(cells) > column and ln.startswith("| "):
            cells[column] = " ? "
        out.append("|".join(cells))
    assert column is not None, "the per-planner table names its decision-time column"
    return out


def test_sweep_tables_do_not_depend_on_jobs(job_sweeps: dict[int, Path]) -> None:
    from explore_slam.sweep import load_results

    tables = {jobs: load_results(out) for jobs, out in job_sweeps.items()}
    assert len(tables[1]) == len(tables[2]) == len(SWEEP_STARTS) * len(PLANNERS)
    for row1, row2 in zip(tables[1], tables[2], strict=True):
        assert row1.keys() == row2.keys()
        assert any(_is_timing(k) for k in row1) and "coverage" in row1
        differing = sorted(k for k in row1 if not _is_timing(k) and row1[k] != row2[k])
        assert not differing, f"{row1['folder']}: results.csv differs in {differing}"
    # summary.md too, but for its lines of times (decision and wall-clock) and the column of
    # median decision times in the per-planner table.
    summaries = [_without_times((out / "summary.md").read_text()) for out in job_sweeps.values()]
    assert summaries[0] == summaries[1]
    assert any(ln.startswith("| Coverage |") for ln in summaries[0])
