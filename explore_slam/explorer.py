"""The decision loop: arrive, decide (timed), drive, sense; observers see every step.

The explorer only talks to the simulation through ``sense()`` and ``move()``; it never
reads the world. Decision time is the wall time of the strategy's ``arrive`` call:
mapping, SLAM update, frontier detection, tree update, target choice and path
planning (DESIGN.md); simulated sensing and motion are outside it. So is the laser
odometry a strategy computes from each scan along a leg as it is taken
(``Strategy.along``), as a robot does while it drives; it is timed on its own
(``Step.odometry_time_s``).

Driving is guarded as a robot's local planner guards it: the robot scans every
``explorer.trail_scan_m`` along a leg and, before each stretch, checks the stretch against
the latest scan (the scan is taken at the true pose, so in the robot's own frame it is exact
whatever the drift of the estimate). A stretch that would bring the robot's disc within
``explorer.stop_distance_m`` of a return, widened by ``explorer.stop_sigmas`` standard
deviations of the odometry's position error over the stretch (the motion model's: the robot
drives a stretch blind, and over a metre its noise alone can carry it a few centimetres
further than commanded), stops the leg there; the strategy then decides again
from where the robot stands, with what that scan showed. A leg refused before it has moved,
when the leg before it was refused there too, is tried with its first stretch's end slid
sideways (up to ``explorer.slide_m``, the nearest offset first): deciding again did not
help, and a plan a cell off in the map that crosses a door a little too near the jamb the
scan shows would be refused from the same place at every step.

When the strategy says it is done, the run is ``complete`` only if the completion check
(:mod:`explore_slam.completion`) finds no reachable frontier left in the whole estimated map;
frontier left that no reachable place showed makes it ``stuck``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import gtsam
import numpy as np

from explore_slam.config import ExplorerConfig, MotionConfig
from explore_slam.sim.lidar import Scan
from explore_slam.sim.robot import MoveResult
from explore_slam.slam.odometry import leg_covariance
from explore_slam.strategies.base import DONE, Arrival, Decision, Strategy

log = logging.getLogger(__name__)

COMPLETE, BUDGET, STUCK = "complete", "budget_exhausted", "stuck"

#: A move shorter than this counts as no progress for the stuck detector, metres.
_MIN_PROGRESS_M = 0.05


class Sensorimotor(Protocol):
    """What the explorer may do in the world: sense and move (the simulation)."""

    def sense(self, along: bool = False) -> Scan: ...

    def move(self, u: gtsam.Pose2) -> MoveResult: ...


@dataclass
class Step:
    """One decision step, as written to ``steps.csv``."""

    step: int
    arrival: Arrival
    decision: Decision
    decision_time_s: float
    parts_s: dict[str, float] = field(default_factory=dict)
    """The decision time in its parts (``slam``, ``map``, ``planning``; they add up to it)."""
    distance_m: float = 0.0
    """Distance driven by the move that followed this decision (odometry), metres."""
    contact: bool = False
    blocked: bool = False
    """The leg was stopped short: a scan along it showed the way ahead blocked."""
    odometry_time_s: float = 0.0
    """Wall time the strategy spent on the scans along the move that followed this decision
    (laser odometry, computed while the robot drove: no part of any decision time)."""


class Observer:
    """Receives the explorer's events; every method is a no-op by default."""

    def on_start(self, strategy: Strategy) -> None: ...

    def on_step(self, step: Step, strategy: Strategy) -> None: ...

    def on_move(self, step: Step, strategy: Strategy) -> None: ...

    def on_finish(self, outcome: Outcome, strategy: Strategy) -> None: ...


