"""The paper's baseline (Sec. 5.2): one global map, the shortest path to the nearest frontier.

"In the SF algorithm, the robot merges local sensor data with the single global map at
every decision step and finds the shortest path to the frontier position. [...] near
frontiers are segmented into one frontier cell to reduce the computational time."

One decision step (:meth:`ShortestFrontierStrategy.arrive`):

1. The shared SLAM front end (:mod:`explore_slam.slam.frontend`, ``slam.mode: full``): the
   arrival becomes a pose-graph key, joined to the last by laser odometry along the leg's
   trail scans, and matched with up to ``slam.neighbour_matches`` earlier arrivals within
   ``slam.neighbour_range_m``, those of an earlier pass through the place first
   (:meth:`~explore_slam.slam.frontend.FrontEnd.match`, as the tree planner's loop
   closures: ICP from the graph's prediction where that is within ICP's basin, else a
   correlative search of the earlier scan's map over the prediction's window, polished by
   ICP; each match that passes the chi-square gate is a robust factor); the graph is
   optimised. The scan goes into a single global log-odds grid
   at the arrival's corrected pose, and the scans of earlier arrivals the optimisation
   moved are moved in the grid too (:meth:`ShortestFrontierStrategy.refresh`), so the map
   follows the pose graph. With ``slam.mode: odometry`` (the paper's baseline) there is no
   matching: the global map is built at the wheel-odometry poses. The grid grows, in whole
   cells, whenever the sensor could reach past its border, so a cell keeps its world
   position and content for the whole run.
2. Frontier cells: the same detector as the local maps (:func:`frontier_cells`, Sec. 3.1
   steps 1-2: Canny edges, Eq. 1-2 entropy window).
3. Grouping (:func:`group_representatives`): touching frontier cells within
   ``sf.group_radius_m`` of a seed cell form one group; its representative is the group's
   cell nearest to the group's mean cell (as Eq. 3). Bounding a group's size keeps every
   representative near the cells it stands for: a long frontier chain along a corridor
   becomes several groups, never one whose mean lies behind a wall.
4. One Dijkstra field from the robot over the **whole** known map (the bounding box of the
   known cells: cells never seen change nothing; no window around the robot, which is why
   the baseline's decision time grows with the map, Figs. 11-12). For each representative,
   the goal is the reachable cell nearest to it *through known-free space* (within
   ``navigation.goal_tolerance_m``, else ``fallback_goal_tolerance_m``), so a frontier seen
   through a door is approached through the door, not from behind its wall; the chosen
   representative is the one whose goal has the smallest path length (found by branch and
   bound, with the answer of trying every representative).
5. The path is the field's descent, string-pulled; the robot drives it from its estimated
   pose (first hopping to the nearest traversable cell if it stands off one) and scans.

Choices the paper leaves open, made so the baseline completes its maps:

* **Known space first.** The field is first computed on the cells whose robot disc stays
  off unknown cells (a wall not yet seen is unknown, and a path that grazes it makes the
  robot touch it and stop short). Only when no frontier is reachable that way does it use
  the plain traversable mask (clearance to occupied cells only), and then the same mask
  without ``navigation.clearance_margin_m`` (a passage narrowed by a wall that odometry
  drift drew into it).
* **No rescans.** A goal cell within ``sf.rescan_radius_m`` of a place the robot already
  scanned from, or already set out for, is never chosen again: a scan from there saw what
  it could. A frontier that such a scan did not clear is approached from another cell
  within the tolerance; when every such cell is used up, the frontier is given up. Since
  goals are kept that far apart, the run ends in finitely many steps.

The run ends ``complete`` when no frontier has a usable goal left.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import gtsam
import numba
import numpy as np

from explore_slam.completion import known_space_mask
from explore_slam.config import RunConfig
from explore_slam.frontier import frontier_cells
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, GridFrame, OccupancyGrid, accumulate_scan
from explore_slam.navigation import (
    START_SNAP_M,
    distance_field,
    extract_path,
    goal_radii,
    hop_reach_cells,
    reachable_goal,
    simplify,
    traversable_mask,
)
from explore_slam.sim.lidar import Scan
from explore_slam.slam.frontend import FrontEnd, LaserLeg, MatchMaps, scan_map
from explore_slam.slam.icp import ReferenceScan, prepare
from explore_slam.slam.pose_graph import PoseGraph, moved_rows
from explore_slam.slam.scan_match import MatchMap
from explore_slam.strategies.base import (
    DONE,
    GOAL,
    MAP,
    SLAM,
    Arrival,
    Decision,
    Strategy,
    assemble,
    integrate,
    within,
)

log = logging.getLogger(__name__)

#: Margin added around the needed area whenever the global grid grows, metres (growing in
#: large steps keeps the number of re-allocations small).
_GROW_MARGIN_M = 10.0

#: Slack on squared radii (cells^2), so that a distance of exactly the radius counts as within.
_R2_EPS = 1e-9

__all__ = [
    "Choice",
    "ShortestFrontierStrategy",
    "approach_cell",
    "group_representatives",
]


# --------------------------------------------------------------------------- grouping


def group_representatives(mask: np.ndarray, radius_cells: float) -> list[np.ndarray]:
    """Representatives ``(row, col)`` int64 of the groups of near frontier cells.

    ``mask`` is bool ``(rows, cols)`` (the frontier cells); ``radius_cells`` in cells.
    Cells are visited in row-major order; the first cell not yet in a group seeds a new
    group, which takes every cell not yet in a group that is 8-connected to the seed
    through frontier cells and lies within ``radius_cells`` (Euclidean, between cell
    centres) of the seed. So groups never join cells of separate frontier pieces (the two
    sides of a wall) and never span more than ``2 * radius_cells``.

    Each group's representative is its cell nearest to the group's mean ``(row, col)``
    (as Eq. 3; ties go to the first cell in row-major order). Returned in seed order
    (row-major), one per group.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if not mask.any():
        return []
    _, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=8)
    rows, cols = np.nonzero(mask)  # row-major order
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")  # by piece, row-major within a piece
    r2 = max(float(radius_cells), 0.0) ** 2 + _R2_EPS
    seeds, reps = _leader_groups(
        rows[order].astype(np.int64), cols[order].astype(np.int64), lab[order].astype(np.int64), r2
    )
    return [reps[j] for j in np.argsort(seeds[:, 0] * mask.shape[1] + seeds[:, 1], kind="stable")]


