"""The shared SLAM front end (slam/frontend.py): information fusion, the chi-square gate,
laser odometry along a leg against wheel odometry, registration of an arrival with
earlier scans into the pose graph, and the scan match of an arrival against an earlier view
however far off the graph's prediction is."""

from __future__ import annotations

import math

import cv2
import gtsam
import numpy as np
import pytest

from explore_slam.config import GridConfig, MotionConfig, SensorConfig, SlamConfig
from explore_slam.sim.lidar import Lidar, Scan
from explore_slam.slam.frontend import FrontEnd, MatchMaps, fuse, scan_map, within_gate
from explore_slam.slam.icp import prepare
from explore_slam.slam.pose_graph import PoseGraph
from explore_slam.world import World

RES = 0.05
RANGE_SIGMA = 0.01


def room_world() -> World:
    """12 x 10 m room with 0.2 m walls and a few boxes (True = obstacle)."""
    occ = np.zeros((200, 240), dtype=bool)
    occ[:4, :] = occ[-4:, :] = occ[:, :4] = occ[:, -4:] = True
    for r, c, h, w in ((40, 50, 20, 10), (120, 150, 10, 30), (150, 60, 15, 15), (60, 180, 30, 8)):
        occ[r : r + h, c : c + w] = True
    return World("room", occ, RES, (0.0, 0.0))


def _scan(world: World, pose: gtsam.Pose2, rng: np.random.Generator) -> Scan:
    return Lidar(SensorConfig(range_sigma_m=RANGE_SIGMA)).scan(world, pose, rng)


def _frontend() -> FrontEnd:
    return FrontEnd(SlamConfig(), MotionConfig(), RANGE_SIGMA)


def _err(a: gtsam.Pose2, b: gtsam.Pose2) -> tuple[float, float]:
    d = a.between(b)
    return math.hypot(d.x(), d.y()), abs(d.theta())


def test_fuse_takes_each_direction_from_the_measurement_that_knows_it() -> None:
    truth = gtsam.Pose2(1.0, 0.2, 0.1)
    # a: precise across (y) and in heading, blind along x (a corridor); b: the other way round.
    a = truth.compose(gtsam.Pose2(0.3, 0.0, 0.0))
    cov_a = np.diag([1.0, 1e-6, 1e-6])
    b = truth.compose(gtsam.Pose2(0.0, 0.1, 0.05))
    cov_b = np.diag([1e-6, 1.0, 1.0])
    fused, cov = fuse(a, cov_a, b, cov_b)
    err = truth.between(fused)
    assert abs(err.x()) < 0.01 and abs(err.y()) < 0.01 and abs(err.theta()) < 0.01
    assert np.all(np.sqrt(np.diag(cov)) < 0.01)


def test_gate_is_the_chi_square_of_the_offset_under_both_covariances() -> None:
    cfg = SlamConfig()  # 11.34: the 99% quantile for 3 degrees of freedom
    predicted = gtsam.Pose2(2.0, 0.0, 0.0)
    prior = np.diag([0.1**2, 0.1**2, 0.05**2])
    tight = np.eye(3) * 1e-8

    def gate(dx: float, dy: float, dth: float) -> bool:
        measured = predicted.compose(gtsam.Pose2(dx, dy, dth))
        return within_gate(predicted, prior, measured, tight, cfg)

    assert gate(0.0, 0.0, 0.0) and gate(0.1, 0.0, 0.0) and gate(0.0, 0.3, 0.0)
    assert not gate(0.0, 0.0, 0.2)  # four sigmas in heading: d2 = 16
    assert not gate(0.25, 0.25, 0.0)  # d2 = 12.5
    # The match's own covariance widens the gate.
    wide = np.diag([0.1**2, 0.1**2, 0.05**2])
    assert within_gate(predicted, prior, predicted.compose(gtsam.Pose2(0.0, 0.0, 0.2)), wide, cfg)


def _leg(
    seed: int,
) -> tuple[list[gtsam.Pose2], list[gtsam.Pose2], list[Scan], gtsam.Pose2]:
    """A 2 m leg in the room in 0.25 m steps: the true poses, the wheel odometry of each step
    (biased in heading and length), the scans at the true poses, the departure."""
    rng = np.random.default_rng(seed)
    world = room_world()
    start = gtsam.Pose2(3.0, 5.0, 0.1)
    truth = [start.compose(gtsam.Pose2(0.25 * k, 0.0, 0.0)) for k in range(9)]
    odo = [gtsam.Pose2(0.25 * 1.04, 0.0, 0.006) for _ in range(8)]
    scans = [_scan(world, p, rng) for p in truth]
    return truth, odo, scans, start


