"""Grid frames, scan integration against an analytic room and an exact clipping reference,
and the probability / tri-state / entropy views."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import expit

from explore_slam.config import GridConfig
from explore_slam.grid import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    GridFrame,
    OccupancyGrid,
    accumulate_scan,
    entropy_of_logodds,
    finite_points,
)

CFG = GridConfig()
BEAMS = GridConfig(beam_fill_m=0.0)  # the beams alone, nothing filled between them
L_FREE = np.float32(CFG.l_free)
L_OCC = np.float32(CFG.l_occ)

# ------------------------------------------------------------------------------ GridFrame

resolutions = st.floats(1e-3, 10.0, allow_nan=False, allow_infinity=False)
origins = st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))


@given(
    res=resolutions,
    origin=origins,
    rc=st.tuples(st.integers(-2000, 2000), st.integers(-2000, 2000)),
)
def test_cell_centre_maps_back_to_its_cell(
    res: float, origin: tuple[float, float], rc: tuple[int, int]
) -> None:
    frame = GridFrame(res, origin, (10, 10))
    xy = frame.cell_to_xy(np.array([rc]))
    assert xy.shape == (1, 2)
    np.testing.assert_allclose(
        xy[0], [origin[0] + (rc[1] + 0.5) * res, origin[1] + (rc[0] + 0.5) * res], rtol=1e-12
    )
    back = frame.xy_to_cell(xy)
    assert back.dtype == np.int64
    assert tuple(back[0]) == rc


@given(res=resolutions, origin=origins, xy=st.tuples(st.floats(-2e3, 2e3), st.floats(-2e3, 2e3)))
def test_point_lies_in_its_cell(
    res: float, origin: tuple[float, float], xy: tuple[float, float]
) -> None:
    frame = GridFrame(res, origin, (10, 10))
    r, c = frame.xy_to_cell(np.array(xy))[0]
    # Rounding in (x - ox) / res is ~1e-16 relative to |x| + |ox| (<= 3e3 m): allow 1e-9 m.
    tol = 1e-9
    assert origin[0] + c * res - tol <= xy[0] < origin[0] + (c + 1) * res + tol
    assert origin[1] + r * res - tol <= xy[1] < origin[1] + (r + 1) * res + tol
    # The centre of that cell is within half a cell of the point.
    centre = frame.cell_to_xy(np.array([[r, c]]))[0]
    assert np.all(np.abs(centre - np.array(xy)) <= res / 2 + tol)


dyadic_res = st.builds(lambda m, k: m / 2.0**k, st.integers(1, 64), st.integers(0, 8))
dyadic_coord = st.builds(lambda a, k: a / 2.0**k, st.integers(-4096, 4096), st.integers(0, 6))


@given(
    res=dyadic_res,
    origin=st.tuples(dyadic_coord, dyadic_coord),
    rc=st.tuples(st.integers(-500, 500), st.integers(-500, 500)),
)
def test_lower_left_corner_belongs_to_the_cell(
    res: float, origin: tuple[float, float], rc: tuple[int, int]
) -> None:
    """With dyadic resolutions and origins the corner ``origin + k * res`` is exact in floating
    point, so "exactly on the corner" is well defined: the point belongs to that cell
    (cells are half-open ``[lo, hi)``), and a point 1e-6 of a cell below/left does not."""
    frame = GridFrame(res, origin, (10, 10))
    corner = (origin[0] + rc[1] * res, origin[1] + rc[0] * res)
    assert tuple(frame.xy_to_cell(np.array([corner]))[0]) == rc
    eps = 1e-6 * res
    below_left = np.array([[corner[0] - eps, corner[1] - eps]])
    assert tuple(frame.xy_to_cell(below_left)[0]) == (rc[0] - 1, rc[1] - 1)
    # The upper-right corner belongs to the diagonal neighbour.
    upper = np.array([[corner[0] + res, corner[1] + res]])
    assert tuple(frame.xy_to_cell(upper)[0]) == (rc[0] + 1, rc[1] + 1)


def test_corner_convention_by_hand() -> None:
    frame = GridFrame(0.5, (-1.0, 2.0), (4, 6))
    cells = frame.xy_to_cell(np.array([[-1.0, 2.0], [-0.5, 2.5], [-0.50001, 2.49999], [1.0, 3.5]]))
    np.testing.assert_array_equal(cells, [[0, 0], [1, 1], [0, 0], [3, 4]])
    np.testing.assert_allclose(
        frame.cell_to_xy(np.array([[0, 0], [3, 5]])), [[-0.75, 2.25], [1.75, 3.75]]
    )
    assert frame.extent == (-1.0, 2.0, 2.0, 4.0)


@settings(max_examples=200)
@given(
    center=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
    half=st.floats(0.01, 30.0),
    res=st.floats(0.01, 2.0),
)
def test_around_is_centred_and_aligned(
    center: tuple[float, float], half: float, res: float
) -> None:
    frame = GridFrame.around(center, half, res)
    n = math.ceil(half / res)
    assert frame.shape == (2 * n + 1, 2 * n + 1)
    assert frame.resolution == res
    # Cells aligned to 0: the origin is a whole number of cells.
    for o in frame.origin:
        assert abs(o / res - round(o / res)) < 1e-6
    # The middle cell (n, n) holds the centre (up to rounding at a cell boundary).
    mid = frame.cell_to_xy(np.array([[n, n]]))[0]
    tol = 1e-9 * (1.0 + abs(center[0]) + abs(center[1]))
    assert abs(mid[0] - center[0]) <= res / 2 + tol
    assert abs(mid[1] - center[1]) <= res / 2 + tol
    # The frame covers the square of side 2 * half around the centre.
    xmin, ymin, xmax, ymax = frame.extent
    assert xmin <= center[0] - half + tol and xmax >= center[0] + half - tol
    assert ymin <= center[1] - half + tol and ymax >= center[1] + half - tol


def test_around_by_hand() -> None:
    frame = GridFrame.around((1.03, -0.26), 0.5, 0.1)
    assert frame.shape == (11, 11)
    np.testing.assert_allclose(frame.origin, (0.5, -0.8))
    assert tuple(frame.xy_to_cell(np.array([1.03, -0.26]))[0]) == (5, 5)


def test_contains() -> None:
    frame = GridFrame(0.1, (0.0, 0.0), (3, 5))
    rc = np.array([[0, 0], [2, 4], [-1, 0], [0, -1], [3, 0], [0, 5], [2, 5], [1, 2]])
    np.testing.assert_array_equal(
        frame.contains(rc), [True, True, False, False, False, False, False, True]
    )
    assert frame.contains(np.array([1, 1])).shape == (1,)


# ------------------------------------------------------------------------------ helpers


def grid(
    shape: tuple[int, int], res: float, origin: tuple[float, float], **cfg: float
) -> OccupancyGrid:
    return OccupancyGrid.empty(GridFrame(res, origin, shape), GridConfig(**cfg))


def cells_of(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in np.argwhere(mask)}


def square_distance(frame: GridFrame, x: float, y: float) -> np.ndarray:
    """(rows, cols): metric distance from (x, y) to the nearest point of each cell's square."""
    rows, cols = frame.shape
    x0 = frame.origin[0] + np.arange(cols) * frame.resolution
    y0 = frame.origin[1] + np.arange(rows) * frame.resolution
    dx = np.maximum(np.maximum(x0 - x, x - (x0 + frame.resolution)), 0.0)
    dy = np.maximum(np.maximum(y0 - y, y - (y0 + frame.resolution)), 0.0)
    return np.hypot(dy[:, None], dx[None, :])


