"""Soak: random procedural worlds, both planners, noise on: no crash, no hang, (nearly) all
complete; and the guard itself: a run that raises, one whose worker dies and one that hangs
are each counted, the soak goes on, and the other runs are unaffected."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from explore_slam.errors import ConfigError
from explore_slam.soak import STATUSES, SoakReport, SoakRun, SoakTask, soak

CLI = (sys.executable, "-m", "explore_slam.cli")
#: Every run of the CI set (20 worlds, both planners) must complete; over the 200 worlds of the
#: slow soak, at least 99% of the runs.
MIN_COMPLETE = 1.0
MIN_COMPLETE_SOAK = 0.99


def _describe(report: SoakReport) -> str:
    lines = [f"{r.planner} {r.world} ({r.spec}): {r.status}, {r.reason}" for r in report.failures()]
    return "\n".join(lines) or "(all complete)"


def _check_soak(report: SoakReport, n_worlds: int, min_complete: float = MIN_COMPLETE) -> None:
    assert len(report.runs) == 2 * n_worlds
    assert [(r.world_seed, r.planner) for r in report.runs] == [
        (s, p) for s in range(n_worlds) for p in ("dfs", "sf")
    ]
    counts = report.counts()
    assert sum(counts.values()) == len(report.runs)
    assert counts["crashed"] == 0, _describe(report)
    assert counts["hung"] == 0, _describe(report)
    assert report.complete_fraction() >= min_complete, _describe(report)
    touched = [f"{r.planner} {r.world}: {r.contacts}" for r in report.touching()]
    assert not touched, touched  # a contact is a defect, as a crash would be
    for r in report.runs:
        assert r.contacts is not None and r.contacts >= 0
        assert r.coverage is not None and 0.0 < r.coverage <= 1.0
        assert r.world.split(":")[0] in ("rooms", "corridors", "hall", "mixed")
    print(f"soak of {n_worlds} worlds in {report.wall_time_s:.1f} s: {counts}")
    print(_describe(report))


def test_soak_20_worlds() -> None:
    """About 25-35 s on 2 cores (the brief's limit for leaving it unmarked is ~2 minutes)."""
    report = soak(20, ("dfs", "sf"), seed0=0, noise="default", jobs=2, budget=120.0)
    _check_soak(report, 20)


@pytest.mark.slow
def test_soak_200_worlds() -> None:
    report = soak(200, ("dfs", "sf"), seed0=0, noise="default", jobs=2, budget=120.0)
    _check_soak(report, 200, MIN_COMPLETE_SOAK)


# ---------------------------------------------------------------- the guard
def faulty_runner(task: SoakTask) -> SoakRun:
    """World seed 0 raises, 1 kills its worker, 2 hangs; the others complete at once."""
    if task.world_seed == 0:
        raise ZeroDivisionError("planted crash")
    if task.world_seed == 1:
        os._exit(3)
    if task.world_seed == 2:
        time.sleep(600)
    return SoakRun(
        task.index, task.world_seed, task.spec, "fake", task.planner, "complete", "fake", 0.5
    )


def test_crashes_deaths_and_hangs_are_counted_and_the_soak_goes_on() -> None:
    t0 = time.perf_counter()
    report = soak(5, ("sf",), seed0=0, jobs=2, budget=1.0, runner=faulty_runner, warm=False)
    elapsed = time.perf_counter() - t0
    by_seed = {r.world_seed: r for r in report.runs}
    assert [r.world_seed for r in report.runs] == [0, 1, 2, 3, 4]
    assert by_seed[0].status == "crashed"
    assert by_seed[0].reason == "ZeroDivisionError: planted crash"
    assert "planted crash" in by_seed[0].traceback
    assert by_seed[1].status == "crashed"
    assert "exit code 3" in by_seed[1].reason
    assert by_seed[2].status == "hung"
    assert by_seed[2].coverage is None
    assert 1.0 <= by_seed[2].wall_time_s < 30.0
    assert [by_seed[s].status for s in (3, 4)] == ["complete", "complete"]
    assert report.counts() == {
        "complete": 2,
        "budget_exhausted": 0,
        "stuck": 0,
        "crashed": 2,
        "hung": 1,
    }
    assert not report.meets_targets()
    assert elapsed < 120, "the hung worker was not killed"


def test_report_statistics_known_answers() -> None:
    def run(i: int, planner: str, status: str, cov: float | None) -> SoakRun:
        return SoakRun(i, i, f"random:seed={i}", "w", planner, status, "r", cov)

    covs = [0.90, 0.95, 0.97, 0.99, 1.00]
    runs = [run(i, "dfs", "complete", c) for i, c in enumerate(covs)]
    runs += [run(5, "dfs", "stuck", 0.5), run(6, "dfs", "hung", None)]
    runs += [run(7, "sf", "crashed", None)]
    rep = SoakReport(7, ["dfs", "sf"], 0, "default", 2, 10.0, runs=runs)
    assert rep.counts("dfs") == {
        "complete": 5,
        "budget_exhausted": 0,
        "stuck": 1,
        "crashed": 0,
        "hung": 1,
    }
    assert rep.counts("sf")["crashed"] == 1 and sum(rep.counts("sf").values()) == 1
    assert rep.complete_fraction("dfs") == pytest.approx(5 / 7)
    stats = rep.coverage_stats("dfs")
    # Six finished runs: 0.5, 0.9, 0.95, 0.97, 0.99, 1.0. Median: mean of the middle two; p5:
    # linear between the first two at rank 0.05 * 5 = 0.25.
    assert stats["min"] == 0.5
    assert stats["median"] == pytest.approx((0.95 + 0.97) / 2)
    assert stats["p5"] == pytest.approx(0.5 + 0.25 * (0.9 - 0.5))
    assert rep.coverage_stats("sf") == {"min": None, "p5": None, "median": None}
    assert [r.index for r in rep.failures()] == [5, 6, 7]
    doc = json.loads(json.dumps(rep.to_dict()))
    assert doc["summary"]["dfs"]["counts"]["hung"] == 1
    assert [f["status"] for f in doc["failures"]] == ["stuck", "hung", "crashed"]
    assert set(STATUSES) == set(doc["summary"]["sf"]["counts"])
    assert np.isfinite(doc["summary"]["dfs"]["complete_fraction"])
    assert doc["summary"]["dfs"]["runs_with_contacts"] == 0 and doc["contacts"] == []


def test_a_run_that_touched_a_wall_is_listed_and_fails_the_targets() -> None:
    def run(i: int, contacts: int | None) -> SoakRun:
        r = SoakRun(i, i, f"random:seed={i}", "w", "dfs", "complete", "r", 1.0)
        r.contacts = contacts
        return r

    clean = SoakReport(2, ["dfs"], 0, "default", 2, 10.0, runs=[run(0, 0), run(1, 0)])
    assert clean.meets_targets() and clean.touching() == []
    rep = SoakReport(3, ["dfs"], 0, "default", 2, 10.0, runs=[run(0, 0), run(1, 2), run(2, None)])
    assert [r.index for r in rep.touching("dfs")] == [1]
    assert rep.complete_fraction() == 1.0 and not rep.meets_targets()
    doc = json.loads(json.dumps(rep.to_dict()))
    assert doc["summary"]["dfs"]["runs_with_contacts"] == 1
    listed = {"spec": "random:seed=1", "world": "w", "planner": "dfs", "status": "complete"}
    assert doc["contacts"] == [{**listed, "contacts": 2}]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_worlds": 0},
        {"planners": ("astar",)},
        {"planners": ()},
        {"noise": "loud"},
        {"jobs": 0},
        {"budget": 0.0},
        {"seed0": -1},
        {"overrides": ("sensor.max_rang_m=5",)},
    ],
)
def test_bad_arguments_are_refused_before_any_process(kwargs: dict[str, object]) -> None:
    args: dict[str, object] = {"n_worlds": 1, **kwargs}
    with pytest.raises(ConfigError):
        soak(**args)  # type: ignore[arg-type]


def test_cli_soak_table_and_report(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    p = subprocess.run(
        [*CLI, "soak", "--worlds", "1", "--planners", "sf", "--jobs", "1", "--out", str(out), "-q"],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "200"},
        timeout=300,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    assert "complete" in p.stdout and "coverage min" in p.stdout and "contacts" in p.stdout
    doc = json.loads(out.read_text())
    assert doc["n_worlds"] == 1 and doc["planners"] == ["sf"]
    assert sum(doc["summary"]["sf"]["counts"].values()) == 1
    assert doc["runs"][0]["spec"] == "random:seed=0"
    assert doc["runs"][0]["contacts"] == 0 and doc["summary"]["sf"]["runs_with_contacts"] == 0
