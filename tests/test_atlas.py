"""Map DB: Algorithm 1 against direct composition, Fig. 7, refresh, window rendering."""

from __future__ import annotations

import itertools
import math
from functools import reduce

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explore_slam.atlas import Atlas, _known_box
from explore_slam.config import GridConfig
from explore_slam.grid import FREE, OCCUPIED, GridFrame, OccupancyGrid

CFG = GridConfig()
POSE_TOL = 1e-9  # compositions of a handful of poses with |t| <= 50 m: round-off is ~1e-13


def assert_pose(a: gtsam.Pose2, b: gtsam.Pose2, tol: float = POSE_TOL) -> None:
    np.testing.assert_allclose(a.matrix(), b.matrix(), rtol=0.0, atol=tol)


def tiny_grid() -> OccupancyGrid:
    return OccupancyGrid.empty(GridFrame(0.1, (-0.5, -0.5), (10, 10)), CFG)


def room_grid(half_room_m: float = 2.0, res: float = 0.05) -> OccupancyGrid:
    """A node's grid from one exact scan at its origin inside a square room (metres)."""
    grid = OccupancyGrid.empty(GridFrame.around((0.0, 0.0), half_room_m + 1.0, res), CFG)
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    with np.errstate(divide="ignore"):
        ranges = np.minimum(
            half_room_m / np.abs(np.cos(angles + 0.3)), half_room_m / np.abs(np.sin(angles + 0.3))
        )
    hits = np.ones_like(ranges, dtype=bool)
    hits[::7] = False  # some beams without a return: free up to their range, no hit
    ranges[::7] *= 0.6
    grid.integrate_scan(gtsam.Pose2(0.0, 0.0, 0.3), angles, ranges, hits)
    return grid


# ------------------------------------------------------------- Algorithm 1
# Node -> the nodes it shares a map with before the loop; the first is the map's reference.
# Loop 1 -> 2 -> 3: node 1 lies in 6's map (m1), node 2 in 4's map (m2), node 3 in 5's (m3).
SHARED = {6: [6, 1], 4: [4, 2], 5: [5, 3, 7]}
ORDER = [6, 1, 4, 2, 5, 3, 7]


def build_atlas(world: dict[int, gtsam.Pose2]) -> Atlas:
    """Maps m1 = {6, 1}, m2 = {4, 2}, m3 = {5, 3, 7} with member poses exact from ``world``;
    every grid distinct (one more cell of evidence, placed by the node)."""
    atlas = Atlas(CFG)
    for k in ORDER:
        grid = tiny_grid()
        grid.logodds[k % 10, (3 * k) % 10] = 0.85
        atlas.add_node(k, grid, world[k])
    for ref, members in SHARED.items():
        atlas.merge_loop(members, {k: world[ref].between(world[k]) for k in members[1:]})
    return atlas


def loop_relative(world: dict[int, gtsam.Pose2], seq: list[int]) -> dict[int, gtsam.Pose2]:
    """Lines 1-3: tr_{1,i} = edge+_{1,2} (+) ... (+) edge+_{i-1,i} along the loop."""
    legs = [world[a].between(world[b]) for a, b in itertools.pairwise(seq)]
    return {seq[i]: reduce(gtsam.Pose2.compose, legs[:i]) for i in range(1, len(seq))}


def expected_by_formula(atlas: Atlas, seq: list[int], rel: dict[int, gtsam.Pose2]):
    """Lines 4-18 of Algorithm 1 evaluated on a snapshot, with gtsam composition only."""
    node_map = dict(atlas.node_map)
    poses = {mid: dict(m.poses) for mid, m in atlas.maps.items()}
    m1 = node_map[seq[0]]
    out = dict(poses[m1])
    done = {m1}
    for ni in seq[1:]:
        mi = node_map[ni]
        if mi in done:
            continue
        done.add(mi)
        tr = poses[m1][seq[0]].compose(rel[ni]).compose(poses[mi][ni].inverse())  # line 6
        for k, p in poses[mi].items():
            out[k] = tr.compose(p)  # line 14
    return m1, done, out


