"""The ``explore-slam`` command line (Typer). Logging, progress and tables live here only.

Heavy modules are imported inside the commands so that ``--help`` is instant. Bad input
(any :class:`~explore_slam.errors.ExploreSlamError`) prints one line on stderr and exits 2;
anything else is a bug and exits 1.
"""

from __future__ import annotations

import logging
import sys
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from explore_slam.errors import ConfigError, ExploreSlamError

#: The names of ``config.PLANNERS``, for the help texts (spelt out so that ``--help`` need
#: not import the config; a test holds them equal).
PLANNER_NAMES = "dfs, sf, bfs, cost"

if TYPE_CHECKING:
    from explore_slam.config import RunConfig

app = typer.Typer(
    name="explore-slam",
    help="Run, watch and analyse local map-based exploration of unknown 2D worlds.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
worlds_app = typer.Typer(help="List and render worlds.", invoke_without_command=True)
config_app = typer.Typer(help="Show the configuration.", no_args_is_help=True)
app.add_typer(worlds_app, name="worlds")
app.add_typer(config_app, name="config")

ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="YAML config file (see `config dump`).")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override one setting, e.g. --set sensor.max_range_m=8 (repeatable)."
    ),
]


def _err(message: str) -> None:
    """One line on stderr: ``error: message`` (line breaks in ``message`` become spaces)."""
    one_line = " ".join(part.strip() for part in str(message).splitlines() if part.strip())
    typer.echo(f"error: {one_line}", err=True)


def _parse_pose(text: str) -> tuple[float, float, float]:
    message = f"--start-pose expects x,y,theta in metres and radians, got '{text}'"
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(message) from None
    if len(values) != 3:
        raise ConfigError(message)
    return (values[0], values[1], values[2])


def _build_config(config: Path | None, sets: list[str] | None, **fields: Any) -> RunConfig:
    from explore_slam.config import build_config

    return build_config(config, sets or [], **fields)


#: Top-level settings that ``sweep``, ``soak`` and ``bench`` set for every run themselves,
#: each with the option that sets it, or (no option) what the verb always uses. A ``--set``
#: of one of them would be silently replaced, so :func:`_refuse_own_sets` refuses it.
SWEEP_OWN_KEYS: dict[str, str] = {
    "world": "--world",
    "start": "--starts",
    "start_pose": "--starts",
    "planner": "--planners",
    "seed": "--seeds",
    "noise": "--noise",
}
SOAK_OWN_KEYS: dict[str, str] = {
    "world": "--worlds",
    "start": "each world's first start",
    "start_pose": "each world's first start",
    "planner": "--planners",
    "seed": "--seed0",
    "noise": "--noise",
}
BENCH_OWN_KEYS: dict[str, str] = {
    "world": "--sizes",
    "start": "start 1 of every campus",
    "start_pose": "start 1 of every campus",
    "planner": "--planners",
    "seed": "--seed",
    "noise": "noise default",
}


def _refuse_own_sets(verb: str, sets: list[str] | None, own: dict[str, str]) -> None:
    """Raise :class:`ConfigError` for the first ``--set`` whose top-level key ``verb`` sets
    itself (``own``: key -> the option that sets it, or what the verb always uses).

    Items without ``=`` are left to the config parser, which refuses them with its own message.
    """
    for item in sets or []:
        if "=" not in item:
            continue
        parts = [p for p in item.split("=", 1)[0].strip().split(".") if p]  # as apply_overrides
        if not parts or parts[0] not in own:
            continue
        by = own[parts[0]]
        if by.startswith("--"):
            raise ConfigError(f"--set {item.strip()} conflicts with {by}; use {by}")
        raise ConfigError(f"--set {item.strip()} conflicts with {verb}, which always uses {by}")


def _number_text(value: Any, fmt: str) -> str:
    """``value`` formatted, or ``n/a`` where a metric is undefined (``None`` in result.json)."""
    return "n/a" if value is None else format(value, fmt)


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _dask_logging(verbose: bool) -> None:
    """Dask's loggers follow ``-v`` like ours: importing ``distributed`` sets its loggers to
    INFO, and with our handler on the root logger its scheduler and nanny lines would
    reach stderr even under ``-q``. Without ``distributed`` the sweep says what to install."""
    try:
        import distributed  # noqa: F401  (imported for its logging set-up, then overruled)
    except ImportError:
        return
    logging.getLogger("distributed").setLevel(logging.INFO if verbose else logging.WARNING)