@pytest.mark.parametrize("seed", range(3))
def test_laser_odometry_beats_biased_wheel_odometry(seed: int) -> None:
    truth, odo, scans, _ = _leg(seed)
    fe = _frontend()
    total = gtsam.Pose2()
    trail = []
    for k, step in enumerate(odo[:-1]):
        total = total.compose(step)
        trail.append((total, scans[k + 1]))
    wheel = total.compose(odo[-1])
    laser, cov = fe.laser_leg(scans[0], trail, wheel, scans[-1])
    rel = truth[0].between(truth[-1])
    e_wheel, e_laser = _err(rel, wheel), _err(rel, laser)
    assert e_wheel[0] > 0.08 and e_wheel[1] > 0.045
    assert e_laser[0] < 0.02 and e_laser[1] < 0.01
    assert np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_laser_leg_from_a_prepared_departure_scan_is_the_same() -> None:
    # The departure scan prepared once (a node's, kept for its registrations) gives the leg
    # bit for bit what preparing it within the leg does.
    _, odo, scans, _ = _leg(0)
    fe = _frontend()
    total, trail = gtsam.Pose2(), []
    for k, step in enumerate(odo[:-1]):
        total = total.compose(step)
        trail.append((total, scans[k + 1]))
    wheel = total.compose(odo[-1])
    plain, cov = fe.laser_leg(scans[0], trail, wheel, scans[-1])
    kept, cov_kept = fe.laser_leg(scans[0], trail, wheel, scans[-1], prepare(scans[0].points()))
    assert plain.equals(kept, 0.0) and np.array_equal(cov, cov_kept)
    # ... and is what the leg's first pair registers against (another scan's changes it).
    other, _ = fe.laser_leg(scans[0], trail, wheel, scans[-1], prepare(scans[2].points()))
    assert not plain.equals(other, 1e-6)


def _trail(odo: list[gtsam.Pose2], scans: list[Scan]) -> tuple[list, gtsam.Pose2]:
    total, trail = gtsam.Pose2(), []
    for k, step in enumerate(odo[:-1]):
        total = total.compose(step)
        trail.append((total, scans[k + 1]))
    return trail, total.compose(odo[-1])


def test_laser_odometry_fed_while_driving_is_the_leg_at_once() -> None:
    # Each trail scan registered as it is taken leaves the arrival the last pair; the leg is
    # bit for bit the one registered all at once.
    _, odo, scans, _ = _leg(1)
    fe = _frontend()
    trail, wheel = _trail(odo, scans)
    at_once, cov = fe.laser_leg(scans[0], trail, wheel, scans[-1])
    leg = fe.start_leg(scans[0])
    for o, s in trail:
        leg.add(o, s)
    assert len(leg) == len(trail)
    online, cov_online = leg.close(trail, wheel, scans[-1])
    assert at_once.equals(online, 0.0) and np.array_equal(cov, cov_online)
    # Fed half the trail, it registers the rest at the arrival: the same leg again.
    half = fe.start_leg(scans[0])
    for o, s in trail[:3]:
        half.add(o, s)
    part, cov_part = half.close(trail, wheel, scans[-1])
    assert at_once.equals(part, 0.0) and np.array_equal(cov, cov_part)


def test_laser_odometry_drops_a_scan_the_trail_no_longer_holds() -> None:
    # A leg stopped short just after a scan along it: that scan is dropped from the trail (the
    # arrival's is taken there instead), so the leg must not keep its step either.
    _, odo, scans, _ = _leg(2)
    fe = _frontend()
    trail, _ = _trail(odo, scans)
    leg = fe.start_leg(scans[0])
    for o, s in trail:
        leg.add(o, s)
    stopped = trail[:-1]
    arrival_odometry = trail[-1][0]
    online, cov_online = leg.close(stopped, arrival_odometry, scans[-2])
    at_once, cov = fe.laser_leg(scans[0], stopped, arrival_odometry, scans[-2])
    assert at_once.equals(online, 0.0) and np.array_equal(cov, cov_online)
    # Keeping the dropped scan's step would register the arrival against itself: another leg.
    with_it = fe.laser_leg(scans[0], trail, arrival_odometry, scans[-2])[1]
    assert not np.array_equal(with_it, cov)


