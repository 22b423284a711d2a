"""Log-odds occupancy grids: frames, scan integration, probability, tri-state and entropy views.

A grid is a numpy array indexed ``[row, col] = [y, x]`` in its own metric frame:
cell ``(r, c)`` covers ``[ox + c*res, ox + (c+1)*res) x [oy + r*res, oy + (r+1)*res)``,
where ``(ox, oy)`` is the metric position of the lower-left corner of cell ``(0, 0)``
(``origin``) and ``res`` the cell size in metres. Row 0 is the lowest ``y``, as in a
map_server map once its image is flipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numba
import numpy as np

from explore_slam.config import GridConfig

#: Tri-state values of :meth:`OccupancyGrid.tristate`.
UNKNOWN = np.int8(-1)
FREE = np.int8(0)
OCCUPIED = np.int8(1)


def transform_xy(pose: gtsam.Pose2, xy: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` of ``pose``'s frame in the outer frame, ``(N, 2)`` (through
    ``pose.matrix()``: one product for all of them)."""
    pts = np.asarray(xy, dtype=float).reshape(-1, 2)
    m = pose.matrix()
    return np.asarray(pts @ m[:2, :2].T + m[:2, 2]).reshape(-1, 2)


def box_around(cells: np.ndarray, margin: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Half-open ``(r0, r1, c0, c1)``: the bounding box of ``cells`` ``(k, 2)`` (rows and
    columns, at least one) grown by ``margin`` cells, clipped to ``shape``."""
    lo = np.maximum(cells.min(axis=0) - margin, 0)
    hi = np.minimum(cells.max(axis=0) + margin + 1, shape)
    return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])


def finite_points(xy: np.ndarray) -> np.ndarray:
    """The rows of ``xy`` (any shape that holds ``(N, 2)`` points) with both coordinates
    finite, as a C-contiguous float64 ``(M, 2)`` array (a view of ``xy`` when it is one
    already and every point is finite): what the compiled kernels take."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    fin = np.isfinite(pts)
    if fin.all():
        return np.ascontiguousarray(pts)
    return np.ascontiguousarray(pts[fin[:, 0] & fin[:, 1]])


@dataclass(frozen=True)
class GridFrame:
    """Where a grid lies in its metric frame: cell size, lower-left corner and shape."""

    resolution: float
    """Cell size in metres."""
    origin: tuple[float, float]
    """Metric ``(x, y)`` of the lower-left corner of cell ``(0, 0)``."""
    shape: tuple[int, int]
    """``(rows, cols)``."""

    @classmethod
    def around(
        cls, center: tuple[float, float], half_size_m: float, resolution: float
    ) -> GridFrame:
        """A square frame of side ``2 * half_size_m`` centred on ``center`` (cells aligned to 0)."""
        n = int(math.ceil(half_size_m / resolution))
        cx = math.floor(center[0] / resolution)
        cy = math.floor(center[1] / resolution)
        origin = ((cx - n) * resolution, (cy - n) * resolution)
        return cls(resolution, origin, (2 * n + 1, 2 * n + 1))

    def xy_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Metric points ``(N, 2)`` as ``[x, y]`` to integer cells ``(N, 2)`` as ``[row, col]``."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=1)

    def cell_to_xy(self, rc: np.ndarray) -> np.ndarray:
        """Cells ``(N, 2)`` as ``[row, col]`` to the metric centres ``(N, 2)`` as ``[x, y]``."""
        rc = np.asarray(rc, dtype=float).reshape(-1, 2)
        x = self.origin[0] + (rc[:, 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[:, 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=1)

    def contains(self, rc: np.ndarray) -> np.ndarray:
        """Boolean ``(N,)``: which cells ``(N, 2)`` lie inside the grid."""
        rc = np.asarray(rc).reshape(-1, 2)
        return (
            (rc[:, 0] >= 0)
            & (rc[:, 0] < self.shape[0])
            & (rc[:, 1] >= 0)
            & (rc[:, 1] < self.shape[1])
        )

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` in metres."""
        x0, y0 = self.origin
        return (x0, y0, x0 + self.shape[1] * self.resolution, y0 + self.shape[0] * self.resolution)


class OccupancyGrid:
    """A log-odds occupancy grid (float32, ``[row, col] = [y, x]``) in its own frame."""

    def __init__(self, logodds: np.ndarray, frame: GridFrame, config: GridConfig | None = None):
        if logodds.shape != frame.shape:
            raise ValueError(f"logodds shape {logodds.shape} does not match frame {frame.shape}")
        self.logodds = np.ascontiguousarray(logodds, dtype=np.float32)
        self.frame = frame
        self.config = config or GridConfig()

    @classmethod
    def empty(cls, frame: GridFrame, config: GridConfig | None = None) -> OccupancyGrid:
        return cls(np.zeros(frame.shape, dtype=np.float32), frame, config)

    def copy(self) -> OccupancyGrid:
        return OccupancyGrid(self.logodds.copy(), self.frame, self.config)

    @property
    def resolution(self) -> float:
        return self.frame.resolution

    @property
    def shape(self) -> tuple[int, int]:
        return self.frame.shape

    # ----------------------------------------------------------------- views
    def probability(self) -> np.ndarray:
        """Occupancy probability P(O) per cell, float32 in [0, 1]; 0.5 is unknown."""
        return (1.0 / (1.0 + np.exp(-self.logodds))).astype(np.float32)

    def tristate(self) -> np.ndarray:
        """int8 per cell: :data:`UNKNOWN` (-1), :data:`FREE` (0) or :data:`OCCUPIED` (1)."""
        t = self.config.known_threshold
        out = np.full(self.shape, UNKNOWN, dtype=np.int8)
        out[self.logodds < -t] = FREE
        out[self.logodds > t] = OCCUPIED
        return out

    def free_mask(self) -> np.ndarray:
        return self.logodds < -self.config.known_threshold

    def occupied_mask(self) -> np.ndarray:
        return self.logodds > self.config.known_threshold

    def known_mask(self) -> np.ndarray:
        return np.abs(self.logodds) > self.config.known_threshold

    def entropy(self) -> np.ndarray:
        """Eq. 1: h = -P(O) log2 P(O) - P(E) log2 P(E) per cell, in bits (1 for unknown)."""
        return entropy_of_logodds(self.logodds)

    # ------------------------------------------------------------ integration
    def integrate_scan(
        self,
        pose: gtsam.Pose2,
        angles: np.ndarray,
        ranges: np.ndarray,
        hits: np.ndarray,
        hit_extension_m: float = 0.0,
    ) -> tuple[int, int, int, int]:
        """Integrate one scan taken at ``pose`` (the sensor's pose in this grid's frame).

        ``angles`` (n,) are beam angles in radians relative to the heading, ``ranges`` (n,)
        in metres, ``hits`` (n,) bool. Every cell a beam passes through gets ``l_free``, the
        cell where a hit beam ends gets ``l_occ`` (taking precedence over free in the same
        scan), and a beam without a hit frees cells up to its range and marks nothing past it.
        Between two adjacent beams at most ``config.beam_fill_m`` apart, the cells neither
        passed through are freed up to the nearer of their ranges (short of the cell there
        where a beam returned).
        Each cell is updated at most once per scan.

        With ``hit_extension_m > 0`` a hit beam frees the cells before the cell of its
        measured range and marks occupied the cell ``hit_extension_m`` further along (at most
        0.49 of a cell): a return from a surface on a cell boundary then marks the obstacle
        cell behind the boundary, and no cell at or past the measured range is ever freed.

        Returns the half-open cells ``(r0, r1, c0, c1)`` the scan may have touched
        (:func:`scan_box`); no cell outside them changes.
        """
        c = self.config
        ranges = np.ascontiguousarray(ranges, dtype=np.float64)
        _integrate(
            self.logodds,
            float(pose.x()),
            float(pose.y()),
            float(pose.theta()),
            np.ascontiguousarray(angles, dtype=np.float64),
            ranges,
            np.ascontiguousarray(hits, dtype=np.bool_),
            self.frame.origin[0],
            self.frame.origin[1],
            self.frame.resolution,
            c.l_free,
            c.l_occ,
            c.l_min,
            c.l_max,
            float(hit_extension_m),
            1.0,
            True,
            c.beam_fill_m,
        )
        return scan_box(self.frame, pose, ranges, hit_extension_m)


def accumulate_scan(
    total: np.ndarray,
    frame: GridFrame,
    pose: gtsam.Pose2,
    angles: np.ndarray,
    ranges: np.ndarray,
    hits: np.ndarray,
    config: GridConfig,
    hit_extension_m: float = 0.0,
    sign: float = 1.0,
) -> tuple[int, int, int, int]:
    """Add (``sign = 1``) or take away (``sign = -1``) one scan's log-odds in ``total``,
    float64 ``frame.shape``, without clamping: the same cells and increments as
    :meth:`OccupancyGrid.integrate_scan`, so a map kept as this sum and clamped where it is
    read can move a scan by taking it away at its old pose and adding it at its new one.

    Returns the half-open cells ``(r0, r1, c0, c1)`` of ``total`` the scan may have touched.
    """
    if total.dtype != np.float64 or total.shape != frame.shape:
        raise ValueError("total must be float64 of the frame's shape")
    ranges = np.ascontiguousarray(ranges, dtype=np.float64)
    res = frame.resolution
    _integrate(
        total,
        float(pose.x()),
        float(pose.y()),
        float(pose.theta()),
        np.ascontiguousarray(angles, dtype=np.float64),
        ranges,
        np.ascontiguousarray(hits, dtype=np.bool_),
        frame.origin[0],
        frame.origin[1],
        res,
        config.l_free,
        config.l_occ,
        config.l_min,
        config.l_max,
        float(hit_extension_m),
        float(sign),
        False,
        config.beam_fill_m,
    )
    return scan_box(frame, pose, ranges, hit_extension_m)


def scan_box(
    frame: GridFrame, pose: gtsam.Pose2, ranges: np.ndarray, hit_extension_m: float = 0.0
) -> tuple[int, int, int, int]:
    """The half-open cells ``(r0, r1, c0, c1)`` of ``frame`` that a scan from ``pose`` with
    ``ranges`` may touch: the integration kernel's own bounding box (``_integrate``, the same
    arithmetic), beyond which it writes nothing. Empty (``r0 == r1`` or ``c0 == c1``) when
    the scan lies outside the frame."""
    res = frame.resolution
    max_r = float(ranges.max()) if ranges.size else 0.0
    reach = (max_r + min(hit_extension_m, 0.49 * res)) / res + 2.0
    gx = (pose.x() - frame.origin[0]) / res
    gy = (pose.y() - frame.origin[1]) / res
    rows, cols = frame.shape
    r0 = max(0, math.floor(gy - reach))
    r1 = min(rows, math.floor(gy + reach) + 1)
    c0 = max(0, math.floor(gx - reach))
    c1 = min(cols, math.floor(gx + reach) + 1)
    return r0, max(r0, r1), c0, max(c0, c1)


def entropy_of_logodds(logodds: np.ndarray) -> np.ndarray:
    """Eq. 1 in bits, from log-odds: the binary entropy of P(O) = sigmoid(logodds).

    Exactly 1 bit at 0 (unknown) and symmetric in the sign; float32 like the grids.
    """
    src = np.ascontiguousarray(logodds, dtype=np.float32)
    out = np.empty_like(src)
    _entropy(src.ravel(), out.ravel())
    return out


@numba.njit(cache=True, nogil=True, fastmath=True)
def _entropy(lo: np.ndarray, out: np.ndarray) -> None:
    """h(l) = log2(1 + e^-|l|) + |l| e^-|l| / ((1 + e^-|l|) ln 2), the stable form of Eq. 1."""
    inv_ln2 = 1.0 / math.log(2.0)
    for i in range(lo.shape[0]):
        a = abs(float(lo[i]))
        if a == 0.0:
            out[i] = 1.0
        elif a > 60.0:
            out[i] = 0.0
        else:
            e = math.exp(-a)
            out[i] = (math.log1p(e) + a * e / (1.0 + e)) * inv_ln2


@numba.njit(cache=True, nogil=True)
def _integrate(
    logodds: np.ndarray,
    sx: float,
    sy: float,
    stheta: float,
    angles: np.ndarray,
    ranges: np.ndarray,
    hits: np.ndarray,
    ox: float,
    oy: float,
    res: float,
    l_free: float,
    l_occ: float,
    l_min: float,
    l_max: float,
    hit_ext: float = 0.0,
    scale: float = 1.0,
    clamp: bool = True,
    fill_m: float = 0.0,
) -> None:
    """Add one scan's log-odds (times ``scale``) to ``logodds``, clamped to ``[l_min, l_max]``
    after the update if ``clamp`` (:meth:`OccupancyGrid.integrate_scan`; ``fill_m`` is
    ``GridConfig.beam_fill_m``)."""
    rows, cols = logodds.shape
    n = angles.shape[0]
    # Bounding box of the scan, so the scratch marks stay small.
    max_r = 0.0
    for i in range(n):
        if ranges[i] > max_r:
            max_r = ranges[i]
    gx = (sx - ox) / res
    gy = (sy - oy) / res
    # Less than half a cell, so the occupied mark never skips past a wall's first cell.
    ext = min(hit_ext, 0.49 * res)
    reach = (max_r + ext) / res + 2.0
    r0 = max(0, int(math.floor(gy - reach)))
    r1 = min(rows, int(math.floor(gy + reach)) + 1)
    c0 = max(0, int(math.floor(gx - reach)))
    c1 = min(cols, int(math.floor(gx + reach)) + 1)
    if r0 >= r1 or c0 >= c1:
        return
    marks = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)  # 1 free, 2 occupied
    for i in range(n):
        a = stheta + angles[i]
        rng = ranges[i]
        ex = gx + math.cos(a) * rng / res
        ey = gy + math.sin(a) * rng / res
        if hits[i] and ext > 0.0:
            # Free strictly before the measured end's cell, occupied a little beyond it.
            _trace(marks, r0, c0, gx, gy, ex, ey, np.uint8(0))
            px = gx + math.cos(a) * (rng + ext) / res
            py = gy + math.sin(a) * (rng + ext) / res
            _mark(marks, r0, c0, int(math.floor(py)), int(math.floor(px)), np.uint8(2))
        else:
            _trace(marks, r0, c0, gx, gy, ex, ey, np.uint8(2) if hits[i] else np.uint8(1))
    if fill_m > res and n > 1:  # beams no more than a cell apart leave nothing to fill
        _fill_between(marks, r0, c0, gx, gy, stheta, angles, ranges, hits, res, fill_m)
    for rr in range(r1 - r0):
        for cc in range(c1 - c0):
            m = marks[rr, cc]
            if m == 0:
                continue
            v = logodds[r0 + rr, c0 + cc] + scale * (l_occ if m == 2 else l_free)
            if clamp:
                if v < l_min:
                    v = l_min
                elif v > l_max:
                    v = l_max
            logodds[r0 + rr, c0 + cc] = v


@numba.njit(cache=True, nogil=True)
def _fill_between(
    marks: np.ndarray,
    r0: int,
    c0: int,
    gx: float,
    gy: float,
    stheta: float,
    angles: np.ndarray,
    ranges: np.ndarray,
    hits: np.ndarray,
    res: float,
    fill_m: float,
) -> None:
    """Free the cells between adjacent beams that neither beam passed through.

    Beyond the range where two adjacent beams lie more than a cell apart, a scan leaves
    unknown cells between them. Up to the nearer of the two ranges, and as far as the beams
    lie at most ``fill_m`` apart, rays between them (no more than a cell apart) free the
    cells before their ends: the space between two returns, narrower than ``fill_m``, is free
    (a thing in it would be narrower than that). The cell at a ray's end is left alone where
    either beam returned, so no cell at or past a measured return is freed; between two
    beams without a return it is freed, as theirs are (the edge of what the sensor reaches
    is then as smooth as the beams'). The beams are taken in their order, the last with the
    first; a pair fills only as far out as it lies at most ``fill_m`` apart (one of a wide
    field of view's two edges, say, only next to the sensor).
    """
    n = angles.shape[0]
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        d = angles[j] - angles[i]
        if d > math.pi:
            d -= 2.0 * math.pi
        elif d < -math.pi:
            d += 2.0 * math.pi
        ad = abs(d)
        near = min(ranges[i], ranges[j])
        if not near * ad > res:
            continue  # the beams are never more than a cell apart where they may fill
        reach = min(near, fill_m / ad)
        m = int(math.ceil(reach * ad / res - 1e-9)) - 1
        start = max(res / ad - res, 0.0)  # nearer than this the beams are a cell apart
        end = np.uint8(0) if hits[i] or hits[j] or reach < near else np.uint8(1)
        for k in range(1, m + 1):
            a = stheta + angles[i] + d * k / (m + 1)
            ca, sa = math.cos(a), math.sin(a)
            _trace(
                marks,
                r0,
                c0,
                gx + ca * start / res,
                gy + sa * start / res,
                gx + ca * reach / res,
                gy + sa * reach / res,
                end,
            )


@numba.njit(cache=True, nogil=True, inline="always")
def _mark(marks: np.ndarray, r0: int, c0: int, row: int, col: int, value: np.uint8) -> None:
    rr = row - r0
    cc = col - c0
    if 0 <= rr < marks.shape[0] and 0 <= cc < marks.shape[1]:
        if value > marks[rr, cc]:
            marks[rr, cc] = value


@numba.njit(cache=True, nogil=True)
def _trace(
    marks: np.ndarray,
    r0: int,
    c0: int,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    end_value: np.uint8,
) -> None:
    """Exact cell traversal (Amanatides & Woo) from (x0, y0) to (x1, y1) in cell units.

    Cells before the end cell are marked free; the end cell gets ``end_value``
    (0 leaves it alone, 1 free, 2 occupied).
    """
    col = int(math.floor(x0))
    row = int(math.floor(y0))
    end_col = int(math.floor(x1))
    end_row = int(math.floor(y1))
    dx = x1 - x0
    dy = y1 - y0
    step_c = 1 if dx > 0 else -1
    step_r = 1 if dy > 0 else -1
    inf = 1e30
    t_dx = abs(1.0 / dx) if dx != 0.0 else inf
    t_dy = abs(1.0 / dy) if dy != 0.0 else inf
    if dx > 0:
        t_mx = (col + 1 - x0) * t_dx
    elif dx < 0:
        t_mx = (x0 - col) * t_dx
    else:
        t_mx = inf
    if dy > 0:
        t_my = (row + 1 - y0) * t_dy
    elif dy < 0:
        t_my = (y0 - row) * t_dy
    else:
        t_my = inf
    # A start on a grid line with a subnormal step along it: 0 * inf, the line is crossed at once.
    if t_mx != t_mx:
        t_mx = 0.0
    if t_my != t_my:
        t_my = 0.0
    free = np.uint8(1)
    n_steps = abs(end_col - col) + abs(end_row - row)
    for _ in range(n_steps):
        _mark(marks, r0, c0, row, col, free)
        if t_mx < t_my:
            t_mx += t_dx
            col += step_c
        else:
            t_my += t_dy
            row += step_r
    _mark(marks, r0, c0, row, col, end_value)
