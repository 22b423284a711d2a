"""The SLAM front end every planner shares: laser odometry, registration, verification.

What a strategy needs to turn scans and wheel odometry into pose-graph factors, whatever it
does with the corrected poses afterwards:

* :meth:`FrontEnd.add_leg`: the odometry factor of one leg, by laser odometry along the
  leg's trail scans (ICP of each consecutive pair, gated against wheel odometry and fused
  with it) or, without a trail, wheel odometry with the motion model's covariance;
* :class:`LaserLeg` (:meth:`FrontEnd.start_leg`): that laser odometry computed as the robot
  drives, each scan along the leg registered when it is taken, so that the arrival is left
  with the last pair only;
* :meth:`FrontEnd.register`: ICP of a scan against a reference scan from a guess, with the
  acceptance checks of ``slam.icp_*``;
* :meth:`FrontEnd.consistent`: the chi-square gate of a measured relative pose against the
  pose graph's prediction;
* :meth:`FrontEnd.verify`: that gate for a match about to become a loop factor, where
  ``slam.corrupt_loop_fraction`` injects wrong matches first (:mod:`explore_slam.slam.faults`);
* :meth:`FrontEnd.register_with`: an arrival registered by ICP against earlier arrivals'
  scans from the graph's prediction, each registration that passes both added as a robust
  factor;
* :meth:`FrontEnd.match`: an arrival matched against an earlier view however far the graph's
  prediction may be off: a correlative search of that view's map over the prediction's
  window, polished by ICP; ICP alone when the prediction is within ICP's basin
  (:meth:`FrontEnd.within_icp_basin`). The loop closures of every planner go through it.
  :class:`MatchMaps` keeps the views' prepared maps for the ones matched most recently.

Frames and conventions are those of :mod:`explore_slam.slam.pose_graph`: ``gtsam.Pose2`` in
metres and radians, covariances (3, 3) in GTSAM's tangent convention (x, y in the frame of
the later pose, then heading).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from explore_slam.config import GridConfig, MotionConfig, SlamConfig
from explore_slam.grid import GridFrame, OccupancyGrid
from explore_slam.sim.lidar import Scan
from explore_slam.slam.faults import FaultModel
from explore_slam.slam.icp import (
    DEGENERATE_RATIO,
    ReferenceScan,
    prepare,
    register,
    without_degenerate,
)
from explore_slam.slam.odometry import leg_covariance, propagate
from explore_slam.slam.pose_graph import PoseGraph
from explore_slam.slam.scan_match import (
    MatchMap,
    match_scan,
    prepare_map,
    prior_sigmas,
    window_from_covariance,
)

__all__ = [
    "FrontEnd",
    "LaserLeg",
    "LoopMeasurement",
    "MatchMaps",
    "fuse",
    "gate_distance",
    "scan_map",
    "within_gate",
]

#: Points a scan must return for a match to be tried.
_MIN_MATCH_POINTS = 10


@dataclass(frozen=True)
class LoopMeasurement:
    """A scan match (:meth:`FrontEnd.match`): the robot's pose relative to an earlier view."""

    pose: gtsam.Pose2
    covariance: np.ndarray
    """(3, 3) in GTSAM's convention (x, y in the robot's frame, then heading)."""
    score: float
    """The correlative match's score; NaN for a match made by ICP alone
    (``slam.icp_first``)."""
    ok: bool
    """It passed every check and the chi-square gate: a loop factor may be made of it."""
    floor: np.ndarray | None = None
    """Floor sigmas (x, y, heading) of the factor; None for the pose graph's loop floors."""


def fuse(
    a: gtsam.Pose2, cov_a: np.ndarray, b: gtsam.Pose2, cov_b: np.ndarray
) -> tuple[gtsam.Pose2, np.ndarray]:
    """Two independent measurements of one relative pose, fused by their information (linearised
    at ``a``; covariances in GTSAM's tangent convention): a registration that leaves a direction
    undetermined (:func:`~explore_slam.slam.icp.without_degenerate`) takes it from the other."""
    eps = 1e-12 * np.eye(3)
    info_a = np.linalg.inv(np.asarray(cov_a, dtype=float) + eps)
    info_b = np.linalg.inv(np.asarray(cov_b, dtype=float) + eps)
    cov = np.linalg.inv(info_a + info_b)
    xi_b = np.asarray(gtsam.Pose2.Logmap(a.between(b)), dtype=float)
    xi = cov @ (info_b @ xi_b)
    return a.compose(gtsam.Pose2.Expmap(xi)), np.asarray(0.5 * (cov + cov.T))