def test_algorithm1_known_transforms() -> None:
    world = {
        1: gtsam.Pose2(2.0, 1.0, 0.5),
        2: gtsam.Pose2(4.0, 3.0, 2.0),
        3: gtsam.Pose2(1.0, 5.0, -2.5),
        4: gtsam.Pose2(6.0, 2.0, -1.0),
        5: gtsam.Pose2(-1.0, 4.0, 3.0),
        6: gtsam.Pose2(0.5, -0.5, 1.2),
        7: gtsam.Pose2(-2.0, 6.0, 0.1),
    }
    atlas = build_atlas(world)
    m1, m2, m3 = atlas.node_map[1], atlas.node_map[2], atlas.node_map[3]
    assert len({m1, m2, m3}) == 3 and atlas.node_map[4] == m2 and atlas.node_map[7] == m3
    # pose_{m_i, node_i} is not the identity anywhere: every term of line 6 matters.
    for k in (1, 2, 3):
        assert np.linalg.norm(atlas.pose_in_map(k).matrix() - np.eye(3)) > 0.1
    seq = [1, 2, 3]
    rel = loop_relative(world, seq)
    f_m1, f_done, f_poses = expected_by_formula(atlas, seq, rel)

    assert atlas.merge_loop(seq, rel) == m1 == f_m1
    assert set(atlas.maps) == {m1} and set(atlas.frame_pose) == {m1}  # m2, m3 taken off (16)
    assert all(atlas.node_map[k] == m1 for k in world)  # line 13, also for 4, 5, 7
    assert sorted(atlas.maps[m1].nodes) == sorted(world) and f_done == {m1, m2, m3}
    for k in world:
        # Direct composition: the pose of k seen from m1's reference node 6.
        assert_pose(atlas.pose_in_map(k), world[6].between(world[k]))
        assert_pose(atlas.pose_in_map(k), f_poses[k])
        assert_pose(atlas.estimate(k), world[k])


def test_fig7_child_merged_into_parent() -> None:
    """Fig. 7: after the child-to-parent loop 1 -> 2 -> 1, node 2 lives in m1 at pose_{m1,2}."""
    atlas = Atlas(CFG)
    m1 = atlas.add_node(1, tiny_grid(), gtsam.Pose2())
    m2 = atlas.add_node(2, tiny_grid(), gtsam.Pose2(1.9, 0.2, 0.1))  # odometry guess
    assert (m1, m2) == (1, 2) and atlas.maps[m2].nodes == [2]
    assert_pose(atlas.pose_in_map(2), gtsam.Pose2())  # a new node's map: pose (0, 0, 0)
    tr_12 = gtsam.Pose2(2.0, 0.0, 0.0)  # the corrected Edge+
    assert atlas.merge_loop([1, 2], {2: tr_12}) == m1
    assert atlas.node_map == {1: m1, 2: m1}
    assert list(atlas.maps) == [m1] and atlas.maps[m1].reference == 1
    assert atlas.maps[m1].nodes == [1, 2]
    assert_pose(atlas.maps[m1].poses[1], gtsam.Pose2())
    assert_pose(atlas.maps[m1].poses[2], tr_12)
    assert_pose(atlas.estimate(2), tr_12)
    # A second child-to-parent loop with both already in m1 changes nothing.
    before = dict(atlas.maps[m1].poses)
    assert atlas.merge_loop([1, 2], {2: gtsam.Pose2(9.0, 9.0, 1.0)}) == m1
    assert atlas.maps[m1].poses == before


def test_add_node_twice_raises() -> None:
    atlas = Atlas(CFG)
    atlas.add_node(1, tiny_grid(), gtsam.Pose2())
    with pytest.raises(ValueError):
        atlas.add_node(1, tiny_grid(), gtsam.Pose2())


POSES = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi)).map(
    lambda p: gtsam.Pose2(*p)
)


