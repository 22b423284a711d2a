"""PoseGraph: known answers on square loops, batch vs ISAM2, robustness, marginals."""

from __future__ import annotations

import itertools
import math

import gtsam
import numpy as np
import pytest

from explore_slam.config import SlamConfig
from explore_slam.slam.pose_graph import PoseGraph, floor_covariance


def _cfg(**overrides: object) -> SlamConfig:
    """The odometry noise these known answers were worked out for (0.05 m and 0.03 rad per
    metre), independent of the package's current defaults."""
    base: dict[str, object] = {"odom_sigma_xy_per_m": 0.05, "odom_sigma_theta_per_m": 0.03}
    base.update(overrides)
    return SlamConfig.model_validate(base)


SIDE_STEPS = 4  # poses per side of the square
STEP_M = 1.0  # metres per odometry leg


def square_path(laps: int) -> list[gtsam.Pose2]:
    """True poses around a 4 m x 4 m square, counter-clockwise, one pose per metre; the
    robot turns 90 degrees at each corner. Pose k * 16 is the start pose again."""
    poses = [gtsam.Pose2()]
    for _ in range(laps * 4):
        for s in range(SIDE_STEPS):
            turn = math.pi / 2 if s == SIDE_STEPS - 1 else 0.0
            poses.append(poses[-1].compose(gtsam.Pose2(STEP_M, 0.0, turn)))
    return poses


def noisy_legs(
    truth: list[gtsam.Pose2], rng: np.random.Generator, sxy: float, sth: float
) -> list[gtsam.Pose2]:
    legs = []
    for a, b in itertools.pairwise(truth):
        d = a.between(b)
        legs.append(
            gtsam.Pose2(
                d.x() + rng.normal(0, sxy),
                d.y() + rng.normal(0, sxy),
                d.theta() + rng.normal(0, sth),
            )
        )
    return legs


def build(
    cfg: SlamConfig,
    legs: list[gtsam.Pose2],
    loops: list[tuple[int, int, gtsam.Pose2]],
    optimize_each_step: bool = True,
) -> PoseGraph:
    """The explorer's use: odometry then optimize every step, loops when their j arrives."""
    g = PoseGraph(cfg)
    g.add_prior(0, gtsam.Pose2())
    by_j: dict[int, list[tuple[int, gtsam.Pose2]]] = {}
    for i, j, m in loops:
        by_j.setdefault(j, []).append((i, m))
    for k, leg in enumerate(legs, start=1):
        g.add_odometry(k - 1, k, leg, STEP_M)
        for i, m in by_j.get(k, []):
            g.add_loop(i, k, m, None)
        if optimize_each_step:
            g.optimize()
    g.optimize()
    return g


def pose_error(a: gtsam.Pose2, b: gtsam.Pose2) -> float:
    return float(np.hypot(a.x() - b.x(), a.y() - b.y()))


def max_error(g: PoseGraph, truth: list[gtsam.Pose2]) -> float:
    return max(pose_error(g.pose(k), t) for k, t in enumerate(truth))


def _assert_same_estimates(a: PoseGraph, b: PoseGraph, tol: float) -> None:
    """Every key's estimate in ``a`` and ``b`` within ``tol`` (tangent space: m, rad)."""
    for k in a.keys():
        d = gtsam.Pose2.Logmap(a.pose(k).between(b.pose(k)))
        assert np.max(np.abs(d)) < tol, k


@pytest.mark.parametrize("optimizer", ["isam2", "batch"])
def test_square_loop_converges_to_truth(optimizer: str) -> None:
    truth = square_path(laps=1)  # 17 poses, 16 == 0
    rng = np.random.default_rng(3)
    legs = noisy_legs(truth, rng, sxy=0.03, sth=0.02)
    g = build(_cfg(optimizer=optimizer), legs, [(0, 16, gtsam.Pose2())])
    # Dead reckoning ends far from the start; the loop closure pulls every pose in.
    dead = gtsam.Pose2()
    for leg in legs:
        dead = dead.compose(leg)
    assert pose_error(dead, truth[-1]) > 0.3
    assert max_error(g, truth) < 0.15
    # Eq. 4: the loop's edges compose to the identity, up to the loop factor's sigmas.
    assert pose_error(g.pose(16), g.pose(0)) < 0.05
    assert abs(g.between(0, 16).theta()) < 0.02
    assert g.n_loops == 1


