"""What every exploration strategy gives the explorer loop."""

from __future__ import annotations

import functools
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Concatenate, ParamSpec, TypeVar

import cv2
import gtsam
import numpy as np

from explore_slam.completion import (
    Completion,
    FrontierGroup,
    cells_within,
    check_completion,
    path_on_safest,
)
from explore_slam.config import GridConfig, RunConfig
from explore_slam.grid import OCCUPIED, GridFrame, OccupancyGrid, transform_xy
from explore_slam.sim.lidar import Scan
from explore_slam.slam.frontend import LaserLeg

#: The parts of a decision's time (DESIGN.md): SLAM front end and pose graph; local maps,
#: merges and global-map upkeep; frontiers, tree, target and path.
SLAM, MAP, PLANNING = "slam", "map", "planning"
PARTS = (SLAM, MAP, PLANNING)

_P = ParamSpec("_P")
_R = TypeVar("_R")
_S = TypeVar("_S", bound="Strategy")


class PartClock:
    """Wall time of one decision split into :data:`PARTS`, each section counted exclusively:
    a section nested in another is taken out of the outer one, so the parts add up."""

    def __init__(self) -> None:
        self.parts = dict.fromkeys(PARTS, 0.0)
        self._open: list[list[Any]] = []

    def reset(self) -> None:
        self.parts = dict.fromkeys(PARTS, 0.0)

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        frame: list[Any] = [name, time.perf_counter(), 0.0]
        self._open.append(frame)
        try:
            yield
        finally:
            self._open.pop()
            dt = time.perf_counter() - frame[1]
            self.parts[name] += dt - frame[2]
            if self._open:
                self._open[-1][2] += dt

    def split(self, total_s: float) -> dict[str, float]:
        """The parts of a decision that took ``total_s``: what no section claimed is planning
        (frontiers, tree, target and path are what is left), so the three add up to it."""
        out = dict(self.parts)
        out[PLANNING] = max(0.0, total_s - out[SLAM] - out[MAP])
        return out


def timed(
    part: str,
) -> Callable[[Callable[Concatenate[_S, _P], _R]], Callable[Concatenate[_S, _P], _R]]:
    """Count a strategy method's wall time in ``part`` of the decision time."""

    def wrap(fn: Callable[Concatenate[_S, _P], _R]) -> Callable[Concatenate[_S, _P], _R]:
        @functools.wraps(fn)
        def inner(self: _S, *args: _P.args, **kwargs: _P.kwargs) -> _R:
            with self.clock.part(part):
                return fn(self, *args, **kwargs)

        return inner

    return wrap


#: Kinds of decision: go down to a child, up to the parent, to a visited node on the way to a
#: node elsewhere in the tree, to an SF goal, or stop.
DOWN, UP, VIA, GOAL, DONE = "down", "up", "via", "goal", "done"


def integrate(
    grid: OccupancyGrid, pose: gtsam.Pose2, scan: Scan, config: GridConfig
) -> tuple[int, int, int, int]:
    """Map one scan into ``grid`` at ``pose`` (hits marked ``hit_extension_m`` past the range).
    Returns the cells it may have touched (:meth:`OccupancyGrid.integrate_scan`)."""
    return grid.integrate_scan(pose, scan.angles, scan.ranges, scan.hits, config.hit_extension_m)


def overlay(
    grid: OccupancyGrid, pose: gtsam.Pose2, scan: Scan, config: GridConfig
) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """Lay the scan the robot has just taken at ``pose`` over a map of earlier ones: what it
    shows occupied becomes certain, and the cells the map does not know take its evidence.
    Obstacles right around the robot are then where its sensor sees them now, even where the
    map's scans put them elsewhere or did not see them. Only the box the scan may touch is
    looked at (:func:`~explore_slam.grid.scan_box`): elsewhere the scan adds nothing.

    Returns that box ``(r0, r1, c0, c1)`` and where in it the scan alone sees free space
    (bool ``(r1 - r0, c1 - c0)``: a beam passed and no return fell)."""
    now = OccupancyGrid.empty(grid.frame, config)
    r0, r1, c0, c1 = integrate(now, pose, scan, config)
    seen = now.logodds[r0:r1, c0:c1]
    part = grid.logodds[r0:r1, c0:c1]
    part[seen > now.config.known_threshold] = config.l_max
    unknown = np.abs(part) <= grid.config.known_threshold
    part[unknown] += seen[unknown]
    return (r0, r1, c0, c1), seen < -now.config.known_threshold


