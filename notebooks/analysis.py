# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Sweep analysis: the paper's Tables 2-3 and Figs. 11-12
#
# Loads a sweep made by `explore-slam sweep` through the package and draws the paper's
# results (Ryu & Chung, sec. 5): the per-start tables of measurements, travel distance,
# nodes and decision times (Tables 2 and 3), decision time per step for DFS and SF
# (Figs. 11 and 12), then coverage against travel distance, trajectory error and map
# accuracy, and one run replayed in Rerun.
#
# Make the sweep from the repository root (a few minutes on two cores), the same
# commands as the README's:
#
# ```
# explore-slam sweep --world corridor,hall --starts all --planners dfs,sf --seeds 0-2 \
#     --jobs 2 --out sweeps/paper
# explore-slam run --world corridor --start 1 --planner dfs --save sweeps/paper/run.rrd
# ```
#
# `EXPLORE_SLAM_SWEEP` names another sweep folder (default `sweeps/paper`),
# `EXPLORE_SLAM_RRD` another recording (default `run.rrd` in the sweep folder). A relative
# path is taken from the repository root (the folder with `pyproject.toml` at or above
# the notebook's), wherever Jupyter was started; an absolute one
# (`EXPLORE_SLAM_SWEEP=$PWD/sweeps/paper`) as it is. Optional: matplotlib for the figures,
# pandas for data frames, rerun-notebook for the viewer (`pip install -e ".[notebook]"`).

# %%
import importlib.util
import os
from pathlib import Path

from IPython.display import Markdown, display

from explore_slam.sweep import load_results, load_steps, summary_markdown


def repo_root(start: Path) -> Path:
    """The repository root: the folder at or above ``start`` holding ``pyproject.toml`` and
    ``notebooks/`` (Jupyter runs a notebook in its own folder), else ``start``."""
    for d in (start, *start.parents):
        if (d / "pyproject.toml").is_file() and (d / "notebooks").is_dir():
            return d
    return start


ROOT = repo_root(Path.cwd().resolve())
# An absolute path replaces ROOT in the join.
SWEEP = (ROOT / Path(os.environ.get("EXPLORE_SLAM_SWEEP", "sweeps/paper")).expanduser()).resolve()
if not (SWEEP / "runs").is_dir():
    raise FileNotFoundError(
        f"no sweep in {SWEEP}: run `explore-slam sweep ... --out {SWEEP}` "
        "or point EXPLORE_SLAM_SWEEP at a sweep folder"
    )
rows = load_results(SWEEP)
done = [r for r in rows if r["status"] != "error"]
failed = [r for r in rows if r["status"] == "error"]
worlds = list(dict.fromkeys(r["world"] for r in rows))
planners = list(dict.fromkeys(r["planner"] for r in rows))
print(f"{SWEEP}: {len(done)} finished runs, {len(failed)} failed; worlds {worlds}")
for r in failed:
    print(f"  failed {r['folder']}: {r['error']}")

# %%
try:
    import pandas as pd
except ImportError:
    pd = None
if pd is not None:
    df = pd.DataFrame(rows)
    cols = ["world", "planner", "start", "seed", "status", "n_measurements", "n_nodes"]
    cols += ["travel_distance_cells", "coverage", "map_accuracy", "ate_rmse_m"]
    display(df[[c for c in cols if c in df.columns]].head(10))
else:
    print("pandas is not installed: the plain rows are used below")
    print({k: rows[0][k] for k in list(rows[0])[:12]} if rows else "no rows")

# %% [markdown]
# ## Tables 2 and 3: per start, DFS beside SF (seeds averaged)
#
# The paper's layout: one column pair per starting position. Times are the decision time
# per step (mapping, SLAM, frontiers, tree, target, path), here in milliseconds.

# %%
display(Markdown(summary_markdown(rows, title="Reproduction of Tables 2 and 3")))

# %% [markdown]
# The paper's Table 2 (environment 1, 14 starts) for comparison: its means over the starts.
# Its decision times are seconds on a 2016 PC, so compare their shape (DFS flat and
# bounded, SF larger and growing), not their values.