def gate_distance(
    predicted: gtsam.Pose2,
    predicted_cov: np.ndarray,
    measured: gtsam.Pose2,
    measured_cov: np.ndarray,
) -> float:
    """Squared Mahalanobis distance of ``measured`` from ``predicted`` (GTSAM's tangent
    convention) under the sum of the two covariances, regularised by 1e-12 (m^2, rad^2: under
    ``noise: off`` a trail step's covariances are all but singular); inf where it cannot be
    computed."""
    xi = np.asarray(gtsam.Pose2.Logmap(predicted.between(measured)), dtype=float)
    s = np.asarray(predicted_cov, dtype=float) + np.asarray(measured_cov, dtype=float)
    try:
        d2 = float(xi @ np.linalg.solve(s + 1e-12 * np.eye(3), xi))
    except np.linalg.LinAlgError:
        return math.inf
    return d2 if np.isfinite(d2) else math.inf


def within_gate(
    predicted: gtsam.Pose2,
    predicted_cov: np.ndarray,
    measured: gtsam.Pose2,
    measured_cov: np.ndarray,
    config: SlamConfig,
) -> bool:
    """Chi-square test of ``measured`` against ``predicted``: their :func:`gate_distance` is
    at most ``match_gate_chi2``. The gate of every scan match against the pose graph, and of a
    trail step's laser odometry against its wheel odometry (ICP sliding along a corridor or
    pairing a thin wall's faces is refused)."""
    d2 = gate_distance(predicted, predicted_cov, measured, measured_cov)
    return d2 <= config.match_gate_chi2


