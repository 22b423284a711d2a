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
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from explore_slam.config import SlamConfig
from explore_slam.grid import OccupancyGrid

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
#: Expand this many coarse blocks per batch in the branch and bound (vectorisation vs waste).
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


def window_from_covariance(cov: np.ndarray, config: SlamConfig) -> tuple[float, float]:
    """Search-window half-widths ``(xy_m, theta_rad)`` from a pose covariance (3, 3).

    ``config.match_window_sigmas`` standard deviations: along the widest x/y direction (the
    largest eigenvalue of the x/y block, so the frame of x, y does not matter), clamped to
    ``[match_window_min_m, match_window_max_m]``; in heading, clamped to
    ``[WINDOW_THETA_MIN_RAD, WINDOW_THETA_MAX_RAD]``. A non-finite covariance gives the largest
    window.
    """
    cov = np.asarray(cov, dtype=float)
    k = config.match_window_sigmas
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return config.match_window_max_m, WINDOW_THETA_MAX_RAD
    xy_var = float(np.max(np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))))
    xy = k * math.sqrt(max(xy_var, 0.0))
    th = k * math.sqrt(max(float(cov[2, 2]), 0.0))
    lo, hi = config.match_window_min_m, max(config.match_window_min_m, config.match_window_max_m)
    return min(max(xy, lo), hi), min(max(th, WINDOW_THETA_MIN_RAD), WINDOW_THETA_MAX_RAD)


