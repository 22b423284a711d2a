"""Ground-truth worlds by name: :func:`load_world` is the one entry point.

A world is given as a shipped world's name (``worlds/``), a path to a map_server YAML, a
procedural spec (``rooms:seed=3:w=20:h=15``, ``campus:x16``; see
:mod:`explore_slam.worldgen`) or a HouseExpo plan (``houseexpo:FILE.json``, optionally
``:res=0.05``; see :mod:`explore_slam.houseexpo`). Where a verb takes several worlds,
:func:`expand_worlds` turns a folder into every world YAML in it.

This module is the top of the world layer: it dispatches to the sources of worlds, which
build on :mod:`explore_slam.ground_truth` (the :class:`World` type and map_server files,
re-exported here).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from explore_slam.errors import WorldError
from explore_slam.ground_truth import (
    World,
    map_server_meta,
    read_world_yaml,
    save_world,
    world_from_meta,
    worlds_dir,
)
from explore_slam.houseexpo import houseexpo_world, is_houseexpo_spec
from explore_slam.worldgen import PROCEDURAL, procedural_world

__all__ = [
    "World",
    "expand_worlds",
    "load_world",
    "map_server_meta",
    "resolve_world_path",
    "save_world",
    "shipped_worlds",
    "world_from_meta",
    "worlds_dir",
]

#: File name endings of world YAMLs.
_YAML_SUFFIXES = (".yaml", ".yml")


def shipped_worlds() -> list[str]:
    """Names of the shipped worlds, sorted."""
    d = worlds_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def resolve_world_path(world: str | Path) -> Path:
    """A shipped world's name, or a path to a YAML file, to the YAML path."""
    p = Path(world)
    if p.suffix.lower() in _YAML_SUFFIXES or p.exists():
        if not p.is_file():
            raise WorldError(f"world file not found: {p}")
        return p
    candidate = worlds_dir() / f"{world}.yaml"
    if candidate.is_file():
        return candidate
    names = ", ".join(shipped_worlds()) or "(none shipped)"
    raise WorldError(f"unknown world '{world}': give a YAML path or one of {names}")


def _is_procedural(world: str | Path) -> bool:
    """A procedural spec (``rooms:seed=3``, or a bare kind such as ``random``) that is not a
    file or a shipped world's name."""
    if not isinstance(world, str) or Path(world).exists():
        return False
    if Path(world).suffix.lower() in _YAML_SUFFIXES:
        return False
    head = world.split(":", 1)[0].strip().lower()
    if ":" in world:
        return True
    return head in PROCEDURAL and not (worlds_dir() / f"{world}.yaml").is_file()


def load_world(world: str | Path) -> World:
    """Load and validate a world by shipped name, YAML path, procedural spec or HouseExpo plan.

    A procedural spec names a generator of :mod:`explore_slam.worldgen` and its parameters,
    e.g. ``rooms:seed=3:w=20:h=15`` or ``campus:x16`` (so a sweep's run folder over
    procedural worlds can be replayed with ``explore-slam run --config``); a shipped world
    of the same name (``hall``) wins over a bare kind. ``houseexpo:FILE.json`` loads a plan
    of the HouseExpo dataset (:func:`explore_slam.houseexpo.houseexpo_world`).
    """
    if is_houseexpo_spec(world):
        return houseexpo_world(str(world))
    if _is_procedural(world):
        return procedural_world(str(world))
    return read_world_yaml(resolve_world_path(world))


def expand_worlds(names: Sequence[str]) -> list[str]:
    """World names with each folder replaced by the world YAMLs in it, sorted by file name;
    everything else (names, paths, specs) kept as given, order kept, duplicates dropped.

    Raises :class:`WorldError` for a folder that holds no world YAML.
    """
    out: list[str] = []
    for name in names:
        p = Path(name)
        if is_houseexpo_spec(name) or not p.is_dir():
            items = [name]
        else:
            files = sorted(
                (f for f in p.iterdir() if f.is_file() and f.suffix.lower() in _YAML_SUFFIXES),
                key=lambda f: f.name,
            )
            if not files:
                raise WorldError(f"world folder {p} holds no world YAML (*.yaml)")
            items = [str(f) for f in files]
        out.extend(i for i in items if i not in out)
    return out
