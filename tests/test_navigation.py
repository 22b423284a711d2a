"""Tests of explore_slam.navigation: references, invariants over exact paths, known answers."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from explore_slam.config import NavigationConfig
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, GridFrame, OccupancyGrid
from explore_slam.navigation import (
    START_SNAP_M,
    Path,
    clear_of,
    distance_field,
    extract_path,
    free_distance,
    hop_reach_cells,
    nearest_reachable,
    plan,
    plan_many,
    reachable_goal,
    reachable_near,
    segment_clear,
    simplify,
    traversable_mask,
)

SQ2 = math.sqrt(2.0)


# --------------------------------------------------------------------------- helpers


def reference_field(trav: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """scipy csgraph Dijkstra on the same 8-connected graph (no corner cutting), in cells."""
    rows, cols = trav.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    src: list[np.ndarray] = []
    dst: list[np.ndarray] = []
    w: list[np.ndarray] = []

    def add(a: np.ndarray, b: np.ndarray, ok: np.ndarray, cost: float) -> None:
        src.append(a[ok])
        dst.append(b[ok])
        w.append(np.full(int(ok.sum()), cost))

    t = trav
    add(idx[:, :-1], idx[:, 1:], t[:, :-1] & t[:, 1:], 1.0)
    add(idx[:-1, :], idx[1:, :], t[:-1, :] & t[1:, :], 1.0)
    # down-right: (r, c) -> (r+1, c+1) needs (r+1, c) and (r, c+1)
    add(idx[:-1, :-1], idx[1:, 1:], t[:-1, :-1] & t[1:, 1:] & t[1:, :-1] & t[:-1, 1:], SQ2)
    # down-left: (r, c) -> (r+1, c-1) needs (r+1, c) and (r, c-1)
    add(idx[:-1, 1:], idx[1:, :-1], t[:-1, 1:] & t[1:, :-1] & t[1:, 1:] & t[:-1, :-1], SQ2)
    g = coo_matrix(
        (np.concatenate(w), (np.concatenate(src), np.concatenate(dst))),
        shape=(rows * cols, rows * cols),
    ).tocsr()
    d = dijkstra(g, directed=False, indices=idx[start])
    out = np.asarray(d, dtype=float).reshape(rows, cols)
    if not trav[start]:
        out[:] = np.inf
    return out


def assert_same_field(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
    fin = np.isfinite(a)
    np.testing.assert_allclose(a[fin], b[fin], rtol=1e-12, atol=1e-12)


def segment_cells_shapely(a: tuple[int, int], b: tuple[int, int], shape: tuple[int, int]):
    """Cells ``(row, col)`` whose closed square touches the segment between cell centres."""
    line = shapely.LineString([(a[1] + 0.5, a[0] + 0.5), (b[1] + 0.5, b[0] + 0.5)])
    r0, r1 = min(a[0], b[0]) - 1, max(a[0], b[0]) + 1
    c0, c1 = min(a[1], b[1]) - 1, max(a[1], b[1]) + 1
    rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
    rr, cc = rr.ravel(), cc.ravel()
    boxes = shapely.box(cc, rr, cc + 1, rr + 1)
    hit = shapely.intersects(boxes, line)
    return list(zip(rr[hit].tolist(), cc[hit].tolist(), strict=True))


def segment_clear_ref(trav: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    rows, cols = trav.shape
    for r, c in segment_cells_shapely(a, b, trav.shape):
        if not (0 <= r < rows and 0 <= c < cols) or not trav[r, c]:
            return False
    return True


def random_tristate(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    tri = np.full(shape, FREE, dtype=np.int8)
    for value, count in ((OCCUPIED, 8), (UNKNOWN, 3)):
        for _ in range(count):
            r, c = rng.integers(0, rows), rng.integers(0, cols)
            h, w = rng.integers(1, max(2, rows // 4)), rng.integers(1, max(2, cols // 4))
            tri[r : r + h, c : c + w] = value
    tri[rng.random(shape) < 0.02] = OCCUPIED
    return tri


def grid_of(tri: np.ndarray, resolution: float, origin=(-1.3, 2.7)) -> OccupancyGrid:
    logodds = np.where(tri == OCCUPIED, 2.0, np.where(tri == FREE, -2.0, 0.0)).astype(np.float32)
    grid = OccupancyGrid(logodds, GridFrame(resolution, origin, tri.shape))
    assert np.array_equal(grid.tristate(), tri)
    return grid


def centre(grid: OccupancyGrid, rc) -> tuple[float, float]:
    xy = grid.frame.cell_to_xy(np.asarray(rc))[0]
    return float(xy[0]), float(xy[1])


def check_path(path: Path, trav: np.ndarray, grid: OccupancyGrid, start, goal, field) -> None:
    """The invariants every returned path obeys (start on a traversable cell)."""
    cells = path.cells
    assert cells.ndim == 2 and cells.shape[1] == 2
    assert tuple(cells[0]) == tuple(start)
    assert tuple(cells[-1]) == tuple(goal) == path.goal_rc
    assert trav[cells[:, 0], cells[:, 1]].all()
    steps = np.diff(cells, axis=0)
    if len(steps):
        assert (np.abs(steps).max(axis=1) == 1).all()
    length = 0.0
    for (r, c), (dr, dc) in zip(cells[:-1], steps, strict=True):
        if dr != 0 and dc != 0:  # no corner cutting
            assert trav[r + dr, c] and trav[r, c + dc]
            length += SQ2
        else:
            length += 1.0
    assert length == pytest.approx(field[tuple(goal)], rel=1e-12, abs=1e-12)
    assert path.length_m == pytest.approx(length * grid.resolution, rel=1e-12, abs=1e-12)
    # waypoints: cell centres of a subsequence of cells, each segment on traversable cells
    wp_rc = grid.frame.xy_to_cell(path.waypoints_xy)
    np.testing.assert_allclose(grid.frame.cell_to_xy(wp_rc), path.waypoints_xy)
    assert tuple(wp_rc[0]) == tuple(start) and tuple(wp_rc[-1]) == tuple(goal)
    pos = [int(np.flatnonzero((cells == w).all(axis=1))[0]) for w in wp_rc]
    assert pos == sorted(pos)
    for a, b in itertools.pairwise(wp_rc):
        assert segment_clear_ref(trav, tuple(a), tuple(b))


# --------------------------------------------------------------------------- distance field


@pytest.mark.parametrize("seed", range(12))
def test_distance_field_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(5, 40)), int(rng.integers(5, 40)))
    trav = rng.random(shape) >= rng.choice([0.0, 0.2, 0.35, 0.45])
    start = (int(rng.integers(shape[0])), int(rng.integers(shape[1])))
    trav[start] = True
    assert_same_field(distance_field(trav, start), reference_field(trav, start))


def test_distance_field_open_grid_is_octile() -> None:
    trav = np.ones((30, 50), dtype=bool)
    d = distance_field(trav, (7, 11))
    rr, cc = np.mgrid[0:30, 0:50]
    dr, dc = np.abs(rr - 7), np.abs(cc - 11)
    np.testing.assert_allclose(d, np.maximum(dr, dc) + (SQ2 - 1) * np.minimum(dr, dc), rtol=1e-12)


def test_distance_field_no_corner_cutting() -> None:
    trav = np.ones((2, 2), dtype=bool)
    assert distance_field(trav, (0, 0))[1, 1] == pytest.approx(SQ2)
    trav[0, 1] = False  # one blocked side cell closes the diagonal: around the corner
    assert distance_field(trav, (0, 0))[1, 1] == pytest.approx(2.0)
    trav[1, 0] = False  # both blocked: unreachable
    assert np.isinf(distance_field(trav, (0, 0))[1, 1])


@pytest.mark.parametrize("seed", range(4))
def test_distance_field_max_cost(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    trav = rng.random((30, 30)) >= 0.25
    trav[15, 15] = True
    ref = reference_field(trav, (15, 15))
    for max_cost in (0.0, 1.0, 3.5, 7.9):
        d = distance_field(trav, (15, 15), max_cost_cells=max_cost)
        assert_same_field(d, np.where(ref <= max_cost, ref, np.inf))


@pytest.mark.parametrize("seed", range(6))
def test_distance_field_snaps_blocked_start(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    trav = rng.random((25, 25)) >= 0.3
    trav[8:15, 8:15] = False
    start = (int(rng.integers(8, 15)), int(rng.integers(8, 15)))
    # brute force: nearest traversable cell centre (first in row-major order on ties)
    rr, cc = np.nonzero(trav)
    d2 = (rr - start[0]) ** 2 + (cc - start[1]) ** 2
    i = int(np.argmin(d2))
    snapped, hop = (int(rr[i]), int(cc[i])), math.sqrt(d2[i])
    d = distance_field(trav, start, snap_radius_cells=10.0)
    assert np.isinf(d[start])
    assert d[snapped] == pytest.approx(hop)
    assert_same_field(d, reference_field(trav, snapped) + hop)
    # nothing traversable within the snap radius: all inf
    assert np.isinf(distance_field(trav, start, snap_radius_cells=hop - 0.01)).all()


def _jamb() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A wall along row 10 (columns 0 to 14) that ends at cell (10, 14), a robot 2 cells
    above its end (0.15 m off it at 0.1 m cells: too near for any mask), and two cells a
    mask passes: A = (8, 17), 5 cells off past the wall's end, and B = (18, 14), 6 cells
    off straight up, away from the wall."""
    occupied = np.zeros((30, 30), dtype=bool)
    occupied[10, :15] = True
    trav = np.zeros_like(occupied)
    trav[8, 17] = trav[18, 14] = True
    return trav, occupied, (12, 14)


