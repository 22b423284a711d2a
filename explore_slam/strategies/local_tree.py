"""The paper's strategy: a tree of frontier nodes with local maps, driven by a modified DFS.

At a node's first visit (Sec. 2-3): its scan becomes its own local map; frontiers are
detected on it and cross-checked against the merge of the current, parent and previous
maps (Fig. 3); one child per segment is registered with its predicted edge Edge-.
The modified DFS (Sec. 4.1, Fig. 6) goes to the nearest unvisited child by Edge-
distance, else back up to the parent (inducing a child-to-parent loop closure), never
to a sibling, and stops when no unvisited node is left. Every arrival adds a pose to the
GTSAM pose graph; a revisit adds a loop factor from a scan match, after which
Algorithm 1 merges the loop nodes' maps and unvisited children whose frontier became
known are retired.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from explore_slam.atlas import Atlas
from explore_slam.config import RunConfig
from explore_slam.frontier import (
    FrontierResult,
    detect_frontiers,
    frontier_cells,
    segment_frontiers,
)
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.navigation import Path, plan, plan_many
from explore_slam.sim.lidar import Scan
from explore_slam.slam.pose_graph import PoseGraph
from explore_slam.slam.scan_match import match_scan, window_from_covariance
from explore_slam.strategies.base import (
    DONE,
    DOWN,
    UP,
    Arrival,
    Decision,
    Strategy,
    assemble,
    integrate,
)
from explore_slam.tree import FrontierTree, NodeState, PredictedEdge, format_loop

log = logging.getLogger(__name__)

#: A frontier found again at a revisit is new only if its representative lies farther than
#: this from every earlier child of the node, metres.
_DUPLICATE_M = 1.0


@dataclass
class LoopClosure:
    """One closed loop: its sequence, the nodes it joined and the scan match behind it."""

    step: int
    text: str
    sequence: list[int]
    kind: str
    """``induced`` (child to parent) or ``chance``."""
    score: float
    key_from: int
    key_to: int


@dataclass(frozen=True)
class LoopMeasurement:
    """A verified scan match as a loop factor: the robot's pose relative to a node."""

    pose: gtsam.Pose2
    covariance: np.ndarray
    """(3, 3) in GTSAM's convention (x, y in the robot's frame, then heading)."""
    score: float
    ok: bool


