"""Sweeps: every combination of worlds x starts x planners x seeds, resumable and crash-safe.

``sweep(spec)`` runs each combination once into its own run folder
``OUT/runs/<world>/<planner>/start<k>/seed<s>`` (written by
:func:`~explore_slam.experiment.write_run_folder`, ``result.json`` last), then writes
``OUT/results.csv`` (one row per run, every scalar of ``result.json`` flattened) and
``OUT/summary.md`` (the paper's Tables 2 and 3 per world, seeds averaged, and per planner
the complete share and coverage spread over every run).

Crash safety rests on one rule: a run folder counts as finished if and only if it holds a
``result.json`` that parses. A folder without one (a run killed half-way, or one that
raised) is cleared and redone by the next sweep with the same spec; a run that raises is
recorded as ``error.txt`` (the traceback) in its folder and as a row with status
``error``, and the sweep goes on. ``OUT/sweep.yaml`` stores the spec; another spec in the
same folder is refused unless ``overwrite``. The tables are rewritten atomically after every
run, so a killed sweep leaves a consistent table of what finished.

Engines: ``local`` (a ``ProcessPoolExecutor`` of ``jobs`` workers forked from a forkserver
that has the experiment modules imported; ``jobs=1`` runs in this process) and ``dask``
(``distributed``, an optional extra: a ``LocalCluster`` of ``jobs`` single-threaded worker
processes, or a ``Client`` of ``scheduler``, which needs a file system shared with the
workers). Both execute :func:`execute_run`, which writes its own folder and returns the row.

SIGINT/SIGTERM (when sweeping from the main thread): the first stops handing out work and
waits for the runs in flight (they finish and count); a second aborts them (their folders
have no ``result.json`` and are redone next time). :attr:`SweepResult.interrupted` then
names the signal. This module prints nothing; progress goes to the ``on_event`` callback.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import re
import shutil
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from explore_slam.errors import ConfigError, RunFolderError
from explore_slam.files import atomic_write
from explore_slam.tables import summary_markdown

log = logging.getLogger(__name__)

#: Version of the ``sweep.yaml`` layout.
SWEEP_FORMAT = 1
#: Row keys that come first in ``results.csv``, in this order.
KEY_COLUMNS = ("world", "planner", "start", "seed", "status", "error", "folder")
#: Keys of ``result.json`` left out of the flattened rows (lists and package versions).
_SKIPPED_KEYS = ("versions",)
#: Seconds between checks for finished runs and for signals.
_POLL_S = 0.25

Engine = Literal["local", "dask"]


# ------------------------------------------------------------------------ spec
def parse_int_list(text: str, what: str, example: str = "0-2 or 0,4") -> list[int]:
    """``"0-2"`` -> ``[0, 1, 2]``, ``"0,4"`` -> ``[0, 4]``, ``"1-3,7"`` -> ``[1, 2, 3, 7]``.

    Sorted, duplicates dropped. Raises :class:`ConfigError` naming ``what`` on bad text, with
    ``example`` as what a good one looks like.
    """
    out: set[int] = set()
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise ConfigError(f"{what} expects a list like {example}, got '{text}'")
    for part in parts:
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)|(\d+)", part)
        if m is None:
            raise ConfigError(f"{what} expects a list like {example}, got '{text}'")
        if m.group(3) is not None:
            out.add(int(m.group(3)))
        else:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise ConfigError(f"{what}: empty range '{part}' in '{text}'")
            out.update(range(lo, hi + 1))
    return sorted(out)


def parse_name_list(text: str | Sequence[str], what: str) -> list[str]:
    """``"corridor,hall"`` (or a list of such strings) -> ``["corridor", "hall"]``, order kept."""
    items = [text] if isinstance(text, str) else list(text)
    out: list[str] = []
    for item in items:
        for name in str(item).split(","):
            name = name.strip()
            if name and name not in out:
                out.append(name)
    if not out:
        raise ConfigError(f"{what} expects a comma-separated list, got '{text}'")
    return out


@dataclass
class SweepSpec:
    """What a sweep runs and where. Only the first six fields define the sweep (``sweep.yaml``);
    the rest say how to execute it.

    ``starts`` is ``"all"`` (every start of each world) or start indices counting from 1
    (the paper's numbering); ``config_data`` is the nested override dict (``--config`` file
    and ``--set`` already applied, see :func:`spec_config_data`). A folder among ``worlds``
    stands for every world YAML in it, sorted by name
    (:func:`explore_slam.world.expand_worlds`; ``sweep.yaml`` lists the files).
    """

    worlds: list[str]
    starts: Literal["all"] | list[int]
    planners: list[str]
    seeds: list[int]
    noise: Literal["default", "off"] = "default"
    config_data: dict[str, Any] = field(default_factory=dict)
    out: Path = Path("sweep")
    jobs: int = 1
    engine: Engine = "local"
    scheduler: str | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        from explore_slam.world import expand_worlds

        self.worlds = expand_worlds(self.worlds)

    def identity(self) -> dict[str, Any]:
        """The part stored in ``sweep.yaml``; two specs with equal identities are one sweep."""
        return {
            "worlds": list(self.worlds),
            "starts": self.starts if self.starts == "all" else [int(s) for s in self.starts],
            "planners": list(self.planners),
            "seeds": [int(s) for s in self.seeds],
            "noise": self.noise,
            "config": _plain(self.config_data),
        }


def spec_config_data(config_file: str | Path | None, overrides: Sequence[str]) -> dict[str, Any]:
    """The config override dict of a sweep: a ``--config`` file, then ``--set`` items."""
    from explore_slam.config import apply_overrides, load_config_file

    data = load_config_file(config_file) if config_file is not None else {}
    return apply_overrides(data, list(overrides))


def _plain(obj: Any) -> Any:
    """A YAML/JSON round-trippable copy (tuples to lists), for comparisons of specs."""
    return json.loads(json.dumps(obj, default=str))


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep: its key, its full config (as a dict) and its folder."""

    index: int
    world: str
    planner: str
    start: int
    seed: int
    config: dict[str, Any]
    folder: str
    """Absolute path of the run folder."""
    rel: str
    """The folder relative to the sweep folder (the ``folder`` column)."""

    def key_row(self) -> dict[str, Any]:
        return {
            "world": self.world,
            "planner": self.planner,
            "start": self.start,
            "seed": self.seed,
            "folder": self.rel,
        }