# ---------------------------------------------------------------------- run
@app.command()
def run(
    world: Annotated[
        str | None,
        typer.Option(
            "--world",
            "-w",
            help="Shipped world name, map_server YAML, procedural spec or houseexpo:FILE.json.",
        ),
    ] = None,
    start: Annotated[
        int | None, typer.Option("--start", "-s", help="Start index in the world, from 1.")
    ] = None,
    start_pose: Annotated[
        str | None, typer.Option("--start-pose", help="Start pose x,y,theta (m, m, rad).")
    ] = None,
    planner: Annotated[
        str | None, typer.Option("--planner", "-p", help=f"One of: {PLANNER_NAMES}.")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed (>= 0).")] = None,
    noise: Annotated[
        str | None, typer.Option("--noise", help="default, or off for exact odometry and ranges.")
    ] = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder to write.")] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing run folder.")
    ] = False,
    save: Annotated[
        Path | None, typer.Option("--save", help="Write the Rerun recording to FILE.rrd.")
    ] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Stream to a new Rerun viewer.")] = False,
    connect: Annotated[
        str | None,
        typer.Option(
            "--connect",
            help="Stream to a running Rerun viewer (gRPC URL; 'default' for the local one).",
        ),
    ] = None,
    serve: Annotated[
        bool, typer.Option("--serve", help="Serve the recording to a web viewer.")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress.")] = False,
) -> None:
    """Explore one world from one start with one planner and write the run folder."""
    _setup_logging(verbose)
    fields: dict[str, Any] = {"world": world, "planner": planner, "seed": seed, "noise": noise}
    if start_pose is not None:
        fields["start_pose"] = list(_parse_pose(start_pose))
        fields["start"] = start
    elif start is not None:
        fields["start"] = start
    cfg = _build_config(config, sets, **fields)
    from explore_slam.experiment import check_run_folder, write_run_folder
    from explore_slam.experiment import run as run_experiment
    from explore_slam.world import load_world

    if out is not None:
        check_run_folder(out, overwrite)
    if save is not None and save.suffix != ".rrd":
        raise ConfigError(f"--save expects a FILE.rrd path, got '{save}'")
    w = load_world(cfg.world)
    from explore_slam.runner import warm_up

    warm_up()  # load the compiled kernels now, not inside the first decision step
    observers: list[Any] = []
    rec_observer = _rerun_observer(cfg, w, save, spawn, connect, serve)
    if rec_observer is not None:
        observers.append(rec_observer)
    if not quiet:
        observers.append(_ProgressObserver(cfg))
    try:
        on_setup = rec_observer.bind_experiment if rec_observer is not None else None
        res = run_experiment(cfg, observers=observers, world=w, on_setup=on_setup)
    finally:
        for ob in observers:
            close = getattr(ob, "close", None)
            if close is not None:
                close()
    if out is not None:
        write_run_folder(res, out, overwrite=overwrite)
    if not quiet:
        _print_summary(res.result, out)


def _rerun_observer(
    cfg: Any, world: Any, save: Path | None, spawn: bool, connect: str | None, serve: bool
) -> Any:
    if save is None and not spawn and connect is None and not serve:
        return None
    try:
        from explore_slam.viz.rerun import RerunObserver
    except ImportError as exc:  # pragma: no cover - rerun-sdk is a core dependency
        raise ConfigError(f"Rerun logging is not available: {exc}") from None
    return RerunObserver.create(cfg, world, save=save, spawn=spawn, connect=connect, serve=serve)


class _ProgressObserver:
    """A one-line live display of the run (steps, nodes, coverage)."""

    def __init__(self, cfg: Any):
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            SpinnerColumn(),
            TextColumn(f"[bold]{cfg.planner}[/] {cfg.world}"),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            transient=True,
            redirect_stderr=False,
        )
        self.task = self.progress.add_task("run", total=cfg.explorer.max_steps, info="")
        self.progress.start()

    def on_start(self, strategy: Any) -> None:
        # A budget left unset is known once the run has scaled it to the world.
        self.progress.update(self.task, total=strategy.cfg.explorer.max_steps)

    def on_step(self, step: Any, strategy: Any) -> None:
        self.progress.update(
            self.task,
            completed=step.step + 1,
            info=(
                f"step {step.step + 1}  nodes {strategy.n_nodes}  loops {strategy.n_loop_closures}"
            ),
        )

    def on_move(self, step: Any, strategy: Any) -> None: ...

    def on_finish(self, outcome: Any, strategy: Any) -> None:
        self.close()

    def close(self) -> None:
        self.progress.stop()


