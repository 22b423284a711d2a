"""Scan-to-scan registration: point-to-line ICP between two raw laser scans.

The correlative matcher (:mod:`explore_slam.slam.scan_match`) finds where a scan lies in a
node's rasterised map over a wide window; its answer is only as fine as the map's cells
(about 0.01 rad in heading at 0.1 m cells). Each node keeps the scan its map was built from,
so two nodes that see the same walls can be registered point against point instead, from a
guess that is already close (the pose graph's prediction, or a correlative match): the
heading then comes out an order of magnitude finer, and the covariance from the normal
equations is honest about a corridor's degenerate direction (it is large along the corridor
and small across it), so a registration along a featureless corridor still constrains what
it can.

Point-to-line ICP (Chen & Medioni 1991; Censi, "An ICP variant using a point-to-line
metric", ICRA 2008): each point of the new scan is paired with its nearest reference point,
the residual is the distance to the reference point's local line (normal from the principal
axes of its neighbours), and Gauss-Newton with Huber weights solves for the pose. The pairing
distance shrinks from ``icp_max_distance_m`` to a few range sigmas over the iterations. It has
converged when its step is negligible, or when what still moves it (pairings that flip back
and forth as the pose moves by a millimetre) moves it by less than its own standard deviation.

The pairing and the iterations are compiled (numba): the reference points are hashed into a
square grid of ``CELL_M`` cells once per reference scan, and each nearest-neighbour query
visits rings of cells around its own until no closer point can lie farther out, so a
registration costs well under a millisecond.

Frames: ``points`` and ``reference`` are (n, 2) endpoints in metres, each in its own robot
frame; ``guess`` and the result are the new scan's pose in the reference scan's frame.
Covariances are in GTSAM's convention for ``Pose2`` (x, y in the new scan's frame, then
heading), as :meth:`explore_slam.slam.pose_graph.PoseGraph.add_loop` takes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numba
import numpy as np

from explore_slam.grid import finite_points

#: Neighbours (including the point) whose principal axes give a reference point's normal.
NORMAL_NEIGHBOURS = 6
#: A reference point's neighbourhood is a line when its smaller principal spread is at most
#: this fraction of the larger (standard deviations); corners and clutter get no normal.
LINE_FLATNESS = 0.3
#: Neighbourhoods wider than this (metres, farthest neighbour) are too sparse for a normal.
NORMAL_MAX_RADIUS_M = 0.5
#: Gauss-Newton iterations at most, and the step (metres / radians) below which it stops.
MAX_ITERATIONS = 30
CONVERGED_STEP = 1e-5
#: After the last iteration a step below this (metres / radians) still counts as converged.
SETTLED_STEP = 1e-3
#: So does an answer still moving (a last step, or a cycle of pairings) by at most this many
#: of its own standard deviations in each coordinate.
SETTLED_SIGMAS = 1.0
#: Standard deviation of the weak prior that bounds the covariance of unconstrained
#: directions (metres, or radians for the heading).
PRIOR_SIGMA = 1.0
#: A registration direction whose standard deviation exceeds the best one's by more than this
#: factor is degenerate (see :func:`without_degenerate`).
DEGENERATE_RATIO = 5.0
#: Huber threshold of the residuals, metres.
HUBER_M = 0.03
#: The pairing distance never shrinks below this many range sigmas (metres once multiplied).
MIN_PAIRING_SIGMAS = 5.0
#: Floor of the residual standard deviation that scales the covariance, metres, below any
#: real scanner's range noise: exact ranges (``noise: off``) of straight walls leave a zero
#: residual, which would make the information matrix infinite.
RESIDUAL_SIGMA_FLOOR_M = 1e-3
#: Side of the cells the reference points are hashed into, metres: about the beam spacing
#: at a few metres, so a converged query looks at its own cell and the eight around it.
CELL_M = 0.1
#: The hash grid has at most this many cells; a wider scan gets larger cells.
MAX_CELLS = 1 << 20

#: A :class:`PointIndex` as the compiled kernels take it: x0, y0, cell_m, rows, cols, start, order.
IndexTuple = tuple[float, float, float, int, int, np.ndarray, np.ndarray]

# Outcomes of the compiled iterations.
_OK = 0
_FEW_PAIRS = 1
_SINGULAR = 2


@dataclass(frozen=True, eq=False)
class IcpResult:
    """The outcome of :func:`register`."""

    pose: gtsam.Pose2
    """The new scan's pose in the reference scan's frame (metres, radians)."""
    covariance: np.ndarray
    """(3, 3) in GTSAM's convention (x, y in the new scan's frame, then heading)."""
    inlier_fraction: float
    """Fraction of the new scan's points paired within the final pairing distance."""
    rmse_m: float
    """RMS point-to-line distance of the paired points at ``pose``, metres."""
    n_pairs: int
    converged: bool
    """The last step was below ``CONVERGED_STEP`` (or ``SETTLED_STEP`` when out of
    iterations), or the answer still moves by less than ``SETTLED_SIGMAS`` of its standard
    deviation in every coordinate (see :func:`register`)."""