def likelihood_field(grid: OccupancyGrid) -> np.ndarray:
    """``exp(-d^2 / (2 sigma^2))`` (rows, cols) float32 of the distance ``d`` in cells to the
    nearest occupied cell; all zeros when the grid has no occupied cell."""
    occ = grid.occupied_mask()
    if not occ.any():
        return np.zeros(grid.shape, dtype=np.float32)
    d = cv2.distanceTransform((~occ).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.exp(-(d * d) / np.float32(2.0 * FIELD_SIGMA_CELLS**2)).astype(np.float32)


def match_scan(
    points: np.ndarray,
    grid: OccupancyGrid,
    prior: gtsam.Pose2,
    window_xy_m: float,
    window_theta_rad: float,
    config: SlamConfig,
) -> MatchResult:
    """Best robot pose in ``grid``'s frame for the scan ``points`` near ``prior``.

    ``points`` (n, 2): hit endpoints ``[x, y]`` in metres in the robot frame. ``grid``: the
    reference map in its own frame. ``prior``: guess of the robot pose in that frame. The search
    covers ``prior.x() +- window_xy_m``, ``prior.y() +- window_xy_m`` (metres, rounded up to whole
    cells) and ``prior.theta() +- window_theta_rad`` (rounded up to whole rotation steps, at
    least one); the result is the exact best of that lattice of poses, refined below the cell
    size. Median 4 ms for 360 points, +-0.5 m / +-10 degrees on a 130 x 130 map (numpy only).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    n = int(pts.shape[0])
    res = grid.resolution
    wc = max(1, math.ceil(max(0.0, window_xy_m) / res - 1e-9))
    field = likelihood_field(grid)
    if n < MIN_POINTS or not field.any():
        big = np.diag([(wc * res) ** 2 / 3.0, (wc * res) ** 2 / 3.0, window_theta_rad**2 / 3.0])
        return MatchResult(prior, 0.0, big + np.eye(3) * 1e-12, n, False, 0.0)

    ranges = np.hypot(pts[:, 0], pts[:, 1])
    step = min(res / max(float(ranges.max()), res), MAX_ANGLE_STEP_RAD)
    kr = max(1, math.ceil(max(0.0, window_theta_rad) / step - 1e-9))
    d_theta = np.arange(-kr, kr + 1) * step  # (R,)

    # Padded fields, flat. A point is valid when its cell lies at least ``reach`` cells inside
    # the padded array, so that every shift of it stays inside; an invalid one lies more than
    # ``reach`` cells off the map, where no shift brings it back (it scores 0 everywhere).
    blk = min(max(round(math.sqrt(2 * wc + 1)), COARSE_BLOCK_MIN_CELLS), COARSE_BLOCK_MAX_CELLS)
    reach = wc + max(COV_HALF_CELLS, blk) + 1
    pad = 2 * reach
    fpad = np.pad(field, pad)
    hp, wp = fpad.shape
    cpad = cv2.dilate(
        fpad,
        np.ones((blk, blk), np.uint8),
        anchor=(0, 0),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    logf = np.log(POINT_LIKELIHOOD_FLOOR + (1.0 - POINT_LIKELIHOOD_FLOOR) * fpad).astype(np.float32)
    f_flat, c_flat, l_flat = fpad.ravel(), cpad.ravel(), logf.ravel()

    # Rotate the points once per rotation (about the prior's position), in grid cells.
    ox, oy = grid.frame.origin
    base = np.empty((d_theta.size, n), dtype=np.int64)
    valid = np.empty((d_theta.size, n), dtype=np.float32)
    rel = np.empty((d_theta.size, n, 2))  # endpoints relative to the prior position, metres
    homog = np.hstack([pts, np.ones((n, 1))])
    for k, dt in enumerate(d_theta):
        m = gtsam.Pose2(prior.x(), prior.y(), prior.theta() + float(dt)).matrix()
        xy = homog @ m[:2, :].T  # (n, 2) in the grid frame
        rel[k] = xy - (prior.x(), prior.y())
        col = np.floor((xy[:, 0] - ox) / res).astype(np.int64) + pad
        row = np.floor((xy[:, 1] - oy) / res).astype(np.int64) + pad
        ok = (row >= reach) & (row < hp - reach) & (col >= reach) & (col < wp - reach)
        row[~ok] = reach
        col[~ok] = reach
        base[k] = row * wp + col
        valid[k] = ok
    # Shifts are relative to the prior's own (sub-cell) position: shift (a, b) moves it by
    # (b * res, a * res) metres.

    # Coarse level: blocks of blk x blk shifts, bound = mean of the max-pooled field.
    starts = np.arange(-wc, wc + 1, blk)
    grid_a, grid_b = np.meshgrid(starts, starts, indexing="ij")
    sa, sb = grid_a.ravel(), grid_b.ravel()
    coarse_off = sa * wp + sb  # (S,)
    bounds = _scores(c_flat, base, valid, coarse_off[None, :]) / n  # (R, S)
    order = np.argsort(-bounds, axis=None, kind="stable")
    cand_r, cand_s = np.unravel_index(order, bounds.shape)
    cand_bound = bounds.ravel()[order]

    grid_fa, grid_fb = np.meshgrid(np.arange(blk), np.arange(blk), indexing="ij")
    fa, fb = grid_fa.ravel(), grid_fb.ravel()

    def expand(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fine scores of coarse candidates ``lo:hi``: (B, blk^2) scores, rotation, a, b."""
        r = cand_r[lo:hi]
        a = sa[cand_s[lo:hi]][:, None] + fa[None, :]
        b = sb[cand_s[lo:hi]][:, None] + fb[None, :]
        off = a * wp + b
        sc = _scores(f_flat, base[r], valid[r], off) / n
        sc[(a > wc) | (b > wc)] = -1.0  # past the window's far edge
        return sc, np.broadcast_to(r[:, None], a.shape), a, b

    best = -1.0
    best_rab = (kr, 0, 0)
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    i = 0
    while i < cand_bound.size and cand_bound[i] > best:
        j = min(i + BNB_BATCH, cand_bound.size)
        sc, r, a, b = expand(i, j)
        seen.append((sc, r, a, b))
        flat = int(np.argmax(sc))
        if sc.flat[flat] > best:
            best = float(sc.flat[flat])
            best_rab = (int(r.flat[flat]), int(a.flat[flat]), int(b.flat[flat]))
        i = j

    # Ambiguity: a distinct pose reaching ratio * best? Among the expanded blocks first, then
    # the remaining ones whose bound can still reach the threshold.
    threshold = config.match_ambiguity_ratio * best
    rb, ab, bb = best_rab
    q2 = float(np.mean(np.sum(rel[rb] ** 2, axis=1)))
    qbar = rel[rb].mean(axis=0)

    def distinct_max(sc: np.ndarray, r: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        dth = d_theta[r] - d_theta[rb]
        tx, ty = (b - bb) * res, (a - ab) * res
        cth, sth = np.cos(dth), np.sin(dth)
        # mean |(R(dth) - I) q + t|^2 over the best pose's endpoints q (relative, metres)
        rq_x = (cth - 1.0) * qbar[0] - sth * qbar[1]
        rq_y = sth * qbar[0] + (cth - 1.0) * qbar[1]
        msd = 2.0 * (1.0 - cth) * q2 + tx * tx + ty * ty + 2.0 * (tx * rq_x + ty * rq_y)
        far = msd >= (DISTINCT_RMS_CELLS * res) ** 2
        return float(sc[far].max()) if far.any() else -1.0

    second = max((distinct_max(*s) for s in seen), default=-1.0)
    while second < threshold and i < cand_bound.size and cand_bound[i] >= threshold:
        j = min(i + BNB_BATCH, cand_bound.size)
        second = max(second, distinct_max(*expand(i, j)))
        i = j

    cov = _olson_covariance(l_flat, base, valid, wp, best_rab, d_theta, step, res, wc, kr)
    lattice = gtsam.Pose2(prior.x() + bb * res, prior.y() + ab * res, prior.theta() + d_theta[rb])
    pose = _refine(fpad, pts, lattice, (ox - pad * res, oy - pad * res), res, step)
    ambiguous = second >= threshold
    overlap, overlap_score = _overlap(pts, grid, pose)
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


def _overlap(points: np.ndarray, grid: OccupancyGrid, pose: gtsam.Pose2) -> tuple[float, float]:
    """(fraction of endpoints on known cells of ``grid`` at ``pose``, mean field over them).

    "Known" is grown by one cell, so an endpoint just beside a mapped wall still counts.
    """
    m = pose.matrix()
    xy = points @ m[:2, :2].T + m[:2, 2]
    rc = grid.frame.xy_to_cell(xy)
    inside = grid.frame.contains(rc)
    if not inside.any():
        return 0.0, 0.0
    known = cv2.dilate(grid.known_mask().astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    rc = rc[inside]
    on = known[rc[:, 0], rc[:, 1]]
    if not on.any():
        return 0.0, 0.0
    field = likelihood_field(grid)
    vals = field[rc[on, 0], rc[on, 1]]
    return float(on.sum()) / len(points), float(vals.mean())


def _scores(
    field_flat: np.ndarray, base: np.ndarray, valid: np.ndarray, offsets: np.ndarray
) -> np.ndarray:
    """Sum of the field over the points for each rotation and shift.

    ``base`` (R, n) flat indices, ``valid`` (R, n) weights, ``offsets`` (R or 1, S) flat
    shifts; returns (R, S).
    """
    idx = base[:, None, :] + offsets[:, :, None]
    return np.einsum("rsn,rn->rs", field_flat[idx], valid)


def _olson_covariance(
    logf_flat: np.ndarray,
    base: np.ndarray,
    valid: np.ndarray,
    wp: int,
    best_rab: tuple[int, int, int],
    d_theta: np.ndarray,
    step: float,
    res: float,
    wc: int,
    kr: int,
) -> np.ndarray:
    """Covariance (x, y, theta in the grid frame; m^2, rad^2) of Olson's distribution
    ``p ~ prod_j (eps + (1 - eps) F_j)`` over the lattice neighbourhood of the best pose, plus
    the quantisation variance ``step^2 / 12`` of each search axis (so it is positive definite).
    """
    rb, ab, bb = best_rab
    rs = np.arange(max(0, rb - COV_HALF_STEPS), min(2 * kr, rb + COV_HALF_STEPS) + 1)
    sa = np.arange(max(-wc, ab - COV_HALF_CELLS), min(wc, ab + COV_HALF_CELLS) + 1)
    sb = np.arange(max(-wc, bb - COV_HALF_CELLS), min(wc, bb + COV_HALF_CELLS) + 1)
    ga, gb = np.meshgrid(sa, sb, indexing="ij")
    off = (ga * wp + gb).ravel()
    ll = _scores(logf_flat, base[rs], valid[rs], off[None, :])  # (Rn, S) log-likelihoods
    # A point off the map scores like one far from any wall: log(eps).
    ll += ((base.shape[1] - valid[rs].sum(axis=1)) * math.log(POINT_LIKELIHOOD_FLOOR))[:, None]
    w = np.exp(ll - ll.max())
    w /= w.sum()
    th = np.broadcast_to(d_theta[rs][:, None], w.shape)
    x = np.broadcast_to((gb.ravel() * res)[None, :], w.shape)
    y = np.broadcast_to((ga.ravel() * res)[None, :], w.shape)
    v = np.stack([x.ravel(), y.ravel(), th.ravel()], axis=1)  # (N, 3) lattice offsets
    wf = w.ravel()
    dev = v - wf @ v
    cov = (dev * wf[:, None]).T @ dev
    cov += np.diag([res * res / 12.0, res * res / 12.0, step * step / 12.0])
    return np.asarray(0.5 * (cov + cov.T))


def _bilinear(
    field: np.ndarray, xy: np.ndarray, origin: tuple[float, float], res: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Field (rows, cols) interpolated bilinearly between cell centres at metric points
    ``xy`` (n, 2) of a grid whose cell (0, 0) has its lower-left corner at ``origin``;
    returns the values (n,) and the gradients d/dx, d/dy (n,) per metre. Zero off the grid."""
    u = (xy[:, 0] - origin[0]) / res - 0.5  # continuous column, integers at cell centres
    v = (xy[:, 1] - origin[1]) / res - 0.5
    c0 = np.floor(u).astype(np.int64)
    r0 = np.floor(v).astype(np.int64)
    fu, fv = u - c0, v - r0
    h, w = field.shape
    inside = (c0 >= 0) & (c0 < w - 1) & (r0 >= 0) & (r0 < h - 1)
    c0 = np.where(inside, c0, 0)
    r0 = np.where(inside, r0, 0)
    f00 = field[r0, c0]
    f01 = field[r0, c0 + 1]
    f10 = field[r0 + 1, c0]
    f11 = field[r0 + 1, c0 + 1]
    val = (1 - fv) * ((1 - fu) * f00 + fu * f01) + fv * ((1 - fu) * f10 + fu * f11)
    du = (1 - fv) * (f01 - f00) + fv * (f11 - f10)
    dv = (1 - fu) * (f10 - f00) + fu * (f11 - f01)
    return val * inside, du * inside / res, dv * inside / res


def _refine(
    field: np.ndarray,
    pts: np.ndarray,
    start: gtsam.Pose2,
    origin: tuple[float, float],
    res: float,
    step: float,
) -> gtsam.Pose2:
    """Sub-cell refinement of the lattice optimum: Gauss-Newton on ``sum_j (1 - F(T p_j))^2``
    with the bilinearly interpolated field (as in Hector SLAM), over ``(x, y, theta)`` in the
    grid frame. Returns the iterate with the best interpolated score (``start`` if none is
    better) among those within ``REFINE_MAX_STEPS`` lattice steps of ``start`` on every axis
    (the lattice optimum can be a step off the continuous one: the map and the lookups are
    quantised)."""
    homog = np.hstack([pts, np.ones((pts.shape[0], 1))])

    def evaluate(p: gtsam.Pose2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xy = homog @ p.matrix()[:2, :].T
        val, gx, gy = _bilinear(field, xy, origin, res)
        return xy, val, gx, gy

    xy, val, gx, gy = evaluate(start)
    best_score, best_pose = float(val.mean()), start
    pose = start
    for _ in range(REFINE_ITERATIONS):
        # d(world point)/d(theta) = [-(y - ty), x - tx]
        j_th = -gx * (xy[:, 1] - pose.y()) + gy * (xy[:, 0] - pose.x())
        jac = -np.stack([gx, gy, j_th], axis=1)  # d(1 - F)/d(x, y, theta)
        h = jac.T @ jac
        h += np.diag(np.diag(h)) * 1e-3 + np.eye(3) * 1e-9
        delta = -np.linalg.solve(h, jac.T @ (1.0 - val))
        pose = gtsam.Pose2(pose.x() + delta[0], pose.y() + delta[1], pose.theta() + delta[2])
        if (
            abs(pose.x() - start.x()) > REFINE_MAX_STEPS * res
            or abs(pose.y() - start.y()) > REFINE_MAX_STEPS * res
            or abs(start.between(pose).theta()) > REFINE_MAX_STEPS * step
        ):
            break  # left the lattice optimum's basin: keep the best so far
        xy, val, gx, gy = evaluate(pose)
        score = float(val.mean())
        if score > best_score:
            best_score, best_pose = score, pose
        if np.max(np.abs(delta[:2])) < 1e-3 * res and abs(delta[2]) < 1e-3 * step:
            break
    return best_pose