# ------------------------------------------------------------------------------ a known room

ROOM = (0.0, 0.0, 4.0, 3.0)  # xmin, ymin, xmax, ymax of the free interior, metres
ROOM_RES = 0.1
ROOM_FRAME = GridFrame(ROOM_RES, (-1.0, -1.0), (50, 60))  # interior: rows 10..39, cols 10..49
ROBOT = (2.0137, 1.5219, 0.3)  # near the centre, off every grid line
REL_ANGLES = -math.pi + np.arange(360) * (2.0 * math.pi / 360) + 0.0011
# Lidar ranges end exactly on the wall face; a face on the left or below is the lower edge of
# the free cell beside it (cells are half-open), so the endpoint is pushed 1 um into the wall,
# as strategies do with ``hit_extension_m``.
INTO_WALL_M = 1e-6


def room_range(x: float, y: float, a: float) -> float:
    """Exact distance from (x, y) inside ROOM along direction a to the room's boundary."""
    xmin, ymin, xmax, ymax = ROOM
    dx, dy = math.cos(a), math.sin(a)
    t = math.inf
    if dx > 0:
        t = min(t, (xmax - x) / dx)
    if dx < 0:
        t = min(t, (xmin - x) / dx)
    if dy > 0:
        t = min(t, (ymax - y) / dy)
    if dy < 0:
        t = min(t, (ymin - y) / dy)
    return t


def room_interior() -> np.ndarray:
    inside = np.zeros(ROOM_FRAME.shape, dtype=bool)
    inside[10:40, 10:50] = True
    return inside


def room_scan(max_range: float) -> tuple[OccupancyGrid, np.ndarray, np.ndarray, np.ndarray]:
    x, y, th = ROBOT
    world_angles = th + REL_ANGLES
    exact = np.array([room_range(x, y, a) for a in world_angles])
    hits = exact <= max_range
    ranges = np.where(hits, exact + INTO_WALL_M, max_range)
    g = OccupancyGrid.empty(ROOM_FRAME)
    g.integrate_scan(gtsam.Pose2(x, y, th), REL_ANGLES, ranges, hits)
    return g, exact, ranges, hits


def test_scan_in_a_known_room() -> None:
    g, exact, ranges, hits = room_scan(max_range=10.0)
    assert hits.all()
    x, y, th = ROBOT
    tri = g.tristate()
    inside = room_interior()
    # Wall cells hit: the cell holding each endpoint (1 um into the wall) is occupied, and it
    # lies outside the interior; nothing else is occupied.
    walls = set()
    for a, r in zip(th + REL_ANGLES, ranges, strict=True):
        cell = ROOM_FRAME.xy_to_cell(np.array([[x + r * math.cos(a), y + r * math.sin(a)]]))[0]
        walls.add((int(cell[0]), int(cell[1])))
    assert all(not inside[rc] for rc in walls)
    assert cells_of(tri == OCCUPIED) == walls
    assert np.all(g.logodds[tri == OCCUPIED] == L_OCC)
    # Cells strictly between the robot and the walls along every beam are free.
    for a, r in zip(th + REL_ANGLES, exact, strict=True):
        t = np.arange(1, 400) / 400.0 * r  # excludes both ends; points inside the room
        pts = np.stack([x + t * math.cos(a), y + t * math.sin(a)], axis=1)
        rc = ROOM_FRAME.xy_to_cell(pts)
        assert np.all(tri[rc[:, 0], rc[:, 1]] == FREE)
    # 360 beams at <= 2.5 m are 4.4 cm apart: every interior cell is crossed, so all are free,
    # and nothing outside the room is known except the wall cells hit.
    assert np.all(tri[inside] == FREE)
    assert np.all(g.logodds[inside] == L_FREE)
    outside = ~inside
    outside[tuple(np.array(sorted(walls)).T)] = False
    assert np.all(g.logodds[outside] == 0.0)
    assert np.all(tri[outside] == UNKNOWN)


