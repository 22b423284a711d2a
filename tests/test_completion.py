"""The completion check on hand-made maps: frontier cells, reachability, approaches."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest

from explore_slam.completion import (
    _between_centres,
    check_completion,
    frontier_mask,
    path_on_safest,
    safe_masks,
    tight_margin_m,
)
from explore_slam.config import FrontierConfig, NavigationConfig, cells_for, parse_config
from explore_slam.grid import FREE, OCCUPIED, UNKNOWN, GridFrame
from explore_slam.strategies.shortest_frontier import ShortestFrontierStrategy

RES = 0.1
RADIUS = 0.2
NAV = NavigationConfig()
FRONT = FrontierConfig()


def _room(rows: int = 40, cols: int = 60) -> np.ndarray:
    """A walled room, all known free inside."""
    tri = np.full((rows, cols), FREE, dtype=np.int8)
    tri[0, :] = tri[-1, :] = tri[:, 0] = tri[:, -1] = OCCUPIED
    return tri


def _check(tri: np.ndarray, robot=(20, 10), used=None):
    return check_completion(tri, RES, robot, RADIUS, NAV, FRONT, used_rc=used)


def test_a_known_room_has_no_frontier() -> None:
    tri = _room()
    assert not frontier_mask(tri, FRONT, RES).any()
    comp = _check(tri)
    assert comp.complete and comp.remaining_cells == 0 and comp.groups == []


def test_the_boundary_of_an_unknown_region_is_frontier() -> None:
    tri = _room()
    tri[1:39, 40:59] = UNKNOWN  # the far part of the room, wall to wall, not seen yet
    mask = frontier_mask(tri, FRONT, RES)
    assert set(np.nonzero(mask)[1]) == {39}  # the known-free column beside the unknown one
    # Its cells beside the walls (an occupied 8-neighbour) are no frontier.
    assert set(np.nonzero(mask)[0]) == set(range(2, 38))
    comp = _check(tri)
    assert not comp.complete
    (g,) = comp.reachable
    assert comp.remaining_cells == len(g.cells) == 36
    assert g.approach is not None and g.tier == "known space"
    # The approach sees the frontier and lies within the goal tolerance of it.
    d = np.hypot(*(g.cells - np.array(g.approach)).T).min() * RES
    assert d <= NAV.goal_tolerance_m + 1e-9


def test_specks_between_beams_and_gaps_in_a_wall_are_no_frontier() -> None:
    tri = _room()
    tri[20, 30] = UNKNOWN  # one cell a scan missed
    tri[10:12, 45:47] = UNKNOWN  # a 2x2 speck, narrower than the opening
    tri[1:3, :] = OCCUPIED  # a thick outer wall whose surface was not seen along a stretch
    tri[3, 20:26] = UNKNOWN
    assert not frontier_mask(tri, FRONT, RES).any()
    assert _check(tri).complete


def test_a_room_behind_a_door_the_disc_cannot_pass_is_not_reachable() -> None:
    tri = _room(40, 80)
    tri[:, 40] = OCCUPIED  # a wall with a door of 5 free cells (the disc is 4 cells wide)
    tri[18:23, 40] = FREE
    tri[5:35, 55:79] = UNKNOWN  # the far room, seen only partly through the door
    comp = _check(tri)
    assert comp.groups and not comp.reachable and comp.complete
    # A cell wider (a door of 7 with a jamb mapped a cell off) the robot gets through, and
    # two cells wider too.
    for rows in (slice(18, 24), slice(17, 24)):
        tri[rows, 40] = FREE
        comp = _check(tri)
        assert comp.reachable and not comp.complete, rows


def test_used_places_use_up_the_approaches_but_keep_the_frontier_reachable() -> None:
    tri = _room()
    tri[1:39, 40:59] = UNKNOWN
    first = _check(tri)
    (g,) = first.groups
    # Every place the robot can stand within the tolerances, used.
    used = np.argwhere(tri == FREE)
    comp = _check(tri, used=used)
    (h,) = comp.groups
    assert h.reachable and h.approach is None
    assert comp.open == [] and not comp.complete and comp.remaining_cells == len(g.cells)
    # One place used: the next approach is another, at least the rescan radius away.
    comp = _check(tri, used=np.array([g.approach]))
    (h,) = comp.groups
    assert h.approach is not None and h.approach != g.approach
    assert np.hypot(*np.subtract(h.approach, g.approach)) * RES > 0.5


def test_an_approach_sees_its_frontier_past_a_wall_end() -> None:
    """A pocket beside a wall is near places on the wall's other side through free cells, but
    only places on its own side show it."""
    tri = _room(40, 60)
    tri[1:30, 30] = OCCUPIED  # a wall from the bottom, ending at row 29
    tri[2:8, 25:30] = UNKNOWN  # a pocket on its left side, near the bottom
    comp = _check(tri, robot=(10, 45))  # the robot on the right of the wall
    (g,) = comp.reachable
    assert g.approach is not None
    assert g.approach[1] < 30  # on the pocket's side of the wall


def test_safe_masks_come_most_cautious_first() -> None:
    tri = _room(40, 80)
    tri[:, 40] = OCCUPIED
    tri[17:24, 40] = FREE  # a door of 7 free cells
    tri[:, 50] = OCCUPIED
    tri[18:24, 50] = FREE  # a door of 6: clearance 0.25 m from cell centres, under 0.2 + 0.07
    tri[1:39, 60:79] = UNKNOWN
    masks = list(safe_masks(tri, RES, RADIUS, NAV))
    names = [name for name, _ in masks]
    assert names == ["known space", "known, tight", "fits", "fits, between centres"]
    known, tight, fits, bare = (m for _, m in masks)
    assert not (known & ~tight).any() and not (tight & ~fits).any()
    assert not (fits & ~bare).any()
    assert tight[20, 40] and fits[20, 40] and not fits[:, 50].any()
    # On the finer lattice the door of 6 passes (its middle cells' centres 0.25 m from the
    # jambs' squares, the midpoint between them 0.3 m), at its two middle cells.
    assert bare[20, 50] and bare[21, 50] and bare[:, 50].sum() == 2
    tri[18, 50] = OCCUPIED  # a door of 5: closed
    assert not list(safe_masks(tri, RES, RADIUS, NAV))[-1][1][:, 50].any()
    # Nothing near unknown cells in the cautious masks; the loosest allows it.
    assert not tight[:, 57:].any() and fits[20, 58]
    assert tight_margin_m(RES) == pytest.approx(RES / np.sqrt(2))


def test_path_on_safest_keeps_off_unknown_where_it_can() -> None:
    tri = _room()
    tri[1:39, 40:59] = UNKNOWN
    found = path_on_safest(tri, RES, (20, 10), (20, 34), RADIUS, NAV)
    assert found is not None
    way, length = found
    assert tuple(way[0]) == (20, 10) and tuple(way[-1]) == (20, 34)
    assert length == pytest.approx(24.0)
    assert path_on_safest(tri, RES, (20, 10), (20, 50), RADIUS, NAV) is None  # unknown


def _passage(res: float, width_m: float = 0.8) -> np.ndarray:
    """At ``res`` metres a cell: a known room (2 m deep, 3 m wide) and a passage
    ``width_m`` wide out of it, known for 1 m, then unknown wall to wall."""
    rows, cols = round(3.0 / res) + 2, round(5.0 / res) + 2
    tri = np.full((rows, cols), OCCUPIED, dtype=np.int8)
    tri[1:-1, 1 : 1 + round(2.0 / res)] = FREE
    lo = (rows - round(width_m / res)) // 2
    passage = slice(lo, lo + round(width_m / res))
    end = 1 + round(3.0 / res)
    tri[passage, 1:end] = FREE
    tri[1:-1, end:-1] = UNKNOWN
    return tri


@pytest.mark.parametrize("res", [0.05, 0.1, 0.2])
def test_a_passage_leads_on_at_every_resolution(res: float) -> None:
    # A frontier cell has no wall among its 8 neighbours: the 0.8 m passage's end has
    # 0.8 / res - 2 of them (2 at 0.2 m). Few, they span the 0.3 m of
    # frontier.min_segment_m: a group, reachable. By a count of 3 cells the passage on a
    # coarse map would be explored to its end and called complete.
    tri = _passage(res)
    robot = (tri.shape[0] // 2, round(1.0 / res))
    comp = check_completion(tri, res, robot, RADIUS, NAV, FRONT)
    (g,) = comp.reachable
    assert len(g.cells) == round(0.8 / res) - 2
    assert not comp.complete
    if res == 0.2:
        count_only = FrontierConfig(min_segment_m=0.6)  # 3 cells at 0.2 m
        assert check_completion(tri, res, robot, RADIUS, NAV, count_only).complete


def test_the_smallest_segment_is_a_length_or_a_count() -> None:
    # The cells that span 0.3 m; with a count set, that many suffice where fewer span it.
    assert [FRONT.min_cells(r) for r in (0.025, 0.05, 0.1, 0.2, 0.5)] == [12, 6, 3, 2, 1]
    assert FrontierConfig(min_segment_cells=5).min_cells(0.05) == 5
    assert FrontierConfig(min_segment_cells=5).min_cells(0.1) == 3


def test_the_opening_is_a_width_in_metres_of_at_least_three_cells() -> None:
    # The odd number of cells in 0.3 m, never fewer than unknown_opening_cells.
    assert [FRONT.opening_cells(r) for r in (0.02, 0.025, 0.05, 0.1, 0.2, 1.0)] == [
        15,
        11,
        5,
        3,
        3,
        3,
    ]
    off = FrontierConfig(unknown_opening_cells=1, unknown_opening_m=0.0)
    assert [off.opening_cells(r) for r in (0.05, 0.1)] == [1, 1]


@pytest.mark.parametrize("res", [0.025, 0.05, 0.1])
def test_a_slit_in_a_wall_is_no_frontier_and_a_door_is_at_every_resolution(res: float) -> None:
    # A 0.2 m wall between a known room and the unknown beyond, with a 0.2 m slit the scans
    # did not see through (1, 2 or 8 cells at 0.1, 0.05 and 0.025 m) and a 0.8 m door they
    # did not see through either. The slit is narrower than the opening's 0.3 m on every grid.
    n = round(4.0 / res)
    tri = np.full((n, n), FREE, dtype=np.int8)
    tri[0, :] = tri[:, 0] = tri[:, -1] = OCCUPIED  # the room's other walls
    wall = slice(n // 2, n // 2 + round(0.2 / res))
    tri[wall, :] = OCCUPIED
    tri[wall.stop :, :] = UNKNOWN
    slit = slice(round(0.8 / res), round(1.0 / res))
    door = slice(round(2.4 / res), round(3.2 / res))
    tri[wall, slit] = UNKNOWN
    tri[wall, door] = UNKNOWN
    mask = frontier_mask(tri, FRONT, res)
    rows, cols = np.nonzero(mask)
    assert len(cols) and set(rows) == {wall.start - 1}
    assert cols.min() >= door.start and cols.max() < door.stop
    assert cells_for(0.3, 0.1) == 3 and cells_for(0.31, 0.1) == 4 and cells_for(0.01, 1.0) == 1


def _door_of_five() -> np.ndarray:
    """A wall with a door of 5 free cells (closed to every mask: the disc is 4 cells wide
    plus its margin), and an unknown room beyond it."""
    tri = _room(40, 80)
    tri[:, 40] = OCCUPIED
    tri[18:23, 40] = FREE
    tri[5:35, 55:79] = UNKNOWN
    return tri


def _driven(shape: tuple[int, int], cells: list[tuple[int, int]]) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    for (r0, c0), (r1, c1) in itertools.pairwise(cells):
        n = max(abs(r1 - r0), abs(c1 - c0)) + 1
        rows = np.linspace(r0, r1, n).round().astype(int)
        mask[rows, np.linspace(c0, c1, n).round().astype(int)] = True
    return mask


def test_a_door_the_robot_drove_through_stays_open_to_it() -> None:
    # The robot came in through the door (its centre passed the door's middle cell, row 20),
    # and a scan since closed the door to a cell too narrow: its way back is the one it took.
    tri = _door_of_five()
    assert _check(tri).complete  # the room beyond: not reachable on the map alone
    driven = _driven(tri.shape, [(20, 60), (20, 45), (20, 40), (20, 10)])
    driven[5:35, 55:79] = False  # (no cells in the unknown room: it came from this side)
    names = [n for n, _ in safe_masks(tri, RES, RADIUS, NAV, driven)]
    assert names[-1] == "driven" and "driven" not in names[:-1]
    comp = check_completion(tri, RES, (20, 10), RADIUS, NAV, FRONT, driven=driven)
    (g,) = comp.reachable
    assert not comp.complete and g.approach is not None
    # Beyond the door only on the cells driven: the way there goes through the door.
    assert path_on_safest(tri, RES, (20, 10), (20, 50), RADIUS, NAV) is None
    found = path_on_safest(tri, RES, (20, 10), (20, 50), RADIUS, NAV, driven)
    assert found is not None
    way, _ = found
    assert tuple(way[-1]) == (20, 50)
    # Only what the robot passed opens: a leg that ended short of the door does not.
    short = _driven(tri.shape, [(20, 10), (20, 30)])
    assert check_completion(tri, RES, (20, 10), RADIUS, NAV, FRONT, driven=short).complete


def test_a_driven_line_never_opens_an_occupied_cell() -> None:
    # The estimate of a leg corrected since puts it across the wall, not through the door.
    tri = _door_of_five()
    driven = _driven(tri.shape, [(20, 10), (30, 60)])
    assert driven[:, 40].any() and not driven[18:23, 40].any()
    comp = check_completion(tri, RES, (20, 10), RADIUS, NAV, FRONT, driven=driven)
    assert comp.complete and not comp.reachable
    # Where the driven cells add nothing to the loosest mask there is no extra tier.
    inside = _driven(tri.shape, [(20, 10), (20, 30)])
    assert [n for n, _ in safe_masks(tri, RES, RADIUS, NAV, inside)][-1] != "driven"


def test_a_strategys_driven_cells_cross_a_door_on_a_slant() -> None:
    """A strategy's driven cells (:meth:`Strategy._driven_mask`) of a leg that crossed the
    door on a slant connect through it: a path may not cut a corner, so cells touching only
    at a corner would keep closed the door the robot came through."""
    tri = _door_of_five()
    frame = GridFrame(RES, (0.0, 0.0), tri.shape)
    cfg = parse_config({"world": "tiny", "planner": "sf"}).effective()
    cfg.grid.resolution_m = RES
    s = ShortestFrontierStrategy(cfg)
    # From (row 9, col 30) to (row 29, col 50) and back: through the door (rows 18-22 of
    # column 40) at 45 degrees, a row off its middle, where no other mask comes near.
    s.driven = [(0, np.array([[2.0, 2.0]])), (1, np.array([[-2.0, -2.0]]))]
    estimates = [gtsam.Pose2(3.05, 0.95, 0.0), gtsam.Pose2(5.05, 2.95, 0.0)]
    driven = s._driven_mask(frame, gtsam.Pose2(), estimates)
    assert driven is not None and driven[:, 40].any()
    assert _check(tri, robot=(9, 30)).complete  # beyond the door: not on the map alone
    comp = check_completion(tri, RES, (9, 30), RADIUS, NAV, FRONT, driven=driven)
    assert not comp.complete and comp.reachable


@pytest.mark.parametrize("seed", range(6))
def test_between_centres_brute_force(seed: int) -> None:
    # The disc clears the occupied squares at the centre (no margin) and, with the margin, at
    # the midpoint towards a 4-neighbour: distances measured point to occupied centre, less
    # half a cell, by brute force.
    rng = np.random.default_rng(900 + seed)
    rows, cols = int(rng.integers(6, 30)), int(rng.integers(6, 30))
    tri = np.full((rows, cols), FREE, dtype=np.int8)
    tri[rng.random((rows, cols)) < 0.06] = OCCUPIED
    tri[rng.random((rows, cols)) < 0.05] = UNKNOWN
    res = float(rng.choice([0.05, 0.1]))
    radius, margin = float(rng.uniform(0.1, 0.35)), float(rng.uniform(0.0, 0.07))
    occ = np.argwhere(tri == OCCUPIED).astype(float)

    def clear(p: tuple[float, float], need_m: float) -> bool:
        if not len(occ):
            return True
        d = np.sqrt(((occ - p) ** 2).sum(axis=1)).min()
        return bool((d - 0.5) * res >= need_m - 1e-6 * res)

    expect = np.zeros((rows, cols), dtype=bool)
    for r, c in np.argwhere(tri == FREE):
        mids = [(r, c + s / 2) for s in (-1, 1) if 0 <= c + s < cols]
        mids += [(r + s / 2, c) for s in (-1, 1) if 0 <= r + s < rows]
        expect[r, c] = clear((r, c), radius) and any(clear(m, radius + margin) for m in mids)
    np.testing.assert_array_equal(_between_centres(tri, res, radius, margin), expect)


def _cluttered(seed: int) -> tuple[np.ndarray, tuple[int, int], np.ndarray]:
    """A seeded room of walls with gaps, posts and unknown patches; a free robot cell; and
    a driven line from the robot across the room."""
    rng = np.random.default_rng(4200 + seed)
    rows, cols = int(rng.integers(30, 60)), int(rng.integers(40, 90))
    tri = _room(rows, cols)
    for _ in range(int(rng.integers(1, 4))):  # walls across the room, each with a gap
        c = int(rng.integers(8, cols - 8))
        tri[:, c] = OCCUPIED
        g = int(rng.integers(2, rows - 8))
        tri[g : g + int(rng.integers(4, 8)), c] = FREE
    tri[rng.random((rows, cols)) < 0.01] = OCCUPIED
    for _ in range(int(rng.integers(1, 4))):
        r, c = int(rng.integers(1, rows - 6)), int(rng.integers(1, cols - 6))
        tri[r : r + int(rng.integers(3, 12)), c : c + int(rng.integers(3, 12))] = UNKNOWN
    free = np.argwhere(tri[3:-3, 3:6] == FREE) + np.array([3, 3])
    robot = (int(free[0, 0]), int(free[0, 1])) if len(free) else (rows // 2, 4)
    tri[robot] = FREE
    driven = _driven(tri.shape, [robot, (int(rng.integers(1, rows - 1)), cols - 3)])
    return tri, robot, driven


def test_the_path_to_an_approach_is_the_one_planned_afresh() -> None:
    # Completion.path_to walks down the field the check made; path_on_safest plans on the
    # masks again from the most cautious. Over seeded rooms (and with a driven tier) the
    # two give the same waypoints and length, on every tier an approach was found on.
    tiers = set()
    for seed in range(40):
        tri, robot, driven = _cluttered(seed)
        for d in (None, driven):
            comp = check_completion(tri, RES, robot, RADIUS, NAV, FRONT, driven=d, keep_fields=True)
            for g in comp.open:
                assert g.approach is not None
                tiers.add(g.tier)
                got = comp.path_to(g)
                want = path_on_safest(tri, RES, robot, g.approach, RADIUS, NAV, d)
                assert got is not None and want is not None
                assert np.array_equal(got[0], want[0]) and got[1] == want[1] == g.path_cells
            # Without its fields a check gives no path (the caller plans one).
            plain = check_completion(tri, RES, robot, RADIUS, NAV, FRONT, driven=d)
            assert [(g.approach, g.tier, g.path_cells, g.reachable) for g in plain.groups] == [
                (g.approach, g.tier, g.path_cells, g.reachable) for g in comp.groups
            ]
            assert all(plain.path_to(g) is None for g in plain.open)
    assert {"known space", "fits"} <= tiers  # more than the most cautious mask was needed


def test_a_strategys_driven_cells_are_each_leg_drawn_on_its_own() -> None:
    # The legs are drawn in one call: the cells are those of drawing each leg alone, from
    # its departure's estimate through its positions to the next arrival's (the last leg,
    # whose arrival is not known yet, ends at its last position).
    import cv2

    rng = np.random.default_rng(77)
    cfg = parse_config({"world": "tiny", "planner": "sf"}).effective()
    cfg.grid.resolution_m = RES
    s = ShortestFrontierStrategy(cfg)
    frame = GridFrame(RES, (-6.0, -5.0), (110, 130))
    inv = gtsam.Pose2(0.4, -0.3, 0.2)
    estimates = [gtsam.Pose2(*rng.uniform(-4, 4, 2), rng.uniform(-3, 3)) for _ in range(12)]
    s.driven = [(k, rng.uniform(-3, 3, (int(rng.integers(1, 6)), 2))) for k in range(12)]
    s.driven.append((20, np.zeros((1, 2))))  # an arrival not in the estimates: left out
    want = np.zeros(frame.shape, dtype=np.uint8)
    for k, xy in s.driven[:-1]:
        start = inv.compose(estimates[k])
        line = [[start.x(), start.y()], *(start.transformFrom(gtsam.Point2(*p)) for p in xy)]
        if k + 1 < len(estimates):
            end = inv.compose(estimates[k + 1])
            line.append([end.x(), end.y()])
        rc = frame.xy_to_cell(np.array(line, dtype=float))[:, ::-1].astype(np.int32)
        cv2.polylines(want, [rc.reshape(-1, 1, 2)], False, 1, lineType=cv2.LINE_4)
    got = s._driven_mask(frame, inv, estimates)
    assert got is not None and np.array_equal(got, want.astype(bool)) and got.sum() > 100
    s.driven = []
    assert s._driven_mask(frame, inv, estimates) is None


def test_an_approach_found_in_a_window_around_its_group_is_the_whole_maps() -> None:
    # The free distance from a group is bounded by the widest goal tolerance, so a window
    # that much larger than the group holds every candidate: the approach _sighted finds
    # there is the one it finds on the whole map, ties and lines of sight included.
    from explore_slam.completion import _sighted
    from explore_slam.grid import box_around
    from explore_slam.navigation import distance_field, free_distance, goal_radii

    radii = goal_radii(NAV, RES)
    margin = int(np.ceil(max(radii))) + 1
    found = 0
    for seed in range(30):
        tri, robot, _ = _cluttered(seed)
        free, occupied = tri == FREE, tri == OCCUPIED
        rng = np.random.default_rng(seed)
        blocked = rng.random(tri.shape) < 0.05
        dist = distance_field(free, robot)
        comp = check_completion(tri, RES, robot, RADIUS, NAV, FRONT)
        for g in comp.groups:
            eye = (int(g.cells[len(g.cells) // 2, 0]), int(g.cells[len(g.cells) // 2, 1]))
            whole = free_distance(free, g.cells, max_cost_cells=max(radii))
            r0, r1, c0, c1 = box_around(g.cells, margin, tri.shape)
            win = (slice(r0, r1), slice(c0, c1))
            part = free_distance(free[win], g.cells - (r0, c0), max_cost_cells=max(radii))
            assert np.array_equal(part, whole[win])
            outside = whole.copy()
            outside[win] = np.inf
            assert np.isinf(outside).all()  # nothing labelled beyond the window
            for radius in radii:
                for b in (None, blocked):
                    want = _sighted(dist, whole, radius, occupied, eye, b)
                    got = _sighted(
                        dist[win],
                        part,
                        radius,
                        occupied,
                        eye,
                        None if b is None else b[win],
                        offset=(r0, c0),
                    )
                    assert got == want
                    found += want is not None
    assert found > 50


# ------------------------------------------------------------- the check near the robot


class _FixedMap:
    """A strategy's map fixed by hand (log-odds on a 0.2 m lattice): just what the
    completion check of :class:`~explore_slam.strategies.base.Strategy` reads."""

    def __init__(self, logodds: np.ndarray, res: float):
        from explore_slam.grid import OccupancyGrid

        self.grid = OccupancyGrid(logodds, GridFrame(res, (0.0, 0.0), logodds.shape))


def _stub(world: _FixedMap, robot_xy: tuple[float, float], window_m: float = 8.0):
    from explore_slam.grid import OccupancyGrid
    from explore_slam.strategies.base import Strategy

    cfg = parse_config({"world": "tiny", "planner": "sf", "explorer": {"window_m": window_m}})
    cfg.grid.resolution_m = world.grid.resolution
    here = gtsam.Pose2(robot_xy[0], robot_xy[1], 0.0)

    class Stub(Strategy):
        name = "stub"

        def __init__(self) -> None:
            super().__init__()
            self.cfg = cfg
            self.export_frame = (world.grid.frame, gtsam.Pose2())
            self.rendered: list[tuple[int, int]] = []

        def arrive(self, scan, odometry, distance_m, trail=()):  # type: ignore[no-untyped-def]
            raise NotImplementedError

        def arrival_estimates(self) -> list[gtsam.Pose2]:
            return [here]

        def estimate(self) -> gtsam.Pose2:
            return here

        def odometry_estimates(self) -> list[gtsam.Pose2]:
            return [here]

        def final_map(self, frame, frame_pose, near=None):  # type: ignore[no-untyped-def]
            self.rendered.append(frame.shape)
            out = np.zeros(frame.shape, dtype=np.float32)
            res = frame.resolution
            dr = round((world.grid.frame.origin[1] - frame.origin[1]) / res)
            dc = round((world.grid.frame.origin[0] - frame.origin[0]) / res)
            rows, cols = world.grid.shape
            r0, c0 = max(dr, 0), max(dc, 0)
            r1, c1 = min(dr + rows, frame.shape[0]), min(dc + cols, frame.shape[1])
            out[r0:r1, c0:c1] = world.grid.logodds[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            return OccupancyGrid(out, frame, cfg.grid)

        @property
        def n_nodes(self) -> int:
            return 0

    return Stub(), here


def _pockets_world(res: float = 0.2) -> _FixedMap:
    """70 x 70 m of known free space walled round, with unknown pockets (2 x 2 m, walled
    on three sides) whose open side faces the centre at 6, 16 and 27 m from it."""
    n = round(70 / res)
    lo = np.full((n, n), -2.0, dtype=np.float32)
    lo[:2, :] = lo[-2:, :] = lo[:, :2] = lo[:, -2:] = 2.0
    c = n // 2
    s = round(2 / res)
    for dist in (6.0, 16.0, 27.0):
        k = round(dist / res)
        r0, c0 = c - s // 2, c + k
        lo[r0 - 1 : r0 + s + 1, c0 : c0 + s + 1] = 2.0  # the walls
        lo[r0 : r0 + s, c0 : c0 + s] = 0.0  # unknown inside, open towards the centre
    return _FixedMap(lo, res)


@pytest.mark.parametrize("tried", [0, 1, 2])
def test_the_check_near_the_robot_chooses_what_the_whole_map_does(tried: int) -> None:
    # The nearest pocket at 6 m, 16 m or 27 m (the nearer ones used up): the boxes around
    # the robot find the group and the approach the whole map's check does, on a box far
    # smaller than the map, without the whole map being rendered.
    world = _pockets_world()
    centre = (35.1, 35.1)
    used = [(35.1 + d - 1.0, 35.1) for d in (6.0, 16.0, 27.0)[:tried]]
    whole, here = _stub(world, centre)
    whole.tried_xy = list(used)
    check = whole.remaining_frontier(keep_fields=True)
    expected = whole._onward_from(check, here)
    assert expected is not None
    near, _ = _stub(world, centre)
    near.tried_xy = list(used)
    found = near.onward(here)
    assert found is not None
    assert found.goal_xy == pytest.approx(expected.goal_xy)
    assert found.length_m == pytest.approx(expected.length_m)
    full = check.frame.shape
    assert near.rendered and all(shape[0] < full[0] for shape in near.rendered)
    assert near._last_check is None


def test_the_check_near_the_robot_leaves_to_the_whole_map_what_no_box_holds() -> None:
    # Every pocket used up: no box holds a group, and the whole map's check says so.
    world = _pockets_world()
    centre = (35.1, 35.1)
    strategy, here = _stub(world, centre)
    strategy.tried_xy = [(35.1 + d - 1.0, 35.1) for d in (6.0, 16.0, 27.0)]
    strategy.cfg.explorer.rescan_radius_m = 3.0
    assert strategy.onward(here) is None
    assert strategy._last_check is not None  # the whole map was looked at last
