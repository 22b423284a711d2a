"""Frontier detection and segmentation (paper sec. 3.1): known answers, a reference, properties.

Hand-made grids are painted in log-odds: free -2, occupied +2, unknown 0 (known threshold 0.2).
"""

from __future__ import annotations

import math

import cv2
import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from explore_slam.config import FrontierConfig
from explore_slam.frontier import (
    FrontierResult,
    Segment,
    context_cells,
    cross_check,
    detect_frontiers,
    frontier_cells,
    lattice_offset,
    segment_frontiers,
)
from explore_slam.grid import GridFrame, OccupancyGrid, entropy_of_logodds

FREE, OCC, UNK = -2.0, 2.0, 0.0
RES = 0.1


def grid_of(logodds: np.ndarray, res: float = RES) -> OccupancyGrid:
    """A grid with its lower-left corner at (0, 0)."""
    return OccupancyGrid(logodds.astype(np.float32), GridFrame(res, (0.0, 0.0), logodds.shape))


def xy_of(rc: tuple[float, float], res: float = RES) -> tuple[float, float]:
    """Metric centre of cell (row, col) in a grid whose corner is at (0, 0)."""
    return ((rc[1] + 0.5) * res, (rc[0] + 0.5) * res)


def cells_of(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask), strict=True)}


def bearing(seg_cells: np.ndarray, frame: GridFrame, robot_xy: tuple[float, float]) -> np.ndarray:
    xy = frame.cell_to_xy(seg_cells)
    return np.arctan2(xy[:, 1] - robot_xy[1], xy[:, 0] - robot_xy[0])


def in_span(angles: np.ndarray, seg: Segment, tol: float = 1e-7) -> np.ndarray:
    off = (angles - seg.angle_min_rad) % (2 * math.pi)
    off = np.where(off > 2 * math.pi - tol, 0.0, off)  # a hair below the start is the start
    return off <= seg.width_rad + tol


def dead_end_corridor() -> np.ndarray:
    """Corridor along +x: free rows 25..35, cols 5..50; walls rows 24, 36, col 4; open at col 51."""
    g = np.full((60, 60), UNK)
    g[24:37, 4:51] = OCC
    g[25:36, 5:51] = FREE
    return g


# --------------------------------------------------------------------------- known answers
def test_dead_end_corridor_has_one_segment_at_the_opening() -> None:
    grid = grid_of(dead_end_corridor())
    robot = xy_of((30, 10))
    res = detect_frontiers(grid, robot, FrontierConfig())
    # The opening's free cells in col 50, minus the two touching the walls' ends.
    assert cells_of(res.mask) == {(r, 50) for r in range(26, 35)}
    assert len(res.segments) == 1
    seg = res.segments[0]
    assert seg.representative == (30, 50)
    assert seg.representative_xy == pytest.approx(xy_of((30, 50)))
    assert res.n_dropped_cross_check == 0 and res.n_dropped_small_segments == 0


def test_frontier_cells_are_known_free_cells_bordering_unknown() -> None:
    # Canny puts the edge of this step on the unknown side (col 51) or the free side (col 50);
    # the kept cells must be the free ones, whichever side Canny chose.
    g = dead_end_corridor()
    grid = grid_of(g)
    mask = frontier_cells(grid, FrontierConfig())
    assert mask.any()
    assert np.all(g[mask] == FREE)
    flipped = grid_of(g[:, ::-1].copy())  # the same corridor open towards -x
    mask_f = frontier_cells(flipped, FrontierConfig())
    assert cells_of(mask_f) == {(r, 59 - 50) for r in range(26, 35)}


def test_t_junction_has_two_segments() -> None:
    g = np.full((70, 60), UNK)
    g[26:35, 4:42] = OCC  # stem: free rows 27..33, cols 5..41
    g[27:34, 5:42] = FREE
    g[5:65, 40:51] = OCC  # crossbar: free cols 41..49, rows 5..64, open at both ends
    g[5:65, 41:50] = FREE
    g[27:34, 40] = FREE  # the stem joins the crossbar
    grid = grid_of(g)
    robot = xy_of((30, 10))
    res = detect_frontiers(grid, robot, FrontierConfig())
    assert len(res.segments) == 2
    reps = sorted(s.representative for s in res.segments)
    assert reps == [(5, 45), (64, 45)]  # the middle of each open end
    assert cells_of(res.mask) == {(r, c) for r in (5, 64) for c in range(42, 49)}


