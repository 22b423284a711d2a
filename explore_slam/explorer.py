"""The decision loop: arrive, decide (timed), drive, sense; observers see every step.

The explorer only talks to the simulation through ``sense()`` and ``move()``; it never
reads the world. Decision time is the wall time of the strategy's ``arrive`` call:
mapping, SLAM update, frontier detection, tree update, target choice and path
planning (DESIGN.md); simulated sensing and motion are outside it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import gtsam

from explore_slam.config import ExplorerConfig
from explore_slam.sim.lidar import Scan
from explore_slam.sim.robot import MoveResult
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
    distance_m: float = 0.0
    """Distance driven by the move that followed this decision (odometry), metres."""
    contact: bool = False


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
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def decision_times_s(self) -> list[float]:
        return [s.decision_time_s for s in self.steps]


class Explorer:
    """Runs one strategy against a sensorimotor interface until it is done or a limit hits."""

    def __init__(
        self,
        strategy: Strategy,
        body: Sensorimotor,
        config: ExplorerConfig,
        observers: list[Observer] | None = None,
    ):
        self.strategy = strategy
        self.body = body
        self.config = config
        self.observers = list(observers or [])

    def run(self) -> Outcome:
        for ob in self.observers:
            ob.on_start(self.strategy)
        outcome = Outcome(status=BUDGET, reason="step budget exhausted")
        scan = self.body.sense()
        odom: gtsam.Pose2 | None = None
        trail: list[tuple[gtsam.Pose2, Scan]] = []
        dist = 0.0
        idle = 0
        seen_nodes = 0
        for k in range(self.config.max_steps):
            t0 = time.perf_counter()
            decision, arrival = self.strategy.arrive(scan, odom, dist, trail)
            dt = time.perf_counter() - t0
            step = Step(k, arrival, decision, dt)
            outcome.steps.append(step)
            for ob in self.observers:
                ob.on_step(step, self.strategy)
            if decision.kind == DONE:
                outcome.status, outcome.reason = COMPLETE, decision.reason or "done"
                break
            odom, dist, contact, trail = self._drive(decision)
            step.distance_m, step.contact = dist, contact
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
            if outcome.travel_m > self.config.max_travel_m:
                outcome.status = BUDGET
                outcome.reason = f"travel budget of {self.config.max_travel_m:g} m exhausted"
                break
            scan = self.body.sense()
        else:
            outcome.reason = f"step budget of {self.config.max_steps} exhausted"
        for ob in self.observers:
            ob.on_finish(outcome, self.strategy)
        log.info("exploration ended: %s (%s)", outcome.status, outcome.reason)
        return outcome

    def _drive(
        self, decision: Decision
    ) -> tuple[gtsam.Pose2, float, bool, list[tuple[gtsam.Pose2, Scan]]]:
        """Follow the waypoints by dead reckoning from the departure estimate.

        Returns the odometry of the whole leg (relative pose), its length, whether the
        robot touched an obstacle (it then stops the leg) and the trail: for a strategy
        that asks for it (``Strategy.wants_trail``), a scan every ``trail_scan_m`` metres
        along the leg with the odometry from the departure to it (the last piece of the
        leg ends at the arrival, whose scan the caller takes).
        """
        est = decision.departure
        total = gtsam.Pose2()
        dist = 0.0
        trail: list[tuple[gtsam.Pose2, Scan]] = []
        every = self.config.trail_scan_m if self.strategy.wants_trail else 0.0
        pts = decision.waypoints[1:]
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
                result = self.body.move(est.between(target))
                est = est.compose(result.odometry)
                total = total.compose(result.odometry)
                dist += result.distance_m
                if result.contact:
                    return total, dist, True, trail
                if every > 0 and not (k == n and i == len(pts) - 1):
                    trail.append((total, self.body.sense(along=True)))
        return total, dist, False, trail
