"""PoseGraph: known answers on square loops, batch vs ISAM2, robustness, marginals."""

from __future__ import annotations

import itertools
import math

import gtsam
import numpy as np
import pytest

from explore_slam.config import SlamConfig
from explore_slam.slam.pose_graph import (
    ISAM2_CONVERGED_STEP,
    ISAM2_MAX_EXTRA_UPDATES,
    ISAM2_RELINEARIZE_THRESHOLD,
    MOVED_M,
    MOVED_RAD,
    PoseGraph,
    _max_step,
    floor_covariance,
    moved_rows,
    retract_rows,
)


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
    for k in range(32):  # retracted row by row: the same to rounding (test_pose_array_...)
        p = whole.atPose2(k)
        np.testing.assert_allclose(arr[k], [p.x(), p.y(), p.theta()], rtol=0.0, atol=1e-12)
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


def test_retract_rows_is_gtsams_retraction() -> None:
    """Row by row, the vectorised retraction is ``Pose2.retract`` to rounding: far from the
    origin, at every heading, with a turn of nothing, of almost nothing and of nearly pi."""
    rng = np.random.default_rng(5)
    n = 400
    points = np.column_stack(
        [rng.uniform(-500, 500, n), rng.uniform(-500, 500, n), rng.uniform(-np.pi, np.pi, n)]
    )
    steps = rng.normal(0.0, 0.3, (n, 3))
    steps[:50, 2] = 0.0
    steps[50:100, 2] = rng.normal(0.0, 1e-12, 50)
    steps[100:150, 2] = rng.choice([-1.0, 1.0], 50) * rng.uniform(3.0, 3.14, 50)
    out = retract_rows(points, steps)
    for row, p, v in zip(out, points, steps, strict=True):
        want = gtsam.Pose2(*p).retract(v)
        np.testing.assert_allclose(row[:2], [want.x(), want.y()], rtol=0.0, atol=1e-10)
        assert abs(math.remainder(row[2] - want.theta(), 2 * math.pi)) < 1e-12
        assert -math.pi <= row[2] <= math.pi
    assert retract_rows(points[:0], steps[:0]).shape == (0, 3)


def _drifting_graph_steps(
    rng: np.random.Generator, n: int
) -> list[tuple[int, gtsam.Pose2, list[tuple[int, gtsam.Pose2]]]]:
    """A winding path with drifting odometry and loops back up to 300 poses: the corrections
    are large enough that ISAM2 relinearises poses far from the newest."""
    truth = [gtsam.Pose2()]
    steps = []
    for k in range(1, n):
        leg = gtsam.Pose2(0.5, 0.0, 0.4 * math.sin(k / 11.0))
        truth.append(truth[-1].compose(leg))
        noisy = leg.compose(gtsam.Pose2(*rng.normal(0.0, [0.03, 0.03, 0.02])))
        loops = []
        if k > 20 and rng.random() < 0.25:
            i = int(rng.integers(max(0, k - 300), k - 5))
            loops.append((i, truth[i].between(truth[k])))
        steps.append((k, noisy, loops))
    return steps


def test_pose_array_follows_isam2_through_relinearisations() -> None:
    """The array kept from ISAM2's steps and marked keys is ISAM2's whole estimate at every
    read, however many updates (and relinearisations) lie between two reads, and whether or
    not the whole estimate was made in between."""
    rng = np.random.default_rng(3)
    g = PoseGraph(_cfg())
    g.add_prior(0, gtsam.Pose2())
    g.optimize()
    reads = 0
    for k, leg, loops in _drifting_graph_steps(rng, 600):
        g.add_odometry(k - 1, k, leg, 0.5)
        for i, m in loops:
            g.add_loop(i, k, m, None)
        g.optimize()
        if rng.random() < 0.05:
            g.poses()  # the whole estimate made by another query
        if rng.random() < 0.3:
            assert g._isam is not None
            whole = np.asarray(gtsam.utilities.extractPose2(g._isam.calculateEstimate()))
            np.testing.assert_allclose(g.pose_array(), whole, rtol=0.0, atol=1e-9)
            reads += 1
    assert reads > 100


def _reads_of_drifting_graph(check_lin: bool) -> list[np.ndarray]:
    """:meth:`PoseGraph.pose_array` at random reads of a drifting graph with loops (seeded:
    the same reads every time); with ``check_lin`` each read also checks that the kept rows
    of the linearisation point are ISAM2's own, bit for bit."""
    rng = np.random.default_rng(5)
    g = PoseGraph(_cfg())
    g.add_prior(0, gtsam.Pose2())
    g.optimize()
    reads = []
    for k, leg, loops in _drifting_graph_steps(rng, 300):
        g.add_odometry(k - 1, k, leg, 0.5)
        for i, m in loops:
            g.add_loop(i, k, m, None)
        g.optimize()
        if rng.random() < 0.3:
            assert g._isam is not None
            rows, _ = g._lin_rows()
            if check_lin:
                lin = gtsam.utilities.extractPose2(g._isam.getLinearizationPoint())
                assert np.array_equal(rows, np.asarray(lin).reshape(-1, 3))
            reads.append(g.pose_array())
    return reads