# %%
PAPER_TABLE2 = {
    # per start 1..14: (measurements, travel cells, nodes, min s, max s, avg s)
    "dfs": [
        (25, 913, 28, 1.92, 3.68, 2.51),
        (25, 1134, 28, 1.93, 4.13, 2.71),
        (25, 1225, 28, 1.91, 4.01, 2.73),
        (25, 1236, 27, 1.95, 4.18, 2.72),
        (25, 1226, 28, 1.96, 3.79, 2.64),
        (26, 1067, 29, 1.88, 3.32, 2.59),
        (26, 1093, 29, 1.91, 3.30, 2.59),
        (25, 1134, 28, 1.72, 4.66, 2.52),
        (25, 1067, 27, 1.72, 4.40, 2.50),
        (25, 1038, 27, 1.74, 4.15, 2.51),
        (25, 1010, 27, 1.94, 3.84, 2.56),
        (25, 1069, 27, 1.76, 3.78, 2.51),
        (25, 1165, 29, 1.91, 4.35, 2.61),
        (24, 1258, 27, 1.99, 4.14, 2.68),
    ],
    "sf": [
        (25, 801, None, 2.61, 11.14, 5.38),
        (25, 828, None, 2.63, 11.18, 5.44),
        (25, 852, None, 2.73, 10.91, 5.36),
        (24, 854, None, 2.94, 10.95, 5.44),
        (25, 916, None, 3.00, 21.20, 9.49),
        (25, 1032, None, 3.00, 14.85, 8.00),
        (26, 1011, None, 2.90, 13.99, 6.99),
        (25, 833, None, 2.99, 20.79, 10.48),
        (26, 945, None, 3.03, 16.02, 8.13),
        (24, 1078, None, 2.75, 24.68, 11.50),
        (24, 824, None, 2.58, 13.96, 6.52),
        (26, 999, None, 2.77, 12.84, 6.98),
        (25, 1027, None, 3.14, 15.01, 7.43),
        (24, 765, None, 2.77, 9.70, 5.69),
    ],
}
KEYS = ["n_measurements", "travel_distance_cells", "n_nodes"]
KEYS += ["decision_time_s.min", "decision_time_s.max", "decision_time_s.mean"]
LABELS = ["# of measurements", "travel (cells)", "# of nodes", "min time", "max time"]
LABELS += ["avg time"]


def mean(values):
    vals = [float(v) for v in values if isinstance(v, int | float)]
    return sum(vals) / len(vals) if vals else float("nan")


if "corridor" in worlds:
    lines = [
        "| mean over starts | paper DFS | ours DFS | paper SF | ours SF |",
        "|---|---:|---:|---:|---:|",
    ]
    for i, (key, label) in enumerate(zip(KEYS, LABELS, strict=True)):
        cells = [label]
        for p in ("dfs", "sf"):
            paper = mean([t[i] for t in PAPER_TABLE2[p]])
            ours = mean(
                [r.get(key) for r in done if r["world"] == "corridor" and r["planner"] == p]
            )
            unit = " s" if "time" in key else ""
            cells += [f"{v:.4g}{unit}" if v == v else "–" for v in (paper, ours)]
        lines.append("| " + " | ".join(cells) + " |")
    display(Markdown("\n".join(lines)))

# %% [markdown]
# ## Figs. 11 and 12: decision time per step
#
# Each thin line is one run (one start, one seed), read from its `steps.csv`; the thick
# line is the median over the runs at each step. The paper's claim: DFS stays about
# constant, SF grows as its single global map grows.

# %%
try:
    import matplotlib.pyplot as plt
except ImportError:
    plt = None
    print("matplotlib is not installed: figures are skipped, numbers are printed instead")

steps = {r["folder"]: load_steps(SWEEP / r["folder"]) for r in done}
COLORS = {"dfs": "black", "sf": "tab:red"}


