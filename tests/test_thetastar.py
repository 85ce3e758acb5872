"""``thetastar``: tiny maps with known answers, each kernel against its plain twin, and
properties over random maps (free paths, never longer than ``astar``'s)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import ConvexHull

from octopilot.collision import CollisionChecker
from octopilot.errors import InputError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import PlanStatus, make_planner
from octopilot.planners import _grid_kernels as K
from octopilot.planners.base import path_length
from octopilot.planners.thetastar import (
    REFINE_SCHEDULE,
    cell_levels,
    coarse_distances,
    grid_search,
    lattice_joins,
    lattice_path,
    lattice_path_py,
    refine_path,
)

RES = 0.0625  # exact in binary: box faces fall on cell faces
R = 0.2


def door_map() -> OccupancyMap:
    """A full-height wall across x = 1.875..2.125, one door at y = 1.25..1.75; 4 x 3 x 1 m."""
    boxes = [(1.875, 2.125, 0, 1.25, 0, 1), (1.875, 2.125, 1.75, 3, 0, 1)]
    return OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])


def around_jambs(radius: float) -> float:
    """Shortest length from (1, 0.5) to (3, 0.5) through the door for a disc of ``radius``:
    the upper hull of the two endpoints and the discs around the lower jamb's top edges."""
    th = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    ring = radius * np.c_[np.cos(th), np.sin(th)]
    pts = np.vstack([[1, 0.5], [3, 0.5], ring + [1.875, 1.25], ring + [2.125, 1.25]])
    return ConvexHull(pts).area - 2.0  # a 2D hull's "area" is its perimeter


def test_empty_box_is_the_straight_segment():
    m = OccupancyMap.empty([0, 3, 0, 2, 0, 1], resolution=RES)
    res = make_planner("thetastar", CollisionChecker(m, R)).solve([0.3, 0.4, 0.5],
                                                                  [2.6, 1.7, 0.4])
    assert res.status is PlanStatus.SOLVED
    assert len(res.path) == 2
    assert res.length == pytest.approx(np.linalg.norm([2.3, 1.3, -0.1]))


def test_wall_with_one_door_wraps_the_jambs_within_one_percent():
    chk = CollisionChecker(door_map(), R)
    res = make_planner("thetastar", chk).solve([1, 0.5, 0.5], [3, 0.5, 0.5])
    assert res.status is PlanStatus.SOLVED
    assert chk.segments_free(res.path[:-1], res.path[1:], count=False).all()
    # never shorter than the true shortest path for the radius; within 1% of the shortest one
    # the checker can accept (it may be a quarter cell cautious)
    assert around_jambs(R) - 1e-6 <= res.length <= 1.01 * around_jambs(R + chk.tol)
    assert res.stats["search_length"] >= res.length - 1e-9  # refinement only shortens


def test_enclosed_goal_is_no_path_and_start_in_collision_is_invalid_start():
    boxes = [(2.25, 3.75, 0.75, 1.0, 0, 1), (2.25, 3.75, 2.0, 2.25, 0, 1),
             (2.25, 2.5, 0.75, 2.25, 0, 1), (3.5, 3.75, 0.75, 2.25, 0, 1)]
    m = OccupancyMap.from_boxes(boxes, resolution=RES, bounds=[0, 4, 0, 3, 0, 1])
    chk = CollisionChecker(m, R)
    res = make_planner("thetastar", chk).solve([0.5, 1.5, 0.5], [3.0, 1.5, 0.5])
    assert res.status is PlanStatus.NO_PATH
    res = make_planner("thetastar", chk).solve([2.4, 1.5, 0.5], [0.5, 0.5, 0.5])
    assert res.status is PlanStatus.INVALID_START


def test_iteration_limit_is_a_timeout():
    chk = CollisionChecker(door_map(), R)
    res = make_planner("thetastar", chk).solve([1, 0.5, 0.5], [3, 0.5, 0.5], max_iterations=5)
    assert res.status is PlanStatus.TIMEOUT and res.iterations == 5


