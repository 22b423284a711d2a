"""The simulated world around the explorer: the only door to the ground truth.

The explorer calls :meth:`Simulation.sense` and :meth:`Simulation.move`; it never sees
the world or the true pose. The simulation keeps a log of the true pose of every scan
for the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from explore_slam.config import MotionConfig, SensorConfig
from explore_slam.sim.lidar import Lidar, Scan
from explore_slam.sim.robot import MoveResult, Robot
from explore_slam.world import World


@dataclass
class SenseRecord:
    """One scan and the true pose (map frame) it was taken at."""

    true_pose: gtsam.Pose2
    scan: Scan
    along: bool = False
    """Taken along a leg for localisation (a trail scan), not at an arrival."""


@dataclass
class Simulation:
    """A robot with a lidar in a ground-truth world, driven by relative motion commands."""

    world: World
    start: gtsam.Pose2
    sensor: SensorConfig
    motion: MotionConfig
    rng: np.random.Generator
    log: list[SenseRecord] = field(default_factory=list)
    contacts: int = 0

    def __post_init__(self) -> None:
        self.lidar = Lidar(self.sensor)
        self.robot = Robot(self.world, self.start, self.motion, self.rng)

    @property
    def true_pose(self) -> gtsam.Pose2:
        return self.robot.true_pose

    @property
    def distance_m(self) -> float:
        return float(self.robot.distance_m)

    @property
    def sim_time_s(self) -> float:
        return float(self.robot.sim_time_s)

    def sense(self, along: bool = False) -> Scan:
        """Scan at the true pose (range noise from the run's generator); ``along`` marks a
        scan taken along a leg for localisation rather than at an arrival."""
        scan = self.lidar.scan(self.world, self.robot.true_pose, self.rng)
        self.log.append(SenseRecord(self.robot.true_pose, scan, along))
        return scan

    @property
    def arrivals(self) -> list[SenseRecord]:
        """The scans taken at arrivals (the measurements), in order."""
        return [r for r in self.log if not r.along]

    def move(self, u: gtsam.Pose2) -> MoveResult:
        """Execute one relative command; returns what the odometry measured."""
        result = self.robot.move(u)
        if result.contact:
            self.contacts += 1
        return result
