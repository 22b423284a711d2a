"""The covariance of a leg's odometry, propagated through the odometry motion model.

A leg is driven as a sequence of moves toward its waypoints, each a turn toward the next
waypoint and a straight drive, cut into odometry steps of ``step_m`` (as the robot does, see
:class:`explore_slam.sim.robot.Robot`). Each step's noise follows Thrun et al.'s odometry
model (sec. 5.4, table 5.6): each of its two turns has variance ``alpha1 * rot^2 + alpha2 *
trans^2`` and the drive ``alpha3 * trans^2 + alpha4 * (rot1^2 + rot2^2)``. The estimator
assumes the same model the robot is specified with (``motion`` section), as a localisation
stack is given its odometry's noise parameters.

Propagating it matters because a leg's heading error comes mostly from its turns, not from
its length: a leg that turns around in a narrow corridor and zig-zags through two doors
carries several times the heading uncertainty of a straight leg of the same length, and a
pose graph told otherwise rejects the scan matches that would correct it.

Convention (GTSAM's, as in :mod:`explore_slam.slam.pose_graph`): the covariance of the leg's
relative pose ``T`` is that of ``xi`` in ``T_true = T * Exp(xi)``, i.e. x, y in the frame of
the arrival, then heading.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from explore_slam.config import MotionConfig


def leg_covariance(
    departure: gtsam.Pose2, waypoints: np.ndarray, motion: MotionConfig
) -> np.ndarray:
    """Covariance (3, 3) of the odometry of driving from ``departure`` through ``waypoints``.

    ``departure``: the robot's pose at the start of the leg; ``waypoints`` (k, 2): the points
    it drives to in turn, in the same frame (metres; the first may be the departure's
    position, as in a :class:`explore_slam.strategies.base.Decision`). Moves are cut into
    ``ceil(length / step_m)`` steps, the first of which carries the turn. Zero for a leg with
    no motion or a noiseless model.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    a1, a2, a3, a4 = motion.alpha1, motion.alpha2, motion.alpha3, motion.alpha4
    cov = np.zeros((3, 3))
    x, y, heading = departure.x(), departure.y(), departure.theta()
    for wx, wy in pts:
        dx, dy = float(wx) - x, float(wy) - y
        length = math.hypot(dx, dy)
        if length < 1e-6:
            continue
        target = math.atan2(dy, dx)
        rot = math.atan2(math.sin(target - heading), math.cos(target - heading))
        n = max(1, math.ceil(length / motion.step_m - 1e-9))
        s = length / n
        for k in range(n):
            r = rot if k == 0 else 0.0
            v_rot1 = a1 * r * r + a2 * s * s
            v_trans = a3 * s * s + a4 * r * r
            v_rot2 = a2 * s * s  # the step's final turn is zero, its noise is not
            # One step u = turn r, drive s, turn 0; its noise (e_rot1, e_trans, e_rot2) in the
            # tangent at the step's end: e_rot1 displaces the end sideways by s * e_rot1.
            jac = np.array([[0.0, 1.0, 0.0], [s, 0.0, 0.0], [1.0, 0.0, 1.0]])
            q = jac @ np.diag([v_rot1, v_trans, v_rot2]) @ jac.T
            cov = propagate(cov, gtsam.Pose2(0.0, 0.0, r).compose(gtsam.Pose2(s, 0.0, 0.0)), q)
        x, y, heading = float(wx), float(wy), target
    return np.asarray(0.5 * (cov + cov.T))


def propagate(cov: np.ndarray, step: gtsam.Pose2, step_cov: np.ndarray) -> np.ndarray:
    """The covariance (3, 3, GTSAM's convention) of ``T * step`` from that of ``T`` (``cov``)
    and that of ``step`` (``step_cov``), the two independent: ``Ad(step^-1) cov Ad(step^-1)^T +
    step_cov``."""
    ad = np.asarray(step.inverse().AdjointMap())
    return np.asarray(ad @ cov @ ad.T + step_cov)
