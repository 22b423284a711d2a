"""The map DB of Table 1 and the local-map merge of Algorithm 1.

Every node keeps the grid built from its own scan, in its own frame, forever: it is
never re-rasterised. A *map* of the DB is a set of member nodes with their poses in
the map's frame (the frame of its reference node). A new node starts a map of its
own with pose (0, 0, 0); a loop closure merges the loop nodes' maps into the
revisited node's map (Algorithm 1), and every node that shared a merged map gets
its pose in the new map. The merged grid itself is rendered on demand, and only in
a window around the robot, by placing the member grids at their poses and adding
their log-odds; so an optimisation of the pose graph only rewrites poses
(:meth:`Atlas.refresh`) and the cost of a decision does not grow with the map.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import gtsam
import numba
import numpy as np

from explore_slam.config import GridConfig
from explore_slam.grid import GridFrame, OccupancyGrid


@dataclass
class LocalMap:
    """A map of the DB: ``{id, gridmap, {node ids}, {pose of each node in this map}}``."""

    id: int
    reference: int
    """The node whose frame is this map's frame."""
    poses: dict[int, gtsam.Pose2] = field(default_factory=dict)
    """Pose of each member node in this map's frame (``pose_{id, node}`` of Table 1)."""

    @property
    def nodes(self) -> list[int]:
        return list(self.poses)


