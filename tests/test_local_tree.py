"""Behaviour of the paper's DFS (planner ``dfs``, Sec. 4.1) on small worlds.

Every decision is recorded while the run goes (the tree changes as it runs) and checked
against the strategy's tree: a move down goes to the nearest unvisited child by Edge-
distance, a move up to the parent and only while an ancestor still has an unvisited child,
never to a sibling; a move via a visited node follows an actual edge (Edge+) towards an
unvisited node elsewhere; retired nodes are never visited; children are only registered at
the node where the robot stands, except those the completion check registers when the tree
is exhausted; the tree stays a tree; the run ends only when no unvisited node is left.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np
import pytest

from explore_slam.config import GridConfig, parse_config
from explore_slam.experiment import RunResult, run
from explore_slam.explorer import Explorer, Observer, Step
from explore_slam.frontier import frontier_cells
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.sim.lidar import Lidar, Scan
from explore_slam.strategies.base import DONE, DOWN, UP, VIA, Strategy, assemble, overlay
from explore_slam.strategies.local_tree import (
    LocalTreeStrategy,
    _grown,
    _rest_of,
    _visible_fraction,
)
from explore_slam.tree import NodeState, PredictedEdge
from explore_slam.world import World

MIN_COVERAGE = 0.99


@dataclass
class Snapshot:
    """What the tree looked like right after one decision."""

    step: int
    node: int
    parent: int | None
    kind: str
    target: int | None
    unvisited: list[tuple[float, int]]
    """(Edge- distance, id) of the node's unvisited children, after the decision."""
    target_state: NodeState | None
    new_nodes: dict[int, int | None]
    """Nodes created since the previous decision, with their parents."""
    reason: str = ""
    pending_above: bool = False
    """An ancestor of the node had an unvisited child, after the decision."""
    unvisited_elsewhere: bool = False
    """Some node of the tree was unvisited before this decision's completion check."""
    edges_plus: frozenset[tuple[int, int]] = frozenset()
    above: list[tuple[int, list[tuple[float, int]]]] = field(default_factory=list)
    """Each ancestor of the node, nearest first, with its unvisited children as
    ``unvisited``, after the decision."""


class Recorder(Observer):
    """Snapshots the tree at every decision and checks that it is a tree."""

    def __init__(self) -> None:
        self.snaps: list[Snapshot] = []
        self._known: set[int] = set()

    def on_step(self, step: Step, strategy: Strategy) -> None:
        assert isinstance(strategy, LocalTreeStrategy)
        tree = strategy.tree
        tree.check_tree()
        node = step.arrival.node
        assert node is not None
        d = step.decision
        unvisited = []
        for c in tree.unvisited_children(node):
            assert c.edge_minus is not None
            unvisited.append((c.edge_minus.distance_m, c.id))
        new = {k: tree.nodes[k].parent for k in tree.nodes if k not in self._known}
        self._known.update(new)
        self.snaps.append(
            Snapshot(
                step=step.step,
                node=node,
                parent=tree.nodes[node].parent,
                kind=d.kind,
                target=d.target,
                unvisited=sorted(unvisited),
                target_state=tree.nodes[d.target].state if d.target is not None else None,
                new_nodes=new,
                reason=d.reason,
                pending_above=any(tree.unvisited_children(a) for a in tree.ancestors(node)),
                unvisited_elsewhere=any(
                    n.state is NodeState.UNVISITED for n in tree if n.id not in new
                ),
                edges_plus=frozenset(tree.edges_plus()),
                above=[
                    (a, sorted((c.edge_minus.distance_m, c.id) for c in tree.unvisited_children(a)))  # type: ignore[union-attr]
                    for a in tree.ancestors(node)
                ],
            )
        )


def _run(config: dict, world: World | None = None) -> tuple[RunResult, Recorder]:
    rec = Recorder()
    res = run(parse_config({"planner": "dfs", **config}), observers=[rec], world=world)
    return res, rec


@functools.cache
def _tiny(
    start: int, noise: str = "off", seed: int = 0, returns: str = "direct"
) -> tuple[RunResult, Recorder]:
    explorer = {"returns": returns}
    return _run(
        {"world": "tiny", "start": start, "noise": noise, "seed": seed, "explorer": explorer}
    )


def _check_dfs(res: RunResult, rec: Recorder) -> None:
    """The DFS invariants over the recorded decisions and the final tree."""
    strategy = res.strategy
    assert isinstance(strategy, LocalTreeStrategy)
    tree = strategy.tree
    tree.check_tree()
    assert res.result["n_nodes"] == len(tree)
    assert len(rec.snaps) == len(res.steps)
    for snap, row in zip(rec.snaps, res.steps, strict=True):
        # The step log says the same as the recorder.
        assert row["node"] == snap.node and row["decision"] == snap.kind
        assert row["target"] == ("" if snap.target is None else snap.target)
        by_check = snap.reason == "completion check"
        # Children are registered only at the node where the robot stands, but for the one
        # the completion check registers at the visited node nearest to its frontier.
        for k, parent in snap.new_nodes.items():
            here = (k == 1 and parent is None) or parent == snap.node
            assert here or (by_check and k == snap.target), (snap.step, k, parent)
        if snap.reason == "direct":
            # A direct return: where the walk up the tree, node by node, would lead. No
            # ancestor nearer than where it goes has an unvisited child left.
            assert snap.unvisited == [], snap
            ancestors = [a for a, _ in snap.above]
            if snap.kind == DOWN:
                assert snap.target is not None
                a = tree.nodes[snap.target].parent
                assert a in ancestors, snap
                k = ancestors.index(a)
                assert all(not kids for _, kids in snap.above[:k]), snap
                # The nearest unvisited child of that ancestor by Edge- distance.
                assert snap.above[k][1] and snap.above[k][1][0][1] == snap.target, snap
            else:
                assert snap.kind == UP and snap.target in ancestors, snap
                k = ancestors.index(snap.target)
                assert all(not kids for _, kids in snap.above[:k]), snap
                assert snap.pending_above, snap
        elif snap.kind == DOWN and by_check:
            # The tree was exhausted: the check's frontier, registered at this step.
            assert snap.target in snap.new_nodes and not snap.unvisited_elsewhere, snap
        elif snap.kind == DOWN:
            assert snap.target is not None
            assert tree.nodes[snap.target].parent == snap.node, "down to a non-child"
            assert snap.target_state is NodeState.UNVISITED
            # The nearest unvisited child by Edge- distance (ties to the smaller id).
            assert snap.unvisited and snap.unvisited[0][1] == snap.target, snap
            assert math.isfinite(snap.unvisited[0][0])
        elif snap.kind == UP:
            # Up only when no unvisited child is left, and only to the parent.
            assert snap.unvisited == [], snap
            assert snap.parent is not None and snap.target == snap.parent
            assert snap.pending_above, snap
        elif snap.kind == VIA:
            # Towards an unvisited node elsewhere, along an edge travelled before.
            assert snap.unvisited == [] and not snap.pending_above, snap
            assert snap.target is not None
            assert (min(snap.node, snap.target), max(snap.node, snap.target)) in snap.edges_plus
        else:
            assert snap.kind == DONE
            assert snap is rec.snaps[-1]
            assert snap.unvisited == [] and not snap.pending_above
    # Down and up moves go to the current node's child or parent: never between siblings.
    moves = [
        (s.node, s.target)
        for s in rec.snaps
        if s.kind in (DOWN, UP) and s.reason not in ("completion check", "direct")
    ]
    for a, b in moves:
        assert tree.nodes[b].parent == a or tree.nodes[a].parent == b, (a, b)
    # Consecutive arrivals agree with the decisions that led to them; a leg back (up, or
    # via a visited node) that stopped short leaves the robot at the node it left.
    for prev, snap, row in zip(rec.snaps, rec.snaps[1:], res.steps, strict=False):
        if prev.kind in (UP, VIA) and (row["blocked"] or row["contact"]):
            assert snap.node == prev.node
        else:
            assert snap.node == prev.target
    # Retired nodes are never visited; every visited node was arrived at.
    arrived = {row["node"] for row in res.steps}
    for n in tree:
        if n.state is NodeState.RETIRED:
            assert n.id not in arrived
            assert n.retired_reason
        elif n.state is NodeState.VISITED:
            assert n.id in arrived
    if res.status == "complete":
        assert not tree.any_unvisited()
        assert arrived == {n.id for n in tree if n.state is NodeState.VISITED}


