"""Configuration: one pydantic model per part, YAML in and out.

Every field states its unit. Unknown keys are rejected with the closest valid
key named, so a typo never silently falls back to a default. Each component
receives only its own section (``Lidar(config.sensor)``, ``PoseGraph(config.slam)``).
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from explore_slam.errors import ConfigError

#: The planners, by name, with what each one is (``run --planner``, ``sweep --planners``).
PLANNERS: dict[str, str] = {
    "dfs": "the paper's local-map frontier tree, searched depth first",
    "sf": "the paper's baseline: one global map, shortest path to the nearest frontier",
    "bfs": "the authors' later frontier graph, searched breadth first, children in tour order",
    "cost": "ROS explore_lite's frontier choice on one global map: size against path length",
}
#: Planners that grow the tree of frontier nodes (their tables show nodes, and a return to a
#: node already measured is not a new measurement).
TREE_PLANNERS: frozenset[str] = frozenset({"dfs", "bfs"})


def check_planner(name: str) -> str:
    """``name`` if it is a planner, else a one-line :class:`ConfigError` naming the choices."""
    if name not in PLANNERS:
        raise ConfigError(f"unknown planner '{name}': choose {', '.join(PLANNERS)}")
    return name


#: Odometry sigma per metre the pose graph uses under ``noise: off`` (its floors still apply).
EXACT_ODOMETRY_SIGMA = 1e-4


def cells_for(length_m: float, resolution: float) -> int:
    """Cells of ``resolution`` metres that a length of ``length_m`` spans: at least one,
    rounded up (a length of whole cells is that many, not one more by rounding)."""
    return max(1, math.ceil(length_m / resolution - 1e-9))


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class SensorConfig(_Section):
    """The simulated 360-degree laser scanner."""

    n_beams: int = Field(360, ge=8, le=7200)
    """Number of beams, evenly spaced over 360 degrees (beam 0 points backwards, at -pi)."""
    max_range_m: float = Field(6.0, gt=0.0, le=100.0)
    """Maximum range in metres; a beam with no obstacle within it reports no hit."""
    range_sigma_m: float = Field(0.01, ge=0.0, le=1.0)
    """Standard deviation of the Gaussian range noise in metres (0 under ``noise: off``)."""


class MotionConfig(_Section):
    """The circular robot and its odometry motion model (Thrun et al., sec. 5.4)."""

    robot_radius_m: float = Field(0.2, gt=0.0, le=5.0)
    """Radius of the robot's circular footprint in metres."""
    step_m: float = Field(0.25, gt=0.0, le=10.0)
    """Longest translation of one odometry reading in metres; longer moves are split."""
    alpha1: float = Field(0.00005, ge=0.0, le=1.0)
    """Rotation noise from rotation, rad^2 of variance per rad^2 turned."""
    alpha2: float = Field(0.00005, ge=0.0, le=1.0)
    """Rotation noise from translation, rad^2 of variance per m^2 driven."""
    alpha3: float = Field(0.001, ge=0.0, le=1.0)
    """Translation noise from translation, m^2 of variance per m^2 driven."""
    alpha4: float = Field(0.00005, ge=0.0, le=1.0)
    """Translation noise from rotation, m^2 of variance per rad^2 turned."""
    linear_speed_mps: float = Field(0.5, gt=0.0)
    """Driving speed in m/s, for the simulated-time timeline only."""
    angular_speed_radps: float = Field(1.0, gt=0.0)
    """Turning speed in rad/s, for the simulated-time timeline only."""


class GridConfig(_Section):
    """Log-odds occupancy grids (local maps and the SF global map)."""

    resolution_m: float | None = Field(None, gt=0.0)
    """Cell size of the estimated maps in metres; ``null`` uses the world's resolution."""
    l_occ: float = Field(0.85, gt=0.0)
    """Log-odds added to a cell where a beam ends on an obstacle."""
    l_free: float = Field(-0.4, lt=0.0)
    """Log-odds added to a cell a beam passes through."""
    l_min: float = Field(-4.0, lt=0.0)
    """Lower clamp of the log-odds."""
    l_max: float = Field(4.0, gt=0.0)
    """Upper clamp of the log-odds."""
    known_threshold: float = Field(0.2, gt=0.0)
    """A cell is free below ``-known_threshold``, occupied above ``+known_threshold`` (log-odds)."""
    hit_extension_m: float = Field(0.05, ge=0.0)
    """A hit marks occupied the cell this far past the measured range, metres (cells up to the
    range are freed): a return from a surface on a cell boundary then marks the obstacle cell."""
    beam_fill_m: float = Field(0.15, ge=0.0)
    """Between two adjacent beams, the cells neither beam passed through are freed too, up to
    the nearer return and as far as the beams lie at most this far apart, metres (0 maps
    the beams alone). A fine grid otherwise keeps unknown specks between the beams of one
    scan (with 360 beams, beyond 2.9 m on a 5 cm grid), which count against coverage and
    which frontier detection must tell from true boundaries; a thing between two beams
    this close would be narrower than this."""


