"""The odometry motion model's statistics, exact motion, step splitting and collisions."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, box

from explore_slam.config import MotionConfig
from explore_slam.sim.robot import (
    CONTACT_BACKOFF_M,
    OdometryMotionModel,
    Robot,
    compose_motion,
    decompose,
)
from explore_slam.world import World

NOISY = {"alpha1": 0.02, "alpha2": 0.002, "alpha3": 0.01, "alpha4": 0.01}
ZERO = {"alpha1": 0.0, "alpha2": 0.0, "alpha3": 0.0, "alpha4": 0.0}
Z = 4.5  # tolerance in standard errors of the estimate (false alarm ~1e-5 per check)


def wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def components(rel: np.ndarray) -> np.ndarray:
    """(N, 3) relative poses [x, y, theta] -> (N, 3) [rot1, trans, rot2], written independently."""
    rot1 = np.arctan2(rel[:, 1], rel[:, 0])
    return np.stack([rot1, np.hypot(rel[:, 0], rel[:, 1]), wrap(rel[:, 2] - rot1)], axis=1)


def as_array(poses: list[gtsam.Pose2]) -> np.ndarray:
    return np.array([[p.x(), p.y(), p.theta()] for p in poses])


def check_moments(samples: np.ndarray, mean: np.ndarray, var: np.ndarray) -> None:
    """Sample mean and covariance of (N, k) samples vs independent Gaussians (mean, var)."""
    exact = var == 0.0  # noiseless components must come out exact
    np.testing.assert_allclose(
        samples[:, exact], np.broadcast_to(mean[exact], samples[:, exact].shape), atol=1e-9
    )
    samples, mean, var = samples[:, ~exact], mean[~exact], var[~exact]
    n = samples.shape[0]
    sd = np.sqrt(var)
    np.testing.assert_array_less(np.abs(samples.mean(axis=0) - mean), Z * sd / math.sqrt(n))
    cov = np.atleast_2d(np.cov(samples.T))
    np.testing.assert_array_less(np.abs(np.diag(cov) / var - 1.0), Z * math.sqrt(2.0 / n))
    off = ~np.eye(len(var), dtype=bool)
    np.testing.assert_array_less(np.abs(cov[off]), (Z * np.outer(sd, sd) / math.sqrt(n))[off])


def expected_var(c: dict[str, float], rot1: float, trans: float, rot2: float) -> np.ndarray:
    """Thrun et al. table 5.6, written out independently of the module."""
    return np.array(
        [
            c["alpha1"] * rot1**2 + c["alpha2"] * trans**2,
            c["alpha3"] * trans**2 + c["alpha4"] * (rot1**2 + rot2**2),
            c["alpha1"] * rot2**2 + c["alpha2"] * trans**2,
        ]
    )


def empty_world(size_m: float = 60.0, res: float = 0.1) -> World:
    n = round(size_m / res)
    return World("open", np.zeros((n, n), dtype=bool), res, (-size_m / 2, -size_m / 2))


def room(n: int = 100, res: float = 0.1) -> World:
    occ = np.zeros((n, n), dtype=bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    return World("room", occ, res, (0.0, 0.0))


# ------------------------------------------------------------------ motion model
def test_decompose_and_compose() -> None:
    u = gtsam.Pose2(1.0, 0.5, 0.3)
    r1, t, r2 = decompose(u)
    assert r1 == pytest.approx(math.atan2(0.5, 1.0))
    assert t == pytest.approx(math.hypot(1.0, 0.5))
    assert r2 == pytest.approx(0.3 - math.atan2(0.5, 1.0))
    assert compose_motion(r1, t, r2).equals(u, 1e-12)
    assert decompose(gtsam.Pose2(0.0, 0.0, -2.0)) == (-2.0, 0.0, 0.0)  # pure rotation
    r1, t, r2 = decompose(gtsam.Pose2(-1.0, -0.01, math.pi - 0.01))  # rot2 must be wrapped
    assert r1 == pytest.approx(-math.pi + 0.01, abs=1e-5)
    assert r2 == pytest.approx(-0.02, abs=1e-5)


def test_model_exact_without_noise() -> None:
    u = gtsam.Pose2(0.7, -0.2, 2.5)
    rng = np.random.default_rng(0)
    assert OdometryMotionModel(MotionConfig(**ZERO)).sample(u, rng).equals(u, 0.0)
    assert OdometryMotionModel(MotionConfig(**NOISY)).sample(u, None).equals(u, 0.0)


def test_model_component_statistics() -> None:
    u = gtsam.Pose2(1.0, 0.5, 0.3)
    model = OdometryMotionModel(MotionConfig(**NOISY))
    rng = np.random.default_rng(1)
    samples = components(as_array([model.sample(u, rng) for _ in range(6000)]))
    r1, t, r2 = math.atan2(0.5, 1.0), math.hypot(1.0, 0.5), 0.3 - math.atan2(0.5, 1.0)
    check_moments(samples, np.array([r1, t, r2]), expected_var(NOISY, r1, t, r2))


@pytest.mark.parametrize("alpha", ["alpha1", "alpha2", "alpha3", "alpha4"])
def test_each_alpha_enters_where_table_5_6_says(alpha: str) -> None:
    """One alpha at a time, on a motion with rot1 != rot2, so every term is seen on its own."""
    cfg = dict(ZERO, **{alpha: 0.01})
    r1, t, r2 = 0.3, 1.0, 1.5
    model = OdometryMotionModel(MotionConfig(**cfg))
    rng = np.random.default_rng(11)
    u = compose_motion(r1, t, r2)
    samples = components(as_array([model.sample(u, rng) for _ in range(4000)]))
    check_moments(samples, np.array([r1, t, r2]), expected_var(cfg, r1, t, r2))


def test_model_pure_rotation() -> None:
    model = OdometryMotionModel(MotionConfig(**NOISY))
    rng = np.random.default_rng(2)
    s = as_array([model.sample(gtsam.Pose2(0.0, 0.0, 1.2), rng) for _ in range(6000)])
    # rot1 = 1.2, trans = 0, rot2 = 0: heading ~ N(1.2, a1 1.44); the drift has E[d^2] = a4 1.44.
    n = len(s)
    var_th = NOISY["alpha1"] * 1.44
    assert abs(s[:, 2].mean() - 1.2) < Z * math.sqrt(var_th / n)
    assert abs(s[:, 2].var() / var_th - 1) < Z * math.sqrt(2 / n)
    d2 = s[:, 0] ** 2 + s[:, 1] ** 2
    var_t = NOISY["alpha4"] * 1.44
    assert abs(d2.mean() / var_t - 1) < Z * math.sqrt(2 / n)  # d2 / var_t ~ chi2(1)
    # The drift runs along the sampled heading (rot2 has zero variance here).
    along = np.sin(np.arctan2(s[:, 1], s[:, 0]) - s[:, 2])
    np.testing.assert_allclose(along, 0.0, atol=1e-9)


def test_model_wraps_angles() -> None:
    """rot1 near -pi and theta near +pi: rot2 is the small wrapped angle, with small variance."""
    u = gtsam.Pose2(-1.0, -0.01, math.pi - 0.01)
    r1 = math.atan2(-0.01, -1.0)
    r2 = float(wrap(np.array(u.theta() - r1)))
    assert abs(r2) < 0.03
    t = math.hypot(1.0, 0.01)
    model = OdometryMotionModel(MotionConfig(**NOISY))
    rng = np.random.default_rng(3)
    s = as_array([model.sample(u, rng) for _ in range(6000)])
    v = expected_var(NOISY, r1, t, r2)
    dth = wrap(s[:, 2] - u.theta())  # heading = rot1 + rot2 -> variance v1 + v3
    assert abs(dth.mean()) < Z * math.sqrt((v[0] + v[2]) / len(s))
    assert abs(dth.var() / (v[0] + v[2]) - 1) < Z * math.sqrt(2 / len(s))


# ------------------------------------------------------------------ robot motion
def test_robot_noisy_single_step_statistics() -> None:
    cfg = dict(NOISY, step_m=2.0)
    w = empty_world()
    start = gtsam.Pose2(0.5, -1.0, 0.8)
    robot = Robot(w, start, MotionConfig(**cfg), np.random.default_rng(4))
    r1, t, r2 = 0.4, 1.0, -0.3
    u = compose_motion(r1, t, r2)
    rel = []
    for _ in range(5000):
        robot.true_pose = start
        res = robot.move(u)
        assert not res.contact and res.odometry.equals(u, 1e-12)
        rel.append(start.between(robot.true_pose))
    check_moments(components(as_array(rel)), np.array([r1, t, r2]), expected_var(cfg, r1, t, r2))


def test_step_splitting_count_and_variance() -> None:
    cfg = MotionConfig(alpha1=0.0, alpha2=0.0, alpha3=0.001, alpha4=0.0, step_m=0.25)
    robot = Robot(empty_world(), gtsam.Pose2(-10.0, 0.0, 0.0), cfg, np.random.default_rng(5))
    calls: list[tuple[float, float, float]] = []
    inner = robot.model.sample_components

    def counting(r1: float, t: float, r2: float, rng: np.random.Generator | None):  # type: ignore[no-untyped-def]
        calls.append((r1, t, r2))
        return inner(r1, t, r2, rng)

    robot.model.sample_components = counting  # type: ignore[method-assign]
    robot.move(gtsam.Pose2(10.0, 0.0, 0.0))
    assert len(calls) == math.ceil(10 / 0.25) == 40
    np.testing.assert_allclose([c[1] for c in calls], 0.25)
    calls.clear()
    robot.true_pose = gtsam.Pose2(-10.0, 0.0, 0.0)
    cfg.step_m = 0.3
    robot.move(compose_motion(0.5, 10.0, -0.2))
    assert len(calls) == math.ceil(10 / 0.3) == 34
    assert calls[0][0] == 0.5 and calls[-1][2] == -0.2
    assert all(c[0] == 0.0 for c in calls[1:]) and all(c[2] == 0.0 for c in calls[:-1])
    # Along-track variance is n * alpha3 * (L/n)^2 (= 2.5 alpha3), not alpha3 * L^2 (= 100 alpha3).
    robot.model.sample_components = inner  # type: ignore[method-assign]
    cfg.step_m = 0.25
    xs = []
    for _ in range(1000):
        robot.true_pose = gtsam.Pose2(-10.0, 0.0, 0.0)
        robot.move(gtsam.Pose2(10.0, 0.0, 0.0))
        xs.append(robot.true_pose.x())
    var = 40 * 0.001 * 0.25**2
    assert abs(np.var(xs) / var - 1) < Z * math.sqrt(2 / 1000)


def test_zero_noise_path_composes_exactly() -> None:
    cfg = MotionConfig(**ZERO)
    start = gtsam.Pose2(1.0, 2.0, -0.5)
    robot = Robot(empty_world(), start, cfg, np.random.default_rng(6))
    rng = np.random.default_rng(7)
    expected = start
    dist = time = 0.0
    for _ in range(10):
        r1, t, r2 = rng.uniform(-3, 3), rng.uniform(0, 2.0), rng.uniform(-3, 3)
        u = compose_motion(r1, t, r2)
        res = robot.move(u)
        assert not res.contact and res.odometry.equals(u, 1e-9)
        assert res.distance_m == pytest.approx(t)
        expected = expected.compose(u)
        a, tt, b = decompose(u)
        dist += tt
        time += (abs(a) + abs(b)) / cfg.angular_speed_radps + tt / cfg.linear_speed_mps
    robot.move(gtsam.Pose2(0.0, 0.0, 1.0))  # a pure rotation, too
    expected = expected.compose(gtsam.Pose2(0.0, 0.0, 1.0))
    time += 1.0 / cfg.angular_speed_radps
    assert robot.true_pose.equals(expected, 1e-9)
    assert robot.distance_m == pytest.approx(dist)
    assert robot.sim_time_s == pytest.approx(time)


def test_contact_with_wall_stops_just_before() -> None:
    w = room()  # interior [0.1, 9.9]^2
    cfg = MotionConfig(**ZERO, robot_radius_m=0.2)
    robot = Robot(w, gtsam.Pose2(2.0, 5.05, 0.0), cfg, None)
    res = robot.move(compose_motion(0.0, 20.0, 0.7))
    assert res.contact
    expected = 9.9 - 0.2 - 2.0 - CONTACT_BACKOFF_M
    assert res.odometry.x() == pytest.approx(expected, abs=1e-9)
    assert res.odometry.y() == pytest.approx(0.0) and res.odometry.theta() == pytest.approx(0.0)
    assert res.distance_m == pytest.approx(expected, abs=1e-9)
    assert robot.true_pose.x() == pytest.approx(9.9 - 0.2 - CONTACT_BACKOFF_M, abs=1e-9)
    assert robot.clearance_at(robot.true_pose.x(), robot.true_pose.y()) >= 0.2
    # Commanding further into the wall: no motion; backing away works.
    res = robot.move(gtsam.Pose2(1.0, 0.0, 0.0))
    assert res.contact and res.distance_m == 0.0 and res.odometry.equals(gtsam.Pose2(), 1e-12)
    res = robot.move(gtsam.Pose2(-1.0, 0.0, 0.0))  # rot1 = pi, drive 1, rot2 = -pi
    assert not res.contact and res.distance_m == pytest.approx(1.0)
    # With noise: contact still reported and the odometry is shorter than the command.
    robot = Robot(w, gtsam.Pose2(2.0, 5.05, 0.0), MotionConfig(**NOISY), np.random.default_rng(8))
    res = robot.move(gtsam.Pose2(20.0, 0.0, 0.0))
    assert res.contact and res.odometry.x() < 20.0 and res.distance_m < 8.0


def test_start_overlapping_can_only_move_away() -> None:
    w = room()
    cfg = MotionConfig(**ZERO, robot_radius_m=0.2)
    robot = Robot(w, gtsam.Pose2(9.9 - 0.17, 5.0, 0.0), cfg, None)  # 3 cm into the wall
    res = robot.move(gtsam.Pose2(0.5, 0.0, 0.0))
    assert res.contact and res.distance_m == 0.0
    res = robot.move(gtsam.Pose2(0.0, 0.0, math.pi))
    res = robot.move(gtsam.Pose2(0.5, 0.0, 0.0))
    assert not res.contact and res.distance_m == pytest.approx(0.5)


def obstacle_geometry(w: World) -> shapely.Geometry:
    res, (ox, oy) = w.resolution, w.origin
    cells = [
        box(ox + c * res, oy + r * res, ox + (c + 1) * res, oy + (r + 1) * res)
        for r, c in np.argwhere(w.occupied)
    ]
    xmin, ymin, xmax, ymax = w.frame.extent
    outside = box(xmin - 10, ymin - 10, xmax + 10, ymax + 10).difference(box(*w.frame.extent))
    geom = shapely.union_all([*cells, outside])
    shapely.prepare(geom)
    return geom


def random_world(rng: np.random.Generator) -> World:
    rows, cols = (int(v) for v in rng.integers(30, 80, size=2))
    res = float(rng.choice([0.05, 0.08, 0.1]))
    occ = np.zeros((rows, cols), dtype=bool)
    for _ in range(int(rng.integers(2, 10))):
        r0, c0 = int(rng.integers(0, rows)), int(rng.integers(0, cols))
        occ[r0 : r0 + int(rng.integers(1, 12)), c0 : c0 + int(rng.integers(1, 12))] = True
    occ |= rng.random((rows, cols)) < 0.005
    if rng.random() < 0.5:
        occ[[0, -1], :] = True
        occ[:, [0, -1]] = True
    return World("rand", occ, res, (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3))))


@pytest.mark.parametrize("seed", range(6))
def test_never_crosses_walls(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    w = random_world(rng)
    geom = obstacle_geometry(w)
    radius = float(rng.uniform(0.1, 0.3))
    cfg = MotionConfig(
        alpha1=0.05, alpha2=0.02, alpha3=0.05, alpha4=0.02, robot_radius_m=radius, step_m=0.3
    )
    free = np.argwhere(~w.occupied)
    for _ in range(1000):
        r, c = free[rng.integers(len(free))]
        x, y = w.frame.cell_to_xy(np.array([[r, c]]))[0] + rng.uniform(-0.5, 0.5, 2) * w.resolution
        if Point(x, y).distance(geom) >= radius:
            break
    else:
        pytest.skip("no room for the robot in this world")
    robot = Robot(w, gtsam.Pose2(x, y, rng.uniform(-math.pi, math.pi)), cfg, rng)
    contacts = 0
    for _ in range(150):
        before = robot.true_pose
        # One odometry step (trans <= step_m): the true path is one straight segment.
        u = compose_motion(rng.uniform(-math.pi, math.pi), rng.uniform(0, 0.3), rng.uniform(-1, 1))
        res = robot.move(u)
        contacts += res.contact
        after = robot.true_pose
        seg = (
            LineString([(before.x(), before.y()), (after.x(), after.y())])
            if not np.allclose(before.translation(), after.translation(), atol=0, rtol=0)
            else Point(after.x(), after.y())
        )
        assert seg.distance(geom) >= radius - 1e-9
        assert robot.clearance_at(after.x(), after.y()) == pytest.approx(
            Point(after.x(), after.y()).distance(geom), abs=1e-9
        )
        moved = float(np.hypot(*(after.translation() - before.translation())))
        assert res.distance_m == pytest.approx(moved, abs=1e-9)
    for _ in range(20):  # long multi-step commands: only the poses can be checked
        robot.move(compose_motion(rng.uniform(-math.pi, math.pi), rng.uniform(0, 5), 0.0))
        assert Point(robot.true_pose.x(), robot.true_pose.y()).distance(geom) >= radius - 1e-9
    assert contacts > 0
