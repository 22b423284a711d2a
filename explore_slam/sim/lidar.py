"""The simulated 360-degree laser scanner: exact ray casting on the ground-truth grid.

The paper's robot "had a simulated 360 degree laser scanner, which was calculated using a
ray-tracing algorithm" (Ryu & Chung, sec. 5). Here every beam walks the grid cell by cell
(Amanatides & Woo's exact traversal) from the sensor's metric position until it enters an
occupied cell, so the range is the exact distance to the first obstacle boundary crossed.

Conventions (as in :mod:`explore_slam.grid`): the occupancy array is bool ``[row, col] =
[y, x]``, cell ``(r, c)`` covers ``[ox + c*res, ox + (c+1)*res) x [oy + r*res, oy + (r+1)*res)``
(half-open, so a ray running exactly along a grid line belongs to the cell above / right of
it). Cells outside the grid count as occupied: a beam leaving an open map edge hits the border.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numba
import numpy as np

from explore_slam.config import SensorConfig
from explore_slam.grid import GridFrame

if TYPE_CHECKING:
    from explore_slam.world import World


def beam_angles(n_beams: int) -> np.ndarray:
    """Beam angles ``(n_beams,)`` in radians relative to the heading: ``-pi + i * 2pi / n``.

    Beam 0 points backwards; angles increase counter-clockwise and stay in ``[-pi, pi)``.
    """
    if n_beams < 1:
        raise ValueError(f"n_beams must be positive, got {n_beams}")
    return -math.pi + np.arange(n_beams, dtype=np.float64) * (2.0 * math.pi / n_beams)


def cast_rays(
    occupied: np.ndarray,
    frame: GridFrame,
    x: float,
    y: float,
    angles_world: np.ndarray,
    max_range: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray casting from the metric point ``(x, y)`` over the bool grid ``occupied``.

    ``occupied`` is bool ``(rows, cols)`` laid out by ``frame`` (``[row, col] = [y, x]``);
    ``angles_world`` ``(n,)`` are beam directions in radians in the grid's frame (heading plus
    relative beam angle); ``max_range`` in metres.

    Returns ``(ranges, hits)``: float64 ``(n,)`` metres from ``(x, y)`` to the first point where
    the beam enters an occupied cell (or leaves the grid), and bool ``(n,)``. A beam with no
    such point within ``max_range`` gets ``max_range`` and ``hit=False``. A start inside an
    occupied cell or outside the grid gives range 0 and ``hit=True`` for every beam.
    """
    occ = np.ascontiguousarray(occupied, dtype=np.bool_)
    if occ.shape != tuple(frame.shape):
        raise ValueError(f"occupied shape {occ.shape} does not match frame {frame.shape}")
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(max_range)):
        raise ValueError(f"non-finite ray origin ({x}, {y}) or max_range {max_range}")
    if max_range < 0:
        raise ValueError(f"max_range must be >= 0, got {max_range}")
    angles = np.ascontiguousarray(angles_world, dtype=np.float64).reshape(-1)
    ranges = np.empty(angles.shape[0], dtype=np.float64)
    hits = np.empty(angles.shape[0], dtype=np.bool_)
    _cast(
        occ,
        float(frame.origin[0]),
        float(frame.origin[1]),
        float(frame.resolution),
        float(x),
        float(y),
        angles,
        float(max_range),
        ranges,
        hits,
    )
    return ranges, hits


