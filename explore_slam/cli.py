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

import click
import typer

from explore_slam.errors import ConfigError, ExploreSlamError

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
    typer.echo(f"error: {message}", err=True)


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


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


# ---------------------------------------------------------------------- run
@app.command()
def run(
    world: Annotated[
        str | None, typer.Option("--world", "-w", help="Shipped world name or map_server YAML.")
    ] = None,
    start: Annotated[
        int | None, typer.Option("--start", "-s", help="Start index in the world, from 1.")
    ] = None,
    start_pose: Annotated[
        str | None, typer.Option("--start-pose", help="Start pose x,y,theta (m, m, rad).")
    ] = None,
    planner: Annotated[str | None, typer.Option("--planner", "-p", help="dfs or sf.")] = None,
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

    def on_start(self, strategy: Any) -> None: ...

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
        ("map accuracy", f"{result['map_accuracy']:.4f}"),
        (
            "ATE (SLAM / odometry)",
            f"{result['ate_rmse_m']:.3f} / {result['odometry_ate_rmse_m']:.3f} m",
        ),
        (
            "decision time min/avg/max",
            f"{dt['min'] * 1e3:.1f} / {dt['mean'] * 1e3:.1f} / {dt['max'] * 1e3:.1f} ms",
        ),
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


# -------------------------------------------------------------------- bench
@app.command()
def bench(
    kernels: Annotated[
        bool, typer.Option("--kernels", help="Only the per-kernel medians.")
    ] = False,
    repeats: Annotated[
        int, typer.Option("--repeats", min=5, help="Timed repeats per kernel.")
    ] = 200,
    out: Annotated[Path | None, typer.Option("--out", help="Write bench.json here.")] = None,
) -> None:
    """Benchmarks: per-kernel medians (and, without --kernels, the scaling benchmark)."""
    import json

    from rich.console import Console
    from rich.table import Table

    from explore_slam.bench import kernel_medians

    medians = kernel_medians(repeats=repeats)
    t = Table(title=f"kernel medians ({repeats} repeats)")
    t.add_column("kernel")
    t.add_column("median (ms)", justify="right")
    t.add_column("target (ms)", justify="right")
    for name, (ms, target) in medians.items():
        t.add_row(name, f"{ms:.3f}", f"{target:g}")
    Console().print(t)
    if out is not None:
        out.write_text(json.dumps({"kernels_ms": {k: v[0] for k, v in medians.items()}}, indent=2))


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


def main() -> None:
    """Entry point: one line and exit 2 for bad input, exit 1 for internal errors."""
    try:
        app(standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        _err("aborted")
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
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