@settings(max_examples=80, deadline=None)
@given(
    poses=st.lists(POSES, min_size=7, max_size=7),
    loop=st.lists(st.sampled_from([2, 3, 4, 5, 6, 7]), min_size=1, max_size=6, unique=True),
)
def test_algorithm1_random_poses(poses: list[gtsam.Pose2], loop: list[int]) -> None:
    world = dict(zip(range(1, 8), poses, strict=True))
    atlas = build_atlas(world)
    seq = [1, *loop]
    before = {k: (atlas.node_map[k], atlas.pose_in_map(k)) for k in world}
    merged = {atlas.node_map[k] for k in seq}
    m1 = atlas.merge_loop(seq, loop_relative(world, seq))
    assert m1 == before[1][0]
    assert set(atlas.maps) == ({1, 3, 5} - merged) | {m1}  # map ids of 6, 4, 5 (ORDER)
    ref = atlas.maps[m1].reference
    for k in world:
        if before[k][0] in merged:
            assert atlas.node_map[k] == m1
            assert_pose(atlas.pose_in_map(k), world[ref].between(world[k]))
        else:  # maps off the loop are untouched
            assert atlas.node_map[k] == before[k][0]
            assert_pose(atlas.pose_in_map(k), before[k][1], tol=0.0)
        assert_pose(atlas.estimate(k), world[k])


# ----------------------------------------------------------------- refresh
def test_refresh_moves_poses_not_grids() -> None:
    world = {k: gtsam.Pose2(k, 0.5 * k, 0.1 * k) for k in range(1, 8)}
    atlas = build_atlas(world)
    atlas.merge_loop([1, 2], loop_relative(world, [1, 2]))
    grids = dict(atlas.grids)
    arrays = {k: g.logodds for k, g in atlas.grids.items()}
    copies = {k: g.logodds.copy() for k, g in atlas.grids.items()}
    rng = np.random.default_rng(3)
    corrected = {
        k: p.compose(gtsam.Pose2(*rng.normal(0, [0.3, 0.3, 0.1]))) for k, p in world.items()
    }
    corrected.pop(7)  # node 7 not in the estimates: its estimate did not change
    est7 = atlas.estimate(7)
    atlas.refresh(corrected)
    for k in world:
        assert atlas.grids[k] is grids[k] and atlas.grids[k].logodds is arrays[k]
        assert np.array_equal(atlas.grids[k].logodds, copies[k])
    for mid, m in atlas.maps.items():
        assert_pose(atlas.frame_pose[mid], corrected[m.reference])
        assert_pose(m.poses[m.reference], gtsam.Pose2())
    for k, est in corrected.items():
        assert_pose(atlas.estimate(k), est)
    # It keeps its place in the estimate frame, while its pose in its map follows the map's
    # reference, which moved.
    assert_pose(atlas.estimate(7), est7)
    ref7 = atlas.map_of(7).reference
    assert_pose(atlas.pose_in_map(7), corrected[ref7].between(est7))


# --------------------------------------------------------------- rendering
CELL = (13, 5)  # the occupied cell of the single-cell grid, [row, col]
SINGLE_FRAME = GridFrame(0.1, (-1.0, -1.0), (20, 20))
WINDOW = GridFrame(0.1, (-3.0, -3.0), (60, 60))


def single_cell_grid() -> OccupancyGrid:
    g = OccupancyGrid.empty(SINGLE_FRAME, CFG)
    g.logodds[CELL] = CFG.l_occ
    return g


def test_render_single_cell_known_answer() -> None:
    """Cell (13, 5) has centre (-0.45, 0.35) in its node's frame; node at (2, 1, 90 deg):
    rotated (-0.35, -0.45), placed (1.65, 0.55), window cell (35, 46)."""
    atlas = Atlas(CFG)
    atlas.add_node(1, single_cell_grid(), gtsam.Pose2())
    np.testing.assert_allclose(SINGLE_FRAME.cell_to_xy(np.array([CELL])), [[-0.45, 0.35]])
    out = atlas.render([(1, gtsam.Pose2(2.0, 1.0, math.pi / 2))], gtsam.Pose2(), WINDOW)
    assert out.frame == WINDOW and out.logodds.dtype == np.float32
    assert np.argwhere(out.logodds != 0).tolist() == [[35, 46]]
    assert out.logodds[35, 46] == np.float32(CFG.l_occ)


