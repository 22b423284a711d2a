"""Frontier tree DB (Table 1): building, state rules, check_tree, A* over Edge+, loop notation."""

from __future__ import annotations

import itertools
import math

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from explore_slam.tree import FrontierTree, NodeState, PositionTable, PredictedEdge, format_loop


def edge(x: float = 1.0, y: float = 0.0, d: float | None = None) -> PredictedEdge:
    return PredictedEdge(gtsam.Pose2(x, y, math.atan2(y, x)), math.hypot(x, y) if d is None else d)


def small_tree() -> FrontierTree:
    """1 -> {2, 3}, 2 -> {4}, 4 -> {5}."""
    t = FrontierTree()
    t.add_root()
    t.add_child(1, edge(1, 0))
    t.add_child(1, edge(0, 1))
    t.add_child(2, edge(2, 0))
    t.add_child(4, edge(1, 1))
    return t


# ------------------------------------------------------------------ building
def test_root_and_children_ids_links_depth() -> None:
    t = FrontierTree()
    root = t.add_root()
    assert root.id == 1 and root.parent is None and root.depth == 0 and root.edge_minus is None
    assert t.root is root and len(t) == 1
    a = t.add_child(1, edge(1, 0))
    b = t.add_child(1, edge(0, 2, d=2.5))
    c = t.add_child(a.id, edge(3, 0))
    assert [a.id, b.id, c.id] == [2, 3, 4]
    assert (
        t.nodes[1].children == [2, 3] and t.nodes[2].children == [4] and t.nodes[3].children == []
    )
    assert (a.parent, b.parent, c.parent) == (1, 1, 2)
    assert (a.depth, b.depth, c.depth) == (1, 1, 2)
    assert b.edge_minus is not None and b.edge_minus.distance_m == 2.5
    assert t.ancestors(4) == [2, 1] and t.ancestors(1) == []
    assert [n.id for n in t] == [1, 2, 3, 4]
    assert all(n.state is NodeState.UNVISITED and n.map_id is None for n in t)
    t.check_tree()


def test_building_errors() -> None:
    t = FrontierTree()
    t.add_root()
    with pytest.raises(ValueError, match="root"):
        t.add_root()
    with pytest.raises(KeyError):
        t.add_child(7, edge())
    assert len(t) == 1  # the failed add left nothing behind
    assert t.add_child(1, edge()).id == 2  # and consumed no id


def test_frontier_cells_are_kept() -> None:
    t = FrontierTree()
    t.add_root()
    xy = np.array([[1.0, 2.0], [1.1, 2.0]])
    n = t.add_child(1, edge(), frontier_xy=xy)
    assert n.frontier_xy is xy


# --------------------------------------------------------------- state rules
def test_visit_and_retire_rules() -> None:
    t = small_tree()
    t.mark_visited(1, map_id=1)
    assert t.nodes[1].visited and t.nodes[1].map_id == 1
    t.mark_visited(1, map_id=1)  # a revisit keeps the node visited
    assert t.nodes[1].state is NodeState.VISITED
    with pytest.raises(ValueError, match="unvisited"):
        t.retire(1, "visited nodes cannot be retired")
    assert t.nodes[1].state is NodeState.VISITED and t.nodes[1].retired_reason is None

    t.retire(3, "frontier known after a merge")
    assert t.nodes[3].state is NodeState.RETIRED
    assert t.nodes[3].retired_reason == "frontier known after a merge"
    assert not t.nodes[3].visited
    with pytest.raises(ValueError, match="retired"):
        t.mark_visited(3, map_id=2)
    assert t.nodes[3].state is NodeState.RETIRED and t.nodes[3].map_id is None
    with pytest.raises(ValueError):
        t.retire(3, "twice")
    assert t.count(NodeState.VISITED) == 1
    assert t.count(NodeState.RETIRED) == 1
    assert t.count(NodeState.UNVISITED) == 3


