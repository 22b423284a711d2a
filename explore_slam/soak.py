"""Soak: both planners on many random procedural worlds, every run guarded, every outcome counted.

``soak(n_worlds, ...)`` runs each planner on ``random_world(seed)`` for ``seed = seed0 ..
seed0 + n_worlds - 1``, from the world's first start, with the world seed as the run seed
(so a soak repeats). Each run goes to one of ``jobs`` worker processes and ends in one of
:data:`STATUSES`:

* ``complete`` / ``budget_exhausted`` / ``stuck``: the run's own ``status`` (result.json);
* ``crashed``: the run raised (any exception, its message kept, the soak goes on) or its
  worker process died (a segfault, a kill);
* ``hung``: no result after ``budget`` wall-clock seconds; the worker is killed and replaced.

Workers are spawned ``multiprocessing`` processes with one pipe each, not a
``concurrent.futures`` pool: a pool cannot stop one task without breaking the whole pool,
whereas a worker here can be killed on its own. A worker warms the numba kernels up
(:func:`explore_slam.runner.warm_up`) before it takes its first run, outside the guard.

This module prints nothing; progress goes to the ``on_run`` callback, tables to the CLI.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as wait_for
from typing import Any

import numpy as np

from explore_slam.errors import ConfigError

log = logging.getLogger(__name__)

#: Every way a soak run can end, in table order.
STATUSES = ("complete", "budget_exhausted", "stuck", "crashed", "hung")
#: The issue's targets over a soak: no hang, no crash, at least this fraction complete.
TARGET_COMPLETE = 0.99
#: Seconds a new worker may take to start and warm up before it counts as failed.
STARTUP_TIMEOUT_S = 300.0
#: A soak gives up (RuntimeError) after this many workers in a row fail to start.
MAX_FAILED_STARTS = 3
#: Longest wait between checks of the deadlines, seconds.
_POLL_S = 0.5


@dataclass(frozen=True)
class SoakTask:
    """One run of a soak: ``planner`` on ``random_world(world_seed)`` from its first start."""

    index: int
    world_seed: int
    planner: str
    noise: str = "default"
    overrides: tuple[str, ...] = ()
    """``--set key=value`` strings applied to every run's config."""

    @property
    def spec(self) -> str:
        """The world as a procedural spec (``explore-slam`` accepts it where a sweep does)."""
        return f"random:seed={self.world_seed}"

    def identity(self, world: str) -> dict[str, Any]:
        """The fields of a :class:`SoakRun` that name this task, with the world's name."""
        return {
            "index": self.index,
            "world_seed": self.world_seed,
            "spec": self.spec,
            "world": world,
            "planner": self.planner,
        }


@dataclass
class SoakRun:
    """The outcome of one :class:`SoakTask`. Metrics are ``None`` for crashed and hung runs."""

    index: int
    world_seed: int
    spec: str
    """``random:seed=S``."""
    world: str
    """The world's own name (``kind:seed=S:w=..:h=..``, a procedural spec), or the spec if
    the world could not be built."""
    planner: str
    status: str
    """One of :data:`STATUSES`."""
    reason: str
    """The run's reason (``no unvisited node left`` ...), or the exception / hang message."""
    coverage: float | None = None
    map_accuracy: float | None = None
    n_steps: int | None = None
    n_nodes: int | None = None
    travel_distance_m: float | None = None
    run_wall_time_s: float | None = None
    """The run's own wall time (result.json ``wall_time_s``), seconds."""
    wall_time_s: float = 0.0
    """Wall time of the task in its worker (world, config and run), seconds."""
    traceback: str = ""
    """The traceback of a crash in the run (empty otherwise)."""
    contacts: int | None = None
    """Times the robot touched a wall (result.json ``contacts``): each is a defect, as a
    crash would be on a real robot."""


def run_task(task: SoakTask) -> SoakRun:
    """Run one task in this process; any exception becomes a ``crashed`` :class:`SoakRun`."""
    from explore_slam.config import build_config
    from explore_slam.experiment import run
    from explore_slam.worldgen import random_world

    t0 = time.perf_counter()
    world_name = task.spec
    try:
        world = random_world(task.world_seed)
        world_name = world.name
        if not world.starts:
            raise ValueError(f"world {world.name} has no starts")
        cfg = build_config(
            None,
            list(task.overrides),
            world=world.name,
            start_pose=list(world.starts[0]),
            planner=task.planner,
            seed=task.world_seed,
            noise=task.noise,
        )
        r = run(cfg, world=world).result
    except Exception as exc:
        return SoakRun(
            **task.identity(world_name),
            status="crashed",
            reason=f"{type(exc).__name__}: {exc}",
            wall_time_s=time.perf_counter() - t0,
            traceback=traceback.format_exc(),
        )
    return SoakRun(
        **task.identity(world_name),
        status=str(r["status"]),
        reason=str(r["reason"]),
        coverage=float(r["coverage"]),
        map_accuracy=r["map_accuracy"],  # None where undefined (nothing known)
        n_steps=int(r["n_steps"]),
        n_nodes=int(r["n_nodes"]),
        travel_distance_m=float(r["travel_distance_m"]),
        run_wall_time_s=float(r["wall_time_s"]),
        wall_time_s=time.perf_counter() - t0,
        contacts=int(r["contacts"]),
    )


