"""Ground-truth worlds: map_server loading (pixel rules, flip, frame), validation, reachability."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

import explore_slam.world as world_mod
from explore_slam.errors import ExploreSlamError, WorldError
from explore_slam.world import (
    World,
    load_world,
    resolve_world_path,
    save_world,
    shipped_worlds,
)

FREE_PX, OCC_PX, UNKNOWN_PX = 254, 0, 205  # map_server's trinary writer values


def write_world(
    tmp_path: Path,
    img: np.ndarray | None,
    name: str = "w",
    ext: str = "pgm",
    **meta: Any,
) -> Path:
    """Write ``img`` (if given) as ``name.ext`` and a YAML beside it; ``meta`` overrides keys
    (a value of ``None`` drops the key)."""
    image = f"{name}.{ext}"
    if img is not None:
        assert cv2.imwrite(str(tmp_path / image), img)
    data: dict[str, Any] = {"image": image, "resolution": 0.1, "origin": [0.0, 0.0, 0.0]}
    data.update(meta)
    data = {k: v for k, v in data.items() if v is not None}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def boxed(rows: int, cols: int) -> np.ndarray:
    """An image (top row first) of a free room with a one-pixel wall all round."""
    img = np.full((rows, cols), FREE_PX, dtype=np.uint8)
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = OCC_PX
    return img


def world_error(path: Path | str) -> str:
    with pytest.raises(WorldError) as info:
        load_world(path)
    msg = str(info.value)
    assert "\n" not in msg, msg  # one clear line
    return msg


# ------------------------------------------------------------------------------ pixel rules


def test_pgm_trinary_with_unknown_pixels_counting_as_obstacles(tmp_path: Path) -> None:
    img = np.array(
        [
            [FREE_PX, OCC_PX, UNKNOWN_PX, 255],
            [FREE_PX, FREE_PX, 100, 210],
            [230, 200, FREE_PX, 0],
        ],
        dtype=np.uint8,
    )
    w = load_world(write_world(tmp_path, img))
    # p = (255 - px) / 255 and free iff p < free_thresh = 0.196. 205 (map_server's unknown)
    # gives p = 50/255 = 0.19608, not free: it counts as an obstacle. 210 gives 0.176: free.
    expected_img = np.array(
        [
            [False, True, True, False],
            [False, False, True, False],
            [False, True, False, True],
        ]
    )
    assert w.occupied.dtype == np.bool_
    np.testing.assert_array_equal(w.occupied, np.flipud(expected_img))
    np.testing.assert_array_equal(w.free, ~w.occupied)


def test_png_and_pgm_load_identically(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    img = rng.choice(np.array([FREE_PX, OCC_PX, UNKNOWN_PX], dtype=np.uint8), size=(9, 13))
    img[4, 6] = FREE_PX
    a = load_world(write_world(tmp_path, img, name="a", ext="pgm"))
    b = load_world(write_world(tmp_path, img, name="b", ext="png"))
    np.testing.assert_array_equal(a.occupied, b.occupied)
    np.testing.assert_array_equal(a.occupied, np.flipud(img != FREE_PX))


def test_negate_inverts_the_pixel_rule(tmp_path: Path) -> None:
    img = np.array([[0, 254, 30], [60, 255, 0]], dtype=np.uint8)
    w = load_world(write_world(tmp_path, img, negate=1))
    # negate: p = px / 255; free iff p < 0.196, i.e. px <= 49.
    expected = np.array([[False, True, False], [True, True, False]])
    np.testing.assert_array_equal(w.occupied, np.flipud(expected))
    w0 = load_world(write_world(tmp_path, img, name="n0", negate=0))
    np.testing.assert_array_equal(w0.occupied, np.flipud(img < 205))
    wt = load_world(write_world(tmp_path, img, name="nt", negate=True))
    np.testing.assert_array_equal(wt.occupied, w.occupied)


def test_custom_thresholds(tmp_path: Path) -> None:
    img = np.array([[150, 100, 254, 160]], dtype=np.uint8)
    # p = 105/255 = 0.41, 155/255 = 0.61, 1/255, 95/255 = 0.37
    w = load_world(write_world(tmp_path, img, free_thresh=0.5, occupied_thresh=0.9))
    np.testing.assert_array_equal(w.occupied, [[False, True, False, False]])
    # The default thresholds make every grey pixel an obstacle.
    d = load_world(write_world(tmp_path, img, name="d"))
    np.testing.assert_array_equal(d.occupied, [[True, True, False, True]])
    # free_thresh 0.4 sits between 0.37 (free) and 0.41 (not free).
    t = load_world(write_world(tmp_path, img, name="t", free_thresh=0.4, occupied_thresh=0.4))
    np.testing.assert_array_equal(t.occupied, [[True, True, False, False]])


def test_rgb_png_uses_the_mean_of_the_channels(tmp_path: Path) -> None:
    img = np.zeros((2, 3, 3), dtype=np.uint8)
    img[0, 0] = (254, 254, 254)  # white: free
    img[0, 1] = (0, 0, 0)  # black: obstacle
    img[0, 2] = (255, 255, 0)  # mean 170: p = 0.33, obstacle
    img[1, 0] = (250, 255, 245)  # mean 250: free
    img[1, 1] = (205, 205, 205)  # unknown grey: obstacle
    img[1, 2] = (0, 0, 255)  # pure one channel: mean 85, obstacle
    w = load_world(write_world(tmp_path, img, ext="png"))
    expected = np.array([[False, True, True], [False, True, True]])
    np.testing.assert_array_equal(w.occupied, np.flipud(expected))


def test_rgba_png_loads(tmp_path: Path) -> None:
    img = np.zeros((2, 2, 4), dtype=np.uint8)
    img[..., 3] = 255
    img[0, 0, :3] = 254
    w = load_world(write_world(tmp_path, img, ext="png"))
    np.testing.assert_array_equal(w.occupied, [[True, True], [False, True]])


# ------------------------------------------------------------------------------ flip and frame


def test_top_image_row_is_the_highest_y(tmp_path: Path) -> None:
    img = np.full((5, 7), FREE_PX, dtype=np.uint8)
    img[0, :] = OCC_PX  # the image's TOP row: a wall at the highest y
    img[3, 0] = OCC_PX  # one pixel, left column, second row from the bottom
    w = load_world(write_world(tmp_path, img))
    assert w.occupied.shape == (5, 7)
    assert w.occupied[-1, :].all()
    assert not w.occupied[0, :].any()
    assert w.occupied[1, 0]  # no horizontal flip: still in column 0
    assert int(w.occupied.sum()) == 8


def test_origin_and_resolution_give_the_metric_frame(tmp_path: Path) -> None:
    img = np.full((4, 6), OCC_PX, dtype=np.uint8)
    img[1, 4] = FREE_PX  # image row 1 (from the top) of 4: map row 2
    w = load_world(write_world(tmp_path, img, resolution=0.25, origin=[-1.5, 2.0, 0.0]))
    frame = w.frame
    assert frame.resolution == 0.25
    assert frame.origin == (-1.5, 2.0) == w.origin
    assert frame.shape == (4, 6)
    assert frame.extent == (-1.5, 2.0, -1.5 + 6 * 0.25, 2.0 + 4 * 0.25)
    assert w.size_m == (1.5, 1.0)
    assert w.free_area_m2 == pytest.approx(0.0625)
    (free_rc,) = np.argwhere(w.free)
    assert tuple(free_rc) == (2, 4)
    # The free pixel's centre in metres, worked out by hand: x = -1.5 + 4.5 * 0.25,
    # y = 2.0 + (4 - 1 - 1 + 0.5) * 0.25.
    centre = frame.cell_to_xy(free_rc[None])[0]
    np.testing.assert_allclose(centre, [-0.375, 2.625])
    assert tuple(frame.xy_to_cell(np.array([[-0.375, 2.625]]))[0]) == (2, 4)
    # The lower-left corner of the map is cell (0, 0).
    assert tuple(frame.xy_to_cell(np.array([[-1.5, 2.0]]))[0]) == (0, 0)


def test_integer_origin_and_resolution_are_accepted(tmp_path: Path) -> None:
    w = load_world(write_world(tmp_path, boxed(5, 5), resolution=1, origin=[2, -3, 0]))
    assert w.resolution == 1.0 and isinstance(w.resolution, float)
    assert w.origin == (2.0, -3.0)


def test_numbers_written_with_an_exponent_are_numbers(tmp_path: Path) -> None:
    # PyYAML (YAML 1.1) reads 5e-2 and 2.5e2 as strings; YAML 1.2 and map_server read numbers.
    img = boxed(20, 30)
    assert cv2.imwrite(str(tmp_path / "w.pgm"), img)
    p = tmp_path / "w.yaml"
    p.write_text(
        "image: w.pgm\nresolution: 5e-2\norigin: [-1E1, 2.5e0, 0]\n"
        "occupied_thresh: 6.5e-1\nfree_thresh: .196\nstarts:\n- [-9.5e0, 3e0, 1e-1]\n"
    )
    w = load_world(p)
    assert w.resolution == 0.05
    assert w.origin == (-10.0, 2.5)
    assert w.starts == [(-9.5, 3.0, 0.1)]
    # A quoted number is still a string, and still refused.
    p.write_text("image: w.pgm\nresolution: '5e-2'\norigin: [0, 0, 0]\n")
    assert "resolution" in world_error(p)


# ------------------------------------------------------------------------------ starts


def test_starts_are_parsed_as_float_triples(tmp_path: Path) -> None:
    p = write_world(tmp_path, boxed(20, 30), starts=[[0.5, 0.5, 0], [2, 1.5, -1.25]])
    w = load_world(p)
    assert w.starts == [(0.5, 0.5, 0.0), (2.0, 1.5, -1.25)]
    assert all(isinstance(v, float) for s in w.starts for v in s)
    assert w.start_pose(1) == (0.5, 0.5, 0.0)
    assert w.start_pose(2) == (2.0, 1.5, -1.25)
    with pytest.raises(WorldError, match=r"start 3 is out of range.*1\.\.2"):
        w.start_pose(3)
    with pytest.raises(WorldError, match="out of range"):
        w.start_pose(0)


def test_a_map_without_starts_starts_farthest_from_the_walls(tmp_path: Path) -> None:
    # A plain map_server map: one start, at the centre of the free cell farthest from any
    # wall (the box's inner 3 x 3 free cells at 0.1 m: the middle one), heading 0.
    w = load_world(write_world(tmp_path, boxed(5, 5)))
    assert w.name == "w" and w.source == tmp_path / "w.yaml"
    assert w.starts == [(0.25, 0.25, 0.0)]
    assert w.start_pose(1) == (0.25, 0.25, 0.0)
    with pytest.raises(WorldError, match=r"start 2 is out of range.*1\.\.1"):
        w.start_pose(2)


def test_a_world_built_without_starts_says_so() -> None:
    w = World("bare", np.zeros((4, 4), dtype=bool), 0.1, (0.0, 0.0))
    with pytest.raises(WorldError, match="has no starts"):
        w.start_pose(1)


@pytest.mark.parametrize(
    "starts",
    [
        [[0.5, 0.5]],
        [[0.5, 0.5, 0.0, 1.0]],
        [["a", 0.5, 0.0]],
        [[0.5, True, 0.0]],
        [[0.5, 0.5, float("nan")]],
        [0.5, 0.5, 0.0],
        "0.5, 0.5, 0.0",
        {"x": 1},
    ],
)
def test_bad_starts(tmp_path: Path, starts: Any) -> None:
    msg = world_error(write_world(tmp_path, boxed(20, 20), starts=starts))
    assert "start" in msg


def test_start_outside_the_map(tmp_path: Path) -> None:
    msg = world_error(write_world(tmp_path, boxed(20, 20), starts=[[0.5, 0.5, 0], [5.0, 0.5, 0]]))
    assert "start 2" in msg and "outside the map" in msg
    # The upper edge itself is outside (cells are half-open).
    world_error(write_world(tmp_path, boxed(20, 20), name="e", starts=[[2.0, 0.5, 0]]))
    world_error(write_world(tmp_path, boxed(20, 20), name="n", starts=[[-0.01, 0.5, 0]]))


def test_start_inside_an_obstacle(tmp_path: Path) -> None:
    msg = world_error(write_world(tmp_path, boxed(20, 20), starts=[[0.05, 1.0, 0]]))
    assert "start 1" in msg and "inside an obstacle" in msg


def test_check_start_needs_room_for_the_robot(tmp_path: Path) -> None:
    w = load_world(write_world(tmp_path, boxed(20, 20)))  # free cells 1..18, res 0.1
    centre = (1.0, 1.0, 0.0)  # 0.9 m from each wall face
    w.check_start(centre, 0.5)
    with pytest.raises(WorldError, match="no room for the robot") as info:
        w.check_start(centre, 0.95)
    assert "\n" not in str(info.value)
    with pytest.raises(WorldError, match="outside the map"):
        w.check_start((3.0, 1.0, 0.0), 0.1)
    with pytest.raises(WorldError, match="inside an obstacle"):
        w.check_start((1.0, 0.05, 0.0), 0.1)


def test_check_start_measures_to_the_obstacle_face(tmp_path: Path) -> None:
    """The start cell's centre 0.35 m from the left wall's face (its centre 0.4 m from the
    wall cell's centre): a 0.3 m robot fits, a 0.4 m robot would overlap the wall by 5 cm."""
    w = load_world(write_world(tmp_path, boxed(20, 20)))
    pose = (0.45, 1.0, 0.0)  # cell (10, 4); the wall is column 0, its face at x = 0.1
    w.check_start(pose, 0.3)
    w.check_start(pose, 0.349)
    with pytest.raises(WorldError, match="no room"):
        w.check_start(pose, 0.36)
    with pytest.raises(WorldError, match="no room"):
        w.check_start(pose, 0.4)


def test_check_start_counts_the_map_edge_as_obstacle(tmp_path: Path) -> None:
    img = np.full((10, 10), FREE_PX, dtype=np.uint8)  # no walls at all
    w = load_world(write_world(tmp_path, img))
    w.check_start((0.5, 0.5, 0.0), 0.3)
    with pytest.raises(WorldError, match="no room"):
        w.check_start((0.15, 0.5, 0.0), 0.2)  # 0.1 m from the map's left edge


# ------------------------------------------------------------------------------ bad files


def test_missing_image_file(tmp_path: Path) -> None:
    msg = world_error(write_world(tmp_path, None))
    assert "image not found" in msg and "w.pgm" in msg


def test_image_that_is_not_an_image(tmp_path: Path) -> None:
    (tmp_path / "w.pgm").write_bytes(np.random.default_rng(0).bytes(500))
    msg = world_error(write_world(tmp_path, None))
    assert "cannot read image" in msg


def test_empty_image_file(tmp_path: Path) -> None:
    (tmp_path / "w.png").write_bytes(b"")
    assert "cannot read image" in world_error(write_world(tmp_path, None, ext="png"))


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("image: w.pgm\nresolution: [0.1\norigin: [0, 0, 0]\n", "malformed YAML"),
        ("image: w.pgm\n  resolution: 0.1\n bad: : :\n", "malformed YAML"),
        ("image: 'w.pgm\n", "malformed YAML"),
        ("image: w.pgm\nresolution: 0.1\norigin: [0.0, 0.0", "malformed YAML"),  # truncated
        ("- image\n- w.pgm\n", "mapping"),
        ("", "mapping"),
        ("just a string\n", "mapping"),
    ],
)
def test_bad_yaml(tmp_path: Path, text: str, needle: str) -> None:
    cv2.imwrite(str(tmp_path / "w.pgm"), boxed(5, 5))
    p = tmp_path / "w.yaml"
    p.write_text(text)
    msg = world_error(p)
    assert needle in msg and str(p) in msg