@pytest.mark.parametrize("start", [1, 2, 3])
def test_dfs_on_tiny_noise_off(start: int) -> None:
    """Node by node (``explorer.returns: hops``) the robot goes down at least once and climbs
    back to the root; with direct returns it ends where the last frontier was."""
    res, rec = _tiny(start, returns="hops")
    _check_dfs(res, rec)
    assert res.status == "complete"
    assert res.result["coverage"] >= MIN_COVERAGE
    assert res.result["map_accuracy"] >= 0.99
    kinds = [s.kind for s in rec.snaps]
    assert DOWN in kinds and UP in kinds and kinds[-1] == DONE
    assert rec.snaps[-1].node == 1
    assert all(s.reason != "direct" for s in rec.snaps)
    res_d, rec_d = _tiny(start)
    _check_dfs(res_d, rec_d)
    assert res_d.status == "complete"
    assert res_d.result["coverage"] >= MIN_COVERAGE
    assert res_d.result["travel_distance_m"] <= res.result["travel_distance_m"] + 1e-9


def test_direct_returns_drive_less_than_node_by_node() -> None:
    """Corridor start 1, exact odometry: the same search, driven directly, is shorter; the
    robot does not climb back to the root at the end, and every direct decision keeps to
    the order the walk up the tree gives (checked in ``_check_dfs``)."""
    out = {}
    for returns in ("hops", "direct"):
        res, rec = _run(
            {"world": "corridor", "start": 1, "noise": "off", "explorer": {"returns": returns}}
        )
        _check_dfs(res, rec)
        assert res.status == "complete" and res.result["coverage"] >= MIN_COVERAGE
        assert res.result["contacts"] == 0
        out[returns] = (res.result["travel_distance_m"], rec)
    (hops, _), (direct, rec) = out["hops"], out["direct"]
    assert any(s.reason == "direct" for s in rec.snaps)
    assert direct < 0.85 * hops, (direct, hops)


def test_branch_returns_stop_where_the_search_branches() -> None:
    """``explorer.returns: branch``: a direct drive up to an ancestor, never down to a child
    of another node; the robot then stands there (a revisit) before it goes down."""
    res, rec = _run(
        {"world": "corridor", "start": 1, "noise": "off", "explorer": {"returns": "branch"}}
    )
    _check_dfs(res, rec)
    assert res.status == "complete" and res.result["coverage"] >= MIN_COVERAGE
    direct = [i for i, s in enumerate(rec.snaps) if s.reason == "direct"]
    assert direct and all(rec.snaps[i].kind == UP for i in direct)
    for i in direct:
        nxt = rec.snaps[i + 1]
        assert nxt.node == rec.snaps[i].target and res.steps[i + 1]["arrival"] == "revisit"


@pytest.mark.parametrize("seed", [0, 1])
def test_dfs_invariants_hold_under_noise(seed: int) -> None:
    res, rec = _tiny(2, noise="default", seed=seed)
    _check_dfs(res, rec)
    assert res.status == "complete"
    assert res.result["coverage"] >= MIN_COVERAGE


@pytest.mark.parametrize("slam", [{"mode": "odometry"}, {"enabled": False}])
def test_dfs_without_matching_is_dead_reckoning(slam: dict[str, object]) -> None:
    """``slam.mode: odometry`` (or ``slam.enabled: false``): no scan matching at all."""
    res, rec = _run({"world": "tiny", "start": 2, "noise": "default", "slam": slam})
    _check_dfs(res, rec)
    r = res.result
    assert r["n_loop_closures"] == 0
    assert r["ate_rmse_m"] == pytest.approx(r["odometry_ate_rmse_m"], abs=1e-9)
    strategy = res.strategy
    assert isinstance(strategy, LocalTreeStrategy)
    assert strategy.graph.n_loops == 0 and not strategy.wants_trail


def test_paper_cross_check_mode_completes_tiny() -> None:
    res, rec = _run(
        {"world": "tiny", "start": 1, "noise": "off", "frontier": {"cross_check": "paper"}}
    )
    _check_dfs(res, rec)
    assert res.status == "complete"
    assert res.result["coverage"] >= MIN_COVERAGE


def test_room_whose_door_is_seen_at_a_slant() -> None:
    """The issue's case: corridor start 2 left two rooms behind doors seen only at a slant."""
    res, rec = _run({"world": "corridor", "start": 2, "noise": "off"})
    _check_dfs(res, rec)
    assert res.status == "complete"
    assert res.result["coverage"] >= MIN_COVERAGE


