"""Rerun logging of an exploration run: an explorer observer and the default blueprint.

:class:`RerunObserver` turns the explorer's events into logs on an explicit
``rr.RecordingStream`` (never the global one), on two timelines: ``step`` (the decision
step index, one value per decision) and, when the experiment binds the simulation clock,
``sim_time`` (simulated seconds). The entity tree is stable::

    world                      static Transform3D scale (1, -1, 1): y up on screen
    world/ground_truth         static image of the world (only read of the World)
    world/local_maps/<id>      dfs, bfs: one map of the atlas, placed by its frame's current
                               pose; its annotation context colours its members
    world/local_maps/<id>/<n>  the grid of member node n (its own scan), placed in the map
    world/global_map           sf, cost: the single global map
    world/frontiers/cells      frontier cells of the latest detection, one colour per segment
    world/frontiers/segments   their representative cells (Eq. 3)
    world/frontiers/chosen     cost: the cells of the frontier of lowest cost just chosen
    world/frontiers/blacklist  cost: the goals the robot failed to reach (never chosen again)
    world/tree/nodes           tree nodes, labelled by id, coloured visited/unvisited/retired
    world/tree/edges           parent -> child
    world/robot/true           true pose (only when the experiment binds it)
    world/robot/estimate       estimated pose
    world/robot/plan           the path of the decision
    world/trajectory/{true,estimate,odometry}
    world/loops                the loop sequence closed at this step (+ TextLog)
    world/covariance           2-sigma x-y ellipses of the visited nodes' poses
    metrics/{decision_time_ms,coverage,travel_distance_m,ate_m}
    events                     TextLog: nodes, moves, loops, retirements, merges

Frames: everything under ``world`` is in the world's map frame, metres. Estimate-frame
quantities (the estimate frame is the start node's frame) are placed with the start pose,
which is given (DESIGN.md), so they overlay the ground truth. A grid image maps pixel
``(col, row)`` to metres by a ``Transform3D`` (scale = resolution, translation = the
metric lower-left corner of its first cell); since row 0 of every grid is its lowest
``y`` and a 2D view draws ``y`` down, the ``world`` root flips ``y`` once and no array is
ever flipped.

A merged map is shown as its member grids (the known part of each), in the map's colour,
overlaid at their poses in the map: the atlas itself never re-rasterises a grid either
(atlas.py). A robot is a static disc and arrow placed by a per-step transform.

Logging is cheap, because Rerun's cost is per call and per component, not per point:

- temporal rows are queued and sent column-wise, one ``send_columns`` call per entity
  for many steps, every :data:`SEND_EVERY_S` seconds (a live viewer lags by that much)
  and on :meth:`RerunObserver.close`; only images and static data are logged directly;
- styling (colours, radii, draw orders) is logged once, static; each step sends data only;
- a node's grid image is sent once per map it belongs to (when it is made, and when a
  merge moves it into another map); an optimisation re-sends only the transforms of maps
  and members that moved by more than :data:`PLACE_TOL_CELLS` (:data:`MEMBER_TOL_CELLS`)
  cells;
- tree nodes and edges are re-sent when the tree changed or a node moved by more than
  that tolerance (labels only when nodes were added, colours only when states changed);
  covariance ellipses likewise; pose marginals are recomputed only after a loop factor,
  and only from the first key it can change (:func:`_first_affected_key`);
- the events of one step go out as one batch;
- at the end of the run, everything held back by the tolerance is sent exactly.
"""

from __future__ import annotations

import colorsys
import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import gtsam
import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.components as rrc

from explore_slam.errors import ConfigError
from explore_slam.explorer import Observer, Outcome, Step
from explore_slam.grid import GridFrame, OccupancyGrid, transform_xy
from explore_slam.metrics import ate_rmse
from explore_slam.strategies.base import DONE, Strategy
from explore_slam.strategies.cost_frontier import CostFrontierStrategy
from explore_slam.strategies.local_tree import LocalTreeStrategy
from explore_slam.strategies.shortest_frontier import ShortestFrontierStrategy
from explore_slam.tree import NodeState

if TYPE_CHECKING:
    from explore_slam.atlas import Atlas
    from explore_slam.config import RunConfig
    from explore_slam.metrics import SeenMap
    from explore_slam.sim.simulation import Simulation
    from explore_slam.world import World

log = logging.getLogger(__name__)

APP_ID = "explore_slam"
#: Longest wait for the sinks to take the last data on close, seconds.
FLUSH_TIMEOUT_S = 10.0
#: Port of the web viewer that ``--serve`` hosts (rerun's default).
WEB_VIEWER_PORT = 9090
#: The metrics plotted (entity ``metrics/<name>``) with their legend names.
METRICS = {
    "decision_time_ms": "decision time (ms)",
    "decision_time_ms/slam": "decision time: SLAM front end and pose graph (ms)",
    "decision_time_ms/map": "decision time: local maps, merges, global map (ms)",
    "decision_time_ms/planning": "decision time: frontiers, tree, target, path (ms)",
    "odometry_time_ms": "laser odometry while driving, per leg (ms)",
    "coverage": "coverage (fraction of reachable free cells)",
    "travel_distance_m": "travel distance, odometry (m)",
    "ate_m": "ATE RMSE of arrivals (m)",
}
#: A transform, a tree node or an ellipse is re-sent when what it places moved by more
#: than this many grid cells since it was last sent (a quarter cell cannot be seen).
PLACE_TOL_CELLS = 0.25
#: The same for a member grid's pose within its map, which changes only as the pose graph
#: bends the map: half a cell, the threshold at which maps used to be re-rendered.
MEMBER_TOL_CELLS = 0.5
#: Distinct map colours: map ``id`` is drawn in hue ``id % MAP_HUES`` (golden-ratio hues;
#: one annotation context per hue, built once and re-logged on each new map).
MAP_HUES = 16
#: Temporal data is queued and sent column-wise at most this often (wall seconds): how
#: late a live viewer may show a step. Rerun's Python cost is per call (~50-150 us), so
#: sending each entity's rows of many steps in one ``send_columns`` call is what makes
#: logging cheap; :meth:`RerunObserver.close` sends what is left.
SEND_EVERY_S = 1.0
#: A queued group with fewer rows than this is sent row by row (``rec.log``): a
#: ``send_columns`` call (and its chunk in the file) costs about four ``log`` calls.
_MIN_COLUMN_ROWS = 4
#: Alpha of a member grid's free cells: a map's members overlap, and their washes add up.
_MEMBER_FREE_ALPHA = 35
#: Points per covariance ellipse.
_ELLIPSE_POINTS = 32
#: Ellipse size in standard deviations (2-sigma: ~86% of a 2D Gaussian's mass).
_ELLIPSE_SIGMAS = 2.0