def median(values):
    vals = sorted(values)
    n = len(vals)
    return 0.5 * (vals[(n - 1) // 2] + vals[n // 2]) if n else float("nan")


def per_step(world, planner, key):
    runs = [steps[r["folder"]] for r in done if r["world"] == world and r["planner"] == planner]
    longest = max((len(s) for s in runs), default=0)
    med = [median([s[i][key] for s in runs if i < len(s)]) for i in range(longest)]
    return runs, med


for world in worlds:
    if plt is not None:
        fig, ax = plt.subplots(figsize=(8, 3.5))
    for planner in planners:
        runs, med = per_step(world, planner, "decision_time_s")
        if plt is not None:
            for s in runs:
                ax.plot(
                    [1e3 * x["decision_time_s"] for x in s],
                    color=COLORS.get(planner),
                    alpha=0.15,
                    lw=0.8,
                )
            ax.plot(
                [1e3 * m for m in med],
                color=COLORS.get(planner),
                lw=2,
                label=f"{planner.upper()} (median)",
            )
        else:
            q = max(1, len(med) // 4)
            print(
                f"{world} {planner}: median decision time {1e3 * median(med[:q]):.1f} ms "
                f"in the first quarter of steps, {1e3 * median(med[-q:]):.1f} ms in the last"
            )
    if plt is not None:
        ax.set(
            title=f"{world}: decision time per step",
            xlabel="decision step",
            ylabel="decision time (ms)",
        )
        ax.legend()
        plt.show()

# %% [markdown]
# ## Coverage against travel distance
#
# Coverage is the known fraction of the free cells reachable from the start (from what the
# sensor saw); the faster a curve rises, the less the robot drives for the same map.

# %%
for world in worlds:
    if plt is None:
        break
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for planner in planners:
        for i, r in enumerate(x for x in done if x["world"] == world and x["planner"] == planner):
            s = steps[r["folder"]]
            ax.plot(
                [x["travel_m"] for x in s],
                [x["coverage"] for x in s],
                color=COLORS.get(planner),
                alpha=0.4,
                lw=1,
                label=planner.upper() if i == 0 else None,
            )
    ax.set(
        title=f"{world}: coverage vs travel",
        xlabel="travel distance (m)",
        ylabel="coverage",
        ylim=(0, 1.02),
    )
    ax.legend()
    plt.show()

# %% [markdown]
# ## Trajectory error and map accuracy, DFS vs SF
#
# One point per (world, start, seed): DFS's value against SF's on the same start; points
# below the diagonal are better for DFS. ATE is the RMSE of the estimated node poses
# against the true ones (m); map accuracy is the fraction of known cells whose state
# matches the ground truth.

# %%
pairs = {}
for r in done:
    pairs.setdefault((r["world"], r["start"], r["seed"]), {})[r["planner"]] = r
both = [v for v in pairs.values() if "dfs" in v and "sf" in v]
for key in ("ate_rmse_m", "map_accuracy"):
    for p in ("dfs", "sf"):
        print(
            f"{key:14s} {p.upper()}: mean {mean([v[p][key] for v in both]):.3f} "
            f"over {len(both)} paired runs"
        )
if plt is not None and both:
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, key, label in zip(
        axes, ("ate_rmse_m", "map_accuracy"), ("ATE RMSE (m)", "map accuracy"), strict=True
    ):
        # A metric may be undefined (None: e.g. map accuracy of an empty map): no point.
        defined = [v for v in both if v["sf"][key] is not None and v["dfs"][key] is not None]
        for world in worlds:
            pts = [(v["sf"][key], v["dfs"][key]) for v in defined if v["dfs"]["world"] == world]
            ax.scatter([a for a, _ in pts], [b for _, b in pts], label=world, s=18)
        lo = min((min(v["sf"][key], v["dfs"][key]) for v in defined), default=0.0)
        hi = max((max(v["sf"][key], v["dfs"][key]) for v in defined), default=1.0)
        ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8)
        ax.set(xlabel=f"SF {label}", ylabel=f"DFS {label}")
        ax.legend()
    plt.tight_layout()
    plt.show()

# %% [markdown]
# ## One run replayed in Rerun
#
# A recording saved by `explore-slam run --save FILE.rrd`, shown inline (the viewer is
# embedded in the notebook, so it works offline). Skipped when the file or
# `rerun-notebook` is missing.

# %%
RRD = (
    ROOT / Path(os.environ.get("EXPLORE_SLAM_RRD", str(SWEEP / "run.rrd"))).expanduser()
).resolve()
if not RRD.is_file():
    print(f"no recording at {RRD}: make one with `explore-slam run ... --save {RRD}`")
elif importlib.util.find_spec("rerun_notebook") is None:
    print("rerun-notebook is not installed: pip install 'explore-slam[notebook]'")
else:
    # Set before rerun_notebook is imported: the viewer's assets are embedded in the output.
    os.environ["RERUN_NOTEBOOK_ASSET"] = "inline"
    import rerun as rr

    replay = rr.RecordingStream("explore_slam_replay")
    rr.notebook_show(recording=replay, width=1000, height=600)
    replay.log_file_from_path(RRD)
    print(f"replaying {RRD}")
