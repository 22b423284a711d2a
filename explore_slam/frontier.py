"""Frontier detection and segmentation on occupancy grids (paper sec. 3.1, Eq. 1-3, Figs. 2-4).

Pure functions over grids; nothing here keeps state. The pipeline:

1. **Edge cells** (sec. 3.1): ``cv2.Canny`` on the grid's binary image (255 where known-free,
   0 elsewhere). Canny puts the edge of a 0/255 step on either side of it (on the free side
   of some boundaries, on the unknown side of others), so the Canny edges are *snapped* to
   the free side: an edge cell is a known-free cell that lies within one cell (8-neighbourhood)
   of a Canny edge and has an unknown cell among its 8 neighbours. Edge cells with an occupied
   cell among their 8 neighbours are dropped (those are wall edges, not frontiers). The kept
   cells are therefore known-free cells on the free/unknown boundary: places the robot can
   drive to.
2. **Entropy** (Eq. 1-2): per-cell entropy ``h`` in bits and its sum ``H`` over a square
   window of ``entropy_window`` cells centred on the cell; edge cells with
   ``H > entropy_tolerance`` are frontier cells.
3. **Cross-check** (Fig. 3): a cell stays a frontier only if it is also a frontier of the
   merged map (current + parent + previous maps rendered into the current map's frame).
4. **Polar histogram** (Fig. 2) of the frontier cells' bearings around the robot, bins of
   ``bin_deg``; a segment is a circular run of non-empty bins (a run across +-180 degrees is one
   run; all bins non-empty is one full-circle run of 360 degrees).
5. **Split** (Fig. 4): a run wider than ``max_segment_deg`` becomes
   ``n = ceil(dtheta / max_segment_deg)`` segments of equal angular width.
6. **Representative** (Eq. 3): the segment's cell nearest to the mean ``(row, col)`` of its cells.
7. Segments whose cells span less than ``min_segment_m`` are dropped and counted
   (:meth:`FrontierConfig.min_cells`; with ``min_segment_cells`` set, that many cells suffice).

Conventions. Grids are indexed ``[row, col] = [y, x]`` (row 0 is the lowest ``y``); metric
positions are in the grid's own frame (:class:`~explore_slam.grid.GridFrame`). Everything
outside a grid counts as unknown, so known-free cells on the grid's border border the unknown.

One addition to the paper (``FrontierConfig.unknown_opening_m``): before the free/unknown
boundary test the unknown mask is morphologically opened, so unknown specks and slits narrower
than the structuring element (0.3 m, an odd number of cells: :meth:`FrontierConfig.opening_cells`)
border no frontier. A scan leaves such slits between its returns along a wall it sees at a slant,
and between its beams where they pass more than a cell apart and the map does not fill between
them (``GridConfig.beam_fill_m``); Eq. 2 cannot reject them when free cells are barely certain
(one ``l_free = -0.4`` update leaves h = 0.97 bits, so a speck and a true boundary give nearly
the same H). The width is in metres so that the rule is the same on a grid of any resolution.

Speed. All image work runs on a crop around the cells that matter (the known-free cells of the
current map; for the cross-check, the current frontier cells), padded by a margin wider than
every operator's reach, so the result is exactly that of the whole grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from explore_slam.config import FrontierConfig
from explore_slam.grid import GridFrame, OccupancyGrid, entropy_of_logodds

__all__ = [
    "FrontierResult",
    "Segment",
    "context_cells",
    "cross_check",
    "detect_frontiers",
    "frontier_cells",
    "lattice_offset",
    "segment_frontiers",
]

_KERNEL3 = np.ones((3, 3), dtype=np.uint8)
#: Reach of Canny on a binary image, in cells: Sobel 3x3 (1) + non-maximum suppression (1).
#: Hysteresis never reaches further: on a 0/255 image every non-zero L1 Sobel magnitude is
#: at least 510 > ``canny_high`` (<= 255), so every edge pixel is a strong one.
_CANNY_REACH = 2
#: Numerical slack when comparing angles (radians) and bin coordinates.
_EPS = 1e-9


# ---------------------------------------------------------------------------- steps 1-2
def frontier_cells(
    grid: OccupancyGrid,
    config: FrontierConfig,
    roi: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Frontier cells of one grid (steps 1-2): bool ``(rows, cols)``.

    A frontier cell is a known-free cell on the free/unknown boundary (snapped Canny edge, no
    occupied 8-neighbour) whose window entropy sum H (Eq. 2, bits) exceeds
    ``config.entropy_tolerance``. Free/occupied/unknown follow ``grid.config.known_threshold``.
    ``roi = (r0, r1, c0, c1)`` (half-open cells): only that region is looked at, with the
    same answer there as for the whole grid (False elsewhere); it reads the grid up to
    :func:`context_cells` beyond the region.
    """
    return _detect(grid, config, roi).full(grid.shape)[1]


