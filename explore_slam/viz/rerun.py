"""Rerun logging of an exploration run: an explorer observer and the default blueprint.

:class:`RerunObserver` turns the explorer's events into logs on an explicit
``rr.RecordingStream`` (never the global one), on two timelines: ``step`` (the decision
step index, one value per decision) and, when the experiment binds the simulation clock,
``sim_time`` (simulated seconds). The entity tree is stable::

    world                      static Transform3D scale (1, -1, 1): y up on screen
    world/ground_truth         static image of the world (only read of the World)
    world/local_maps/<id>      dfs: each map of the atlas, re-rendered only when it changes
    world/global_map           sf: the single global map
    world/frontiers/cells      frontier cells of the latest detection, one colour per segment
    world/frontiers/segments   their representative cells (Eq. 3)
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
metric corner of cell (0, 0)); since row 0 of every grid is its lowest ``y`` and a 2D view
draws ``y`` down, the ``world`` root flips ``y`` once and no array is ever flipped.

Logging is cheap: a map image is rendered and sent only when its members (or their
relative poses, by more than half a cell) change; a pose-graph correction re-sends only
its transform; tree, trajectories and ellipses are sent only when they changed.
"""

from __future__ import annotations

import colorsys
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import gtsam
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from explore_slam.errors import ConfigError
from explore_slam.explorer import Observer, Outcome, Step
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.metrics import ate_rmse
from explore_slam.strategies.base import DONE, Strategy
from explore_slam.strategies.local_tree import LocalTreeStrategy
from explore_slam.strategies.shortest_frontier import ShortestFrontierStrategy
from explore_slam.tree import NodeState