def test_the_hop_off_a_blocked_start_does_not_graze_a_jamb() -> None:
    trav, occupied, start = _jamb()
    reach = hop_reach_cells(0.2, 0.1)
    assert reach == pytest.approx(2.0 + 1.0 / SQ2)
    # Without the walls: the nearest cell, though the hop to it passes 0.7 cells from the
    # wall's end (the guard, which keeps the disc off it, refuses that at every step).
    d = distance_field(trav, start)
    assert d[8, 17] == pytest.approx(5.0) and np.isinf(d[18, 14])
    # With them: the hop away from the wall, the longer one.
    d = distance_field(trav, start, occupied=occupied, hop_reach_cells=reach)
    assert np.isinf(d[start]) and np.isinf(d[8, 17])
    assert d[18, 14] == pytest.approx(6.0)
    # A hop that grazes only within less than the reach is clear.
    d = distance_field(trav, start, occupied=occupied, hop_reach_cells=0.6)
    assert d[8, 17] == pytest.approx(5.0)
    # Only a grazing hop: taken all the same (the guard may still slide past).
    trav[18, 14] = False
    d = distance_field(trav, start, occupied=occupied, hop_reach_cells=reach)
    assert d[8, 17] == pytest.approx(5.0)


def test_a_hop_along_a_wall_too_near_is_not_clear_and_one_away_is() -> None:
    occupied = np.zeros((20, 40), dtype=bool)
    occupied[5, :] = True
    start = (7, 10)  # 1.5 cells off the wall
    for goal, clear in (((7, 16), False), ((12, 10), True), ((11, 13), True), ((8, 16), False)):
        trav = np.zeros_like(occupied)
        trav[goal] = trav[17, 10] = True  # (17, 10): a clear hop, farther than the others
        d = distance_field(trav, start, occupied=occupied, hop_reach_cells=2.7)
        hop = math.dist(start, goal)
        assert bool(d[goal] == pytest.approx(hop)) is clear, goal


