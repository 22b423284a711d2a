"""Sweeps: every run once, tables that match the run folders, resume, kill, errors, Dask."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from explore_slam import experiment
from explore_slam.bench import ScalingCase, add_median_ratios, scaling_benchmark, scaling_config
from explore_slam.errors import ConfigError, RunFolderError
from explore_slam.sweep import (
    SweepSpec,
    _FolderLock,
    flatten_result,
    load_results,
    load_steps,
    parse_int_list,
    parse_name_list,
    sweep,
)

REPO = Path(__file__).resolve().parents[1]
#: The command line of this source tree, whatever is installed.
CLI = [
    sys.executable,
    "-c",
    "import sys; from explore_slam.cli import main; sys.argv[0] = 'explore-slam'; main()",
]


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }


def _spec(out: Path, **kw: Any) -> SweepSpec:
    base: dict[str, Any] = dict(
        worlds=["tiny"], starts=[1, 2], planners=["dfs", "sf"], seeds=[0], out=out, jobs=2
    )
    base.update(kw)
    return SweepSpec(**base)


def _results(out: Path) -> dict[Path, Path]:
    """result.json files under a sweep folder, by run folder."""
    return {p.parent: p for p in out.glob("runs/*/*/*/*/result.json")}


def _csv_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _mtimes(out: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}


# ----------------------------------------------------------------------- parsing
def test_parse_lists_known_answers_and_errors() -> None:
    assert parse_int_list("0-2", "--seeds") == [0, 1, 2]
    assert parse_int_list("0,4", "--seeds") == [0, 4]
    assert parse_int_list("1-3,7,2", "--starts") == [1, 2, 3, 7]
    assert parse_name_list("corridor, hall,corridor", "--world") == ["corridor", "hall"]
    for bad in ("", "a", "3-1", "1-", "1.5"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_int_list(bad, "--seeds")


def test_bad_spec_fails_before_any_file(tmp_path: Path) -> None:
    out = tmp_path / "sw"
    with pytest.raises(ConfigError, match="has 3 starts"):
        sweep(_spec(out, starts=[1, 4]))
    with pytest.raises(ConfigError, match=r"sensor\.n_beams"):
        sweep(_spec(out, config_data={"sensor": {"nbeams": 3}}))
    with pytest.raises(ConfigError, match="planner"):
        sweep(_spec(out, planners=["zigzag"]))
    assert not out.exists()


# ------------------------------------------------------------- one sweep, reused
@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    out = tmp_path_factory.mktemp("sweep") / "tiny"
    res = sweep(_spec(out))
    return out, res


def test_every_run_once_and_csv_matches_result_json(tiny_sweep: tuple[Path, Any]) -> None:
    out, res = tiny_sweep
    assert res.ok and res.n_total == 4 and res.n_run == 4 and res.n_skipped == 0
    expected = {out / f"runs/tiny/{p}/start{s}/seed0" for s in (1, 2) for p in ("dfs", "sf")}
    assert set(_results(out)) == expected
    rows = _csv_rows(out)
    assert len(rows) == 4
    assert len({r["folder"] for r in rows}) == 4
    assert {"decision_time_s.median", "decision_time_s.max", "status", "error"} <= set(rows[0])
    assert "decision_times_s" not in rows[0] and "versions.python" not in rows[0]
    for row in rows:
        result = json.loads((out / row["folder"] / "result.json").read_text())
        assert (row["world"], row["planner"], int(row["start"]), int(row["seed"])) == (
            "tiny",
            result["planner"],
            result["start"],
            0,
        )
        assert row["status"] == result["status"] and row["error"] == ""
        flat = flatten_result(result)
        assert flat["decision_time_s.median"] == result["decision_time_s"]["median"]
        for key, value in flat.items():
            assert row[key] == ("" if value is None else str(value)), key
    # The API returns the same rows, typed.
    loaded = load_results(out)
    assert [r["folder"] for r in loaded] == [r["folder"] for r in rows]
    assert all(isinstance(r["n_measurements"], int) for r in loaded)
    steps = load_steps(out / loaded[0]["folder"])
    result0 = json.loads((out / loaded[0]["folder"] / "result.json").read_text())
    assert [s["decision_time_s"] for s in steps] == result0["decision_times_s"]


def test_summary_has_the_paper_table(tiny_sweep: tuple[Path, Any]) -> None:
    out, _ = tiny_sweep
    md = (out / "summary.md").read_text()
    lines = md.splitlines()
    assert "| Starting position | 1 |  | 2 |  |" in lines
    assert "| Method | DFS | SF | DFS | SF |" in lines
    order = [(1, "dfs"), (1, "sf"), (2, "dfs"), (2, "sf")]
    res = {
        k: json.loads((out / f"runs/tiny/{k[1]}/start{k[0]}/seed0/result.json").read_text())
        for k in order
    }
    meas = "| # of measurements | " + " | ".join(str(res[k]["n_measurements"]) for k in order)
    assert meas + " |" in lines
    mx = " | ".join(f"{res[k]['decision_time_s']['max'] * 1e3:.1f}" for k in order)
    assert f"| Max. time (ms) | {mx} |" in lines
    nodes = f"| # of nodes | {res[(1, 'dfs')]['n_nodes']} | – | {res[(2, 'dfs')]['n_nodes']} | – |"
    assert nodes in lines
    for label in ("Travel distance (cells)", "Coverage", "Map accuracy", "ATE RMSE (m)"):
        assert any(ln.startswith(f"| {label} |") for ln in lines), label
    assert any(ln.startswith("Sweep wall time:") for ln in lines)


def test_rerun_does_nothing_new(tiny_sweep: tuple[Path, Any]) -> None:
    out, _ = tiny_sweep
    before = _mtimes(out)
    res = sweep(_spec(out))
    assert res.ok and res.n_run == 0 and res.n_skipped == 4
    assert _mtimes(out) == before
    assert len(_csv_rows(out)) == 4
    log = json.loads((out / "sweep_log.json").read_text())
    assert [c["n_run"] for c in log["calls"]] == [4, 0]


def test_other_spec_or_foreign_folder_is_refused(
    tiny_sweep: tuple[Path, Any], tmp_path: Path
) -> None:
    out, _ = tiny_sweep
    with pytest.raises(RunFolderError, match=r"different spec.*planners"):
        sweep(_spec(out, planners=["dfs"]))
    with pytest.raises(RunFolderError, match=r"different spec.*config"):
        sweep(_spec(out, config_data={"sensor": {"n_beams": 180}}))
    # One sweep per folder at a time (the lock another running sweep would hold).
    held = _FolderLock(out)
    held.acquire()
    try:
        with pytest.raises(RunFolderError, match="another sweep is running"):
            sweep(_spec(out))
    finally:
        held.release()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(RunFolderError, match=r"no sweep\.yaml"):
        sweep(_spec(foreign))
    assert (foreign / "notes.txt").read_text() == "mine"


# ------------------------------------------------------------- kill and resume
def test_killed_sweep_resumes_without_repeats(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    args = ["sweep", "--world", "tiny", "--starts", "all", "--planners", "dfs,sf"]
    args += ["--seeds", "0", "--jobs", "2", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(
        [*CLI, *args], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 120
        while not _results(out):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no run finished in time"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "interrupted by SIGTERM" in stderr
    finished = _results(out)
    assert 1 <= len(finished) < 6
    for p in finished.values():
        assert json.loads(p.read_text())["status"] in ("complete", "budget_exhausted", "stuck")
    # The table holds exactly the finished runs.
    assert {out / r["folder"] for r in _csv_rows(out)} == set(finished)
    done_mtimes = {p: p.stat().st_mtime_ns for p in finished.values()}
    # A half-written run (no result.json) is cleared and redone.
    planned = yaml.safe_load((out / "sweep.yaml").read_text())["folders"]
    half = next(out / rel for rel in planned if out / rel not in finished)
    half.mkdir(parents=True, exist_ok=True)
    (half / "steps.csv").write_text("step\n0\n")
    (half / ".result.json.tmp-1").write_text("{")

    res = sweep(_spec(out, starts="all", jobs=1))  # jobs is not part of the spec
    assert res.ok
    assert res.n_skipped == len(finished) and res.n_run == 6 - len(finished)
    assert len(_results(out)) == 6
    for p, t in done_mtimes.items():
        assert p.stat().st_mtime_ns == t, "a finished run was redone"
    assert not (half / ".result.json.tmp-1").exists()
    assert json.loads((half / "result.json").read_text())["n_steps"] >= 1
    rows = _csv_rows(out)
    assert len(rows) == 6 and len({r["folder"] for r in rows}) == 6


def test_cli_refuses_another_spec_with_one_line(
    tiny_sweep: tuple[Path, Any], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from explore_slam.cli import main

    out, _ = tiny_sweep
    argv = ["explore-slam", "sweep", "--world", "tiny", "--seeds", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "different spec" in err
    assert len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ failures
def test_failing_run_is_recorded_and_the_sweep_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "failing"
    real = experiment.run

    def flaky(cfg: Any, *args: Any, **kwargs: Any) -> Any:
        if cfg.start == 2:
            raise RuntimeError("injected failure")
        return real(cfg, *args, **kwargs)

    monkeypatch.setattr(experiment, "run", flaky)
    spec = _spec(out, planners=["sf"], jobs=1)
    res = sweep(spec)
    assert not res.ok and res.n_errors == 1 and res.n_run == 2
    by_start = {r["start"]: r for r in res.rows}
    assert by_start[1]["status"] == "complete"
    assert by_start[2]["status"] == "error"
    assert by_start[2]["error"] == "RuntimeError: injected failure"
    failed = out / "runs/tiny/sf/start2/seed0"
    assert not (failed / "result.json").exists()
    trace = (failed / "error.txt").read_text()
    assert trace.startswith("Traceback") and "injected failure" in trace
    rows = _csv_rows(out)
    assert [r["status"] for r in rows] == ["complete", "error"]
    assert rows[1]["error"] == "RuntimeError: injected failure"
    assert "## Failed runs" in (out / "summary.md").read_text()
    # Fixed: the rerun redoes only the failed run.
    monkeypatch.undo()
    again = sweep(spec)
    assert again.ok and again.n_run == 1 and again.n_skipped == 1
    assert not (failed / "error.txt").exists() and (failed / "result.json").exists()


# ---------------------------------------------------------------------- dask
def test_dask_local_cluster(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    out = tmp_path / "dask"
    res = sweep(_spec(out, starts=[1], engine="dask", jobs=1))
    assert res.ok and res.n_run == 2
    assert len(_results(out)) == 2
    assert [r["status"] for r in _csv_rows(out)] == ["complete", "complete"]
    # The engine is not part of the spec: the local engine finds everything finished.
    again = sweep(_spec(out, starts=[1], engine="local", jobs=1))
    assert again.ok and again.n_run == 0


def test_quiet_dask_sweep_prints_no_dask_log_lines(tmp_path: Path) -> None:
    """``-q`` with ``--engine dask``: the summary lines only, none of Dask's INFO lines, and
    no warning about the dashboard port while another process holds Dask's default 8787."""
    pytest.importorskip("distributed")
    import socket

    out = tmp_path / "quiet"
    args = ["sweep", "--world", "tiny", "--starts", "1", "--planners", "dfs", "--seeds", "0"]
    args += ["--engine", "dask", "-j", "1", "-q", "--set", "explorer.max_steps=5"]
    with socket.socket() as busy:
        try:
            busy.bind(("127.0.0.1", 8787))
            busy.listen()
        except OSError:
            pass  # in use already: the case to test either way
        proc = subprocess.run(
            [*CLI, *args, "--out", str(out)],
            env=_env(),
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", proc.stderr
    assert "INFO" not in proc.stdout and "distributed" not in proc.stdout
    assert "1 of 1 runs finished" in proc.stdout


def test_dask_missing_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails
    out = tmp_path / "nodask"
    with pytest.raises(ConfigError, match="needs the 'distributed' package"):
        sweep(_spec(out, starts=[1], engine="dask"))
    assert not out.exists()


def test_local_engine_does_not_import_dask() -> None:
    code = (
        "import sys; import explore_slam.cli; from explore_slam.sweep import _LocalEngine; "
        "e = _LocalEngine(1); e.close(); "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], env=_env(), check=True, timeout=120)