if TYPE_CHECKING:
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
    "coverage": "coverage (fraction of reachable free cells)",
    "travel_distance_m": "travel distance, odometry (m)",
    "ate_m": "ATE RMSE of arrivals (m)",
}
#: A map image is re-rendered when a member grid moved more than this many cells
#: (translation, or rotation at the grid's corner) relative to the map's frame.
RERENDER_CELLS = 0.5
#: A map's transform is re-sent when it moved more than this (metres, or radians): 1 mm
#: is far below a cell, and the pose graph moves every map a little at every step.
_POSE_EPS = 1e-3
#: Points per covariance ellipse.
_ELLIPSE_POINTS = 32
#: Ellipse size in standard deviations (2-sigma: ~86% of a 2D Gaussian's mass).
_ELLIPSE_SIGMAS = 2.0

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
# Draw orders: larger is on top.
_Z_TRUTH, _Z_MAPS, _Z_COV, _Z_EDGES, _Z_TRAJ, _Z_FRONT = -20.0, -10.0, 5.0, 10.0, 15.0, 20.0
_Z_PLAN, _Z_NODES, _Z_LOOPS, _Z_ROBOT = 22.0, 30.0, 35.0, 40.0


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
class _MapState:
    members: dict[int, gtsam.Pose2]
    """Pose of each member's grid in the map's render frame, when last rendered."""
    corner: gtsam.Pose2
    """Render frame's cell (0, 0) corner in the reference grid frame, when last rendered."""
    placed: gtsam.Pose2 | None = None
    """World pose of the image's cell (0, 0) corner, as last sent."""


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
        self.rec.set_time("step", sequence=0)
        s = self.start
        self._event(
            f"start: planner {strategy.name} at ({s.x():.2f}, {s.y():.2f}, {s.theta():.2f})"
        )

    def on_step(self, step: Step, strategy: Strategy) -> None:
        k = step.step
        self.rec.set_time("step", sequence=k)
        if self._sim_time is not None:
            self.rec.set_time("sim_time", duration=self._sim_time())
        estimates = strategy.arrival_estimates()
        here = estimates[-1]
        self._log_robot("world/robot/estimate", self.start.compose(here), _EST_COLOR)
        if self._true_pose is not None:
            true = self._true_pose()
            self._true_traj.append(true)
            self._log_robot("world/robot/true", true, _TRUE_COLOR)
            self._strip("world/trajectory/true", _poses_xy(self._true_traj), _TRUE_COLOR)
        self._strip("world/trajectory/estimate", self._world_xy(_poses_xy(estimates)), _EST_COLOR)
        odo = self._world_xy(_poses_xy(strategy.odometry_estimates()))
        self._strip("world/trajectory/odometry", odo, _ODOM_COLOR)
        self._log_plan(step)
        if isinstance(strategy, LocalTreeStrategy):
            self._log_tree_step(step, strategy)
        elif isinstance(strategy, ShortestFrontierStrategy):
            self._log_sf_step(strategy)
        self._log_arrival_events(step, strategy)
        self._scalar("decision_time_ms", 1e3 * step.decision_time_s)
        if k == 0:  # then once after every move (on_move)
            self._scalar("travel_distance_m", 0.0)
        if self._coverage is not None:
            self._scalar("coverage", self._coverage())
        if self._true_pose is not None:
            n = min(len(estimates), len(self._true_traj))
            self._scalar("ate_m", ate_rmse(estimates[:n], self._true_traj[:n]))

    def on_move(self, step: Step, strategy: Strategy) -> None:
        self._travel_m += step.distance_m
        self.rec.set_time("step", sequence=step.step)
        if self._sim_time is not None:
            self.rec.set_time("sim_time", duration=self._sim_time())
        text = f"step {step.step}: moved {step.distance_m:.2f} m"
        if step.contact:
            self._event(text + " and touched an obstacle", "WARN")
        else:
            self._event(text, "DEBUG")
        self._scalar("travel_distance_m", self._travel_m)

    def on_finish(self, outcome: Outcome, strategy: Strategy) -> None:
        self._event(
            f"finished: {outcome.status} ({outcome.reason}) after {len(outcome.steps)} steps, "
            f"{outcome.travel_m:.1f} m, {strategy.n_nodes} nodes, "
            f"{strategy.n_loop_closures} loop closures"
        )

    # ------------------------------------------------------------ static
    def _log_static(self, world: World) -> None:
        rec = self.rec
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        # Obstacles mid grey, free space near white, so coloured maps stand out on top.
        img = np.where(world.occupied, 120, 250).astype(np.uint8)
        ox, oy = world.origin
        rec.log(
            "world/ground_truth",
            _grid_transform(gtsam.Pose2(ox, oy, 0.0), world.resolution),
            rr.Image(img, color_model="L", draw_order=_Z_TRUTH),
            static=True,
        )
        for name, label in METRICS.items():
            rec.log(f"metrics/{name}", rr.SeriesLines(names=label), static=True)

    def _reset(self) -> None:
        self._travel_m = 0.0
        self._true_traj: list[gtsam.Pose2] = []
        self._maps: dict[int, _MapState] = {}
        self._sent: dict[str, bytes] = {}
        self._states: dict[int, NodeState] = {}
        self._n_loops = 0
        self._loop_shown = False
        self._frontier_src: object = None
        self._frontier_shown = False
        self._global_frame: GridFrame | None = None
        self._cov_body: dict[int, np.ndarray] = {}
        self._cov_loops = -1

    # ---------------------------------------------------------- helpers
    def _world_xy(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) estimate-frame points to the world frame through the start pose."""
        return _transform_xy(self.start, xy)

    def _changed(self, path: str, *arrays: Any) -> bool:
        """Whether the data for ``path`` differs from what was sent last (and remember it)."""
        sig = b"|".join(np.ascontiguousarray(a).tobytes() for a in arrays)
        if self._sent.get(path) == sig:
            return False
        self._sent[path] = sig
        return True

    def _strip(self, path: str, xy: np.ndarray, color: tuple[int, int, int]) -> None:
        xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
        if not self._changed(path, xy):
            return
        self.rec.log(path, rr.LineStrips2D([xy], colors=[color], radii=0.03, draw_order=_Z_TRAJ))

    def _log_robot(self, path: str, pose: gtsam.Pose2, color: tuple[int, int, int]) -> None:
        r = self.robot_radius_m
        xy = [[pose.x(), pose.y()]]
        head = [[2.0 * r * math.cos(pose.theta()), 2.0 * r * math.sin(pose.theta())]]
        self.rec.log(
            path,
            rr.Points2D(xy, radii=r, colors=[(*color, 160)], draw_order=_Z_ROBOT),
            rr.Arrows2D(origins=xy, vectors=head, colors=[color], radii=0.03, draw_order=_Z_ROBOT),
        )

    def _log_plan(self, step: Step) -> None:
        d = step.decision
        if d.kind == DONE or len(d.waypoints) < 2:
            pts = np.zeros((0, 2), dtype=np.float32)
        else:
            pts = self._world_xy(np.asarray(d.waypoints, dtype=float)).astype(np.float32)
        if self._changed("world/robot/plan", pts):
            strips = [pts] if len(pts) else []
            self.rec.log(
                "world/robot/plan",
                rr.LineStrips2D(strips, colors=[_PLAN_COLOR], radii=0.04, draw_order=_Z_PLAN),
            )

    def _scalar(self, name: str, value: float) -> None:
        if math.isfinite(value):
            self.rec.log(f"metrics/{name}", rr.Scalars(float(value)))

    def _event(self, text: str, level: str = "INFO") -> None:
        self.rec.log("events", rr.TextLog(text, level=level))

    def _log_frontiers(self, segments: list[np.ndarray], representatives: np.ndarray) -> None:
        """``segments``: world-frame (k_i, 2) cells per segment; ``representatives`` (m, 2)."""
        if segments:
            cells = np.concatenate(segments).astype(np.float32)
            ids = np.concatenate([np.full(len(c), i) for i, c in enumerate(segments)])
            colors = _palette(len(segments))[ids]
        else:
            cells = np.zeros((0, 2), np.float32)
            colors = np.zeros((0, 3), np.uint8)
        self.rec.log(
            "world/frontiers/cells",
            rr.Points2D(cells, colors=colors, radii=0.05, draw_order=_Z_FRONT),
        )
        reps = np.asarray(representatives, dtype=np.float32).reshape(-1, 2)
        self.rec.log(
            "world/frontiers/segments",
            rr.Points2D(reps, colors=_palette(len(reps)), radii=0.12, draw_order=_Z_FRONT + 1),
        )
        self._frontier_shown = len(cells) > 0 or len(reps) > 0

    def _hide_frontiers(self) -> None:
        if self._frontier_shown:
            self._log_frontiers([], np.zeros((0, 2)))

    # ------------------------------------------------------------ dfs
    def _log_tree_step(self, step: Step, s: LocalTreeStrategy) -> None:
        self._log_local_maps(s)
        self._log_tree(s)
        self._log_dfs_frontiers(step, s)
        self._log_loops(s)
        self._log_covariances(s)

    def _log_local_maps(self, s: LocalTreeStrategy) -> None:
        """Each atlas map as an image: rendered when it changes, re-placed when it moves."""
        atlas = s.atlas
        res = s.res
        for mid in [m for m in self._maps if m not in atlas.maps]:
            self.rec.log(f"world/local_maps/{mid}", rr.Clear(recursive=True))
            del self._maps[mid]
        for mid, m in atlas.maps.items():
            # Render frame: the reference node's grid frame (axis-aligned with the estimate
            # frame as it was when that node was made, so member grids barely resample).
            to_ref = atlas.grid_poses[m.reference].inverse()
            members = {
                k: to_ref.compose(p).compose(atlas.grid_poses[k]) for k, p in m.poses.items()
            }
            state = self._maps.get(mid)
            path = f"world/local_maps/{mid}"
            if state is None or _needs_render(state.members, members, atlas, res):
                frame = _cover(members, {k: atlas.grids[k].frame for k in members}, res)
                placed = [(k, p) for k, p in m.poses.items()]
                grid = atlas.render(placed, atlas.grid_poses[m.reference], frame)
                corner = gtsam.Pose2(frame.origin[0], frame.origin[1], 0.0)
                if state is None:
                    self.rec.log(path, rr.AnnotationContext(_map_classes(_map_hue(mid))))
                elif set(state.members) != set(members):
                    self._event(f"map {mid} now holds nodes {sorted(members)}", "DEBUG")
                self.rec.log(path, _segmentation(grid))
                state = _MapState(members, corner)
                self._maps[mid] = state
            # Pose of the image's corner in the world: start * map frame * reference grid.
            ref_grid = atlas.frame_pose[mid].compose(atlas.grid_poses[m.reference])
            placed_world = self.start.compose(ref_grid).compose(state.corner)
            if state.placed is None or not _same_pose(state.placed, placed_world):
                self.rec.log(path, _grid_transform(placed_world, res))
                state.placed = placed_world

    def _log_tree(self, s: LocalTreeStrategy) -> None:
        tree = s.tree
        ids = sorted(tree.nodes)
        xy = self._world_xy(np.array([s.node_position(i) for i in ids], dtype=float))
        xy = xy.astype(np.float32)
        states = [tree.nodes[i].state for i in ids]
        for i, st in zip(ids, states, strict=True):
            old = self._states.get(i)
            if st is NodeState.RETIRED and old is not NodeState.RETIRED:
                reason = tree.nodes[i].retired_reason or "retired"
                self._event(f"node {i} retired: {reason}")
            self._states[i] = st
        codes = np.array([list(NodeState).index(st) for st in states], dtype=np.int8)
        if not self._changed("world/tree/nodes", xy, codes):
            return
        colors = [_STATE_COLORS[st] for st in states]
        self.rec.log(
            "world/tree/nodes",
            rr.Points2D(
                xy,
                radii=0.12,
                colors=colors,
                labels=[str(i) for i in ids],
                show_labels=True,
                draw_order=_Z_NODES,
            ),
        )
        index = {i: j for j, i in enumerate(ids)}
        children = [i for i in ids if tree.nodes[i].parent is not None]
        parents = [index[tree.nodes[i].parent] for i in children]  # type: ignore[index]
        # (n, 2, 2) parent -> child segments: one array, rerun's fast path.
        strips = np.stack([xy[parents], xy[[index[i] for i in children]]], axis=1)
        edge_colors = [_STATE_COLORS[tree.nodes[i].state] for i in children]
        self.rec.log(
            "world/tree/edges",
            rr.LineStrips2D(strips, colors=edge_colors, radii=0.025, draw_order=_Z_EDGES),
        )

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
            _transform_xy(grid_world, frame.cell_to_xy(seg.cells)) for seg in result.segments
        ]
        reps = np.array([seg.representative_xy for seg in result.segments], dtype=float)
        self._log_frontiers(segments, _transform_xy(grid_world, reps.reshape(-1, 2)))

    def _log_loops(self, s: LocalTreeStrategy) -> None:
        new = s.loops[self._n_loops :]
        self._n_loops = len(s.loops)
        if not new:
            if self._loop_shown:
                self.rec.log("world/loops", rr.LineStrips2D([]))
                self._loop_shown = False
            return
        strips, labels = [], []
        for lc in new:
            seq = [*lc.sequence, lc.sequence[0]]
            xy = self._world_xy(np.array([s.node_position(n) for n in seq], dtype=float))
            strips.append(xy.astype(np.float32))
            labels.append(lc.text)
            text = f"loop {lc.text} closed ({lc.kind}, scan-match score {lc.score:.2f})"
            self.rec.log("world/loops", rr.TextLog(text, level="INFO"))
            self._event(text)
        self.rec.log(
            "world/loops",
            rr.LineStrips2D(
                strips,
                colors=[_LOOP_COLOR],
                radii=0.08,
                labels=labels,
                show_labels=True,
                draw_order=_Z_LOOPS,
            ),
        )
        self._loop_shown = True

    def _log_covariances(self, s: LocalTreeStrategy) -> None:
        """2-sigma x-y ellipses of each visited node's first-arrival pose.

        A pose's marginal changes only when a loop factor joins the graph: a new pose with
        one odometry factor leaves every older marginal as it was. So the (body-frame)
        marginals are kept until the number of loop factors changes.
        """
        nodes = sorted(s.node_key)
        if not nodes:
            return
        if s.graph.n_loops != self._cov_loops:
            self._cov_body.clear()
            self._cov_loops = s.graph.n_loops
        centers = np.empty((len(nodes), 2))
        covs = np.empty((len(nodes), 2, 2))
        for j, n in enumerate(nodes):
            key = s.node_key[n]
            body = self._cov_body.get(key)
            if body is None:
                body = self._cov_body[key] = s.graph.covariance(key)[:2, :2]
            pose = self.start.compose(s.graph.pose(key))
            # Marginal in the pose's own frame (GTSAM's convention): rotate x-y to the world.
            c, si = math.cos(pose.theta()), math.sin(pose.theta())
            rot = np.array([[c, -si], [si, c]])
            covs[j] = rot @ body @ rot.T
            centers[j] = (pose.x(), pose.y())
        strips = _ellipses(centers, covs, _ELLIPSE_SIGMAS).astype(np.float32)
        if not self._changed("world/covariance", strips):
            return
        self.rec.log(
            "world/covariance",
            rr.LineStrips2D(strips, colors=[_COV_COLOR], radii=0.015, draw_order=_Z_COV),
        )

    # ------------------------------------------------------------- sf
    def _log_sf_step(self, s: ShortestFrontierStrategy) -> None:
        grid = s.map
        frame = grid.frame
        path = "world/global_map"
        if self._global_frame is None:
            self.rec.log(path, rr.AnnotationContext(_map_classes(_EST_COLOR)), static=True)
        self.rec.log(path, _segmentation(grid))
        if frame != self._global_frame:
            corner = self.start.compose(gtsam.Pose2(frame.origin[0], frame.origin[1], 0.0))
            self.rec.log(path, _grid_transform(corner, frame.resolution))
            self._global_frame = frame
        mask = s.last_frontier
        if mask is None or not mask.any():
            self._hide_frontiers()
            return
        cells = self._world_xy(frame.cell_to_xy(np.argwhere(mask)))
        reps = self._world_xy(np.array(s.last_representatives, dtype=float).reshape(-1, 2))
        self._log_frontiers([cells], reps)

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
        if d.kind == DONE:
            self._event(f"step {k}: done: {d.reason}")
        else:
            target = f" node {d.target}" if d.target is not None else ""
            self._event(f"step {k}: go {d.kind}{target}, {d.path_length_m:.2f} m path ({d.reason})")


# ------------------------------------------------------------------ pure helpers
def _poses_xy(poses: list[gtsam.Pose2]) -> np.ndarray:
    return np.array([[p.x(), p.y()] for p in poses], dtype=float).reshape(-1, 2)


def _transform_xy(pose: gtsam.Pose2, xy: np.ndarray) -> np.ndarray:
    """(N, 2) points of ``pose``'s frame in the outer frame (through ``pose.matrix()``)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    m = pose.matrix()
    return xy @ m[:2, :2].T + m[:2, 2]


