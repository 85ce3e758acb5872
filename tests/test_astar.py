"""``astar``: the study's lattice A* on tiny maps with known answers, its kernel against its
plain twin, and properties over random maps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from octopilot.collision import CollisionChecker
from octopilot.errors import InputError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import PlanStatus, make_planner
from octopilot.planners import _grid_kernels as K
from octopilot.planners.astar import _LatticeSearch, lattice_extent
from octopilot.planners.base import path_length as _length

RES = 0.125  # exact in binary: box faces fall on cell faces


def door_map(door=(1.25, 1.75)) -> OccupancyMap:
    """A full-height wall across x = 1.875..2.125 with one door (y range) in a 4 x 3 x 1 box."""
    boxes = [(1.875, 2.125, 0, door[0], 0, 1), (1.875, 2.125, door[1], 3, 0, 1)]
    return OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])


def closed_room_map() -> OccupancyMap:
    """A hollow room (walls 0.25 m) around (3, 1.5) in a 4 x 3 x 1 box, full height."""
    boxes = [(2.25, 3.75, 0.75, 1.0, 0, 1), (2.25, 3.75, 2.0, 2.25, 0, 1),
             (2.25, 2.5, 0.75, 2.25, 0, 1), (3.5, 3.75, 0.75, 2.25, 0, 1)]
    return OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])


def test_empty_box_goal_on_the_lattice_is_a_straight_run():
    m = OccupancyMap.empty([0, 3, 0, 2, 0, 1], resolution=RES)
    res = make_planner("astar", CollisionChecker(m, 0.2)).solve([0.5, 1, 0.5], [2.5, 1, 0.5])
    assert res.status is PlanStatus.SOLVED
    assert res.length == pytest.approx(2.0, abs=1e-9)
    assert res.iterations > 0 and res.map_queries > 0


def test_empty_box_known_octile_cost():
    # lattice offset (5, 2, 0): the goal is one straight step beyond node (4, 2, 0), which
    # costs 2 diagonals and 2 straight steps; the final link adds one step
    m = OccupancyMap.empty([0, 3, 0, 2, 0, 1], resolution=RES)
    res = make_planner("astar", CollisionChecker(m, 0.2)).solve([0.5, 0.5, 0.5],
                                                               [2.5, 1.3, 0.5])
    assert res.length == pytest.approx(2 * 0.4 * math.sqrt(2) + 3 * 0.4, abs=1e-9)


def test_wall_with_one_door_goes_through_the_door():
    chk = CollisionChecker(door_map(), 0.2)
    res = make_planner("astar", chk).solve([1.0, 1.5, 0.5], [3.0, 1.5, 0.5])
    assert res.length == pytest.approx(2.0, abs=1e-9)  # the lattice row y = 1.5 fits
    res = make_planner("astar", chk).solve([1.0, 0.5, 0.5], [3.0, 0.5, 0.5])
    assert res.status is PlanStatus.SOLVED
    crossing = res.path[np.argmin(np.abs(res.path[:, 0] - 2.0))]
    assert 1.25 + 0.2 <= crossing[1] <= 1.75 - 0.2
    assert chk.segments_free(res.path[:-1], res.path[1:], count=False).all()


def test_a_door_between_lattice_rows_needs_the_finer_lattice():
    # door 1.25..2.0: a 0.25 m ball passes for y in [1.5, 1.75] (a little less, as segment
    # checks are up to a quarter cell cautious); the 0.4 m rows from y = 0.3 are at 1.5 and
    # 1.9, the 0.2 m rows include 1.7
    chk = CollisionChecker(door_map((1.25, 2.0)), 0.25)
    start, goal = [1.0, 0.3, 0.5], [3.0, 0.3, 0.5]
    study = make_planner("astar", chk, retry_step=None).solve(start, goal)
    assert study.status is PlanStatus.NO_PATH
    res = make_planner("astar", chk, retry_step=0.2).solve(start, goal)
    assert res.status is PlanStatus.SOLVED
    assert res.stats["steps_tried"] == [0.4, 0.2]
    assert res.iterations > study.iterations  # both searches counted


def test_enclosed_goal_is_no_path_and_start_in_collision_is_invalid_start():
    chk = CollisionChecker(closed_room_map(), 0.2)
    res = make_planner("astar", chk).solve([0.5, 1.5, 0.5], [3.0, 1.5, 0.5])
    assert res.status is PlanStatus.NO_PATH and "no collision-free path" in res.message
    res = make_planner("astar", chk).solve([2.4, 1.5, 0.5], [0.5, 0.5, 0.5])
    assert res.status is PlanStatus.INVALID_START


def test_iteration_limit_is_a_timeout():
    chk = CollisionChecker(door_map(), 0.2)
    res = make_planner("astar", chk).solve([1.0, 0.5, 0.5], [3.0, 0.5, 0.5], max_iterations=3)
    assert res.status is PlanStatus.TIMEOUT
    assert res.iterations == 3


@pytest.mark.parametrize("bad", [0, -1, float("nan"), "x"])
@pytest.mark.parametrize("option", ["step", "retry_step"])
def test_bad_step_is_one_clear_error(bad, option):
    chk = CollisionChecker(door_map(), 0.2)
    with pytest.raises(InputError, match=option):
        make_planner("astar", chk, **{option: bad})


def test_heap_pops_in_key_then_push_order():
    heap = K.new_heap(64)
    rng = np.random.default_rng(0)
    keys = rng.integers(0, 5, 40).astype(float)
    size = 0
    for t, f in enumerate(keys):
        size = K.heap_push(*heap, size, f, t, t, -1, 0.0)
    out = []
    while size:
        out.append((heap[0][0], heap[1][0]))
        size = K.heap_pop(*heap, size)
    assert out == sorted(zip(keys.tolist(), range(40), strict=True))


# -- random maps: kernel against twin, properties -------------------------------------------

@st.composite
def random_query(draw):
    res = 0.1
    shape = (draw(st.integers(12, 20)), draw(st.integers(10, 16)), draw(st.integers(3, 6)))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    state = np.zeros(shape, np.uint8)
    for _ in range(draw(st.integers(0, 5))):
        lo = rng.integers(0, shape)
        hi = lo + rng.integers(1, [6, 6, shape[2] + 1])
        state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = 1
    m = OccupancyMap.from_array(state, resolution=res)
    radius = draw(st.sampled_from([0.1, 0.15, 0.2]))
    chk = CollisionChecker(m, radius)
    ext = np.array(shape) * res
    pts = rng.uniform(0, ext, size=(40, 3))
    free = pts[chk.points_free(pts, count=False)]
    if len(free) < 2:
        return chk, None, None
    return chk, free[0], free[1]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_query(), st.sampled_from([0.2, 0.3]))
def test_kernel_equals_plain_twin(q, step):
    chk, s, g = q
    if s is None:
        return
    b = chk.map.bounds
    imin, dims = lattice_extent(s, b[0], b[1], step)
    status, path, iters, segs, points = K.lattice_astar_py(chk.geom, s, g, step, imin, dims)
    res = make_planner("astar", chk, step=step, retry_step=None, goal_probe=False).solve(s, g)
    probed = make_planner("astar", chk, step=step, retry_step=None).solve(s, g)
    # the goal-side probe may only skip a doomed search: same status, same path
    assert probed.status is res.status
    np.testing.assert_array_equal(probed.path, res.path)
    if status == K.FOUND:
        assert res.status is PlanStatus.SOLVED
        np.testing.assert_array_equal(res.path, path)
        assert res.iterations == iters
        assert res.map_queries == segs + points
        # properties: free (the base re-verified it too), never shorter than the straight line
        assert chk.segments_free(res.path[:-1], res.path[1:], count=False).all()
        assert res.length >= np.linalg.norm(g - s) - 1e-9
    else:
        assert res.status is PlanStatus.NO_PATH
        assert res.iterations == iters
    # the retry lattice's tighter heuristic, kernel against twin
    status, path, iters, segs, points = K.lattice_astar_py(chk.geom, s, g, step, imin, dims,
                                                           octile=True)
    fine = _LatticeSearch(chk, s, g, step, octile=True)
    assert fine.advance(10**9, 10**9) == status
    assert (fine.iterations, fine.queries) == (iters, segs + points)
    if status == K.FOUND:
        np.testing.assert_array_equal(fine.path(), path)
        assert _length(path) == pytest.approx(res.length, abs=1e-9)  # both optimal


def test_lattice_nodes_on_the_faces_stay_inside_the_bounds():
    """0 + 3 * 0.1 rounds past 0.3: the node on the face must still count as inside."""
    m = OccupancyMap.empty([0, 0.3, 0, 0.3, 0, 0.3], resolution=0.1)
    res = make_planner("astar", CollisionChecker(m, 0.01), step=0.1,
                       retry_step=None).solve([0, 0, 0], [0.3, 0.3, 0.3])
    assert res.status is PlanStatus.SOLVED


def test_too_large_retry_lattice_is_skipped_not_raised():
    enc = [(40, 45, 40, 40.5, 0, 10), (40, 45, 44.5, 45, 0, 10), (40, 40.5, 40, 45, 0, 10),
           (44.5, 45, 40, 45, 0, 10), (40, 45, 40, 45, 9.5, 10), (40, 45, 40, 45, 0, 0.5)]
    m = OccupancyMap.from_boxes(enc, resolution=0.5, bounds=[0, 60, 0, 60, 0, 15])
    res = make_planner("astar", CollisionChecker(m, 0.4)).solve([5, 5, 5], [42.5, 42.5, 5])
    assert res.status is PlanStatus.NO_PATH and "not tried" in res.message


def test_goal_probe_ends_a_doomed_search_early():
    """The goal sealed in a box: the reverse probe proves it from inside, in few expansions."""
    box = [(2.0, 3.6, -0.8, 0.8, 0.0, 0.2), (2.0, 3.6, -0.8, 0.8, 1.8, 2.0),
           (2.0, 2.2, -0.8, 0.8, 0.0, 2.0), (3.4, 3.6, -0.8, 0.8, 0.0, 2.0),
           (2.0, 3.6, -0.8, -0.6, 0.0, 2.0), (2.0, 3.6, 0.6, 0.8, 0.0, 2.0)]
    m = OccupancyMap.from_boxes(box, resolution=0.1, bounds=[-2, 4, -2, 2, 0, 2])
    chk = CollisionChecker(m, 0.2)
    probed = make_planner("astar", chk, retry_step=None).solve([-1, 0, 1], [2.8, 0, 1])
    plain = make_planner("astar", chk, retry_step=None, goal_probe=False).solve(
        [-1, 0, 1], [2.8, 0, 1])
    assert probed.status is plain.status is PlanStatus.NO_PATH
    assert probed.stats["goal_side_sealed"] and probed.iterations < plain.iterations


def _eager_lattice_cost(chk, s, g, step):
    """The optimal lattice cost by Dijkstra over every edge, each checked up front (scipy)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    b = chk.map.bounds
    imin, dims = lattice_extent(s, b[0], b[1], step)
    ijk = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    pts = s + (imin + ijk) * step
    free = chk.points_free(pts, count=False)
    flat = np.ravel_multi_index(ijk.T, dims)
    rows, cols, w = [], [], []
    for off, length in zip(K.OFFS26, K.OFFLEN26, strict=True):
        nb = ijk + off
        ok = free & np.all((nb >= 0) & (nb < dims), axis=1)
        src = np.flatnonzero(ok)
        dst = np.ravel_multi_index(nb[src].T, dims)
        keep = free[dst]
        src, dst = src[keep], dst[keep]
        good = chk.segments_free(pts[src], pts[dst], count=False)
        rows += [flat[src[good]]]
        cols += [dst[good]]
        w += [np.full(good.sum(), step * length)]
    n = len(pts)
    near = free & (np.linalg.norm(pts - g, axis=1) <= step * (1 + 1e-9))
    near &= chk.segments_free(pts, np.broadcast_to(g, pts.shape), count=False)
    rows += [np.flatnonzero(near)]
    cols += [np.full(near.sum(), n)]
    w += [np.linalg.norm(pts[near] - g, axis=1)]
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(n + 1, n + 1)).tocsr()
    s_flat = int(np.ravel_multi_index(-imin, dims))
    return float(dijkstra(graph, indices=s_flat)[n])


