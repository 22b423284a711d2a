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
# # Sweep analysis: the paper's Tables 2-3 and Figs. 8-12
#
# Loads a sweep made by `explore-slam sweep` through the package and shows the paper's
# results (Ryu & Chung, sec. 5) with the same functions `explore-slam report` writes
# `report.md` with (`explore_slam.report`): a verdict per claim of the paper, the
# per-start tables of measurements, travel distance, nodes and decision times (Tables 2
# and 3) with the paper's own Table 2 beside ours, decision time per step (Figs. 11 and
# 12), the final map with its nodes and tree (Figs. 8-10), coverage against travel
# distance, trajectory error and map accuracy; then the runs as data frames and one run
# replayed in Rerun.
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

from IPython.display import Image, Markdown, display

from explore_slam import report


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
data = report.load_sweep(SWEEP)
rows, done = data.rows, data.done
failed = [r for r in rows if r["status"] == "error"]
print(f"{SWEEP}: {len(done)} finished runs, {len(failed)} failed; worlds {data.worlds}")
for r in failed:
    print(f"  failed {r['folder']}: {r['error']}")

# %% [markdown]
# ## What the numbers say about the paper's claims
#
# Each verdict is computed from the runs (DFS against SF, per world): the ratio or share
# it names, the paper's own where it gives one, and whether the claim holds here.

# %%
display(Markdown(report.verdicts_markdown(data)))

# %% [markdown]
# ## Tables 2 and 3: per start, DFS beside SF (mean ± std over seeds)
#
# The paper's layout: one column pair per starting position. Times are the decision time
# per step (mapping, SLAM, frontiers, tree, target, path), here in milliseconds. On
# `corridor` (the paper's environment 1) a row *paper* under each of ours holds the
# paper's Table 2 value for that start, then a table of means over the same starts. Its
# decision times are seconds on the authors' machine, so compare their shape (DFS flat
# and bounded, SF larger and growing), not their values.

# %%
display(Markdown(report.tables_markdown(data)))
PAPER_COMPARED = bool(report.paper_means_markdown(data))
print(f"paper comparison: {'shown' if PAPER_COMPARED else 'no corridor runs in this sweep'}")

# %%
display(Markdown(report.totals_markdown(data)))

# %% [markdown]
# ## Figures
#
# The same figures as the report's PNG files, drawn by the same functions. Without
# matplotlib (`pip install -e ".[notebook]"`) they are skipped.

# %%
FIGURES_DRAWN: list[str] = []


def show(stem, fig):
    """Display a report figure as PNG and record that it was drawn."""
    display(Image(data=report.figure_png(fig)))
    FIGURES_DRAWN.append(stem)


HAVE_MPL = report.has_matplotlib()
if not HAVE_MPL:
    print("matplotlib is not installed: figures are skipped")

# %% [markdown]
# ### Figs. 11 and 12: decision time per step
#
# Per planner the median over runs at each decision step and the interquartile band;
# where the runs' `steps.csv` carry the three parts of the decision time (`slam`, `map`,
# `planning`) a second panel draws their medians. The paper's claim: DFS stays about
# constant, SF grows as its single global map grows.

# %%
if HAVE_MPL:
    show("decision_time", report.figure_decision_time(data))
for world in data.worlds:
    for planner in data.planners:
        ratios = [report.quarter_ratio(data.decision_times(r)) for r in data.runs(world, planner)]
        ratios = [q for q in ratios if q is not None]
        if ratios:
            print(
                f"{world} {planner}: last-quarter / first-quarter median decision time, "
                f"median over runs {sorted(ratios)[len(ratios) // 2]:.2f}"
            )

# %% [markdown]
# ### Figs. 8-10: the final map, its nodes and tree
#
# One run per world (DFS's first start and seed): the final estimated map, the nodes at
# their estimated poses (numbered), the tree edges from parent to child, and the true path
# through the arrivals.

# %%
if HAVE_MPL:
    for world in data.worlds:
        show(f"map_{world}", report.figure_map(data, world))

# %% [markdown]
# ### Coverage against travel distance
#
# Coverage is the known fraction of the free cells reachable from the start (from what the
# sensor saw); the faster a curve rises, the less the robot drives for the same map.

# %%
if HAVE_MPL:
    show("coverage", report.figure_coverage(data))

# %% [markdown]
# ### Trajectory error and map accuracy per planner
#
# ATE is the RMSE of the estimated node poses against the true ones (m); map accuracy is
# the fraction of known cells whose state matches the ground truth.

# %%
if HAVE_MPL:
    show("accuracy", report.figure_accuracy(data))
print(f"figures drawn: {FIGURES_DRAWN}")

# %% [markdown]
# ## The runs as data frames
#
# One row per run (`results.csv`'s), and one run's decision steps (`steps.csv`), to slice
# further by hand.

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
    first = report.map_run(data, data.worlds[0])
    steps_df = pd.DataFrame(data.steps(first))
    print(f"{first['folder']}: {len(steps_df)} decision steps")
    display(steps_df.head(10))
else:
    print("pandas is not installed: the plain rows are used instead")
    print({k: rows[0][k] for k in list(rows[0])[:12]} if rows else "no rows")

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