_STATE_ORDER = (NodeState.VISITED, NodeState.UNVISITED, NodeState.RETIRED)
_STATE_COLORS = {
    NodeState.VISITED: (40, 160, 60),
    NodeState.UNVISITED: (240, 140, 0),
    NodeState.RETIRED: (150, 150, 150),
}
_TRUE_COLOR = (20, 20, 20)
_EST_COLOR = (30, 100, 230)
_ODOM_COLOR = (200, 40, 160)
_LOOP_COLOR = (255, 200, 0)
_COV_COLOR = (120, 60, 200, 140)
_PLAN_COLOR = (30, 170, 200)
_CHOSEN_COLOR = (0, 160, 60)
_BLACKLIST_COLOR = (220, 30, 30)
# Draw orders: larger is on top.
_Z_TRUTH, _Z_MAPS, _Z_COV, _Z_EDGES, _Z_TRAJ, _Z_FRONT = -20.0, -10.0, 5.0, 10.0, 15.0, 20.0
_Z_PLAN, _Z_NODES, _Z_LOOPS, _Z_ROBOT = 22.0, 30.0, 35.0, 40.0

# Component batches built directly (see _segmentation_batches, _transform_batches,
# _strips_array): the archetypes' own converters cost two to eight times as much.
#: Rerun's arrow type of a batch of line strips (list of 2D float32 points).
_STRIP_TYPE = rrc.LineStrip2DBatch([]).as_arrow_array().type
_BUFFER = rr.SegmentationImage.descriptor_buffer()
_FORMAT = rr.SegmentationImage.descriptor_format()
_MAP_STYLE = [
    rrc.OpacityBatch(1.0).described(rr.SegmentationImage.descriptor_opacity()),
    rrc.DrawOrderBatch(_Z_MAPS).described(rr.SegmentationImage.descriptor_draw_order()),
]
_TRANSLATION = rr.Transform3D.descriptor_translation()
_QUATERNION = rr.Transform3D.descriptor_quaternion()
_SCALE = rr.Transform3D.descriptor_scale()


def _pack(rgba: tuple[int, ...]) -> int:
    """0xRRGGBBAA (alpha 255 if not given): Rerun's colour layout, its cheapest input."""
    r, g, b, *a = rgba
    return (r << 24) | (g << 16) | (b << 8) | (a[0] if a else 255)


def _packed(*colors: tuple[int, ...]) -> np.ndarray:
    return np.array([_pack(c) for c in colors], dtype=np.uint32)


#: Packed colour per state code (the index of the state in ``_STATE_ORDER``).
_STATE_PACKED = _packed(*(_STATE_COLORS[s] for s in _STATE_ORDER))
_STATE_CODE = {s: i for i, s in enumerate(_STATE_ORDER)}


@dataclass
class _Rows:
    steps: list[int] = field(default_factory=list)
    sims: list[float] = field(default_factory=list)
    values: list[tuple[Any, ...]] = field(default_factory=list)


class _Columns:
    """Temporal rows queued per entity and component group, sent with ``rr.send_columns``.

    :meth:`add` queues one row (the batches of some fields of one archetype, all of one
    length) at the current ``step`` (and ``sim_time``, if set); :meth:`send` sends each
    group as one chunk. Rows keep their order within a group, so of two rows of a group at
    the same step the later wins, as with ``rec.log``; a field logged in two groups at the
    same step must be separated by a :meth:`send` (the observer does so before its final
    exact pass).
    """

    def __init__(self, rec: rr.RecordingStream):
        self.rec = rec
        self.step = 0
        self.sim: float | None = None
        self._groups: dict[tuple[str, Any, tuple[str, ...], bool], _Rows] = {}
        self._sent_at = time.perf_counter()

    def add(self, entity: str, archetype: Any, **fields: Any) -> None:
        key = (entity, archetype, tuple(fields), self.sim is not None)
        rows = self._groups.get(key)
        if rows is None:
            rows = self._groups[key] = _Rows()
        rows.steps.append(self.step)
        if self.sim is not None:
            rows.sims.append(self.sim)
        rows.values.append(tuple(fields.values()))

    def send_if_due(self) -> None:
        if time.perf_counter() - self._sent_at >= SEND_EVERY_S:
            self.send()

    def send(self) -> None:
        for (entity, archetype, names, timed), rows in self._groups.items():
            if len(rows.steps) < _MIN_COLUMN_ROWS:
                for j, values in enumerate(rows.values):
                    self.rec.set_time("step", sequence=rows.steps[j])
                    if timed:
                        self.rec.set_time("sim_time", duration=rows.sims[j])
                    fields = dict(zip(names, values, strict=True))
                    if archetype is rr.Transform3D:  # the most frequent single rows
                        self.rec.log(entity, _transform_batches(**fields))
                    else:
                        self.rec.log(entity, archetype.from_fields(**fields))
                continue
            lengths = [len(v[0]) for v in rows.values]
            data = {n: _concat([v[i] for v in rows.values]) for i, n in enumerate(names)}
            indexes = [rr.TimeColumn("step", sequence=np.asarray(rows.steps, dtype=np.int64))]
            if timed:  # nanoseconds, rounded as rec.set_time rounds them
                nanos = np.round(np.asarray(rows.sims) * 1e9).astype("timedelta64[ns]")
                indexes.append(rr.TimeColumn("sim_time", duration=nanos))
            if archetype is rr.Transform3D:
                columns: Any = [b.partition(lengths) for b in _transform_batches(**data)]
            else:
                if isinstance(data.get("strips"), list):
                    data["strips"] = _strips_array(data["strips"])
                columns = archetype.columns(**data).partition(lengths)
            rr.send_columns(entity, indexes=indexes, columns=columns, recording=self.rec)
        self._groups.clear()
        self._sent_at = time.perf_counter()
        self.rec.set_time("step", sequence=self.step)  # back to now, for direct logs
        if self.sim is not None:
            self.rec.set_time("sim_time", duration=self.sim)


def _strips_array(strips: list[np.ndarray]) -> pa.Array:
    """Line strips ((k_i, 2) arrays) as Rerun's arrow type, without its per-strip Python."""
    sizes = np.array([len(p) for p in strips], dtype=np.int32)
    offsets = pa.array(np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32))
    if len(strips):
        flat = np.concatenate([np.asarray(p, dtype=np.float32).reshape(-1, 2) for p in strips])
    else:
        flat = np.zeros((0, 2), np.float32)
    points = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), type=_STRIP_TYPE.value_type)
    return pa.ListArray.from_arrays(offsets, points, type=_STRIP_TYPE)


def _concat(batches: list[Any]) -> Any:
    """One column's batches end to end: arrays of one trailing shape stay one array."""
    if all(isinstance(b, np.ndarray) for b in batches):
        return np.concatenate(batches)
    return [item for b in batches for item in b]