def test_lazy_offers_keep_the_optimal_lattice_cost_when_edges_fail():
    """One live offer per node, repaired when its edge fails, must still find the optimum.

    Slabs 0.3 m thick at random between lattice rows: nodes are free but many diagonal edges
    clip a slab's edge, so offers fail and get repaired. Checked against Dijkstra over every
    edge, and the test asserts that failures did happen."""
    failures = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        boxes = []
        for _ in range(6):
            x, y = rng.uniform(0.5, 3.0), rng.uniform(0.0, 2.5)
            boxes.append((x, x + 0.3, y, y + rng.uniform(0.4, 1.5), 0, 1))
        m = OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])
        chk = CollisionChecker(m, 0.15)
        s, g = np.array([0.2, 0.2, 0.5]), np.array([3.8, 2.8, 0.5])
        if not (chk.point_free(s, count=False) and chk.point_free(g, count=False)):
            continue
        res = make_planner("astar", chk, step=0.25, retry_step=None,
                           goal_probe=False).solve(s, g)
        tight = _LatticeSearch(chk, s, g, 0.25, octile=True)
        code = tight.advance(10**9, 10**9)
        best = _eager_lattice_cost(chk, s, g, 0.25)
        if math.isinf(best):
            assert res.status is PlanStatus.NO_PATH and code == K.EXHAUSTED
            continue
        assert res.status is PlanStatus.SOLVED and code == K.FOUND
        assert res.length == pytest.approx(best, abs=1e-9)
        assert _length(tight.path()) == pytest.approx(best, abs=1e-9)
        failures += res.stats["segment_checks"] - res.iterations
    assert failures > 0