def _print_summary(result: dict[str, Any], out: Path | None) -> None:
    from rich.console import Console
    from rich.table import Table

    r = result
    t = Table(title=f"{r['planner']} on {r['world']} (start {r['start']}, seed {r['seed']})")
    t.add_column("metric")
    t.add_column("value", justify="right")
    dt = result["decision_time_s"]
    rows = [
        ("status", f"{result['status']} ({result['reason']})"),
        ("measurements", str(result["n_measurements"])),
        ("nodes", str(result["n_nodes"])),
        ("loop closures", str(result["n_loop_closures"])),
        (
            "travel",
            f"{result['travel_distance_m']:.1f} m = {result['travel_distance_cells']:.0f} cells",
        ),
        ("coverage", f"{result['coverage']:.4f}"),
        (
            "map accuracy (all / occupied / free)",
            " / ".join(
                _number_text(result.get(k), ".4f")
                for k in ("map_accuracy", "map_accuracy_occupied", "map_accuracy_free")
            ),
        ),
        (
            "ATE (SLAM / odometry)",
            f"{result['ate_rmse_m']:.3f} / {result['odometry_ate_rmse_m']:.3f} m",
        ),
        (
            "decision time min/avg/max",
            f"{dt['min'] * 1e3:.1f} / {dt['mean'] * 1e3:.1f} / {dt['max'] * 1e3:.1f} ms",
        ),
        (
            "  avg slam / map / planning",
            " / ".join(
                f"{result[f'{p}_time_s']['mean'] * 1e3:.1f}" for p in ("slam", "map", "planning")
            )
            + " ms",
        ),
        (
            "  avg laser odometry while driving",
            f"{result.get('odometry_time_s', {}).get('mean', 0.0) * 1e3:.1f} ms a leg",
        ),
        ("frontier left (reachable cells)", str(result["remaining_frontier_cells"])),
        ("contacts / legs stopped short", f"{result['contacts']} / {result['n_blocked']}"),
        ("wall time", f"{result['wall_time_s']:.1f} s"),
    ]
    if out is not None:
        rows.append(("run folder", str(out)))
    for k, v in rows:
        t.add_row(k, v)
    Console().print(t)


# ------------------------------------------------------------------- worlds
@worlds_app.callback()
def worlds_list(ctx: typer.Context) -> None:
    """List the shipped worlds with their size, free area and starts."""
    if ctx.invoked_subcommand is not None:
        return
    from rich.console import Console
    from rich.table import Table

    from explore_slam.world import load_world, shipped_worlds

    t = Table(title="worlds")
    for col in ("name", "cells", "size (m)", "resolution (m)", "free area (m²)", "starts"):
        t.add_column(col, justify="left" if col == "name" else "right")
    for name in shipped_worlds():
        w = load_world(name)
        rows, cols = w.occupied.shape
        t.add_row(
            name,
            f"{cols} x {rows}",
            f"{w.size_m[0]:.1f} x {w.size_m[1]:.1f}",
            f"{w.resolution:g}",
            f"{w.free_area_m2:.1f}",
            str(len(w.starts)),
        )
    Console().print(t)


@worlds_app.command("show")
def worlds_show(
    name: Annotated[str, typer.Argument(help="Shipped world name or map_server YAML.")],
    png: Annotated[Path, typer.Option("--png", help="PNG file to write.")],
    scale: Annotated[int, typer.Option("--scale", min=1, max=16, help="Pixels per cell.")] = 2,
) -> None:
    """Render one world to a PNG with its starts marked and numbered."""
    from explore_slam.viz.render import render_world_png
    from explore_slam.world import load_world

    w = load_world(name)
    render_world_png(w, png, scale=scale)
    typer.echo(f"wrote {png}")


# ------------------------------------------------------------------- config
@config_app.command("dump")
def config_dump(config: ConfigOpt = None, sets: SetOpt = None) -> None:
    """Print the configuration (defaults, then --config, then --set) as YAML."""
    cfg = _build_config(config, sets)
    typer.echo(cfg.to_yaml(), nl=False)


