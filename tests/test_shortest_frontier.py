"""The SF baseline (Sec. 5.2): grouping, the growing global map, goal choice, a run on tiny;
the shared SLAM front end under it (``slam.mode``) and its global map kept on the corrected
poses."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from explore_slam.completion import known_space_mask
from explore_slam.config import RunConfig, parse_config
from explore_slam.experiment import RunResult, run
from explore_slam.explorer import Observer, Step
from explore_slam.grid import FREE, UNKNOWN, OccupancyGrid
from explore_slam.navigation import (
    START_SNAP_M,
    distance_field,
    reachable_goal,
    traversable_mask,
)
from explore_slam.sim.lidar import Lidar, Scan
from explore_slam.slam import pose_graph
from explore_slam.strategies.base import Strategy
from explore_slam.strategies.shortest_frontier import (
    ShortestFrontierStrategy,
    approach_cell,
    group_representatives,
)
from explore_slam.world import load_world


def _sf_config(**kw: object) -> RunConfig:
    cfg = parse_config({"world": "tiny", "planner": "sf", "noise": "off", **kw}).effective()
    cfg.grid.resolution_m = 0.1
    return cfg


def _reference_groups(mask: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """Slow, plain-Python statement of the documented grouping (independent reference)."""
    rows, cols = mask.shape
    cells = [(r, c) for r in range(rows) for c in range(cols) if mask[r, c]]
    piece: dict[tuple[int, int], int] = {}
    for start in cells:  # 8-connected pieces by flood fill
        if start in piece:
            continue
        piece[start] = len(piece)
        label = piece[start]
        stack = [start]
        while stack:
            r, c = stack.pop()
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    n = (r + dr, c + dc)
                    if n in piece or not (0 <= n[0] < rows and 0 <= n[1] < cols):
                        continue
                    if mask[n]:
                        piece[n] = label
                        stack.append(n)
    taken: set[tuple[int, int]] = set()
    reps = []
    for seed in cells:
        if seed in taken:
            continue
        group = [
            q
            for q in cells
            if q not in taken
            and piece[q] == piece[seed]
            and (q[0] - seed[0]) ** 2 + (q[1] - seed[1]) ** 2 <= radius * radius
        ]
        taken.update(group)
        mr = sum(q[0] for q in group) / len(group)
        mc = sum(q[1] for q in group) / len(group)
        reps.append(min(group, key=lambda q: (q[0] - mr) ** 2 + (q[1] - mc) ** 2))
    return reps


# ----------------------------------------------------------------------------- grouping


def test_groups_of_separate_pieces_and_a_chain() -> None:
    mask = np.zeros((20, 40), dtype=bool)
    mask[2, 3:8] = True  # piece A: 5 cells in a row, mean at column 5
    mask[15:18, 30] = True  # piece B: 3 cells in a column, mean at row 16
    mask[10, 10:31] = True  # a chain of 21 cells: radius 4 -> groups of 5, 5, 5, 5, 1
    reps = [tuple(int(v) for v in r) for r in group_representatives(mask, 4.0)]
    assert reps == [(2, 5), (10, 12), (10, 17), (10, 22), (10, 27), (10, 30), (16, 30)]


def test_near_but_separate_pieces_are_not_joined() -> None:
    """Two frontier pieces 3 cells apart (the two sides of a wall) stay two groups."""
    mask = np.zeros((10, 10), dtype=bool)
    mask[2:8, 2] = True
    mask[2:8, 5] = True
    reps = group_representatives(mask, 5.0)
    assert sorted(int(r[1]) for r in reps) == [2, 5]


def test_representative_is_the_cell_nearest_the_mean() -> None:
    """An L: the mean (row 3.0, col 1.857) lies off the piece; Eq. 3 picks the nearest cell."""
    mask = np.zeros((8, 8), dtype=bool)
    mask[0:7, 1] = True
    mask[6, 1:8] = True
    reps = group_representatives(mask, 100.0)
    assert len(reps) == 1
    rr, cc = np.nonzero(mask)
    d2 = (rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2
    assert tuple(reps[0]) == (rr[np.argmin(d2)], cc[np.argmin(d2)])


@pytest.mark.parametrize("seed", range(6))
def test_grouping_matches_the_reference_on_random_masks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random((30, 36)) < rng.uniform(0.05, 0.35)
    radius = float(rng.uniform(0.5, 8.0))
    got = [tuple(int(v) for v in r) for r in group_representatives(mask, radius)]
    assert got == _reference_groups(mask, radius)
    assert all(mask[r] for r in got)


def test_no_frontier_no_group() -> None:
    assert group_representatives(np.zeros((5, 5), dtype=bool), 3.0) == []


# ----------------------------------------------------------------------------- global map


def _scan_at(world_name: str, pose: gtsam.Pose2, cfg: RunConfig) -> Scan:
    return Lidar(cfg.sensor).scan(load_world(world_name), pose, None)


def _world_cells(grid: OccupancyGrid) -> dict[tuple[int, int], float]:
    """Non-zero cells as integer world cell indices (origin / resolution + index)."""
    res = grid.resolution
    r0 = round(grid.frame.origin[1] / res)
    c0 = round(grid.frame.origin[0] / res)
    assert math.isclose(r0 * res, grid.frame.origin[1], abs_tol=1e-9)
    assert math.isclose(c0 * res, grid.frame.origin[0], abs_tol=1e-9)
    rr, cc = np.nonzero(grid.logodds)
    return {
        (int(r + r0), int(c + c0)): float(grid.logodds[r, c]) for r, c in zip(rr, cc, strict=True)
    }


def test_global_map_grows_keeping_cells_and_content() -> None:
    cfg = _sf_config()
    sf = ShortestFrontierStrategy(cfg)
    scan = _scan_at("tiny", gtsam.Pose2(2.0, 2.0, 0.3), cfg)
    here = gtsam.Pose2(0.37, -0.21, 0.3)  # the scan placed in the estimate frame
    sf.map.integrate_scan(here, scan.angles, scan.ranges, scan.hits, cfg.grid.hit_extension_m)
    before = _world_cells(sf.map)
    shape = sf.map.shape
    sf.grow_to(-40.0, 55.0, 7.0)  # far beyond the grid on two sides
    assert sf.map.shape[0] > shape[0] and sf.map.shape[1] > shape[1]
    xmin, _, _, ymax = sf.map.frame.extent
    assert xmin <= -47.0 and ymax >= 62.0
    assert _world_cells(sf.map) == before  # same world cells, same log-odds
    # The same scan integrated after the growth lands in the same world cells.
    sf.map.logodds[:] = 0.0
    sf.map.integrate_scan(here, scan.angles, scan.ranges, scan.hits, cfg.grid.hit_extension_m)
    assert _world_cells(sf.map) == before
    # No growth while the reach is covered.
    frame = sf.map.frame
    sf.grow_to(0.0, 0.0, 5.0)
    assert sf.map.frame == frame


# ----------------------------------------------------------------------------- masks, goals


def test_known_space_keeps_the_disc_off_unknown_cells() -> None:
    tri = np.full((40, 40), UNKNOWN, dtype=np.int8)
    tri[5:35, 5:35] = FREE
    res, radius = 0.1, 0.2
    cfg = _sf_config()
    trav = traversable_mask(tri, res, radius, cfg.navigation)
    known = known_space_mask(tri, trav, res, radius)
    # The disc (0.2 m) plus half a cell diagonal (0.0707 m) must stay off the squares of the
    # unknown rows 4 and 35: row 8's centre is 0.35 m from row 4's square, row 7's 0.25 m.
    rows = np.flatnonzero(known[:, 20])
    assert rows.min() == 8 and rows.max() == 31
    assert not (known & ~trav).any()


@pytest.mark.parametrize("seed", range(4))
def test_approach_cell_is_reachable_goal_on_the_whole_grid(seed: int) -> None:
    rng = np.random.default_rng(seed)
    free = rng.random((50, 60)) < 0.8
    trav = free & (rng.random(free.shape) < 0.9)
    dist = distance_field(trav, (25, 30), snap_radius_cells=5.0)
    for _ in range(30):
        g = (int(rng.integers(0, 50)), int(rng.integers(0, 60)))
        radius = float(rng.uniform(1.0, 12.0))
        assert approach_cell(dist, free, g, radius) == reachable_goal(dist, free, g, radius)
        blocked = rng.random(free.shape) < 0.3
        want = reachable_goal(np.where(blocked, np.inf, dist), free, g, radius)
        assert approach_cell(dist, free, g, radius, blocked) == want


# ----------------------------------------------------------------------------- runs


class _CheckChoice(Observer):
    """At every SF goal: brute force over all representatives on the whole map's field."""

    def __init__(self) -> None:
        self.checked = 0
        self.goals: list[tuple[float, float]] = []
        self.scans: list[tuple[float, float]] = []

    def on_step(self, step: Step, strategy: Strategy) -> None:
        assert isinstance(strategy, ShortestFrontierStrategy)
        here = strategy.arrival_estimates()[-1]
        self.scans.append((here.x(), here.y()))
        choice = strategy.last_choice
        if step.decision.kind != "goal" or step.arrival.extra.get("tier") != "known space":
            return
        assert choice is not None and strategy.last_frontier is not None
        cfg = strategy.cfg
        grid = strategy.map
        res = grid.resolution
        tri = grid.tristate()
        free = tri == FREE
        radius = cfg.motion.robot_radius_m
        trav = traversable_mask(tri, res, radius, cfg.navigation)
        mask = known_space_mask(tri, trav, res, radius)
        start = grid.frame.xy_to_cell(np.array([[here.x(), here.y()]]))[0]
        field = distance_field(mask, (int(start[0]), int(start[1])), snap_radius_cells=10.0)
        assert START_SNAP_M / res == 10.0
        # Goal cells closer than the rescan radius to a scan position or an earlier goal.
        rr, cc = np.indices(tri.shape)
        xs = grid.frame.origin[0] + (cc + 0.5) * res
        ys = grid.frame.origin[1] + (rr + 0.5) * res
        blocked = np.zeros(tri.shape, dtype=bool)
        for px, py in self.scans + self.goals:
            pc = grid.frame.xy_to_cell(np.array([[px, py]]))[0]
            cx, cy = grid.frame.cell_to_xy(pc[None])[0]
            blocked |= (xs - cx) ** 2 + (ys - cy) ** 2 <= (cfg.sf.rescan_radius_m + 1e-9) ** 2
        field_b = np.where(blocked, np.inf, field)
        tol = cfg.navigation.goal_tolerance_m / res
        wide = cfg.navigation.fallback_goal_tolerance_m / res
        best = None
        for rep in group_representatives(strategy.last_frontier, cfg.sf.group_radius_m / res):
            rc = (int(rep[0]), int(rep[1]))
            goal = reachable_goal(field_b, free, rc, tol)
            if goal is None:
                goal = reachable_goal(field_b, free, rc, wide)
            if goal is not None and (best is None or field[goal] < best[0]):
                best = (float(field[goal]), goal)
        assert best is not None
        r0, c0 = strategy.last_offset
        assert choice.cost_cells == pytest.approx(best[0], abs=1e-9)
        assert (choice.goal[0] + r0, choice.goal[1] + c0) == best[1]
        assert step.decision.path_length_m == pytest.approx(best[0] * res, abs=1e-9)
        assert step.decision.goal_xy is not None
        self.goals.append(step.decision.goal_xy)
        self.checked += 1


