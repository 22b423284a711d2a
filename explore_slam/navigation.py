"""Shortest collision-free paths for a circular robot on the estimated occupancy grids.

The paper moves the robot between frontier nodes along the shortest path in the local
(merged) map and stores that path length as the predicted edge ``Edge-`` (Table 1); the
SF baseline (sec. 5) goes to the frontier with the shortest path on the global map. The
paper does not say how the path is computed; here it is an 8-connected Dijkstra over the
cells the robot's centre may occupy.

Everything works in one grid's own frame (see :mod:`explore_slam.grid`): cells are
``[row, col] = [y, x]``, distances in the field are in **cells** (a straight step costs 1,
a diagonal step ``sqrt(2)``), and metric results are in metres in the grid frame.

Pipeline of :func:`plan`:

1. :func:`traversable_mask`: known-free cells with the robot's clearance to occupied and
   unknown cells (the configuration space of the disc robot).
2. :func:`distance_field`: Dijkstra from the start cell (numba, bucket queue).
3. :func:`nearest_reachable`: the goal cell actually reached, within the goal tolerance.
4. :func:`extract_path`: descent over the field from the goal back to the start.
5. :func:`simplify`: drop intermediate cells while the straight segment stays traversable
   (exact supercover line check), giving the waypoints the robot drives.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from explore_slam.config import NavigationConfig
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

log = logging.getLogger(__name__)

SQRT2 = math.sqrt(2.0)
"""Cost of a diagonal step, in cells."""

START_SNAP_M = 1.0
"""A start cell that is not traversable (the robot ended up next to a wall after noise) is
replaced by the nearest traversable cell within this distance, metres."""

_DEFAULT_SNAP_CELLS = 20.0
"""Snap radius of :func:`distance_field` when called without one: 1 m at 0.05 m cells."""

_TIE_EPS = 1e-9
"""Slack on clearance thresholds (in cells^2), so that a clearance of exactly
``radius + margin`` counts as enough despite the decimal rounding of metres / resolution."""


# --------------------------------------------------------------------------- mask


_DILATE_MAX_CELLS = 10
"""Up to this disc radius (cells) :func:`clear_of` dilates the cells to keep away from by the
disc; beyond it one exact distance transform is cheaper (measured: at a 4-cell radius the
dilation takes a tenth of the transform's time, at 14 cells as long)."""


@functools.lru_cache(maxsize=64)
def disc_offsets(k_min: int) -> np.ndarray:
    """uint8 ``(2r + 1, 2r + 1)`` kernel of the integer offsets ``(di, dj)`` with ``di^2 + dj^2
    < k_min`` (centred): the cells nearer than ``sqrt(k_min)`` to the centre cell. Made once
    per ``k_min`` (a run asks for the same few every step) and read-only."""
    r = math.isqrt(max(k_min - 1, 0))
    ii, jj = np.mgrid[-r : r + 1, -r : r + 1]
    disc = np.ascontiguousarray((ii * ii + jj * jj < k_min).astype(np.uint8))
    disc.flags.writeable = False
    return disc


def clear_of(source_is_zero: np.ndarray, need_cells: float) -> np.ndarray:
    """Bool mask: cells whose centre is at least ``need_cells`` from every zero cell's centre.

    ``source_is_zero`` is uint8 ``(rows, cols)`` with 0 on the cells to keep away from
    (cells outside the array are not among them). Centres lie on the integer lattice, so
    the test is ``k >= k_min`` on integer squared distances ``k``, with ``k_min = ceil(need^2)``:
    a cell fails when a zero cell lies within the disc of the offsets ``k < k_min``. Small
    discs dilate the zero cells by that disc (:func:`disc_offsets`); large ones compare the
    exact Euclidean distance transform by its square: ``d^2 >= k_min - 1/2`` holds for the
    transform's ``d ~ sqrt(k)`` (float32, an ulp either way) exactly when ``k >= k_min``,
    where ``d >= sqrt(k_min)`` would not (OpenCV's ``sqrt(37)`` is an ulp below NumPy's).
    Both give the same mask.
    """
    if need_cells <= 0.0:
        return np.ones(source_is_zero.shape, dtype=bool)
    k_min = math.ceil(need_cells * need_cells - _TIE_EPS)
    if k_min <= 1:
        return source_is_zero != 0
    if math.isqrt(k_min - 1) <= _DILATE_MAX_CELLS:
        zero = (source_is_zero == 0).view(np.uint8)
        near = cv2.dilate(zero, disc_offsets(k_min), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        return np.asarray(near == 0)
    d = cv2.distanceTransform(source_is_zero, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(d.astype(np.float64) ** 2 >= k_min - 0.5)


def traversable_mask(
    tristate: np.ndarray,
    resolution: float,
    robot_radius_m: float,
    config: NavigationConfig,
) -> np.ndarray:
    """Cells the robot's centre may occupy: bool ``(rows, cols)``.

    ``tristate`` is int8 ``(rows, cols)`` with :data:`~explore_slam.grid.UNKNOWN` (-1),
    :data:`~explore_slam.grid.FREE` (0) and :data:`~explore_slam.grid.OCCUPIED` (1);
    ``resolution`` is the cell size in metres. A cell is traversable when it is known
    free, the distance from its centre to the nearest occupied cell's centre minus half a
    cell is at least ``robot_radius_m + config.clearance_margin_m``, and the same
    distance to the nearest unknown cell is at least ``config.unknown_clearance_m``
    (cells outside the grid count as unknown). Distances come from the exact Euclidean
    distance transform (``cv2.DIST_MASK_PRECISE``); the half cell makes the test
    conservative with respect to the cells' extent.
    """
    tristate = np.asarray(tristate)
    if tristate.ndim != 2:
        raise ValueError(f"tristate must be 2-D, got shape {tristate.shape}")
    if resolution <= 0.0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    free = tristate == FREE
    need_occ = (robot_radius_m + config.clearance_margin_m) / resolution + 0.5
    out = free & clear_of((tristate != OCCUPIED).astype(np.uint8), need_occ)
    if config.unknown_clearance_m > 0.0:
        need_unk = config.unknown_clearance_m / resolution + 0.5
        known = np.zeros((tristate.shape[0] + 2, tristate.shape[1] + 2), dtype=np.uint8)
        known[1:-1, 1:-1] = tristate != UNKNOWN  # the zero border: outside is unknown
        out &= clear_of(known, need_unk)[1:-1, 1:-1]
    return np.ascontiguousarray(out)


# --------------------------------------------------------------------------- Dijkstra


_N_BUCKETS = 4
"""Ring of distance buckets of width 1 cell. While bucket ``k`` is settled, new labels lie in
``[k + 1, k + 1 + sqrt(2))``, i.e. buckets ``k + 1`` and ``k + 2``; 4 slots index by ``& 3``."""


@numba.njit(cache=True, nogil=True)
def _dijkstra(
    trav: np.ndarray,
    starts: np.ndarray,
    start_costs: np.ndarray,
    max_cost: float,
    dist: np.ndarray,
) -> None:
    """8-connected Dijkstra from the flat cell indices ``starts`` (int64 ``(k,)``) with the
    initial costs ``start_costs`` (float64 ``(k,)``, each below the smallest plus one).

    ``trav`` bool and ``dist`` float64 are C-contiguous ``(rows, cols)``; ``dist`` comes
    prefilled with inf and is written in place (cells). A diagonal step needs both side
    cells traversable (no corner cutting); nothing beyond ``max_cost`` is labelled.

    The priority queue is a ring of buckets of width 1 = the smallest edge cost (Dial 1969;
    Dinitz 1978): a cell in bucket ``floor(d) = k`` can only be improved through a cell of
    distance ``< d - 1 < k``, so every cell of the lowest bucket is final and the buckets
    are settled in order, each in insertion order. The labels are bit-identical to a
    binary-heap Dijkstra (each is ``min fl(d[u] + w)`` over its lower neighbours) at about
    a third of the time, since a heap's sift comparisons mispredict.
    """
    rows, cols = trav.shape
    t = trav.ravel()
    d = dist.ravel()
    cap = 1024
    while cap < 2 * starts.shape[0] + 16:
        cap *= 2
    buckets = np.empty((_N_BUCKETS, cap), dtype=np.int64)
    counts = np.zeros(_N_BUCKETS, dtype=np.int64)
    done = np.zeros(rows * cols, dtype=np.bool_)
    if starts.shape[0] == 0:
        return
    k = int(start_costs.min())
    pending = 0
    for j in range(starts.shape[0]):
        u = starts[j]
        if start_costs[j] < d[u]:
            d[u] = start_costs[j]
            bb = int(start_costs[j]) & 3
            buckets[bb, counts[bb]] = u
            counts[bb] += 1
            pending += 1
    sq2 = math.sqrt(2.0)
    while pending > 0:
        b = k & 3
        b1 = (k + 1) & 3
        b2 = (k + 2) & 3
        i = 0
        while i < counts[b]:
            u = buckets[b, i]
            i += 1
            if done[u]:  # a duplicate entry (label improved within a later bucket)
                continue
            done[u] = True
            du = d[u]
            if counts[b1] + 8 > cap or counts[b2] + 8 > cap:
                grown = np.empty((_N_BUCKETS, 2 * cap), dtype=np.int64)
                grown[:, :cap] = buckets
                buckets = grown
                cap *= 2
            r = u // cols
            c = u - r * cols
            up = r > 0 and t[u - cols]
            down = r < rows - 1 and t[u + cols]
            left = c > 0 and t[u - 1]
            right = c < cols - 1 and t[u + 1]
            nd = du + 1.0
            if nd <= max_cost:
                bb = int(nd) & 3
                if up and nd < d[u - cols]:
                    d[u - cols] = nd
                    buckets[bb, counts[bb]] = u - cols
                    counts[bb] += 1
                if down and nd < d[u + cols]:
                    d[u + cols] = nd
                    buckets[bb, counts[bb]] = u + cols
                    counts[bb] += 1
                if left and nd < d[u - 1]:
                    d[u - 1] = nd
                    buckets[bb, counts[bb]] = u - 1
                    counts[bb] += 1
                if right and nd < d[u + 1]:
                    d[u + 1] = nd
                    buckets[bb, counts[bb]] = u + 1
                    counts[bb] += 1
            nd = du + sq2
            if nd <= max_cost:
                bb = int(nd) & 3
                v = u - cols - 1
                if up and left and t[v] and nd < d[v]:
                    d[v] = nd
                    buckets[bb, counts[bb]] = v
                    counts[bb] += 1
                v = u - cols + 1
                if up and right and t[v] and nd < d[v]:
                    d[v] = nd
                    buckets[bb, counts[bb]] = v
                    counts[bb] += 1
                v = u + cols - 1
                if down and left and t[v] and nd < d[v]:
                    d[v] = nd
                    buckets[bb, counts[bb]] = v
                    counts[bb] += 1
                v = u + cols + 1
                if down and right and t[v] and nd < d[v]:
                    d[v] = nd
                    buckets[bb, counts[bb]] = v
                    counts[bb] += 1
        counts[b] = 0
        pending = counts[0] + counts[1] + counts[2] + counts[3]
        k += 1


def _snap_start(
    traversable: np.ndarray,
    start: tuple[int, int],
    radius_cells: float,
    occupied: np.ndarray | None = None,
    reach_cells: float = 0.0,
) -> tuple[tuple[int, int], float] | None:
    """The nearest traversable cell within ``radius_cells`` of ``start`` and its distance.

    Distances are between cell centres, in cells; ties go to the first cell in row-major
    order. ``start`` may lie outside the grid. ``None`` when there is no such cell.

    With ``occupied`` (bool, the grid's shape), the nearest such cell the straight hop to
    which is clear (:func:`_hop_clear`, ``reach_cells``) is taken first; only when the hop
    to every one of them comes nearer to a wall than that, the nearest all the same.
    """
    rows, cols = traversable.shape
    sr, sc = int(start[0]), int(start[1])
    if _passes(traversable, (sr, sc)):
        return (sr, sc), 0.0
    if radius_cells < 1.0:
        return None
    reach = math.floor(radius_cells)
    r0, r1 = max(0, sr - reach), min(rows, sr + reach + 1)
    c0, c1 = max(0, sc - reach), min(cols, sc + reach + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    rr, cc = np.nonzero(traversable[r0:r1, c0:c1])
    if rr.size == 0:
        return None
    d2 = (rr + r0 - sr) ** 2 + (cc + c0 - sc) ** 2
    within = np.flatnonzero(d2 <= radius_cells * radius_cells + _TIE_EPS)
    if within.size == 0:
        return None
    nearest = within[np.argsort(d2[within], kind="stable")]
    pick = int(nearest[0])
    if occupied is not None:
        occ = np.ascontiguousarray(occupied, dtype=np.bool_)
        for i in nearest.tolist():
            if _hop_clear(occ, sr, sc, int(rr[i] + r0), int(cc[i] + c0), float(reach_cells)):
                pick = i
                break
    return (int(rr[pick] + r0), int(cc[pick] + c0)), math.sqrt(float(d2[pick]))


@numba.njit(cache=True, nogil=True)
def _hop_clear(occupied: np.ndarray, r0: int, c0: int, r1: int, c1: int, reach: float) -> bool:
    """Whether the straight hop between the centres of cells ``(r0, c0)`` and ``(r1, c1)``
    keeps the robot's centre ``reach`` cells or more from every occupied cell it comes any
    nearer to: the motion guard's rule (``explorer.blocked_by``), on the map. A hop away
    from a wall the robot stands too near is clear; one past a jamb's end is not.

    The distance to an occupied cell is from its centre, less half a cell (as the masks
    measure it, :func:`traversable_mask`)."""
    rows, cols = occupied.shape
    pad = int(math.ceil(reach)) + 1
    lo_r, hi_r = max(0, min(r0, r1) - pad), min(rows, max(r0, r1) + pad + 1)
    lo_c, hi_c = max(0, min(c0, c1) - pad), min(cols, max(c0, c1) + pad + 1)
    dr, dc = float(r1 - r0), float(c1 - c0)
    length2 = dr * dr + dc * dc
    for r in range(lo_r, hi_r):
        for c in range(lo_c, hi_c):
            if not occupied[r, c]:
                continue
            pr, pc = float(r - r0), float(c - c0)
            t = 0.0
            if length2 > 0.0:
                t = min(1.0, max(0.0, (pr * dr + pc * dc) / length2))
            qr, qc = pr - t * dr, pc - t * dc
            d = math.sqrt(qr * qr + qc * qc) - 0.5
            if d < reach and d < math.sqrt(pr * pr + pc * pc) - 0.5 - 1e-9:
                return False
    return True


def tight_margin_m(resolution: float) -> float:
    """The least clearance margin a plan may keep, metres: half a cell diagonal.

    A mask measures clearance from cell centres (to an occupied cell's centre, minus half a
    cell), while the robot's centre on a straight segment between traversable cells strays
    up to half a cell diagonal from the centres it crosses; this margin keeps its disc off
    the occupied cells' squares all the same.
    """
    return resolution / math.sqrt(2.0)


def hop_reach_cells(robot_radius_m: float, resolution: float) -> float:
    """How far, in cells, the hop off a start the masks do not pass must keep the robot's
    centre from the walls it comes nearer to (:func:`_snap_start`): its radius and the least
    margin a plan keeps (:func:`tight_margin_m`)."""
    return (robot_radius_m + tight_margin_m(resolution)) / resolution


def distance_field(
    traversable: np.ndarray,
    start: tuple[int, int],
    max_cost_cells: float = math.inf,
    *,
    snap_radius_cells: float = _DEFAULT_SNAP_CELLS,
    occupied: np.ndarray | None = None,
    hop_reach_cells: float = 0.0,
) -> np.ndarray:
    """Shortest 8-connected path lengths from ``start``, float64 ``(rows, cols)``, in cells.

    ``traversable`` is bool ``(rows, cols)``; ``start`` is ``(row, col)``. Steps cost 1
    (straight) and ``sqrt(2)`` (diagonal); a diagonal step is allowed only when both cells
    beside it are traversable (no cutting a blocked corner). Cells not reachable over
    traversable cells, or farther than ``max_cost_cells``, are ``inf``.

    If the start cell is not traversable (or outside the grid), the search starts from the
    nearest traversable cell within ``snap_radius_cells`` (``plan`` passes 1 m worth of
    cells, :data:`START_SNAP_M`) with that hop's straight-line length as its initial
    distance; the start cell itself then stays ``inf``. With no such cell, all ``inf``. With
    ``occupied`` (bool, the grid's shape) that cell is the nearest whose hop keeps
    ``hop_reach_cells`` off the walls it comes nearer to, if one does (:func:`_snap_start`):
    the robot's guard refuses a hop that grazes a jamb, and would refuse it at every step.
    """
    trav = np.ascontiguousarray(traversable, dtype=np.bool_)
    if trav.ndim != 2:
        raise ValueError(f"traversable must be 2-D, got shape {trav.shape}")
    dist = np.full(trav.shape, np.inf, dtype=np.float64)
    snapped = _snap_start(trav, start, snap_radius_cells, occupied, hop_reach_cells)
    if snapped is None:
        return dist
    (sr, sc), hop = snapped
    if hop > max_cost_cells:
        return dist
    _dijkstra(
        trav,
        np.array([sr * trav.shape[1] + sc], dtype=np.int64),
        np.array([hop], dtype=np.float64),
        float(max_cost_cells),
        dist,
    )
    return dist


def free_distance(
    free: np.ndarray, sources: np.ndarray, max_cost_cells: float = math.inf
) -> np.ndarray:
    """Shortest 8-connected lengths over ``free`` cells from the nearest of ``sources``.

    ``free`` is bool ``(rows, cols)``; ``sources`` is int ``(k, 2)`` ``[row, col]`` (cells
    outside the grid or not free are ignored). Returns float64 ``(rows, cols)`` in cells,
    ``inf`` beyond ``max_cost_cells`` or where no source connects; steps as in
    :func:`distance_field` (no corner cutting), all sources at distance 0.
    """
    fr = np.ascontiguousarray(free, dtype=np.bool_)
    if fr.ndim != 2:
        raise ValueError(f"free must be 2-D, got shape {fr.shape}")
    dist = np.full(fr.shape, np.inf, dtype=np.float64)
    src = np.asarray(sources, dtype=np.int64).reshape(-1, 2)
    rows, cols = fr.shape
    ok = (src[:, 0] >= 0) & (src[:, 0] < rows) & (src[:, 1] >= 0) & (src[:, 1] < cols)
    src = src[ok]
    src = src[fr[src[:, 0], src[:, 1]]]
    if len(src) == 0 or max_cost_cells < 0.0:
        return dist
    flat = np.unique(src[:, 0] * cols + src[:, 1])
    _dijkstra(fr, flat, np.zeros(len(flat)), float(max_cost_cells), dist)
    return dist


# --------------------------------------------------------------------------- goal, path


def nearest_reachable(
    dist: np.ndarray, goal: tuple[int, int], radius_cells: float
) -> tuple[int, int] | None:
    """The reachable cell (finite ``dist``) within ``radius_cells`` of ``goal`` closest to it.

    Distances to the goal are between cell centres, in cells; ties go to the smaller
    ``dist`` (then the first in row-major order). ``goal`` may lie outside the grid.
    ``None`` when no reachable cell is that close.
    """
    rows, cols = dist.shape
    gr, gc = int(goal[0]), int(goal[1])
    reach = math.floor(max(radius_cells, 0.0))
    r0, r1 = max(0, gr - reach), min(rows, gr + reach + 1)
    c0, c1 = max(0, gc - reach), min(cols, gc + reach + 1)
    if r0 >= r1 or c0 >= c1:
        return None
    window = dist[r0:r1, c0:c1]
    rr, cc = np.nonzero(np.isfinite(window))
    if rr.size == 0:
        return None
    d2 = (rr + r0 - gr) ** 2 + (cc + c0 - gc) ** 2
    ok = d2 <= radius_cells * radius_cells + _TIE_EPS
    if not np.any(ok):
        return None
    rr, cc, d2 = rr[ok], cc[ok], d2[ok]
    # lexsort: last key is primary; stable, so row-major order breaks the remaining ties.
    i = int(np.lexsort((window[rr, cc], d2))[0])
    return int(rr[i] + r0), int(cc[i] + c0)


@numba.njit(cache=True, nogil=True)
def _descend(dist: np.ndarray, gr: int, gc: int) -> np.ndarray:
    rows, cols = dist.shape
    # Every step costs at least 1, so the path has at most floor(dist[goal]) + 1 cells.
    cap = math.floor(dist[gr, gc]) + 1
    out = np.empty((cap, 2), dtype=np.int64)
    sq2 = math.sqrt(2.0)
    r, c = gr, gc
    out[0, 0] = r
    out[0, 1] = c
    k = 1
    while k < cap:
        here = dist[r, c]
        best = np.inf
        br, bc = -1, -1
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                if dr == 0 and dc == 0:
                    continue
                nr, nc = r + dr, c + dc
                if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                    continue
                dn = dist[nr, nc]
                if not dn < here:
                    continue
                if dr != 0 and dc != 0:
                    # The field has the same corner rule: both side cells must be reached.
                    if not (np.isfinite(dist[r, nc]) and np.isfinite(dist[nr, c])):
                        continue
                    cand = dn + sq2
                else:
                    cand = dn + 1.0
                if cand < best:
                    best = cand
                    br, bc = nr, nc
        if br < 0:
            break
        r, c = br, bc
        out[k, 0] = r
        out[k, 1] = c
        k += 1
    return out[:k][::-1].copy()


def extract_path(dist: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Cells ``(k, 2)`` int64 ``[row, col]`` from the field's source to ``goal``.

    Descent over the field ``dist`` (from :func:`distance_field`): from the goal, each step
    goes to the lower neighbour through which the goal side is reached at the smallest
    ``dist[neighbour] + step cost``; on a Dijkstra field that is exactly ``dist`` of the
    current cell, so the path length equals ``dist[goal]``. (Taking simply the neighbour
    with the smallest ``dist`` can pick a diagonal that is longer.) Consecutive cells are
    8-neighbours and no step cuts a blocked corner. The first cell is the field's source
    (the start, or the cell it was snapped to). Raises ``ValueError`` if ``goal`` is
    outside the grid or unreachable.
    """
    dist = np.ascontiguousarray(dist, dtype=np.float64)
    gr, gc = int(goal[0]), int(goal[1])
    if not (0 <= gr < dist.shape[0] and 0 <= gc < dist.shape[1]):
        raise ValueError(f"goal {goal} lies outside the grid {dist.shape}")
    if not np.isfinite(dist[gr, gc]):
        raise ValueError(f"goal {goal} is not reachable")
    return _descend(dist, gr, gc)


# --------------------------------------------------------------------------- simplify


@numba.njit(cache=True, nogil=True)
def _segment_clear(trav: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:
    """True when every cell the segment between the two cell centres touches is traversable.

    Exact supercover walk in integer arithmetic: the next crossing is of a vertical grid
    line when ``(1 + 2 ix) * ny < (1 + 2 iy) * nx``; through a grid vertex, both cells
    beside it are checked as well.
    """
    rows, cols = trav.shape
    dc = c1 - c0
    dr = r1 - r0
    nx = abs(dc)
    ny = abs(dr)
    sx = 1 if dc > 0 else -1
    sy = 1 if dr > 0 else -1
    r, c = r0, c0
    if r < 0 or r >= rows or c < 0 or c >= cols or not trav[r, c]:
        return False
    ix = 0
    iy = 0
    while ix < nx or iy < ny:
        t = (1 + 2 * ix) * ny - (1 + 2 * iy) * nx
        if t == 0:
            ca = c + sx
            rb = r + sy
            if ca < 0 or ca >= cols or not trav[r, ca]:
                return False
            if rb < 0 or rb >= rows or not trav[rb, c]:
                return False
            r = rb
            c = ca
            ix += 1
            iy += 1
        elif t < 0:
            c += sx
            ix += 1
        else:
            r += sy
            iy += 1
        if r < 0 or r >= rows or c < 0 or c >= cols or not trav[r, c]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _simplify(path: np.ndarray, trav: np.ndarray) -> np.ndarray:
    k = path.shape[0]
    keep = np.empty(k, dtype=np.int64)
    keep[0] = 0
    m = 1
    i = 0
    while i < k - 1:
        j = i + 1
        while j + 1 < k and _segment_clear(
            trav, path[i, 0], path[i, 1], path[j + 1, 0], path[j + 1, 1]
        ):
            j += 1
        keep[m] = j
        m += 1
        i = j
    out = np.empty((m, 2), dtype=np.int64)
    for q in range(m):
        out[q, 0] = path[keep[q], 0]
        out[q, 1] = path[keep[q], 1]
    return out


def segment_clear(traversable: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True when the straight segment between the centres of cells ``a`` and ``b``
    (``(row, col)``) touches only traversable cells (exact supercover, vertices included)."""
    trav = np.ascontiguousarray(traversable, dtype=np.bool_)
    return bool(_segment_clear(trav, int(a[0]), int(a[1]), int(b[0]), int(b[1])))


def simplify(path_rc: np.ndarray, traversable: np.ndarray) -> np.ndarray:
    """Waypoint cells ``(m, 2)`` int64 from a cell path ``(k, 2)`` ``[row, col]``.

    Greedy string pulling: from each kept cell, skip ahead to the farthest path cell whose
    straight segment (between cell centres) touches only traversable cells, by the exact
    supercover check of :func:`segment_clear`. The first and last cells are always kept.
    """
    path = np.ascontiguousarray(path_rc, dtype=np.int64).reshape(-1, 2)
    if path.shape[0] <= 2:
        return path.copy()
    return _simplify(path, np.ascontiguousarray(traversable, dtype=np.bool_))


# --------------------------------------------------------------------------- plan


@dataclass(frozen=True, eq=False)
class Path:
    """A planned path in one grid's frame."""

    waypoints_xy: np.ndarray
    """``(m, 2)`` metres ``[x, y]``, grid frame, cell centres; the first is the start cell's
    centre, the last the goal cell's; straight segments between them touch only traversable
    cells (except the hop off a non-traversable start)."""
    cells: np.ndarray
    """``(k, 2)`` int64 ``[row, col]``: the full cell path, start cell to goal cell. When the
    start cell was not traversable, ``cells[0]`` is the start cell and ``cells[1]`` the
    traversable cell it was snapped to (a straight hop of up to :data:`START_SNAP_M`)."""
    length_m: float
    """Dijkstra distance of the goal cell times the resolution, metres (includes the hop)."""
    goal_rc: tuple[int, int]
    """The goal cell actually reached (within the goal tolerance of the asked goal)."""


def reachable_goal(
    dist: np.ndarray,
    free: np.ndarray,
    goal: tuple[int, int],
    radius_cells: float,
) -> tuple[int, int] | None:
    """The reachable cell nearest to ``goal`` through known-free space, within ``radius_cells``.

    Distances to the goal are measured over ``free`` cells (8-connected, no clearance), so a
    goal seen through a door is approached through the door, never from behind its wall;
    ties go to the smaller ``dist``. Falls back to :func:`nearest_reachable` (straight-line
    distance) when the goal cell is not free.
    """
    rows, cols = free.shape
    r, c = goal
    if not (0 <= r < rows and 0 <= c < cols) or not free[r, c]:
        return nearest_reachable(dist, goal, radius_cells)
    return reachable_near(dist, free, np.array([goal]), radius_cells)


def reachable_near(
    dist: np.ndarray,
    free: np.ndarray,
    cells: np.ndarray,
    radius_cells: float,
) -> tuple[int, int] | None:
    """The reachable cell nearest to any of ``cells`` through known-free space.

    ``dist`` is the robot's field (:func:`distance_field`), ``free`` bool ``(rows, cols)``,
    ``cells`` int ``(k, 2)`` ``[row, col]`` (those not free are ignored). The distance to
    the cells is :func:`free_distance`, at most ``radius_cells``; ties go to the smaller
    ``dist``. ``None`` if no reachable cell is that close.
    """
    src = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    r0, c0 = 0, 0
    if math.isfinite(radius_cells) and len(src):
        # A step costs at least a cell, so nothing farther than the radius from every cell
        # along a row or column is within it: only the box that far around them is searched
        # (the same cells, in the same order, as searching the whole grid).
        reach = math.floor(max(radius_cells, 0.0)) + 1
        r0, c0 = max(int(src[:, 0].min()) - reach, 0), max(int(src[:, 1].min()) - reach, 0)
        r1 = min(int(src[:, 0].max()) + reach + 1, free.shape[0])
        c1 = min(int(src[:, 1].max()) + reach + 1, free.shape[1])
        if r0 >= r1 or c0 >= c1:
            return None
        free, dist = free[r0:r1, c0:c1], dist[r0:r1, c0:c1]
        src = src - (r0, c0)
    cols = free.shape[1]
    to_goal = free_distance(free, src, max_cost_cells=radius_cells)
    cand = np.isfinite(to_goal) & np.isfinite(dist)
    if not cand.any():
        return None
    idx = np.flatnonzero(cand)
    g = to_goal.ravel()[idx]
    d = dist.ravel()[idx]
    best = idx[np.lexsort((d, g))[0]]
    return (r0 + int(best // cols), c0 + int(best % cols))


def goal_radii(config: NavigationConfig, resolution: float) -> list[float]:
    """The goal tolerances to try in turn, in cells: ``goal_tolerance_m``, then
    ``fallback_goal_tolerance_m`` if it is wider."""
    radii = [config.goal_tolerance_m / resolution]
    if config.fallback_goal_tolerance_m > config.goal_tolerance_m:
        radii.append(config.fallback_goal_tolerance_m / resolution)
    return radii


def _path_to(
    grid: OccupancyGrid,
    dist: np.ndarray,
    trav: np.ndarray,
    start_rc: tuple[int, int],
    goal_xy: tuple[float, float],
    config: NavigationConfig,
    free: np.ndarray | None = None,
    region_xy: np.ndarray | None = None,
) -> Path | None:
    goal_cell = grid.frame.xy_to_cell(np.asarray(goal_xy, dtype=float))[0]
    goal = (int(goal_cell[0]), int(goal_cell[1]))
    if free is None:
        free = grid.free_mask()
    region = None
    if region_xy is not None and len(region_xy):
        region = grid.frame.xy_to_cell(np.asarray(region_xy, dtype=float).reshape(-1, 2))
    # Goal stages, nearest first: the goal within the tolerance; any cell of its region
    # (a frontier segment) within it; then the same within the wider fallback tolerance.
    # A frontier seen through a door at a slant is a thin strip whose representative can
    # lie far inside the room while the strip's own cells reach back to the door.
    goal_rc = None
    for radius in goal_radii(config, grid.resolution):
        goal_rc = reachable_goal(dist, free, goal, radius)
        if goal_rc is None and region is not None:
            goal_rc = reachable_near(dist, free, region, radius)
        if goal_rc is not None:
            break
    if goal_rc is None:
        return None
    cells = extract_path(dist, goal_rc)
    if (int(cells[0, 0]), int(cells[0, 1])) != start_rc:
        cells = np.vstack([np.asarray([start_rc], dtype=np.int64), cells])
    waypoints = simplify(cells, trav)
    return Path(
        waypoints_xy=grid.frame.cell_to_xy(waypoints),
        cells=cells,
        length_m=float(dist[goal_rc]) * grid.resolution,
        goal_rc=goal_rc,
    )


def _field(
    grid: OccupancyGrid,
    start_xy: tuple[float, float],
    robot_radius_m: float,
    config: NavigationConfig,
    traversable: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    if traversable is None:
        trav = traversable_mask(grid.tristate(), grid.resolution, robot_radius_m, config)
    else:
        trav = np.ascontiguousarray(traversable, dtype=np.bool_)
        if trav.shape != grid.shape:
            raise ValueError(f"traversable shape {trav.shape} does not match grid {grid.shape}")
    sc = grid.frame.xy_to_cell(np.asarray(start_xy, dtype=float))[0]
    start_rc = (int(sc[0]), int(sc[1]))
    dist = distance_field(
        trav,
        start_rc,
        snap_radius_cells=START_SNAP_M / grid.resolution,
        occupied=None if _passes(trav, start_rc) else grid.occupied_mask(),
        hop_reach_cells=hop_reach_cells(robot_radius_m, grid.resolution),
    )
    return trav, dist, start_rc


def _passes(traversable: np.ndarray, rc: tuple[int, int]) -> bool:
    """Whether cell ``rc`` lies in the grid and is traversable (no hop off it is needed)."""
    rows, cols = traversable.shape
    return 0 <= rc[0] < rows and 0 <= rc[1] < cols and bool(traversable[rc])


def plan(
    grid: OccupancyGrid,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    robot_radius_m: float,
    config: NavigationConfig,
    traversable: np.ndarray | None = None,
    region_xy: np.ndarray | None = None,
) -> Path | None:
    """The shortest collision-free path from ``start_xy`` to ``goal_xy`` (metres, grid frame).

    Uses ``traversable`` (bool, the grid's shape) if given, else
    :func:`traversable_mask` of the grid's tri-state for a disc of ``robot_radius_m``.
    The goal cell reached is the reachable cell nearest to the goal through known-free
    space within ``config.goal_tolerance_m``; failing that, the one nearest to any point
    of ``region_xy`` (``(k, 2)`` metres, grid frame: the goal's frontier segment) within
    it; failing both, the same within ``config.fallback_goal_tolerance_m``. ``None`` when
    no such cell is reachable.
    """
    trav, dist, start_rc = _field(grid, start_xy, robot_radius_m, config, traversable)
    return _path_to(grid, dist, trav, start_rc, goal_xy, config, region_xy=region_xy)


def plan_many(
    grid: OccupancyGrid,
    start_xy: tuple[float, float],
    goals_xy: list[tuple[float, float]],
    robot_radius_m: float,
    config: NavigationConfig,
    regions_xy: list[np.ndarray | None] | None = None,
    traversable: np.ndarray | None = None,
) -> list[Path | None]:
    """:func:`plan` to each of ``goals_xy`` from one start, sharing one mask and one field.

    ``regions_xy`` (optional, one entry per goal) are the goals' regions as in
    :func:`plan`; ``traversable`` as in :func:`plan`. Returns one entry per goal, in order
    (``None`` where unreachable); used for the predicted edges ``Edge-`` of all children at
    once (Table 1).
    """
    if regions_xy is not None and len(regions_xy) != len(goals_xy):
        raise ValueError(f"{len(regions_xy)} regions for {len(goals_xy)} goals")
    trav, dist, start_rc = _field(grid, start_xy, robot_radius_m, config, traversable)
    free = grid.free_mask()
    regions = regions_xy if regions_xy is not None else [None] * len(goals_xy)
    return [
        _path_to(grid, dist, trav, start_rc, g, config, free, region)
        for g, region in zip(goals_xy, regions, strict=True)
    ]