# -------------------------------------------------------------------- sweep
@app.command()
def sweep(
    world: Annotated[
        str,
        typer.Option(
            "--world",
            "-w",
            help="Worlds, comma-separated: names, YAML paths, specs (rooms:seed=3, "
            "houseexpo:FILE.json) or folders (every world YAML in them, sorted by name).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Sweep folder to write.")],
    starts: Annotated[
        str, typer.Option("--starts", help="all, or start indices from 1: 1,3,5 or 1-7.")
    ] = "all",
    planners: Annotated[
        str, typer.Option("--planners", help=f"Planners, comma-separated, of: {PLANNER_NAMES}.")
    ] = "dfs,sf",
    seeds: Annotated[str, typer.Option("--seeds", help="Seeds: 0-2 or 0,4.")] = "0",
    noise: Annotated[
        str, typer.Option("--noise", help="default, or off for exact odometry and ranges.")
    ] = "default",
    config: ConfigOpt = None,
    sets: SetOpt = None,
    jobs: Annotated[
        int | None, typer.Option("--jobs", "-j", min=1, help="Parallel runs (default: cores).")
    ] = None,
    engine: Annotated[str, typer.Option("--engine", help="local or dask.")] = "local",
    scheduler: Annotated[
        str | None, typer.Option("--scheduler", help="Dask scheduler address (--engine dask).")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace a sweep folder holding another sweep.")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress.")] = False,
) -> None:
    """Run every combination of worlds x starts x planners x seeds (resumable), then write
    results.csv and summary.md (the paper's Tables 2 and 3)."""
    import os

    from explore_slam.sweep import (
        SweepSpec,
        parse_int_list,
        parse_name_list,
        spec_config_data,
    )
    from explore_slam.sweep import sweep as run_sweep

    _setup_logging(verbose)
    if engine == "dask":
        _dask_logging(verbose)
    _refuse_own_sets("sweep", sets, SWEEP_OWN_KEYS)
    if noise not in ("default", "off"):
        raise ConfigError(f"--noise expects default or off, got '{noise}'")
    if engine not in ("local", "dask"):
        raise ConfigError(f"--engine expects local or dask, got '{engine}'")
    start_list: Any = (
        "all"
        if starts.strip().lower() == "all"
        else parse_int_list(starts, "--starts", "1-3 or 1,4 (or all)")
    )
    if start_list != "all" and 0 in start_list:
        raise ConfigError("--starts counts from 1")
    spec = SweepSpec(
        worlds=parse_name_list(world, "--world"),
        starts=start_list,
        planners=parse_name_list(planners, "--planners"),
        seeds=parse_int_list(seeds, "--seeds"),
        noise=noise,  # type: ignore[arg-type]
        config_data=spec_config_data(config, sets or []),
        out=out,
        jobs=jobs if jobs is not None else max(1, os.cpu_count() or 1),
        engine=engine,  # type: ignore[arg-type]
        scheduler=scheduler,
        overwrite=overwrite,
    )
    display = None if quiet else _SweepProgress()
    try:
        res = run_sweep(spec, on_event=display.on_event if display is not None else None)
    finally:
        if display is not None:
            display.close()
    typer.echo(
        f"{len(res.rows) - res.n_errors} of {res.n_total} runs finished "
        f"({res.n_run} now, {res.n_skipped} before), {res.n_errors} failed; "
        f"wall time {res.wall_time_s:.1f} s"
    )
    typer.echo(f"wrote {res.results_csv} and {res.summary_md}")
    if res.interrupted is not None:
        import signal

        _err(f"interrupted by {res.interrupted}: {res.n_missing} runs left; rerun to finish")
        sys.exit(128 + int(signal.Signals[res.interrupted]))  # 130 SIGINT, 143 SIGTERM
    if res.n_errors:
        for r in res.rows:
            if r.get("status") == "error":
                _err(f"{r['folder']}: {r['error']}")
        _err(f"{res.n_errors} runs failed (tracebacks in their error.txt); rerun to retry them")
        sys.exit(1)


class _SweepProgress:
    """A rich progress bar over the runs of a sweep."""

    def __init__(self) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("[bold]sweep[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
            redirect_stderr=False,
        )
        self.task: Any = None

    def on_event(self, ev: Any) -> None:
        if ev.kind == "start":
            self.progress.start()
            self.task = self.progress.add_task(
                "sweep", total=ev.total, completed=ev.done, info=f"{ev.done} already finished"
            )
        elif ev.kind == "run" and self.task is not None:
            r = ev.row
            info = f"{r['folder']}: {r['status']}"
            if r.get("status") == "error":
                info += f" ({r['error']})"[:80]
            self.progress.update(self.task, completed=ev.done, info=info)
        elif ev.kind == "stopping":
            self.progress.console.print(f"[yellow]{ev.message}[/]")

    def close(self) -> None:
        self.progress.stop()