def test_open_space_gets_three_segments_of_at_most_120_degrees() -> None:
    n, radius = 61, 20  # cells
    rr, cc = np.mgrid[:n, :n]
    g = np.where((rr - 30) ** 2 + (cc - 30) ** 2 <= radius**2, FREE, UNK)
    grid = grid_of(g)
    robot = xy_of((30, 30))
    res = detect_frontiers(grid, robot, FrontierConfig())
    assert len(res.segments) == 3
    widths = [math.degrees(s.width_rad) for s in res.segments]
    assert widths == pytest.approx([120.0, 120.0, 120.0])
    starts = [math.degrees(s.angle_min_rad) for s in res.segments]
    assert starts == pytest.approx([-180.0, -60.0, 60.0])
    for s, centre in zip(res.segments, (-120.0, 0.0, 120.0), strict=True):
        dx = s.representative_xy[0] - robot[0]
        dy = s.representative_xy[1] - robot[1]
        assert math.hypot(dx, dy) == pytest.approx(radius * RES, abs=1.5 * RES)
        assert math.degrees(math.atan2(dy, dx)) == pytest.approx(centre, abs=6.0)
    assert sum(len(s.cells) for s in res.segments) == int(res.mask.sum())


def test_segment_straddling_180_degrees_is_one_segment() -> None:
    g = dead_end_corridor()[:, ::-1].copy()  # open towards -x, at col 9
    grid = grid_of(g)
    robot = xy_of((30, 50))  # on the corridor's axis: the opening is at bearing +-180
    res = detect_frontiers(grid, robot, FrontierConfig())
    assert len(res.segments) == 1
    seg = res.segments[0]
    ang = bearing(seg.cells, grid.frame, robot)
    assert (ang > 0).any() and (ang < 0).any()  # cells on both sides of the cut
    assert seg.angle_min_rad > seg.angle_max_rad  # the span wraps
    assert seg.width_rad < math.radians(30)
    assert seg.representative == (30, 9)


def test_wall_edges_are_not_frontiers() -> None:
    # A closed room, unknown outside: Canny finds the walls, the detector keeps nothing.
    g = np.full((40, 50), UNK)
    g[5:35, 5:45] = OCC
    g[6:34, 6:44] = FREE
    image = np.where(g < -0.2, 255, 0).astype(np.uint8)
    assert cv2.Canny(image, 50, 150).any()
    res = detect_frontiers(grid_of(g), xy_of((20, 25)), FrontierConfig())
    assert res.n_edge_cells == 0 and res.n_frontier_cells == 0
    assert not res.mask.any() and res.segments == []


def test_room_with_doorway_has_frontier_only_in_the_doorway() -> None:
    g = np.full((40, 50), UNK)
    g[5:35, 5:45] = OCC
    g[6:34, 6:44] = FREE
    g[15:25, 44] = FREE  # doorway in the right wall, rows 15..24
    res = detect_frontiers(grid_of(g), xy_of((20, 25)), FrontierConfig())
    assert cells_of(res.mask) == {(r, 44) for r in range(16, 24)}
    assert len(res.segments) == 1


def test_all_known_closed_room_has_no_frontier() -> None:
    g = np.full((40, 50), OCC)
    g[6:34, 6:44] = FREE
    res = detect_frontiers(grid_of(g), xy_of((20, 25)), FrontierConfig())
    assert not res.mask.any() and res.segments == [] and res.n_edge_cells == 0


def test_all_unknown_grid_has_no_frontier() -> None:
    res = detect_frontiers(grid_of(np.zeros((30, 30))), (1.5, 1.5), FrontierConfig())
    assert not res.mask.any() and res.segments == [] and res.n_edge_cells == 0


