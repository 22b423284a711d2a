"""Correlative scan matching against an occupancy grid (Olson, "Real-time correlative scan
matching", ICRA 2009): the loop measurements of the pose graph (paper sec. 4.2).

A scan's hit endpoints (robot frame) are scored against a likelihood field of the reference
map's occupied cells over a window of robot poses around a prior, by exhaustive search made
fast with Olson's multi-resolution branch and bound:

* Likelihood field ``F = exp(-d^2 / (2 sigma^2))`` of the distance ``d`` (cells) from each cell
  to the nearest occupied cell, ``sigma = FIELD_SIGMA_CELLS``; 1 on a wall, 0 far from any.
  The score of a pose is the mean of ``F`` over the endpoints (0 for endpoints off the map): a
  soft fraction of endpoints on or near the map's walls, in [0, 1].
* Rotations are searched in steps of ``resolution / max endpoint range`` (the farthest point
  moves by one cell per step); for each rotation the points are rotated once, and
  translations are integer cell shifts of their cell indices.
* Coarse level: a max-pooled field ``C[r, c] = max F[r:r+D, c:c+D]`` scores blocks of D x D
  shifts with an upper bound of every fine score in the block; blocks are expanded best
  first at the fine level until no block's bound beats the best fine score, which is then
  the exact maximum over the search window (Olson sec. IV).
* Olson's covariance (sec. III-D): the moments of ``p(pose) ~ prod_j (eps + (1 - eps) F_j)``
  over a neighbourhood of the best pose, plus the search grid's quantisation variance.
* Sub-cell refinement: Gauss-Newton on the bilinearly interpolated field from the lattice
  optimum (as in Hector SLAM); the lattice alone leaves up to about a cell of error, since the
  map and the lookups are quantised.
* Ambiguity: the search goes on for a distinct pose (endpoints on average >= 3 sigma away
  from the best's) scoring at least ``match_ambiguity_ratio`` times the best; if one exists
  the match is ambiguous (a corridor, a repeated structure) and not ``ok``.

The distance field (an exact separable transform), the rotations, the search, the covariance
and the refinement are compiled (numba), the coarse field is OpenCV's; scores are summed in
float64. A map matched against more than once is prepared once (:func:`prepare_map`: its
fields, padded for the widest window, and its known cells), so a match then costs only the
search.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import gtsam
import numba
import numpy as np

from explore_slam.config import SlamConfig
from explore_slam.grid import OccupancyGrid, finite_points

log = logging.getLogger(__name__)

#: Standard deviation of the likelihood field around occupied cells, in cells (about the
#: blur of a wall in a log-odds map plus range noise).
FIELD_SIGMA_CELLS = 1.5
#: Outlier floor of a point's likelihood in Olson's pose distribution (an endpoint on
#: something the reference map has not seen still has some probability).
POINT_LIKELIHOOD_FLOOR = 0.1
#: Side of a coarse block of translations, in cells: about the square root of the window's
#: side (balances the number of blocks against the cost of expanding one; measured), clamped.
COARSE_BLOCK_MIN_CELLS = 4
COARSE_BLOCK_MAX_CELLS = 16
#: Half-width of the neighbourhood of the best pose over which the covariance and the sub-cell
#: mean are taken: translations in cells, rotations in steps.
COV_HALF_CELLS = 3
COV_HALF_STEPS = 3
#: A pose is distinct from the best when its endpoints move on average (RMS) this far, in
#: cells: 3 field sigmas, where the field has fallen to 1 % of its peak.
DISTINCT_RMS_CELLS = 3.0 * FIELD_SIGMA_CELLS
#: Largest rotation step, radians (scans with only close points).
MAX_ANGLE_STEP_RAD = math.radians(2.0)
#: Fewer endpoints than this give no match.
MIN_POINTS = 10
#: Heading half-width of the search window is clamped to this range, radians: at least a few
#: rotation steps, at most what one match can search in real time.
WINDOW_THETA_MIN_RAD = math.radians(5.0)
WINDOW_THETA_MAX_RAD = math.radians(30.0)
#: Gauss-Newton iterations of the sub-cell refinement, at most.
REFINE_ITERATIONS = 10
#: The refinement stays within this many lattice steps of the lattice optimum on every axis.
REFINE_MAX_STEPS = 2
#: Expand this many coarse blocks per batch in the branch and bound (the result is exact for
#: any; compiled, 1 and 8 cost the same).
BNB_BATCH = 8


@dataclass(frozen=True, eq=False)
class MatchResult:
    """The outcome of :func:`match_scan`."""

    pose: gtsam.Pose2
    """Best robot pose in the grid's frame (metres, radians)."""
    score: float
    """Mean likelihood-field value of the endpoints' cells, in [0, 1]: the (soft) fraction of
    endpoints on or near the map's occupied cells (0 for those off the map), at the best pose of
    the search lattice (``pose`` is that pose refined, within two lattice steps)."""
    covariance: np.ndarray
    """(3, 3) covariance of ``pose`` as ``(x, y, theta)`` in the grid frame (m^2, rad^2),
    Olson's, from the score distribution; see :meth:`tangent_covariance` for GTSAM's."""
    n_points: int
    """Number of finite endpoints used."""
    ok: bool
    """``overlap_score >= match_min_score``, ``overlap >= match_min_overlap``, and no distinct
    pose scores ``match_ambiguity_ratio`` of the best."""
    second_score: float = 0.0
    """Score of the best distinct pose found (exact when it makes the match ambiguous,
    otherwise a lower bound: the search stops once no distinct pose can reach the ratio)."""
    overlap: float = 1.0
    """Fraction of the endpoints that land, at ``pose``, on cells the reference map knows."""
    overlap_score: float = 0.0
    """Mean field value over those endpoints only: how well the scan fits where the two views
    overlap, so a correct match of a scan that also sees new space still scores high."""

    def tangent_covariance(self) -> np.ndarray:
        """The covariance in GTSAM's convention for ``Pose2``: x, y in the robot's frame at
        ``pose`` (right perturbation), then heading; what :meth:`PoseGraph.add_loop` takes
        (a loop measurement ``ref^-1 * pose`` with a fixed ``ref`` has the same)."""
        c, s = math.cos(self.pose.theta()), math.sin(self.pose.theta())
        a = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        out = a @ self.covariance @ a.T
        return np.asarray(0.5 * (out + out.T))


