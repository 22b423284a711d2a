"""The paper's baseline (Sec. 5.2): one global map, the shortest path to the nearest frontier.

Every scan is merged into a single global grid at the odometry pose (no loop closing,
as in the paper). Frontier cells are found with the same detector as the local
maps; "near frontiers are segmented into one frontier cell": cells within
``sf.group_radius_m`` of each other form one group whose representative is the cell
nearest to the group's mean (as Eq. 3). The robot drives the shortest collision-free
path, over the whole global map, to the nearest representative, scans, and repeats
until no reachable frontier is left. Its cost grows with the map, because a global
search must.
"""

from __future__ import annotations

import math

import cv2
import gtsam
import numpy as np

from explore_slam.config import RunConfig
from explore_slam.frontier import frontier_cells
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.navigation import (
    START_SNAP_M,
    distance_field,
    extract_path,
    nearest_reachable,
    simplify,
    traversable_mask,
)
from explore_slam.sim.lidar import Scan
from explore_slam.strategies.base import (
    DONE,
    GOAL,
    Arrival,
    Decision,
    Strategy,
    assemble,
    integrate,
)

#: A frontier near this many earlier goals is given up (the robot went there and it stayed).
_MAX_ATTEMPTS = 3
#: Margin added around the known area whenever the global grid grows, metres.
_GROW_MARGIN_M = 10.0