@pytest.mark.parametrize("seed", range(8))
def test_a_clear_hop_comes_no_nearer_to_a_wall_within_reach(seed: int) -> None:
    # Seeded random walls and masks: a clear hop taken is the nearest clear one, and sampled
    # densely it comes no nearer than the reach to an occupied cell it approaches; every
    # nearer candidate is not clear (checked the same way).
    rng = np.random.default_rng(300 + seed)
    occupied = rng.random((30, 30)) < 0.02
    trav = (rng.random((30, 30)) < 0.3) & ~occupied
    start = (15, 15)
    trav[start] = False
    occupied[14:17, 13] = True  # a wall beside the start: the nearest hops approach it
    reach = 2.7
    occ = np.argwhere(occupied).astype(float)

    def clear(cell: tuple[int, int]) -> bool:
        t = np.linspace(0.0, 1.0, 2001)[:, None]
        line = np.asarray(start, float) + t * (np.asarray(cell, float) - start)
        d = np.linalg.norm(line[:, None, :] - occ[None, :, :], axis=2) - 0.5
        return bool(np.all((d.min(axis=0) >= reach - 1e-6) | (d.min(axis=0) >= d[0] - 1e-6)))

    d = distance_field(trav, start, snap_radius_cells=8.0, occupied=occupied, hop_reach_cells=reach)
    cand = sorted(
        (math.dist(start, (int(r), int(c))), int(r), int(c))
        for r, c in np.argwhere(trav)
        if math.dist(start, (int(r), int(c))) <= 8.0
    )
    first_clear = next(((h, r, c) for h, r, c in cand if clear((r, c))), None)
    assert first_clear is not None and first_clear != cand[0]  # (so the rule is tested)
    h, r, c = first_clear
    assert d[r, c] == pytest.approx(h)
    for h2, r2, c2 in cand:
        if h2 < h - 1e-9:
            assert not np.isclose(d[r2, c2], h2)  # not snapped to: not clear, or farther