def test_unvisited_children_and_any_unvisited() -> None:
    t = small_tree()
    assert [n.id for n in t.unvisited_children(1)] == [2, 3]
    t.mark_visited(1, 1)
    t.mark_visited(2, 2)
    assert [n.id for n in t.unvisited_children(1)] == [3]
    t.retire(3, "unreachable")
    assert t.unvisited_children(1) == []
    assert [n.id for n in t.unvisited_children(2)] == [4]
    assert t.unvisited_children(5) == []
    assert t.any_unvisited()
    t.mark_visited(4, 3)
    assert t.any_unvisited()  # node 5 is left
    t.retire(5, "unreachable")
    assert not t.any_unvisited()


# ---------------------------------------------------------------- check_tree
def test_check_tree_accepts_empty_and_built() -> None:
    FrontierTree().check_tree()
    small_tree().check_tree()


@pytest.mark.parametrize(
    "corrupt",
    [
        "wrong_parent",
        "missing_from_parent",
        "duplicate_child",
        "second_root",
        "detached_cycle",
        "child_of_two",
    ],
)
def test_check_tree_catches_corruption(corrupt: str) -> None:
    t = small_tree()
    n = t.nodes
    if corrupt == "wrong_parent":
        n[4].parent = 3  # 4 is listed under 2 but points to 3
    elif corrupt == "missing_from_parent":
        n[2].children.remove(4)
    elif corrupt == "duplicate_child":
        n[1].children.append(3)
    elif corrupt == "second_root":
        n[3].parent = None
        n[1].children.remove(3)
    elif corrupt == "detached_cycle":
        # 2 and 4 point at each other and hang off nothing reachable from the root.
        n[1].children.remove(2)
        n[2].parent = 4
        n[4].children.append(2)
    elif corrupt == "child_of_two":
        n[3].children.append(4)
    with pytest.raises(AssertionError):
        t.check_tree()


# ------------------------------------------------------------------ A* (Edge+)
def random_graph(
    rng: np.random.Generator, n: int, n_extra: int
) -> tuple[FrontierTree, dict[int, tuple[float, float]]]:
    """A random tree of n nodes, Edge+ on every tree edge plus n_extra chance edges (loops).

    Edge+ distances are travelled path lengths: at least the straight line between the two
    node positions, so the A* heuristic is admissible (and consistent), as in the explorer.
    """
    t = FrontierTree()
    t.add_root()
    pos = {1: (0.0, 0.0)}
    for k in range(2, n + 1):
        parent = int(rng.integers(1, k))
        t.add_child(parent, edge())
        px, py = pos[parent]
        pos[k] = (px + float(rng.normal(0, 3)), py + float(rng.normal(0, 3)))

    def dist(i: int, j: int) -> float:
        return math.dist(pos[i], pos[j]) * float(rng.uniform(1.0, 1.6))

    for k in range(2, n + 1):
        p = t.nodes[k].parent
        assert p is not None
        t.add_edge_plus(p, k, dist(p, k))
    for _ in range(n_extra):
        i, j = (int(v) for v in rng.choice(np.arange(1, n + 1), size=2, replace=False))
        t.add_edge_plus(i, j, dist(i, j))
    return t, pos


def reference_distances(t: FrontierTree, n: int, skip: tuple[int, int] | None = None) -> np.ndarray:
    """All-pairs shortest Edge+ distances (n, n) by scipy's Dijkstra, index = node id - 1."""
    rows, cols, w = [], [], []
    for (a, b), d in t.edges_plus().items():
        if skip is not None and {a, b} == set(skip):
            continue
        rows += [a - 1, b - 1]
        cols += [b - 1, a - 1]
        w += [d, d]
    g = csr_matrix((w, (rows, cols)), shape=(n, n))
    return dijkstra(g, directed=True)


