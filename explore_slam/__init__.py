"""explore_slam: local map-based exploration for mobile robots (Ryu & Chung), with SLAM.

``explore_slam.run(config) -> RunResult`` runs one exploration (see :mod:`explore_slam.experiment`);
``explore_slam.build_config(...)`` makes its config. They are imported on first use, so that
importing the package (and ``explore-slam --help``) stays instant.
"""

from __future__ import annotations

import logging
from typing import Any

__version__ = "0.1.0"
__all__ = ["RunResult", "build_config", "run", "sweep", "write_run_folder"]

logging.getLogger(__name__).addHandler(logging.NullHandler())

_LAZY = {
    "run": ("explore_slam.experiment", "run"),
    "RunResult": ("explore_slam.experiment", "RunResult"),
    "write_run_folder": ("explore_slam.experiment", "write_run_folder"),
    "build_config": ("explore_slam.config", "build_config"),
    "sweep": ("explore_slam.sweep", "sweep"),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'explore_slam' has no attribute {name!r}")