@pytest.fixture(scope="module")
def tiny_run() -> tuple[RunResult, _CheckChoice]:
    check = _CheckChoice()
    result = run(
        parse_config({"world": "tiny", "start": 1, "planner": "sf", "noise": "off"}), [check]
    )
    return result, check


def test_sf_picks_the_nearest_representative(tiny_run: tuple[RunResult, _CheckChoice]) -> None:
    _, check = tiny_run
    assert check.checked >= 3


def test_sf_completes_tiny_without_noise(tiny_run: tuple[RunResult, _CheckChoice]) -> None:
    result, _ = tiny_run
    r = result.result
    assert r["status"] == "complete"
    assert r["coverage"] >= 0.99
    assert r["map_accuracy"] >= 0.99
    assert r["contacts"] == 0


def test_goals_never_repeat_a_scan_place(tiny_run: tuple[RunResult, _CheckChoice]) -> None:
    """The termination rule: each goal keeps the rescan radius from every earlier scan and goal."""
    result, _ = tiny_run
    strategy = result.strategy
    assert isinstance(strategy, ShortestFrontierStrategy)
    rad = strategy.cfg.sf.rescan_radius_m
    goals = [(s["goal_x"], s["goal_y"]) for s in result.steps if s["decision"] == "goal"]
    scans = strategy.arrival_estimates()
    assert goals
    for k, (gx, gy) in enumerate(goals):
        earlier = [(p.x(), p.y()) for p in scans[: k + 1]] + goals[:k]
        # Half a cell diagonal of slack: the rule is applied between cell centres.
        slack = strategy.res / math.sqrt(2.0) + 1e-3
        assert all(math.hypot(gx - x, gy - y) >= rad - 2 * slack for x, y in earlier)