class FrontierConfig(_Section):
    """Frontier detection and segmentation (paper sec. 3.1)."""

    canny_low: int = Field(50, ge=0, le=255)
    """Lower hysteresis threshold of the Canny edge detector (image 0..255)."""
    canny_high: int = Field(150, ge=0, le=255)
    """Upper hysteresis threshold of the Canny edge detector (image 0..255)."""
    entropy_window: int = Field(5, ge=1, le=51)
    """Side of the square window W of Eq. 2, in cells (odd)."""
    entropy_tolerance: float = Field(6.0, ge=0.0)
    """Minimum window entropy sum H of Eq. 2, in bits, for an edge cell to be a frontier."""
    bin_deg: float = Field(10.0, gt=0.0, le=90.0)
    """Width of one bin of the polar histogram, in degrees (the paper gives none; 10 bridges
    the narrow shadows of posts and door jambs, which 5 splits into extra segments)."""
    max_segment_deg: float = Field(120.0, gt=0.0, le=360.0)
    """Segments wider than this are split into ceil(dtheta / max) parts (Fig. 4), degrees."""
    min_segment_cells: int | None = Field(None, ge=1)
    """If set, a segment of at least this many frontier cells is kept whatever its cells span
    (and one of fewer only if they span ``min_segment_m``). Unset (default), the length alone
    decides, so the rule is the same in metres on a grid of any resolution."""
    min_segment_m: float = Field(0.3, gt=0.0)
    """Segments whose cells span less are dropped (and counted), metres (:func:`cells_for`:
    3 cells at 0.1 m, 6 at 0.05 m, 2 at 0.2 m): specks of frontier are noise, and a frontier
    cell has no wall among its neighbours, so a passage ``k`` cells wide shows ``k - 2`` of
    them across it (a door on a coarse grid shows few)."""
    cross_check: Literal["paper", "neighbours"] = "neighbours"
    """Maps merged for the cross-check of Fig. 3: ``paper`` = current, parent and previous;
    ``neighbours`` adds the maps of visited nodes within two sensor ranges (see local_tree.py)."""
    unknown_opening_m: float = Field(0.3, ge=0.0)
    """Width of the square morphological opening applied to the unknown mask before the
    free/unknown boundary test (not in the paper), metres, rounded down to an odd number of
    cells (:meth:`opening_cells`: 3 at 0.1 m, 5 at 0.05 m): unknown specks and slits
    narrower than this border no frontier, such as the gaps one scan leaves between beams at
    long range, or between its returns along a wall it sees at a slant. The robot passes
    no slit this narrow."""
    unknown_opening_cells: int = Field(3, ge=1, le=15)
    """The opening is never narrower than this many cells (odd; on a coarse grid, where
    ``unknown_opening_m`` rounds to fewer). With ``unknown_opening_m: 0``, 1 disables it."""

    def min_cells(self, resolution: float) -> int:
        """Fewest frontier cells of a kept segment on a grid of ``resolution`` metres."""
        return _fewest(self.min_segment_cells, self.min_segment_m, resolution)

    def opening_cells(self, resolution: float) -> int:
        """Side in cells of the unknown mask's opening on a grid of ``resolution`` metres: the
        odd number of cells that ``unknown_opening_m`` holds, and at least
        ``unknown_opening_cells``."""
        n = math.floor(self.unknown_opening_m / resolution + 1e-9)
        return max(self.unknown_opening_cells, n if n % 2 else n - 1, 1)


def _fewest(cells: int | None, length_m: float, resolution: float) -> int:
    """The fewest cells of a frontier kept: those spanning ``length_m`` on a grid of
    ``resolution`` metres, or ``cells`` if that is fewer (None: the length alone)."""
    n = cells_for(length_m, resolution)
    return n if cells is None else min(cells, n)