@dataclass
class Outcome:
    status: str
    reason: str
    steps: list[Step] = field(default_factory=list)
    travel_m: float = 0.0
    remaining_frontier_cells: int = 0
    """Reachable frontier cells in the final estimated map (the completion check)."""
    n_blocked: int = 0
    """Legs stopped short because a scan showed the way ahead blocked."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def decision_times_s(self) -> list[float]:
        return [s.decision_time_s for s in self.steps]

    @property
    def odometry_times_s(self) -> list[float]:
        """Laser odometry computed while driving, per step (:attr:`Step.odometry_time_s`)."""
        return [s.odometry_time_s for s in self.steps]

    def part_times_s(self, part: str) -> list[float]:
        """One part of the decision time (``slam``, ``map``, ``planning``), per step."""
        return [s.parts_s.get(part, 0.0) for s in self.steps]


class Explorer:
    """Runs one strategy against a sensorimotor interface until it is done or a limit hits."""

    def __init__(
        self,
        strategy: Strategy,
        body: Sensorimotor,
        config: ExplorerConfig,
        observers: list[Observer] | None = None,
        robot_radius_m: float = 0.2,
        motion: MotionConfig | None = None,
    ):
        self.strategy = strategy
        self.motion = motion
        """The odometry's motion model, whose noise widens the guard (:meth:`_spread`); None
        guards with the radius and ``stop_distance_m`` alone."""
        self.body = body
        self.config = config
        self.max_steps, self.max_travel_m = config.budgets(0.0)
        """The budgets: the config's, or where it leaves them unset the floors (an explorer
        knows no world to scale them to; :func:`explore_slam.experiment.run` does)."""
        self.observers = list(observers or [])
        self.robot_radius_m = robot_radius_m
        self._passed = np.zeros((0, 2))
        """Where the last leg took the robot: ``(k, 2)`` positions by odometry after each
        stretch, metres in the departure's frame."""
        self._refused = False
        """The last leg was refused before the robot moved (it stands where it was refused)."""
        self._odometry_s = 0.0
        """Wall time of the strategy's work on the last leg's scans along it (:meth:`_drive`)."""

    def run(self) -> Outcome:
        for ob in self.observers:
            ob.on_start(self.strategy)
        outcome = Outcome(status=BUDGET, reason="step budget exhausted")
        t_start = time.perf_counter()
        scan = self.body.sense()
        odom: gtsam.Pose2 | None = None
        trail: list[tuple[gtsam.Pose2, Scan]] = []
        dist = 0.0
        idle = 0
        seen_nodes = 0
        for k in range(self.max_steps):
            self.strategy.clock.reset()
            t0 = time.perf_counter()
            decision, arrival = self.strategy.arrive(scan, odom, dist, trail)
            dt = time.perf_counter() - t0
            step = Step(k, arrival, decision, dt, self.strategy.clock.split(dt))
            outcome.steps.append(step)
            for ob in self.observers:
                ob.on_step(step, self.strategy)
            self.strategy.events.clear()  # each step's explanations, seen by the observers
            if decision.kind == DONE:
                outcome.status, outcome.reason = COMPLETE, decision.reason or "done"
                break
            if time.perf_counter() - t_start > self.config.max_wall_s:
                outcome.status = BUDGET
                outcome.reason = f"wall-time budget of {self.config.max_wall_s:g} s exhausted"
                break
            odom, dist, contact, trail, blocked, scan = self._drive(decision, scan)
            self.strategy.note_leg(k, self._passed, blocked or contact)
            step.distance_m, step.contact, step.blocked = dist, contact, blocked
            step.odometry_time_s = self._odometry_s
            outcome.n_blocked += int(blocked)
            outcome.travel_m += dist
            for ob in self.observers:
                ob.on_move(step, self.strategy)
            nodes = self.strategy.n_nodes
            idle = idle + 1 if dist < _MIN_PROGRESS_M and nodes == seen_nodes else 0
            seen_nodes = nodes
            if idle >= self.config.stuck_after:
                outcome.status = STUCK
                outcome.reason = f"no progress in {idle} consecutive steps"
                break
            if outcome.travel_m > self.max_travel_m:
                outcome.status = BUDGET
                outcome.reason = f"travel budget of {self.max_travel_m:g} m exhausted"
                break
        else:
            outcome.reason = f"step budget of {self.max_steps} exhausted"
        comp = self.strategy.remaining_frontier().completion
        outcome.remaining_frontier_cells = comp.remaining_cells
        if outcome.status == COMPLETE and not comp.complete:
            outcome.status = STUCK
            outcome.reason = (
                f"{comp.remaining_cells} reachable frontier cells in {len(comp.reachable)} "
                "group(s) left that no reachable place showed"
            )
        for ob in self.observers:
            ob.on_finish(outcome, self.strategy)
        log.info("exploration ended: %s (%s)", outcome.status, outcome.reason)
        return outcome

    def _drive(
        self, decision: Decision, scan: Scan
    ) -> tuple[gtsam.Pose2, float, bool, list[tuple[gtsam.Pose2, Scan]], bool, Scan]:
        """Follow the waypoints by dead reckoning from the departure estimate, guarded.

        The leg is driven in stretches of at most ``trail_scan_m``, with a scan after each;
        before each stretch it is checked against the latest scan (``scan`` is the arrival's)
        and the leg stops short where it is blocked (:func:`blocked_by`), but for a waypoint
        before the last that lies within the robot's radius: the robot stands there already,
        and a refused stretch to it is passed over for the next.

        Returns the odometry of the whole leg (relative pose), its length, whether the robot
        touched an obstacle (it then stops the leg), the trail (each scan along the leg with
        the odometry from the departure to it; for a strategy that asks for it,
        ``Strategy.wants_trail``, else empty; each is handed to ``Strategy.along`` as it is
        taken, timed in ``_odometry_s``), whether the leg was stopped short, and the scan at
        the leg's end (the arrival's).
        """
        est = decision.departure
        total = gtsam.Pose2()
        dist = 0.0
        along: list[tuple[gtsam.Pose2, Scan]] = []
        every = self.config.trail_scan_m
        reach = self.robot_radius_m + self.config.stop_distance_m
        pts = decision.waypoints[1:]
        contact = blocked = False
        last: Scan | None = scan
        passed: list[tuple[float, float]] = []
        wants = self.strategy.wants_trail
        self._odometry_s = 0.0
        for i, (wx, wy) in enumerate(pts):
            dx, dy = float(wx) - est.x(), float(wy) - est.y()
            length = math.hypot(dx, dy)
            if length < 1e-6:
                continue
            n = max(1, math.ceil(length / every - 1e-9)) if every > 0 else 1
            heading = math.atan2(dy, dx)
            x0, y0 = est.x(), est.y()
            for k in range(1, n + 1):
                f = k / n
                target = gtsam.Pose2(x0 + f * dx, y0 + f * dy, heading)
                u = est.between(target)
                spread = self._spread(u) if last is not None else None
                if last is not None and blocked_by(last, (u.x(), u.y()), reach, spread):
                    if k == 1 and i < len(pts) - 1 and length <= self.robot_radius_m:
                        # A waypoint under the robot's disc is where it stands (a way's
                        # foot beside it, say, after a step away from a wall): on to the next.
                        break
                    slid = None
                    if self._refused and not passed:  # refused here again: slide
                        slid = slide(last, u, reach, self.config.slide_m, spread)
                    if slid is None:
                        blocked = True
                        break
                    u = slid
                result = self.body.move(u)
                est = est.compose(result.odometry)
                total = total.compose(result.odometry)
                dist += result.distance_m
                passed.append((total.x(), total.y()))
                if result.contact:
                    contact = True
                    break
                last = None
                if every > 0 and not (k == n and i == len(pts) - 1):
                    last = self.body.sense(along=True)
                    along.append((total, last))
                    if wants:  # laser odometry while driving
                        t0 = time.perf_counter()
                        self.strategy.along(total, last)
                        self._odometry_s += time.perf_counter() - t0
            if contact or blocked:
                break
        if blocked and along and along[-1][1] is last:
            along.pop()  # taken where the leg stops: the arrival's scan is taken there instead
        trail = along if wants else []
        self._passed = np.array(passed).reshape(-1, 2)
        self._refused = blocked and not passed
        return total, dist, contact, trail, blocked, self.body.sense()

    def _spread(self, u: gtsam.Pose2) -> np.ndarray | None:
        """The guard's allowance for the odometry's noise over the stretch ``u`` (robot
        frame): the covariance (2, 2) of the position error at its end
        (:func:`~explore_slam.slam.odometry.leg_covariance`), in the robot's frame, scaled by
        ``stop_sigmas`` squared; None without a motion model or with ``stop_sigmas`` 0."""
        if self.motion is None or self.config.stop_sigmas <= 0.0:
            return None
        cov = leg_covariance(gtsam.Pose2(), np.array([[u.x(), u.y()]]), self.motion)[:2, :2]
        # leg_covariance's x, y are in the arrival's frame, which faces along the stretch.
        rot = gtsam.Rot2(math.atan2(u.y(), u.x())).matrix()
        return np.asarray(self.config.stop_sigmas**2 * (rot @ cov @ rot.T))


