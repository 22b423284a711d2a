"""Point-to-line ICP between raw scans (slam/icp.py): known offsets in a cluttered room,
one-sided surfaces (the two faces of a thin wall are never paired), a corridor's degenerate
direction in the covariance, and the checks that refuse a registration."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from explore_slam.config import SensorConfig
from explore_slam.sim.lidar import Lidar
from explore_slam.slam import icp
from explore_slam.slam.icp import (
    DEGENERATE_RATIO,
    LINE_FLATNESS,
    NORMAL_MAX_RADIUS_M,
    NORMAL_NEIGHBOURS,
    PRIOR_SIGMA,
    IcpResult,
    PointIndex,
    line_normals,
    prepare,
    register,
    without_degenerate,
)
from explore_slam.world import World

RES = 0.05


def room_world() -> World:
    """12 x 10 m room with 0.2 m walls and a few boxes (True = obstacle)."""
    occ = np.zeros((200, 240), dtype=bool)
    occ[:4, :] = occ[-4:, :] = occ[:, :4] = occ[:, -4:] = True
    for r, c, h, w in ((40, 50, 20, 10), (120, 150, 10, 30), (150, 60, 15, 15), (60, 180, 30, 8)):
        occ[r : r + h, c : c + w] = True
    return World("room", occ, RES, (0.0, 0.0))


def corridor_world() -> World:
    """A 20 m corridor, 2 m wide, with walls 0.2 m thick and nothing else."""
    occ = np.ones((80, 400), dtype=bool)
    occ[20:60, 4:-4] = False
    return World("corridor", occ, RES, (0.0, 0.0))


def thin_wall_world() -> World:
    """Two 4 m rooms side by side, sharing one 0.2 m wall (x = 6.0..6.2 m)."""
    occ = np.zeros((120, 244), dtype=bool)
    occ[:4, :] = occ[-4:, :] = occ[:, :4] = occ[:, -4:] = True
    occ[:, 120:124] = True
    return World("thin", occ, RES, (0.0, 0.0))


def scan_pair(world: World, a: gtsam.Pose2, b: gtsam.Pose2, seed: int) -> tuple[np.ndarray, ...]:
    lidar = Lidar(SensorConfig(range_sigma_m=0.01))
    rng = np.random.default_rng(seed)
    return lidar.scan(world, b, rng).points(), lidar.scan(world, a, rng).points()


@pytest.mark.parametrize("seed", range(12))
def test_recovers_a_known_offset_from_a_perturbed_guess(seed: int) -> None:
    rng = np.random.default_rng(seed)
    world = room_world()
    a = gtsam.Pose2(float(rng.uniform(3, 9)), float(rng.uniform(2, 4)), float(rng.uniform(-3, 3)))
    rel = gtsam.Pose2(
        float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.4, 0.4))
    )
    b = a.compose(rel)
    pts, ref = scan_pair(world, a, b, seed)
    guess = rel.compose(gtsam.Pose2(0.1, -0.08, 0.03))
    r = register(pts, ref, guess, 0.3, 0.01)
    assert r is not None and r.converged
    err = rel.between(r.pose)
    assert math.hypot(err.x(), err.y()) < 0.01
    assert abs(err.theta()) < 0.003
    # The covariance is a proper one, in GTSAM's tangent convention, and small here.
    assert np.all(np.linalg.eigvalsh(r.covariance) > 0)
    assert np.sqrt(np.diag(r.covariance)).max() < 0.02
    assert r.inlier_fraction > 0.5 and r.rmse_m < 0.03


def corridor_registration() -> tuple[gtsam.Pose2, IcpResult]:
    """Two scans 0.3 m apart along the featureless corridor, registered from the truth."""
    world = corridor_world()
    a = gtsam.Pose2(10.0, 2.0, 0.0)
    rel = gtsam.Pose2(0.3, 0.05, 0.02)
    pts, ref = scan_pair(world, a, a.compose(rel), 1)
    r = register(pts, ref, rel, 0.3, 0.01)
    assert r is not None
    return rel, r


def test_corridor_covariance_is_large_along_the_corridor_only() -> None:
    rel, r = corridor_registration()
    sd = np.sqrt(np.diag(r.covariance))
    # x in the scan's frame is along the corridor: no wall constrains it.
    assert sd[0] > 10 * sd[1]
    err = rel.between(r.pose)
    assert abs(err.y()) < 0.01 and abs(err.theta()) < 0.003


def test_the_two_faces_of_a_thin_wall_are_never_paired() -> None:
    """Two robots on either side of a shared wall see only its opposite faces (and the
    outer walls); pairing face with face would put the registration a wall's thickness off."""
    world = thin_wall_world()
    a = gtsam.Pose2(5.2, 3.0, 0.0)  # left room, 0.8 m from the wall
    b = gtsam.Pose2(7.0, 3.0, 0.0)  # right room, 0.8 m from the wall
    rel = a.between(b)
    pts, ref = scan_pair(world, a, b, 2)
    # A guess 0.2 m off, exactly where the faces would line up.
    guess = rel.compose(gtsam.Pose2(-0.2, 0.0, 0.0))
    r = register(pts, ref, guess, 0.3, 0.01)
    if r is not None:
        err = rel.between(r.pose)
        off_by_a_wall = abs(abs(err.x()) - 0.2) < 0.05 and r.inlier_fraction > 0.2
        assert not off_by_a_wall


