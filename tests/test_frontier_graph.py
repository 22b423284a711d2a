"""The frontier-graph BFS (planner ``bfs``): its tours, its search order and whole runs.

Tours are checked on hand-made stop sets whose shortest tour is known, and the exact
solver against brute force over seeded random sets. The search order is checked on every
decision of seeded runs, recorded while they go. ``bfs.order = nearest``: a move down goes
to the family of the unvisited node nearest to the robot, of all in the graph.
``levels``: to a member of the family being visited while one is left (children of one node
one after another), only to a child of a node whose own family is done (so a node's
children all come before its grandchildren). In both, to the first stop of the tour planned
at that step, at the member's frontier cell nearest the robot (``bfs.goal``).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from explore_slam.config import parse_config
from explore_slam.experiment import RunResult, run
from explore_slam.explorer import Observer, Step
from explore_slam.strategies.base import DONE, DOWN, VIA, Decision, Strategy
from explore_slam.strategies.frontier_graph import (
    EXACT_TSP_MAX,
    FrontierGraphStrategy,
    shortest_tour,
    tour_length,
)
from explore_slam.tree import FrontierTree, NodeState


def _dist(points: list[tuple[float, float]] | np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    return np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))


def _brute(dist: np.ndarray, closed: bool) -> float:
    n = dist.shape[0]
    return min(tour_length(dist, list(p), closed) for p in itertools.permutations(range(1, n)))


# ------------------------------------------------------------------ tours
def test_stops_on_a_line_are_taken_in_order_from_the_near_end() -> None:
    # Start at 0; stops at 1, 2, 5 and -1 (shuffled): the shortest open tour goes to -1
    # first (1 back) and then out to 5 (6), 7 in all; going out first would cost 5 + 6.
    xs = [0.0, 5.0, -1.0, 2.0, 1.0]
    dist = _dist([(x, 0.0) for x in xs])
    order = shortest_tour(dist)
    assert [xs[k] for k in order] == [-1.0, 1.0, 2.0, 5.0]
    assert tour_length(dist, order) == pytest.approx(7.0)


def test_closed_tour_of_a_square_goes_round_it() -> None:
    # The current node at a corner of a unit square, its children at the other three: the
    # closed tour goes round (length 4), never across a diagonal.
    pts = [(0, 0), (1, 1), (1, 0), (0, 1)]
    dist = _dist(pts)
    order = shortest_tour(dist, closed=True)
    assert tour_length(dist, order, closed=True) == pytest.approx(4.0)
    assert order in ([2, 1, 3], [3, 1, 2])


def test_open_tour_ends_at_the_far_stop() -> None:
    # Two children close to the robot on one side, one far on the other: visit the near
    # pair first only if the far one is then reached cheaply; here the far one lies
    # beyond the pair, so the order is near, nearer-to-far, far.
    pts = [(0, 0), (10, 0), (1, 1), (1, -1)]
    dist = _dist(pts)
    order = shortest_tour(dist)
    assert order[-1] == 1
    assert tour_length(dist, order) == pytest.approx(math.sqrt(2) + 2 + math.hypot(9, 1))


def test_walls_count_not_the_straight_line() -> None:
    # Distances are path lengths: child 1 is near in a straight line but behind a wall.
    dist = np.array(
        [
            [0.0, 9.0, 2.0, 3.0],
            [9.0, 0.0, 8.0, 1.0],
            [2.0, 8.0, 0.0, 2.0],
            [3.0, 1.0, 2.0, 0.0],
        ]
    )
    assert shortest_tour(dist) == [2, 3, 1]


@pytest.mark.parametrize("closed", [False, True])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7])
def test_exact_tour_matches_brute_force(n: int, closed: bool) -> None:
    rng = np.random.default_rng(n)
    for _ in range(8):
        dist = _dist(rng.uniform(0, 10, size=(n + 1, 2)))
        # Path lengths are not symmetric once one-way clearance differs: perturb.
        dist = dist + rng.uniform(0, 1, size=dist.shape) * (1 - np.eye(n + 1))
        order = shortest_tour(dist, closed)
        assert sorted(order) == list(range(1, n + 1))
        assert tour_length(dist, order, closed) == pytest.approx(_brute(dist, closed))


def test_beyond_the_exact_limit_a_circle_is_still_taken_in_order() -> None:
    # Many stops on a circle, the start on it too: the shortest closed tour goes round.
    n = EXACT_TSP_MAX + 6
    angles = np.linspace(0, 2 * np.pi, n + 1, endpoint=False)
    pts = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    perm = np.random.default_rng(0).permutation(np.arange(1, n + 1))
    shuffled = np.vstack([pts[:1], pts[perm]])
    dist = _dist(shuffled)
    order = shortest_tour(dist, closed=True)
    assert sorted(order) == list(range(1, n + 1))
    optimum = (n + 1) * 2 * math.sin(math.pi / (n + 1))
    assert tour_length(dist, order, closed=True) == pytest.approx(optimum)


def test_tour_rejects_a_matrix_that_is_not_square() -> None:
    with pytest.raises(ValueError, match="square"):
        shortest_tour(np.zeros((2, 3)))


# ------------------------------------------------------------ search order
@dataclass
class Snapshot:
    """What the graph looked like right after one decision."""

    step: int
    node: int
    kind: str
    target: int | None
    reason: str
    target_parent: int | None
    target_state: NodeState | None
    eligible: bool
    """The target's parent's own family was done (its parent had no unvisited child)."""
    unvisited: dict[int, list[int]]
    """Unvisited children of every node that has some."""
    n_unvisited_other: int
    """Unvisited nodes besides the target."""
    visited: frozenset[int]
    to_near_end_m: float = math.nan
    """A move down planned to a member: how far its goal lies from the member's frontier
    cell nearest the robot."""
    to_representative_m: float = math.nan
    """The same from the member's representative point."""


