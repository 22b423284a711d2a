"""ROS explore_lite's frontier choice (m-explore) on the baseline's single global map.

explore_lite searches the global costmap for frontiers, groups of frontier cells joined
8-connectedly, and sends the robot to the one of lowest cost::

    cost = potential_scale * distance - gain_scale * size

with ``potential_scale = 1e-3`` (per metre) and ``gain_scale = 1.0`` (per cell) by default, so
the larger frontier wins and the distance decides only between frontiers of equal size. A goal
the robot makes no progress toward is blacklisted, and frontiers near a blacklisted goal are
never chosen again.

Planner ``cost`` (:class:`CostFrontierStrategy`) is the baseline ``sf``
(:mod:`explore_slam.strategies.shortest_frontier`) with that choice in place of the nearest
frontier. Everything else is the baseline's: the shared SLAM front end (``slam.mode``), the
global map kept on the corrected poses, the planning masks (most cautious first), the goal
of a frontier (the reachable cell nearest its representative through known-free space,
within ``navigation.goal_tolerance_m``, else the fallback tolerance), the rule that a goal
within ``sf.rescan_radius_m`` of a place scanned from or set out for is not chosen again,
and the completion check when the own search finds nothing. One decision step:

1. Frontier cells: the plain definition of the completion check
   (:func:`~explore_slam.completion.frontier_mask`: a known-free cell with an unknown
   4-neighbour and no occupied 8-neighbour), on the global map.
2. Frontiers (:func:`frontier_groups`): the 8-connected groups of frontier cells of at
   least ``cost.min_frontier_cells`` cells (or of cells spanning ``cost.min_frontier_m``);
   each group's size is its number of cells and its representative the cell nearest its
   mean cell (as Eq. 3). explore_lite goes to a
   frontier's centroid; a member cell nearest to it is a place on the frontier itself.
3. Candidates: the groups whose representative is not within ``cost.blacklist_radius_m`` of
   a blacklisted frontier's, with a goal on the planning mask. The path distance is the
   Dijkstra length from the robot to the goal on that mask, metres (explore_lite takes the
   straight-line distance to the frontier's nearest cell; the path counts the walls between).
4. The choice (:func:`frontier_cost`): the lowest ``cost.potential_scale * path_m -
   cost.gain_scale * size_cells`` (ties: the group first in row-major order of its first
   cell). The path is that of the baseline.

**Blacklisting.** explore_lite blacklists its goal when the robot makes no progress toward
it (while the goal stays the same, the distance to the frontier does not shrink below its best
for a timeout) or when the navigation aborts it. Here a goal is set out for in one leg; the
explorer drives it by dead reckoning to the last waypoint, so a leg driven to its end ends, by
odometry, on its goal (within :data:`REACHED_M`), and a leg stopped short (a scan showed the
way blocked, or a contact) ends elsewhere. The next decision then chooses again from where
the robot stands, with the scan that stopped it; when its lowest cost is the same frontier
again (the representative within ``cost.blacklist_radius_m`` of the last one), the attempts
are one goal, and the robot's distance to the frontier (the path length to the goal plus the
goal's straight-line distance to the representative: the goal cell moves between attempts,
since a place set out for is not chosen again) must have shrunk by ``cost.min_progress_m``
below its smallest on that goal. If not, the goal is blacklisted (no progress), and so is the
frontier it was chosen for: the goal cell is never chosen again, nor any frontier whose
representative lies within ``cost.blacklist_radius_m`` of the blacklisted frontier's; the
next lowest cost is taken. A leg stopped before it drove ``cost.min_progress_m`` is no
verdict on its goal: the way out of where the robot stands was blocked, whatever the goal
(explore_lite's timeout, counted while the robot tries, does not run out in no time). A goal
offered by the completion check is not judged: the check uses up its places itself.

The run ends ``complete`` only when the completion check finds no reachable frontier left.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from explore_slam.completion import frontier_mask
from explore_slam.config import RunConfig
from explore_slam.sim.lidar import Scan
from explore_slam.strategies.base import GOAL, Arrival, Decision
from explore_slam.strategies.shortest_frontier import Choice, ShortestFrontierStrategy

__all__ = [
    "REACHED_M",
    "Blacklisted",
    "CostChoice",
    "CostFrontierStrategy",
    "Frontier",
    "frontier_cost",
    "frontier_groups",
]

#: A leg whose dead-reckoned end lies farther than this from its goal was not driven to its
#: end, metres. The explorer steers each stretch onto the waypoint in the dead-reckoned frame
#: and odometry reports the commanded motion, so a finished leg ends on its goal up to
#: floating-point rounding; a leg stopped short ends at least a millimetre away from it.
REACHED_M = 1e-3


@dataclass(frozen=True)
class Frontier:
    """One frontier: an 8-connected group of frontier cells."""

    rep: tuple[int, int]
    """The representative cell ``(row, col)``: the member nearest the group's mean (as Eq. 3)."""
    size_cells: int
    """Number of frontier cells in the group."""