#: Offsets :func:`slide` tries on either side, each a fraction of ``explorer.slide_m``.
SLIDE_STEPS = 5


def slide(
    scan: Scan,
    u: gtsam.Pose2,
    reach_m: float,
    slide_m: float,
    spread: np.ndarray | None = None,
) -> gtsam.Pose2 | None:
    """The stretch ``u`` (robot frame of ``scan``) with its end moved sideways by the
    smallest offset, ``slide_m / SLIDE_STEPS`` at a time and left before right, that
    :func:`blocked_by` passes (with ``reach_m`` and ``spread``); else ``u`` cut back to the
    longest whole ``1 / SLIDE_STEPS`` of it, no shorter than ``slide_m``, that passes; else,
    when the robot stands nearer a return than the guard keeps it (``reach_m`` and the
    spread's widest allowance), a step of ``slide_m`` straight away from the returns that
    near (:func:`step_away`) if that passes; None when none does (or ``u`` has no length).

    The second is for a door with a few centimetres to spare, set out for at a slant from
    off its axis: no end offset clears the near jamb from here, but the way there does, and
    the scan taken there sees the door from nearer its axis (the leg goes on under the
    guard, and a leg refused from there is decided again from there). The third is for a
    robot that odometry's drift left against a wall and whose way on turns toward it: every
    stretch that sets out that way brings it nearer the wall, and so does every decision
    made from there again."""
    length = math.hypot(u.x(), u.y())
    if slide_m <= 0.0 or length < 1e-9:
        return None
    nx, ny = -u.y() / length, u.x() / length
    for k in range(1, SLIDE_STEPS + 1):
        for side in (1.0, -1.0):
            off = side * slide_m * k / SLIDE_STEPS
            end = (u.x() + off * nx, u.y() + off * ny)
            if not blocked_by(scan, end, reach_m, spread):
                return gtsam.Pose2(end[0], end[1], u.theta())
    for k in range(SLIDE_STEPS - 1, 0, -1):
        f = k / SLIDE_STEPS
        if f * length < slide_m - 1e-9:
            break
        end = (f * u.x(), f * u.y())
        if not blocked_by(scan, end, reach_m, spread):
            return gtsam.Pose2(end[0], end[1], u.theta())
    keep = reach_m
    if spread is not None:
        keep += math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(spread, dtype=float))[-1]), 0.0))
    away = step_away(scan, keep, slide_m)
    if away is not None and not blocked_by(scan, (away.x(), away.y()), reach_m, spread):
        return away
    return None