# ----------------------------------------------------------------------------- SLAM front end


def _corridor(**kw: object) -> RunResult:
    return run(parse_config({"world": "corridor", "start": 1, "planner": "sf", "seed": 0, **kw}))


@pytest.fixture(scope="module")
def corridor_full() -> RunResult:
    return _corridor()


@pytest.fixture(scope="module")
def corridor_odometry() -> RunResult:
    return _corridor(slam={"mode": "odometry"})


def test_sf_maps_at_corrected_poses_under_noise(
    corridor_full: RunResult, corridor_odometry: RunResult
) -> None:
    r, dead = corridor_full.result, corridor_odometry.result
    assert r["status"] == "complete"
    assert r["map_accuracy"] >= 0.95
    assert r["map_accuracy"] > dead["map_accuracy"]
    assert r["ate_rmse_m"] < 0.25 * r["odometry_ate_rmse_m"]
    assert r["ate_rmse_m"] < 0.5 * dead["ate_rmse_m"]
    strategy = corridor_full.strategy
    assert isinstance(strategy, ShortestFrontierStrategy)
    assert strategy.wants_trail and strategy.graph is not None
    assert len(strategy.graph) == len(strategy.arrival_estimates())
    assert strategy.graph.n_loops > 0  # arrivals registered with earlier ones
    est = strategy.arrival_estimates()[-1]
    assert strategy.estimate().equals(est, 1e-12)
    assert strategy.n_moved_scans > 0