@dataclass(frozen=True)
class CostChoice(Choice):
    """A frontier's goal (:class:`Choice`: ``rep``, ``goal``, ``cost_cells``) with its cost."""

    size_cells: int = 0
    """The frontier's number of cells."""
    path_m: float = 0.0
    """Path length from the robot to the goal, metres."""
    cost: float = 0.0
    """``potential_scale * path_m - gain_scale * size_cells`` (:func:`frontier_cost`)."""


@dataclass(frozen=True)
class Blacklisted:
    """A goal the robot failed to reach, and the frontier it was chosen for."""

    goal_xy: tuple[float, float]
    """The goal, metres (estimate frame)."""
    rep_xy: tuple[float, float]
    """The frontier's representative cell's centre, metres (estimate frame)."""
    step: int
    """The arrival (counting from 0) at which it was blacklisted."""


def frontier_cost(
    path_m: float, size_cells: int, potential_scale: float, gain_scale: float
) -> float:
    """explore_lite's frontier cost: ``potential_scale * path_m - gain_scale * size_cells``
    (path length in metres, size in cells; lower is better)."""
    return potential_scale * path_m - gain_scale * size_cells


def frontier_groups(mask: np.ndarray, min_cells: int = 1) -> list[Frontier]:
    """The 8-connected groups of ``mask`` (bool ``(rows, cols)``, the frontier cells) with at
    least ``min_cells`` cells, in row-major order of each group's first cell.

    Each group's representative is its cell nearest to the group's mean ``(row, col)`` (as
    Eq. 3; the first in row-major order of equals).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    if n <= 1:
        return []
    rows, cols = np.nonzero(mask)  # row-major order
    lab = labels[rows, cols]
    count = np.bincount(lab, minlength=n).astype(float)
    mean_r = np.bincount(lab, weights=rows, minlength=n) / np.maximum(count, 1.0)
    mean_c = np.bincount(lab, weights=cols, minlength=n) / np.maximum(count, 1.0)
    d2 = (rows - mean_r[lab]) ** 2 + (cols - mean_c[lab]) ** 2
    order = np.lexsort((np.arange(len(lab)), d2, lab))  # by group, nearest the mean first
    first_of = np.searchsorted(lab[order], np.arange(n))
    labs, first_cell = np.unique(lab, return_index=True)  # cells are in row-major order
    out = []
    for j in labs[np.argsort(first_cell, kind="stable")]:
        size = int(stats[j, cv2.CC_STAT_AREA])
        if size < min_cells:
            continue
        k = order[first_of[j]]
        out.append(Frontier((int(rows[k]), int(cols[k])), size))
    return out


class CostFrontierStrategy(ShortestFrontierStrategy):
    """Single global map, lowest explore_lite cost (planner ``cost``)."""

    name = "cost"
    goal_reason = "lowest frontier cost"

    def __init__(self, config: RunConfig):
        super().__init__(config)
        self.blacklist: list[Blacklisted] = []
        """Goals the robot failed to reach, in order (never chosen again)."""
        self.last_frontiers: list[Frontier] = []
        """The frontiers of the last decision, cells of :attr:`map` then."""
        self.last_candidates: list[CostChoice] = []
        """The frontiers of the last decision that had a goal on the mask planned on (not
        blacklisted), in the cells of :attr:`last_field`'s window, in :attr:`last_frontiers`'
        order."""
        self._chosen: tuple[tuple[float, float], tuple[float, float], gtsam.Pose2] | None = None
        """The last goal of the own search, its frontier's representative (metres) and the
        departure estimate, until the next arrival tells whether it was reached."""
        self._attempt: tuple[tuple[float, float], float] | None = None
        """The goal being tried: its frontier's representative (metres) and the robot's
        smallest distance to that frontier so far on this goal (:meth:`_to_frontier_m`)."""
        self._failed: tuple[tuple[float, float], tuple[float, float]] | None = None
        """The goal and representative (metres) of a leg stopped short, for the next choice to
        judge (:meth:`select`)."""

    @property
    def blacklisted_goals_xy(self) -> list[tuple[float, float]]:
        """The blacklisted goals, metres (estimate frame)."""
        return [b.goal_xy for b in self.blacklist]

    def last_chosen_frontier(self) -> np.ndarray:
        """The cells ``(k, 2)`` ``(row, col)`` of :attr:`map` of the frontier the last decision
        chose (empty if it chose none by cost)."""
        mask = self.last_frontier
        choice = self.last_choice
        if mask is None or not isinstance(choice, CostChoice):
            return np.zeros((0, 2), dtype=np.int64)
        r0, c0 = self.last_offset
        rep = (choice.rep[0] + r0, choice.rep[1] + c0)
        _, labels = cv2.connectedComponents(mask.view(np.uint8), connectivity=8)
        return np.argwhere(labels == labels[rep]).astype(np.int64)

    # -------------------------------------------------------------- arrival
    def arrive(
        self,
        scan: Scan,
        odometry: gtsam.Pose2 | None,
        distance_m: float,
        trail: Sequence[tuple[gtsam.Pose2, Scan]] = (),
    ) -> tuple[Decision, Arrival]:
        if odometry is not None:
            self.judge_leg(odometry, distance_m)
        decision, info = super().arrive(scan, odometry, distance_m, trail)
        info.extra["blacklisted"] = len(self.blacklist)
        return decision, info

    def judge_leg(self, odometry: gtsam.Pose2, distance_m: float) -> None:
        """At an arrival, with the leg's ``odometry`` (from its departure) and the distance
        driven (metres): a leg that ends on its goal (the dead-reckoned end within
        :data:`REACHED_M`) ends the goal; one stopped short after driving
        ``cost.min_progress_m`` or more is judged by the next choice (:meth:`select`); one
        stopped before that leaves the goal open, unjudged (the way out of where the robot
        stands was blocked, whatever the goal)."""
        chosen, self._chosen = self._chosen, None
        self._failed = None
        if chosen is None:
            self._attempt = None
            return
        goal_xy, rep_xy, departure = chosen
        end = departure.compose(odometry)
        if math.hypot(end.x() - goal_xy[0], end.y() - goal_xy[1]) <= REACHED_M:
            self._attempt = None
        elif distance_m >= self.cfg.cost.min_progress_m:
            self._failed = (goal_xy, rep_xy)

    # -------------------------------------------------------------- decision
    def targets(self, info: Arrival) -> list[np.ndarray]:
        """The representatives of the frontiers (:func:`frontier_groups` of the plain frontier
        cells, at least :meth:`~explore_slam.config.CostConfig.min_cells`) not near a
        blacklisted one."""
        mask = frontier_mask(self.map.tristate(), self.cfg.frontier, self.map.frame.resolution)
        self.last_frontier = mask
        info.n_frontier_cells = int(mask.sum())
        groups = frontier_groups(mask, self.cfg.cost.min_cells(self.map.frame.resolution))
        info.n_segments = len(groups)
        kept = [g for g in groups if not self._near_blacklist(g.rep)]
        self.count_drop("near a blacklisted goal", len(groups) - len(kept))
        self.last_frontiers = kept
        self.last_candidates = []
        reps = [np.array(g.rep, dtype=np.int64) for g in kept]
        self.last_representatives = self._metres(reps)
        return reps

    def _decide(self, info: Arrival) -> Decision:
        decision = super()._decide(info)
        self._failed = None  # judged, or no choice of the own search to judge it by
        choice = self.last_choice
        if decision.kind != GOAL or not isinstance(choice, CostChoice):
            self._attempt = None
            return decision
        assert decision.goal_xy is not None
        rep_xy = self._rep_xy(choice)
        self._chosen = (decision.goal_xy, rep_xy, decision.departure)
        last = self._attempt
        if last is not None and self._same_frontier(last[0], rep_xy):
            self._attempt = (rep_xy, min(last[1], self._to_frontier_m(choice)))  # the same goal
        else:
            self._attempt = (rep_xy, self._to_frontier_m(choice))  # a new goal
        info.extra["frontier_cost"] = choice.cost
        info.extra["frontier_size_cells"] = choice.size_cells
        return decision

    def _to_frontier_m(self, choice: CostChoice) -> float:
        """How far the robot is from a choice's frontier, metres: the path length to the goal
        plus the goal's straight-line distance to the representative (the goal cell may move
        within the tolerance between choices; this sum does not move with it)."""
        gap = math.hypot(choice.goal[0] - choice.rep[0], choice.goal[1] - choice.rep[1])
        return choice.path_m + gap * self.res

    def _rep_xy(self, choice: Choice) -> tuple[float, float]:
        """A choice's representative (cells of :attr:`last_field`'s window), metres."""
        r0, c0 = self.last_offset
        return self._metres([np.array([choice.rep[0] + r0, choice.rep[1] + c0])])[0]

    def _same_frontier(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Whether two representatives (metres) are the same frontier's for the blacklist."""
        return math.dist(a, b) <= self.cfg.cost.blacklist_radius_m + 1e-9

    def _near_blacklist(self, rep: tuple[int, int]) -> bool:
        """Whether a representative cell of :attr:`map` is a blacklisted frontier's."""
        xy = self._metres([np.asarray(rep)])[0]
        return any(self._same_frontier(b.rep_xy, xy) for b in self.blacklist)

    def select(
        self,
        reps: list[np.ndarray],
        dist: np.ndarray,
        free: np.ndarray,
        blocked: np.ndarray | None = None,
    ) -> Choice | None:
        """The frontier of lowest :func:`frontier_cost` among those with a goal (the first of
        equals); ``reps`` are :attr:`last_frontiers`' representatives in the arrays' cells.

        After a leg stopped short, a choice of the same frontier again must bring the robot
        nearer to it (:meth:`_to_frontier_m`) by ``cost.min_progress_m`` than ever on that
        goal; if not, the goal and its frontier are blacklisted (no progress) and the next
        lowest is taken."""
        c = self.cfg.cost
        of = {(int(r[0]), int(r[1])): f for r, f in zip(reps, self.last_frontiers, strict=True)}
        out = []
        for choice in self.choices(reps, dist, free, blocked):  # in the order of reps
            n = of[choice.rep].size_cells
            path_m = choice.cost_cells * self.res
            cost = frontier_cost(path_m, n, c.potential_scale, c.gain_scale)
            out.append(CostChoice(choice.rep, choice.goal, choice.cost_cells, n, path_m, cost))
        if self._failed is not None and out:
            best = min(out, key=lambda cand: cand.cost)
            self._judge(best, of[best.rep])
        out = [cand for cand in out if not self._near_blacklist(of[cand.rep].rep)]
        self.last_candidates = out
        return min(out, key=lambda cand: cand.cost) if out else None  # min keeps the first

    def _judge(self, best: CostChoice, frontier: Frontier) -> None:
        """After a leg stopped short: blacklist its goal if ``best`` (the lowest cost now, on
        ``frontier``) is the same frontier and the robot is no nearer to it, by
        ``cost.min_progress_m``, than ever on that goal."""
        assert self._failed is not None and self._attempt is not None
        goal_xy, rep_xy = self._failed
        self._failed = None
        here = self._metres([np.asarray(frontier.rep)])[0]
        if not self._same_frontier(rep_xy, here):
            return  # another goal now: this one is left, not blacklisted
        if self._to_frontier_m(best) < self._attempt[1] - self.cfg.cost.min_progress_m:
            return  # progress
        self.blacklist.append(Blacklisted(goal_xy, rep_xy, len(self._odometry) - 1))
        self.count_retired("no progress to the goal: blacklisted")
        self._attempt = None