@pytest.mark.parametrize(
    ("node_pose", "frame_pose"),
    [
        ((2.0, 1.0, 0.0), (0.0, 0.0, 0.0)),
        ((2.03, 0.97, 0.0), (0.0, 0.0, 0.0)),  # off the cell lattice by 0.3 cell
        ((2.03, 0.97, math.pi / 2), (0.0, 0.0, 0.0)),
        ((-1.0, 2.0, math.pi), (0.0, 0.0, 0.0)),
        ((2.0, 1.0, -math.pi / 2), (0.5, -0.5, math.pi / 2)),
        ((4.0, 3.0, math.pi / 2), (3.0, 4.0, -math.pi / 2)),
    ],
)
def test_render_single_cell_at_pose(node_pose: tuple, frame_pose: tuple) -> None:
    atlas = Atlas(CFG)
    atlas.add_node(1, single_cell_grid(), gtsam.Pose2())
    p, f = gtsam.Pose2(*node_pose), gtsam.Pose2(*frame_pose)
    local = SINGLE_FRAME.cell_to_xy(np.array([CELL]))[0]
    in_window = f.transformTo(p.transformFrom(gtsam.Point2(*local)))
    expected = WINDOW.xy_to_cell(np.asarray(in_window))[0].tolist()
    out = atlas.render([(1, p)], f, WINDOW)
    assert np.argwhere(out.logodds != 0).tolist() == [expected]
    assert out.tristate()[tuple(expected)] == OCCUPIED


def test_render_identity_gives_back_the_grid() -> None:
    grid = room_grid()
    assert (grid.tristate() == FREE).any() and (grid.tristate() == OCCUPIED).any()
    atlas = Atlas(CFG)
    atlas.add_node(1, grid, gtsam.Pose2())
    out = atlas.render([(1, gtsam.Pose2())], gtsam.Pose2(), grid.frame)
    assert np.array_equal(out.logodds, grid.logodds)
    # The same through render_maps, with the node's map placed anywhere in the estimate.
    p = gtsam.Pose2(3.2, -1.7, 0.7)
    atlas.refresh({1: p})
    out = atlas.render_maps([atlas.node_map[1]], p, grid.frame)
    assert np.array_equal(out.logodds, grid.logodds)


def test_identical_maps_merge_to_the_same_tristate() -> None:
    grid = room_grid()
    pose = gtsam.Pose2(0.3, -0.2, 0.4)
    atlas = Atlas(CFG)
    atlas.add_node(1, grid, pose)
    atlas.add_node(2, grid.copy(), pose)
    window = GridFrame.around((0.3, -0.2), 2.5, 0.05)
    one = atlas.render_maps([atlas.node_map[1]], gtsam.Pose2(), window)
    m1 = atlas.merge_loop([1, 2], {2: gtsam.Pose2()})
    both = atlas.render_maps([m1], gtsam.Pose2(), window)
    assert [k for k, _ in atlas.members_near([m1], pose, 1.0)] == [1, 2]
    assert not np.array_equal(one.logodds, both.logodds)  # evidence was added ...
    assert np.array_equal(one.tristate(), both.tristate())  # ... but the view is the same
    assert (one.tristate() == OCCUPIED).sum() > 50 and (one.tristate() == FREE).sum() > 500


def test_render_clamps_log_odds() -> None:
    atlas = Atlas(CFG)
    for k in range(1, 7):
        atlas.add_node(k, single_cell_grid(), gtsam.Pose2())
    placed = [(k, gtsam.Pose2()) for k in range(1, 7)]
    out = atlas.render(placed, gtsam.Pose2(), SINGLE_FRAME)
    assert out.logodds[CELL] == np.float32(CFG.l_max)  # 6 * 0.85 clamped


def random_atlas(rng: np.random.Generator, n: int, spread_m: float) -> Atlas:
    """n nodes with random small grids (random log-odds) at random poses, all in one map."""
    atlas = Atlas(CFG)
    world = {}
    for k in range(1, n + 1):
        shape = (int(rng.integers(8, 30)), int(rng.integers(8, 30)))
        origin = (float(rng.uniform(-1.5, 0.0)), float(rng.uniform(-1.5, 0.0)))
        vals = rng.choice([0.0, CFG.l_free, CFG.l_occ], size=shape).astype(np.float32)
        world[k] = gtsam.Pose2(
            *rng.uniform([-spread_m, -spread_m, -math.pi], [spread_m] * 2 + [math.pi])
        )
        atlas.add_node(k, OccupancyGrid(vals, GridFrame(0.1, origin, shape), CFG), world[k])
    atlas.merge_loop(list(world), {k: world[1].between(world[k]) for k in list(world)[1:]})
    return atlas


