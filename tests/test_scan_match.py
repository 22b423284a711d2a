"""Correlative scan matching on analytically ray-cast rooms (no dependency on explore_slam.sim)."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from explore_slam.config import SlamConfig
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.slam import scan_match
from explore_slam.slam.scan_match import (
    WINDOW_THETA_MAX_RAD,
    WINDOW_THETA_MIN_RAD,
    MatchResult,
    likelihood_field,
    match_scan,
    prepare_map,
    squared_distances,
    window_from_covariance,
)

RES = 0.05  # metres per cell
SIZE = 130  # cells per side of the local map
N_BEAMS = 360
MAX_RANGE = 6.0

Segment = tuple[float, float, float, float]


def placed(segments: list[Segment], where: gtsam.Pose2) -> list[Segment]:
    out = []
    for x0, y0, x1, y1 in segments:
        a = where.transformFrom(np.array([x0, y0]))
        b = where.transformFrom(np.array([x1, y1]))
        out.append((a[0], a[1], b[0], b[1]))
    return out


def box(x0: float, y0: float, x1: float, y1: float) -> list[Segment]:
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


# A 5 m x 4 m room with a box obstacle and a wall stub, turned and shifted off the cell
# lattice so that no wall runs along cell boundaries.
ROOM = placed(
    [*box(-2.5, -2.0, 2.5, 2.0), *box(0.8, 0.5, 1.4, 0.9), (-2.5, -0.8, -1.6, -0.8)],
    gtsam.Pose2(0.013, 0.021, 0.3),
)
# A different place: a 3 m x 7 m room with a pillar.
OTHER = placed(
    [*box(-1.5, -3.5, 1.5, 3.5), *box(-0.3, 0.5, 0.3, 1.1)], gtsam.Pose2(0.02, 0.01, 0.3)
)
# A corridor 2 m wide whose ends are far out of range: nothing fixes the position along it.
CORRIDOR = [(-30.0, -1.0, 30.0, -1.0), (-30.0, 1.0, 30.0, 1.0)]

REF = gtsam.Pose2(0.3, -0.2, 0.1)  # where the reference map's scan was taken


def raycast(
    segments: list[Segment],
    pose: gtsam.Pose2,
    rng: np.random.Generator | None = None,
    sigma: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ray-segment intersections: beam angles (robot frame), ranges, hit flags."""
    angles = -math.pi + np.arange(N_BEAMS) * 2.0 * math.pi / N_BEAMS
    a = pose.theta() + angles
    dx, dy = np.cos(a), np.sin(a)
    best = np.full(N_BEAMS, np.inf)
    px, py = pose.x(), pose.y()
    for x0, y0, x1, y1 in segments:
        ex, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x0 - px) * ey - (y0 - py) * ex) / den
            u = ((x0 - px) * dy - (y0 - py) * dx) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    hits = best <= MAX_RANGE
    ranges = np.where(hits, best, MAX_RANGE)
    if rng is not None and sigma > 0:
        ranges = ranges + rng.normal(0.0, sigma, ranges.shape) * hits
    return angles, ranges, hits


def endpoints(angles: np.ndarray, ranges: np.ndarray, hits: np.ndarray) -> np.ndarray:
    return np.stack([ranges[hits] * np.cos(angles[hits]), ranges[hits] * np.sin(angles[hits])], 1)


def local_map(segments: list[Segment], pose: gtsam.Pose2) -> OccupancyGrid:
    frame = GridFrame(RES, (-SIZE * RES / 2, -SIZE * RES / 2), (SIZE, SIZE))
    grid = OccupancyGrid.empty(frame)
    grid.integrate_scan(pose, *raycast(segments, pose))
    return grid


@pytest.fixture(scope="module")
def room_map() -> OccupancyGrid:
    return local_map(ROOM, REF)


def offset(dx: float, dy: float, dth: float) -> gtsam.Pose2:
    return gtsam.Pose2(REF.x() + dx, REF.y() + dy, REF.theta() + dth)


def errors(m: MatchResult, true: gtsam.Pose2) -> tuple[float, float]:
    xy = math.hypot(m.pose.x() - true.x(), m.pose.y() - true.y())
    th = abs(gtsam.Rot2(m.pose.theta()).between(gtsam.Rot2(true.theta())).theta())
    return xy, math.degrees(th)


OFFSETS = [
    (0.0, 0.0, 0.0),
    (0.23, -0.17, math.radians(4.6)),
    (-0.41, 0.32, math.radians(-8.0)),
    (0.12, 0.44, math.radians(9.0)),
    (-0.07, -0.38, math.radians(-2.3)),
]