# -------------------------------------------------------------------- bench
@app.command()
def bench(
    kernels: Annotated[
        bool, typer.Option("--kernels", help="Only the per-kernel medians.")
    ] = False,
    repeats: Annotated[
        int, typer.Option("--repeats", min=5, help="Timed repeats per kernel.")
    ] = 200,
    sizes: Annotated[
        str, typer.Option("--sizes", help="Campus sizes (area multiples): 1,4,16,64.")
    ] = "1,4,16,64",
    planners: Annotated[
        str, typer.Option("--planners", help=f"Planners, comma-separated, of: {PLANNER_NAMES}.")
    ] = "dfs,sf",
    seed: Annotated[int, typer.Option("--seed", min=0, help="Run seed (noise on).")] = 0,
    jobs: Annotated[
        int,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="Parallel runs (default 1: a run beside another is timed under its load).",
        ),
    ] = 1,
    case_s: Annotated[
        float,
        typer.Option(
            "--case-s",
            min=0.0,
            help="Run each case again until its runs add up to this many seconds (at most "
            "9 runs; a step's time is its median over them); 0: once.",
        ),
    ] = 60.0,
    sets: SetOpt = None,
    rerun: Annotated[
        bool,
        typer.Option(
            "--rerun", help="Only the wall time of a corridor run with and without --save."
        ),
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write bench.json here (default ./bench.json).")
    ] = None,
) -> None:
    """Benchmarks: per-kernel medians and, without --kernels, the scaling benchmark
    (DFS and SF on campus worlds of growing area); --rerun measures logging's cost."""
    import json
    import time

    from rich.console import Console
    from rich.table import Table

    from explore_slam.bench import kernel_medians

    _refuse_own_sets("bench", sets, BENCH_OWN_KEYS)
    if out is not None and (out.is_dir() or not out.parent.is_dir()):
        raise ConfigError(f"--out expects a file in an existing folder, got '{out}'")
    console = Console()
    if not console.is_terminal:  # piped to a file: room for the whole table
        console = Console(width=max(console.width, 120))
    doc: dict[str, Any] = {}
    if rerun:
        from explore_slam.bench import logging_overhead

        with console.status("corridor dfs, plain and with --save, alternating ..."):
            rec = logging_overhead(repeats=5)
        t = Table(title="Rerun logging (corridor, start 1, dfs, default noise; medians of 5)")
        for col in ("steps", "plain (s)", "with --save (s)", "ratio", ".rrd size (MB)"):
            t.add_column(col, justify="right")
        t.add_row(
            str(rec["n_steps"]),
            f"{rec['plain_s']:.3f}",
            f"{rec['logged_s']:.3f}",
            f"{rec['ratio']:.3f}",
            f"{rec['rrd_bytes'] / 1e6:.2f}",
        )
        console.print(t)
        doc["rerun"] = rec
        if out is not None:
            out.write_text(json.dumps(doc, indent=2) + "\n")
        return
    if not kernels:
        from explore_slam.sweep import parse_int_list, parse_name_list

        size_list = parse_int_list(sizes, "--sizes")
        planner_list = parse_name_list(planners, "--planners")
        t0 = time.perf_counter()
        records = _bench_scaling(console, size_list, planner_list, seed, jobs, sets or [], case_s)
        doc["scaling"] = {
            "sizes": size_list,
            "planners": planner_list,
            "seed": seed,
            "case_s": case_s,
            "wall_time_s": time.perf_counter() - t0,
            "runs": records,
        }
        _print_scaling(console, records)
    medians = kernel_medians(repeats=repeats)
    t = Table(title=f"kernel medians ({repeats} repeats)")
    t.add_column("kernel")
    t.add_column("median (ms)", justify="right")
    t.add_column("target (ms)", justify="right")
    for name, (ms, target) in medians.items():
        t.add_row(name, f"{ms:.3f}", f"{target:g}")
    console.print(t)
    doc["kernels_ms"] = {k: v[0] for k, v in medians.items()}
    if out is None and not kernels:
        out = Path("bench.json")
    if out is not None:
        try:
            out.write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as exc:
            raise ExploreSlamError(f"cannot write {out}: {exc.strerror}") from None
        typer.echo(f"wrote {out}")


