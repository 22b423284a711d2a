"""Experiments: one run from a config to a :class:`RunResult`, and its run folder.

``run(config)`` loads the world, builds the simulation and the strategy, drives the
explorer and computes every metric; ``write_run_folder`` writes the files of DESIGN.md
(``config.yaml``, ``result.json``, ``map.yaml`` + ``map.pgm``, ``steps.csv``), each
atomically, ``result.json`` last, so a folder with a ``result.json`` is a finished run.
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import gtsam
import numpy as np
import yaml

from explore_slam.config import TREE_PLANNERS, RunConfig
from explore_slam.errors import RunFolderError
from explore_slam.explorer import Explorer, Observer, Outcome, Step
from explore_slam.files import atomic_write
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN
from explore_slam.metrics import SeenMap, ate_rmse, finite_or_none, map_accuracies, time_stats
from explore_slam.sim.simulation import Simulation
from explore_slam.slam.frontend import FrontEnd
from explore_slam.strategies.base import PARTS, Strategy
from explore_slam.strategies.cost_frontier import CostFrontierStrategy
from explore_slam.strategies.frontier_graph import FrontierGraphStrategy
from explore_slam.strategies.local_tree import LocalTreeStrategy
from explore_slam.strategies.shortest_frontier import ShortestFrontierStrategy
from explore_slam.world import World, load_world, map_server_meta

#: Files of a run folder; ``result.json`` is written last and marks a finished run.
RUN_FILES = ("config.yaml", "steps.csv", "map.yaml", "map.pgm", "result.json")


@dataclass
class RunResult:
    """Everything a run produced: the result record, the step log and the final map."""

    config: RunConfig
    result: dict[str, Any]
    steps: list[dict[str, Any]]
    map_tristate: np.ndarray
    """Final estimated map, tri-state, aligned cell for cell with the world (row 0 = lowest y)."""
    world: World
    outcome: Outcome | None = None
    strategy: Strategy | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def status(self) -> str:
        return str(self.result["status"])


class _Metrics(Observer):
    """Per-step ground-truth metrics (coverage, true pose); the experiment's own observer."""

    def __init__(self, sim: Simulation, world: World, reachable: np.ndarray):
        self.sim = sim
        self.seen = SeenMap(world, reachable)
        self.rows: list[dict[str, Any]] = []
        self._done = 0
        self._true = sim.true_pose

    def on_step(self, step: Step, strategy: Strategy) -> None:
        # Coverage counts what the measurements saw: scans at arrivals, not those a strategy
        # takes along its legs to localise (they never enter its maps).
        for rec in self.sim.log[self._done :]:
            if not rec.along:
                self.seen.add(rec.true_pose, rec.scan)
                self._true = rec.true_pose
        self._done = len(self.sim.log)
        true = self._true
        est = strategy.estimate()
        a, d = step.arrival, step.decision
        self.rows.append(
            {
                "step": step.step,
                "arrival": a.kind,
                "node": a.node if a.node is not None else "",
                "decision": d.kind,
                "target": d.target if d.target is not None else "",
                "reason": d.reason,
                "goal_x": round(d.goal_xy[0], 4) if d.goal_xy else "",
                "goal_y": round(d.goal_xy[1], 4) if d.goal_xy else "",
                "path_length_m": round(d.path_length_m, 4),
                "decision_time_s": step.decision_time_s,
                **{f"{p}_time_s": step.parts_s.get(p, 0.0) for p in PARTS},
                "n_new_children": a.n_new_children,
                "n_retired": a.n_retired,
                "n_frontier_cells": a.n_frontier_cells,
                "n_segments": a.n_segments,
                "loop": a.loop,
                "loop_score": "" if math.isnan(a.loop_score) else round(a.loop_score, 4),
                "n_nodes": strategy.n_nodes,
                "est_x": round(est.x(), 4),
                "est_y": round(est.y(), 4),
                "est_theta": round(est.theta(), 5),
                "true_x": round(true.x(), 4),
                "true_y": round(true.y(), 4),
                "true_theta": round(true.theta(), 5),
                "coverage": round(self.seen.coverage(), 5),
                "distance_m": 0.0,
                "travel_m": round(self.sim.distance_m, 4),
                "contact": False,
                "blocked": False,
                "odometry_time_s": 0.0,
            }
        )

    def on_move(self, step: Step, strategy: Strategy) -> None:
        self.rows[-1]["distance_m"] = round(step.distance_m, 4)
        self.rows[-1]["contact"] = step.contact
        self.rows[-1]["blocked"] = step.blocked
        self.rows[-1]["odometry_time_s"] = step.odometry_time_s


