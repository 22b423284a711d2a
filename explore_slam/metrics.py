"""Pure metrics of a run: coverage, map accuracy, trajectory error, decision-time statistics.

Together with the simulator these are the only readers of the ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam
import numpy as np

from explore_slam.config import GridConfig
from explore_slam.grid import FREE, OCCUPIED, OccupancyGrid, scan_box
from explore_slam.sim.lidar import Scan
from explore_slam.world import World

#: Log-odds for the seen map: a cell counts as seen once any beam touched it, so the
#: updates are chosen never to cancel (a hit outweighs a thousand passes).
_SEEN = GridConfig(
    l_occ=1000.0, l_free=-1.0, l_min=-1e9, l_max=1e9, known_threshold=0.5, hit_extension_m=0.05
)


class SeenMap:
    """What the sensor has seen, in the world's own grid: every scan at its true pose.

    A cell is seen once a beam passed through it or ended on it (hits marked the way the
    maps mark them, ``hit_extension_m`` past the range), or lay between two adjacent beams
    nearer than their returns (``GridConfig.beam_fill_m``, as the maps take a scan), however
    the evidence adds up.

    The count of seen reachable cells is kept as scans come: a scan changes only the cells
    of its box (:func:`~explore_slam.grid.scan_box`), so those are counted before and after
    it. :meth:`coverage` is then a division, and a step's metrics cost its scans, not a pass
    over the whole world (which on a large world also pushed the explorer's data out of the
    processor's caches between its decisions).
    """

    def __init__(self, world: World, reachable: np.ndarray):
        self.grid = OccupancyGrid.empty(world.frame, _SEEN)
        self.reachable = np.asarray(reachable, dtype=bool)
        self.n_reachable = int(self.reachable.sum())
        self.n_seen = 0
        """Reachable cells seen so far (known in :attr:`grid`)."""

    def add(self, true_pose: gtsam.Pose2, scan: Scan) -> None:
        ranges = np.ascontiguousarray(scan.ranges, dtype=np.float64)
        box = scan_box(self.grid.frame, true_pose, ranges, _SEEN.hit_extension_m)
        before = self._seen_in(box)
        self.grid.integrate_scan(true_pose, scan.angles, ranges, scan.hits, _SEEN.hit_extension_m)
        self.n_seen += self._seen_in(box) - before

    def _seen_in(self, box: tuple[int, int, int, int]) -> int:
        r0, r1, c0, c1 = box
        known = np.abs(self.grid.logodds[r0:r1, c0:c1]) > _SEEN.known_threshold
        return int(np.count_nonzero(known & self.reachable[r0:r1, c0:c1]))

    def coverage(self) -> float:
        """Known fraction of the free cells reachable from the start (0..1)."""
        if self.n_reachable == 0:
            return 0.0
        return self.n_seen / self.n_reachable


def map_accuracies(estimated: np.ndarray, occupied_truth: np.ndarray) -> dict[str, float]:
    """Agreement of the estimated map with the ground truth, overall and per estimated state.

    ``estimated`` is a tri-state grid (grid.UNKNOWN/FREE/OCCUPIED) aligned cell for cell
    with the world; ``occupied_truth`` is the world's obstacle mask (bool, True = obstacle,
    unknown pixels of the world included), of the same shape. With ``O`` the cells the
    estimate calls occupied and ``F`` those it calls free (unknown cells count nowhere):

    - ``map_accuracy``: cells of ``O`` that are obstacles plus cells of ``F`` that are not,
      over ``|O| + |F|`` (the paper-style figure: the fraction of known cells that are right);
    - ``map_accuracy_occupied``: cells of ``O`` that are obstacles, over ``|O|`` (how far an
      estimated wall can be trusted);
    - ``map_accuracy_free``: cells of ``F`` that are not obstacles, over ``|F|`` (how far
      estimated free space can be trusted).

    Each is in 0..1, or NaN when its denominator is zero (nothing known, or no cell of that
    state): an empty map is not a perfect one. Because free cells far outnumber occupied
    ones, ``map_accuracy`` stays high when walls are smeared; ``map_accuracy_occupied``
    does not. Raises ``ValueError`` when the shapes differ.
    """
    if estimated.shape != occupied_truth.shape:
        raise ValueError(f"shapes differ: {estimated.shape} vs {occupied_truth.shape}")
    truth = occupied_truth.astype(bool)
    est_occ = estimated == OCCUPIED
    est_free = estimated == FREE
    n_occ, n_free = int(est_occ.sum()), int(est_free.sum())
    right_occ = int((est_occ & truth).sum())
    right_free = int((est_free & ~truth).sum())
    return {
        "map_accuracy": _ratio(right_occ + right_free, n_occ + n_free),
        "map_accuracy_occupied": _ratio(right_occ, n_occ),
        "map_accuracy_free": _ratio(right_free, n_free),
    }


def map_accuracy(estimated: np.ndarray, occupied_truth: np.ndarray) -> float:
    """The ``map_accuracy`` of :func:`map_accuracies`: known cells that agree with the ground
    truth over all known cells; NaN when nothing is known."""
    return map_accuracies(estimated, occupied_truth)["map_accuracy"]


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


def finite_or_none(value: float) -> float | None:
    """``value``, or ``None`` for NaN or infinity: what ``result.json`` holds (JSON ``null``;
    ``json.dumps`` would otherwise write ``NaN``, which is not JSON)."""
    return value if math.isfinite(value) else None


def ate_rmse(estimated: Sequence[gtsam.Pose2], true: Sequence[gtsam.Pose2]) -> float:
    """Absolute trajectory error (RMSE of positions, metres), start-aligned.

    ``estimated`` poses are in the estimate frame (the start's); ``true`` in the world. Both
    are expressed relative to their first pose, as a robot puts its map origin where it starts.
    """
    if len(estimated) != len(true):
        raise ValueError("trajectories differ in length")
    if not estimated:
        return 0.0
    e0_inv = estimated[0].inverse()
    t0_inv = true[0].inverse()
    sq = 0.0
    for e, t in zip(estimated, true, strict=True):
        ea = e0_inv.compose(e)
        ta = t0_inv.compose(t)
        sq += (ea.x() - ta.x()) ** 2 + (ea.y() - ta.y()) ** 2
    return math.sqrt(sq / len(estimated))


def time_stats(times_s: Sequence[float]) -> dict[str, float]:
    """``min``, ``max``, ``mean``, ``median`` and ``p95`` of decision times, seconds."""
    if not times_s:
        return {"min": 0.0, "max": 0.0, "mean": 0.0, "median": 0.0, "p95": 0.0}
    a = np.asarray(times_s, dtype=float)
    return {
        "min": float(a.min()),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
    }


def quarter_ratio(times_s: Sequence[float]) -> float:
    """Median of the last quarter of steps over the median of the first quarter (flatness)."""
    n = len(times_s)
    if n < 4:
        return 1.0
    q = n // 4
    first = float(np.median(times_s[:q]))
    last = float(np.median(times_s[-q:]))
    return last / first if first > 0 else math.inf