@pytest.mark.parametrize("seed", range(4))
def test_render_maps_culls_nothing_that_shows(seed: int) -> None:
    """render_maps (window-limited members) equals rendering every member over the window."""
    rng = np.random.default_rng(seed)
    atlas = random_atlas(rng, 40, spread_m=8.0)
    (mid,) = atlas.maps
    everyone = [(k, atlas.estimate(k)) for k in sorted(atlas.grids)]
    for _ in range(3):
        fp = gtsam.Pose2(*rng.uniform([-4, -4, -math.pi], [4, 4, math.pi]))
        window = GridFrame(0.1, (-1.5, -1.0), (25, 35))
        full = atlas.render(everyone, fp, window)
        culled = atlas.render_maps([mid], fp, window)
        assert np.array_equal(full.logodds, culled.logodds)


def test_far_members_are_not_rendered(monkeypatch: pytest.MonkeyPatch) -> None:
    atlas = Atlas(CFG)
    near = {1: gtsam.Pose2(0.0, 0.0, 0.0), 2: gtsam.Pose2(1.0, 0.5, 1.0)}
    for k, p in near.items():
        atlas.add_node(k, single_cell_grid(), p)
    m1 = atlas.merge_loop([1, 2], {2: near[1].between(near[2])})
    window = GridFrame.around((0.0, 0.0), 2.0, 0.1)
    selected: list[list[int]] = []
    render = atlas._render

    def spy(
        nodes: list[int], est: np.ndarray | None, frame_pose: gtsam.Pose2, win: GridFrame
    ) -> OccupancyGrid:
        selected.append(list(nodes))
        return render(nodes, est, frame_pose, win)

    monkeypatch.setattr(atlas, "_render", spy)
    reference = atlas.render_maps([m1], gtsam.Pose2(), window)
    assert selected[-1] == [1, 2]
    # 200 far-away members join the same map: the window's member list does not change.
    far = {k: gtsam.Pose2(50.0 + 5 * k, -30.0 - 5 * k, 0.1 * k) for k in range(3, 203)}
    for k, p in far.items():
        atlas.add_node(k, single_cell_grid(), p)
    atlas.merge_loop([1, *far], {k: near[1].between(p) for k, p in far.items()})
    assert len(atlas.maps[m1].nodes) == 202
    out = atlas.render_maps([m1], gtsam.Pose2(), window)
    assert selected[-1] == [1, 2]
    assert np.array_equal(out.logodds, reference.logodds)
    assert [k for k, _ in atlas.members_near([m1], gtsam.Pose2(), 2.0)] == [1, 2]
    assert [k for k, _ in atlas.members_near([m1], gtsam.Pose2(65.0, -45.0, 0.0), 0.5)] == [3]


def test_members_near_counts_grid_reach() -> None:
    """A node whose origin is outside the radius is kept while its grid can reach in."""
    atlas = Atlas(CFG)
    # SINGLE_FRAME spans [-1, 1]^2 around its node: reach sqrt(2) m.
    for k, x in [(1, 0.0), (2, 3.3), (3, 3.5), (4, -3.3)]:
        atlas.add_node(k, single_cell_grid(), gtsam.Pose2(x, 0.0, 0.0))
    mids = list(atlas.maps)
    got = atlas.members_near(mids, gtsam.Pose2(), 2.0)  # 2 + sqrt(2) = 3.414
    assert [k for k, _ in got] == [1, 2, 4]
    assert_pose(dict(got)[2], gtsam.Pose2(3.3, 0.0, 0.0))
    assert [k for k, _ in atlas.members_near([mids[0]], gtsam.Pose2(), 10.0)] == [1]


