"""The explorer's motion guard: a stretch the latest scan shows blocked is not driven, and a
leg refused before it moved, where the leg before it was refused too, slides sideways to the
nearest stretch the scan lets pass, or is cut back to the longest part of it that passes, or,
when the robot stands against a wall, steps straight away from it; a refused waypoint under
the robot's disc is passed over for the next."""

from __future__ import annotations

import math
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from explore_slam.config import ExplorerConfig, MotionConfig, SensorConfig
from explore_slam.explorer import SLIDE_STEPS, Explorer, blocked_by, slide, step_away
from explore_slam.ground_truth import World
from explore_slam.sim.lidar import Scan
from explore_slam.sim.simulation import Simulation
from explore_slam.strategies.base import DOWN, Decision

REACH = 0.21  # robot radius 0.2 m plus the default stop distance


def _wall_scan(y: float, n: int = 720) -> Scan:
    """A scan of an endless straight wall at ``y`` (robot frame, metres) and nothing else."""
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    with np.errstate(divide="ignore"):
        ranges = y / np.sin(angles)
    hits = (ranges > 0) & (ranges < 6.0)
    return Scan(angles, np.where(hits, ranges, 6.0), hits, 6.0)


def test_a_stretch_toward_a_wall_is_blocked_and_one_along_it_is_not() -> None:
    scan = _wall_scan(0.3)
    assert blocked_by(scan, (0.5, 0.2), REACH)  # ends 0.1 m off the wall
    assert not blocked_by(scan, (1.0, 0.0), REACH)  # along it, 0.3 m off
    # Standing nearer than the reach, moving straight off the wall is not blocked; along
    # it is (the wall ahead comes nearer than it stands).
    near = _wall_scan(0.15)
    assert not blocked_by(near, (0.0, -0.5), REACH)
    assert blocked_by(near, (0.5, 0.0), REACH)


def test_slide_takes_the_nearest_offset_away_from_what_blocks() -> None:
    scan = _wall_scan(0.3)
    u = gtsam.Pose2(0.6, 0.1, 0.165)  # the end 0.2 m off the wall: refused
    assert blocked_by(scan, (u.x(), u.y()), REACH)
    slid = slide(scan, u, REACH, 0.1)
    assert slid is not None
    assert not blocked_by(scan, (slid.x(), slid.y()), REACH)
    assert slid.theta() == pytest.approx(u.theta())
    off = np.array([slid.x() - u.x(), slid.y() - u.y()])
    along = np.array([u.x(), u.y()]) / math.hypot(u.x(), u.y())
    assert off @ along == pytest.approx(0.0, abs=1e-12)  # sideways only
    step = 0.1 / SLIDE_STEPS
    assert np.hypot(*off) == pytest.approx(step)  # the smallest offset that passes
    assert off[1] < 0  # away from the wall (the other side is tried first, and refused)
    assert slide(scan, u, REACH, 0.0) is None


def test_slide_gives_up_when_no_offset_within_reach_passes() -> None:
    scan = _wall_scan(0.3)
    head_on = gtsam.Pose2(0.05, 0.25, 1.4)  # into the wall: no sideways offset clears it
    assert slide(scan, head_on, REACH, 0.1) is None
    assert slide(scan, gtsam.Pose2(), REACH, 0.1) is None  # no stretch at all


def _scan_of(points: list[tuple[float, float]], n: int = 3600) -> Scan:
    """A scan whose beams return at ``points`` (robot frame, metres; the nearest per beam)
    and reach nothing elsewhere."""
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    ranges, hits = np.full(n, 6.0), np.zeros(n, dtype=bool)
    for x, y in points:
        i = round((math.atan2(y, x) + math.pi) / (2 * math.pi) * n) % n
        r = math.hypot(x, y)
        if not hits[i] or r < ranges[i]:
            ranges[i], hits[i] = r, True
    return Scan(angles, ranges, hits, 6.0)