class LocalTreeStrategy(Strategy):
    """Frontier tree + map DB + modified DFS + pose graph (planner ``dfs``)."""

    name = "dfs"

    def __init__(self, config: RunConfig, rng: np.random.Generator | None = None):
        if config.grid.resolution_m is None:
            raise ValueError("grid.resolution_m must be resolved before the strategy starts")
        self.cfg = config
        self.res = float(config.grid.resolution_m)
        self.rng = rng or np.random.default_rng(config.seed)
        self.tree = FrontierTree()
        self.atlas = Atlas(config.grid)
        self.graph = PoseGraph(config.slam)
        self.loops: list[LoopClosure] = []
        self.current: int | None = None
        self.previous: int | None = None
        self.node_key: dict[int, int] = {}
        self.key_node: list[int] = []
        self._odometry: list[gtsam.Pose2] = []
        self._pending: Decision | None = None
        self._legs: dict[int, np.ndarray] = {}
        """Down-leg waypoints per child, in its parent's frame, to retrace if planning fails."""
        self.last_frontiers: FrontierResult | None = None
        self.last_window: OccupancyGrid | None = None
        self.last_window_pose = gtsam.Pose2()
        self._scans: dict[int, Scan] = {}
        """The scan each node's local map was built from, for the final map."""
        self._local_half = config.sensor.max_range_m + 2 * self.res
        self._step = 0

    # ------------------------------------------------------------ interface
    @property
    def n_nodes(self) -> int:
        return len(self.tree)

    @property
    def n_loop_closures(self) -> int:
        return len(self.loops)

    def arrival_estimates(self) -> list[gtsam.Pose2]:
        return [self.graph.pose(k) for k in range(len(self.key_node))]

    def odometry_estimates(self) -> list[gtsam.Pose2]:
        return list(self._odometry)

    def estimate(self) -> gtsam.Pose2:
        return self.graph.pose(len(self.key_node) - 1)

    def node_estimate(self, node: int) -> gtsam.Pose2:
        return self.graph.pose(self.node_key[node])

    def node_position(self, node: int) -> tuple[float, float]:
        """A node's position (estimate frame): its first arrival, or its target if unvisited."""
        n = self.tree.nodes[node]
        if node in self.node_key:
            p = self.node_estimate(node)
            return (p.x(), p.y())
        assert n.parent is not None and n.edge_minus is not None
        p = self.node_estimate(n.parent).compose(n.edge_minus.pose)
        return (p.x(), p.y())

    def final_map(self, frame: GridFrame, frame_pose: gtsam.Pose2) -> OccupancyGrid:
        """Every node's scan re-rasterised at its optimised pose (no resampling of grids)."""
        placed = [(n, self.atlas.estimate(n)) for n in sorted(self._scans)]
        return assemble(self._scans, placed, frame, frame_pose, self.cfg.grid)

    # -------------------------------------------------------------- arrival
    def arrive(
        self, scan: Scan, odometry: gtsam.Pose2 | None, distance_m: float
    ) -> tuple[Decision, Arrival]:
        key = len(self.key_node)
        pending = self._pending
        info = Arrival()
        if key == 0:
            self.graph.add_prior(0, gtsam.Pose2())
            self._odometry.append(gtsam.Pose2())
            node = self.tree.add_root().id
            self.key_node.append(node)
            self.graph.optimize()
            self._visit_new(node, key, scan, info)
            info.kind = "start"
        else:
            assert odometry is not None and pending is not None and pending.target is not None
            self.graph.add_odometry(key - 1, key, odometry, distance_m)
            self._odometry.append(self._odometry[-1].compose(odometry))
            node = pending.target
            self.key_node.append(node)
            assert self.current is not None
            self.tree.add_edge_plus(self.current, node, distance_m)
            if pending.kind == DOWN:
                self.previous = self.current
                self.graph.optimize()
                self._visit_new(node, key, scan, info)
                info.kind = "new"
            else:
                self._revisit(node, key, scan, info)
                info.kind = "revisit"
        info.node = node
        self.current = node
        decision = self._decide(info)
        self._pending = decision
        self._step += 1
        return decision, info

    # ---------------------------------------------------------- new nodes
    def _visit_new(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        # The grid is a patch of the estimate frame's cell lattice as it stood when the node
        # was made (its pose in the node's frame is est^-1), so rendering maps together later
        # resamples only by the corrections the pose graph makes, not by the node's heading.
        est = self.graph.pose(key)
        grid_pose = est.inverse()
        frame = GridFrame.around((est.x(), est.y()), self._local_half, self.res)
        grid = OccupancyGrid.empty(frame, self.cfg.grid)
        integrate(grid, est, scan, self.cfg.grid)
        self._scans[node] = scan
        map_id = self.atlas.add_node(node, grid, est, grid_pose)
        self.tree.mark_visited(node, map_id)
        self.node_key[node] = key
        if self.cfg.slam.enabled and self.cfg.slam.chance_loops and key > 0:
            self._chance_loop(node, key, scan, info)
        self._register_children(node, info)

    def _cross_check_maps(self, node: int) -> set[int]:
        """Maps merged for the cross-check of Fig. 3: current, parent and previous.

        With ``frontier.cross_check = "neighbours"`` (default) the maps of every visited
        node whose estimate lies within two sensor ranges are added too, so that a place
        already mapped by a node elsewhere in the tree is not explored again when no loop
        closure has merged the two yet. The search stays local: its cost depends on the
        nodes near the robot, not on the size of the map.
        """
        maps = {self.atlas.node_map[node]}
        parent = self.tree.nodes[node].parent
        for other in (parent, self.previous):
            if other is not None and other in self.atlas.node_map:
                maps.add(self.atlas.node_map[other])
        if self.cfg.frontier.cross_check == "neighbours":
            here = self.node_estimate(node)
            reach = 2.0 * self.cfg.sensor.max_range_m
            for mid in list(self.atlas.maps):
                if mid in maps:
                    continue
                if self.atlas.members_near([mid], here, reach - self._local_half):
                    maps.add(mid)
        return maps

    def _frontiers(self, node: int, maps: set[int]) -> FrontierResult:
        """Frontier segments of ``node`` (in its grid's frame), cross-checked (Fig. 3).

        ``paper``: cells that are frontier both in the node's own map and in the merge of
        the current, parent and previous maps. ``neighbours``: the frontier of the merge
        of those and the nearby maps, kept where it borders the free space this node's own
        scan saw (so the robot reaches it through space it mapped itself). The second also
        finds a frontier that other nodes pushed deeper than this node can see, which a
        strict intersection would lose.
        """
        grid = self.atlas.grids[node]
        grid_pose = self.atlas.grid_poses[node]
        est_grid = self.node_estimate(node).compose(grid_pose)
        merged = self.atlas.render_maps(maps, est_grid, grid.frame)
        robot_xy = _apply(grid_pose.inverse(), (0.0, 0.0))
        fcfg = self.cfg.frontier
        if fcfg.cross_check == "paper":
            return detect_frontiers(grid, robot_xy, fcfg, merged=merged)
        near = cv2.dilate(grid.free_mask().astype(np.uint8), np.ones((5, 5), np.uint8))
        cells = frontier_cells(merged, fcfg) & near.astype(bool)
        segments, n_small, n_small_cells = segment_frontiers(cells, grid.frame, robot_xy, fcfg)
        mask = np.zeros(grid.shape, dtype=bool)
        for seg in segments:
            mask[seg.cells[:, 0], seg.cells[:, 1]] = True
        n = int(cells.sum())
        return FrontierResult(
            mask=mask,
            segments=segments,
            n_edge_cells=n,
            n_frontier_cells=n,
            n_dropped_cross_check=0,
            n_dropped_small_segments=n_small,
            n_dropped_small_cells=n_small_cells,
        )

    def _known_places(self, node: int, maps: set[int]) -> np.ndarray:
        """(k, 2) estimate-frame places near ``node`` that are visited or already targeted.

        The visited members of the nearby maps and the target of every child of theirs
        (visited, unvisited or retired), ``node`` and its own target left out (the robot may
        have stopped short of it): a frontier segment whose representative
        falls within ``_DUPLICATE_M`` of one is not registered again, so an unobservable
        frontier is not chased from node to node. Local: only nearby maps are looked at.
        """
        places = []
        for mid in maps:
            for k in self.atlas.maps[mid].poses:
                if k != node:
                    places.append(self.node_position(k))
                est = self.node_estimate(k)
                for c in self.tree.nodes[k].children:
                    if c == node:
                        continue
                    edge = self.tree.nodes[c].edge_minus
                    assert edge is not None
                    places.append(_apply(est, (edge.pose.x(), edge.pose.y())))
        return np.array(places, dtype=float).reshape(-1, 2)

    def _register_children(self, node: int, info: Arrival, revisit: bool = False) -> None:
        """Register one child per frontier segment, with its predicted edge Edge-.

        At a revisit (``neighbours`` mode) the node looks again with what the merges have
        brought; segments near one of its earlier children are not registered twice.
        """
        maps = self._cross_check_maps(node)
        result = self._frontiers(node, maps)
        self.last_frontiers = result
        info.n_frontier_cells = int(result.mask.sum())
        info.n_segments = len(result.segments)
        grid_pose = self.atlas.grid_poses[node]
        grid = self.atlas.grids[node]
        segments = result.segments
        goals = [_apply(grid_pose, s.representative_xy) for s in segments]
        if segments and self.cfg.frontier.cross_check == "neighbours":
            taken = self._known_places(node, maps)
            if len(taken):
                est = self.node_estimate(node)
                g = np.array([_apply(est, xy) for xy in goals])
                d = np.linalg.norm(g[:, None, :] - taken[None, :, :], axis=2).min(axis=1)
                keep = np.flatnonzero(d > _DUPLICATE_M)
                segments = [segments[i] for i in keep]
                goals = [goals[i] for i in keep]
        if not segments:
            return
        window = self._window(self.node_estimate(node), (0.0, 0.0), maps)
        paths = plan_many(
            window,
            (0.0, 0.0),
            goals,
            self.cfg.motion.robot_radius_m,
            self.cfg.navigation,
        )
        for seg, goal, path in zip(segments, goals, paths, strict=True):
            x, y = goal
            cells_xy = np.array(
                [_apply(grid_pose, p) for p in grid.frame.cell_to_xy(seg.cells)]
            ).reshape(-1, 2)
            distance = path.length_m if path is not None else math.inf
            edge = PredictedEdge(gtsam.Pose2(x, y, math.atan2(y, x)), distance)
            child = self.tree.add_child(node, edge, frontier_xy=cells_xy)
            info.n_new_children += 1
            if path is None:
                self.tree.retire(child.id, "unreachable from its parent")
                info.n_retired += 1
            else:
                self._legs[child.id] = path.waypoints_xy

    # ------------------------------------------------------------ revisits
    def _revisit(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        """Arrival at a visited node (child to parent): the induced loop closure."""
        child = self.current
        assert child is not None
        self.previous = child
        if not self.cfg.slam.enabled:
            self.graph.optimize()
            return
        self.graph.optimize()
        match = self._match(node, key, scan)
        if match is None or not match.ok:
            info.loop_score = match.score if match is not None else float("nan")
            return
        self.graph.add_loop(self.node_key[node], key, match.pose, match.covariance)
        self.graph.optimize()
        self._close(node, [node, child], None, "induced", match, key, info)
        if self.cfg.frontier.cross_check == "neighbours":
            self._register_children(node, info, revisit=True)

    def _chance_loop(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        """A new node that lands where a visited node already is: verify by scan match."""
        est = self.graph.pose(key)
        parent = self.tree.nodes[node].parent
        gate = self.cfg.slam.chance_gate_m
        cands = []
        for other, k in self.node_key.items():
            if other in (node, parent):
                continue
            p = self.graph.pose(k)
            d = math.hypot(p.x() - est.x(), p.y() - est.y())
            if d <= gate:
                cands.append((d, other))
        for _, other in sorted(cands)[:3]:
            match = self._match(other, key, scan)
            if match is None or not match.ok:
                continue
            self.graph.add_loop(self.node_key[other], key, match.pose, match.covariance)
            self.graph.optimize()
            positions = {n: self.node_position(n) for n in self.node_key}
            seq = self.tree.shortest_sequence(other, node, positions)
            if seq is None:
                seq = [other, node]
            self._close(other, seq, node, "chance", match, key, info)
            return

    def _match(self, node: int, key: int, scan: Scan) -> LoopMeasurement | None:
        """Match the arrival scan against ``node``'s map: where is the robot in its frame?"""
        # Endpoints pushed like the mapped hits, so they meet the map's wall cells squarely.
        r = scan.ranges[scan.hits] + self.cfg.grid.hit_extension_m
        a = scan.angles[scan.hits]
        pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        if len(pts) < 10:
            return None
        # The map is rendered in the estimate frame, whose cell lattice the node grids share,
        # so the reference is not resampled by the node's heading; the measurement is then
        # expressed relative to the node.
        ref = self.node_estimate(node)
        frame = GridFrame.around((ref.x(), ref.y()), self._local_half + 2.0, self.res)
        grid = self.atlas.render_maps({self.atlas.node_map[node]}, gtsam.Pose2(), frame)
        cov = self.graph.between_covariance(self.node_key[node], key)
        wxy, wth = window_from_covariance(cov, self.cfg.slam)
        found = match_scan(pts, grid, self.graph.pose(key), wxy, wth, self.cfg.slam)
        measured = ref.between(found.pose)
        if self.cfg.slam.corrupt_loop_fraction > 0 and found.ok:
            if self.rng.random() < self.cfg.slam.corrupt_loop_fraction:
                # Testing only: a wrong but confident-looking measurement.
                off = gtsam.Pose2(
                    float(self.rng.uniform(-2, 2)), float(self.rng.uniform(-2, 2)), 0.3
                )
                measured = measured.compose(off)
        return LoopMeasurement(measured, found.tangent_covariance(), found.score, found.ok)

    def _close(
        self,
        revisited: int,
        sequence: list[int],
        current: int | None,
        kind: str,
        match: LoopMeasurement,
        key: int,
        info: Arrival,
    ) -> None:
        """Loop closed: refresh poses from the graph, Algorithm 1, re-validate children."""
        self._refresh()
        key1 = self.node_key[sequence[0]]
        relative = {n: self.graph.between(key1, self.node_key[n]) for n in sequence[1:]}
        m1 = self.atlas.merge_loop(sequence, relative)
        for k in self.atlas.map_of(sequence[0]).nodes:
            self.tree.nodes[k].map_id = m1
        text = format_loop(sequence, current)
        self.loops.append(
            LoopClosure(
                self._step, text, sequence, kind, match.score, self.node_key[revisited], key
            )
        )
        info.loop = text
        info.loop_score = match.score
        info.merged = True
        for n in sequence:
            info.n_retired += self._revalidate(n)

    def _refresh(self) -> None:
        self.atlas.refresh({n: self.graph.pose(k) for n, k in self.node_key.items()})

    # ------------------------------------------------------------- deciding
    def _window(
        self, frame_pose: gtsam.Pose2, center: tuple[float, float], maps: set[int]
    ) -> OccupancyGrid:
        frame = GridFrame.around(center, self.cfg.explorer.window_m / 2, self.res)
        return self.atlas.render_maps(maps, frame_pose, frame)

    def _revalidate(self, node: int) -> int:
        """Retire unvisited children of ``node`` whose frontier is now known (after merges)."""
        children = self.tree.unvisited_children(node)
        if not children:
            return 0
        est = self.node_estimate(node)
        window = self._window(est, (0.0, 0.0), self._cross_check_maps(node))
        mask = frontier_cells(window, self.cfg.frontier).astype(np.uint8)
        mask = cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
        retired = 0
        for child in children:
            assert child.frontier_xy is not None
            rc = window.frame.xy_to_cell(child.frontier_xy)
            inside = window.frame.contains(rc)
            if not inside.any():
                continue
            still = int(mask[rc[inside, 0], rc[inside, 1]].sum())
            if still < self.cfg.frontier.min_segment_cells:
                self.tree.retire(child.id, "frontier known after a merge")
                retired += 1
        return retired

    def _decide(self, info: Arrival) -> Decision:
        node = self.current
        assert node is not None
        info.n_retired += self._revalidate(node)
        here = self.estimate()
        node_est = self.node_estimate(node)
        robot_local = node_est.between(here)
        maps = self._cross_check_maps(node)
        parent = self.tree.nodes[node].parent
        if parent is not None:
            maps.add(self.atlas.node_map[parent])
        window = self._window(node_est, (robot_local.x(), robot_local.y()), maps)
        self.last_window, self.last_window_pose = window, node_est
        start = (robot_local.x(), robot_local.y())
        children = sorted(
            self.tree.unvisited_children(node),
            key=lambda c: (c.edge_minus.distance_m if c.edge_minus else math.inf, c.id),
        )
        for child in children:
            assert child.edge_minus is not None
            goal = child.edge_minus.pose
            path = plan(
                window,
                start,
                (goal.x(), goal.y()),
                self.cfg.motion.robot_radius_m,
                self.cfg.navigation,
            )
            if path is None:
                self.tree.retire(child.id, "unreachable")
                info.n_retired += 1
                continue
            return self._go(DOWN, child.id, path, node_est, here)
        if parent is None:
            reason = "no unvisited node left"
            if self.tree.any_unvisited():
                reason = "root explored; unvisited nodes left elsewhere"
            return Decision(DONE, departure=here, reason=reason)
        parent_local = node_est.between(self.node_estimate(parent))
        path = plan(
            window,
            start,
            (parent_local.x(), parent_local.y()),
            self.cfg.motion.robot_radius_m,
            self.cfg.navigation,
        )
        if path is not None:
            return self._go(UP, parent, path, node_est, here)
        # Retrace the leg that brought the robot here, backwards.
        leg = self._legs.get(node)
        parent_est = self.node_estimate(parent)
        if leg is not None and len(leg) >= 2:
            pts = np.array([parent_est.transformFrom(gtsam.Point2(*p)) for p in leg[::-1]])
            pts = np.vstack([[here.x(), here.y()], pts[1:]])
        else:
            pts = np.array([[here.x(), here.y()], [parent_est.x(), parent_est.y()]])
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return Decision(
            UP,
            waypoints=pts,
            departure=here,
            target=parent,
            goal_xy=(parent_est.x(), parent_est.y()),
            path_length_m=length,
            reason="retraced",
        )

    def _go(
        self, kind: str, target: int, path: Path, frame: gtsam.Pose2, here: gtsam.Pose2
    ) -> Decision:
        pts = np.array([frame.transformFrom(gtsam.Point2(*p)) for p in path.waypoints_xy])
        pts[0] = (here.x(), here.y())
        goal = pts[-1]
        return Decision(
            kind,
            waypoints=pts,
            departure=here,
            target=target,
            goal_xy=(float(goal[0]), float(goal[1])),
            path_length_m=path.length_m,
            reason="planned",
        )

    def node_states(self) -> dict[str, int]:
        return {s.value: self.tree.count(s) for s in NodeState}


def _apply(pose: gtsam.Pose2, xy: tuple[float, float] | np.ndarray) -> tuple[float, float]:
    """A point of ``pose``'s frame in the outer frame."""
    p = pose.transformFrom(gtsam.Point2(float(xy[0]), float(xy[1])))
    return (float(p[0]), float(p[1]))