def _bench_scaling(
    console: Any,
    sizes: list[int],
    planners: list[str],
    seed: int,
    jobs: int,
    sets: list[str],
    case_s: float,
) -> list[dict[str, Any]]:
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from explore_slam.bench import scaling_benchmark

    with Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        redirect_stderr=False,
    ) as progress:
        tasks = {
            (s, p): progress.add_task(f"campus x{s} {p}", info="waiting")
            for s in sorted(set(sizes), reverse=jobs > 1)
            for p in planners
        }

        plain = not console.is_terminal  # no live display: one line now and then instead

        def on_progress(kind: str, payload: Any) -> None:
            if kind == "step":
                s, p, step, nodes = payload
                progress.update(tasks[(s, p)], info=f"step {step}, nodes {nodes}")
                if plain and step % 100 == 1 and step > 1:
                    console.print(f"campus x{s} {p}: step {step}, nodes {nodes}")
            elif kind == "share":
                s, p, runs = payload
                info = f"{runs} runs; the rest after the other cases"
                if plain:
                    console.print(f"campus x{s} {p}: {info}")
                progress.update(tasks[(s, p)], info=info)
            else:
                r = payload
                if plain:
                    console.print(
                        f"campus x{r['scale']} {r['planner']}: {r['status']}, "
                        f"{r['n_steps']} steps in {r['wall_time_s']:.1f} s ({_runs(r)})"
                    )
                progress.update(
                    tasks[(r["scale"], r["planner"])],
                    info=f"{r['status']}: {r['n_steps']} steps in {r['wall_time_s']:.1f} s"
                    f" ({_runs(r)})",
                )
                progress.stop_task(tasks[(r["scale"], r["planner"])])

        return scaling_benchmark(sizes, planners, seed, jobs, sets, on_progress, case_s)


def _runs(record: dict[str, Any]) -> str:
    """How many runs a scaling case had, in words."""
    n = int(record.get("case_runs", 1))
    return f"{n} run" if n == 1 else f"{n} runs"


def _part_ms(record: dict[str, Any], part: str) -> str:
    """The median of one part of the decision time in a scaling record, ms (or a dash)."""
    stats = record.get(f"{part}_time_s")
    return "–" if not stats else f"{stats['median'] * 1e3:.1f}"


def _print_scaling(console: Any, records: list[dict[str, Any]]) -> None:
    from rich import box
    from rich.table import Table

    t = Table(
        title="scaling: decision time per step on campus worlds (noise on)",
        box=box.SIMPLE_HEAD,
        caption="runs: runs of the case, each step's time the median over them; "
        "q4/q1: median of the last quarter of steps over the first; "
        "med/x1: median over the same planner's at x1; slam, map, plan: medians of the parts "
        "of the decision time, ms; odom: median laser odometry while driving a leg (no part "
        "of the decision), ms; peak MB: the run's peak resident memory",
    )
    for col in ("size", "planner", "status", "cov.", "nodes", "steps", "runs"):
        t.add_column(col, justify="left" if col in ("planner", "status") else "right")
    for col in ("med ms", "slam", "map", "plan", "odom", "p95 ms", "max ms", "q4/q1", "med/x1"):
        t.add_column(col, justify="right")
    t.add_column("peak MB", justify="right")
    for r in records:
        dt = r["decision_time_s"]
        ratio = r.get("median_ratio")
        t.add_row(
            f"x{r['scale']}",
            r["planner"],
            r["status"],
            f"{r['coverage']:.3f}",
            str(r["n_nodes"]),
            str(r["n_steps"]),
            str(r.get("case_runs", 1)),
            f"{dt['median'] * 1e3:.1f}",
            *(_part_ms(r, p) for p in ("slam", "map", "planning", "odometry")),
            f"{dt['p95'] * 1e3:.1f}",
            f"{dt['max'] * 1e3:.1f}",
            f"{r['quarter_ratio']:.2f}",
            "–" if ratio is None else f"{ratio:.2f}",
            "–" if r.get("peak_rss_mb") is None else f"{r['peak_rss_mb']:.0f}",
        )
    console.print(t)


