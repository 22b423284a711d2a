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
distance shrinks from ``icp_max_distance_m`` to a few range sigmas over the iterations.

Frames: ``points`` and ``reference`` are (n, 2) endpoints in metres, each in its own robot
frame; ``guess`` and the result are the new scan's pose in the reference scan's frame.
Covariances are in GTSAM's convention for ``Pose2`` (x, y in the new scan's frame, then
heading), as :meth:`explore_slam.slam.pose_graph.PoseGraph.add_loop` takes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial import cKDTree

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


@dataclass(frozen=True, eq=False)
class ReferenceScan:
    """A reference scan prepared for :func:`register`: its points, their search tree and
    their oriented line normals. Prepare once per scan that is registered against often."""

    points: np.ndarray
    """(m, 2) finite endpoints, metres, in the scan's robot frame."""
    tree: cKDTree
    normals: np.ndarray
    """(m, 2) unit normals pointing toward the sensor (the origin)."""
    has_normal: np.ndarray
    """bool (m,): the point's neighbourhood is line-like and compact."""


def prepare(reference: np.ndarray) -> ReferenceScan:
    """The :class:`ReferenceScan` of ``reference`` ((m, 2) endpoints in metres)."""
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, 2)
    ref = ref[np.all(np.isfinite(ref), axis=1)]
    tree = cKDTree(ref)
    if len(ref) < 3:
        return ReferenceScan(ref, tree, np.zeros_like(ref), np.zeros(len(ref), dtype=bool))
    normals, ok = line_normals(ref, tree)
    return ReferenceScan(ref, tree, normals, ok)


def line_normals(reference: np.ndarray, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (n, 2) of ``reference``'s local lines, pointing toward the sensor at the
    origin, and a bool (n,) of the points that have one (their neighbourhood is line-like and
    compact). The principal axes of each 2 x 2 neighbourhood covariance in closed form."""
    k = min(NORMAL_NEIGHBOURS, len(reference))
    dist, idx = tree.query(reference, k=k)
    nb = reference[idx]  # (n, k, 2)
    centred = nb - nb.mean(axis=1, keepdims=True)
    a = np.einsum("nk,nk->n", centred[:, :, 0], centred[:, :, 0]) / k
    b = np.einsum("nk,nk->n", centred[:, :, 0], centred[:, :, 1]) / k
    c = np.einsum("nk,nk->n", centred[:, :, 1], centred[:, :, 1]) / k
    # Major axis at angle phi = atan2(2b, a - c) / 2; the normal is perpendicular to it.
    phi = 0.5 * np.arctan2(2.0 * b, a - c)
    normals = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
    half = np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    lo = np.sqrt(np.maximum(0.5 * (a + c) - half, 0.0))
    hi = np.sqrt(np.maximum(0.5 * (a + c) + half, 0.0))
    # Oriented toward the reference sensor (the origin): the side of the surface it saw.
    flip = np.einsum("ij,ij->i", normals, reference) > 0.0
    normals[flip] *= -1.0
    flat = lo <= LINE_FLATNESS * np.maximum(hi, 1e-12)
    ok = flat & (dist[:, -1] <= NORMAL_MAX_RADIUS_M) & (k >= 3)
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
    scales the covariance and the smallest pairing distance. Returns None when either scan
    has too few points or too few pairs form (nothing to register).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    prepared = reference if isinstance(reference, ReferenceScan) else prepare(reference)
    ref = prepared.points
    if len(pts) < 10 or len(ref) < 10:
        return None
    tree, normals, has_normal = prepared.tree, prepared.normals, prepared.has_normal
    x = np.array([guess.x(), guess.y(), guess.theta()], dtype=np.float64)
    floor = MIN_PAIRING_SIGMAS * max(range_sigma_m, 1e-3)
    gate = max(max_distance_m, floor)
    converged = False
    dx = np.zeros(3)
    jtj = np.eye(3)
    res = np.zeros(0)
    w = np.zeros(0)
    for _ in range(MAX_ITERATIONS):
        c, s = math.cos(x[2]), math.sin(x[2])
        rot = np.array([[c, -s], [s, c]])
        moved = pts @ rot.T + x[:2]
        dist, idx = tree.query(moved, distance_upper_bound=gate)
        pair = np.isfinite(dist)
        pair[pair] &= has_normal[idx[pair]]
        # A surface is seen from one side: the new sensor must stand on the side the
        # reference saw, or the two faces of a thin wall would be paired (a wall's
        # thickness of error, confidently).
        j = idx[pair]
        pair[pair] &= np.einsum("ij,ij->i", normals[j], x[:2] - ref[j]) > 0.0
        if int(pair.sum()) < 10:
            return None
        p, q, nrm = moved[pair], ref[idx[pair]], normals[idx[pair]]
        res = np.einsum("ij,ij->i", nrm, p - q)
        rp = (pts[pair]) @ rot.T  # rotated, not translated: d(moved)/d(theta) = perp(rp)
        jac = np.column_stack([nrm[:, 0], nrm[:, 1], nrm[:, 1] * rp[:, 0] - nrm[:, 0] * rp[:, 1]])
        a = np.abs(res)
        w = np.where(a <= HUBER_M, 1.0, HUBER_M / np.maximum(a, 1e-12))
        jtj = jac.T @ (jac * w[:, None])
        jtr = jac.T @ (w * res)
        try:
            dx = -np.linalg.solve(jtj + 1e-9 * np.eye(3), jtr)
        except np.linalg.LinAlgError:
            return None
        x += dx
        gate = max(floor, 0.7 * gate)
        if gate <= floor and np.max(np.abs(dx)) < CONVERGED_STEP:
            converged = True
            break
    else:
        # Out of iterations: converged if it has settled (pairings that flip back and forth
        # at the pairing distance leave a step of this order).
        converged = bool(np.max(np.abs(dx)) < SETTLED_STEP)
    n_pairs = len(res)
    dof = max(n_pairs - 3, 1)
    sigma2 = max(float(np.sum(w * res * res)) / dof, range_sigma_m**2)
    # A weak prior (PRIOR_SIGMA) bounds the covariance along directions the scans leave
    # unconstrained (along a featureless corridor), keeping the pose graph well conditioned.
    info = jtj / sigma2 + np.eye(3) / PRIOR_SIGMA**2
    try:
        cov_world = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    # From (x, y, theta) of the pose in the reference frame to GTSAM's tangent at the pose.
    c, s = math.cos(x[2]), math.sin(x[2])
    a_rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = a_rot @ cov_world @ a_rot.T
    return IcpResult(
        pose=gtsam.Pose2(float(x[0]), float(x[1]), float(x[2])),
        covariance=np.asarray(0.5 * (cov + cov.T)),
        inlier_fraction=n_pairs / len(pts),
        rmse_m=float(math.sqrt(np.mean(res * res))),
        n_pairs=n_pairs,
        converged=converged,
    )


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
