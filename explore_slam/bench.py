"""Benchmarks: medians of the hot kernels on fixed synthetic inputs, and the scaling
benchmark (DFS and SF on the ``campus`` family at x1, x4, x16, x64 area).

Only timings; printing and writing ``bench.json`` are the command line's job. Each kernel
entry gives its median in milliseconds and the target it is held to. The scaling benchmark
tests the paper's claim (sec. 5.2, Figs. 11-12) that DFS decision time stays flat as the
world grows while SF's grows with the map.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from explore_slam.config import FrontierConfig, GridConfig, SensorConfig, check_planner
from explore_slam.errors import ConfigError
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.runner import mp_context, slam_inputs, warm_up

log = logging.getLogger(__name__)


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (numba compilation, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _bench_world(size: int = 400, resolution: float = 0.1, seed: int = 0) -> np.ndarray:
    """A 400x400 box with walls and random pillars (bool, True = obstacle)."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((size, size), dtype=bool)
    occ[:3, :] = occ[-3:, :] = occ[:, :3] = occ[:, -3:] = True
    occ[size // 2 - 1 : size // 2 + 1, : size // 3] = True
    for _ in range(40):
        r, c = rng.integers(10, size - 10, 2)
        occ[r : r + 4, c : c + 4] = True
    occ[size // 2 - 8 : size // 2 + 8, size // 2 - 8 : size // 2 + 8] = False
    return occ


def kernel_medians(repeats: int = 200) -> dict[str, tuple[float, float]]:
    """``{kernel: (median ms, target ms)}`` for the per-step kernels on 400x400 grids, and
    the SLAM front end's registrations on :func:`slam_inputs`."""
    from explore_slam.config import SlamConfig
    from explore_slam.frontier import detect_frontiers
    from explore_slam.sim.lidar import Lidar, cast_rays
    from explore_slam.slam.icp import register
    from explore_slam.slam.scan_match import match_scan
    from explore_slam.world import World

    res = 0.1
    occ = _bench_world(400, res)
    world = World("bench", occ, res, (0.0, 0.0))
    sensor = SensorConfig()
    lidar = Lidar(sensor)
    pose = gtsam.Pose2(20.05, 20.05, 0.3)
    angles_world = lidar.angles + pose.theta()
    out: dict[str, tuple[float, float]] = {}
    out["ray cast, 360 beams"] = (
        _median_ms(
            lambda: cast_rays(
                occ, world.frame, pose.x(), pose.y(), angles_world, sensor.max_range_m
            ),
            repeats,
        ),
        1.0,
    )
    scan = lidar.scan(world, pose, None)
    frame = GridFrame.around((20.0, 20.0), 20.0, res)
    grid = OccupancyGrid.empty(GridFrame(res, frame.origin, (400, 400)), GridConfig())
    out["scan integration, 400x400"] = (
        _median_ms(lambda: grid.integrate_scan(pose, scan.angles, scan.ranges, scan.hits), repeats),
        1.0,
    )
    out["entropy image, 400x400"] = (_median_ms(grid.entropy, repeats), 1.0)
    local = OccupancyGrid.empty(grid.frame, GridConfig())
    local.integrate_scan(pose, scan.angles, scan.ranges, scan.hits)
    merged = local.copy()
    merged.integrate_scan(gtsam.Pose2(21.0, 20.0, 0.0), scan.angles, scan.ranges, scan.hits)
    fcfg = FrontierConfig()
    out["frontier detection + segmentation, 400x400"] = (
        _median_ms(
            lambda: detect_frontiers(local, (pose.x(), pose.y()), fcfg, merged=merged), repeats
        ),
        2.0,
    )
    slam = slam_inputs()
    scfg = SlamConfig()
    # The reference as raw endpoints, as a laser-odometry step registers them (its search
    # index and normals built in the call).
    out["ICP registration, 360 beams"] = (
        _median_ms(
            lambda: register(
                slam.points,
                slam.reference,
                slam.guess,
                scfg.icp_max_distance_m,
                sensor.range_sigma_m,
            ),
            repeats,
        ),
        1.0,
    )
    out["correlative match, 360 beams"] = (
        _median_ms(
            lambda: match_scan(slam.points, slam.grid, slam.guess, *slam.window, scfg), repeats
        ),
        2.0,
    )
    return out


# ------------------------------------------------------------- scaling benchmark
#: Campus scales of the scaling benchmark (area x1, x4, x16, x64; see ``worldgen.campus``).
SCALING_SIZES = (1, 4, 16, 64)
#: Step budget per unit of campus area (it grows with the area).
STEPS_PER_SCALE = 400
#: Travel budget per unit of campus area, metres.
TRAVEL_M_PER_SCALE = 5000.0
#: A worker reports its progress every this many decision steps.
_PROGRESS_EVERY = 5
#: A case is run again until its runs add up to this many seconds (the default of
#: ``bench --case-s``), so that a small world's median rests on more than one short run, and
#: a x16 case (20 to 45 s a run) has two to four runs, on both sides of the x64 cases: one
#: slow stretch of a shared machine then moves neither its medians nor a ratio between the
#: planners at that size.
MIN_CASE_S = 60.0
#: At most this many runs of one case.
MAX_CASE_RUNS = 9


@dataclass(frozen=True)
class ScalingCase:
    """One run of the scaling benchmark: campus ``scale``, ``planner``, run ``seed``."""

    scale: int
    planner: str
    seed: int = 0
    overrides: tuple[str, ...] = ()
    """``--set`` items applied after the scaled budgets."""
    min_time_s: float = 0.0
    """The case is run again (the same seed: the same steps) until its runs add up to this
    many seconds, at most :data:`MAX_CASE_RUNS` times; 0: once."""


class _QueueObserver:
    """Puts ``(scale, planner, step, n_nodes)`` on a queue every few steps (worker -> CLI)."""

    def __init__(self, case: ScalingCase, queue: Any):
        self.case, self.queue = case, queue

    def on_start(self, strategy: Any) -> None: ...

    def on_step(self, step: Any, strategy: Any) -> None:
        if step.step % _PROGRESS_EVERY == 0:
            self.queue.put((self.case.scale, self.case.planner, step.step + 1, strategy.n_nodes))

    def on_move(self, step: Any, strategy: Any) -> None: ...

    def on_finish(self, outcome: Any, strategy: Any) -> None: ...


def scaling_config(case: ScalingCase) -> Any:
    """The run config of a case: noise on, start 1, budgets scaled with the campus area."""
    from explore_slam.config import build_config

    budgets = [
        f"explorer.max_steps={STEPS_PER_SCALE * case.scale}",
        f"explorer.max_travel_m={TRAVEL_M_PER_SCALE * case.scale}",
    ]
    return build_config(
        None,
        [*budgets, *case.overrides],
        world=f"campus:x{case.scale}",
        start=1,
        planner=case.planner,
        seed=case.seed,
        noise="default",
    )


def case_runs(
    case: ScalingCase,
    queue: Any = None,
    until_s: float = 0.0,
    n_steps: int | None = None,
    max_runs: int = MAX_CASE_RUNS,
) -> dict[str, Any]:
    """One share of a case's runs, in this (worker) process: run it, and again (the same
    seed: the same steps) until the runs add up to ``until_s`` seconds, at most ``max_runs``
    of them.

    ``n_steps``: the steps of the case's runs in an earlier share, which these must take too
    (None for the first share, whose first run reports progress on ``queue``). Returns
    ``world`` (its name), ``cells`` (its rows x cols), ``first`` (the first run's result
    dict), ``wall_time_s`` (of that run), ``runs`` (each run's step times,
    :func:`_step_times`), ``spent_s``, ``diverged`` (a run took other steps: it is dropped
    and the case runs no more), ``peak_rss_mb`` (this process's peak resident memory after
    the runs) and ``peak_rss_before_run_mb``.
    """
    from explore_slam.experiment import run
    from explore_slam.worldgen import campus

    warm_up()
    cfg = scaling_config(case)
    world = campus(case.scale, 0)
    rss_before = _peak_rss_mb()
    observers = [_QueueObserver(case, queue)] if queue is not None and n_steps is None else []
    runs: list[dict[str, list[float]]] = []
    first: dict[str, Any] | None = None
    wall = spent = 0.0
    diverged = False
    while not runs or (spent < until_s and len(runs) < max_runs):
        t0 = time.perf_counter()
        res = run(cfg, observers=observers if not runs else [], world=world)  # type: ignore[arg-type]
        dt = time.perf_counter() - t0
        if first is None:
            first, wall = res.result, dt
            n_steps = res.result["n_steps"] if n_steps is None else n_steps
        spent += dt
        if res.result["n_steps"] != n_steps:  # not the same steps: not comparable
            log.warning("campus x%d %s: a rerun took other steps", case.scale, case.planner)
            diverged = True
            break
        runs.append(_step_times(res.outcome))
    return {
        "world": world.name,
        "cells": list(world.occupied.shape),
        "first": first,
        "wall_time_s": wall,
        "runs": runs,
        "spent_s": spent,
        "diverged": diverged,
        "peak_rss_mb": _peak_rss_mb(),
        "peak_rss_before_run_mb": rss_before,
    }


def scaling_record(case: ScalingCase, shares: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The ``bench.json`` record of a case from its shares of runs (:func:`case_runs`, the
    first share first).

    Keys: ``scale``, ``planner``, ``seed``, ``world``, ``status``, ``reason``, ``n_steps``,
    ``n_nodes``, ``coverage`` (of the first run), ``cells`` (world rows x cols),
    ``decision_time_s`` (min/max/mean/median/p95) and its parts ``slam_time_s``,
    ``map_time_s``, ``planning_time_s``, ``odometry_time_s`` (laser odometry while driving,
    per leg; no part of the decision), ``quarter_ratio``, ``wall_time_s`` (of the first
    run), ``case_runs``, ``peak_rss_mb`` (the largest of the shares' processes' peak resident
    memory; ``peak_rss_before_run_mb`` before the first run), ``decision_times_s``. Each
    step's time, in total and per part, is its median over every run of every share.
    """
    from explore_slam.metrics import quarter_ratio, time_stats
    from explore_slam.strategies.base import PARTS

    res = shares[0]["first"]
    per_run = [r for sh in shares for r in sh["runs"]]
    # (runs, steps) per part: the median over the runs, step by step.
    medians = {k: np.median([r[k] for r in per_run], axis=0) for k in per_run[0]}
    times = [float(t) for t in medians["decision"]]
    peaks = [sh["peak_rss_mb"] for sh in shares if sh["peak_rss_mb"] is not None]
    return {
        "scale": case.scale,
        "planner": case.planner,
        "seed": case.seed,
        "world": shares[0]["world"],
        "cells": shares[0]["cells"],
        "status": res["status"],
        "reason": res["reason"],
        "n_steps": res["n_steps"],
        "n_nodes": res["n_nodes"],
        "coverage": res["coverage"],
        "decision_time_s": time_stats(times),
        **{f"{p}_time_s": time_stats([float(t) for t in medians[p]]) for p in PARTS},
        "odometry_time_s": time_stats([float(t) for t in medians["odometry"]]),
        "quarter_ratio": quarter_ratio(times),
        "wall_time_s": shares[0]["wall_time_s"],
        "case_runs": len(per_run),
        "peak_rss_mb": max(peaks) if peaks else None,
        "peak_rss_before_run_mb": shares[0]["peak_rss_before_run_mb"],
        "decision_times_s": times,
    }


def run_scaling_case(case: ScalingCase, queue: Any = None) -> dict[str, Any]:
    """Run one case in this process, again until its runs add up to ``case.min_time_s``
    seconds (at most :data:`MAX_CASE_RUNS`), and return its record for ``bench.json``
    (:func:`scaling_record`). A run repeats its steps exactly (one seed), so each step's
    time is its median over the runs, and a short run's figures rest on more than one pass
    through a shared machine's load."""
    return scaling_record(case, [case_runs(case, queue, case.min_time_s)])


def _step_times(outcome: Any) -> dict[str, list[float]]:
    """A run's decision time per step, in total (``decision``) and per part, and the laser
    odometry of the leg that followed it (``odometry``), seconds."""
    from explore_slam.strategies.base import PARTS

    return {
        "decision": list(outcome.decision_times_s),
        **{p: outcome.part_times_s(p) for p in PARTS},
        "odometry": list(outcome.odometry_times_s),
    }


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, MB (None where not measurable).

    Each scaling case runs in a fresh worker process, so after a run this is that run's
    peak (the interpreter, gtsam, numba kernels and the run itself)."""
    try:
        import resource
    except ImportError:  # not on this platform
        return None
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(peak) / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0)


def add_median_ratios(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set ``median_ratio`` = median decision time over the same planner's at x1 (None
    without an x1 record). Returns the records, sorted by planner order then scale."""
    base = {r["planner"]: r["decision_time_s"]["median"] for r in records if r["scale"] == 1}
    for r in records:
        b = base.get(r["planner"])
        r["median_ratio"] = r["decision_time_s"]["median"] / b if b else None
    return sorted(records, key=lambda r: (r["planner"], r["scale"]))


def scaling_benchmark(
    sizes: Sequence[int] = SCALING_SIZES,
    planners: Sequence[str] = ("dfs", "sf"),
    seed: int = 0,
    jobs: int = 1,
    overrides: Sequence[str] = (),
    on_progress: Callable[[str, Any], None] | None = None,
    min_case_s: float = MIN_CASE_S,
) -> list[dict[str, Any]]:
    """Run every (size, planner) on ``campus:x<size>`` and return the records of
    :func:`scaling_record` with ``median_ratio`` (see :func:`add_median_ratios`).

    Each case runs again until its runs add up to ``min_case_s`` seconds (at most
    :data:`MAX_CASE_RUNS` runs), in two shares, each in a fresh worker process: the first
    (up to half the time and half the runs) in a first pass over every case, the rest in a
    second pass once every case has had its first. One at a time (``jobs`` 1, the default: a
    run beside another is timed under its load) the first pass goes smallest first, so a small
    case's runs lie on both sides of the large cases' and a ratio between sizes does not rest
    on one stretch of a shared machine's load; with more ``jobs`` it goes largest first, so
    the longest run starts at once.

    ``on_progress(kind, payload)`` gets ``("step", (scale, planner, step, n_nodes))`` every
    few steps of a case's first run, ``("share", (scale, planner, runs))`` when a first share
    ends and more runs follow in the second pass, and ``("done", record)`` when a case is
    complete; it is called in this process.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from explore_slam.worldgen import CAMPUS_SCALES

    for s in sizes:
        if s not in CAMPUS_SCALES:
            raise ConfigError(
                f"campus size must be one of {', '.join(map(str, CAMPUS_SCALES))}, got {s}"
            )
    for p in planners:
        check_planner(p)
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    if not min_case_s >= 0.0:
        raise ConfigError(f"--case-s must be at least 0, got {min_case_s}")
    cases = [
        ScalingCase(s, p, seed, tuple(overrides), float(min_case_s))
        for s in sorted(set(sizes), reverse=jobs > 1)
        for p in dict.fromkeys(planners)
    ]
    scaling_config(cases[0])  # a bad --set fails here, before any process starts
    notify = on_progress or (lambda kind, payload: None)
    shares: dict[ScalingCase, list[dict[str, Any]]] = {c: [] for c in cases}
    records: dict[ScalingCase, dict[str, Any]] = {}
    first_runs = (MAX_CASE_RUNS + 1) // 2
    ctx = mp_context("explore_slam.bench")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        # One fresh worker per share, so each share's peak memory is its own.
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1) as pool:

            def drain(pending: dict[Any, ScalingCase]) -> None:
                while pending:
                    done, _ = wait(set(pending), timeout=0.5, return_when=FIRST_COMPLETED)
                    while not queue.empty():
                        notify("step", queue.get())
                    for f in done:
                        case = pending.pop(f)
                        shares[case].append(f.result())
                        if _more_runs(case, shares[case]):
                            runs = sum(len(sh["runs"]) for sh in shares[case])
                            notify("share", (case.scale, case.planner, runs))
                        else:
                            records[case] = scaling_record(case, shares[case])
                            notify("done", records[case])

            drain(
                {
                    pool.submit(case_runs, c, queue, c.min_time_s / 2, None, first_runs): c
                    for c in cases
                }
            )
            second = {}
            for c in cases:
                if _more_runs(c, shares[c]):
                    sh = shares[c][0]
                    n_steps = sh["first"]["n_steps"]
                    rest = (c.min_time_s - sh["spent_s"], n_steps, MAX_CASE_RUNS - len(sh["runs"]))
                    second[pool.submit(case_runs, c, None, *rest)] = c
            drain(second)
    return add_median_ratios([records[c] for c in cases])


def _more_runs(case: ScalingCase, shares: list[dict[str, Any]]) -> bool:
    """Whether a case that has had only its first share still needs runs (its runs add up to
    less than ``case.min_time_s``, fewer than :data:`MAX_CASE_RUNS`, none took other steps)."""
    if len(shares) != 1:
        return False
    sh = shares[0]
    return (
        not sh["diverged"] and sh["spent_s"] < case.min_time_s and len(sh["runs"]) < MAX_CASE_RUNS
    )


def logging_overhead(
    world: str = "corridor", start: int = 1, planner: str = "dfs", repeats: int = 3
) -> dict[str, Any]:
    """Wall time of one run without and with Rerun logging to a temporary ``.rrd`` (the
    ``--save`` of ``explore-slam run``; the issue allows logging to add at most 30%).

    The same config (default noise and seed) runs ``repeats`` times each way, alternating
    plain and logged after one untimed warm-up of each (imports, numba caches), so load on a
    shared machine falls on both alike. A logged time spans the observer's creation to its
    ``close`` (the recording flushed to disk); the world is loaded once, outside both.

    Returns ``plain_s`` and ``logged_s`` (medians, wall seconds), ``ratio`` (their
    quotient), ``pair_ratios`` (logged / plain of each alternating pair), ``rrd_bytes``
    (size of the last recording), ``n_steps``, ``repeats`` and the raw ``plain_times_s`` and
    ``logged_times_s``. Raises :class:`ConfigError` for ``repeats < 1``.
    """
    import tempfile
    from pathlib import Path

    from explore_slam.config import RunConfig
    from explore_slam.experiment import run
    from explore_slam.viz.rerun import RerunObserver
    from explore_slam.world import load_world

    if repeats < 1:
        raise ConfigError(f"repeats must be at least 1, got {repeats}")
    cfg = RunConfig(world=world, start=start, planner=planner)
    w = load_world(world)
    steps: set[int] = set()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.rrd"

        def plain() -> float:
            t0 = time.perf_counter()
            res = run(cfg, world=w)
            elapsed = time.perf_counter() - t0
            steps.add(int(res.result["n_steps"]))
            return elapsed

        def logged() -> float:
            t0 = time.perf_counter()
            ob = RerunObserver.create(cfg, w, save=path, spawn=False, connect=None, serve=False)
            try:
                res = run(cfg, observers=[ob], world=w, on_setup=ob.bind_experiment)
            finally:
                ob.close()
            elapsed = time.perf_counter() - t0
            steps.add(int(res.result["n_steps"]))
            return elapsed

        plain()  # warm-up
        logged()
        plain_t: list[float] = []
        logged_t: list[float] = []
        for _ in range(repeats):
            plain_t.append(plain())
            logged_t.append(logged())
        rrd_bytes = path.stat().st_size
    if len(steps) != 1:  # the observer must not change the run
        log.warning("logged and plain runs took different numbers of steps: %s", sorted(steps))
    plain_s = float(np.median(plain_t))
    logged_s = float(np.median(logged_t))
    return {
        "world": world,
        "start": start,
        "planner": planner,
        "repeats": repeats,
        "n_steps": max(steps),
        "plain_s": plain_s,
        "logged_s": logged_s,
        "ratio": logged_s / plain_s,
        "pair_ratios": [b / a for a, b in zip(plain_t, logged_t, strict=True)],
        "rrd_bytes": rrd_bytes,
        "plain_times_s": plain_t,
        "logged_times_s": logged_t,
    }