def test_outside_the_grid_counts_as_unknown() -> None:
    # An all-free grid: its border cells border the unknown beyond the grid.
    g = np.full((20, 30), FREE)
    mask = frontier_cells(grid_of(g), FrontierConfig())
    border = np.zeros_like(mask)
    border[[0, -1], :] = True
    border[:, [0, -1]] = True
    assert np.array_equal(mask, border)


def test_entropy_window_sum_threshold_eq2() -> None:
    # Eq. 2 at the opening's middle cell, by hand: the 5x5 window's entropy sum.
    g = dead_end_corridor()
    h = entropy_of_logodds(g.astype(np.float32))
    window_sum = float(h[28:33, 48:53].sum())
    assert window_sum == pytest.approx(10 * 1.0 + 15 * float(h[30, 30]), rel=1e-5)
    grid = grid_of(g)
    below = FrontierConfig(entropy_tolerance=window_sum - 1e-3)
    above = FrontierConfig(entropy_tolerance=window_sum + 1e-3)
    assert frontier_cells(grid, below)[30, 50]
    assert not frontier_cells(grid, above)[30, 50]
    # A bigger window sees more unknown: H grows, so the same tolerance passes again.
    assert frontier_cells(grid, above.model_copy(update={"entropy_window": 7}))[30, 50]


def test_cross_check_drops_frontier_known_in_merged_map() -> None:
    current = grid_of(dead_end_corridor())
    g = dead_end_corridor()
    g[24:37, 51:58] = OCC  # the parent saw beyond the opening: a closed extension
    g[25:36, 51:57] = FREE
    merged = grid_of(g)
    robot = xy_of((30, 10))
    res = detect_frontiers(current, robot, FrontierConfig(), merged=merged)
    assert res.n_frontier_cells == 9
    assert res.n_dropped_cross_check == 9
    assert res.segments == [] and not res.mask.any()
    # Without the merged map the same frontier stands.
    assert len(detect_frontiers(current, robot, FrontierConfig()).segments) == 1


def test_cross_check_keeps_what_merged_does_not_know() -> None:
    current = grid_of(dead_end_corridor())
    robot = xy_of((30, 10))
    # Merged = current: nothing is dropped.
    res = detect_frontiers(current, robot, FrontierConfig(), merged=current.copy())
    assert res.n_dropped_cross_check == 0 and len(res.segments) == 1
    # Merged knows the upper half of the space beyond the opening (rows 31..35): the cells that
    # still see unknown beyond them (rows 26..31; row 31 diagonally) survive.
    g = dead_end_corridor()
    g[31:37, 51:58] = OCC
    g[31:36, 51:57] = FREE
    current_mask = frontier_cells(current, FrontierConfig())
    kept = cross_check(current_mask, grid_of(g), FrontierConfig())
    assert cells_of(kept) == {(r, 50) for r in range(26, 32)}
    assert not (kept & ~current_mask).any()


def test_small_segments_are_dropped_and_counted() -> None:
    g = np.full((40, 50), UNK)
    g[5:35, 5:45] = OCC
    g[6:34, 6:44] = FREE
    g[15:25, 44] = FREE  # wide doorway on the right: 8 frontier cells
    g[34, 22:26] = FREE  # narrow doorway at the top: 4 free cells, 2 away from the jambs
    res = detect_frontiers(grid_of(g), xy_of((20, 25)), FrontierConfig(min_segment_cells=3))
    assert len(res.segments) == 1
    assert res.n_dropped_small_segments == 1 and res.n_dropped_small_cells == 2
    assert not res.mask[34, 23] and not res.mask[34, 24]
    assert res.n_frontier_cells == 10
    assert int(res.mask.sum()) == 8
    res1 = detect_frontiers(grid_of(g), xy_of((20, 25)), FrontierConfig(min_segment_cells=1))
    assert len(res1.segments) == 2 and res1.n_dropped_small_segments == 0


def test_unknown_specks_border_no_frontier() -> None:
    # One-cell unknown holes inside free space (gaps between beams) are opened away.
    g = np.full((40, 40), FREE)
    g[0:3, :] = UNK  # a real unknown region along the bottom
    g[20, 20] = g[25, 10] = g[30, 31] = UNK
    mask = frontier_cells(grid_of(g), FrontierConfig())
    assert not mask[19:22, 19:22].any() and not mask[24:27, 9:12].any()
    assert mask[3, 20]
    raw = frontier_cells(grid_of(g), FrontierConfig(unknown_opening_cells=1, unknown_opening_m=0))
    assert raw[19:22, 19:22].any()