def test_batch_and_isam2_agree() -> None:
    truth = square_path(laps=3)  # 49 poses
    rng = np.random.default_rng(7)
    legs = noisy_legs(truth, rng, sxy=0.05, sth=0.03)
    loops = []
    for j in range(16, 49, 4):  # every corner revisit: 9 loops
        i = j - 16
        loops.append((i, j, truth[i].between(truth[j])))
    batch = build(_cfg(optimizer="batch"), legs, loops)
    isam = build(_cfg(optimizer="isam2"), legs, loops)
    assert batch.keys() == isam.keys() == list(range(49))
    _assert_same_estimates(batch, isam, 1e-3)
    # Marginals agree too.
    np.testing.assert_allclose(batch.covariance(48), isam.covariance(48), rtol=1e-2, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_isam2_follows_a_long_loop_to_the_batch_answer(seed: int) -> None:
    """A loop closed after 12 laps (193 poses) bends the whole chain by metres: ISAM2 must
    relinearise every pose the loop moved and reach the batch answer (without
    relinearisation it stays 8-19 cm away)."""
    truth = square_path(laps=12)
    legs = noisy_legs(truth, np.random.default_rng(seed), sxy=0.05, sth=0.03)
    n = len(truth) - 1
    loops = [(i, n - 16 + i, truth[i].between(truth[n - 16 + i])) for i in range(0, 16, 4)]
    batch = build(_cfg(optimizer="batch"), legs, loops)
    isam = build(_cfg(optimizer="isam2"), legs, loops)
    dead = build(_cfg(optimizer="batch"), legs, [])
    assert max(pose_error(batch.pose(k), dead.pose(k)) for k in range(n + 1)) > 1.0
    _assert_same_estimates(batch, isam, 2e-3)


def test_wrong_loop_closure_is_downweighted_by_huber() -> None:
    truth = square_path(laps=3)
    rng = np.random.default_rng(11)
    legs = noisy_legs(truth, rng, sxy=0.02, sth=0.01)
    loops = [(j - 16, j, truth[j - 16].between(truth[j])) for j in range(16, 49, 4)]
    # One wrong closure: pose 30 claimed to be 2 m beside pose 10 where it really is.
    wrong = truth[10].between(truth[30]).compose(gtsam.Pose2(2.0, 0.0, 0.0))
    loops.append((10, 30, wrong))
    robust = build(_cfg(), legs, loops)
    plain = build(_cfg(huber_k=1e6), legs, loops)  # Huber with k = inf: Gaussian
    clean = build(_cfg(), legs, loops[:-1])
    err_robust = max_error(robust, truth)
    err_plain = max_error(plain, truth)
    err_clean = max_error(clean, truth)
    assert err_clean < 0.1
    assert err_robust < 0.25  # stated tolerance with the outlier
    assert err_plain > 2.0 * err_robust  # the Gaussian model bends the graph much more
    assert err_plain > 0.3


@pytest.mark.parametrize("optimizer", ["isam2", "batch"])
def test_covariance_shrinks_after_loop_closure(optimizer: str) -> None:
    truth = square_path(laps=1)
    legs = noisy_legs(truth, np.random.default_rng(0), 0.02, 0.01)
    g = build(_cfg(optimizer=optimizer), legs, [])
    before = np.trace(g.covariance(16))
    g.add_loop(0, 16, gtsam.Pose2(), None)
    g.optimize()
    after = np.trace(g.covariance(16))
    assert after < 0.2 * before
    cov = g.covariance(16)
    np.testing.assert_allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_between_is_the_composition() -> None:
    truth = square_path(laps=1)
    legs = noisy_legs(truth, np.random.default_rng(1), 0.05, 0.03)
    g = build(_cfg(), legs, [(0, 16, gtsam.Pose2())])
    for i, j in [(0, 5), (3, 12), (16, 2), (7, 7)]:
        b = g.between(i, j)
        assert g.pose(i).compose(b).equals(g.pose(j), 1e-9)
        assert b.equals(g.pose(i).inverse().compose(g.pose(j)), 1e-9)


def test_initial_estimate_is_dead_reckoning_before_optimize() -> None:
    g = PoseGraph(_cfg())
    g.add_prior(0, gtsam.Pose2(1.0, 2.0, 0.5))
    leg = gtsam.Pose2(1.0, 0.5, 0.3)
    g.add_odometry(0, 1, leg, 1.1)
    assert 1 in g and 2 not in g
    expected = gtsam.Pose2(1.0, 2.0, 0.5).compose(leg)
    assert g.pose(1).equals(expected, 1e-12)
    g.optimize()
    assert g.pose(1).equals(expected, 1e-6)  # a chain has nothing to correct


@pytest.mark.parametrize("optimizer", ["isam2", "batch"])
@pytest.mark.parametrize(("distance", "sxy", "sth"), [(2.0, 0.10, 0.06), (0.0, 0.01, 0.01)])
def test_odometry_sigmas_scale_with_distance(
    optimizer: str, distance: float, sxy: float, sth: float
) -> None:
    # On a chain, the relative pose of consecutive keys has exactly the factor's covariance.
    g = PoseGraph(_cfg(optimizer=optimizer))
    g.add_prior(0, gtsam.Pose2())
    g.add_odometry(0, 1, gtsam.Pose2(1.0, 0.0, 0.2), 1.0)
    g.add_odometry(1, 2, gtsam.Pose2(distance, 0.0, 0.4), distance)
    cov = g.between_covariance(1, 2)
    np.testing.assert_allclose(cov, np.diag([sxy**2, sxy**2, sth**2]), rtol=1e-6, atol=1e-12)
    # The marginal of key 2 includes everything upstream, so it is larger.
    assert np.trace(g.covariance(2)) > np.trace(cov)


def test_loop_covariance_is_floored() -> None:
    cfg = _cfg(loop_sigma_xy_m=0.05, loop_sigma_theta_rad=0.02)
    floor = np.array([cfg.loop_sigma_xy_m, cfg.loop_sigma_xy_m, cfg.loop_sigma_theta_rad])
    tiny = np.diag([1e-8, 1e-8, 1e-9])
    out = floor_covariance(tiny, floor)
    assert np.all(np.linalg.eigvalsh(out - np.diag(floor**2)) > -1e-12)
    np.testing.assert_allclose(out, np.diag(floor**2), atol=1e-12)
    big = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]])
    np.testing.assert_allclose(floor_covariance(big, floor), big, atol=1e-12)
    # A narrow direction is raised, a wide one kept.
    mixed = np.diag([1.0, 1e-6, 1.0])
    out = floor_covariance(mixed, floor)
    np.testing.assert_allclose(np.diag(out), [1.0, floor[1] ** 2, 1.0], atol=1e-12)
    np.testing.assert_allclose(floor_covariance(None, floor), np.diag(floor**2))
    np.testing.assert_allclose(floor_covariance(np.full((3, 3), np.nan), floor), np.diag(floor**2))

    # In the graph: a loop given a near-zero covariance acts with the floor's sigmas.
    g1 = PoseGraph(cfg)
    g2 = PoseGraph(cfg)
    for g, cov in ((g1, tiny), (g2, None)):
        g.add_prior(0, gtsam.Pose2())
        g.add_odometry(0, 1, gtsam.Pose2(1.0, 0.0, 0.0), 1.0)
        g.add_odometry(1, 2, gtsam.Pose2(-0.9, 0.05, 0.01), 1.0)
        g.add_loop(0, 2, gtsam.Pose2(), cov)
        g.optimize()
    assert g1.pose(2).equals(g2.pose(2), 1e-9)


