"""Is the exploration done? The frontier left in a whole estimated map, and where to see it from.

A strategy decides step by step on its own maps (local windows, or the global map) and with its
own rules; when those say there is nothing left to do, this module checks the claim once, on
the assembled map, with a plain definition that no strategy's pruning touches:

* **Frontier cell**: a known-free cell with an unknown 4-neighbour, where the unknown mask was
  first opened by a square ``frontier.unknown_opening_m`` wide (specks and slits a scan leaves
  between its returns border nothing: :meth:`~explore_slam.config.FrontierConfig.opening_cells`),
  and with no occupied 8-neighbour (a gap in a wall's surface is no frontier, as in Sec. 3.1).
  Cells outside the grid are unknown.
* **Frontier group**: an 8-connected set of frontier cells spanning ``frontier.min_segment_m``
  (:meth:`~explore_slam.config.FrontierConfig.min_cells`).
* **Reachable**: the robot's body can get onto the group: one of its cells lies within the
  robot's radius plus a cell of a place its centre can reach from where it stands. A frontier
  seen through a door the disc does not pass is not reachable.
  The robot's disc may pass where it fits: the loosest mask passes a door of 6 free cells
  (not one of 5) at a 0.4 m disc and 0.1 m cells (:func:`safe_masks`). The ground truth's
  reachable space (coverage) is measured with a margin of a whole cell (doors of 7 cells at
  a 0.4 m disc and 0.1 m cells), so every passage it counts is one the robot can plan
  through in a map that places one jamb a cell off.
* **Approach**: where to scan a group from: a place the robot's centre can reach within the
  goal tolerance of the group (then the fallback tolerance; measured through known-free
  cells) that sees the group's representative cell (the one nearest its mean, as Eq. 3: no
  occupied cell on the straight line between them, so not a place behind a wall's end), on
  the most cautious mask that reaches it (first the disc kept off
  unknown cells, with the clearance margin, then the tight margin, then the loosest), never
  within ``rescan_radius_m`` of a place already scanned from or already set out for: a scan
  from there saw what it could. A reachable group whose every approach is used up is left,
  reachable but not observable from anywhere the robot can get: the run is then ``stuck``.

A run is complete only when no reachable group is left (DESIGN.md); a group with an approach
left is what a strategy should go on to.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from explore_slam.config import FrontierConfig, NavigationConfig
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, box_around
from explore_slam.navigation import (
    START_SNAP_M,
    clear_of,
    distance_field,
    extract_path,
    free_distance,
    goal_radii,
    hop_reach_cells,
    simplify,
    tight_margin_m,
    traversable_mask,
)

__all__ = [
    "Completion",
    "FrontierGroup",
    "cells_within",
    "check_completion",
    "frontier_mask",
    "known_space_mask",
    "path_on_safest",
    "safe_masks",
    "tight_margin_m",
]

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
_SQUARE = np.ones((3, 3), dtype=np.uint8)


def frontier_mask(tristate: np.ndarray, config: FrontierConfig, resolution: float) -> np.ndarray:
    """Frontier cells of a tri-state grid of ``resolution`` metres by the plain definition
    above: bool ``(rows, cols)``."""
    tri = np.asarray(tristate)
    k = config.opening_cells(resolution)
    # Outside the grid is unknown: a border as deep as the opening reaches, so that beyond
    # it the opened mask is unknown too (the opening's own border value).
    p = k // 2 + 1
    unknown = np.ones((tri.shape[0] + 2 * p, tri.shape[1] + 2 * p), dtype=np.uint8)
    unknown[p:-p, p:-p] = tri == UNKNOWN
    if k > 1:
        se = np.ones((k, k), dtype=np.uint8)
        unknown = cv2.morphologyEx(unknown, cv2.MORPH_OPEN, se, borderValue=1)
    near_unknown = cv2.dilate(unknown, _CROSS)[p:-p, p:-p].view(bool)
    near_occ = cv2.dilate((tri == OCCUPIED).view(np.uint8), _SQUARE).view(bool)
    return (tri == FREE) & near_unknown & ~near_occ


def safe_masks(
    tristate: np.ndarray,
    resolution: float,
    robot_radius_m: float,
    config: NavigationConfig,
    driven: np.ndarray | None = None,
) -> Iterator[tuple[str, np.ndarray]]:
    """The masks a robot should plan on, most cautious first (each built only when asked).

    ``known space``: traversable with the clearance margin, the disc (radius plus half a cell
    diagonal) off every unknown cell, so a wall not yet seen is never grazed; ``known,
    tight``: the same with the margin cut to :func:`tight_margin_m` (a door the disc fits
    through with less room than the margin asks); ``fits``: that clearance to occupied cells
    alone, unknown cells allowed; ``fits, between centres``: besides, the cells where the
    disc clears the occupied squares at the centre with no margin and at a midpoint towards
    a neighbour with the tight margin (:func:`_between_centres`). The last is for a door a
    misplaced jamb narrows by a cell: the cell-centre lattice gives a door of 6 cells no
    centre farther from its jambs than a door of 5, so only a finer lattice tells the first
    (passable with 5 cm to spare) from the second. A path on it is driven under the motion
    guard (``explorer.stop_distance_m``), which stops short of a wall the scan shows nearer
    than the map.

    ``driven`` (bool, the map's shape): cells the robot's centre has passed, 4-connected
    along each leg (a path may not cut a corner, :func:`distance_field`). With it, one
    tier more, ``driven``: the last mask and those cells, less the occupied ones. The robot
    has been there, so its disc fits, though a scan taken since may have set a jamb a cell
    into the door it came through, closing it to every other mask.
    """
    tri = np.asarray(tristate)
    tight_m = min(config.clearance_margin_m, tight_margin_m(resolution))
    tight = config.model_copy(update={"clearance_margin_m": tight_m, "unknown_clearance_m": 0.0})
    plain = config.model_copy(update={"unknown_clearance_m": 0.0})
    trav = traversable_mask(tri, resolution, robot_radius_m, plain)
    yield "known space", known_space_mask(tri, trav, resolution, robot_radius_m)
    fits = traversable_mask(tri, resolution, robot_radius_m, tight)
    if config.clearance_margin_m > tight_m:
        yield "known, tight", known_space_mask(tri, fits, resolution, robot_radius_m)
    loosest = fits
    yield "fits", fits
    if tight_m > 0.0:
        loosest = fits | _between_centres(tri, resolution, robot_radius_m, tight_m)
        yield "fits, between centres", loosest
    if driven is not None:
        trail = np.asarray(driven, dtype=bool) & (tri != OCCUPIED)
        if (trail & ~loosest).any():
            yield "driven", loosest | trail


def _between_centres(
    tri: np.ndarray, resolution: float, robot_radius_m: float, margin_m: float
) -> np.ndarray:
    """Known-free cells where the disc clears the occupied cells' squares at the cell centre
    (no margin), and with ``margin_m`` at the midpoint towards one of its 4-neighbours.

    Distances are taken on the lattice of cell centres and midpoints (twice as fine), to the
    nearest occupied cell's centre, minus half a cell, as :func:`traversable_mask` does. A
    door of 6 free cells has no cell centre farther from its jambs than a door of 5, but it
    has a midpoint between its two middle cells half a cell farther: this mask passes the
    first and not the second.
    """
    occupied = (tri == OCCUPIED).view(np.uint8)
    need_centre = robot_radius_m / resolution + 0.5 - 1e-6
    need_mid = (robot_radius_m + margin_m) / resolution + 0.5 - 1e-6
    centre = clear_of((tri != OCCUPIED).astype(np.uint8), need_centre)
    mid = np.zeros(occupied.shape, dtype=bool)
    across = _nothing_within(occupied, need_mid, 0.0, 0.5)[:, :-1]  # (i, j) to (i, j + 1)
    mid[:, :-1] |= across
    mid[:, 1:] |= across
    down = _nothing_within(occupied, need_mid, 0.5, 0.0)[:-1, :]  # (i, j) to (i + 1, j)
    mid[:-1, :] |= down
    mid[1:, :] |= down
    return np.asarray((tri == FREE) & centre & mid)


def _nothing_within(marked: np.ndarray, radius_cells: float, dr: float, dc: float) -> np.ndarray:
    """bool: cells ``(i, j)`` whose point ``(i + dr, j + dc)`` (a centre, or the midpoint
    towards a neighbour with a half) lies at least ``radius_cells`` from the centre of every
    cell of ``marked`` (uint8; outside the grid nothing is marked): a dilation of ``marked``
    by the offsets nearer than that."""
    r = math.ceil(radius_cells) + 1
    off = np.arange(-r, r + 2)  # marked cell = point cell + offset; the half shifts one way
    di = off[:, None] - dr
    dj = off[None, :] - dc
    kernel = (di * di + dj * dj < radius_cells * radius_cells).astype(np.uint8)
    near = cv2.dilate(marked, kernel, anchor=(r, r), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return np.asarray(near == 0)


def known_space_mask(
    tristate: np.ndarray, traversable: np.ndarray, resolution: float, robot_radius_m: float
) -> np.ndarray:
    """The cells of ``traversable`` where the robot's disc cannot touch an unknown cell.

    ``tristate`` int8 and ``traversable`` bool are ``(rows, cols)``; metres for the radius.
    A robot driving a straight segment through traversable cells keeps its centre within
    half a cell diagonal of some cell's centre, so a cell qualifies when every unknown
    cell's square (and the outside of the grid) lies at least ``robot_radius_m +
    resolution / sqrt(2)`` from its centre. Under exact odometry, such paths never touch a
    wall the map has not seen.
    """
    need = (robot_radius_m + resolution / math.sqrt(2.0)) / resolution + 0.5
    known = np.zeros((tristate.shape[0] + 2, tristate.shape[1] + 2), dtype=np.uint8)
    known[1:-1, 1:-1] = tristate != UNKNOWN  # the zero border: outside is unknown
    return np.ascontiguousarray(traversable & clear_of(known, need)[1:-1, 1:-1])


@dataclass(frozen=True)
class FrontierGroup:
    """One group of frontier cells of the checked map."""

    cells: np.ndarray
    """``(k, 2)`` int64 ``[row, col]``."""
    reachable: bool
    """Some cell within the goal tolerance of the group is reachable by the robot."""
    approach: tuple[int, int] | None = None
    """Where to scan it from (a reachable cell not used up), or None."""
    tier: str = ""
    """The mask the approach was found on (:func:`safe_masks`)."""
    path_cells: float = math.inf
    """Path length from the robot to the approach on that mask, cells."""


@dataclass(frozen=True)
class Completion:
    """The frontier left in a map: every group, reachable or not."""

    groups: list[FrontierGroup]
    fields: dict[str, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, repr=False, compare=False
    )
    """The masks and distance fields from the robot the check made, by tier: ``(mask, field)``
    (bool and float64, the map's shape). With them, :meth:`path_to` is the path
    :func:`path_on_safest` would plan to an approach, without planning it again. Empty when
    the check was asked not to keep them."""
    robot_rc: tuple[int, int] = (0, 0)
    """The robot's cell the fields start from."""

    @property
    def reachable(self) -> list[FrontierGroup]:
        return [g for g in self.groups if g.reachable]

    @property
    def open(self) -> list[FrontierGroup]:
        """Groups with an approach left, nearest (by path) first."""
        out = [g for g in self.groups if g.approach is not None]
        return sorted(out, key=lambda g: (g.path_cells, g.approach))

    @property
    def remaining_cells(self) -> int:
        """Reachable frontier cells (``remaining_frontier_cells`` of ``result.json``)."""
        return int(sum(len(g.cells) for g in self.reachable))

    @property
    def complete(self) -> bool:
        return not self.reachable

    def path_to(self, group: FrontierGroup) -> tuple[np.ndarray, float] | None:
        """:func:`path_on_safest` from the robot to ``group``'s approach on the checked map:
        waypoint cells ``(m, 2)`` and the length in cells; None when the group has no
        approach or the fields were not kept (:attr:`fields`).

        The same path: the approach was found on the first mask on which any cell that
        sees the group within the tolerance is reachable, so on no more cautious mask is the
        approach itself reachable, and that is the first mask :func:`path_on_safest` takes.
        """
        if group.approach is None or group.tier not in self.fields:
            return None
        trav, dist = self.fields[group.tier]
        return _path_along(trav, dist, self.robot_rc, group.approach)


def check_completion(
    tristate: np.ndarray,
    resolution: float,
    robot_rc: tuple[int, int],
    robot_radius_m: float,
    navigation: NavigationConfig,
    frontier: FrontierConfig,
    used_rc: np.ndarray | None = None,
    rescan_radius_m: float = 0.5,
    driven: np.ndarray | None = None,
    keep_fields: bool = False,
) -> Completion:
    """The frontier groups of ``tristate`` (int8 ``(rows, cols)``), each with its approach.

    ``robot_rc`` is the robot's cell; ``used_rc`` ``(k, 2)`` are the cells of places already
    scanned from or set out for; approaches within ``rescan_radius_m`` of them are used up.
    ``driven``: cells the robot's centre has passed (:func:`safe_masks`' last tier).
    ``keep_fields``: keep the masks and fields made (:attr:`Completion.fields`), for
    :meth:`Completion.path_to`.
    """
    tri = np.asarray(tristate)
    mask = frontier_mask(tri, frontier, resolution)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    fewest = frontier.min_cells(resolution)
    keep = [j for j in range(1, n) if stats[j, cv2.CC_STAT_AREA] >= fewest]
    if not keep:
        return Completion([])
    rows, cols = np.nonzero(mask)
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(n + 1))
    cells = {
        j: np.stack(
            [rows[order[bounds[j] : bounds[j + 1]]], cols[order[bounds[j] : bounds[j + 1]]]], 1
        )
        for j in keep
    }
    free = tri == FREE
    occupied = tri == OCCUPIED
    blocked = cells_within(tri.shape, used_rc, rescan_radius_m / resolution)
    radii = goal_radii(navigation, resolution)
    snap = START_SNAP_M / resolution
    approach: dict[int, tuple[tuple[int, int], str, float]] = {}
    dist = np.full(tri.shape, np.inf)
    hop = hop_reach_cells(robot_radius_m, resolution)
    tiers = list(safe_masks(tri, resolution, robot_radius_m, navigation, driven))
    fields: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for i, (tier, trav) in enumerate(tiers):
        todo = [j for j in keep if j not in approach]
        last = i == len(tiers) - 1
        if not todo and not last:
            continue  # every group has its approach; only the loosest mask's field is needed
        dist = distance_field(
            trav, robot_rc, snap_radius_cells=snap, occupied=occupied, hop_reach_cells=hop
        )
        if keep_fields:
            fields[tier] = (trav, dist)
        if not todo or not np.isfinite(dist).any():
            continue
        for j in todo:
            eye = _representative(cells[j])
            # A free path no longer than the widest tolerance stays this near its group (a
            # step moves one row or column at most), so the group's free distance and its
            # candidates are those of a window around it: the work follows the group, not
            # the size of the map.
            r0, r1, c0, c1 = box_around(cells[j], math.ceil(max(radii)) + 1, tri.shape)
            win = (slice(r0, r1), slice(c0, c1))
            near = free_distance(free[win], cells[j] - (r0, c0), max_cost_cells=max(radii))
            for radius in radii:
                goal = _sighted(
                    dist[win], near, radius, occupied, eye, blocked[win], offset=(r0, c0)
                )
                if goal is not None:
                    approach[j] = (goal, tier, float(dist[goal]))
                    break
    # The last mask is the loosest: what the robot's body can get onto.
    body = _within(np.isfinite(dist), (robot_radius_m + resolution) / resolution)
    reachable = {j for j in keep if body[cells[j][:, 0], cells[j][:, 1]].any()}
    groups = []
    for j in keep:
        a = approach.get(j)
        groups.append(
            FrontierGroup(
                cells=cells[j].astype(np.int64),
                reachable=j in reachable,
                approach=None if a is None else a[0],
                tier="" if a is None else a[1],
                path_cells=math.inf if a is None else a[2],
            )
        )
    return Completion(groups, fields, (int(robot_rc[0]), int(robot_rc[1])))


def _representative(cells: np.ndarray) -> tuple[int, int]:
    """The group's cell nearest to its mean cell (as Eq. 3)."""
    mean = cells.mean(axis=0)
    k = int(np.argmin(((cells - mean) ** 2).sum(axis=1)))
    return int(cells[k, 0]), int(cells[k, 1])


def _sighted(
    dist: np.ndarray,
    near: np.ndarray,
    radius_cells: float,
    occupied: np.ndarray,
    target: tuple[int, int],
    blocked: np.ndarray | None,
    offset: tuple[int, int] = (0, 0),
) -> tuple[int, int] | None:
    """The reachable cell (finite ``dist``, not ``blocked``) within ``radius_cells`` of a group
    through free cells (``near``, its free distance) that sees ``target`` (no occupied cell on
    the straight line between the two centres), nearest to the group first, then by ``dist``
    (then in row-major order); None if there is none. A place behind a wall's end is near the
    group through free cells but shows nothing of it.

    ``dist``, ``near`` and ``blocked`` may be a window of the map whose first cell is the
    map's ``offset`` (row, col); ``occupied``, ``target`` and the cell returned are the whole
    map's, so the lines of sight are sampled as on the whole map."""
    cand = (near <= radius_cells + 1e-9) & np.isfinite(dist)
    if blocked is not None:
        cand &= ~blocked
    idx = np.flatnonzero(cand)
    if idx.size == 0:
        return None
    cols = dist.shape[1]
    order = idx[np.lexsort((dist.ravel()[idx], near.ravel()[idx]))]
    rc = np.stack([order // cols + offset[0], order % cols + offset[1]], axis=1)
    for lo in range(0, len(rc), 256):
        batch = rc[lo : lo + 256]
        seen = _clear_lines(occupied, batch, target)
        if seen.any():
            k = int(np.argmax(seen))
            return int(batch[k, 0]), int(batch[k, 1])
    return None


def _clear_lines(occupied: np.ndarray, eyes: np.ndarray, target: tuple[int, int]) -> np.ndarray:
    """bool ``(k,)``: whether the straight line from each of ``eyes`` ``(k, 2)`` to ``target``
    crosses no occupied cell (sampled every half cell; the end cells themselves excluded)."""
    d = np.asarray(target, dtype=float) - eyes
    n = int(np.ceil(2.0 * np.hypot(d[:, 0], d[:, 1]).max())) + 2
    t = np.linspace(0.0, 1.0, n)[1:-1]
    rr = np.rint(eyes[:, 0:1] + t[None, :] * d[:, 0:1]).astype(np.int64)
    cc = np.rint(eyes[:, 1:2] + t[None, :] * d[:, 1:2]).astype(np.int64)
    hit = occupied[rr, cc]
    return np.asarray(~hit.any(axis=1))


def _within(mask: np.ndarray, radius_cells: float) -> np.ndarray:
    """bool: cells within ``radius_cells`` (between centres) of a cell of ``mask``."""
    if not mask.any():
        return np.zeros(mask.shape, dtype=bool)
    d = cv2.distanceTransform((~mask).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(d <= radius_cells + 1e-6)


def cells_within(shape: tuple[int, int], rc: np.ndarray | None, radius_cells: float) -> np.ndarray:
    """bool ``shape``: cells within ``radius_cells`` (between centres) of any of the cells
    ``rc`` ``(k, 2)`` (those outside ``shape`` are left out)."""
    out = np.zeros(shape, dtype=bool)
    if rc is None or len(rc) == 0 or radius_cells <= 0:
        return out
    pts = np.asarray(rc, dtype=np.int64).reshape(-1, 2)
    seeds = np.ones(shape, dtype=np.uint8)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < shape[0]) & (pts[:, 1] >= 0) & (pts[:, 1] < shape[1])
    seeds[pts[inside, 0], pts[inside, 1]] = 0
    if not inside.any():
        return out
    d = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.asarray(d <= radius_cells + 1e-9)


def path_on_safest(
    tristate: np.ndarray,
    resolution: float,
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
    robot_radius_m: float,
    navigation: NavigationConfig,
    driven: np.ndarray | None = None,
) -> tuple[np.ndarray, float] | None:
    """The shortest path to ``goal_rc`` on the most cautious of :func:`safe_masks` that
    reaches it (``driven`` as there): waypoint cells ``(m, 2)`` (string-pulled on that mask;
    the first is the start cell) and the length in cells, or None."""
    tri = np.asarray(tristate)
    snap = START_SNAP_M / resolution
    occupied = tri == OCCUPIED
    hop = hop_reach_cells(robot_radius_m, resolution)
    for _, trav in safe_masks(tri, resolution, robot_radius_m, navigation, driven):
        dist = distance_field(
            trav, start_rc, snap_radius_cells=snap, occupied=occupied, hop_reach_cells=hop
        )
        if np.isfinite(dist[goal_rc]):
            return _path_along(trav, dist, start_rc, goal_rc)
    return None


def _path_along(
    trav: np.ndarray, dist: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int]
) -> tuple[np.ndarray, float]:
    """The path down the field ``dist`` (from ``start_rc``) to ``goal_rc``, where it is
    finite: waypoint cells ``(m, 2)``, string-pulled on ``trav`` (the first is the start
    cell, a snapped start's hop included), and its length in cells."""
    cells = extract_path(dist, goal_rc)
    if (int(cells[0, 0]), int(cells[0, 1])) != tuple(start_rc):
        cells = np.vstack([np.asarray([start_rc], dtype=np.int64), cells])
    return simplify(cells, trav), float(dist[goal_rc])