def default_blueprint() -> rrb.Blueprint:
    """The default layout: a 2D map of ``world/**``, time series of ``metrics/**`` and the
    ``events`` text log, with the ``step`` timeline selected."""
    series = [
        rrb.TimeSeriesView(name=label, origin=f"metrics/{name}") for name, label in METRICS.items()
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            # Origin "/" (not "world") so the y-flip logged on ``world`` applies.
            rrb.Spatial2DView(name="map", origin="/", contents="world/**"),
            rrb.Vertical(
                rrb.Tabs(*series, name="metrics"),
                rrb.TextLogView(name="events", origin="events"),
                row_shares=[1, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", state="expanded"),
        # Room for the map; both panels open with one click.
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


@dataclass
class _MapView:
    """What was last sent for one atlas map (``world/local_maps/<id>``)."""

    hue: int
    placed: gtsam.Pose2 | None = None
    """World pose of the map's frame, as last sent."""
    reach_m: float = 0.0
    """Farthest point of any member grid from the map frame's origin (metres)."""
    ids: list[int] = field(default_factory=list)
    """Member nodes, in the map's order (Algorithm 1 only ever appends)."""
    sent: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    """(n, 3) pose (x, y, theta) of each member node in the map frame, as last sent."""
    reach: np.ndarray = field(default_factory=lambda: np.empty(0))
    """(n,) farthest point of each member's image from its node (metres)."""


class RerunObserver(Observer):
    """Logs every explorer event of one run to ``rec`` (see the module docstring).

    ``start_pose`` is the start in the world's map frame (metres, radians): the estimate
    frame's pose in the world. The ``World`` is read once, here, for ``world/ground_truth``.
    The optional callables give what only the simulation knows: ``true_pose()`` the robot's
    true pose (world frame), ``sim_time()`` simulated seconds, ``coverage()`` the covered
    fraction (0..1); see :meth:`bind` and :meth:`bind_experiment`. ``serving`` is the web
    viewer's URL when the recording is served (:meth:`close` then waits for Ctrl-C).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        world: World,
        start_pose: gtsam.Pose2,
        *,
        robot_radius_m: float = 0.2,
        true_pose: Callable[[], gtsam.Pose2] | None = None,
        serving: str | None = None,
    ):
        self.rec = rec
        self.start = start_pose
        self.robot_radius_m = float(robot_radius_m)
        self.serving = serving
        self._true_pose = true_pose
        self._sim_time: Callable[[], float] | None = None
        self._coverage: Callable[[], float] | None = None
        self._closed = False
        self._dfs_styled = False
        self._cost_styled = False
        self._texts: list[str] = []
        self._levels: list[str] = []
        self._cols = _Columns(rec)
        self._reset()
        self._log_static(world)

    # ------------------------------------------------------------- set-up
    @classmethod
    def create(
        cls,
        cfg: RunConfig,
        world: World,
        *,
        save: Path | None,
        spawn: bool,
        connect: str | None,
        serve: bool,
        true_pose: Callable[[], gtsam.Pose2] | None = None,
    ) -> RerunObserver:
        """An observer on a new recording with the sinks of rerun's script switches.

        ``save``: write ``FILE.rrd`` (with the default blueprint, no viewer); ``spawn``: start
        a native viewer and stream to it; ``connect``: stream to a running viewer at a gRPC
        URL (``"default"`` = rerun's local default, ``rerun+http://127.0.0.1:9876/proxy``);
        ``serve``: host a gRPC server and a web viewer (:meth:`close` then keeps serving until
        Ctrl-C). Any combination works (one recording, several sinks).
        Raises :class:`~explore_slam.errors.ConfigError` for a bad path or URL, or no sink.
        """
        sinks: list[Any] = []
        if save is not None:
            save = Path(save)
            if save.suffix != ".rrd":
                raise ConfigError(f"--save expects a FILE.rrd path, got '{save}'")
            if not save.parent.is_dir():
                raise ConfigError(f"folder does not exist: {save.parent}")
            sinks.append(rr.FileSink(save))
        urls: list[str | None] = [None] if spawn else []
        if connect is not None:
            url = None if connect in ("", "default") else connect
            if url not in urls:
                urls.append(url)
        for url in urls:
            try:
                sinks.append(rr.GrpcSink(url))
            except (ValueError, RuntimeError) as exc:  # rerun raises RuntimeError here
                raise ConfigError(f"bad --connect URL '{url}': {exc}") from None
        server: Any = None
        if serve:
            server = rr.GrpcServerSink()
            sinks.append(server)
        if not sinks:
            raise ConfigError("a Rerun observer needs --save, --spawn, --connect or --serve")
        rec = rr.RecordingStream(APP_ID)
        if spawn:
            rr.spawn(connect=False, recording=rec)  # a native viewer on the default port
        rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        where = cfg.start if cfg.start_pose is None else list(cfg.start_pose)
        rec.send_recording_name(f"{cfg.planner} on {cfg.world}, start {where}, seed {cfg.seed}")
        serving = None
        if server is not None:
            rr.serve_web_viewer(web_port=WEB_VIEWER_PORT, open_browser=True, connect_to=server.uri)
            serving = f"http://127.0.0.1:{WEB_VIEWER_PORT}/?url={quote(server.uri, safe='')}"
        if cfg.start_pose is not None:
            start = tuple(float(v) for v in cfg.start_pose)
        else:
            assert cfg.start is not None
            start = world.start_pose(cfg.start)
        return cls(
            rec,
            world,
            gtsam.Pose2(*start),
            robot_radius_m=cfg.motion.robot_radius_m,
            true_pose=true_pose,
            serving=serving,
        )

    def bind(
        self,
        *,
        true_pose: Callable[[], gtsam.Pose2] | None = None,
        sim_time: Callable[[], float] | None = None,
        coverage: Callable[[], float] | None = None,
    ) -> None:
        """Give the observer ground-truth probes (each optional; None keeps the current one)."""
        self._true_pose = true_pose or self._true_pose
        self._sim_time = sim_time or self._sim_time
        self._coverage = coverage or self._coverage

    def bind_experiment(self, sim: Simulation, seen: SeenMap) -> None:
        """Bind the true pose and simulated time of ``sim`` and the coverage of ``seen``
        (the experiment calls this through ``run(..., on_setup=...)``)."""
        self.bind(
            true_pose=lambda: sim.true_pose,
            sim_time=lambda: sim.sim_time_s,
            coverage=seen.coverage,
        )

    def close(self) -> None:
        """Flush and detach every sink (the .rrd gets its footer). When serving a web viewer,
        keep serving until Ctrl-C first, as rerun's own scripts do."""
        if self._closed:
            return
        self._closed = True
        self._flush_events()
        self._cols.send()
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:  # e.g. no viewer at the --connect URL: keep the run
            log.warning("Rerun: %s", exc)
        if self.serving:
            log.warning("web viewer at %s; press Ctrl-C to stop serving", self.serving)
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
        self.rec.disconnect()

    # ------------------------------------------------------------- events
    def on_start(self, strategy: Strategy) -> None:
        self._reset()
        self._at(0)
        s = self.start
        self._event(
            f"start: planner {strategy.name} at ({s.x():.2f}, {s.y():.2f}, {s.theta():.2f})"
        )

    def on_step(self, step: Step, strategy: Strategy) -> None:
        k = step.step
        self._at(k)
        estimates = strategy.arrival_estimates()
        self._log_robot("world/robot/estimate", self.start.compose(estimates[-1]), _EST_COLOR)
        if self._true_pose is not None:
            true = self._true_pose()
            self._true_traj.append(true)
            self._true_xy.append((true.x(), true.y()))
            self._log_robot("world/robot/true", true, _TRUE_COLOR)
            self._strip("world/trajectory/true", np.array(self._true_xy))
        self._strip("world/trajectory/estimate", self._world_xy(_poses_xy(estimates)))
        odo = strategy.odometry_estimates()  # dead reckoning: only ever appended to
        if len(odo) < len(self._odo_xy):
            self._odo_xy.clear()
        new = self._world_xy(_poses_xy(odo[len(self._odo_xy) :]))
        self._odo_xy.extend(map(tuple, new))
        self._strip("world/trajectory/odometry", np.array(self._odo_xy))
        self._log_plan(step)
        if isinstance(strategy, LocalTreeStrategy):
            self._log_tree_step(step, strategy)
        elif isinstance(strategy, ShortestFrontierStrategy):
            self._log_sf_step(strategy)
        self._log_arrival_events(step, strategy)
        self._scalar("decision_time_ms", 1e3 * step.decision_time_s)
        for part, seconds in step.parts_s.items():
            self._scalar(f"decision_time_ms/{part}", 1e3 * seconds)
        if k == 0:  # then once after every move (on_move)
            self._scalar("travel_distance_m", 0.0)
        if self._coverage is not None:
            self._scalar("coverage", self._coverage())
        if self._true_pose is not None:
            n = min(len(estimates), len(self._true_traj))
            self._scalar("ate_m", ate_rmse(estimates[:n], self._true_traj[:n]))

    def on_move(self, step: Step, strategy: Strategy) -> None:
        self._travel_m += step.distance_m
        text = f"step {step.step}: moved {step.distance_m:.2f} m"
        if step.contact:
            self._event(text + " and touched an obstacle", "WARN")
        else:
            self._event(text, "DEBUG")
        # The step's events go out in one batch, stamped where the move starts.
        self._at(step.step)
        self._scalar("travel_distance_m", self._travel_m)
        self._scalar("odometry_time_ms", 1e3 * step.odometry_time_s)

    def on_finish(self, outcome: Outcome, strategy: Strategy) -> None:
        self._cols.send()  # the exact rows below must come after the queued ones
        if isinstance(strategy, LocalTreeStrategy):
            # What the tolerances held back, sent exactly: the last state is the final one.
            world = self._node_poses(strategy)
            self._log_local_maps(strategy, exact=True)
            self._log_tree(strategy, world, exact=True)
            self._log_covariances(strategy, world, exact=True)
        self._event(
            f"finished: {outcome.status} ({outcome.reason}) after {len(outcome.steps)} steps, "
            f"{outcome.travel_m:.1f} m, {strategy.n_nodes} nodes, "
            f"{strategy.n_loop_closures} loop closures, "
            f"{outcome.remaining_frontier_cells} reachable frontier cells left"
        )
        for what, counts in (("dropped segments", strategy.dropped), ("retired", strategy.retired)):
            if counts:
                parts = ", ".join(f"{n} {why}" for why, n in sorted(counts.items()))
                self._event(f"{what}: {parts}")
        self._flush_events()

    # ------------------------------------------------------------ static
    def _log_static(self, world: World) -> None:
        rec = self.rec
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        # Obstacles mid grey, free space near white, so coloured maps stand out on top.
        img = np.where(world.occupied, 120, 250).astype(np.uint8)
        ox, oy = world.origin
        rec.log(
            "world/ground_truth",
            _pose_transform(gtsam.Pose2(ox, oy, 0.0), world.resolution),
            rr.Image(img, color_model="L", draw_order=_Z_TRUTH),
            static=True,
        )
        for name, label in METRICS.items():
            rec.log(f"metrics/{name}", rr.SeriesLines(names=label), static=True)
        # Styling, once: every later log of these entities carries data only.
        for path, color, radius, z in (
            ("world/trajectory/true", _TRUE_COLOR, 0.03, _Z_TRAJ),
            ("world/trajectory/estimate", _EST_COLOR, 0.03, _Z_TRAJ),
            ("world/trajectory/odometry", _ODOM_COLOR, 0.03, _Z_TRAJ),
            ("world/robot/plan", _PLAN_COLOR, 0.04, _Z_PLAN),
        ):
            rec.log(
                path,
                rr.LineStrips2D.from_fields(colors=_packed(color), radii=radius, draw_order=z),
                static=True,
            )
        rec.log(
            "world/frontiers/cells",
            rr.Points2D.from_fields(radii=0.05, draw_order=_Z_FRONT),
            static=True,
        )
        rec.log(
            "world/frontiers/segments",
            rr.Points2D.from_fields(radii=0.12, draw_order=_Z_FRONT + 1),
            static=True,
        )

    def _log_dfs_static(self) -> None:
        """The styling of the entities only the local-tree strategy has (once per recording)."""
        if self._dfs_styled:
            return
        self._dfs_styled = True
        rec = self.rec
        rec.log(
            "world/covariance",
            rr.LineStrips2D.from_fields(colors=_packed(_COV_COLOR), radii=0.015, draw_order=_Z_COV),
            static=True,
        )
        rec.log(
            "world/loops",
            rr.LineStrips2D.from_fields(
                colors=_packed(_LOOP_COLOR), radii=0.08, show_labels=True, draw_order=_Z_LOOPS
            ),
            static=True,
        )
        rec.log(
            "world/tree/nodes",
            rr.Points2D.from_fields(radii=0.12, show_labels=True, draw_order=_Z_NODES),
            static=True,
        )
        rec.log(
            "world/tree/edges", rr.LineStrips2D.from_fields(radii=0.025, draw_order=_Z_EDGES),
            static=True,
        )  # fmt: skip

    def _reset(self) -> None:
        self._travel_m = 0.0
        self._true_traj: list[gtsam.Pose2] = []
        self._true_xy: list[tuple[float, float]] = []
        self._odo_xy: list[tuple[float, float]] = []
        self._robots: set[str] = set()
        self._maps: dict[int, _MapView] = {}
        self._grids: dict[int, tuple[gtsam.Pose2, list[Any], float]] = {}
        self._sent: dict[str, bytes] = {}
        self._states: dict[int, NodeState] = {}
        self._tree_topo: tuple[bytes, bytes] | None = None
        self._tree_xy: np.ndarray | None = None
        self._tree_codes: np.ndarray | None = None
        self._n_loops = 0
        self._loop_shown = False
        self._frontier_src: object = None
        self._frontier_shown = False
        self._global_frame: GridFrame | None = None
        self._cov_body: dict[int, np.ndarray] = {}
        self._cov_loops = -1
        self._cov_sent: np.ndarray | None = None
        self._res = 0.0

    # ---------------------------------------------------------- helpers
    def _at(self, step: int) -> None:
        """Send the pending events at the current time, then move to ``step`` (and to the
        simulation's clock, when bound)."""
        self._flush_events()
        self._cols.step = step
        self.rec.set_time("step", sequence=step)
        if self._sim_time is not None:
            self._cols.sim = self._sim_time()
            self.rec.set_time("sim_time", duration=self._cols.sim)
        self._cols.send_if_due()

    def _tol(self, exact: bool) -> float:
        """Placement tolerance (metres); 0 to send any change."""
        return 0.0 if exact else PLACE_TOL_CELLS * self._res

    def _world_xy(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) estimate-frame points to the world frame through the start pose."""
        return transform_xy(self.start, xy)

    def _changed(self, path: str, *arrays: Any) -> bool:
        """Whether the data for ``path`` differs from what was sent last (and remember it)."""
        sig = b"|".join(np.ascontiguousarray(a).tobytes() for a in arrays)
        if self._sent.get(path) == sig:
            return False
        self._sent[path] = sig
        return True

    def _strip(self, path: str, xy: np.ndarray) -> None:
        """One line strip (styled once in :meth:`_log_static`), sent if it changed."""
        xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
        if self._changed(path, xy):
            self._cols.add(path, rr.LineStrips2D, strips=[xy] if len(xy) else [])

    def _log_robot(self, path: str, pose: gtsam.Pose2, color: tuple[int, int, int]) -> None:
        """The robot as a static disc and heading arrow, placed by a transform."""
        if path not in self._robots:
            self._robots.add(path)
            r = self.robot_radius_m
            self.rec.log(
                path,
                rr.Points2D([[0.0, 0.0]], radii=r, colors=[(*color, 160)], draw_order=_Z_ROBOT),
                rr.Arrows2D(
                    origins=[[0.0, 0.0]],
                    vectors=[[2.0 * r, 0.0]],
                    colors=[color],
                    radii=0.03,
                    draw_order=_Z_ROBOT,
                ),
                static=True,
            )
        self._add_pose(path, pose)

    def _add_pose(self, path: str, pose: gtsam.Pose2) -> None:
        """Queue a transform to ``pose`` (translation and rotation; the scale is kept)."""
        half = 0.5 * pose.theta()
        self._cols.add(
            path,
            rr.Transform3D,
            translation=np.array([[pose.x(), pose.y(), 0.0]]),
            quaternion=np.array([[0.0, 0.0, math.sin(half), math.cos(half)]]),
        )

    def _log_plan(self, step: Step) -> None:
        d = step.decision
        if d.kind == DONE or len(d.waypoints) < 2:
            pts = np.zeros((0, 2))
        else:
            pts = self._world_xy(np.asarray(d.waypoints, dtype=float))
        self._strip("world/robot/plan", pts)

    def _scalar(self, name: str, value: float) -> None:
        if math.isfinite(value):
            self._cols.add(f"metrics/{name}", rr.Scalars, scalars=np.array([float(value)]))

    def _event(self, text: str, level: str = "INFO") -> None:
        """Queue an ``events`` line; the queue goes out as one batch (:meth:`_flush_events`)."""
        self._texts.append(text)
        self._levels.append(level)

    def _flush_events(self) -> None:
        if self._texts:
            self._cols.add("events", rr.TextLog, text=self._texts, level=self._levels)
            self._texts, self._levels = [], []

    def _log_frontiers(self, segments: list[np.ndarray], representatives: np.ndarray) -> None:
        """``segments``: world-frame (k_i, 2) cells per segment; ``representatives`` (m, 2)."""
        if segments:
            cells = np.concatenate(segments).astype(np.float32)
            sizes = [len(c) for c in segments]
            colors = np.repeat(_palette(len(segments)), sizes)
        else:
            cells = np.zeros((0, 2), np.float32)
            colors = np.zeros(0, np.uint32)
        self._cols.add("world/frontiers/cells", rr.Points2D, positions=cells, colors=colors)
        reps = np.asarray(representatives, dtype=np.float32).reshape(-1, 2)
        self._cols.add(
            "world/frontiers/segments", rr.Points2D, positions=reps, colors=_palette(len(reps))
        )
        self._frontier_shown = len(cells) > 0 or len(reps) > 0

    def _hide_frontiers(self) -> None:
        if self._frontier_shown:
            self._log_frontiers([], np.zeros((0, 2)))

    # ------------------------------------------------------------ dfs
    def _log_tree_step(self, step: Step, s: LocalTreeStrategy) -> None:
        self._log_dfs_static()
        self._res = s.res
        world = self._node_poses(s)
        self._log_local_maps(s)
        self._log_tree(s, world)
        self._log_dfs_frontiers(step, s)
        self._log_loops(s)
        self._log_covariances(s, world)

    def _node_poses(self, s: LocalTreeStrategy) -> dict[int, gtsam.Pose2]:
        """Each visited node's first-arrival pose in the world frame (through the start)."""
        return {n: self.start.compose(s.graph.pose(k)) for n, k in s.node_key.items()}

    def _grid(self, atlas: Atlas, node: int) -> tuple[gtsam.Pose2, list[Any], float]:
        """A node's image, once: the pose of its lower-left corner in the node's frame, the
        image as ready component batches (the known part of the grid, (rows, cols) uint8
        tri-state + 1, row 0 = lowest y) and its farthest point from the node (metres). A
        node's grid never changes after it is made (atlas.py), so its image is converted
        once and a merge that moves it into another map re-sends the same batches."""
        got = self._grids.get(node)
        if got is None:
            g = atlas.grids[node]
            classes, (r0, c0) = _crop_known(_classes(g))
            res = g.frame.resolution
            x0, y0 = g.frame.origin[0] + c0 * res, g.frame.origin[1] + r0 * res
            offset = atlas.grid_poses[node].compose(gtsam.Pose2(x0, y0, 0.0))
            reach = math.hypot(offset.x(), offset.y()) + res * math.hypot(*classes.shape)
            got = (offset, _segmentation_batches(classes), reach)
            self._grids[node] = got
        return got

    def _log_local_maps(self, s: LocalTreeStrategy, *, exact: bool = False) -> None:
        """Each atlas map as its member grids: an image per member and map, sent once; the
        map's frame and the members' poses in it re-sent when they moved (tolerance)."""
        atlas = s.atlas
        tol = self._tol(exact)
        member_tol = 0.0 if exact else MEMBER_TOL_CELLS * s.res
        for mid in [m for m in self._maps if m not in atlas.maps]:  # merged away
            self._cols.add(f"world/local_maps/{mid}", rr.Clear, is_recursive=[True])
            del self._maps[mid]
        for mid, m in atlas.maps.items():
            path = f"world/local_maps/{mid}"
            view = self._maps.get(mid)
            if view is None:
                view = self._maps[mid] = _MapView(hue=mid % MAP_HUES)
                self.rec.log(path, _hue_context(view.hue))
            ids = list(m.poses)
            if ids[: len(view.ids)] != view.ids:  # members left or were reordered
                self._forget_members(view, path, ids)
                known = set(view.ids)
                ids = view.ids + [k for k in ids if k not in known]
            poses = [m.poses[k] for k in ids]
            cur = np.array([(p.x(), p.y(), p.theta()) for p in poses]).reshape(-1, 3)
            n_old = len(view.ids)
            if n_old:
                # How far any point of a member's image moved: |dt| + |dtheta| * reach.
                d = cur[:n_old] - view.sent
                dtheta = np.abs((d[:, 2] + math.pi) % (2.0 * math.pi) - math.pi)
                moved = np.flatnonzero(
                    np.hypot(d[:, 0], d[:, 1]) + dtheta * view.reach > member_tol
                )
                for i in moved:
                    k = ids[i]
                    self._add_pose(f"{path}/{k}", poses[i].compose(self._grid(atlas, k)[0]))
                view.sent[moved] = cur[moved]
            if len(ids) > n_old:
                if n_old:
                    self._event(f"map {mid} now holds nodes {sorted(ids)}", "DEBUG")
                reach = []
                for j in range(n_old, len(ids)):
                    offset, image, reach_k = self._grid(atlas, ids[j])
                    placed = poses[j].compose(offset)
                    res = atlas.grids[ids[j]].frame.resolution
                    self.rec.log(f"{path}/{ids[j]}", [*image, *_pose_transform(placed, res)])
                    reach.append(reach_k)
                    view.reach_m = max(view.reach_m, math.hypot(cur[j, 0], cur[j, 1]) + reach_k)
                view.ids = ids
                view.sent = np.concatenate([view.sent, cur[n_old:]])
                view.reach = np.concatenate([view.reach, reach])
            frame = self.start.compose(atlas.frame_pose[mid])
            if view.placed is None or _moved(view.placed, frame, view.reach_m) > tol:
                self._add_pose(path, frame)
                view.placed = frame

    def _forget_members(self, view: _MapView, path: str, ids: list[int]) -> None:
        """Clear the members of ``view`` that are no longer among ``ids`` (Algorithm 1 never
        does this; kept so the entity tree cannot go stale) and keep the others' state."""
        present = set(ids)
        keep = [j for j, k in enumerate(view.ids) if k in present]
        for k in set(view.ids) - present:
            self._cols.add(f"{path}/{k}", rr.Clear, is_recursive=[True])
        view.ids = [view.ids[j] for j in keep]
        view.sent, view.reach = view.sent[keep], view.reach[keep]

    def _log_tree(
        self, s: LocalTreeStrategy, world: dict[int, gtsam.Pose2], *, exact: bool = False
    ) -> None:
        """Nodes and edges, re-sent when the tree changed or a node moved (tolerance).
        ``world``: the visited nodes' world poses (:meth:`_node_poses`)."""
        tree = s.tree
        ids = sorted(tree.nodes)
        index = {i: j for j, i in enumerate(ids)}
        xy = np.empty((len(ids), 2))
        codes = np.empty(len(ids), dtype=np.int8)
        parents = np.full(len(ids), -1, dtype=np.int64)
        for j, i in enumerate(ids):
            n = tree.nodes[i]
            p = world.get(i)
            if p is None:  # unvisited: where its parent's Edge- predicts it
                assert n.parent is not None and n.edge_minus is not None
                p = world[n.parent].compose(n.edge_minus.pose)
            xy[j] = (p.x(), p.y())
            codes[j] = _STATE_CODE[n.state]
            if n.parent is not None:
                parents[j] = index[n.parent]
            old = self._states.get(i)
            if n.state is NodeState.RETIRED and old is not NodeState.RETIRED:
                self._event(f"node {i} retired: {n.retired_reason or 'retired'}")
            self._states[i] = n.state
        xy = xy.astype(np.float32)
        topo = (np.array(ids, dtype=np.int64).tobytes(), parents.tobytes())
        grown = topo != self._tree_topo
        moved = (
            grown
            or self._tree_xy is None
            or float(np.abs(xy - self._tree_xy).max(initial=0.0)) > self._tol(exact)
        )
        recolored = grown or self._tree_codes is None or not np.array_equal(codes, self._tree_codes)
        if not (moved or recolored):
            return
        child = np.flatnonzero(parents >= 0)
        nodes: dict[str, Any] = {}
        edges: dict[str, Any] = {}
        if moved:
            nodes["positions"] = xy
            # (n, 2, 2) parent -> child segments: one array, rerun's fast path.
            edges["strips"] = np.stack([xy[parents[child]], xy[child]], axis=1)
            self._tree_xy = xy
        if grown:
            nodes["labels"] = [str(i) for i in ids]
            self._tree_topo = topo
        if recolored:
            nodes["colors"] = _STATE_PACKED[codes]
            edges["colors"] = _STATE_PACKED[codes[child]]
            self._tree_codes = codes
        self._cols.add("world/tree/nodes", rr.Points2D, **nodes)
        if len(child) or grown:
            self._cols.add("world/tree/edges", rr.LineStrips2D, **edges)

    def _log_dfs_frontiers(self, step: Step, s: LocalTreeStrategy) -> None:
        """The frontier detection of this step's new node (Sec. 3.1), in its grid frame."""
        result = s.last_frontiers
        node = step.arrival.node
        fresh = step.arrival.kind in ("start", "new") and result is not self._frontier_src
        if not fresh or result is None or node is None:
            self._hide_frontiers()
            return
        self._frontier_src = result
        frame = s.atlas.grids[node].frame
        grid_world = self.start.compose(s.node_estimate(node)).compose(s.atlas.grid_poses[node])
        segments = [
            transform_xy(grid_world, frame.cell_to_xy(seg.cells)) for seg in result.segments
        ]
        reps = np.array([seg.representative_xy for seg in result.segments], dtype=float)
        self._log_frontiers(segments, transform_xy(grid_world, reps.reshape(-1, 2)))

    def _log_loops(self, s: LocalTreeStrategy) -> None:
        new = s.loops[self._n_loops :]
        self._n_loops = len(s.loops)
        if not new:
            if self._loop_shown:
                self._cols.add("world/loops", rr.LineStrips2D, strips=[], labels=[])
                self._loop_shown = False
            return
        strips, labels = [], []
        for lc in new:
            seq = [*lc.sequence, lc.sequence[0]]
            xy = self._world_xy(np.array([s.node_position(n) for n in seq], dtype=float))
            strips.append(xy.astype(np.float32))
            labels.append(lc.text)
            how = (
                "ICP from the prediction"
                if math.isnan(lc.score)
                else f"scan-match score {lc.score:.2f}"
            )
            text = f"loop {lc.text} closed ({lc.kind}, {how})"
            self._cols.add("world/loops", rr.TextLog, text=[text], level=["INFO"])
            self._event(text)
        self._cols.add("world/loops", rr.LineStrips2D, strips=strips, labels=labels)
        self._loop_shown = True

    def _log_covariances(
        self, s: LocalTreeStrategy, world: dict[int, gtsam.Pose2], *, exact: bool = False
    ) -> None:
        """2-sigma x-y ellipses of each visited node's first-arrival pose (``world``: the
        visited nodes' world poses, :meth:`_node_poses`).

        Marginals change only when loop factors join the graph, and then only from the
        first key of the loops' span on (:func:`_first_affected_key`): the (body-frame)
        marginals of earlier keys are kept (``exact``: all recomputed). The ellipses are
        re-sent when one moved by more than the tolerance.
        """
        nodes = sorted(s.node_key)
        if not nodes:
            return
        graph = s.graph
        if exact:
            self._cov_body.clear()
        elif graph.n_loops != self._cov_loops:
            first = _first_affected_key(graph.loops, self._cov_loops)
            for key in [k for k in self._cov_body if k >= first]:
                del self._cov_body[key]
        self._cov_loops = graph.n_loops
        body = np.empty((len(nodes), 2, 2))
        xyt = np.empty((len(nodes), 3))
        for j, n in enumerate(nodes):
            key = s.node_key[n]
            cov = self._cov_body.get(key)
            if cov is None:
                cov = self._cov_body[key] = graph.covariance(key)[:2, :2]
            body[j] = cov
            pose = world[n]
            xyt[j] = (pose.x(), pose.y(), pose.theta())
        # Marginals are in each pose's own frame (GTSAM's convention): rotate x-y to the world.
        c, si = np.cos(xyt[:, 2]), np.sin(xyt[:, 2])
        rot = np.stack([np.stack([c, -si], axis=-1), np.stack([si, c], axis=-1)], axis=-2)
        covs = rot @ body @ np.transpose(rot, (0, 2, 1))
        strips = _ellipses(xyt[:, :2], covs, _ELLIPSE_SIGMAS).astype(np.float32)
        old = self._cov_sent
        if old is not None and old.shape == strips.shape:
            if float(np.abs(strips - old).max()) <= self._tol(exact):
                return
        self._cols.add("world/covariance", rr.LineStrips2D, strips=strips)
        self._cov_sent = strips

    # ------------------------------------------------------------- sf
    def _log_sf_step(self, s: ShortestFrontierStrategy) -> None:
        grid = s.map
        frame = grid.frame
        path = "world/global_map"
        if self._global_frame is None:
            self.rec.log(path, rr.AnnotationContext(_map_classes(_EST_COLOR)), static=True)
        classes = _classes(grid)
        if self._changed(path, classes):
            self.rec.log(path, _segmentation_batches(classes))
        if frame != self._global_frame:
            corner = self.start.compose(gtsam.Pose2(frame.origin[0], frame.origin[1], 0.0))
            self.rec.log(path, _pose_transform(corner, frame.resolution))
            self._global_frame = frame
        if isinstance(s, CostFrontierStrategy):
            self._log_cost_step(s)
        mask = s.last_frontier
        if mask is None or not mask.any():
            self._hide_frontiers()
            return
        cells = self._world_xy(frame.cell_to_xy(np.argwhere(mask)))
        reps = self._world_xy(np.array(s.last_representatives, dtype=float).reshape(-1, 2))
        self._log_frontiers([cells], reps)

    def _log_cost_step(self, s: CostFrontierStrategy) -> None:
        """The cost planner's own state: the frontier it chose and its blacklist."""
        if not self._cost_styled:
            self._cost_styled = True
            for path, color, radius in (
                ("world/frontiers/chosen", _CHOSEN_COLOR, 0.08),
                ("world/frontiers/blacklist", _BLACKLIST_COLOR, 0.15),
            ):
                self.rec.log(
                    path,
                    rr.Points2D.from_fields(
                        colors=_packed(color), radii=radius, draw_order=_Z_FRONT + 2
                    ),
                    static=True,
                )
        chosen = self._world_xy(s.map.frame.cell_to_xy(s.last_chosen_frontier()))
        black = self._world_xy(np.array(s.blacklisted_goals_xy, dtype=float).reshape(-1, 2))
        for path, xy in (("world/frontiers/chosen", chosen), ("world/frontiers/blacklist", black)):
            pts = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
            if self._changed(path, pts):
                self._cols.add(path, rr.Points2D, positions=pts)

    # --------------------------------------------------------- events
    def _log_arrival_events(self, step: Step, strategy: Strategy) -> None:
        a, d = step.arrival, step.decision
        k = step.step
        if a.kind in ("start", "new"):
            self._event(
                f"step {k}: new node {a.node}: {a.n_segments} frontier segments "
                f"({a.n_frontier_cells} cells), {a.n_new_children} children"
            )
        elif a.kind == "revisit":
            self._event(f"step {k}: back at node {a.node}")
        else:
            self._event(f"step {k}: goal reached, {a.n_segments} frontier groups")
        if not a.loop and not math.isnan(a.loop_score):
            self._event(f"step {k}: scan match rejected (score {a.loop_score:.2f})", "WARN")
        for text in strategy.events:  # what the arrival dropped, gave up or went on to, and why
            self._event(f"step {k}: {text}")
        if d.kind == DONE:
            self._event(f"step {k}: done: {d.reason}")
        else:
            target = f" node {d.target}" if d.target is not None else ""
            self._event(f"step {k}: go {d.kind}{target}, {d.path_length_m:.2f} m path ({d.reason})")


# ------------------------------------------------------------------ pure helpers
def _first_affected_key(loops: list[tuple[int, int]], n_seen: int) -> int:
    """Smallest pose key whose marginal can change once ``loops[n_seen:]`` joined the graph.

    The graph is a chain of odometry factors from the prior on key 0 plus loop factors
    ``(i, j)``. A key ``k`` that no loop spans (``i < k < j``) cuts the graph in two, and
    factors past it tell nothing about the keys before it; so every key below the lowest
    such cut at or under the new loops keeps its marginal. ``n_seen < 0``: key 0.
    """
    if n_seen < 0:
        return 0
    spans = [(min(i, j), max(i, j)) for i, j in loops]
    if len(spans) <= n_seen:
        return max((b for _, b in spans), default=0) + 1
    lo = min(a for a, _ in spans[n_seen:])
    while True:
        below = [a for a, b in spans if a < lo < b]
        if not below:
            return lo
        lo = min(below)


def _poses_xy(poses: list[gtsam.Pose2]) -> np.ndarray:
    return np.array([[p.x(), p.y()] for p in poses], dtype=float).reshape(-1, 2)


def _moved(old: gtsam.Pose2, new: gtsam.Pose2, reach_m: float) -> float:
    """Upper bound (metres) on how far a point within ``reach_m`` of a frame's origin moves
    when the frame goes from ``old`` to ``new``: ``|dt| + |dtheta| * reach``."""
    d = old.between(new)
    return math.hypot(d.x(), d.y()) + abs(d.theta()) * reach_m


def _pose_transform(pose: gtsam.Pose2, resolution: float | None = None) -> list[Any]:
    """A 2D pose as a translation and a rotation about z (a quaternion, Rerun's cheapest
    rotation); with ``resolution``, the pixel -> metre scale of a grid image whose first
    cell's corner is at ``pose``. Fields not given keep their last logged values."""
    half = 0.5 * pose.theta()
    return _transform_batches(
        translation=np.array([[pose.x(), pose.y(), 0.0]]),
        quaternion=np.array([[0.0, 0.0, math.sin(half), math.cos(half)]]),
        scale=None if resolution is None else np.array([[resolution, resolution, 1.0]]),
    )


def _segmentation_batches(classes: np.ndarray) -> list[Any]:
    """A (rows, cols) uint8 class image as the described batches of a SegmentationImage
    (opaque: the class colours carry the alpha), at a quarter of the archetype's cost."""
    rows, cols = classes.shape
    fmt = rrc.ImageFormat(width=cols, height=rows, channel_datatype="U8")
    return [
        rrc.BlobBatch(np.ascontiguousarray(classes, dtype=np.uint8).ravel()).described(_BUFFER),
        rrc.ImageFormatBatch(fmt).described(_FORMAT),
        *_MAP_STYLE,
    ]


def _transform_batches(
    translation: np.ndarray, quaternion: np.ndarray, scale: np.ndarray | None = None
) -> list[Any]:
    """Transform3D fields ((1, 3) translation, (1, 4) xyzw quaternion, (1, 3) scale) as
    described component batches: what ``Transform3D.from_fields`` makes, at half its cost."""
    out = [
        rrc.Translation3DBatch(translation).described(_TRANSLATION),
        rrc.RotationQuatBatch(quaternion).described(_QUATERNION),
    ]
    if scale is not None:
        out.append(rrc.Scale3DBatch(scale).described(_SCALE))
    return out


def _classes(grid: OccupancyGrid) -> np.ndarray:
    """uint8 (rows, cols) class ids: 0 unknown, 1 free, 2 occupied (row 0 = lowest y)."""
    return (grid.tristate() + 1).astype(np.uint8)


def _crop_known(classes: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """The bounding box of the known (non-zero) cells of a class image and its first
    (row, col); a grid with no known cell keeps one cell."""
    rows = np.flatnonzero(classes.any(axis=1))
    cols = np.flatnonzero(classes.any(axis=0))
    if not len(rows):
        return classes[:1, :1], (0, 0)
    r0, c0 = int(rows[0]), int(cols[0])
    return classes[r0 : rows[-1] + 1, c0 : cols[-1] + 1], (r0, c0)


def _map_hue(hue: int) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb((hue * 0.618034) % 1.0, 0.85, 0.75)
    return (int(255 * r), int(255 * g), int(255 * b))


def _map_classes(rgb: tuple[int, int, int], free_alpha: int = 55) -> list[rr.AnnotationInfo]:
    """Unknown transparent, free a light wash of ``rgb``, occupied ``rgb``."""
    return [
        rr.AnnotationInfo(0, "unknown", (0, 0, 0, 0)),
        rr.AnnotationInfo(1, "free", (*rgb, free_alpha)),
        rr.AnnotationInfo(2, "occupied", (*rgb, 230)),
    ]


@functools.cache
def _hue_context(hue: int) -> rr.AnnotationContext:
    """The classes of a local map in hue ``hue`` (built once: ~0.3 ms, a log ~0.1 ms)."""
    return rr.AnnotationContext(_map_classes(_map_hue(hue), free_alpha=_MEMBER_FREE_ALPHA))


def _palette(n: int) -> np.ndarray:
    """(n,) packed uint32 distinct colours (golden-ratio hues, warm-biased for frontiers)."""
    out = np.empty(n, dtype=np.uint32)
    for i in range(n):
        r, g, b = colorsys.hsv_to_rgb((0.95 + i * 0.618034) % 1.0, 0.9, 0.95)
        out[i] = _pack((int(255 * r), int(255 * g), int(255 * b)))
    return out


def _ellipses(centers: np.ndarray, covs: np.ndarray, n_sigma: float) -> np.ndarray:
    """(n, P, 2) closed polygons of the ``n_sigma`` ellipses of (n, 2, 2) covariances.

    Closed form for symmetric 2x2 matrices ``[[a, b], [b, c]]``: eigenvalues
    ``(a + c) / 2 +- sqrt(((a - c) / 2)^2 + b^2)``, major axis at ``atan2(2b, a - c) / 2``.
    """
    t = np.linspace(0.0, 2.0 * math.pi, _ELLIPSE_POINTS)
    a, b, c = covs[:, 0, 0], 0.5 * (covs[:, 0, 1] + covs[:, 1, 0]), covs[:, 1, 1]
    mean, half = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    major = n_sigma * np.sqrt(np.maximum(mean + half, 0.0))[:, None]
    minor = n_sigma * np.sqrt(np.maximum(mean - half, 0.0))[:, None]
    phi = (0.5 * np.arctan2(2.0 * b, a - c))[:, None]
    u, v = major * np.cos(t), minor * np.sin(t)  # (n, P) in the axes' frame
    x = centers[:, :1] + u * np.cos(phi) - v * np.sin(phi)
    y = centers[:, 1:] + u * np.sin(phi) + v * np.cos(phi)
    return np.stack([x, y], axis=-1)
