"""Benchmarks: medians of the hot kernels on fixed synthetic inputs.

Only timings; printing is the command line's job. Each entry gives its median in
milliseconds and the target it is held to.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import gtsam
import numpy as np

from explore_slam.config import FrontierConfig, GridConfig, SensorConfig
from explore_slam.grid import GridFrame, OccupancyGrid


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (numba compilation, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _bench_world(size: int = 400, resolution: float = 0.1, seed: int = 0) -> np.ndarray:
    """A 400x400 box with walls and random pillars (bool, True = obstacle)."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((size, size), dtype=bool)
    occ[:3, :] = occ[-3:, :] = occ[:, :3] = occ[:, -3:] = True
    occ[size // 2 - 1 : size // 2 + 1, : size // 3] = True
    for _ in range(40):
        r, c = rng.integers(10, size - 10, 2)
        occ[r : r + 4, c : c + 4] = True
    occ[size // 2 - 8 : size // 2 + 8, size // 2 - 8 : size // 2 + 8] = False
    return occ


def kernel_medians(repeats: int = 200) -> dict[str, tuple[float, float]]:
    """``{kernel: (median ms, target ms)}`` for the per-step kernels on 400x400 grids."""
    from explore_slam.frontier import detect_frontiers
    from explore_slam.sim.lidar import Lidar, cast_rays
    from explore_slam.world import World

    res = 0.1
    occ = _bench_world(400, res)
    world = World("bench", occ, res, (0.0, 0.0))
    sensor = SensorConfig()
    lidar = Lidar(sensor)
    pose = gtsam.Pose2(20.05, 20.05, 0.3)
    angles_world = lidar.angles + pose.theta()
    out: dict[str, tuple[float, float]] = {}
    out["ray cast, 360 beams"] = (
        _median_ms(
            lambda: cast_rays(
                occ, world.frame, pose.x(), pose.y(), angles_world, sensor.max_range_m
            ),
            repeats,
        ),
        1.0,
    )
    scan = lidar.scan(world, pose, None)
    frame = GridFrame.around((20.0, 20.0), 20.0, res)
    grid = OccupancyGrid.empty(GridFrame(res, frame.origin, (400, 400)), GridConfig())
    out["scan integration, 400x400"] = (
        _median_ms(lambda: grid.integrate_scan(pose, scan.angles, scan.ranges, scan.hits), repeats),
        1.0,
    )
    out["entropy image, 400x400"] = (_median_ms(grid.entropy, repeats), 1.0)
    local = OccupancyGrid.empty(grid.frame, GridConfig())
    local.integrate_scan(pose, scan.angles, scan.ranges, scan.hits)
    merged = local.copy()
    merged.integrate_scan(gtsam.Pose2(21.0, 20.0, 0.0), scan.angles, scan.ranges, scan.hits)
    fcfg = FrontierConfig()
    out["frontier detection + segmentation, 400x400"] = (
        _median_ms(
            lambda: detect_frontiers(local, (pose.x(), pose.y()), fcfg, merged=merged), repeats
        ),
        2.0,
    )
    return out