def test_no_hit_beams_touch_nothing_past_their_range() -> None:
    max_range = 1.7  # side walls at ~1.5 m are hit, end walls at ~2 m are not
    g, _, ranges, hits = room_scan(max_range)
    assert 0 < hits.sum() < hits.size
    x, y, th = ROBOT
    tri = g.tristate()
    touched = g.logodds != 0.0
    # Nothing is touched outside the disk of the longest range.
    dist = square_distance(ROOM_FRAME, x, y)
    assert not (touched & (dist > max_range + 1e-9)).any()
    # No-hit beams mark no obstacle: the occupied cells are exactly the hit beams' wall cells.
    walls = set()
    for a, r in zip((th + REL_ANGLES)[hits], ranges[hits], strict=True):
        cell = ROOM_FRAME.xy_to_cell(np.array([[x + r * math.cos(a), y + r * math.sin(a)]]))[0]
        walls.add((int(cell[0]), int(cell[1])))
    assert cells_of(tri == OCCUPIED) == walls
    # Each no-hit beam's last cell is free, and its continuation beyond max range is unknown
    # wherever it is farther than max range from the robot.
    for a in (th + REL_ANGLES)[~hits]:
        end = ROOM_FRAME.xy_to_cell(
            np.array([[x + max_range * math.cos(a), y + max_range * math.sin(a)]])
        )[0]
        assert tri[end[0], end[1]] == FREE
        t = np.linspace(max_range + 0.15, max_range + 0.3, 10)
        pts = np.stack([x + t * math.cos(a), y + t * math.sin(a)], axis=1)
        rc = ROOM_FRAME.xy_to_cell(pts)
        far = dist[rc[:, 0], rc[:, 1]] > max_range
        assert far.any()
        assert np.all(g.logodds[rc[far, 0], rc[far, 1]] == 0.0)


# ------------------------------------------------------------------------------ update rules


def test_each_cell_updated_once_per_scan() -> None:
    g = grid((10, 10), 1.0, (0.0, 0.0))
    pose = gtsam.Pose2(0.5, 0.5, 0.0)
    # Two (and then 50) beams through the same row of cells, no hit.
    g.integrate_scan(pose, np.array([0.0, 0.01]), np.array([5.0, 5.0]), np.array([False, False]))
    expected = np.zeros((10, 10), dtype=np.float32)
    expected[0, 0:6] = L_FREE
    np.testing.assert_array_equal(g.logodds, expected)
    g2 = grid((10, 10), 1.0, (0.0, 0.0))
    g2.integrate_scan(pose, np.zeros(50), np.full(50, 5.0), np.zeros(50, dtype=bool))
    np.testing.assert_array_equal(g2.logodds, expected)
    # The same beams as two scans update twice.
    g3 = grid((10, 10), 1.0, (0.0, 0.0))
    for a in (0.0, 0.01):
        g3.integrate_scan(pose, np.array([a]), np.array([5.0]), np.array([False]))
    np.testing.assert_array_equal(g3.logodds, 2 * expected)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_occupied_takes_precedence_over_free(order: tuple[int, int]) -> None:
    g = grid((10, 10), 1.0, (0.0, 0.0))
    angles = np.array([0.0, 0.001])[list(order)]
    ranges = np.array([3.2, 6.0])[list(order)]  # beam 0 ends in cell (0, 3); beam 1 passes it
    hits = np.array([True, False])[list(order)]
    g.integrate_scan(gtsam.Pose2(0.5, 0.5, 0.0), angles, ranges, hits)
    expected = np.zeros((10, 10), dtype=np.float32)
    expected[0, 0:7] = L_FREE
    expected[0, 3] = L_OCC
    np.testing.assert_array_equal(g.logodds, expected)


def test_hit_marks_the_endpoint_cell_and_frees_the_rest() -> None:
    g = grid((6, 6), 0.5, (-1.0, -1.0))
    # From (0.1, 0.1) facing +y; the beam's relative angle 0 points along the heading.
    pose = gtsam.Pose2(0.1, 0.1, math.pi / 2)
    g.integrate_scan(pose, np.array([0.0]), np.array([1.6]), np.array([True]))
    # Straight up along x = 0.1 (column 2) from y = 0.1 (row 2) to y = 1.7 (row 5).
    expected = np.zeros((6, 6), dtype=np.float32)
    expected[2:5, 2] = L_FREE
    expected[5, 2] = L_OCC
    np.testing.assert_array_equal(g.logodds, expected)