def group_representatives(mask: np.ndarray, radius_cells: float) -> list[np.ndarray]:
    """Group frontier cells closer than ``radius_cells``; one representative (row, col) each.

    The representative is the group's cell nearest to the group's mean cell (as Eq. 3).
    Returned in order of component label (deterministic).
    """
    if not mask.any():
        return []
    k = max(1, int(round(radius_cells)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    grown = cv2.dilate(mask.astype(np.uint8), kernel)
    _, labels = cv2.connectedComponents(grown, connectivity=8)
    rows, cols = np.nonzero(mask)
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    rows, cols, lab = rows[order], cols[order], lab[order]
    splits = np.flatnonzero(np.diff(lab)) + 1
    reps = []
    for r, c in zip(np.split(rows, splits), np.split(cols, splits), strict=True):
        mr, mc = r.mean(), c.mean()
        i = int(np.argmin((r - mr) ** 2 + (c - mc) ** 2))
        reps.append(np.array([r[i], c[i]]))
    return reps


class ShortestFrontierStrategy(Strategy):
    """Single global map, nearest frontier by path length (planner ``sf``)."""

    name = "sf"

    def __init__(self, config: RunConfig):
        if config.grid.resolution_m is None:
            raise ValueError("grid.resolution_m must be resolved before the strategy starts")
        self.cfg = config
        self.res = float(config.grid.resolution_m)
        half = config.sensor.max_range_m + _GROW_MARGIN_M
        self.map = OccupancyGrid.empty(GridFrame.around((0.0, 0.0), half, self.res), config.grid)
        self.pose = gtsam.Pose2()
        self._estimates: list[gtsam.Pose2] = []
        self._scans: list[Scan] = []
        self._visited_goals: list[tuple[float, float]] = []
        self._n_goals = 0
        self.last_frontier: np.ndarray | None = None
        self.last_representatives: list[tuple[float, float]] = []

    @property
    def n_nodes(self) -> int:
        return self._n_goals

    def arrival_estimates(self) -> list[gtsam.Pose2]:
        return list(self._estimates)

    def odometry_estimates(self) -> list[gtsam.Pose2]:
        return list(self._estimates)

    def final_map(self, frame: GridFrame, frame_pose: gtsam.Pose2) -> OccupancyGrid:
        """Every scan re-rasterised at its (odometry) pose over ``frame``."""
        placed = list(enumerate(self._estimates))
        return assemble(dict(enumerate(self._scans)), placed, frame, frame_pose, self.cfg.grid)

    # -------------------------------------------------------------- arrival
    def arrive(
        self, scan: Scan, odometry: gtsam.Pose2 | None, distance_m: float
    ) -> tuple[Decision, Arrival]:
        if odometry is not None:
            self.pose = self.pose.compose(odometry)
        self._estimates.append(self.pose)
        self._scans.append(scan)
        info = Arrival(kind="start" if odometry is None else "goal")
        self._grow_to(self.pose.x(), self.pose.y(), self.cfg.sensor.max_range_m + 1.0)
        integrate(self.map, self.pose, scan, self.cfg.grid)
        return self._decide(info), info

    def _grow_to(self, x: float, y: float, reach: float) -> None:
        """Enlarge the global grid (keeping cell alignment) so it covers (x, y) +- reach."""
        xmin, ymin, xmax, ymax = self.map.frame.extent
        if x - reach >= xmin and x + reach <= xmax and y - reach >= ymin and y + reach <= ymax:
            return
        res = self.res
        grow = _GROW_MARGIN_M
        nxmin = min(xmin, x - reach - grow)
        nymin = min(ymin, y - reach - grow)
        nxmax = max(xmax, x + reach + grow)
        nymax = max(ymax, y + reach + grow)
        dc0 = int(math.ceil((xmin - nxmin) / res))
        dr0 = int(math.ceil((ymin - nymin) / res))
        dc1 = int(math.ceil((nxmax - xmax) / res))
        dr1 = int(math.ceil((nymax - ymax) / res))
        rows, cols = self.map.shape
        new = np.zeros((rows + dr0 + dr1, cols + dc0 + dc1), dtype=np.float32)
        new[dr0 : dr0 + rows, dc0 : dc0 + cols] = self.map.logodds
        origin = (self.map.frame.origin[0] - dc0 * res, self.map.frame.origin[1] - dr0 * res)
        frame = GridFrame(res, origin, (new.shape[0], new.shape[1]))
        self.map = OccupancyGrid(new, frame, self.cfg.grid)

    def _decide(self, info: Arrival) -> Decision:
        grid = self.map
        frame = grid.frame
        mask = frontier_cells(grid, self.cfg.frontier)
        self.last_frontier = mask
        info.n_frontier_cells = int(mask.sum())
        reps = group_representatives(mask, self.cfg.sf.group_radius_m / self.res)
        info.n_segments = len(reps)
        here = self.pose
        if not reps:
            return Decision(DONE, departure=here, reason="no frontier left")
        trav = traversable_mask(
            grid.tristate(), self.res, self.cfg.motion.robot_radius_m, self.cfg.navigation
        )
        start_rc = frame.xy_to_cell(np.array([[here.x(), here.y()]]))[0]
        dist = distance_field(
            trav, (int(start_rc[0]), int(start_rc[1])), snap_radius_cells=START_SNAP_M / self.res
        )
        tol_cells = self.cfg.navigation.goal_tolerance_m / self.res
        skip_m = max(self.cfg.navigation.goal_tolerance_m, self.cfg.sf.group_radius_m)
        best: tuple[float, tuple[int, int], np.ndarray] | None = None
        self.last_representatives = []
        for rep in reps:
            xy = frame.cell_to_xy(rep[None])[0]
            self.last_representatives.append((float(xy[0]), float(xy[1])))
            if _attempts(xy, self._visited_goals, skip_m) >= _MAX_ATTEMPTS:
                continue
            goal = nearest_reachable(dist, (int(rep[0]), int(rep[1])), tol_cells)
            if goal is None:
                continue
            cost = float(dist[goal])
            if best is None or cost < best[0]:
                best = (cost, goal, xy)
        if best is None:
            return Decision(DONE, departure=here, reason="no reachable frontier left")
        cost, goal, rep_xy = best
        cells = extract_path(dist, goal)
        way = simplify(cells, trav)
        pts = frame.cell_to_xy(way)
        pts[0] = (here.x(), here.y())
        self._visited_goals.append((float(rep_xy[0]), float(rep_xy[1])))
        self._n_goals += 1
        return Decision(
            GOAL,
            waypoints=pts,
            departure=here,
            goal_xy=(float(pts[-1][0]), float(pts[-1][1])),
            path_length_m=cost * self.res,
            reason="nearest frontier",
        )


def _attempts(xy: np.ndarray, points: list[tuple[float, float]], radius: float) -> int:
    """How many earlier goals lie within ``radius`` of ``xy``."""
    return sum(1 for px, py in points if math.hypot(xy[0] - px, xy[1] - py) < radius)
