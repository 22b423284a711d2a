"""Procedural and shipped worlds: invariants over many seeds, determinism, campus scaling,
spec parsing, and the shipped files against what the code would write.

The checks below are written independently of worldgen's own machinery (distance
transforms here, morphology there).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from scipy import ndimage

from explore_slam import worldgen as wg
from explore_slam.errors import WorldError
from explore_slam.world import World, load_world, worlds_dir

ROBOT_R = 0.2
EIGHT = np.ones((3, 3), dtype=bool)


def components(world: World, need_cells: float) -> tuple[np.ndarray, int]:
    """Labels and number of the 8-connected components of cells whose centre is at least
    ``need_cells`` from every obstacle cell's centre."""
    dist = ndimage.distance_transform_edt(world.free)
    return ndimage.label(dist >= need_cells - 1e-9, structure=EIGHT)


def assert_valid(world: World) -> None:
    occ, res = world.occupied, world.resolution
    assert occ.dtype == bool and occ.ndim == 2
    assert world.origin == (0.0, 0.0)
    # A closed outer wall at least 2 cells (and 0.2 m) thick.
    t = max(2, math.ceil(0.2 / res - 1e-9))
    assert occ[:t].all() and occ[-t:].all() and occ[:, :t].all() and occ[:, -t:].all()
    # Walls at least 2 cells thick: no free-occupied-free run along a row or a column,
    # and no 2x2 checkerboard through which a ray could pass diagonally.
    free = ~occ
    assert not (free[:, :-2] & occ[:, 1:-1] & free[:, 2:]).any(), "1-cell wall (vertical)"
    assert not (free[:-2] & occ[1:-1] & free[2:]).any(), "1-cell wall (horizontal)"
    a, b, c, d = occ[:-1, :-1], occ[:-1, 1:], occ[1:, :-1], occ[1:, 1:]
    assert not ((a & d & ~b & ~c) | (b & c & ~a & ~d)).any(), "diagonal gap in a wall"
    # The robot's space (centre at least its radius from every obstacle cell's extent) is
    # one piece, also with the navigator's 0.05 m margin.
    labels, n = components(world, ROBOT_R / res + 0.5)
    assert n == 1, f"robot space in {n} pieces"
    assert components(world, (ROBOT_R + 0.05) / res + 0.5)[1] == 1
    # Every door and corridor at least 0.9 m wide: a disk 0.9 m across still reaches all
    # of the world (its centre (0.9 / res + 1) / 2 cell centres from any obstacle).
    _, n_wide = components(world, (0.9 / res + 1) / 2)
    assert n_wide == 1, f"a passage narrower than 0.9 m cuts the world into {n_wide}"
    assert world.starts
    clearance = world.clearance_m() - res / 2  # to the nearest obstacle cell's extent
    for s in world.starts:
        col, row = int(math.floor(s[0] / res)), int(math.floor(s[1] / res))
        assert not occ[row, col], f"start {s} in an obstacle"
        assert labels[row, col] == 1
        assert clearance[row, col] >= 0.35 - 1e-9, f"start {s} too close to a wall"
        world.check_start(s, robot_radius_m=0.35)
        # The robot can reach, or touch, all free space from every start.
        reach = world.reachable_free(s[:2], ROBOT_R)
        assert np.array_equal(reach, free), f"{int((free & ~reach).sum())} free cells unreachable"


def loops(world: World) -> int:
    """Independent loops of the robot's space: the blocked regions it encircles."""
    labels, _ = components(world, ROBOT_R / world.resolution + 0.5)
    blocked, n = ndimage.label(labels == 0)  # 4-connected: the dual of 8-connected space
    edge = np.unique(np.concatenate([blocked[0], blocked[-1], blocked[:, 0], blocked[:, -1]]))
    return n - int(np.count_nonzero(edge))


# -- procedural worlds ---------------------------------------------------------------------
SIZES = np.random.default_rng(12345).uniform((10.0, 10.0), (30.0, 25.0), (12, 2)).round(1)


@pytest.mark.parametrize("kind", wg.KINDS)
@pytest.mark.parametrize("seed", range(12))
def test_generated_worlds_are_valid(kind: str, seed: int) -> None:
    w, h = (float(v) for v in SIZES[seed])
    world = wg.generate(kind, seed, w, h)
    assert world.occupied.shape == (round(h / 0.1), round(w / 0.1))
    assert len(world.starts) == 3
    assert world.free.mean() > 0.3
    assert_valid(world)