class FrontEnd:
    """Laser odometry, ICP registration and gating for one run (stateless but for its config
    and the ledger of injected wrong matches, :attr:`faults`).

    ``slam`` and ``motion`` are the run's sections; ``range_sigma_m`` the scanner's range
    noise (metres), which sets ICP's pairing distance floor; ``seed`` the run's seed, for the
    wrong matches of ``slam.corrupt_loop_fraction`` (:attr:`faults`).
    """

    def __init__(self, slam: SlamConfig, motion: MotionConfig, range_sigma_m: float, seed: int = 0):
        self.slam = slam
        self.motion = motion
        self.range_sigma_m = float(range_sigma_m)
        self.faults = FaultModel(slam.corrupt_loop_fraction, seed)
        """The injected wrong matches and their ledger (testing the gate and robust loss)."""

    @property
    def icp_floor(self) -> np.ndarray:
        """Floor sigmas (x, y, heading) of an ICP factor: ``slam.icp_sigma_*``."""
        s = self.slam
        return np.array([s.icp_sigma_xy_m, s.icp_sigma_xy_m, s.icp_sigma_theta_rad])

    # ------------------------------------------------------------ legs
    def add_leg(
        self,
        graph: PoseGraph,
        key: int,
        odometry: gtsam.Pose2,
        distance_m: float,
        departure: gtsam.Pose2,
        waypoints: np.ndarray,
        last_scan: Scan | None = None,
        trail: Sequence[tuple[gtsam.Pose2, Scan]] = (),
        scan: Scan | None = None,
        last_ref: ReferenceScan | None = None,
        leg: LaserLeg | None = None,
    ) -> bool:
        """The odometry factor ``key - 1 -> key`` of the leg that ended at arrival ``key``;
        returns whether it came from laser odometry (else wheel odometry).

        Wheel odometry with the motion model's covariance of the leg as planned (from
        ``departure`` through ``waypoints``, estimate frame; its turns weigh most), or, with
        scans along the leg (``last_scan`` at the departure, the ``trail`` with each scan's
        odometry from the departure, ``scan`` at the arrival), laser odometry: each
        consecutive pair registered by ICP from their wheel-odometry offset (a pair ICP
        cannot register, or whose registration fails the chi-square gate against the wheel
        odometry with its covariance times ``slam.trail_gate_inflation``, keeps its wheel
        odometry and the motion model's covariance; one that passes is fused with it),
        composed with its covariance propagated. ``last_ref``: ``last_scan`` already prepared
        for ICP (:func:`~explore_slam.slam.icp.prepare`), if the caller keeps it. ``leg``:
        the leg's laser odometry as fed while the robot drove (:meth:`start_leg`), which
        then only registers what it has not yet (``last_scan`` and ``last_ref`` unused).
        """
        motion = self.motion
        if last_scan is None or scan is None or not trail:
            cov = leg_covariance(departure, waypoints, motion)
            graph.add_odometry(key - 1, key, odometry, distance_m, cov)
            return False
        if leg is None:
            leg = self.start_leg(last_scan, last_ref)
        total, cov = leg.close(trail, odometry, scan)
        s = self.slam
        # The laser leg is floored like a registration, or like the wheel odometry where that
        # is tighter (exact under ``noise: off``).
        floor = np.minimum(
            self.icp_floor,
            [s.odom_sigma_xy_floor_m, s.odom_sigma_xy_floor_m, s.odom_sigma_theta_floor_rad],
        )
        graph.add_odometry(key - 1, key, total, distance_m, cov, floor_sigmas=floor)
        return True

    def laser_leg(
        self,
        last_scan: Scan,
        trail: Sequence[tuple[gtsam.Pose2, Scan]],
        odometry: gtsam.Pose2,
        scan: Scan,
        last_ref: ReferenceScan | None = None,
    ) -> tuple[gtsam.Pose2, np.ndarray]:
        """The leg's relative pose and covariance (3, 3) by laser odometry (:meth:`add_leg`;
        ``last_ref``: ``last_scan`` prepared for ICP, or None), all of it at once: what a
        :class:`LaserLeg` fed the trail while the robot drove gives at the arrival."""
        return LaserLeg(self, last_scan, last_ref).close(trail, odometry, scan)

    def start_leg(self, last_scan: Scan, last_ref: ReferenceScan | None = None) -> LaserLeg:
        """Laser odometry of a leg that sets off where ``last_scan`` was taken, to be fed
        its trail scans as they come (:class:`LaserLeg`)."""
        return LaserLeg(self, last_scan, last_ref)

    def odometry_step(
        self, reference: np.ndarray | ReferenceScan, points: np.ndarray, guess: gtsam.Pose2
    ) -> tuple[gtsam.Pose2, np.ndarray]:
        """One step of laser odometry: the scan ``points`` registered against the scan
        before it (``reference``) from their wheel-odometry offset ``guess``, gated against
        it (covariance times ``slam.trail_gate_inflation``) and fused with it; the wheel
        odometry and the motion model's covariance where ICP fails or the gate refuses."""
        s = self.slam
        q = leg_covariance(gtsam.Pose2(), np.array([[guess.x(), guess.y()]]), self.motion)
        found = self.register(points, reference, guess)
        if found is not None:
            pose, c_icp = found
            if within_gate(guess, q * s.trail_gate_inflation, pose, c_icp, s):
                return fuse(pose, c_icp, guess, q)
        return guess, q

    # ---------------------------------------------------- registration
    def register(
        self, points: np.ndarray, reference: np.ndarray | ReferenceScan, guess: gtsam.Pose2
    ) -> tuple[gtsam.Pose2, np.ndarray] | None:
        """ICP of ``points`` against ``reference`` from ``guess``: the pose and its covariance
        (scaled by ``slam.icp_cov_scale``, degenerate directions emptied) if the registration
        passes ``slam.icp_*`` (converged, enough pairs, small residual), else None."""
        s = self.slam
        r = register(points, reference, guess, s.icp_max_distance_m, self.range_sigma_m)
        if r is None or not r.converged:
            return None
        if r.inlier_fraction < s.icp_min_inliers or r.rmse_m > s.icp_max_rmse_m:
            return None
        return r.pose, without_degenerate(r.covariance * s.icp_cov_scale, DEGENERATE_RATIO)

    def consistent(
        self,
        graph: PoseGraph,
        i: int,
        j: int,
        prior_cov: np.ndarray,
        measured: gtsam.Pose2,
        match_cov: np.ndarray,
    ) -> bool:
        """Chi-square gate of a measurement of pose ``j`` in frame ``i`` against the graph.

        Innovation ``xi = Logmap(predicted^-1 * measured)`` (x, y in the frame of ``j``,
        then heading; metres, radians), with ``predicted = graph.between(i, j)``; its
        covariance is the prediction's (``prior_cov``, :meth:`PoseGraph.between_covariance`)
        plus the match's. A match farther than ``slam.match_gate_chi2`` (squared Mahalanobis
        distance) is an alias of a repeated structure, not a measurement of this pose.
        """
        return within_gate(graph.between(i, j), prior_cov, measured, match_cov, self.slam)

    def verify(
        self,
        graph: PoseGraph,
        i: int,
        j: int,
        prior_cov: np.ndarray,
        measured: gtsam.Pose2,
        match_cov: np.ndarray,
        points: np.ndarray,
    ) -> tuple[gtsam.Pose2, bool]:
        """The last check of a match of pose ``j`` in frame ``i`` before it becomes a loop
        factor: ``(measurement, passes)`` by :meth:`consistent`. With
        ``slam.corrupt_loop_fraction`` the measurement may first be replaced by a wrong one
        (:class:`~explore_slam.slam.faults.FaultModel`; ``points`` (n, 2): the matched scan's
        hit endpoints in frame ``j``, whose walls orient the fault), which is then what is
        gated and returned."""
        measured, fault = self.faults.inject(graph, i, j, measured, points)
        d2 = gate_distance(graph.between(i, j), prior_cov, measured, match_cov)
        ok = d2 <= self.slam.match_gate_chi2
        self.faults.judged(fault, ok, d2)
        return measured, ok

    def register_with(
        self,
        graph: PoseGraph,
        key: int,
        points: np.ndarray,
        references: Sequence[tuple[int, ReferenceScan]],
    ) -> int:
        """Register arrival ``key``'s scan (``points`` (n, 2), its robot frame) by ICP with
        the scans of earlier arrivals, ``(their key, their prepared scan)``, each from the
        graph's prediction; each registration that passes ICP's checks and
        :meth:`verify` adds a robust factor (floored by :attr:`icp_floor`). The graph catches
        up before each registration (:meth:`PoseGraph.catch_up`), so its prediction includes
        every factor so far (those of the registrations before it too). Returns how many
        factors were added."""
        added = 0
        for k, ref in references:
            graph.catch_up()  # every factor so far, this loop's included
            found = self.register(points, ref, graph.between(k, key))
            if found is None:
                continue
            # The prediction's covariance (a joint marginal: its cost grows with the graph)
            # only for a registration that passed ICP's checks.
            prior = graph.between_covariance(k, key)
            pose, ok = self.verify(graph, k, key, prior, found[0], found[1], points)
            if not ok:
                continue
            cov = found[1]
            graph.add_loop(k, key, pose, cov, self.icp_floor)
            added += 1
        return added

    def within_icp_basin(self, cov: np.ndarray, range_m: float) -> bool:
        """Whether a match with the prior ``cov`` (3, 3, GTSAM's convention) needs no
        correlative search (``slam.icp_first``): ``match_window_sigmas`` standard deviations
        of it, in x/y (the widest direction) plus in heading at ``range_m`` (metres), are
        within ICP's first pairing distance, ``icp_max_distance_m``."""
        s = self.slam
        sigmas = prior_sigmas(cov) if s.icp and s.icp_first else None
        if sigmas is None:
            return False
        spread = sigmas[0] + range_m * sigmas[1]
        return s.match_window_sigmas * spread <= s.icp_max_distance_m

    def match(
        self,
        graph: PoseGraph,
        i: int,
        key: int,
        scan: Scan,
        reference: Callable[[], ReferenceScan | None],
        view_pose: gtsam.Pose2,
        match_map: Callable[[], tuple[MatchMap, gtsam.Pose2]],
        hit_extension_m: float,
    ) -> LoopMeasurement | None:
        """Match arrival ``key``'s ``scan`` against the view of pose ``i``: where is the
        robot in that view's frame? None when the scan returns too little to try.

        ``view_pose`` is the view's pose in the estimate frame the match is read against;
        ``reference()`` gives the view's scan prepared for ICP (None if it has none),
        ``match_map()`` its map prepared for the correlative matcher and the pose of that
        map's frame in the estimate frame. Both are asked for only when needed.

        A correlative search of the map over the window of the prediction's covariance
        (:func:`~explore_slam.slam.scan_match.window_from_covariance`), polished by ICP
        against the reference: where the two disagree (the faces of a thin wall, a repeated
        structure) or ICP finds too little to pair, neither is trusted. When the prediction
        is narrower than ICP's basin (:meth:`within_icp_basin`), ICP alone from it. Either
        then passes the chi-square gate (:meth:`verify`) or is not ``ok``.
        """
        # Endpoints pushed like the mapped hits, so they meet the map's wall cells squarely.
        r = scan.ranges[scan.hits] + hit_extension_m
        a = scan.angles[scan.hits]
        pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        if len(pts) < _MIN_MATCH_POINTS:
            return None
        s = self.slam
        points = scan.points()
        cov = graph.between_covariance(i, key)
        if self.within_icp_basin(cov, float(np.median(r))):
            # The prediction is as good a start as a correlative search would give ICP.
            ref = reference()
            icp = None if ref is None else self.register(points, ref, graph.between(i, key))
            if icp is None:
                return LoopMeasurement(gtsam.Pose2(), cov, math.nan, False)
            measured, ok = self.verify(graph, i, key, cov, icp[0], icp[1], points)
            return LoopMeasurement(measured, icp[1], math.nan, ok, self.icp_floor)
        prepared, map_pose = match_map()
        wxy, wth = window_from_covariance(cov, s)
        prior = map_pose.between(graph.pose(key))
        found = match_scan(pts, prepared, prior, wxy, wth, s)
        measured = view_pose.between(map_pose.compose(found.pose))
        m_cov, floor = found.tangent_covariance(), None
        ok = found.ok
        if ok and s.icp:
            ref = reference()
            refined = None if ref is None else self.register(points, ref, measured)
            res = prepared.grid.resolution
            ok = refined is not None and _near(refined[0], measured, 1.5 * res, 0.02)
            if refined is not None and ok:
                measured, m_cov, floor = refined[0], refined[1], self.icp_floor
        if ok:  # the chi-square gate (verify: where wrong matches are injected)
            measured, ok = self.verify(graph, i, key, cov, measured, m_cov, points)
        return LoopMeasurement(measured, m_cov, found.score, ok, floor)


