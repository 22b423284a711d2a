"""Exploration of floor plans the planners were not tuned on: the HouseExpo development set.

Every run must end with a status in bounded time, cover the space the robot can reach, touch
no wall, and report ``complete`` only when its final map holds no reachable frontier. That last
check is made here with a frontier computation of this file's own on the exported map
(``map.pgm`` through the run's tri-state), not with the planner's code.

CI runs four plans with ``dfs`` (plans on which it once stopped early), and two of them
rasterised at 5 cm with ``dfs`` and ``sf``; every plan, both cross-check modes, ``sf``, ``bfs``
and ``cost`` (at 0.1 m and at 5 cm) run as slow tests.
"""

from __future__ import annotations

import functools
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy import ndimage

from explore_slam.config import parse_config
from explore_slam.experiment import RunResult, run
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN

PLANS = Path(__file__).parent / "data" / "houseexpo"
ALL = sorted(p.stem for p in PLANS.glob("*.yaml"))
CI_PLANS = ["he_00922f91", "he_08d4ecc4", "he_20ec9ec7", "he_5a5ec7bd"]
MIN_COVERAGE = 0.97
MAX_WALL_S = 120.0


@functools.cache
def _fine_folder() -> tempfile.TemporaryDirectory[str]:
    return tempfile.TemporaryDirectory(prefix="plans_5cm_")  # removed when the tests end


@functools.cache
def _fine(plan: str) -> Path:
    """``plan`` rasterised at 5 cm: each of its 0.1 m pixels as 2 x 2 (the same walls, starts
    and extent)."""
    meta = yaml.safe_load((PLANS / f"{plan}.yaml").read_text())
    image = cv2.imread(str(PLANS / meta["image"]), cv2.IMREAD_UNCHANGED)
    folder = Path(_fine_folder().name)
    cv2.imwrite(str(folder / meta["image"]), np.repeat(np.repeat(image, 2, axis=0), 2, axis=1))
    meta["resolution"] = meta["resolution"] / 2
    (folder / f"{plan}.yaml").write_text(yaml.safe_dump(meta))
    return folder / f"{plan}.yaml"


@functools.cache
def _run(
    plan: str,
    planner: str,
    cross_check: str = "neighbours",
    noise: str = "default",
    fine: bool = False,
):
    cfg = parse_config(
        {
            "world": str(_fine(plan) if fine else PLANS / f"{plan}.yaml"),
            "start": 1,
            "planner": planner,
            "noise": noise,
            "seed": 0,
            "frontier": {"cross_check": cross_check},
        }
    )
    return run(cfg)


def reachable_frontier_cells(res: RunResult) -> int:
    """Frontier cells of the final map the robot's body can get onto, computed afresh.

    A frontier cell is known free, 4-adjacent to an unknown cell (after an opening of the
    unknown cells by a square of the odd number of cells in 0.3 m, at least 3) and not
    8-adjacent to an occupied one, in an 8-connected group of at least the cells that span
    0.3 m (3 at 0.1 m, 6 at 5 cm). Past the exported map's edge nothing is known either way:
    the export is cut to the world's extent (in whose ground truth the outside is wall), so
    the edge borders nothing.
    The robot's centre may stand on a free cell whose centre lies at least its radius plus
    half a cell diagonal from an occupied cell's square; its body covers what lies within its
    radius plus a cell of such a place connected to it.
    """
    tri = res.map_tristate
    res_m = res.world.resolution
    radius = res.config.motion.robot_radius_m
    n = math.floor(0.3 / res_m + 1e-9)
    side = max(3, n if n % 2 else n - 1)
    pad = side
    unknown = np.pad(tri == UNKNOWN, pad, constant_values=False)
    unknown = ndimage.binary_opening(unknown, structure=np.ones((side, side)))
    four = ndimage.generate_binary_structure(2, 1)
    near_unknown = ndimage.binary_dilation(unknown, structure=four)[pad:-pad, pad:-pad]
    near_occ = ndimage.binary_dilation(tri == OCCUPIED, structure=np.ones((3, 3)))
    front = (tri == FREE) & near_unknown & ~near_occ
    labels, n = ndimage.label(front, structure=np.ones((3, 3)))
    sizes = ndimage.sum(front, labels, index=np.arange(1, n + 1))
    front &= np.isin(labels, 1 + np.flatnonzero(sizes >= math.ceil(0.3 / res_m - 1e-9)))
    clear = ndimage.distance_transform_edt(tri != OCCUPIED) - 0.5
    centres = (tri == FREE) & (clear >= (radius + res_m / math.sqrt(2)) / res_m)
    lab, _ = ndimage.label(centres, structure=np.ones((3, 3)))
    last = res.steps[-1]
    robot = res.world.frame.xy_to_cell(np.array([[last["true_x"], last["true_y"]]]))[0]
    # The component nearest the robot's cell (it may stand a little off the strict mask).
    dist, (ri, ci) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    r, c = int(robot[0]), int(robot[1])
    if dist[r, c] * res_m > 1.0:
        return 0
    mine = lab == lab[ri[r, c], ci[r, c]]
    body = ndimage.distance_transform_edt(~mine) <= (radius + res_m) / res_m
    return int((front & body).sum())


