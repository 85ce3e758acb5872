"""Path metrics of the benchmark: known answers on hand-built paths, properties on random ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from octopilot.bench.metrics import (
    min_clearance,
    path_length,
    relative_length,
    sample_path,
    turn_angles_deg,
    waypoint_distances,
)
from octopilot.collision import CollisionChecker, clearance_naive
from octopilot.errors import InputError
from octopilot.occupancy import OccupancyMap


def test_square_corner_is_ninety_degrees():
    path = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    assert turn_angles_deg(path) == pytest.approx([90.0])
    assert waypoint_distances(path) == pytest.approx([1.0, 1.0])
    assert relative_length(path) == pytest.approx(2 / math.sqrt(2) - 1)


def test_straight_path_has_zero_turns_and_zero_relative_length():
    path = np.array([[0, 0, 1], [1, 1, 1], [3, 3, 1]], float)
    assert turn_angles_deg(path) == pytest.approx([0.0], abs=1e-6)
    assert relative_length(path) == pytest.approx(0.0, abs=1e-12)


def test_reversal_is_180_and_repeated_waypoints_are_skipped():
    path = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 0], [1, 0, 0]], float)
    assert turn_angles_deg(path) == pytest.approx([180.0])
    assert waypoint_distances(path) == pytest.approx([2.0, 0.0, 1.0])
    # length 3 over straight 1
    assert relative_length(path) == pytest.approx(2.0)


def test_3d_turn_angle():
    path = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 1]], float)
    assert turn_angles_deg(path) == pytest.approx([45.0])


def test_degenerate_paths():
    assert turn_angles_deg(np.zeros((2, 3))) == []
    assert waypoint_distances(np.zeros((1, 3))) == []
    assert relative_length(np.zeros((1, 3))) is None
    assert relative_length(np.array([[1, 1, 1], [2, 2, 2], [1, 1, 1]], float)) is None
    with pytest.raises(InputError):
        turn_angles_deg([[0, 0], [1, 1]])


def test_sample_path_spacing_and_endpoints():
    path = np.array([[0, 0, 0], [1, 0, 0], [1, 0.5, 0]], float)
    pts = sample_path(path, 0.3)
    assert np.allclose(pts[0], path[0]) and np.allclose(pts[-1], path[-1])
    for w in path:  # every waypoint is sampled
        assert np.min(np.linalg.norm(pts - w, axis=1)) < 1e-12
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert gaps.max() <= 0.3 + 1e-12
    with pytest.raises(InputError):
        sample_path(path, 0.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(2, 8), st.just(3)),
              elements=st.floats(-10, 10, allow_nan=False)),
       st.floats(0.05, 2.0))
def test_properties_on_random_paths(path, spacing):
    d = waypoint_distances(path)
    assert len(d) == len(path) - 1
    assert sum(d) == pytest.approx(path_length(path))
    angles = turn_angles_deg(path)
    assert all(0.0 <= a <= 180.0 for a in angles)
    assert len(angles) <= max(len(path) - 2, 0)
    rel = relative_length(path)
    if rel is not None:
        assert rel >= -1e-9  # a path is never shorter than the straight line
    pts = sample_path(path, spacing)
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= spacing + 1e-9


def test_min_clearance_matches_brute_force():
    m = OccupancyMap.from_boxes([(1.0, 1.5, -1, 1, 0, 2)], resolution=0.1,
                                bounds=[-1, 3, -1.5, 1.5, 0, 2])
    chk = CollisionChecker(m, 0.3)
    # passes the wall's south face at y = -1.0 from y = -1.4: clearance 0.4 at x in [1, 1.5]
    path = np.array([[0, -1.4, 1], [2.5, -1.4, 1]], float)
    c = min_clearance(path, chk, spacing=0.01)
    assert c == pytest.approx(0.4, abs=1e-9)
    pts = sample_path(path, 0.01)
    assert c == pytest.approx(float(clearance_naive(m, pts).min()), abs=1e-9)
    # a path into the wall touches it
    assert min_clearance(np.array([[0, 0, 1], [1.2, 0, 1]]), chk) == pytest.approx(0.0)
    assert min_clearance(np.zeros((0, 3)), chk) is None