def test_distance_field_start_outside_grid() -> None:
    trav = np.ones((10, 10), dtype=bool)
    d = distance_field(trav, (-2, 3), snap_radius_cells=5.0)
    assert d[0, 3] == pytest.approx(2.0)
    assert np.isinf(distance_field(trav, (-20, 3), snap_radius_cells=5.0)).all()


# --------------------------------------------------------------------------- traversable mask


def brute_force_mask(
    tri: np.ndarray, res: float, radius: float, cfg: NavigationConfig
) -> np.ndarray:
    rows, cols = tri.shape
    occ = np.argwhere(tri == OCCUPIED)
    unk = np.argwhere(tri == UNKNOWN)
    out = np.zeros(tri.shape, dtype=bool)
    for r, c in np.argwhere(tri == FREE):
        d_occ = np.sqrt(((occ - (r, c)) ** 2).sum(axis=1)).min() if len(occ) else np.inf
        d_unk = np.sqrt(((unk - (r, c)) ** 2).sum(axis=1)).min() if len(unk) else np.inf
        d_out = min(r + 1, rows - r, c + 1, cols - c)  # nearest cell outside the grid
        d_unk = min(d_unk, d_out)
        # metres from the centre to the cell, conservative by half a cell
        ok_occ = (d_occ - 0.5) * res >= radius + cfg.clearance_margin_m - 1e-9
        ok_unk = (d_unk - 0.5) * res >= cfg.unknown_clearance_m - 1e-9
        out[r, c] = ok_occ and ok_unk
    return out