def _check(res: RunResult) -> None:
    r = res.result
    where = f"{r['planner']} on {Path(r['world']).stem}"
    assert r["status"] in ("complete", "stuck", "budget_exhausted"), where
    assert r["status"] == "complete", f"{where}: {r['status']} ({r['reason']})"
    assert r["wall_time_s"] <= MAX_WALL_S, f"{where}: {r['wall_time_s']:.0f} s"
    assert r["coverage"] >= MIN_COVERAGE, f"{where}: coverage {r['coverage']:.3f}"
    assert r["remaining_frontier_cells"] == 0, where
    assert reachable_frontier_cells(res) == 0, f"{where}: complete with a reachable frontier"


@pytest.mark.parametrize("plan", CI_PLANS)
def test_dfs_explores_floor_plans_to_the_end(plan: str) -> None:
    res = _run(plan, "dfs")
    _check(res)
    assert res.result["contacts"] == 0


@pytest.mark.parametrize("plan", CI_PLANS)
def test_bfs_explores_floor_plans_to_the_end(plan: str) -> None:
    # he_00922f91: bfs once walked through a door that a later scan narrowed by a jamb a
    # cell off, and the check, seeing no way out, called the run complete at 0.91.
    res = _run(plan, "bfs")
    _check(res)
    assert res.result["contacts"] == 0


@pytest.mark.parametrize("plan", CI_PLANS[2:])
@pytest.mark.parametrize("planner", ["dfs", "sf"])
def test_plans_at_5_cm_are_explored_to_the_end(plan: str, planner: str) -> None:
    # The same walls at twice the cells (on these two plans a 5 cm map opens passages that
    # a 0.1 m one closes to the robot's disc, so more space is reachable).
    res = _run(plan, planner, fine=True)
    _check(res)
    assert res.result["contacts"] == 0
    assert res.world.resolution == 0.05


def test_the_development_set_is_in_the_project() -> None:
    assert len(ALL) == 20 and (PLANS / "LICENSE").is_file()


def test_the_own_frontier_check_finds_what_a_cut_short_run_left() -> None:
    """The check above is not vacuous: a run stopped after a few steps leaves reachable
    frontier, which it sees (and so does the run's own count)."""
    cfg = parse_config(
        {
            "world": str(PLANS / "he_4f6576b7.yaml"),
            "start": 1,
            "planner": "dfs",
            "explorer": {"max_steps": 3},
        }
    )
    res = run(cfg)
    assert res.status == "budget_exhausted"
    assert reachable_frontier_cells(res) > 0
    assert res.result["remaining_frontier_cells"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("plan", ALL)
@pytest.mark.parametrize(
    ("planner", "cross_check"),
    [
        ("dfs", "neighbours"),
        ("dfs", "paper"),
        ("sf", "neighbours"),
        ("bfs", "neighbours"),
        ("cost", "neighbours"),
    ],
)
def test_every_plan_every_planner(plan: str, planner: str, cross_check: str) -> None:
    _check(_run(plan, planner, cross_check))


@pytest.mark.slow
@pytest.mark.parametrize("plan", ALL)
@pytest.mark.parametrize("planner", ["dfs", "sf", "bfs", "cost"])
def test_every_plan_every_planner_at_5_cm(plan: str, planner: str) -> None:
    res = _run(plan, planner, fine=True)
    _check(res)
    assert res.result["contacts"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("plan", ALL)
@pytest.mark.parametrize("planner", ["dfs", "sf", "bfs", "cost"])
def test_no_contact_with_exact_odometry(plan: str, planner: str) -> None:
    res = _run(plan, planner, noise="off")
    assert res.result["contacts"] == 0
    _check(res)


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["dfs", "sf", "bfs", "cost"])
def test_at_most_two_runs_touch_a_wall_under_noise(planner: str) -> None:
    touched = [p for p in ALL if _run(p, planner).result["contacts"] > 0]
    assert len(touched) <= 2, touched