def step_away(scan: Scan, within_m: float, length_m: float) -> gtsam.Pose2 | None:
    """A straight stretch of ``length_m`` (robot frame of ``scan``, heading along it) away
    from the returns within ``within_m`` of the robot: opposite the sum of their directions,
    so out of a corner along its bisector. None when no return is that near, or when they
    surround the robot (their directions mostly cancel: no way is away from all of them)."""
    pts = scan.points()
    if len(pts) == 0 or length_m <= 0.0:
        return None
    d = np.hypot(pts[:, 0], pts[:, 1])
    near = (d < within_m) & (d > 1e-9)
    if not near.any():
        return None
    pull = (pts[near] / d[near, None]).sum(axis=0)
    norm = float(np.hypot(*pull))
    if norm < 0.25 * int(near.sum()):  # mostly as much pull one way as the other
        return None
    ex, ey = -length_m * pull / norm
    return gtsam.Pose2(float(ex), float(ey), math.atan2(ey, ex))


def blocked_by(
    scan: Scan,
    stretch_xy: tuple[float, float],
    reach_m: float,
    spread: np.ndarray | None = None,
) -> bool:
    """Whether driving straight from the scan's pose to ``stretch_xy`` (metres, in the frame of
    the scan) brings the robot's centre within ``reach_m`` of a return, and at least a
    centimetre nearer to it than it stands: the swept disc would touch what the scan sees. A
    stretch along a wall the robot stands beside is not blocked by it.

    ``spread`` (2, 2, metres squared, the scan's frame): how far the robot may stray from the
    stretch by its end (a covariance, scaled to the allowance wanted). The reach toward a
    return then grows by the spread's extent in that return's direction, its square in
    proportion to how far along the stretch the return is nearest (the robot strays as it
    drives): a wall ahead is kept at the reach plus the error along the stretch, one beside
    it at the reach plus the smaller error across."""
    pts = scan.points()
    if len(pts) == 0:
        return False
    end = np.asarray(stretch_xy, dtype=float)
    length2 = float(end @ end)
    if length2 < 1e-12:
        return False
    t = np.clip(pts @ end / length2, 0.0, 1.0)
    off = pts - t[:, None] * end
    d = np.hypot(*off.T)
    d0 = np.hypot(pts[:, 0], pts[:, 1])
    reach = np.full(len(pts), reach_m)
    if spread is not None:
        n = off / np.maximum(d, 1e-9)[:, None]
        extent2 = np.einsum("ni,ij,nj->n", n, np.asarray(spread, dtype=float), n)
        reach = reach + np.sqrt(np.maximum(t * extent2, 0.0))
    return bool(np.any((d < reach) & (d < d0 - 0.01)))
