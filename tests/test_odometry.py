"""The leg covariance of slam/odometry.py against Monte Carlo runs of the simulated robot
driving the same waypoints the way the explorer does (turn toward each, drive)."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from explore_slam.config import MotionConfig
from explore_slam.sim.robot import Robot
from explore_slam.slam.odometry import leg_covariance
from explore_slam.world import World

MOTION = MotionConfig(alpha1=2e-3, alpha2=5e-4, alpha3=2e-3, alpha4=5e-4)
LEGS = {
    "straight": [[4.0, 0.0]],
    "about turn then drive": [[-3.0, 0.0]],
    "zig-zag": [[1.0, 1.0], [2.0, -0.5], [3.5, 0.5], [3.0, 2.0]],
}


def empty_world() -> World:
    occ = np.zeros((400, 400), dtype=bool)
    return World("open", occ, 0.1, (-20.0, -20.0))


def sample_errors(waypoints: list[list[float]], n: int, seed: int) -> np.ndarray:
    """``xi`` with ``T_true = T_odometry * Exp(xi)`` for ``n`` noisy drives of the leg."""
    rng = np.random.default_rng(seed)
    world = empty_world()
    out = np.empty((n, 3))
    robot = Robot(world, gtsam.Pose2(), MOTION, rng)
    for i in range(n):
        robot.true_pose = gtsam.Pose2()
        est = gtsam.Pose2()
        for wx, wy in waypoints:
            dx, dy = wx - est.x(), wy - est.y()
            target = gtsam.Pose2(wx, wy, math.atan2(dy, dx))
            est = est.compose(robot.move(est.between(target)).odometry)
        out[i] = gtsam.Pose2.Logmap(est.between(robot.true_pose))
    return out


@pytest.mark.parametrize("name", sorted(LEGS))
def test_matches_the_motion_model_by_monte_carlo(name: str) -> None:
    waypoints = LEGS[name]
    cov = leg_covariance(gtsam.Pose2(), np.array(waypoints), MOTION)
    xi = sample_errors(waypoints, 2000, seed=7)
    emp = np.cov(xi.T)
    sd, emp_sd = np.sqrt(np.diag(cov)), np.sqrt(np.diag(emp))
    # Standard deviations within 10 % (2000 samples give about 1.6 % of sampling error).
    np.testing.assert_allclose(sd, emp_sd, rtol=0.1)
    # And the correlations (heading with the sideways error above all).
    corr = cov / np.outer(sd, sd)
    emp_corr = emp / np.outer(emp_sd, emp_sd)
    np.testing.assert_allclose(corr, emp_corr, atol=0.08)


def test_turning_weighs_more_than_distance() -> None:
    """An about-turn leg of 3 m carries more heading uncertainty than a straight 4 m one."""
    straight = leg_covariance(gtsam.Pose2(), np.array(LEGS["straight"]), MOTION)
    turn = leg_covariance(gtsam.Pose2(), np.array(LEGS["about turn then drive"]), MOTION)
    assert turn[2, 2] > 5 * straight[2, 2]


def test_noiseless_model_and_empty_leg_give_zero() -> None:
    exact = MotionConfig(alpha1=0.0, alpha2=0.0, alpha3=0.0, alpha4=0.0)
    assert not leg_covariance(gtsam.Pose2(), np.array(LEGS["zig-zag"]), exact).any()
    assert not leg_covariance(gtsam.Pose2(1.0, 2.0, 0.3), np.array([[1.0, 2.0]]), MOTION).any()
