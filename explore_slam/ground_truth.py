"""The ground-truth :class:`World` and its files: ROS map_server YAML + PGM/PNG, with an
optional ``starts`` key (a map without it has one start, :func:`default_start`).

Only the simulator and the metrics read a :class:`World`; the explorer never does.
The occupancy array is flipped on load so that row 0 is the lowest ``y`` (map_server's
origin is the lower-left pixel) and indexed ``[row, col] = [y, x]`` like every grid here.
Unknown pixels (between the thresholds) count as obstacles.

This module sits below every source of worlds (:mod:`explore_slam.worldgen`,
:mod:`explore_slam.houseexpo`); :func:`explore_slam.world.load_world`, above them all,
turns a name, a path or a spec into a :class:`World`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from scipy import ndimage

from explore_slam.errors import WorldError
from explore_slam.grid import GridFrame

_REQUIRED = ("image", "resolution", "origin")
_OPTIONAL = ("negate", "occupied_thresh", "free_thresh", "mode", "starts", "name", "description")


class _MapLoader(yaml.SafeLoader):
    """PyYAML's safe loader, reading every number with an exponent (``5e-2``, ``1E3``,
    ``2.5e2``) as a float, as YAML 1.2 and map_server's own parser do: PyYAML follows YAML 1.1,
    which reads one without a decimal point or without the exponent's sign as a string. A
    quoted number stays a string."""


_MapLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def worlds_dir() -> Path:
    """The folder of shipped worlds (inside the installed package, or the source tree's)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "_worlds", here.parent / "worlds"):
        if candidate.is_dir():
            return candidate
    return here.parent / "worlds"


@dataclass
class World:
    """A ground-truth world.

    ``occupied`` is bool ``(rows, cols)``, True where the robot cannot be (obstacles and
    unknown pixels), row 0 at the lowest ``y``. ``origin`` is the map-frame ``(x, y)`` of
    the lower-left corner of cell ``(0, 0)`` in metres. ``starts`` are map-frame poses
    ``(x, y, theta)`` in metres and radians.
    """

    name: str
    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float]
    starts: list[tuple[float, float, float]] = field(default_factory=list)
    source: Path | None = None

    @property
    def frame(self) -> GridFrame:
        return GridFrame(self.resolution, self.origin, self.occupied.shape)

    @property
    def free(self) -> np.ndarray:
        return ~self.occupied

    @property
    def size_m(self) -> tuple[float, float]:
        """``(width, height)`` in metres."""
        return (self.occupied.shape[1] * self.resolution, self.occupied.shape[0] * self.resolution)

    @property
    def free_area_m2(self) -> float:
        return float(self.free.sum()) * self.resolution**2

    def clearance_m(self) -> np.ndarray:
        """Distance in metres from each cell centre to the nearest obstacle cell (0 inside one)."""
        return ndimage.distance_transform_edt(self.free) * self.resolution

    def start_pose(self, index: int) -> tuple[float, float, float]:
        """The ``index``-th start, counting from 1 as the paper does."""
        if not self.starts:
            raise WorldError(f"world '{self.name}' has no starts; give --start-pose x,y,theta")
        if not 1 <= index <= len(self.starts):
            n = len(self.starts)
            raise WorldError(
                f"start {index} is out of range: world '{self.name}' has starts 1..{n}"
            )
        return self.starts[index - 1]

    def check_start(self, pose: tuple[float, float, float], robot_radius_m: float) -> None:
        """Raise :class:`WorldError` unless the robot fits at ``pose``."""
        x, y, _ = pose
        rc = self.frame.xy_to_cell(np.array([[x, y]]))[0]
        if not self.frame.contains(rc[None])[0]:
            xmin, ymin, xmax, ymax = self.frame.extent
            raise WorldError(
                f"start ({x:g}, {y:g}) is outside the map "
                f"[{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}] m"
            )
        if self.occupied[rc[0], rc[1]]:
            raise WorldError(f"start ({x:g}, {y:g}) is inside an obstacle")
        clearance = _clearance_at(self.occupied, rc, robot_radius_m / self.resolution + 1)
        if clearance < robot_radius_m / self.resolution:
            raise WorldError(
                f"start ({x:g}, {y:g}) has no room for the robot: nearest obstacle "
                f"{clearance * self.resolution:.2f} m away, robot radius {robot_radius_m:g} m"
            )

    def reachable_free(
        self, start_xy: tuple[float, float], robot_radius_m: float, passage_margin_m: float = 0.0
    ) -> np.ndarray:
        """Free cells the robot can reach from ``start_xy`` or touch with its body.

        The robot's centre moves over cells with clearance of at least its radius (distance
        from the cell centre to the nearest obstacle cell's centre minus half a cell, as
        :func:`explore_slam.navigation.traversable_mask` measures it; outside the map counts
        as obstacle), and passes between places only where the clearance is at least the
        radius plus ``passage_margin_m``: the component of such cells holding the start (or
        nearest to it, where the start itself stands tighter), grown by the radius plus the
        margin (so the free cells up to the walls count) and kept to the start's own free
        space, is the space that coverage is measured on. Free space elsewhere is excluded
        (and counted by :func:`explore_slam.metrics.coverage`).
        """
        dist = ndimage.distance_transform_edt(np.pad(self.free, 1))[1:-1, 1:-1]
        r_cells = robot_radius_m / self.resolution
        m_cells = passage_margin_m / self.resolution
        rc = self.frame.xy_to_cell(np.array([start_xy]))[0]
        plain, _ = ndimage.label(dist - 0.5 >= r_cells - 1e-9, structure=np.ones((3, 3)))
        own = plain[rc[0], rc[1]]
        if own == 0:
            return np.zeros_like(self.occupied)
        mine = plain == own
        body = ndimage.distance_transform_edt(~mine) <= r_cells + 0.5
        tight = mine & (dist - 0.5 >= r_cells + m_cells - 1e-9)
        if m_cells <= 0.0 or not tight.any():
            return body & self.free
        labels, _ = ndimage.label(tight, structure=np.ones((3, 3)))
        _, (ri, ci) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
        centres = labels == labels[ri[rc[0], rc[1]], ci[rc[0], rc[1]]]
        grown = ndimage.distance_transform_edt(~centres) <= r_cells + m_cells + 0.5
        return grown & body & self.free


