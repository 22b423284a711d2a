"""HouseExpo plans as worlds: the contour's rasterisation (walls from slits, door gaps, the
border), the default start, spec options, bad files, and the development set in
``tests/data/houseexpo``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from scipy import ndimage

from explore_slam.errors import WorldError
from explore_slam.houseexpo import (
    default_start,
    parse_spec,
    rasterise_contour,
)
from explore_slam.world import World, load_world

DEV_SET = Path(__file__).parent / "data" / "houseexpo"

#: A 4 x 3 m room.
SQUARE = [[0, 0], [4, 0], [4, 3], [0, 3]]
#: Two 3 m rooms side by side, a 0.12 m wall at x = 3 .. 3.12 with a door for y in 1 .. 2
#: (the contour runs up one side of the wall and down the other, as HouseExpo's do).
TWO_ROOMS = [
    [0, 0], [3, 0], [3, 1], [3.12, 1], [3.12, 0], [6, 0],
    [6, 3], [3.12, 3], [3.12, 2], [3, 2], [3, 3], [0, 3],
]  # fmt: skip
#: A 4 x 4 m room with a slit wall 0.02 m thin from the bottom up to y = 3 at x = 2.
SLIT = [[0, 0], [2, 0], [2, 3], [2.02, 3], [2.02, 0], [4, 0], [4, 4], [0, 4]]


def write_plan(tmp_path: Path, verts: Any, name: str = "plan", **extra: Any) -> Path:
    """A HouseExpo JSON plan with ``verts`` and the dataset's other keys."""
    a = np.asarray(verts, dtype=float)
    plan = {
        "id": name,
        "room_num": 1,
        "bbox": {"min": a.min(axis=0).tolist(), "max": a.max(axis=0).tolist()},
        "verts": verts,
        "room_category": {"room": [[*a.min(axis=0).tolist(), *a.max(axis=0).tolist()]]},
        **extra,
    }
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(plan))
    return path


def cell(world: World, x: float, y: float) -> tuple[int, int]:
    rc = world.frame.xy_to_cell(np.array([[x, y]]))[0]
    return int(rc[0]), int(rc[1])


def is_free(world: World, x: float, y: float) -> bool:
    r, c = cell(world, x, y)
    return bool(world.free[r, c])


# ---------------------------------------------------------------------------- rasterisation
def test_square_room(tmp_path: Path) -> None:
    w = load_world(f"houseexpo:{write_plan(tmp_path, SQUARE)}")
    assert w.resolution == pytest.approx(0.1)
    # The plan's metres are the map frame; the origin sits two cells (0.2 m) outside it.
    assert w.origin == pytest.approx((-0.2, -0.2))
    assert w.free.sum() == 40 * 30
    r0, c0 = cell(w, 0.05, 0.05)
    r1, c1 = cell(w, 3.95, 2.95)
    assert (r1 - r0 + 1, c1 - c0 + 1) == (30, 40)
    assert w.free[r0 : r1 + 1, c0 : c1 + 1].all()
    # Everything outside is wall, with at least two cells of it on every side.
    assert w.occupied[:r0, :].all() and w.occupied[r1 + 1 :, :].all()
    assert w.occupied[:, :c0].all() and w.occupied[:, c1 + 1 :].all()
    assert min(r0, c0, w.occupied.shape[0] - 1 - r1, w.occupied.shape[1] - 1 - c1) >= 2
    assert w.name == "plan" and w.source is not None


def test_resolution_option(tmp_path: Path) -> None:
    path = write_plan(tmp_path, SQUARE)
    w = load_world(f"houseexpo:{path}:res=0.05")
    assert w.resolution == pytest.approx(0.05)
    assert w.free.sum() == 80 * 60
    assert w.free_area_m2 == pytest.approx(12.0)
    assert parse_spec(f"houseexpo:{path}:res=0.05") == (path, {"res": 0.05})


def test_two_rooms_joined_by_a_door(tmp_path: Path) -> None:
    w = load_world(f"houseexpo:{write_plan(tmp_path, TWO_ROOMS)}")
    _, n = ndimage.label(w.free)
    assert n == 1
    # The wall, 0.12 m in the plan, is two cells thick (x in 3.0 .. 3.2) outside the door.
    for y in (0.05, 0.55, 0.95, 2.05, 2.55, 2.95):
        assert not is_free(w, 3.05, y) and not is_free(w, 3.15, y), y
    assert is_free(w, 2.95, 0.5) and is_free(w, 3.25, 0.5)
    # The door is the 1 m gap, free across the wall's cells.
    door = [y for y in np.arange(0.05, 3.0, 0.1) if is_free(w, 3.05, y)]
    assert door == pytest.approx(list(np.arange(1.05, 2.0, 0.1)))
    assert all(is_free(w, 3.15, y) for y in door)
    # The robot gets through it: from the start (in the larger, left room) to the right.
    start = w.starts[0]
    assert start[0] < 3.0
    reach = w.reachable_free(start[:2], 0.2)
    assert reach[cell(w, 4.5, 1.5)] and reach.sum() > 0.95 * w.free.sum()