# ---------------------------------------------------------------------- bench
def test_scaling_budgets_and_median_ratios() -> None:
    cfg = scaling_config(ScalingCase(16, "sf", 3))
    assert (cfg.world, cfg.planner, cfg.seed, cfg.noise) == ("campus:x16", "sf", 3, "default")
    assert cfg.explorer.max_steps == 16 * 400
    recs = [
        {"scale": s, "planner": p, "decision_time_s": {"median": m}}
        for s, p, m in ((4, "sf", 0.5), (1, "sf", 0.1), (1, "dfs", 0.2), (4, "dfs", 0.3))
    ]
    out = add_median_ratios(recs)
    assert [(r["planner"], r["scale"]) for r in out] == [
        ("dfs", 1),
        ("dfs", 4),
        ("sf", 1),
        ("sf", 4),
    ]
    assert [r["median_ratio"] for r in out] == pytest.approx([1.0, 1.5, 1.0, 5.0])


def test_a_short_case_runs_again_and_each_step_is_its_median(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A case whose run is short runs again (the same seed: the same steps) until its runs add
    # up to min_time_s; each step's time, in total and per part, is its median over the runs.
    from explore_slam.bench import MAX_CASE_RUNS, run_scaling_case
    from explore_slam.runner import warm_up
    from explore_slam.strategies.base import PARTS

    warm_up()  # its own runs, once per process, before any is counted
    outcomes = []
    real_run = experiment.run

    def recorded(*args, **kwargs):  # type: ignore[no-untyped-def]
        res = real_run(*args, **kwargs)
        outcomes.append(res.outcome)
        return res

    monkeypatch.setattr(experiment, "run", recorded)
    once = run_scaling_case(ScalingCase(1, "sf", 0))
    assert once["case_runs"] == 1 and len(outcomes) == 1
    outcomes.clear()
    rec = run_scaling_case(ScalingCase(1, "sf", 0, (), min_time_s=1e9))
    assert rec["case_runs"] == len(outcomes) == MAX_CASE_RUNS
    assert rec["n_steps"] == once["n_steps"] == len(rec["decision_times_s"])
    runs = np.array([o.decision_times_s for o in outcomes])
    np.testing.assert_allclose(rec["decision_times_s"], np.median(runs, axis=0))
    assert rec["decision_time_s"]["median"] == pytest.approx(np.median(np.median(runs, axis=0)))
    for p in PARTS:
        parts = np.median([o.part_times_s(p) for o in outcomes], axis=0)
        assert rec[f"{p}_time_s"]["median"] == pytest.approx(np.median(parts))
    with pytest.raises(ConfigError, match="--case-s"):
        scaling_benchmark([1], ["sf"], min_case_s=-1.0)


def test_bench_cli_default_case_time_is_the_benchmarks() -> None:
    import inspect

    from explore_slam import cli
    from explore_slam.bench import MIN_CASE_S

    assert inspect.signature(cli.bench).parameters["case_s"].default == MIN_CASE_S


def test_bench_runs_a_short_case_on_both_sides_of_the_others(tmp_path: Path) -> None:
    # One at a time, every case has its first share of runs (at most half of them) before
    # any case has the rest, so a small case's runs lie on both sides of the others'; the
    # record holds every run of both shares, and the table and bench.json say so.
    from explore_slam.bench import MAX_CASE_RUNS

    out = tmp_path / "bench.json"
    cmd = [*CLI, "bench", "--sizes", "1", "--planners", "sf,dfs", "--case-s", "1e6"]
    cmd += ["--repeats", "5", "--out", str(out)]
    p = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    first = (MAX_CASE_RUNS + 1) // 2
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("campus x1 ")]
    shares = [
        f"campus x1 {pl}: {first} runs; the rest after the other cases" for pl in ("sf", "dfs")
    ]
    assert lines[:2] == shares, lines
    assert [ln.split(":")[0] for ln in lines[2:]] == ["campus x1 sf", "campus x1 dfs"]
    assert all(f"({MAX_CASE_RUNS} runs)" in ln for ln in lines[2:]), lines
    doc = json.loads(out.read_text())
    recs = doc["scaling"]["runs"]
    assert [(r["planner"], r["case_runs"]) for r in recs] == [
        ("dfs", MAX_CASE_RUNS),
        ("sf", MAX_CASE_RUNS),
    ]
    for r in recs:
        assert len(r["decision_times_s"]) == r["n_steps"] > 0
        assert r["median_ratio"] == pytest.approx(1.0)
        assert r["peak_rss_mb"] >= r["peak_rss_before_run_mb"] > 0


