"""The simulated robot: true motion with odometry noise, and collisions with the ground truth.

The motion model is Thrun, Burgard & Fox, *Probabilistic Robotics*, sec. 5.4 (table 5.6,
``sample_motion_model_odometry``): a relative motion is a rotation ``rot1`` toward the
target, a translation ``trans`` and a rotation ``rot2`` to the final heading, each perturbed
by zero-mean Gaussian noise whose variance grows with the motion's size.

The robot is a disk of radius ``robot_radius_m`` that must never overlap an occupied cell of
the ground truth (cells outside the map count as occupied). Every straight sub-motion is checked
exactly (the swept disk against the cells' squares); the robot stops just before the first
contact and drops the rest of the command, and its odometry reports the part of the command
the wheels actually executed, as encoders would.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numba
import numpy as np
from scipy import ndimage

from explore_slam.config import MotionConfig

if TYPE_CHECKING:
    from explore_slam.world import World

logger = logging.getLogger(__name__)

#: Below this translation (metres) a motion is a pure rotation (rot1 = angle, rot2 = 0), as
#: atan2 of a vanishing displacement is meaningless.
PURE_ROTATION_M = 1e-9

#: The robot stops this far (metres, along its path) before the first contact: "just before".
CONTACT_BACKOFF_M = 1e-4


def wrap_angle(a: float) -> float:
    """``a`` in radians wrapped to ``(-pi, pi]``."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def decompose(u: gtsam.Pose2) -> tuple[float, float, float]:
    """A relative motion ``u`` (robot frame) as ``(rot1, trans, rot2)`` in rad, m, rad.

    ``rot1 = atan2(dy, dx)``, ``trans = |(dx, dy)|``, ``rot2 = wrap(theta - rot1)`` (Thrun et al.
    table 5.6 with the previous pose at the origin). A translation below
    :data:`PURE_ROTATION_M` is a pure rotation: ``(theta, 0, 0)``.
    """
    dx, dy, theta = float(u.x()), float(u.y()), float(u.theta())
    trans = math.hypot(dx, dy)
    if trans < PURE_ROTATION_M:
        return theta, 0.0, 0.0
    rot1 = math.atan2(dy, dx)
    return rot1, trans, wrap_angle(theta - rot1)


def compose_motion(rot1: float, trans: float, rot2: float) -> gtsam.Pose2:
    """The relative pose of rotating ``rot1``, driving ``trans`` forward, rotating ``rot2``."""
    return (
        gtsam.Pose2(0.0, 0.0, rot1)
        .compose(gtsam.Pose2(trans, 0.0, 0.0))
        .compose(gtsam.Pose2(0.0, 0.0, rot2))
    )


class OdometryMotionModel:
    """Thrun et al. sec. 5.4 odometry motion model (config: :class:`MotionConfig` alphas)."""

    def __init__(self, config: MotionConfig):
        self.config = config

    @property
    def exact(self) -> bool:
        c = self.config
        return c.alpha1 == 0.0 and c.alpha2 == 0.0 and c.alpha3 == 0.0 and c.alpha4 == 0.0

    def variances(self, rot1: float, trans: float, rot2: float) -> tuple[float, float, float]:
        """Noise variances of ``(rot1, trans, rot2)`` in rad^2, m^2, rad^2 (table 5.6)."""
        c = self.config
        return (
            c.alpha1 * rot1**2 + c.alpha2 * trans**2,
            c.alpha3 * trans**2 + c.alpha4 * (rot1**2 + rot2**2),
            c.alpha1 * rot2**2 + c.alpha2 * trans**2,
        )

    def sample_components(
        self, rot1: float, trans: float, rot2: float, rng: np.random.Generator | None
    ) -> tuple[float, float, float]:
        """The true ``(rot1, trans, rot2)`` (rad, m, rad) of a commanded one; exact if noiseless."""
        if rng is None or self.exact:
            return rot1, trans, rot2
        v1, vt, v2 = self.variances(rot1, trans, rot2)
        e = rng.normal(0.0, 1.0, size=3)
        return (
            rot1 + math.sqrt(v1) * float(e[0]),
            trans + math.sqrt(vt) * float(e[1]),
            rot2 + math.sqrt(v2) * float(e[2]),
        )

    def sample(self, u: gtsam.Pose2, rng: np.random.Generator | None) -> gtsam.Pose2:
        """A sample of the true relative motion (robot frame) when ``u`` was commanded.

        All alphas zero, or ``rng=None``, returns exactly ``u``.
        """
        if rng is None or self.exact:
            return gtsam.Pose2(u.x(), u.y(), u.theta())
        return compose_motion(*self.sample_components(*decompose(u), rng))