@pytest.mark.parametrize("seed", range(20))
def test_random_worlds_are_valid_and_sized(seed: int) -> None:
    world = wg.random_world(seed)
    width, height = world.size_m
    assert 10.0 - 1e-9 <= width <= 30.0 + 1e-9 and 10.0 - 1e-9 <= height <= 25.0 + 1e-9
    assert_valid(world)


def test_random_world_draws_every_kind() -> None:
    kinds = {wg.random_world(s).name.split(":")[0] for s in range(40)}
    assert kinds == set(wg.KINDS)


@pytest.mark.parametrize("kind", wg.KINDS)
def test_same_seed_same_world_other_seed_other_world(kind: str) -> None:
    a = wg.generate(kind, 7, 22.0, 16.0)
    b = wg.generate(kind, 7, 22.0, 16.0)
    c = wg.generate(kind, 8, 22.0, 16.0)
    assert np.array_equal(a.occupied, b.occupied) and a.starts == b.starts
    assert not np.array_equal(a.occupied, c.occupied)


def test_finer_resolution_keeps_walls_and_doors_in_metres() -> None:
    world = wg.generate("rooms", 3, 12.0, 10.0, resolution=0.05)
    assert world.occupied.shape == (200, 240) and world.resolution == 0.05
    assert_valid(world)


@pytest.mark.parametrize(
    ("kind", "seed", "w", "h", "res"),
    [("cave", 0, 20, 15, 0.1), ("rooms", 0, 3, 15, 0.1), ("rooms", 0, 20, 15, 0.5)],
)
def test_generate_rejects_bad_arguments(kind, seed, w, h, res) -> None:
    with pytest.raises(ValueError):
        wg.generate(kind, seed, w, h, res)


def test_unreachable_free_space_is_filled() -> None:
    occ = np.ones((40, 60), dtype=bool)
    occ[2:38, 2:30] = False  # a room
    occ[2:38, 40:58] = False  # a second room behind a 1 m wall
    occ[10:12, 30:40] = False  # joined by a slot 0.2 m wide: too narrow for the robot
    occ[18:21, 14:17] = True  # a post in the first room
    filled, centres = wg._fill_unreachable(occ.copy(), 2.0)
    # Known answer: the first room stays, less the four corner cells the disk cannot
    # touch; the slot and the second room are filled.
    expect = np.ones_like(occ)
    expect[2:38, 2:30] = occ[2:38, 2:30]
    for r, c in ((2, 2), (2, 29), (37, 2), (37, 29)):
        expect[r, c] = True
    assert np.array_equal(filled, expect)
    assert centres[4, 4] and not centres[3, 4] and not centres[20, 45]
    again, _ = wg._fill_unreachable(filled.copy(), 2.0)
    assert np.array_equal(again, filled)
    world = World("t", filled, 0.1, (0.0, 0.0))
    assert np.array_equal(world.reachable_free((0.6, 1.0), 0.2), world.free)


# -- campus --------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_campus_scales_area_and_density(seed: int) -> None:
    worlds = {s: wg.campus(s, seed) for s in (1, 4, 16)}
    base = worlds[1]
    assert base.size_m == pytest.approx((20.0, 20.0))
    for scale, world in worlds.items():
        assert world.name == f"campus-x{scale}"
        assert world.occupied.size == scale * base.occupied.size
        assert world.free_area_m2 / world.occupied.size == pytest.approx(
            base.free_area_m2 / base.occupied.size, rel=0.15
        )
        assert len(world.starts) == 1
        x, y, _ = world.starts[0]
        assert x < 20.0 and y < 20.0  # in the corner block
        assert_valid(world)
    assert loops(worlds[4]) >= 4


def test_campus_x64_is_160_m_square_at_the_same_density() -> None:
    big, base = wg.campus(64), wg.campus(1)
    assert big.occupied.shape == (1600, 1600)
    assert big.free.mean() == pytest.approx(base.free.mean(), rel=0.15)
    assert_valid(big)