def _goal_offsets(strategy: FrontierGraphStrategy, d: Decision) -> tuple[float, float]:
    """How far a planned move down ends from its target's frontier cell nearest the robot
    (of those farther from it than the goal tolerance, if any) and from its representative
    (NaN for any other move)."""
    if d.kind != DOWN or d.reason != "planned" or d.target is None or d.goal_xy is None:
        return math.nan, math.nan
    node = strategy.tree.nodes[d.target]
    assert node.parent is not None and node.edge_minus is not None
    assert node.frontier_xy is not None
    parent = strategy.node_estimate(node.parent)
    m = parent.matrix()
    cells = node.frontier_xy @ m[:2, :2].T + m[:2, 2]
    goal = np.asarray(d.goal_xy)
    here = np.array([d.departure.x(), d.departure.y()])
    # Of the cells the planner would not reach where the robot stands, if any.
    d_here = np.hypot(*(cells - here).T)
    far = d_here > strategy.cfg.navigation.goal_tolerance_m
    near_end = cells[far][np.argmin(d_here[far])] if far.any() else cells[np.argmin(d_here)]
    rep = np.asarray(parent.transformFrom(node.edge_minus.pose.translation()))
    return float(np.hypot(*(goal - near_end))), float(np.hypot(*(goal - rep)))


def _family_done(tree: FrontierTree, node: int) -> bool:
    """Whether every sibling of ``node`` is visited or retired (the root has none)."""
    parent = tree.nodes[node].parent
    return parent is None or all(
        tree.nodes[c].state is not NodeState.UNVISITED for c in tree.nodes[parent].children
    )


class Recorder(Observer):
    """Snapshots the frontier graph at every decision."""

    def __init__(self) -> None:
        self.snaps: list[Snapshot] = []

    def on_step(self, step: Step, strategy: Strategy) -> None:
        assert isinstance(strategy, FrontierGraphStrategy)
        tree = strategy.tree
        tree.check_tree()
        d = step.decision
        assert step.arrival.node is not None
        parent = tree.nodes[d.target].parent if d.target is not None else None
        unvisited = {
            n.id: [c.id for c in tree.unvisited_children(n.id)]
            for n in tree
            if tree.unvisited_children(n.id)
        }
        self.snaps.append(
            Snapshot(
                step=step.step,
                node=step.arrival.node,
                kind=d.kind,
                target=d.target,
                reason=d.reason,
                target_parent=parent,
                target_state=tree.nodes[d.target].state if d.target is not None else None,
                eligible=parent is not None and _family_done(tree, parent),
                unvisited=unvisited,
                n_unvisited_other=sum(
                    1 for n in tree if n.state is NodeState.UNVISITED and n.id != d.target
                ),
                visited=frozenset(n.id for n in tree if n.visited),
            )
        )
        self.snaps[-1].to_near_end_m, self.snaps[-1].to_representative_m = _goal_offsets(
            strategy, d
        )