@dataclass(frozen=True, eq=False)
class PointIndex:
    """Points hashed into a square grid for nearest-neighbour queries: cell ``(row, col)``
    covers ``[x0 + col * cell_m, x0 + (col + 1) * cell_m) x [y0 + row * cell_m, ...)`` in the
    points' frame (metres); the indices of its points are ``order[start[k]:start[k + 1]]``
    with ``k = row * cols + col``."""

    x0: float
    y0: float
    cell_m: float
    rows: int
    cols: int
    start: np.ndarray
    """int64 (rows * cols + 1,) offsets into ``order``."""
    order: np.ndarray
    """int64 (m,) point indices sorted by cell."""

    @staticmethod
    def build(points: np.ndarray) -> PointIndex:
        """The index of ``points`` ((m, 2) finite, metres); an empty one for no points."""
        if len(points) == 0:
            return PointIndex(0.0, 0.0, CELL_M, 1, 1, np.zeros(2, np.int64), np.zeros(0, np.int64))
        lo = points.min(axis=0)
        span = points.max(axis=0) - lo
        cell = CELL_M
        while (int(span[0] / cell) + 1) * (int(span[1] / cell) + 1) > MAX_CELLS:
            cell *= 2.0
        cols, rows = int(span[0] / cell) + 1, int(span[1] / cell) + 1
        start, order = _hash_points(points, float(lo[0]), float(lo[1]), cell, rows, cols)
        return PointIndex(float(lo[0]), float(lo[1]), cell, rows, cols, start, order)


@dataclass(frozen=True, eq=False)
class ReferenceScan:
    """A reference scan prepared for :func:`register`: its points, their search index and
    their oriented line normals. Prepare once per scan that is registered against often."""

    points: np.ndarray
    """(m, 2) finite endpoints, metres, in the scan's robot frame."""
    index: PointIndex
    normals: np.ndarray
    """(m, 2) unit normals pointing toward the sensor (the origin)."""
    has_normal: np.ndarray
    """bool (m,): the point's neighbourhood is line-like and compact."""


def prepare(reference: np.ndarray) -> ReferenceScan:
    """The :class:`ReferenceScan` of ``reference`` ((m, 2) endpoints in metres)."""
    ref = finite_points(reference)
    index = PointIndex.build(ref)
    if len(ref) < 3:
        return ReferenceScan(ref, index, np.zeros_like(ref), np.zeros(len(ref), dtype=bool))
    normals, ok = line_normals(ref, index)
    return ReferenceScan(ref, index, normals, ok)