def test_a_slit_becomes_a_wall(tmp_path: Path) -> None:
    w = load_world(f"houseexpo:{write_plan(tmp_path, SLIT)}")
    # 0.02 m in the plan, a full cell in the world (x in 2.0 .. 2.1), up to y = 3.
    for y in np.arange(0.05, 3.0, 0.1):
        assert not is_free(w, 2.05, y), y
    assert is_free(w, 1.95, 1.5) and is_free(w, 2.15, 1.5)
    assert all(is_free(w, 2.05, y) for y in np.arange(3.05, 4.0, 0.1))
    # Walls at least one cell thick: no free cell touches the outside of the contour's
    # walls diagonally either (every free cell lies inside the plan's rectangle).
    rr, cc = np.nonzero(w.free)
    xy = w.frame.cell_to_xy(np.stack([rr, cc], axis=1))
    assert (xy >= 0).all() and (xy <= 4).all()


def test_a_closed_wall_splits_the_plan_and_the_start_is_in_the_larger_part(
    tmp_path: Path,
) -> None:
    # A wall right across (no door): x in 2.5 .. 2.62 from bottom to top.
    verts = [[0, 0], [2.5, 0], [2.5, 3], [0, 3]]
    w_left = load_world(f"houseexpo:{write_plan(tmp_path, verts, 'left')}")
    assert w_left.free.sum() == 25 * 30
    wide = [[0, 0], [6, 0], [6, 3], [2.62, 3], [2.62, 1e-3], [2.5, 1e-3], [2.5, 3], [0, 3]]
    w = load_world(f"houseexpo:{write_plan(tmp_path, wide, 'split')}")
    _, n = ndimage.label(w.free)
    assert n == 2
    x, _, theta = w.starts[0]
    assert x > 2.62 and theta == 0.0


def test_default_start_is_farthest_from_walls(tmp_path: Path) -> None:
    w = load_world(f"houseexpo:{write_plan(tmp_path, [[0, 0], [5, 0], [5, 5], [0, 5]])}")
    assert len(w.starts) == 1
    # Four cells tie in the middle; the top-left one of them (as the map image reads).
    assert w.starts[0] == pytest.approx((2.45, 2.55, 0.0))
    w.check_start(w.starts[0], robot_radius_m=0.2)
    # On a known grid: a 5 x 7 room; its three middle cells tie, the leftmost wins.
    occ = np.ones((7, 9), dtype=bool)
    occ[1:6, 1:8] = False
    assert default_start(occ, 1.0, (0.0, 0.0)) == (3.5, 3.5, 0.0)
    # A 4 x 4 room: four cells tie, the top row (highest y) first, then the left one.
    occ = np.ones((6, 6), dtype=bool)
    occ[1:5, 1:5] = False
    assert default_start(occ, 0.5, (1.0, 2.0)) == (2.25, 3.75, 0.0)
    # The larger of two rooms, not the one with the first cell.
    occ = np.ones((7, 12), dtype=bool)
    occ[1:6, 1:3] = False
    occ[1:6, 4:11] = False
    assert default_start(occ, 1.0, (0.0, 0.0)) == (6.5, 3.5, 0.0)
    # No wall at all: the edge of the map is the wall, so the middle of a 5 x 5 map.
    assert default_start(np.zeros((5, 5), dtype=bool), 1.0, (0.0, 0.0)) == (2.5, 2.5, 0.0)
    # Free space up to the left edge: the start keeps off that edge as off a wall (the
    # cells one in from it tie with those farther right; the leftmost wins).
    occ = np.ones((5, 8), dtype=bool)
    occ[1:4, 0:7] = False
    assert default_start(occ, 1.0, (0.0, 0.0)) == (1.5, 2.5, 0.0)


def test_rasterise_contour_on_cell_edges() -> None:
    # A contour on cell edges covers exactly the cells inside it, at any supersampling.
    verts = np.array([[0.3, 0.2], [1.0, 0.2], [1.0, 0.9], [0.3, 0.9]])
    for k in (2, 4, 10):
        occ, origin = rasterise_contour(verts, 0.1, supersample=k)
        assert origin == pytest.approx((0.1, 0.0))
        free = np.argwhere(~occ)
        assert (~occ).sum() == 7 * 7
        assert free.min(axis=0).tolist() == [2, 2] and free.max(axis=0).tolist() == [8, 8]
    with pytest.raises(ValueError, match="supersample"):
        rasterise_contour(verts, 0.1, supersample=1)


