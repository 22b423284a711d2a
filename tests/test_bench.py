"""The SLAM kernels' benchmark inputs (bench.slam_inputs) are what the rows claim: two full
scans a few centimetres and a degree apart that ICP and the correlative match both register."""

from __future__ import annotations

import math

import gtsam

from explore_slam.bench import slam_inputs
from explore_slam.config import SensorConfig, SlamConfig
from explore_slam.slam.icp import register
from explore_slam.slam.scan_match import match_scan


def test_slam_inputs_register_by_icp_and_by_correlative_match() -> None:
    s = slam_inputs()
    assert len(s.points) == len(s.reference) == SensorConfig().n_beams  # every beam hits
    true = gtsam.Pose2(0.04, -0.03, math.radians(1.0))
    cfg = SlamConfig()
    r = register(s.points, s.reference, s.guess, cfg.icp_max_distance_m, 0.01)
    assert r is not None and r.converged and r.inlier_fraction > 0.5
    err = true.between(r.pose)
    assert math.hypot(err.x(), err.y()) < 0.005 and abs(err.theta()) < 0.002
    m = match_scan(s.points, s.grid, s.guess, *s.window, cfg)
    assert m.ok
    err = true.between(m.pose)
    assert math.hypot(err.x(), err.y()) < s.grid.resolution and abs(err.theta()) < 0.02
    # The same inputs every time.
    again = slam_inputs()
    assert (again.points == s.points).all() and again.guess.equals(s.guess, 0.0)