# --------------------------------------------------------------------- soak
@app.command()
def soak(
    worlds: Annotated[
        int, typer.Option("--worlds", "-n", min=1, help="Random procedural worlds to run.")
    ] = 200,
    planners: Annotated[
        str, typer.Option("--planners", help=f"Planners, comma-separated, of: {PLANNER_NAMES}.")
    ] = "dfs,sf",
    seed0: Annotated[
        int,
        typer.Option("--seed0", min=0, help="First world seed (worlds seed0.., run seed = it)."),
    ] = 0,
    noise: Annotated[
        str, typer.Option("--noise", help="default, or off for exact odometry and ranges.")
    ] = "default",
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, help="Worker processes.")] = 2,
    timeout: Annotated[
        float,
        typer.Option("--timeout", min=0.001, help="Seconds a run may take before it is a hang."),
    ] = 120.0,
    sets: SetOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write the soak report (JSON) here.")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress.")] = False,
) -> None:
    """Soak: every planner on N random procedural worlds, each run guarded by --timeout; a
    table of completed / budget_exhausted / stuck / crashed / hung runs, coverage and the runs
    in which the robot touched a wall. Exits 1 if any run crashed or hung."""
    import json

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from explore_slam.soak import soak as run_soak
    from explore_slam.sweep import parse_name_list

    _setup_logging(verbose)
    _refuse_own_sets("soak", sets, SOAK_OWN_KEYS)
    if out is not None and (out.is_dir() or not out.parent.is_dir()):
        raise ConfigError(f"--out expects a file in an existing folder, got '{out}'")
    planner_list = parse_name_list(planners, "--planners")
    console = Console()
    progress = Progress(
        TextColumn("[bold]soak[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=console,
        redirect_stderr=False,
        disable=quiet,
    )
    task = progress.add_task("soak", total=worlds * len(planner_list), info="")

    def on_run(r: Any, done: int, total: int) -> None:
        progress.update(task, completed=done, info=f"{r.planner} {r.spec}: {r.status}")

    with progress:
        report = run_soak(
            worlds, planner_list, seed0, noise, jobs, timeout, sets or [], on_run=on_run
        )
    _print_soak(console, report)
    if out is not None:
        out.write_text(json.dumps(report.to_dict(), indent=2) + "\n")
        typer.echo(f"wrote {out}")
    counts = report.counts()
    if counts["crashed"] or counts["hung"]:
        _err(f"{counts['crashed']} runs crashed and {counts['hung']} hung (listed above)")
        sys.exit(1)


def _print_soak(console: Any, report: Any) -> None:
    from rich.table import Table

    from explore_slam.soak import STATUSES, TARGET_COMPLETE

    t = Table(
        title=(
            f"soak: {report.n_worlds} random worlds from seed {report.seed0}, noise "
            f"{report.noise}, {report.jobs} jobs, timeout {report.budget_s:g} s, "
            f"{report.wall_time_s:.0f} s"
        )
    )
    t.add_column("planner")
    for col in (*STATUSES, "complete %", "coverage min", "p5", "median", "contacts"):
        t.add_column(col, justify="right")

    def fmt(v: float | None) -> str:
        return "–" if v is None else f"{v:.4f}"

    for p in [*report.planners, None]:
        c, cov = report.counts(p), report.coverage_stats(p)
        t.add_row(
            p or "all",
            *(str(c[s]) for s in STATUSES),
            f"{100 * report.complete_fraction(p):.1f}",
            fmt(cov["min"]),
            fmt(cov["p5"]),
            fmt(cov["median"]),
            str(len(report.touching(p))),
        )
    console.print(t)
    fails = report.failures()
    if fails:
        f = Table(title=f"{len(fails)} runs that did not complete")
        for col in ("world", "spec", "planner", "status", "coverage", "reason"):
            f.add_column(col, justify="right" if col == "coverage" else "left")
        for r in fails:
            f.add_row(r.world, r.spec, r.planner, r.status, fmt(r.coverage), r.reason)
        console.print(f)
    touched = report.touching()
    if touched:
        f = Table(title=f"{len(touched)} runs in which the robot touched a wall")
        for col in ("world", "spec", "planner", "status", "contacts"):
            f.add_column(col, justify="right" if col == "contacts" else "left")
        for r in touched:
            f.add_row(r.world, r.spec, r.planner, r.status, str(r.contacts))
        console.print(f)
    c = report.counts()
    met = report.meets_targets()
    console.print(
        f"targets (0 hangs, 0 crashes, 0 runs with contacts, >= {100 * TARGET_COMPLETE:g}% "
        "complete): "
        + ("[green]met[/]" if met else "[red]not met[/]")
        + f" — {c['hung']} hung, {c['crashed']} crashed, {len(touched)} with contacts, "
        f"{100 * report.complete_fraction():.1f}% complete"
    )


# --------------------------------------------------------------------- view
@app.command()
def view(
    file: Annotated[Path, typer.Argument(help="A Rerun recording, FILE.rrd.")],
) -> None:
    """Open a recording (from `run --save FILE.rrd`) in the Rerun viewer."""
    import subprocess

    if file.suffix != ".rrd":
        raise ExploreSlamError(f"view expects a FILE.rrd recording, got '{file}'")
    if not file.is_file():
        raise ExploreSlamError(f"recording not found: {file}")
    # The viewer bundled with rerun-sdk, so its version matches the logging SDK's.
    code = subprocess.call([sys.executable, "-m", "rerun", str(file)])
    if code != 0:
        raise ExploreSlamError(f"the Rerun viewer exited with code {code}")


# ------------------------------------------------------------------- report
@app.command()
def report(
    sweep_dir: Annotated[Path, typer.Argument(help="A sweep folder (from `sweep --out DIR`).")],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Folder for report.md and its PNGs (default DIR/report)."),
    ] = None,
) -> None:
    """Write report.md (the paper's tables beside ours, a verdict per claim) and its figures
    (decision time per step, final maps, coverage vs travel, ATE and map accuracy) as PNGs."""
    from explore_slam.report import require_matplotlib, write_report

    require_matplotlib()  # one line naming the extra to install, exit 2
    rep = write_report(sweep_dir, out)
    counts = {True: 0, False: 0, None: 0}
    for v in rep.verdicts:
        counts[v.holds] += 1
    typer.echo(
        f"wrote {rep.markdown_path} and {len(rep.figures)} figures; claims: {counts[True]} hold, "
        f"{counts[False]} do not, {counts[None]} undecided"
    )


