"""Setpoint schedule: verification of path and columns, the follower against the sim's
multirotor model (no network), and the vectorised track-to-path distance against its twin."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.collision import CollisionChecker
from octopilot.flight._model import MulticopterModel
from octopilot.flight.follow import (
    FlightPlanError,
    SetpointFollower,
    build_trajectory,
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


@pytest.fixture(scope="module")
def door():
    m = OccupancyMap.from_boxes(DOOR_BOXES, resolution=0.1, bounds=[-1, 5, -3, 3, 0, 3])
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
    with pytest.raises(FlightPlanError, match="landing column"):
        build_trajectory([[2, 0, 1.2], [0, 0, 1.2]], chk, takeoff=[2, 0, 0])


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


def _fly_model(tr, speed, follower_dt=0.05, physics_dt=1 / 250):
    """The follower at 20 Hz against the sim's multirotor model, positions every step."""
    origin = tr.points[0]
    f = SetpointFollower(tr, speed=speed)
    veh = MulticopterModel()
    sp = enu_to_ned(f.setpoint, origin)[0]
    track, sps = [], []
    n_sub = round(follower_dt / physics_dt)
    for _ in range(int(120 / follower_dt)):
        for _ in range(n_sub):
            veh.step(physics_dt, sp)
            track.append(ned_to_enu(veh.pos, origin)[0])
        pos = track[-1]
        if f.reached(pos):
            break
        world = f.step(pos, follower_dt)
        sps.append(world)
        sp = enu_to_ned(world, origin)[0]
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


def test_follower_waits_for_a_vehicle_that_falls_behind(door):
    tr = build_trajectory(DOOR_PATH, door, takeoff=[0, -1.5, 0])
    f = SetpointFollower(tr, speed=1.0, lookahead=1.0)
    for _ in range(200):  # the vehicle never leaves the ground
        f.step(tr.points[0], 0.05)
    assert f.s == pytest.approx(1.0)
    assert not f.reached(tr.points[0])