def test_misuse_raises() -> None:
    g = PoseGraph(_cfg())
    with pytest.raises(KeyError):
        g.add_odometry(0, 1, gtsam.Pose2(), 1.0)
    with pytest.raises(KeyError):
        g.pose(0)
    g2 = PoseGraph(_cfg())
    g2.add_prior(0, gtsam.Pose2())
    g2.add_odometry(0, 1, gtsam.Pose2(1, 0, 0), 1.0)
    with pytest.raises(KeyError):
        g2.add_loop(0, 5, gtsam.Pose2(), None)
    # No prior: refuse instead of a singular system.
    g3 = PoseGraph(_cfg())
    g3._insert(0, gtsam.Pose2())  # only way in without a prior
    g3.add_odometry(0, 1, gtsam.Pose2(1, 0, 0), 1.0)
    with pytest.raises(ValueError, match="prior"):
        g3.optimize()


def test_loop_outcomes_give_residual_and_huber_weight() -> None:
    """A loop factor that agrees with odometry keeps weight 1; one 0.5 m off (odometry holds
    the estimate) ends many sigmas away with the Huber weight ``huber_k / residual``."""
    cfg = SlamConfig()
    g = PoseGraph(cfg)
    g.add_prior(0, gtsam.Pose2())
    for k in range(1, 4):
        g.add_odometry(k - 1, k, gtsam.Pose2(1.0, 0.0, 0.0), 1.0)
    g.add_loop(0, 2, gtsam.Pose2(2.0, 0.0, 0.0), None)
    g.add_loop(0, 3, gtsam.Pose2(3.5, 0.0, 0.0), None)
    good, bad = g.loop_outcomes()
    assert (good.i, good.j, bad.i, bad.j) == (0, 2, 0, 3)
    assert good.measured.equals(gtsam.Pose2(2.0, 0.0, 0.0), 1e-12)
    assert good.residual_sigma < cfg.huber_k and good.huber_weight == 1.0
    # Residual: the error whitened by the loop floor (loop_sigma_xy_m in x).
    err = g.between(0, 3).x() - 3.5
    assert bad.residual_sigma == pytest.approx(abs(err) / cfg.loop_sigma_xy_m, rel=0.05)
    assert bad.residual_sigma > 3.0
    assert bad.huber_weight == pytest.approx(cfg.huber_k / bad.residual_sigma)