def _parser_exceptions() -> tuple[
    tuple[type[BaseException], ...], tuple[type[BaseException], ...], tuple[type[Exception], ...]
]:
    """The (exit, abort, usage-error) exception classes of the command-line parser.

    Typer >= 0.22 vendors Click: its exceptions derive from ``typer.TyperException`` and are not
    Click's, and Click need not be installed. Older Typers raise Click's own. Catch both.
    """
    exits: list[type[BaseException]] = [typer.Exit]
    aborts: list[type[BaseException]] = [typer.Abort]
    usage: list[type[Exception]] = []
    typer_exc = getattr(typer, "TyperException", None)
    if isinstance(typer_exc, type) and issubclass(typer_exc, Exception):
        usage.append(typer_exc)
    try:
        import click
    except ImportError:
        pass
    else:
        exits.append(click.exceptions.Exit)
        aborts.append(click.exceptions.Abort)
        usage.append(click.ClickException)
    return tuple(exits), tuple(aborts), tuple(usage)


def _usage_message(exc: Exception) -> str:
    """One line for a parser error (unknown option, bad value, missing argument ...)."""
    fmt = getattr(exc, "format_message", None)
    message = str(fmt() if callable(fmt) else exc)
    ctx = getattr(exc, "ctx", None)
    path = getattr(ctx, "command_path", None)
    return f"{message} (see '{path} --help')" if path else message


def main() -> None:
    """Entry point: one line and exit 2 for bad input, exit 1 for internal errors."""
    exits, aborts, usage = _parser_exceptions()
    try:
        code = app(prog_name="explore-slam", standalone_mode=False)
    except exits as exc:
        sys.exit(getattr(exc, "exit_code", 0))
    except aborts:
        _err("aborted")
        sys.exit(130)
    except usage as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            # A bare `explore-slam`: the help (Typer's rich help is already on stdout).
            help_text = str(getattr(exc, "format_message", lambda: "")())
            if help_text.strip():
                typer.echo(help_text, err=True)
        else:
            _err(_usage_message(exc))
        sys.exit(2)
    except ExploreSlamError as exc:
        _err(str(exc))
        sys.exit(2)
    except KeyboardInterrupt:
        _err("interrupted")
        sys.exit(130)
    except Exception as exc:  # a bug: say so, keep the traceback
        traceback.print_exc()
        _err(f"internal error: {type(exc).__name__}: {exc}")
        sys.exit(1)
    # Under standalone_mode=False a command's typer.Exit(code) comes back as the return value.
    if isinstance(code, int) and not isinstance(code, bool) and code != 0:
        sys.exit(code)


if __name__ == "__main__":
    main()