@dataclass
class SweepResult:
    """What :func:`sweep` did. ``rows`` are the rows of ``results.csv`` (finished and failed
    runs, in spec order); ``interrupted`` names the signal that stopped the sweep, if any."""

    out: Path
    rows: list[dict[str, Any]]
    n_total: int
    n_skipped: int
    """Runs already finished before this call (never redone)."""
    n_run: int
    """Runs finished or failed during this call."""
    n_errors: int
    """Rows with status ``error`` (this call's and earlier ones not yet redone)."""
    n_missing: int
    """Runs neither finished nor failed (only after an interrupt)."""
    wall_time_s: float
    interrupted: str | None = None
    results_csv: Path = Path()
    summary_md: Path = Path()

    @property
    def ok(self) -> bool:
        return self.interrupted is None and self.n_errors == 0 and self.n_missing == 0


@dataclass(frozen=True)
class SweepEvent:
    """Progress of a sweep, for a progress bar: ``kind`` is ``start`` (``done`` runs already
    finished of ``total``), ``run`` (one run finished or failed: ``row``), ``stopping`` (a
    signal arrived; ``message`` says what happens next) or ``end``."""

    kind: Literal["start", "run", "stopping", "end"]
    total: int
    done: int
    row: dict[str, Any] | None = None
    message: str = ""


