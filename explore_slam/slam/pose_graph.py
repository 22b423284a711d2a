"""The pose graph: odometry and loop factors on the node arrivals, optimised with GTSAM.

This is the only module that drives GTSAM's optimizers. One variable per arrival of the robot
at a node (integer keys chosen by the caller, 0, 1, 2, ...), all ``gtsam.Pose2`` in the
estimated map frame (the start node's frame), metres and radians.

Factors:

* a prior on the start pose (``add_prior``);
* an odometry factor per leg (``add_odometry``): the leg's Edge+ as measured by odometry, with
  sigmas growing with the distance driven;
* a robust (Huber) loop factor per scan-matched revisit (``add_loop``). Sec. 4.2, Eq. 4: the
  composition of the loop's edges ``edge+_{1,2} (+) ... (+) edge+_{n,1}`` must be the identity;
  here the loop factor says that the composition of the odometry edges from ``i`` to ``j``
  equals the measured offset between the two arrivals (the identity when the robot stands
  exactly where it stood before), and the optimizer distributes the disagreement over the
  loop's edges (the paper's "iterated method").

Noise-model convention (GTSAM's): a ``BetweenFactorPose2`` error lives in the tangent space at
the measured relative pose, i.e. ``[dx, dy, dtheta]`` in the frame of pose ``j`` (right
perturbation ``T_j = T_j_hat * Exp(xi)``). Every covariance here (in and out) uses that
convention; :meth:`covariance` returns the marginal of ``xi`` at a key.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numba
import numpy as np

from explore_slam.config import SlamConfig

log = logging.getLogger(__name__)

#: ISAM2 relinearisation threshold (tangent-space step below which a variable is not
#: relinearised), radians or metres.
ISAM2_RELINEARIZE_THRESHOLD = 0.01
#: Extra ``ISAM2.update()`` calls after a loop closure, at most; ISAM2 does one Gauss-Newton
#: step per update, and a loop that moves many poses needs a few to reach the batch answer.
ISAM2_MAX_EXTRA_UPDATES = 10
#: Stop the extra ISAM2 updates once no pose moves more than this (metres / radians).
ISAM2_CONVERGED_STEP = 1e-6
#: A pose counts as moved by an optimisation past this, metres / radians (a hundredth of a
#: cell: invisible in any rendering); maps built at the old pose are then brought up to it.
MOVED_M = 1e-3
MOVED_RAD = 1e-4
#: ISAM2's linearisation point is read whole, not key by key, once more than one key in this
#: many was relinearised since the last read (:meth:`PoseGraph.pose_array`): a whole read
#: costs about as much as a sixteenth of the keys read one at a time.
_READ_ALL_FRACTION = 16


@dataclass(frozen=True)
class LoopOutcome:
    """What the robust loss makes of one loop factor at the current estimate."""

    i: int
    j: int
    measured: gtsam.Pose2
    """The factor's measurement: pose ``j`` in frame ``i``."""
    residual_sigma: float
    """Norm of the factor's error whitened by its (floored, Gaussian) covariance: how many
    standard deviations the estimate lies from the measurement."""
    huber_weight: float
    """The Huber m-estimator's weight at that residual (1 within ``huber_k`` sigmas, else
    ``huber_k / residual_sigma``): the share of its information the factor keeps."""