@dataclass
class SoakReport:
    """Every run of a soak and its settings; :meth:`to_dict` is the ``--out`` JSON."""

    n_worlds: int
    planners: list[str]
    seed0: int
    noise: str
    jobs: int
    budget_s: float
    """Wall-clock guard per run, seconds (a run past it is ``hung``)."""
    overrides: list[str] = field(default_factory=list)
    runs: list[SoakRun] = field(default_factory=list)
    """In task order: world seed, then planner."""
    wall_time_s: float = 0.0

    def of(self, planner: str | None = None) -> list[SoakRun]:
        return [r for r in self.runs if planner is None or r.planner == planner]

    def counts(self, planner: str | None = None) -> dict[str, int]:
        """Runs per status (every key of :data:`STATUSES`), for one planner or all."""
        out = dict.fromkeys(STATUSES, 0)
        for r in self.of(planner):
            out[r.status] = out.get(r.status, 0) + 1
        return out

    def complete_fraction(self, planner: str | None = None) -> float:
        runs = self.of(planner)
        return sum(r.status == "complete" for r in runs) / len(runs) if runs else math.nan

    def coverage_stats(self, planner: str | None = None) -> dict[str, float | None]:
        """``min``, ``p5`` and ``median`` coverage over the runs that finished (not crashed or
        hung); ``None`` when none did. Percentiles interpolate linearly (numpy's default)."""
        cov = [r.coverage for r in self.of(planner) if r.coverage is not None]
        if not cov:
            return {"min": None, "p5": None, "median": None}
        a = np.asarray(cov, dtype=float)
        return {
            "min": float(a.min()),
            "p5": float(np.percentile(a, 5)),
            "median": float(np.median(a)),
        }

    def touching(self, planner: str | None = None) -> list[SoakRun]:
        """The runs in which the robot touched a wall, in task order."""
        return [r for r in self.of(planner) if r.contacts]

    def failures(self) -> list[SoakRun]:
        """Every run that did not end ``complete``, in task order."""
        return [r for r in self.runs if r.status != "complete"]

    def meets_targets(self) -> bool:
        """The targets: 0 hangs, 0 crashes, no run that touched a wall, and at least
        :data:`TARGET_COMPLETE` complete."""
        c = self.counts()
        return (
            c["hung"] == 0
            and c["crashed"] == 0
            and not self.touching()
            and self.complete_fraction() >= TARGET_COMPLETE
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_worlds": self.n_worlds,
            "planners": list(self.planners),
            "seed0": self.seed0,
            "noise": self.noise,
            "jobs": self.jobs,
            "budget_s": self.budget_s,
            "overrides": list(self.overrides),
            "wall_time_s": self.wall_time_s,
            "summary": {
                p: {
                    "counts": self.counts(p),
                    "complete_fraction": self.complete_fraction(p),
                    "coverage": self.coverage_stats(p),
                    "runs_with_contacts": len(self.touching(p)),
                }
                for p in self.planners
            },
            "meets_targets": self.meets_targets(),
            "failures": [
                _fields(r, ("spec", "world", "planner", "status", "reason"))
                for r in self.failures()
            ],
            "contacts": [
                _fields(r, ("spec", "world", "planner", "status", "contacts"))
                for r in self.touching()
            ],
            "runs": [asdict(r) for r in self.runs],
        }


# ------------------------------------------------------------------ workers
def _fields(run: SoakRun, keys: Sequence[str]) -> dict[str, Any]:
    """The fields ``keys`` of ``run``, as the report lists a run."""
    return {k: getattr(run, k) for k in keys}