def test_keys_read_one_by_one_after_an_update_are_the_whole_estimate() -> None:
    """After an ISAM2 update the estimate is read per key when asked: every read, the array
    and the error agree with ISAM2's whole estimate, and a key added since the update reads
    as its dead-reckoning guess, alone and in the array."""
    truth = square_path(laps=2)  # 33 poses
    rng = np.random.default_rng(11)
    legs = noisy_legs(truth, rng, sxy=0.05, sth=0.03)
    loops = [(j - 16, j, truth[j - 16].between(truth[j])) for j in range(16, 33, 4)]
    g = build(_cfg(), legs[:-1], loops[:-1])
    assert g._isam is not None
    whole = g._isam.calculateEstimate()
    for k in (31, 0, 17, 31):  # the newest, the oldest, one in between, one read twice
        assert g.pose(k).equals(whole.atPose2(k), 0.0)
    g.add_odometry(31, 32, legs[-1], STEP_M)  # added, not yet optimised
    guess = whole.atPose2(31).compose(legs[-1])
    assert g.pose(32).equals(guess, 1e-12)
    arr = g.pose_array()
    assert arr.shape == (33, 3)
    for k in range(32):
        p = whole.atPose2(k)
        np.testing.assert_array_equal(arr[k], [p.x(), p.y(), p.theta()])
    np.testing.assert_allclose(arr[32], [guess.x(), guess.y(), guess.theta()], atol=1e-12)
    g.add_loop(*loops[-1][:2], loops[-1][2], None)
    g.optimize()
    whole = g._isam.calculateEstimate()
    for k in range(33):
        assert g.pose(k).equals(whole.atPose2(k), 0.0)
    poses = g.poses()  # the whole estimate, made once
    assert list(poses) == list(range(33))
    for k, p in poses.items():
        assert p.equals(whole.atPose2(k), 0.0)
    assert g.error() == pytest.approx(float(g._graph.error(whole)), rel=1e-12)