def test_too_few_points_give_no_registration() -> None:
    few = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    assert register(few, few, gtsam.Pose2(), 0.3, 0.01) is None


def test_disjoint_scans_give_no_registration() -> None:
    """Scans of places 50 m apart share nothing to pair."""
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.stack([3 * np.cos(t), 3 * np.sin(t)], axis=1)
    assert register(ring + 50.0, ring, gtsam.Pose2(), 0.3, 0.01) is None


def test_degenerate_direction_is_emptied_and_others_kept() -> None:
    """Along the corridor the registration is left to whatever it is fused with; across it,
    and in heading, its covariance stays as ICP measured it. A well-conditioned one is kept."""
    _, r = corridor_registration()
    cov = without_degenerate(r.covariance, DEGENERATE_RATIO)
    assert math.sqrt(cov[0, 0]) >= 0.9 * PRIOR_SIGMA
    # The information along the two well-determined directions is kept exactly.
    _, vecs = np.linalg.eigh(r.covariance)
    before, after = np.linalg.inv(r.covariance), np.linalg.inv(cov)
    for u in vecs[:, :2].T:
        assert u @ after @ u == pytest.approx(u @ before @ u, rel=1e-6)
    room = np.diag([1e-6, 2e-6, 4e-7])
    np.testing.assert_array_equal(without_degenerate(room, DEGENERATE_RATIO), room)