def test_leg_without_a_trail_is_wheel_odometry() -> None:
    fe = _frontend()
    g = PoseGraph(SlamConfig())
    g.add_prior(0, gtsam.Pose2())
    odometry = gtsam.Pose2(1.0, 0.2, 0.3)
    waypoints = np.array([[0.0, 0.0], [1.0, 0.2]])
    assert not fe.add_leg(g, 1, odometry, 1.02, gtsam.Pose2(), waypoints)  # no laser odometry
    g.optimize()
    assert _err(g.pose(1), odometry)[0] < 1e-6
    assert g.n_loops == 0


def test_leg_with_a_trail_says_it_is_laser_odometry() -> None:
    _, odo, scans, _ = _leg(1)
    fe = _frontend()
    trail, wheel = _trail(odo, scans)
    g = PoseGraph(SlamConfig())
    g.add_prior(0, gtsam.Pose2())
    waypoints = np.array([[0.0, 0.0], [wheel.x(), wheel.y()]])
    assert fe.add_leg(g, 1, wheel, 1.0, gtsam.Pose2(), waypoints, scans[0], trail, scans[-1])
    g.optimize()
    # The factor is the laser leg's, not the wheel odometry's.
    laser, _ = fe.laser_leg(scans[0], trail, wheel, scans[-1])
    assert g.pose(1).equals(laser, 1e-6)


def test_registration_with_earlier_scans_corrects_the_graph() -> None:
    rng = np.random.default_rng(7)
    world = room_world()
    truth = [gtsam.Pose2(3.0, 5.0, 0.1), gtsam.Pose2(5.0, 5.5, 0.3), gtsam.Pose2(4.0, 4.5, -0.2)]
    scans = [_scan(world, p, rng) for p in truth]
    refs = [prepare(s.points()) for s in scans]
    fe = _frontend()
    g = PoseGraph(SlamConfig())
    g.add_prior(0, truth[0].between(truth[0]))
    off = gtsam.Pose2(0.15, -0.1, 0.04)  # the odometry of the second leg is off by this
    wheel = np.diag([0.1**2, 0.1**2, 0.05**2])
    g.add_odometry(0, 1, truth[0].between(truth[1]), 2.0, wheel)
    g.add_odometry(1, 2, truth[1].between(truth[2]).compose(off), 1.4, wheel)
    g.optimize()
    before = _err(truth[0].between(truth[2]), g.pose(2))
    assert before[0] > 0.1
    added = fe.register_with(g, 2, scans[2].points(), [(0, refs[0]), (1, refs[1])])
    assert added == 2
    assert g.n_loops == 2
    g.optimize()
    after = _err(truth[0].between(truth[2]), g.pose(2))
    assert after[0] < 0.02 and after[1] < 0.005


def _two_scans_half_a_metre_apart() -> tuple[list[gtsam.Pose2], list[Scan], FrontEnd, PoseGraph]:
    """Two true poses 0.5 m apart in the room, a scan from each, a front end, and a pose
    graph holding only the prior on key 0."""
    rng = np.random.default_rng(8)
    world = room_world()
    truth = [gtsam.Pose2(3.0, 5.0, 0.1), gtsam.Pose2(3.5, 5.0, 0.1)]
    scans = [_scan(world, p, rng) for p in truth]
    g = PoseGraph(SlamConfig())
    g.add_prior(0, gtsam.Pose2())
    return truth, scans, _frontend(), g


def test_registration_refused_by_the_gate_adds_nothing() -> None:
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    # The graph is sure (1 mm, 1 mrad) of a relative pose 0.15 m off the truth: ICP finds
    # the truth, and the gate refuses it.
    sure = np.diag([1e-3**2, 1e-3**2, 1e-3**2])
    odometry = truth[0].between(truth[1]).compose(gtsam.Pose2(0.15, 0.0, 0.0))
    g.add_odometry(0, 1, odometry, 0.5, sure, floor_sigmas=np.array([1e-3, 1e-3, 1e-3]))
    assert fe.register_with(g, 1, scans[1].points(), [(0, prepare(scans[0].points()))]) == 0
    assert g.n_loops == 0