@functools.cache
def _bfs(
    world: str, start: int, noise: str = "off", order: str = "nearest", goal: str = "nearest"
) -> tuple[RunResult, Recorder]:
    rec = Recorder()
    cfg = parse_config(
        {
            "world": world,
            "start": start,
            "planner": "bfs",
            "noise": noise,
            "seed": 0,
            "bfs": {"order": order, "goal": goal},
        }
    )
    return run(cfg, observers=[rec]), rec


ORDER_CASES = [("tiny", 1, "off"), ("tiny", 3, "default"), ("corridor", 1, "off")]


@pytest.mark.parametrize(("world", "start", "noise"), ORDER_CASES)
def test_the_family_of_the_nearest_unvisited_node_comes_next(
    world: str, start: int, noise: str
) -> None:
    """``bfs.order = nearest``: at every move down, the family chosen is that of the
    unvisited node nearest to the robot, among every unvisited node of the graph."""
    res, rec = _bfs(world, start, noise)
    strategy = res.strategy
    assert isinstance(strategy, FrontierGraphStrategy)
    by_step = {t.step: t for t in strategy.tours}
    downs = [s for s in rec.snaps if s.kind == DOWN and s.reason != "completion check"]
    assert downs
    n_left_family = 0
    for i, snap in enumerate(downs):
        prev = downs[i - 1] if i else None
        tour = by_step[snap.step]
        everyone = {c for kids in snap.unvisited.values() for c in kids} | {snap.target}
        assert set(tour.costs) == everyone, snap.step
        nearest = min(tour.costs, key=lambda k: (tour.costs[k], k))
        assert tour.family == snap.target_parent
        assert nearest in tour.candidates and tour.members[0] == snap.target
        if prev is not None and prev.target_parent != snap.target_parent:
            n_left_family += bool(snap.unvisited.get(prev.target_parent))
    if world == "corridor":
        # The search starts afresh at each arrival: a nearer family is taken up before the
        # last one is done (what ``levels`` never does).
        assert n_left_family > 0


@pytest.mark.parametrize(("world", "start", "noise"), ORDER_CASES)
def test_children_of_a_node_come_before_its_grandchildren(
    world: str, start: int, noise: str
) -> None:
    res, rec = _bfs(world, start, noise, order="levels")
    strategy = res.strategy
    assert isinstance(strategy, FrontierGraphStrategy)
    downs = [s for s in rec.snaps if s.kind == DOWN]
    assert downs
    for snap in downs:
        assert snap.target_state is NodeState.UNVISITED, snap
        if snap.reason == "completion check":
            # The graph was exhausted: the check's frontier is the only unvisited node.
            assert snap.n_unvisited_other == 0, snap
            continue
        # Down only to a child of a node whose own siblings are all visited or retired.
        assert snap.eligible, snap
    # Over the whole run: when a node's first grandchild was visited, every child it had
    # then was visited or retired (a node's family is done before the next generation).
    first_visit = {}
    for snap in rec.snaps:
        for k in snap.visited:
            first_visit.setdefault(k, snap.step)
    tree = strategy.tree
    for n in tree:
        if n.parent is None or n.parent not in first_visit or not n.visited:
            continue
        gp = tree.nodes[n.parent].parent
        if gp is None:
            continue
        when = first_visit[n.id]
        before = rec.snaps[when - 1]  # the decision that sent the robot there
        left = before.unvisited.get(gp, [])
        assert left == [], (n.id, gp, left)


@pytest.mark.parametrize(("world", "start", "noise"), ORDER_CASES)
def test_a_family_is_visited_one_member_after_another(world: str, start: int, noise: str) -> None:
    _, rec = _bfs(world, start, noise, order="levels")
    downs = [s for s in rec.snaps if s.kind == DOWN and s.reason != "completion check"]
    for prev, snap in itertools.pairwise(downs):
        q = prev.target_parent
        if snap.target_parent == q:
            continue
        # The robot left the family of ``q`` only when none of it was left (or a new member
        # of ``q``'s own family came first).
        left = snap.unvisited.get(q, []) if q is not None else []
        q_parent_open = any(q in kids for kids in snap.unvisited.values())
        assert left == [] or not snap.eligible or q_parent_open, (prev.step, snap.step, left)