@pytest.mark.parametrize("off", OFFSETS)
def test_recovers_a_known_offset(room_map: OccupancyGrid, off: tuple[float, float, float]) -> None:
    true = offset(*off)
    pts = endpoints(*raycast(ROOM, true))
    m = match_scan(pts, room_map, REF, 0.5, math.radians(10), SlamConfig())
    exy, eth = errors(m, true)
    assert exy < RES  # within a cell
    assert eth < 1.0  # degrees
    assert exy < 0.3 * RES and eth < 0.5  # what the sub-cell refinement achieves
    assert m.ok and m.score > 0.85 and m.n_points == N_BEAMS


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_with_range_noise(room_map: OccupancyGrid, seed: int) -> None:
    rng = np.random.default_rng(seed)
    off = (rng.uniform(-0.45, 0.45), rng.uniform(-0.45, 0.45), rng.uniform(-0.16, 0.16))
    true = offset(*off)
    pts = endpoints(*raycast(ROOM, true, rng, sigma=0.03))  # 0.6 cell of range noise
    m = match_scan(pts, room_map, REF, 0.5, math.radians(10), SlamConfig())
    exy, eth = errors(m, true)
    assert exy < RES and eth < 1.0
    assert m.ok


def test_prior_off_the_lattice_and_far_from_truth(room_map: OccupancyGrid) -> None:
    # The prior is 0.37 m / 7 degrees away from the truth, at a sub-cell position.
    true = offset(0.0, 0.0, 0.0)
    prior = gtsam.Pose2(REF.x() + 0.3117, REF.y() - 0.2213, REF.theta() + math.radians(7.0))
    pts = endpoints(*raycast(ROOM, true))
    m = match_scan(pts, room_map, prior, 0.5, math.radians(10), SlamConfig())
    exy, eth = errors(m, true)
    assert exy < 0.3 * RES and eth < 0.5 and m.ok


def test_same_scan_scores_one(room_map: OccupancyGrid) -> None:
    # Every endpoint of the scan the map was built from lies on an occupied cell.
    pts = endpoints(*raycast(ROOM, REF))
    m = match_scan(pts, room_map, REF, 0.3, math.radians(5), SlamConfig())
    assert m.score == pytest.approx(1.0, abs=1e-6)
    exy, eth = errors(m, REF)
    assert exy < 0.3 * RES and eth < 0.3


@pytest.mark.parametrize("where", [REF, gtsam.Pose2(0.5, -1.0, 0.4), gtsam.Pose2(-0.6, 1.5, 2.0)])
def test_a_different_place_scores_low(room_map: OccupancyGrid, where: gtsam.Pose2) -> None:
    cfg = SlamConfig()
    pts = endpoints(*raycast(OTHER, where))
    m = match_scan(pts, room_map, REF, 0.5, math.radians(10), cfg)
    assert m.score < cfg.match_min_score
    assert not m.ok


def test_a_corridor_is_ambiguous() -> None:
    cfg = SlamConfig()
    ref = gtsam.Pose2(0.0, 0.1, 0.05)
    grid = local_map(CORRIDOR, ref)
    pts = endpoints(*raycast(CORRIDOR, gtsam.Pose2(0.1, 0.15, 0.08)))
    m = match_scan(pts, grid, ref, 0.5, math.radians(10), cfg)
    assert m.score >= cfg.match_min_score  # the walls fit ...
    assert m.second_score >= cfg.match_ambiguity_ratio * m.score  # ... anywhere along them
    assert not m.ok
    # The across-corridor position and the heading are still right.
    assert abs(m.pose.y() - 0.15) < RES
    assert abs(m.pose.theta() - 0.08) < math.radians(1.0)
    # Olson's covariance is widest along the corridor.
    assert m.covariance[0, 0] > 2.0 * m.covariance[1, 1]