def line_normals(reference: np.ndarray, index: PointIndex) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (n, 2) of ``reference``'s local lines, pointing toward the sensor at the
    origin, and a bool (n,) of the points that have one (their neighbourhood is line-like and
    compact). ``index``: the :class:`PointIndex` of ``reference``. The principal axes of each
    2 x 2 neighbourhood covariance in closed form."""
    k = min(NORMAL_NEIGHBOURS, len(reference))
    normals = np.zeros((len(reference), 2))
    ok = np.zeros(len(reference), dtype=np.bool_)
    if k >= 3:
        _line_normals(reference, _index_args(index), k, normals, ok)
    return normals, ok


def register(
    points: np.ndarray,
    reference: np.ndarray | ReferenceScan,
    guess: gtsam.Pose2,
    max_distance_m: float,
    range_sigma_m: float,
) -> IcpResult | None:
    """Point-to-line ICP of ``points`` against ``reference`` from ``guess``.

    ``points`` (n, 2) and ``reference`` (m, 2, or prepared by :func:`prepare`): endpoints in
    metres in their own robot frames. ``max_distance_m``: pairing distance of the first
    iteration (the guess's expected error); ``range_sigma_m``: the sensor's range noise, which
    scales the covariance (floored by ``RESIDUAL_SIGMA_FLOOR_M``) and the smallest pairing
    distance. Returns None when either scan has too few points or too few pairs form
    (nothing to register).
    """
    pts = finite_points(points)
    prepared = reference if isinstance(reference, ReferenceScan) else prepare(reference)
    ref = prepared.points
    if len(pts) < 10 or len(ref) < 10:
        return None
    x = np.array([guess.x(), guess.y(), guess.theta()], dtype=np.float64)
    gate, floor = pairing_distances(max_distance_m, range_sigma_m)
    jtj = np.zeros((3, 3))
    # stats: sum of w * r^2, sum of r^2, number of pairs (of the last iteration).
    stats = np.zeros(3)
    span = np.zeros(3)
    status, converged = _iterate(
        pts,
        ref,
        prepared.normals,
        prepared.has_normal,
        _index_args(prepared.index),
        x,
        gate,
        floor,
        jtj,
        stats,
        span,
    )
    if status != _OK:
        return None
    n_pairs = int(stats[2])
    dof = max(n_pairs - 3, 1)
    sigma2 = max(float(stats[0]) / dof, max(range_sigma_m, RESIDUAL_SIGMA_FLOOR_M) ** 2)
    # A weak prior (PRIOR_SIGMA) bounds the covariance along directions the scans leave
    # unconstrained (along a featureless corridor), keeping the pose graph well conditioned.
    info = jtj / sigma2 + np.eye(3) / PRIOR_SIGMA**2
    try:
        cov_world = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    # Pairings that flip back and forth (a nearest neighbour that changes as the pose moves
    # by a millimetre) leave the answer moving in a cycle or by a last step above the fixed
    # bounds. Within ``SETTLED_SIGMAS`` of the registration's own standard deviation that is
    # settled: iterating on would move it by less than it is uncertain. The motion left is
    # added to the covariance.
    settled = bool(converged)
    if not settled and np.all(span <= SETTLED_SIGMAS * np.sqrt(np.diag(cov_world))):
        settled = True
        cov_world = cov_world + np.diag(0.25 * span**2)
    # From (x, y, theta) of the pose in the reference frame to GTSAM's tangent at the pose.
    c, s = math.cos(x[2]), math.sin(x[2])
    a_rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = a_rot @ cov_world @ a_rot.T
    return IcpResult(
        pose=gtsam.Pose2(float(x[0]), float(x[1]), float(x[2])),
        covariance=np.asarray(0.5 * (cov + cov.T)),
        inlier_fraction=n_pairs / len(pts),
        rmse_m=float(math.sqrt(stats[1] / n_pairs)),
        n_pairs=n_pairs,
        converged=settled,
    )


def pairing_distances(max_distance_m: float, range_sigma_m: float) -> tuple[float, float]:
    """``(first, floor)``: ICP's pairing distance at its first iteration and the smallest it
    shrinks to, metres (:data:`MIN_PAIRING_SIGMAS` range sigmas; the first is never below
    it)."""
    floor = MIN_PAIRING_SIGMAS * max(range_sigma_m, 1e-3)
    return max(max_distance_m, floor), floor


def _index_args(index: PointIndex) -> IndexTuple:
    """``index`` as the tuple the compiled kernels take."""
    return index.x0, index.y0, index.cell_m, index.rows, index.cols, index.start, index.order


# ---------------------------------------------------------------- compiled kernels


@numba.njit(cache=True, nogil=True)
def _hash_points(
    points: np.ndarray, x0: float, y0: float, cell: float, rows: int, cols: int
) -> tuple[np.ndarray, np.ndarray]:
    """Counting sort of ``points`` (m, 2) by cell: ``(start, order)`` of :class:`PointIndex`."""
    m = points.shape[0]
    key = np.empty(m, dtype=np.int64)
    start = np.zeros(rows * cols + 1, dtype=np.int64)
    for i in range(m):
        c = min(max(int((points[i, 0] - x0) / cell), 0), cols - 1)
        r = min(max(int((points[i, 1] - y0) / cell), 0), rows - 1)
        key[i] = r * cols + c
        start[key[i] + 1] += 1
    for k in range(rows * cols):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    order = np.empty(m, dtype=np.int64)
    for i in range(m):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return start, order


@numba.njit(cache=True, nogil=True, inline="always")
def _gap(q: float, lo: float, cell: float) -> float:
    """Distance from ``q`` to the interval ``[lo, lo + cell]``, less a nanometre, never
    negative: a lower bound of how far a point hashed into that cell lies (the hash's
    division may round a point just across the cell's edge)."""
    if q < lo:
        return max(lo - q - 1e-9, 0.0)
    if q > lo + cell:
        return max(q - lo - cell - 1e-9, 0.0)
    return 0.0


@numba.njit(cache=True, nogil=True, inline="always")
def _nearest(
    qx: float,
    qy: float,
    radius: float,
    points: np.ndarray,
    grid: IndexTuple,
    k: int,
    best_i: np.ndarray,
    best_d2: np.ndarray,
    inclusive: bool,
) -> int:
    """The ``k`` points nearest ``(qx, qy)`` within ``radius`` (metres; distance below it, or
    up to it when ``inclusive``), nearest first, into ``best_i`` / ``best_d2`` (squared
    distances); returns how many were found.

    Rings of cells around the query's own are visited outward: a point in ring ``r`` is more
    than ``(r - 1) * cell`` away along one axis, so the search ends once that exceeds the
    k-th distance found (or the radius)."""
    x0, y0, cell, rows, cols, start, order = grid
    if (
        qx < x0 - radius
        or qy < y0 - radius
        or qx > x0 + cols * cell + radius
        or qy > y0 + rows * cell + radius
    ):
        return 0
    r2 = radius * radius
    cq = int(math.floor((qx - x0) / cell))
    rq = int(math.floor((qy - y0) / cell))
    found = 0
    ring = 0
    while True:
        reach = (ring - 1) * cell
        if ring > 0 and reach > 0.0:
            if reach > radius:
                break
            if found == k and reach * reach >= best_d2[k - 1]:
                break
        for row in range(max(rq - ring, 0), min(rq + ring, rows - 1) + 1):
            edge = row == rq - ring or row == rq + ring
            step = 1 if edge else 2 * ring
            gy = _gap(qy, y0 + row * cell, cell)
            col = cq - ring
            while col <= cq + ring:
                if 0 <= col < cols:
                    # A cell no nearer than the radius, or than the k-th point found, holds
                    # no point that would be kept.
                    gx = _gap(qx, x0 + col * cell, cell)
                    g2 = gx * gx + gy * gy
                    if g2 > r2 or (found == k and g2 >= best_d2[k - 1]):
                        col += step
                        continue
                    cell_k = row * cols + col
                    for j in range(start[cell_k], start[cell_k + 1]):
                        p = order[j]
                        dx = points[p, 0] - qx
                        dy = points[p, 1] - qy
                        d2 = dx * dx + dy * dy
                        if d2 > r2 or (d2 == r2 and not inclusive):
                            continue
                        if found == k and d2 >= best_d2[k - 1]:
                            continue
                        # Insert into the sorted list of the best so far.
                        pos = found if found < k else k - 1
                        while pos > 0 and best_d2[pos - 1] > d2:
                            best_d2[pos] = best_d2[pos - 1]
                            best_i[pos] = best_i[pos - 1]
                            pos -= 1
                        best_d2[pos] = d2
                        best_i[pos] = p
                        if found < k:
                            found += 1
                col += step
        ring += 1
    return found


@numba.njit(cache=True, nogil=True)
def _line_normals(
    ref: np.ndarray,
    grid: IndexTuple,
    k: int,
    normals: np.ndarray,
    ok: np.ndarray,
) -> None:
    """Fills ``normals`` (m, 2) and ``ok`` (m,) (see :func:`line_normals`) from each point's
    ``k`` nearest neighbours (itself included) within ``NORMAL_MAX_RADIUS_M``."""
    best_i = np.empty(k, dtype=np.int64)
    best_d2 = np.empty(k)
    for i in range(ref.shape[0]):
        px, py = ref[i, 0], ref[i, 1]
        n = _nearest(px, py, NORMAL_MAX_RADIUS_M, ref, grid, k, best_i, best_d2, True)
        mx = 0.0
        my = 0.0
        for j in range(n):
            mx += ref[best_i[j], 0]
            my += ref[best_i[j], 1]
        mx /= k
        my /= k
        a = 0.0
        b = 0.0
        c = 0.0
        for j in range(n):
            ex = ref[best_i[j], 0] - mx
            ey = ref[best_i[j], 1] - my
            a += ex * ex
            b += ex * ey
            c += ey * ey
        a /= k
        b /= k
        c /= k
        # Major axis at angle phi = atan2(2b, a - c) / 2; the normal is perpendicular to it.
        phi = 0.5 * math.atan2(2.0 * b, a - c)
        nx, ny = -math.sin(phi), math.cos(phi)
        half = math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
        lo = math.sqrt(max(0.5 * (a + c) - half, 0.0))
        hi = math.sqrt(max(0.5 * (a + c) + half, 0.0))
        # Oriented toward the reference sensor (the origin): the side of the surface it saw.
        if nx * px + ny * py > 0.0:
            nx, ny = -nx, -ny
        normals[i, 0] = nx
        normals[i, 1] = ny
        # A neighbourhood short of k points within the radius is too sparse.
        ok[i] = n == k and lo <= LINE_FLATNESS * max(hi, 1e-12)


@numba.njit(cache=True, nogil=True)
def _solve3(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> bool:
    """``out = a^-1 b`` for a 3 x 3 ``a`` by Gaussian elimination with partial pivoting (``a``
    and ``b`` are overwritten); False if ``a`` is singular."""
    for col in range(3):
        piv = col
        for r in range(col + 1, 3):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if a[piv, col] == 0.0:
            return False
        if piv != col:
            for c in range(3):
                a[col, c], a[piv, c] = a[piv, c], a[col, c]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, 3):
            f = a[r, col] / a[col, col]
            for c in range(col, 3):
                a[r, c] -= f * a[col, c]
            b[r] -= f * b[col]
    for r in range(2, -1, -1):
        acc = b[r]
        for c in range(r + 1, 3):
            acc -= a[r, c] * out[c]
        out[r] = acc / a[r, r]
    return True


@numba.njit(cache=True, nogil=True)
def _iterate(
    pts: np.ndarray,
    ref: np.ndarray,
    normals: np.ndarray,
    has_normal: np.ndarray,
    grid: IndexTuple,
    x: np.ndarray,
    gate: float,
    floor: float,
    jtj: np.ndarray,
    stats: np.ndarray,
    span: np.ndarray,
    skip_cycles: bool = True,
) -> tuple[int, bool]:
    """Gauss-Newton with Huber weights from the pose ``x`` (3,) (updated in place).

    Each iteration pairs every point of ``pts`` at the current pose with its nearest
    reference point within the pairing distance ``gate`` (metres) and keeps the pair if that
    point has a normal and the sensor stands on the side of the surface the reference saw;
    the distance then shrinks by 0.7 down to ``floor``. Fills ``jtj`` (3, 3, weighted normal
    equations) and ``stats`` (sum of w r^2, sum of r^2, pairs) of the last iteration, and
    ``span`` (3,) with how far the answer is still moving: the size of the last step in
    each coordinate, or over a cycle (below) the range of the poses it passes through;
    returns ``(outcome, converged)``.

    Once the distance is at ``floor`` an iteration is a function of the pose alone, so a pose
    met again exactly (pairings that flip back and forth) starts a cycle that repeats until
    :data:`MAX_ITERATIONS` without stopping: the outcome is then read from the cycle's
    iteration that would have been the last, bit for bit what iterating on would give
    (``skip_cycles`` false: iterated on)."""
    n = pts.shape[0]
    best_i = np.empty(1, dtype=np.int64)
    best_d2 = np.empty(1)
    a = np.empty((3, 3))
    g = np.empty(3)
    dx = np.zeros(3)
    converged = False
    # Each iteration at the floor distance: its starting pose, normal equations, stats, step.
    seen_x = np.empty((MAX_ITERATIONS, 3))
    seen_jtj = np.empty((MAX_ITERATIONS, 3, 3))
    seen_stats = np.empty((MAX_ITERATIONS, 3))
    seen_step = np.empty(MAX_ITERATIONS)
    n_seen = 0
    for it in range(MAX_ITERATIONS):
        at_floor = skip_cycles and gate <= floor
        if at_floor:
            for k in range(n_seen):
                if seen_x[k, 0] == x[0] and seen_x[k, 1] == x[1] and seen_x[k, 2] == x[2]:
                    # The iterations recorded as k .. n_seen - 1 repeat from here on (this
                    # one is k again); the last of MAX_ITERATIONS would be recorded ``last``,
                    # and the pose it leaves is the next one's start.
                    last = k + (MAX_ITERATIONS - 1 - it) % (n_seen - k)
                    for i in range(3):
                        x[i] = seen_x[last + 1, i] if last + 1 < n_seen else seen_x[k, i]
                        stats[i] = seen_stats[last, i]
                        for j in range(3):
                            jtj[i, j] = seen_jtj[last, i, j]
                        lo = hi = seen_x[k, i]
                        for m in range(k + 1, n_seen):
                            lo = min(lo, seen_x[m, i])
                            hi = max(hi, seen_x[m, i])
                        span[i] = hi - lo
                    return _OK, seen_step[last] < SETTLED_STEP
        c, s = math.cos(x[2]), math.sin(x[2])
        for i in range(3):
            g[i] = 0.0
            for j in range(3):
                jtj[i, j] = 0.0
        sum_wrr = 0.0
        sum_rr = 0.0
        pairs = 0
        for i in range(n):
            # rotated, not translated: d(moved)/d(theta) = perp(rp)
            rpx = pts[i, 0] * c - pts[i, 1] * s
            rpy = pts[i, 0] * s + pts[i, 1] * c
            mx, my = rpx + x[0], rpy + x[1]
            if _nearest(mx, my, gate, ref, grid, 1, best_i, best_d2, False) == 0:
                continue
            q = best_i[0]
            if not has_normal[q]:
                continue
            nx, ny = normals[q, 0], normals[q, 1]
            # A surface is seen from one side: the new sensor must stand on the side the
            # reference saw, or the two faces of a thin wall would be paired (a wall's
            # thickness of error, confidently).
            if nx * (x[0] - ref[q, 0]) + ny * (x[1] - ref[q, 1]) <= 0.0:
                continue
            r = nx * (mx - ref[q, 0]) + ny * (my - ref[q, 1])
            j0, j1, j2 = nx, ny, ny * rpx - nx * rpy
            ar = abs(r)
            w = 1.0 if ar <= HUBER_M else HUBER_M / max(ar, 1e-12)
            jtj[0, 0] += w * j0 * j0
            jtj[0, 1] += w * j0 * j1
            jtj[0, 2] += w * j0 * j2
            jtj[1, 1] += w * j1 * j1
            jtj[1, 2] += w * j1 * j2
            jtj[2, 2] += w * j2 * j2
            g[0] += w * r * j0
            g[1] += w * r * j1
            g[2] += w * r * j2
            sum_wrr += w * r * r
            sum_rr += r * r
            pairs += 1
        if pairs < 10:
            return _FEW_PAIRS, False
        jtj[1, 0], jtj[2, 0], jtj[2, 1] = jtj[0, 1], jtj[0, 2], jtj[1, 2]
        stats[0], stats[1], stats[2] = sum_wrr, sum_rr, pairs
        for i in range(3):
            for j in range(3):
                a[i, j] = jtj[i, j]
            a[i, i] += 1e-9
            g[i] = -g[i]
        if not _solve3(a, g, dx):
            return _SINGULAR, False
        step = max(abs(dx[0]), abs(dx[1]), abs(dx[2]))
        if at_floor:
            for i in range(3):
                seen_x[n_seen, i] = x[i]
                seen_stats[n_seen, i] = stats[i]
                for j in range(3):
                    seen_jtj[n_seen, i, j] = jtj[i, j]
            seen_step[n_seen] = step
            n_seen += 1
        for i in range(3):
            x[i] += dx[i]
            span[i] = abs(dx[i])
        gate = max(floor, 0.7 * gate)
        if gate <= floor and step < CONVERGED_STEP:
            return _OK, True
        # Out of iterations: converged if it has settled (pairings that flip back and forth
        # at the pairing distance leave a step of this order).
        converged = step < SETTLED_STEP
    return _OK, converged


def without_degenerate(
    covariance: np.ndarray, max_ratio: float, lever_m: float = 1.0
) -> np.ndarray:
    """``covariance`` (3, 3, GTSAM's convention) with its degenerate directions emptied.

    In the coordinates ``(x, y, lever_m * theta)`` (metres), a direction whose standard
    deviation is more than ``max_ratio`` times the best-determined one is one the scans hardly
    constrain (along a featureless corridor): the normal equations claim far too much there, as
    ICP stops wherever the few constraining points leave it. Such directions get the weak
    prior's variance (``PRIOR_SIGMA``), so whatever the registration is fused with (odometry, the
    rest of the pose graph) decides them ("degeneracy-aware" estimation, Zhang, Kaess & Singh,
    ICRA 2016).
    """
    cov = np.asarray(covariance, dtype=float)
    scale = np.array([1.0, 1.0, lever_m])
    scaled = cov * scale[:, None] * scale[None, :]
    vals, vecs = np.linalg.eigh(0.5 * (scaled + scaled.T))
    vals = np.maximum(vals, 1e-18)
    degenerate = np.sqrt(vals) > max_ratio * math.sqrt(float(vals[0]))
    if not degenerate.any():
        return cov
    big = (PRIOR_SIGMA * np.array([1.0, 1.0, lever_m])) ** 2
    vals = np.where(degenerate, np.maximum(vals, big.max()), vals)
    out = (vecs * vals) @ vecs.T / (scale[:, None] * scale[None, :])
    return np.asarray(0.5 * (out + out.T))