# ------------------------------------------------------------- folders of worlds
def _tiny_copy(folder: Path, name: str) -> Path:
    """The shipped tiny world as ``folder/name.yaml`` (its image beside it)."""
    from explore_slam.world import worlds_dir

    folder.mkdir(parents=True, exist_ok=True)
    meta = yaml.safe_load((worlds_dir() / "tiny.yaml").read_text())
    image = folder / f"{name}.pgm"
    image.write_bytes((worlds_dir() / meta["image"]).read_bytes())
    meta["image"] = image.name
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(meta))
    return path


def test_a_folder_stands_for_its_world_yamls(tmp_path: Path) -> None:
    from explore_slam.errors import WorldError

    d = tmp_path / "worlds"
    b, a = _tiny_copy(d, "b_tiny"), _tiny_copy(d, "a_tiny")
    (d / "notes.txt").write_text("not a world")
    spec = _spec(tmp_path / "sw", worlds=["corridor", str(d), "rooms:seed=1", str(a)])
    assert spec.worlds == ["corridor", str(a), str(b), "rooms:seed=1"]
    assert spec.identity()["worlds"] == spec.worlds
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.json").write_text("{}")
    for folder in (empty, tmp_path / "other"):
        with pytest.raises(WorldError, match="holds no world YAML") as info:
            _spec(tmp_path / "sw", worlds=["tiny", str(folder)])
        assert "\n" not in str(info.value)