def test_slide_cuts_the_stretch_back_when_no_offset_passes() -> None:
    # A door 0.46 m wide in a wall 0.45 m ahead, its axis 0.21 m to the left: set out for at
    # a slant through it, the stretch clips the near jamb, and so does every end offset up to
    # 0.1 m. Its first fifth stays clear of the wall: the robot gets there, nearer the axis.
    wall = [(x, -0.45) for x in np.arange(-2.0, -0.02, 0.01)]
    wall += [(x, -0.45) for x in np.arange(0.44, 2.0, 0.01)]
    wall += [(x, y) for x in (-0.02, 0.44) for y in np.arange(-0.45, -0.61, -0.01)]
    scan = _scan_of(wall)
    u = gtsam.Pose2(0.3, -1.0, -1.28)
    assert blocked_by(scan, (u.x(), u.y()), REACH)
    slid = slide(scan, u, REACH, 0.1)
    assert slid is not None and slid.theta() == pytest.approx(u.theta())
    assert (slid.x(), slid.y()) == pytest.approx((0.2 * u.x(), 0.2 * u.y()))
    assert not blocked_by(scan, (slid.x(), slid.y()), REACH)
    # No part of it shorter than slide_m is taken: here no cut passes.
    assert slide(scan, u, REACH, 0.25) is None


def test_slide_steps_away_from_a_wall_the_robot_stands_against() -> None:
    # Drift left the robot 0.205 m from a wall on its left (its radius is 0.2 m) and its way
    # on turns 30 degrees toward it: every stretch that way, slid or cut back, comes nearer
    # the wall. A step of slide_m straight off the wall passes, heading along it.
    scan = _wall_scan(0.205)
    u = gtsam.Pose2(0.8, 0.46, 0.52)
    assert blocked_by(scan, (u.x(), u.y()), REACH)
    slid = slide(scan, u, REACH, 0.1)
    assert slid is not None
    assert (slid.x(), slid.y(), slid.theta()) == pytest.approx((0.0, -0.1, -math.pi / 2))
    assert not blocked_by(scan, (slid.x(), slid.y()), REACH)
    # Standing clear of the reach, the robot does not step back from a wall it heads into.
    assert slide(_wall_scan(0.3), gtsam.Pose2(0.05, 0.25, 1.4), REACH, 0.1) is None


def test_step_away_leaves_a_corner_along_its_bisector_and_not_a_narrow_gap() -> None:
    corner = _scan_of(
        [(0.205, y) for y in np.arange(-2.0, 0.205, 0.005)]
        + [(x, 0.205) for x in np.arange(-2.0, 0.205, 0.005)]
    )
    away = step_away(corner, 0.25, 0.1)
    assert away is not None
    assert (away.x(), away.y()) == pytest.approx((-0.1 / math.sqrt(2),) * 2, abs=0.005)
    assert away.theta() == pytest.approx(-3 * math.pi / 4, abs=0.05)
    assert step_away(corner, 0.2, 0.1) is None  # no return that near
    gap = _scan_of([(x, y) for x in np.arange(-2.0, 2.0, 0.005) for y in (-0.21, 0.21)])
    assert step_away(gap, 0.25, 0.1) is None  # walls on both sides: no way is away