@pytest.mark.parametrize("whole", [False, True])
def test_linearisation_rows_are_isam2s_read_key_by_key_or_whole(
    whole: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The rows kept of ISAM2's linearisation point are ISAM2's own, bit for bit, whether
    the relinearised keys are read one by one or the whole point is read at once (each way
    forced here; :data:`_READ_ALL_FRACTION` picks between them), and the estimates made
    from them are the same either way."""
    import explore_slam.slam.pose_graph as pg

    monkeypatch.setattr(pg, "_READ_ALL_FRACTION", 10**9 if whole else 0)
    reads = _reads_of_drifting_graph(check_lin=True)
    assert len(reads) > 50
    # The same graph read the other way gives the same estimates, to the last bit.
    monkeypatch.setattr(pg, "_READ_ALL_FRACTION", 0 if whole else 10**9)
    again = _reads_of_drifting_graph(check_lin=False)
    assert len(again) == len(reads)
    assert all(np.array_equal(a, b) for a, b in zip(reads, again, strict=True))


def _plain_isam2() -> gtsam.ISAM2:
    """An ISAM2 with the parameters :class:`PoseGraph` gives its own."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(ISAM2_RELINEARIZE_THRESHOLD)
    params.relinearizeSkip = 1
    params.enablePartialRelinearizationCheck = True
    return gtsam.ISAM2(params)


def test_the_extra_updates_after_a_loop_are_isam2_updated_until_the_loop_keys_settle() -> None:
    """After a loop, the graph makes ISAM2's extra updates until the loop's keys stop moving,
    and nothing else: the estimate is the same, bit for bit, as a plain ISAM2 fed the same
    factors and updated the same way, with as many updates. Whether an update would change
    anything is not foreseen by reading every key's step (that read costs the graph's size;
    such an update costs microseconds and changes nothing, as the next test shows)."""
    rng = np.random.default_rng(8)
    g = PoseGraph(_cfg())
    ref = _plain_isam2()
    made = {"graph": 0, "plain": 0}
    update = g._update

    def counted(*args: object) -> None:
        made["graph"] += 1
        update(*args)  # type: ignore[arg-type]

    g._update = counted  # type: ignore[method-assign]
    g.add_prior(0, gtsam.Pose2())
    g.optimize()
    factors = gtsam.NonlinearFactorGraph()
    factors.push_back(g._graph)
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2())
    ref.update(factors, values)
    made["plain"] += 1  # the prior's
    for k, leg, loops in _drifting_graph_steps(rng, 250):
        g.add_odometry(k - 1, k, leg, 0.5)
        for i, m in loops:
            g.add_loop(i, k, m, None)
        factors = gtsam.NonlinearFactorGraph()
        for f in range(g._graph.size() - 1 - len(loops), g._graph.size()):
            factors.push_back(g._graph.at(f))
        values = gtsam.Values()
        values.insert(k, g._new_values.atPose2(k))
        g.optimize()
        ref.update(factors, values)
        made["plain"] += 1
        if loops:
            watch = sorted({k, *(i for i, _ in loops)})
            prev = [ref.calculateEstimatePose2(j) for j in watch]
            for _ in range(ISAM2_MAX_EXTRA_UPDATES):
                ref.update()
                made["plain"] += 1
                cur = [ref.calculateEstimatePose2(j) for j in watch]
                if _max_step(prev, cur) < ISAM2_CONVERGED_STEP:
                    break
                prev = cur
        assert g._isam is not None
        mine = gtsam.utilities.extractPose2(g._isam.calculateEstimate())
        np.testing.assert_array_equal(mine, gtsam.utilities.extractPose2(ref.calculateEstimate()))
    assert made["graph"] == made["plain"]


def test_an_update_with_no_step_past_the_relinearisation_threshold_changes_nothing() -> None:
    """The premise of the extra updates (:meth:`PoseGraph.optimize`): once no key's
    Gauss-Newton step reaches ISAM2's relinearisation threshold, an update without new
    factors relinearises nothing, and the estimate and the steps stay as they are, bit for
    bit. Before that (right after a loop), an update does move the estimate."""
    rng = np.random.default_rng(5)
    isam = _plain_isam2()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
    factors = gtsam.NonlinearFactorGraph()
    factors.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), noise))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2())
    isam.update(factors, values)
    idle = moved = 0
    for k, leg, loops in _drifting_graph_steps(rng, 300):
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.BetweenFactorPose2(k - 1, k, leg, noise))
        for i, m in loops:
            factors.add(gtsam.BetweenFactorPose2(i, k, m, noise))
        guess = isam.calculateEstimatePose2(k - 1).compose(leg)
        values = gtsam.Values()
        values.insert(k, guess)
        isam.update(factors, values)
        keys = list(range(k + 1))
        for _ in range(ISAM2_MAX_EXTRA_UPDATES if loops else 0):
            steps = np.asarray(isam.getDelta().vector(keys))
            before = gtsam.utilities.extractPose2(isam.calculateEstimate())
            isam.update()
            after = gtsam.utilities.extractPose2(isam.calculateEstimate())
            if float(np.abs(steps).max()) < ISAM2_RELINEARIZE_THRESHOLD:
                np.testing.assert_array_equal(after, before)
                np.testing.assert_array_equal(np.asarray(isam.getDelta().vector(keys)), steps)
                idle += 1
                break
            moved += int(not np.array_equal(after, before))
    assert idle > 10 and moved > 10


