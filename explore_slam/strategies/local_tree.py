"""The paper's strategy: a tree of frontier nodes with local maps, driven by a modified DFS.

At a node's first visit (Sec. 2-3): its scan becomes its own local map; frontiers are
detected on it and cross-checked against the merge of the current, parent and previous
maps (Fig. 3); one child per segment is registered with its predicted edge Edge-.
The modified DFS (Sec. 4.1, Fig. 6) goes to the nearest unvisited child by Edge-
distance, else back up to the parent (inducing a child-to-parent loop closure) while an
ancestor still has an unvisited child, never to a sibling; an unvisited node elsewhere in
the tree is reached by hops between visited nodes along Edge+ (``via``). When no unvisited
node is left, the completion check (:mod:`explore_slam.completion`) looks once at the whole
map; what it finds becomes a child of the visited node nearest to it, and the run stops only
when nothing reachable is left. Every arrival adds a pose to the
GTSAM pose graph; a revisit adds a loop factor from a scan match, after which
Algorithm 1 merges the loop nodes' maps and unvisited children whose frontier became
known are retired.

With ``frontier.cross_check = "neighbours"`` (default) the tree is kept lean and complete
beyond the paper's letter: a segment becomes a child only if no unvisited child targets the
same frontier already, a path leads to it, its goal is not where a nearby node already stood,
and the scan at the goal of a nearer new sibling is not predicted to reveal it; what such a
prediction misses, the node finds again at its revisit, where it looks for frontiers anew.
Planning happens in the node's grid frame, and goals may be met anywhere near their
segment's cells (a door seen at a slant shows a thin strip whose representative lies deep
in the room). ``paper`` keeps registration exactly as Sec. 3.1 describes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from explore_slam.atlas import Atlas
from explore_slam.completion import safe_masks
from explore_slam.config import RunConfig
from explore_slam.frontier import (
    FrontierResult,
    Segment,
    context_cells,
    detect_frontiers,
    frontier_cells,
    lattice_offset,
    segment_frontiers,
)
from explore_slam.grid import GridFrame, OccupancyGrid, box_around, transform_xy
from explore_slam.navigation import Path, plan, plan_many
from explore_slam.sim.lidar import Scan
from explore_slam.slam.frontend import FrontEnd, LaserLeg, LoopMeasurement, MatchMaps
from explore_slam.slam.icp import ReferenceScan, prepare
from explore_slam.slam.pose_graph import PoseGraph, moved_rows
from explore_slam.slam.scan_match import MatchMap, prepare_map
from explore_slam.strategies.base import (
    DONE,
    DOWN,
    MAP,
    PLANNING,
    SLAM,
    UP,
    VIA,
    Arrival,
    Decision,
    Strategy,
    assemble,
    integrate,
    overlay,
    timed,
    within,
)
from explore_slam.tree import FrontierTree, Node, NodeState, PredictedEdge, format_loop

log = logging.getLogger(__name__)

#: A frontier segment with at least this fraction of its cells within ``_OVERLAP_M`` (metres)
#: of the frontier of an unvisited child (of a nearby node) is that frontier seen again.
_OVERLAP_FRACTION = 0.5
_OVERLAP_M = 0.25
#: A segment whose goal lies within this of a visited node is not registered, metres: the
#: robot stood there and it stayed unknown.
_SAME_PLACE_M = 0.5
#: A segment is left to a nearer sibling when at least this fraction of its cells lie in
#: that sibling's predicted view: within this fraction of the sensor range of its goal.
_SEEN_FRACTION = 0.8
_SEEN_RANGE = 0.8
#: Retirement reasons of children no path led to (from the parent, or later).
_UNREACHABLE = ("unreachable from its parent", "unreachable", "no route to its parent")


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


class LocalTreeStrategy(Strategy):
    """Frontier tree + map DB + modified DFS + pose graph (planner ``dfs``)."""

    name = "dfs"

    def __init__(self, config: RunConfig, rng: np.random.Generator | None = None):
        if config.grid.resolution_m is None:
            raise ValueError("grid.resolution_m must be resolved before the strategy starts")
        super().__init__()
        self.cfg = config
        self.res = float(config.grid.resolution_m)
        self.rng = rng or np.random.default_rng(config.seed)
        self.tree = FrontierTree()
        self.atlas = Atlas(config.grid)
        self.graph = PoseGraph(config.slam)
        self.frontend = FrontEnd(
            config.slam, config.motion, config.sensor.range_sigma_m, config.seed
        )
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
        self._refs: dict[int, ReferenceScan] = {}
        """Each node's scan prepared for ICP (search tree, normals), made on first use."""
        self._match_maps = MatchMaps()
        """Nodes' grids prepared for the correlative matcher, for those matched last."""
        self._window_cache: tuple[tuple[object, ...], OccupancyGrid] | None = None
        """The last window rendered (:meth:`_window`): its key and the grid."""
        self._arrival_window: OccupancyGrid | None = None
        """The planning window of this arrival at a new node, built for its children's paths
        and used again to decide (:meth:`_planning_window`); None at other arrivals."""
        self._arrival_paths: dict[int, Path] = {}
        """The paths from the robot to the children registered at this arrival, in it."""
        self._masks: (
            tuple[OccupancyGrid, list[tuple[str, np.ndarray]], Iterator[tuple[str, np.ndarray]]]
            | None
        )
        self._masks = None
        """The planning masks of the last window planned on (:meth:`_safe_masks`)."""
        # What the map DB holds for each node (estimate frame), to refresh only what moved.
        self._placed_nodes: list[int] = []
        self._placed_keys = np.zeros(0, dtype=np.int64)
        self._placed = np.zeros((0, 3))
        self._refresh_due = False
        """The pose graph has moved poses since the map DB last followed it (:meth:`_refresh`),
        which is brought up to it before anything is rendered (:meth:`_visit_new`)."""
        self._local_half = config.sensor.max_range_m + 2 * self.res
        self._step = 0
        self._last_scan: Scan | None = None
        self._laser_leg = False
        """The last leg's factor came from laser odometry (:meth:`_add_leg`)."""
        self._stops: list[tuple[int, np.ndarray]] = []
        """Each arrival after a leg that stopped short: its key and the returns its scan
        shows near the robot (robot frame), where the guard stopped the leg
        (:meth:`stop_marks`)."""
        self._elsewhere: int | None = None
        """The unvisited node elsewhere in the tree the robot is on its way to, visited node
        by visited node (:meth:`_unvisited_elsewhere`)."""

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

    def final_map(
        self,
        frame: GridFrame,
        frame_pose: gtsam.Pose2,
        near: tuple[float, float, float] | None = None,
    ) -> OccupancyGrid:
        """Every node's scan re-rasterised at its optimised pose (no resampling of grids)."""
        placed = within([(n, self.atlas.estimate(n)) for n in sorted(self._scans)], near)
        return assemble(self._scans, placed, frame, frame_pose, self.cfg.grid)

    # -------------------------------------------------------------- arrival
    @property
    def wants_trail(self) -> bool:
        return self.cfg.slam.matching and self.cfg.slam.icp

    def arrive(
        self,
        scan: Scan,
        odometry: gtsam.Pose2 | None,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]] = (),
    ) -> tuple[Decision, Arrival]:
        key = len(self.key_node)
        pending = self._pending
        info = Arrival()
        self._arrival_window, self._arrival_paths = None, {}
        if key == 0:
            self.graph.add_prior(0, gtsam.Pose2())
            self._odometry.append(gtsam.Pose2())
            node = self.tree.add_root().id
            self.key_node.append(node)
            self._optimize()
            self._visit_new(node, key, scan, info)
            info.kind = "start"
        else:
            assert odometry is not None and pending is not None and pending.target is not None
            self._add_leg(key, odometry, distance_m, trail, scan, pending)
            self._odometry.append(self._odometry[-1].compose(odometry))
            assert self.current is not None
            node = pending.target
            if pending.kind != DOWN and self.stopped_short:
                # A leg back that stopped short did not get there: the robot is still on its
                # way from the node it left, and decides again from there.
                node = self.current
            self.key_node.append(node)
            if self.stopped_short:
                self._note_stop(key, scan)
            if node != self.current:
                self.tree.add_edge_plus(self.current, node, distance_m)
            if pending.kind == DOWN:
                self.previous = self.current
                self._visit_new(node, key, scan, info)
                info.kind = "new"
            else:
                self._revisit(node, key, scan, info)
                info.kind = "revisit"
        info.node = node
        self.current = node
        decision = self._decide(info, scan)
        self._pending = decision
        self._step += 1
        self._last_scan = scan
        return decision, info

    def _note_stop(self, key: int, scan: Scan) -> None:
        """Keep the returns of a stop's scan that may have stopped the leg: those within a
        stretch's length and two radii of the robot (the guard checks a stretch at a time,
        ``explorer.trail_scan_m``; a whole leg without trail scans)."""
        pts = scan.points()
        every = self.cfg.explorer.trail_scan_m
        if every > 0:
            near = every + 2 * self.cfg.motion.robot_radius_m
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= near]
        if len(pts):
            self._stops.append((key, pts))

    def stop_marks(self) -> np.ndarray:
        """The returns that stopped legs so far (:attr:`_stops`), ``(k, 2)`` in the estimate
        frame at their arrivals' current estimates: what a path on the whole map keeps off
        (:meth:`Strategy.path_on_map`), so that a way the guard refused is not set out on
        again from elsewhere."""
        if not self._stops:
            return np.zeros((0, 2))
        return np.vstack([transform_xy(self.graph.pose(k), pts) for k, pts in self._stops])

    @timed(SLAM)
    def _optimize(self) -> None:
        self.graph.optimize()

    @timed(SLAM)
    def _add_leg(
        self,
        key: int,
        odometry: gtsam.Pose2,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]],
        scan: Scan,
        pending: Decision,
    ) -> None:
        """The odometry factor of the leg that ended at arrival ``key``
        (:meth:`FrontEnd.add_leg`: laser odometry along the trail, else wheel odometry).
        The trail was registered while the robot drove (:meth:`along`), so the last pair
        is what is left; a trail handed over without that is registered here. A leg that set
        off from a node's first visit starts from that node's scan, prepared for ICP once for
        this and for the node's registrations (:meth:`_departure_ref`)."""
        leg = self.take_leg()
        self._laser_leg = self.frontend.add_leg(
            self.graph,
            key,
            odometry,
            distance_m,
            pending.departure,
            pending.waypoints,
            self._last_scan if self.wants_trail else None,
            trail,
            scan,
            None if leg is not None else self._departure_ref(),
            leg,
        )

    def start_leg(self) -> LaserLeg | None:
        if not self.wants_trail or self._last_scan is None:
            return None
        return self.frontend.start_leg(self._last_scan, self._departure_ref())

    def _departure_ref(self) -> ReferenceScan | None:
        """The departure's scan prepared for ICP when it is a node's first scan (prepared
        once for the leg and for the node's registrations, :meth:`_ref`), else None."""
        departed = self.current
        if (
            self.wants_trail
            and departed is not None
            and self._last_scan is not None
            and self._scans.get(departed) is self._last_scan
        ):
            return self._ref(departed)
        return None

    # ---------------------------------------------------------- new nodes
    @timed(MAP)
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
        self._placed_nodes.append(node)
        self._placed_keys = np.append(self._placed_keys, key)
        self._placed = np.vstack([self._placed, [[est.x(), est.y(), est.theta()]]])
        self.tree.mark_visited(node, map_id)
        self.node_key[node] = key
        # slam.register_legs "away": a leg from the parent along which laser odometry ran
        # joins the two already; the parent is matched again only after a leg from elsewhere.
        legs = self.cfg.slam.register_legs
        joined = legs == "away" and self._joined_to_parent(node, key)
        if self.cfg.slam.matching and key > 0 and legs != "none" and not joined:
            self._register_leg(node, key, scan, info)
        matched: set[int] = {node}
        if self.cfg.slam.matching and self.cfg.slam.chance_loops and key > 0:
            self._chance_loop(node, key, scan, info)
        if self.cfg.slam.matching and key > 0:
            matched |= {self.key_node[i] for i in self.graph.loop_partners(key)}
            if joined:
                matched.add(self.key_node[key - 1])
            self._register_neighbours(key, scan, info, matched)
        # The leg's odometry went into the graph with the first match that added a factor
        # (the matches are predicted without it, PoseGraph.catch_up); with none, it goes now.
        self._optimize()
        if self._refresh_due:
            self._refresh()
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
            maps |= self.atlas.maps_near(here, reach - self._local_half)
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
        fcfg = self.cfg.frontier
        # The merge is rendered a margin larger than the node's grid, so that a cell on the
        # grid's border is no frontier where another map knows what lies beyond it.
        pad = context_cells(fcfg, self.res)
        f = grid.frame
        big = GridFrame(
            f.resolution,
            (f.origin[0] - pad * f.resolution, f.origin[1] - pad * f.resolution),
            (f.shape[0] + 2 * pad, f.shape[1] + 2 * pad),
        )
        robot_xy = _apply(grid_pose.inverse(), (0.0, 0.0))
        merged = self._merged_around(self._grid_frame(node), robot_xy, maps, big)
        if fcfg.cross_check == "paper":
            found = detect_frontiers(grid, robot_xy, fcfg, merged=merged)
            self.count_drop("shorter than frontier.min_segment_m", found.n_dropped_small_segments)
            return found
        near = cv2.dilate(grid.free_mask().astype(np.uint8), np.ones((5, 5), np.uint8))
        cells = frontier_cells(merged, fcfg)[pad:-pad, pad:-pad] & near.astype(bool)
        segments, n_small, n_small_cells = segment_frontiers(cells, grid.frame, robot_xy, fcfg)
        self.count_drop("shorter than frontier.min_segment_m", n_small)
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

    def _nearby_members(self, node: int, maps: set[int]) -> list[int]:
        """Visited members of ``maps`` whose grids reach within two sensor ranges of ``node``.

        Found through the map DB's position arrays, so the work does not grow with the map
        even when ``maps`` holds one large merged map.
        """
        reach = 2.0 * self.cfg.sensor.max_range_m
        near = self.atlas.nodes_near(self.node_estimate(node), reach)
        return [k for k in near if self.atlas.node_map[k] in maps]

    def _visited_places(self, node: int, maps: set[int]) -> np.ndarray:
        """(k, 2) estimate-frame positions of the visited members of ``maps`` near ``node``."""
        places = [self.node_position(k) for k in self._nearby_members(node, maps)]
        return np.array(places, dtype=float).reshape(-1, 2)

    def _taken_mask(self, node: int, maps: set[int], frame: GridFrame) -> np.ndarray:
        """bool ``frame.shape`` (``node``'s grid frame): cells near a frontier already a target.

        The frontier cells of every unvisited child of the visited members of ``maps``
        (and of those retired because their frontier became known), grown by
        ``_OVERLAP_M``. Local: only nearby maps are looked at.
        """
        to_grid = self._grid_frame(node).inverse()
        nodes = self.tree.nodes
        fronts: list[np.ndarray] = []
        owners: list[int] = []
        for k in self._nearby_members(node, maps):
            mine = [
                child.frontier_xy
                for child in map(nodes.__getitem__, nodes[k].children)
                if child.frontier_xy is not None
                and child.state is not NodeState.VISITED
                and not (child.state is NodeState.RETIRED and child.retired_reason in _UNREACHABLE)
            ]
            if mine:
                fronts.append(np.concatenate(mine))
                owners.append(k)
        rc = np.zeros((0, 2), dtype=np.int64)
        if fronts:
            # Each member's frontiers in the grid frame, all members in one product: the
            # member's placement (grid <- member) repeated over its points.
            moves = np.array([to_grid.compose(self.node_estimate(k)).matrix() for k in owners])
            moves = np.repeat(moves, [len(f) for f in fronts], axis=0)
            xy = np.einsum("nij,nj->ni", moves[:, :2, :2], np.concatenate(fronts))
            rc = frame.xy_to_cell(xy + moves[:, :2, 2])
            rc = rc[frame.contains(rc)]
        r = max(1, math.ceil(_OVERLAP_M / frame.resolution - 1e-9))
        return _grown(frame.shape, rc, r)

    def _untargeted(self, node: int, maps: set[int], segments: list[Segment]) -> list[Segment]:
        """The segments that are not the frontier of an unvisited child seen again.

        A segment with at least ``_OVERLAP_FRACTION`` of its cells on :meth:`_taken_mask`
        is already a target of the tree (``neighbours`` mode).
        """
        if not segments:
            return segments
        taken = self._taken_mask(node, maps, self.atlas.grids[node].frame)
        kept = [
            s for s in segments if taken[s.cells[:, 0], s.cells[:, 1]].mean() < _OVERLAP_FRACTION
        ]
        self.count_drop("the frontier of an unvisited child already", len(segments) - len(kept))
        return kept

    @timed(PLANNING)
    def _register_children(self, node: int, info: Arrival, revisit: bool = False) -> None:
        """Register one child per frontier segment, with its predicted edge Edge-.

        ``paper``: every segment (one no path leads to is registered and retired at once).
        ``neighbours``: the segments :meth:`_untargeted` and :meth:`_worth_a_visit` keep,
        both at the first visit and at a revisit, where the node looks again with what its
        children's maps have brought.
        """
        maps = self._cross_check_maps(node)
        result = self._frontiers(node, maps)
        self.last_frontiers = result
        info.n_frontier_cells = int(result.mask.sum())
        info.n_segments = len(result.segments)
        grid_pose = self.atlas.grid_poses[node]
        grid = self.atlas.grids[node]
        segments = result.segments
        neighbours = self.cfg.frontier.cross_check == "neighbours"
        if neighbours:
            segments = self._untargeted(node, maps, segments)
        goals = [_apply(grid_pose, s.representative_xy) for s in segments]
        if not segments:
            return
        # Planned in the node's grid frame, the lattice its own map was built in, so the
        # thin strips a scan sees through a door at a slant are not resampled away. At a
        # first visit the robot stands at the node: the window is the one it decides in.
        robot_g = _apply(grid_pose.inverse(), (0.0, 0.0))
        if revisit:
            window = self._window(self._grid_frame(node), robot_g, maps)
        else:
            grid_est = self._grid_frame(node)
            robot = grid_est.between(self.estimate())
            window = self._planning_window(node, grid_est, robot, self._scans[node])
            self._arrival_window = window
        paths = self._plan_many(
            window,
            robot_g,
            [s.representative_xy for s in segments],
            [grid.frame.cell_to_xy(s.cells) for s in segments],
        )
        todo: Sequence[tuple[Segment, tuple[float, float], Path | None]]
        todo = list(zip(segments, goals, paths, strict=True))
        if neighbours:
            todo = self._worth_a_visit(node, maps, window, todo, info)
        else:
            todo = self._not_stood_at(node, maps, todo)
        for seg, goal, path in todo:
            x, y = goal
            cells_xy = transform_xy(grid_pose, grid.frame.cell_to_xy(seg.cells))
            distance = path.length_m if path is not None else math.inf
            edge = PredictedEdge(gtsam.Pose2(x, y, math.atan2(y, x)), distance)
            child = self.tree.add_child(node, edge, frontier_xy=cells_xy)
            info.n_new_children += 1
            if path is None:
                self._retire(child.id, "unreachable from its parent", info)
            else:
                if not revisit:
                    self._arrival_paths[child.id] = path
                self._legs[child.id] = transform_xy(grid_pose, path.waypoints_xy)

    def _not_stood_at(
        self,
        node: int,
        maps: set[int],
        todo: Sequence[tuple[Segment, tuple[float, float], Path | None]],
    ) -> list[tuple[Segment, tuple[float, float], Path | None]]:
        """``paper`` mode's one rule beyond Sec. 3.1: a segment whose path ends where a node
        of the merged maps already stood is not registered. The robot scanned from there and
        the frontier stayed (behind a door it cannot pass, say); registering it again would
        send the robot back and forth without end."""
        places = self._visited_places(node, maps)
        if not len(places):
            return list(todo)
        est_grid = self._grid_frame(node)
        kept = []
        for seg, goal, path in todo:
            if path is not None:
                end = _apply(est_grid, path.waypoints_xy[-1])
                if np.hypot(*(places - end).T).min() < _SAME_PLACE_M:
                    self.count_drop("its goal is where a node already stood")
                    continue
            kept.append((seg, goal, path))
        return kept

    def _worth_a_visit(
        self,
        node: int,
        maps: set[int],
        window: OccupancyGrid,
        todo: Sequence[tuple[Segment, tuple[float, float], Path | None]],
        info: Arrival,
    ) -> list[tuple[Segment, tuple[float, float], Path]]:
        """The segments worth a child of their own (``neighbours`` mode), nearest first.

        Register only what the robot can get to see from a new place: not a segment no
        path leads to, nor one whose goal is where a nearby node already stood (it stayed
        unknown from there, so it is not observable from where the robot can get; this
        also stops a frontier being chased from node to node), nor one that the scan at
        the goal of a nearer kept segment is predicted to reveal: at least
        ``_SEEN_FRACTION`` of its cells within ``_SEEN_RANGE`` of the sensor range of that
        goal, in line of sight through cells not known occupied (DFS goes to the nearer one
        first; what it does not reveal, the node finds again at its revisit).
        """
        places = self._visited_places(node, maps)
        est_grid = self._grid_frame(node)
        occupied = window.occupied_mask()
        reach = _SEEN_RANGE * self.cfg.sensor.max_range_m / window.resolution
        grid = self.atlas.grids[node]
        kept: list[tuple[Segment, tuple[float, float], Path]] = []
        extra = info.extra
        ranked = sorted(
            ((s, g, p) for s, g, p in todo if p is not None), key=lambda t: (t[2].length_m, t[1])
        )
        extra["n_unreachable"] = extra.get("n_unreachable", 0) + len(todo) - len(ranked)
        self.count_drop("no path to it", len(todo) - len(ranked))
        for seg, goal, path in ranked:
            end = _apply(est_grid, path.waypoints_xy[-1])
            if len(places) and np.hypot(*(places - end).T).min() < _SAME_PLACE_M:
                extra["n_seen_from_there"] = extra.get("n_seen_from_there", 0) + 1
                self.count_drop("its goal is where a node already stood")
                continue
            cells = window.frame.xy_to_cell(grid.frame.cell_to_xy(seg.cells))
            if _seen_from_any(occupied, cells, [k[2].goal_rc for k in kept], reach):
                extra["n_seen_from_sibling"] = extra.get("n_seen_from_sibling", 0) + 1
                self.count_drop("in view of a nearer sibling's goal")
                continue
            kept.append((seg, goal, path))
        return kept

    # ------------------------------------------------------------ revisits
    @timed(SLAM)
    def _revisit(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        """Arrival at a visited node (child to parent): the induced loop closure.

        In ``neighbours`` mode the node then looks for frontiers again, with what its
        children's maps (merged or only nearby) have brought, whether the loop closed or not.
        """
        child = self.current
        assert child is not None
        self.previous = child
        self.graph.optimize()
        if self.cfg.slam.matching:
            match = self._match(node, key, scan)
            if match is None or not match.ok:
                info.loop_score = match.score if match is not None else float("nan")
            else:
                self.graph.add_loop(
                    self.node_key[node], key, match.pose, match.covariance, match.floor
                )
                self.graph.optimize()
                if node != child:
                    self._close(node, [node, child], None, "induced", match, key, info)
                else:  # back at the node it left (a leg that stopped short): no loop to merge
                    self._refresh()
            matched = {node} | {self.key_node[i] for i in self.graph.loop_partners(key)}
            self._register_neighbours(key, scan, info, matched)
        if self.cfg.frontier.cross_check == "neighbours":
            self._register_children(node, info, revisit=True)

    def _joined_to_parent(self, node: int, key: int) -> bool:
        """Arrival ``key`` at the new ``node`` ended a leg that set off from the node's parent
        with laser odometry along it (scans along the leg, :meth:`_add_leg`): the leg's
        factor is then a registration of the two scans already."""
        parent = self.tree.nodes[node].parent
        if key == 0 or not self._laser_leg or parent is None:
            return False
        return self.key_node[key - 1] == parent

    @timed(SLAM)
    def _register_leg(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        """A second measurement of the leg's Edge+: the new node's scan against its parent's map.

        The child lies within sensor range of its parent (it was a frontier of the parent's
        map), so the two views overlap; a verified match adds a robust factor parent -> child
        to the graph. It is not a loop closure: no maps are merged.
        """
        parent = self.tree.nodes[node].parent
        if parent is None or parent not in self.node_key:
            return
        match = self._match(parent, key, scan)
        if match is None or not match.ok:
            return
        self.graph.add_loop(self.node_key[parent], key, match.pose, match.covariance, match.floor)
        self.graph.optimize()
        # The map DB follows once the arrival's registrations are all in (one pass over the
        # graph's poses instead of one after each): until then only the matches read poses,
        # from the graph itself (the DB's positions only narrow the candidates, by a margin
        # of a local map's reach).
        self._refresh_due = True
        info.extra["leg_match_score"] = match.score

    @timed(SLAM)
    def _chance_loop(self, node: int, key: int, scan: Scan, info: Arrival) -> None:
        """A new node that lands where a visited node already is: verify by scan match."""
        parent = self.tree.nodes[node].parent
        near = self._visited_near(key, self.cfg.slam.chance_gate_m, {node, parent})
        for other in near[:3]:
            match = self._match(other, key, scan)
            if match is None or not match.ok:
                continue
            self.graph.add_loop(
                self.node_key[other], key, match.pose, match.covariance, match.floor
            )
            self.graph.optimize()
            seq = self.tree.shortest_sequence(other, node, _Positions(self))
            if seq is None:
                seq = [other, node]
            self._close(other, seq, node, "chance", match, key, info)
            return

    @timed(SLAM)
    def _match(self, node: int, key: int, scan: Scan) -> LoopMeasurement | None:
        """Match the arrival scan against ``node``'s map: where is the robot in its frame?

        :meth:`FrontEnd.match`: a correlative search of the node's own grid over the prior's
        window, polished by ICP against the node's scan; or, when the prior is narrower than
        ICP's basin (``slam.icp_first``), ICP alone from the pose graph's prediction."""
        ref = self.node_estimate(node)

        def grid() -> tuple[MatchMap, gtsam.Pose2]:
            # Rendered in the estimate frame, whose cell lattice the node grids share, so the
            # reference is not resampled by the node's heading. The node's own grid only: a
            # merged map carries the residual errors of every merge, and matching against it
            # would fold them into the loop measurement.
            frame = GridFrame.around((ref.x(), ref.y()), self._local_half + 2.0, self.res)
            rendered = self.atlas.render([(node, ref)], gtsam.Pose2(), frame)
            return self._match_map(node, rendered), gtsam.Pose2()

        return self.frontend.match(
            self.graph,
            self.node_key[node],
            key,
            scan,
            lambda: self._ref(node) if node in self._scans else None,
            ref,
            grid,
            self.cfg.grid.hit_extension_m,
        )

    def _match_map(self, node: int, grid: OccupancyGrid) -> MatchMap:
        """``grid`` (``node``'s own grid rendered for a match) prepared for the correlative
        matcher (its likelihood fields): kept for the nodes matched last (:class:`MatchMaps`)
        and reused while the render is the same, cell for cell (a node's grid never changes;
        the render changes only when a correction moves the node by enough to shift a cell)."""
        return self._match_maps.get(
            node,
            lambda: prepare_map(grid, self.cfg.slam.match_window_max_m),
            lambda mm: (
                mm.grid.frame != grid.frame or not np.array_equal(mm.grid.logodds, grid.logodds)
            ),
        )

    def _ref(self, node: int) -> ReferenceScan:
        """``node``'s own scan prepared for ICP (made on first use)."""
        ref = self._refs.get(node)
        if ref is None:
            ref = self._refs[node] = prepare(self._scans[node].points())
        return ref

    @timed(SLAM)
    def _register_neighbours(self, key: int, scan: Scan, info: Arrival, skip: set[int]) -> None:
        """Register arrival ``key`` by ICP with the nearest visited nodes not in ``skip``.

        Up to ``slam.neighbour_matches`` nodes whose estimates lie within
        ``slam.neighbour_range_m``, from the graph's prediction; each registration that
        passes ICP's checks and the chi-square gate adds a robust factor (not a loop closure:
        no maps are merged). The candidates come from the map DB's position arrays, so the
        work depends on the nodes near the robot, not on the size of the map.
        """
        s = self.cfg.slam
        if not s.icp or s.neighbour_matches == 0:
            return
        near = self._visited_near(key, s.neighbour_range_m, skip)[: s.neighbour_matches]
        refs = [(self.node_key[k], self._ref(k)) for k in near]
        added = self.frontend.register_with(self.graph, key, scan.points(), refs)
        if added:
            self.graph.optimize()
            self._refresh()
        info.extra["neighbour_factors"] = added

    def _visited_near(
        self, key: int, radius_m: float, exclude: AbstractSet[int | None]
    ) -> list[int]:
        """Visited nodes not in ``exclude`` whose estimates lie within ``radius_m`` of arrival
        ``key``'s, nearest first (then by id). Found through the map DB's position arrays: the
        work depends on the nodes near the robot, not on the size of the map."""
        est = self.graph.pose(key)
        cands = []
        for k in self.atlas.nodes_near(est, 0.0):
            if k in exclude or k not in self.node_key:
                continue
            p = self.node_estimate(k)
            d = math.hypot(p.x() - est.x(), p.y() - est.y())
            if d <= radius_m:
                cands.append((d, k))
        return [k for _, k in sorted(cands)]

    @timed(MAP)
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
        m1_before = self.atlas.node_map[sequence[0]]
        moving = {self.atlas.node_map[n] for n in sequence} - {m1_before}
        moved = [k for mid in sorted(moving) for k in self.atlas.maps[mid].nodes]
        m1 = self.atlas.merge_loop(sequence, relative)
        for k in moved:  # only the members of the maps merged in change map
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
        # Only the loop's nodes near the robot are looked at now; a node farther away is looked
        # at when the robot next arrives there (:meth:`_decide`), so the work of a step stays
        # bounded however long the loop sequence is.
        here = self.estimate()
        reach = 2.0 * self.cfg.sensor.max_range_m
        for n in sequence:
            p = self.node_estimate(n)
            if math.hypot(p.x() - here.x(), p.y() - here.y()) <= reach:
                info.n_retired += self._revalidate(n)

    @timed(MAP)
    def _refresh(self) -> None:
        """Bring the map DB's node poses up to the pose graph's, for the nodes that moved.

        One array from GTSAM, compared with what the map DB holds: only nodes that moved
        (:func:`~explore_slam.slam.pose_graph.moved_rows`) are rewritten (a loop moves the
        nodes near it; the rest of a large map stays put), so the work follows the
        correction, not the size of the map.
        """
        self._refresh_due = False
        if not self._placed_nodes:
            return
        est = self.graph.pose_array()[self._placed_keys]
        moved = moved_rows(est, self._placed)
        if moved.size == 0:
            return
        self.atlas.refresh({self._placed_nodes[i]: gtsam.Pose2(*map(float, est[i])) for i in moved})
        self._placed[moved] = est[moved]

    # ------------------------------------------------------------- deciding
    def _grid_frame(self, node: int) -> gtsam.Pose2:
        """Pose of ``node``'s grid frame in the estimate frame (its map's cell lattice).

        Windows are rendered in this frame: the node's own grid lands cell for cell, and
        the other grids move only by the corrections the pose graph has made since.
        """
        return self.node_estimate(node).compose(self.atlas.grid_poses[node])

    def _window(
        self, frame_pose: gtsam.Pose2, center: tuple[float, float], maps: set[int]
    ) -> OccupancyGrid:
        """The merged ``maps`` over the ``explorer.window_m`` square around ``center`` (metres,
        in the frame ``frame_pose``), a copy the caller may change. A step asks for the same
        window more than once (its frontiers, its children's paths, then its re-validation);
        the render is kept while the map DB is unchanged (:attr:`Atlas.version`), so it is
        made once."""
        return self._window_render(frame_pose, center, maps).copy()

    def _window_render(
        self, frame_pose: gtsam.Pose2, center: tuple[float, float], maps: set[int]
    ) -> OccupancyGrid:
        """The kept render of :meth:`_window` itself (not to be changed)."""
        key = self._window_key(frame_pose, center, maps)
        if self._window_cache is None or self._window_cache[0] != key:
            frame = self._window_frame(center)
            self._window_cache = (key, self.atlas.render_maps(maps, frame_pose, frame))
        return self._window_cache[1]

    def _merged_around(
        self,
        frame_pose: gtsam.Pose2,
        center: tuple[float, float],
        maps: set[int],
        frame: GridFrame,
    ) -> OccupancyGrid:
        """The merged ``maps`` over ``frame`` (in the frame ``frame_pose``), cut out of the
        window around ``center`` (:meth:`_window`) when that covers it: the node's frontiers
        and its paths then come from one render. Rendered alone otherwise (a window smaller
        than a local map and its margin). The cut is cell for cell the render of ``frame``:
        both lie on the estimate frame's lattice and every cell is resampled on its own."""
        return self._cut(self._window_render(frame_pose, center, maps), frame_pose, maps, frame)

    def _cut(
        self, window: OccupancyGrid, frame_pose: gtsam.Pose2, maps: set[int], frame: GridFrame
    ) -> OccupancyGrid:
        """``frame`` cut out of ``window`` (the merged ``maps`` rendered in the frame
        ``frame_pose``), or rendered alone where ``window`` does not cover it."""
        try:
            dr, dc = lattice_offset(frame, window.frame)
        except ValueError:
            return self.atlas.render_maps(maps, frame_pose, frame)
        rows, cols = frame.shape
        cut = window.logodds[dr : dr + rows, dc : dc + cols].copy()
        return OccupancyGrid(cut, frame, self.cfg.grid)

    def _window_key(
        self, frame_pose: gtsam.Pose2, center: tuple[float, float], maps: set[int]
    ) -> tuple[object, ...]:
        frame = self._window_frame(center)
        return (
            self.atlas.version,
            frozenset(maps),
            (frame_pose.x(), frame_pose.y(), frame_pose.theta()),
            (frame.origin, frame.shape),
        )

    def _window_frame(self, center: tuple[float, float]) -> GridFrame:
        return GridFrame.around(center, self.cfg.explorer.window_m / 2, self.res)

    @timed(PLANNING)
    def _revalidate(self, node: int) -> int:
        """Retire unvisited children of ``node`` whose frontier is now known (after merges).

        A child stays while at least ``frontier.min_cells`` of its frontier cells lie
        within two cells of a frontier cell of the merged maps in ``node``'s window
        (:meth:`_window`). Only the region around those cells is rendered and looked at (cut
        from the window when that is rendered already): the frontier there is the window's,
        cell for cell (:func:`~explore_slam.frontier.frontier_cells` of a region)."""
        children = self.tree.unvisited_children(node)
        if not children:
            return 0
        grid_pose = self.atlas.grid_poses[node]
        robot_g = _apply(grid_pose.inverse(), (0.0, 0.0))
        frame_pose, maps = self._grid_frame(node), self._cross_check_maps(node)
        window = self._window_frame(robot_g)
        to_grid = grid_pose.inverse()
        cells = []
        for child in children:
            assert child.frontier_xy is not None
            rc = window.xy_to_cell(transform_xy(to_grid, child.frontier_xy))
            cells.append(rc[window.contains(rc)])
        near = self._frontier_near(frame_pose, robot_g, maps, np.vstack(cells))
        fewest = self.cfg.frontier.min_cells(window.resolution)
        retired = 0
        for child, rc in zip(children, cells, strict=True):
            if not len(rc):
                continue
            if int(near[rc[:, 0], rc[:, 1]].sum()) < fewest:
                self._retire(child.id, "frontier known after a merge")
                retired += 1
        return retired

    def _frontier_near(
        self,
        frame_pose: gtsam.Pose2,
        center: tuple[float, float],
        maps: set[int],
        cells: np.ndarray,
    ) -> np.ndarray:
        """bool, the shape of the window around ``center`` (:meth:`_window`): within two cells
        of a frontier cell of the merged ``maps``; exact at ``cells`` ((k, 2) window cells),
        not looked at far from them."""
        window = self._window_frame(center)
        out = np.zeros(window.shape, dtype=bool)
        if not len(cells):
            return out
        rows, cols = window.shape
        grow = 2  # the 5 x 5 neighbourhood read at each cell
        r0, r1, c0, c1 = box_around(cells, grow, (rows, cols))
        pad = context_cells(self.cfg.frontier, self.res)  # what the frontier test reads around them
        s0, t0 = max(r0 - pad, 0), max(c0 - pad, 0)
        s1, t1 = min(r1 + pad, rows), min(c1 + pad, cols)
        res = window.resolution
        part = GridFrame(
            res,
            (window.origin[0] + t0 * res, window.origin[1] + s0 * res),
            (s1 - s0, t1 - t0),
        )
        cache = self._window_cache
        if cache is not None and cache[0] == self._window_key(frame_pose, center, maps):
            merged = self._cut(cache[1], frame_pose, maps, part)
        else:
            merged = self.atlas.render_maps(maps, frame_pose, part)
        roi = (r0 - s0, r1 - s0, c0 - t0, c1 - t0)
        found = frontier_cells(merged, self.cfg.frontier, roi).view(np.uint8)
        out[s0:s1, t0:t1] = cv2.dilate(found, np.ones((5, 5), np.uint8)).view(bool)
        return out

    @timed(PLANNING)
    def _decide(self, info: Arrival, scan: Scan | None = None) -> Decision:
        """The modified DFS (Sec. 4.1): down to the nearest reachable unvisited child by Edge-
        distance, else up to the parent while an ancestor still has an unvisited child.

        Beyond the paper, so that the run ends only when the map is explored: with no
        unvisited child left on the way up, the robot goes, visited node by visited node
        (A* over Edge+), to the parent of the nearest unvisited node elsewhere in the tree;
        and when the whole tree is exhausted, the completion check looks at the assembled
        map once and registers the nearest reachable frontier it finds as a child of the
        visited node nearest to it (:meth:`_continue`). Done when nothing is left.
        """
        node = self.current
        assert node is not None
        if self._arrival_window is None:  # (children registered just now are current)
            info.n_retired += self._revalidate(node)
        here = self.estimate()
        grid_est = self._grid_frame(node)
        grid_pose = self.atlas.grid_poses[node]
        robot_local = grid_est.between(here)
        window = self._planning_window(node, grid_est, robot_local, scan)
        to_grid = grid_pose.inverse()
        start = (robot_local.x(), robot_local.y())
        while True:
            children = sorted(self.tree.unvisited_children(node), key=_by_edge_minus)
            for child in children:
                assert child.edge_minus is not None
                path = self._arrival_paths.get(child.id)
                if path is None or window is not self._arrival_window:
                    goal = grid_pose.transformTo(child.edge_minus.pose.translation())
                    region = None
                    if child.frontier_xy is not None:
                        region = transform_xy(to_grid, child.frontier_xy)
                    path = self._plan(window, start, (float(goal[0]), float(goal[1])), region)
                if path is None:
                    self._retire(child.id, "unreachable", info)
                    continue
                return self._go(DOWN, child.id, path, grid_est, here)
            parent = self.tree.nodes[node].parent
            if parent is not None and self._pending_above(node):
                if self.cfg.explorer.returns != "hops":
                    leap = self._leap(node, info, scan, grid_est, robot_local, here)
                    if leap is not None:
                        return leap
                    if not self._pending_above(node):
                        continue  # what was left above is known now: look elsewhere
                return self._up(node, parent, window, start, grid_est, here, scan)
            target = self._unvisited_elsewhere(here)
            if target is None:
                onward = self._continue(info, here)
                if onward is not None:
                    return onward
                return Decision(DONE, departure=here, reason="no frontier left")
            t_parent = self.tree.nodes[target].parent
            assert t_parent is not None
            if t_parent == node:
                continue  # a child of this node: the DFS rule takes it
            seq = self.tree.shortest_sequence(node, t_parent, _Positions(self))
            if seq is not None and len(seq) >= 2:
                hop = seq[1]
                hop_local = grid_est.between(self.node_estimate(hop))
                path = self._plan(window, start, (hop_local.x(), hop_local.y()))
                if path is not None:
                    return self._go(VIA, hop, path, grid_est, here)
                if hop == parent:
                    return self._up(node, parent, window, start, grid_est, here, scan)
            self._retire(target, "no route to its parent", info)

    def _planning_window(
        self,
        node: int,
        grid_est: gtsam.Pose2,
        robot_local: gtsam.Pose2,
        scan: Scan | None,
        span: tuple[tuple[float, float], float, set[int]] | None = None,
    ) -> OccupancyGrid:
        """The merged maps around the robot in ``node``'s grid frame, with the arrival scan.

        The arrival scan, placed at the robot's estimate, goes into the planning window too:
        obstacles right around the robot are then where its sensor sees them, even when the
        estimate is off against the maps (after a contact, say). ``span`` (centre, half side,
        maps) gives another window than the one around the robot (a direct return's).
        """
        kept = self._arrival_window
        if span is None and kept is not None and scan is not None and node == self.current:
            # This arrival's window, built once for the children's paths (same node, same
            # estimate: the graph is not optimised between).
            return kept
        if span is None:
            maps = self._cross_check_maps(node)
            parent = self.tree.nodes[node].parent
            if parent is not None:
                maps.add(self.atlas.node_map[parent])
            window = self._window(grid_est, (robot_local.x(), robot_local.y()), maps)
        else:
            center, half, maps = span
            frame = GridFrame.around(center, half, self.res)
            window = self.atlas.render_maps(maps, grid_est, frame)
        if scan is not None:
            overlay(window, robot_local, scan, self.cfg.grid)
        self.last_window, self.last_window_pose = window, grid_est
        return window

    def _plan(
        self,
        window: OccupancyGrid,
        start: tuple[float, float],
        goal: tuple[float, float],
        region: np.ndarray | None = None,
    ) -> Path | None:
        """:func:`~explore_slam.navigation.plan` on the most cautious mask that reaches the goal
        (:func:`~explore_slam.completion.safe_masks`: the disc off unknown cells with the
        clearance margin, then the tight margin, then wherever the disc fits)."""
        radius = self.cfg.motion.robot_radius_m
        nav = self.cfg.navigation
        for _, mask in self._safe_masks(window):
            path = plan(window, start, goal, radius, nav, traversable=mask, region_xy=region)
            if path is not None:
                return path
        return None

    def _safe_masks(self, window: OccupancyGrid) -> Iterator[tuple[str, np.ndarray]]:
        """:func:`~explore_slam.completion.safe_masks` of ``window``, each tier built once per
        window: a decision plans on one window several times (its children, its tour, the
        way up). The window must not change once planned on (none does)."""
        if self._masks is None or self._masks[0] is not window:
            radius = self.cfg.motion.robot_radius_m
            tiers = safe_masks(window.tristate(), self.res, radius, self.cfg.navigation)
            self._masks = (window, [], tiers)
        _, made, tiers = self._masks
        i = 0
        while True:
            if i == len(made):
                tier = next(tiers, None)
                if tier is None:
                    return
                made.append(tier)
            yield made[i]
            i += 1

    def _plan_many(
        self,
        window: OccupancyGrid,
        start: tuple[float, float],
        goals: list[tuple[float, float]],
        regions: list[np.ndarray | None],
    ) -> list[Path | None]:
        """:meth:`_plan` to each goal from one start: each on the most cautious mask that
        reaches it, one field per mask."""
        radius = self.cfg.motion.robot_radius_m
        out: list[Path | None] = [None] * len(goals)
        if not goals:
            return out
        for _, mask in self._safe_masks(window):
            todo = [i for i, p in enumerate(out) if p is None]
            found = plan_many(
                window,
                start,
                [goals[i] for i in todo],
                radius,
                self.cfg.navigation,
                regions_xy=[regions[i] for i in todo],
                traversable=mask,
            )
            for i, path in zip(todo, found, strict=True):
                out[i] = path
            if all(p is not None for p in out):
                break  # before the next mask is made: a window's looser masks cost as much
        return out

    def _up(
        self,
        node: int,
        parent: int,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
        here: gtsam.Pose2,
        scan: Scan | None = None,
    ) -> Decision:
        """Up to the parent: the shortest path in the window; after a leg from here that
        stopped short, the shortest path on the whole map, with the arrival ``scan`` over it
        and off the returns that stopped earlier legs (:meth:`Strategy.path_on_map`,
        :meth:`stop_marks`); else the leg down retraced."""
        parent_local = grid_est.between(self.node_estimate(parent))
        path = self._plan(window, start, (parent_local.x(), parent_local.y()))
        if path is not None:
            return self._go(UP, parent, path, grid_est, here)
        leg = self._legs.get(node)
        parent_est = self.node_estimate(parent)
        # After a leg from here that stopped short on the way the window knew, the whole map
        # may show another.
        found = (
            self.path_on_map(here, (parent_est.x(), parent_est.y()), scan, self.stop_marks())
            if self.stopped_short
            else None
        )
        if found is not None:
            (pts, length), reason = found, "on the whole map"
        else:
            if leg is not None and len(leg) >= 2:
                back = np.array([parent_est.transformFrom(gtsam.Point2(*p)) for p in leg[::-1]])
                pts = self._retraced_from(back, here, window, start, grid_est, scan)
            else:
                pts = np.array([[here.x(), here.y()], [parent_est.x(), parent_est.y()]])
            length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
            reason = "retraced"
        return Decision(
            UP,
            waypoints=pts,
            departure=here,
            target=parent,
            goal_xy=(parent_est.x(), parent_est.y()),
            path_length_m=length,
            reason=reason,
        )

    def _retraced_from(
        self,
        back: np.ndarray,
        here: gtsam.Pose2,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
        scan: Scan | None = None,
    ) -> np.ndarray:
        """Waypoints (estimate frame) from the robot along ``back`` (the leg down, reversed:
        ``(k, 2)`` from its end to the parent) to the parent.

        From where the robot is on it: a leg that stopped short left the robot before the
        leg's end, and it goes back from there, not on to the end first. A robot farther
        than its radius from the leg (it never got there: a leg up that stopped short counts
        as arrived) first takes the shortest path in the window to the leg's nearest point;
        with none there, the shortest path on the whole map to the parent, the arrival
        ``scan`` over it (:meth:`Strategy.path_on_map`); else straight on to the leg's second
        point."""
        xy = np.array([here.x(), here.y()])
        near = self.cfg.motion.robot_radius_m
        rest, gap = _rest_of(back, xy, near)
        if gap <= near:
            return np.vstack([xy, rest])
        local = grid_est.inverse().transformFrom(gtsam.Point2(*rest[0]))
        path = self._plan(window, start, (float(local[0]), float(local[1])))
        if path is not None:
            to = transform_xy(grid_est, path.waypoints_xy)
            return np.vstack([xy, to[1:], rest[1:]])
        goal = (float(back[-1, 0]), float(back[-1, 1]))
        found = self.path_on_map(here, goal, scan, self.stop_marks())
        if found is not None:  # out of the window's reach: on the whole map, to the parent
            return found[0]
        return np.vstack([xy, back[1:]])

    def _leap(
        self,
        node: int,
        info: Arrival,
        scan: Scan | None,
        grid_est: gtsam.Pose2,
        robot_local: gtsam.Pose2,
        here: gtsam.Pose2,
    ) -> Decision | None:
        """A direct return (``explorer.returns = direct``): where the DFS would go up node by
        node, drive the shortest known path to where that walk leads.

        The ancestors are taken nearest first, each with the retirement it would make on
        arrival (:meth:`_revalidate`); the first with an unvisited child is the walk's end,
        and its child nearest by Edge- (the DFS rule) the goal. When no path to the child is
        found within reach, the robot drives to the farthest ancestor up to there that it
        reaches. None when neither is found (the caller goes up to the parent).
        """
        chain: list[int] = []  # the ancestors walked so far, nearest first
        for a in self.tree.walk_up(node):
            chain.append(a)
            depth = len(chain) - 1
            info.n_retired += self._revalidate(a)
            children = self.tree.unvisited_children(a)
            if not children:
                continue
            child = min(children, key=_by_edge_minus)
            if self.cfg.explorer.returns == "direct":
                xy, region = self._goal_and_region(child, grid_est)
                path = self._plan_within(node, grid_est, robot_local, xy, scan, region)
                if path is not None:
                    decision = self._go(DOWN, child.id, path, grid_est, here)
                    decision.reason = "direct"
                    return decision
            lowest = 1 if self.cfg.explorer.returns == "direct" else 0
            for b in reversed(chain[lowest : depth + 1]):
                b_local = grid_est.between(self.node_estimate(b))
                b_xy = (b_local.x(), b_local.y())
                path = self._plan_within(node, grid_est, robot_local, b_xy, scan)
                if path is not None:
                    decision = self._go(UP, b, path, grid_est, here)
                    decision.reason = "direct"
                    return decision
            return None
        return None

    def _goal_and_region(
        self, child: Node, grid_est: gtsam.Pose2
    ) -> tuple[tuple[float, float], np.ndarray | None]:
        """A child's target and frontier cells (``(k, 2)``) in the window frame ``grid_est``."""
        assert child.parent is not None and child.edge_minus is not None
        to_window = grid_est.between(self.node_estimate(child.parent))
        goal = to_window.transformFrom(child.edge_minus.pose.translation())
        region = None
        if child.frontier_xy is not None:
            region = transform_xy(to_window, child.frontier_xy)
        return (float(goal[0]), float(goal[1])), region

    def _plan_within(
        self,
        node: int,
        grid_est: gtsam.Pose2,
        robot_local: gtsam.Pose2,
        goal: tuple[float, float],
        scan: Scan | None,
        region: np.ndarray | None = None,
    ) -> Path | None:
        """:meth:`_plan` from the robot (``robot_local``) to ``goal`` (``node``'s grid frame)
        in a window of the maps around both, of side ``window_m`` up to twice that; None when
        the two lie too far apart for it, or no path is found."""
        start = (robot_local.x(), robot_local.y())
        side = self.cfg.explorer.window_m
        margin = side / 4
        lo = np.minimum(start, goal) - margin
        hi = np.maximum(start, goal) + margin
        half = max(side / 2, float(np.max(hi - lo)) / 2)
        if half > side:
            return None
        center = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)
        c_est = grid_est.transformFrom(gtsam.Point2(*center))
        maps = self.atlas.maps_near(gtsam.Pose2(c_est[0], c_est[1], 0.0), half * math.sqrt(2))
        window = self._planning_window(node, grid_est, robot_local, scan, (center, half, maps))
        return self._plan(window, start, goal, region)

    def _pending_above(self, node: int) -> bool:
        """Whether an ancestor of ``node`` still has an unvisited child (the DFS goes up)."""
        return any(map(self.tree.has_unvisited_child, self.tree.walk_up(node)))

    def _unvisited_elsewhere(self, here: gtsam.Pose2) -> int | None:
        """The unvisited node the robot heads for when none is left on its way up: the one
        chosen last while it is still unvisited, else the nearest (:meth:`_nearest_unvisited`).
        Kept, so that a robot between two of them does not turn back at every hop because the
        other has come nearer."""
        kept = self._elsewhere
        if kept is None or self.tree.nodes[kept].state is not NodeState.UNVISITED:
            self._elsewhere = kept = self._nearest_unvisited(here)
        return kept

    def _nearest_unvisited(self, here: gtsam.Pose2) -> int | None:
        """The unvisited node whose target lies nearest to the robot (then the lowest id)."""
        best: tuple[float, int] | None = None
        for n in self.tree:
            if n.state is not NodeState.UNVISITED:
                continue
            x, y = self.node_position(n.id)
            key = (math.hypot(x - here.x(), y - here.y()), n.id)
            if best is None or key < best:
                best = key
        return None if best is None else best[1]

    def _continue(self, info: Arrival, here: gtsam.Pose2) -> Decision | None:
        """The tree is exhausted: the nearest frontier the completion check finds left in the
        assembled map (:meth:`Strategy.onward`) becomes a child of the visited node nearest
        to its approach, and the robot goes down to it on the path the check's map gives.
        None when nothing is left."""
        onward = self.onward(here)
        if onward is None:
            return None
        gx, gy = onward.goal_xy
        d = np.hypot(self._placed[:, 0] - gx, self._placed[:, 1] - gy)
        at = self._placed_nodes[int(np.argmin(d))]
        at_est = self.node_estimate(at)
        rel = at_est.transformTo(gtsam.Point2(gx, gy))
        local = transform_xy(at_est.inverse(), onward.frontier_xy())
        edge = PredictedEdge(
            gtsam.Pose2(float(rel[0]), float(rel[1]), math.atan2(rel[1], rel[0])),
            float(np.hypot(rel[0], rel[1])),
        )
        child = self.tree.add_child(at, edge, frontier_xy=local.reshape(-1, 2))
        info.n_new_children += 1
        self.events.append(f"node {child.id} registered at node {at} by the completion check")
        return Decision(
            DOWN,
            waypoints=onward.waypoints,
            departure=here,
            target=child.id,
            goal_xy=(gx, gy),
            path_length_m=onward.length_m,
            reason="completion check",
        )

    def _retire(self, node: int, reason: str, info: Arrival | None = None) -> None:
        self.tree.retire(node, reason)
        self.count_retired(reason, node)
        if info is not None:
            info.n_retired += 1

    def _go(
        self, kind: str, target: int, path: Path, frame: gtsam.Pose2, here: gtsam.Pose2
    ) -> Decision:
        pts = transform_xy(frame, path.waypoints_xy)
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


def _rest_of(way: np.ndarray, xy: np.ndarray, near_m: float) -> tuple[np.ndarray, float]:
    """What is left of the polyline ``way`` (``(k, 2)``, k >= 2) from its point nearest to
    ``xy``: the waypoints on from that point (which begin with it), and its distance. Within
    ``near_m`` of the first segment, the robot stands where the way begins: ``way[1:]``."""
    a, b = way[:-1], way[1:]
    ab = b - a
    t = np.clip(((xy - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12), 0, 1)
    foot = a + t[:, None] * ab
    gap = np.hypot(*(foot - xy).T)
    k = int(np.argmin(gap))
    if k == 0 and gap[0] <= near_m:
        return way[1:], float(gap[0])
    return np.vstack([foot[k], way[k + 1 :]]), float(gap[k])


def _grown(shape: tuple[int, int], rc: np.ndarray, r: int) -> np.ndarray:
    """bool ``shape``: the cells ``rc`` ((k, 2) rows and columns inside it) grown by an
    elliptic kernel of radius ``r`` cells (``cv2.dilate``). Only the box of the cells and the
    kernel's reach is worked on: no cell farther lies within reach of one."""
    mask = np.zeros(shape, dtype=np.uint8)
    if not len(rc):
        return mask.view(bool)
    mask[rc[:, 0], rc[:, 1]] = 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    r0, r1, c0, c1 = box_around(rc, r, shape)
    mask[r0:r1, c0:c1] = cv2.dilate(mask[r0:r1, c0:c1], kernel)
    return mask.view(bool)


def _by_edge_minus(child: Node) -> tuple[float, int]:
    """The DFS's order of a node's children: nearest by Edge- distance, then the lower id."""
    return (child.edge_minus.distance_m if child.edge_minus else math.inf, child.id)


def _seen_from_any(
    occupied: np.ndarray,
    cells: np.ndarray,
    eyes: Sequence[tuple[int, int]],
    reach_cells: float,
) -> bool:
    """Whether a scan from any of ``eyes`` (window cells) is predicted to reveal a segment's
    ``cells``: at least ``_SEEN_FRACTION`` of them seen (:func:`_visible_fraction`)."""
    return any(
        _visible_fraction(occupied, eye, cells, reach_cells) >= _SEEN_FRACTION for eye in eyes
    )


def _visible_fraction(
    occupied: np.ndarray, eye: tuple[int, int], cells: np.ndarray, reach_cells: float
) -> float:
    """Fraction of ``cells`` (``(k, 2)`` ``[row, col]``) within ``reach_cells`` of ``eye``
    whose straight line from ``eye`` crosses no ``occupied`` cell (sampled every half cell).

    Unknown cells count as transparent: an optimistic prediction of what a scan at ``eye``
    would see. Cells outside the grid count as not visible.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if len(cells) == 0:
        return 0.0
    rows, cols = occupied.shape
    d = cells - np.asarray(eye)
    length = np.hypot(d[:, 0], d[:, 1])
    ok = (length <= reach_cells) & (cells[:, 0] >= 0) & (cells[:, 0] < rows)
    ok &= (cells[:, 1] >= 0) & (cells[:, 1] < cols)
    if not ok.any():
        return 0.0
    n = int(np.ceil(2.0 * length[ok].max())) + 1
    t = np.linspace(0.0, 1.0, n)
    rr = np.rint(eye[0] + t[None, :] * d[ok, 0:1]).astype(np.int64)
    cc = np.rint(eye[1] + t[None, :] * d[ok, 1:2]).astype(np.int64)
    inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
    blocked = np.zeros(rr.shape, dtype=bool)
    blocked[inside] = occupied[rr[inside], cc[inside]]
    # The target cell itself may be a wall-adjacent frontier cell: only what lies before it.
    blocked[:, -1] = False
    seen = ~blocked.any(axis=1)
    return float(seen.sum()) / len(cells)


def _apply(pose: gtsam.Pose2, xy: tuple[float, float] | np.ndarray) -> tuple[float, float]:
    """A point of ``pose``'s frame in the outer frame."""
    p = pose.transformFrom(gtsam.Point2(float(xy[0]), float(xy[1])))
    return (float(p[0]), float(p[1]))


class _Positions(Mapping[int, tuple[float, float]]):
    """Visited nodes' positions (estimate frame), looked up when asked: A* over Edge+ visits
    a few nodes near the loop, so no table of every node is built. Its heuristic's scale
    reads the ends of every Edge+ at once (:meth:`xy_of`, a
    :class:`~explore_slam.tree.PositionTable`): one array of the graph's estimates."""

    def __init__(self, strategy: LocalTreeStrategy):
        self._s = strategy

    def xy_of(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The visited nodes and their keys are the map DB's placed rows (:meth:`_visit_new`).
        s = self._s
        ids = np.asarray(ids, dtype=np.int64)
        nodes = np.asarray(s._placed_nodes, dtype=np.int64)
        size = int(max(ids.max(initial=-1), nodes.max(initial=-1))) + 1
        xy, has = np.zeros((size, 2)), np.zeros(size, dtype=bool)
        if len(nodes):
            xy[nodes] = s.graph.pose_array()[s._placed_keys, :2]
            has[nodes] = True
        return xy[ids], has[ids]

    def __getitem__(self, node: int) -> tuple[float, float]:
        if node not in self._s.node_key:
            raise KeyError(node)
        return self._s.node_position(node)

    def __contains__(self, node: object) -> bool:
        return node in self._s.node_key

    def __iter__(self) -> Iterator[int]:
        return iter(self._s.node_key)

    def __len__(self) -> int:
        return len(self._s.node_key)