@pytest.mark.parametrize("rel", [gtsam.Pose2(), gtsam.Pose2(0.4, -0.25, 0.15)])
def test_exact_ranges_give_the_exact_pose_and_a_finite_covariance(rel: gtsam.Pose2) -> None:
    """Under ``noise: off`` the residual can be exactly zero (a scan against itself, or against
    an exact copy seen from elsewhere): the covariance must stay finite and sensible (floored
    by RESIDUAL_SIGMA_FLOOR_M), not infinitely confident."""
    world = room_world()
    ref = Lidar(SensorConfig(range_sigma_m=0.0)).scan(world, gtsam.Pose2(5.0, 3.0, 0.4), None)
    ref_pts = ref.points()
    m = rel.inverse().matrix()
    pts = ref_pts @ m[:2, :2].T + m[:2, 2]  # the same endpoints in the frame of ``rel``
    guess = rel.compose(gtsam.Pose2(0.05, -0.04, 0.02))
    r = register(pts, ref_pts, guess, 0.3, 0.0)
    assert r is not None and r.converged
    assert rel.equals(r.pose, 1e-9)
    assert r.rmse_m < 1e-9
    assert np.all(np.isfinite(r.covariance))
    sd = np.sqrt(np.linalg.eigvalsh(r.covariance))
    assert sd.min() > 1e-5 and sd.max() < 1e-2
    cov = without_degenerate(r.covariance * 4.0, DEGENERATE_RATIO)
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_nearest_neighbours_match_a_brute_force_search() -> None:
    """The hash-grid search returns the k nearest points within the radius, as a brute-force
    search does, over seeded random scenes (clusters, lines, duplicates, queries off the grid)."""
    rng = np.random.default_rng(7)
    for trial in range(20):
        n = int(rng.integers(5, 400))
        pts = rng.normal(0.0, float(rng.uniform(0.05, 4.0)), (n, 2))
        if trial % 3 == 0:
            pts[: n // 2, 1] = 0.25  # points on a line
        if trial % 4 == 0:
            pts[-5:] = pts[0]  # duplicates
        pts = np.ascontiguousarray(pts)
        grid = icp._index_args(PointIndex.build(pts))
        k = int(rng.integers(1, 8))
        best_i = np.empty(k, dtype=np.int64)
        best_d2 = np.empty(k)
        for q in rng.normal(0.0, 3.0, (50, 2)):
            radius = float(rng.uniform(0.01, 1.0))
            found = icp._nearest(q[0], q[1], radius, pts, grid, k, best_i, best_d2, False)
            d2 = np.sum((pts - q) ** 2, axis=1)
            inside = np.sort(d2[d2 < radius * radius])[:k]
            assert found == len(inside)
            np.testing.assert_allclose(best_d2[:found], inside, rtol=1e-12, atol=0.0)
            np.testing.assert_allclose(d2[best_i[:found]], inside, rtol=1e-12, atol=0.0)


def test_line_normals_match_a_brute_force_reference() -> None:
    """Normals and line flags of ray-cast rooms against the principal axes of each point's
    brute-force nearest neighbours."""
    world = room_world()
    lidar = Lidar(SensorConfig(range_sigma_m=0.01))
    rng = np.random.default_rng(3)
    for _ in range(4):
        where = gtsam.Pose2(float(rng.uniform(2, 10)), float(rng.uniform(2, 8)), 0.3)
        ref = prepare(lidar.scan(world, where, rng).points()).points
        normals, ok = line_normals(ref, PointIndex.build(ref))
        d2 = np.sum((ref[:, None, :] - ref[None, :, :]) ** 2, axis=2)
        nearest = np.argsort(d2, axis=1, kind="stable")[:, :NORMAL_NEIGHBOURS]
        nb = ref[nearest]
        cov = np.einsum(
            "nki,nkj->nij", nb - nb.mean(axis=1, keepdims=True), nb - nb.mean(axis=1, keepdims=True)
        )
        vals, vecs = np.linalg.eigh(cov / NORMAL_NEIGHBOURS)
        far = np.sqrt(d2[np.arange(len(ref)), nearest[:, -1]])
        want_ok = (np.sqrt(np.maximum(vals[:, 0], 0)) <= LINE_FLATNESS * np.sqrt(vals[:, 1])) & (
            far <= NORMAL_MAX_RADIUS_M
        )
        assert np.array_equal(ok, want_ok)
        want = vecs[:, :, 0]  # the minor axis
        want[np.einsum("ij,ij->i", want, ref) > 0] *= -1.0
        both = ok & want_ok
        np.testing.assert_allclose(normals[both], want[both], atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)


def _iterate_args(data: np.lib.npyio.NpzFile, n: int) -> tuple:
    """The compiled iterations' arguments for case ``n`` of ``icp_cycles.npz``, as
    :func:`register` makes them (fresh pose, normal equations and stats)."""
    pts = np.ascontiguousarray(data[f"points{n}"])
    prepared = prepare(data[f"reference{n}"])
    max_distance, range_sigma = data[f"args{n}"]
    gate, floor = icp.pairing_distances(float(max_distance), float(range_sigma))
    x = np.array(data[f"guess{n}"], dtype=float)
    return (
        pts,
        prepared.points,
        prepared.normals,
        prepared.has_normal,
        icp._index_args(prepared.index),
        x,
        gate,
        floor,
        np.zeros((3, 3)),
        np.zeros(3),
        np.zeros(3),
    )


#: Two corridor registrations whose pairings cycle at the floor distance (laser odometry).
CYCLES = Path(__file__).parent / "data" / "icp_cycles.npz"


@pytest.mark.parametrize("n", [0, 1])
def test_a_cycle_of_pairings_is_skipped_bit_for_bit(n: int) -> None:
    """Two laser-odometry registrations of a corridor run whose pairings flip back and forth
    at the floor distance until the last iteration (one ends settled, one not): the outcome
    read from the cycle is bit for bit the one of iterating on, and the cycle is found (the
    line that returns from it runs in the kernel's Python form)."""
    data = np.load(CYCLES)
    outcomes = []
    spans: list[np.ndarray] = []
    for skip in (True, False):
        args = _iterate_args(data, n)
        status, converged = icp._iterate(*args, skip)
        outcomes.append(
            (status, converged, args[5].tobytes(), args[8].tobytes(), args[9].tobytes())
        )
        spans.append(args[10].copy())
    assert outcomes[0] == outcomes[1]
    # What is left moving: over the cycle, the range of its poses; iterated on, the last
    # step, which is one of the cycle's steps and so no larger.
    assert np.all(spans[0] >= spans[1] - 1e-12) and spans[0].max() > 0.0
    assert outcomes[0][0] == icp._OK and outcomes[0][1] == (n == 0)

    import inspect
    import sys

    kernel = icp._iterate.py_func
    source, first = inspect.getsourcelines(kernel)
    target = first + next(i for i, ln in enumerate(source) if "seen_step[last] <" in ln)
    hit: list[int] = []

    def tracer(frame, event, arg):  # type: ignore[no-untyped-def]
        if frame.f_code is kernel.__code__:
            if event == "line" and frame.f_lineno == target:
                hit.append(target)
            return tracer
        return None

    args = _iterate_args(data, n)
    sys.settrace(tracer)
    try:
        plain = kernel(*args, True)
    finally:
        sys.settrace(None)
    assert hit, "the cycle was not found"
    assert (plain[0], plain[1], args[5].tobytes()) == outcomes[0][:3]


def test_an_answer_left_moving_by_less_than_its_deviation_is_converged(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The corridor registration whose pairings still cycle at the last iteration (case 1
    above): its poses span 1.2 cm along the corridor, where its standard deviation is 2.2 cm,
    and less across it and in heading. That is settled, with the span added to the
    covariance; with no allowance (``SETTLED_SIGMAS`` 0) it is not, as before."""
    data = np.load(CYCLES)
    max_distance, range_sigma = map(float, data["args1"])
    guess = gtsam.Pose2(*map(float, data["guess1"]))

    def run() -> icp.IcpResult:
        out = register(data["points1"], data["reference1"], guess, max_distance, range_sigma)
        assert out is not None
        return out

    settled = run()
    monkeypatch.setattr(icp, "SETTLED_SIGMAS", 0.0)
    strict = run()
    assert settled.converged and not strict.converged
    assert settled.pose.equals(strict.pose, 0.0)
    grown = np.diag(settled.covariance) - np.diag(strict.covariance)
    assert np.all(grown >= 0.0) and grown.max() > 0.0