@numba.njit(cache=True, nogil=True)
def _cast(
    occ: np.ndarray,
    ox: float,
    oy: float,
    res: float,
    x: float,
    y: float,
    angles: np.ndarray,
    max_range: float,
    ranges: np.ndarray,
    hits: np.ndarray,
) -> None:
    """Amanatides & Woo traversal per beam; ``t`` is the distance along the beam in cells."""
    rows, cols = occ.shape
    gx = (x - ox) / res
    gy = (y - oy) / res
    col0 = math.floor(gx)
    row0 = math.floor(gy)
    blocked = not (0 <= row0 < rows and 0 <= col0 < cols) or occ[row0, col0]
    t_max = max_range / res
    inf = math.inf
    for i in range(angles.shape[0]):
        if blocked:
            ranges[i] = 0.0
            hits[i] = True
            continue
        dx = math.cos(angles[i])
        dy = math.sin(angles[i])
        col = col0
        row = row0
        step_c = 1 if dx > 0.0 else -1
        step_r = 1 if dy > 0.0 else -1
        t_dx = abs(1.0 / dx) if dx != 0.0 else inf
        t_dy = abs(1.0 / dy) if dy != 0.0 else inf
        # Distance (cells) along the beam to the next vertical / horizontal grid line.
        if dx > 0.0:
            t_mx = (col + 1 - gx) * t_dx
        elif dx < 0.0:
            t_mx = (gx - col) * t_dx
        else:
            t_mx = inf
        if dy > 0.0:
            t_my = (row + 1 - gy) * t_dy
        elif dy < 0.0:
            t_my = (gy - row) * t_dy
        else:
            t_my = inf
        hit = False
        t = 0.0
        while True:
            if t_mx < t_my:
                t = t_mx
                t_mx += t_dx
                col += step_c
            else:
                t = t_my
                t_my += t_dy
                row += step_r
            if not t <= t_max:  # also ends a NaN beam
                break
            if row < 0 or row >= rows or col < 0 or col >= cols or occ[row, col]:
                hit = True
                break
        if hit:
            ranges[i] = t * res
            hits[i] = True
        else:
            ranges[i] = max_range
            hits[i] = False


@dataclass(frozen=True)
class Scan:
    """One 360-degree scan, in the robot (sensor) frame at the pose it was taken from."""

    angles: np.ndarray
    """Beam angles ``(n,)`` in radians relative to the heading."""
    ranges: np.ndarray
    """Measured ranges ``(n,)`` in metres; ``max_range`` where a beam hit nothing."""
    hits: np.ndarray
    """Bool ``(n,)``: the beam ended on an obstacle."""
    max_range: float
    """The sensor's maximum range in metres."""

    def points(self) -> np.ndarray:
        """Hit endpoints ``(k, 2)`` as ``[x, y]`` in metres in the robot frame (beam order)."""
        a = self.angles[self.hits]
        r = self.ranges[self.hits]
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


class Lidar:
    """A 360-degree laser scanner with Gaussian range noise (config: :class:`SensorConfig`)."""

    def __init__(self, config: SensorConfig):
        self.config = config
        self.angles = beam_angles(config.n_beams)
        """Relative beam angles ``(n_beams,)`` in radians (see :func:`beam_angles`)."""
        self.max_range = float(config.max_range_m)
        """Maximum range in metres."""

    def scan(self, world: World, pose: gtsam.Pose2, rng: np.random.Generator | None) -> Scan:
        """Cast every beam from the TRUE ``pose`` (map frame) in ``world``'s ground truth.

        Hit beams get zero-mean Gaussian noise of standard deviation ``range_sigma_m``, clipped
        to ``[0, max_range]`` (a noisy hit stays a hit); missed beams report ``max_range``
        exactly. ``rng=None`` or ``range_sigma_m == 0`` gives the exact ranges.
        """
        ranges, hits = cast_rays(
            world.occupied,
            world.frame,
            float(pose.x()),
            float(pose.y()),
            float(pose.theta()) + self.angles,
            self.max_range,
        )
        sigma = float(self.config.range_sigma_m)
        if rng is not None and sigma > 0.0:
            k = int(hits.sum())
            if k:
                ranges[hits] = np.clip(
                    ranges[hits] + rng.normal(0.0, sigma, size=k), 0.0, self.max_range
                )
        return Scan(angles=self.angles.copy(), ranges=ranges, hits=hits, max_range=self.max_range)