def resolve_start(config: RunConfig, world: World) -> tuple[float, float, float]:
    """The start pose in the world's map frame, checked for room for the robot."""
    if config.start_pose is not None:
        pose = tuple(float(v) for v in config.start_pose)
    else:
        assert config.start is not None
        pose = world.start_pose(config.start)
    world.check_start(pose, config.motion.robot_radius_m)  # type: ignore[arg-type]
    return pose  # type: ignore[return-value]


#: How each planner of :data:`explore_slam.config.PLANNERS` is built from a run's config.
STRATEGIES: dict[str, Callable[[RunConfig], Strategy]] = {
    "dfs": lambda c: LocalTreeStrategy(c, np.random.default_rng([c.seed, 1])),
    "sf": ShortestFrontierStrategy,
    "bfs": lambda c: FrontierGraphStrategy(c, np.random.default_rng([c.seed, 1])),
    "cost": CostFrontierStrategy,
}


def make_strategy(config: RunConfig) -> Strategy:
    return STRATEGIES[config.planner](config)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("explore-slam", "gtsam", "numpy", "scipy", "opencv-python-headless", "rerun-sdk"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def run(
    config: RunConfig,
    observers: list[Observer] | None = None,
    world: World | None = None,
    on_setup: Callable[[Simulation, SeenMap], None] | None = None,
) -> RunResult:
    """Run one exploration and compute its metrics (the Python API of ``explore-slam run``).

    ``on_setup`` is called once, before the explorer starts, with the simulation and the
    coverage tracker: the only way for a viewer (``RerunObserver.bind_experiment``) to show
    the true pose, simulated time and coverage, which the explorer never sees.
    """
    t_start = time.perf_counter()
    world = world if world is not None else load_world(config.world)
    # The config the run uses, with what the world decides where the caller left it unset
    # (the map's resolution here, the budgets below); config.yaml records it.
    cfg = config.effective().model_copy(deep=True)
    if cfg.grid.resolution_m is None:
        cfg.grid.resolution_m = world.resolution
    start = resolve_start(cfg, world)
    start_pose = gtsam.Pose2(*start)
    rng = np.random.default_rng(cfg.seed)
    sim = Simulation(world, start_pose, cfg.sensor, cfg.motion, rng)
    # Coverage counts the free space the robot can reach through passages at least one map
    # cell wider on each side than its disc: an estimated map places a door's jambs to a cell,
    # so a narrower door may be closed in every map the robot can make of it.
    reachable = world.reachable_free(
        (start[0], start[1]), cfg.motion.robot_radius_m, passage_margin_m=world.resolution
    )
    # Budgets left unset scale with the space to explore.
    cfg.explorer = cfg.explorer.with_budgets(float(reachable.sum()) * world.resolution**2)
    metrics = _Metrics(sim, world, reachable)
    if on_setup is not None:
        on_setup(sim, metrics.seen)
    strategy = make_strategy(cfg)
    # The final map is exported world-aligned through the start pose; the completion check
    # looks at that very map.
    frame_pose = start_pose.inverse()
    strategy.export_frame = (world.frame, frame_pose)
    explorer = Explorer(
        strategy,
        sim,
        cfg.explorer,
        [metrics, *(observers or [])],
        robot_radius_m=cfg.motion.robot_radius_m,
        motion=cfg.motion,
    )
    outcome = explorer.run()

    final = strategy.final_map(world.frame, frame_pose)
    tri = final.tristate()
    true_poses = [r.true_pose for r in sim.arrivals]
    est = strategy.arrival_estimates()
    odo = strategy.odometry_estimates()
    n = min(len(true_poses), len(est))
    times = outcome.decision_times_s
    arrivals = [s.arrival.kind for s in outcome.steps]
    n_meas = (
        sum(1 for a in arrivals if a in ("start", "new"))
        if cfg.planner in TREE_PLANNERS
        else len(arrivals)
    )
    result: dict[str, Any] = {
        "world": cfg.world,
        "start": cfg.start if cfg.start_pose is None else list(start),
        "start_pose": list(start),
        "planner": cfg.planner,
        "seed": cfg.seed,
        "noise": cfg.noise,
        "status": outcome.status,
        "reason": outcome.reason,
        "remaining_frontier_cells": outcome.remaining_frontier_cells,
        "n_steps": len(outcome.steps),
        "n_measurements": n_meas,
        "n_scans": len(sim.log),
        "n_nodes": strategy.n_nodes,
        "n_loop_closures": strategy.n_loop_closures,
        "travel_distance_m": sim.distance_m,
        "travel_distance_cells": sim.distance_m / world.resolution,
        "coverage": metrics.seen.coverage(),
        "reachable_free_cells": int(reachable.sum()),
        "unreachable_free_cells": int((world.free & ~reachable).sum()),
        # map_accuracy, map_accuracy_occupied, map_accuracy_free: null where undefined
        **{k: finite_or_none(v) for k, v in map_accuracies(tri, world.occupied).items()},
        "ate_rmse_m": ate_rmse(est[:n], true_poses[:n]),
        "odometry_ate_rmse_m": ate_rmse(odo[:n], true_poses[:n]),
        "contacts": sim.contacts,
        "n_blocked": outcome.n_blocked,
        "dropped_segments": dict(sorted(strategy.dropped.items())),
        "retired_targets": dict(sorted(strategy.retired.items())),
        "decision_time_s": time_stats(times),
        **{f"{p}_time_s": time_stats(outcome.part_times_s(p)) for p in PARTS},
        "odometry_time_s": time_stats(outcome.odometry_times_s),
        "decision_times_s": times,
        "sim_time_s": sim.sim_time_s,
        "wall_time_s": time.perf_counter() - t_start,
        "versions": versions(),
    }
    frontend = getattr(strategy, "frontend", None)
    if isinstance(frontend, FrontEnd) and frontend.faults.active:
        # slam.corrupt_loop_fraction: the injected wrong matches, per kind (slam/faults.py)
        result.update(frontend.faults.log_summary())
    if isinstance(strategy, LocalTreeStrategy):
        result["node_states"] = strategy.node_states()
        result["loops"] = [lc.text for lc in strategy.loops]
    return RunResult(cfg, result, metrics.rows, tri, world, outcome, strategy)


# ------------------------------------------------------------------ run folders


def map_pgm_bytes(tristate: np.ndarray) -> bytes:
    """map_server image: 0 occupied, 254 free, 205 unknown; top row = highest y."""
    img = np.full(tristate.shape, 205, dtype=np.uint8)
    img[tristate == FREE] = 254
    img[tristate == OCCUPIED] = 0
    img[tristate == UNKNOWN] = 205
    ok, buf = cv2.imencode(".pgm", np.flipud(img))
    if not ok:
        raise RuntimeError("cannot encode the map as PGM")
    return bytes(buf.tobytes())


def steps_csv_text(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    if rows:
        w = csv.DictWriter(out, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return out.getvalue()


def check_run_folder(out: Path, overwrite: bool) -> None:
    """Refuse a folder that holds something else, or another run unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"output path exists and is not a folder: {out}")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RunFolderError(f"output folder {out} is not empty; pass --overwrite to replace it")


def write_run_folder(res: RunResult, out: str | Path, overwrite: bool = False) -> Path:
    """Write the run folder of DESIGN.md; ``result.json`` last, every file atomically."""
    out = Path(out)
    check_run_folder(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    stale = out / "result.json"
    if stale.exists():
        stale.unlink()
    world = res.world
    atomic_write(out / "config.yaml", res.config.to_yaml().encode())
    atomic_write(out / "steps.csv", steps_csv_text(res.steps).encode())
    atomic_write(out / "map.pgm", map_pgm_bytes(res.map_tristate))
    meta = map_server_meta("map.pgm", world.resolution, world.origin)
    atomic_write(out / "map.yaml", yaml.safe_dump(meta, sort_keys=False).encode())
    atomic_write(out / "result.json", (json.dumps(res.result, indent=2) + "\n").encode())
    return out
