"""Floor plans of the HouseExpo dataset as ground-truth worlds.

HouseExpo (Li et al., "HouseExpo: A Large-scale 2D Indoor Layout Dataset for Learning-based
Algorithms on Mobile Robots", IROS 2020) stores each plan as JSON: ``id`` (string),
``room_num`` (int), ``bbox`` (``min`` and ``max`` ``(x, y)`` in metres), ``verts`` (the
``(x, y)`` vertices in metres of one closed contour of the free space; interior walls appear
as slits in it, door gaps where a slit stops short) and ``room_category`` (room boxes, not
walls). Only ``verts`` shapes the world.

:func:`rasterise_contour` draws the contour filled at :data:`SUPERSAMPLE` sub-pixels per cell
side and keeps a cell free only where its whole block of sub-pixels lies inside, so a slit
of any width becomes a wall at least one cell thick, and everything outside the contour is
wall, with a border of :data:`BORDER_M` around the plan. The world keeps the plan's own
metres as its map frame (the origin is moved to the grid, not the plan). Its one start is
:func:`default_start`. The development set in ``tests/data/houseexpo`` was made the same way
at 0.1 m from the dataset's 1 cm images.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from explore_slam.errors import WorldError
from explore_slam.ground_truth import World, default_start

#: Prefix of a HouseExpo world spec: ``houseexpo:FILE.json`` or ``houseexpo:FILE.json:res=0.05``.
PREFIX = "houseexpo:"
#: Default cell side in metres (the development set's).
DEFAULT_RESOLUTION = 0.1
#: Sub-pixels per cell side when drawing the contour (1 cm at 0.1 m cells, the dataset's own
#: image resolution).
SUPERSAMPLE = 10
#: Wall border in metres around the plan's extent (at least two cells), so the outer wall is
#: as thick as a procedural world's.
BORDER_M = 0.2
#: Least contour area in square metres; below it the plan has no room for anything.
_MIN_AREA_M2 = 1e-6
#: Options of a spec and their types.
_PARAMS: dict[str, type] = {"res": float}


def is_houseexpo_spec(spec: str | Path) -> bool:
    """Whether ``spec`` names a HouseExpo plan (``houseexpo:...``)."""
    return isinstance(spec, str) and spec.strip().lower().startswith(PREFIX)


def parse_spec(spec: str) -> tuple[Path, dict[str, float]]:
    """``houseexpo:FILE.json[:key=value ...]`` -> ``(FILE, {key: value})``.

    Options are ``key=value`` tokens after the file name, in the style of the procedural
    specs; the only key is ``res`` (cell side in metres). Raises :class:`WorldError`.
    """
    body = spec.strip()[len(PREFIX) :]
    tokens = body.split(":")
    options: dict[str, float] = {}
    while len(tokens) > 1 and re.fullmatch(r"\s*\w+\s*=.*", tokens[-1]):
        key, value = (s.strip() for s in tokens.pop().split("=", 1))
        if key not in _PARAMS:
            raise WorldError(
                f"bad HouseExpo world spec '{spec}': unknown key '{key}' "
                f"(takes {', '.join(_PARAMS)})"
            )
        try:
            options[key] = _PARAMS[key](value)
        except ValueError:
            raise WorldError(
                f"bad HouseExpo world spec '{spec}': {key} must be a number, got '{value}'"
            ) from None
    file = ":".join(tokens).strip()
    if not file:
        raise WorldError(f"bad HouseExpo world spec '{spec}': give houseexpo:FILE.json")
    return Path(file), options


def houseexpo_world(spec: str) -> World:
    """The world of a spec ``houseexpo:FILE.json`` (``:res=0.05`` for other cells)."""
    path, options = parse_spec(spec)
    return load_houseexpo(path, resolution=options.get("res", DEFAULT_RESOLUTION))


def load_houseexpo(path: str | Path, resolution: float = DEFAULT_RESOLUTION) -> World:
    """Load the HouseExpo plan at ``path`` with cells of ``resolution`` metres.

    Raises :class:`WorldError` (one line) on a missing or unreadable file, malformed JSON, a
    missing or short ``verts`` list, a contour without area or one too thin for any cell.
    """
    path = Path(path)
    if not (
        isinstance(resolution, int | float)
        and math.isfinite(resolution)
        and 0.0 < resolution <= 1.0
    ):
        raise WorldError(f"HouseExpo plan {path}: res must be in (0, 1] m, got {resolution!r}")
    if not path.is_file():
        raise WorldError(f"HouseExpo plan not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise WorldError(f"cannot read HouseExpo plan {path}: {exc}") from None
    try:
        plan = json.loads(text)
    except json.JSONDecodeError as exc:
        raise WorldError(f"malformed JSON in HouseExpo plan {path} (line {exc.lineno})") from None
    if not isinstance(plan, dict):
        raise WorldError(f"HouseExpo plan {path} must hold a JSON object with 'verts'")
    verts = _verts(plan, path)
    occupied, origin = rasterise_contour(verts, float(resolution))
    if occupied.all():
        raise WorldError(
            f"HouseExpo plan {path}: no cell of {resolution:g} m lies wholly inside the contour"
        )
    return World(
        name=path.stem,
        occupied=occupied,
        resolution=float(resolution),
        origin=origin,
        starts=[default_start(occupied, float(resolution), origin)],
        source=path,
    )


def _verts(plan: dict[str, Any], path: Path) -> np.ndarray:
    """The contour ``(N, 2)`` in metres, checked: at least 3 finite ``(x, y)`` and an area."""
    verts = plan.get("verts")
    if verts is None:
        raise WorldError(f"HouseExpo plan {path}: missing 'verts'")
    ok = isinstance(verts, list) and all(
        isinstance(v, list | tuple)
        and len(v) == 2
        and all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)
        for v in verts
    )
    if not ok:
        raise WorldError(f"HouseExpo plan {path}: 'verts' must be a list of [x, y] in metres")
    a = np.asarray(verts, dtype=float).reshape(-1, 2)
    if not np.isfinite(a).all():
        raise WorldError(f"HouseExpo plan {path}: 'verts' holds a value that is not finite")
    if len(a) < 3:
        raise WorldError(f"HouseExpo plan {path}: 'verts' needs at least 3 vertices, got {len(a)}")
    x, y = a[:, 0], a[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    if area < _MIN_AREA_M2:
        raise WorldError(f"HouseExpo plan {path}: the contour encloses no area")
    return a


def rasterise_contour(
    verts: np.ndarray,
    resolution: float,
    supersample: int = SUPERSAMPLE,
    border_m: float = BORDER_M,
) -> tuple[np.ndarray, tuple[float, float]]:
    """Occupancy of the closed contour ``verts`` ``(N, 2)`` (metres), and its origin.

    Returns ``occupied`` bool ``(rows, cols)`` (row 0 at the lowest ``y``, True outside the
    contour) and the map-frame ``(x, y)`` of cell ``(0, 0)``'s lower-left corner: a multiple
    of ``resolution`` (so a wall on a round coordinate falls on a cell edge), at least
    ``border_m`` (and two cells) below and left of the contour. The contour is filled on a
    grid ``supersample`` times finer, vertices rounded to its sub-pixels (sub-pixel ``j``
    spans ``[j, j + 1)`` sub-pixel widths from the origin and is filled when the contour
    covers its lower-left corner, edges included); a cell is free only where all of its
    ``supersample**2`` sub-pixels are filled. ``supersample`` must be at least 2: at 1 the
    filled edge would be a whole cell outside the contour (``ValueError`` otherwise).
    """
    k = int(supersample)
    if k < 2:
        raise ValueError(f"supersample must be at least 2, got {supersample}")
    border = max(2, math.ceil(border_m / resolution - 1e-9))
    lo = np.floor(verts.min(axis=0) / resolution + 1e-9) - border
    origin = (float(lo[0] * resolution), float(lo[1] * resolution))
    top = np.floor((verts.max(axis=0) - lo * resolution) / resolution + 1e-9)
    cols, rows = int(top[0]) + 1 + border, int(top[1]) + 1 + border
    pts = np.rint((verts - lo * resolution) * (k / resolution)).astype(np.int32)
    fine = np.zeros((rows * k, cols * k), dtype=np.uint8)
    cv2.fillPoly(fine, [pts.reshape(-1, 1, 2)], 1)
    free = np.asarray(fine.reshape(rows, k, cols, k).all(axis=(1, 3)))
    return ~free, origin