def sequence_length(t: FrontierTree, seq: list[int], skip: tuple[int, int] | None = None) -> float:
    """Length of a node sequence over Edge+; fails if it uses a missing or skipped edge."""
    plus = t.edges_plus()
    total = 0.0
    for a, b in itertools.pairwise(seq):
        key = (min(a, b), max(a, b))
        assert key in plus, f"{a}->{b} is no Edge+"
        assert skip is None or {a, b} != set(skip), f"{a}->{b} is the skipped edge"
        total += plus[key]
    return total


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("use_positions", [True, False])
def test_shortest_sequence_matches_dijkstra(seed: int, use_positions: bool) -> None:
    rng = np.random.default_rng(seed)
    n = 30
    t, pos = random_graph(rng, n, n_extra=12)
    ref = reference_distances(t, n)
    positions = pos if use_positions else {}
    for _ in range(25):
        s, g = (int(v) for v in rng.integers(1, n + 1, size=2))
        seq = t.shortest_sequence(s, g, positions)
        assert seq is not None  # the tree edges connect every pair
        assert seq[0] == s and seq[-1] == g
        assert len(set(seq)) == len(seq), "a shortest sequence visits no node twice"
        assert sequence_length(t, seq) == pytest.approx(ref[s - 1, g - 1], rel=1e-12, abs=1e-12)


def test_shortest_sequence_with_misleading_positions() -> None:
    """Estimated positions need not respect travelled distances: 1-2 was driven in 2 m but
    the estimates put 2 at 3.6 m from 1. The plain straight-line heuristic then overestimates
    (f(2) = 2 + 3.6 > 4.1) and A* would return the longer direct edge 1-3."""
    t = FrontierTree()
    t.add_root()
    t.add_child(1, edge())
    t.add_child(2, edge())
    t.add_edge_plus(1, 2, 2.0)
    t.add_edge_plus(2, 3, 2.0)
    t.add_edge_plus(1, 3, 4.1)
    positions = {1: (0.0, 0.0), 2: (2.0, 3.0), 3: (4.0, 0.0)}
    assert t.shortest_sequence(1, 3, positions) == [1, 2, 3]
    assert t.shortest_sequence(3, 1, positions) == [3, 2, 1]