def scan_map(
    scan: Scan, resolution: float, half_m: float, grid: GridConfig, slam: SlamConfig
) -> MatchMap:
    """One scan as a map in its own robot frame (``half_m`` metres on each side of the
    sensor, hits marked ``grid.hit_extension_m`` past the range), prepared for the
    correlative matcher: the view :meth:`FrontEnd.match` matches a later arrival against
    (its frame's pose is the scan's pose). Rasterised from the scan itself, so nothing is
    resampled and it never goes stale when the pose graph moves the scan."""
    frame = GridFrame.around((0.0, 0.0), half_m, resolution)
    out = OccupancyGrid.empty(frame, grid)
    out.integrate_scan(gtsam.Pose2(), scan.angles, scan.ranges, scan.hits, grid.hit_extension_m)
    return prepare_map(out, slam.match_window_max_m)


class MatchMaps:
    """The views a strategy matches against, prepared for the correlative matcher (likelihood
    fields, a few hundred kB each), kept for the ``kept`` views matched most recently.

    The views a robot matches against are the few around it, matched again within a few
    steps, so the preparation is seldom made twice while memory stays bounded however long
    the run. Keys are the strategy's own (a node, an arrival)."""

    def __init__(self, kept: int = 32):
        if kept < 1:
            raise ValueError(f"kept must be at least 1, not {kept}")
        self.kept = kept
        self._maps: dict[int, MatchMap] = {}  # least recently used first

    def __len__(self) -> int:
        return len(self._maps)

    def __contains__(self, key: object) -> bool:
        return key in self._maps

    def get(
        self,
        key: int,
        make: Callable[[], MatchMap],
        stale: Callable[[MatchMap], bool] | None = None,
    ) -> MatchMap:
        """View ``key``'s map: the one kept, unless there is none or ``stale`` says it no
        longer stands for the view; then ``make()``'s, kept in its place. Either way it
        becomes the most recently used, and the least recently used beyond ``kept`` go."""
        mm = self._maps.pop(key, None)
        if mm is None or (stale is not None and stale(mm)):
            mm = make()
        self._maps[key] = mm
        while len(self._maps) > self.kept:
            del self._maps[next(iter(self._maps))]
        return mm