# ------------------------------------------------------------------- worlds
def _load_world(name: str) -> Any:
    """A shipped world, a map_server YAML, a procedural spec like ``campus:x4`` or a
    HouseExpo plan (:func:`explore_slam.world.load_world`)."""
    from explore_slam.world import load_world

    return load_world(name)


def world_slug(name: str) -> str:
    """Folder name of a world: its name, a YAML path's stem, ``campus:x4`` -> ``campus_x4``,
    ``houseexpo:plans/abc.json:res=0.05`` -> ``houseexpo_abc_res_0.05``."""
    p = Path(name)
    if name.strip().lower().startswith("houseexpo:"):
        from explore_slam.houseexpo import parse_spec

        file, options = parse_spec(name)
        base = "_".join(["houseexpo", file.stem, *(f"{k}_{v:g}" for k, v in options.items())])
    else:
        base = p.stem if p.suffix.lower() in (".yaml", ".yml") else name
    return re.sub(r"[^A-Za-z0-9._-]+", "_", base).strip("_") or "world"


def plan_runs(spec: SweepSpec) -> list[RunTask]:
    """Every combination of the spec once, in order world, start, planner, seed.

    Loads each world to resolve ``starts="all"`` and to check explicit indices, and builds
    each run's config (so a bad key fails here, with one line, before any run starts).
    """
    from explore_slam.config import check_planner, parse_config

    if not spec.planners:
        raise ConfigError("--planners is empty")
    for p in spec.planners:
        check_planner(p)
    if not spec.seeds:
        raise ConfigError("--seeds is empty")
    out = Path(spec.out).resolve()
    slugs: dict[str, str] = {}
    tasks: list[RunTask] = []
    for world in spec.worlds:
        slug = world_slug(world)
        if slug in slugs.values():
            raise ConfigError(f"worlds '{world}' and another one share the folder name '{slug}'")
        slugs[world] = slug
        n_starts = len(_load_world(world).starts)
        if spec.starts == "all":
            starts = list(range(1, n_starts + 1))
            if not starts:
                raise ConfigError(f"world '{world}' has no starts; give --starts explicitly")
        else:
            starts = list(spec.starts)
            bad = [s for s in starts if not 1 <= s <= n_starts]
            if bad:
                raise ConfigError(
                    f"world '{world}' has {n_starts} starts; --starts asks for "
                    f"{', '.join(map(str, bad))} (use --starts all for every world's own)"
                )
        for start in starts:
            for planner in spec.planners:
                for seed in spec.seeds:
                    data = json.loads(json.dumps(spec.config_data))
                    data.pop("start_pose", None)
                    data.update(
                        world=world, start=start, planner=planner, seed=seed, noise=spec.noise
                    )
                    cfg = parse_config(data)
                    rel = f"runs/{slug}/{planner}/start{start}/seed{seed}"
                    tasks.append(
                        RunTask(
                            index=len(tasks),
                            world=world,
                            planner=planner,
                            start=start,
                            seed=seed,
                            config=cfg.model_dump(mode="json"),
                            folder=str(out / rel),
                            rel=rel,
                        )
                    )
    return tasks


# -------------------------------------------------------------- run folders
def read_result(folder: str | Path) -> dict[str, Any] | None:
    """The parsed ``result.json`` of a finished run folder, or ``None`` if it is not finished
    (no ``result.json``, or one that does not parse into a record with a ``status``)."""
    path = Path(folder) / "result.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or "status" not in data:
        return None
    return data


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def flatten_result(result: dict[str, Any]) -> dict[str, Any]:
    """Every scalar of a ``result.json`` record; nested dicts as ``key.sub`` columns
    (``decision_time_s.min`` ...). Lists (``decision_times_s``, ``start_pose``, ``loops``)
    and ``versions`` are left out."""
    row: dict[str, Any] = {}
    for k, v in result.items():
        if k in _SKIPPED_KEYS:
            continue
        if isinstance(v, dict):
            for k2, v2 in v.items():
                if _is_scalar(v2):
                    row[f"{k}.{k2}"] = v2
        elif _is_scalar(v):
            row[k] = v
    return row