@dataclass
class MoveResult:
    """What one :meth:`Robot.move` did."""

    odometry: gtsam.Pose2
    """What the wheel encoders measured: the executed part of the command, robot frame."""
    contact: bool
    """The robot touched an obstacle and stopped early."""
    distance_m: float
    """True distance driven in metres."""


class Robot:
    """The simulated robot's ground truth: its true pose, collisions and odometry.

    ``world`` is the ground truth (only the simulator reads it), ``pose`` the start in the
    map frame, ``config`` the motion section, ``rng`` the source of odometry noise (None: exact).
    """

    def __init__(
        self,
        world: World,
        pose: gtsam.Pose2,
        config: MotionConfig,
        rng: np.random.Generator | None,
    ):
        self.world = world
        self.config = config
        self.model = OdometryMotionModel(config)
        self.rng = rng
        self.true_pose: gtsam.Pose2 = gtsam.Pose2(pose.x(), pose.y(), pose.theta())
        """True pose in the map frame."""
        self.distance_m = 0.0
        """Total true distance driven, metres."""
        self.sim_time_s = 0.0
        """Simulated time, seconds (turning at angular_speed, driving at linear_speed)."""
        self._occ = np.ascontiguousarray(world.occupied, dtype=np.bool_)
        self._res = float(world.resolution)
        self._origin = (float(world.origin[0]), float(world.origin[1]))
        self._safe = _safe_clearance(self._occ, self._res)
        if self.clearance_at(pose.x(), pose.y()) < config.robot_radius_m:
            logger.warning(
                "robot starts overlapping an obstacle at (%.3f, %.3f); it can only move away",
                pose.x(),
                pose.y(),
            )

    def clearance_at(self, x: float, y: float) -> float:
        """Exact distance in metres from the map point ``(x, y)`` to the nearest occupied cell
        (or the outside of the map); 0 inside one."""
        rc = self.world.frame.xy_to_cell(np.array([[x, y]]))[0]
        if not self.world.frame.contains(rc[None])[0] or self._occ[rc[0], rc[1]]:
            return 0.0
        # The nearest occupied centre is at most C = safe + sqrt(2)*res from the cell centre.
        window = float(self._safe[rc[0], rc[1]]) + 2.0 * math.sqrt(2.0) * self._res
        return float(
            _point_clearance(
                self._occ, self._origin[0], self._origin[1], self._res, float(x), float(y), window
            )
        )

    def _free_length(self, x: float, y: float, dx: float, dy: float, length: float) -> float:
        """Metres the disk at ``(x, y)`` can move along the unit ``(dx, dy)`` before contact."""
        return float(
            _first_contact(
                self._occ,
                self._safe,
                self._origin[0],
                self._origin[1],
                self._res,
                float(x),
                float(y),
                dx,
                dy,
                length,
                float(self.config.robot_radius_m),
            )
        )

    def move(self, u: gtsam.Pose2) -> MoveResult:
        """Execute the relative command ``u`` (robot frame): turn toward it, drive, turn.

        The translation is split into ``ceil(trans / step_m)`` equal odometry steps, each
        sampled from the motion model (the first carries ``rot1``, the last ``rot2``), so the
        noise grows with the distance driven, not with how a path was cut into commands. At
        the first contact the robot stops :data:`CONTACT_BACKOFF_M` before it and drops the rest
        of the command; the odometry then reports the commanded step's fraction it drove.
        """
        rot1, trans, rot2 = decompose(u)
        if trans == 0.0:
            steps = [(rot1, 0.0, 0.0)]
        else:
            n = max(1, math.ceil(trans / self.config.step_m - 1e-9))
            s = trans / n
            steps = [(rot1 if k == 0 else 0.0, s, rot2 if k == n - 1 else 0.0) for k in range(n)]
        odom = gtsam.Pose2()
        driven_total = 0.0
        contact = False
        for c1, ct, c2 in steps:
            t1, tt, t2 = self.model.sample_components(c1, ct, c2, self.rng)
            self._turn(t1)
            driven = self._drive(tt)
            driven_total += abs(driven)
            if driven != tt:
                contact = True
                fraction = driven / tt if tt != 0.0 else 0.0
                odom = odom.compose(compose_motion(c1, fraction * ct, 0.0))
                break
            self._turn(t2)
            odom = odom.compose(compose_motion(c1, ct, c2))
        return MoveResult(odometry=odom, contact=contact, distance_m=driven_total)

    # -------------------------------------------------------------- internals
    def _turn(self, angle: float) -> None:
        if angle != 0.0:
            self.true_pose = self.true_pose.compose(gtsam.Pose2(0.0, 0.0, angle))
            self.sim_time_s += abs(angle) / self.config.angular_speed_radps

    def _drive(self, dist: float) -> float:
        """Drive ``dist`` metres along the heading (backwards if negative); returns the signed
        distance actually driven before a contact."""
        if dist == 0.0:
            return 0.0
        th = float(self.true_pose.theta())
        sign = 1.0 if dist > 0.0 else -1.0
        dx, dy = sign * math.cos(th), sign * math.sin(th)
        length = abs(dist)
        free = self._free_length(self.true_pose.x(), self.true_pose.y(), dx, dy, length)
        if free < length:
            length = max(0.0, free - CONTACT_BACKOFF_M)
            driven = sign * length
        else:
            driven = dist
        if length > 0.0:
            self.true_pose = self.true_pose.compose(gtsam.Pose2(driven, 0.0, 0.0))
            self.distance_m += length
            self.sim_time_s += length / self.config.linear_speed_mps
        return driven