# --------------------------------------------------------------------------- segmentation
def ring_mask(bearings_deg: list[float], radius_m: float = 8.0) -> tuple[np.ndarray, GridFrame]:
    """Cells at ``radius_m`` and the given bearings around (0, 0), in a 0.1 m frame."""
    frame = GridFrame.around((0.0, 0.0), 10.0, 0.1)
    mask = np.zeros(frame.shape, dtype=bool)
    a = np.radians(np.asarray(bearings_deg))
    rc = frame.xy_to_cell(np.stack([radius_m * np.cos(a), radius_m * np.sin(a)], axis=1))
    mask[rc[:, 0], rc[:, 1]] = True
    return mask, frame


ROBOT0 = (1e-6, 1e-6)  # a hair off the cell corner at the origin


def test_segment_of_exactly_max_width_is_not_split() -> None:
    cfg = FrontierConfig(bin_deg=5.0, max_segment_deg=120.0)
    mask, frame = ring_mask(list(np.arange(2.5, 120.0, 1.0)))  # bins 36..59: 24 bins = 120 deg
    segs, n_drop, _ = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert n_drop == 0 and len(segs) == 1
    assert math.degrees(segs[0].width_rad) == pytest.approx(120.0)
    assert math.degrees(segs[0].angle_min_rad) == pytest.approx(0.0, abs=1e-9)


def test_wide_segment_splits_into_equal_parts() -> None:
    cfg = FrontierConfig(bin_deg=5.0, max_segment_deg=120.0)
    mask, frame = ring_mask(list(np.arange(0.5, 125.0, 1.0)))  # 25 bins = 125 deg -> 2 parts
    segs, _, _ = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert [math.degrees(s.width_rad) for s in segs] == pytest.approx([62.5, 62.5])
    assert [math.degrees(s.angle_min_rad) for s in segs] == pytest.approx([0.0, 62.5], abs=1e-9)
    mask, frame = ring_mask(list(np.arange(-124.5, 125.0, 1.0)))  # 250 deg -> 3 parts
    segs, _, _ = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert len(segs) == 3
    assert all(math.degrees(s.width_rad) == pytest.approx(250 / 3) for s in segs)


def test_full_circle_is_360_degrees_and_wrap_joins_runs() -> None:
    cfg = FrontierConfig(bin_deg=10.0, max_segment_deg=120.0)
    mask, frame = ring_mask(list(np.arange(-179.5, 180.0, 2.0)))
    segs, _, _ = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert len(segs) == 3
    assert sum(s.width_rad for s in segs) == pytest.approx(2 * math.pi)
    # Bearings 150..180 and -180..-150 are one run of 60 degrees across the back.
    mask, frame = ring_mask([*np.arange(151.0, 180.0, 2.0), *np.arange(-179.0, -150.0, 2.0)])
    segs, _, _ = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert len(segs) == 1
    assert math.degrees(segs[0].angle_min_rad) == pytest.approx(150.0)
    assert math.degrees(segs[0].angle_max_rad) == pytest.approx(-150.0)
    assert math.degrees(segs[0].width_rad) == pytest.approx(60.0)


def test_small_segment_counts_in_segment_frontiers() -> None:
    cfg = FrontierConfig(bin_deg=5.0, min_segment_cells=3)
    mask, frame = ring_mask([*np.arange(-10.0, 10.0, 1.0), 90.0, 91.0, 180.0 - 1.0])
    segs, n_drop, n_cells = segment_frontiers(mask, frame, ROBOT0, cfg)
    assert len(segs) == 1 and n_drop == 2 and n_cells == 3
    assert len(segs[0].cells) == int(mask.sum()) - 3