@numba.njit(cache=True, nogil=True)
def _leader_groups(
    rows: np.ndarray, cols: np.ndarray, lab: np.ndarray, r2: float
) -> tuple[np.ndarray, np.ndarray]:
    """Leader clustering of cells sorted by piece label (row-major within a piece).

    Returns ``(seeds, reps)``, int64 ``(g, 2)`` each: every group's seed cell and its
    representative (the member nearest to the members' mean; the first of equals).
    """
    n = rows.shape[0]
    group = np.full(n, -1, dtype=np.int64)
    seeds = np.empty((n, 2), dtype=np.int64)
    reps = np.empty((n, 2), dtype=np.int64)
    g = 0
    start = 0
    while start < n:
        end = start
        while end < n and lab[end] == lab[start]:
            end += 1
        for i in range(start, end):
            if group[i] >= 0:
                continue
            sr, sc = rows[i], cols[i]
            cnt = 0
            mr = 0.0
            mc = 0.0
            for j in range(i, end):
                if group[j] < 0 and (rows[j] - sr) ** 2 + (cols[j] - sc) ** 2 <= r2:
                    group[j] = g
                    cnt += 1
                    mr += rows[j]
                    mc += cols[j]
            mr /= cnt
            mc /= cnt
            best = np.inf
            for j in range(i, end):
                if group[j] == g:
                    d = (rows[j] - mr) ** 2 + (cols[j] - mc) ** 2  # Eq. 3
                    if d < best:
                        best = d
                        reps[g, 0] = rows[j]
                        reps[g, 1] = cols[j]
            seeds[g, 0] = sr
            seeds[g, 1] = sc
            g += 1
        start = end
    return seeds[:g], reps[:g]


# --------------------------------------------------------------------------- masks, goals