def _near(a: gtsam.Pose2, b: gtsam.Pose2, xy_m: float, theta_rad: float) -> bool:
    """``a`` within ``xy_m`` metres and ``theta_rad`` radians of ``b``."""
    d = a.between(b)
    return math.hypot(d.x(), d.y()) <= xy_m and abs(d.theta()) <= theta_rad


#: A laser leg after a scan: that scan's odometry from the departure, the leg's relative pose
#: so far and its covariance (3, 3), and the scan as the next step's ICP reference.
_LegState = tuple[gtsam.Pose2, gtsam.Pose2, np.ndarray, np.ndarray | ReferenceScan]


class LaserLeg:
    """Laser odometry of one leg, computed as its scans come: the robot registers each scan
    along the leg against the one before it while it drives (:meth:`add`), so that at the
    arrival only the last pair is left (:meth:`close`).

    The leg sets off where ``first`` was taken (``first_ref``: that scan prepared for ICP,
    or None). Each step is :meth:`FrontEnd.odometry_step`, composed and its covariance
    propagated in the order of the scans, so the leg comes out bit for bit what
    :meth:`FrontEnd.laser_leg` gives for the same scans.
    """

    def __init__(
        self, frontend: FrontEnd, first: Scan, first_ref: ReferenceScan | None = None
    ) -> None:
        self.frontend = frontend
        self.first = first
        self._first_ref = first_ref
        self._scans: list[Scan] = []
        """The trail scans registered so far, in order."""
        self._states: list[_LegState] = []
        """After each of them: its odometry from the departure, the leg so far, its
        covariance, and the scan prepared as the next step's reference."""

    def __len__(self) -> int:
        return len(self._scans)

    def _state(self) -> _LegState:
        if self._states:
            return self._states[-1]
        ref = self._first_ref if self._first_ref is not None else self.first.points()
        return gtsam.Pose2(), gtsam.Pose2(), np.zeros((3, 3)), ref

    def add(self, odometry: gtsam.Pose2, scan: Scan) -> None:
        """Register a scan taken along the leg, ``odometry`` from the departure to it (robot
        frame of the departure), against the scan before it; the scan is then prepared for
        ICP as the next one's reference, while the robot drives on."""
        self._scans.append(scan)
        self._states.append(self._step(odometry, scan, ahead=True))

    def _step(self, odometry: gtsam.Pose2, scan: Scan, ahead: bool) -> _LegState:
        """The state after registering ``scan``: with ``ahead``, its points prepared for ICP
        (:func:`~explore_slam.slam.icp.prepare`) as the reference of the step after it."""
        o1, total, cov, ref = self._state()
        points = scan.points()
        step, q = self.frontend.odometry_step(ref, points, o1.between(odometry))
        nxt: np.ndarray | ReferenceScan = prepare(points) if ahead else points
        return odometry, total.compose(step), propagate(cov, step, q), nxt

    def close(
        self, trail: Sequence[tuple[gtsam.Pose2, Scan]], odometry: gtsam.Pose2, scan: Scan
    ) -> tuple[gtsam.Pose2, np.ndarray]:
        """The leg's relative pose and covariance (3, 3) at the arrival: ``trail`` is the
        leg's scans along it (with their odometry from the departure) and ``scan`` the
        arrival's at ``odometry``. The scans :meth:`add` registered that open the trail are
        kept, one it registered that the trail does not hold (taken where the leg stopped,
        where the arrival's scan is taken instead) is dropped, and the rest is registered
        now."""
        kept = 0
        for (_, t), s in zip(trail, self._scans, strict=False):
            if t is not s:
                break
            kept += 1
        del self._scans[kept:], self._states[kept:]
        for o, t in trail[kept:]:
            self.add(o, t)
        _, total, cov, _ = self._step(odometry, scan, ahead=False)
        return total, cov