def prior_sigmas(cov: np.ndarray) -> tuple[float, float] | None:
    """Standard deviations ``(xy_m, theta_rad)`` of a pose covariance (3, 3): along the widest
    x/y direction (the largest eigenvalue of the x/y block, so the frame of x, y does not
    matter), and in heading; None for a covariance of another shape or not finite."""
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return None
    xy_var = float(np.max(np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))))
    return math.sqrt(max(xy_var, 0.0)), math.sqrt(max(float(cov[2, 2]), 0.0))


def window_from_covariance(cov: np.ndarray, config: SlamConfig) -> tuple[float, float]:
    """Search-window half-widths ``(xy_m, theta_rad)`` from a pose covariance (3, 3).

    ``config.match_window_sigmas`` standard deviations: along the widest x/y direction (the
    largest eigenvalue of the x/y block, so the frame of x, y does not matter), clamped to
    ``[match_window_min_m, match_window_max_m]``; in heading, clamped to
    ``[WINDOW_THETA_MIN_RAD, WINDOW_THETA_MAX_RAD]``. A non-finite covariance gives the largest
    window.
    """
    sigmas = prior_sigmas(cov)
    if sigmas is None:
        return config.match_window_max_m, WINDOW_THETA_MAX_RAD
    k = config.match_window_sigmas
    xy, th = k * sigmas[0], k * sigmas[1]
    lo, hi = config.match_window_min_m, max(config.match_window_min_m, config.match_window_max_m)
    return min(max(xy, lo), hi), min(max(th, WINDOW_THETA_MIN_RAD), WINDOW_THETA_MAX_RAD)


def likelihood_field(grid: OccupancyGrid) -> np.ndarray:
    """``exp(-d^2 / (2 sigma^2))`` (rows, cols) float32 of the distance ``d`` in cells to the
    nearest occupied cell; all zeros when the grid has no occupied cell."""
    occ = grid.occupied_mask()
    if not occ.any():
        return np.zeros(grid.shape, dtype=np.float32)
    # The exact Euclidean distance, computed serially: OpenCV's precise distance transform
    # runs on several threads and its last bits may differ from one call to the next, which
    # a run that must repeat bit for bit cannot have.
    d2 = np.sqrt(squared_distances(occ)).astype(np.float32) ** 2
    return np.exp(-d2 / np.float32(2.0 * FIELD_SIGMA_CELLS**2)).astype(np.float32)


def _log_likelihood(field: np.ndarray) -> np.ndarray:
    """``log(eps + (1 - eps) F)`` (float32) of a likelihood field ``F``, ``eps`` the
    :data:`POINT_LIKELIHOOD_FLOOR`: a point's log-likelihood in Olson's pose distribution."""
    return np.log(POINT_LIKELIHOOD_FLOOR + (1.0 - POINT_LIKELIHOOD_FLOOR) * field).astype(
        np.float32
    )