@pytest.mark.parametrize("seed", range(4))
def test_nodes_near_is_the_distance_rule(seed: int) -> None:
    """nodes_near (a box first, then the distance) keeps exactly the nodes whose distance
    to the centre is within the radius plus their grid's reach, also where it is equal."""
    rng = np.random.default_rng(seed)
    atlas = random_atlas(rng, 60, spread_m=10.0)
    ids = np.array(sorted(atlas.grids))
    xy = np.array([[atlas.estimate(k).x(), atlas.estimate(k).y()] for k in ids])
    reach = np.array([atlas._reach[atlas._index[k]] for k in ids])
    lo, hi = [-12.0, -12.0, -math.pi], [12.0, 12.0, math.pi]
    centres = [gtsam.Pose2(*rng.uniform(lo, hi)) for _ in range(20)]
    # On the boundary: a radius that puts a node exactly at radius + reach along one axis.
    k = int(rng.integers(len(ids)))
    centres.append(gtsam.Pose2(xy[k, 0] - reach[k] - 1.5, xy[k, 1], 0.0))
    for c in centres:
        for radius in (0.0, 1.5, 4.0):
            d = np.hypot(xy[:, 0] - c.x(), xy[:, 1] - c.y())
            assert atlas.nodes_near(c, radius) == ids[d <= radius + reach].tolist()


def test_refresh_of_a_few_nodes_touches_only_those() -> None:
    """After a loop only the nodes the optimisation moved are passed: the others keep their
    poses in the estimate frame and in their maps."""
    world = {k: gtsam.Pose2(k, 0.5 * k, 0.1 * k) for k in range(1, 8)}
    atlas = build_atlas(world)
    atlas.merge_loop([1, 2, 3], loop_relative(world, [1, 2, 3]))
    before = {k: (atlas.estimate(k), atlas.pose_in_map(k)) for k in world}
    moved = world[3].compose(gtsam.Pose2(0.2, -0.1, 0.05))
    assert atlas.map_of(3).reference != 3
    atlas.refresh({3: moved})
    assert_pose(atlas.estimate(3), moved)
    for k in world:
        if k != 3:
            assert_pose(atlas.estimate(k), before[k][0], tol=0.0)
            assert_pose(atlas.pose_in_map(k), before[k][1], tol=0.0)