def moved_rows(estimates: np.ndarray, placed: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``estimates`` (``(n, 3)`` x, y, theta, e.g. from
    :meth:`PoseGraph.pose_array`) that differ from ``placed`` (the same shape: the poses maps
    were built or last moved at) by more than :data:`MOVED_M` in x or y or :data:`MOVED_RAD`
    in heading (wrapped)."""
    d = np.abs(np.asarray(estimates, dtype=float) - np.asarray(placed, dtype=float))
    moved = (d[:, 0] > MOVED_M) | (d[:, 1] > MOVED_M)
    # A wrapped heading change is never larger than the plain one: only rows whose plain
    # change passes the bound (a hair below it, for rounding) need the wrap worked out.
    turned = np.flatnonzero(~moved & (d[:, 2] > MOVED_RAD * (1.0 - 1e-9)))
    if turned.size:
        dt = d[turned, 2]
        moved[turned] = np.abs(np.arctan2(np.sin(dt), np.cos(dt))) > MOVED_RAD
    return np.flatnonzero(moved)


def floor_covariance(cov: np.ndarray | None, sigmas: np.ndarray) -> np.ndarray:
    """A covariance no tighter than ``diag(sigmas**2)`` in any direction.

    ``cov`` (3, 3) or None; ``sigmas`` (3,) floors. In the coordinates whitened by the floor
    ``D = diag(sigmas)``, eigenvalues below 1 are raised to 1, so the result ``C`` satisfies
    ``C >= D^2`` (Loewner order), equals ``cov`` whenever ``cov`` already does, and is symmetric
    positive definite. A missing, non-finite or wrongly shaped ``cov`` gives ``diag(sigmas**2)``.
    """
    sigmas = np.asarray(sigmas, dtype=float)
    floor = np.diag(sigmas**2)
    if cov is None:
        return floor
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return floor
    cov = 0.5 * (cov + cov.T)
    d_inv = 1.0 / sigmas
    white = cov * d_inv[:, None] * d_inv[None, :]
    vals, vecs = np.linalg.eigh(white)
    white = (vecs * np.maximum(vals, 1.0)) @ vecs.T
    out = white * sigmas[:, None] * sigmas[None, :]
    return np.asarray(0.5 * (out + out.T))


class PoseGraph:
    """A 2D pose graph of node arrivals with odometry and robust loop factors.

    Typical use at each decision step::

        graph.add_odometry(k - 1, k, odom_leg, distance_m)
        # (no optimize needed yet: k is predicted through its odometry factor, catch_up())
        window = window_from_covariance(graph.between_covariance(ref, k), cfg)  # scan_match
        graph.add_loop(ref, k, measured, covariance)   # if the match is ok
        graph.optimize()                               # the leg and the loop in one update
        corrected = graph.between(ref, k)              # the paper's Edge+ (sec. 4.2)
    """

    def __init__(self, config: SlamConfig):
        self.config = config
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()  # first guess of every key, never changed
        self._estimate = gtsam.Values()  # best estimate of every key, unless _stale
        self._stale = False
        """ISAM2 has been updated since :attr:`_estimate` was made: a key is then read from
        ISAM2 alone when asked (:meth:`pose`), and the whole estimate only when all of it is
        (:meth:`_current`), so an update costs what it changes, not the size of the graph."""
        self._fresh: dict[int, gtsam.Pose2] = {}  # keys read from ISAM2 while _stale
        self._lin = np.zeros((0, 3))
        """ISAM2's linearisation point of keys ``0 .. n - 1`` (the first rows), rows
        ``[x, y, theta]``, as of the last :meth:`_lin_rows`; an update moves it only at the
        keys it marks, which :attr:`_marked` collects until then (:meth:`pose_array`). This
        and the two arrays below grow by doubling, not by a copy at every new key."""
        self._marked: set[int] = set()
        self._steps: np.ndarray | None = None
        """ISAM2's Gauss-Newton step of every key, rows as :attr:`_lin`'s, or None when an
        update has been made since it was read."""
        self._key_list: list[int] = []
        """The keys ``0 .. n-1`` the steps are read by, extended as keys are added (a list
        made for each read would cost the size of the graph)."""
        self._est_rows = np.zeros((0, 3))
        """The estimate of keys ``0 .. _n_est - 1`` (the first rows) as of the last
        :meth:`pose_array`, and the steps it was retracted by (:attr:`_est_steps`): a row is
        worked out again only where its point or its step has changed since."""
        self._est_steps = np.zeros((0, 3))
        self._n_est = 0
        self._new_factors = gtsam.NonlinearFactorGraph()  # since the last optimize()
        self._predicted: dict[int, tuple[int, gtsam.Pose2, np.ndarray]] = {}
        """Keys added since the last optimize() by odometry alone: ``j -> (i, measured,
        covariance)`` of the factor that made them (:meth:`catch_up`)."""
        self._moving = False
        """A factor added since the last optimize() may move poses already estimated (any
        but the odometry factor that adds a new key)."""
        self._new_values = gtsam.Values()
        self._keys: set[int] = set()
        self._span = (0, -1)  # the smallest and the largest key
        self._loops: list[tuple[int, int]] = []
        self._loop_factors: list[
            tuple[
                gtsam.BetweenFactorPose2,
                gtsam.noiseModel.Gaussian,
                gtsam.noiseModel.mEstimator.Huber,
            ]
        ] = []
        """Each loop factor with its Gaussian noise model and Huber m-estimator."""
        self._partners: dict[int, list[int]] = {}
        self._loop_keys: set[int] = set()  # keys of the loop factors since the last optimize()
        self._has_prior = False
        self._dirty = False
        self._cov_cache: dict[int, np.ndarray] = {}
        self._marginals: gtsam.Marginals | None = None
        self._isam: gtsam.ISAM2 | None = None
        if config.optimizer == "isam2":
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(ISAM2_RELINEARIZE_THRESHOLD)
            params.relinearizeSkip = 1
            # Look for poses to relinearise only in the part of the tree an update reaches,
            # where a step can have grown past the threshold: what a new factor cannot move
            # is not looked at again, so an update does not cost the size of the graph.
            params.enablePartialRelinearizationCheck = True
            self._isam = gtsam.ISAM2(params)

    # ------------------------------------------------------------------ factors
    def add_prior(self, key: int, pose: gtsam.Pose2) -> None:
        """Anchor ``key`` at ``pose`` (map frame) with sigmas ``config.prior_sigma_*``."""
        c = self.config
        noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([c.prior_sigma_xy_m, c.prior_sigma_xy_m, c.prior_sigma_theta_rad])
        )
        self._add_factor(gtsam.PriorFactorPose2(key, pose, noise))
        if key not in self._keys:
            self._insert(key, pose)
        self._has_prior = True

    def add_odometry(
        self,
        i: int,
        j: int,
        measured: gtsam.Pose2,
        distance_m: float,
        covariance: np.ndarray | None = None,
        floor_sigmas: np.ndarray | None = None,
    ) -> None:
        """Odometry factor ``i -> j``: ``measured`` is pose ``j`` in the frame of pose ``i``.

        Its covariance is ``covariance`` (3, 3, GTSAM's convention: the motion model's,
        :func:`explore_slam.slam.odometry.leg_covariance`; None for zero) plus sigmas that
        grow with the distance driven, ``distance_m`` (metres, >= 0):
        ``odom_sigma_xy_per_m * d`` in x and y and ``odom_sigma_theta_per_m * d`` in heading,
        floored by ``odom_sigma_xy_floor_m`` and ``odom_sigma_theta_floor_rad``
        (:func:`floor_covariance`). With ``floor_sigmas`` (x, y, heading) the measurement
        is not wheel odometry but already carries its own covariance (laser odometry):
        ``covariance`` is used alone, floored by ``floor_sigmas``. If ``j`` is new its
        initial estimate is ``estimate(i) * measured``. Raises ``KeyError`` if ``i`` is unknown.
        """
        if i not in self._keys:
            raise KeyError(f"odometry from unknown key {i}: add a prior or odometry to it first")
        c = self.config
        d = max(0.0, float(distance_m))
        if floor_sigmas is not None:
            cov = np.zeros((3, 3)) if covariance is None else np.asarray(covariance, dtype=float)
            floor = np.asarray(floor_sigmas, dtype=float)
        else:
            per_m = np.array(
                [c.odom_sigma_xy_per_m, c.odom_sigma_xy_per_m, c.odom_sigma_theta_per_m]
            )
            cov = np.diag((per_m * d) ** 2)
            if covariance is not None:
                cov = cov + np.asarray(covariance, dtype=float)
            floor = np.array(
                [c.odom_sigma_xy_floor_m, c.odom_sigma_xy_floor_m, c.odom_sigma_theta_floor_rad]
            )
        full = floor_covariance(cov, floor)
        noise = gtsam.noiseModel.Gaussian.Covariance(full)
        new = j not in self._keys
        self._add_factor(gtsam.BetweenFactorPose2(i, j, measured, noise), moving=not new)
        if new:
            self._insert(j, self.pose(i).compose(measured))
            if i not in self._predicted:
                self._predicted[j] = (i, measured, full)
            else:  # a chain of new keys: predicted only as far as the first
                self._moving = True

    def add_loop(
        self,
        i: int,
        j: int,
        measured: gtsam.Pose2,
        covariance: np.ndarray | None,
        floor_sigmas: np.ndarray | None = None,
    ) -> None:
        """Loop factor ``i -> j`` from a scan match: ``measured`` is pose ``j`` in frame ``i``.

        ``covariance`` (3, 3) of ``measured`` in GTSAM's convention (tangent space at pose
        ``j``: x, y in the frame of ``j``, then heading), or None. It is floored by
        ``floor_sigmas`` (x, y, heading; default ``config.loop_sigma_*``,
        :func:`floor_covariance`) and wrapped in a Huber m-estimator
        with threshold ``config.huber_k`` standard deviations, so one wrong match cannot bend the
        whole graph. Both keys must exist already.
        """
        for k in (i, j):
            if k not in self._keys:
                raise KeyError(f"loop factor on unknown key {k}")
        c = self.config
        if floor_sigmas is None:
            floor_sigmas = np.array([c.loop_sigma_xy_m, c.loop_sigma_xy_m, c.loop_sigma_theta_rad])
        cov = floor_covariance(covariance, np.asarray(floor_sigmas, dtype=float))
        base = gtsam.noiseModel.Gaussian.Covariance(cov)
        huber = gtsam.noiseModel.mEstimator.Huber.Create(c.huber_k)
        robust = gtsam.noiseModel.Robust.Create(huber, base)
        factor = gtsam.BetweenFactorPose2(i, j, measured, robust)
        self._add_factor(factor)
        self._loop_factors.append((factor, base, huber))
        self._loops.append((i, j))
        self._loop_keys.update((i, j))
        self._partners.setdefault(i, []).append(j)
        self._partners.setdefault(j, []).append(i)

    # ------------------------------------------------------------- optimisation
    def optimize(self) -> None:
        """Bring the estimate up to date with every factor added so far.

        ``config.optimizer == "isam2"``: one incremental ISAM2 update with the new factors,
        plus up to :data:`ISAM2_MAX_EXTRA_UPDATES` extra updates after a loop closure (until no
        pose moves more than :data:`ISAM2_CONVERGED_STEP`). ``"batch"``: Levenberg-Marquardt on
        the whole graph, started from the current estimate. Raises ``ValueError`` without a
        prior (the graph would be gauge-free and singular).
        """
        if not self._dirty:
            return
        if not self._has_prior:
            raise ValueError("the pose graph needs a prior (add_prior) before optimize()")
        if self._isam is not None:
            self._update(self._new_factors, self._new_values)
            if self._loop_keys:
                # Convergence is watched at the loop factors' keys, where the correction is
                # largest, so the check costs the same however large the graph is. An extra
                # update that has nothing to relinearise changes nothing and costs a few
                # microseconds (ISAM2 looks for steps past the threshold from the root of its
                # tree down, :attr:`ISAM2Params.enablePartialRelinearizationCheck`), far less
                # than reading every key's step to foresee it, which costs the graph's size.
                watch = sorted(self._loop_keys)
                prev = self._watched(watch)
                for _ in range(ISAM2_MAX_EXTRA_UPDATES):
                    self._update()
                    cur = self._watched(watch)
                    if _max_step(prev, cur) < ISAM2_CONVERGED_STEP:
                        break
                    prev = cur
            self._stale = True
            self._fresh = {}
        else:
            initial = gtsam.Values(self._current())
            params = gtsam.LevenbergMarquardtParams()
            self._estimate = gtsam.LevenbergMarquardtOptimizer(
                self._graph, initial, params
            ).optimize()
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._predicted.clear()
        self._moving = False
        self._loop_keys.clear()
        self._dirty = False
        self._cov_cache.clear()
        self._marginals = None

    # ------------------------------------------------------------------ queries
    def pose(self, key: int) -> gtsam.Pose2:
        """Best estimate of ``key`` in the map frame (the initial guess if added since the last
        :meth:`optimize`). Raises ``KeyError`` if unknown. After an ISAM2 update only the keys
        asked for are computed."""
        if key not in self._keys:
            raise KeyError(f"unknown pose key {key}")
        if self._stale:
            # A key read from ISAM2 is kept until the next optimize(); a key in ISAM2 is never
            # one of the new values (those are keys added since), so the kept read comes first.
            p = self._fresh.get(key)
            if p is not None:
                return p
            if self._new_values.exists(key):
                return self._new_values.atPose2(key)
            assert self._isam is not None
            p = self._fresh[key] = self._isam.calculateEstimatePose2(key)
            return p
        return self._estimate.atPose2(key)

    def _current(self) -> gtsam.Values:
        """The estimate of every key (ISAM2's, made now if it is out of date, with the keys
        added since the last :meth:`optimize` at their initial guesses)."""
        if self._stale:
            assert self._isam is not None
            est = self._isam.calculateEstimate()
            est.insert(self._new_values)
            self._estimate = est
            self._stale = False
            self._fresh = {}
        return self._estimate

    def pose_array(self) -> np.ndarray:
        """(n, 3) ``[x, y, theta]`` of every key's estimate, row ``k`` for key ``k`` (keys are
        0 .. n-1 as the strategies number arrivals); a new array the caller may change.

        With ISAM2 the estimate is not rebuilt as a whole (``gtsam.Values`` of every key)
        after each update: a key's estimate is its linearisation point moved by its
        Gauss-Newton step (``retract``), so the steps are read as one vector, the points are
        kept and re-read only at the keys an update marked, and the retraction is done at
        once for the rows whose point or step changed since the last call
        (:func:`retract_rows`); an update changes the steps of the keys near its factors, so
        the work of a call is an exact comparison of the steps beyond those. The same
        estimate to rounding, at a few times less cost than the whole ``Values``.
        """
        if self._isam is None or not self._contiguous():
            arr = np.asarray(gtsam.utilities.extractPose2(self._current()), dtype=float)
            return arr.reshape(-1, 3)
        lin, relinearised = self._lin_rows()
        steps = self._step_rows()
        old, n = self._n_est, len(lin)
        self._est_rows = _room_for(self._est_rows, n)
        self._est_steps = _room_for(self._est_steps, n)
        _retract_changed(lin, steps, self._est_rows, self._est_steps, old, relinearised)
        self._n_est = n
        est = self._est_rows[:n].copy()
        if self._new_values.size():  # added since the last optimize(): their first guesses
            extra = np.asarray(gtsam.utilities.extractPose2(self._new_values), dtype=float)
            est = np.vstack([est, extra.reshape(-1, 3)])
        return est

    def poses(self) -> dict[int, gtsam.Pose2]:
        """Every key's estimate, in key order."""
        est = self._current()
        return {k: est.atPose2(k) for k in sorted(self._keys)}

    def initial_pose(self, key: int) -> gtsam.Pose2:
        """The first guess of ``key`` (odometry dead reckoning at the time it was added)."""
        if key not in self._keys:
            raise KeyError(f"unknown pose key {key}")
        return self._initial.atPose2(key)

    def between(self, i: int, j: int) -> gtsam.Pose2:
        """Corrected relative pose ``estimate(i)^-1 * estimate(j)``: pose ``j`` in frame ``i``
        (the paper's Edge+ after loop closing, sec. 4.2)."""
        return self.pose(i).between(self.pose(j))

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance (3, 3) of ``key`` (x, y in the key's own frame, then heading;
        m^2, rad^2), relative to the prior. Runs :meth:`optimize` first if factors were added
        since; cached until the next optimisation."""
        if key not in self._keys:
            raise KeyError(f"unknown pose key {key}")
        self.optimize()
        cached = self._cov_cache.get(key)
        if cached is None:
            if self._isam is not None:
                cached = np.asarray(self._isam.marginalCovariance(key))
            else:
                cached = np.asarray(self._batch_marginals().marginalCovariance(key))
            self._cov_cache[key] = cached
        return cached.copy()

    def between_covariance(self, i: int, j: int) -> np.ndarray:
        """Covariance (3, 3) of :meth:`between` ``(i, j)`` in the tangent space at pose ``j``
        (frame ``j``), from the joint marginal of ``i`` and ``j``: the uncertainty of where the
        robot is relative to node ``i``, which is what sizes a scan-match window. Runs
        :meth:`optimize` first if factors were added since, unless ``j`` is a key the last
        of them added by odometry alone (:meth:`catch_up`): then the joint marginal of ``i``
        and the odometry's base is carried through that factor."""
        for k in (i, j):
            if k not in self._keys:
                raise KeyError(f"unknown pose key {k}")
        if i == j:
            return np.zeros((3, 3))
        made = self._predicted.get(j)
        if made is not None and not self._moving and i not in self._predicted:
            # ``j`` was added by odometry alone: no optimisation can change the estimates
            # before it, and its covariance relative to ``i`` is that of its base, carried
            # through the factor (first order, as the optimiser linearises it).
            base, measured, noise = made
            to_j = measured.inverse().AdjointMap()
            before = self._joint_between(i, base) if base != i else np.zeros((3, 3))
            out = to_j @ before @ to_j.T + noise
            return np.asarray(0.5 * (out + out.T))
        self.optimize()
        return self._joint_between(i, j)

    def _joint_between(self, i: int, j: int) -> np.ndarray:
        """:meth:`between_covariance` of two keys the optimiser holds, from their joint
        marginal as it stands."""
        keys = gtsam.KeyVector([i, j])
        if self._isam is not None:
            joint = self._isam.jointMarginalCovariance(keys)
        else:
            joint = self._batch_marginals().jointMarginalCovariance(keys)
        full = np.block([[joint.at(i, i), joint.at(i, j)], [joint.at(j, i), joint.at(j, j)]])
        h1 = np.zeros((3, 3), order="F")
        h2 = np.zeros((3, 3), order="F")
        self.pose(i).between(self.pose(j), h1, h2)
        jac = np.hstack([h1, h2])
        out = jac @ full @ jac.T
        return np.asarray(0.5 * (out + out.T))

    def catch_up(self) -> None:
        """:meth:`optimize`, unless every factor added since the last one is the odometry of
        a new key: such a key's first guess is where the optimiser would put it (its one
        factor is then exactly met), the estimates before it stay as they are, and
        :meth:`between_covariance` carries the uncertainty through that factor. So a scan
        match at an arrival is predicted without an optimisation of its own, and the
        arrival's odometry goes into the graph with the first factor the match adds."""
        if self._moving:
            self.optimize()

    def keys(self) -> list[int]:
        """Every key, sorted."""
        return sorted(self._keys)

    @property
    def n_loops(self) -> int:
        """Number of loop factors added."""
        return len(self._loops)

    @property
    def loops(self) -> list[tuple[int, int]]:
        """The ``(i, j)`` of every loop factor, in the order added."""
        return list(self._loops)

    def loop_outcomes(self) -> list[LoopOutcome]:
        """Every loop factor, in the order added, with its residual and Huber weight at the
        estimate (:meth:`optimize` is run first if factors were added since)."""
        self.optimize()
        out = []
        for (i, j), (factor, base, huber) in zip(self._loops, self._loop_factors, strict=True):
            err = np.asarray(factor.unwhitenedError(self._current()), dtype=float)
            r = float(np.linalg.norm(base.whiten(err)))
            w = float(huber.weight(r))
            out.append(LoopOutcome(i, j, factor.measured(), r, w))
        return out

    def loop_partners(self, key: int) -> list[int]:
        """The keys joined to ``key`` by a loop factor, in the order added."""
        return list(self._partners.get(key, ()))

    def __contains__(self, key: object) -> bool:
        return key in self._keys

    def __len__(self) -> int:
        return len(self._keys)

    def error(self) -> float:
        """Total (robust) factor-graph error at the current estimate (0.5 * sum of squared
        whitened residuals)."""
        return float(self._graph.error(self._current()))

    # ---------------------------------------------------------------- internals
    def _add_factor(self, factor: gtsam.NonlinearFactor, moving: bool = True) -> None:
        self._graph.add(factor)
        self._new_factors.add(factor)
        self._dirty = True
        self._moving = self._moving or moving

    def _insert(self, key: int, pose: gtsam.Pose2) -> None:
        self._keys.add(key)
        lo, hi = self._span
        self._span = (key, key) if len(self._keys) == 1 else (min(lo, key), max(hi, key))
        self._initial.insert(key, pose)
        if not self._stale:
            self._estimate.insert(key, pose)
        self._new_values.insert(key, pose)
        self._dirty = True

    def _update(
        self,
        factors: gtsam.NonlinearFactorGraph | None = None,
        values: gtsam.Values | None = None,
    ) -> None:
        """One ISAM2 update (with new factors and values, or none: one more Gauss-Newton
        step), keeping the keys whose linearisation points it may have moved."""
        assert self._isam is not None
        if factors is None or values is None:
            result = self._isam.update()
        else:
            result = self._isam.update(factors, values)
        self._marked.update(result.getMarkedKeys())
        self._steps = None

    def _contiguous(self) -> bool:
        """Whether the keys are ``0 .. n-1`` (as the strategies number arrivals) with those
        added since the last optimize() last, so that ISAM2's steps can be read as rows by
        key (:meth:`pose_array`)."""
        if self._span != (0, len(self._keys) - 1):
            return False
        pending = self._new_values.keys()
        return not pending or min(pending) == len(self._keys) - len(pending)

    def _step_rows(self) -> np.ndarray:
        """(n, 3) ISAM2's Gauss-Newton step of keys ``0 .. n-1`` (read once per update)."""
        assert self._isam is not None
        if self._steps is None:
            n = int(self._isam.getLinearizationPoint().size())
            self._key_list.extend(range(len(self._key_list), n))  # keys are never removed
            vec = self._isam.getDelta().vector(self._key_list)
            self._steps = np.asarray(vec, dtype=float).reshape(n, 3)
        return self._steps

    def _lin_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) ISAM2's linearisation point of keys ``0 .. n-1``, re-read at the keys the
        updates since the last call marked (the only ones whose points can have moved), and
        those keys (int array)."""
        assert self._isam is not None
        lin = self._isam.getLinearizationPoint()
        n = int(lin.size())
        self._lin = _room_for(self._lin, n)
        marked = list(self._marked)
        if len(marked) * _READ_ALL_FRACTION > n:
            # After a loop that relinearised much of the graph: one read of every point
            # (in C++, a small fraction of the cost of a key at a time in Python).
            whole = np.asarray(gtsam.utilities.extractPose2(lin), dtype=float)
            self._lin[:n] = whole.reshape(-1, 3)
        elif marked:
            points = map(lin.atPose2, marked)
            self._lin[marked] = [(p.x(), p.y(), p.theta()) for p in points]
        self._marked.clear()
        return self._lin[:n], np.array(marked, dtype=np.int64)

    def _watched(self, keys: list[int]) -> list[gtsam.Pose2]:
        assert self._isam is not None
        return [self._isam.calculateEstimatePose2(k) for k in keys]

    def _batch_marginals(self) -> gtsam.Marginals:
        if self._marginals is None:
            self._marginals = gtsam.Marginals(self._graph, self._current())
        return self._marginals


def _room_for(rows: np.ndarray, n: int) -> np.ndarray:
    """``rows`` (k, 3), or a copy of it with room for at least ``n`` rows (twice as many
    as it had, zeros beyond them): rows kept per key grow by doubling."""
    if len(rows) >= n:
        return rows
    out = np.zeros((max(n, 2 * len(rows)), 3))
    out[: len(rows)] = rows
    return out


@numba.njit(cache=True, nogil=True)
def _retract_changed(
    points: np.ndarray,
    steps: np.ndarray,
    est: np.ndarray,
    est_steps: np.ndarray,
    old: int,
    relinearised: np.ndarray,
) -> None:
    """Rows ``0 .. len(points) - 1`` of ``est`` brought up to ``points`` (n, 3) moved by
    ``steps`` (n, 3), as :func:`retract_rows` would make them, in place: worked out again
    only where the row is new (``old`` and on), its point was relinearised (indices
    ``relinearised``) or its step differs from the one it was made with (``est_steps``,
    updated too); every other row is unchanged."""
    n = points.shape[0]
    redo = np.zeros(n, dtype=np.bool_)
    redo[old:] = True
    for k in relinearised:
        redo[k] = True
    for i in range(n):
        if not redo[i]:
            for j in range(3):
                if steps[i, j] != est_steps[i, j]:
                    redo[i] = True
                    break
        if redo[i]:
            _retract_row(points, steps, i, est)
            for j in range(3):
                est_steps[i, j] = steps[i, j]


@numba.njit(cache=True, nogil=True, inline="always")
def _retract_row(points: np.ndarray, steps: np.ndarray, i: int, out: np.ndarray) -> None:
    """Row ``i`` of :func:`retract_rows`, into row ``i`` of ``out``."""
    vx, vy, w = steps[i, 0], steps[i, 1], steps[i, 2]
    sw, cw = math.sin(w), math.cos(w)
    if abs(w) < 1e-10:
        ex, ey = vx, vy
    else:
        ex = (sw * vx - (1.0 - cw) * vy) / w
        ey = ((1.0 - cw) * vx + sw * vy) / w
    c, s = math.cos(points[i, 2]), math.sin(points[i, 2])
    out[i, 0] = points[i, 0] + c * ex - s * ey
    out[i, 1] = points[i, 1] + s * ex + c * ey
    out[i, 2] = math.atan2(s * cw + c * sw, c * cw - s * sw)


@numba.njit(cache=True, nogil=True)
def retract_rows(points: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """``Pose2.retract`` row by row: each pose of ``points`` (n, 3: x, y, theta) moved by its
    tangent-space step of ``steps`` (n, 3: x, y in the pose's frame, then heading), through
    ``Pose2.Expmap`` as GTSAM's retraction does. Compiled: a call costs its rows, not the
    dozens of array operations a vectorised form needs, which dominate for the few rows an
    update changes (:meth:`PoseGraph.pose_array`)."""
    out = np.empty_like(points)
    for i in range(points.shape[0]):
        _retract_row(points, steps, i, out)
    return out


def _max_step(a: list[gtsam.Pose2], b: list[gtsam.Pose2]) -> float:
    """Largest tangent-space change between two lists of the same poses (metres or radians)."""
    step = 0.0
    for pa, pb in zip(a, b, strict=True):
        d = gtsam.Pose2.Logmap(pa.between(pb))
        step = max(step, float(np.max(np.abs(d))))
    return step