def test_clamping_after_many_scans() -> None:
    for l_min, l_max in ((-4.0, 4.0), (-2.0, 3.0)):
        g = grid((10, 10), 1.0, (0.0, 0.0), l_min=l_min, l_max=l_max)
        pose = gtsam.Pose2(0.5, 0.5, 0.0)
        for _ in range(40):
            g.integrate_scan(pose, np.array([0.0]), np.array([4.2]), np.array([True]))
        assert g.logodds[0, 4] == np.float32(l_max)
        np.testing.assert_array_equal(g.logodds[0, 0:4], np.float32(l_min))
        # A clamped obstacle can still be cleared by enough free observations.
        for _ in range(40):
            g.integrate_scan(pose, np.array([0.0]), np.array([7.2]), np.array([False]))
        np.testing.assert_array_equal(g.logodds[0, 0:8], np.float32(l_min))
        assert (g.logodds >= np.float32(l_min)).all() and (g.logodds <= np.float32(l_max)).all()


def test_scan_leaving_the_grid_touches_only_in_grid_cells() -> None:
    g = grid((8, 8), 1.0, (0.0, 0.0))
    n = 720
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False) + 1e-4
    ranges = np.full(n, 100.0)
    hits = np.ones(n, dtype=bool)  # every endpoint far outside the grid
    g.integrate_scan(gtsam.Pose2(0.3, 7.7, 0.0), angles, ranges, hits)
    assert (g.tristate() != OCCUPIED).all()  # no endpoint is inside: nothing occupied
    assert (g.free_mask()).all()  # every cell lies on some beam from inside the grid
    # A sensor outside the grid, looking across it and away from it.
    g2 = grid((8, 8), 1.0, (0.0, 0.0))
    g2.integrate_scan(
        gtsam.Pose2(-3.5, 4.5, 0.0),
        np.array([0.0, math.pi, math.pi / 2]),
        np.array([20.0, 20.0, 20.0]),
        np.array([True, True, True]),
    )
    expected = np.zeros((8, 8), dtype=np.float32)
    expected[4, :] = L_FREE
    np.testing.assert_array_equal(g2.logodds, expected)
    # Entirely outside, never crossing: nothing changes (and nothing wraps round).
    g3 = grid((8, 8), 1.0, (0.0, 0.0))
    g3.integrate_scan(gtsam.Pose2(-50.0, -50.0, 0.0), angles, np.full(n, 10.0), hits)
    assert (g3.logodds == 0).all()


def test_hits_on_cell_boundaries_with_and_without_hit_extension() -> None:
    """Walls at both sides of a 1 x 10 grid, the beams ending exactly on their faces: the
    right wall's face x = 8 is the lower edge of wall cell 8, the left wall's face x = 3 the
    lower edge of free cell 3 (cells are half-open). A hit extension under one cell moves the
    obstacle mark into the left wall and leaves the right one where it is; the cell holding
    the measured end (cell 3) is not freed, since no cell at or past the range ever is."""
    pose = gtsam.Pose2(5.5, 0.5, 0.0)
    angles, ranges, hits = np.array([0.0, math.pi]), np.array([2.5, 2.5]), np.array([True, True])
    plain = grid((1, 10), 1.0, (0.0, 0.0))
    plain.integrate_scan(pose, angles, ranges, hits)
    f, o = L_FREE, L_OCC
    np.testing.assert_array_equal(plain.logodds[0], [0, 0, 0, o, f, f, f, f, o, 0])
    ext = grid((1, 10), 1.0, (0.0, 0.0))
    ext.integrate_scan(pose, angles, ranges, hits, hit_extension_m=0.25)
    np.testing.assert_array_equal(ext.logodds[0], [0, 0, o, 0, f, f, f, f, o, 0])
    # An extension of a cell or more is held under half a cell: the right wall's first cell
    # is still the one marked, never the cell behind it.
    big = grid((1, 10), 1.0, (0.0, 0.0))
    big.integrate_scan(pose, angles, ranges, hits, hit_extension_m=1.5)
    np.testing.assert_array_equal(big.logodds[0], [0, 0, o, 0, f, f, f, f, o, 0])


def test_a_beam_of_subnormal_length_from_a_grid_corner_touches_its_own_cell_only() -> None:
    """The start on two grid lines, a beam ~1e-312 cells long: its reciprocal step overflows
    to infinity and 0 * inf must not send the traversal into the cell above."""
    g = grid((2, 1), 0.05, (0.0, 0.0))
    angles = np.array([0.0, math.pi])
    g.integrate_scan(
        gtsam.Pose2(0.0, 0.0, -1.0), angles, np.array([0.0, 2.2e-313]), np.zeros(2, bool)
    )
    np.testing.assert_array_equal(g.logodds[:, 0], [L_FREE, 0.0])


def test_empty_scan_changes_nothing() -> None:
    g = grid((4, 4), 1.0, (0.0, 0.0))
    g.integrate_scan(gtsam.Pose2(), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))
    assert (g.logodds == 0).all()


# ------------------------------------------------------------------------------ reference

# Tolerance of the reference comparison, in cells. The kernel (incremental Amanatides & Woo)
# and the reference (per-cell slab clipping) are both exact in real arithmetic; in floating
# point they disagree only where a beam touches a cell with zero or ~1e-15-cell depth: through
# a cell corner (the traversal must pick one of the two side cells, the clipping sees only a
# point), or ending / starting / running exactly on a grid line (one rounding of the endpoint
# decides the side). Coordinates here are < 200 cells, so round-off is < 1e-12 cells; 1e-9
# leaves a factor 1000 yet is far below any real traversal error (a wrong cell is >> 1e-9 deep).
TOL_CELLS = 1e-9