def test_cli_refuses_an_empty_world_folder_with_one_line(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    p = subprocess.run(
        [*CLI, "sweep", "--world", f"tiny,{tmp_path / 'empty'}", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=120,
        check=False,
    )
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "no world YAML" in lines[0]
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------- per-planner totals
def _totals_table(md: str) -> dict[str, list[str]]:
    """The rows of the summary's per-planner table over every run, by method."""
    lines = md.splitlines()
    i = lines.index("## Every run, per planner")
    out: dict[str, list[str]] = {}
    for ln in lines[i + 4 :]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip("|").split("|")]
        out[cells[0]] = cells[1:]
    return out


def test_per_planner_totals_known_answer() -> None:
    import numpy as np

    from explore_slam.tables import planner_totals, summary_markdown

    covs = [0.99, 0.95, 1.0, 0.96, 0.98]
    rows: list[dict[str, Any]] = [
        {
            "world": "w",
            "planner": "dfs",
            "start": i + 1,
            "seed": 0,
            "status": "complete" if c >= 0.97 else "budget_exhausted",
            "coverage": c,
            "travel_distance_cells": 100.0 * (i + 1),
            "n_measurements": 10 + i,
            "decision_time_s.median": 0.001 * (i + 1),
            "contacts": i % 2,
            "folder": f"runs/w/dfs/start{i + 1}/seed0",
        }
        for i, c in enumerate(covs)
    ]
    rows.append(
        {"world": "w", "planner": "dfs", "start": 6, "seed": 0, "status": "error",
         "error": "boom", "folder": "runs/w/dfs/start6/seed0"}
    )  # fmt: skip
    rows.append(
        {"world": "w", "planner": "sf", "start": 1, "seed": 0, "status": "stuck",
         "coverage": 0.5, "folder": "runs/w/sf/start1/seed0"}
    )  # fmt: skip
    t = planner_totals(rows, "dfs")
    assert t["runs"] == 6 and t["complete_pct"] == pytest.approx(100 * 3 / 6)
    assert t["coverage_min"] == 0.95 and t["below_target"] == 2
    assert t["coverage_p5"] == pytest.approx(float(np.percentile(covs, 5)))
    assert t["coverage_median"] == pytest.approx(0.98)
    table = _totals_table(summary_markdown(rows))
    # Travel 100 + ... + 500 cells, 10 + ... + 14 measurements, median of the runs' medians
    # 3 ms, contacts 0 + 1 + 0 + 1 + 0.
    assert t["travel_cells"] == 1500 and t["measurements"] == 60 and t["contacts"] == 2
    assert t["decision_median_s"] == pytest.approx(0.003)
    assert table["DFS"] == [
        "6", "50.0", "0.9500", f"{np.percentile(covs, 5):.4f}", "0.9800", "2",
        "1,500", "60", "3.0", "2",
    ]  # fmt: skip
    assert table["SF"] == ["1", "0.0", "0.5000", "0.5000", "0.5000", "1", "0", "0", "–", "0"]
    assert planner_totals(rows, "bfs")["complete_pct"] is None


def test_summary_totals_match_results_csv_of_a_folder_sweep(tmp_path: Path) -> None:
    import numpy as np

    from explore_slam.tables import COVERAGE_TARGET

    d = tmp_path / "worlds"
    _tiny_copy(d, "tiny_copy")
    out = tmp_path / "sw"
    spec = _spec(
        out, worlds=[str(d)], starts=[1], jobs=1, config_data={"explorer": {"max_steps": 6}}
    )
    res = sweep(spec)
    assert res.ok and res.n_total == 2
    rows = _csv_rows(out)
    assert {r["world"] for r in rows} == {str(d / "tiny_copy.yaml")}
    assert {r["folder"].split("/")[1] for r in rows} == {"tiny_copy"}
    table = _totals_table((out / "summary.md").read_text())
    for planner in ("dfs", "sf"):
        mine = [r for r in rows if r["planner"] == planner]
        cov = [float(r["coverage"]) for r in mine]
        complete = 100 * sum(r["status"] == "complete" for r in mine) / len(mine)
        assert table[planner.upper()] == [
            str(len(mine)),
            f"{complete:.1f}",
            f"{min(cov):.4f}",
            f"{np.percentile(cov, 5):.4f}",
            f"{np.median(cov):.4f}",
            str(sum(c < COVERAGE_TARGET for c in cov)),
            f"{sum(float(r['travel_distance_cells']) for r in mine):,.0f}",
            f"{sum(int(r['n_measurements']) for r in mine)}",
            f"{1e3 * np.median([float(r['decision_time_s.median']) for r in mine]):.1f}",
            str(sum(int(r["contacts"]) for r in mine)),
        ]
    # The existing tables stay.
    md = (out / "summary.md").read_text()
    assert "| Method | DFS | SF |" in md and "| Mean over starts and seeds | DFS | SF |" in md


def test_many_runs_modules_do_not_import_each_other() -> None:
    """sweep, bench and soak are siblings (DESIGN.md's layers): what they share lives below
    them (``explore_slam.runner``), so none imports another, not even inside a function."""
    import ast

    siblings = {"explore_slam.sweep", "explore_slam.bench", "explore_slam.soak"}
    for mod in sorted(siblings):
        path = REPO / (mod.replace(".", "/") + ".py")
        imported: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                imported.add(node.module)
                imported.update(f"{node.module}.{a.name}" for a in node.names)
        assert not (imported & (siblings - {mod})), f"{mod} imports {imported & siblings}"