def _clearance_at(occupied: np.ndarray, rc: np.ndarray, radius_cells: float) -> float:
    """Distance in cells from cell ``rc``'s centre to the nearest obstacle cell's centre minus
    half a cell, or to the map's edge (capped at radius+1)."""
    r = int(math.ceil(radius_cells)) + 1
    r0, c0 = max(0, rc[0] - r), max(0, rc[1] - r)
    r1, c1 = min(occupied.shape[0], rc[0] + r + 1), min(occupied.shape[1], rc[1] + r + 1)
    patch = occupied[r0:r1, c0:c1]
    # Outside the map counts as obstacle.
    pad_top, pad_left = rc[0] - r < 0, rc[1] - r < 0
    pad_bottom, pad_right = rc[0] + r + 1 > occupied.shape[0], rc[1] + r + 1 > occupied.shape[1]
    rr, cc = np.nonzero(patch)
    d = np.hypot(rr + r0 - rc[0], cc + c0 - rc[1]) - 0.5 if rr.size else np.array([np.inf])
    best = float(d.min())
    edges = []
    if pad_top or pad_bottom or pad_left or pad_right:
        edges = [rc[0] + 1, occupied.shape[0] - rc[0], rc[1] + 1, occupied.shape[1] - rc[1]]
    return min([best, *[float(e) - 0.5 for e in edges]])