def squared_distances(mask: np.ndarray) -> np.ndarray:
    """Squared Euclidean distance (float64, cells^2) from each cell of the bool (rows, cols)
    ``mask`` to its nearest True cell (0 on one; ``inf`` everywhere when there is none).

    Exact: the separable transform of Felzenszwalb & Huttenlocher ("Distance transforms of
    sampled functions", 2012), a column pass then the lower envelope of parabolas along each
    row, all in integers held exactly in float64. ``sqrt`` of it is, bit for bit,
    ``scipy.ndimage.distance_transform_edt(~mask)``, in about a third of its time on a node's
    map (measured on 125 x 125 cells).
    """
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    out = np.empty(m.shape, dtype=np.float64)
    if m.size:
        _squared_distances(m, out)
    return out


class MatchMap:
    """A reference grid prepared for :func:`match_scan`, made once per grid that is matched
    against often (a node's own local map is never re-rasterised, so its fields never go
    stale; a grid changed after preparing needs a new one).

    Holds the likelihood field padded by :attr:`pad` cells of zeros on every side (enough
    for any search window up to the ``reach`` it was made for), its
    ``log(eps + (1 - eps) F)`` for Olson's covariance, the grid's known cells grown by one
    (the overlap test), and the max-pooled coarse fields, made per block size on first use.
    """

    def __init__(self, grid: OccupancyGrid, pad: int):
        self.grid = grid
        self.pad = int(pad)
        self.field = likelihood_field(grid)
        self.has_walls = bool(self.field.any())
        p, (h, w) = self.pad, self.field.shape
        inner = (slice(p, p + h), slice(p, p + w))
        self.fpad = np.zeros((h + 2 * p, w + 2 * p), dtype=np.float32)
        self.fpad[inner] = self.field
        # The pad is all zeros, so its log is one number; only the map's cells are taken.
        self.logf = np.full(self.fpad.shape, _log_likelihood(np.zeros(1, np.float32))[0])
        self.logf[inner] = _log_likelihood(self.field)
        self.known = cv2.dilate(grid.known_mask().astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        self._coarse: dict[int, np.ndarray] = {}

    def coarse(self, blk: int) -> np.ndarray:
        """The padded field max-pooled over ``blk x blk`` blocks: ``C[r, c] = max F[r:r+blk,
        c:c+blk]`` (cached per ``blk``)."""
        c = self._coarse.get(blk)
        if c is None:
            c = self._coarse[blk] = cv2.dilate(
                self.fpad,
                np.ones((blk, blk), np.uint8),
                anchor=(0, 0),
                borderType=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
        return c


def _reach_cells(window_xy_m: float, res: float) -> tuple[int, int, int]:
    """``(wc, blk, reach)`` of a search window: its half-width in cells, the coarse block
    side and how far (cells) a shifted point may reach beyond its unshifted cell."""
    wc = max(1, math.ceil(max(0.0, window_xy_m) / res - 1e-9))
    blk = min(max(round(math.sqrt(2 * wc + 1)), COARSE_BLOCK_MIN_CELLS), COARSE_BLOCK_MAX_CELLS)
    return wc, blk, wc + max(COV_HALF_CELLS, blk) + 1


def prepare_map(grid: OccupancyGrid, max_window_xy_m: float) -> MatchMap:
    """``grid`` prepared for :func:`match_scan` with windows up to ``max_window_xy_m``
    (metres; a wider window prepares afresh, so the answer never depends on it)."""
    _, _, reach = _reach_cells(max_window_xy_m, grid.resolution)
    return MatchMap(grid, 2 * reach)


def match_scan(
    points: np.ndarray,
    grid: OccupancyGrid | MatchMap,
    prior: gtsam.Pose2,
    window_xy_m: float,
    window_theta_rad: float,
    config: SlamConfig,
) -> MatchResult:
    """Best robot pose in ``grid``'s frame for the scan ``points`` near ``prior``.

    ``points`` (n, 2): hit endpoints ``[x, y]`` in metres in the robot frame. ``grid``: the
    reference map in its own frame, or that map prepared once (:func:`prepare_map`; the
    answer is the same, only its fields are not made again). ``prior``: guess of the robot
    pose in that frame. The search covers ``prior.x() +- window_xy_m``, ``prior.y() +-
    window_xy_m`` (metres, rounded up to whole cells) and ``prior.theta() +-
    window_theta_rad`` (rounded up to whole rotation steps, at least one); the result is the
    exact best of that lattice of poses, refined below the cell size. Median about 1 ms for
    360 points, +-0.5 m / +-10 degrees on a 130 x 130 map.
    """
    pts = finite_points(points)
    n = int(pts.shape[0])
    res = grid.grid.resolution if isinstance(grid, MatchMap) else grid.resolution
    wc, blk, reach = _reach_cells(window_xy_m, res)
    # Padded fields. A point is valid when its cell lies at least ``reach`` cells inside the
    # padded array, so that every shift of it stays inside; an invalid one lies more than
    # ``reach`` cells off the map, where no shift brings it back (it scores 0 everywhere). A
    # wider pad than ``2 * reach`` only makes valid more points that score 0 at every shift.
    ref = grid if isinstance(grid, MatchMap) and grid.pad >= 2 * reach else None
    if ref is None:
        ref = MatchMap(grid.grid if isinstance(grid, MatchMap) else grid, 2 * reach)
    grid = ref.grid
    if n < MIN_POINTS or not ref.has_walls:
        big = np.diag([(wc * res) ** 2 / 3.0, (wc * res) ** 2 / 3.0, window_theta_rad**2 / 3.0])
        return MatchResult(prior, 0.0, big + np.eye(3) * 1e-12, n, False, 0.0)

    ranges = np.hypot(pts[:, 0], pts[:, 1])
    step = min(res / max(float(ranges.max()), res), MAX_ANGLE_STEP_RAD)
    kr = max(1, math.ceil(max(0.0, window_theta_rad) / step - 1e-9))
    d_theta = np.arange(-kr, kr + 1) * step  # (R,)

    pad, fpad, logf, cpad = ref.pad, ref.fpad, ref.logf, ref.coarse(blk)

    # The valid points' flat cell indices per rotation (about the prior's position), in the
    # padded grid; shifts are relative to the prior's own (sub-cell) position: shift (a, b)
    # moves it by (b * res, a * res) metres.
    ox, oy = grid.frame.origin
    prior_xyt = (prior.x(), prior.y(), prior.theta())
    base, n_valid = _rotated_cells(pts, prior_xyt, d_theta, (ox, oy), res, pad, reach, fpad.shape)
    best, rb, ab, bb, second = _search(
        fpad.ravel(),
        cpad.ravel(),
        base,
        n_valid,
        n,
        fpad.shape[1],
        wc,
        blk,
        BNB_BATCH,
        config.match_ambiguity_ratio,
        pts,
        prior_xyt,
        d_theta,
        res,
    )
    cov = _olson_covariance(
        logf.ravel(), base, n_valid, n, fpad.shape[1], (rb, ab, bb), d_theta, res, step, wc
    )
    lattice = (prior.x() + bb * res, prior.y() + ab * res, prior.theta() + d_theta[rb])
    refined = _refine(fpad, pts, lattice, (ox - pad * res, oy - pad * res), res, step)
    pose = gtsam.Pose2(*refined)
    ambiguous = second >= config.match_ambiguity_ratio * best
    overlap, overlap_score = _overlap(pts, grid, ref.field, pose, ref.known)
    ok = (
        overlap_score >= config.match_min_score
        and overlap >= config.match_min_overlap
        and not ambiguous
    )
    log.debug(
        "scan match: score %.3f second %.3f n=%d R=%d window=%d cells -> ok=%s",
        best,
        second,
        n,
        d_theta.size,
        wc,
        ok,
    )
    return MatchResult(pose, best, cov, n, bool(ok), max(second, 0.0), overlap, overlap_score)


def _overlap(
    points: np.ndarray,
    grid: OccupancyGrid,
    field: np.ndarray,
    pose: gtsam.Pose2,
    known: np.ndarray,
) -> tuple[float, float]:
    """(fraction of endpoints on ``known`` cells of ``grid`` at ``pose``, mean of ``field``
    (the grid's :func:`likelihood_field`) over them).

    ``known``: the grid's known cells grown by one (:class:`MatchMap`), so an endpoint just
    beside a mapped wall still counts.
    """
    m = pose.matrix()
    xy = points @ m[:2, :2].T + m[:2, 2]
    rc = grid.frame.xy_to_cell(xy)
    inside = grid.frame.contains(rc)
    if not inside.any():
        return 0.0, 0.0
    rc = rc[inside]
    on = known[rc[:, 0], rc[:, 1]]
    if not on.any():
        return 0.0, 0.0
    vals = field[rc[on, 0], rc[on, 1]]
    return float(on.sum()) / len(points), float(vals.mean())


# ---------------------------------------------------------------- compiled kernels


@numba.njit(cache=True, nogil=True)
def _squared_distances(mask: np.ndarray, out: np.ndarray) -> None:
    """Fills ``out`` with :func:`squared_distances` of ``mask`` (both (rows, cols))."""
    rows, cols = mask.shape
    inf = np.inf
    # Columns: the squared distance to the nearest True cell of the same column, from the
    # last one above (a row at a time, so memory is read in order) and then from below.
    last = np.full(cols, -1, dtype=np.int64)
    for r in range(rows):
        for c in range(cols):
            if mask[r, c]:
                last[c] = r
            out[r, c] = inf if last[c] < 0 else float((r - last[c]) * (r - last[c]))
    last[:] = -1
    for r in range(rows - 1, -1, -1):
        for c in range(cols):
            if mask[r, c]:
                last[c] = r
            if last[c] >= 0:
                d = float((last[c] - r) * (last[c] - r))
                if d < out[r, c]:
                    out[r, c] = d
    # Rows: the lower envelope of the parabolas (q - p)^2 + f(p) over the finite f(p).
    f = np.empty(cols)
    v = np.empty(cols, dtype=np.int64)
    z = np.empty(cols + 1)
    for r in range(rows):
        k = -1
        for q in range(cols):
            f[q] = out[r, q]
            if f[q] == inf:
                continue
            if k < 0:
                k = 0
                v[0] = q
                z[0] = -inf
                z[1] = inf
                continue
            while True:
                p = v[k]
                s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
                if s <= z[k]:
                    k -= 1
                else:
                    break
            k += 1
            v[k] = q
            z[k] = s
            z[k + 1] = inf
        if k < 0:
            continue  # no True cell in any column: the column pass left inf
        j = 0
        for q in range(cols):
            while z[j + 1] < q:
                j += 1
            p = v[j]
            out[r, q] = float((q - p) * (q - p)) + f[p]


@numba.njit(cache=True, nogil=True)
def _rotated_cells(
    pts: np.ndarray,
    prior: tuple[float, float, float],
    d_theta: np.ndarray,
    origin: tuple[float, float],
    res: float,
    pad: int,
    reach: int,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The points ``pts`` (n, 2, robot frame) at the prior pose turned by each ``d_theta``
    (R,), as flat indices of their cells in the field padded by ``pad`` cells (``shape``):
    ``base`` (R, n) int64 holds in row ``k`` the ``n_valid[k]`` points whose cell lies at
    least ``reach`` cells inside the padded array (the others score 0 at every shift)."""
    hp, wp = shape
    n = pts.shape[0]
    px, py, pth = prior
    base = np.empty((d_theta.shape[0], n), dtype=np.int64)
    n_valid = np.zeros(d_theta.shape[0], dtype=np.int64)
    for k in range(d_theta.shape[0]):
        c, s = math.cos(pth + d_theta[k]), math.sin(pth + d_theta[k])
        m = 0
        for j in range(n):
            x = pts[j, 0] * c + pts[j, 1] * -s + px
            y = pts[j, 0] * s + pts[j, 1] * c + py
            col = int(math.floor((x - origin[0]) / res)) + pad
            row = int(math.floor((y - origin[1]) / res)) + pad
            if reach <= row < hp - reach and reach <= col < wp - reach:
                base[k, m] = row * wp + col
                m += 1
        n_valid[k] = m
    return base, n_valid


@numba.njit(cache=True, nogil=True)
def _score(field: np.ndarray, base: np.ndarray, n_valid: np.ndarray, k: int, off: int) -> float:
    """Sum of ``field`` (flat) over rotation ``k``'s valid points shifted by ``off`` cells."""
    acc = 0.0
    for j in range(n_valid[k]):
        acc += field[base[k, j] + off]
    return acc


@numba.njit(cache=True, nogil=True)
def _search(
    f_flat: np.ndarray,
    c_flat: np.ndarray,
    base: np.ndarray,
    n_valid: np.ndarray,
    n: int,
    wp: int,
    wc: int,
    blk: int,
    batch: int,
    ratio: float,
    pts: np.ndarray,
    prior: tuple[float, float, float],
    d_theta: np.ndarray,
    res: float,
) -> tuple[float, int, int, int, float]:
    """Olson's branch and bound over rotations ``d_theta`` and shifts ``[-wc, wc]^2`` cells.

    Coarse blocks of ``blk x blk`` shifts, bounded by the max-pooled field ``c_flat``, are
    expanded best first at the fine level (field ``f_flat``), ``batch`` blocks at a time,
    until no block's bound beats the best fine score; then the blocks whose bound can reach
    ``ratio`` times the best are searched for a distinct pose (endpoints ``DISTINCT_RMS_CELLS``
    or more away on average, RMS). Returns ``(best score, rotation index, row shift, column
    shift, best distinct score or -1)``; scores are means over all ``n`` points."""
    n_rot = d_theta.shape[0]
    n_starts = (2 * wc) // blk + 1
    n_blocks = n_starts * n_starts
    sa = np.empty(n_blocks, dtype=np.int64)
    sb = np.empty(n_blocks, dtype=np.int64)
    for i in range(n_starts):
        for j in range(n_starts):
            sa[i * n_starts + j] = -wc + i * blk
            sb[i * n_starts + j] = -wc + j * blk
    bounds = np.empty(n_rot * n_blocks)
    for k in range(n_rot):
        for s in range(n_blocks):
            bounds[k * n_blocks + s] = _score(c_flat, base, n_valid, k, sa[s] * wp + sb[s]) / n
    order = np.argsort(-bounds, kind="mergesort")
    n_cand = order.shape[0]

    # Every fine score expanded, with its rotation and shifts (for the distinct search).
    cells = blk * blk
    seen_score = np.empty(n_cand * cells)
    seen_r = np.empty(n_cand * cells, dtype=np.int64)
    seen_a = np.empty(n_cand * cells, dtype=np.int64)
    seen_b = np.empty(n_cand * cells, dtype=np.int64)
    n_seen = 0

    best = -1.0
    rb, ab, bb = n_rot // 2, 0, 0
    i = 0
    while i < n_cand and bounds[order[i]] > best:
        for c in range(i, min(i + batch, n_cand)):
            k, s = order[c] // n_blocks, order[c] % n_blocks
            for fa in range(blk):
                for fb in range(blk):
                    a, b = sa[s] + fa, sb[s] + fb
                    sc = -1.0  # past the window's far edge
                    if a <= wc and b <= wc:
                        sc = _score(f_flat, base, n_valid, k, a * wp + b) / n
                    seen_score[n_seen], seen_r[n_seen] = sc, k
                    seen_a[n_seen], seen_b[n_seen] = a, b
                    n_seen += 1
                    if sc > best:
                        best, rb, ab, bb = sc, k, a, b
        i = min(i + batch, n_cand)

    # Ambiguity: a distinct pose reaching ratio * best? Among the expanded blocks first, then
    # the remaining ones whose bound can still reach the threshold. The mean squared
    # displacement of the best pose's endpoints q (relative to the prior position, metres)
    # under a pose offset (R(dth), t) is mean |(R(dth) - I) q + t|^2.
    threshold = ratio * best
    pth = prior[2]
    c0, s0 = math.cos(pth + d_theta[rb]), math.sin(pth + d_theta[rb])
    q2 = 0.0
    qx = 0.0
    qy = 0.0
    for j in range(pts.shape[0]):
        x = pts[j, 0] * c0 + pts[j, 1] * -s0
        y = pts[j, 0] * s0 + pts[j, 1] * c0
        q2 += x * x + y * y
        qx += x
        qy += y
    q2 /= pts.shape[0]
    qx /= pts.shape[0]
    qy /= pts.shape[0]
    far2 = (DISTINCT_RMS_CELLS * res) ** 2
    second = -1.0
    for e in range(n_seen):
        if (
            seen_score[e] > second
            and _msd(seen_r[e], seen_a[e], seen_b[e], rb, ab, bb, d_theta, res, q2, qx, qy) >= far2
        ):
            second = seen_score[e]
    while second < threshold and i < n_cand and bounds[order[i]] >= threshold:
        for c in range(i, min(i + batch, n_cand)):
            k, s = order[c] // n_blocks, order[c] % n_blocks
            for fa in range(blk):
                for fb in range(blk):
                    a, b = sa[s] + fa, sb[s] + fb
                    if a > wc or b > wc:
                        continue
                    if _msd(k, a, b, rb, ab, bb, d_theta, res, q2, qx, qy) < far2:
                        continue
                    sc = _score(f_flat, base, n_valid, k, a * wp + b) / n
                    if sc > second:
                        second = sc
        i = min(i + batch, n_cand)
    return best, rb, ab, bb, second


@numba.njit(cache=True, nogil=True)
def _msd(
    k: int,
    a: int,
    b: int,
    rb: int,
    ab: int,
    bb: int,
    d_theta: np.ndarray,
    res: float,
    q2: float,
    qx: float,
    qy: float,
) -> float:
    """Mean squared displacement (m^2) of the best pose's endpoints (mean squared norm
    ``q2``, mean ``(qx, qy)``, relative to the prior position) from lattice pose
    ``(rb, ab, bb)`` to ``(k, a, b)``."""
    dth = d_theta[k] - d_theta[rb]
    tx, ty = (b - bb) * res, (a - ab) * res
    cth, sth = math.cos(dth), math.sin(dth)
    rq_x = (cth - 1.0) * qx - sth * qy
    rq_y = sth * qx + (cth - 1.0) * qy
    return 2.0 * (1.0 - cth) * q2 + tx * tx + ty * ty + 2.0 * (tx * rq_x + ty * rq_y)


@numba.njit(cache=True, nogil=True)
def _olson_covariance(
    logf_flat: np.ndarray,
    base: np.ndarray,
    n_valid: np.ndarray,
    n: int,
    wp: int,
    best: tuple[int, int, int],
    d_theta: np.ndarray,
    res: float,
    step: float,
    wc: int,
) -> np.ndarray:
    """Covariance (x, y, theta in the grid frame; m^2, rad^2) of Olson's distribution
    ``p ~ prod_j (eps + (1 - eps) F_j)`` over the lattice neighbourhood of the best pose
    ``(rotation, row shift, column shift)`` (``COV_HALF_STEPS`` rotations and
    ``COV_HALF_CELLS`` shifts each way, within the window ``[-wc, wc]``), plus the
    quantisation variance ``step^2 / 12`` of each search axis (so it is positive definite).
    ``logf_flat``: the padded ``log(eps + (1 - eps) F)``, flat; a point off the map scores
    like one far from any wall, ``log(eps)``."""
    rb, ab, bb = best
    r_lo, r_hi = max(0, rb - COV_HALF_STEPS), min(d_theta.shape[0] - 1, rb + COV_HALF_STEPS)
    a_lo, a_hi = max(-wc, ab - COV_HALF_CELLS), min(wc, ab + COV_HALF_CELLS)
    b_lo, b_hi = max(-wc, bb - COV_HALF_CELLS), min(wc, bb + COV_HALF_CELLS)
    log_floor = math.log(POINT_LIKELIHOOD_FLOOR)
    ll = np.empty((r_hi - r_lo + 1) * (a_hi - a_lo + 1) * (b_hi - b_lo + 1))
    top = -np.inf
    e = 0
    for k in range(r_lo, r_hi + 1):
        off_map = (n - n_valid[k]) * log_floor
        for a in range(a_lo, a_hi + 1):
            for b in range(b_lo, b_hi + 1):
                ll[e] = _score(logf_flat, base, n_valid, k, a * wp + b) + off_map
                top = max(top, ll[e])
                e += 1
    # The weights exp(ll - top), their total and the weighted mean of (x, y, theta).
    total = 0.0
    mean = np.zeros(3)
    e = 0
    for k in range(r_lo, r_hi + 1):
        for a in range(a_lo, a_hi + 1):
            for b in range(b_lo, b_hi + 1):
                ll[e] = math.exp(ll[e] - top)
                total += ll[e]
                mean[0] += ll[e] * b * res
                mean[1] += ll[e] * a * res
                mean[2] += ll[e] * d_theta[k]
                e += 1
    mean /= total
    cov = np.zeros((3, 3))
    dev = np.empty(3)
    e = 0
    for k in range(r_lo, r_hi + 1):
        for a in range(a_lo, a_hi + 1):
            for b in range(b_lo, b_hi + 1):
                dev[0], dev[1], dev[2] = b * res - mean[0], a * res - mean[1], d_theta[k] - mean[2]
                w = ll[e] / total
                for i in range(3):
                    for j in range(3):
                        cov[i, j] += w * dev[i] * dev[j]
                e += 1
    cov[0, 0] += res * res / 12.0
    cov[1, 1] += res * res / 12.0
    cov[2, 2] += step * step / 12.0
    return 0.5 * (cov + cov.T)


@numba.njit(cache=True, nogil=True)
def _field_at(
    field: np.ndarray,
    pts: np.ndarray,
    pose: tuple[float, float, float],
    origin: tuple[float, float],
    res: float,
    val: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    xy: np.ndarray,
) -> float:
    """``field`` (rows, cols) interpolated bilinearly between cell centres at the points
    ``pts`` (n, 2) placed at ``pose`` (their metric positions into ``xy``), in a grid whose
    cell (0, 0) has its lower-left corner at ``origin``: the values into ``val`` (n,), the
    gradients d/dx, d/dy per metre into ``gx``, ``gy`` (zero off the grid); returns the
    mean value."""
    h, w = field.shape
    c, s = math.cos(pose[2]), math.sin(pose[2])
    acc = 0.0
    for j in range(pts.shape[0]):
        x = pts[j, 0] * c + pts[j, 1] * -s + pose[0]
        y = pts[j, 0] * s + pts[j, 1] * c + pose[1]
        xy[j, 0], xy[j, 1] = x, y
        u = (x - origin[0]) / res - 0.5  # continuous column, integers at cell centres
        v = (y - origin[1]) / res - 0.5
        fc, fr = math.floor(u), math.floor(v)
        val[j], gx[j], gy[j] = 0.0, 0.0, 0.0
        if not (0.0 <= fc < w - 1 and 0.0 <= fr < h - 1):
            continue
        c0, r0 = int(fc), int(fr)
        fu, fv = u - fc, v - fr
        f00, f01 = float(field[r0, c0]), float(field[r0, c0 + 1])
        f10, f11 = float(field[r0 + 1, c0]), float(field[r0 + 1, c0 + 1])
        val[j] = (1 - fv) * ((1 - fu) * f00 + fu * f01) + fv * ((1 - fu) * f10 + fu * f11)
        gx[j] = ((1 - fv) * (f01 - f00) + fv * (f11 - f10)) / res
        gy[j] = ((1 - fu) * (f10 - f00) + fu * (f11 - f01)) / res
        acc += val[j]
    return acc / pts.shape[0]


@numba.njit(cache=True, nogil=True)
def _refine(
    field: np.ndarray,
    pts: np.ndarray,
    start: tuple[float, float, float],
    origin: tuple[float, float],
    res: float,
    step: float,
) -> tuple[float, float, float]:
    """Sub-cell refinement of the lattice optimum ``start`` ``(x, y, theta)``: Gauss-Newton on
    ``sum_j (1 - F(T p_j))^2`` with the bilinearly interpolated field (as in Hector SLAM),
    over ``(x, y, theta)`` in the grid frame. Returns the iterate with the best interpolated
    score (``start`` if none is better) among those within ``REFINE_MAX_STEPS`` lattice steps
    of ``start`` on every axis (the lattice optimum can be a step off the continuous one: the
    map and the lookups are quantised)."""
    n = pts.shape[0]
    val, gx, gy = np.empty(n), np.empty(n), np.empty(n)
    xy = np.empty((n, 2))
    best_score = _field_at(field, pts, start, origin, res, val, gx, gy, xy)
    best = start
    pose = start
    h = np.empty((3, 3))
    g = np.empty(3)
    for _ in range(REFINE_ITERATIONS):
        for i in range(3):
            g[i] = 0.0
            for j in range(3):
                h[i, j] = 0.0
        for j in range(n):
            # d(1 - F)/d(x, y, theta); d(world point)/d(theta) = [-(y - ty), x - tx]
            j0 = -gx[j]
            j1 = -gy[j]
            j2 = -(-gx[j] * (xy[j, 1] - pose[1]) + gy[j] * (xy[j, 0] - pose[0]))
            r = 1.0 - val[j]
            h[0, 0] += j0 * j0
            h[0, 1] += j0 * j1
            h[0, 2] += j0 * j2
            h[1, 1] += j1 * j1
            h[1, 2] += j1 * j2
            h[2, 2] += j2 * j2
            g[0] += j0 * r
            g[1] += j1 * r
            g[2] += j2 * r
        h[1, 0], h[2, 0], h[2, 1] = h[0, 1], h[0, 2], h[1, 2]
        for i in range(3):
            h[i, i] += h[i, i] * 1e-3 + 1e-9
        delta = -np.linalg.solve(h, g)
        pose = (pose[0] + delta[0], pose[1] + delta[1], pose[2] + delta[2])
        turn = pose[2] - start[2]
        if (
            abs(pose[0] - start[0]) > REFINE_MAX_STEPS * res
            or abs(pose[1] - start[1]) > REFINE_MAX_STEPS * res
            or abs(math.atan2(math.sin(turn), math.cos(turn))) > REFINE_MAX_STEPS * step
        ):
            break  # left the lattice optimum's basin: keep the best so far
        score = _field_at(field, pts, pose, origin, res, val, gx, gy, xy)
        if score > best_score:
            best_score, best = score, pose
        if max(abs(delta[0]), abs(delta[1])) < 1e-3 * res and abs(delta[2]) < 1e-3 * step:
            break
    return best
