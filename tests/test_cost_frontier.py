"""The ``cost`` planner (ROS explore_lite's frontier choice): grouping, the cost, the choice on
hand-made maps, blacklisting, and runs that must complete."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy import ndimage

from explore_slam.completion import frontier_mask
from explore_slam.config import PLANNERS, RunConfig, parse_config
from explore_slam.experiment import STRATEGIES, RunResult, run
from explore_slam.explorer import Observer, Step
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, GridFrame, OccupancyGrid
from explore_slam.strategies.base import GOAL, Arrival, Strategy
from explore_slam.strategies.cost_frontier import (
    REACHED_M,
    CostChoice,
    CostFrontierStrategy,
    frontier_cost,
    frontier_groups,
)
from explore_slam.strategies.shortest_frontier import ShortestFrontierStrategy

RES = 0.1


def _config(**kw: object) -> RunConfig:
    cfg = parse_config({"world": "tiny", "planner": "cost", "noise": "off", **kw}).effective()
    cfg.grid.resolution_m = RES
    return cfg


# ----------------------------------------------------------------------------- grouping


def _reference_groups(mask: np.ndarray, min_cells: int) -> list[tuple[tuple[int, int], int]]:
    """Plain statement of the documented grouping: 8-connected pieces (scipy's labelling),
    ordered by their first cell in row-major order, representative nearest the mean."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    out = []
    for j in range(1, n + 1):
        cells = [tuple(map(int, rc)) for rc in np.argwhere(labels == j)]  # row-major
        if len(cells) < min_cells:
            continue
        mr = sum(c[0] for c in cells) / len(cells)
        mc = sum(c[1] for c in cells) / len(cells)
        rep = min(cells, key=lambda c: (c[0] - mr) ** 2 + (c[1] - mc) ** 2)
        out.append((cells[0], rep, len(cells)))
    out.sort()
    return [(rep, size) for _, rep, size in out]


@pytest.mark.parametrize("seed", range(6))
def test_groups_match_the_reference_on_random_masks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random((30, 40)) < rng.uniform(0.05, 0.4)
    min_cells = int(rng.integers(1, 6))
    got = [(g.rep, g.size_cells) for g in frontier_groups(mask, min_cells)]
    assert got == _reference_groups(mask, min_cells)
    assert all(mask[rep] for rep, _ in got)


def test_no_frontier_no_group() -> None:
    assert frontier_groups(np.zeros((6, 6), dtype=bool)) == []


def test_cost_is_explore_lites_formula() -> None:
    assert frontier_cost(8.0, 28, 1e-3, 1.0) == pytest.approx(0.008 - 28.0)
    assert frontier_cost(0.5, 5, 10.0, 2.0) == pytest.approx(5.0 - 10.0)


# ----------------------------------------------------------------------------- choice


def _room() -> np.ndarray:
    """A hand-made tri-state map (0.1 m cells): a 10.5 m x 3 m room (rows 5-34, cols 5-109),
    open at its right end to unknown space (a frontier of 28 cells along col 109, 8 m from
    the robot) and, near the robot, through a notch in its bottom wall (5 cells on row 5)."""
    tri = np.full((40, 130), OCCUPIED, dtype=np.int8)
    tri[5:35, 5:110] = FREE
    tri[5:35, 110:] = UNKNOWN  # the far frontier
    tri[0:5, 20:27] = UNKNOWN  # the near notch
    return tri


ROBOT_RC = (15, 23)


def _strategy(tri: np.ndarray, **cost: float) -> CostFrontierStrategy:
    cfg = _config(cost=cost)
    s = CostFrontierStrategy(cfg)
    g = cfg.grid
    logodds = np.where(tri == FREE, g.l_min, np.where(tri == OCCUPIED, g.l_max, 0.0))
    s.map = OccupancyGrid(logodds.astype(np.float32), GridFrame(RES, (0.0, 0.0), tri.shape), g)
    x, y = s.map.frame.cell_to_xy(np.array([ROBOT_RC]))[0]
    s.pose = gtsam.Pose2(float(x), float(y), 0.0)
    return s


def _decide(s: CostFrontierStrategy) -> tuple[object, CostChoice]:
    d = s._decide(Arrival())
    assert d.kind == GOAL
    assert isinstance(s.last_choice, CostChoice)
    return d, s.last_choice


def _check_lowest(s: CostFrontierStrategy, d: object, choice: CostChoice) -> None:
    """The choice is the candidate of lowest cost, each cost is the formula on its own path
    length and size, and the decision's path is the chosen one's."""
    c = s.cfg.cost
    for cand in s.last_candidates:
        assert cand.path_m == pytest.approx(cand.cost_cells * RES)
        want = c.potential_scale * cand.path_m - c.gain_scale * cand.size_cells
        assert cand.cost == pytest.approx(want)
    assert choice.cost == min(cand.cost for cand in s.last_candidates)
    assert d.path_length_m == pytest.approx(choice.path_m)  # type: ignore[attr-defined]


def test_room_has_the_two_frontiers() -> None:
    tri = _room()
    s = _strategy(tri)
    _decide(s)
    # The planner's frontier cells are the completion check's plain ones.
    assert np.array_equal(
        s.last_frontier, frontier_mask(tri, s.cfg.frontier, s.map.frame.resolution)
    )
    assert sorted(f.size_cells for f in s.last_frontiers) == [5, 28]
    assert len(s.last_candidates) == 2
    near, far = sorted(s.last_candidates, key=lambda c: c.path_m)
    assert near.size_cells == 5 and far.size_cells == 28
    assert near.path_m < 1.5 and far.path_m > 7.0


def test_big_far_frontier_beats_small_near_one_at_default_scales() -> None:
    s = _strategy(_room())
    d, choice = _decide(s)
    _check_lowest(s, d, choice)
    assert choice.size_cells == 28  # 1e-3 per metre is nothing against 23 cells
    assert d.reason == "lowest frontier cost"
    # The baseline would have gone to the near one.
    assert min(s.last_candidates, key=lambda c: c.path_m).size_cells == 5


def test_near_small_frontier_wins_when_distance_weighs() -> None:
    s = _strategy(_room(), potential_scale=10.0)  # 10 per metre: 70 m of the way is 7
    d, choice = _decide(s)
    _check_lowest(s, d, choice)
    assert choice.size_cells == 5


def test_size_decides_again_when_gain_outweighs_distance() -> None:
    """At the same potential scale, a gain scale of 4 per cell makes the far frontier cheaper
    (10 * 8 m - 4 * 28 < 10 * 0.7 m - 4 * 5)."""
    s = _strategy(_room(), potential_scale=10.0, gain_scale=4.0)
    d, choice = _decide(s)
    _check_lowest(s, d, choice)
    assert choice.size_cells == 28


def test_without_gain_the_choice_is_the_nearest() -> None:
    s = _strategy(_room(), gain_scale=0.0)
    d, choice = _decide(s)
    _check_lowest(s, d, choice)
    assert choice.path_m == min(c.path_m for c in s.last_candidates)


@pytest.mark.parametrize("metres", [0.6, 6.0])
def test_small_frontiers_are_no_candidates(metres: float) -> None:
    # 6 cells at 0.1 m: the count decides, as long as 6 cells are no longer than the length.
    s = _strategy(_room(), min_frontier_cells=6, min_frontier_m=metres)
    _, choice = _decide(s)
    assert [f.size_cells for f in s.last_frontiers] == [28]
    assert choice.size_cells == 28


# ----------------------------------------------------------------------------- blacklist


def test_a_goal_without_progress_is_blacklisted_and_never_chosen_again() -> None:
    s = _strategy(_room())
    d, first = _decide(s)
    assert first.size_cells == 28
    # The leg drove a metre and was stopped short where the robot now stands (here: where it
    # set out); the next choice of the same frontier has no shorter path: blacklisted.
    s.judge_leg(gtsam.Pose2(-1.0, 0.0, 0.0), 1.0)
    assert s.blacklist == []  # judged by the next choice
    d2, second = _decide(s)
    assert [b.goal_xy for b in s.blacklist] == [d.goal_xy] == s.blacklisted_goals_xy
    assert s.retired == {"no progress to the goal: blacklisted": 1}
    assert second.size_cells == 5
    _check_lowest(s, d2, second)
    # Whatever the scales, the far frontier is no candidate any more.
    for scale in (1e-3, 0.0):
        s.cfg.cost.potential_scale = scale
        d3, third = _decide(s)
        assert third.size_cells == 5
        assert all(c.size_cells != 28 for c in s.last_candidates)
        assert s.dropped["near a blacklisted goal"] >= 1
        assert math.dist(d3.goal_xy, d.goal_xy) > s.cfg.sf.rescan_radius_m
    assert len(s.blacklist) == 1


def test_a_leg_stopped_short_with_progress_keeps_the_goal_until_progress_stops() -> None:
    s = _strategy(_room())
    d, first = _decide(s)
    assert first.size_cells == 28
    # Stopped short after 2 m toward the far frontier: the path from there is shorter.
    s.judge_leg(gtsam.Pose2(2.0, 0.0, 0.0), 2.0)
    s.pose = s.pose.compose(gtsam.Pose2(2.0, 0.0, 0.0))
    d2, again = _decide(s)
    assert s.blacklist == []
    assert again.size_cells == 28 and again.path_m < first.path_m - 1.5
    assert d2.goal_xy != d.goal_xy  # a new goal cell (the rescan rule), the same frontier
    # Stopped short again after a detour that brought it back where it set out from.
    s.judge_leg(gtsam.Pose2(), 1.0)
    _, third = _decide(s)
    assert [b.goal_xy for b in s.blacklist] == [d2.goal_xy]
    assert third.size_cells == 5


def test_a_reached_goal_is_not_blacklisted() -> None:
    s = _strategy(_room())
    d, _ = _decide(s)
    gx, gy = d.goal_xy
    # Dead reckoning to the goal up to rounding (the explorer steers onto it).
    s.judge_leg(s.pose.between(gtsam.Pose2(gx + 0.3 * REACHED_M, gy, 1.0)), 8.0)
    _decide(s)  # from the same place: the same frontier, no judgement
    assert s.blacklist == []


def test_a_leg_blocked_before_it_moved_leaves_the_goal_open() -> None:
    """Blocked at once (the way out of where the robot stands), the goal is not judged; a
    real attempt after it still is."""
    s = _strategy(_room())
    _, first = _decide(s)
    s.judge_leg(gtsam.Pose2(0.5 * s.cfg.cost.min_progress_m, 0.0, 0.0), 0.05)
    _, again = _decide(s)
    assert s.blacklist == [] and again.size_cells == first.size_cells
    s.judge_leg(gtsam.Pose2(-0.5, 0.0, 0.0), 0.5)
    _, third = _decide(s)
    assert len(s.blacklist) == 1 and third.size_cells == 5


def test_another_frontier_chosen_after_a_failed_leg_leaves_the_goal() -> None:
    """explore_lite resets its progress when the goal changes: the goal is left, not
    blacklisted."""
    s = _strategy(_room())
    _decide(s)
    s.judge_leg(gtsam.Pose2(-1.0, 0.0, 0.0), 1.0)
    s.cfg.cost.potential_scale = 10.0  # the near frontier is cheaper now
    _, other = _decide(s)
    assert other.size_cells == 5 and s.blacklist == []


def test_a_completion_check_goal_is_not_judged() -> None:
    """Only goals of the own search are judged: after a decision without one, nothing is."""
    s = _strategy(_room())
    s._chosen = None
    s.judge_leg(gtsam.Pose2(-1.0, 0.0, 0.0), 1.0)
    _decide(s)
    assert s.blacklist == []


# ----------------------------------------------------------------------------- runs


class _CheckSteps(Observer):
    """At every goal of the own search: the lowest-cost candidate, its rep not near a
    blacklisted one, its goal not at a blacklisted goal."""

    def __init__(self) -> None:
        self.checked = 0

    def on_step(self, step: Step, strategy: Strategy) -> None:
        assert isinstance(strategy, CostFrontierStrategy)
        choice = strategy.last_choice
        d = step.decision
        if d.kind != GOAL or not isinstance(choice, CostChoice):
            return
        assert choice.cost == min(c.cost for c in strategy.last_candidates)
        r0, c0 = strategy.last_offset
        rep = strategy.map.frame.cell_to_xy(np.array([[choice.rep[0] + r0, choice.rep[1] + c0]]))
        for b in strategy.blacklist:
            assert math.dist(rep[0], b.rep_xy) > strategy.cfg.cost.blacklist_radius_m
            assert d.goal_xy is not None
            assert math.dist(d.goal_xy, b.goal_xy) > 0.5 * strategy.cfg.sf.rescan_radius_m
        self.checked += 1


def _run(world: str, start: int, noise: str = "off") -> tuple[RunResult, _CheckSteps]:
    check = _CheckSteps()
    cfg = parse_config({"world": world, "start": start, "planner": "cost", "noise": noise})
    return run(cfg, [check]), check


@pytest.mark.parametrize(("world", "start"), [("tiny", 1), ("corridor", 1)])
def test_cost_completes(world: str, start: int) -> None:
    res, check = _run(world, start)
    r = res.result
    assert r["planner"] == "cost"
    assert r["status"] == "complete", r["reason"]
    assert r["coverage"] >= 0.99
    assert r["remaining_frontier_cells"] == 0
    assert r["contacts"] == 0
    assert check.checked >= 3
    assert any(s["reason"] == "lowest frontier cost" for s in res.steps)


def test_cost_is_registered_and_shares_the_baseline() -> None:
    assert "cost" in PLANNERS
    s = STRATEGIES["cost"](_config())
    assert isinstance(s, CostFrontierStrategy) and isinstance(s, ShortestFrontierStrategy)
    assert s.name == "cost"


def test_cost_under_odometry_only_slam_completes() -> None:
    cfg = parse_config(
        {
            "world": "tiny",
            "start": 2,
            "planner": "cost",
            "noise": "off",
            "slam": {"mode": "odometry"},
        }
    )
    r = run(cfg).result
    assert r["status"] == "complete" and r["coverage"] >= 0.99 and r["contacts"] == 0
