"""Robust SLAM: with a fraction of the scan matches replaced on purpose by wrong ones
(``slam.corrupt_loop_fraction``: offsets of up to 2 m and 0.3 rad, injected before any
check, as a matcher fooled by a repeated structure would return them), DFS still completes
with a map as accurate as the clean run's. The chi-square gate against the pose graph's
prediction refuses them; what slips through is held by the Huber loss."""

from __future__ import annotations

import pytest

from explore_slam.config import build_config
from explore_slam.experiment import run


def explore(world: str, fraction: float) -> tuple[dict, int]:
    sets = [f"slam.corrupt_loop_fraction={fraction}"]
    res = run(build_config(None, sets, world=world, start=1, planner="dfs", seed=0))
    return res.result, res.strategy.n_corrupted  # type: ignore[union-attr]


def check(world: str, fraction: float) -> None:
    clean, none = explore(world, 0.0)
    corrupt, n = explore(world, fraction)
    assert none == 0
    assert n >= 3, "the test must really inject wrong matches"
    assert clean["status"] == corrupt["status"] == "complete"
    assert abs(corrupt["map_accuracy"] - clean["map_accuracy"]) <= 0.02
    assert corrupt["coverage"] >= 0.99


def test_wrong_matches_do_not_spoil_the_map_tiny() -> None:
    check("tiny", 0.3)


@pytest.mark.slow
@pytest.mark.parametrize("world", ["corridor", "hall"])
def test_wrong_matches_do_not_spoil_the_map(world: str) -> None:
    check(world, 0.2)