def _result_row(task_row: dict[str, Any], result: dict[str, Any]) -> dict[str, Any]:
    row = {**task_row, "status": result["status"], "error": ""}
    flat = flatten_result(result)
    for k in ("world", "planner", "start", "seed", "status"):
        flat.pop(k, None)
    row.update(flat)
    return row


def _error_message(text: str) -> str:
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "error"


def _error_row(task_row: dict[str, Any], message: str) -> dict[str, Any]:
    return {**task_row, "status": "error", "error": message}


def folder_row(task_row: dict[str, Any], folder: str | Path) -> dict[str, Any] | None:
    """The row of one run folder: its result, its recorded error, or ``None`` (not run)."""
    result = read_result(folder)
    if result is not None:
        return _result_row(task_row, result)
    err = Path(folder) / "error.txt"
    if err.is_file():
        try:
            return _error_row(task_row, _error_message(err.read_text()))
        except OSError:
            return _error_row(task_row, "error (error.txt unreadable)")
    return None


def execute_run(task: RunTask) -> dict[str, Any]:
    """Run one task into its folder and return its row; the function every engine executes.

    The first call in a process warms the kernels up (:func:`explore_slam.runner.warm_up`).
    A folder that already holds a valid ``result.json`` is left alone. Anything else in the
    folder (a half-written run, an old error) is cleared first. An exception from the run is
    written to ``error.txt`` (the traceback) and returned as a row with status ``error``.
    """
    from explore_slam import experiment
    from explore_slam.config import parse_config
    from explore_slam.runner import warm_up

    folder = Path(task.folder)
    row = task.key_row()
    done = read_result(folder)
    if done is not None:
        return _result_row(row, done)
    warm_up()  # once per process: numba loading stays out of the first run's decision times
    if folder.exists():
        shutil.rmtree(folder)
    try:
        cfg = parse_config(task.config)
        world = _load_world(cfg.world)
        res = experiment.run(cfg, world=world)
        experiment.write_run_folder(res, folder, overwrite=True)
    except Exception:
        text = traceback.format_exc()
        # The run may have written part of its folder: keep only the error record.
        if (folder / "result.json").exists():
            (folder / "result.json").unlink()
        atomic_write(folder / "error.txt", text)
        return _error_row(row, _error_message(text))
    return _result_row(row, res.result)


