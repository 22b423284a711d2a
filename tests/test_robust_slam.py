"""Robust SLAM: with a fraction of the scan matches replaced on purpose by wrong ones of the
kinds a matcher really returns (``slam.corrupt_loop_fraction``, :mod:`explore_slam.slam.faults`:
an alias a few metres along the wall with the right heading, a heading a few hundredths of a
radian off, a thin wall's far face), DFS still completes with a map as accurate as the clean
run's.

Two defences stand between a wrong match and the map: the chi-square gate against the pose
graph's prediction, and the Huber loss of the loop factor. With the default gate the injected
matches are refused (their gate statistic is far above the clean matches'); with the gate
opened every one of them enters the graph, and the robust loss alone must hold the map: each
such factor ends many sigmas from the estimate with a Huber weight below 1."""

from __future__ import annotations

import statistics
from typing import Any

import pytest

from explore_slam.config import SlamConfig, build_config
from explore_slam.experiment import run
from explore_slam.slam.faults import KINDS
from explore_slam.world import load_world

#: ``slam.match_gate_chi2`` that lets every match through: the robust loss alone decides.
OPEN_GATE = "slam.match_gate_chi2=1e12"
#: Node by node, every return to a parent is a loop match: more matches, so every kind of
#: wrong one is injected, and more of them for the defences to hold off.
HOPS = ("explorer.returns=hops",)
#: On the small ``tiny`` world, every new node matched with its parent too: its few matches
#: then hold every kind of wrong one.
TINY = (*HOPS, "slam.register_legs=all")


def explore(
    world: str, fraction: float, extra: tuple[str, ...] = (), start: int = 1
) -> dict[str, Any]:
    sets = [f"slam.corrupt_loop_fraction={fraction}", *extra]
    return run(build_config(None, sets, world=world, start=start, planner="dfs", seed=0)).result


def check(
    world: str, fraction: float, open_gate: bool, more: tuple[str, ...] = ()
) -> dict[str, Any]:
    extra = ((OPEN_GATE,) if open_gate else ()) + more
    clean, wrong = explore(world, 0.0, extra), explore(world, fraction, extra)
    assert "wrong_matches" not in clean
    assert clean["status"] == wrong["status"] == "complete"
    # No worse than the clean run's map. Better is possible, gate or no gate: a refused match
    # is not the right match the clean run made there, so the route changes with the matches
    # (corridor node by node, start 1: 0.9817 clean, 0.9971 with none of its 15 wrong matches
    # through the gate), and corridor's clean run node by node is one of its less accurate.
    assert wrong["map_accuracy"] >= clean["map_accuracy"] - 0.01
    assert wrong["coverage"] >= 0.99
    assert wrong["contacts"] == 0
    total = wrong["wrong_matches"]
    assert total["injected"] == sum(wrong[f"wrong_matches_{k}"]["injected"] for k in KINDS)
    assert 0 < total["injected"] < total["matches_gated"]
    for kind in KINDS:
        ledger = wrong[f"wrong_matches_{kind}"]
        assert ledger["injected"] >= 1, f"no {kind} was injected: the test proves nothing of it"
        assert ledger["in_graph"] <= ledger["passed_gate"] <= ledger["injected"]
        if open_gate:
            # Every wrong match reaches the graph; the Huber loss must have weighed each down.
            assert ledger["passed_gate"] == ledger["injected"]
            assert ledger["in_graph"] >= 1
            assert ledger["down_weighted"] == ledger["in_graph"]
            assert max(ledger["huber_weights"]) < 1.0
            assert min(ledger["residual_sigmas"]) > SlamConfig().huber_k
    return wrong


@pytest.mark.parametrize("open_gate", [False, True], ids=["gate", "open_gate"])
def test_wrong_matches_do_not_spoil_the_map_tiny(open_gate: bool) -> None:
    check("tiny", 0.3, open_gate, TINY)


@pytest.mark.slow
@pytest.mark.parametrize("open_gate", [False, True], ids=["gate", "open_gate"])
@pytest.mark.parametrize("world", ["corridor", "hall"])
def test_wrong_matches_do_not_spoil_the_map(world: str, open_gate: bool) -> None:
    check(world, 0.2, open_gate, HOPS)


@pytest.mark.slow
@pytest.mark.parametrize("world", ["corridor", "hall"])
def test_wrong_matches_do_not_spoil_the_maps_with_direct_returns(world: str) -> None:
    """The default drive (direct returns) matches less often; a fifth of those matches wrong,
    the gate on: over every start of the world, the median map accuracy stays within 0.01 of
    the clean runs'. One start alone is no measure of it: a refused match is one the clean run
    made, so the route changes after it, and with no wrong match in the graph one start's map
    has come out 0.04 worse, another's 0.03 better."""
    starts = range(1, len(load_world(world).starts) + 1)
    clean = [explore(world, 0.0, start=s) for s in starts]
    wrong = [explore(world, 0.2, start=s) for s in starts]
    assert all(r["status"] == "complete" for r in clean + wrong)
    assert all(r["wrong_matches"]["injected"] >= 1 for r in wrong)
    accuracy = [statistics.median(r["map_accuracy"] for r in runs) for runs in (clean, wrong)]
    assert abs(accuracy[1] - accuracy[0]) <= 0.01
    assert all(r["coverage"] >= 0.99 and r["contacts"] == 0 for r in wrong)
