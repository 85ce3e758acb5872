"""The collision checker: known answers, brute-force properties, kernels against twins."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from octopilot import FREE, OCCUPIED, UNKNOWN, CollisionChecker, OccupancyMap
from octopilot.collision import (
    clearance_naive,
    segment_min_distance_naive,
)
from octopilot.errors import InputError

RES = 0.1


def wall_with_door(door=(1.0, 2.03)):
    """A wall at x 2.0..2.2 across y 0..4, z 0..2, with a door y door[0]..door[1]."""
    boxes = [(2.0, 2.2, 0.0, door[0], 0.0, 2.0), (2.0, 2.2, door[1], 4.0, 0.0, 2.0)]
    return OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 4, 0, 2])


def test_known_point_answers():
    m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=RES, bounds=[-2, 4, -2, 2, 0, 2])
    chk = CollisionChecker(m, 0.4)
    need = 0.4 + chk.tol  # free points keep the quarter-cell margin
    assert chk.point_free([1 - need - 1e-6, 0, 1])
    assert not chk.point_free([1 - need + 1e-6, 0, 1])
    assert chk.clearance([[0.6, 0, 1]])[0] == pytest.approx(0.4)  # exact distance
    # the corner edge of the box at (1, 1): distance along the diagonal
    d = need / np.sqrt(2)
    assert chk.point_free([1 - d - 1e-6, 1 + d + 1e-6, 1])
    assert not chk.point_free([1 - d + 1e-3, 1 + d - 1e-3, 1])
    assert not chk.point_free([1.5, 0, 1])  # inside
    assert not chk.point_free([-2.01, 0, 1])  # outside the bounds
    assert chk.clearance([[0.0, 0, 1]])[0] == pytest.approx(1.0)


def test_door_passable_wall_not():
    # a 1.03 m door leaves 0.23 m of play to a 0.4 m vehicle
    m = wall_with_door()
    chk = CollisionChecker(m, 0.4)
    mid = 0.5 * (1.0 + 2.1)  # door cells: y 1.0..2.1 after snapping outward to 2.0 and 2.1
    assert chk.segment_free([1, 1.55, 1], [3, 1.55, 1])
    assert not chk.segment_free([1, 0.5, 1], [3, 0.5, 1])
    assert not chk.segment_free([1, 1.3, 1.0], [3, 1.3, 1.0])  # 0.3 m from the jamb
    assert chk.point_free([2.1, mid, 1])


def test_door_of_the_study_is_passable_at_its_resolution():
    from octopilot.testzone import DOORS, test_zone_map

    chk = CollisionChecker(test_zone_map(), 0.4)
    for name, (c, axis) in DOORS.items():
        a, b = np.array(c, float), np.array(c, float)
        k = 0 if axis == "x" else 1
        a[k] -= 1.0
        b[k] += 1.0
        assert chk.segment_free(a, b), name


def test_segment_tolerance_is_a_quarter_cell():
    m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=RES, bounds=[-2, 4, -2, 2, 0, 2])
    chk = CollisionChecker(m, 0.4)
    assert chk.tol == pytest.approx(RES / 4)
    # passing the face at r + tol is free, at r - 1 mm is not
    x = 1 - 0.4 - chk.tol - 1e-6
    assert chk.segment_free([x, -1.8, 1], [x, 1.8, 1])
    x = 1 - 0.4 + 1e-3
    assert not chk.segment_free([x, -1.8, 1], [x, 1.8, 1])


def test_every_free_point_can_start_a_segment():
    """A start just outside r + tol is free and segments leave it in every direction that
    moves away; the reverse direction agrees (no start is free but unable to move)."""
    m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=RES, bounds=[-2, 4, -2, 2, 0, 2])
    chk = CollisionChecker(m, 0.4)
    a = np.array([1 - 0.4 - chk.tol - 1e-4, 0, 1])
    assert chk.point_free(a)
    for b in ([-1, 0, 1], [-1, 1.5, 1], [0.5, -1.8, 1.5]):
        assert chk.segment_free(a, b) and chk.segment_free(b, a)


def test_counts_queries():
    chk = CollisionChecker(wall_with_door(), 0.4)
    chk.point_free([1, 1, 1])
    chk.points_free(np.zeros((5, 3)) + 1)
    chk.segments_free(np.ones((3, 3)), np.ones((3, 3)) * 1.5)
    chk.segment_free([1, 1, 1], [1, 2, 1], count=False)
    assert (chk.point_queries, chk.segment_queries, chk.queries) == (6, 3, 9)
    chk.reset_counts()
    assert chk.queries == 0


def test_input_validation():
    m = wall_with_door()
    with pytest.raises(InputError, match="radius"):
        CollisionChecker(m, 0)
    with pytest.raises(InputError, match="radius"):
        CollisionChecker(m, -1)
    chk = CollisionChecker(m, 0.4)
    with pytest.raises(InputError, match="finite"):
        chk.point_free([np.nan, 1, 1])
    with pytest.raises(InputError, match="3 coordinates"):
        chk.point_free([1, 1])
    with pytest.raises(InputError, match="same shape"):
        chk.segments_free(np.zeros((2, 3)), np.zeros((3, 3)))


def test_unknown_policy():
    s = np.full((20, 20, 10), FREE, np.uint8)
    s[10:, :, :] = UNKNOWN
    free = OccupancyMap.from_array(s, resolution=RES)
    occ = free.with_unknown("occupied")
    p = [0.8, 1.0, 0.5]
    assert CollisionChecker(free, 0.3).point_free(p)
    assert not CollisionChecker(occ, 0.3).point_free(p)
    # with unknown occupied the outside of the grid is blocked too, at its exact distance
    empty = OccupancyMap.empty([0, 1, 0, 1, 0, 1], resolution=RES, unknown="occupied")
    assert CollisionChecker(empty, 0.2).clearance([[0.3, 0.55, 0.45]])[0] == pytest.approx(0.3)
    corner = CollisionChecker(empty, 0.2).clearance([[0.13, 0.14, 0.9]])[0]
    assert corner == pytest.approx(0.1)
    assert not CollisionChecker(occ, 0.3).point_free([0.1, 1.0, 0.5])
    assert CollisionChecker(free, 0.3).point_free([0.1, 1.0, 0.5])


# -- properties against brute force ---------------------------------------------------------

@st.composite
def random_maps(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(6, 14, size=3))
    density = draw(st.sampled_from([0.01, 0.03, 0.08]))
    s = np.where(rng.random(shape) < density, OCCUPIED, FREE).astype(np.uint8)
    res = draw(st.sampled_from([0.05, 0.068, 0.1]))
    m = OccupancyMap.from_array(s, resolution=res, origin=(0.0, 0.0, 0.0))
    radius = draw(st.sampled_from([0.07, 0.15, 0.25]))
    return m, radius, rng


SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(random_maps())
def test_points_agree_with_brute_force(args):
    m, radius, rng = args
    chk = CollisionChecker(m, radius)
    hi = np.array(m.shape) * m.resolution
    pts = rng.random((300, 3)) * hi
    free = chk.points_free(pts)
    d = clearance_naive(m, pts)
    np.testing.assert_array_equal(free, d >= radius + chk.tol)
    exact = chk.clearance(pts)
    small = d < chk.clearance_range
    np.testing.assert_allclose(exact[small], d[small], atol=1e-9)
    assert np.all(exact[~small] >= chk.clearance_range - 1e-9)


@SETTINGS
@given(random_maps())
def test_segments_are_conservative_and_tight(args):
    m, radius, rng = args
    chk = CollisionChecker(m, radius)
    hi = np.array(m.shape) * m.resolution
    a = rng.random((40, 3)) * hi
    b = a + rng.normal(scale=0.3, size=(40, 3))
    b = np.clip(b, 0, hi)
    free = chk.segments_free(a, b)
    for i in range(len(a)):
        lower, upper = segment_min_distance_naive(m, a[i], b[i])
        if free[i] and lower < radius <= upper:
            # the sampled bound is res / 40 loose: sample finer before calling it a miss
            lower, upper = segment_min_distance_naive(m, a[i], b[i], m.resolution / 4000)
        if free[i]:
            assert lower >= radius - 1e-9, (i, lower)  # never free when it comes within r
        else:
            assert lower < radius + chk.tol + 1e-9, (i, lower)  # at most tol too cautious
        assert bool(chk.segment_free(a[i], b[i])) == bool(free[i])  # single == batched


@SETTINGS
@given(random_maps())
def test_numba_kernels_match_interpreted_twins(args):
    """The compiled kernels equal their own Python source run by the interpreter."""
    from octopilot.collision import clearance_nb, point_free_nb, segment_free_nb

    m, radius, rng = args
    chk = CollisionChecker(m, radius)
    hi = np.array(m.shape) * m.resolution
    for _ in range(15):
        p = rng.random(3) * hi
        q = np.clip(p + rng.normal(scale=0.3, size=3), 0, hi)
        assert point_free_nb(chk.geom, *p) == point_free_nb.py_func(chk.geom, *p)
        assert clearance_nb(chk.geom, *p, 0.5) == pytest.approx(
            clearance_nb.py_func(chk.geom, *p, 0.5), abs=1e-12)
        assert segment_free_nb(chk.geom, *p, *q) == segment_free_nb.py_func(chk.geom, *p, *q)


@pytest.mark.parametrize("seed", [0, 1])
def test_interior_fast_path_agrees_with_brute_force(seed):
    """Points far enough from the grid's faces take the flat-index path of the kernel."""
    rng = np.random.default_rng(seed)
    s = np.where(rng.random((40, 40, 40)) < 0.02, OCCUPIED, FREE).astype(np.uint8)
    m = OccupancyMap.from_array(s, resolution=0.05)
    chk = CollisionChecker(m, 0.15, clearance_range=0.3)
    reach = chk.geom.reach
    assert reach < 15
    pts = (reach + 1 + rng.random((400, 3)) * (40 - 2 * reach - 2)) * 0.05
    d = clearance_naive(m, pts)
    got = chk.clearance(pts)
    small = d < chk.clearance_range
    assert small.sum() > 300
    np.testing.assert_allclose(got[small], d[small], atol=1e-9)
    np.testing.assert_array_equal(chk.points_free(pts), d >= 0.15 + chk.tol)