def _same_pose(a: gtsam.Pose2, b: gtsam.Pose2) -> bool:
    return bool(np.all(np.abs(gtsam.Pose2.Logmap(a.between(b))) < _POSE_EPS))


def _grid_transform(corner: gtsam.Pose2, resolution: float) -> rr.Transform3D:
    """Image pixel (col, row) -> metres: scale by the resolution, then the corner's pose."""
    return rr.Transform3D(
        translation=[corner.x(), corner.y(), 0.0],
        rotation_axis_angle=rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0], radians=corner.theta()),
        scale=[resolution, resolution, 1.0],
    )


def _classes(grid: OccupancyGrid) -> np.ndarray:
    """uint8 (rows, cols) class ids: 0 unknown, 1 free, 2 occupied (row 0 = lowest y)."""
    return (grid.tristate() + 1).astype(np.uint8)


def _segmentation(grid: OccupancyGrid) -> rr.SegmentationImage:
    """The grid as class ids, opaque (the class colours carry the transparency)."""
    return rr.SegmentationImage(_classes(grid), opacity=1.0, draw_order=_Z_MAPS)


def _map_hue(map_id: int) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb((map_id * 0.618034) % 1.0, 0.85, 0.75)
    return (int(255 * r), int(255 * g), int(255 * b))