@pytest.mark.parametrize("batch", [1, 8])
def test_search_is_exact_against_brute_force(
    room_map: OccupancyGrid, batch: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Branch and bound must find the best pose of the lattice an exhaustive search scores,
    # however many coarse blocks it expands at a time.
    monkeypatch.setattr(scan_match, "BNB_BATCH", batch)
    rng = np.random.default_rng(5)
    field = likelihood_field(room_map)
    for trial in range(3):
        true = offset(rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-0.05, 0.05))
        pts = endpoints(*raycast(OTHER if trial == 2 else ROOM, true, rng, sigma=0.02))
        prior = gtsam.Pose2(REF.x() + 0.0131, REF.y() - 0.0077, REF.theta())
        wxy, wth = 0.2, math.radians(3.0)
        m = match_scan(pts, room_map, prior, wxy, wth, SlamConfig())
        step = RES / float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
        kr, wc = math.ceil(wth / step), math.ceil(wxy / RES - 1e-9)
        homog = np.hstack([pts, np.ones((len(pts), 1))])
        best = 0.0
        for k in range(-kr, kr + 1):
            for a in range(-wc, wc + 1):
                for b in range(-wc, wc + 1):
                    p = gtsam.Pose2(
                        prior.x() + b * RES, prior.y() + a * RES, prior.theta() + k * step
                    )
                    world = homog @ p.matrix()[:2, :].T
                    rc = room_map.frame.xy_to_cell(world)
                    inside = room_map.frame.contains(rc)
                    vals = np.zeros(len(pts))
                    vals[inside] = field[rc[inside, 0], rc[inside, 1]]
                    best = max(best, float(vals.mean()))
        assert m.score == pytest.approx(best, abs=1e-5)


def test_likelihood_field_is_one_on_walls_and_decays(room_map: OccupancyGrid) -> None:
    f = likelihood_field(room_map)
    occ = room_map.occupied_mask()
    assert np.all(f[occ] == 1.0)
    assert np.all((f >= 0) & (f <= 1))
    assert f[~occ].max() < 1.0
    empty = OccupancyGrid.empty(room_map.frame)
    assert not likelihood_field(empty).any()


def test_squared_distances_are_the_exact_euclidean_transform() -> None:
    """Bit for bit SciPy's exact transform (its square root), over seeded random masks of
    every density and thin shapes; no True cell leaves infinity everywhere."""
    from scipy.ndimage import distance_transform_edt

    rng = np.random.default_rng(3)
    shapes = [(1, 1), (1, 40), (40, 1), (2, 3), (57, 31), (130, 130)]
    for trial in range(120):
        shape = shapes[trial % len(shapes)]
        mask = rng.random(shape) < [0.001, 0.02, 0.2, 0.7, 1.0][trial % 5]
        if trial % 7 == 0:
            mask[:] = False
            mask[rng.integers(shape[0]), rng.integers(shape[1])] = True  # a single wall cell
        d2 = squared_distances(mask)
        if not mask.any():
            assert np.isinf(d2).all()
            continue
        assert np.array_equal(np.sqrt(d2), distance_transform_edt(~mask))
    assert np.isinf(squared_distances(np.zeros((4, 5), dtype=bool))).all()


def test_prepared_fields_are_the_padded_fields(room_map: OccupancyGrid) -> None:
    """The padded likelihood field and its log are, cell for cell and bit for bit, those of
    the field padded with zeros (the pad's log is filled in, not computed per cell)."""
    prepared = prepare_map(room_map, 1.0)
    fpad = np.pad(likelihood_field(room_map), prepared.pad)
    eps = scan_match.POINT_LIKELIHOOD_FLOOR
    assert prepared.fpad.dtype == prepared.logf.dtype == np.float32
    assert np.array_equal(prepared.fpad, fpad)
    assert np.array_equal(prepared.logf, np.log(eps + (1.0 - eps) * fpad).astype(np.float32))