def _room_world(door_x0: float) -> World:
    """13 x 6 m: a corridor 2 m wide along the bottom, a room above it, a 1 m door."""
    res = 0.1
    occ = np.ones((60, 130), dtype=bool)

    def free(x0: float, x1: float, y0: float, y1: float) -> None:
        occ[round(y0 / res) : round(y1 / res), round(x0 / res) : round(x1 / res)] = False

    free(0.2, 12.8, 0.2, 2.2)
    free(4.0, 8.0, 2.4, 5.8)
    free(door_x0, door_x0 + 1.0, 2.2, 2.4)
    return World("room", occ, res, (0.0, 0.0), [(1.0, 1.2, 0.0), (11.5, 1.2, math.pi)])


@pytest.mark.parametrize("door_x0", [4.0, 7.0])
@pytest.mark.parametrize("start", [0, 1])
def test_hand_made_room_is_explored(door_x0: float, start: int) -> None:
    world = _room_world(door_x0)
    res, rec = _run(
        {"noise": "off", "start": None, "start_pose": list(world.starts[start])}, world=world
    )
    _check_dfs(res, rec)
    assert res.status == "complete"
    assert res.result["coverage"] >= MIN_COVERAGE
    # The room's free cells (behind the door) are in the final map.
    room = np.zeros(world.occupied.shape, dtype=bool)
    room[25:57, 41:79] = True
    assert (res.map_tristate[room] != -1).mean() >= 0.98


# ------------------------------------------------------------------ view prediction
def test_visible_fraction_known_answers() -> None:
    occ = np.zeros((21, 21), dtype=bool)
    eye = (10, 10)
    cells = np.array([[10, 18], [10, 2], [18, 10], [2, 10]])
    assert _visible_fraction(occ, eye, cells, 20.0) == 1.0
    occ[:, 14] = True  # a wall between the eye and the first cell only
    assert _visible_fraction(occ, eye, cells, 20.0) == pytest.approx(0.75)
    # Out of reach counts as not seen; so do cells outside the grid.
    assert _visible_fraction(occ, eye, cells, 7.9) == 0.0
    assert _visible_fraction(occ, eye, np.array([[10, 30]]), 50.0) == 0.0
    # A cell right beside the wall (a frontier cell touching it) is still seen.
    assert _visible_fraction(occ, eye, np.array([[10, 13]]), 20.0) == 1.0
    assert _visible_fraction(occ, eye, np.zeros((0, 2), dtype=int), 20.0) == 0.0


def test_match_gate_rejects_matches_inconsistent_with_the_graph() -> None:
    """Chi-square gate: offset from the predicted relative pose, under prior + match cov."""
    from explore_slam.slam.scan_match import MatchResult

    cfg = parse_config({"world": "tiny", "grid": {"resolution_m": 0.05}})
    strat = LocalTreeStrategy(cfg)
    strat.graph.add_prior(0, gtsam.Pose2())
    strat.graph.add_odometry(0, 1, gtsam.Pose2(2.0, 0.0, 0.0), 2.0)
    strat.graph.optimize()
    predicted = gtsam.Pose2(2.0, 0.0, 0.0)
    prior_cov = np.diag([0.1**2, 0.1**2, 0.05**2])

    def gate(offset: tuple[float, float, float], match_sigma: float = 1e-4) -> bool:
        measured = predicted.compose(gtsam.Pose2(*offset))
        cov = np.eye(3) * match_sigma**2
        found = MatchResult(measured, 0.9, cov, 100, True)
        return strat.frontend.consistent(
            strat.graph, 0, 1, prior_cov, measured, found.tangent_covariance()
        )

    assert gate((0.0, 0.0, 0.0))
    assert gate((0.1, 0.0, 0.0))  # one sigma: d2 = 1
    assert gate((0.0, 0.3, 0.0))  # three sigmas in y alone: d2 = 9 < 11.34
    assert not gate((0.0, 0.0, 0.2))  # four sigmas in heading: d2 = 16
    assert not gate((0.25, 0.25, 0.0))  # 2.5 sigmas in x and in y: d2 = 12.5
    assert not gate((2.0, 1.5, 0.0))  # an alias two metres away
    # A match that is itself uncertain widens the gate: S = prior + match covariance.
    assert gate((0.2, 0.2, 0.1), match_sigma=0.1)


# ------------------------------------------------------- Algorithm 1 re-validation
def _two_doors_world() -> World:
    """Rooms A (x < 5 m) and B (x > 7 m), 6 m tall, joined by two 1 m wide, 2 m long
    passages: the robot must go through one to see room B."""
    res = 0.1
    occ = np.ones((60, 110), dtype=bool)

    def free(x0: float, x1: float, y0: float, y1: float) -> None:
        occ[round(y0 / res) : round(y1 / res), round(x0 / res) : round(x1 / res)] = False

    free(0.2, 5.0, 0.2, 5.8)
    free(7.0, 10.8, 0.2, 5.8)
    free(5.0, 7.0, 0.8, 1.8)
    free(5.0, 7.0, 4.2, 5.2)
    return World("doors", occ, res, (0.0, 0.0), [(1.0, 1.0, 0.0)])


class _Retirements(Observer):
    """Children retired because their frontier became known, with the step's arrival."""

    def __init__(self) -> None:
        self.seen: set[int] = set()
        self.events: list[tuple[int, bool, str]] = []

    def on_step(self, step: Step, strategy: Strategy) -> None:
        assert isinstance(strategy, LocalTreeStrategy)
        for n in strategy.tree.nodes.values():
            if n.retired_reason == "frontier known after a merge" and n.id not in self.seen:
                self.seen.add(n.id)
                self.events.append((n.id, step.arrival.merged, step.arrival.kind))