def approach_cell(
    dist: np.ndarray,
    free: np.ndarray,
    goal: tuple[int, int],
    radius_cells: float,
    blocked: np.ndarray | None = None,
) -> tuple[int, int] | None:
    """:func:`~explore_slam.navigation.reachable_goal` on a window around ``goal``.

    The reachable cell (finite ``dist``, not ``blocked``) nearest to ``goal`` through
    ``free`` cells (8-connected path length, at most ``radius_cells``); ties go to the
    smaller ``dist``. ``dist`` float64, ``free`` and ``blocked`` bool, all ``(rows, cols)``;
    cells ``(row, col)``. A free-space path of length ``<= radius_cells`` never leaves the
    square of half-side ``floor(radius_cells)`` around the goal, so the window gives
    exactly the whole-grid answer at a cost independent of the map's size.
    """
    rows, cols = dist.shape
    gr, gc = int(goal[0]), int(goal[1])
    reach = math.floor(max(radius_cells, 0.0)) + 1
    r0, r1 = max(0, gr - reach), min(rows, gr + reach + 1)
    c0, c1 = max(0, gc - reach), min(cols, gc + reach + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    sub = dist[r0:r1, c0:c1]
    if blocked is not None:
        sub = np.where(blocked[r0:r1, c0:c1], np.inf, sub)
    if not np.isfinite(sub).any():
        return None
    cell = reachable_goal(sub, free[r0:r1, c0:c1], (gr - r0, gc - c0), radius_cells)
    if cell is None:
        return None
    return cell[0] + r0, cell[1] + c0


def _known_box(tri: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    """Half-open ``(r0, r1, c0, c1)``: the known cells' bounding box grown by ``pad`` cells,
    clipped to the grid (the whole grid if nothing is known)."""
    x, y, w, h = cv2.boundingRect((tri != UNKNOWN).view(np.uint8))
    rows, cols = tri.shape
    if w == 0 or h == 0:
        return 0, rows, 0, cols
    return max(y - pad, 0), min(y + h + pad, rows), max(x - pad, 0), min(x + w + pad, cols)


@dataclass(frozen=True)
class Choice:
    """One representative's goal: where the robot would stop and the path length there."""

    rep: tuple[int, int]
    """The representative cell ``(row, col)``."""
    goal: tuple[int, int]
    """The goal cell ``(row, col)``: reachable, nearest to ``rep`` through free space."""
    cost_cells: float
    """Path length from the robot to ``goal`` on the field, cells."""


# --------------------------------------------------------------------------- strategy


class ShortestFrontierStrategy(Strategy):
    """Single global map, nearest frontier by path length (planner ``sf``, Sec. 5.2)."""

    name = "sf"

    def __init__(self, config: RunConfig):
        if config.grid.resolution_m is None:
            raise ValueError("grid.resolution_m must be resolved before the strategy starts")
        super().__init__()
        self.cfg = config
        self.res = float(config.grid.resolution_m)
        half = config.sensor.max_range_m + _GROW_MARGIN_M
        frame = GridFrame.around((0.0, 0.0), half, self.res)
        # The grid's lower-left corner as integer cell indices: origin = index * resolution.
        self._corner = (round(frame.origin[0] / self.res), round(frame.origin[1] / self.res))
        self.map = OccupancyGrid.empty(frame, config.grid)
        """The global map, in the estimate frame (the start pose's frame). With the front end
        on, the clamped view of :attr:`total`."""
        self.pose = gtsam.Pose2()
        """The current estimate (estimate frame): the pose graph's, or dead reckoning."""
        self.graph: PoseGraph | None = PoseGraph(config.slam) if config.slam.matching else None
        """The pose graph of the arrivals (key k = arrival k), None with ``slam.mode:
        odometry``."""
        self.frontend = FrontEnd(
            config.slam, config.motion, config.sensor.range_sigma_m, config.seed
        )
        self.total: np.ndarray | None = None
        """With the pose graph: the global map's log-odds as an unclamped sum of every scan's
        at :attr:`placed` (float64, the shape of :attr:`map`), so a scan can be moved; the
        map is its clamp to ``[grid.l_min, grid.l_max]``."""
        if self.graph is not None:
            self.total = np.zeros(self.map.shape, dtype=np.float64)
        self.placed = np.zeros((0, 3))
        """``(n, 3)`` ``[x, y, theta]``: the pose each arrival's scan is in the map at."""
        self._odometry: list[gtsam.Pose2] = []
        """Dead reckoning at every arrival (estimate frame)."""
        self._pending: Decision | None = None
        self._refs: dict[int, ReferenceScan] = {}
        """Arrival scans prepared for ICP (search tree, normals), made on first use."""
        self._match_maps = MatchMaps()
        """Arrival scans as maps prepared for the correlative matcher, for those matched
        last (:meth:`_scan_map`)."""
        self._scans: list[Scan] = []
        self.n_moved_scans = 0
        """Scans moved in the global map after optimisations, in all (:meth:`refresh`)."""
        self._goals_xy: list[tuple[float, float]] = []
        self.last_frontier: np.ndarray | None = None
        """Frontier cells of the last decision, bool, the shape of :attr:`map` then."""
        self.last_representatives: list[tuple[float, float]] = []
        """Representatives of the last decision, metres (estimate frame)."""
        self.last_field: np.ndarray | None = None
        """The Dijkstra field (cells) from the robot of the last goal choice, over the window
        of :attr:`map` that starts at :attr:`last_offset`."""
        self.last_offset: tuple[int, int] = (0, 0)
        """``(row, col)`` of :attr:`map` where :attr:`last_field`'s window starts."""
        self.last_choice: Choice | None = None
        """The last goal choice, in :attr:`last_field`'s window cells."""

    @property
    def n_nodes(self) -> int:
        return len(self._goals_xy)

    def arrival_estimates(self) -> list[gtsam.Pose2]:
        if self.graph is None:
            return list(self._odometry)
        return [self.graph.pose(k) for k in range(len(self._odometry))]

    def estimate(self) -> gtsam.Pose2:
        return self.pose

    def odometry_estimates(self) -> list[gtsam.Pose2]:
        return list(self._odometry)

    @property
    def wants_trail(self) -> bool:
        return self.graph is not None and self.cfg.slam.icp

    def start_leg(self) -> LaserLeg | None:
        if not self.wants_trail or not self._scans:
            return None
        # Prepared once, for the leg and for later registrations with this arrival.
        return self.frontend.start_leg(self._scans[-1], self._ref(len(self._scans) - 1))

    def final_map(
        self,
        frame: GridFrame,
        frame_pose: gtsam.Pose2,
        near: tuple[float, float, float] | None = None,
    ) -> OccupancyGrid:
        """Every scan re-rasterised at its estimated pose over ``frame``."""
        placed = within(list(enumerate(self.arrival_estimates())), near)
        return assemble(dict(enumerate(self._scans)), placed, frame, frame_pose, self.cfg.grid)

    # -------------------------------------------------------------- arrival
    def arrive(
        self,
        scan: Scan,
        odometry: gtsam.Pose2 | None,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]] = (),
    ) -> tuple[Decision, Arrival]:
        info = Arrival(kind="start" if odometry is None else "goal")
        key = len(self._odometry)
        if odometry is None:
            self._odometry.append(gtsam.Pose2())
        else:
            self._odometry.append(self._odometry[-1].compose(odometry))
        if self.graph is None:
            # The paper's baseline: the global map at the odometry poses.
            self.pose = self._odometry[-1]
        else:
            with self.clock.part(SLAM):
                self._localise(key, scan, odometry, distance_m, trail, info)
            self.pose = self.graph.pose(key)
        self._scans.append(scan)
        with self.clock.part(MAP):
            info.extra["moved_scans"] = self.refresh()
            self._place(scan, self.pose)
        decision = self._decide(info)
        self._pending = decision
        return decision, info

    def _localise(
        self,
        key: int,
        scan: Scan,
        odometry: gtsam.Pose2 | None,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]],
        info: Arrival,
    ) -> None:
        """Arrival ``key`` into the pose graph (the shared front end), optimised: the leg's
        laser odometry (wheel odometry without a trail), then scan matches with the nearest
        earlier arrivals (:meth:`neighbours`, :meth:`FrontEnd.match`)."""
        graph = self.graph
        assert graph is not None
        s = self.cfg.slam
        if odometry is None:
            graph.add_prior(key, gtsam.Pose2())
            graph.optimize()
            return
        pending = self._pending
        assert pending is not None
        last = self._scans[-1] if self.wants_trail else None
        self.frontend.add_leg(
            graph,
            key,
            odometry,
            distance_m,
            pending.departure,
            pending.waypoints,
            last,
            trail,
            scan,
            leg=self.take_leg(),
        )
        added = 0
        if s.neighbour_matches > 0:
            for k in self.neighbours(key):
                graph.catch_up()  # the prediction holds every factor so far
                match = self.frontend.match(
                    graph,
                    k,
                    key,
                    scan,
                    functools.partial(self._ref, k),
                    graph.pose(k),
                    functools.partial(self._scan_map, k),
                    self.cfg.grid.hit_extension_m,
                )
                if match is not None and match.ok:
                    graph.add_loop(k, key, match.pose, match.covariance, match.floor)
                    added += 1
        graph.optimize()
        info.extra["neighbour_factors"] = added

    def neighbours(self, key: int) -> list[int]:
        """Up to ``slam.neighbour_matches`` earlier arrivals whose estimates lie within
        ``slam.neighbour_range_m`` of arrival ``key``'s: those of earlier passes through the
        place first, then those of the pass the robot is on (the arrivals since it was last
        farther than the range), each nearest first (then by key); not the arrival just
        before it, which the leg's laser odometry joins already. A match with an earlier
        pass closes a loop and takes out the drift since; one with the pass the robot is
        on only refines a chain the laser odometry holds already."""
        assert self.graph is not None
        s = self.cfg.slam
        est = self.graph.pose_array()
        if key < 2:
            return []
        d = np.hypot(est[: key - 1, 0] - est[key, 0], est[: key - 1, 1] - est[key, 1])
        inside = d <= s.neighbour_range_m
        near = np.flatnonzero(inside)
        away = np.flatnonzero(~inside)
        this_pass = away.max() + 1 if away.size else 0
        order = near[np.lexsort((near, d[near], near >= this_pass))]
        return [int(k) for k in order[: s.neighbour_matches]]

    def _ref(self, key: int) -> ReferenceScan:
        ref = self._refs.get(key)
        if ref is None:
            ref = self._refs[key] = prepare(self._scans[key].points())
        return ref

    def _scan_map(self, key: int) -> tuple[MatchMap, gtsam.Pose2]:
        """Arrival ``key``'s scan as a map in its own frame, prepared for the correlative
        matcher (:func:`~explore_slam.slam.frontend.scan_map`, as wide as a search window
        can reach), and that frame's pose (the arrival's estimate). The maps are kept for
        the arrivals matched last (:class:`MatchMaps`)."""
        half = self.cfg.sensor.max_range_m + self.cfg.slam.match_window_max_m + 2 * self.res
        mm = self._match_maps.get(
            key, lambda: scan_map(self._scans[key], self.res, half, self.cfg.grid, self.cfg.slam)
        )
        assert self.graph is not None
        return mm, self.graph.pose(key)

    # -------------------------------------------------------------- global map
    def _place(self, scan: Scan, pose: gtsam.Pose2) -> None:
        """The arrival's scan into the global map at ``pose`` (estimate frame)."""
        self.grow_to(pose.x(), pose.y(), self.cfg.sensor.max_range_m + 1.0)
        if self.total is None:
            integrate(self.map, pose, scan, self.cfg.grid)
        else:
            self._accumulate(scan, pose, 1.0)
        self.placed = np.vstack([self.placed, [[pose.x(), pose.y(), pose.theta()]]])

    def _accumulate(self, scan: Scan, pose: gtsam.Pose2, sign: float) -> None:
        """Add (``sign = 1``) or take away (-1) a scan in :attr:`total` and bring the clamped
        map up to date where it touched."""
        assert self.total is not None
        g = self.cfg.grid
        r0, r1, c0, c1 = accumulate_scan(
            self.total,
            self.map.frame,
            pose,
            scan.angles,
            scan.ranges,
            scan.hits,
            g,
            g.hit_extension_m,
            sign,
        )
        self.map.logodds[r0:r1, c0:c1] = np.clip(self.total[r0:r1, c0:c1], g.l_min, g.l_max)

    def refresh(self) -> int:
        """Move in the global map the scans of the arrivals the pose graph moved
        (:func:`~explore_slam.slam.pose_graph.moved_rows`) since they were placed: each is
        taken away at its old pose and added at its new one, so the work follows the
        correction, not the size of the map. Returns how many scans moved."""
        if self.graph is None or not len(self.placed):
            return 0
        n = len(self.placed)
        est = self.graph.pose_array()[:n]
        moved = moved_rows(est, self.placed)
        reach = self.cfg.sensor.max_range_m + 1.0
        for i in moved:
            new = gtsam.Pose2(*map(float, est[i]))
            self.grow_to(new.x(), new.y(), reach)
            self._accumulate(self._scans[i], gtsam.Pose2(*map(float, self.placed[i])), -1.0)
            self._accumulate(self._scans[i], new, 1.0)
            self.placed[i] = est[i]
        self.n_moved_scans += int(moved.size)
        return int(moved.size)

    def rebuilt_total(self) -> np.ndarray:
        """:attr:`total` made afresh from every scan at its current estimate (float64, the
        shape of :attr:`map`): what :meth:`refresh` keeps it equal to."""
        out = np.zeros(self.map.shape, dtype=np.float64)
        g = self.cfg.grid
        for scan, pose in zip(self._scans, self.arrival_estimates(), strict=True):
            accumulate_scan(
                out,
                self.map.frame,
                pose,
                scan.angles,
                scan.ranges,
                scan.hits,
                g,
                g.hit_extension_m,
            )
        return out

    def grow_to(self, x: float, y: float, reach: float) -> None:
        """Enlarge the global grid so it covers ``(x, y) +- reach`` (metres, estimate frame).

        The grid grows by whole cells on each side (plus a margin), so every existing
        cell keeps its metric position and its log-odds; new cells are unknown. The
        origin is always an integer number of cells, so no rounding drifts in.
        """
        xmin, ymin, xmax, ymax = self.map.frame.extent
        if x - reach >= xmin and x + reach <= xmax and y - reach >= ymin and y + reach <= ymax:
            return
        res, grow = self.res, _GROW_MARGIN_M
        rows, cols = self.map.shape
        # Cells to add on each side: none where the grid already reaches, else up to the
        # needed extent plus the margin.
        dc0 = math.ceil((xmin - (x - reach - grow)) / res) if x - reach < xmin else 0
        dr0 = math.ceil((ymin - (y - reach - grow)) / res) if y - reach < ymin else 0
        dc1 = math.ceil((x + reach + grow - xmax) / res) if x + reach > xmax else 0
        dr1 = math.ceil((y + reach + grow - ymax) / res) if y + reach > ymax else 0
        new = np.zeros((rows + dr0 + dr1, cols + dc0 + dc1), dtype=np.float32)
        new[dr0 : dr0 + rows, dc0 : dc0 + cols] = self.map.logodds
        if self.total is not None:
            total = np.zeros(new.shape, dtype=np.float64)
            total[dr0 : dr0 + rows, dc0 : dc0 + cols] = self.total
            self.total = total
        self._corner = (self._corner[0] - dc0, self._corner[1] - dr0)
        origin = (self._corner[0] * res, self._corner[1] * res)
        frame = GridFrame(res, origin, (int(new.shape[0]), int(new.shape[1])))
        self.map = OccupancyGrid(new, frame, self.cfg.grid)

    # -------------------------------------------------------------- decision
    def blocked_cells(self, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Cells within ``sf.rescan_radius_m`` of a scan position or an earlier goal.

        Bool ``(r1 - r0, c1 - c0)`` over ``window = (r0, r1, c0, c1)`` (half-open cells of
        :attr:`map`; default the whole map). Distances between cell centres.
        """
        rows, cols = self.map.shape
        r0, r1, c0, c1 = window if window is not None else (0, rows, 0, cols)
        out = np.zeros((r1 - r0, c1 - c0), dtype=bool)
        pts = [(p.x(), p.y()) for p in self.arrival_estimates()] + self._goals_xy
        rad = self.cfg.sf.rescan_radius_m / self.res
        if rad <= 0.0 or not pts:
            return out
        cells = self.map.frame.xy_to_cell(np.asarray(pts, dtype=float)) - (r0, c0)
        k = math.floor(rad)
        dr, dc = np.mgrid[-k : k + 1, -k : k + 1]
        disc = dr**2 + dc**2 <= rad * rad + 1e-9
        h, w = out.shape
        for r, c in cells:
            a0, a1, b0, b1 = max(r - k, 0), min(r + k + 1, h), max(c - k, 0), min(c + k + 1, w)
            if a0 < a1 and b0 < b1:
                out[a0:a1, b0:b1] |= disc[a0 - r + k : a1 - r + k, b0 - c + k : b1 - c + k]
        return out

    def _goal_of(
        self, rep: tuple[int, int], dist: np.ndarray, free: np.ndarray, blocked: np.ndarray | None
    ) -> tuple[int, int] | None:
        """The goal cell for one representative: :func:`approach_cell` within
        ``navigation.goal_tolerance_m``, else within ``fallback_goal_tolerance_m``."""
        for radius in goal_radii(self.cfg.navigation, self.res):
            goal = approach_cell(dist, free, rep, radius, blocked)
            if goal is not None:
                return goal
        return None

    def choices(
        self,
        reps: list[np.ndarray],
        dist: np.ndarray,
        free: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> list[Choice]:
        """Every representative's goal and path length on the field ``dist`` (cells).

        ``reps`` are cells ``(row, col)`` of the arrays ``dist`` (float64), ``free`` and
        ``blocked`` (bool, all the same shape). Representatives without a goal are left
        out; the order is that of ``reps``.
        """
        out = []
        for rep in reps:
            rc = (int(rep[0]), int(rep[1]))
            goal = self._goal_of(rc, dist, free, blocked)
            if goal is not None:
                out.append(Choice(rc, goal, float(dist[goal])))
        return out

    def nearest(
        self,
        reps: list[np.ndarray],
        dist: np.ndarray,
        free: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> Choice | None:
        """The choice of :meth:`choices` with the smallest path length (the first of equals).

        Branch and bound, with the same answer: a goal lies in the square of half-side
        ``floor(fallback radius) + 1`` around its representative, so the smallest finite
        ``dist`` there bounds its path length from below; representatives are tried in
        order of that bound until it exceeds the best length found.
        """
        if not reps:
            return None
        nav = self.cfg.navigation
        radius = max(nav.goal_tolerance_m, nav.fallback_goal_tolerance_m) / self.res
        reach = math.floor(radius) + 1
        field = dist if blocked is None else np.where(blocked, np.inf, dist)
        bounds = np.empty(len(reps))
        for j, rep in enumerate(reps):
            r, c = int(rep[0]), int(rep[1])
            win = field[max(r - reach, 0) : r + reach + 1, max(c - reach, 0) : c + reach + 1]
            bounds[j] = win.min() if win.size else np.inf
        best: tuple[float, int, Choice] | None = None
        for j in np.argsort(bounds, kind="stable"):
            if not np.isfinite(bounds[j]) or (best is not None and bounds[j] > best[0]):
                break
            rc = (int(reps[j][0]), int(reps[j][1]))
            goal = self._goal_of(rc, dist, free, blocked)
            if goal is None:
                continue
            key = (float(dist[goal]), int(j))
            if best is None or key < (best[0], best[1]):
                best = (key[0], key[1], Choice(rc, goal, key[0]))
        return None if best is None else best[2]

    def _tiers(self, tri: np.ndarray) -> Iterator[tuple[str, np.ndarray]]:
        """The masks to plan on, most cautious first; each is built only if the last one
        reached no frontier. ``tri`` is the global map's tri-state."""
        radius = self.cfg.motion.robot_radius_m
        nav = self.cfg.navigation
        trav = traversable_mask(tri, self.res, radius, nav)
        if self.cfg.sf.avoid_unknown:
            yield "known space", known_space_mask(tri, trav, self.res, radius)
        yield "traversable", trav
        if nav.clearance_margin_m > 0.0:
            # A passage narrowed by a misplaced wall (odometry drift) may still let the
            # robot's disc through without the margin.
            tight = nav.model_copy(update={"clearance_margin_m": 0.0})
            yield "no margin", traversable_mask(tri, self.res, radius, tight)

    def _onward(self, info: Arrival, here: gtsam.Pose2, reason: str) -> Decision:
        """No goal by the baseline's own search: the completion check's nearest frontier left,
        if any (:meth:`Strategy.onward`), else done."""
        onward = self.onward(here)
        if onward is None:
            return Decision(DONE, departure=here, reason=reason)
        self._goals_xy.append(onward.goal_xy)
        info.extra["tier"] = "completion check"
        return Decision(
            GOAL,
            waypoints=onward.waypoints,
            departure=here,
            goal_xy=onward.goal_xy,
            path_length_m=onward.length_m,
            reason="completion check",
        )

    #: The decision's ``reason`` when the strategy's own search found the goal.
    goal_reason = "nearest frontier"

    def targets(self, info: Arrival) -> list[np.ndarray]:
        """The frontier representatives ``(row, col)`` of :attr:`map` to choose among: the
        frontier cells of :func:`frontier_cells`, grouped by :func:`group_representatives`.
        Sets :attr:`last_frontier`, :attr:`last_representatives` and the arrival's counts."""
        mask = frontier_cells(self.map, self.cfg.frontier)
        self.last_frontier = mask
        info.n_frontier_cells = int(mask.sum())
        reps = group_representatives(mask, self.cfg.sf.group_radius_m / self.res)
        info.n_segments = len(reps)
        self.last_representatives = self._metres(reps)
        return reps

    def _metres(self, cells: Sequence[np.ndarray]) -> list[tuple[float, float]]:
        """Cells ``(row, col)`` of :attr:`map` as their centres, metres (estimate frame)."""
        xy = self.map.frame.cell_to_xy(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
        return [(float(p[0]), float(p[1])) for p in xy]

    def select(
        self,
        reps: list[np.ndarray],
        dist: np.ndarray,
        free: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> Choice | None:
        """The goal to set out for among ``reps`` (in the cells of the arrays, as
        :meth:`choices`), or None: the baseline takes :meth:`nearest`."""
        return self.nearest(reps, dist, free, blocked)

    def _decide(self, info: Arrival) -> Decision:
        grid = self.map
        frame = grid.frame
        here = self.pose
        self.last_field, self.last_offset, self.last_choice = None, (0, 0), None
        reps = self.targets(info)
        if not reps:
            return self._onward(info, here, "no frontier left")

        # Plan over the bounding box of the known cells (plus a ring of unknown ones): every
        # free cell lies inside it, and unknown beyond it changes no mask, so the result is
        # that of the whole map, without the cost of the never-seen margin.
        tri_full = grid.tristate()
        box = _known_box(tri_full, pad=2)
        r0, r1, c0, c1 = box
        tri = tri_full[r0:r1, c0:c1]
        free = tri == FREE
        blocked = self.blocked_cells(box)
        off = np.array([r0, c0], dtype=np.int64)
        sub_reps = [rep - off for rep in reps]
        start = frame.xy_to_cell(np.array([[here.x(), here.y()]]))[0] - off
        start_rc = (int(start[0]), int(start[1]))
        snap = START_SNAP_M / self.res
        occupied = tri == OCCUPIED
        hop = hop_reach_cells(self.cfg.motion.robot_radius_m, self.res)
        found = None
        for tier, nav_mask in self._tiers(tri):
            field = distance_field(
                nav_mask, start_rc, snap_radius_cells=snap, occupied=occupied, hop_reach_cells=hop
            )
            choice = self.select(sub_reps, field, free, blocked)
            if choice is not None:
                found = (tier, nav_mask, field, choice)
                break
        if found is None:
            return self._onward(info, here, "no reachable frontier left")
        tier, mask_nav, dist, best = found
        if tier != "known space":
            log.debug("no frontier reachable through known space; planned on '%s'", tier)
        self.last_field, self.last_offset, self.last_choice = dist, (r0, c0), best
        info.extra["tier"] = tier
        cells = extract_path(dist, best.goal)
        way = simplify(cells, mask_nav)
        pts = frame.cell_to_xy(way + off)
        if (int(cells[0, 0]), int(cells[0, 1])) == start_rc:
            pts[0] = (here.x(), here.y())  # the robot stands in the field's source cell
        else:  # snapped: first the straight hop to the nearest traversable cell
            pts = np.vstack([[here.x(), here.y()], pts])
        goal_xy = (float(pts[-1][0]), float(pts[-1][1]))
        self._goals_xy.append(goal_xy)
        length = best.cost_cells * self.res  # includes the hop off a snapped start
        return Decision(
            GOAL,
            waypoints=pts,
            departure=here,
            goal_xy=goal_xy,
            path_length_m=length,
            reason=self.goal_reason,
        )
