"""The authors' later strategy: the frontier graph searched breadth first (planner ``bfs``).

Ryu, "Graph search-based exploration method using a frontier-graph structure for mobile
robots", Sensors 20(21):6270, 2020. The nodes, local maps, frontier detection, SLAM front
end, loop closures and completion continuation are those of the paper's tree
(:class:`~explore_slam.strategies.local_tree.LocalTreeStrategy`); the graph is that tree
plus the actual edges Edge+ the robot travels, which here also join siblings and nodes of
neighbouring families. What differs is the search (``bfs.order``):

* **Outward from the robot, family by family** (``nearest``, the default). At each arrival
  the graph is searched outward from the robot's node, by path length: the first
  unvisited node it reaches decides the *family* (the unvisited children of one node) that
  is visited next, and the robot goes to that family's first member in tour order. The
  search starts again at every arrival, so the children a member brings, when they lie
  nearer than the rest of its family, come first; what is left of the family is taken up
  when it is the nearest again.
* **Generation by generation** (``levels``): a textbook breadth-first search from the
  root. The members of a family are visited one after another, before any child of
  theirs; a family becomes eligible once its parent's own family is done (every sibling of
  the parent visited or retired), so a node's children all come before any of its
  grandchildren. Of the eligible families, the robot takes the one with an unvisited
  member nearest to it. It drives further: siblings far apart are each visited before the
  robot goes on from any of them.

In both orders:

* **Children in the order of the shortest tour.** The members of a family are visited in
  the order of the shortest open tour from the robot through all of them (a travelling
  salesman path: exact by dynamic programming up to :data:`EXACT_TSP_MAX` members, nearest
  neighbour improved by 2-opt beyond), on path lengths planned in the local maps.
* **Where a member is seen from** (``bfs.goal``): by default the cell of its frontier
  segment nearest to the robot, where that frontier begins; ``representative`` takes the
  segment's representative point, as ``dfs`` does.
* **Loop-closing moves between adjacent nodes.** From one member the robot goes straight to
  the next one on a path through the merged local maps around it, not back through their
  parent. The new member's scan is matched against its parent's map and registered with
  the nearby nodes, the one just left among them (as every arrival of ``dfs`` is), so the
  move closes the loop parent -> member -> next member -> parent in the pose graph without
  the return. A target beyond those maps is driven to directly when a path to it is found
  in the maps around both (as ``dfs``'s direct returns), else reached over Edge+ (A*),
  hopping to the farthest node of that route the maps around the robot reach; an arrival
  at a visited node is a revisit with its loop factor and merge, as in ``dfs``.

Planning stays local: targets, tours and paths are planned in the window of merged local
maps around the robot, never on one global map.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from explore_slam.config import RunConfig
from explore_slam.frontier import Segment
from explore_slam.grid import OccupancyGrid
from explore_slam.navigation import Path
from explore_slam.sim.lidar import Scan
from explore_slam.strategies.base import DONE, DOWN, PLANNING, VIA, Arrival, Decision, timed
from explore_slam.strategies.local_tree import (
    _SEEN_RANGE,
    LocalTreeStrategy,
    _Positions,
    _seen_from_any,
)
from explore_slam.tree import Node, NodeState

log = logging.getLogger(__name__)

#: Up to this many stops the shortest tour is found exactly (Held-Karp dynamic programming,
#: ``O(2^n n^2)``: 9 stops take some 40,000 steps); beyond, nearest neighbour and 2-opt.
EXACT_TSP_MAX = 9


# ------------------------------------------------------------------ tours
def tour_length(dist: np.ndarray, order: list[int], closed: bool = False) -> float:
    """Length of the tour ``0 -> order[0] -> ... -> order[-1]`` (``-> 0`` when ``closed``)
    over the ``(n, n)`` distance matrix ``dist``."""
    stops = [0, *order, *([0] if closed else [])]
    return float(sum(dist[a, b] for a, b in itertools.pairwise(stops)))


def shortest_tour(dist: np.ndarray, closed: bool = False) -> list[int]:
    """The order of stops ``1..n-1`` of the shortest tour from stop 0 over ``dist``.

    ``dist`` is ``(n, n)``, stop 0 the start (the robot, or the current node). ``closed``:
    the tour returns to stop 0 (the travelling salesman tour through the current node and
    its children); else it ends at its last stop (a travelling salesman path, which the
    robot travels: it goes on from the last child). Exact up to :data:`EXACT_TSP_MAX` stops
    besides the start (ties go to the lexicographically first order), else
    :func:`_two_opt` from the nearest-neighbour order.
    """
    d = np.asarray(dist, dtype=float)
    n = d.shape[0]
    if d.shape != (n, n):
        raise ValueError(f"distance matrix must be square, got {d.shape}")
    if n <= 2:
        return list(range(1, n))
    if n - 1 <= EXACT_TSP_MAX:
        return _held_karp(d, closed)
    return _two_opt(d, _nearest_neighbour(d), closed)


def _held_karp(d: np.ndarray, closed: bool) -> list[int]:
    """Exact shortest tour over stops ``1..n-1`` from stop 0 (bit ``i - 1`` of a set is
    stop ``i``): ``cost[S][j]`` is the shortest path from 0 through set ``S`` ending at ``j``."""
    m = d.shape[0] - 1
    full = (1 << m) - 1
    cost = np.full((1 << m, m), math.inf)
    back = np.full((1 << m, m), -1, dtype=np.int64)
    for j in range(m):
        cost[1 << j, j] = d[0, j + 1]
    for s in range(1, full + 1):
        for j in range(m):
            c = cost[s, j]
            if not (s >> j) & 1 or not math.isfinite(c):
                continue
            for k in range(m):
                if (s >> k) & 1:
                    continue
                t = s | (1 << k)
                nc = c + d[j + 1, k + 1]
                if nc < cost[t, k] - 1e-12:
                    cost[t, k] = nc
                    back[t, k] = j
    ends = cost[full] + (d[1:, 0] if closed else 0.0)
    if not np.isfinite(ends).any():
        return list(range(1, m + 1))
    j = int(np.argmin(ends))
    order, s = [], full
    while j >= 0:
        order.append(j + 1)
        s, j = s & ~(1 << j), int(back[s, j])
    return order[::-1]


def _nearest_neighbour(d: np.ndarray) -> list[int]:
    """Stops ``1..n-1`` in the order of always going to the nearest stop not yet taken."""
    left = set(range(1, d.shape[0]))
    order, at = [], 0
    while left:
        at = min(left, key=lambda k: (d[at, k], k))
        order.append(at)
        left.remove(at)
    return order


def _two_opt(d: np.ndarray, order: list[int], closed: bool) -> list[int]:
    """``order`` improved by reversing stretches of it while a reversal shortens the tour."""
    best = list(order)
    best_len = tour_length(d, best, closed)
    improved = True
    while improved:
        improved = False
        for i in range(len(best) - 1):
            for j in range(i + 1, len(best)):
                cand = best[:i] + best[i : j + 1][::-1] + best[j + 1 :]
                length = tour_length(d, cand, closed)
                if length < best_len - 1e-9:
                    best, best_len, improved = cand, length, True
    return best


@dataclass(frozen=True)
class Tour:
    """One tour planned through a family: where the robot went first is ``members[0]``."""

    step: int
    """The decision step it was planned at."""
    family: int
    """The node whose children the members are."""
    members: list[int]
    """The members, in tour order."""
    dist: np.ndarray
    """``(n + 1, n + 1)`` metres: row and column 0 the robot, then the members as listed in
    :attr:`candidates`."""
    candidates: list[int]
    """The members in the order of :attr:`dist`'s rows 1..n."""
    costs: dict[int, float]
    """How far the robot was from every unvisited node it chose the family among, metres
    (:meth:`FrontierGraphStrategy._costs`); empty when it went on with the family it was on
    (``bfs.order = levels``)."""