def _render_whole_window(
    atlas: Atlas, placed: list[tuple[int, gtsam.Pose2]], frame_pose: gtsam.Pose2, window: GridFrame
) -> np.ndarray:
    """The merge by definition: every grid resampled over the whole window, then summed."""
    import cv2

    acc = np.zeros(window.shape, dtype=np.float32)
    res = window.resolution
    dst_to_f = np.array(
        [[res, 0, window.origin[0] + 0.5 * res], [0, res, window.origin[1] + 0.5 * res], [0, 0, 1]]
    )
    for k, pose in placed:
        g = atlas.grids[k]
        t = frame_pose.inverse().compose(pose).compose(atlas.grid_poses[k])
        r = g.frame.resolution
        to_pix = np.array(
            [[1 / r, 0, -g.frame.origin[0] / r - 0.5], [0, 1 / r, -g.frame.origin[1] / r - 0.5]]
        )
        m = np.vstack([to_pix, [0, 0, 1]]) @ t.inverse().matrix() @ dst_to_f
        flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
        acc += cv2.warpAffine(g.logodds, m[:2], window.shape[::-1], flags=flags)
    return np.clip(acc, CFG.l_min, CFG.l_max)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_render_resamples_each_grid_where_it_lands_as_over_the_whole_window(seed: int) -> None:
    # Each grid is resampled only over the window cells it covers: the same cells, bit for
    # bit, as resampling it over the whole window, for any poses, corrections and windows
    # (grids partly or wholly outside the window included). A grid's evidence lies in a box
    # of random size and place, as a scan's does, or nowhere: only that box is resampled.
    rng = np.random.default_rng(seed)
    atlas = Atlas(CFG)
    placed = []
    for k in range(4):
        est = gtsam.Pose2(*rng.uniform(-6, 6, 2), rng.uniform(-math.pi, math.pi))
        half, res = rng.uniform(1.0, 4.0), float(rng.choice([0.05, 0.1]))
        grid = OccupancyGrid.empty(GridFrame.around((est.x(), est.y()), half, res), CFG)
        (r0, r1), (c0, c1) = (np.sort(rng.integers(0, n + 1, 2)) for n in grid.shape)
        box = rng.normal(0.0, 2.0, (r1 - r0, c1 - c0)).astype(np.float32)
        grid.logodds[r0:r1, c0:c1] = box if rng.random() < 0.9 else 0.0
        atlas.add_node(k, grid, est, est.inverse())
        fix = gtsam.Pose2(*rng.normal(0.0, 0.05, 2), rng.normal(0.0, 0.02))
        placed.append((k, est.compose(fix) if k % 2 else est))
    frame_pose = gtsam.Pose2(*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi))
    window = GridFrame.around(tuple(rng.uniform(-4, 4, 2)), rng.uniform(1.0, 10.0), 0.1)
    got = atlas.render(placed, frame_pose, window).logodds
    np.testing.assert_array_equal(got, _render_whole_window(atlas, placed, frame_pose, window))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_grids_a_correction_barely_turned_are_shifted_as_the_warp_would_place_them(
    seed: int,
) -> None:
    # The grids of a window mostly lie on its cell lattice, moved by small corrections: a
    # grid turned by too little to change any cell's nearest source, and offset away from a
    # half cell, is added by a slice shift (_integer_shifts, _add_shifted). The render is bit
    # for bit the warp's; one offset by half a cell is warped, one offset by at most 0.3 of
    # a cell and turned by at most 1e-4 rad is shifted.
    import explore_slam.atlas as atlas_module

    rng = np.random.default_rng(seed)
    atlas = Atlas(CFG)
    placed = []
    res = 0.1
    must_shift, must_warp = set(), set()
    for k in range(6):
        est = gtsam.Pose2(*(rng.integers(-40, 40, 2) * res), rng.uniform(-math.pi, math.pi))
        grid = OccupancyGrid.empty(GridFrame.around((est.x(), est.y()), 2.0, res), CFG)
        grid.logodds[:] = rng.normal(0.0, 2.0, grid.shape).astype(np.float32)
        atlas.add_node(k, grid, est, est.inverse())
        cells = rng.choice([0.0, 0.02, 0.3, 0.49, 0.5, 0.51], 2) * rng.choice([-1, 1], 2)
        turn = float(rng.choice([0.0, 1e-5, 1e-4, 3e-3]))
        if np.abs(cells).max() <= 0.3 and turn <= 1e-4:
            must_shift.add(k)
        if 0.5 in np.abs(cells):
            must_warp.add(k)
        x, y = est.x() + cells[0] * res, est.y() + cells[1] * res
        placed.append((k, gtsam.Pose2(x, y, est.theta() + turn)))
    frame_pose = gtsam.Pose2(float(rng.integers(-5, 5)) * res, 0.0, 0.0)
    window = GridFrame.around((0.0, 0.0), 6.0, res)
    shifted = set()
    add = atlas_module._add_shifted

    def counted(view, grid, dx, dy):  # type: ignore[no-untyped-def]
        shifted.update(k for k in atlas.grids if atlas.grids[k].logodds is grid)
        add(view, grid, dx, dy)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(atlas_module, "_add_shifted", counted)
        got = atlas.render(placed, frame_pose, window).logodds
    with pytest.MonkeyPatch.context() as mp:  # every grid warped
        mp.setattr(atlas_module, "_integer_shifts", lambda m, b: np.zeros((len(m), 3), int))
        warped = atlas.render(placed, frame_pose, window).logodds
    np.testing.assert_array_equal(got, warped)
    shown = {k for k, _ in placed if atlas.render([placed[k]], frame_pose, window).logodds.any()}
    assert must_shift & shown <= shifted and not shifted & must_warp