def assemble(
    scans: dict[int, Scan],
    placed: list[tuple[int, gtsam.Pose2]],
    frame: GridFrame,
    frame_pose: gtsam.Pose2,
    config: GridConfig,
) -> OccupancyGrid:
    """A map over ``frame`` (placed at ``frame_pose``) from scans at their estimated poses.

    Re-rasterising the scans, rather than resampling grids into the frame, keeps the
    exported map free of the half-cell shifts that a nearest-cell resampling brings.
    """
    grid = OccupancyGrid.empty(frame, config)
    inv = frame_pose.inverse()
    for key, pose in placed:
        integrate(grid, inv.compose(pose), scans[key], config)
    return grid


def within(
    placed: list[tuple[int, gtsam.Pose2]], near: tuple[float, float, float] | None
) -> list[tuple[int, gtsam.Pose2]]:
    """The scans of ``placed`` (in order) whose pose lies within ``near[2]`` metres of
    ``(near[0], near[1])`` (estimate frame); all of them when ``near`` is None. A map of a
    small frame needs only the scans that can reach it (:meth:`Strategy.final_map`)."""
    if near is None or not placed:
        return placed
    x, y, r = near
    xy = np.array([[p.x(), p.y()] for _, p in placed])
    keep = np.hypot(xy[:, 0] - x, xy[:, 1] - y) <= r
    return [p for p, k in zip(placed, keep.tolist(), strict=True) if k]


@dataclass(frozen=True)
class FrontierCheck:
    """One completion check: its answer and the map it looked at."""

    completion: Completion
    frame: GridFrame
    """The frame the whole map was rendered in."""
    frame_pose: gtsam.Pose2
    """That frame's pose in the estimate frame."""
    tristate: np.ndarray
    """The map, int8 ``frame.shape``."""
    robot_rc: tuple[int, int]
    """The robot's cell in it."""
    driven: np.ndarray | None = None
    """Cells the robot's centre has passed (bool, ``frame.shape``), if known."""

    def to_estimate(self, rc: np.ndarray) -> np.ndarray:
        """Cells ``(k, 2)`` of the frame to their centres in the estimate frame, ``(k, 2)`` m."""
        return transform_xy(self.frame_pose, self.frame.cell_to_xy(rc))


@dataclass(frozen=True)
class Onward:
    """Where the completion check sends a strategy that thought it was done."""

    check: FrontierCheck
    group: FrontierGroup
    waypoints: np.ndarray
    """``(m, 2)`` estimate frame, metres; the first is the robot's estimate."""
    length_m: float

    @property
    def goal_xy(self) -> tuple[float, float]:
        return float(self.waypoints[-1][0]), float(self.waypoints[-1][1])

    def frontier_xy(self) -> np.ndarray:
        """The group's cells in the estimate frame, ``(k, 2)`` metres."""
        return self.check.to_estimate(self.group.cells)


@dataclass
class Decision:
    """Where to go next, decided at an arrival."""

    kind: str
    """One of DOWN, UP, VIA, GOAL (SF) or DONE."""
    waypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(m, 2) path in the estimate frame (metres); the first is where the robot stands."""
    departure: gtsam.Pose2 = field(default_factory=gtsam.Pose2)
    """The robot's estimated pose when it sets off (estimate frame)."""
    target: int | None = None
    """Target node id (dfs) or None."""
    goal_xy: tuple[float, float] | None = None
    """Target position in the estimate frame, metres."""
    path_length_m: float = 0.0
    reason: str = ""
    """Why the run ends (DONE) or how the path was found."""


