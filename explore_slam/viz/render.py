"""Static pictures of worlds and maps (OpenCV drawing; no plotting library needed)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from explore_slam.errors import ExploreSlamError
from explore_slam.world import World


def world_image(world: World, scale: int = 2) -> np.ndarray:
    """BGR image of ``world`` (top row = highest y) with its starts drawn and numbered."""
    gray = np.where(np.flipud(world.occupied), 40, 245).astype(np.uint8)
    img = cv2.resize(
        cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR),
        None,
        fx=scale,
        fy=scale,
        interpolation=cv2.INTER_NEAREST,
    )
    rows = world.occupied.shape[0]
    for i, (x, y, th) in enumerate(world.starts, 1):
        col = (x - world.origin[0]) / world.resolution
        row = rows - (y - world.origin[1]) / world.resolution
        c = (int(col * scale), int(row * scale))
        r = max(3, int(0.25 / world.resolution * scale))
        cv2.circle(img, c, r, (200, 80, 0), -1)
        tip = (int(c[0] + 2 * r * math.cos(th)), int(c[1] - 2 * r * math.sin(th)))
        cv2.line(img, c, tip, (200, 80, 0), max(1, scale // 2))
        cv2.putText(
            img, str(i), (c[0] + r, c[1] - r), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 200), 1
        )
    return img


def render_world_png(world: World, path: str | Path, scale: int = 2) -> Path:
    """Write :func:`world_image` to a PNG file."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ExploreSlamError(f"--png expects a .png file name, got '{path}'")
    if not path.parent.exists():
        raise ExploreSlamError(f"folder does not exist: {path.parent}")
    if not cv2.imwrite(str(path), world_image(world, scale)):
        raise ExploreSlamError(f"cannot write {path}")
    return path