def _worker_main(conn: Connection, runner: Callable[[SoakTask], SoakRun], warm: bool) -> None:
    """A worker: warm up, say ``ready``, then run each task received until ``None``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides on Ctrl-C
    if warm:
        from explore_slam.runner import warm_up

        warm_up()
    conn.send(("ready",))
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        try:
            run = runner(task)
        except Exception as exc:  # run_task catches its own; another runner may not
            run = _lost_run(task, "crashed", f"{type(exc).__name__}: {exc}", 0.0)
            run.traceback = traceback.format_exc()
        conn.send(("done", run))


class _Worker:
    """One spawned worker process and the task it is running (if any)."""

    def __init__(self, ctx: Any, runner: Callable[[SoakTask], SoakRun], warm: bool):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, runner, warm), daemon=True)
        self.proc.start()
        child.close()
        self.born = time.monotonic()
        self.ready = False
        self.task: SoakTask | None = None
        self.started = 0.0

    def send(self, task: SoakTask) -> None:
        self.conn.send(task)
        self.task = task
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=10)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        self.proc.join(timeout=5)
        self.kill()


def _lost_run(task: SoakTask, status: str, reason: str, elapsed: float) -> SoakRun:
    return SoakRun(
        **task.identity(task.spec),
        status=status,
        reason=reason,
        wall_time_s=elapsed,
    )


def soak(
    n_worlds: int,
    planners: Sequence[str] = ("dfs", "sf"),
    seed0: int = 0,
    noise: str = "default",
    jobs: int = 2,
    budget: float = 120.0,
    overrides: Sequence[str] = (),
    on_run: Callable[[SoakRun, int, int], None] | None = None,
    runner: Callable[[SoakTask], SoakRun] = run_task,
    warm: bool = True,
) -> SoakReport:
    """Run every planner on ``n_worlds`` random procedural worlds in ``jobs`` processes.

    ``budget`` is the wall-clock guard per run in seconds; ``overrides`` are ``--set``
    strings for every run. ``on_run(run, done, total)`` is called in this process after
    each run. ``runner`` executes one task in a worker (a picklable module-level function;
    tests pass faulty ones); ``warm`` warms each worker's numba kernels up before its first
    task (outside the guard; :func:`explore_slam.runner.warm_up`). Raises :class:`ConfigError`
    on bad arguments, before any process starts; a crash or hang of a run never raises.
    """
    from explore_slam.config import build_config, check_planner

    planners = list(planners)
    if n_worlds < 1:
        raise ConfigError(f"--worlds must be at least 1, got {n_worlds}")
    if not planners:
        raise ConfigError("--planners is empty")
    for p in planners:
        check_planner(p)
    if len(set(planners)) != len(planners):
        raise ConfigError(f"--planners names a planner twice: {','.join(planners)}")
    if noise not in ("default", "off"):
        raise ConfigError(f"--noise expects default or off, got '{noise}'")
    if seed0 < 0:
        raise ConfigError(f"--seed0 must be >= 0, got {seed0}")
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    if not (budget > 0 and math.isfinite(budget)):
        raise ConfigError(f"--timeout must be a positive number of seconds, got {budget}")
    build_config(None, list(overrides))  # a bad --set fails here, with one line

    tasks = [
        SoakTask(len(planners) * i + k, seed0 + i, p, noise, tuple(overrides))
        for i in range(n_worlds)
        for k, p in enumerate(planners)
    ]
    report = SoakReport(n_worlds, planners, seed0, noise, jobs, float(budget), list(overrides))
    results: dict[int, SoakRun] = {}
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    workers = [_Worker(ctx, runner, warm) for _ in range(min(jobs, len(tasks)))]
    todo = list(reversed(tasks))
    failed_starts = 0

    def record(run: SoakRun) -> None:
        results[run.index] = run
        if run.status in ("crashed", "hung"):
            log.warning("%s %s: %s (%s)", run.planner, run.world, run.status, run.reason)
        if on_run is not None:
            on_run(run, len(results), len(tasks))

    def replace(w: _Worker) -> None:
        w.kill()
        workers[workers.index(w)] = _Worker(ctx, runner, warm)

    try:
        while len(results) < len(tasks):
            for w in workers:
                if w.ready and w.task is None and todo:
                    w.send(todo.pop())
            now = time.monotonic()
            deadlines = [w.started + budget for w in workers if w.task is not None]
            deadlines += [w.born + STARTUP_TIMEOUT_S for w in workers if not w.ready]
            timeout = max(0.0, min([now + _POLL_S, *deadlines]) - now)
            ready = set(wait_for([w.conn for w in workers], timeout=timeout))
            for w in list(workers):
                if w.conn in ready:
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    if msg is None:  # the worker died
                        w.proc.join(timeout=5)
                        code = w.proc.exitcode
                        if w.task is not None:
                            elapsed = time.monotonic() - w.started
                            reason = f"worker process died (exit code {code})"
                            record(_lost_run(w.task, "crashed", reason, elapsed))
                        elif not w.ready:
                            failed_starts += 1
                        replace(w)
                        continue
                    if msg[0] == "ready":
                        w.ready = True
                        failed_starts = 0
                    else:
                        record(msg[1])
                        w.task = None
                now = time.monotonic()
                if w.task is not None and now - w.started > budget:
                    reason = f"no result after {budget:g} s (worker killed)"
                    record(_lost_run(w.task, "hung", reason, now - w.started))
                    replace(w)
                elif not w.ready and now - w.born > STARTUP_TIMEOUT_S:
                    failed_starts += 1
                    replace(w)
            if failed_starts >= MAX_FAILED_STARTS:
                raise RuntimeError(f"{failed_starts} soak workers in a row failed to start")
    finally:
        for w in workers:
            if w.task is None and w.ready:
                w.stop()
            else:
                w.kill()
    report.runs = [results[t.index] for t in tasks]
    report.wall_time_s = time.perf_counter() - t0
    return report