# ---------------------------------------------------------------- sweep.yaml
def _check_out(spec: SweepSpec, identity: dict[str, Any], out: Path) -> None:
    """Refuse an output folder holding something else or another sweep (unless overwrite)."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"sweep output path exists and is not a folder: {out}")
    stored_path = out / "sweep.yaml"
    if spec.overwrite:
        return
    if stored_path.is_file():
        try:
            stored = yaml.safe_load(stored_path.read_text()) or {}
        except (OSError, yaml.YAMLError):
            raise RunFolderError(f"{stored_path} cannot be read; pass --overwrite") from None
        old = stored.get("spec") if isinstance(stored, dict) else None
        if old != identity:
            diff = [k for k in identity if not isinstance(old, dict) or old.get(k) != identity[k]]
            raise RunFolderError(
                f"{out} holds a sweep with a different spec ({', '.join(diff) or 'format'} "
                "differ); pass --overwrite to replace it or choose another --out"
            )
        return
    if out.is_dir() and any(p.name != ".sweep.lock" for p in out.iterdir()):
        raise RunFolderError(
            f"{out} is not empty and holds no sweep.yaml; pass --overwrite or choose another --out"
        )


def _clear(out: Path) -> None:
    """``overwrite``: remove what a sweep writes (and nothing else) from ``out``."""
    if (out / "runs").is_dir():
        shutil.rmtree(out / "runs")
    for name in ("sweep.yaml", "sweep_log.json", "results.csv", "summary.md"):
        (out / name).unlink(missing_ok=True)


class _FolderLock:
    """An exclusive ``flock`` on ``OUT/.sweep.lock``: one sweep per folder at a time (POSIX;
    a no-op where ``fcntl`` is missing). Released when the process ends, however it ends."""

    def __init__(self, out: Path):
        self.path = out / ".sweep.lock"
        self.fd: int | None = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunFolderError(
                f"another sweep is running in {self.path.parent}; wait for it or stop it"
            ) from None
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _write_spec(out: Path, identity: dict[str, Any], tasks: list[RunTask]) -> None:
    doc = {
        "format": SWEEP_FORMAT,
        "spec": identity,
        "n_runs": len(tasks),
        "folders": {t.rel: t.key_row() for t in tasks},
    }
    atomic_write(out / "sweep.yaml", yaml.safe_dump(doc, sort_keys=False))


# ------------------------------------------------------------------ results
def _columns(rows: list[dict[str, Any]]) -> list[str]:
    cols = list(KEY_COLUMNS)
    for row in rows:
        for k in row:
            if k not in cols:
                cols.append(k)
    return cols


def results_csv_text(rows: list[dict[str, Any]]) -> str:
    """``results.csv``: one row per run, :data:`KEY_COLUMNS` first, empty where absent."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_columns(rows), restval="", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return buf.getvalue()


def load_results(out: str | Path) -> list[dict[str, Any]]:
    """The rows of a sweep folder (finished and failed runs, spec order), read from the run
    folders themselves (``result.json`` with its types, ``error.txt``), as ``results.csv``
    holds them. Without a ``sweep.yaml`` every ``runs/*/*/start*/seed*`` folder is read."""
    out = Path(out)
    if not out.is_dir():
        raise RunFolderError(f"sweep folder not found: {out}")
    rows: list[dict[str, Any]] = []
    for rel, key in _folders(out):
        row = folder_row(key, out / rel)
        if row is not None:
            rows.append(row)
    return rows