def test_truncated_copy_of_a_saved_world(tmp_path: Path) -> None:
    p = save_world(
        World("t", np.zeros((4, 4), bool), 0.1, (0.0, 0.0), [(0.2, 0.2, 0.0)]), tmp_path / "t.yaml"
    )
    text = p.read_text()
    p.write_text(text[: text.index("starts") + len("starts: [[0.2")])
    assert "malformed YAML" in world_error(p)


@pytest.mark.parametrize("key", ["image", "resolution", "origin"])
def test_missing_keys(tmp_path: Path, key: str) -> None:
    drop: dict[str, Any] = {key: None}
    msg = world_error(write_world(tmp_path, boxed(5, 5), **drop))
    assert "missing key" in msg and key in msg


def test_unknown_key(tmp_path: Path) -> None:
    msg = world_error(write_world(tmp_path, boxed(5, 5), resolutoin=0.1))
    assert "unknown key" in msg and "resolutoin" in msg


@pytest.mark.parametrize(
    "value", [0, 0.0, -0.05, "0.05", "abc", True, None, [0.1], float("nan"), float("inf")]
)
def test_bad_resolution(tmp_path: Path, value: Any) -> None:
    p = write_world(tmp_path, boxed(5, 5))
    data = yaml.safe_load(p.read_text())
    data["resolution"] = value
    p.write_text(yaml.safe_dump(data))
    msg = world_error(p)
    assert "resolution" in msg