def read_world_yaml(path: Path) -> World:
    """Load and validate the map_server YAML at ``path`` (and the image it names)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise WorldError(f"cannot read world file {path}: {exc}") from None
    try:
        meta = yaml.load(text, Loader=_MapLoader)  # a SafeLoader: no Python objects
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise WorldError(f"malformed YAML in world file {path}{where}") from None
    if not isinstance(meta, dict):
        raise WorldError(f"world file {path} must hold a mapping of map_server keys")
    return world_from_meta(meta, path)


def _number(meta: dict[str, Any], key: str, path: Path, default: float | None = None) -> float:
    value = meta.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise WorldError(f"world file {path}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def world_from_meta(meta: dict[str, Any], path: Path) -> World:
    """Build a :class:`World` from a parsed map_server YAML dict found at ``path``."""
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise WorldError(f"world file {path}: missing key(s) {', '.join(missing)}")
    unknown = [k for k in meta if k not in _REQUIRED + _OPTIONAL]
    if unknown:
        raise WorldError(f"world file {path}: unknown key(s) {', '.join(map(str, unknown))}")
    resolution = _number(meta, "resolution", path)
    if resolution <= 0:
        raise WorldError(f"world file {path}: resolution must be positive, got {resolution:g}")
    origin = meta["origin"]
    if (
        not isinstance(origin, list | tuple)
        or len(origin) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in origin)
        or not all(math.isfinite(float(v)) for v in origin)
    ):
        raise WorldError(f"world file {path}: origin must be [x, y, yaw], got {origin!r}")
    if abs(float(origin[2])) > 1e-9:
        raise WorldError(f"world file {path}: a rotated origin (yaw {origin[2]}) is not supported")
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise WorldError(f"world file {path}: negate must be 0 or 1, got {negate!r}")
    occ_t = _number(meta, "occupied_thresh", path, 0.65)
    free_t = _number(meta, "free_thresh", path, 0.196)
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise WorldError(
            f"world file {path}: need 0 <= free_thresh <= occupied_thresh <= 1, "
            f"got {free_t:g} and {occ_t:g}"
        )
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise WorldError(f"world file {path}: mode must be trinary, scale or raw, got {mode!r}")
    image_name = meta["image"]
    if not isinstance(image_name, str) or not image_name:
        raise WorldError(f"world file {path}: image must be a file name, got {image_name!r}")
    image_path = (path.parent / image_name).resolve()
    if not image_path.is_file():
        raise WorldError(f"world file {path}: image not found: {image_path}")
    img = _read_image(image_path)
    if img is None or img.size == 0:
        raise WorldError(f"world file {path}: cannot read image {image_path} (not a PGM or PNG?)")
    occupied = _classify(img, bool(negate), occ_t, free_t, mode)
    occupied = np.flipud(occupied).copy()
    if not (~occupied).any():
        raise WorldError(f"world file {path}: the world has no free cell")
    # A map without starts (any map_server map) gets the one a HouseExpo plan gets.
    starts = _parse_starts(meta.get("starts"), path) or [
        default_start(occupied, resolution, (float(origin[0]), float(origin[1])))
    ]
    world = World(
        name=str(meta.get("name") or path.stem),
        occupied=occupied,
        resolution=resolution,
        origin=(float(origin[0]), float(origin[1])),
        starts=starts,
        source=path,
    )
    for i, s in enumerate(starts, 1):
        try:
            world.check_start(s, robot_radius_m=0.0)
        except WorldError as exc:
            raise WorldError(f"world file {path}: start {i}: {exc}") from None
    return world


def default_start(
    occupied: np.ndarray, resolution: float, origin: tuple[float, float]
) -> tuple[float, float, float]:
    """The centre of the free cell farthest from any wall (distance between cell centres) in
    the largest 4-connected free region, heading 0; ties go to the first cell in the order a
    map image reads (top row first, then left to right), as the HouseExpo development set was
    made. Outside the map counts as wall, so a map whose free space reaches its edge is not
    started at that edge.
    """
    labels, n = ndimage.label(~occupied)
    if n == 0:
        raise WorldError("the world has no free cell")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    region = labels == int(sizes.argmax())
    dist = ndimage.distance_transform_edt(np.pad(region, 1))[1:-1, 1:-1] * region
    top_down = np.flipud(dist)
    r_img, c = np.unravel_index(int(np.argmax(top_down)), top_down.shape)
    r = dist.shape[0] - 1 - int(r_img)
    x = origin[0] + (int(c) + 0.5) * resolution
    y = origin[1] + (r + 0.5) * resolution
    return (round(x, 6), round(y, 6), 0.0)


def _read_image(path: Path) -> np.ndarray | None:
    """``cv2.imread`` with OpenCV's own logging silenced: a truncated or corrupt image makes
    OpenCV print its error to stderr from C++, besides returning ``None`` (reported here)."""
    cv_log = getattr(getattr(cv2, "utils", None), "logging", None)
    if cv_log is None:  # pragma: no cover - OpenCV builds without the logging module
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    level = cv_log.getLogLevel()
    cv_log.setLogLevel(cv_log.LOG_LEVEL_SILENT)
    try:
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        cv_log.setLogLevel(level)


def _classify(img: np.ndarray, negate: bool, occ_t: float, free_t: float, mode: str) -> np.ndarray:
    """map_server's pixel rule: occupied where p > occupied_thresh, free where p < free_thresh."""
    alpha = None
    if img.ndim == 3:
        if img.shape[2] == 4:
            alpha = img[:, :, 3]
        img = img[:, :, :3].mean(axis=2)
    img = img.astype(np.float64)
    if img.max(initial=0) > 255:  # 16-bit images
        img = img / 257.0
    if mode == "raw":
        # raw: the pixel value is the occupancy in percent; anything above 100 is unknown.
        p = np.where(img <= 100, img / 100.0, 0.5)
    else:
        p = img / 255.0 if negate else (255.0 - img) / 255.0
    free = p < free_t
    if alpha is not None and mode == "scale":
        free &= alpha > 0
    return ~free


def _parse_starts(value: Any, path: Path) -> list[tuple[float, float, float]]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise WorldError(f"world file {path}: starts must be a list of [x, y, theta]")
    out = []
    for i, s in enumerate(value, 1):
        if (
            not isinstance(s, list | tuple)
            or len(s) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in s)
            or not all(math.isfinite(float(v)) for v in s)
        ):
            raise WorldError(f"world file {path}: start {i} must be [x, y, theta], got {s!r}")
        out.append((float(s[0]), float(s[1]), float(s[2])))
    return out


def map_server_meta(image: str, resolution: float, origin: tuple[float, float]) -> dict[str, Any]:
    """The map_server YAML keys of a trinary image (0 occupied, 254 free, 205 unknown)."""
    return {
        "image": image,
        "resolution": float(resolution),
        "origin": [float(origin[0]), float(origin[1]), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "mode": "trinary",
    }


def save_world(world: World, yaml_path: str | Path, description: str | None = None) -> Path:
    """Write ``world`` as a map_server YAML + PGM pair (0 occupied, 254 free), starts included."""
    yaml_path = Path(yaml_path)
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    pgm = yaml_path.with_suffix(".pgm")
    img = np.where(np.flipud(world.occupied), 0, 254).astype(np.uint8)
    if not cv2.imwrite(str(pgm), img):
        raise WorldError(f"cannot write {pgm}")
    meta = map_server_meta(pgm.name, world.resolution, world.origin)
    if description:
        meta["description"] = description
    if world.starts:
        meta["starts"] = [[round(float(v), 4) for v in s] for s in world.starts]
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
    return yaml_path