def slab_touch(
    p0: np.ndarray, p1: np.ndarray, lo_x: np.ndarray, lo_y: np.ndarray, margin: float
) -> np.ndarray:
    """Whether the segment p0 -> p1 (cell units) meets each closed cell square
    ``[lo - margin, lo + 1 + margin]`` (per axis); vectorised over the cells."""
    t_lo = np.zeros(lo_x.shape)
    t_hi = np.ones(lo_x.shape)
    for axis, lo in ((0, lo_x), (1, lo_y)):
        a, b = lo - margin, lo + 1.0 + margin
        d = p1[axis] - p0[axis]
        if d == 0.0:
            inside = (a <= p0[axis]) & (p0[axis] <= b)
            t_hi = np.where(inside, t_hi, -1.0)
        else:
            with np.errstate(over="ignore"):  # a near-zero d: infinite slab parameters are right
                ta, tb = (a - p0[axis]) / d, (b - p0[axis]) / d
            t_lo = np.maximum(t_lo, np.minimum(ta, tb))
            t_hi = np.minimum(t_hi, np.maximum(ta, tb))
    return t_lo <= t_hi


def reference_sets(
    frame: GridFrame,
    pose: tuple[float, float, float],
    angles: np.ndarray,
    ranges: np.ndarray,
    hits: np.ndarray,
) -> dict[str, np.ndarray]:
    """Exact cell sets of a scan by clipping each beam segment against every cell square.

    ``deep``: cells some beam enters by more than TOL_CELLS; ``near``: cells some beam comes
    within TOL_CELLS of; ``end_deep`` / ``end_near``: the same for hit endpoints (points).
    """
    rows, cols = frame.shape
    res = frame.resolution
    ox, oy = frame.origin
    lo_x, lo_y = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    out = {k: np.zeros(frame.shape, dtype=bool) for k in ("deep", "near", "end_deep", "end_near")}
    x, y, th = pose
    for a, r, h in zip(th + angles, ranges, hits, strict=True):
        ex, ey = x + r * math.cos(a), y + r * math.sin(a)  # metric endpoint
        p0 = np.array([(x - ox) / res, (y - oy) / res])
        p1 = np.array([(ex - ox) / res, (ey - oy) / res])
        out["deep"] |= slab_touch(p0, p1, lo_x, lo_y, -TOL_CELLS)
        out["near"] |= slab_touch(p0, p1, lo_x, lo_y, TOL_CELLS)
        if h:
            out["end_deep"] |= slab_touch(p1, p1, lo_x, lo_y, -TOL_CELLS)
            out["end_near"] |= slab_touch(p1, p1, lo_x, lo_y, TOL_CELLS)
    return out


def check_against_reference(
    g: OccupancyGrid,
    pose: tuple[float, float, float],
    angles: np.ndarray,
    ranges: np.ndarray,
    hits: np.ndarray,
) -> None:
    ref = reference_sets(g.frame, pose, angles, ranges, hits)
    lf, lo = np.float32(g.config.l_free), np.float32(g.config.l_occ)
    touched = g.logodds != 0.0
    freed = g.logodds == lf
    occupied = g.logodds == lo
    assert np.all(freed | occupied | ~touched), "a cell was updated twice or by a wrong amount"
    # Touched cells: every cell a beam really enters, and only cells a beam comes near.
    assert not (ref["deep"] & ~touched).any(), "a cell on a beam was missed"
    assert not (touched & ~ref["near"]).any(), "a cell off every beam was touched"
    # Occupied: the hit endpoints' cells (exactly, except on a grid line).
    assert not (ref["end_deep"] & ~occupied).any()
    assert not (occupied & ~ref["end_near"]).any()
    # Freed: the cells on beams that are no hit endpoint's cell.
    assert not ((ref["deep"] & ~ref["end_near"]) & ~freed).any(), "a free cell was missed"
    assert not (freed & ~(ref["near"] & ~ref["end_deep"])).any(), "a wrong cell was freed"


@pytest.mark.parametrize("seed", range(5))
def test_integrate_matches_reference_random_scans(seed: int) -> None:
    rng = np.random.default_rng(seed)
    frame = GridFrame(0.1, (-1.3, 0.7), (37, 45))
    g = OccupancyGrid.empty(frame, BEAMS)
    pose = (float(rng.uniform(-2.0, 4.0)), float(rng.uniform(0.0, 5.0)), float(rng.uniform(-3, 3)))
    n = 90
    angles = np.sort(rng.uniform(-math.pi, math.pi, n))
    ranges = rng.uniform(0.0, 4.0, n)
    hits = rng.random(n) < 0.6
    g.integrate_scan(gtsam.Pose2(*pose), angles, ranges, hits)
    check_against_reference(g, (pose[0], pose[1], gtsam.Pose2(*pose).theta()), angles, ranges, hits)


