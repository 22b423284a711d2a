"""The command line end to end on bad input: exit code 2, exactly one ``error:`` line on
stderr, no traceback, and a message that names what is wrong (DESIGN.md, "Command line").

Every case runs ``python -m explore_slam.cli`` as a subprocess. The cases are independent,
so they all start at once on a thread pool (the first test to need one waits for it); the
run-folder cases, which depend on each other, run in order in one test. One good tiny run
must exit 0 and leave its run folder.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from explore_slam.experiment import RUN_FILES
from explore_slam.ground_truth import default_start
from explore_slam.world import load_world, worlds_dir

CLI = (sys.executable, "-m", "explore_slam.cli")
#: Seconds one CLI call may take before the test calls it a hang.
CALL_TIMEOUT_S = 120


@dataclass(frozen=True)
class Case:
    """One bad input: ``args`` after ``explore-slam`` (``{d}`` is the fixture folder) and the
    words the one-line message must contain (case-insensitive)."""

    id: str
    args: tuple[str, ...]
    expect: tuple[str, ...] = ()


@dataclass(frozen=True)
class Outcome:
    code: int
    stdout: str
    stderr: str


def call(args: list[str] | tuple[str, ...], cwd: Path) -> Outcome:
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1", "PYTHONWARNINGS": "ignore"}
    p = subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=CALL_TIMEOUT_S,
        check=False,
    )
    return Outcome(p.returncode, p.stdout, p.stderr)


def assert_one_error_line(out: Outcome, expect: tuple[str, ...], where: str) -> None:
    lines = out.stderr.splitlines()
    shown = f"{where}: exit {out.code}, stderr:\n{out.stderr}"
    assert out.code == 2, shown
    assert "Traceback" not in out.stderr, shown
    assert len(lines) == 1, shown
    assert lines[0].startswith("error: "), shown
    for word in expect:
        assert word.lower() in lines[0].lower(), f"{shown}\n(missing '{word}')"


# ---------------------------------------------------------------- fixture files
def _write_world(d: Path, name: str, image: str = "tiny.pgm", **meta: Any) -> None:
    data: dict[str, Any] = {
        "image": image,
        "resolution": 0.1,
        "origin": [0.0, 0.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    data.update(meta)
    (d / f"{name}.yaml").write_text(yaml.safe_dump(data, default_flow_style=None))


def make_fixtures(d: Path) -> None:
    """Bad worlds and configs beside a good copy of the shipped ``tiny`` world."""
    shutil.copy(worlds_dir() / "tiny.pgm", d / "tiny.pgm")
    good = (worlds_dir() / "tiny.yaml").read_text()
    (d / "good.yaml").write_text(good)
    (d / "malformed.yaml").write_text("image: tiny.pgm\nresolution: 0.1: 2\norigin: [0, 0, 0]\n")
    cut = good.index("origin:") + len("origin: [0.0, 0")
    (d / "truncated.yaml").write_text(good[:cut])
    (d / "notimage.pgm").write_text("this is not an image\n")
    _write_world(d, "notimage", image="notimage.pgm")
    pgm = (d / "tiny.pgm").read_bytes()
    (d / "cut.pgm").write_bytes(pgm[: len(pgm) // 2])
    _write_world(d, "cutimage", image="cut.pgm")
    (d / "empty.yaml").write_text("")
    assert cv2.imwrite(str(d / "walls.pgm"), np.zeros((20, 30), np.uint8))
    _write_world(d, "nofree", image="walls.pgm")
    _write_world(d, "noimage", image="absent.pgm")
    _write_world(d, "startwall", starts=[[0.05, 0.05, 0.0]])
    _write_world(d, "startoff", starts=[[50.0, 50.0, 0.0]])
    (d / "cfg_typo.yaml").write_text("sensor:\n  n_beam: 100\n")
    (d / "cfg_malformed.yaml").write_text("sensor: [1, 2\n")
    (d / "cfg_list.yaml").write_text("- 1\n- 2\n")
    (d / "cfg_binary.yaml").write_bytes(b"\xff\xfe\x00\x81garbage")
    (d / "plain_file").write_text("not a folder\n")


# ------------------------------------------------------------------- the matrix
RUN = ("run", "--quiet")
SHOW = ("worlds", "show")
SWEEP_TAIL = ("--planners", "sf", "--jobs", "1", "--quiet")
SOAK = ("soak", "--worlds", "1", "--jobs", "1", "--quiet")

#: World files that must be refused, and the words their message must hold.
BAD_WORLDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "missing-file": ("{d}/missing.yaml", ("not found", "missing.yaml")),
    "malformed-yaml": ("{d}/malformed.yaml", ("malformed yaml", "line 2")),
    "truncated-yaml": ("{d}/truncated.yaml", ("malformed yaml",)),
    "not-an-image": ("{d}/notimage.yaml", ("cannot read image",)),
    "truncated-image": ("{d}/cutimage.yaml", ("cut.pgm",)),
    "image-not-found": ("{d}/noimage.yaml", ("image not found",)),
    "empty-file": ("{d}/empty.yaml", ("mapping",)),
    "no-free-cell": ("{d}/nofree.yaml", ("no free cell",)),
    "start-in-wall": ("{d}/startwall.yaml", ("start 1", "obstacle")),
    "start-off-map": ("{d}/startoff.yaml", ("start 1", "outside the map")),
    "unknown-world-name": ("nosuchworld", ("unknown world", "tiny")),
}

#: Config inputs that must be refused (verb-independent options; ``--set`` or ``--config``).
BAD_CONFIGS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "unknown-key": (("--set", "sensor.max_rang_m=5"), ("unknown", "sensor.max_range_m")),
    "unknown-top-key": (("--set", "plannr=dfs"), ("unknown", "'planner'")),
    "unknown-section": (("--set", "sensr.n_beams=9"), ("unknown", "'sensor'")),
    "unknown-key-in-file": (("--config", "{d}/cfg_typo.yaml"), ("unknown", "sensor.n_beams")),
    "out-of-range": (("--set", "sensor.n_beams=2"), ("sensor.n_beams", "8")),
    "wrong-type": (("--set", "sensor.max_range_m=far"), ("sensor.max_range_m", "far")),
    "set-no-equals": (("--set", "sensor.n_beams"), ("key=value",)),
    "negative-seed-set": (("--set", "seed=-1"), ("seed", "-1")),
    "unknown-planner-set": (("--set", "planner=astar"), ("planner", "astar")),
    "unknown-noise-set": (("--set", "noise=loud"), ("noise", "loud")),
    "missing-config": (("--config", "{d}/nope.yaml"), ("not found", "nope.yaml")),
    "config-is-folder": (("--config", "{d}"), ("cannot read config",)),
    "config-binary": (("--config", "{d}/cfg_binary.yaml"), ("cannot read config",)),
    "config-malformed": (("--config", "{d}/cfg_malformed.yaml"), ("malformed yaml",)),
    "config-not-mapping": (("--config", "{d}/cfg_list.yaml"), ("mapping",)),
}


#: Settings a sweep takes from its own options (--planners, --seeds, --noise): a --set of
#: them is refused as a conflict whatever its value (OWN_SETS below), so these cases are
#: covered by the sweep's own options and OWN_SETS instead.
SWEEP_OWN = ("negative-seed-set", "unknown-planner-set", "unknown-noise-set")

#: Per verb: the command up to --set, and each top-level key the verb sets itself with a
#: valid value (so only the conflict can refuse it) and the option the message must name
#: (or what the verb always uses). Without the check a sweep or soak here would run, and a
#: bench would run the x1 scaling case.
OWN_SETS: dict[str, tuple[tuple[str, ...], dict[str, tuple[str, str]]]] = {
    "sweep": (
        ("sweep", "--world", "tiny", *SWEEP_TAIL, "--out"),
        {
            "world": ("corridor", "--world"),
            "start": ("2", "--starts"),
            "start_pose": ("[1.5,1.5,0]", "--starts"),
            "planner": ("sf", "--planners"),
            "seed": ("1", "--seeds"),
            "noise": ("off", "--noise"),
        },
    ),
    "soak": (
        SOAK,
        {
            "world": ("tiny", "--worlds"),
            "start": ("2", "first start"),
            "start_pose": ("[1.5,1.5,0]", "first start"),
            "planner": ("sf", "--planners"),
            "seed": ("1", "--seed0"),
            "noise": ("off", "--noise"),
        },
    ),
    "bench": (
        ("bench", "--sizes", "1", "--planners", "sf"),
        {
            "world": ("tiny", "--sizes"),
            "start": ("2", "start 1"),
            "start_pose": ("[1.5,1.5,0]", "start 1"),
            "planner": ("sf", "--planners"),
            "seed": ("1", "--seed"),
            "noise": ("off", "noise default"),
        },
    ),
}
#: The OWN_SETS cases CI runs: the issue's example, a key under another option's name, a
#: key no option sets, and one per verb; the rest only with --run-slow.
OWN_SETS_CI = frozenset(
    ["sweep-own-planner", "sweep-own-start_pose", "soak-own-seed", "bench-own-noise"]
)
#: Cases that repeat a path another CI case already takes (each costs a second of imports):
#: run only with --run-slow. Every bad world still goes through `run` and every bad config
#: through `config dump` and `run` in CI.
SLOW_IDS = (
    frozenset(
        [f"show-{k}" for k in BAD_WORLDS if k != "not-an-image"]
        + [f"sweep-{k}" for k in BAD_WORLDS if k != "missing-file"]
        + [f"run-{k}" for k in ("truncated-yaml", "image-not-found", "start-off-map")]
        + [
            f"sweep-{k}"
            for k in BAD_CONFIGS
            if k not in ("unknown-key", "missing-config", *SWEEP_OWN)
        ]
        + ["run-start-pose-no-room", "show-png-no-folder"]
        + [f"bench-{k}" for k in ("bad-sizes", "unknown-planner", "repeats-1", "unknown-key")]
        + [f"{v}-own-{k}" for v, (_, keys) in OWN_SETS.items() for k in keys]
    )
    - OWN_SETS_CI
)


def _cases() -> list[Case]:
    cases: list[Case] = []
    for key, (world, expect) in BAD_WORLDS.items():
        cases.append(Case(f"run-{key}", (*RUN, "--world", world, "--start", "1"), expect))
        cases.append(Case(f"show-{key}", (*SHOW, world, "--png", "{d}/w.png"), expect))
        sweep = ("sweep", "--world", world, "--out", f"{{d}}/sweep-{key}", *SWEEP_TAIL)
        cases.append(Case(f"sweep-{key}", sweep, expect))
    for key, (opts, expect) in BAD_CONFIGS.items():
        cases.append(Case(f"dump-{key}", ("config", "dump", *opts), expect))
        cases.append(Case(f"run-{key}", (*RUN, "--world", "tiny", "--start", "1", *opts), expect))
        if key not in SWEEP_OWN:
            sweep = ("sweep", "--world", "tiny", "--out", f"{{d}}/sweep-{key}", *SWEEP_TAIL, *opts)
            cases.append(Case(f"sweep-{key}", sweep, expect))
    for verb, (head, keys) in OWN_SETS.items():
        for key, (value, by) in keys.items():
            tail = (f"{{d}}/sw-own-{key}",) if verb == "sweep" else ()
            item = f"{key}={value}"
            args = (*head, *tail, "--set", item)
            cases.append(Case(f"{verb}-own-{key}", args, (f"--set {item} conflicts", by)))
    tiny = (*RUN, "--world", "tiny")
    sweep_tiny = ("sweep", "--world", "tiny", *SWEEP_TAIL, "--out")
    cases += [
        # starts
        Case("run-start-99", (*tiny, "--start", "99"), ("start 99", "1..3")),
        Case("run-start-0", (*tiny, "--start", "0"), ("start", "1")),
        Case("run-start-not-int", (*tiny, "--start", "one"), ("--start", "integer")),
        Case("run-start-pose-2-values", (*tiny, "--start-pose", "1,2"), ("--start-pose", "1,2")),
        Case("run-start-pose-text", (*tiny, "--start-pose", "a,b,c"), ("--start-pose",)),
        Case("run-start-pose-in-wall", (*tiny, "--start-pose", "0.05,0.05,0"), ("obstacle",)),
        Case("run-start-pose-off-map", (*tiny, "--start-pose", "50,50,0"), ("outside the map",)),
        Case("run-start-pose-no-room", (*tiny, "--start-pose", "0.25,0.25,0"), ("obstacle",)),
        Case("sweep-start-99", (*sweep_tiny, "{d}/sw-s99", "--starts", "99"), ("99",)),
        Case("sweep-start-0", (*sweep_tiny, "{d}/sw-s0", "--starts", "0"), ("from 1",)),
        Case(
            "sweep-start-text", (*sweep_tiny, "{d}/sw-sx", "--starts", "1-x"), ("1-3 or 1,4", "1-x")
        ),
        # planner, noise and seed as options
        Case("run-unknown-planner", (*tiny, "--start", "1", "--planner", "x"), ("planner", "dfs")),
        Case("run-unknown-noise", (*tiny, "--start", "1", "--noise", "loud"), ("noise", "loud")),
        Case("run-negative-seed", (*tiny, "--start", "1", "--seed", "-1"), ("seed", "-1")),
        Case(
            "sweep-unknown-planner",
            ("sweep", "--world", "tiny", "--out", "{d}/sw-p", "--planners", "astar"),
            ("astar",),
        ),
        Case("sweep-unknown-noise", (*sweep_tiny, "{d}/sw-n", "--noise", "loud"), ("loud",)),
        Case("sweep-negative-seed", (*sweep_tiny, "{d}/sw-neg", "--seeds", "-1"), ("--seeds",)),
        Case("sweep-jobs-0", (*sweep_tiny, "{d}/sw-j0", "--jobs", "0"), ("--jobs",)),
        # outputs
        Case("run-save-wrong-ext", (*tiny, "--start", "1", "--save", "{d}/rec.txt"), (".rrd",)),
        Case("run-out-is-a-file", (*tiny, "--start", "1", "--out", "{d}/plain_file"), ("folder",)),
        Case("show-png-wrong-ext", (*SHOW, "tiny", "--png", "{d}/w.jpg"), (".png",)),
        Case("show-png-no-folder", (*SHOW, "tiny", "--png", "{d}/no/such/w.png"), ("folder",)),
        Case("view-missing", ("view", "{d}/missing.rrd"), ("not found",)),
        Case("view-wrong-ext", ("view", "{d}/tiny.pgm"), (".rrd",)),
        # bench: every option it checks, refused before any benchmark runs
        Case("bench-unknown-size", ("bench", "--sizes", "3"), ("campus size", "3")),
        Case("bench-bad-sizes", ("bench", "--sizes", "big"), ("--sizes", "big")),
        Case("bench-unknown-planner", ("bench", "--planners", "astar"), ("astar",)),
        Case("bench-negative-seed", ("bench", "--seed", "-1"), ("--seed", "0")),
        Case("bench-jobs-0", ("bench", "--jobs", "0"), ("--jobs",)),
        Case("bench-repeats-1", ("bench", "--kernels", "--repeats", "1"), ("--repeats",)),
        Case(
            "bench-unknown-key",
            ("bench", "--sizes", "1", "--set", "sensor.max_rang_m=5"),
            ("sensor.max_range_m",),
        ),
        Case("bench-out-no-folder", ("bench", "--kernels", "--out", "{d}/no/b.json"), ("--out",)),
        # soak (one world, so that a case that is not refused stays short)
        Case("soak-unknown-planner", (*SOAK, "--planners", "astar"), ("astar",)),
        Case("soak-unknown-noise", (*SOAK, "--noise", "loud"), ("--noise", "loud")),
        Case("soak-worlds-0", ("soak", "-q", "--worlds", "0"), ("--worlds",)),
        Case("soak-timeout-0", (*SOAK, "--timeout", "0"), ("--timeout",)),
        Case("soak-negative-seed", (*SOAK, "--seed0", "-1"), ("--seed0",)),
        Case("soak-unknown-key", (*SOAK, "--set", "sensor.max_rang_m=5"), ("sensor.max_range_m",)),
        Case("soak-out-no-folder", (*SOAK, "--out", "{d}/no/such/s.json"), ("--out",)),
        # the parser itself
        Case("unknown-option", ("run", "--wrld", "tiny"), ("--wrld", "--world")),
        Case("unknown-verb", ("rnu",), ("rnu", "run")),
        Case("missing-argument", ("worlds", "show"), ("name",)),
    ]
    return cases


CASES = _cases()
assert SLOW_IDS <= {c.id for c in CASES}, SLOW_IDS - {c.id for c in CASES}
assert OWN_SETS_CI <= {c.id for c in CASES}, OWN_SETS_CI - {c.id for c in CASES}
TEST_NAME = "test_bad_input_exits_2_with_one_line"


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cli_errors")
    make_fixtures(d)
    return d


@pytest.fixture(scope="module")
def outcomes(fixture_dir: Path, request: pytest.FixtureRequest) -> Any:
    """Start every selected (collected, not skipped) case at once; tests wait for their own."""
    selected = {
        item.callspec.params["case"].id
        for item in request.session.items
        if isinstance(item, pytest.Function)
        and item.originalname == TEST_NAME
        and item.get_closest_marker("skip") is None
    }
    pool = ThreadPoolExecutor(max_workers=max(2, 2 * (os.cpu_count() or 1)))
    futures: dict[str, Future[Outcome]] = {}
    for case in CASES:
        if case.id in selected:
            args = [a.replace("{d}", str(fixture_dir)) for a in case.args]
            futures[case.id] = pool.submit(call, args, fixture_dir)
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def test_case_ids_are_unique() -> None:
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize(
    "case",
    [pytest.param(c, id=c.id, marks=[pytest.mark.slow] if c.id in SLOW_IDS else []) for c in CASES],
)
def test_bad_input_exits_2_with_one_line(case: Case, outcomes: Any) -> None:
    out = outcomes[case.id].result()
    assert_one_error_line(out, case.expect, " ".join(case.args))


def test_a_plain_map_server_map_runs_from_its_default_start(fixture_dir: Path) -> None:
    """A map_server YAML without ``starts`` (``tiny``'s image) runs with ``--start 1``: its
    one start, the free cell farthest from the walls, recorded in the run's result."""
    _write_world(fixture_dir, "plain")
    out = fixture_dir / "plain_run"
    args = [*RUN, "--world", str(fixture_dir / "plain.yaml"), "--planner", "sf"]
    done = call([*args, "--set", "explorer.max_steps=3", "--out", str(out)], fixture_dir)
    assert done.code == 0, done.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["world"].endswith("plain.yaml") and result["start"] == 1
    world = load_world(fixture_dir / "plain.yaml")
    assert world.starts == [default_start(world.occupied, world.resolution, world.origin)]


def test_run_folder_lifecycle(fixture_dir: Path) -> None:
    """A good tiny run exits 0 and writes its folder; a second run into it is refused (exit 2,
    one line) unless --overwrite, with which it succeeds; a sweep into it is refused too."""
    out = fixture_dir / "good_run"
    args = [*RUN, "--world", "tiny", "--start", "1", "--planner", "sf"]
    args += ["--set", "explorer.max_steps=3"]
    first = call([*args, "--out", str(out)], fixture_dir)
    assert first.code == 0, first.stderr
    assert first.stderr == "", first.stderr
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    result = json.loads((out / "result.json").read_text())
    assert result["planner"] == "sf" and result["world"] == "tiny"
    assert result["status"] == "budget_exhausted"
    assert (out / "map.pgm").read_bytes().startswith(b"P5")
    before = (out / "result.json").read_text()

    again = call([*args, "--seed", "1", "--out", str(out)], fixture_dir)
    assert_one_error_line(again, ("not empty", "--overwrite"), "run into a run folder")
    assert (out / "result.json").read_text() == before, "a refused run touched the folder"

    sw = call(["sweep", "--world", "tiny", "--out", str(out), *SWEEP_TAIL], fixture_dir)
    assert_one_error_line(sw, ("--overwrite",), "sweep into a run folder")
    assert (out / "result.json").read_text() == before

    forced = call([*args, "--seed", "1", "--out", str(out), "--overwrite"], fixture_dir)
    assert forced.code == 0, forced.stderr
    assert json.loads((out / "result.json").read_text())["seed"] == 1
    for name in RUN_FILES:
        assert (out / name).is_file(), name


def test_the_progress_bar_runs_to_the_budget_the_run_scaled_to_its_world() -> None:
    from explore_slam.cli import _ProgressObserver
    from explore_slam.config import parse_config
    from explore_slam.experiment import run

    cfg = parse_config({"world": "tiny", "start": 1, "explorer": {"max_steps": None}})
    bar = _ProgressObserver(cfg)
    try:
        assert bar.progress.tasks[0].total is None  # unset: not known before the run
        res = run(cfg, observers=[bar])
        assert bar.progress.tasks[0].total == res.config.explorer.max_steps == 2000
        assert bar.progress.tasks[0].completed == res.result["n_steps"]
    finally:
        bar.close()
