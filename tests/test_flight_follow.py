"""Setpoint schedule: verification of path and columns, corner speed limits, the follower and
its velocity feed-forward against the sim's multirotor model (no network), and the vectorised
track-to-path distance against its twin."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.collision import CollisionChecker
from octopilot.flight._model import MulticopterModel
from octopilot.flight.follow import (
    FlightPlanError,
    SetpointFollower,
    build_trajectory,
    corner_speed_limits,
    polyline_distance,
    polyline_distance_naive,
    resample,
)
from octopilot.flight.frames import enu_to_ned, ned_to_enu
from octopilot.flight.mission import TRACKING_ERROR_BOUND
from octopilot.occupancy import OccupancyMap

# a wall at x 1.5..1.7 with a 1 m door at y -0.5..0.5
DOOR_BOXES = [(1.5, 1.7, -3, -0.5, 0, 3), (1.5, 1.7, 0.5, 3, 0, 3)]
DOOR_PATH = np.array([[0, -1.5, 1.0], [1.0, 0, 1.0], [2.2, 0, 1.0], [4, 1.5, 1.5]])
# 3 m east, a right angle, 3 m north, at 1 m
RIGHT_ANGLE = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [3.0, 3.0, 1.0]])
# what the right angle test holds the feed-forward flight to; position-only setpoints leave
# the path by 0.12 m there (the vehicle trails them by v / MPC_XY_P and cuts the corner)
CORNER_BOUND = 0.08


@pytest.fixture(scope="module")
def door():
    m = OccupancyMap.from_boxes(DOOR_BOXES, resolution=0.1, bounds=[-1, 5, -3, 3, 0, 3])
    return CollisionChecker(m, 0.3)


@pytest.fixture(scope="module")
def empty():
    m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[-1, 5, -1, 5, 0, 3])
    return CollisionChecker(m, 0.3)


def test_polyline_distance_matches_naive_twin():
    rng = np.random.default_rng(0)
    line = rng.uniform(-3, 3, (7, 3))
    pts = rng.uniform(-4, 4, (300, 3))
    np.testing.assert_allclose(polyline_distance(pts, line), polyline_distance_naive(pts, line),
                               atol=1e-12)
    # chunking must not change anything
    np.testing.assert_allclose(polyline_distance(pts, line, chunk=1),
                               polyline_distance_naive(pts, line), atol=1e-12)


def test_polyline_distance_known_values():
    line = [[0, 0, 0], [2, 0, 0], [2, 2, 0]]
    d = polyline_distance([[1, 1, 0], [3, 3, 0], [-1, 0, 0], [2, 1, 4]], line)
    np.testing.assert_allclose(d, [1.0, np.sqrt(2), 1.0, 4.0])


def test_resample_spacing():
    out = resample([[0, 0, 0], [1, 0, 0], [1, 1, 0]], 0.3)
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert gaps.max() <= 0.3 + 1e-12
    assert [0, 0, 0] in out.tolist() and [1, 0, 0] in out.tolist()


def test_trajectory_has_takeoff_column_and_landing_column(door):
    tr = build_trajectory(DOOR_PATH, door, takeoff=[0, -1.5, 0])
    assert tr.points[0].tolist() == [0, -1.5, 0]
    assert tr.points[tr.path_start].tolist() == DOOR_PATH[0].tolist()
    np.testing.assert_array_equal(tr.points[tr.path_start:], DOOR_PATH)
    assert tr.landing.tolist() == [[4, 1.5, 1.5], [4, 1.5, 0.0]]
    assert tr.vertex_speed[-1] == 0.0
    # the right-angle corner at the top of the column is slower than the gentle bends
    assert tr.vertex_speed[1] < tr.vertex_speed[2] <= 1.0


def test_colliding_path_is_refused(door):
    through_wall = np.array([[0, -1.5, 1.0], [4, -1.5, 1.0]])
    with pytest.raises(FlightPlanError, match="segment 0"):
        build_trajectory(through_wall, door, takeoff=[0, -1.5, 0])


def test_blocked_takeoff_column_is_refused():
    # a shelf at z 0.4..0.5 under the path start
    m = OccupancyMap.from_boxes([(-0.5, 0.5, -0.5, 0.5, 0.4, 0.5)], resolution=0.1,
                                bounds=[-2, 3, -2, 2, 0, 3])
    chk = CollisionChecker(m, 0.3)
    with pytest.raises(FlightPlanError, match="take-off column"):
        build_trajectory([[0, 0, 1.2], [2, 0, 1.2]], chk, takeoff=[0, 0, 0])
    # the same shelf under the goal is where the vehicle lands (PX4's land detector stops it
    # there): its column runs from the shelf's top, the radius and half a cell above it
    tr = build_trajectory([[2, 0, 1.2], [0, 0, 1.2]], chk, takeoff=[2, 0, 0])
    np.testing.assert_allclose(tr.landing, [[0, 0, 1.2], [0, 0, 0.5]], atol=1e-9)


def test_landing_on_an_obstacle_top_and_a_blocked_landing_column():
    # a box z 0..1 below the goal: the landing column ends on its top, not at z = 0
    m = OccupancyMap.from_boxes([(1.5, 2.5, -0.5, 0.5, 0.0, 1.0),
                                 (-0.5, -0.2, -0.5, 0.5, 0.0, 0.6)],
                                resolution=0.1, bounds=[-2, 3, -2, 2, 0, 3])
    chk = CollisionChecker(m, 0.3)
    tr = build_trajectory([[0, -1.5, 1.5], [2, 0, 1.5]], chk, takeoff=[0, -1.5, 0])
    np.testing.assert_allclose(tr.landing, [[2, 0, 1.5], [2, 0, 1.0]], atol=1e-9)
    assert tr.verified_polyline[-1].tolist() == pytest.approx([2, 0, 1.0])
    # beside a post (x -0.5..-0.2, 0.2 m from the column, radius 0.3): refused
    with pytest.raises(FlightPlanError,
                       match=r"landing column at x 0.000, y 0.000 .*clearance down to 0.200 m"):
        build_trajectory([[2, -1.5, 1.5], [0, 0, 1.5]], chk, takeoff=[2, -1.5, 0])


def test_takeoff_point_must_be_below_start(door):
    with pytest.raises(FlightPlanError, match="not below the path start"):
        build_trajectory(DOOR_PATH, door, takeoff=[0.5, -1.5, 0])


def test_ground_in_map_leaves_radius_unverified_at_the_bottom():
    # a floor slab z 0..0.1: the vehicle stands on it, the column is checked from 0.1 + radius
    m = OccupancyMap.from_boxes([(-2, 3, -2, 2, 0.0, 0.1)], resolution=0.1,
                                bounds=[-2, 3, -2, 2, 0, 3])
    chk = CollisionChecker(m, 0.3)
    assert not chk.point_free([0, 0, 0.1])
    tr = build_trajectory([[0, 0, 1.0], [2, 0, 1.0]], chk, takeoff=[0, 0, 0.1])
    assert tr.points[0].tolist() == [0, 0, 0.1]
    with pytest.raises(FlightPlanError, match="take-off column"):
        build_trajectory([[0, 0, 1.0], [2, 0, 1.0]], chk, takeoff=[0, 0, 0.1],
                         ground_clearance=0.0)


def _fly_model(tr, speed, follower_dt=0.05, physics_dt=1 / 250, feedforward=True,
               chord_tolerance=0.05):
    """The follower at 20 Hz against the sim's multirotor model, positions every step;
    position + velocity feed-forward setpoints, or position only."""
    origin = tr.points[0]
    f = SetpointFollower(tr, speed=speed, chord_tolerance=chord_tolerance)
    veh = MulticopterModel()
    sp = enu_to_ned(f.setpoint, origin)[0]
    vel = np.zeros(3) if feedforward else None
    track, sps = [], []
    n_sub = round(follower_dt / physics_dt)
    for _ in range(int(120 / follower_dt)):
        for _ in range(n_sub):
            veh.step(physics_dt, sp, velocity=vel)
            track.append(ned_to_enu(veh.pos, origin)[0])
        pos = track[-1]
        if f.reached(pos, ned_to_enu(veh.vel)[0]):
            break
        world = f.step(pos, follower_dt)
        sps.append(world)
        sp = enu_to_ned(world, origin)[0]
        if feedforward:
            vel = enu_to_ned(f.velocity)[0]
    return f, np.array(track), np.array(sps)


@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0])
def test_follower_tracks_within_the_stated_bound(door, speed):
    tr = build_trajectory(DOOR_PATH, door, takeoff=[0, -1.5, 0], speed=speed)
    f, track, sps = _fly_model(tr, speed)
    assert f.reached(track[-1])
    assert np.linalg.norm(track[-1] - DOOR_PATH[-1]) <= 0.1
    dev = polyline_distance(track, tr.verified_polyline)
    assert dev.max() <= TRACKING_ERROR_BOUND
    assert door.clearance(track).min() >= door.radius - TRACKING_ERROR_BOUND
    # every setpoint is on the verified polyline
    assert polyline_distance(sps, tr.points).max() <= 1e-9
    # and they advance monotonically along it, never faster than commanded
    step = np.linalg.norm(np.diff(sps, axis=0), axis=1)
    assert step.max() <= speed * 0.05 + 1e-9


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_feedforward_holds_a_right_angle(empty, speed):
    tr = build_trajectory(RIGHT_ANGLE, empty, takeoff=[0, 0, 0], speed=speed)
    f, track, _ = _fly_model(tr, speed)
    assert f.reached(track[-1])
    assert polyline_distance(track, tr.verified_polyline).max() <= CORNER_BOUND


def test_position_only_setpoints_cut_the_right_angle(empty):
    # the same flight without the feed-forward, and without the chord rule that holds the
    # setpoint back at corners, breaks the bound the test above holds
    tr = build_trajectory(RIGHT_ANGLE, empty, takeoff=[0, 0, 0], speed=1.0)
    _, track, _ = _fly_model(tr, 1.0, feedforward=False, chord_tolerance=None)
    assert polyline_distance(track, tr.verified_polyline).max() > CORNER_BOUND + 0.02


def test_chord_rule_keeps_a_lagging_vehicle_round_the_corner(empty):
    # position-only setpoints trail by v / MPC_XY_P: the chord rule still holds the corner
    tr = build_trajectory(RIGHT_ANGLE, empty, takeoff=[0, 0, 0], speed=1.0)
    _, free_track, _ = _fly_model(tr, 1.0, feedforward=False, chord_tolerance=None)
    _, held_track, sps = _fly_model(tr, 1.0, feedforward=False, chord_tolerance=0.05)
    line = tr.verified_polyline
    assert polyline_distance(held_track, line).max() < \
        polyline_distance(free_track, line).max() - 0.01
    assert polyline_distance(sps, tr.points).max() <= 1e-9


def test_chord_reach_stops_short_of_cutting_a_corner():
    m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[-1, 5, -1, 5, 0, 2])
    tr = build_trajectory(RIGHT_ANGLE, CollisionChecker(m, 0.2), takeoff=[0, 0, 0])
    s0 = tr.arc[1] + 1.0  # 1 m along the first leg, 2 m before the corner
    # on a straight stretch the chord reaches as far as asked
    assert tr.chord_reach(s0, s0 + 1.5, 0.05) == pytest.approx(s0 + 1.5)
    # across the corner: the chord from 1 m before it may end only a little past it
    s1 = tr.arc[2] - 1.0
    reach = tr.chord_reach(s1, s1 + 2.0, 0.05)
    assert tr.arc[2] < reach < tr.arc[2] + 0.06
    a, b, c = tr.point_at(s1), tr.point_at(reach), tr.points[2]
    ab = b - a
    t = float((c - a) @ ab / (ab @ ab))
    assert np.linalg.norm(c - (a + t * ab)) <= 0.05 + 1e-6


def test_corner_speed_limits_known_values():
    tol, lag = 0.05, 1 / 1.8
    # a right angle: 0.45 * lag * v * sin(90 deg) = tol
    v = corner_speed_limits(RIGHT_ANGLE, 1.0, tol, velocity_lag=lag)
    assert v[0] == 1.0 and v[-1] == 0.0
    assert v[1] == pytest.approx(tol / (0.45 * lag), rel=2e-3)
    # gentler turns are faster, beyond a right angle no faster than a right angle
    th = np.radians([30, 60, 120, 170])
    lims = [corner_speed_limits([[0, 0, 0], [3, 0, 0], [3 + 3 * np.cos(t), 3 * np.sin(t), 0]],
                                1.0, tol, velocity_lag=lag)[1] for t in th]
    assert lims[0] > lims[1] > v[1]
    assert lims[2] == pytest.approx(v[1], rel=2e-3) and lims[3] == pytest.approx(v[1], rel=2e-3)
    # a straight line is not a corner; the speed never exceeds the cruise speed
    straight = corner_speed_limits([[0, 0, 0], [1, 0, 0], [2, 0, 0]], 0.7, tol)
    assert straight.tolist() == [0.7, 0.7, 0.0]


def test_a_rounded_corner_counts_as_one_corner():
    # a right angle rounded into nine 10-degree vertices 0.05 m apart: each vertex alone is a
    # gentle turn, the bend as a whole is a right angle
    r, n = 0.3, 9
    ang = np.linspace(-np.pi / 2, 0.0, n + 1)
    arc = np.stack([3 + r * np.cos(ang), r + r * np.sin(ang), np.zeros(n + 1)], axis=1)
    pts = np.vstack([[0, 0, 0], arc, [3.3, 3, 0]])
    lone = corner_speed_limits([[0, 0, 0], [3, 0, 0], [3 + 3 * np.cos(np.radians(10)),
                                                        3 * np.sin(np.radians(10)), 0]], 1.0,
                               0.04)[1]
    rounded = corner_speed_limits(pts, 1.0, 0.04)[1:-1]
    assert rounded.max() < 0.6 * lone


def test_feedforward_velocity(empty):
    tr = build_trajectory(RIGHT_ANGLE, empty, takeoff=[0, 0, 0], speed=1.0)
    f = SetpointFollower(tr, speed=1.0)
    ff0 = f.velocity  # on the ground, about to climb: up by tau_z * accel
    assert ff0[:2].tolist() == [0.0, 0.0] and ff0[2] == pytest.approx(0.25)
    seen = []
    while not f.at_end:
        f.step(f.setpoint, 0.05)  # the vehicle keeps up
        seen.append((f.s, f.v, f.velocity))
    assert f.velocity.tolist() == [0.0, 0.0, 0.0]  # at the goal
    s = np.array([x[0] for x in seen])
    v = np.array([x[1] for x in seen])
    ff = np.array([x[2] for x in seen])
    # cruising along the first leg (arc 1..4 m): the setpoint's velocity, east
    cruise = (s > 2.0) & (s < 2.5) & np.isclose(v, 1.0)
    assert cruise.any()
    np.testing.assert_allclose(ff[cruise], [[1.0, 0.0, 0.0]] * int(cruise.sum()), atol=1e-9)
    # braking for the corner: the feed-forward leads the setpoint's speed down by tau * decel
    braking = (s > 3.0) & (s < 3.7) & (v < 0.95) & (v > 0.4)
    assert braking.any()
    np.testing.assert_allclose(ff[braking, 0], v[braking] - 1 / 1.8, atol=0.02)
    # turning: within tau of the vertex (arc 4) it already points north; the setpoint does not
    before = (s > 3.95) & (s < 4.0)
    assert before.any() and (ff[before, 1] > 0.1).all()
    assert all(tr.tangent(x)[1] == 0.0 for x in s[before])


def test_goal_is_reached_only_when_the_vehicle_settles(door):
    tr = build_trajectory(DOOR_PATH, door, takeoff=[0, -1.5, 0])
    f = SetpointFollower(tr, acceptance=0.05, settle_speed=0.05)
    f.s = tr.length
    assert f.reached(tr.goal) and f.reached(tr.goal + [0.04, 0, 0], np.zeros(3))
    assert not f.reached(tr.goal + [0.06, 0, 0])
    assert not f.reached(tr.goal, np.array([0.1, 0.0, 0.0]))  # still moving: would overshoot


def test_follower_waits_for_a_vehicle_that_falls_behind(door):
    tr = build_trajectory(DOOR_PATH, door, takeoff=[0, -1.5, 0])
    f = SetpointFollower(tr, speed=1.0, lookahead=1.0)
    for _ in range(200):  # the vehicle never leaves the ground
        f.step(tr.points[0], 0.05)
    assert f.s == pytest.approx(1.0)
    assert not f.reached(tr.points[0])
    # a waiting setpoint does not move, so neither does its feed-forward
    assert f.velocity.tolist() == [0.0, 0.0, 0.0]


def test_plan_for_flight_keeps_what_margin_the_door_allows_on_test_zone_d():
    """D's door is too narrow for 0.4 + 0.1 m: the plan falls back, then is pushed out to the
    margin wherever there is room; it stays free for the bare radius."""
    from octopilot.collision import CollisionChecker
    from octopilot.flight import plan_for_flight
    from octopilot.planners import make_planner
    from octopilot.postprocess import oversample
    from octopilot.testzone import SCENARIOS, test_zone_map

    sc = SCENARIOS["D"]
    m = test_zone_map(bounds=sc.bounds)
    res, kept = plan_for_flight(m, 0.4, sc.start, sc.goal)
    assert res and res.stats["planned_margin"] < 0.1
    chk = CollisionChecker(m, 0.4)
    assert chk.segments_free(res.path[:-1], res.path[1:], count=False).all()
    clear = chk.clearance(oversample(res.path, 0.01))
    assert 0.05 <= kept < 0.1
    assert clear.min() >= 0.4 + kept - 1e-3
    bare = make_planner("thetastar", chk).solve(sc.start, sc.goal)
    assert chk.clearance(oversample(bare.path, 0.01)).min() < 0.4 + 0.02  # it grazed