def test_child_whose_frontier_became_known_after_a_merge_is_retired() -> None:
    """Two passages into one room: the root registers a child at each (the paper's
    cross-check). The robot goes through one passage and maps room B; returning, the induced
    loops merge that branch's maps into the root's (Algorithm 1), and the child at the other
    passage, whose frontier the merged map now knows, is retired unvisited."""
    world = _two_doors_world()
    rec = _Retirements()
    cfg = parse_config(
        {
            "noise": "off",
            "start": None,
            "start_pose": list(world.starts[0]),
            "planner": "dfs",
            "frontier": {"cross_check": "paper"},
            # Node by node, as the paper draws it: the merge happens on the return to the root.
            "explorer": {"returns": "hops"},
        }
    )
    res = run(cfg, observers=[rec], world=world)
    assert res.status == "complete" and res.result["coverage"] >= MIN_COVERAGE
    strat = res.strategy
    assert isinstance(strat, LocalTreeStrategy)
    root = strat.tree.nodes[min(strat.tree.nodes)]
    retired_at_root = [c for c in root.children if c in rec.seen]
    assert retired_at_root, "the other door's child must be retired"
    for child_id, merged, kind in rec.events:
        if child_id not in retired_at_root:
            continue
        assert merged and kind == "revisit", "retired on the revisit that merged the maps"
        child = strat.tree.nodes[child_id]
        assert child.state is NodeState.RETIRED and child_id not in strat.node_key
        # Its frontier, placed in the world, is known in the final map: nothing left there.
        assert child.frontier_xy is not None
        start = gtsam.Pose2(*world.starts[0])
        parent = start.compose(strat.node_estimate(root.id))
        xy = np.array([parent.transformFrom(gtsam.Point2(*p)) for p in child.frontier_xy])
        rc = world.frame.xy_to_cell(xy)
        assert (res.map_tristate[rc[:, 0], rc[:, 1]] != -1).mean() >= 0.95


def test_kept_windows_and_match_maps_equal_fresh_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    # A window kept from earlier in a step, the maps cut out of it (a node's frontier test),
    # the frontier looked at only around a few cells (re-validation), and a node's grid kept
    # prepared for the matcher must equal what rendering and preparing afresh give at the
    # moment they are used, through merges and pose corrections (noise on: the graph moves).
    # (bfs: its search revalidates the family it is on more than once in a step.)
    from explore_slam.slam.scan_match import likelihood_field

    seen = {"hits": 0, "windows": 0, "cuts": 0, "frontiers": 0, "match_maps": 0}
    window = LocalTreeStrategy._window_render
    merged_around = LocalTreeStrategy._merged_around
    frontier_near = LocalTreeStrategy._frontier_near
    match_map = LocalTreeStrategy._match_map

    def checked_window(self, frame_pose, center, maps):  # type: ignore[no-untyped-def]
        key = self._window_key(frame_pose, center, maps)
        hit = self._window_cache is not None and self._window_cache[0] == key
        got = window(self, frame_pose, center, maps)
        fresh = self.atlas.render_maps(maps, frame_pose, self._window_frame(center))
        assert got.frame == fresh.frame and np.array_equal(got.logodds, fresh.logodds)
        seen["hits"] += hit
        seen["windows"] += 1
        return got

    def checked_merged_around(self, frame_pose, center, maps, frame):  # type: ignore[no-untyped-def]
        got = merged_around(self, frame_pose, center, maps, frame)
        fresh = self.atlas.render_maps(maps, frame_pose, frame)
        assert got.frame == fresh.frame and np.array_equal(got.logodds, fresh.logodds)
        seen["cuts"] += 1
        return got

    def checked_frontier_near(self, frame_pose, center, maps, cells):  # type: ignore[no-untyped-def]
        got = frontier_near(self, frame_pose, center, maps, cells)
        whole = self.atlas.render_maps(maps, frame_pose, self._window_frame(center))
        mask = frontier_cells(whole, self.cfg.frontier).astype(np.uint8)
        want = cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
        assert got.shape == want.shape
        assert np.array_equal(got[cells[:, 0], cells[:, 1]], want[cells[:, 0], cells[:, 1]])
        seen["frontiers"] += len(cells) > 0
        return got

    def checked_match_map(self, node, grid):  # type: ignore[no-untyped-def]
        got = match_map(self, node, grid)
        assert np.array_equal(got.field, likelihood_field(grid))
        assert np.array_equal(got.grid.logodds, grid.logodds) and got.grid.frame == grid.frame
        seen["match_maps"] += 1
        return got

    monkeypatch.setattr(LocalTreeStrategy, "_window_render", checked_window)
    monkeypatch.setattr(LocalTreeStrategy, "_merged_around", checked_merged_around)
    monkeypatch.setattr(LocalTreeStrategy, "_frontier_near", checked_frontier_near)
    monkeypatch.setattr(LocalTreeStrategy, "_match_map", checked_match_map)
    res = run(
        parse_config(
            {"world": "corridor", "start": 1, "noise": "default", "seed": 0, "planner": "bfs"}
        )
    )
    assert res.result["n_loop_closures"] > 0
    assert seen["hits"] > 0 and seen["windows"] > seen["hits"]
    assert seen["cuts"] > 0 and seen["frontiers"] > 0 and seen["match_maps"] > 0


def test_kept_masks_arrival_window_and_paths_equal_fresh_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The planning masks kept per window, the arrival's window kept from the children's
    # registration to the decision, and the paths to the new children kept from it, must
    # equal what building and planning afresh give when they are used (noise on).
    from explore_slam.completion import safe_masks

    seen = {"masks": 0, "windows": 0, "paths": 0}
    masks = LocalTreeStrategy._safe_masks
    planning_window = LocalTreeStrategy._planning_window
    decide = LocalTreeStrategy._decide

    def checked_masks(self, window):  # type: ignore[no-untyped-def]
        radius = self.cfg.motion.robot_radius_m
        fresh = safe_masks(window.tristate(), self.res, radius, self.cfg.navigation)
        for (name, got), (name2, want) in zip(masks(self, window), fresh, strict=False):
            assert name == name2 and np.array_equal(got, want)
            seen["masks"] += 1
            yield name, got

    def checked_window(self, node, grid_est, robot_local, scan, span=None):  # type: ignore[no-untyped-def]
        kept = self._arrival_window
        got = planning_window(self, node, grid_est, robot_local, scan, span)
        if got is kept and kept is not None:
            self._arrival_window = None
            fresh = planning_window(self, node, grid_est, robot_local, scan, span)
            self._arrival_window = kept
            assert got.frame == fresh.frame and np.array_equal(got.logodds, fresh.logodds)
            seen["windows"] += 1
        return got

    def checked_decide(self, info, scan=None):  # type: ignore[no-untyped-def]
        d = decide(self, info, scan)
        if d.kind == DOWN and d.target in self._arrival_paths and d.reason == "planned":
            child = self.tree.nodes[d.target]
            grid_pose = self.atlas.grid_poses[child.parent]
            to_grid = grid_pose.inverse().matrix()
            goal = grid_pose.transformTo(child.edge_minus.pose.translation())
            region = child.frontier_xy @ to_grid[:2, :2].T + to_grid[:2, 2]
            start = self._grid_frame(child.parent).between(self.estimate())
            self._masks = None
            fresh = self._plan(self.last_window, (start.x(), start.y()), (goal[0], goal[1]), region)
            assert fresh is not None
            kept = self._arrival_paths[d.target]
            assert np.allclose(kept.waypoints_xy, fresh.waypoints_xy)
            seen["paths"] += 1
        return d

    monkeypatch.setattr(LocalTreeStrategy, "_safe_masks", checked_masks)
    monkeypatch.setattr(LocalTreeStrategy, "_planning_window", checked_window)
    monkeypatch.setattr(LocalTreeStrategy, "_decide", checked_decide)
    res, _ = _run({"world": "tiny", "start": 1, "noise": "default", "seed": 3})
    assert res.result["status"] == "complete"
    assert seen["masks"] > 0 and seen["windows"] > 0 and seen["paths"] > 0