def _map_classes(rgb: tuple[int, int, int]) -> list[rr.AnnotationInfo]:
    """Unknown transparent, free a light wash of ``rgb``, occupied ``rgb``."""
    return [
        rr.AnnotationInfo(0, "unknown", (0, 0, 0, 0)),
        rr.AnnotationInfo(1, "free", (*rgb, 55)),
        rr.AnnotationInfo(2, "occupied", (*rgb, 230)),
    ]


def _palette(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours (golden-ratio hues, warm-biased for frontiers)."""
    out = np.empty((n, 3), dtype=np.uint8)
    for i in range(n):
        r, g, b = colorsys.hsv_to_rgb((0.95 + i * 0.618034) % 1.0, 0.9, 0.95)
        out[i] = (int(255 * r), int(255 * g), int(255 * b))
    return out


def _corners(frame: GridFrame) -> np.ndarray:
    xmin, ymin, xmax, ymax = frame.extent
    return np.array([[xmin, ymin], [xmax, ymin], [xmin, ymax], [xmax, ymax]], dtype=float)


def _cover(members: dict[int, gtsam.Pose2], frames: dict[int, GridFrame], res: float) -> GridFrame:
    """The cell-aligned frame (in the render frame) that covers every member grid."""
    pts = np.concatenate([_transform_xy(members[k], _corners(frames[k])) for k in members])
    x0 = math.floor(pts[:, 0].min() / res) * res
    y0 = math.floor(pts[:, 1].min() / res) * res
    cols = max(1, math.ceil((pts[:, 0].max() - x0) / res - 1e-9))
    rows = max(1, math.ceil((pts[:, 1].max() - y0) / res - 1e-9))
    return GridFrame(res, (x0, y0), (rows, cols))


def _needs_render(
    old: dict[int, gtsam.Pose2], new: dict[int, gtsam.Pose2], atlas: Any, res: float
) -> bool:
    """Members changed, or one moved by more than :data:`RERENDER_CELLS` cells."""
    if set(old) != set(new):
        return True
    tol = RERENDER_CELLS * res
    for k, p in new.items():
        d = old[k].between(p)
        xmin, ymin, xmax, ymax = atlas.grids[k].frame.extent
        reach = math.hypot(max(-xmin, xmax), max(-ymin, ymax))
        if math.hypot(d.x(), d.y()) + abs(d.theta()) * reach > tol:
            return True
    return False


def _ellipses(centers: np.ndarray, covs: np.ndarray, n_sigma: float) -> np.ndarray:
    """(n, P, 2) closed polygons of the ``n_sigma`` ellipses of (n, 2, 2) covariances."""
    t = np.linspace(0.0, 2.0 * math.pi, _ELLIPSE_POINTS)
    circle = np.stack([np.cos(t), np.sin(t)])  # (2, P)
    vals, vecs = np.linalg.eigh(0.5 * (covs + np.transpose(covs, (0, 2, 1))))
    axes = vecs * (n_sigma * np.sqrt(np.maximum(vals, 0.0)))[:, None, :]  # (n, 2, 2)
    return centers[:, None, :] + np.transpose(axes @ circle, (0, 2, 1))