@pytest.mark.parametrize("seed", range(12))
def test_shortest_sequence_with_noisy_positions_matches_dijkstra(seed: int) -> None:
    """Positions from a drifting estimate (0.7 m noise on ~3 m legs): still the shortest."""
    rng = np.random.default_rng(200 + seed)
    n = 30
    t, pos = random_graph(rng, n, n_extra=12)
    noisy = {k: (x + rng.normal(0, 0.7), y + rng.normal(0, 0.7)) for k, (x, y) in pos.items()}
    missing = dict(noisy)
    missing.pop(int(rng.integers(1, n + 1)))  # one node without any position
    ref = reference_distances(t, n)
    for positions in (noisy, missing):
        for _ in range(40):
            s, g = (int(v) for v in rng.integers(1, n + 1, size=2))
            seq = t.shortest_sequence(s, g, positions)
            assert seq is not None and seq[0] == s and seq[-1] == g
            assert sequence_length(t, seq) == pytest.approx(ref[s - 1, g - 1], rel=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_shortest_sequence_skip_matches_dijkstra(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = 25
    t, pos = random_graph(rng, n, n_extra=10)
    for a, b in list(t.edges_plus())[::3]:
        ref = reference_distances(t, n, skip=(a, b))
        # Both orders of the skipped pair, both directions of the search.
        for skip, (s, g) in [((a, b), (a, b)), ((b, a), (b, a)), ((a, b), (b, a))]:
            seq = t.shortest_sequence(s, g, pos, skip=skip)
            if math.isinf(ref[s - 1, g - 1]):
                assert seq is None  # the skipped edge was a bridge
            else:
                assert seq is not None and seq[0] == s and seq[-1] == g
                assert len(seq) >= 3, "with the direct edge skipped the loop is not trivial"
                assert sequence_length(t, seq, skip) == pytest.approx(
                    ref[s - 1, g - 1], rel=1e-12, abs=1e-12
                )


class TablePositions(dict[int, tuple[float, float]]):
    """Positions that can also be read for many nodes at once (a ``PositionTable``)."""

    def xy_of(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        has = np.array([int(k) in self for k in ids], dtype=bool)
        xy = np.array([self.get(int(k), (np.nan, np.nan)) for k in ids], dtype=float)
        return xy.reshape(-1, 2), has


def test_position_table_is_recognised() -> None:
    assert isinstance(TablePositions(), PositionTable)
    assert not isinstance({}, PositionTable)


@pytest.mark.parametrize("seed", range(8))
def test_shortest_sequence_position_table_as_mapping(seed: int) -> None:
    """Read all at once or one by one, the positions give the same scale and sequences, and
    each is the shortest, also with an edge skipped and a node without a position."""
    rng = np.random.default_rng(300 + seed)
    n = 30
    t, pos = random_graph(rng, n, n_extra=12)
    noisy = {k: (x + rng.normal(0, 0.7), y + rng.normal(0, 0.7)) for k, (x, y) in pos.items()}
    missing = dict(noisy)
    missing.pop(int(rng.integers(1, n + 1)))
    for positions in (noisy, missing):
        table = TablePositions(positions)
        for skip in [None, *list(t.edges_plus())[::7]]:
            every = table.xy_of(np.arange(len(t) + 1))
            assert t._heuristic_scale(table, skip, table=every) == pytest.approx(
                t._heuristic_scale(positions, skip), rel=1e-12
            )
            ref = reference_distances(t, n, skip=skip)
            for _ in range(10):
                s, g = (int(v) for v in rng.integers(1, n + 1, size=2))
                seq = t.shortest_sequence(s, g, table, skip=skip)
                assert seq == t.shortest_sequence(s, g, positions, skip=skip)
                if math.isinf(ref[s - 1, g - 1]):
                    assert seq is None
                else:
                    assert seq is not None
                    assert sequence_length(t, seq, skip) == pytest.approx(ref[s - 1, g - 1])


def test_edge_plus_keeps_the_shortest_traversal_for_the_search() -> None:
    """A pair driven twice keeps the shorter distance, in the search as in ``edges_plus``."""
    t = FrontierTree()
    t.add_root()
    t.add_child(1, edge())
    t.add_child(2, edge())
    t.add_edge_plus(1, 2, 6.0)
    t.add_edge_plus(2, 3, 1.0)
    t.add_edge_plus(1, 3, 4.5)
    assert t.shortest_sequence(1, 2, {}) == [1, 3, 2]  # 5.5 round, against 6.0 direct
    t.add_edge_plus(2, 1, 2.0)  # driven again, shorter
    assert t.edges_plus()[(1, 2)] == 2.0
    assert t.shortest_sequence(1, 2, {}) == [1, 2]
    t.add_edge_plus(1, 2, 9.0)  # a longer traversal changes nothing
    assert t.edges_plus()[(1, 2)] == 2.0 and t.shortest_sequence(1, 2, {}) == [1, 2]


def test_shortest_sequence_known_loop() -> None:
    """Fig. 9's loop at node 28: 20-23-25 travelled, 25->28 travelled, 28 lands on 20."""
    t = FrontierTree()
    t.add_root()
    for _ in range(27):
        t.add_child(len(t), edge())  # a chain 1-2-...-28 (ids only matter here)
    t.add_edge_plus(20, 23, 2.0)
    t.add_edge_plus(23, 25, 2.0)
    t.add_edge_plus(25, 28, 2.0)
    t.add_edge_plus(20, 21, 0.5)  # a dead end that leads nowhere near 28
    assert t.shortest_sequence(20, 28, {}) == [20, 23, 25, 28]
    assert t.shortest_sequence(20, 20, {}) == [20]
    assert t.shortest_sequence(20, 28, {}, skip=(28, 25)) is None
    assert t.shortest_sequence(20, 3, {}) is None  # 3 has no Edge+ at all
    # A shortcut 23-28 that is longer than going round is not taken ...
    t.add_edge_plus(23, 28, 4.5)
    assert t.shortest_sequence(20, 28, {}) == [20, 23, 25, 28]
    # ... and re-recording an edge keeps the shorter traversal.
    t.add_edge_plus(28, 23, 1.0)
    assert t.edges_plus()[(23, 28)] == 1.0
    assert t.shortest_sequence(20, 28, {}) == [20, 23, 28]


def test_edge_plus_reads_pose_from_between() -> None:
    t = small_tree()
    t.add_edge_plus(2, 1, 1.25)
    calls = []

    def between(i: int, j: int) -> gtsam.Pose2:
        calls.append((i, j))
        return gtsam.Pose2(i, j, 0.0)

    pose, d = t.edge_plus(1, 2, between)
    assert d == 1.25 and calls == [(1, 2)] and (pose.x(), pose.y()) == (1.0, 2.0)
    with pytest.raises(KeyError):
        t.edge_plus(1, 3, between)


# ------------------------------------------------------------------ notation
def test_format_loop_paper_strings() -> None:
    assert format_loop([20, 23]) == "20->23->20"  # induced child -> parent loop
    assert format_loop([20, 23], current=20) == "20->23->20"
    assert format_loop([20, 23, 25, 28], current=28) == "28=20->23->25->28=20"  # Fig. 9
    assert format_loop([9, 11, 12, 13, 14, 15], current=15) == "15=9->11->12->13->14->15=9"
    assert format_loop([18, 22, 29, 30, 31], 31) == "31=18->22->29->30->31=18"  # Fig. 10


# ------------------------------------------------------- property: stays a tree
OPS = st.lists(
    st.tuples(st.sampled_from(["add", "visit", "retire"]), st.integers(0, 10_000)),
    max_size=60,
)


@settings(max_examples=60, deadline=None)
@given(ops=OPS)
def test_random_operations_keep_a_tree(ops: list[tuple[str, int]]) -> None:
    t = FrontierTree()
    t.add_root()
    model_parent: dict[int, int | None] = {1: None}
    model_state = {1: NodeState.UNVISITED}
    model_map: dict[int, int | None] = {1: None}
    for op, k in ops:
        ids = sorted(model_parent)
        target = ids[k % len(ids)]
        if op == "add":
            node = t.add_child(target, edge())
            assert node.id == max(ids) + 1
            model_parent[node.id] = target
            model_state[node.id] = NodeState.UNVISITED
            model_map[node.id] = None
        elif op == "visit":
            if model_state[target] is NodeState.RETIRED:
                with pytest.raises(ValueError):
                    t.mark_visited(target, k)
            else:
                t.mark_visited(target, k)
                model_state[target] = NodeState.VISITED
                model_map[target] = k
        else:
            if model_state[target] is not NodeState.UNVISITED:
                with pytest.raises(ValueError):
                    t.retire(target, "test")
            else:
                t.retire(target, "test")
                model_state[target] = NodeState.RETIRED

        t.check_tree()
        assert sorted(t.nodes) == sorted(model_parent)
        for i, n in t.nodes.items():
            assert n.id == i and n.parent == model_parent[i]
            assert n.children == sorted(c for c, p in model_parent.items() if p == i)
            assert all(c > i for c in n.children)
            assert n.depth == (0 if n.parent is None else t.nodes[n.parent].depth + 1)
            assert n.state is model_state[i] and n.map_id == model_map[i]
            assert n.visited == (model_state[i] is NodeState.VISITED)
            assert (n.retired_reason is not None) == (model_state[i] is NodeState.RETIRED)
        assert t.any_unvisited() == any(s is NodeState.UNVISITED for s in model_state.values())
        for s in NodeState:
            assert t.count(s) == sum(1 for v in model_state.values() if v is s)
