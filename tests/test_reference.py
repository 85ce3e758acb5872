"""The slow reference: known optimal lengths on tiny maps, and its grid search against
Dijkstra's."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from octopilot.collision import CollisionChecker
from octopilot.errors import InvalidGoalError, InvalidStartError, NoPathError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import _grid_kernels as K
from octopilot.planners.reference import reference_path
from octopilot.planners.thetastar import grid_search

RES = 0.0625
R = 0.2


def wrap_length(a, b, corners, radius: float) -> float:
    """Shortest planar length from a to b around discs of ``radius`` at ``corners``, all on one
    side of the line ab: the hull of a, b and the discs, less the chord ab."""
    th = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    ring = radius * np.c_[np.cos(th), np.sin(th)]
    pts = np.vstack([[a, b], *[ring + c for c in corners]])
    return ConvexHull(pts).area - float(np.linalg.norm(np.subtract(b, a)))


def test_empty_box_is_the_straight_line():
    m = OccupancyMap.empty([0, 3, 0, 2, 0, 1], resolution=RES)
    ref = reference_path(CollisionChecker(m, R), [0.3, 0.4, 0.5], [2.6, 1.7, 0.4])
    assert ref.length == pytest.approx(np.linalg.norm([2.3, 1.3, -0.1]))
    assert len(ref.path) == 2


def test_door_known_length():
    # full-height wall x 1.875..2.125 with a door y 1.25..1.75: the shortest path from
    # (1, 0.5) to (3, 0.5) wraps the inflated top edges of the lower jamb
    boxes = [(1.875, 2.125, 0, 1.25, 0, 1), (1.875, 2.125, 1.75, 3, 0, 1)]
    m = OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])
    chk = CollisionChecker(m, R)
    ref = reference_path(chk, [1, 0.5, 0.5], [3, 0.5, 0.5])
    corners = [(1.875, 1.25), (2.125, 1.25)]
    exact = wrap_length((1, 0.5), (3, 0.5), corners, R)
    cautious = wrap_length((1, 0.5), (3, 0.5), corners, R + chk.tol)
    assert exact - 1e-6 <= ref.length <= cautious * 1.001
    assert chk.segments_free(ref.path[:-1], ref.path[1:], count=False).all()
    assert ref.length <= ref.shortcut_length <= ref.grid_length


def test_pillar_known_length():
    # a square pillar between start and goal: around two inflated corners (or over the top of
    # it is impossible: it spans the bounds' height)
    m = OccupancyMap.from_boxes([(1.5, 2.0, 0.75, 1.25, 0, 1)], resolution=RES,
                                bounds=[0, 3.5, 0, 2, 0, 1])
    chk = CollisionChecker(m, R)
    ref = reference_path(chk, [0.5, 1.0, 0.5], [3.0, 1.0, 0.5])
    corners = [(1.5, 1.25), (2.0, 1.25)]  # by symmetry either side; the upper one
    exact = wrap_length((0.5, 1.0), (3.0, 1.0), corners, R)
    cautious = wrap_length((0.5, 1.0), (3.0, 1.0), corners, R + chk.tol)
    assert exact - 1e-6 <= ref.length <= cautious * 1.001


def test_failures_raise():
    boxes = [(2.25, 3.75, 0.75, 1.0, 0, 1), (2.25, 3.75, 2.0, 2.25, 0, 1),
             (2.25, 2.5, 0.75, 2.25, 0, 1), (3.5, 3.75, 0.75, 2.25, 0, 1)]
    m = OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])
    chk = CollisionChecker(m, R)
    with pytest.raises(NoPathError):
        reference_path(chk, [0.5, 1.5, 0.5], [3.0, 1.5, 0.5])
    with pytest.raises(InvalidStartError):
        reference_path(chk, [2.4, 1.5, 0.5], [0.5, 1.5, 0.5])
    with pytest.raises(InvalidGoalError):
        reference_path(chk, [0.5, 1.5, 0.5], [9.0, 1.5, 0.5])


@st.composite
def random_query(draw):
    shape = (draw(st.integers(10, 18)), draw(st.integers(8, 14)), draw(st.integers(3, 5)))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    state = np.zeros(shape, np.uint8)
    for _ in range(draw(st.integers(0, 5))):
        lo = rng.integers(0, shape)
        hi = lo + rng.integers(1, [6, 6, shape[2] + 1])
        state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = 1
    m = OccupancyMap.from_array(state, resolution=0.1)
    chk = CollisionChecker(m, draw(st.sampled_from([0.1, 0.15])))
    pts = rng.uniform(0, np.array(shape) * 0.1, size=(40, 3))
    free = pts[chk.points_free(pts, count=False)]
    return chk, (free[:2] if len(free) >= 2 else None)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_query())
def test_grid_astar_cost_equals_dijkstra(q):
    chk, ends = q
    if ends is None:
        return
    a = grid_search(chk, *ends, theta=False, weight=1.0)
    d = grid_search(chk, *ends, theta=False, weight=0.0)
    assert a[0] == d[0]
    if a[0] == K.FOUND:
        def length(p):
            return np.linalg.norm(np.diff(p, axis=0), axis=1).sum()

        # float32 g values: equal to rounding
        assert length(a[1]) == pytest.approx(length(d[1]), rel=1e-6)
        assert a[2] <= d[2]  # the heuristic only saves expansions