@pytest.mark.parametrize("seed", range(4))
def test_unclamped_sum_adds_and_takes_away_what_integrate_scan_adds(seed: int) -> None:
    """accumulate_scan: the same increments as integrate_scan, unclamped, in a box it reports;
    taking a scan away at its pose leaves what the others put there."""
    rng = np.random.default_rng(seed)
    frame = GridFrame(0.1, (-1.3, 0.7), (37, 45))
    total = np.zeros(frame.shape)
    scans = []
    for _ in range(3):
        pose = gtsam.Pose2(
            float(rng.uniform(-1.0, 3.0)), float(rng.uniform(1.0, 4.0)), float(rng.uniform(-3, 3))
        )
        n = 90
        angles = np.sort(rng.uniform(-math.pi, math.pi, n))
        ranges = rng.uniform(0.0, 3.0, n)
        hits = rng.random(n) < 0.6
        scans.append((pose, angles, ranges, hits))
    for pose, angles, ranges, hits in scans:
        one = OccupancyGrid.empty(frame)
        one.integrate_scan(pose, angles, ranges, hits, 0.05)
        before = total.copy()
        r0, r1, c0, c1 = accumulate_scan(total, frame, pose, angles, ranges, hits, CFG, 0.05)
        np.testing.assert_allclose(total - before, one.logodds, atol=1e-6)
        outside = np.ones(frame.shape, dtype=bool)
        outside[r0:r1, c0:c1] = False
        assert not one.logodds[outside].any()
    pose, angles, ranges, hits = scans[1]
    accumulate_scan(total, frame, pose, angles, ranges, hits, CFG, 0.05, sign=-1.0)
    rest = np.zeros(frame.shape)
    for pose, angles, ranges, hits in (scans[0], scans[2]):
        accumulate_scan(rest, frame, pose, angles, ranges, hits, CFG, 0.05)
    np.testing.assert_allclose(total, rest, atol=1e-12)
    # Unclamped: ten scans from one pose sum past the clamp.
    many = np.zeros(frame.shape)
    for _ in range(20):
        accumulate_scan(many, frame, pose, angles, ranges, hits, CFG, 0.05)
    assert many.min() < CFG.l_min and many.max() > CFG.l_max


@pytest.mark.parametrize("seed", range(6))
def test_integrate_scan_changes_nothing_outside_the_box_it_returns(seed: int) -> None:
    """The box integrate_scan returns (scan_box) holds every cell it changed, for scans from
    inside the grid, from beyond its edge and from far away (an empty box)."""
    rng = np.random.default_rng(seed)
    frame = GridFrame(0.1, (-1.3, 0.7), (37, 45))
    for centre in [(1.0, 2.5), (-2.5, 0.0), (40.0, -30.0)]:
        grid = OccupancyGrid.empty(frame)
        grid.logodds[:] = rng.choice([0.0, CFG.l_free, CFG.l_occ], size=frame.shape)
        before = grid.logodds.copy()
        pose = gtsam.Pose2(*(np.array(centre) + rng.uniform(-1, 1, 2)), rng.uniform(-3, 3))
        n = 90
        angles = np.sort(rng.uniform(-math.pi, math.pi, n))
        ranges = rng.uniform(0.0, 3.0, n)
        hits = rng.random(n) < 0.6
        r0, r1, c0, c1 = grid.integrate_scan(pose, angles, ranges, hits, 0.05)
        outside = np.ones(frame.shape, dtype=bool)
        outside[r0:r1, c0:c1] = False
        assert np.array_equal(grid.logodds[outside], before[outside])
        if centre[0] > 30:
            assert r0 == r1 or c0 == c1
        else:
            assert (grid.logodds != before).any()


special_angles = st.sampled_from(
    [0.0, math.pi / 2, -math.pi / 2, math.pi, math.pi / 4, -3 * math.pi / 4]
)


@st.composite
def scans(
    draw: st.DrawFn,
) -> tuple[GridFrame, tuple[float, float, float], np.ndarray, np.ndarray, np.ndarray]:
    res = draw(st.one_of(st.sampled_from([0.05, 0.1, 0.25, 1.0]), st.floats(0.02, 2.0)))
    rows, cols = draw(st.integers(1, 30)), draw(st.integers(1, 30))
    origin = (draw(st.floats(-5.0, 5.0)), draw(st.floats(-5.0, 5.0)))

    def coord(o: float, n: int) -> float:
        on_line = st.builds(lambda k: o + k * res, st.integers(-3, n + 3))  # exactly on a grid line
        return draw(st.one_of(st.floats(o - 3 * res, o + (n + 3) * res), on_line))

    x, y = coord(origin[0], cols), coord(origin[1], rows)
    theta = draw(st.one_of(special_angles, st.floats(-math.pi, math.pi)))
    n = draw(st.integers(1, 12))
    angles = np.array(
        draw(
            st.lists(
                st.one_of(special_angles, st.floats(-math.pi, math.pi)), min_size=n, max_size=n
            )
        )
    )
    max_r = 1.5 * max(rows, cols) * res
    ranges = np.array(
        draw(
            st.lists(
                st.one_of(st.floats(0.0, max_r), st.builds(lambda k: k * res, st.integers(0, 40))),
                min_size=n,
                max_size=n,
            )
        )
    )
    hits = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    return GridFrame(res, origin, (rows, cols)), (x, y, theta), angles, ranges, hits


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scans())
def test_integrate_matches_reference_hypothesis(
    scan: tuple[GridFrame, tuple[float, float, float], np.ndarray, np.ndarray, np.ndarray],
) -> None:
    frame, (x, y, theta), angles, ranges, hits = scan
    g = OccupancyGrid.empty(frame, BEAMS)
    pose = gtsam.Pose2(x, y, theta)
    g.integrate_scan(pose, angles, ranges, hits)
    check_against_reference(g, (pose.x(), pose.y(), pose.theta()), angles, ranges, hits)