@dataclass
class Arrival:
    """What a strategy reports about one arrival, besides its decision (for the step log)."""

    node: int | None = None
    kind: str = "start"
    """``start``, ``new`` (first visit), ``revisit`` or ``goal`` (SF)."""
    n_new_children: int = 0
    n_retired: int = 0
    n_frontier_cells: int = 0
    n_segments: int = 0
    loop: str = ""
    """Loop sequence closed at this arrival, in the paper's notation, or empty."""
    loop_score: float = float("nan")
    merged: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class Strategy(ABC):
    """An exploration strategy: it maps, localises and decides; the explorer drives."""

    name: str = ""
    cfg: RunConfig

    export_frame: tuple[GridFrame, gtsam.Pose2] | None = None
    """The frame the final map is exported in and its pose in the estimate frame (set by the
    experiment: the world's lattice through the start pose), so that the completion check
    looks at the very map that is written; None: a frame around the arrivals."""

    def __init__(self) -> None:
        self.clock = PartClock()
        """The parts of the decision being made (reset by the explorer at each arrival)."""
        self.tried_xy: list[tuple[float, float]] = []
        """Places (estimate frame) set out for to see a frontier the completion check found."""
        self.dropped: dict[str, int] = {}
        """Frontier segments (or goals) left without a target, counted by reason."""
        self.retired: dict[str, int] = {}
        """Targets given up, counted by reason."""
        self.events: list[str] = []
        """What this arrival dropped or gave up, and why (drained by observers per step)."""
        self._last_check: tuple[tuple[int, int], FrontierCheck] | None = None
        self.stopped_short = False
        """The last leg ended before its goal (:meth:`note_leg`)."""
        self.driven: list[tuple[int, np.ndarray]] = []
        """Each leg driven: the arrival it set out from and the positions the robot passed,
        ``(k, 2)`` metres in that arrival's frame (:meth:`note_leg`)."""
        self._leg: LaserLeg | None = None
        """The laser odometry of the leg being driven, fed by :meth:`along`."""

    def note_leg(self, departure: int, xy: np.ndarray, stopped_short: bool = False) -> None:
        """Record a leg the robot drove from arrival ``departure`` (an index into
        :meth:`arrival_estimates`): ``xy`` ``(k, 2)`` are the positions it passed by odometry,
        metres in the departure's frame. The completion check keeps the cells between them
        open (:func:`~explore_slam.completion.safe_masks`' ``driven`` tier), following the
        departure's estimate as the pose graph corrects it. ``stopped_short``: the leg ended
        before its goal (the guard stopped it, or a contact), :attr:`stopped_short`."""
        self.stopped_short = bool(stopped_short)
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        if len(pts):
            self.driven.append((departure, pts))

    def _driven_mask(
        self, frame: GridFrame, inv: gtsam.Pose2, estimates: list[gtsam.Pose2]
    ) -> np.ndarray | None:
        """The cells of ``frame`` on the legs driven (:attr:`driven`), each from its
        departure's estimate through the positions passed to the next arrival's estimate;
        ``inv`` maps the estimate frame to the frame's pose. None when no leg is known."""
        parts: list[np.ndarray] = []
        lengths: list[int] = []
        for k, xy in self.driven:
            if k >= len(estimates):
                continue
            start = inv.compose(estimates[k])
            parts += [np.array([[start.x(), start.y()]]), transform_xy(start, xy)]
            n = 1 + len(xy)
            if k + 1 < len(estimates):
                end = inv.compose(estimates[k + 1])
                parts.append(np.array([[end.x(), end.y()]]))
                n += 1
            lengths.append(n)
        if not lengths:
            return None
        # Every leg's cells at once, then drawn leg by leg in one call (each its own line).
        rc = np.ascontiguousarray(frame.xy_to_cell(np.vstack(parts))[:, ::-1], dtype=np.int32)
        lines = np.split(rc.reshape(-1, 1, 2), np.cumsum(lengths)[:-1])
        mask = np.zeros(frame.shape, dtype=np.uint8)
        # 4-connected: a path may not cut a corner (:func:`navigation.distance_field`), so an
        # 8-connected line would break at each diagonal step in a narrow door.
        cv2.polylines(mask, lines, False, 1, lineType=cv2.LINE_4)
        return mask.astype(bool)

    def count_drop(self, reason: str, n: int = 1) -> None:
        """Count ``n`` frontier segments dropped for ``reason`` (result.json, Rerun events)."""
        if n > 0:
            self.dropped[reason] = self.dropped.get(reason, 0) + n
            self.events.append(f"dropped {n} segment(s): {reason}")

    def count_retired(self, reason: str, node: int | None = None) -> None:
        """Count one target given up for ``reason``."""
        self.retired[reason] = self.retired.get(reason, 0) + 1
        what = f"node {node}" if node is not None else "goal"
        self.events.append(f"retired {what}: {reason}")

    def check_frame(self) -> tuple[GridFrame, gtsam.Pose2]:
        """The frame the completion check renders the whole map in: :attr:`export_frame` grown
        by a sensor range on every side (the same lattice), so that no free cell the strategy
        knows past the export's edge is cut off into a frontier; else a frame around the
        arrivals."""
        if self.export_frame is not None:
            frame, pose = self.export_frame
            pad = math.ceil((self.cfg.sensor.max_range_m + 1.0) / frame.resolution)
            grown = GridFrame(
                frame.resolution,
                (
                    frame.origin[0] - pad * frame.resolution,
                    frame.origin[1] - pad * frame.resolution,
                ),
                (frame.shape[0] + 2 * pad, frame.shape[1] + 2 * pad),
            )
            return grown, pose
        res = float(self.cfg.grid.resolution_m or 0.1)
        xy = np.array([[p.x(), p.y()] for p in self.arrival_estimates()]).reshape(-1, 2)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        half = float(np.max(hi - lo)) / 2 + self.cfg.sensor.max_range_m + 1.0
        frame = GridFrame.around((float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2), half, res)
        return frame, gtsam.Pose2()

    def remaining_frontier(self, keep_fields: bool = False) -> FrontierCheck:
        """The completion check (:mod:`explore_slam.completion`) on the whole estimated map,
        from the robot's estimate; places scanned from and :attr:`tried_xy` are used up.
        ``keep_fields``: keep its distance fields, for the path to an approach
        (:meth:`~explore_slam.completion.Completion.path_to`).

        The map and the estimates change only at an arrival, so a check asked for again with
        no arrival and no place tried since (the explorer's, after the strategy's own that
        ended the run) is the same check: it is not made twice."""
        estimates = self.arrival_estimates()
        key = (len(estimates), len(self.tried_xy))
        if self._last_check is not None and self._last_check[0] == key:
            return self._last_check[1]
        frame, frame_pose = self.check_frame()
        tri = self.final_map(frame, frame_pose).tristate()
        check = self._check_on(tri, frame, frame_pose, self.estimate(), estimates, keep_fields)
        self._last_check = (key, check)
        return check

    def _check_on(
        self,
        tri: np.ndarray,
        frame: GridFrame,
        frame_pose: gtsam.Pose2,
        here: gtsam.Pose2,
        estimates: list[gtsam.Pose2],
        keep_fields: bool,
    ) -> FrontierCheck:
        """:func:`~explore_slam.completion.check_completion` of the map ``tri`` (int8,
        ``frame.shape``; the frame placed at ``frame_pose``) from the robot at ``here``
        (estimate frame), the places scanned from (``estimates``) and :attr:`tried_xy`
        used up, with the legs driven (:meth:`_driven_mask`)."""
        inv = frame_pose.inverse()
        local = inv.compose(here)
        robot_rc = frame.xy_to_cell(np.array([[local.x(), local.y()]]))[0]
        robot = (int(robot_rc[0]), int(robot_rc[1]))
        used = [(p.x(), p.y()) for p in estimates] + self.tried_xy
        used_xy = np.array([inv.transformFrom(gtsam.Point2(*p)) for p in used]).reshape(-1, 2)
        driven = self._driven_mask(frame, inv, estimates)
        comp = check_completion(
            tri,
            frame.resolution,
            robot,
            self.cfg.motion.robot_radius_m,
            self.cfg.navigation,
            self.cfg.frontier,
            used_rc=frame.xy_to_cell(used_xy),
            rescan_radius_m=self.cfg.explorer.rescan_radius_m,
            driven=driven,
            keep_fields=keep_fields,
        )
        return FrontierCheck(comp, frame, frame_pose, tri, robot, driven)

    def path_on_map(
        self,
        here: gtsam.Pose2,
        goal_xy: tuple[float, float],
        scan: Scan | None = None,
        marks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float] | None:
        """The shortest path from the robot (``here``) to ``goal_xy`` (estimate frame) on the
        whole estimated map, on the most cautious of the completion check's masks that
        reaches it (:func:`~explore_slam.completion.path_on_safest`): waypoints ``(m, 2)``
        in the estimate frame (the first is ``here``) and the length in metres, or None. For a
        robot whose own windows show no way: the whole map is assembled for it.

        The map holds the scans the strategy keeps (a node's first, say), so a path the
        robot's guard has just refused, for what it sees, would be planned again unchanged.
        So ``scan``, the one taken at ``here``, is laid over the map (:func:`overlay`), where
        it sees free space the map's occupied cells are cleared, and ``marks`` ``(k, 2)``
        (estimate frame) are returns that stopped earlier legs, made occupied, but for those
        where ``scan`` sees free space. The scan is where the obstacles around the robot are
        now, while the map's scans and each mark follow their own estimates, which may sit a
        few decimetres off the robot's: a wall they misplace into a corridor, beside the one
        the scan shows, would close it to the robot's disc. Near both, the
        ``driven`` tier is cut back to where the robot's disc clears them: a leg's cells
        follow its departure's estimate, and a return seen from here is where the obstacle
        is, so a trail that passes within a radius of one is misplaced."""
        frame, frame_pose = self.check_frame()
        grid = self.final_map(frame, frame_pose)
        inv = frame_pose.inverse()
        seen = [np.zeros((0, 2), dtype=np.int64)]
        through = np.zeros(frame.shape, dtype=bool)  # where the scan alone sees free space
        if scan is not None:
            local = inv.compose(here)
            (r0, r1, c0, c1), free = overlay(grid, local, scan, self.cfg.grid)
            through[r0:r1, c0:c1] = free
            part = grid.logodds[r0:r1, c0:c1]
            part[free & (part > self.cfg.grid.known_threshold)] = self.cfg.grid.l_min
            seen.append(frame.xy_to_cell(transform_xy(local, scan.points())))
        if marks is not None and len(marks):
            at = frame.xy_to_cell(transform_xy(inv, np.asarray(marks, dtype=float)))
            at = at[frame.contains(at)]
            at = at[~through[at[:, 0], at[:, 1]]]
            grid.logodds[at[:, 0], at[:, 1]] = self.cfg.grid.l_max
            seen.append(at)
        tri = grid.tristate()
        ends = np.array([[here.x(), here.y()], goal_xy], dtype=float)
        rc = frame.xy_to_cell(transform_xy(inv, ends))
        if not frame.contains(rc).all():
            return None
        driven = self._driven_mask(frame, inv, self.arrival_estimates())
        if driven is not None:
            radius_cells = self.cfg.motion.robot_radius_m / frame.resolution
            driven &= ~cells_within(frame.shape, np.vstack(seen), radius_cells)
        found = path_on_safest(
            tri,
            frame.resolution,
            (int(rc[0, 0]), int(rc[0, 1])),
            (int(rc[1, 0]), int(rc[1, 1])),
            self.cfg.motion.robot_radius_m,
            self.cfg.navigation,
            driven,
        )
        if found is None:
            return None
        way, length_cells = found
        pts = transform_xy(frame_pose, frame.cell_to_xy(way))
        pts[0] = ends[0]
        return pts, length_cells * frame.resolution

    def onward(self, here: gtsam.Pose2) -> Onward | None:
        """Where to go on when the strategy's own rules say it is done: the nearest group the
        completion check finds left with an approach not yet used, and the path to it on the
        check's map (most cautious mask first). Each approach offered is used up at once, so
        the same place is never set out for twice and a run ends after finitely many of
        these. None when nothing is left to go to.

        The check is first made on boxes of the map around the robot, each twice as wide as
        the last (:meth:`_onward_near`), and on the whole map only when none of them holds
        a group nearer than its border: a large map's leftovers are mostly near the robot,
        and the whole map costs what its area does."""
        near = self._onward_near(here)
        if near is not None:
            return near
        check = self.remaining_frontier(keep_fields=True)
        try:
            return self._onward_from(check, here)
        finally:
            check.completion.fields.clear()  # the fields are the size of the map: not kept

    def _onward_near(self, here: gtsam.Pose2) -> Onward | None:
        """:meth:`onward` on a box of the check's map around the robot: sides of
        ``2 * explorer.window_m``, then twice that, and so on while the box is smaller than
        the map. A box's answer counts only for a group whose path from the robot is shorter
        than the robot's distance to the box's inner borders less a margin, with its cells
        that margin inside them too (no group outside could be nearer, and none inside is
        cut or looked at with the border's blind spot; the margin is the widest goal
        tolerance, the robot's disc and its clearance, the rescan radius, and what frontier
        detection reads around a cell). None when no box holds one: the whole map decides."""
        frame, frame_pose = self.check_frame()
        res = frame.resolution
        rows, cols = frame.shape
        inv = frame_pose.inverse()
        h = inv.compose(here)
        rr, rc = map(int, frame.xy_to_cell(np.array([[h.x(), h.y()]]))[0])
        nav = self.cfg.navigation
        reach_m = max(nav.goal_tolerance_m, nav.fallback_goal_tolerance_m)
        reach_m += self.cfg.motion.robot_radius_m + nav.clearance_margin_m
        reach_m += self.cfg.explorer.rescan_radius_m
        margin = math.ceil(reach_m / res) + self.cfg.frontier.opening_cells(res) + 2
        half = max(1, math.ceil(self.cfg.explorer.window_m / res))
        estimates = self.arrival_estimates()
        while True:
            r0, r1 = max(rr - half, 0), min(rr + half + 1, rows)
            c0, c1 = max(rc - half, 0), min(rc + half + 1, cols)
            if (r0, r1, c0, c1) == (0, rows, 0, cols):
                return None
            # Distance to the borders inside the map (the map's own edges are no border).
            inner = [rr - r0 if r0 > 0 else math.inf, r1 - 1 - rr if r1 < rows else math.inf]
            inner += [rc - c0 if c0 > 0 else math.inf, c1 - 1 - rc if c1 < cols else math.inf]
            bound = min(inner) - margin
            if bound > 0:
                found = self._onward_in(
                    here, frame, frame_pose, (r0, r1, c0, c1), estimates, bound, margin
                )
                if found is not None:
                    return found
            half *= 2

    def _onward_in(
        self,
        here: gtsam.Pose2,
        frame: GridFrame,
        frame_pose: gtsam.Pose2,
        box: tuple[int, int, int, int],
        estimates: list[gtsam.Pose2],
        bound: float,
        margin: int,
    ) -> Onward | None:
        """The check of :meth:`_onward_near` on ``box`` (rows, cols of ``frame``): the
        nearest open group if its path is shorter than ``bound`` cells, on the most cautious
        mask, and its cells lie ``margin`` cells inside the box's inner borders, else None.
        The box's inner borders are walled off, so its masks are no looser than the whole
        map's: the whole map's check then ranks that group first too."""
        r0, r1, c0, c1 = box
        res = frame.resolution
        part = GridFrame(
            res, (frame.origin[0] + c0 * res, frame.origin[1] + r0 * res), (r1 - r0, c1 - c0)
        )
        xmin, ymin, xmax, ymax = part.extent
        centre = frame_pose.transformFrom(gtsam.Point2((xmin + xmax) / 2, (ymin + ymax) / 2))
        half_diag = 0.5 * math.hypot((r1 - r0) * res, (c1 - c0) * res)
        reach = half_diag + self.cfg.sensor.max_range_m + self.cfg.grid.hit_extension_m + res
        tri = self.final_map(part, frame_pose, (centre[0], centre[1], reach)).tristate()
        # The box's inner borders walled off: its masks are then nowhere looser than the whole
        # map's, so a path in the box is one in the whole map (the map's own edges are kept).
        if r0 > 0:
            tri[0, :] = OCCUPIED
        if r1 < frame.shape[0]:
            tri[-1, :] = OCCUPIED
        if c0 > 0:
            tri[:, 0] = OCCUPIED
        if c1 < frame.shape[1]:
            tri[:, -1] = OCCUPIED
        check = self._check_on(tri, part, frame_pose, here, estimates, keep_fields=True)
        comp = check.completion
        opened = comp.open
        if not opened or opened[0].path_cells >= bound:
            return None
        g = opened[0]
        if not comp.fields or g.tier != next(iter(comp.fields)):
            # Found only on a looser mask: on the whole map a more cautious one may reach it
            # by a way round through what the box leaves out, and rank it otherwise.
            return None
        rows, cols = part.shape
        lo = (margin if r0 > 0 else 0, margin if c0 > 0 else 0)
        hi = (
            rows - 1 - (margin if r1 < frame.shape[0] else 0),
            cols - 1 - (margin if c1 < frame.shape[1] else 0),
        )
        if (g.cells < lo).any() or (g.cells > hi).any():
            return None
        return self._onward_from(check, here, first_only=True)

    def _onward_from(
        self, check: FrontierCheck, here: gtsam.Pose2, first_only: bool = False
    ) -> Onward | None:
        """:meth:`onward` on the check made (``first_only``: its nearest group or nothing)."""
        groups = check.completion.open
        for g in groups[:1] if first_only else groups:
            assert g.approach is not None
            gx, gy = map(float, check.to_estimate(np.array([g.approach]))[0])
            self.tried_xy.append((gx, gy))
            found = check.completion.path_to(g)
            if found is None:  # a check made without its fields
                found = path_on_safest(
                    check.tristate,
                    check.frame.resolution,
                    check.robot_rc,
                    g.approach,
                    self.cfg.motion.robot_radius_m,
                    self.cfg.navigation,
                    check.driven,
                )
            if found is None:
                self.count_drop("completion check: no path to its approach")
                continue
            way, length_cells = found
            pts = check.to_estimate(way)
            pts[0] = (here.x(), here.y())
            self.events.append(
                f"completion check: {check.completion.remaining_cells} reachable frontier "
                f"cells left; going on to a group of {len(g.cells)}"
            )
            return Onward(check, g, pts, length_cells * check.frame.resolution)
        return None

    @property
    def wants_trail(self) -> bool:
        """Whether the explorer should take scans along each leg (see :meth:`arrive`)."""
        return False

    def along(self, odometry: gtsam.Pose2, scan: Scan) -> None:
        """A scan taken along the leg being driven, ``odometry`` from the departure to it
        (robot frame of the departure): the explorer hands each to a strategy that
        :attr:`wants_trail` as it is taken. The leg's laser odometry (:meth:`start_leg`)
        registers it there and then, as a robot does while it drives, so that work is no part
        of the next decision (the explorer times it on its own: ``odometry_time_s``)."""
        if self._leg is None:
            self._leg = self.start_leg()
        if self._leg is not None:
            self._leg.add(odometry, scan)

    def start_leg(self) -> LaserLeg | None:
        """The laser odometry of the leg setting off, from the departure's scan
        (:meth:`~explore_slam.slam.frontend.FrontEnd.start_leg`); None (the default) for a
        strategy that keeps none."""
        return None

    def take_leg(self) -> LaserLeg | None:
        """The laser odometry :meth:`along` fed on the leg just driven (None if it fed
        none), handed over at the arrival and forgotten."""
        leg, self._leg = self._leg, None
        return leg

    @abstractmethod
    def arrive(
        self,
        scan: Scan,
        odometry: gtsam.Pose2 | None,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]] = (),
    ) -> tuple[Decision, Arrival]:
        """Take the scan at an arrival (odometry since the last one) and decide the next move.

        ``trail``: scans taken along the leg, each with the odometry from the departure to
        it (robot frame of the departure), if :attr:`wants_trail`; empty otherwise.
        """

    @abstractmethod
    def arrival_estimates(self) -> list[gtsam.Pose2]:
        """The estimated pose at every arrival so far (estimate frame), in order."""

    def estimate(self) -> gtsam.Pose2:
        """The estimated pose at the latest arrival (estimate frame)."""
        return self.arrival_estimates()[-1]

    @abstractmethod
    def odometry_estimates(self) -> list[gtsam.Pose2]:
        """The same poses from odometry alone."""

    @abstractmethod
    def final_map(
        self,
        frame: GridFrame,
        frame_pose: gtsam.Pose2,
        near: tuple[float, float, float] | None = None,
    ) -> OccupancyGrid:
        """The whole estimated map rendered over ``frame``, placed at ``frame_pose``.
        ``near`` ``(x, y, radius)`` (estimate frame, metres): only the scans taken within
        ``radius`` of ``(x, y)`` (:func:`within`), for a frame no other scan can reach."""

    @property
    @abstractmethod
    def n_nodes(self) -> int:
        """Nodes of the tree (dfs) or goals chosen (sf)."""

    @property
    def n_loop_closures(self) -> int:
        return 0