def _safe_clearance(occ: np.ndarray, res: float) -> np.ndarray:
    """Per cell, a lower bound in metres on the distance from ANY point of the cell to the
    nearest occupied cell's square (outside the map counts as occupied).

    The EDT gives the centre-to-centre distance ``C``; a point lies within half a diagonal of
    its cell's centre and a square within half a diagonal of its own, so ``C - sqrt(2)*res``.
    """
    padded = np.pad(~occ, 1, constant_values=False)
    centre = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res
    return np.ascontiguousarray(centre - math.sqrt(2.0) * res, dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def _slab(p: float, d: float, lo: float, hi: float) -> tuple[float, float]:
    """Parameter interval where ``p + s*d`` lies in ``[lo, hi]`` (empty: lo > hi)."""
    if d == 0.0:
        if lo <= p <= hi:
            return -math.inf, math.inf
        return math.inf, -math.inf
    a = (lo - p) / d
    b = (hi - p) / d
    return (a, b) if a <= b else (b, a)


@numba.njit(cache=True, nogil=True)
def _box_entry(
    px: float, py: float, dx: float, dy: float, x0: float, y0: float, x1: float, y1: float
) -> float:
    """Smallest ``s >= 0`` with ``p + s*d`` in the box ``[x0, x1] x [y0, y1]``; inf if none."""
    ax, bx = _slab(px, dx, x0, x1)
    ay, by = _slab(py, dy, y0, y1)
    lo = max(ax, ay, 0.0)
    hi = min(bx, by)
    return lo if lo <= hi else math.inf


@numba.njit(cache=True, nogil=True)
def _circle_entry(
    px: float, py: float, dx: float, dy: float, cx: float, cy: float, r: float
) -> float:
    """Smallest ``s >= 0`` with ``|p + s*d - c| <= r`` (``d`` unit); inf if none."""
    qx = px - cx
    qy = py - cy
    b = qx * dx + qy * dy
    c = qx * qx + qy * qy - r * r
    disc = b * b - c
    if disc < 0.0:
        return math.inf
    sq = math.sqrt(disc)
    s2 = -b + sq
    if s2 < 0.0:
        return math.inf
    return max(-b - sq, 0.0)


@numba.njit(cache=True, nogil=True)
def _square_entry(
    px: float, py: float, dx: float, dy: float, x0: float, y0: float, x1: float, y1: float, r: float
) -> float:
    """First ``s >= 0`` where the disk of radius ``r`` at ``p + s*d`` touches the square; inf if
    never. A disk that already overlaps the square at ``s = 0`` is blocked (0) only if it moves
    closer (the distance along a line is convex, so moving away never re-enters)."""
    qx = min(max(px, x0), x1)
    qy = min(max(py, y0), y1)
    ex = px - qx
    ey = py - qy
    if ex * ex + ey * ey < r * r:
        if ex == 0.0 and ey == 0.0:
            return 0.0  # centre inside the square
        return 0.0 if ex * dx + ey * dy < 0.0 else math.inf
    # Entry into the Minkowski sum of the square and the disk: two boxes and four circles.
    s = _box_entry(px, py, dx, dy, x0 - r, y0, x1 + r, y1)
    s = min(s, _box_entry(px, py, dx, dy, x0, y0 - r, x1, y1 + r))
    s = min(s, _circle_entry(px, py, dx, dy, x0, y0, r))
    s = min(s, _circle_entry(px, py, dx, dy, x1, y0, r))
    s = min(s, _circle_entry(px, py, dx, dy, x0, y1, r))
    s = min(s, _circle_entry(px, py, dx, dy, x1, y1, r))
    return s


@numba.njit(cache=True, nogil=True)
def _first_contact(
    occ: np.ndarray,
    safe: np.ndarray,
    ox: float,
    oy: float,
    res: float,
    px: float,
    py: float,
    dx: float,
    dy: float,
    length: float,
    radius: float,
) -> float:
    """Distance in metres the disk (``radius``) at ``(px, py)`` can move along the unit direction
    ``(dx, dy)`` before it touches an occupied cell (or the map's outside); ``length`` if it
    never does within ``length``.

    The path is cut into chunks; a chunk whose start cell's safe clearance exceeds the radius
    plus the chunk length is skipped, the others are checked exactly against every occupied
    square within reach.
    """
    rows, cols = occ.shape
    chunk = max(radius, 2.0 * res)
    s0 = 0.0
    while True:
        s1 = min(length, s0 + chunk)
        ax = px + s0 * dx
        ay = py + s0 * dy
        c = math.floor((ax - ox) / res)
        r = math.floor((ay - oy) / res)
        skip = 0 <= r < rows and 0 <= c < cols and safe[r, c] >= radius + (s1 - s0)
        if not skip:
            bx = px + s1 * dx
            by = py + s1 * dy
            c_lo = math.floor((min(ax, bx) - radius - ox) / res)
            c_hi = math.floor((max(ax, bx) + radius - ox) / res)
            r_lo = math.floor((min(ay, by) - radius - oy) / res)
            r_hi = math.floor((max(ay, by) + radius - oy) / res)
            best = math.inf
            for rr in range(r_lo, r_hi + 1):
                for cc in range(c_lo, c_hi + 1):
                    inside = 0 <= rr < rows and 0 <= cc < cols
                    if inside and not occ[rr, cc]:
                        continue
                    x0 = ox + cc * res
                    y0 = oy + rr * res
                    e = _square_entry(px, py, dx, dy, x0, y0, x0 + res, y0 + res, radius)
                    if e < best:
                        best = e
            if best <= s1:
                return best
        if s1 >= length:
            return length
        s0 = s1


@numba.njit(cache=True, nogil=True)
def _point_clearance(
    occ: np.ndarray, ox: float, oy: float, res: float, x: float, y: float, window: float
) -> float:
    """Exact distance (metres) from ``(x, y)`` to the nearest occupied square or the outside,
    searching the squares within ``window`` metres (the caller's upper bound)."""
    rows, cols = occ.shape
    best = min(x - ox, ox + cols * res - x, y - oy, oy + rows * res - y)
    if best <= 0.0:
        return 0.0
    r_lo = max(0, math.floor((y - window - oy) / res))
    r_hi = min(rows - 1, math.floor((y + window - oy) / res))
    c_lo = max(0, math.floor((x - window - ox) / res))
    c_hi = min(cols - 1, math.floor((x + window - ox) / res))
    for rr in range(r_lo, r_hi + 1):
        for cc in range(c_lo, c_hi + 1):
            if occ[rr, cc]:
                x0 = ox + cc * res
                y0 = oy + rr * res
                qx = min(max(x, x0), x0 + res)
                qy = min(max(y, y0), y0 + res)
                d = math.hypot(x - qx, y - qy)
                if d < best:
                    best = d
    return best