# ------------------------------------------------------------------------ between beams


def _fan(res: float, fill_m: float, ranges: np.ndarray, hits: np.ndarray) -> OccupancyGrid:
    """A 360-beam scan from the centre of a 14 x 14 m grid of ``res`` metres."""
    n = round(14.0 / res)
    g = OccupancyGrid.empty(GridFrame(res, (-7.0, -7.0), (n, n)), GridConfig(beam_fill_m=fill_m))
    angles = np.linspace(-math.pi, math.pi, len(ranges), endpoint=False)
    g.integrate_scan(gtsam.Pose2(0.013, -0.021, 0.3), angles, ranges, hits, 0.05)
    return g


def _centre_distances(g: OccupancyGrid) -> np.ndarray:
    rows, cols = np.indices(g.shape)
    xy = g.frame.cell_to_xy(np.stack([rows.ravel(), cols.ravel()], 1))
    return np.hypot(xy[:, 0] - 0.013, xy[:, 1] + 0.021).reshape(g.shape)


@pytest.mark.parametrize("res", [0.025, 0.05, 0.1])
def test_the_space_between_adjacent_beams_is_mapped_up_to_their_returns(res: float) -> None:
    # 360 beams of 6 m without a return: on a fine grid the beams alone leave cells between
    # them unknown (beyond 2.9 m at 5 cm); filled between, every cell within 6 m is free, up
    # to the edge of what the beams reach (no teeth between their ends).
    ranges, hits = np.full(360, 6.0), np.zeros(360, bool)
    d = _centre_distances(_fan(res, 0.15, ranges, hits))
    beams = _fan(res, 0.0, ranges, hits)
    filled = _fan(res, 0.15, ranges, hits)
    inside = d < 6.0
    assert (filled.free_mask() | ~inside).all()
    if res < 0.1:
        assert (~beams.free_mask() & inside).sum() > 100
    # Nothing farther than the beams' ends, and every cell the beams map, mapped the same.
    assert not filled.known_mask()[d > 6.0 + res].any()
    assert (filled.free_mask() | ~beams.free_mask()).all()


def test_filling_between_beams_frees_no_cell_at_or_past_a_return() -> None:
    # A wall 4 m away seen at a slant, and beams alternating long and short: the cells of
    # the returns stay occupied, none behind them is freed, and between two beams the fill
    # stops at the nearer return.
    rng = np.random.default_rng(3)
    ranges = np.where(np.arange(360) % 2 == 0, 4.0, rng.uniform(1.0, 3.9, 360))
    hits = np.ones(360, bool)
    beams = _fan(0.05, 0.0, ranges, hits)
    filled = _fan(0.05, 0.15, ranges, hits)
    np.testing.assert_array_equal(filled.occupied_mask(), beams.occupied_mask())
    d = _centre_distances(filled)
    extra = filled.free_mask() & ~beams.free_mask()
    assert extra.any()
    # Each extra free cell lies between two adjacent beams, nearer than the nearer return.
    rows, cols = np.nonzero(extra)
    xy = filled.frame.cell_to_xy(np.stack([rows, cols], 1))
    bearing = np.arctan2(xy[:, 1] + 0.021, xy[:, 0] - 0.013) - 0.3
    step = 2 * math.pi / 360
    i = np.floor((bearing + math.pi) / step).astype(int) % 360
    nearer = np.minimum(ranges[i], ranges[(i + 1) % 360])
    assert (d[rows, cols] <= nearer + 0.05 * math.sqrt(0.5) + 1e-9).all()


def test_beams_further_apart_than_the_fill_width_are_filled_only_where_close() -> None:
    # 36 beams, 10 degrees apart: their arc reaches 0.15 m at 0.86 m, and no farther is
    # anything filled between them.
    ranges, hits = np.full(36, 5.0), np.zeros(36, bool)
    beams = _fan(0.05, 0.0, ranges, hits)
    filled = _fan(0.05, 0.15, ranges, hits)
    d = _centre_distances(filled)
    extra = filled.free_mask() & ~beams.free_mask()
    assert extra.any()
    assert d[extra].max() <= 0.15 / math.radians(10.0) + 0.05


def test_accumulate_fills_between_beams_as_integrate_does() -> None:
    ranges, hits = np.full(360, 5.0), np.zeros(360, bool)
    g = _fan(0.05, 0.15, ranges, hits)
    total = np.zeros(g.shape)
    angles = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    cfg = GridConfig(beam_fill_m=0.15)
    accumulate_scan(
        total, g.frame, gtsam.Pose2(0.013, -0.021, 0.3), angles, ranges, hits, cfg, 0.05
    )
    np.testing.assert_allclose(total, g.logodds, atol=1e-6)


# ------------------------------------------------------------------------------ views


def test_probability_view() -> None:
    lo = np.array([[0.0, math.log(3.0), -math.log(3.0)], [4.0, -4.0, 9.0]], dtype=np.float32)
    g = OccupancyGrid(lo, GridFrame(1.0, (0.0, 0.0), (2, 3)))
    p = g.probability()
    assert p.dtype == np.float32 and p.shape == (2, 3)
    np.testing.assert_allclose(
        p, [[0.5, 0.75, 0.25], [expit(4.0), expit(-4.0), expit(9.0)]], rtol=1e-6
    )


