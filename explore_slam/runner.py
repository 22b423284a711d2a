"""What the many-runs verbs share: a worker's once-per-process warm-up and the way worker
processes are started.

``sweep.py``, ``bench.py`` and ``soak.py`` (and ``explore-slam run``) import from here and
never from each other. This module prints nothing and writes no files.
"""

from __future__ import annotations

import logging
import time
from typing import Any

log = logging.getLogger(__name__)

#: Modules a forkserver imports before it forks any worker (gtsam, numba and cv2 with them).
_PRELOAD = ("explore_slam.experiment", "explore_slam.runner")

_warm = False


def warm_up() -> float:
    """Run both planners for a few steps on ``tiny`` once per process; returns seconds spent.

    The first call of each numba kernel in a process loads (or compiles) it, which would
    otherwise land inside the first decision step of the first run (up to seconds) and
    inflate its max decision time. Later calls return 0 at once. Never raises.
    """
    global _warm
    if _warm:
        return 0.0
    _warm = True
    t0 = time.perf_counter()
    try:
        from explore_slam.config import build_config
        from explore_slam.experiment import run

        for planner in ("dfs", "sf"):
            cfg = build_config(
                None, ["explorer.max_steps=3"], world="tiny", planner=planner, start=1
            )
            run(cfg)
    except Exception:  # a warm-up is an optimisation only
        log.warning("warm-up failed", exc_info=True)
    return time.perf_counter() - t0


def mp_context(*preload: str) -> Any:
    """A ``multiprocessing`` context for worker pools: ``forkserver`` with the experiment
    modules (and the caller's ``preload`` modules, e.g. the one holding the worker function)
    imported before any fork, so workers start with gtsam, numba and cv2 loaded and no
    process with threads (a progress bar's, a Jupyter kernel's) is ever forked; ``spawn``
    where there is no forkserver.

    The forkserver is one per process: the preload list of the first pool that starts it
    is the one it keeps.
    """
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([*_PRELOAD, *(m for m in preload if m not in _PRELOAD)])
        return ctx
    return multiprocessing.get_context("spawn")