def test_prediction_covariance_is_asked_only_for_registrations_that_pass_icp(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The joint marginal behind a registration's gate costs more as the graph grows: it is
    # computed for the registrations ICP accepts, not for those it refuses.
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    g.add_odometry(0, 1, truth[0].between(truth[1]), 0.5)
    asked: list[tuple[int, int]] = []
    joint = PoseGraph.between_covariance

    def counted(self, i, j):  # type: ignore[no-untyped-def]
        asked.append((i, j))
        return joint(self, i, j)

    monkeypatch.setattr(PoseGraph, "between_covariance", counted)
    far = prepare(scans[0].points()[:5])  # too few points for ICP
    assert fe.register_with(g, 1, scans[1].points(), [(0, far)]) == 0
    assert asked == []
    assert fe.register_with(g, 1, scans[1].points(), [(0, prepare(scans[0].points()))]) == 1
    assert asked == [(0, 1)]


def test_icp_basin_known_answers() -> None:
    # slam.icp_first: k sigmas of the prior (k = match_window_sigmas = 3), in x/y along the
    # widest direction plus in heading at the scan's range, within icp_max_distance_m (0.3).
    fe = _frontend()
    inside = np.diag([0.05**2, 0.02**2, 0.01**2])  # 3 * (0.05 + 4 * 0.01) = 0.27 m
    assert fe.within_icp_basin(inside, 4.0)
    assert not fe.within_icp_basin(inside, 6.0)  # 3 * (0.05 + 0.06) = 0.33 m
    wide_y = np.diag([0.02**2, 0.09**2, 0.0])  # the widest direction counts: 0.27, then 0.33
    assert fe.within_icp_basin(wide_y, 5.0)
    assert not fe.within_icp_basin(np.diag([0.02**2, 0.11**2, 0.0]), 5.0)
    rot = np.array([[0.5, 0.0], [0.0, 1.0]]) @ np.array([[0.0, -1.0], [1.0, 0.0]])
    skew = np.eye(3) * 1e-8
    skew[:2, :2] = rot @ np.diag([0.11**2, 0.01**2]) @ rot.T / 0.25  # still 0.11 m at most
    assert not fe.within_icp_basin(skew, 1.0)
    assert not fe.within_icp_basin(np.full((3, 3), np.nan), 1.0)
    for off in (SlamConfig(icp_first=False), SlamConfig(icp=False)):
        assert not FrontEnd(off, MotionConfig(), RANGE_SIGMA).within_icp_basin(inside, 4.0)


def _view(scans: list[Scan], g: PoseGraph, k: int) -> tuple[object, object, object]:
    """What FrontEnd.match asks of view ``k``: its scan prepared for ICP, its pose, and its
    scan as a map in its own frame with that frame's pose (counting the maps asked for)."""
    made: list[int] = []

    def grid():  # type: ignore[no-untyped-def]
        made.append(k)
        return scan_map(scans[k], RES, 8.0, GridConfig(), SlamConfig()), g.pose(k)

    return (lambda: prepare(scans[k].points())), grid, made


def test_match_far_outside_icps_basin_is_found_by_the_correlative_search() -> None:
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    # Wheel odometry 0.6 m and 0.05 rad off the truth, with a wide covariance: ICP from the
    # prediction would start outside its basin (0.3 m).
    off = gtsam.Pose2(0.45, -0.4, 0.05)
    wide = np.diag([0.35**2, 0.35**2, 0.06**2])
    g.add_odometry(0, 1, truth[0].between(truth[1]).compose(off), 0.5, wide)
    g.optimize()
    assert not fe.within_icp_basin(g.between_covariance(0, 1), 5.0)
    ref, grid, made = _view(scans, g, 0)
    m = fe.match(g, 0, 1, scans[1], ref, g.pose(0), grid, GridConfig().hit_extension_m)
    assert m is not None and m.ok and made == [0]
    assert np.isfinite(m.score)  # the correlative search made it, ICP polished it
    xy, th = _err(truth[0].between(truth[1]), m.pose)
    assert xy < 0.03 and th < 0.01
    # The loop factor made of it pulls the graph onto the truth.
    g.add_loop(0, 1, m.pose, m.covariance, m.floor)
    g.optimize()
    xy, th = _err(truth[0].between(truth[1]), g.pose(1))
    assert xy < 0.03 and th < 0.01


def test_match_within_icps_basin_is_icp_alone_and_makes_no_map() -> None:
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    near = gtsam.Pose2(0.05, 0.03, 0.005)
    narrow = np.diag([0.04**2, 0.04**2, 0.005**2])  # 3 * (0.04 + 6 * 0.005) = 0.21 m
    g.add_odometry(0, 1, truth[0].between(truth[1]).compose(near), 0.5, narrow)
    g.optimize()
    ref, grid, made = _view(scans, g, 0)
    m = fe.match(g, 0, 1, scans[1], ref, g.pose(0), grid, GridConfig().hit_extension_m)
    assert m is not None and m.ok and made == []
    assert math.isnan(m.score) and m.floor is not None
    xy, th = _err(truth[0].between(truth[1]), m.pose)
    assert xy < 0.02 and th < 0.005


def test_match_the_gate_refuses_is_not_ok() -> None:
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    # The graph is sure of a relative pose 0.15 m off: the match finds the truth, the gate
    # refuses it.
    sure = np.diag([1e-3**2] * 3)
    odometry = truth[0].between(truth[1]).compose(gtsam.Pose2(0.15, 0.0, 0.0))
    g.add_odometry(0, 1, odometry, 0.5, sure, floor_sigmas=np.array([1e-3, 1e-3, 1e-3]))
    ref, grid, _ = _view(scans, g, 0)
    m = fe.match(g, 0, 1, scans[1], ref, g.pose(0), grid, GridConfig().hit_extension_m)
    assert m is not None and not m.ok


def test_match_of_a_scan_that_returns_too_little_is_none() -> None:
    truth, scans, fe, g = _two_scans_half_a_metre_apart()
    g.add_odometry(0, 1, truth[0].between(truth[1]), 0.5)
    g.optimize()
    few = scans[1].hits.copy()
    few[np.flatnonzero(few)[9:]] = False  # nine returns
    empty = Scan(scans[1].angles, scans[1].ranges, few, scans[1].max_range)
    ref, grid, made = _view(scans, g, 0)
    assert fe.match(g, 0, 1, empty, ref, g.pose(0), grid, 0.05) is None and made == []


def test_scan_map_is_the_scan_in_its_own_frame() -> None:
    rng = np.random.default_rng(3)
    world = room_world()
    pose = gtsam.Pose2(4.0, 5.0, 0.7)
    scan = _scan(world, pose, rng)
    mm = scan_map(scan, RES, 8.0, GridConfig(), SlamConfig())
    grid = mm.grid
    assert (
        grid.resolution == RES
        and grid.frame.contains(grid.frame.xy_to_cell(np.zeros((1, 2)))).all()
    )
    # Every hit endpoint (robot frame) lies on an occupied cell or next to one, none far
    # from the sensor's frame; the sensor's cell is free.
    rc = grid.frame.xy_to_cell(scan.points())
    near = cv2.dilate(grid.occupied_mask().view(np.uint8), np.ones((3, 3), np.uint8))
    assert near.view(bool)[rc[:, 0], rc[:, 1]].all()
    r0, c0 = grid.frame.xy_to_cell(np.zeros((1, 2)))[0]
    assert grid.free_mask()[r0, c0]


def test_match_maps_keep_the_views_matched_last_and_make_again_what_went_stale() -> None:
    rng = np.random.default_rng(4)
    world = room_world()
    scans = [_scan(world, gtsam.Pose2(3.0 + k, 5.0, 0.0), rng) for k in range(4)]
    made: list[int] = []

    def make(k: int):  # type: ignore[no-untyped-def]
        def build():  # type: ignore[no-untyped-def]
            made.append(k)
            return scan_map(scans[k], RES, 6.0, GridConfig(), SlamConfig())

        return build

    maps = MatchMaps(kept=2)
    first = maps.get(0, make(0))
    assert maps.get(0, make(0)) is first and made == [0]  # kept: not made again
    maps.get(1, make(1))
    maps.get(0, make(0))  # 0 is now the most recently used, so 1 goes first
    maps.get(2, make(2))
    assert len(maps) == 2 and 0 in maps and 2 in maps and 1 not in maps
    assert made == [0, 1, 2]
    maps.get(1, make(1))
    assert made == [0, 1, 2, 1] and 0 not in maps
    # A kept map that no longer stands for its view is made again, in its place.
    again = maps.get(1, make(1), stale=lambda mm: True)
    assert made[-1] == 1 and len(made) == 5 and maps.get(1, make(1)) is again
    with pytest.raises(ValueError):
        MatchMaps(kept=0)
