"""What every exploration strategy gives the explorer loop."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from explore_slam.config import GridConfig
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.sim.lidar import Scan

#: Kinds of decision: go down to a child, up to the parent, to an SF goal, or stop.
DOWN, UP, GOAL, DONE = "down", "up", "goal", "done"


def integrate(grid: OccupancyGrid, pose: gtsam.Pose2, scan: Scan, config: GridConfig) -> None:
    """Map one scan into ``grid`` at ``pose`` (hits marked ``hit_extension_m`` past the range)."""
    grid.integrate_scan(pose, scan.angles, scan.ranges, scan.hits, config.hit_extension_m)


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


@dataclass
class Decision:
    """Where to go next, decided at an arrival."""

    kind: str
    """One of DOWN, UP, GOAL (SF) or DONE."""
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

    @property
    def wants_trail(self) -> bool:
        """Whether the explorer should take scans along each leg (see :meth:`arrive`)."""
        return False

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
    def final_map(self, frame: GridFrame, frame_pose: gtsam.Pose2) -> OccupancyGrid:
        """The whole estimated map rendered over ``frame``, placed at ``frame_pose``."""

    @property
    @abstractmethod
    def n_nodes(self) -> int:
        """Nodes of the tree (dfs) or goals chosen (sf)."""

    @property
    def n_loop_closures(self) -> int:
        return 0