# ---------------------------------------------------------------------------- bad input
BAD_PLANS: dict[str, tuple[str, tuple[str, ...]]] = {
    "malformed": ('{"verts": [[0, 0], [1, 0],\n', ("malformed json", "line 2")),
    "not-object": ("[[0, 0], [1, 0], [1, 1]]", ("json object",)),
    "no-verts": ('{"id": "x", "room_num": 1}', ("missing 'verts'",)),
    "short-verts": ('{"verts": [[0, 0], [1, 1]]}', ("at least 3 vertices",)),
    "bad-vertex": ('{"verts": [[0, 0], [1, "a"], [1, 1]]}', ("list of [x, y]",)),
    "zero-area": ('{"verts": [[0, 0], [1, 1], [2, 2], [3, 3]]}', ("no area",)),
    "too-thin": ('{"verts": [[0, 0], [3, 0], [3, 0.05], [0, 0.05]]}', ("no cell",)),
}


@pytest.mark.parametrize("case", sorted(BAD_PLANS))
def test_bad_plans_raise_one_line(tmp_path: Path, case: str) -> None:
    text, words = BAD_PLANS[case]
    path = tmp_path / f"{case}.json"
    path.write_text(text)
    with pytest.raises(WorldError) as info:
        load_world(f"houseexpo:{path}")
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    for word in words:
        assert word in msg.lower(), msg


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("houseexpo:{d}/missing.json", ("not found", "missing.json")),
        ("houseexpo:{d}/plan.json:resolution=0.05", ("unknown key 'resolution'",)),
        ("houseexpo:{d}/plan.json:res=fine", ("res must be a number",)),
        ("houseexpo:{d}/plan.json:res=0", ("res must be in",)),
        ("houseexpo:", ("houseexpo:FILE.json",)),
    ],
)
def test_bad_specs_raise_one_line(tmp_path: Path, spec: str, words: tuple[str, ...]) -> None:
    write_plan(tmp_path, SQUARE)
    with pytest.raises(WorldError) as info:
        load_world(spec.format(d=tmp_path))
    msg = str(info.value)
    assert "\n" not in msg
    for word in words:
        assert word in msg, msg


def test_cli_refuses_a_bad_plan_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"verts": []}')
    env = {**os.environ, "NO_COLOR": "1", "PYTHONWARNINGS": "ignore"}
    args = ["run", "--world", f"houseexpo:{bad}", "--start", "1", "--planner", "dfs", "-q"]
    p = subprocess.run(
        [sys.executable, "-m", "explore_slam.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "verts" in lines[0]


# ---------------------------------------------------------------------------- development set
def dev_yamls() -> list[Path]:
    return sorted(DEV_SET.glob("*.yaml"))


def test_the_development_set_is_in_the_project() -> None:
    assert len(dev_yamls()) == 20
    assert (DEV_SET / "LICENSE").is_file() and (DEV_SET / "README.md").is_file()


@pytest.mark.parametrize("path", dev_yamls(), ids=lambda p: p.stem)
def test_development_set_loads(path: Path) -> None:
    w = load_world(str(path))
    assert w.resolution == pytest.approx(0.1) and len(w.starts) == 1
    w.check_start(w.starts[0], robot_radius_m=0.2)
    # The start is as far from any wall as the farthest cell of the largest region, give or
    # take the sub-cell geometry of the 1 cm image it was chosen on.
    x, y, _ = w.starts[0]
    best = default_start(w.occupied, w.resolution, w.origin)
    clearance = w.clearance_m()
    here, there = clearance[cell(w, x, y)], clearance[cell(w, best[0], best[1])]
    assert here >= there - w.resolution - 1e-9


@pytest.mark.parametrize("path", dev_yamls()[:5], ids=lambda p: p.stem)
def test_a_traced_development_plan_rasterises_back_to_itself(tmp_path: Path, path: Path) -> None:
    """The largest free region of a development plan, traced at 1 cm as one contour and
    written as a HouseExpo plan, loads back as exactly those cells."""
    w = load_world(str(path))
    labels, _ = ndimage.label(w.free)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    region = labels == sizes.argmax()
    region = ndimage.binary_fill_holes(region)
    k = 10
    fine = np.kron(region, np.ones((k, k), dtype=bool)).astype(np.uint8)
    contours, _ = cv2.findContours(fine, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    assert len(contours) == 1
    pts = contours[0].reshape(-1, 2).astype(float)  # (col, row) of boundary sub-pixels
    verts = (pts * (w.resolution / k) + np.array(w.origin)).round(4).tolist()
    back = load_world(f"houseexpo:{write_plan(tmp_path, verts, path.stem)}")
    rr, cc = np.nonzero(back.free)
    xy = back.frame.cell_to_xy(np.stack([rr, cc], axis=1))
    cells = w.frame.xy_to_cell(xy)
    got = np.zeros_like(region)
    got[cells[:, 0], cells[:, 1]] = True
    assert np.array_equal(got, region)


def test_sweep_folder_name_of_a_plan() -> None:
    from explore_slam.sweep import world_slug

    assert world_slug("houseexpo:plans/abc.json") == "houseexpo_abc"
    assert world_slug("houseexpo:/data/he/abc.json:res=0.05") == "houseexpo_abc_res_0.05"