def _door_world() -> World:
    """A 4 m x 3 m room at 5 cm cells split by a wall at x = 2.0-2.05 m with a door between
    y = 1.2 and 1.8 m."""
    occ = np.zeros((60, 80), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    occ[:, 40] = True
    occ[24:36, 40] = False
    return World("door", occ, 0.05, (0.0, 0.0))


def _door_sim(start: gtsam.Pose2) -> Simulation:
    """The door world from ``start``, with exact motion and ranges."""
    noiseless = MotionConfig(alpha1=0.0, alpha2=0.0, alpha3=0.0, alpha4=0.0)
    return Simulation(
        _door_world(), start, SensorConfig(range_sigma_m=0.0), noiseless, np.random.default_rng(0)
    )


@pytest.mark.parametrize("slide_m", [0.1, 0.0])
def test_a_leg_a_jamb_refuses_twice_slides_through_the_door(slide_m: float) -> None:
    # The plan crosses the door 0.2 m from its lower jamb, as a map a cell off would have it:
    # the scan shows the jamb nearer than the reach. The first time the leg is refused before
    # it moved (the strategy may decide otherwise from there); given the same leg again from
    # the same place, it slides a few centimetres and passes. Without the slide it is refused
    # every time.
    start = gtsam.Pose2(1.7, 1.45, 0.0)
    sim = _door_sim(start)
    config = ExplorerConfig(slide_m=slide_m)
    strategy = SimpleNamespace(wants_trail=False)  # all the driving reads of a strategy
    explorer = Explorer(strategy, sim, config)  # type: ignore[arg-type]
    decision = Decision(
        DOWN,
        waypoints=np.array([[0.0, 0.0], [0.6, -0.09], [1.2, -0.09]]),
        departure=gtsam.Pose2(),
        target=1,
    )
    _, dist, contact, _, blocked, _ = explorer._drive(decision, sim.sense())
    assert blocked and dist == 0.0  # refused once: no slide yet
    _, dist, contact, _, blocked, _ = explorer._drive(decision, sim.sense())
    assert not contact and sim.contacts == 0
    if slide_m > 0:
        assert not blocked and dist > 1.0
        assert sim.true_pose.x() > 2.5  # through the door
    else:
        assert blocked and dist == 0.0


def test_a_leg_refused_after_the_robot_moved_does_not_slide() -> None:
    # A leg that drives a stretch and is then refused stops there; the next leg refused at
    # its first stretch is a first refusal at a new place, and does not slide either.
    sim = _door_sim(gtsam.Pose2(1.1, 1.45, 0.0))
    strategy = SimpleNamespace(wants_trail=False)
    explorer = Explorer(strategy, sim, ExplorerConfig(slide_m=0.1))  # type: ignore[arg-type]
    leg = Decision(
        DOWN,
        waypoints=np.array([[0.0, 0.0], [0.6, 0.0], [1.2, -0.09], [1.8, -0.09]]),
        departure=gtsam.Pose2(),
        target=1,
    )
    _, dist, _, _, blocked, _ = explorer._drive(leg, sim.sense())
    assert blocked and dist == pytest.approx(0.6)  # one stretch, then the jamb
    here = sim.true_pose
    on = Decision(
        DOWN,
        waypoints=np.array([[here.x() - 1.1, 0.0], [1.2, -0.09], [1.8, -0.09]]),
        departure=gtsam.Pose2(here.x() - 1.1, 0.0, 0.0),
        target=1,
    )
    _, dist, contact, _, blocked, _ = explorer._drive(on, sim.sense())
    assert blocked and dist == 0.0 and not contact


def test_each_scan_along_a_leg_is_handed_to_the_strategy_as_it_is_taken() -> None:
    # Laser odometry runs while the robot drives: the strategy gets every scan of the trail,
    # in order and with its odometry, before the arrival; the time it took is the leg's own.
    sim = _door_sim(gtsam.Pose2(0.6, 1.45, 0.0))
    seen: list[tuple[gtsam.Pose2, Scan, int]] = []
    strategy = SimpleNamespace(
        wants_trail=True, along=lambda o, s: seen.append((o, s, len(sim.log)))
    )
    explorer = Explorer(strategy, sim, ExplorerConfig(trail_scan_m=0.25))  # type: ignore[arg-type]
    leg = Decision(
        DOWN, waypoints=np.array([[0.0, 0.0], [1.0, 0.0]]), departure=gtsam.Pose2(), target=1
    )
    _, dist, _, trail, blocked, _ = explorer._drive(leg, sim.sense())
    assert not blocked and dist == pytest.approx(1.0)
    assert len(trail) == 3 and len(seen) == 3
    for (o, s), (o_seen, s_seen, n_scans) in zip(trail, seen, strict=True):
        assert s is s_seen and o.equals(o_seen, 0.0)
        assert sim.log[n_scans - 1].scan is s  # handed over right after it was taken
    assert explorer._odometry_s > 0.0
    # A strategy that keeps no trail gets none, and no time is counted.
    strategy.wants_trail = False
    seen.clear()
    _, _, _, trail, _, _ = explorer._drive(leg, sim.sense())
    assert trail == [] and seen == [] and explorer._odometry_s == 0.0


def test_a_refused_waypoint_under_the_robot_is_passed_over_for_the_next() -> None:
    # The way back begins at its foot beside the robot, 0.12 m toward the wall the robot
    # stands 0.25 m from (a step away from it left it there): that stretch ends inside the
    # guard's reach and is refused. The waypoint lies within the robot's radius, so the robot
    # stands there already: it drives on to the next along the wall, without touching it.
    # The last waypoint, the leg's goal, is never passed over.
    start = gtsam.Pose2(0.5, 0.05 + 0.25, 0.0)
    way = np.array([[0.0, 0.0], [0.0, -0.12], [1.0, 0.15]])
    sim = _door_sim(start)
    strategy = SimpleNamespace(wants_trail=False)
    explorer = Explorer(strategy, sim, ExplorerConfig(slide_m=0.0))  # type: ignore[arg-type]
    leg = Decision(DOWN, waypoints=way, departure=gtsam.Pose2(), target=1)
    _, dist, contact, _, blocked, _ = explorer._drive(leg, sim.sense())
    assert not blocked and not contact and sim.contacts == 0
    assert dist == pytest.approx(math.hypot(1.0, 0.15))
    assert sim.true_pose.x() == pytest.approx(1.5) and sim.true_pose.y() == pytest.approx(0.45)
    sim = _door_sim(start)
    explorer = Explorer(strategy, sim, ExplorerConfig(slide_m=0.0))  # type: ignore[arg-type]
    goal = Decision(DOWN, waypoints=way[:2], departure=gtsam.Pose2(), target=1)
    _, dist, _, _, blocked, _ = explorer._drive(goal, sim.sense())
    assert blocked and dist == 0.0


def _wall_ahead_world() -> World:
    """A 6 m x 3 m room at 5 cm cells with a wall across it at x = 3.0-3.05 m."""
    occ = np.zeros((60, 120), dtype=bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    occ[:, 60] = True
    return World("wall ahead", occ, 0.05, (0.0, 0.0))


NOISY = MotionConfig(alpha1=0.0, alpha2=0.0, alpha3=0.002, alpha4=0.0)
"""Translation noise alone, twice the default's."""


def _drive_at_the_wall(motion: MotionConfig | None, seed: int) -> Simulation:
    """A leg planned 2 m through the wall (a map that has the wall wrong), whose first
    stretch of a metre ends 1.5 cm beyond the guard's reach of it, driven with the
    odometry's translation noise; the explorer knows the model when ``motion`` is given."""
    sim = Simulation(
        _wall_ahead_world(),
        gtsam.Pose2(3.0 - REACH - 0.015 - 1.0, 1.5, 0.0),
        SensorConfig(range_sigma_m=0.0),
        NOISY,
        np.random.default_rng(seed),
    )
    strategy = SimpleNamespace(wants_trail=False)
    explorer = Explorer(strategy, sim, ExplorerConfig(), motion=motion)  # type: ignore[arg-type]
    leg = Decision(
        DOWN, waypoints=np.array([[0.0, 0.0], [2.0, 0.0]]), departure=gtsam.Pose2(), target=1
    )
    _, _, contact, _, blocked, _ = explorer._drive(leg, sim.sense())
    assert blocked or contact
    return sim


def test_the_guard_widens_by_the_odometry_noise_and_the_robot_stops_short_of_the_wall() -> None:
    # The guard lets a stretch end a centimetre from what the scan shows; over a metre the
    # odometry's noise alone carries the robot a few centimetres further than commanded, so
    # a guard that ignores it touches the wall on some legs. Widened by three standard
    # deviations of that noise along the stretch, it refuses the stretch and no leg touches.
    plain = [_drive_at_the_wall(None, seed) for seed in range(30)]
    assert sum(sim.contacts for sim in plain) > 0
    for seed in range(30):
        sim = _drive_at_the_wall(NOISY, seed)
        assert sim.contacts == 0 and sim.true_pose.x() == pytest.approx(3.0 - REACH - 1.015)


def test_the_noise_allowance_is_along_the_stretch_not_across_it() -> None:
    # The default odometry strays along a stretch (its translation noise) far more than
    # across it: a wall ahead is kept at the reach plus the error along, while a stretch
    # along a wall beside the robot is not refused for the error it does not have across.
    sim = _door_sim(gtsam.Pose2(0.6, 1.45, 0.0))
    explorer = Explorer(
        SimpleNamespace(wants_trail=False), sim, ExplorerConfig(), motion=MotionConfig()
    )  # type: ignore[arg-type]
    spread = explorer._spread(gtsam.Pose2(1.0, 0.0, 0.0))
    assert spread is not None
    along, across = math.sqrt(spread[0, 0]), math.sqrt(spread[1, 1])
    assert along > 3 * across and along > 0.03
    beside = _wall_scan(REACH + across + 0.01)
    assert not blocked_by(beside, (1.0, 0.0), REACH, spread)
    ahead = _wall_scan(1.0 + REACH + 0.5 * along)  # a wall across: rotate the one beside
    ahead_scan = Scan(ahead.angles - math.pi / 2, ahead.ranges, ahead.hits, ahead.max_range)
    assert not blocked_by(ahead_scan, (1.0, 0.0), REACH)
    assert blocked_by(ahead_scan, (1.0, 0.0), REACH, spread)
