"""Map accuracy on hand-made grids: overall, of estimated-occupied and of estimated-free cells."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from explore_slam import experiment
from explore_slam.config import build_config
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN
from explore_slam.metrics import finite_or_none, map_accuracies, map_accuracy
from explore_slam.tables import summary_markdown

X, F, U = OCCUPIED, FREE, UNKNOWN  # X: occupied


def _grids() -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 world with a wall in column 0 and one obstacle at (3, 3), and an estimate:

    truth        estimate
    T . . .      X F F X      (0, 3): called occupied, truly free
    T . . .      X X F U      (1, 1): called occupied, truly free
    T . . .      F F U U      (2, 0): called free, truly occupied
    T . . T      U U U U      (3, *): unknown, counts nowhere
    """
    truth = np.zeros((4, 4), dtype=bool)
    truth[:, 0] = True
    truth[3, 3] = True
    est = np.array(
        [[X, F, F, X], [X, X, F, U], [F, F, U, U], [U, U, U, U]],
        dtype=np.int8,
    )
    return est, truth


def test_accuracies_of_a_hand_made_grid() -> None:
    est, truth = _grids()
    acc = map_accuracies(est, truth)
    # Called occupied: (0,0) (1,0) right, (0,3) (1,1) wrong -> 2/4. (Recall would differ:
    # 2 of the 5 obstacles, or 2 of the 3 known ones.)
    assert acc["map_accuracy_occupied"] == pytest.approx(2 / 4)
    # Called free: (0,1) (0,2) (1,2) (2,1) right, (2,0) wrong -> 4/5.
    assert acc["map_accuracy_free"] == pytest.approx(4 / 5)
    # Overall: 6 right of 9 known; unknown cells are neither right nor wrong.
    assert acc["map_accuracy"] == pytest.approx(6 / 9)
    assert map_accuracy(est, truth) == acc["map_accuracy"]


def test_truth_as_zero_one_image_and_perfect_map() -> None:
    _, truth = _grids()
    exact = np.where(truth, X, F).astype(np.int8)
    exact[3, :] = U
    acc = map_accuracies(exact, truth.astype(np.uint8))
    assert acc == {"map_accuracy": 1.0, "map_accuracy_occupied": 1.0, "map_accuracy_free": 1.0}
    # Every state flipped: nothing right.
    flipped = np.where(exact == U, U, np.where(exact == X, F, X)).astype(np.int8)
    assert set(map_accuracies(flipped, truth).values()) == {0.0}


def test_empty_map_is_undefined_not_perfect() -> None:
    _, truth = _grids()
    acc = map_accuracies(np.full((4, 4), U, dtype=np.int8), truth)
    assert all(math.isnan(v) for v in acc.values()), acc
    # Only free cells known: no occupied figure, and all-free is not a perfect map.
    only_free = np.full((4, 4), U, dtype=np.int8)
    only_free[0, :] = F  # (0, 0) is a wall
    acc = map_accuracies(only_free, truth)
    assert math.isnan(acc["map_accuracy_occupied"])
    assert acc["map_accuracy_free"] == pytest.approx(3 / 4)
    assert acc["map_accuracy"] == pytest.approx(3 / 4)


def test_shape_mismatch_raises() -> None:
    est, truth = _grids()
    with pytest.raises(ValueError, match="shapes differ"):
        map_accuracies(est[:3], truth)


def test_finite_or_none() -> None:
    assert finite_or_none(0.5) == 0.5
    assert finite_or_none(math.nan) is None
    assert finite_or_none(math.inf) is None


def _strict_json(text: str) -> Any:
    def refuse(name: str) -> None:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_undefined_accuracy_is_null_in_result_json(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run whose final map were empty: result.json holds null (not NaN), readers cope."""
    real = experiment.map_accuracies
    monkeypatch.setattr(
        experiment, "map_accuracies", lambda est, truth: real(np.full_like(est, U), truth)
    )
    cfg = build_config(None, ["explorer.max_steps=2"], world="tiny", start=1, planner="dfs")
    res = experiment.run(cfg)
    out = experiment.write_run_folder(res, tmp_path / "run")
    doc = _strict_json((out / "result.json").read_text())
    for key in ("map_accuracy", "map_accuracy_occupied", "map_accuracy_free"):
        assert key in doc and doc[key] is None
    row = {**doc, "folder": "run"}
    md = summary_markdown([row])
    line = next(ln for ln in md.splitlines() if ln.startswith("| Map accuracy |"))
    assert line.endswith("| – |")


def test_a_real_run_reports_all_three(tmp_path: Path) -> None:
    cfg = build_config(None, ["explorer.max_steps=3"], world="tiny", start=1, planner="sf")
    res = experiment.run(cfg)
    doc = _strict_json(
        (experiment.write_run_folder(res, tmp_path / "run") / "result.json").read_text()
    )
    acc = map_accuracies(res.map_tristate, res.world.occupied)
    for key, value in acc.items():
        assert 0.0 <= doc[key] <= 1.0 and doc[key] == pytest.approx(value)
    # Overall lies between its two parts (a weighted mean of them).
    lo, hi = sorted((doc["map_accuracy_occupied"], doc["map_accuracy_free"]))
    assert lo - 1e-12 <= doc["map_accuracy"] <= hi + 1e-12


def test_seen_map_keeps_the_whole_grid_count_scan_by_scan() -> None:
    """Coverage kept scan by scan is the count of the whole grid after every scan: scans
    from random poses of a procedural world, from its corner too (a box cut by the border),
    and a scan that makes a known cell unknown again (one hit, then as many passes: log-odds
    back to 0), which is counted out."""
    import gtsam

    from explore_slam.config import SensorConfig
    from explore_slam.metrics import SeenMap
    from explore_slam.sim.lidar import Lidar
    from explore_slam.worldgen import random_world

    world = random_world(3)
    rng = np.random.default_rng(0)
    start = world.start_pose(1)
    reachable = world.reachable_free((start[0], start[1]), 0.2)
    n_reachable = int(reachable.sum())
    seen = SeenMap(world, reachable)
    lidar = Lidar(SensorConfig())

    def whole() -> int:
        return int(np.count_nonzero(seen.grid.known_mask() & reachable))

    x0, y0, x1, y1 = world.frame.extent
    poses = [gtsam.Pose2(*start)] + [
        gtsam.Pose2(rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(-np.pi, np.pi))
        for _ in range(40)
    ]
    poses.append(gtsam.Pose2(x0 + 0.1, y0 + 0.1, 0.3))  # at the corner of the world
    for pose in poses:
        seen.add(pose, lidar.scan(world, pose, rng))
        assert seen.n_seen == whole()
        assert seen.coverage() == whole() / n_reachable
    assert 0.0 < seen.coverage() < 1.0

    # A reachable cell the next scan passes through, staged as hit once and passed through
    # (1000 - 1) times since: +1, known. The pass takes it to 0, unknown.
    pose = gtsam.Pose2(*start)
    scan = lidar.scan(world, pose, rng)
    trial = seen.grid.copy()
    trial.integrate_scan(pose, scan.angles, scan.ranges, scan.hits, 0.05)
    passed = (trial.logodds - seen.grid.logodds == -1.0) & reachable
    r, c = map(int, np.argwhere(passed)[0])
    seen.grid.logodds[r, c] = 1.0
    seen.n_seen = whole()
    seen.add(pose, scan)
    assert seen.grid.logodds[r, c] == 0.0 and not seen.grid.known_mask()[r, c]
    assert seen.n_seen == whole()