@pytest.mark.parametrize("order", ["nearest", "levels"])
@pytest.mark.parametrize(("world", "start", "noise"), ORDER_CASES)
def test_the_robot_goes_to_the_first_stop_of_the_shortest_tour(
    world: str, start: int, noise: str, order: str
) -> None:
    res, rec = _bfs(world, start, noise, order)
    strategy = res.strategy
    assert isinstance(strategy, FrontierGraphStrategy)
    by_step = {t.step: t for t in strategy.tours}
    downs = [s for s in rec.snaps if s.kind == DOWN and s.reason != "completion check"]
    assert downs and all(s.step in by_step for s in downs)
    n_exact = 0
    for snap in downs:
        tour = by_step[snap.step]
        assert tour.members[0] == snap.target and tour.family == snap.target_parent
        assert sorted(tour.members) == sorted(tour.candidates)
        # Every member of the family is in the tour.
        assert set(tour.candidates) <= set(snap.unvisited.get(tour.family, [])) | {snap.target}
        order = [tour.candidates.index(m) + 1 for m in tour.members]
        if len(order) <= 6:
            assert tour_length(tour.dist, order) == pytest.approx(_brute(tour.dist, False))
            n_exact += len(order) > 1
    if world == "corridor":
        assert n_exact > 0, "no family with two or more members: the tour was never tested"


@pytest.mark.parametrize("goal", ["nearest", "representative"])
def test_a_member_is_seen_from_where_its_frontier_begins(goal: str) -> None:
    """``bfs.goal = nearest``: the robot goes to the member's frontier cell nearest to it
    (to a reachable cell within the goal tolerance of it: the planner's goal stage);
    ``representative``: to the segment's representative point, farther along a long
    segment."""
    res, rec = _bfs("corridor", 1, "off", "nearest", goal)
    planned = [s for s in rec.snaps if not math.isnan(s.to_near_end_m)]
    assert len(planned) > 20
    near = np.array([s.to_near_end_m for s in planned])
    rep = np.array([s.to_representative_m for s in planned])
    tol = res.config.navigation.goal_tolerance_m
    chosen, other = (near, rep) if goal == "nearest" else (rep, near)
    # Within half the tolerance, but where the planner's goal stages fell back (no cell
    # within the tolerance of the target reachable: another cell of the segment).
    assert np.mean(chosen <= tol / 2) >= 0.75
    # The two targets differ on this world: the other one is mostly farther.
    assert np.median(other) > 2 * np.median(chosen)


def test_a_member_is_not_seen_again_from_where_the_robot_stands() -> None:
    """A member whose frontier begins within the goal tolerance of the robot is seen from
    its nearest cell beyond it: the planner would reach the cell within it where the robot
    stands, and the scan taken there left it frontier. With a 4 m sensor on this plan, such
    a goal would make a node of the same place, scanned again, hundreds of times over."""
    plan = Path(__file__).parent / "data" / "houseexpo" / "he_3f422818.yaml"
    cfg = parse_config(
        {
            "world": str(plan),
            "planner": "bfs",
            "seed": 1,
            "sensor": {"max_range_m": 4.0},
            "explorer": {"max_steps": 150},
        }
    )
    res = run(cfg)
    assert res.result["status"] == "complete", res.result["reason"]
    moves = np.array([s.distance_m for s in res.outcome.steps[:-1]])
    assert not np.any((moves[:-1] < 0.05) & (moves[1:] < 0.05)), "two stops without a move"


@pytest.mark.parametrize(("world", "start", "noise"), ORDER_CASES)
def test_moves_between_nodes_and_the_end(world: str, start: int, noise: str) -> None:
    res, rec = _bfs(world, start, noise)
    strategy = res.strategy
    for snap in rec.snaps:
        if snap.kind == VIA:
            # Towards a family elsewhere, through a node already visited.
            assert snap.target in snap.visited, snap
    assert rec.snaps[-1].kind == DONE
    assert isinstance(strategy, FrontierGraphStrategy)
    assert not any(n.state is NodeState.UNVISITED for n in strategy.tree)
    assert res.result["status"] == "complete"


# -------------------------------------------------------------- whole runs
MIN_COVERAGE = 0.99


@pytest.mark.parametrize(
    ("world", "start"), [("tiny", 1), ("tiny", 2), ("tiny", 3), ("corridor", 1)]
)
def test_bfs_explores_to_the_end(world: str, start: int) -> None:
    res, _ = _bfs(world, start)
    r = res.result
    assert r["planner"] == "bfs"
    assert r["status"] == "complete", r["reason"]
    assert r["remaining_frontier_cells"] == 0
    assert r["coverage"] >= MIN_COVERAGE, r["coverage"]
    assert r["contacts"] == 0
    assert r["n_nodes"] >= r["n_measurements"] > 1
    assert "node_states" in r and r["node_states"]["unvisited"] == 0