class NavigationConfig(_Section):
    """Shortest collision-free paths on the estimated maps."""

    clearance_margin_m: float = Field(0.1, ge=0.0)
    """Extra clearance beyond the robot radius to occupied cells, metres."""
    unknown_clearance_m: float = Field(0.0, ge=0.0)
    """Clearance to unknown cells, metres (0 lets the robot drive up to the known boundary)."""
    goal_tolerance_m: float = Field(1.0, ge=0.0)
    """A goal is reached at the nearest traversable cell within this distance, metres."""
    fallback_goal_tolerance_m: float = Field(2.0, ge=0.0)
    """If no traversable cell lies within ``goal_tolerance_m``: the nearest within this, metres."""


class SlamConfig(_Section):
    """The GTSAM pose graph and loop closing."""

    mode: Literal["full", "odometry"] = "full"
    """``full``: every planner runs the shared front end (laser odometry along each leg, scan
    matching, the pose graph) and maps at the corrected poses; ``odometry``: no scan matching
    at all, maps at the wheel-odometry poses (dead reckoning), for every planner."""
    enabled: bool = True
    """``false`` is the same as ``mode: odometry`` (kept for older configs)."""
    optimizer: Literal["isam2", "batch"] = "isam2"
    """Incremental ISAM2 or batch Levenberg-Marquardt."""
    prior_sigma_xy_m: float = Field(0.001, gt=0.0)
    """Prior on the start pose: standard deviation in x and y, metres."""
    prior_sigma_theta_rad: float = Field(0.001, gt=0.0)
    """Prior on the start pose: standard deviation of the heading, radians."""
    odom_sigma_xy_per_m: float = Field(0.005, gt=0.0)
    """Wheel-odometry factor: x/y standard deviation per metre driven that the motion model
    (``motion`` alphas, propagated along the leg) does not account for (floored, below)."""
    odom_sigma_theta_per_m: float = Field(0.001, gt=0.0)
    """Wheel-odometry factor: heading standard deviation per metre driven beyond the motion
    model's, radians (floored, below)."""
    odom_sigma_xy_floor_m: float = Field(0.01, gt=0.0)
    """Odometry factor: smallest x/y standard deviation, metres (a turn in place still has one)."""
    odom_sigma_theta_floor_rad: float = Field(0.01, gt=0.0)
    """Odometry factor: smallest heading standard deviation, radians."""
    loop_sigma_xy_m: float = Field(0.05, gt=0.0)
    """Loop factor: x/y standard deviation floor of a scan match, metres."""
    loop_sigma_theta_rad: float = Field(0.02, gt=0.0)
    """Loop factor: heading standard deviation floor of a scan match, radians."""
    huber_k: float = Field(1.345, gt=0.0)
    """Huber threshold of the robust loop noise model, in standard deviations."""
    match_min_overlap: float = Field(0.3, ge=0.0, le=1.0)
    """A scan match needs at least this fraction of its endpoints on cells the map knows."""
    match_min_score: float = Field(0.8, ge=0.0, le=1.0)
    """A scan match scoring below this where it overlaps the map (mean likelihood-field value of
    the endpoints on known cells) adds no factor."""
    match_window_sigmas: float = Field(3.0, gt=0.0)
    """Half-width of the correlative search window in standard deviations of the pose prior."""
    match_window_min_m: float = Field(0.3, gt=0.0)
    """Smallest half-width of the translational search window, metres."""
    match_window_max_m: float = Field(2.0, gt=0.0)
    """Largest half-width of the translational search window, metres."""
    match_ambiguity_ratio: float = Field(0.9, gt=0.0, le=1.0)
    """A scan match is ambiguous (no factor) when a distinct pose (endpoints >= 3 field sigmas
    away on average) scores at least this fraction of the best score (dimensionless)."""
    match_gate_chi2: float = Field(11.34, gt=0.0)
    """A scan match whose offset from the graph's predicted relative pose has a squared
    Mahalanobis distance above this (under the prediction's plus the match's covariance, 3
    degrees of freedom; 11.34 is the 99% chi-square quantile) adds no factor (dimensionless)."""
    register_legs: Literal["away", "all", "none"] = "away"
    """Which new nodes' scans are matched against their parent's map, a second measurement of
    Edge+. ``away`` (default): those reached by a leg that did not set off from the parent
    (after a climb, a direct return, a move to a node elsewhere in the tree), or that has no
    laser odometry; a leg from the parent with scans along it joins the two already, as
    consecutive arrivals are joined for every planner, and the parent is not registered
    with the arrival again. ``all``: every new node. ``none``: none (the parent may still be
    among the nearby nodes registered by ICP). ``true`` and ``false`` read as ``all`` and
    ``none``."""
    chance_loops: bool = True
    """Look for loop closures by chance at nodes the estimate says the robot is near."""
    chance_gate_m: float = Field(3.0, gt=0.0)
    """Gate for chance revisits: estimated distance to a visited node's pose, metres."""
    icp: bool = True
    """Refine every scan match, and register each arrival with its nearby nodes, by
    point-to-line ICP between the raw scans (``slam/icp.py``)."""
    icp_first: bool = True
    """A scan match whose prior is narrower than ICP's basin is made by ICP alone, from the
    pose graph's prediction: when ``match_window_sigmas`` standard deviations of the
    prediction move no endpoint of the scan (at its median range) by more than
    ``icp_max_distance_m``. The correlative search is for the priors wider than that (with
    ``icp``; false: every match is a correlative search, then ICP)."""
    neighbour_matches: int = Field(3, ge=0)
    """At each arrival, register the scan by ICP with up to this many of the nearest visited
    nodes (besides those already matched) within ``neighbour_range_m``; 0 turns it off."""
    neighbour_range_m: float = Field(4.0, gt=0.0)
    """Largest estimated distance to a node registered with an arrival by ICP, metres."""
    icp_max_distance_m: float = Field(0.3, gt=0.0)
    """ICP's pairing distance in its first iteration (the guess's expected error), metres."""
    icp_min_inliers: float = Field(0.2, ge=0.0, le=1.0)
    """An ICP registration needs at least this fraction of the scan's points paired."""
    icp_max_rmse_m: float = Field(0.03, gt=0.0)
    """An ICP registration whose RMS point-to-line distance exceeds this adds no factor, metres."""
    icp_cov_scale: float = Field(4.0, ge=1.0)
    """ICP's covariance (from its normal equations) is multiplied by this: the normal
    equations ignore the correlation of neighbouring points' errors (dimensionless)."""
    trail_gate_inflation: float = Field(9.0, ge=1.0)
    """In the chi-square gate of a laser-odometry step against its wheel odometry, the wheel
    odometry's covariance is multiplied by this (dimensionless): the gate is to catch ICP
    sliding along a corridor, not to trust a turn's rare large wheel error over a good ICP."""
    icp_sigma_xy_m: float = Field(0.01, gt=0.0)
    """Floor of an ICP factor's x/y standard deviation, metres."""
    icp_sigma_theta_rad: float = Field(0.002, gt=0.0)
    """Floor of an ICP factor's heading standard deviation, radians."""
    corrupt_loop_fraction: float = Field(0.0, ge=0.0, le=1.0)
    """Testing: fraction of the scan matches reaching the chi-square gate (every planner's)
    replaced on purpose by wrong ones of realistic kinds, drawn from the run's seed: an alias
    along the walls, a small heading error, a thin wall's far face (``slam/faults.py``;
    dimensionless)."""

    @field_validator("register_legs", mode="before")
    @classmethod
    def _legs_from_bool(cls, value: object) -> object:
        if isinstance(value, bool):
            return "all" if value else "none"
        return value

    @property
    def matching(self) -> bool:
        """Whether scans are matched at all (``mode: full`` and ``enabled``)."""
        return self.enabled and self.mode == "full"