class Atlas:
    """Local grids per node, maps of nodes, and where each map lies in the estimate frame."""

    def __init__(self, config: GridConfig | None = None):
        self.config = config or GridConfig()
        self.grids: dict[int, OccupancyGrid] = {}
        self.grid_poses: dict[int, gtsam.Pose2] = {}
        """Pose of each node's grid frame in the node's frame."""
        self.maps: dict[int, LocalMap] = {}
        self.node_map: dict[int, int] = {}
        self.frame_pose: dict[int, gtsam.Pose2] = {}
        """Pose of each map's frame in the estimate (start) frame."""
        self._next_map = 1
        self.version = 0
        """Counts the changes of what a render shows (a node added, maps merged, poses
        rewritten): two renders of the same maps and window at one version are equal."""
        # Where every node is (its estimate, x y theta) and how far its grid reaches from it,
        # as arrays, so finding the nodes near the robot and placing their grids in a render
        # cost no Python loop over the map. A row is rewritten whenever the node's map frame
        # or its pose in the map changes (:meth:`_place`): it is :meth:`estimate`, exactly.
        self._ids = np.zeros(0, dtype=np.int64)
        self._index: dict[int, int] = {}
        self._est = np.zeros((0, 3))
        self._reach = np.zeros(0)
        self._geometry = np.zeros((0, 10))
        """Per node (rows as :attr:`_est`'s): its grid pose (x, y, theta), cell size, origin
        (x, y) and the box of its known cells (first row, first column, end row, end column),
        for :meth:`render`: a grid is warped only over that box, since its unknown cells
        (log-odds 0) add nothing to a merge. A grid is never changed once added."""

    # ------------------------------------------------------------- building
    def add_node(
        self,
        node_id: int,
        grid: OccupancyGrid,
        estimate: gtsam.Pose2,
        grid_pose: gtsam.Pose2 | None = None,
    ) -> int:
        """A new node's local map: a map of its own, the node at (0, 0, 0). Returns the map id.

        ``grid_pose`` is the pose of the grid's frame in the node's frame (identity by
        default). A node's grid may be kept axis-aligned with the estimate frame as it was
        when the node was made, so rendering it later needs no resampling by a large angle.
        """
        if node_id in self.grids:
            raise ValueError(f"node {node_id} already has a local map")
        map_id = self._next_map
        self._next_map += 1
        self.version += 1
        self.grids[node_id] = grid
        self.grid_poses[node_id] = grid_pose if grid_pose is not None else gtsam.Pose2()
        gp, f = self.grid_poses[node_id], grid.frame
        geometry = (gp.x(), gp.y(), gp.theta(), f.resolution, *f.origin)
        self._geometry = np.vstack([self._geometry, [*geometry, *_known_box(grid.logodds)]])
        grid.logodds.flags.writeable = False  # its known box above stays true
        self.maps[map_id] = LocalMap(map_id, node_id, {node_id: gtsam.Pose2()})
        self.node_map[node_id] = map_id
        self.frame_pose[map_id] = estimate
        xmin, ymin, xmax, ymax = grid.frame.extent
        gp = self.grid_poses[node_id]
        corners = [gp.transformFrom(gtsam.Point2(x, y)) for x in (xmin, xmax) for y in (ymin, ymax)]
        self._index[node_id] = len(self._ids)
        self._ids = np.append(self._ids, node_id)
        self._est = np.vstack([self._est, np.zeros((1, 3))])
        self._place(node_id)  # the row is estimate(), as every later rewrite makes it
        self._reach = np.append(self._reach, max(float(np.hypot(*c)) for c in corners))
        return map_id

    def map_of(self, node_id: int) -> LocalMap:
        return self.maps[self.node_map[node_id]]

    def pose_in_map(self, node_id: int) -> gtsam.Pose2:
        return self.map_of(node_id).poses[node_id]

    def estimate(self, node_id: int) -> gtsam.Pose2:
        """The node's pose in the estimate frame, through its map."""
        m = self.map_of(node_id)
        return self.frame_pose[m.id].compose(m.poses[node_id])

    def merge_loop(self, sequence: list[int], relative: dict[int, gtsam.Pose2]) -> int:
        """Algorithm 1: merge the maps of the loop nodes into the revisited node's map.

        ``sequence`` is the loop ``node_1 -> ... -> node_n`` (``node_1`` revisited);
        ``relative[i]`` is ``tr_{1,i}``, the corrected pose of node ``i`` relative to
        ``node_1`` (lines 1-3: the composition of Edge+ along the loop). Returns ``m_1``.
        """
        n1 = sequence[0]
        m1 = self.map_of(n1)
        self.version += 1
        pose_m1_n1 = m1.poses[n1]
        for ni in sequence[1:]:
            mi_id = self.node_map[ni]
            if mi_id == m1.id:
                continue
            mi = self.maps[mi_id]
            # Lines 4-7: tr_{m1,mi} = pose_{m1,node1} (+) tr_{1,i} (+) (-)pose_{mi,nodei}.
            tr = pose_m1_n1.compose(relative[ni]).compose(mi.poses[ni].inverse())
            # Lines 10-18: every node sharing map_mi moves into map_m1 at its composed pose.
            for k, pose_mi_k in mi.poses.items():
                m1.poses[k] = tr.compose(pose_mi_k)
                self.node_map[k] = m1.id
            self._place_members(m1.id, list(mi.poses))
            del self.maps[mi_id]
            del self.frame_pose[mi_id]
        return m1.id

    def refresh(self, estimates: dict[int, gtsam.Pose2]) -> None:
        """Rewrite the poses of the nodes whose estimates changed (and where their maps lie).

        ``estimates``: the corrected estimate-frame poses of the nodes that moved; every other
        node keeps its pose in the estimate frame. Only poses change; no grid is touched. The
        work is the nodes given, plus the members of a map whose reference moved (their poses
        in that map are relative to it): after a loop the caller passes only the nodes the
        optimisation moved, which are near the loop, not the whole map.
        """
        if estimates:
            self.version += 1
        touched: dict[int, list[int]] = {}
        for k in estimates:
            touched.setdefault(self.node_map[k], []).append(k)
        for mid, ks in touched.items():
            m = self.maps[mid]
            ref = estimates.get(m.reference)
            if ref is not None:
                old = self.frame_pose[mid]
                self.frame_pose[mid] = ref
                ref_inv = ref.inverse()
                for k, p in m.poses.items():
                    est = estimates.get(k)
                    m.poses[k] = ref_inv.compose(est if est is not None else old.compose(p))
                ks = list(m.poses)  # every member's pose in the map was rewritten
            else:
                ref_inv = self.frame_pose[mid].inverse()
                for k in ks:
                    m.poses[k] = ref_inv.compose(estimates[k])
            self._place_members(mid, ks)

    def _place(self, node_id: int) -> None:
        est = self.estimate(node_id)
        self._est[self._index[node_id]] = (est.x(), est.y(), est.theta())

    def _place_members(self, map_id: int, nodes: list[int]) -> None:
        """:meth:`_place` of ``nodes``, members of map ``map_id``, in one write."""
        if not nodes:
            return
        frame, poses = self.frame_pose[map_id], self.maps[map_id].poses
        rows = [self._index[k] for k in nodes]
        placed = [frame.compose(poses[k]) for k in nodes]
        self._est[rows] = [(e.x(), e.y(), e.theta()) for e in placed]

    # ------------------------------------------------------------ rendering
    def members_near(
        self, map_ids: Iterable[int], center: gtsam.Pose2, radius_m: float
    ) -> list[tuple[int, gtsam.Pose2]]:
        """Member nodes of ``map_ids`` whose grids may reach within ``radius_m`` of ``center``.

        Returns ``(node, pose of the node in the estimate frame)`` pairs, sorted by node id.
        """
        return [(k, self.estimate(k)) for k in self._members_near(map_ids, center, radius_m)]

    def _members_near(
        self, map_ids: Iterable[int], center: gtsam.Pose2, radius_m: float
    ) -> list[int]:
        wanted = set(map_ids)
        return [k for k in self.nodes_near(center, radius_m) if self.node_map[k] in wanted]

    def nodes_near(self, center: gtsam.Pose2, radius_m: float) -> list[int]:
        """Nodes (sorted) whose grids may reach within ``radius_m`` of ``center``'s position."""
        idx = _within_reach(self._est, self._reach, center.x(), center.y(), float(radius_m))
        return np.sort(self._ids[idx]).tolist()

    def maps_near(self, center: gtsam.Pose2, radius_m: float) -> set[int]:
        """Maps with a member whose grid may reach within ``radius_m`` of ``center``."""
        return {self.node_map[k] for k in self.nodes_near(center, radius_m)}

    def render(
        self, placed: list[tuple[int, gtsam.Pose2]], frame_pose: gtsam.Pose2, window: GridFrame
    ) -> OccupancyGrid:
        """The merged grid of the given nodes, in the frame ``frame_pose`` over ``window``.

        ``placed`` pairs each node with its pose in the estimate frame; its grid is moved
        into the window (nearest cell, so values are not blurred) and log-odds are added,
        then clamped: the map merge of Algorithm 1, line 8. The placements (each window
        pixel's source pixel in each grid, and the window pixels each grid covers) are
        computed for all grids at once; only the resampling is done grid by grid. Most grids
        lie on the window's cell lattice but for corrections too small to change a cell's
        nearest source (:func:`_integer_shifts`): those are added as shifted slices, the
        same cells a warp would pick, at a fraction of its cost.
        """
        est = np.array([(p.x(), p.y(), p.theta()) for _, p in placed]).reshape(-1, 3)
        return self._render([k for k, _ in placed], est, frame_pose, window)

    def _render(
        self,
        nodes: list[int],
        est: np.ndarray | None,
        frame_pose: gtsam.Pose2,
        window: GridFrame,
    ) -> OccupancyGrid:
        """:meth:`render` of ``nodes`` at the estimates ``est`` (rows x, y, theta), or at
        their kept estimates (:attr:`_est`) when ``est`` is None."""
        acc = np.zeros(window.shape, dtype=np.float32)
        if nodes:
            rows = [self._index[k] for k in nodes]
            if est is None:
                est = self._est[rows]
            moves, boxes = _placements(est, self._geometry[rows], frame_pose, window)
            shifts = _integer_shifts(moves, boxes)
            for k, m, (c0, r0, c1, r1), (shifted, sx, sy) in zip(
                nodes, moves, boxes.tolist(), shifts.tolist(), strict=True
            ):
                if c0 >= c1 or r0 >= r1:
                    continue
                view = acc[r0:r1, c0:c1]
                if shifted:
                    _add_shifted(view, self.grids[k].logodds, sx, sy)
                    continue
                warped = cv2.warpAffine(
                    self.grids[k].logodds,
                    m,
                    (c1 - c0, r1 - r0),
                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0.0,
                )
                _add_into(view, warped)
        np.clip(acc, self.config.l_min, self.config.l_max, out=acc)
        return OccupancyGrid(acc, window, self.config)

    def render_maps(
        self, map_ids: Iterable[int], frame_pose: gtsam.Pose2, window: GridFrame
    ) -> OccupancyGrid:
        """Render the maps ``map_ids`` into ``window`` of frame ``frame_pose`` (window-limited)."""
        xmin, ymin, xmax, ymax = window.extent
        center_local = gtsam.Point2((xmin + xmax) / 2, (ymin + ymax) / 2)
        center = frame_pose.transformFrom(center_local)
        half_diag = math.hypot(xmax - xmin, ymax - ymin) / 2
        nodes = self._members_near(map_ids, gtsam.Pose2(center[0], center[1], 0.0), half_diag)
        return self._render(nodes, None, frame_pose, window)