@pytest.mark.parametrize("where", [offset(0.2, -0.1, 0.05), offset(-0.3, 0.3, -0.1)])
def test_covariance_is_positive_definite(room_map: OccupancyGrid, where: gtsam.Pose2) -> None:
    pts = endpoints(*raycast(ROOM, where))
    m = match_scan(pts, room_map, REF, 0.5, math.radians(10), SlamConfig())
    for cov in (m.covariance, m.tangent_covariance()):
        assert cov.shape == (3, 3)
        np.testing.assert_allclose(cov, cov.T, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    # A confident match: standard deviations of the order of the lattice, not the window.
    sd = np.sqrt(np.diag(m.covariance))
    assert np.all(sd[:2] < 2 * RES) and sd[2] < math.radians(2.0)
    # Rotating into the robot frame keeps the trace of the x/y block and the heading variance.
    t = m.tangent_covariance()
    assert np.trace(t[:2, :2]) == pytest.approx(np.trace(m.covariance[:2, :2]))
    assert t[2, 2] == pytest.approx(m.covariance[2, 2])


def test_tangent_covariance_rotates_into_the_robot_frame() -> None:
    cov = np.diag([0.04, 0.0001, 0.001])  # long along the grid's x
    m = MatchResult(gtsam.Pose2(1.0, 2.0, math.pi / 2), 0.9, cov, 100, True)
    t = m.tangent_covariance()
    # Heading +90 degrees: the grid's x is the robot's -y.
    np.testing.assert_allclose(t, np.diag([0.0001, 0.04, 0.001]), atol=1e-15)


def test_degenerate_inputs_give_no_match(room_map: OccupancyGrid) -> None:
    cfg = SlamConfig()
    m = match_scan(np.zeros((0, 2)), room_map, REF, 0.5, 0.1, cfg)
    assert not m.ok and m.n_points == 0 and m.pose.equals(REF, 0.0)
    empty = OccupancyGrid.empty(room_map.frame)
    pts = endpoints(*raycast(ROOM, REF))
    m = match_scan(pts, empty, REF, 0.5, 0.1, cfg)
    assert not m.ok and m.score == 0.0
    assert np.all(np.linalg.eigvalsh(m.covariance) > 0)
    # Far off the map: nothing lands on it, score 0.
    far = gtsam.Pose2(100.0, 100.0, 0.0)
    m = match_scan(pts, room_map, far, 0.5, 0.1, cfg)
    assert m.score == 0.0 and not m.ok
    # NaN points are dropped.
    bad = np.vstack([pts, [[np.nan, 1.0]]])
    assert match_scan(bad, room_map, REF, 0.3, 0.1, cfg).n_points == len(pts)


def test_window_from_covariance() -> None:
    cfg = SlamConfig(match_window_sigmas=3.0, match_window_min_m=0.3, match_window_max_m=2.0)
    # sigma_xy 0.2 m (largest direction), sigma_theta 0.1 rad -> 0.6 m, 0.3 rad.
    cov = np.array([[0.04, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
    xy, th = window_from_covariance(cov, cfg)
    assert xy == pytest.approx(0.6) and th == pytest.approx(0.3)
    # Independent of the frame of x, y: the same covariance rotated by 30 degrees.
    c, s = math.cos(0.5), math.sin(0.5)
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert window_from_covariance(r @ cov @ r.T, cfg)[0] == pytest.approx(0.6)
    # Clamps.
    tiny = np.diag([1e-8, 1e-8, 1e-8])
    assert window_from_covariance(tiny, cfg) == (0.3, WINDOW_THETA_MIN_RAD)
    huge = np.diag([100.0, 100.0, 100.0])
    assert window_from_covariance(huge, cfg) == (2.0, WINDOW_THETA_MAX_RAD)
    assert window_from_covariance(np.full((3, 3), np.nan), cfg) == (2.0, WINDOW_THETA_MAX_RAD)


def test_prepared_map_gives_the_answer_of_a_fresh_one(room_map: OccupancyGrid) -> None:
    # A map prepared once (fields padded for the widest window, coarse fields cached per
    # block size) must give what matching against the grid itself gives, for every window
    # up to the one it was made for and beyond it (then it is prepared afresh), scan after
    # scan, in any order of window sizes.
    prepared = prepare_map(room_map, 1.0)
    cfg = SlamConfig()
    rng = np.random.default_rng(11)
    for trial, wxy in enumerate([0.3, 1.0, 0.5, 1.6, 0.3]):
        true = offset(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05))
        pts = endpoints(*raycast(OTHER if trial == 3 else ROOM, true, rng, sigma=0.02))
        prior = gtsam.Pose2(REF.x() + 0.04, REF.y() - 0.03, REF.theta() + 0.01)
        fresh = match_scan(pts, room_map, prior, wxy, math.radians(8.0), cfg)
        again = match_scan(pts, prepared, prior, wxy, math.radians(8.0), cfg)
        assert again.ok == fresh.ok
        assert again.score == pytest.approx(fresh.score, abs=1e-9)
        assert again.second_score == pytest.approx(fresh.second_score, abs=1e-9)
        assert again.overlap == pytest.approx(fresh.overlap, abs=1e-12)
        assert again.overlap_score == pytest.approx(fresh.overlap_score, abs=1e-9)
        assert np.allclose(again.pose.matrix(), fresh.pose.matrix(), atol=1e-9)
        assert np.allclose(again.covariance, fresh.covariance, rtol=1e-6, atol=1e-15)
    # The cached fields are those of the grid: the field, and its known cells grown by one.
    assert np.array_equal(prepared.field, likelihood_field(room_map))
    assert prepared.known.shape == room_map.shape
    assert prepared.fpad.shape == (
        room_map.shape[0] + 2 * prepared.pad,
        room_map.shape[1] + 2 * prepared.pad,
    )