@pytest.mark.parametrize("opts", [{"weight": -1}, {"weight": "a"}, {"coarse": 1.5},
                                  {"coarse": -2}, {"alternate": "yes"}, {"alternate": -1},
                                  {"alternate": float("nan")}])
def test_bad_options_are_one_clear_error(opts):
    with pytest.raises(InputError, match="thetastar"):
        make_planner("thetastar", CollisionChecker(door_map(), R), **opts)


def test_levels_are_cached_per_checker():
    chk = CollisionChecker(door_map(), R)
    assert cell_levels(chk) is cell_levels(chk)
    assert cell_levels(CollisionChecker(door_map(), R)) is not cell_levels(chk)


# -- random maps ------------------------------------------------------------------------------

@st.composite
def random_query(draw):
    res = 0.1
    shape = (draw(st.integers(10, 18)), draw(st.integers(8, 14)), draw(st.integers(3, 5)))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    state = np.zeros(shape, np.uint8)
    for _ in range(draw(st.integers(0, 5))):
        lo = rng.integers(0, shape)
        hi = lo + rng.integers(1, [6, 6, shape[2] + 1])
        state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = 1
    m = OccupancyMap.from_array(state, resolution=res, origin=(-0.5, 0.2, 0.0))
    chk = CollisionChecker(m, draw(st.sampled_from([0.1, 0.15, 0.2])))
    pts = m.origin + rng.uniform(0, np.array(shape) * res, size=(40, 3))
    free = pts[chk.points_free(pts, count=False)]
    return chk, (free[:2] if len(free) >= 2 else None), rng


SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def full_levels(chk):
    lev = np.empty(chk.map.shape, np.uint8)
    K.cell_levels_nb(chk.geom, lev)
    return lev


@SETTINGS
@given(random_query())
def test_levels_kernel_equals_brute_force_twin(q):
    chk, ends, _ = q
    full = full_levels(chk)
    np.testing.assert_array_equal(full, K.cell_levels_py(chk.map, chk.radius, chk.tol))
    if ends is not None:  # the levels a search fills on its way are the same
        grid_search(chk, *ends, theta=True, weight=1.0, coarse=2)
        lazy = cell_levels(chk)
        seen = lazy != K.UNSET
        assert seen.any()
        np.testing.assert_array_equal(lazy[seen], full[seen])


@SETTINGS
@given(random_query())
def test_line_of_sight_kernel_equals_sampling_twin(q):
    chk, ends, rng = q
    lev = full_levels(chk)
    m = chk.map
    free_idx = np.argwhere(lev > 0)
    if len(free_idx) < 2:
        return
    for _ in range(10):
        a, b = m.cell_centers(free_idx[rng.integers(0, len(free_idx), 2)])
        a_cell, b_cell = bool(rng.integers(0, 2)), bool(rng.integers(0, 2))
        if not a_cell and ends is not None:
            a = ends[0]
        if not b_cell and ends is not None:
            b = ends[1]
        a_cell = a_cell or ends is None
        b_cell = b_cell or ends is None
        for strict in (False, True):
            got = K.los_nb(chk.geom, lev, *a, *b, a_cell, b_cell, strict)
            # the walk's cells lie between those the segment passes through and those it
            # touches: where both sets say the same, so does the kernel
            inner = K.los_py(chk.geom, lev, a, b, a_cell, b_cell, strict, grow=-1e-9)
            outer = K.los_py(chk.geom, lev, a, b, a_cell, b_cell, strict, grow=1e-9)
            if inner == outer:
                assert got == inner
            if got in (1, 2):  # "in sight" is never wrong
                assert chk.segment_free(a, b, count=False)