#: The step and travel budgets of a run whose ``explorer.max_steps`` / ``max_travel_m`` are
#: left unset: these floors, or what the free space reachable from the start asks for per
#: square metre where that is more (:meth:`ExplorerConfig.budgets`). Over the HouseExpo
#: plans and procedural worlds of 10 to 5,800 m^2, every planner's complete runs took at most
#: 0.84 steps and 1.9 m of travel per m^2, the most on the smallest worlds, which the floors
#: cover. With the floors alone, ``cost`` (explore_lite's choice, which drives about twice as
#: far as ``sf``) ran out of its 5,000 m on worlds of 100 x 60 m.
MIN_STEPS, STEPS_PER_M2 = 2000, 2.0
MIN_TRAVEL_M, TRAVEL_M_PER_M2 = 5000.0, 5.0


class ExplorerConfig(_Section):
    """The decision loop and its safety limits."""

    max_steps: int | None = Field(None, ge=1)
    """Step budget: the run ends ``budget_exhausted`` after this many decision steps. Unset
    (default): ``STEPS_PER_M2`` (2) per square metre of the free space reachable from the
    start, and no fewer than ``MIN_STEPS`` (2000); the run's ``config.yaml`` records the
    number."""
    max_travel_m: float | None = Field(None, gt=0.0)
    """Travel budget in metres; the run ends ``budget_exhausted`` past it. Unset (default):
    ``TRAVEL_M_PER_M2`` (5 m) per square metre of the free space reachable from the start,
    and no less than ``MIN_TRAVEL_M`` (5000 m); the run's ``config.yaml`` records it."""
    stuck_after: int = Field(8, ge=1)
    """The run ends ``stuck`` after this many consecutive steps with no progress."""
    trail_scan_m: float = Field(1.0, ge=0.0)
    """Distance between the scans taken along a leg for a strategy's SLAM front end (dfs:
    laser odometry between arrivals), metres; 0 takes none. They are not measurements of
    the paper's Table 2 (those are the scans at arrivals)."""
    window_m: float = Field(16.0, gt=0.0)
    """Side of the square window around the robot in which maps are merged and searched, metres."""
    max_wall_s: float = Field(1800.0, gt=0.0)
    """Wall-time budget of a run, seconds; the run ends ``budget_exhausted`` past it (a guard
    against a decision that does not end, beside the step budget)."""
    stop_distance_m: float = Field(0.01, ge=0.0)
    """A leg stops short when the stretch ahead would bring the robot's disc within this of a
    return of the latest scan along it (the local planner's guard), metres; widened by
    ``stop_sigmas``."""
    stop_sigmas: float = Field(3.0, ge=0.0)
    """The guard is widened by this many standard deviations of the odometry's position
    error over the stretch ahead (the ``motion`` model's noise: the robot drives a stretch
    blind, and may go that much further than commanded); 0 widens it by nothing."""
    slide_m: float = Field(0.1, ge=0.0)
    """A leg whose first stretch the guard refuses where the leg before it was refused too
    (the robot has not moved since) is tried with that stretch's end moved sideways, in steps
    of a fifth of this, up to this on either side, metres (a map a cell off plans a door's
    crossing a few centimetres too near a jamb that the scan shows, and deciding again plans
    it the same), else cut back by fifths to no less than this (a door with a few
    centimetres to spare, set out for at a slant), else, standing nearer a wall than the
    guard keeps it, replaced by a step of this straight away from the wall; 0 stops the leg
    at once."""
    rescan_radius_m: float = Field(0.5, ge=0.0)
    """The completion check never sends the robot to see a frontier from within this of a
    place it already scanned from or set out for, metres (it saw what it could there)."""
    returns: Literal["direct", "branch", "hops"] = "direct"
    """How a tree planner drives back up its tree. ``hops``: node by node, each ancestor a
    stop, as the paper draws it. ``direct`` (default): the search order is the same, but the
    robot drives the shortest known path to the next node that order gives (an ancestor's
    unvisited child), passing the ancestors between by; children an ancestor would retire on
    arrival are retired before. Such a path is planned in a window of up to ``2 x window_m``
    around the robot; beyond that, the robot drives to the farthest ancestor in reach.
    ``branch``: directly to the ancestor where the search branches next, a stop there (its
    induced loop closure, Algorithm 1's merge), then down."""

    def budgets(self, free_area_m2: float) -> tuple[int, float]:
        """``(max_steps, max_travel_m)`` of a run on a world whose free space reachable from
        the start is ``free_area_m2`` square metres: those set, else scaled to the area, no
        less than the floors (0 m^2: the floors)."""
        area = max(0.0, float(free_area_m2))
        steps = self.max_steps
        if steps is None:
            steps = max(MIN_STEPS, math.ceil(STEPS_PER_M2 * area))
        travel = self.max_travel_m
        if travel is None:
            travel = max(MIN_TRAVEL_M, TRAVEL_M_PER_M2 * area)
        return steps, travel

    def with_budgets(self, free_area_m2: float) -> ExplorerConfig:
        """This section with the budgets left unset filled in (:meth:`budgets`)."""
        steps, travel = self.budgets(free_area_m2)
        return self.model_copy(update={"max_steps": steps, "max_travel_m": travel})


