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
TIMING_KEYS = ("decision_time_s", "decision_times_s", "wall_time_s")
#: steps.csv columns that are wall-clock measurements.
TIMING_COLUMNS = ("decision_time_s",)
#: tiny from start 1 with noise on: a loop the pose graph closes (dfs: 6 loop closures).
WORLD, START, SEED = "tiny", 1, 3
PLANNERS = ("dfs", "sf")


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