def test_points_on_the_top_faces_of_the_bounds():
    """A point on the bounds' top face belongs to the last cell, not outside the grid."""
    m = OccupancyMap.from_boxes([(1.5, 2, 0, 0.5, 0, 2)], resolution=0.1, bounds=[0, 2, 0, 2, 0, 2])
    chk = CollisionChecker(m, 0.3)
    p = np.array([[2.0, 0.86, 1.0], [1.0, 2.0, 2.0], [2.0, 2.0, 2.0]])
    d = clearance_naive(m, p)
    got = chk.clearance(p)
    near = d < chk.clearance_range
    assert near[0] and not near[1:].any()
    np.testing.assert_allclose(got[near], d[near], atol=1e-9)  # exact in range
    assert np.all(got[~near] >= chk.clearance_range) and np.all(got <= d + 1e-9)  # lower bound
    np.testing.assert_array_equal(chk.points_free(p), d >= 0.3 + chk.tol)
    assert chk.point_free([2.0, 0.86, 1.0])  # 0.36 m from the box
    assert chk.segment_free([2.0, 0.9, 1.0], [2.0, 1.9, 1.0])  # along the face


def test_connectable_proves_a_door_too_narrow_and_passes_one_that_fits():
    """The flood fill's proof: a 1.0 m door (cells y 1.0..2.0, the jamb at 2.03 snapped out)
    lets a 0.4 m ball through and not a 0.6 m one, whose planner must exhaust the space to
    say so."""
    from octopilot.planners import make_planner

    m = wall_with_door()
    a, b = np.array([0.8, 2.0, 1.0]), np.array([3.2, 2.0, 1.0])
    assert CollisionChecker(m, 0.4).connectable(a, b)
    wide = CollisionChecker(m, 0.6)
    assert wide.point_free(a) and wide.point_free(b)
    assert not wide.connectable(a, b)
    assert make_planner("thetastar", wide).solve(a, b, time_limit=30).status.name == "NO_PATH"
    # the door's half width, 0.5 m, is the largest radius it proves nothing for
    assert CollisionChecker(m, 0.5).connectable(a, b)
    assert not CollisionChecker(m, 0.51).connectable(a, b)
    assert not wide.connectable(a, [9.0, 2.0, 1.0])  # out of the bounds: no path either


@SETTINGS
@given(random_maps())
def test_connectable_never_denies_a_free_segment(args):
    """Soundness: ends joined by a free straight segment are always found connectable."""
    m, radius, rng = args
    chk = CollisionChecker(m, radius)
    hi = np.array(m.shape) * m.resolution
    a, b = rng.random((60, 3)) * hi, rng.random((60, 3)) * hi
    ok = chk.segments_free(a, b)
    for p, q in zip(a[ok], b[ok], strict=True):
        assert chk.connectable(p, q)