class ShortestFrontierConfig(_Section):
    """The paper's baseline: one global map, shortest path to the nearest frontier."""

    group_radius_m: float = Field(1.0, gt=0.0)
    """Touching frontier cells within this distance of a group's seed cell form one group with
    one representative (the group spans at most twice this), metres."""
    rescan_radius_m: float = Field(0.5, ge=0.0)
    """A goal cell closer than this to a place the robot scanned from or set out for is not
    chosen again, metres (0 allows rescans; the run then relies on the step budget)."""
    avoid_unknown: bool = True
    """Plan first on cells where the robot's disc stays off unknown cells (robot radius plus
    half a cell diagonal, metres), and on the plain traversable mask only if no frontier is
    reachable that way."""


class FrontierGraphConfig(_Section):
    """The ``bfs`` planner: the frontier graph of ``dfs``'s nodes and local maps, searched
    breadth first from where the robot is, a family's members in the order of the shortest
    tour through them."""

    order: Literal["nearest", "levels"] = "nearest"
    """Which family (the unvisited children of one node) is visited next. ``nearest``
    (default): the graph is searched outward from the robot, and the family of the nearest
    unvisited node comes next, its members in tour order; at every arrival the search starts
    again from the new node, so a family nearer than what is left of the last one comes
    first. ``levels``: generation by generation from the root, as a textbook breadth-first
    search: a family is finished before any other is begun, and a node's children only once
    its own family is done (the robot shuttles between siblings far apart)."""
    goal: Literal["nearest", "representative"] = "nearest"
    """Where the robot goes to see a member's frontier segment. ``nearest`` (default): the
    segment's cell nearest to the robot when it sets out (the frontier begins there; the
    scan from there sees along it). ``representative``: the segment's representative point,
    as ``dfs``'s nodes (the middle of a long segment, farther to drive to)."""