def test_a_key_added_by_odometry_alone_is_predicted_without_an_optimisation() -> None:
    """The covariance of a new key relative to any earlier one is carried through its
    odometry factor (first order): within a percent of the optimiser's after the update,
    and no update is made for it. ``catch_up`` waits for a factor that can move the poses
    already estimated; a loop (or a second odometry factor) is one."""
    truth = square_path(laps=2)
    rng = np.random.default_rng(4)
    legs = noisy_legs(truth, rng, sxy=0.05, sth=0.03)
    loops = [(j - 16, j, truth[j - 16].between(truth[j])) for j in range(16, 30, 4)]
    for optimizer in ("isam2", "batch"):
        g = build(_cfg(optimizer=optimizer), legs[:30], loops)
        leg_cov = np.diag([4e-4, 9e-4, 1e-4])
        g.add_odometry(30, 31, legs[30], STEP_M, covariance=leg_cov)
        guess = g.pose(30).compose(legs[30])
        predicted = {i: g.between_covariance(i, 31) for i in (30, 29, 14, 0)}
        g.catch_up()
        assert g._dirty and g.pose(31).equals(guess, 1e-12)  # nothing optimised yet
        g.optimize()
        for i, cov in predicted.items():
            after = g.between_covariance(i, 31)
            np.testing.assert_allclose(cov, after, rtol=0.01, atol=1e-9 * np.abs(after).max())
        # Right after the leg, the uncertainty relative to the departure is the leg's own.
        g.add_odometry(31, 32, legs[31], STEP_M, covariance=leg_cov)
        want = g._predicted[32][2]
        np.testing.assert_allclose(g.between_covariance(31, 32), want, rtol=1e-12)
        g.add_loop(16, 32, truth[16].between(truth[32]), None)  # a loop: catch up optimises
        g.catch_up()
        assert not g._dirty


def test_a_chain_of_new_keys_or_a_loop_is_optimised_before_a_prediction() -> None:
    """Only the first of two new keys in a row is predicted by propagation; the second, or
    any key while a loop waits, is read from the optimised graph."""
    truth = square_path(laps=1)
    legs = noisy_legs(truth, np.random.default_rng(9), sxy=0.05, sth=0.03)
    g = build(_cfg(), legs[:10], [])
    g.add_odometry(10, 11, legs[10], STEP_M)
    g.add_odometry(11, 12, legs[11], STEP_M)
    g.between_covariance(10, 12)
    assert not g._dirty
    g.add_odometry(12, 13, legs[12], STEP_M)
    g.add_loop(0, 12, truth[0].between(truth[12]), None)
    g.between_covariance(12, 13)
    assert not g._dirty


def test_moved_rows_known_answers() -> None:
    """Past a millimetre in x or y, or a tenth of a milliradian in heading, wrapped: a turn
    by a full circle and a hair is no turn, a full circle and more than the bound is one."""
    placed = np.array([[1.0, 2.0, 3.0]] * 8)
    est = placed.copy()
    est[1, 0] += 2 * MOVED_M  # moved in x
    est[2, 1] -= 2 * MOVED_M  # in y
    est[3, 0] += 0.5 * MOVED_M  # not far enough
    est[4, 2] += 2 * MOVED_RAD  # turned
    est[5, 2] += 0.5 * MOVED_RAD  # not far enough
    est[6, 2] -= 2 * math.pi - 0.5 * MOVED_RAD  # a full circle back, but a hair: no turn
    est[7, 2] += 2 * math.pi + 2 * MOVED_RAD  # a full circle and a turn
    assert moved_rows(est, placed).tolist() == [1, 2, 4, 7]
    assert moved_rows(np.zeros((0, 3)), np.zeros((0, 3))).size == 0


@pytest.mark.parametrize("seed", range(5))
def test_moved_rows_is_the_wrapped_difference_past_the_bounds(seed: int) -> None:
    # Invariant over random poses and corrections of every size, some a whole turn off.
    rng = np.random.default_rng(seed)
    n = 2000
    placed = rng.uniform(-math.pi, math.pi, (n, 3))
    scale = 10.0 ** rng.uniform(-6, -2, (n, 1))
    est = placed + rng.normal(size=(n, 3)) * scale * (rng.random((n, 1)) < 0.7)
    est[rng.random(n) < 0.2, 2] += 2 * math.pi * rng.choice([-1.0, 1.0])
    d = est - placed
    turn = np.abs(np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2])))
    want = np.flatnonzero((np.abs(d[:, :2]).max(axis=1) > MOVED_M) | (turn > MOVED_RAD))
    got = moved_rows(est, placed)
    assert 0 < len(want) < n
    np.testing.assert_array_equal(got, want)
