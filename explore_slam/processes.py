"""Worker processes shared by the verbs that run many experiments (sweep, bench).

A module of its own so that :mod:`explore_slam.sweep` and :mod:`explore_slam.bench` both use
it without importing each other.
"""

from __future__ import annotations

import multiprocessing
from typing import Any


def mp_context() -> Any:
    """``forkserver`` with the experiment modules preloaded (workers start with gtsam, numba
    and cv2 imported, and no fork of a process that has threads, such as a progress bar's
    or a Jupyter kernel's); ``spawn`` where there is no forkserver."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["explore_slam.experiment", "explore_slam.sweep"])
        return ctx
    return multiprocessing.get_context("spawn")