def _folders(out: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    stored_path = out / "sweep.yaml"
    if stored_path.is_file():
        try:
            stored = yaml.safe_load(stored_path.read_text()) or {}
        except yaml.YAMLError:
            stored = {}
        folders = stored.get("folders") if isinstance(stored, dict) else None
        if isinstance(folders, dict):
            for rel, key in folders.items():
                yield str(rel), dict(key)
            return
    for d in sorted((out / "runs").glob("*/*/start*/seed*")):
        m_start, m_seed = (
            re.fullmatch(r"start(\d+)", d.parent.name),
            re.fullmatch(r"seed(\d+)", d.name),
        )
        if not (d.is_dir() and m_start and m_seed):
            continue
        rel = d.relative_to(out).as_posix()
        yield (
            rel,
            {
                "world": d.parent.parent.parent.name,
                "planner": d.parent.parent.name,
                "start": int(m_start.group(1)),
                "seed": int(m_seed.group(1)),
                "folder": rel,
            },
        )


def load_steps(folder: str | Path) -> list[dict[str, Any]]:
    """The ``steps.csv`` of one run folder (one dict per decision step), numbers parsed.

    ``folder`` is a run folder, or a sweep folder joined with a row's ``folder`` column.
    """
    path = Path(folder) / "steps.csv"
    try:
        text = path.read_text()
    except OSError:
        raise RunFolderError(f"no steps.csv in {folder}") from None
    return [{k: _number(v) for k, v in r.items()} for r in csv.DictReader(io.StringIO(text))]


def _number(text: str) -> Any:
    if text in ("True", "False"):
        return text == "True"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


# ------------------------------------------------------------------ summary
def write_tables(
    out: Path, rows: list[dict[str, Any]], tasks: Sequence[RunTask], footer: str | None = None
) -> tuple[Path, Path]:
    """Write ``results.csv`` and ``summary.md`` atomically; returns their paths."""
    csv_path, md_path = out / "results.csv", out / "summary.md"
    atomic_write(csv_path, results_csv_text(rows))
    atomic_write(md_path, summary_markdown(rows, tasks, footer))
    return csv_path, md_path


# ------------------------------------------------------------------ engines
def _worker_init() -> None:
    """Workers leave SIGINT to the parent, which decides whether runs in flight finish."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _LocalEngine:
    """``ProcessPoolExecutor`` of ``jobs`` workers (see :func:`explore_slam.runner.mp_context`)."""

    def __init__(self, jobs: int):
        from concurrent.futures import ProcessPoolExecutor

        self.jobs = jobs
        from explore_slam.runner import mp_context

        ctx = mp_context("explore_slam.sweep")
        self._make = lambda: ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_worker_init
        )
        self.pool = self._make()

    @property
    def slots(self) -> int:
        return self.jobs

    def submit(self, task: RunTask) -> Any:
        return self.pool.submit(execute_run, task)

    def wait(self, futures: set[Any], timeout: float) -> set[Any]:
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as cf_wait

        done, _ = cf_wait(futures, timeout=timeout, return_when=FIRST_COMPLETED)
        return set(done)

    def result(self, future: Any) -> dict[str, Any]:
        return future.result()

    def restart_if_broken(self) -> None:
        from concurrent.futures.process import BrokenProcessPool

        try:
            self.pool.submit(int).result(timeout=60)
        except BrokenProcessPool:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._make()

    def abort(self) -> None:
        # No public way to stop running tasks before Python 3.14: terminate the workers.
        procs = list(getattr(self.pool, "_processes", {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _DaskEngine:
    """``distributed``: a ``LocalCluster`` of ``jobs`` worker processes, or a scheduler."""

    def __init__(self, jobs: int, scheduler: str | None):
        try:
            import distributed
        except ImportError:
            raise ConfigError(
                "--engine dask needs the 'distributed' package: pip install 'explore-slam[dask]'"
            ) from None
        self._distributed = distributed
        self.cluster: Any = None
        if scheduler is None:
            self.cluster = distributed.LocalCluster(
                n_workers=jobs,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                # The scheduler's HTTP server (health routes) on a free port: the default
                # 8787 is taken by any other cluster on the machine, and Dask warns then.
                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.ERROR,  # the worker processes' own log lines
            )
            self.client = distributed.Client(self.cluster)
            self._slots = jobs
        else:
            try:
                self.client = distributed.Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(
                    f"cannot connect to the Dask scheduler {scheduler}: {exc}"
                ) from None
            threads = sum(self.client.nthreads().values())
            self._slots = max(jobs, threads)

    @property
    def slots(self) -> int:
        return self._slots

    def submit(self, task: RunTask) -> Any:
        return self.client.submit(execute_run, task, pure=False, key=f"run-{task.index}-{task.rel}")

    def wait(self, futures: set[Any], timeout: float) -> set[Any]:
        try:
            done, _ = self._distributed.wait(
                list(futures), timeout=timeout, return_when="FIRST_COMPLETED"
            )
        except TimeoutError:
            return set()
        return set(done)

    def result(self, future: Any) -> dict[str, Any]:
        return future.result()

    def restart_if_broken(self) -> None:
        return None

    def abort(self) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


class _Stop:
    """Signal bookkeeping: the first signal stops handing out work, a second aborts."""

    def __init__(self) -> None:
        self.signal: str | None = None
        self.count = 0
        self.raise_on_abort = False
        """Raise ``KeyboardInterrupt`` at the second signal (runs in this process)."""
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        self.count += 1
        if self.signal is None:
            self.signal = signal.Signals(signum).name
        if self.count >= 2 and self.raise_on_abort:
            raise KeyboardInterrupt

    @property
    def stopping(self) -> bool:
        return self.count >= 1

    @property
    def aborting(self) -> bool:
        return self.count >= 2


# -------------------------------------------------------------------- sweep
def sweep(spec: SweepSpec, on_event: Callable[[SweepEvent], None] | None = None) -> SweepResult:
    """Run every combination of ``spec`` that is not finished yet (see the module docstring).

    Raises :class:`ConfigError` / :class:`RunFolderError` / :class:`WorldError` on a bad
    spec or output folder before any run starts. Run failures do not raise: they become
    rows with status ``error``.
    """
    t0 = time.perf_counter()
    emit = on_event or (lambda e: None)
    if spec.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {spec.jobs}")
    if spec.engine not in ("local", "dask"):
        raise ConfigError(f"unknown engine '{spec.engine}': choose local or dask")
    if spec.scheduler is not None and spec.engine != "dask":
        raise ConfigError("--scheduler needs --engine dask")
    out = Path(spec.out).resolve()
    tasks = plan_runs(spec)
    identity = spec.identity()
    _check_out(spec, identity, out)
    lock = _FolderLock(out)
    if out.is_dir():
        lock.acquire()  # before reading: a sweep running there would change what we read

    rows: dict[int, dict[str, Any]] = {}
    todo: list[RunTask] = []
    for t in tasks:
        result = None if spec.overwrite else read_result(t.folder)
        if result is not None:
            rows[t.index] = _result_row(t.key_row(), result)
        else:
            todo.append(t)
    n_skipped = len(rows)
    # Errors recorded by an earlier call stay in the table until their run is redone.
    for t in todo if not spec.overwrite else []:
        prev = folder_row(t.key_row(), t.folder)
        if prev is not None:
            rows[t.index] = prev

    # The engine first: a missing package or an unreachable scheduler writes nothing.
    in_process = spec.engine == "local" and spec.jobs == 1
    engine: _LocalEngine | _DaskEngine | None = None
    try:
        if todo and not in_process:
            engine = (
                _DaskEngine(spec.jobs, spec.scheduler)
                if spec.engine == "dask"
                else _LocalEngine(spec.jobs)
            )
    except BaseException:
        lock.release()
        raise
    stop = _Stop()
    n_run = 0
    finished: set[int] = set()
    try:
        if lock.fd is None:
            out.mkdir(parents=True, exist_ok=True)
            lock.acquire()
        if spec.overwrite:
            _clear(out)
        _write_spec(out, identity, tasks)
        clock = _Clock(out, t0)

        def ordered() -> list[dict[str, Any]]:
            return [rows[i] for i in sorted(rows)]

        def tables() -> tuple[Path, Path]:
            return write_tables(out, ordered(), tasks, clock.footer(n_run))

        tables()
        emit(SweepEvent("start", len(tasks), n_skipped))
        stop.install()
        if in_process:
            stop.raise_on_abort = True
            for t in todo:
                if stop.stopping:
                    break
                try:
                    row = execute_run(t)
                except KeyboardInterrupt:  # a second signal: the run is left unfinished
                    break
                rows[t.index] = row
                finished.add(t.index)
                n_run += 1
                tables()
                emit(SweepEvent("run", len(tasks), n_skipped + n_run, row))
        elif engine is not None:

            def on_row(t: RunTask, row: dict[str, Any]) -> None:
                nonlocal n_run
                rows[t.index] = row
                finished.add(t.index)
                n_run += 1
                tables()
                emit(SweepEvent("run", len(tasks), n_skipped + n_run, row))

            aborted = _run_pool(engine, todo, stop, on_row, emit, len(tasks))
            if not aborted:
                engine.close()
            engine = None
    except BaseException:
        if engine is not None:  # an exception escaped: stop the workers first
            engine.abort()
        lock.release()
        raise
    finally:
        stop.restore()
    # After an interrupt: a run started but not finished leaves no stale error row behind.
    for t in todo:
        if t.index not in finished and t.index in rows:
            if folder_row(t.key_row(), t.folder) is None:
                rows.pop(t.index, None)
    final = [rows[i] for i in sorted(rows)]
    clock.save(n_run, stop.signal)
    csv_path, md_path = write_tables(out, final, tasks, clock.footer(n_run))
    n_errors = sum(1 for r in final if r.get("status") == "error")
    lock.release()
    emit(SweepEvent("end", len(tasks), len(final)))
    return SweepResult(
        out=out,
        rows=final,
        n_total=len(tasks),
        n_skipped=n_skipped,
        n_run=n_run,
        n_errors=n_errors,
        n_missing=len(tasks) - len(final),
        wall_time_s=time.perf_counter() - t0,
        interrupted=stop.signal,
        results_csv=csv_path,
        summary_md=md_path,
    )


class _Clock:
    """Wall time of this call and of the earlier calls on the same folder (``sweep_log.json``)."""

    def __init__(self, out: Path, t0: float):
        self.path = out / "sweep_log.json"
        self.t0 = t0
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S")
        try:
            log_doc = json.loads(self.path.read_text())
            self.calls: list[dict[str, Any]] = list(log_doc["calls"])
        except (OSError, ValueError, KeyError, TypeError):
            self.calls = []

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def footer(self, n_run: int) -> str:
        now = self.elapsed()
        before = sum(float(c.get("wall_time_s", 0.0)) for c in self.calls)
        n = len(self.calls) + 1
        return (
            f"Sweep wall time: {before + now:.1f} s over {n} call{'s' if n > 1 else ''} "
            f"of `sweep`; this one {now:.1f} s for {n_run} run{'s' if n_run != 1 else ''}."
        )

    def save(self, n_run: int, interrupted: str | None) -> None:
        entry = {
            "started": self.started,
            "wall_time_s": round(self.elapsed(), 3),
            "n_run": n_run,
            "interrupted": interrupted,
        }
        atomic_write(self.path, json.dumps({"calls": [*self.calls, entry]}, indent=1) + "\n")


def _run_pool(
    engine: _LocalEngine | _DaskEngine,
    todo: list[RunTask],
    stop: _Stop,
    on_row: Callable[[RunTask, dict[str, Any]], None],
    emit: Callable[[SweepEvent], None],
    total: int,
) -> bool:
    """Hand out runs to ``engine``, at most ``slots`` in flight, until done or stopped;
    ``on_row`` gets each finished run. Returns whether the engine was aborted."""
    queue = list(reversed(todo))
    in_flight: dict[Any, RunTask] = {}
    told = False
    n_done = total - len(todo)
    while queue or in_flight:
        if stop.aborting:
            engine.abort()
            return True
        if stop.stopping and not told:
            told = True
            emit(
                SweepEvent(
                    "stopping",
                    total,
                    n_done,
                    message=f"{stop.signal}: no new runs; waiting for {len(in_flight)} "
                    "running (signal again to abort them)",
                )
            )
        while queue and not stop.stopping and len(in_flight) < engine.slots:
            t = queue.pop()
            in_flight[engine.submit(t)] = t
        if not in_flight:
            break
        broken = False
        for fut in engine.wait(set(in_flight), _POLL_S):
            t = in_flight.pop(fut)
            try:
                row = engine.result(fut)
            except Exception as exc:  # the worker died (not the run raising)
                broken = True
                done = read_result(t.folder)
                if done is not None:
                    row = _result_row(t.key_row(), done)
                else:
                    text = f"worker failed: {type(exc).__name__}: {exc}"
                    atomic_write(Path(t.folder) / "error.txt", text + "\n")
                    row = _error_row(t.key_row(), text)
            n_done += 1
            on_row(t, row)
        if broken:
            engine.restart_if_broken()
    return False