def test_sf_without_matching_is_dead_reckoning(corridor_odometry: RunResult) -> None:
    r = corridor_odometry.result
    assert r["ate_rmse_m"] == r["odometry_ate_rmse_m"]
    strategy = corridor_odometry.strategy
    assert isinstance(strategy, ShortestFrontierStrategy)
    assert strategy.graph is None and strategy.total is None and not strategy.wants_trail
    assert max(s["slam_time_s"] for s in corridor_odometry.steps) == 0.0


def test_patched_global_map_equals_a_rebuild(
    corridor_full: RunResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    strategy = corridor_full.strategy
    assert isinstance(strategy, ShortestFrontierStrategy)
    assert strategy.total is not None
    # Every scan sits in the map within the refresh tolerance of its arrival's estimate.
    est = np.array([[p.x(), p.y(), p.theta()] for p in strategy.arrival_estimates()])
    d = strategy.placed - est
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    assert np.abs(d[:, :2]).max() <= 1e-3 and np.abs(d[:, 2]).max() <= 1e-4
    # With no tolerance, every scan not exactly at its estimate is moved there; the map,
    # patched scan by scan over the whole run, is then the one made afresh at those poses.
    monkeypatch.setattr(pose_graph, "MOVED_M", 0.0)
    monkeypatch.setattr(pose_graph, "MOVED_RAD", 0.0)
    strategy.refresh()
    rebuilt = strategy.rebuilt_total()
    np.testing.assert_allclose(strategy.total, rebuilt, rtol=0.0, atol=1e-9)
    g = strategy.cfg.grid
    clamped = np.clip(rebuilt, g.l_min, g.l_max).astype(np.float32)
    np.testing.assert_allclose(strategy.map.logodds, clamped, rtol=0.0, atol=1e-6)


def test_sf_stays_exact_without_noise() -> None:
    r = _corridor(noise="off").result
    assert r["status"] == "complete"
    assert r["ate_rmse_m"] < 1e-4
    assert r["map_accuracy"] >= 0.99


def test_sf_with_slam_is_deterministic(corridor_full: RunResult) -> None:
    again = _corridor().result
    keys = ("status", "coverage", "map_accuracy", "ate_rmse_m", "n_measurements", "n_nodes")
    assert {k: again[k] for k in keys} == {k: corridor_full.result[k] for k in keys}
    assert again["travel_distance_m"] == corridor_full.result["travel_distance_m"]


def test_sf_closes_a_loop_its_prediction_misses_by_more_than_icps_basin() -> None:
    # The shared front end's match (FrontEnd.match) for SF's neighbours: back near its start
    # after a leg whose wheel odometry is 0.6 m and 0.05 rad off, with a wide covariance, ICP
    # from the prediction would start outside its basin; the correlative search of the first
    # scan's map finds the truth, and the graph follows it.
    wide = {"odom_sigma_xy_per_m": 0.2, "odom_sigma_theta_per_m": 0.02}
    cfg = parse_config({"world": "tiny", "planner": "sf", "slam": wide}).effective()
    cfg.grid.resolution_m = 0.1
    sf = ShortestFrontierStrategy(cfg)
    a, b = gtsam.Pose2(5.05, 0.95, 0.0), gtsam.Pose2(7.05, 0.95, 0.0)
    c = gtsam.Pose2(5.45, 1.05, 0.1)
    sf.arrive(_scan_at("tiny", a, cfg), None, 0.0)
    sf.arrive(_scan_at("tiny", b, cfg), a.between(b), 2.0)
    off = gtsam.Pose2(0.45, -0.4, 0.05)
    sf.arrive(_scan_at("tiny", c, cfg), b.between(c).compose(off), 1.6)
    assert sf.graph is not None and sf.graph.n_loops >= 1
    d = a.between(c).between(sf.graph.pose(2))
    assert math.hypot(d.x(), d.y()) < 0.05 and abs(d.theta()) < 0.01


def test_neighbours_of_an_earlier_pass_come_before_the_pass_the_robot_is_on() -> None:
    # Keys 0-2 pass the origin, 3-5 are 10 m away, 6-9 come back past it; arrival 10 is
    # there. Earlier pass first (nearest first), then this pass; never key 9 (its leg).
    sf = ShortestFrontierStrategy(_sf_config(slam={"mode": "full", "neighbour_matches": 4}))
    xs = [0.0, 0.5, 1.0, 10.0, 10.5, 11.0, 1.2, 0.9, 0.6, 0.3, 0.2]
    g = sf.graph
    assert g is not None
    g.add_prior(0, gtsam.Pose2(xs[0], 0.0, 0.0))
    for k in range(1, len(xs)):
        g.add_odometry(k - 1, k, gtsam.Pose2(xs[k] - xs[k - 1], 0.0, 0.0), 1.0)
    g.optimize()
    assert sf.neighbours(10) == [0, 1, 2, 8]
    sf.cfg.slam.neighbour_matches = 2
    assert sf.neighbours(10) == [0, 1]
    # With no earlier pass, the pass the robot is on, nearest first.
    assert sf.neighbours(2) == [0]