def test_campus_rejects_other_scales() -> None:
    with pytest.raises(ValueError, match="scale"):
        wg.campus(9)


# -- specs ---------------------------------------------------------------------------------
def test_procedural_specs_build_the_named_worlds() -> None:
    a = wg.procedural_world("rooms:seed=3:w=20:h=15")
    assert np.array_equal(a.occupied, wg.generate("rooms", 3, 20, 15).occupied)
    assert np.array_equal(wg.procedural_world("campus:x4").occupied, wg.campus(4).occupied)
    b = wg.procedural_world(" campus : x4 : seed=2 ")
    assert np.array_equal(b.occupied, wg.campus(4, 2).occupied)
    c = wg.procedural_world("random:seed=5")
    assert np.array_equal(c.occupied, wg.random_world(5).occupied)
    assert wg.procedural_world("campus").name == "campus-x1"
    assert wg.procedural_world("random").name == wg.random_world(0).name
    d = wg.procedural_world("HALL")
    assert np.array_equal(d.occupied, wg.generate("hall", 0, 20.0, 15.0).occupied)
    assert set(wg.PROCEDURAL) >= {*wg.KINDS, "campus", "random"}


@pytest.mark.parametrize("seed", range(5))
def test_generated_names_parse_back(seed: int) -> None:
    world = wg.random_world(seed)
    again = wg.procedural_world(world.name)
    assert np.array_equal(again.occupied, world.occupied) and again.starts == world.starts


@pytest.mark.parametrize(
    "spec",
    [
        "nope",
        "rooms:seed=x",
        "rooms:foo=1",
        "rooms:seed",
        "rooms:w=2",
        "rooms:w=nan",
        "rooms:seed=-1",
        "rooms:res=0",
        "campus:x3",
        "campus:w=20",
        "hall:h=abc",
    ],
)
def test_bad_specs_raise_one_line_world_errors(spec: str) -> None:
    with pytest.raises(WorldError) as info:
        wg.procedural_world(spec)
    message = str(info.value)
    assert "\n" not in message and spec.split(":")[0] in message


# -- shipped worlds ------------------------------------------------------------------------
SHIPPED_SHAPE = {
    "corridor": ((30.0, 20.0), 14),
    "corridors": ((45.0, 35.0), 5),
    "hall": ((28.0, 22.0), 7),
    "tiny": ((10.0, 8.0), 3),
}


@pytest.mark.parametrize("name", sorted(SHIPPED_SHAPE))
def test_shipped_world_files_round_trip(name: str) -> None:
    built = wg.shipped_world(name)
    loaded = load_world(name)
    assert loaded.name == name
    assert np.array_equal(loaded.occupied, built.occupied)
    assert loaded.starts == built.starts
    assert loaded.resolution == 0.1 and loaded.origin == (0.0, 0.0)
    size, n_starts = SHIPPED_SHAPE[name]
    assert loaded.size_m == pytest.approx(size) and len(loaded.starts) == n_starts
    meta = yaml.safe_load((worlds_dir() / f"{name}.yaml").read_text())
    assert isinstance(meta["description"], str) and 0 < len(meta["description"]) <= 66
    assert_valid(loaded)


def test_shipped_worlds_have_their_loops() -> None:
    # env. 1: a corridor ring split by a cross corridor; env. 2: a corridor grid.
    expected = {"tiny": 1, "corridor": 2, "corridors": 6, "hall": 10}
    for name, least in expected.items():
        assert loops(load_world(name)) >= least, name


def test_shipped_starts_are_spread_out() -> None:
    for name in SHIPPED_SHAPE:
        pts = np.array([s[:2] for s in load_world(name).starts])
        gaps = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
        assert gaps[~np.eye(len(pts), dtype=bool)].min() >= 2.0, name


def test_shipped_files_are_what_main_writes(tmp_path) -> None:
    wg.main([str(tmp_path)])
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == sorted(f"{n}.{ext}" for n in wg.SHIPPED for ext in ("yaml", "pgm"))
    for fname in written:
        assert (tmp_path / fname).read_bytes() == (worlds_dir() / fname).read_bytes(), fname


def test_unknown_shipped_world() -> None:
    with pytest.raises(WorldError, match="unknown shipped world"):
        wg.shipped_world("mall")