def test_the_map_db_follows_the_graph_before_children_are_looked_for(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The arrival's registrations move poses one after another and the map DB follows them
    # once, when they are all in: by the time the node's frontiers are rendered, every node's
    # place in the map DB must be the graph's estimate (to the DB's tolerance, MOVED_M).
    from explore_slam.slam.pose_graph import MOVED_M, MOVED_RAD

    seen = {"checked": 0, "due": 0}
    register = LocalTreeStrategy._register_children
    register_leg = LocalTreeStrategy._register_leg

    def checked_leg(self, node, key, scan, info):  # type: ignore[no-untyped-def]
        register_leg(self, node, key, scan, info)
        seen["due"] += int(self._refresh_due)

    def checked(self, node, info, revisit=False):  # type: ignore[no-untyped-def]
        est = self.graph.pose_array()
        for n in self._placed_nodes:
            got = self.atlas.estimate(n)
            want = est[self.node_key[n]]
            assert abs(got.x() - want[0]) <= MOVED_M and abs(got.y() - want[1]) <= MOVED_M
            turn = math.remainder(got.theta() - want[2], 2 * math.pi)
            assert abs(turn) <= MOVED_RAD * (1 + 1e-6)
        seen["checked"] += 1
        return register(self, node, info, revisit)

    monkeypatch.setattr(LocalTreeStrategy, "_register_children", checked)
    monkeypatch.setattr(LocalTreeStrategy, "_register_leg", checked_leg)
    res, _ = _run({"world": "tiny", "start": 1, "noise": "default", "seed": 1})
    assert res.result["status"] == "complete"
    assert seen["checked"] > 5 and seen["due"] > 0


def test_children_the_first_mask_reaches_make_no_looser_mask(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A window's masks are made lazily, most cautious first (_safe_masks): planning to
    # children that the first mask reaches must not make the next, which costs as much;
    # a goal only a looser mask reaches makes exactly the masks up to that one.
    import explore_slam.strategies.local_tree as lt

    made: list[str] = []
    tiers = lt.safe_masks

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        for name, mask in tiers(*args, **kwargs):
            made.append(name)
            yield name, mask

    monkeypatch.setattr(lt, "safe_masks", counted)
    strat = LocalTreeStrategy(parse_config({"world": "tiny", "grid": {"resolution_m": 0.05}}))
    # Two free rooms (columns 0-39 and 80-119) joined by a corridor half a metre wide with
    # unknown cells on both sides: the disc fits through it, but not with the clearance the
    # known-space masks keep off unknown cells.
    logodds = np.zeros((80, 120), dtype=np.float32)
    logodds[:, :40] = logodds[:, 80:] = strat.cfg.grid.l_free
    logodds[35:45, 40:80] = strat.cfg.grid.l_free
    window = OccupancyGrid(logodds, GridFrame(0.05, (0.0, 0.0), (80, 120)), strat.cfg.grid)
    start, goals = (1.0, 2.0), [(1.5, 2.0), (1.0, 3.0)]
    paths = strat._plan_many(window, start, goals, [None, None])
    assert all(p is not None for p in paths)
    assert made == ["known space"]
    far_room = (5.0, 2.0)
    paths = strat._plan_many(window, start, [*goals, far_room], [None, None, None])
    assert paths[2] is not None and paths[2].length_m > 3.5
    assert made[-1] != "known space" and len(made) == len(set(made))
    assert strat._masks is not None and len(strat._masks[1]) == len(made)


def test_neighbours_are_registered_by_the_shared_front_end(monkeypatch: pytest.MonkeyPatch) -> None:
    # The nearby nodes of an arrival are registered as every planner registers them
    # (FrontEnd.register_with: ICP from the graph's prediction, gated), with at most
    # slam.neighbour_matches of them, each within slam.neighbour_range_m and none that the
    # arrival was already matched with; no correlative match (no render) is made for them.
    from explore_slam.slam.frontend import FrontEnd

    calls: list[tuple[int, list[int], np.ndarray, set[int]]] = []
    register_with = FrontEnd.register_with

    def recorded(self, graph, key, points, references):  # type: ignore[no-untyped-def]
        est = graph.pose_array()
        partners = set(graph.loop_partners(key))
        calls.append((key, [k for k, _ in references], est, partners))
        return register_with(self, graph, key, points, references)

    monkeypatch.setattr(FrontEnd, "register_with", recorded)
    neighbours = LocalTreeStrategy._register_neighbours

    def counted(self, key, scan, info, skip):  # type: ignore[no-untyped-def]
        n_before = self.graph.n_loops
        neighbours(self, key, scan, info, skip)
        assert self.graph.n_loops - n_before == info.extra["neighbour_factors"]

    monkeypatch.setattr(LocalTreeStrategy, "_register_neighbours", counted)
    res, _ = _run({"world": "tiny", "start": 1, "noise": "default", "seed": 3})
    s = parse_config({"planner": "dfs", "world": "tiny"}).slam
    assert calls and res.result["status"] == "complete"
    for key, refs, est, partners in calls:
        assert len(refs) <= s.neighbour_matches and key not in refs
        assert not set(refs) & partners
        for k in refs:
            assert np.hypot(*(est[k, :2] - est[key, :2])) <= s.neighbour_range_m + 1e-9
    assert sum(len(r) for _, r, _, _ in calls) > 0


@pytest.mark.parametrize("legs", ["away", "all", "none"])
def test_a_leg_from_the_parent_with_laser_odometry_is_not_registered_again(
    monkeypatch: pytest.MonkeyPatch, legs: str
) -> None:
    # slam.register_legs: "all" matches every new node with its parent, "none" none. "away"
    # (default) skips a new node reached from its parent with laser odometry along the leg
    # (the leg's factor registers the two already) and keeps the parent out of the ICP
    # registrations with nearby nodes; it matches one reached after a leg from elsewhere.
    from explore_slam.slam.frontend import FrontEnd

    seen: dict[str, list[bool]] = {"matched": [], "skipped": []}
    register_with = FrontEnd.register_with
    visit = LocalTreeStrategy._visit_new
    leg = LocalTreeStrategy._register_leg
    now: dict[str, object] = {}

    def visited(self, node, key, scan, info):  # type: ignore[no-untyped-def]
        parent = self.tree.nodes[node].parent
        from_parent = key > 0 and self.key_node[key - 1] == parent and self._laser_leg
        now.update(parent_key=self.node_key.get(parent), from_parent=from_parent, legs=0)
        visit(self, node, key, scan, info)
        if key > 0:
            seen["matched" if now["legs"] else "skipped"].append(bool(from_parent))

    def registered(self, node, key, scan, info):  # type: ignore[no-untyped-def]
        now["legs"] = 1
        return leg(self, node, key, scan, info)

    def with_refs(self, graph, key, points, references):  # type: ignore[no-untyped-def]
        if legs == "away" and now.get("from_parent"):
            assert now["parent_key"] not in [k for k, _ in references]
        return register_with(self, graph, key, points, references)

    monkeypatch.setattr(LocalTreeStrategy, "_visit_new", visited)
    monkeypatch.setattr(LocalTreeStrategy, "_register_leg", registered)
    monkeypatch.setattr(FrontEnd, "register_with", with_refs)
    res, _ = _run(
        {
            "world": "tiny",
            "start": 1,
            "noise": "default",
            "seed": 3,
            "slam": {"register_legs": legs},
        }
    )
    assert res.result["status"] == "complete"
    matched, skipped = seen["matched"], seen["skipped"]
    if legs == "all":
        assert matched and not skipped
    elif legs == "none":
        assert skipped and not matched
    else:  # from the parent with laser odometry: skipped; from elsewhere: matched
        assert skipped and all(skipped)
        assert matched and not any(matched)


def test_icp_first_matches_are_as_true_as_the_correlative_search(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Each match whose prior is narrower than ICP's basin is made both ways on the same graph
    # and scan: by ICP alone from the prediction (slam.icp_first) and by the correlative
    # search polished by ICP. Against the true relative pose of the two arrivals, the matches
    # ICP alone lets through are as close as the correlative search's: no alias, no slide.
    # Every new node is matched with its parent (slam.register_legs "all"), for more matches.
    match = LocalTreeStrategy._match
    made: list[tuple[int, int, bool, object, object]] = []

    def both(self, node, key, scan):  # type: ignore[no-untyped-def]
        first = match(self, node, key, scan)
        self.cfg.slam.icp_first = False
        try:
            wide = match(self, node, key, scan)
        finally:
            self.cfg.slam.icp_first = True
        if first is not None and wide is not None:
            made.append((self.node_key[node], key, math.isnan(first.score), first, wide))
        return first

    monkeypatch.setattr(LocalTreeStrategy, "_match", both)
    sims = []
    cfg = parse_config(
        {
            "planner": "dfs",
            "world": "corridor",
            "start": 3,
            "noise": "default",
            "seed": 1,
            "slam": {"register_legs": "all"},
        }
    )
    res = run(cfg, on_setup=lambda sim, seen: sims.append(sim))
    assert res.result["status"] == "complete"
    truth = [a.true_pose for a in sims[0].arrivals]
    errors: dict[str, list[tuple[float, float]]] = {"icp": [], "correlative": []}
    for i, key, in_basin, first, wide in made:
        if not in_basin:
            assert not math.isnan(first.score)  # type: ignore[attr-defined]
            continue
        true = truth[i].between(truth[key])
        for name, m in (("icp", first), ("correlative", wide)):
            if m.ok:  # type: ignore[attr-defined]
                d = true.between(m.pose)  # type: ignore[attr-defined]
                errors[name].append((math.hypot(d.x(), d.y()), abs(d.theta())))
    icp, wide = np.array(errors["icp"]), np.array(errors["correlative"])
    assert len(icp) >= 10 and len(wide) >= 5
    assert len(icp) >= len(wide)  # the correlative search's score refuses more
    assert np.percentile(icp[:, 0], 95) <= max(0.05, 1.5 * np.percentile(wide[:, 0], 95))
    assert np.percentile(icp[:, 1], 95) <= max(0.01, 1.5 * np.percentile(wide[:, 1], 95))
    assert icp[:, 0].max() <= 0.25 and icp[:, 1].max() <= 0.03


def test_the_way_back_resumes_where_the_robot_stands_on_it() -> None:
    # A leg down, reversed: from its end (4, 2) by the corner (4, 0) to the parent (0, 0).
    back = np.array([[4.0, 2.0], [4.0, 0.0], [0.0, 0.0]])
    # At the leg's end: the way back is the leg's.
    rest, gap = _rest_of(back, np.array([4.05, 1.95]), 0.2)
    assert gap == pytest.approx(0.05) and np.array_equal(rest, back[1:])
    # Stopped short before the corner on the way down: back from there, not to the end first.
    rest, gap = _rest_of(back, np.array([2.0, 0.1]), 0.2)
    assert gap == pytest.approx(0.1)
    np.testing.assert_allclose(rest, [[2.0, 0.0], [0.0, 0.0]])
    # Far from the leg (a leg up that stopped short elsewhere): the nearest point, and how far.
    rest, gap = _rest_of(back, np.array([6.0, 1.0]), 0.2)
    assert gap == pytest.approx(2.0)
    np.testing.assert_allclose(rest, [[4.0, 1.0], [4.0, 0.0], [0.0, 0.0]])


def test_a_leg_up_that_stopped_short_leaves_the_robot_at_the_node_it_left(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The first leg up is refused before it moves (as the guard refuses a stretch the scan
    # shows blocked): the robot has not got to the parent, and decides again from the node
    # it left, not from the parent (whose leg down it would then retrace from elsewhere).
    refused: list[int] = []
    drive = Explorer._drive

    def refusing(self: Explorer, decision, scan):  # type: ignore[no-untyped-def]
        if decision.kind == UP and not refused:
            refused.append(decision.target)
            self._passed = np.zeros((0, 2))
            return gtsam.Pose2(), 0.0, False, [], True, self.body.sense()
        return drive(self, decision, scan)

    monkeypatch.setattr(Explorer, "_drive", refusing)
    res, rec = _run({"world": "tiny", "start": 1, "noise": "off", "explorer": {"returns": "hops"}})
    assert refused
    i = next(k for k, s in enumerate(rec.snaps) if s.kind == UP)
    assert rec.snaps[i + 1].node == rec.snaps[i].node != refused[0]
    assert res.status == "complete" and res.result["coverage"] >= MIN_COVERAGE
    _check_dfs(res, rec)


class _OneScanMap(Strategy):
    """A strategy whose whole map is one scan taken at the origin (for :meth:`path_on_map`)."""

    name = "one scan"

    def __init__(self, scan: Scan) -> None:
        super().__init__()
        self.cfg = parse_config({"noise": "off"})
        self._scan = scan

    def arrive(self, scan, odometry, distance_m, trail=()):  # type: ignore[no-untyped-def]
        raise NotImplementedError

    def arrival_estimates(self) -> list[gtsam.Pose2]:
        return [gtsam.Pose2()]

    def odometry_estimates(self) -> list[gtsam.Pose2]:
        return [gtsam.Pose2()]

    def final_map(self, frame: GridFrame, frame_pose: gtsam.Pose2) -> OccupancyGrid:
        return assemble({0: self._scan}, [(0, gtsam.Pose2())], frame, frame_pose, self.cfg.grid)

    @property
    def n_nodes(self) -> int:
        return 1


def test_a_path_on_the_whole_map_keeps_off_what_the_arrival_scan_shows() -> None:
    # The map's scan shows an open room; the robot's scan now shows a wall 1 m ahead of it,
    # 6 m wide (a wall the map's scans placed elsewhere, say, and the guard just stopped at).
    # Planned on the map alone the path to (2.5, 0) goes through that wall, so a leg the
    # guard refused would be set out again; with the scan laid over the map it goes round.
    res = 0.1
    occ = np.zeros((100, 100), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    open_room = World("open", occ, res, (-5.0, -5.0))
    walled = occ.copy()
    walled[20:80, 60:62] = True  # x in [1.0, 1.2), y in [-3, 3)
    wall = World("wall", walled, res, (-5.0, -5.0))
    strategy = _OneScanMap(Lidar(parse_config({}).sensor).scan(open_room, gtsam.Pose2(), None))
    arrival = Lidar(strategy.cfg.sensor).scan(wall, gtsam.Pose2(), None)
    here, goal = gtsam.Pose2(), (2.5, 0.0)

    found = strategy.path_on_map(here, goal)
    assert found is not None and found[1] == pytest.approx(2.5, abs=0.15)

    found = strategy.path_on_map(here, goal, arrival)
    assert found is not None
    pts, length = found
    assert length > 2 * math.hypot(1.0, 3.0)  # round an end of the wall
    # No stretch of the path crosses the wall or comes within the robot's radius of it.
    dense = np.vstack([np.linspace(a, b, 50) for a, b in itertools.pairwise(pts)])
    wall_xy = (np.argwhere(walled & ~occ)[:, ::-1] + 0.5) * res - 5.0
    gap = np.min(np.linalg.norm(dense[:, None, :] - wall_xy[None, :, :], axis=2))
    assert gap >= strategy.cfg.motion.robot_radius_m


def _clearance(pts: np.ndarray, occupied: np.ndarray) -> float:
    """The least distance from a path (waypoints ``(m, 2)``) to the centre of an occupied
    cell of a 10 m world at 0.1 m cells centred on the origin."""
    dense = np.vstack([np.linspace(a, b, 50) for a, b in itertools.pairwise(pts)])
    cells = (np.argwhere(occupied)[:, ::-1] + 0.5) * 0.1 - 5.0
    return float(np.min(np.linalg.norm(dense[:, None, :] - cells[None, :, :], axis=2)))


@pytest.mark.parametrize("seen", ["arrival scan", "marks"])
def test_a_trail_through_a_gap_the_robot_does_not_fit_is_not_planned_on(seen: str) -> None:
    # The robot's legs passed (by their departures' estimates) through what its scan now
    # shows as a gap of 0.3 m in a wall 1 m ahead, across the whole room: the trail is
    # misplaced, for the robot's disc does not fit there. On the map's scan alone the path
    # follows it; once the wall is seen, in the arrival's scan or among the returns that
    # stopped earlier legs (marks), there is no way to the goal (and the robot retraces).
    res = 0.1
    occ = np.zeros((100, 100), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    walled = occ.copy()
    walled[:, 60:62] = True
    walled[49:52, 60:62] = False  # y in [-0.1, 0.2)
    lidar = Lidar(parse_config({}).sensor)
    strategy = _OneScanMap(lidar.scan(World("open", occ, res, (-5.0, -5.0)), gtsam.Pose2(), None))
    strategy.note_leg(0, np.array([[0.5, 0.05], [1.1, 0.05], [2.0, 0.05]]))
    arrival = lidar.scan(World("wall", walled, res, (-5.0, -5.0)), gtsam.Pose2(), None)
    here, goal = gtsam.Pose2(), (2.5, 0.0)
    found = strategy.path_on_map(here, goal)
    assert found is not None and found[1] == pytest.approx(2.5, abs=0.15)
    if seen == "arrival scan":
        assert strategy.path_on_map(here, goal, arrival) is None
    else:
        assert strategy.path_on_map(here, goal, marks=arrival.points()) is None
    # A gap the disc fits through (0.6 m) is still planned through, on the trail or not.
    walled[47:53, 60:62] = False
    arrival = lidar.scan(World("door", walled, res, (-5.0, -5.0)), gtsam.Pose2(), None)
    found = strategy.path_on_map(here, goal, arrival, arrival.points())
    assert found is not None and found[1] == pytest.approx(2.5, abs=0.15)


def _scans_of_a_room_open_and_walled() -> tuple[Scan, Scan]:
    """Scans from the centre of a 10 m room at 0.1 m cells, open and with a wall across it
    at x = 1.0-1.2 m."""
    occ = np.zeros((100, 100), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    walled = occ.copy()
    walled[:, 60:62] = True
    lidar = Lidar(parse_config({}).sensor)
    open_scan = lidar.scan(World("open", occ, 0.1, (-5.0, -5.0)), gtsam.Pose2(), None)
    wall_scan = lidar.scan(World("wall", walled, 0.1, (-5.0, -5.0)), gtsam.Pose2(), None)
    return open_scan, wall_scan


def test_a_wall_the_arrival_scan_sees_through_is_cleared_from_the_map() -> None:
    # The map's scan, by its estimate, puts a wall across the whole room 1 m ahead of the
    # robot, where the robot's scan now sees open floor (the map's estimate is off): on the
    # map alone there is no way on; with the scan laid over it, the cells it sees through
    # are free and the way straight on is planned.
    open_scan, wall_scan = _scans_of_a_room_open_and_walled()
    strategy = _OneScanMap(wall_scan)
    here, goal = gtsam.Pose2(), (2.5, 0.0)
    assert strategy.path_on_map(here, goal) is None
    found = strategy.path_on_map(here, goal, open_scan)
    assert found is not None and found[1] == pytest.approx(2.5, abs=0.15)


def test_marks_the_arrival_scan_sees_through_do_not_close_the_way() -> None:
    # Returns that stopped a leg elsewhere (marks) lie, by their stop's estimate, as a wall
    # across the whole room 1 m ahead of the robot, where its scan now sees open floor: the
    # stop's estimate was off. The scan is where the obstacles are around the robot, so the
    # marks it sees through are dropped and the way straight on is planned; marks alone, or
    # with a scan that sees the wall too, still close it.
    open_scan, wall_scan = _scans_of_a_room_open_and_walled()
    strategy = _OneScanMap(open_scan)
    marks = wall_scan.points()
    here, goal = gtsam.Pose2(), (2.5, 0.0)
    assert strategy.path_on_map(here, goal, marks=marks) is None
    assert strategy.path_on_map(here, goal, wall_scan, marks) is None
    found = strategy.path_on_map(here, goal, open_scan, marks)
    assert found is not None and found[1] == pytest.approx(2.5, abs=0.15)


@pytest.mark.parametrize("seed", range(4))
def test_overlay_is_the_whole_window_rule(seed: int) -> None:
    """overlay (worked out over the box the scan touches) equals its rule applied to the
    whole window: occupied in the scan becomes certain, unknown cells take its evidence;
    also for a scan from beyond the window's edge and one from far outside it. What it
    returns is the box and where in it the scan alone sees free space."""
    rng = np.random.default_rng(seed)
    cfg = GridConfig()
    frame = GridFrame(0.05, (-4.0, -3.0), (150, 170))
    n = 360
    for centre in [(0.0, 0.0), (-5.5, 1.0), (60.0, 0.0)]:
        window = OccupancyGrid.empty(frame, cfg)
        window.logodds[:] = rng.choice([0.0, 0.1, cfg.l_free, cfg.l_occ], size=frame.shape)
        pose = gtsam.Pose2(*(np.array(centre) + rng.uniform(-1, 1, 2)), rng.uniform(-3, 3))
        angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
        scan = Scan(angles, rng.uniform(0.2, 6.0, n), rng.random(n) < 0.7, 6.0)
        now = OccupancyGrid.empty(frame, cfg)
        now.integrate_scan(pose, scan.angles, scan.ranges, scan.hits, cfg.hit_extension_m)
        expected = window.logodds.copy()
        expected[now.occupied_mask()] = cfg.l_max
        unknown = np.abs(expected) <= cfg.known_threshold
        expected[unknown] += now.logodds[unknown]
        (r0, r1, c0, c1), free = overlay(window, pose, scan, cfg)
        assert np.array_equal(window.logodds, expected)
        # The box holds every cell the scan touched, and ``free`` is where it alone sees free.
        outside = np.ones(frame.shape, dtype=bool)
        outside[r0:r1, c0:c1] = False
        assert not np.any(now.logodds[outside])
        assert np.array_equal(free, now.logodds[r0:r1, c0:c1] < -cfg.known_threshold)


@pytest.mark.parametrize("seed", range(6))
def test_grown_marks_equal_a_dilation_of_the_whole_grid(seed: int) -> None:
    """_grown (dilated over the box of its marks) equals cv2.dilate of the whole grid, for
    marks in the middle, on the edges and corners, and none."""
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(20, 90)), int(rng.integers(20, 90)))
    r = int(rng.integers(1, 8))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    corners = np.array([[0, 0], [shape[0] - 1, shape[1] - 1], [0, shape[1] - 1]])
    for rc in [
        np.zeros((0, 2), dtype=np.int64),
        rng.integers(0, shape, size=(5, 2)),
        corners[: int(rng.integers(1, 4))],
        np.array([[shape[0] // 2, shape[1] // 2]]),
    ]:
        full = np.zeros(shape, dtype=np.uint8)
        full[rc[:, 0], rc[:, 1]] = 1
        assert np.array_equal(_grown(shape, rc, r), cv2.dilate(full, kernel).view(bool))


def test_the_unvisited_node_headed_for_elsewhere_is_kept_until_it_is_done() -> None:
    """With nothing left on the way up, the robot heads for the nearest unvisited node
    elsewhere in the tree and keeps to it as it goes, visited node by visited node: a robot
    between two such nodes that chose again at every hop would turn back whenever the other
    came nearer, and go to and fro without end. Only once the node is visited or retired is
    the next one chosen."""
    strat = LocalTreeStrategy(parse_config({"world": "tiny", "grid": {"resolution_m": 0.05}}))
    root = strat.tree.add_root().id
    strat.graph.add_prior(0, gtsam.Pose2())
    strat.graph.optimize()
    strat.node_key[root] = 0
    strat.tree.mark_visited(root, 0)
    east, west = (
        strat.tree.add_child(root, PredictedEdge(gtsam.Pose2(x, 0.0, 0.0), abs(x))).id
        for x in (5.0, -5.0)
    )
    assert strat._unvisited_elsewhere(gtsam.Pose2(4.0, 0.0, 0.0)) == east
    # On its way there by a detour, the robot now stands nearer the other one: it goes on.
    assert strat._unvisited_elsewhere(gtsam.Pose2(-4.0, 0.0, 0.0)) == east
    assert strat._nearest_unvisited(gtsam.Pose2(-4.0, 0.0, 0.0)) == west
    strat.tree.retire(east, "unreachable")
    assert strat._unvisited_elsewhere(gtsam.Pose2(4.0, 0.0, 0.0)) == west
    strat.tree.retire(west, "unreachable")
    assert strat._unvisited_elsewhere(gtsam.Pose2(4.0, 0.0, 0.0)) is None