def test_a_placement_is_a_shift_only_where_no_pixel_is_near_a_rounding_boundary() -> None:
    from explore_slam.atlas import _integer_shifts

    def shift(a: float, b: float, t: float, d: float, e: float, u: float) -> list[int]:
        moves = np.array([[[a, b, t], [d, e, u]]])
        return _integer_shifts(moves, np.array([[0, 0, 100, 100]])).tolist()[0]

    assert shift(1, 0, 3.0, 0, 1, -2.0) == [1, 3, -2]  # whole pixels
    assert shift(1, 0, 3.3, 0, 1, -2.4) == [1, 3, -2]  # rounded to the nearest
    assert shift(1, 0, 3.6, 0, 1, -2.6) == [1, 4, -3]
    assert shift(1, 0, 3.5, 0, 1, 0.0)[0] == 0  # on a boundary: warped
    assert shift(1, 0, 3.495, 0, 1, 0.0)[0] == 0  # within the margin of one
    # A turn whose sine moves the farthest pixel by more than the room to a boundary.
    sin = 0.2 / 99
    assert shift(1, -sin, 3.0, sin, 1, 0.0) == [1, 3, 0]  # 0.2 px of 0.5
    assert shift(1, -sin, 3.35, sin, 1, 0.0)[0] == 0  # 0.2 px of 0.15
    assert shift(1.01, 0, 3.0, 0, 1, 0.0)[0] == 0  # another scale: 0.99 px over the box


def test_a_grid_cannot_be_changed_once_added() -> None:
    # The map DB keeps each node's grid as its scan made it (a render warps only the box of
    # its known cells, found when it is added): a later write is refused, not lost.
    atlas = Atlas(CFG)
    grid = single_cell_grid()
    atlas.add_node(1, grid, gtsam.Pose2())
    with pytest.raises(ValueError):
        grid.logodds[0, 0] = CFG.l_occ
    assert atlas.grids[1].logodds[0, 0] == 0.0


@pytest.mark.parametrize(
    ("cells", "box"),
    [([], (0, 0, 0, 0)), ([(13, 5)], (13, 5, 14, 6)), ([(2, 9), (17, 3)], (2, 3, 18, 10))],
)
def test_known_box(cells: list[tuple[int, int]], box: tuple[int, int, int, int]) -> None:
    vals = np.zeros(SINGLE_FRAME.shape, dtype=np.float32)
    for rc in cells:
        vals[rc] = CFG.l_free
    assert _known_box(vals) == box


@pytest.mark.parametrize("seed", range(4))
def test_kept_placements_are_the_estimates_through_merges_and_refreshes(seed: int) -> None:
    # A render of maps places each grid from the atlas's kept rows; they must be each
    # node's estimate exactly (as a render of the nodes at their estimates), whichever
    # nodes a refresh moved, with or without their map's reference.
    rng = np.random.default_rng(seed)
    atlas = Atlas(CFG)
    for k in range(1, 31):
        shape = (int(rng.integers(8, 30)), int(rng.integers(8, 30)))
        vals = rng.choice([0.0, CFG.l_free, CFG.l_occ], size=shape).astype(np.float32)
        pose = gtsam.Pose2(*rng.uniform([-6, -6, -math.pi], [6, 6, math.pi]))
        atlas.add_node(k, OccupancyGrid(vals, GridFrame(0.1, (-1.0, -1.0), shape), CFG), pose)
    for _ in range(12):
        if rng.random() < 0.4:
            seq = [int(k) for k in rng.choice(np.arange(1, 31), 4, replace=False)]
            atlas.merge_loop(
                seq, {k: atlas.estimate(seq[0]).between(atlas.estimate(k)) for k in seq[1:]}
            )
        moved = rng.choice(np.arange(1, 31), int(rng.integers(1, 8)), replace=False)
        atlas.refresh(
            {
                int(k): atlas.estimate(int(k)).compose(
                    gtsam.Pose2(*rng.normal(0, [0.2, 0.2, 0.05]))
                )
                for k in moved
            }
        )
        for k in atlas.grids:
            e = atlas.estimate(k)
            assert atlas._est[atlas._index[k]].tolist() == [e.x(), e.y(), e.theta()]
        fp = gtsam.Pose2(*rng.uniform([-3, -3, -math.pi], [3, 3, math.pi]))
        window = GridFrame(0.1, (-2.0, -2.0), (40, 50))
        maps = list(atlas.maps)
        everyone = [(k, atlas.estimate(k)) for k in sorted(atlas.grids)]
        np.testing.assert_array_equal(
            atlas.render_maps(maps, fp, window).logodds,
            atlas.render(everyone, fp, window).logodds,
        )