class CostConfig(_Section):
    """The ``cost`` planner (ROS explore_lite's frontier choice on the global map of ``sf``):
    a frontier's cost is ``potential_scale * path length - gain_scale * size``, lowest first."""

    potential_scale: float = Field(1e-3, ge=0.0)
    """Weight of the path length from the robot to a frontier's goal, per metre (explore_lite's
    ``potential_scale``)."""
    gain_scale: float = Field(1.0, ge=0.0)
    """Weight of a frontier's size, per frontier cell (explore_lite's ``gain_scale``)."""
    min_frontier_cells: int | None = Field(None, ge=1)
    """If set, a frontier (8-connected group of frontier cells) of at least this many cells is
    a candidate whatever its cells span (explore_lite's ``min_frontier_size`` counts cells).
    Unset (default), ``min_frontier_m`` alone decides, on a grid of any resolution, as for
    the completion check's groups (``frontier.min_segment_m``)."""
    min_frontier_m: float = Field(0.3, gt=0.0)
    """Frontiers whose cells span less are not candidates, metres (:func:`cells_for`: 3 cells
    at 0.1 m, 2 at 0.2 m, so that a door on a coarse grid is one)."""

    blacklist_radius_m: float = Field(0.5, ge=0.0)
    """A frontier whose representative cell lies within this of a blacklisted goal's frontier
    is not a candidate again, and one chosen within this of the last goal's frontier is the
    same goal tried again, metres (explore_lite blacklists a goal the robot failed to reach
    and skips the frontiers near it)."""
    min_progress_m: float = Field(0.1, gt=0.0)
    """After a leg stopped short, choosing the same frontier again must bring the robot at
    least this much nearer to it (path to the goal plus the goal's distance to the
    representative) than ever on that goal, metres, or the goal is blacklisted
    (explore_lite's no-progress rule); a leg stopped before driving this much is not judged."""

    def min_cells(self, resolution: float) -> int:
        """Fewest frontier cells of a candidate on a grid of ``resolution`` metres."""
        return _fewest(self.min_frontier_cells, self.min_frontier_m, resolution)


