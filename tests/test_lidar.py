"""Ray casting against an exact independent reference (shapely), hand cases and noise."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, box

from explore_slam.config import SensorConfig
from explore_slam.grid import GridFrame
from explore_slam.sim.lidar import Lidar, Scan, beam_angles, cast_rays
from explore_slam.world import World

# The reference intersects each beam segment with the union of the occupied cells' squares
# (plus a ring outside the map) in double precision: both sides are exact up to rounding, so
# the agreement is ~1e-12 m and 1e-6 m leaves room only for round-off, not for a wrong cell.
EXACT_TOL_M = 1e-6


def obstacle_geometry(occupied: np.ndarray, frame: GridFrame) -> shapely.Geometry:
    """Union of the occupied cells' squares and the outside of the map (metres)."""
    res = frame.resolution
    ox, oy = frame.origin
    boxes = []
    for r in range(occupied.shape[0]):
        row = np.concatenate([[False], occupied[r], [False]]).astype(np.int8)
        d = np.diff(row)
        for c0, c1 in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
            boxes.append(box(ox + c0 * res, oy + r * res, ox + c1 * res, oy + (r + 1) * res))
    xmin, ymin, xmax, ymax = frame.extent
    big = max(xmax - xmin, ymax - ymin) + 100.0
    boxes.append(box(xmin - big, ymin - big, xmax + big, ymax + big).difference(frame_box(frame)))
    geom = shapely.union_all(boxes)
    shapely.prepare(geom)
    return geom


def frame_box(frame: GridFrame) -> shapely.Geometry:
    return box(*frame.extent)