@SETTINGS
@given(random_query(), st.booleans(), st.sampled_from([0, 2]))
def test_search_kernel_equals_heapq_twin(q, theta, coarse):
    chk, ends, _ = q
    if ends is None:
        return
    s, g = ends
    code, path, iters, exact, los = grid_search(chk, s, g, theta=theta, weight=1.0,
                                                coarse=coarse)
    hfield, cres, hfloor = (coarse_distances(chk, s, g, coarse) if coarse
                            else (None, 0.0, np.inf))
    code2, path2, iters2, exact2, los2 = K.grid_search_py(
        chk.geom, full_levels(chk), s, g, theta, 1.0, hfield=hfield, cres=cres, hfloor=hfloor)
    if code2 == K.FOUND:  # the wrapper also makes the path pass the cautious checker
        path2, q, _ = K.make_checked_nb(chk.geom, path2, 8)
        exact2 += q
    assert (code, iters, exact, los) == (code2, iters2, exact2, los2)
    if code == K.FOUND:
        np.testing.assert_array_equal(path, path2)
        assert chk.segments_free(path[:-1], path[1:], count=False).all()


@SETTINGS
@given(random_query())
def test_coarse_distances_equal_scipy_dijkstra(q):
    chk, ends, _ = q
    if ends is None:
        return
    s, g = ends
    dist, cres, hfloor = coarse_distances(chk, s, g, 2, slack=1e9)  # settle everything
    assert hfloor == np.inf
    cfree = np.zeros(dist.shape, bool)
    m = chk.map
    centres = m.cell_centers(np.indices(m.shape).reshape(3, -1).T).reshape(*m.shape, 3)
    inside = np.all((centres >= m.bounds[0]) & (centres <= m.bounds[1]), axis=-1)
    maybe = inside & (m.clearance_field - m.resolution / 2 >= chk.radius)
    for ijk in np.argwhere(maybe):
        cfree[tuple(ijk // 2)] = True
    assert np.all(cfree[tuple((np.argwhere(full_levels(chk) > 0) // 2).T)])  # optimistic
    idx = np.arange(cfree.size).reshape(cfree.shape)
    rows, cols, w = [], [], []
    for off in K.OFFS26:
        lo = np.maximum(-off, 0)
        hi = np.array(cfree.shape) - np.maximum(off, 0)
        a = idx[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        b = idx[lo[0] + off[0]:hi[0] + off[0], lo[1] + off[1]:hi[1] + off[1],
                lo[2] + off[2]:hi[2] + off[2]]
        ok = cfree.ravel()[a.ravel()] & cfree.ravel()[b.ravel()]
        rows += a.ravel()[ok].tolist()
        cols += b.ravel()[ok].tolist()
        w += [cres * np.linalg.norm(off)] * int(ok.sum())
    graph = coo_matrix((w, (rows, cols)), shape=(cfree.size, cfree.size)).tocsr()
    gc = np.clip(np.floor((g - chk.map.origin) / cres).astype(int), 0, np.array(cfree.shape) - 1)
    d0 = np.linalg.norm(g - (chk.map.origin + (gc + 0.5) * cres))
    want = d0 + dijkstra(graph, indices=idx[tuple(gc)])
    np.testing.assert_allclose(dist.ravel(), want, rtol=1e-5)


@SETTINGS
@given(random_query())
def test_refinement_kernels_equal_twins(q):
    chk, ends, _ = q
    if ends is None:
        return
    code, path, *_ = grid_search(chk, *ends, theta=False, weight=1.0)
    if code != K.FOUND:
        return
    cut, _ = K.shortcut_greedy_nb(chk.geom, path, 0)
    np.testing.assert_array_equal(cut, K.shortcut_greedy_py(chk.geom, path)[0])
    cut, _ = K.shortcut_greedy_nb(chk.geom, path, 3)
    np.testing.assert_array_equal(cut, K.shortcut_greedy_py(chk.geom, path, 3)[0])
    opt, _ = K.shortcut_optimal_nb(chk.geom, path)
    opt2 = K.shortcut_optimal_py(chk.geom, path)

    def length(p):
        return np.linalg.norm(np.diff(p, axis=0), axis=1).sum()

    # the same shortest length (ties between sub-paths may be broken apart)
    assert length(opt) == pytest.approx(length(opt2), rel=1e-12)
    assert length(opt) <= length(cut) + 1e-12
    fine, _ = K.subdivide_nb(chk.geom, cut, 0.15)
    assert chk.segments_free(fine[:-1], fine[1:], count=False).all()
    want = K.polish_py(chk.geom, fine, 20, 1e-3, 1e-5)
    K.polish_nb(chk.geom, fine, 20, 1e-3, 1e-5, K.polish_memo(len(fine)))
    np.testing.assert_array_equal(fine, want)
    assert chk.segments_free(fine[:-1], fine[1:], count=False).all()


@st.composite
def block_query(draw):
    """Random 0.4 m blocks on a 0.4 m layout at 0.05 m resolution: every gap between blocks is
    a whole block wide, so a 0.15 m ball has two cells of play in it."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    layout = rng.random((6, 5, 2)) < draw(st.sampled_from([0.15, 0.3]))
    state = np.kron(layout, np.ones((8, 8, 8), bool))
    m = OccupancyMap.from_array(state, resolution=0.05)
    chk = CollisionChecker(m, 0.15)
    pts = rng.uniform(0, np.array(state.shape) * 0.05, size=(60, 3))
    free = pts[chk.points_free(pts, count=False)]
    return chk, (free[:2] if len(free) >= 2 else None)


@SETTINGS
@given(block_query())
def test_paths_are_free_and_no_longer_than_astar(q):
    chk, ends = q
    if ends is None:
        return
    s, g = ends
    th = make_planner("thetastar", chk).solve(s, g)
    a = make_planner("astar", chk).solve(s, g)
    if a.status is PlanStatus.SOLVED:  # a free path exists
        assert th.status is PlanStatus.SOLVED
        assert th.length <= a.length + 1e-9
    if th.status is PlanStatus.SOLVED:
        assert chk.segments_free(th.path[:-1], th.path[1:], count=False).all()
        assert th.length >= np.linalg.norm(g - s) - 1e-9
    else:
        assert th.status is PlanStatus.NO_PATH


def test_make_checked_keeps_free_paths_and_refuses_blocked_ones():
    chk = CollisionChecker(door_map(), R)
    free = np.array([[1, 1.5, 0.5], [3, 1.5, 0.5], [3, 0.5, 0.5]])
    out, q, ok = K.make_checked_nb(chk.geom, free, 8)
    assert ok and q == 2
    np.testing.assert_array_equal(out, free)
    through_wall = np.array([[1, 0.5, 0.5], [3, 0.5, 0.5]])
    _, _, ok = K.make_checked_nb(chk.geom, through_wall, 3)
    assert not ok


def test_without_refinement_the_searched_path_is_returned():
    chk = CollisionChecker(door_map(), R)
    raw = make_planner("thetastar", chk, refine=False).solve([1, 0.5, 0.5], [3, 0.5, 0.5])
    polished = make_planner("thetastar", chk).solve([1, 0.5, 0.5], [3, 0.5, 0.5])
    assert raw.length == pytest.approx(raw.stats["search_length"])
    assert polished.length < raw.length


@SETTINGS
@given(random_query())
def test_levels_with_outside_blocked_follow_the_exact_clearance(q):
    chk, _, _ = q
    m = chk.map.with_unknown("occupied")  # cells outside the grid count as blocked
    chk = CollisionChecker(m, chk.radius)
    centres = m.cell_centers(np.indices(m.shape).reshape(3, -1).T)
    c = chk.clearance(centres)  # exact well beyond the thresholds (clearance_range 1 m)
    inside = np.all((centres >= m.bounds[0]) & (centres <= m.bounds[1]), axis=1)
    r2 = chk.radius + chk.tol + 0.5 * m.resolution * np.sqrt(3)
    want = np.where(c >= r2, 2, np.where(c >= chk.radius, 1, 0))
    want[~inside] = 0
    np.testing.assert_array_equal(full_levels(chk).ravel(), want)


def test_refinement_cut_into_calls_equals_one_call_per_round_and_stops_at_the_deadline():
    chk = CollisionChecker(door_map(), R)
    raw = make_planner("thetastar", chk, refine=False).solve([1, 0.5, 0.5], [3, 0.5, 0.5])
    # one polish call per round, as before the rounds were cut for the clock
    p, q = K.shortcut_greedy_nb(chk.geom, raw.path.copy(), 0)
    for spacing, sweeps, min_move in REFINE_SCHEDULE:
        p, dq = K.subdivide_nb(chk.geom, p, spacing)
        q += dq
        dq, _ = K.polish_nb(chk.geom, p, sweeps, min_move, 1e-4, K.polish_memo(len(p)))
        q += dq
        p, dq = K.shortcut_greedy_nb(chk.geom, p, 0)
        q += dq
    out, q2, complete = refine_path(chk.geom, raw.path)
    assert complete
    np.testing.assert_array_equal(out, p)
    assert q2 == q
    # a deadline already past: the shortcut path, flagged incomplete, every segment free
    early, _, complete = refine_path(chk.geom, raw.path, deadline=0.0)
    assert not complete
    assert chk.segments_free(early[:-1], early[1:], count=False).all()
    assert path_length(out) < path_length(early) <= raw.length + 1e-9


def test_a_time_limit_shorter_than_the_search_is_a_timeout_not_a_late_path():
    chk = CollisionChecker(door_map(), R)
    res = make_planner("thetastar", chk).solve([1, 0.5, 0.5], [3, 0.5, 0.5], time_limit=1e-9)
    assert res.status is PlanStatus.TIMEOUT and "time limit" in res.message


def test_alternate_search_leaves_a_weighted_detour_in_the_warehouse(shared_worlds):
    """On PX4's warehouse (0.1 m, radius 0.4), the weighted search of this pair goes the long
    way round a shelf (1.35% over the best path any planner found, 12.487 m by the reference);
    ``alternate`` also searches with weight 1 and keeps the shorter."""
    from octopilot.world.convert import world_to_map

    m = world_to_map(shared_worlds / "warehouse" / "warehouse.world", resolution=0.1,
                     model_paths=[shared_worlds / "models"], env={}).map
    chk = CollisionChecker(m, 0.4)
    a, b = np.array([-4.2773, -1.8576, 0.9871]), np.array([1.4124, 8.3916, 3.1366])
    plain = make_planner("thetastar", chk).solve(a, b)
    alt = make_planner("thetastar", chk, alternate=True).solve(a, b)
    assert plain and alt and chk.segments_free(alt.path[:-1], alt.path[1:]).all()
    assert plain.length > 12.6 and alt.length < 12.52
    assert alt.stats["alternate_chosen"] and "alternate_length" in alt.stats
    assert alt.map_queries > plain.map_queries  # the second search is counted
    # a number caps the second search at that many times the first's expansions: four
    # times find the same path here, once does not finish
    four = make_planner("thetastar", chk, alternate=4).solve(a, b)
    assert four.length == pytest.approx(alt.length, abs=1e-9) and four.stats["alternate_chosen"]
    assert four.stats["alternate_expansions"] <= 4 * plain.iterations
    once = make_planner("thetastar", chk, alternate=1).solve(a, b)
    assert once.stats["alternate_expansions"] <= plain.iterations
    assert once.length == pytest.approx(plain.length, abs=1e-9)
    assert "alternate_chosen" not in once.stats
    # weight 1 already: no second search
    one = make_planner("thetastar", chk, weight=1.0, alternate=True).solve(a, b)
    assert "alternate_length" not in one.stats


def test_lattice_joins_says_no_only_where_the_search_exhausts():
    """lattice_joins floods thetastar's own graph without its edge checks: where it says no,
    the search (unlimited) ends NO_PATH; wherever the search finds a path past the straight
    segment, it says yes. Random walls with gaps of random widths, both outcomes met; and a
    door 1 m wide that the flood of connectable passes (its cells lie 0.5 m from the jambs'
    cells centre to centre, more than the 0.47 m radius) but whose cells no lattice node
    holds (their centres keep 0.45 m)."""
    rng = np.random.default_rng(5)
    seen = {True: 0, False: 0}
    for _ in range(16):
        boxes = []
        for x in (2.0, 4.0):
            lo = rng.uniform(0.3, 3.0)
            w = rng.uniform(0.6, 1.4)  # the gap, about the 0.9 m ball
            boxes += [(x, x + 0.2, 0.0, lo, 0.0, 2.0), (x, x + 0.2, lo + w, 4.0, 0.0, 2.0)]
        m = OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=[0, 6, 0, 4, 0, 2])
        chk = CollisionChecker(m, 0.45)
        s, g = np.array([0.8, 2.0, 1.0]), np.array([5.3, 2.0, 1.0])
        if not (chk.point_free(s, count=False) and chk.point_free(g, count=False)):
            continue
        res = make_planner("thetastar", chk).solve(s, g)
        joined = lattice_joins(chk, s, g)
        if res.status is PlanStatus.SOLVED and not chk.segment_free(s, g, count=False):
            assert joined
        if not joined:
            assert res.status is PlanStatus.NO_PATH
        seen[joined] += 1
    assert seen[True] and seen[False]
    door = OccupancyMap.from_boxes([(3, 3.2, 0, 1.5, 0, 2), (3, 3.2, 2.5, 4, 0, 2)],
                                   resolution=0.1, bounds=[0, 6, 0, 4, 0, 2])
    chk = CollisionChecker(door, 0.47)
    s, g = np.array([1.0, 1.0, 1.0]), np.array([5.0, 3.0, 1.0])
    assert not chk.segment_free(s, g, count=False)
    assert chk.connectable(s, g) and not lattice_joins(chk, s, g)
    assert make_planner("thetastar", chk).solve(s, g).status is PlanStatus.NO_PATH


def test_the_lattice_path_equals_its_twin_and_every_segment_is_free():
    """lattice_path floods thetastar's graph breadth first with its grid edges checked: the
    same path as its plain twin (same order, same checks), every segment free on the
    checker, from the start to the goal; None (both) where the walls' gaps are too narrow
    for any grid edge, and then the search (unlimited) finds no path either. Random walls
    with gaps about the ball's width, both outcomes met."""
    rng = np.random.default_rng(7)
    seen = {True: 0, False: 0}
    for _ in range(12):
        boxes = []
        for x in (1.5, 3.0):
            w = rng.uniform(0.9, 1.5)
            lo = rng.uniform(0.3, 2.7 - w)
            boxes += [(x, x + 0.2, 0.0, lo, 0.0, 1.5), (x, x + 0.2, lo + w, 3.0, 0.0, 1.5)]
        m = OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=[0, 4.5, 0, 3, 0, 1.5])
        chk = CollisionChecker(m, 0.45)
        s, g = np.array([0.6, 1.5, 0.75]), np.array([4.0, 1.4, 0.75])
        if not (chk.point_free(s, count=False) and chk.point_free(g, count=False)):
            continue
        got, checks = lattice_path(chk, s, g)
        want = lattice_path_py(chk, s, g)
        assert (got is None) == (want is None)
        seen[got is not None] += 1
        if got is None:
            assert make_planner("thetastar", chk).solve(s, g).status is PlanStatus.NO_PATH
            continue
        assert np.array_equal(got, want)
        assert np.array_equal(got[0], s) and np.array_equal(got[-1], g)
        assert checks > 0
        assert chk.segments_free(got[:-1], got[1:], count=False).all()
        steps = np.abs(np.diff(got[1:-1], axis=0)).max(axis=1)
        assert np.allclose(steps, 0.1)  # neighbouring cells, one step each
    assert seen[True] and seen[False]