class RunConfig(_Section):
    """One exploration run: which world, start, planner and seed, and every part's settings."""

    world: str = "corridor"
    """A shipped world's name or a path to a map_server YAML."""
    start: int | None = Field(1, ge=1)
    """Index of the start pose among the world's ``starts``, counting from 1."""
    start_pose: tuple[float, float, float] | None = None
    """Explicit start pose ``[x, y, theta]`` (metres, radians, map frame); overrides ``start``."""
    planner: str = "dfs"
    """A name in :data:`PLANNERS`: ``dfs`` (the paper's local-map frontier tree), ``sf``
    (shortest path to the nearest frontier on one global map), and the others listed there."""
    seed: int = Field(0, ge=0)
    """Seed of the run's random generator (odometry and range noise)."""
    noise: Literal["default", "off"] = "default"
    """``off`` makes odometry and ranges exact."""

    sensor: SensorConfig = Field(default_factory=SensorConfig)
    motion: MotionConfig = Field(default_factory=MotionConfig)
    grid: GridConfig = Field(default_factory=GridConfig)
    frontier: FrontierConfig = Field(default_factory=FrontierConfig)
    navigation: NavigationConfig = Field(default_factory=NavigationConfig)
    slam: SlamConfig = Field(default_factory=SlamConfig)
    explorer: ExplorerConfig = Field(default_factory=ExplorerConfig)
    sf: ShortestFrontierConfig = Field(default_factory=ShortestFrontierConfig)
    bfs: FrontierGraphConfig = Field(default_factory=FrontierGraphConfig)
    cost: CostConfig = Field(default_factory=CostConfig)

    @field_validator("planner")
    @classmethod
    def _check_planner(cls, name: str) -> str:
        if name not in PLANNERS:
            raise ValueError(f"unknown planner '{name}': choose {', '.join(PLANNERS)}")
        return name

    @model_validator(mode="after")
    def _check_start(self) -> RunConfig:
        if self.start is None and self.start_pose is None:
            raise ValueError("give either start (an index from 1) or start_pose [x, y, theta]")
        return self

    def effective(self) -> RunConfig:
        """The config the run really uses: ``noise: off`` zeroes every noise parameter."""
        if self.noise == "default":
            return self
        cfg = self.model_copy(deep=True)
        cfg.sensor.range_sigma_m = 0.0
        for name in ("alpha1", "alpha2", "alpha3", "alpha4"):
            setattr(cfg.motion, name, 0.0)
        # Exact odometry: the pose graph is told so, and loop factors cannot bend it.
        cfg.slam.odom_sigma_xy_per_m = EXACT_ODOMETRY_SIGMA
        cfg.slam.odom_sigma_theta_per_m = EXACT_ODOMETRY_SIGMA
        cfg.slam.odom_sigma_xy_floor_m = EXACT_ODOMETRY_SIGMA
        cfg.slam.odom_sigma_theta_floor_rad = EXACT_ODOMETRY_SIGMA
        return cfg

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def _model_at(loc: tuple[Any, ...], root: type[BaseModel]) -> type[BaseModel] | None:
    model: type[BaseModel] = root
    for part in loc:
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            model = ann
        else:
            return None
    return model


def _explain(err: ValidationError, root: type[BaseModel]) -> str:
    first = err.errors()[0]
    loc = tuple(first.get("loc", ()))
    dotted = ".".join(str(p) for p in loc) or "(top level)"
    if first.get("type") == "extra_forbidden":
        parent = _model_at(loc[:-1], root)
        valid = sorted(parent.model_fields) if parent is not None else []
        close = difflib.get_close_matches(str(loc[-1]), valid, n=1)
        hint = f"; did you mean '{'.'.join([*map(str, loc[:-1]), close[0]])}'?" if close else ""
        return f"unknown config key '{dotted}'{hint}"
    msg = first.get("msg", "invalid value")
    if "input" in first and first.get("type") != "missing":
        return f"config '{dotted}': {msg} (got {first['input']!r})"
    return f"config '{dotted}': {msg}"


def parse_config(data: dict[str, Any] | None) -> RunConfig:
    """Validate a nested dict (from YAML or ``--set``) into a :class:`RunConfig`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("config must be a mapping of sections to settings")
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_explain(err, RunConfig)) from None


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file into a dict (not yet validated)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {p}: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"malformed YAML in {p}{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping, not {type(data).__name__}")
    return data


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings to a nested dict; values are parsed as YAML."""
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        node = out
        for part in parts[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
                node[part] = child
            node = child
        node[parts[-1]] = value
    return out


def build_config(
    config_file: str | Path | None = None,
    overrides: list[str] | None = None,
    **fields: Any,
) -> RunConfig:
    """Config file, then ``--set`` overrides, then explicit fields (the CLI's options)."""
    data = load_config_file(config_file) if config_file is not None else {}
    data = apply_overrides(data, overrides or [])
    for key, value in fields.items():
        if value is not None:
            data[key] = value
    return parse_config(data)