@pytest.mark.parametrize(
    "origin",
    [
        [0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        "0, 0, 0",
        [0.0, "a", 0.0],
        [0.0, True, 0.0],
        [float("nan"), 0.0, 0.0],
        [0.0, float("inf"), 0.0],
        [0.0, 0.0, float("nan")],
        None,
    ],
)
def test_bad_origin(tmp_path: Path, origin: Any) -> None:
    p = write_world(tmp_path, boxed(5, 5))
    data = yaml.safe_load(p.read_text())
    data["origin"] = origin
    p.write_text(yaml.safe_dump(data))
    assert "origin" in world_error(p)


def test_rotated_origin(tmp_path: Path) -> None:
    msg = world_error(write_world(tmp_path, boxed(5, 5), origin=[0.0, 0.0, 0.5]))
    assert "rotated origin" in msg
    load_world(write_world(tmp_path, boxed(5, 5), name="ok", origin=[0.0, 0.0, 1e-12]))


@pytest.mark.parametrize("negate", [2, -1, 0.5, "1", "yes please", [0]])
def test_bad_negate(tmp_path: Path, negate: Any) -> None:
    assert "negate" in world_error(write_world(tmp_path, boxed(5, 5), negate=negate))


@pytest.mark.parametrize(
    ("free", "occ"), [(0.7, 0.3), (-0.1, 0.65), (0.196, 1.5), ("low", 0.65), (0.196, None)]
)
def test_bad_thresholds(tmp_path: Path, free: Any, occ: Any) -> None:
    p = write_world(tmp_path, boxed(5, 5), free_thresh=free)
    data = yaml.safe_load(p.read_text())
    data["occupied_thresh"] = occ
    p.write_text(yaml.safe_dump(data))
    assert "thresh" in world_error(p)


def test_bad_mode_and_image_name(tmp_path: Path) -> None:
    assert "mode" in world_error(write_world(tmp_path, boxed(5, 5), mode="fancy"))
    assert "image" in world_error(write_world(tmp_path, boxed(5, 5), name="i", image=5))


def test_world_with_no_free_cell(tmp_path: Path) -> None:
    img = np.full((6, 6), UNKNOWN_PX, dtype=np.uint8)
    img[0, 0] = OCC_PX
    assert "no free cell" in world_error(write_world(tmp_path, img))


def test_world_errors_are_package_errors() -> None:
    assert issubclass(WorldError, ExploreSlamError)


# ------------------------------------------------------------------------------ resolving names


def test_resolve_world_path_lists_shipped_names(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for name in ("office", "corridor", "maze"):
        (shipped / f"{name}.yaml").write_text("image: x.pgm\n")
    monkeypatch.setattr(world_mod, "worlds_dir", lambda: shipped)
    assert shipped_worlds() == ["corridor", "maze", "office"]
    assert resolve_world_path("maze") == shipped / "maze.yaml"
    with pytest.raises(WorldError) as info:
        resolve_world_path("mazee")
    msg = str(info.value)
    assert "unknown world 'mazee'" in msg and "corridor, maze, office" in msg
    assert "\n" not in msg


def test_resolve_world_path_with_nothing_shipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(world_mod, "worlds_dir", lambda: tmp_path / "none")
    assert shipped_worlds() == []
    with pytest.raises(WorldError, match=r"\(none shipped\)"):
        resolve_world_path("office")


def test_resolve_world_path_files(tmp_path: Path) -> None:
    p = write_world(tmp_path, boxed(5, 5))
    assert resolve_world_path(p) == p
    assert resolve_world_path(str(p)) == p
    with pytest.raises(WorldError, match="world file not found"):
        resolve_world_path(tmp_path / "missing.yaml")
    with pytest.raises(WorldError, match="world file not found"):
        resolve_world_path(tmp_path)  # a directory
    assert "world file not found" in world_error(tmp_path / "missing.yml")


# ------------------------------------------------------------------------------ reachability

RES = 0.05
RADIUS = 0.2  # 4 cells; the robot is 0.4 m = 8 cells wide
LEFT_START = (0.775, 0.775)  # cell (15, 15), the left room's centre


def two_rooms(door_cells: int) -> World:
    """Two 29 x 28-cell rooms (1.45 m x 1.4 m) side by side, walls one cell thick, joined
    through the dividing wall (column 30) by a door ``door_cells`` cells high (rows from 14 -
    door // 2)."""
    occ = np.zeros((30, 61), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:, 30] = True
    lo = 14 - door_cells // 2
    occ[lo : lo + door_cells, 30] = False
    return World("rooms", occ, RES, (0.0, 0.0))


def test_reachable_free_excludes_a_room_behind_a_narrow_door() -> None:
    # 7 cells = 0.35 m < 0.40 m: the robot cannot pass (its centre at the door's middle
    # would be 0.175 m from each jamb's face).
    w = two_rooms(7)
    reach = w.reachable_free(LEFT_START, RADIUS)
    assert reach.dtype == np.bool_ and reach.shape == w.occupied.shape
    assert not (reach & w.occupied).any()
    # The robot's centre cannot pass the door, though its body may poke through it into the
    # far room's first column (centre at most at x = 28.06 cells, front at 32.06 cells).
    assert not reach[:, 33:].any(), "the far room is behind a door narrower than the robot"
    assert reach[:, 31:].sum() <= 14
    left = reach[:, :30]
    # Cells along a wall's middle are touched by the robot's body...
    assert left[15, 1] and left[1, 15] and left[28, 15] and left[15, 29]
    # ...but a square corner cell cannot be: the disk's nearest approach from (0.25, 0.25)
    # to the corner cell's far corner (0.1, 0.1) is 0.21 m > 0.2 m.
    assert not left[1, 1] and not left[28, 1] and not left[1, 29] and not left[28, 29]
    # The interior more than a robot radius from every wall is all there.
    assert left[5:25, 5:26].all()
    # Starting in the far room gives the far room only.
    far = w.reachable_free((2.3, 0.775), RADIUS)
    assert far[:, 33:].any() and not far[:, :28].any()


def test_reachable_free_includes_a_room_behind_a_wide_door() -> None:
    w = two_rooms(9)  # 0.45 m > 0.40 m
    reach = w.reachable_free(LEFT_START, RADIUS)
    assert not (reach & w.occupied).any()
    assert reach[:, :30].any() and reach[:, 31:].any()
    assert reach[10:19, 30].any(), "the door itself"
    right = reach[:, 31:60]  # right room columns 31..59 -> 0..28
    assert right[15, 0] and right[15, 28] and right[1, 14] and right[28, 14]
    assert right[5:25, 5:24].all()
    assert not right[1, 28] and not right[28, 28]
    # The same from the other side, and a tiny robot passes the narrow door too.
    np.testing.assert_array_equal(w.reachable_free((2.3, 0.775), RADIUS), reach)
    assert two_rooms(7).reachable_free(LEFT_START, 0.1)[:, 31:].any()


def test_reachable_free_treats_the_map_edge_as_a_wall() -> None:
    """A gap of 5 cells (0.25 m) between a wall's end and an open map edge: no wall cells
    there, but the robot (0.4 m wide) cannot squeeze between the wall and the map's edge."""
    occ = np.zeros((30, 61), dtype=bool)
    occ[:25, 30] = True  # rows 25..29 free at the top edge
    w = World("edge", occ, RES, (0.0, 0.0))
    reach = w.reachable_free(LEFT_START, RADIUS)
    assert reach[:, :30].any() and not reach[:, 33:].any()
    # A 0.1 m robot fits through (0.25 m > 0.2 m).
    assert w.reachable_free(LEFT_START, 0.1)[:, 31:].any()


def test_an_accepted_start_has_reachable_space() -> None:
    """check_start and reachable_free measure clearance the same way: wherever a start is
    accepted, the robot has a non-empty reachable set containing its own cell."""
    for door in (7, 9):
        w = two_rooms(door)
        # The door's row and the columns where a 0.12-0.2 m robot's clearance is borderline.
        cells = [(14, c) for c in range(61)] + [(r, c) for r in range(30) for c in (2, 3, 4, 5)]
        for radius in (0.05, 0.12, 0.2):
            for r, c in cells:
                if w.occupied[r, c]:
                    continue
                x, y = w.frame.cell_to_xy(np.array([[r, c]]))[0]
                try:
                    w.check_start((float(x), float(y), 0.0), radius)
                except WorldError:
                    continue
                reach = w.reachable_free((float(x), float(y)), radius)
                assert reach[r, c], (door, radius, r, c)


def test_reachable_free_from_inside_an_obstacle_is_empty() -> None:
    w = two_rooms(9)
    assert not w.reachable_free((0.025, 0.775), RADIUS).any()


def test_clearance_m_is_the_distance_to_the_nearest_obstacle_centre() -> None:
    w = two_rooms(7)
    d = w.clearance_m()
    assert d[15, 15] == pytest.approx(14 * RES)
    assert d[15, 1] == pytest.approx(RES)
    assert (d[w.occupied] == 0).all()


# ------------------------------------------------------------------------------ save / load


def test_save_world_load_world_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    occ = rng.random((23, 31)) < 0.3
    occ[0, :] = True  # a wall at the lowest y, so a flip would show
    occ[10:13, 10:13] = False
    starts = [(-3.25 + 0.525, 1.5 + 0.575, 1.25), (-3.25 + 0.6, 1.5 + 0.6, -2.5)]
    w = World("rt", occ, 0.05, (-3.25, 1.5), starts=starts)
    p = save_world(w, tmp_path / "sub" / "rt.yaml", description="round trip")
    assert p == tmp_path / "sub" / "rt.yaml" and (tmp_path / "sub" / "rt.pgm").is_file()
    back = load_world(p)
    np.testing.assert_array_equal(back.occupied, occ)
    assert back.resolution == 0.05
    assert back.origin == (-3.25, 1.5)
    assert back.starts == [pytest.approx(s, abs=1e-4) for s in starts]
    assert back.name == "rt"
    # The image is map_server's: 0 occupied, 254 free, top row = highest y.
    img = cv2.imread(str(tmp_path / "sub" / "rt.pgm"), cv2.IMREAD_UNCHANGED)
    assert img is not None
    assert img.dtype == np.uint8 and set(np.unique(img)) <= {0, 254}
    np.testing.assert_array_equal(img[-1] == 0, occ[0])
    meta = yaml.safe_load(p.read_text())
    assert meta["description"] == "round trip"


def test_save_world_without_starts(tmp_path: Path) -> None:
    occ = np.ones((4, 5), dtype=bool)
    occ[1:3, 1:4] = False
    p = save_world(World("ns", occ, 0.2, (0.0, 0.0)), tmp_path / "ns.yaml")
    back = load_world(p)
    np.testing.assert_array_equal(back.occupied, occ)
    # No starts are written; loaded, the map has the default one: of the 2 x 3 free cells,
    # all one cell from a wall, the first in image order (top row, then left to right).
    assert "starts" not in yaml.safe_load(p.read_text())
    assert back.starts == [(0.3, 0.5, 0.0)]
    assert math.isclose(back.resolution, 0.2)


def test_load_world_takes_a_procedural_spec() -> None:
    from explore_slam.worldgen import generate, procedural_world

    w = load_world("rooms:seed=3:w=20:h=15")
    ref = generate("rooms", 3, 20.0, 15.0)
    np.testing.assert_array_equal(w.occupied, ref.occupied)
    assert w.starts == ref.starts
    assert load_world("campus:x4").occupied.shape == procedural_world("campus:x4").occupied.shape
    with pytest.raises(WorldError, match="unknown procedural world"):
        load_world("nosuch:seed=1")


def test_reachable_free_with_a_passage_margin_needs_room_to_spare_in_doors() -> None:
    """RES = 0.05 m: a margin of one cell closes a door that leaves the disc less than a cell
    on each side, and still counts every free cell of the start's own room up to its walls."""
    margin = RES
    tight, wide = two_rooms(9), two_rooms(11)  # centre clearance 4.5 and 5.5 cells, radius 4
    plain = tight.reachable_free(LEFT_START, RADIUS)
    assert plain[:, 33:].any()  # the disc fits
    reach = tight.reachable_free(LEFT_START, RADIUS, passage_margin_m=margin)
    assert not reach[:, 33:].any()  # but not with a cell to spare
    # The left room as without the margin, up to its walls, but for a few cells deep in its
    # corners (a disc never fills a corner, and one kept off the walls reaches less of it).
    assert not (reach & ~plain).any()
    assert np.array_equal(reach[4:-4, :30], plain[4:-4, :30])
    assert (plain & ~reach)[:, :30].sum() <= 12
    assert wide.reachable_free(LEFT_START, RADIUS, passage_margin_m=margin)[:, 33:].any()
    # A start tighter than the margin still counts the space it can get out into.
    corner = (0.275, 0.275)  # 4.5 cells from two walls: fits, but not with the margin
    near = tight.reachable_free(corner, RADIUS, passage_margin_m=margin)
    assert np.array_equal(near, reach)