@dataclass(frozen=True)
class _Crop:
    """Steps 1-2 on a window ``[r0:r0+h, c0:c0+w]`` of a grid (every edge cell lies inside)."""

    r0: int
    c0: int
    edge: np.ndarray
    """bool ``(h, w)``: edge cells (step 1)."""
    frontier: np.ndarray
    """bool ``(h, w)``: frontier cells (step 2)."""

    def full(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Edge and frontier masks as bool ``shape`` arrays of the whole grid."""
        out = []
        for a in (self.edge, self.frontier):
            m = np.zeros(shape, dtype=bool)
            m[self.r0 : self.r0 + a.shape[0], self.c0 : self.c0 + a.shape[1]] = a
            out.append(m)
        return out[0], out[1]


def _margin(config: FrontierConfig, resolution: float) -> int:
    """Cells of padding around a region of interest so every operator sees its full support."""
    half_w = config.entropy_window // 2  # Eq. 2 window reach
    k = config.opening_cells(resolution)
    opening_reach = 2 * (k // 2) + 1  # erode + dilate, then the 3x3 adjacency test
    return max(half_w, opening_reach, _CANNY_REACH + 1) + 1


def _bbox(mask_u8: np.ndarray) -> tuple[int, int, int, int] | None:
    """Half-open ``(r0, r1, c0, c1)`` of the non-zero cells of a uint8 image, None if none."""
    x, y, w, h = cv2.boundingRect(mask_u8)
    if w == 0 or h == 0:
        return None
    return y, y + h, x, x + w


def _detect(
    grid: OccupancyGrid, config: FrontierConfig, roi: tuple[int, int, int, int] | None
) -> _Crop:
    """Edge cells (step 1) and frontier cells (step 2) of ``grid`` inside a region of interest.

    ``roi = (r0, r1, c0, c1)`` (half-open, grid cells) defaults to the bounding box of the
    known-free cells, which holds every edge cell. The operators run on the roi plus a margin
    wider than their reach, with cells outside the grid unknown, so the result inside the roi
    is exactly that of the whole grid.
    """
    logodds = grid.logodds
    t = grid.config.known_threshold
    rows, cols = logodds.shape
    if roi is None:
        roi = _bbox((logodds < -t).view(np.uint8))
    if roi is not None:
        r0, r1, c0, c1 = max(roi[0], 0), min(roi[1], rows), max(roi[2], 0), min(roi[3], cols)
    if roi is None or r0 >= r1 or c0 >= c1:
        empty = np.zeros((0, 0), dtype=bool)
        return _Crop(0, 0, empty, empty)

    # Work array: the roi plus a margin; cells outside the grid are unknown (log-odds 0).
    m = _margin(config, grid.frame.resolution)
    pr0, pc0 = r0 - m, c0 - m
    sub = np.zeros((r1 - r0 + 2 * m, c1 - c0 + 2 * m), dtype=np.float32)
    gr0, gr1, gc0, gc1 = max(pr0, 0), min(r1 + m, rows), max(pc0, 0), min(c1 + m, cols)
    sub[gr0 - pr0 : gr1 - pr0, gc0 - pc0 : gc1 - pc0] = logodds[gr0:gr1, gc0:gc1]

    free = sub < -t
    occupied = sub > t
    unknown: np.ndarray = (~(free | occupied)).view(np.uint8)
    k = config.opening_cells(grid.frame.resolution)
    if k > 1:
        unknown = cv2.morphologyEx(unknown, cv2.MORPH_OPEN, np.ones((k, k), np.uint8))

    # Step 1: Canny on the binary image (255 known-free, 0 otherwise), snapped to free cells
    # with an unknown 8-neighbour, minus cells with an occupied 8-neighbour.
    image = free.view(np.uint8) * np.uint8(255)
    canny = cv2.Canny(image, config.canny_low, config.canny_high)
    near_edge = cv2.dilate(canny, _KERNEL3) > 0
    unknown_adjacent = cv2.dilate(unknown, _KERNEL3) > 0
    occupied_adjacent = cv2.dilate(occupied.view(np.uint8), _KERNEL3) > 0
    edge = free & near_edge & unknown_adjacent & ~occupied_adjacent

    # Step 2: Eq. 1 per cell (bits) and Eq. 2, its sum H over the w x w window around the cell.
    # h is evaluated only on the union of the windows around edge cells (all that H at an edge
    # cell reads); elsewhere it stays 0, which no edge cell's window sees.
    w = config.entropy_window
    reach = 2 * (w // 2) + 1  # symmetric, so it also covers an even window's off-centre anchor
    needed = cv2.dilate(edge.view(np.uint8), np.ones((reach, reach), np.uint8)) > 0
    h = np.zeros(sub.shape, dtype=np.float32)
    h[needed] = entropy_of_logodds(sub[needed])
    window_sum = cv2.boxFilter(h, -1, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)
    frontier = edge & (window_sum > config.entropy_tolerance)

    inner = (slice(m, m + r1 - r0), slice(m, m + c1 - c0))
    return _Crop(r0, c0, np.ascontiguousarray(edge[inner]), np.ascontiguousarray(frontier[inner]))


# ---------------------------------------------------------------------------- step 3
def cross_check(current: np.ndarray, merged: OccupancyGrid, config: FrontierConfig) -> np.ndarray:
    """Fig. 3: keep the cells of ``current`` that are also frontier cells of ``merged``.

    ``current`` is a bool ``(rows, cols)`` frontier mask of the current local map; ``merged`` is
    the merge of the current, parent and previous maps rendered into the SAME frame, so the two
    share cell indices. The merged map's frontier comes from the same detector
    (:func:`frontier_cells`), evaluated only around the current frontier cells. Returns a bool
    ``(rows, cols)`` mask, a subset of ``current``.
    """
    current = np.ascontiguousarray(current, dtype=bool)
    if current.shape != merged.shape:
        raise ValueError(
            f"cross_check: mask shape {current.shape} != merged grid shape {merged.shape}"
        )
    out = np.zeros(current.shape, dtype=bool)
    roi = _bbox(current.view(np.uint8))
    if roi is None:
        return out
    r0, r1, c0, c1 = roi
    out[r0:r1, c0:c1] = current[r0:r1, c0:c1] & _detect(merged, config, roi).frontier
    return out


# ---------------------------------------------------------------------------- steps 4-7
@dataclass(frozen=True)
class Segment:
    """One frontier segment: a child-node candidate (sec. 3.1).

    The angular span runs counter-clockwise from ``angle_min_rad`` to ``angle_max_rad``, both
    bearings in ``[-pi, pi)`` around the robot in the grid's frame; it wraps across +-pi when
    ``angle_min_rad > angle_max_rad``. (A full circle survives only when ``max_segment_deg`` is
    360: then both ends are -pi and ``width_rad`` is 2*pi.) The span is that of the histogram
    bins (or of one equal part of a split run), not the tight hull of the cells.
    """

    cells: np.ndarray
    """``(k, 2)`` int64 ``[row, col]`` of the segment's frontier cells, row-major order."""
    representative: tuple[int, int]
    """Eq. 3: ``(row, col)`` of the segment's cell nearest to the mean (row, col) of its cells."""
    representative_xy: tuple[float, float]
    """Metric ``(x, y)`` of the representative cell's centre, metres, grid frame."""
    angle_min_rad: float
    """Counter-clockwise start of the angular span, radians in ``[-pi, pi)``."""
    angle_max_rad: float
    """Counter-clockwise end of the angular span, radians in ``[-pi, pi)``."""
    width_rad: float
    """Angular width of the span, radians in ``(0, max_segment_deg]``."""


@dataclass(frozen=True)
class FrontierResult:
    """Everything :func:`detect_frontiers` found on one local map."""

    mask: np.ndarray
    """bool ``(rows, cols)``: the kept frontier cells, exactly the union of the segments' cells."""
    segments: list[Segment]
    """The kept segments ordered by ``angle_min_rad`` (counter-clockwise from -pi)."""
    n_edge_cells: int
    """Edge cells of the current map (step 1: snapped Canny edges without occupied neighbours)."""
    n_frontier_cells: int
    """Edge cells of the current map passing the entropy test (step 2)."""
    n_dropped_cross_check: int
    """Frontier cells of the current map that are not frontier cells of the merged map."""
    n_dropped_small_segments: int
    """Segments dropped for having too few cells (:meth:`FrontierConfig.min_cells`)."""
    n_dropped_small_cells: int
    """Frontier cells in those dropped segments."""


def _wrap(angle: float) -> float:
    """An angle in radians into ``[-pi, pi)``."""
    a = (angle + math.pi) % (2.0 * math.pi) - math.pi
    return -math.pi if a >= math.pi - _EPS else a


def segment_frontiers(
    mask: np.ndarray,
    frame: GridFrame,
    robot_xy: tuple[float, float],
    config: FrontierConfig,
) -> tuple[list[Segment], int, int]:
    """Steps 4-7: polar-histogram segmentation of frontier cells around the robot.

    ``mask`` is bool ``(rows, cols)`` in ``frame``; ``robot_xy`` is the robot's metric ``(x, y)``
    in the same frame. The histogram has ``ceil(360 / bin_deg)`` equal bins starting at -pi
    (the bin width is shrunk to divide the circle evenly). Returns ``(segments, n_dropped,
    n_dropped_cells)``: the kept segments ordered by ``angle_min_rad``, the number of segments
    dropped for having too few cells (:meth:`FrontierConfig.min_cells`), and their cells.
    Every True cell of ``mask`` is in exactly one kept segment or one dropped segment.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != frame.shape:
        raise ValueError(f"segment_frontiers: mask shape {mask.shape} != frame {frame.shape}")
    # Row-major cell order (deterministic). flatnonzero + divmod: np.nonzero on 2-D is ~10x slower.
    rows_i, cols_i = np.divmod(np.flatnonzero(mask), mask.shape[1])
    return _segment_cells(rows_i, cols_i, frame, robot_xy, config)


def _segment_cells(
    rows_i: np.ndarray,
    cols_i: np.ndarray,
    frame: GridFrame,
    robot_xy: tuple[float, float],
    config: FrontierConfig,
) -> tuple[list[Segment], int, int]:
    """:func:`segment_frontiers` on frontier cells as int arrays ``(n,)``, row-major order."""
    if rows_i.size == 0:
        return [], 0, 0
    res = frame.resolution
    # Steps 4-6 compiled (:func:`_polar_segments`): a few dozen array operations on a few
    # hundred cells cost more in their calls than in their arithmetic.
    n_bins = max(1, math.ceil(360.0 / config.bin_deg - _EPS))
    bin_w = 2.0 * math.pi / n_bins
    seg_of_cell, counts, rep_of, seg_run, seg_part, run_start, run_len, n_parts = _polar_segments(
        np.ascontiguousarray(rows_i, dtype=np.int64),
        np.ascontiguousarray(cols_i, dtype=np.int64),
        float(frame.origin[0]),
        float(frame.origin[1]),
        res,
        float(robot_xy[0]),
        float(robot_xy[1]),
        n_bins,
        bin_w,
        math.radians(config.max_segment_deg),
    )
    # Each segment's cells in row-major order (a stable sort keeps the cells' order).
    order_cells = np.argsort(seg_of_cell, kind="stable")
    bounds = np.cumsum(counts) - counts

    # Step 7: drop small segments (empty split parts are no segments at all).
    fewest = config.min_cells(res)
    small = (counts > 0) & (counts < fewest)
    n_dropped = int(np.count_nonzero(small))
    n_dropped_cells = int(counts[small].sum())
    segments: list[Segment] = []
    for sid in np.flatnonzero(counts >= fewest).tolist():
        idx = order_cells[bounds[sid] : bounds[sid] + counts[sid]]
        rep = int(rep_of[sid])
        i = int(seg_run[sid])
        part_w = float(run_len[i]) * bin_w / float(n_parts[i])
        a_min = -math.pi + float(run_start[i]) * bin_w + float(seg_part[sid]) * part_w
        r, c = int(rows_i[rep]), int(cols_i[rep])
        segments.append(
            Segment(
                cells=np.stack([rows_i[idx], cols_i[idx]], axis=1).astype(np.int64),
                representative=(r, c),
                representative_xy=(
                    frame.origin[0] + (c + 0.5) * res,
                    frame.origin[1] + (r + 0.5) * res,
                ),
                angle_min_rad=_wrap(a_min),
                angle_max_rad=_wrap(a_min + part_w),
                width_rad=part_w,
            )
        )
    segments.sort(key=lambda s: (s.angle_min_rad, s.representative))
    return segments, n_dropped, n_dropped_cells


@numba.njit(cache=True, nogil=True)
def _polar_segments(
    rows_i: np.ndarray,
    cols_i: np.ndarray,
    ox: float,
    oy: float,
    res: float,
    rx: float,
    ry: float,
    n_bins: int,
    bin_w: float,
    max_rad: float,
) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray
]:
    """Steps 4-6 of :func:`segment_frontiers` on the cells ``rows_i``, ``cols_i`` (int
    ``(n,)``, row-major) of a frame with origin ``(ox, oy)`` and cell size ``res``, the robot
    at ``(rx, ry)``: ``n_bins`` bins of ``bin_w`` radians from -pi, runs split into parts no
    wider than ``max_rad``.

    Returns each cell's segment ``(n,)``; per segment (the parts of every run, in run
    order) its cell count, its representative (the index of the cell nearest to the mean
    ``(row, col)`` of its cells, the first in row-major order among equals; -1 if empty),
    its run and its part in the run; per run its start bin, its length in bins and its
    number of parts."""
    n = rows_i.size
    bins = np.empty(n, dtype=np.int64)
    frac = np.empty(n)
    non_empty = np.zeros(n_bins, dtype=np.bool_)
    # Step 4: polar histogram (bin coordinate u in [0, n_bins)).
    for i in range(n):
        dx = ox + (cols_i[i] + 0.5) * res - rx
        dy = oy + (rows_i[i] + 0.5) * res - ry
        u = (math.atan2(dy, dx) + math.pi) / bin_w
        b = math.floor(u)
        frac[i] = u - b
        b %= n_bins  # bearing == +pi is bin 0 (the same direction as -pi)
        bins[i] = b
        non_empty[b] = True
    # Runs of non-empty bins, circularly: start bin and length in bins.
    first_empty = -1
    for b in range(n_bins):
        if not non_empty[b]:
            first_empty = b
            break
    if first_empty < 0:
        run_start = np.zeros(1, dtype=np.int64)
        run_len = np.full(1, n_bins, dtype=np.int64)
    else:
        # Rotated so that it ends on an empty bin: every run has its end.
        shift = first_empty + 1
        starts = np.empty(n_bins, dtype=np.int64)
        lens = np.empty(n_bins, dtype=np.int64)
        n_runs = 0
        prev = False
        for k in range(n_bins):
            b = (k + shift) % n_bins
            cur = non_empty[b]
            if cur and not prev:
                starts[n_runs] = b
                lens[n_runs] = 0
                n_runs += 1
            if cur:
                lens[n_runs - 1] += 1
            prev = cur
        run_start = starts[:n_runs].copy()
        run_len = lens[:n_runs].copy()
    n_runs = run_len.size
    # Step 5: split wide runs into n = ceil(dtheta / max) equal angular parts (Fig. 4).
    n_parts = np.empty(n_runs, dtype=np.int64)
    part_base = np.empty(n_runs, dtype=np.int64)
    run_of_bin = np.full(n_bins, -1, dtype=np.int64)
    n_segs = 0
    per = bin_w / max_rad
    for r in range(n_runs):
        n_parts[r] = int(max(1.0, math.ceil(run_len[r] * per - _EPS)))
        part_base[r] = n_segs
        n_segs += n_parts[r]
        for j in range(run_len[r]):
            run_of_bin[(run_start[r] + j) % n_bins] = r
    seg_run = np.empty(n_segs, dtype=np.int64)
    seg_part = np.empty(n_segs, dtype=np.int64)
    for r in range(n_runs):
        for p in range(n_parts[r]):
            seg_run[part_base[r] + p] = r
            seg_part[part_base[r] + p] = p
    seg_of_cell = np.empty(n, dtype=np.int64)
    counts = np.zeros(n_segs, dtype=np.int64)
    sum_r = np.zeros(n_segs)
    sum_c = np.zeros(n_segs)
    for i in range(n):
        r = run_of_bin[bins[i]]
        # Offset of the cell inside its run, in bins: [0, run length).
        offset = (bins[i] - run_start[r]) % n_bins + frac[i]
        pc = n_parts[r]
        part = min(int(math.floor(offset * pc / run_len[r])), pc - 1)
        sid = part_base[r] + part
        seg_of_cell[i] = sid
        counts[sid] += 1
        sum_r[sid] += rows_i[i]
        sum_c[sid] += cols_i[i]
    # Step 6, Eq. 3: per segment, the cell nearest to the mean (row, col).
    rep = np.full(n_segs, -1, dtype=np.int64)
    best = np.full(n_segs, math.inf)
    for i in range(n):
        sid = seg_of_cell[i]
        k = max(counts[sid], 1)
        er = rows_i[i] - sum_r[sid] / k
        ec = cols_i[i] - sum_c[sid] / k
        d2 = er * er + ec * ec
        if d2 < best[sid]:
            best[sid] = d2
            rep[sid] = i
    return seg_of_cell, counts, rep, seg_run, seg_part, run_start, run_len, n_parts


# ---------------------------------------------------------------------------- pipeline
def context_cells(config: FrontierConfig, resolution: float) -> int:
    """Cells beyond a region that steps 1-2 read on a grid of ``resolution`` metres: a map
    rendered this much larger than a grid gives, inside the grid, exactly the frontier of the
    larger map."""
    return _margin(config, resolution)


def lattice_offset(inner: GridFrame, outer: GridFrame) -> tuple[int, int]:
    """``(rows, cols)`` of ``inner``'s cell (0, 0) in ``outer``: same resolution, cell-aligned
    origins, and ``outer`` covering ``inner``; otherwise ``ValueError``."""
    res = inner.resolution
    if not math.isclose(outer.resolution, res, rel_tol=1e-9):
        raise ValueError(f"frames differ in resolution: {inner} vs {outer}")
    fc = (inner.origin[0] - outer.origin[0]) / res
    fr = (inner.origin[1] - outer.origin[1]) / res
    dr, dc = round(fr), round(fc)
    if abs(fr - dr) > 1e-6 or abs(fc - dc) > 1e-6:
        raise ValueError(f"frames are not on one cell lattice: {inner} vs {outer}")
    if (
        dr < 0
        or dc < 0
        or dr + inner.shape[0] > outer.shape[0]
        or dc + inner.shape[1] > outer.shape[1]
    ):
        raise ValueError(f"frame {outer} does not cover {inner}")
    return dr, dc


def detect_frontiers(
    current: OccupancyGrid,
    robot_xy: tuple[float, float],
    config: FrontierConfig,
    merged: OccupancyGrid | None = None,
) -> FrontierResult:
    """The whole sec. 3.1 pipeline on the current local map (steps 1-7).

    ``robot_xy`` is the robot's metric ``(x, y)`` in ``current``'s frame. ``merged`` (optional)
    is the merge of the current, parent and previous maps in the same frame as ``current``,
    over ``current``'s frame or a larger one on the same cell lattice (see
    :func:`lattice_offset`): the margin lets the merged map's frontier test see what the
    other maps know just beyond ``current``'s border. Without it there is no cross-check
    (``n_dropped_cross_check == 0``).
    """
    off = (0, 0)
    if merged is not None:
        off = lattice_offset(current.frame, merged.frame)
    crop = _detect(current, config, None)
    n_frontier = int(np.count_nonzero(crop.frontier))
    kept = crop.frontier
    if merged is not None and n_frontier > 0:
        # Step 3 on the crop: the merged map's frontier around the current frontier cells.
        roi = _bbox(kept.view(np.uint8))
        assert roi is not None
        r0, r1, c0, c1 = roi
        roi_grid = (r0 + crop.r0, r1 + crop.r0, c0 + crop.c0, c1 + crop.c0)
        roi_merged = (
            roi_grid[0] + off[0],
            roi_grid[1] + off[0],
            roi_grid[2] + off[1],
            roi_grid[3] + off[1],
        )
        kept = kept[r0:r1, c0:c1] & _detect(merged, config, roi_merged).frontier
        kept_r0, kept_c0 = roi_grid[0], roi_grid[2]
    else:
        kept_r0, kept_c0 = crop.r0, crop.c0
    n_dropped_cc = n_frontier - int(np.count_nonzero(kept))
    rows_i, cols_i = np.divmod(np.flatnonzero(kept), max(kept.shape[1], 1))
    segments, n_small, n_small_cells = _segment_cells(
        rows_i + kept_r0, cols_i + kept_c0, current.frame, robot_xy, config
    )
    mask = np.zeros(current.shape, dtype=bool)
    for s in segments:
        mask[s.cells[:, 0], s.cells[:, 1]] = True
    return FrontierResult(
        mask=mask,
        segments=segments,
        n_edge_cells=int(np.count_nonzero(crop.edge)),
        n_frontier_cells=n_frontier,
        n_dropped_cross_check=n_dropped_cc,
        n_dropped_small_segments=n_small,
        n_dropped_small_cells=n_small_cells,
    )