@pytest.mark.parametrize("seed", range(8))
def test_traversable_mask_brute_force(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    tri = random_tristate(rng, (int(rng.integers(8, 30)), int(rng.integers(8, 30))))
    res = float(rng.choice([0.05, 0.1, 0.25]))
    radius = float(rng.choice([0.05, 0.1, 0.2, 0.3]))
    cfg = NavigationConfig(
        clearance_margin_m=float(rng.choice([0.0, 0.05, 0.1])),
        unknown_clearance_m=float(rng.choice([0.0, 0.1, 0.2, 0.35])),
    )
    got = traversable_mask(tri, res, radius, cfg)
    assert got.dtype == bool and got.shape == tri.shape
    np.testing.assert_array_equal(got, brute_force_mask(tri, res, radius, cfg))


@pytest.mark.parametrize("need", [0.5, 1.0, 1.5, 2.9, 3.0, math.sqrt(37), 6.07, 10.2, 11.0, 14.5])
def test_clear_of_brute_force(need: float) -> None:
    # Small discs are dilated, large ones (past 10 cells) go through the distance transform:
    # the same exact test k >= ceil(need^2) on integer squared distances either way.
    rng = np.random.default_rng(int(need * 100))
    source = (rng.random((31, 47)) > 0.01).astype(np.uint8)
    zeros = np.argwhere(source == 0)
    k_min = math.ceil(need * need - 1e-9)
    rr, cc = np.mgrid[0:31, 0:47]
    k = ((rr[..., None] - zeros[:, 0]) ** 2 + (cc[..., None] - zeros[:, 1]) ** 2).min(axis=2)
    np.testing.assert_array_equal(clear_of(source, need), k >= k_min)


def test_clear_of_counts_a_cell_exactly_at_the_distance_as_clear() -> None:
    # Offsets (1, 6) and (6, 1) lie at sqrt(37): OpenCV's distance for them is an ulp below
    # NumPy's sqrt(37), which a float comparison would count as too near.
    for size in (15, 60):  # dilated; and, with the same need, the transform's path below
        source = np.ones((size, size), dtype=np.uint8)
        source[0, 0] = 0
        got = clear_of(source, math.sqrt(37))
        assert got[1, 6] and got[6, 1] and not got[0, 6] and not got[6, 0]


def test_clear_of_large_disc_tie_goes_through_the_transform() -> None:
    source = np.ones((40, 40), dtype=np.uint8)
    source[0, 0] = 0
    need = math.sqrt(11 * 11 + 6 * 6)  # 157: past the dilation's 10 cells
    got = clear_of(source, need)
    assert got[11, 6] and got[6, 11] and not got[11, 5] and not got[0, 12]


def test_traversable_mask_radius_known_answer() -> None:
    # res 0.1, radius 0.2 + margin 0.05: a cell needs 3 cells between centres to a wall.
    tri = np.full((1, 12), FREE, dtype=np.int8)
    tri[0, 0] = OCCUPIED
    cfg = NavigationConfig(clearance_margin_m=0.05, unknown_clearance_m=0.0)
    m = traversable_mask(tri, 0.1, 0.2, cfg)
    np.testing.assert_array_equal(np.flatnonzero(m), np.arange(3, 12))
    # unknown clearance 0.2 m: 2.5 cells between centres to the outside
    cfg = NavigationConfig(clearance_margin_m=0.05, unknown_clearance_m=0.2)
    tri = np.full((7, 7), FREE, dtype=np.int8)
    m = traversable_mask(tri, 0.1, 0.01, cfg)
    expect = np.zeros((7, 7), dtype=bool)
    expect[2:5, 2:5] = True
    np.testing.assert_array_equal(m, expect)


# --------------------------------------------------------------------------- path pieces


@pytest.mark.parametrize("seed", range(4))
def test_segment_clear_matches_shapely(seed: int) -> None:
    rng = np.random.default_rng(400 + seed)
    trav = rng.random((20, 20)) >= 0.08
    for _ in range(150):
        a = (int(rng.integers(20)), int(rng.integers(20)))
        b = (int(rng.integers(20)), int(rng.integers(20)))
        assert segment_clear(trav, a, b) == segment_clear_ref(trav, a, b), (a, b)


def test_segment_clear_through_vertex_checks_side_cells() -> None:
    trav = np.ones((3, 3), dtype=bool)
    assert segment_clear(trav, (0, 0), (2, 2))
    trav[0, 1] = False  # touched only at the vertex (1, 1) of the diagonal
    assert not segment_clear(trav, (0, 0), (2, 2))
    assert not segment_clear(trav, (0, 0), (5, 5))  # leaves the grid


@pytest.mark.parametrize("seed", range(6))
def test_nearest_reachable_brute_force(seed: int) -> None:
    rng = np.random.default_rng(500 + seed)
    trav = rng.random((30, 30)) >= 0.4
    start = (int(rng.integers(30)), int(rng.integers(30)))
    trav[start] = True
    dist = distance_field(trav, start)
    for _ in range(20):
        goal = (int(rng.integers(-3, 33)), int(rng.integers(-3, 33)))
        radius = float(rng.choice([0.0, 1.0, 2.5, 6.0]))
        best = None
        for r, c in np.argwhere(np.isfinite(dist)):
            d2 = (r - goal[0]) ** 2 + (c - goal[1]) ** 2
            if d2 <= radius**2:
                key = (d2, dist[r, c], r, c)
                best = key if best is None or key < best else best
        expect = None if best is None else (int(best[2]), int(best[3]))
        assert nearest_reachable(dist, goal, radius) == expect


def test_extract_path_rejects_unreachable_goal() -> None:
    trav = np.ones((5, 5), dtype=bool)
    trav[:, 2] = False
    dist = distance_field(trav, (0, 0))
    with pytest.raises(ValueError):
        extract_path(dist, (0, 4))
    with pytest.raises(ValueError):
        extract_path(dist, (9, 9))
    np.testing.assert_array_equal(extract_path(dist, (0, 0)), [[0, 0]])


def test_simplify_open_and_around_obstacle() -> None:
    trav = np.ones((20, 20), dtype=bool)
    path = extract_path(distance_field(trav, (2, 3)), (17, 15))
    np.testing.assert_array_equal(simplify(path, trav), [[2, 3], [17, 15]])
    trav[5:15, 9] = False  # a wall between start and goal
    path = extract_path(distance_field(trav, (10, 3)), (10, 15))
    wp = simplify(path, trav)
    assert len(wp) >= 3
    assert tuple(wp[0]) == (10, 3) and tuple(wp[-1]) == (10, 15)
    for a, b in itertools.pairwise(wp):
        assert segment_clear_ref(trav, tuple(a), tuple(b))


# --------------------------------------------------------------------------- plan


@pytest.mark.parametrize("seed", range(16))
def test_plan_random_grids_against_reference(seed: int) -> None:
    rng = np.random.default_rng(600 + seed)
    tri = random_tristate(rng, (int(rng.integers(15, 45)), int(rng.integers(15, 45))))
    grid = grid_of(tri, 0.1)
    cfg = NavigationConfig(
        clearance_margin_m=0.0,
        unknown_clearance_m=0.0,
        goal_tolerance_m=0.0,
        fallback_goal_tolerance_m=0.0,
    )
    radius = 0.1
    trav = traversable_mask(tri, grid.resolution, radius, cfg)
    cells = np.argwhere(trav)
    if len(cells) < 2:
        pytest.skip("no traversable cells in this draw")
    for _ in range(6):
        start = tuple(int(v) for v in cells[rng.integers(len(cells))])
        goal = tuple(int(v) for v in cells[rng.integers(len(cells))])
        ref = reference_field(trav, start)
        assert_same_field(distance_field(trav, start), ref)
        path = plan(grid, centre(grid, start), centre(grid, goal), radius, cfg)
        assert (path is None) == bool(np.isinf(ref[goal]))
        if path is not None:
            check_path(path, trav, grid, start, goal, ref)
        # the same with the mask passed in
        again = plan(grid, centre(grid, start), centre(grid, goal), radius, cfg, traversable=trav)
        assert (again is None) == (path is None)


@pytest.mark.parametrize("seed", range(6))
def test_plan_goal_tolerance(seed: int) -> None:
    rng = np.random.default_rng(700 + seed)
    tri = random_tristate(rng, (30, 30))
    grid = grid_of(tri, 0.1)
    cfg = NavigationConfig(
        clearance_margin_m=0.0,
        unknown_clearance_m=0.0,
        goal_tolerance_m=0.45,
        fallback_goal_tolerance_m=0.0,
    )
    trav = traversable_mask(tri, grid.resolution, 0.1, cfg)
    cells = np.argwhere(trav)
    if len(cells) == 0:
        pytest.skip("no traversable cells in this draw")
    start = tuple(int(v) for v in cells[rng.integers(len(cells))])
    ref = reference_field(trav, start)
    goals = [(int(rng.integers(30)), int(rng.integers(30))) for _ in range(12)]
    paths = plan_many(grid, centre(grid, start), [centre(grid, g) for g in goals], 0.1, cfg)
    assert len(paths) == len(goals)
    for goal, path in zip(goals, paths, strict=True):
        cand = [
            ((r - goal[0]) ** 2 + (c - goal[1]) ** 2, ref[r, c], r, c)
            for r, c in np.argwhere(np.isfinite(ref))
            if (r - goal[0]) ** 2 + (c - goal[1]) ** 2 <= 4.5**2
        ]
        if not cand:
            assert path is None
            continue
        expect = min(cand)
        assert path is not None
        assert path.goal_rc == (int(expect[2]), int(expect[3]))
        check_path(path, trav, grid, start, path.goal_rc, ref)
        single = plan(grid, centre(grid, start), centre(grid, goal), 0.1, cfg)
        assert single is not None
        np.testing.assert_array_equal(single.cells, path.cells)
        np.testing.assert_array_equal(single.waypoints_xy, path.waypoints_xy)
        assert single.length_m == path.length_m


def _corridor_world(rows: int, cols: int) -> np.ndarray:
    return np.full((rows, cols), OCCUPIED, dtype=np.int8)


# res 0.1 m, radius 0.2 m + margin 0.05 m: a centre needs 3 cells (0.3 m) to the nearest
# wall centre, so a corridor 5 free cells wide has exactly one traversable lane.
RES = 0.1
RADIUS = 0.2
CFG = NavigationConfig(
    clearance_margin_m=0.05,
    unknown_clearance_m=0.0,
    goal_tolerance_m=0.0,
    fallback_goal_tolerance_m=0.0,
)


def test_known_answer_straight_corridor() -> None:
    tri = _corridor_world(11, 40)
    tri[2:9, 1:39] = FREE  # 7 free rows: lanes on rows 4, 5, 6
    grid = grid_of(tri, RES, origin=(0.0, 0.0))
    path = plan(grid, centre(grid, (5, 4)), centre(grid, (5, 35)), RADIUS, CFG)
    assert path is not None
    assert path.length_m == pytest.approx(31 * RES)
    np.testing.assert_allclose(path.waypoints_xy, [[0.45, 0.55], [3.55, 0.55]])
    trav = traversable_mask(tri, RES, RADIUS, CFG)
    np.testing.assert_array_equal(np.flatnonzero(trav.any(axis=1)), [4, 5, 6])
    np.testing.assert_array_equal(np.flatnonzero(trav.any(axis=0)), np.arange(3, 37))
    assert plan(grid, centre(grid, (5, 4)), centre(grid, (5, 37)), RADIUS, CFG) is None


def test_known_answer_l_corridor() -> None:
    tri = _corridor_world(40, 40)
    tri[1:6, 1:30] = FREE  # horizontal leg, lane on row 3
    tri[1:36, 25:30] = FREE  # vertical leg, lane on column 27
    grid = grid_of(tri, RES, origin=(0.0, 0.0))
    start, goal = (3, 4), (32, 27)
    path = plan(grid, centre(grid, start), centre(grid, goal), RADIUS, CFG)
    assert path is not None
    # one-cell lane: no diagonal shortcut at the corner (it would cut the blocked corner)
    assert path.length_m == pytest.approx(((27 - 4) + (32 - 3)) * RES)
    np.testing.assert_array_equal(
        grid.frame.xy_to_cell(path.waypoints_xy), [[3, 4], [3, 27], [32, 27]]
    )


@pytest.mark.parametrize(("gap", "reachable"), [(3, False), (4, False), (5, True), (7, True)])
def test_known_answer_wall_with_gap(gap: int, reachable: bool) -> None:
    tri = np.full((30, 30), FREE, dtype=np.int8)
    tri[[0, -1], :] = OCCUPIED
    tri[:, [0, -1]] = OCCUPIED
    tri[15, :] = OCCUPIED
    tri[15, 10 : 10 + gap] = FREE  # a gap of `gap` cells = gap * 0.1 m; the robot needs 0.5 m
    grid = grid_of(tri, RES)
    path = plan(grid, centre(grid, (7, 15)), centre(grid, (23, 15)), RADIUS, CFG)
    assert (path is not None) == reachable
    if path is not None:
        crossing = path.cells[path.cells[:, 0] == 15]
        assert ((crossing[:, 1] >= 12) & (crossing[:, 1] <= 10 + gap - 3)).all()
        check_path(
            path,
            traversable_mask(tri, RES, RADIUS, CFG),
            grid,
            (7, 15),
            (23, 15),
            reference_field(traversable_mask(tri, RES, RADIUS, CFG), (7, 15)),
        )


def test_start_next_to_wall() -> None:
    tri = np.full((30, 30), FREE, dtype=np.int8)
    tri[[0, -1], :] = OCCUPIED
    tri[:, [0, -1]] = OCCUPIED
    grid = grid_of(tri, RES)
    trav = traversable_mask(tri, RES, RADIUS, CFG)
    start = (1, 10)  # touching the wall: within the robot radius, not traversable
    assert not trav[start]
    path = plan(grid, centre(grid, start), centre(grid, (20, 20)), RADIUS, CFG)
    assert path is not None
    assert tuple(path.cells[0]) == start
    assert tuple(path.cells[1]) == (3, 10)  # the nearest traversable cell, 2 cells away
    np.testing.assert_allclose(path.waypoints_xy[0], centre(grid, start))
    ref = reference_field(trav, (3, 10))
    assert path.length_m == pytest.approx((2.0 + ref[20, 20]) * RES)
    rest = Path(path.waypoints_xy[1:], path.cells[1:], path.length_m - 2 * RES, path.goal_rc)
    check_path(rest, trav, grid, (3, 10), (20, 20), ref)


def test_start_buried_gives_none() -> None:
    # the nearest traversable cell is 1.3 m away (> START_SNAP_M) from the band's middle
    assert START_SNAP_M == 1.0
    tri = np.full((80, 80), FREE, dtype=np.int8)
    tri[30:50, :] = OCCUPIED  # a 2 m thick band; the start lies in its middle
    grid = grid_of(tri, 0.1)
    cfg = NavigationConfig(goal_tolerance_m=0.0, fallback_goal_tolerance_m=0.0)
    assert plan(grid, centre(grid, (40, 40)), centre(grid, (5, 40)), RADIUS, cfg) is None
    assert plan(grid, centre(grid, (32, 40)), centre(grid, (5, 40)), RADIUS, cfg) is not None


def test_start_equals_goal() -> None:
    tri = np.full((20, 20), FREE, dtype=np.int8)
    grid = grid_of(tri, 0.1)
    path = plan(grid, centre(grid, (10, 10)), centre(grid, (10, 10)), 0.1, NavigationConfig())
    assert path is not None
    assert path.length_m == 0.0
    np.testing.assert_array_equal(path.cells, [[10, 10]])
    assert path.waypoints_xy.shape == (1, 2)


# --------------------------------------------------------------------------- goal regions


@pytest.mark.parametrize("seed", range(6))
def test_free_distance_is_the_minimum_over_single_sources(seed: int) -> None:
    rng = np.random.default_rng(800 + seed)
    free = rng.random((25, 30)) >= 0.3
    sources = np.argwhere(rng.random(free.shape) < 0.01)
    sources = np.vstack([sources, [[-1, 3], [3, 40]]])  # outside: ignored
    expect = np.full(free.shape, np.inf)
    for r, c in sources:
        if 0 <= r < 25 and 0 <= c < 30 and free[r, c]:
            expect = np.minimum(expect, reference_field(free, (int(r), int(c))))
    assert_same_field(free_distance(free, sources), expect)
    capped = free_distance(free, sources, max_cost_cells=4.0)
    assert_same_field(capped, np.where(expect <= 4.0, expect, np.inf))
    assert np.isinf(free_distance(free, np.zeros((0, 2), dtype=int))).all()


@pytest.mark.parametrize("seed", range(6))
def test_reachable_near_brute_force(seed: int) -> None:
    rng = np.random.default_rng(900 + seed)
    free = rng.random((24, 24)) >= 0.25
    trav = free & (rng.random(free.shape) >= 0.3)
    start = (int(rng.integers(24)), int(rng.integers(24)))
    trav[start] = free[start] = True
    dist = distance_field(trav, start)
    for _ in range(10):
        cells = np.argwhere(rng.random(free.shape) < 0.01)
        radius = float(rng.choice([0.0, 1.5, 4.0]))
        to = np.full(free.shape, np.inf)
        for r, c in cells:
            if free[r, c]:
                to = np.minimum(to, reference_field(free, (int(r), int(c))))
        cand = [
            (to[r, c], dist[r, c], r * 24 + c)
            for r, c in np.argwhere(np.isfinite(dist) & (to <= radius + 1e-9))
        ]
        expect = None if not cand else divmod(int(min(cand)[2]), 24)
        assert reachable_near(dist, free, cells, radius) == expect
        if len(cells) == 1:
            goal = (int(cells[0, 0]), int(cells[0, 1]))
            if free[goal]:
                assert reachable_goal(dist, free, goal, radius) == expect


def _door_and_sliver() -> np.ndarray:
    """A corridor (rows 1..9) under a wall (rows 10, 11) with a door at cols 20..29; above
    the wall, the sliver of the room a scan saw through the door at a slant: rows 12, 13
    from col 1 to the door, too close to the wall for the robot anywhere but at the door."""
    tri = np.full((30, 40), UNKNOWN, dtype=np.int8)
    tri[0, :] = OCCUPIED
    tri[1:10, 1:39] = FREE
    tri[10:12, :] = OCCUPIED
    tri[10:12, 20:30] = FREE
    tri[12:14, 1:24] = FREE
    return tri


def test_plan_reaches_the_goal_region_when_the_goal_is_beyond_tolerance() -> None:
    tri = _door_and_sliver()
    grid = grid_of(tri, RES, origin=(0.0, 0.0))
    cfg = NavigationConfig(
        clearance_margin_m=0.05,
        unknown_clearance_m=0.0,
        goal_tolerance_m=1.0,
        fallback_goal_tolerance_m=1.5,
    )
    start = centre(grid, (5, 5))
    goal = centre(grid, (13, 1))  # the segment's representative, at the sliver's far end
    assert plan(grid, start, goal, RADIUS, cfg) is None
    region = grid.frame.cell_to_xy(np.array([(13, c) for c in range(1, 24)]))
    path = plan(grid, start, goal, RADIUS, cfg, region_xy=region)
    assert path is not None
    trav = traversable_mask(tri, RES, RADIUS, cfg)
    check_path(path, trav, grid, (5, 5), path.goal_rc, reference_field(trav, (5, 5)))
    # Within the tolerance of the sliver through free space, in the door or just above it.
    to_sliver = free_distance(tri == FREE, grid.frame.xy_to_cell(region))
    assert to_sliver[path.goal_rc] <= cfg.goal_tolerance_m / RES + 1e-9
    assert path.goal_rc[0] >= 10 and 20 <= path.goal_rc[1] < 30
    # plan_many gives the same, goal by goal, and checks its arguments.
    many = plan_many(grid, start, [goal, goal], RADIUS, cfg, regions_xy=[None, region])
    assert many[0] is None and many[1] is not None
    assert many[1].goal_rc == path.goal_rc and many[1].length_m == path.length_m
    with pytest.raises(ValueError):
        plan_many(grid, start, [goal], RADIUS, cfg, regions_xy=[None, region])