def test_representative_is_nearest_to_mean_eq3() -> None:
    # An L of cells: the mean (10.55, 14.45) lies off the L; Eq. 3 picks the nearest L cell.
    frame = GridFrame(1.0, (0.0, 0.0), (20, 20))
    cfg = FrontierConfig(bin_deg=90.0, max_segment_deg=120.0, min_segment_cells=1)
    mask = np.zeros(frame.shape, dtype=bool)
    mask[10, 10:18] = True
    mask[11:14, 17] = True
    segs, _, _ = segment_frontiers(mask, frame, (0.5, 0.5), cfg)
    assert len(segs) == 1 and segs[0].representative == (10, 14)
    # A symmetric L: (10, 14) and (11, 15) tie; the first in row-major order wins.
    mask = np.zeros(frame.shape, dtype=bool)
    mask[10, 10:16] = True
    mask[10:16, 15] = True
    segs, _, _ = segment_frontiers(mask, frame, (0.5, 0.5), cfg)
    assert len(segs) == 1 and segs[0].representative == (10, 14)


def test_shape_mismatches_raise() -> None:
    grid = grid_of(dead_end_corridor())
    other = OccupancyGrid.empty(GridFrame(RES, (0.0, 0.0), (10, 10)))
    with pytest.raises(ValueError):
        detect_frontiers(grid, (1.0, 1.0), FrontierConfig(), merged=other)
    with pytest.raises(ValueError):
        cross_check(np.zeros((10, 10), bool), grid, FrontierConfig())
    with pytest.raises(ValueError):
        segment_frontiers(np.zeros((10, 10), bool), grid.frame, (1.0, 1.0), FrontierConfig())