@numba.njit(cache=True, nogil=True)
def _within_reach(
    est: np.ndarray, reach: np.ndarray, x: float, y: float, radius: float
) -> np.ndarray:
    """Rows of ``est`` (n, 3: x, y, theta) within ``radius + reach[row]`` of ``(x, y)``: the
    nodes whose grids may reach within ``radius`` (:meth:`Atlas.nodes_near`). The box around
    the point first (a distance is never below either of its legs), the distance itself only
    for the rows in it. Compiled: a call costs its rows, not a dozen array passes over them."""
    out = np.empty(est.shape[0], dtype=np.int64)
    n = 0
    for i in range(est.shape[0]):
        r = radius + reach[i]
        dx = est[i, 0] - x
        dy = est[i, 1] - y
        if abs(dx) <= r and abs(dy) <= r and math.hypot(dx, dy) <= r:
            out[n] = i
            n += 1
    return out[:n]


#: A placement is taken for a shift by whole pixels when no pixel's source coordinate lies
#: within this many pixels of a nearest-pixel rounding boundary: more than the warp's own
#: rounding of its coordinates (OpenCV's fixed point, 1/1024 of a pixel), so the shift picks
#: the pixels the warp would.
SHIFT_MARGIN_PX = 1.0 / 64.0


@numba.njit(cache=True, nogil=True)
def _integer_shifts(moves: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """For each placement (``moves`` (n, 2, 3), a footprint pixel to its grid's pixel, over
    the footprint ``boxes`` (n, 4) ``c0, r0, c1, r1``): ``(1, dx, dy)`` when the nearest
    grid pixel of every footprint pixel ``(x, y)`` is ``(x + dx, y + dy)`` (a correction
    that turned the grid by too little to move any pixel's nearest, and a shift at least
    :data:`SHIFT_MARGIN_PX` from a rounding boundary), else ``(0, 0, 0)``: a render then
    copies the grid by a slice instead of resampling it, for the same pixels."""
    n = moves.shape[0]
    out = np.zeros((n, 3), dtype=np.int64)
    for i in range(n):
        w = max(boxes[i, 2] - boxes[i, 0] - 1, 0)
        h = max(boxes[i, 3] - boxes[i, 1] - 1, 0)
        ok = True
        for r in range(2):
            # Coordinate r of the grid pixel: a x + b y + t; the shift's part is x (r = 0) or y.
            a, b, t = moves[i, r, 0], moves[i, r, 1], moves[i, r, 2]
            if r == 0:
                spread = abs(a - 1.0) * w + abs(b) * h
            else:
                spread = abs(a) * w + abs(b - 1.0) * h
            # Nearest pixel of t + e for |e| <= spread: floor(t + 0.5 + e), one integer when
            # t + 0.5 lies far enough inside (k, k + 1).
            lo = math.floor(t + 0.5 - spread - SHIFT_MARGIN_PX)
            hi = math.floor(t + 0.5 + spread + SHIFT_MARGIN_PX)
            if lo != hi:
                ok = False
                break
            out[i, 1 + r] = lo
        if ok:
            out[i, 0] = 1
        else:
            out[i, 1] = out[i, 2] = 0
    return out


def _add_shifted(view: np.ndarray, grid: np.ndarray, dx: int, dy: int) -> None:
    """Add to ``view`` the ``grid`` pixels ``(x + dx, y + dy)`` of its pixels ``(x, y)``,
    nothing where that lies outside ``grid`` (a warp's constant border of 0)."""
    rows, cols = view.shape
    gr, gc = grid.shape
    y0, y1 = max(0, -dy), min(rows, gr - dy)
    x0, x1 = max(0, -dx), min(cols, gc - dx)
    if y0 >= y1 or x0 >= x1:
        return
    _add_into(view[y0:y1, x0:x1], grid[y0 + dy : y1 + dy, x0 + dx : x1 + dx])


def _add_into(view: np.ndarray, src: np.ndarray) -> None:
    """``view += src`` in place (float32; OpenCV adds as NumPy does, at a third of its time)."""
    if cv2.add(view, src, dst=view) is not view:
        view += src


def _placements(
    est: np.ndarray, geometry: np.ndarray, frame_pose: gtsam.Pose2, window: GridFrame
) -> tuple[np.ndarray, np.ndarray]:
    """For each grid placed at ``est`` (n, 3: its node's estimate, x y theta) with
    ``geometry`` (n, 10, :attr:`Atlas._geometry`'s rows), the affine map (2, 3) from a pixel of
    its footprint in ``window`` (offset to the footprint's corner) to its own pixel, and that
    footprint ``(c0, r0, c1, r1)`` (int, :func:`_footprint`). Compiled
    (:func:`_placements_kernel`): a render places a few dozen grids, for which the dozens of
    array operations of a vectorised form cost more than the arithmetic."""
    f_inv = frame_pose.inverse()
    return _placements_kernel(
        np.ascontiguousarray(est, dtype=np.float64),
        np.ascontiguousarray(geometry, dtype=np.float64),
        f_inv.x(),
        f_inv.y(),
        f_inv.theta(),
        window.resolution,
        float(window.origin[0]),
        float(window.origin[1]),
        window.shape[0],
        window.shape[1],
    )


@numba.njit(cache=True, nogil=True)
def _placements_kernel(
    est: np.ndarray,
    geometry: np.ndarray,
    fx: float,
    fy: float,
    fth: float,
    res: float,
    ox: float,
    oy: float,
    rows: int,
    cols: int,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_placements` with the window's frame inverse ``(fx, fy, fth)``, cell size
    ``res``, origin ``(ox, oy)`` and shape ``rows`` x ``cols``."""
    n = est.shape[0]
    # Window pixel -> window frame (metres).
    dst_to_f = np.zeros((3, 3))
    dst_to_f[0, 0] = dst_to_f[1, 1] = res
    dst_to_f[0, 2] = ox + 0.5 * res
    dst_to_f[1, 2] = oy + 0.5 * res
    dst_to_f[2, 2] = 1.0
    f_to_k = np.zeros((3, 3))
    k_to_pix = np.zeros((3, 3))
    moves = np.empty((n, 2, 3))
    boxes = np.empty((n, 4), dtype=np.int64)
    cf, sf = math.cos(fth), math.sin(fth)
    for i in range(n):
        # The grid's frame in the window's frame: frame_pose^-1 * estimate * grid_pose.
        ax = fx + cf * est[i, 0] - sf * est[i, 1]
        ay = fy + sf * est[i, 0] + cf * est[i, 1]
        ath = fth + est[i, 2]
        ca, sa = math.cos(ath), math.sin(ath)
        tx = ax + ca * geometry[i, 0] - sa * geometry[i, 1]
        ty = ay + sa * geometry[i, 0] + ca * geometry[i, 1]
        tth = ath + geometry[i, 2]
        # Window frame -> grid frame -> grid pixel.
        c, s = math.cos(tth), math.sin(tth)
        f_to_k[0, 0], f_to_k[0, 1] = c, s
        f_to_k[1, 0], f_to_k[1, 1] = -s, c
        f_to_k[0, 2] = -(c * tx + s * ty)
        f_to_k[1, 2] = s * tx - c * ty
        f_to_k[2, 2] = 1.0
        gres = geometry[i, 3]
        k_to_pix[0, 0] = k_to_pix[1, 1] = 1.0 / gres
        k_to_pix[0, 2] = -geometry[i, 4] / gres - 0.5
        k_to_pix[1, 2] = -geometry[i, 5] / gres - 0.5
        k_to_pix[2, 2] = 1.0
        m = _matmul3(_matmul3(k_to_pix, f_to_k), dst_to_f)
        _footprint(m, geometry[i, 6:10], rows, cols, boxes[i])
        for r in range(2):
            moves[i, r, 0] = m[r, 0]
            moves[i, r, 1] = m[r, 1]
            moves[i, r, 2] = m[r, 2] + (m[r, 0] * boxes[i, 0] + m[r, 1] * boxes[i, 1])
    return moves, boxes


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _matmul3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The product of two 3 x 3 matrices, each term a fused multiply-add."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc
    return out


@numba.njit(cache=True, nogil=True)
def _footprint(m: np.ndarray, known: np.ndarray, rows: int, cols: int, out: np.ndarray) -> None:
    """``out`` (4,) ``(c0, r0, c1, r1)``: the window's pixels (columns ``c0:c1``, rows
    ``r0:r1``) whose nearest grid pixel may lie in the grid's box of known cells, where ``m``
    (3, 3) maps a window pixel to a grid pixel and ``known`` (4,) holds the box's first row,
    first column, end row and end column (:func:`_known_box`); the box's outer cell edges
    mapped back, a pixel of margin for rounding, clipped to the window ``rows`` x ``cols``
    (empty when the box lies outside it, or is empty)."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    det = a * e - b * d
    r0, c0, r1, c1 = known[0], known[1], known[2], known[3]
    if r1 <= r0:  # nothing known: nothing to add
        out[:] = 0
        return
    # The four corners (u, v) of the box: its outer cell edges, in the grid's pixels.
    x_lo = y_lo = math.inf
    x_hi = y_hi = -math.inf
    for u in (c0 - 0.5, c1 - 0.5):
        for v in (r0 - 0.5, r1 - 0.5):
            x = (e * (u - c) - b * (v - f)) / det
            y = (a * (v - f) - d * (u - c)) / det
            x_lo, x_hi = min(x_lo, x), max(x_hi, x)
            y_lo, y_hi = min(y_lo, y), max(y_hi, y)
    out[0] = int(max(math.floor(x_lo) - 1, 0))
    out[1] = int(max(math.floor(y_lo) - 1, 0))
    out[2] = int(min(math.ceil(x_hi) + 2, cols))
    out[3] = int(min(math.ceil(y_hi) + 2, rows))


def _known_box(logodds: np.ndarray) -> tuple[int, int, int, int]:
    """``(r0, c0, r1, c1)``: the smallest box ``logodds[r0:r1, c0:c1]`` holding every cell
    with evidence (log-odds not 0); ``(0, 0, 0, 0)`` when there is none."""
    rows = np.flatnonzero(logodds.any(axis=1))
    if rows.size == 0:
        return (0, 0, 0, 0)
    cols = np.flatnonzero(logodds.any(axis=0))
    return (int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1)
