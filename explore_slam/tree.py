"""The frontier tree DB of Table 1: nodes, predicted edges Edge- and actual edges Edge+.

A node is a frontier target registered at its parent (one per frontier segment,
Sec. 3.1) and becomes a place with its own local map once the robot arrives there.
The predicted edge Edge- (relative pose parent -> child in the parent's frame and the
shortest-path distance) is set when the child is detected. The actual edge Edge+
is measured by travelling: its distance is recorded here, its relative pose is read
from the pose graph (through the ``between`` callable given to :meth:`FrontierTree.edge_plus`),
so there is never a second hand-kept copy of it.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import gtsam
import numpy as np


class NodeState(StrEnum):
    """Exploration state of a node (the paper's visit flag, plus retirement)."""

    UNVISITED = "unvisited"
    VISITED = "visited"
    RETIRED = "retired"


@dataclass
class PredictedEdge:
    """Edge- of Table 1: where the child lies seen from its parent, before any travel."""

    pose: gtsam.Pose2
    """Child target relative to the parent node's frame (metres, radians; heading = bearing)."""
    distance_m: float
    """Shortest collision-free path length from parent to child in the parent's map, metres."""


@dataclass
class Node:
    """A node of Table 1: ``{id, id_map, id_parent, flag_visit, {id_child}}``."""

    id: int
    parent: int | None
    map_id: int | None = None
    state: NodeState = NodeState.UNVISITED
    children: list[int] = field(default_factory=list)
    edge_minus: PredictedEdge | None = None
    """Edge- from the parent (None for the root)."""
    frontier_xy: np.ndarray | None = None
    """(k, 2) frontier cells of this node's segment, metres, in the parent's frame."""
    retired_reason: str | None = None
    depth: int = 0

    @property
    def visited(self) -> bool:
        return self.state is NodeState.VISITED


class FrontierTree:
    """Nodes, Edge- and the Edge+ adjacency; ids count from 1 as in the paper's figures."""

    def __init__(self) -> None:
        self.nodes: dict[int, Node] = {}
        # Edge+: each pair ``(min, max)`` of nodes driven between, in the order first
        # recorded, with its row in the arrays of both ends and of the shortest distance
        # driven, so the heuristic's scale (:meth:`_heuristic_scale`) needs no loop over them.
        self._row: dict[tuple[int, int], int] = {}
        self._ends = np.zeros((0, 2), dtype=np.int64)
        self._dist = np.zeros(0)
        self._adj: dict[int, dict[int, float]] = {}
        """Edge+ by node: each neighbour with the edge's distance, in the order the edges were
        first recorded, kept as edges are recorded, so a search does not rebuild it from every
        edge."""
        self._next_id = 1

    # ------------------------------------------------------------- building
    def add_root(self) -> Node:
        if self.nodes:
            raise ValueError("the tree already has a root")
        return self._new(parent=None, edge=None, frontier_xy=None)

    def add_child(
        self, parent: int, edge: PredictedEdge, frontier_xy: np.ndarray | None = None
    ) -> Node:
        if parent not in self.nodes:
            raise KeyError(f"no parent node {parent}")
        node = self._new(parent=parent, edge=edge, frontier_xy=frontier_xy)
        self.nodes[parent].children.append(node.id)
        return node

    def _new(
        self, parent: int | None, edge: PredictedEdge | None, frontier_xy: np.ndarray | None
    ) -> Node:
        depth = 0 if parent is None else self.nodes[parent].depth + 1
        node = Node(
            id=self._next_id, parent=parent, edge_minus=edge, frontier_xy=frontier_xy, depth=depth
        )
        self.nodes[node.id] = node
        self._next_id += 1
        return node

    def mark_visited(self, node_id: int, map_id: int) -> None:
        node = self.nodes[node_id]
        if node.state is NodeState.RETIRED:
            raise ValueError(f"node {node_id} is retired and cannot be visited")
        node.state = NodeState.VISITED
        node.map_id = map_id

    def retire(self, node_id: int, reason: str) -> None:
        """Drop an unvisited node without a visit (its frontier became known, or unreachable)."""
        node = self.nodes[node_id]
        if node.state is not NodeState.UNVISITED:
            raise ValueError(f"only unvisited nodes can be retired, node {node_id} is {node.state}")
        node.state = NodeState.RETIRED
        node.retired_reason = reason

    def add_edge_plus(self, i: int, j: int, distance_m: float) -> None:
        """Record an actual traversal between nodes i and j (Edge+ adjacency, symmetric)."""
        key = (min(i, j), max(i, j))
        row = self._row.get(key)
        if row is None:
            d = distance_m
            self._row[key] = len(self._dist)
            self._ends = np.vstack([self._ends, key])
            self._dist = np.append(self._dist, d)
        else:
            d = min(float(self._dist[row]), distance_m)
            self._dist[row] = d
        self._adj.setdefault(key[0], {})[key[1]] = d
        self._adj.setdefault(key[1], {})[key[0]] = d

    # -------------------------------------------------------------- queries
    def __len__(self) -> int:
        return len(self.nodes)

    def __iter__(self) -> Iterator[Node]:
        return iter(self.nodes.values())

    @property
    def root(self) -> Node:
        return self.nodes[1]

    def unvisited_children(self, node_id: int) -> list[Node]:
        return [
            self.nodes[c]
            for c in self.nodes[node_id].children
            if self.nodes[c].state is NodeState.UNVISITED
        ]

    def any_unvisited(self) -> bool:
        return any(n.state is NodeState.UNVISITED for n in self.nodes.values())

    def count(self, state: NodeState) -> int:
        return sum(1 for n in self.nodes.values() if n.state is state)

    def edges_plus(self) -> dict[tuple[int, int], float]:
        return dict(zip(self._row, self._dist.tolist(), strict=True))

    def edge_plus(
        self, i: int, j: int, between: Callable[[int, int], gtsam.Pose2]
    ) -> tuple[gtsam.Pose2, float]:
        """Edge+ of Table 1 between two visited nodes: (relative pose from the graph, distance)."""
        key = (min(i, j), max(i, j))
        if key not in self._row:
            raise KeyError(f"no actual edge between {i} and {j}")
        return between(i, j), float(self._dist[self._row[key]])

    def ancestors(self, node_id: int) -> list[int]:
        """The ancestors of ``node_id``, its parent first, the root last."""
        return list(self.walk_up(node_id))

    def walk_up(self, node_id: int) -> Iterator[int]:
        """:meth:`ancestors` one at a time, for a caller that may stop early (a DFS tree can
        be a chain as deep as the tree is large)."""
        nodes = self.nodes
        p = nodes[node_id].parent
        while p is not None:
            yield p
            p = nodes[p].parent

    def has_unvisited_child(self, node_id: int) -> bool:
        """Whether ``node_id`` has a child still to visit (:meth:`unvisited_children` is
        not empty)."""
        nodes = self.nodes
        return any(nodes[c].state is NodeState.UNVISITED for c in nodes[node_id].children)

    def check_tree(self) -> None:
        """Raise AssertionError unless parent/children links form one tree rooted at node 1."""
        roots = [n.id for n in self.nodes.values() if n.parent is None]
        assert roots == [1] or not self.nodes, f"roots {roots}"
        for n in self.nodes.values():
            for c in n.children:
                assert self.nodes[c].parent == n.id, f"child {c} of {n.id} has another parent"
            if n.parent is not None:
                assert n.id in self.nodes[n.parent].children, f"{n.id} missing from its parent"
        seen: set[int] = set()
        stack = [1] if self.nodes else []
        while stack:
            k = stack.pop()
            assert k not in seen, f"cycle through {k}"
            seen.add(k)
            stack.extend(self.nodes[k].children)
        assert seen == set(self.nodes), "unreachable nodes"

    def shortest_sequence(
        self,
        start: int,
        goal: int,
        positions: Mapping[int, tuple[float, float]],
        skip: tuple[int, int] | None = None,
    ) -> list[int] | None:
        """A* over Edge+ (Sec. 4.2.1): the shortest node sequence start -> goal.

        ``positions`` gives node positions (metres) for the straight-line heuristic (a
        :class:`PositionTable` gives them for many nodes at once as well);
        ``skip`` leaves one edge out (the leg just travelled, so a loop is not trivial).
        """
        skipped = None if skip is None else (min(skip), max(skip))
        adj = self._adj
        h: Callable[[int], float]
        if isinstance(positions, PositionTable):
            # Every node's position read at once, for the scale and the heuristic alike.
            xy, has = positions.xy_of(np.arange(self._next_id))
            scale = self._heuristic_scale(positions, skipped, table=(xy, has))
            line = np.hypot(xy[:, 0] - xy[goal, 0], xy[:, 1] - xy[goal, 1])
            h = np.where(has & has[goal], scale * line, 0.0).tolist().__getitem__
        else:
            scale = self._heuristic_scale(positions, skipped)

            def h(k: int) -> float:
                if k not in positions or goal not in positions:
                    return 0.0
                (x0, y0), (x1, y1) = positions[k], positions[goal]
                return scale * math.hypot(x1 - x0, y1 - y0)

        best = {start: 0.0}
        came: dict[int, int] = {}
        heap = [(h(start), 0.0, start)]
        closed: set[int] = set()
        while heap:
            _, g, k = heapq.heappop(heap)
            if k in closed:
                continue
            if k == goal:
                seq = [k]
                while seq[-1] != start:
                    seq.append(came[seq[-1]])
                return seq[::-1]
            closed.add(k)
            for nb, d in adj.get(k, {}).items():
                if skipped is not None and (min(k, nb), max(k, nb)) == skipped:
                    continue
                ng = g + d
                if ng < best.get(nb, math.inf):
                    best[nb] = ng
                    came[nb] = k
                    heapq.heappush(heap, (ng + h(nb), ng, nb))
        return None

    def _heuristic_scale(
        self,
        positions: Mapping[int, tuple[float, float]],
        skipped: tuple[int, int] | None,
        table: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> float:
        """The factor that keeps the straight-line heuristic of :meth:`shortest_sequence`
        consistent: the straight line is a lower bound of Edge+ only where an edge is at least
        as long as the line between its ends' positions, and estimated positions can break
        that (drift, a corrected graph), so the heuristic is scaled down until it holds on
        every edge (0, i.e. Dijkstra, if an edge end has no position). Keeps the result the
        shortest. Every edge but ``skipped`` counts. Its ends are looked up in ``table``
        (``xy_of`` of every node id, as a :class:`PositionTable` gives it) when given, else in
        ``positions`` one by one."""
        if not len(self._dist):
            return 1.0
        keep = np.ones(len(self._dist), dtype=bool)
        if skipped is not None and skipped in self._row:
            keep[self._row[skipped]] = False
        ends, dist = self._ends[keep], self._dist[keep]
        if table is not None:
            xy, has = table
            xy_a, has_a, xy_b, has_b = (
                xy[ends[:, 0]],
                has[ends[:, 0]],
                xy[ends[:, 1]],
                has[ends[:, 1]],
            )
            if not (has_a.all() and has_b.all()):
                return 0.0
            line = np.hypot(xy_a[:, 0] - xy_b[:, 0], xy_a[:, 1] - xy_b[:, 1])
            longer = line > dist
            return float(min(1.0, (dist[longer] / line[longer]).min())) if longer.any() else 1.0
        scale = 1.0
        for (a, b), d in zip(ends.tolist(), dist.tolist(), strict=True):
            if a not in positions or b not in positions:
                return 0.0
            line = math.dist(positions[a], positions[b])
            if line > d:
                scale = min(scale, d / line)
        return scale


@runtime_checkable
class PositionTable(Protocol):
    """Node positions for :meth:`FrontierTree.shortest_sequence` that can also be read for
    many nodes at once."""

    def xy_of(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(xy, has)``: ``(n, 2)`` positions (metres) of the nodes ``ids`` (n,) and which of
        them have one (bool (n,); rows of nodes without one are undefined)."""
        ...


def format_loop(sequence: list[int], current: int | None = None) -> str:
    """The paper's loop notation for a loop sequence ``node_1 -> ... -> node_n`` (Eq. 4).

    ``sequence[0]`` is the revisited node. An induced child-to-parent loop ``[20, 23]``
    reads ``20->23->20``. When the robot arrived at a new node ``current`` that turned out
    to be the revisited place, ``sequence`` ends with ``current`` and the text reads
    ``28=20->23->25->28=20`` (Fig. 9).
    """
    if current is None or current == sequence[0]:
        return "->".join(str(k) for k in [*sequence, sequence[0]])
    same = f"{current}={sequence[0]}"
    inner = [str(k) for k in sequence[1:] if k != current]
    return "->".join([same, *inner, same])
