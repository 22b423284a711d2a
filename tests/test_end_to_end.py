"""End-to-end exploration runs: status, coverage and map accuracy on the shipped worlds.

CI runs `tiny` from every start, `corridor` and `hall` from two starts each, `corridors`
(the paper's environment 2) from one and the bench's campus worlds at x1 and x4; the full
matrices (every shipped world, every start, every planner, both cross-check modes, with and
without noise) and campus x16 are marked slow.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from explore_slam.config import RunConfig, load_config_file, parse_config
from explore_slam.experiment import RunResult, run, write_run_folder
from explore_slam.world import load_world
from explore_slam.worldgen import random_world

#: Acceptance with exact odometry and ranges (noise off).
MIN_COVERAGE = 0.99
MIN_ACCURACY = 0.99
#: Over procedural worlds.
MIN_COVERAGE_PROCEDURAL = 0.98

RESULT_KEYS = {
    "world",
    "start",
    "planner",
    "seed",
    "status",
    "remaining_frontier_cells",
    "n_measurements",
    "n_nodes",
    "n_loop_closures",
    "travel_distance_cells",
    "travel_distance_m",
    "coverage",
    "map_accuracy",
    "map_accuracy_occupied",
    "map_accuracy_free",
    "ate_rmse_m",
    "odometry_ate_rmse_m",
    "decision_time_s",
    "decision_times_s",
    "wall_time_s",
    "versions",
}


@functools.cache
def _run(
    world: str,
    start: int,
    planner: str,
    noise: str = "off",
    seed: int = 0,
    cross_check: str = "neighbours",
    slam_mode: str = "full",
) -> RunResult:
    cfg = parse_config(
        {
            "world": world,
            "start": start,
            "planner": planner,
            "noise": noise,
            "seed": seed,
            "frontier": {"cross_check": cross_check},
            "slam": {"mode": slam_mode},
        }
    )
    return run(cfg)


def _starts(world: str) -> list[int]:
    return list(range(1, len(load_world(world).starts) + 1))


def _check(res: RunResult, min_accuracy: float | None = MIN_ACCURACY) -> None:
    r = res.result
    where = f"{r['planner']} on {r['world']} start {r['start']}, noise {r['noise']}"
    assert r["status"] == "complete", f"{where}: {r['status']} ({r['reason']})"
    assert r["coverage"] >= MIN_COVERAGE, f"{where}: coverage {r['coverage']:.4f}"
    if min_accuracy is not None:
        assert r["map_accuracy"] >= min_accuracy, f"{where}: accuracy {r['map_accuracy']:.4f}"
    assert r["remaining_frontier_cells"] == 0, where
    if r["noise"] == "off":
        assert r["contacts"] == 0, f"{where}: {r['contacts']} contacts with exact odometry"


@pytest.mark.parametrize("planner", ["dfs", "sf"])
@pytest.mark.parametrize("start", _starts("tiny"))
def test_tiny_every_start_completes(planner: str, start: int) -> None:
    _check(_run("tiny", start, planner))


@pytest.mark.parametrize("planner", ["dfs", "sf"])
@pytest.mark.parametrize(
    ("world", "start"),
    [("corridor", 1), ("corridor", 8), ("hall", 1), ("hall", 6), ("corridors", 1)],
)
def test_ci_subset_completes(world: str, start: int, planner: str) -> None:
    _check(_run(world, start, planner))


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["dfs", "sf", "bfs", "cost"])
@pytest.mark.parametrize(
    ("world", "start"),
    [(w, s) for w in ("tiny", "corridor", "hall", "corridors") for s in _starts(w)],
)
def test_full_matrix_completes(world: str, start: int, planner: str) -> None:
    _check(_run(world, start, planner))


@pytest.mark.parametrize(("world", "start"), [("corridor", 1), ("corridors", 1)])
def test_paper_cross_check_mode_completes(world: str, start: int) -> None:
    """``frontier.cross_check=paper`` (Sec. 3.1 to the letter, plus the one rule that makes it
    end) completes with exact odometry and with the default noise."""
    _check(_run(world, start, "dfs", cross_check="paper"))
    _check(_run(world, start, "dfs", noise="default", cross_check="paper"), min_accuracy=None)


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["off", "default"])
@pytest.mark.parametrize(
    ("world", "start"),
    [(w, s) for w in ("tiny", "corridor", "hall", "corridors") for s in _starts(w)],
)
def test_full_matrix_paper_mode_completes(world: str, start: int, noise: str) -> None:
    res = _run(world, start, "dfs", noise=noise, cross_check="paper")
    _check(res, min_accuracy=MIN_ACCURACY if noise == "off" else None)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("world", "start"), [(w, s) for w in ("corridor", "hall", "corridors") for s in _starts(w)]
)
def test_full_matrix_default_noise_completes(world: str, start: int) -> None:
    _check(_run(world, start, "dfs", noise="default"), min_accuracy=None)


def test_wall_time_budget_ends_a_run() -> None:
    cfg = parse_config({"world": "corridor", "start": 1, "explorer": {"max_wall_s": 1e-3}})
    r = run(cfg).result
    assert r["status"] == "budget_exhausted" and "wall-time budget" in r["reason"]
    assert r["n_steps"] == 1 and r["remaining_frontier_cells"] > 0


def test_budgets_left_unset_scale_with_the_world_and_are_recorded(tmp_path: Path) -> None:
    """A large world gets the travel budget of its free space (5 m per m^2 reachable from the
    start), a small one the floors; what was set stays; config.yaml records the numbers, so
    a replay of it runs with the same budgets."""
    big = parse_config(
        {"world": "rooms:seed=1:w=100:h=60", "planner": "sf", "explorer": {"max_steps": 2}}
    )
    res = run(big)
    area = res.result["reachable_free_cells"] * res.world.resolution**2
    assert area > 2000.0
    assert res.config.explorer.max_steps == 2 and res.result["n_steps"] == 2
    assert res.config.explorer.max_travel_m == pytest.approx(5.0 * area)
    assert big.explorer.max_travel_m is None  # the caller's config is left as it was
    out = write_run_folder(res, tmp_path / "run")
    again = load_config_file(out / "config.yaml")
    assert again["explorer"]["max_travel_m"] == pytest.approx(5.0 * area)
    small = _run("tiny", 1, "dfs")
    assert (small.config.explorer.max_steps, small.config.explorer.max_travel_m) == (2000, 5000.0)


def test_result_has_the_contract_keys() -> None:
    r = _run("tiny", 1, "dfs").result
    assert RESULT_KEYS <= set(r)
    assert set(r["decision_time_s"]) == {"min", "max", "mean", "median", "p95"}
    assert len(r["decision_times_s"]) == r["n_steps"]
    assert r["status"] in ("complete", "budget_exhausted", "stuck")


@pytest.mark.parametrize(("world", "start"), [("tiny", 2), ("corridor", 1)])
def test_noise_off_estimate_is_exact(world: str, start: int) -> None:
    """Exact odometry stays exact: no scan match or laser leg may bend it (the pose graph is
    told the odometry is exact, and laser legs are floored no looser than it)."""
    r = _run(world, start, "dfs").result
    assert r["odometry_ate_rmse_m"] < 1e-6
    assert r["ate_rmse_m"] < 1e-4


def test_noise_default_dfs_corrects_drift() -> None:
    """Under the default noise the loop closures pull the estimate back (tiny, one seed)."""
    res = _run("tiny", 1, "dfs", noise="default", seed=3)
    r = res.result
    assert r["status"] == "complete"
    assert r["n_loop_closures"] > 0
    assert r["odometry_ate_rmse_m"] > 0.0
    assert r["ate_rmse_m"] <= r["odometry_ate_rmse_m"]


@pytest.mark.parametrize("planner", ["dfs", "sf"])
def test_every_leg_driven_is_recorded_from_its_departure(planner: str) -> None:
    """The completion check's ``driven`` cells come from each leg as driven: recorded from
    the arrival it set out from, ending where odometry took the robot."""
    res = _run("tiny", 1, planner, noise="default")
    s = res.strategy
    assert s is not None
    n_legs = res.result["n_steps"] - 1  # the last step decides the end
    assert [k for k, _ in s.driven] == list(range(n_legs))
    odo = s.odometry_estimates()
    for k, xy in s.driven:
        end = odo[k].between(odo[k + 1])
        assert xy[-1] == pytest.approx([end.x(), end.y()], abs=1e-6)
    check = s.remaining_frontier()
    assert check.driven is not None and check.driven[check.robot_rc]


def test_same_seed_same_result() -> None:
    a = run(parse_config({"world": "tiny", "start": 3, "planner": "dfs", "seed": 5})).result
    b = run(parse_config({"world": "tiny", "start": 3, "planner": "dfs", "seed": 5})).result
    timings = ("decision_time_s", "decision_times_s", "wall_time_s")
    parts = ("slam_time_s", "map_time_s", "planning_time_s", "odometry_time_s")
    for key in (*timings, *parts):
        a.pop(key)
        b.pop(key)
    assert a == b


@pytest.mark.parametrize("planner", ["dfs", "sf"])
def test_procedural_worlds_complete(planner: str) -> None:
    """Both planners explore 20 seeded procedural worlds (noise off) nearly completely."""
    low = []
    for seed in range(20):
        world = random_world(seed)
        cfg = RunConfig(world=world.name, start=None, start_pose=world.starts[0], planner=planner)
        r = run(cfg.model_copy(update={"noise": "off"}), world=world).result
        if r["status"] != "complete" or r["coverage"] < MIN_COVERAGE_PROCEDURAL:
            low.append((seed, r["status"], round(r["coverage"], 4)))
    assert not low, f"{planner}: {low}"


# --------------------------------------------------- SLAM under the default noise
def _slam_check(cases: list[tuple[str, int]]) -> None:
    """The SLAM acceptance of DFS under the default noise, one seed: every run complete with
    coverage >= 0.99; a loop closed in at least three runs in four (a run whose returns pass
    its ancestors by, ``explorer.returns: direct``, and whose new nodes never land on a
    visited one closes none: on corridor and hall, seeds 0 and 1, 4 of 42 runs); median ATE
    at most half of odometry's; median map accuracy >= 0.95 and above that of SF without
    scan matching (``slam.mode: odometry``, the paper's baseline) on the same runs."""
    dfs = [_run(w, s, "dfs", noise="default").result for w, s in cases]
    sf = [_run(w, s, "sf", noise="default", slam_mode="odometry").result for w, s in cases]
    for r in dfs:
        where = f"dfs on {r['world']} start {r['start']}"
        assert r["status"] == "complete", f"{where}: {r['status']} ({r['reason']})"
        assert r["coverage"] >= MIN_COVERAGE, f"{where}: coverage {r['coverage']:.4f}"
    closed = [r["n_loop_closures"] > 0 for r in dfs]
    assert sum(closed) >= 0.75 * len(closed), f"a loop closed in {sum(closed)} of {len(closed)}"
    ate = float(np.median([r["ate_rmse_m"] for r in dfs]))
    odo = float(np.median([r["odometry_ate_rmse_m"] for r in dfs]))
    assert ate <= 0.5 * odo, f"median ATE {ate:.3f} m vs odometry {odo:.3f} m"
    acc = float(np.median([r["map_accuracy"] for r in dfs]))
    acc_sf = float(np.median([r["map_accuracy"] for r in sf]))
    assert acc >= 0.95, f"median map accuracy {acc:.4f}"
    assert acc > acc_sf, f"dfs {acc:.4f} vs sf {acc_sf:.4f}"


def test_slam_under_default_noise_ci_subset() -> None:
    _slam_check([("corridor", 1), ("corridor", 8), ("hall", 1), ("hall", 6)])


@pytest.mark.slow
@pytest.mark.parametrize("world", ["corridor", "hall"])
def test_slam_under_default_noise_every_start(world: str) -> None:
    _slam_check([(world, s) for s in _starts(world)])


@pytest.mark.parametrize("planner", ["dfs", "sf"])
def test_decision_time_parts_add_up(planner: str) -> None:
    """Decision time in three parts (DESIGN.md): slam, map and planning add up to it in every
    step of steps.csv and in result.json's statistics; both run the SLAM front end."""
    res = _run("tiny", 1, planner, noise="default")
    for row in res.steps:
        parts = [row[f"{p}_time_s"] for p in ("slam", "map", "planning")]
        assert min(parts) >= 0.0
        assert sum(parts) == pytest.approx(row["decision_time_s"], rel=1e-9, abs=1e-12)
    r = res.result
    total = sum(r[f"{p}_time_s"]["mean"] for p in ("slam", "map", "planning"))
    assert total == pytest.approx(r["decision_time_s"]["mean"], rel=1e-9)
    assert r["map_time_s"]["max"] > 0.0 and r["planning_time_s"]["max"] > 0.0
    assert r["slam_time_s"]["max"] > 0.0
    # Laser odometry along the legs ran while the robot drove: timed, but in no decision.
    assert r["odometry_time_s"]["max"] > 0.0
    assert all(row["odometry_time_s"] >= 0.0 for row in res.steps)


# ------------------------------------------------------- the bench's campus worlds
def _campus_check(scale: int, planner: str) -> None:
    """The scaling bench's case (:func:`explore_slam.bench.scaling_config`: noise on, budgets
    scaled with the area) explores its campus to the end: a change that only slows the
    small worlds' steps can still leave a large world stuck or out of budget."""
    from explore_slam.bench import ScalingCase, scaling_config
    from explore_slam.worldgen import campus

    _check(run(scaling_config(ScalingCase(scale, planner)), world=campus(scale, 0)), None)


@pytest.mark.parametrize("planner", ["dfs", "sf"])
@pytest.mark.parametrize("scale", [1, 4])
def test_campus_completes(scale: int, planner: str) -> None:
    _campus_check(scale, planner)


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["dfs", "sf"])
def test_campus_x16_completes(planner: str) -> None:
    _campus_check(16, planner)