def reference_rays(
    geom: shapely.Geometry, x: float, y: float, angles: np.ndarray, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    ends = np.stack([x + max_range * np.cos(angles), y + max_range * np.sin(angles)], axis=1)
    starts = np.broadcast_to([x, y], ends.shape)
    lines = shapely.linestrings(np.stack([starts, ends], axis=1))
    inter = shapely.intersection(lines, geom)
    hits = ~shapely.is_empty(inter)
    ranges = np.full(angles.shape, max_range)
    ranges[hits] = shapely.distance(Point(x, y), inter[hits])
    return ranges, hits


def random_world(rng: np.random.Generator) -> tuple[np.ndarray, GridFrame]:
    rows, cols = (int(v) for v in rng.integers(12, 140, size=2))
    res = float(rng.choice([0.02, 0.05, 0.1, 0.137, 0.25]))
    origin = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)))
    occ = np.zeros((rows, cols), dtype=bool)
    for _ in range(int(rng.integers(1, 12))):  # rectangles
        r0, c0 = int(rng.integers(0, rows)), int(rng.integers(0, cols))
        h, w = int(rng.integers(1, max(2, rows // 3))), int(rng.integers(1, max(2, cols // 3)))
        occ[r0 : r0 + h, c0 : c0 + w] = True
    occ |= rng.random((rows, cols)) < rng.uniform(0.0, 0.05)  # single-cell blobs
    if rng.random() < 0.5:  # a walled map; otherwise beams may leave through open edges
        occ[[0, -1], :] = True
        occ[:, [0, -1]] = True
    return occ, GridFrame(res, origin, (rows, cols))


def random_free_point(
    occ: np.ndarray, frame: GridFrame, rng: np.random.Generator
) -> tuple[float, float]:
    free = np.argwhere(~occ)
    r, c = free[rng.integers(len(free))]
    # Strictly inside the cell, so the start cell is unambiguous.
    fx, fy = rng.uniform(0.01, 0.99, size=2)
    return (
        frame.origin[0] + (c + fx) * frame.resolution,
        frame.origin[1] + (r + fy) * frame.resolution,
    )


@pytest.mark.parametrize("seed", range(12))
def test_cast_rays_matches_shapely(seed: int) -> None:
    rng = np.random.default_rng(seed)
    occ, frame = random_world(rng)
    geom = obstacle_geometry(occ, frame)
    width = frame.shape[1] * frame.resolution
    n_hits = 0
    for _ in range(4):
        x, y = random_free_point(occ, frame, rng)
        angles = rng.uniform(-4.0, 4.0, size=120)  # unsorted, some beyond +-pi: order matters
        max_range = float(rng.uniform(0.1, 1.2) * width)
        ranges, hits = cast_rays(occ, frame, x, y, angles, max_range)
        ref_r, ref_h = reference_rays(geom, x, y, angles, max_range)
        assert ranges.dtype == np.float64 and hits.dtype == np.bool_
        assert ranges.shape == hits.shape == angles.shape
        np.testing.assert_array_equal(hits, ref_h)
        np.testing.assert_allclose(ranges, ref_r, rtol=0, atol=EXACT_TOL_M)
        n_hits += int(hits.sum())
    assert n_hits > 0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 64))
def test_rays_never_pass_through_a_wall(seed: int, n: int) -> None:
    """Property: the cells a beam crosses before its end are free, and a beam that hits ends
    on the boundary of an occupied cell (or the map's edge), for any world and pose."""
    rng = np.random.default_rng(seed)
    occ, frame = random_world(rng)
    x, y = random_free_point(occ, frame, rng)
    angles = rng.uniform(-math.pi, math.pi, size=n)
    max_range = float(rng.uniform(0.05, 1.5) * frame.shape[1] * frame.resolution)
    ranges, hits = cast_rays(occ, frame, x, y, angles, max_range)
    res = frame.resolution
    for a, r, h in zip(angles, ranges, hits, strict=True):
        # Sample the beam up to just before its end: every sample lies in a free cell.
        t = np.linspace(0.0, max(r - 1e-6, 0.0), max(2, int(r / (0.1 * res)) + 2))
        px, py = x + t * math.cos(a), y + t * math.sin(a)
        rc = frame.xy_to_cell(np.stack([px, py], axis=1))
        inside = frame.contains(rc)
        assert not occ[rc[inside, 0], rc[inside, 1]].any(), "a beam went through a wall"
        if h:
            # Just past the end lies an occupied cell or the outside of the map.
            end = frame.xy_to_cell(
                np.array([[x + (r + 1e-6) * math.cos(a), y + (r + 1e-6) * math.sin(a)]])
            )
            assert not frame.contains(end)[0] or occ[end[0, 0], end[0, 1]]


def test_cast_rays_sees_both_hits_and_misses_over_seeds() -> None:
    """The random-world test above covers misses too (not just border hits)."""
    rng = np.random.default_rng(123)
    misses = 0
    for _ in range(10):
        occ, frame = random_world(rng)
        x, y = random_free_point(occ, frame, rng)
        _, hits = cast_rays(occ, frame, x, y, beam_angles(64), frame.resolution * 3)
        misses += int((~hits).sum())
    assert misses > 0


def room(n: int = 100, res: float = 0.1) -> World:
    """A square n x n room with one-cell walls, origin (0, 0)."""
    occ = np.zeros((n, n), dtype=bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    return World("room", occ, res, (0.0, 0.0))


def test_beam_angles() -> None:
    a = beam_angles(4)
    np.testing.assert_allclose(a, [-math.pi, -math.pi / 2, 0.0, math.pi / 2])
    a = beam_angles(360)
    assert a[0] == -math.pi and a[-1] < math.pi
    np.testing.assert_allclose(np.diff(a), 2 * math.pi / 360)


def test_room_axis_aligned_beams() -> None:
    w = room()
    # Interior spans x, y in [0.1, 9.9]; the robot sits in the middle of cell (50, 50).
    x = y = 5.05
    ranges, hits = cast_rays(w.occupied, w.frame, x, y, beam_angles(4), 10.0)
    assert hits.all()
    np.testing.assert_allclose(ranges, [4.95, 4.95, 4.85, 4.85], atol=1e-12)
    # Through the Lidar, heading +pi/2: beam -pi points to -y, beam 0 to +y.
    lidar = Lidar(SensorConfig(n_beams=8, max_range_m=10.0, range_sigma_m=0.0))
    scan = lidar.scan(w, gtsam.Pose2(x, y, math.pi / 2), None)
    axis = scan.ranges[::2]  # beams at -pi, -pi/2, 0, pi/2 relative
    np.testing.assert_allclose(axis, [4.95, 4.85, 4.85, 4.95], atol=1e-12)
    np.testing.assert_allclose(
        scan.points()[::2], [[-4.95, 0.0], [0.0, -4.85], [4.85, 0.0], [0.0, 4.95]], atol=1e-12
    )


def test_points_lie_on_obstacle_boundaries() -> None:
    w = room()
    pose = gtsam.Pose2(3.3, 6.1, 0.7)
    scan = Lidar(SensorConfig(n_beams=90, max_range_m=20.0, range_sigma_m=0.0)).scan(w, pose, None)
    pts = scan.points()
    assert pts.shape == (90, 2)
    world_pts = (pose.matrix() @ np.c_[pts, np.ones(len(pts))].T).T[:, :2]
    # Every endpoint is on the inner wall boundary x or y in {0.1, 9.9}.
    d = np.min(np.abs(world_pts[:, :, None] - np.array([0.1, 9.9])[None, None, :]), axis=2)
    assert np.all(d.min(axis=1) < 1e-9)


def test_open_edge_hits_map_border() -> None:
    occ = np.zeros((50, 40), dtype=bool)  # no walls at all
    frame = GridFrame(0.1, (-2.0, -1.0), (50, 40))  # x in [-2, 2], y in [-1, 4]
    ranges, hits = cast_rays(occ, frame, 0.05, 0.05, beam_angles(4), 100.0)
    assert hits.all()
    np.testing.assert_allclose(ranges, [2.05, 1.05, 1.95, 3.95], atol=1e-12)


def test_no_hit_within_max_range() -> None:
    w = room()
    ranges, hits = cast_rays(w.occupied, w.frame, 5.05, 5.05, beam_angles(8), 3.0)
    assert not hits.any()
    assert np.all(ranges == 3.0)


def test_start_in_obstacle_or_outside() -> None:
    w = room()
    for x, y in [(0.05, 5.0), (-1.0, 5.0), (5.0, 10.5)]:
        ranges, hits = cast_rays(w.occupied, w.frame, x, y, beam_angles(8), 3.0)
        assert hits.all() and np.all(ranges == 0.0)


def test_zero_noise_is_exact() -> None:
    w = room()
    pose = gtsam.Pose2(4.2, 3.7, -0.4)
    exact, _ = cast_rays(w.occupied, w.frame, 4.2, 3.7, -0.4 + beam_angles(360), 6.0)
    quiet = Lidar(SensorConfig(range_sigma_m=0.0))
    noisy = Lidar(SensorConfig(range_sigma_m=0.05))
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(quiet.scan(w, pose, rng).ranges, exact)
    np.testing.assert_array_equal(noisy.scan(w, pose, None).ranges, exact)


def test_noise_statistics() -> None:
    w = room(200, 0.05)  # interior [0.05, 9.95]^2
    sigma = 0.05
    lidar = Lidar(SensorConfig(n_beams=360, max_range_m=6.0, range_sigma_m=sigma))
    pose = gtsam.Pose2(4.0, 5.5, 0.3)
    exact, hits = cast_rays(w.occupied, w.frame, 4.0, 5.5, 0.3 + lidar.angles, 6.0)
    assert hits.sum() > 50 and (~hits).sum() > 50
    # Beams whose noise is never clipped (at least 10 sigma from 0 and from max_range).
    clean = hits & (exact > 10 * sigma) & (exact < 6.0 - 10 * sigma)
    assert clean.sum() > 50
    rng = np.random.default_rng(7)
    scans = [lidar.scan(w, pose, rng) for _ in range(300)]
    err = np.stack([s.ranges - exact for s in scans])
    for s in scans:
        np.testing.assert_array_equal(s.hits, hits)
    assert np.all(err[:, ~hits] == 0.0)  # misses are not perturbed
    e = err[:, clean].ravel()
    n = e.size
    assert abs(e.mean()) < 4.5 * sigma / math.sqrt(n)
    assert abs(e.std() / sigma - 1.0) < 4.5 / math.sqrt(2 * n)
    # Independent across beams and scans: neighbouring beams are uncorrelated.
    a = err[:, clean]
    assert abs(np.corrcoef(a[:, :-1].ravel(), a[:, 1:].ravel())[0, 1]) < 4.5 / math.sqrt(n)


def test_noise_clipped_to_range() -> None:
    w = room(20, 0.1)  # the wall is 0.05 m away from (0.15, 1.0)
    lidar = Lidar(SensorConfig(n_beams=8, max_range_m=1.0, range_sigma_m=0.5))
    rng = np.random.default_rng(3)
    for _ in range(50):
        s = lidar.scan(w, gtsam.Pose2(0.15, 1.0, 0.0), rng)
        assert isinstance(s, Scan) and s.max_range == 1.0
        assert np.all(s.ranges >= 0.0) and np.all(s.ranges <= 1.0)