# --------------------------------------------------------------------------- realistic scan
def cast(origin: np.ndarray, angles: np.ndarray, walls: np.ndarray, max_range: float):
    """Exact ranges from ``origin`` (2,) along ``angles`` (n,) to wall segments ``(m, 2, 2)``."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :]  # (n, 1, 2)
    p, q = walls[None, :, 0, :], walls[None, :, 1, :]  # (1, m, 2)
    e = q - p
    w = p - origin
    denom = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / denom  # along the beam
        t = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / denom  # along the wall
    ok = (np.abs(denom) > 1e-12) & (s > 0) & (t >= 0) & (t <= 1)
    s = np.where(ok, s, np.inf).min(axis=1)
    hit = s <= max_range
    return np.where(hit, s, max_range), hit


def test_realistic_scan_frontier_is_at_the_doorway_not_the_walls() -> None:
    # A 4 m x 3 m room (walls through cell centres) with a 0.8 m doorway in its right wall; the
    # robot in the middle; 360 beams, 6 m range, 5 cm cells. Beyond the doorway: open space.
    res = 0.05
    frame = GridFrame.around((0.0, 0.0), 8.0, res)
    xw, yw, door = 2.025, 1.525, 0.4
    corners = [(-xw, -yw), (xw, -yw), (xw, yw), (-xw, yw)]
    walls = [
        (corners[0], corners[1]),
        ((xw, -yw), (xw, -door)),
        ((xw, door), (xw, yw)),
        (corners[2], corners[3]),
        (corners[3], corners[0]),
    ]
    walls_a = np.array(walls, dtype=float)
    pose = gtsam.Pose2(0.013, 0.007, 0.3)
    n = 360
    angles = -math.pi + np.arange(n) * 2 * math.pi / n
    ranges, hits = cast(np.array([pose.x(), pose.y()]), angles + pose.theta(), walls_a, 6.0)
    grid = OccupancyGrid.empty(frame)
    grid.integrate_scan(pose, angles, ranges, hits)

    result = detect_frontiers(grid, (pose.x(), pose.y()), FrontierConfig(), merged=grid.copy())
    assert result.segments, "the doorway must give at least one segment"
    xy = frame.cell_to_xy(np.argwhere(result.mask))
    # Every frontier cell is at or beyond the doorway (none along the walls inside the room).
    assert xy[:, 0].min() >= xw - 1.5 * res
    for s in result.segments:
        assert s.representative_xy[0] > xw
    # All of it lies in the doorway's aperture seen from the robot (+-11.4 degrees): the lit
    # wedge's two shadow edges and its beyond-range arc at 6 m.
    dx, dy = xy[:, 0] - pose.x(), xy[:, 1] - pose.y()
    assert np.abs(np.degrees(np.arctan2(dy, dx))).max() < 12.5
    dist = np.hypot(dx, dy)
    assert dist.max() > 5.9 and (dist > 5.8).sum() >= 10
    # Without the opening of unknown specks the gaps between beams would add frontier cells
    # inside the lit wedge; with it, every frontier cell is on the wedge's outline.
    no_opening = FrontierConfig(unknown_opening_cells=1, unknown_opening_m=0)
    raw = detect_frontiers(grid, (pose.x(), pose.y()), no_opening)
    assert int(raw.mask.sum()) > int(result.mask.sum())


# --------------------------------------------------------------------------- reference + properties
def reference_frontier(grid: OccupancyGrid, cfg: FrontierConfig) -> np.ndarray:
    """Steps 1-2 on the whole grid with scipy.ndimage (outside the grid is unknown)."""
    pad = 20
    t = grid.config.known_threshold
    lo = np.pad(grid.logodds.astype(np.float64), pad, constant_values=0.0)
    free, occ = lo < -t, lo > t
    unk = ~(free | occ)
    k = cfg.opening_cells(grid.frame.resolution)
    if k > 1:
        unk = ndimage.binary_opening(unk, structure=np.ones((k, k), bool))
    canny = cv2.Canny(np.where(free, 255, 0).astype(np.uint8), cfg.canny_low, cfg.canny_high) > 0
    ring = np.ones((3, 3), bool)
    edge = (
        free
        & ndimage.binary_dilation(canny, ring)
        & ndimage.binary_dilation(unk, ring)
        & ~ndimage.binary_dilation(occ, ring)
    )
    h = entropy_of_logodds(lo.astype(np.float32)).astype(np.float64)
    w = cfg.entropy_window
    window_sum = ndimage.correlate(h, np.ones((w, w)), mode="constant", cval=0.0)
    out = edge & (window_sum > cfg.entropy_tolerance)
    return out[pad:-pad, pad:-pad]


@st.composite
def grids(draw: st.DrawFn) -> np.ndarray:
    rows = draw(st.integers(8, 36))
    cols = draw(st.integers(8, 36))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if draw(st.booleans()):
        # Independent cells.
        p = rng.dirichlet([1.0, 1.0, 1.0])
        return rng.choice(np.array([FREE, UNK, OCC]), size=(rows, cols), p=p)
    # Rectangles of free, occupied and unknown painted over unknown.
    g = np.full((rows, cols), UNK)
    for _ in range(draw(st.integers(1, 8))):
        r0, c0 = rng.integers(0, rows), rng.integers(0, cols)
        r1, c1 = r0 + rng.integers(1, rows), c0 + rng.integers(1, cols)
        g[r0:r1, c0:c1] = rng.choice(np.array([FREE, FREE, OCC, UNK]))
    return g


configs = st.builds(
    FrontierConfig,
    entropy_window=st.sampled_from([3, 4, 5]),
    entropy_tolerance=st.sampled_from([6.0, 15.0, 20.0]),
    bin_deg=st.sampled_from([5.0, 10.0, 30.0]),
    max_segment_deg=st.sampled_from([60.0, 120.0]),
    min_segment_cells=st.sampled_from([1, 3]),
    # On these 1 m grids 3 m is 3 cells (the count decides), 1 m one cell (fewer suffice).
    min_segment_m=st.sampled_from([1.0, 3.0]),
    unknown_opening_cells=st.sampled_from([1, 3]),
)


@settings(max_examples=150, deadline=None)
@given(g=grids(), cfg=configs)
def test_frontier_cells_match_whole_grid_reference(g: np.ndarray, cfg: FrontierConfig) -> None:
    grid = grid_of(g, 1.0)
    got = frontier_cells(grid, cfg)
    assert np.array_equal(got, reference_frontier(grid, cfg))
    # Every frontier cell is known-free, borders unknown (or the grid's edge), touches no wall.
    padded = np.pad(g, 1, constant_values=UNK)
    for r, c in zip(*np.nonzero(got), strict=True):
        nb = padded[r : r + 3, c : c + 3]
        assert g[r, c] == FREE and (nb == UNK).any() and not (nb == OCC).any()


@settings(max_examples=150, deadline=None)
@given(
    g=grids(),
    cfg=configs,
    fx=st.floats(0.0, 1.0),
    fy=st.floats(0.0, 1.0),
    merged_seed=st.integers(0, 2**32 - 1),
)
def test_segments_partition_the_kept_frontier(
    g: np.ndarray, cfg: FrontierConfig, fx: float, fy: float, merged_seed: int
) -> None:
    grid = grid_of(g, 1.0)
    robot = (fx * g.shape[1], fy * g.shape[0])
    # The merged map: the current one with a random part of the unknown revealed.
    rng = np.random.default_rng(merged_seed)
    m = g.copy()
    reveal = (m == UNK) & (rng.random(m.shape) < 0.3)
    m[reveal] = rng.choice(np.array([FREE, OCC]), size=int(reveal.sum()))
    merged = grid_of(m, 1.0)
    res = detect_frontiers(grid, robot, cfg, merged=merged)
    assert isinstance(res, FrontierResult)

    current = frontier_cells(grid, cfg)
    checked = current & frontier_cells(merged, cfg)
    assert np.array_equal(cross_check(current, merged, cfg), checked)
    assert res.n_frontier_cells == int(current.sum())
    assert res.n_dropped_cross_check == int(current.sum() - checked.sum())

    # Partition: each kept cell in exactly one segment; dropped small segments excluded.
    all_cells = (
        np.concatenate([s.cells for s in res.segments]) if res.segments else np.zeros((0, 2))
    )
    assert len({tuple(c) for c in all_cells.tolist()}) == len(all_cells)
    assert {tuple(c) for c in all_cells.tolist()} == cells_of(res.mask)
    assert not (res.mask & ~checked).any()
    assert int(res.mask.sum()) + res.n_dropped_small_cells == int(checked.sum())

    max_w = math.radians(cfg.max_segment_deg) + 1e-9
    for s in res.segments:
        assert s.cells.dtype.kind == "i" and s.cells.shape[1] == 2
        assert len(s.cells) >= cfg.min_cells(grid.frame.resolution)
        flat = s.cells[:, 0] * g.shape[1] + s.cells[:, 1]
        assert (np.diff(flat) > 0).all()  # row-major order
        assert s.representative in {tuple(c) for c in s.cells.tolist()}
        mean = s.cells.mean(axis=0)
        d2 = ((s.cells - mean) ** 2).sum(axis=1)
        rep_d2 = float(((np.array(s.representative) - mean) ** 2).sum())
        assert rep_d2 == pytest.approx(float(d2.min()))
        assert s.representative_xy == pytest.approx(
            tuple(grid.frame.cell_to_xy(np.array([s.representative]))[0])
        )
        assert 0.0 < s.width_rad <= max_w
        assert -math.pi <= s.angle_min_rad < math.pi and -math.pi <= s.angle_max_rad < math.pi
        assert in_span(bearing(s.cells, grid.frame, robot), s).all()
    starts = [s.angle_min_rad for s in res.segments]
    assert starts == sorted(starts)

    # Deterministic.
    again = detect_frontiers(grid, robot, cfg, merged=merged)
    assert [s.representative for s in again.segments] == [s.representative for s in res.segments]


# --------------------------------------------------------------------------- larger merged maps
def test_lattice_offset_known_answers_and_errors() -> None:
    inner = GridFrame(RES, (1.0, 2.0), (10, 20))
    assert lattice_offset(inner, inner) == (0, 0)
    assert lattice_offset(inner, GridFrame(RES, (0.7, 1.5), (16, 24))) == (5, 3)
    with pytest.raises(ValueError, match="lattice"):
        lattice_offset(inner, GridFrame(RES, (0.75, 1.5), (16, 24)))
    with pytest.raises(ValueError, match="resolution"):
        lattice_offset(inner, GridFrame(0.05, (1.0, 2.0), (40, 80)))
    with pytest.raises(ValueError, match="cover"):
        lattice_offset(inner, GridFrame(RES, (0.7, 1.5), (16, 22)))
    with pytest.raises(ValueError, match="cover"):
        lattice_offset(inner, GridFrame(RES, (1.1, 2.0), (16, 24)))


@settings(max_examples=100, deadline=None)
@given(g=grids(), cfg=configs, cut=st.tuples(*(st.integers(0, 6) for _ in range(4))))
def test_context_cells_margin_gives_the_larger_maps_frontier(
    g: np.ndarray, cfg: FrontierConfig, cut: tuple[int, int, int, int]
) -> None:
    """A crop grown by context_cells has, inside the crop, the frontier of the whole grid."""
    rows, cols = g.shape
    r0, r1 = min(cut[0], rows - 1), max(rows - cut[1], min(cut[0], rows - 1) + 1)
    c0, c1 = min(cut[2], cols - 1), max(cols - cut[3], min(cut[2], cols - 1) + 1)
    pad = context_cells(cfg, 1.0)
    big = np.pad(g, pad, constant_values=UNK)  # outside the grid is unknown anyway
    sub = big[r0 : r1 + 2 * pad, c0 : c1 + 2 * pad]
    got = frontier_cells(grid_of(sub, 1.0), cfg)[pad:-pad, pad:-pad]
    want = frontier_cells(grid_of(g, 1.0), cfg)[r0:r1, c0:c1]
    assert np.array_equal(got, want)


@settings(max_examples=100, deadline=None)
@given(g=grids(), cfg=configs, box=st.tuples(*(st.floats(0.0, 1.0) for _ in range(4))))
def test_frontier_cells_of_a_region_are_the_whole_grids_there(
    g: np.ndarray, cfg: FrontierConfig, box: tuple[float, float, float, float]
) -> None:
    rows, cols = g.shape
    r0, r1 = sorted(int(f * rows) for f in box[:2])
    c0, c1 = sorted(int(f * cols) for f in box[2:])
    grid = grid_of(g, 1.0)
    got = frontier_cells(grid, cfg, (r0, r1 + 1, c0, c1 + 1))
    want = frontier_cells(grid, cfg)
    inside = np.zeros(g.shape, dtype=bool)
    inside[r0 : r1 + 1, c0 : c1 + 1] = True
    assert np.array_equal(got[inside], want[inside]) and not got[~inside].any()


def test_larger_merged_map_drops_a_border_frontier_known_beyond() -> None:
    """A cell on the current grid's border borders the unknown outside it; a merged map that
    covers more and knows what lies beyond drops it, one that stops at the border cannot."""
    g = np.full((30, 30), UNK)
    g[10:20, 5:30] = FREE  # a free band running off the right border
    g[9, 4:30] = OCC
    g[20, 4:30] = OCC
    g[9:21, 4] = OCC
    current = grid_of(g)
    robot = xy_of((15, 10))
    cfg = FrontierConfig()
    alone = detect_frontiers(current, robot, cfg)
    assert cells_of(alone.mask) == {(r, 29) for r in range(11, 19)}
    # Same frame, same knowledge: kept.
    same = detect_frontiers(current, robot, cfg, merged=current.copy())
    assert cells_of(same.mask) == cells_of(alone.mask)
    # A merged map 6 cells larger on every side that knows the band is closed beyond.
    m = np.full((42, 42), UNK)
    m[6:36, 6:36] = g
    m[15, 36:40] = OCC  # rows 9 + 6 and 20 + 6: the walls go on
    m[26, 36:40] = OCC
    m[16:26, 36:39] = FREE
    m[15:27, 39] = OCC
    merged = OccupancyGrid(m.astype(np.float32), GridFrame(RES, (-0.6, -0.6), m.shape))
    res = detect_frontiers(current, robot, cfg, merged=merged)
    assert res.segments == [] and res.n_dropped_cross_check == alone.n_frontier_cells
    # A merged map that knows nothing more beyond keeps it, at any margin.
    m2 = np.full((42, 42), UNK)
    m2[6:36, 6:36] = g
    merged2 = OccupancyGrid(m2.astype(np.float32), GridFrame(RES, (-0.6, -0.6), m2.shape))
    assert cells_of(detect_frontiers(current, robot, cfg, merged=merged2).mask) == cells_of(
        alone.mask
    )