# --------------------------------------------------------------- strategy
class FrontierGraphStrategy(LocalTreeStrategy):
    """Frontier graph + map DB + breadth-first search in tour order (planner ``bfs``;
    ``bfs.order`` and ``bfs.goal`` in :class:`~explore_slam.config.FrontierGraphConfig`)."""

    name = "bfs"

    def __init__(self, config: RunConfig, rng: np.random.Generator | None = None):
        super().__init__(config, rng)
        self.family: int | None = None
        """The node whose unvisited children the robot is visiting, if any."""
        self.tours: list[Tour] = []
        """Every tour planned, in order."""

    # -------------------------------------------------------- registration
    def _worth_a_visit(
        self,
        node: int,
        maps: set[int],
        window: OccupancyGrid,
        todo: Sequence[tuple[Segment, tuple[float, float], Path | None]],
        info: Arrival,
    ) -> list[tuple[Segment, tuple[float, float], Path]]:
        """The segments ``dfs`` keeps (:meth:`LocalTreeStrategy._worth_a_visit`), less those
        predicted to be seen from the goal of another kept sibling.

        ``dfs`` checks a segment only against nearer siblings, as it goes to the nearer one
        first and may never come back. The breadth-first search visits every member of a
        family, so a member whose frontier the scan at another member's goal is predicted
        to reveal (the same test, :func:`_seen_from_any`) need not be a target of its own:
        nearest first, such a member is dropped while the member that sees it stays.
        """
        kept = super()._worth_a_visit(node, maps, window, todo, info)
        occupied = window.occupied_mask()
        reach = _SEEN_RANGE * self.cfg.sensor.max_range_m / window.resolution
        grid = self.atlas.grids[node]
        i = 0
        while i < len(kept):
            cells = window.frame.xy_to_cell(grid.frame.cell_to_xy(kept[i][0].cells))
            others = [other[2].goal_rc for j, other in enumerate(kept) if j != i]
            if _seen_from_any(occupied, cells, others, reach):
                del kept[i]
                info.extra["n_seen_from_sibling"] = info.extra.get("n_seen_from_sibling", 0) + 1
                self.count_drop("in view of a sibling's goal")
                continue
            i += 1
        return kept

    # ------------------------------------------------------------ families
    def eligible(self, node: int) -> bool:
        """Whether ``node``'s children may be visited: its own family is done (the root's
        children always may)."""
        parent = self.tree.nodes[node].parent
        return parent is None or not self.tree.has_unvisited_child(parent)

    def _next_family(
        self,
        info: Arrival,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
    ) -> tuple[int, dict[int, float], dict[int, Path | None]] | None:
        """The node whose unvisited children the robot visits next; how far the robot was
        from each unvisited node the choice was made among (metres; empty when it stays with
        its family); and the paths from the robot found on the way (None: none in the window).

        ``nearest``: the family of the unvisited node nearest to the robot (:meth:`_costs`),
        of those left once their family's members whose frontier became known are retired
        (families are revalidated nearest first, until the nearest node survives its own).
        ``levels``: the family it is on, while any member is left and the family is eligible
        (a revisit may have given its parent's family a new member, which then comes first);
        else the eligible family with the member nearest to the robot, revalidated first."""
        levels = self.cfg.bfs.order == "levels"
        if levels and self.family is not None and self.eligible(self.family):
            info.n_retired += self._revalidate(self.family)
            if self.tree.has_unvisited_child(self.family):
                return self.family, {}, {}
        self.family = None
        while True:
            cands = [
                n
                for n in self.tree
                if n.state is NodeState.UNVISITED
                and n.parent is not None
                and (not levels or self.eligible(n.parent))
            ]
            if not cands:
                return None
            costs, paths = self._costs(window, start, grid_est, cands)
            checked: set[int] = set()
            for i in sorted(range(len(cands)), key=lambda i: (costs[i], cands[i].id)):
                family = cands[i].parent
                assert family is not None
                if family not in checked:
                    checked.add(family)
                    info.n_retired += self._revalidate(family)
                if cands[i].state is NodeState.UNVISITED or (
                    levels and self.tree.has_unvisited_child(family)
                ):
                    left = {
                        n.id: c
                        for n, c in zip(cands, costs, strict=True)
                        if n.state is NodeState.UNVISITED
                    }
                    return family, left, paths
                if levels:
                    break  # as before: the nearest family's members all retired, choose again

    def _costs(
        self,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
        nodes: list[Node],
    ) -> tuple[list[float], dict[int, Path | None]]:
        """How far the robot is from each unvisited node, metres: the path length through the
        window where it holds a path; else the route over Edge+ to the node's parent plus its
        predicted edge Edge-; else (no route either) the straight line plus the window's
        size, so that a node some route leads to goes first. Also the paths, by node, to
        those whose target lies in the window (None where it holds no path)."""
        targets = [self._goal_and_region(n, grid_est) for n in nodes]
        inside = [i for i, (goal, _) in enumerate(targets) if _holds(window, goal)]
        found: dict[int, Path | None] = {}
        if inside:
            paths = self._plan_many(
                window, start, [targets[i][0] for i in inside], [targets[i][1] for i in inside]
            )
            found = {nodes[i].id: p for i, p in zip(inside, paths, strict=True)}
        routes: dict[int, float] = {}
        out = []
        for n in nodes:
            path = found.get(n.id)
            out.append(path.length_m if path is not None else self._far_cost(n, routes))
        return out, found

    def _far_cost(self, node: Node, routes: dict[int, float]) -> float:
        """How far the robot is from an unvisited node the window holds no path to, metres:
        the route over Edge+ to its parent plus its Edge-; else (no route) the straight line
        plus the window's size. ``routes`` caches :meth:`_routes_m` (filled on first use)."""
        assert self.current is not None and node.parent is not None
        assert node.edge_minus is not None
        if not routes:
            routes.update(self._routes_m(self.current))
        if node.parent in routes:
            return routes[node.parent] + node.edge_minus.distance_m
        here = self.estimate()
        x, y = self.node_position(node.id)
        return math.hypot(x - here.x(), y - here.y()) + self.cfg.explorer.window_m

    def _routes_m(self, source: int) -> dict[int, float]:
        """Length of the shortest route over Edge+ from ``source`` to every node it reaches,
        metres (Dijkstra over the actual edges)."""
        adj: dict[int, list[tuple[int, float]]] = {}
        for (a, b), d in self.tree.edges_plus().items():
            adj.setdefault(a, []).append((b, d))
            adj.setdefault(b, []).append((a, d))
        best = {source: 0.0}
        heap = [(0.0, source)]
        while heap:
            g, k = heapq.heappop(heap)
            if g > best[k]:
                continue
            for nb, d in adj.get(k, []):
                if g + d < best.get(nb, math.inf):
                    best[nb] = g + d
                    heapq.heappush(heap, (g + d, nb))
        return best

    # ------------------------------------------------------------- deciding
    @timed(PLANNING)
    def _decide(self, info: Arrival, scan: Scan | None = None) -> Decision:
        """Breadth first over the frontier graph: to the first member, in tour order, of the
        family :meth:`_next_family` gives (``bfs.order``), straight through the merged local
        maps; a member beyond them is driven to directly or approached over Edge+. When no
        unvisited node is left, the completion continuation of ``dfs`` (:meth:`_continue`)."""
        node = self.current
        assert node is not None
        if self._arrival_window is None:  # (children registered just now are current)
            info.n_retired += self._revalidate(node)
        here = self.estimate()
        grid_est = self._grid_frame(node)
        robot_local = grid_est.between(here)
        window = self._planning_window(node, grid_est, robot_local, scan)
        start = (robot_local.x(), robot_local.y())
        while True:
            chosen = self._next_family(info, window, start, grid_est)
            if chosen is None:
                onward = self._continue(info, here)
                if onward is not None:
                    return onward
                return Decision(DONE, departure=here, reason="no frontier left")
            family, costs, known = chosen
            members = self.tree.unvisited_children(family)
            order, paths, dist = self._tour(window, start, grid_est, members, known)
            ids = [m.id for m in members]
            self.tours.append(Tour(self._step, family, [m.id for m in order], dist, ids, costs))
            first, path = order[0], paths[0]
            if path is not None:
                self.family = family
                return self._go(DOWN, first.id, path, grid_est, here)
            if family == node or self._inside(window, grid_est, first):
                # The maps around the robot hold the target and no path leads to it.
                self._retire(first.id, "unreachable", info)
                continue
            goal, region = self._goal_and_region(first, grid_est)
            path = self._plan_within(node, grid_est, robot_local, goal, scan, region)
            if path is not None:
                self.family = family
                decision = self._go(DOWN, first.id, path, grid_est, here)
                decision.reason = "direct"
                return decision
            hop = self._hop(node, family, window, start, grid_est)
            if hop is not None:
                self.family = family
                return self._go(VIA, hop[0], hop[1], grid_est, here)
            for m in members:
                self._retire(m.id, "no route to its parent", info)

    def _goal_and_region(
        self, child: Node, grid_est: gtsam.Pose2
    ) -> tuple[tuple[float, float], np.ndarray | None]:
        """A member's target and frontier cells in the window frame ``grid_est``: with
        ``bfs.goal = nearest``, the target is the frontier cell nearest to the robot (its
        latest estimate), of those farther from it than ``navigation.goal_tolerance_m``;
        else the representative, as ``dfs``'s. A cell within the tolerance is one the planner
        reaches where the robot stands: the scan taken there left it frontier, and a visit
        would only scan it from the same place again (and again, a node each time)."""
        goal, region = super()._goal_and_region(child, grid_est)
        if self.cfg.bfs.goal == "nearest" and region is not None and len(region):
            robot = grid_est.between(self.estimate())
            d = np.hypot(region[:, 0] - robot.x(), region[:, 1] - robot.y())
            far = np.flatnonzero(d > self.cfg.navigation.goal_tolerance_m)
            if len(far):
                k = int(far[np.argmin(d[far])])
                goal = (float(region[k, 0]), float(region[k, 1]))
        return goal, region

    def _inside(self, window: OccupancyGrid, grid_est: gtsam.Pose2, child: Node) -> bool:
        return _holds(window, self._goal_and_region(child, grid_est)[0])

    def _tour(
        self,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
        members: list[Node],
        known: dict[int, Path | None] | None = None,
    ) -> tuple[list[Node], list[Path | None], np.ndarray]:
        """The family's members in the order of the shortest open tour from the robot, the
        path to each from the robot (None where the window holds none) and the distances
        the tour was found on (row and column 0 the robot, then ``members`` in order).

        Distances are path lengths in the window: from the robot, and between members from
        the cell each path reaches. From the robot to a member the window holds no path to,
        :meth:`_far_cost`; between members without a path, the straight line. ``known``:
        paths from the robot already planned in this window, by node (not planned again).
        """
        known = known or {}
        goals, regions = zip(*(self._goal_and_region(m, grid_est) for m in members), strict=True)
        todo = [i for i, m in enumerate(members) if m.id not in known]
        planned = self._plan_many(
            window, start, [goals[i] for i in todo], [regions[i] for i in todo]
        )
        fresh = dict(zip(todo, planned, strict=True))
        paths = [fresh[i] if i in fresh else known[m.id] for i, m in enumerate(members)]
        ends = [
            (float(p.waypoints_xy[-1][0]), float(p.waypoints_xy[-1][1])) if p else g
            for p, g in zip(paths, goals, strict=True)
        ]
        n = len(members)
        dist = np.zeros((n + 1, n + 1))
        pts = np.array([start, *ends])
        dist[:] = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
        routes: dict[int, float] = {}
        for i, p in enumerate(paths):
            cost = p.length_m if p is not None else self._far_cost(members[i], routes)
            dist[0, i + 1] = dist[i + 1, 0] = cost
        if n > 1:
            for i in range(n):
                if paths[i] is None:
                    continue
                others = [j for j in range(n) if j != i and paths[j] is not None]
                found = self._plan_many(
                    window, ends[i], [ends[j] for j in others], [None] * len(others)
                )
                for j, q in zip(others, found, strict=True):
                    if q is not None:
                        dist[i + 1, j + 1] = q.length_m
        order = shortest_tour(dist)
        return [members[k - 1] for k in order], [paths[k - 1] for k in order], dist

    def _hop(
        self,
        node: int,
        family: int,
        window: OccupancyGrid,
        start: tuple[float, float],
        grid_est: gtsam.Pose2,
    ) -> tuple[int, Path] | None:
        """The next visited node towards ``family`` over Edge+ (A*): the farthest node of the
        route that a path through the window reaches."""
        seq = self.tree.shortest_sequence(node, family, _Positions(self))
        if seq is None or len(seq) < 2:
            return None
        for hop in reversed(seq[1:]):
            local = grid_est.between(self.node_estimate(hop))
            rc = window.frame.xy_to_cell(np.array([local.x(), local.y()]))
            if not window.frame.contains(rc).all():
                continue
            path = self._plan(window, start, (local.x(), local.y()))
            if path is not None:
                return hop, path
        return None


def _holds(window: OccupancyGrid, xy: tuple[float, float]) -> bool:
    """Whether the point ``xy`` (the window's frame, metres) lies in ``window``."""
    rc = window.frame.xy_to_cell(np.asarray(xy, dtype=float))
    return bool(window.frame.contains(rc).all())