def test_tristate_and_masks() -> None:
    lo = np.array([[-0.5, -0.15, 0.0, 0.15, 0.5, -4.0]], dtype=np.float32)
    g = OccupancyGrid(lo, GridFrame(1.0, (0.0, 0.0), (1, 6)))
    tri = g.tristate()
    assert tri.dtype == np.int8
    np.testing.assert_array_equal(tri, [[FREE, UNKNOWN, UNKNOWN, UNKNOWN, OCCUPIED, FREE]])
    np.testing.assert_array_equal(g.free_mask(), tri == FREE)
    np.testing.assert_array_equal(g.occupied_mask(), tri == OCCUPIED)
    np.testing.assert_array_equal(g.known_mask(), tri != UNKNOWN)
    wide = OccupancyGrid(lo, g.frame, GridConfig(known_threshold=1.0))
    np.testing.assert_array_equal(wide.tristate(), [[UNKNOWN] * 5 + [FREE]])
    assert (UNKNOWN, FREE, OCCUPIED) == (-1, 0, 1)


def binary_entropy_bits(logodds: np.ndarray) -> np.ndarray:
    """Eq. 1 in float64, written independently: H(p) = -p log2 p - (1-p) log2 (1-p)."""
    p = expit(logodds.astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    return np.where((p == 0) | (p == 1), 0.0, h)


def test_entropy_view() -> None:
    lo = np.linspace(-12.0, 12.0, 241, dtype=np.float32).reshape(1, -1)
    g = OccupancyGrid(lo, GridFrame(1.0, (0.0, 0.0), lo.shape))
    h = g.entropy()
    assert h.dtype == np.float32 and h.shape == lo.shape
    np.testing.assert_allclose(h, binary_entropy_bits(lo), atol=2e-5)
    np.testing.assert_array_equal(h, entropy_of_logodds(lo))
    # 1 bit at unknown, symmetric in the log-odds, decreasing away from 0, within [0, 1].
    assert h[0, 120] == 1.0
    np.testing.assert_allclose(h[0], h[0, ::-1], atol=1e-6)
    assert np.all(np.diff(h[0, 120:]) < 0) and np.all(np.diff(h[0, :121]) > 0)
    assert h.min() >= 0.0 and h.max() <= 1.0
    # Default clamps (+-4) leave 0.1287 bits; a clamp at +-30 is ~0 (and no NaN).
    np.testing.assert_allclose(
        entropy_of_logodds(np.array([4.0, -4.0], dtype=np.float32)), 0.12998, atol=1e-5
    )
    clamped = entropy_of_logodds(np.array([30.0, -30.0, 88.0], dtype=np.float32))
    assert np.all(np.isfinite(clamped)) and np.all(clamped < 1e-6)


def test_entropy_of_a_scanned_grid() -> None:
    g = grid((10, 10), 1.0, (0.0, 0.0), l_min=-30.0, l_max=30.0)
    pose = gtsam.Pose2(0.5, 0.5, 0.0)
    for _ in range(100):
        g.integrate_scan(pose, np.array([0.0]), np.array([4.5]), np.array([True]))
    h = g.entropy()
    assert np.all(h[0, :6] < 1e-6)  # clamped free (0..4) and occupied (5): no uncertainty
    assert np.all(h[1:, :] == 1.0) and np.all(h[0, 6:] == 1.0)  # never observed


def test_grid_constructor_checks_shape_and_copies() -> None:
    frame = GridFrame(1.0, (0.0, 0.0), (2, 3))
    with pytest.raises(ValueError, match="does not match"):
        OccupancyGrid(np.zeros((3, 2)), frame)
    g = OccupancyGrid(np.zeros((2, 3), dtype=np.float64), frame)
    assert g.logodds.dtype == np.float32 and g.logodds.flags.c_contiguous
    c = g.copy()
    c.logodds[0, 0] = 1.0
    assert g.logodds[0, 0] == 0.0 and c.frame == g.frame and c.config is g.config
    assert g.resolution == 1.0 and g.shape == (2, 3)


def test_finite_points_keeps_the_finite_rows_in_order() -> None:
    xy = np.array([[1.0, 2.0], [np.nan, 0.0], [3.0, np.inf], [4.0, 5.0], [-np.inf, np.nan]])
    out = finite_points(xy)
    assert out.dtype == np.float64 and out.flags.c_contiguous
    assert np.array_equal(out, [[1.0, 2.0], [4.0, 5.0]])
    clean = np.ascontiguousarray(xy[[0, 3]])
    assert np.shares_memory(finite_points(clean), clean)  # nothing to drop: no copy
    assert finite_points(np.zeros(0)).shape == (0, 2)
    # A strided, integer or flat input comes back as contiguous float64 rows.
    wide = np.arange(12, dtype=np.int64).reshape(2, 6)[:, ::3]
    assert np.array_equal(finite_points(wide), [[0.0, 3.0], [6.0, 9.0]])
    assert finite_points(wide).flags.c_contiguous
    assert np.array_equal(finite_points([1, 2, 3, 4]), [[1.0, 2.0], [3.0, 4.0]])
