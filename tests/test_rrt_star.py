"""rrtstar / rrtstar-opt: known answers on tiny maps, determinism, kernels against their twins,
properties over random maps, and the test zone's doors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from octopilot.collision import CollisionChecker, segment_free_nb, surely_blocked_nb
from octopilot.errors import InputError, PlanningTimeoutError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import PlanStatus, available_planners, make_planner
from octopilot.planners._tree_kernels import (
    Tree,
    near_nb,
    nearest_nb,
)
from octopilot.planners.rrt_star import RRTStar, RRTStarOpt, default_gamma

BOX = (0.0, 4.0, 0.0, 4.0, 0.0, 2.0)
WALL_X = (1.9, 2.1)  # a wall across the box at x = 2 with a door y 1.5..2.5, z 0..1.6
DOOR_Y = (1.5, 2.5)


def _door_map() -> OccupancyMap:
    boxes = [(*WALL_X, 0.0, DOOR_Y[0], 0.0, 2.0), (*WALL_X, DOOR_Y[1], 4.0, 0.0, 2.0),
             (*WALL_X, DOOR_Y[0], DOOR_Y[1], 1.6, 2.0)]
    return OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=BOX)


@pytest.fixture(scope="module")
def empty_checker() -> CollisionChecker:
    return CollisionChecker(OccupancyMap.from_boxes([], resolution=0.1, bounds=BOX), 0.3)


@pytest.fixture(scope="module")
def door_checker() -> CollisionChecker:
    return CollisionChecker(_door_map(), 0.3)


def _free(chk: CollisionChecker, path: np.ndarray) -> bool:
    return bool(chk.segments_free(path[:-1], path[1:], count=False).all())


def _length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


# -- registry and options ------------------------------------------------------------------

def test_registered_and_randomized():
    names = available_planners()
    assert "rrtstar" in names and "rrtstar-opt" in names
    assert RRTStar.randomized and RRTStarOpt.randomized


def test_defaults_are_the_studys(empty_checker):
    p = make_planner("rrtstar", empty_checker)
    assert (p.step, p.rewire_radius, p.i_min, p.i_max, p.goal_every) == (0.7, 2.0, 500,
                                                                         100_000, 20)
    assert p.options["gamma"] is None and p.gamma == pytest.approx(default_gamma(empty_checker))


@pytest.mark.parametrize("opts", [{"step": 0}, {"step": float("nan")}, {"rewire_radius": -1},
                                  {"gamma": 0.0}, {"i_min": -1}, {"i_max": 0},
                                  {"goal_every": 0}, {"i_max": 2.5}, {"bogus": 1}])
def test_bad_options_are_input_errors(empty_checker, opts):
    with pytest.raises(InputError):
        make_planner("rrtstar", empty_checker, **opts)


@pytest.mark.parametrize("opts", [{"spacing": 0}, {"filter_spacing": -0.1},
                                  {"filter_passes": 0}])
def test_bad_opt_options_are_input_errors(empty_checker, opts):
    with pytest.raises(InputError):
        make_planner("rrtstar-opt", empty_checker, **opts)


def test_default_gamma_on_empty_box_is_karaman_frazzoli(empty_checker):
    volume = 4.0 * 4.0 * 2.0  # nothing blocked: all of the bounds is free
    expected = 1.1 * 2.0 * (4.0 / 3.0) ** (1 / 3) * (volume / (4.0 / 3.0 * math.pi)) ** (1 / 3)
    assert default_gamma(empty_checker) == pytest.approx(expected, rel=1e-12)


# -- tiny maps with known answers ----------------------------------------------------------

def test_empty_box_rrtstar_opt_is_the_straight_line(empty_checker):
    s, g = np.array([0.5, 0.5, 0.5]), np.array([3.5, 3.2, 1.5])
    res = make_planner("rrtstar-opt", empty_checker).solve(s, g, seed=3)
    assert res and res.status is PlanStatus.SOLVED
    assert res.length == pytest.approx(np.linalg.norm(g - s), abs=1e-9)
    gaps = np.linalg.norm(np.diff(res.path, axis=0), axis=1)
    assert gaps.max() <= 0.7 + 1e-12
    assert res.stats["filtered_waypoints"] == 2
    assert np.array_equal(res.path[0], s) and np.array_equal(res.path[-1], g)


def test_empty_box_raw_rrtstar_is_longer_but_free(empty_checker):
    s, g = [0.5, 0.5, 0.5], [3.5, 3.2, 1.5]
    res = make_planner("rrtstar", empty_checker).solve(s, g, seed=3)
    assert res
    assert res.iterations == 500  # goal found early, so the search ran exactly i_min
    assert res.length >= np.linalg.norm(np.subtract(g, s)) - 1e-9
    assert np.diff(res.path, axis=0).any(axis=1).all()  # no repeated waypoints
    assert _free(empty_checker, res.path)


@pytest.mark.parametrize("name", ["rrtstar", "rrtstar-opt"])
def test_wall_with_door_goes_through_the_door(door_checker, name):
    s, g = [0.8, 3.4, 1.0], [3.2, 0.6, 1.0]
    for seed in range(3):
        res = make_planner(name, door_checker).solve(s, g, seed=seed)
        assert res, res.message
        path = res.path
        assert _free(door_checker, path)
        # where the path crosses the wall's mid-plane it is inside the door
        i = int(np.argmax(path[:, 0] >= 2.0))
        a, b = path[i - 1], path[i]
        t = (2.0 - a[0]) / (b[0] - a[0])
        y, z = a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])
        r = door_checker.radius
        assert DOOR_Y[0] + r - 1e-9 <= y <= DOOR_Y[1] - r + 1e-9
        assert z <= 1.6 - r + 1e-9
        assert res.length > np.linalg.norm(np.subtract(g, s))  # the detour is real


def _enclosed() -> tuple[CollisionChecker, list[float]]:
    # a closed shell around (3, 3, 1): free inside, unreachable from outside
    boxes = [(2.0, 4.0, 2.0, 2.2, 0.0, 2.0), (2.0, 4.0, 3.8, 4.0, 0.0, 2.0),
             (2.0, 2.2, 2.0, 4.0, 0.0, 2.0), (3.8, 4.0, 2.0, 4.0, 0.0, 2.0)]
    m = OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=(0, 4, 0, 4, 0, 2))
    return CollisionChecker(m, 0.3), [3.0, 3.0, 1.0]


def test_enclosed_goal_is_not_solved_within_i_max():
    chk, goal = _enclosed()
    planner = make_planner("rrtstar", chk, i_max=1500)
    res = planner.solve([0.6, 0.6, 1.0], goal, seed=0)
    assert res.status is PlanStatus.TIMEOUT and not res
    assert res.iterations == 1500
    assert res.path.shape == (0, 3) and res.length == math.inf
    assert res.map_queries > 0 and "1500" in res.message
    with pytest.raises(PlanningTimeoutError):
        res.raise_for_status()
    # max_iterations given to solve() replaces i_max
    res = planner.solve([0.6, 0.6, 1.0], goal, seed=0, max_iterations=300)
    assert res.status is PlanStatus.TIMEOUT and res.iterations == 300


def test_time_limit_stops_the_search():
    chk, goal = _enclosed()
    res = make_planner("rrtstar", chk, i_max=10_000_000).solve(
        [0.6, 0.6, 1.0], goal, seed=0, time_limit=0.05)
    assert res.status is PlanStatus.TIMEOUT and res.stats["stop"] == "time limit"
    assert res.iterations < 10_000_000


def test_time_limit_caps_the_compulsory_i_min(empty_checker):
    """A limit shorter than one batch stops after that batch, not after i_min = 5000."""
    p = make_planner("rrtstar-opt", empty_checker)
    full = p.solve([1, 1, 1], [1.5, 1.2, 1.0], seed=1)
    capped = p.solve([1, 1, 1], [1.5, 1.2, 1.0], seed=1, time_limit=1e-4)
    assert full.iterations >= 5000
    # stopped at the first look at the clock: before any batch, or after the first one
    assert capped.status in (PlanStatus.SOLVED, PlanStatus.TIMEOUT)
    assert capped.iterations <= 1024 < full.iterations


def test_max_iterations_below_i_min_still_returns_a_found_path(empty_checker):
    res = make_planner("rrtstar", empty_checker).solve([1, 1, 1], [1.5, 1.2, 1.0], seed=1,
                                                       max_iterations=60)
    assert res and res.iterations <= 60


def test_invalid_endpoints_are_statuses(door_checker):
    p = make_planner("rrtstar", door_checker)
    assert p.solve([2.0, 0.5, 1.0], [3, 3, 1], seed=0).status is PlanStatus.INVALID_START
    assert p.solve([1, 1, 1], [9, 3, 1], seed=0).status is PlanStatus.INVALID_GOAL


# -- determinism ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["rrtstar", "rrtstar-opt"])
def test_same_seed_same_path(door_checker, name):
    p = make_planner(name, door_checker)
    s, g = [0.8, 3.4, 1.0], [3.2, 0.6, 1.0]
    a = p.solve(s, g, seed=11)
    b = make_planner(name, door_checker).solve(s, g, seed=11)
    c = p.solve(s, g, seed=12)
    assert np.array_equal(a.path, b.path) and a.map_queries == b.map_queries
    assert a.iterations == b.iterations and a.seed == 11
    assert not np.array_equal(a.path, c.path)


# -- kernels against their twins -----------------------------------------------------------

def _grow_both(chk: CollisionChecker, seed: int, goal, i_min: int, i_stop: int,
               batch: int = 128):
    out = []
    for compiled in (True, False):
        rng = np.random.default_rng(seed)
        b = chk.map.bounds
        tree = Tree(np.array([0.8, 3.4, 1.0]), b, 0.7, capacity=8)
        fpar = np.array([0.7, 2.0, default_gamma(chk)])
        ipar = np.array([i_min, i_stop, 20])
        while tree.iterations < i_stop and not (tree.goal_index >= 0
                                                and tree.iterations >= i_min):
            samples = b[0] + rng.random((batch, 3)) * (b[1] - b[0])
            tree.grow(chk.geom, samples, np.asarray(goal, float), fpar, ipar, compiled=compiled)
        out.append(tree)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_grow_kernel_builds_the_twins_tree(door_checker, seed):
    fast, slow = _grow_both(door_checker, seed, [3.2, 0.6, 1.0], i_min=400, i_stop=900)
    n = fast.n
    assert fast.counters.tolist() == slow.counters.tolist()
    assert fast.rewires > 0 and fast.goal_index > 0  # the comparison exercised rewiring
    assert np.array_equal(fast.pos[:n], slow.pos[:n])
    assert np.array_equal(fast.parent[:n], slow.parent[:n])
    assert np.array_equal(fast.cost[:n], slow.cost[:n])
    assert np.array_equal(fast.path_to(fast.goal_index), slow.path_to(slow.goal_index))


def test_tree_invariants_after_rewiring(door_checker):
    tree, _ = _grow_both(door_checker, 5, [3.2, 0.6, 1.0], i_min=1500, i_stop=1500)
    n = tree.n
    par = tree.parent[:n]
    assert par[0] == -1 and (par[1:] >= 0).all()
    assert (par[1:] > np.arange(1, n)).any()  # rewired nodes hang below younger ones
    edge = np.linalg.norm(tree.pos[1:n] - tree.pos[par[1:]], axis=1)
    # propagated costs equal the sum of edge lengths along the tree
    np.testing.assert_allclose(tree.cost[1:n], tree.cost[par[1:]] + edge, rtol=0, atol=1e-9)
    # the linked children lists hold exactly the parent relation
    kids = {i: set() for i in range(n)}
    for i in range(1, n):
        kids[int(par[i])].add(i)
    for u in range(n):
        seen, c = set(), tree.first_child[u]
        while c >= 0:
            seen.add(int(c))
            c = tree.next_sib[c]
        assert seen == kids[u]
    # every edge was checked parent -> child, so it re-verifies that way
    for i in range(1, n):
        a, b = tree.pos[par[i]], tree.pos[i]
        assert segment_free_nb(door_checker.geom, *a, *b)


def test_nearest_and_near_match_brute_force():
    rng = np.random.default_rng(4)
    bounds = np.array([[-3.0, -2.0, 0.0], [5.0, 2.0, 3.0]])
    tree = Tree(np.array([0.0, 0.0, 1.0]), bounds, 0.7, capacity=4000)
    # clustered nodes (far queries, empty buckets) then a cloud
    pts = np.concatenate([rng.normal([0, 0, 1], 0.3, (50, 3)),
                          bounds[0] + rng.random((3000, 3)) * (bounds[1] - bounds[0])])
    pts = np.clip(pts, bounds[0], bounds[1])
    from octopilot.planners._tree_kernels import _grid_insert

    for k, p in enumerate(pts, start=1):
        tree.pos[k] = p
        _grid_insert(tree.cell_head, tree.cell_next, tree.glo, 1.0 / tree.cell, tree.gdims,
                     tree.bbox, tree.pos, k)
        n = k + 1
        if k in (10, 40, 60, 80, 500, 3050):
            for q in bounds[0] + rng.random((200, 3)) * (bounds[1] - bounds[0]):
                d2 = ((tree.pos[:n] - q) ** 2).sum(axis=1)
                j, best = nearest_nb(tree.pos, n, tree.cell_head, tree.cell_next, tree.glo,
                                     tree.cell, tree.gdims, tree.bbox, *q)
                assert j == int(np.argmin(d2)) and best == pytest.approx(d2.min(), abs=1e-12)
                r = 1.3
                m = near_nb(tree.pos, tree.cell_head, tree.cell_next, tree.glo, tree.cell,
                            tree.gdims, *q, r, tree.near_idx, tree.near_d2)
                got = set(tree.near_idx[:m].tolist())
                assert got == set(np.nonzero(d2 <= r * r)[0].tolist())


def test_surely_blocked_never_contradicts_the_checker(door_checker):
    rng = np.random.default_rng(9)
    b = door_checker.map.bounds
    a = b[0] + rng.random((3000, 3)) * (b[1] - b[0])
    d = a + rng.normal(0, 1.0, (3000, 3))
    d = np.clip(d, b[0], b[1])
    geom = door_checker.geom
    blocked = np.array([surely_blocked_nb(geom, *p, *q) for p, q in zip(a, d, strict=True)])
    free = door_checker.segments_free(a, d, count=False)
    assert not (blocked & free).any()
    assert blocked.sum() > 0.5 * (~free).sum()  # and it settles most blocked segments


# -- properties over random maps -----------------------------------------------------------

boxes_st = st.lists(
    st.tuples(st.floats(0.0, 3.5), st.floats(0.0, 3.5), st.floats(0.0, 1.5),
              st.floats(0.1, 1.2), st.floats(0.1, 1.2), st.floats(0.1, 1.0)),
    min_size=0, max_size=5)
point_st = st.tuples(st.floats(0.2, 3.8), st.floats(0.2, 3.8), st.floats(0.2, 1.8))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(boxes=boxes_st, s=point_st, g=point_st, seed=st.integers(0, 2**31),
       name=st.sampled_from(["rrtstar", "rrtstar-opt"]))
def test_paths_are_free_and_no_shorter_than_the_straight_line(boxes, s, g, seed, name):
    m = OccupancyMap.from_boxes([(x, x + w, y, y + d, z, z + h) for x, y, z, w, d, h in boxes],
                                resolution=0.1, bounds=BOX)
    chk = CollisionChecker(m, 0.25)
    res = make_planner(name, chk, i_max=3000).solve(s, g, seed=seed)
    if res.status in (PlanStatus.INVALID_START, PlanStatus.INVALID_GOAL):
        return
    assert res.status in (PlanStatus.SOLVED, PlanStatus.TIMEOUT)
    if res:
        assert _free(chk, res.path)
        assert res.length >= np.linalg.norm(np.subtract(g, s)) - 1e-9
        assert res.length == pytest.approx(_length(res.path))
        if name == "rrtstar-opt":
            assert res.length <= res.stats["raw_length"] + 1e-9
        assert res.map_queries > 0 or res.length == 0.0  # start == goal needs no search


# -- the test zone --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def test_zone_checker() -> CollisionChecker:
    from octopilot.testzone import test_zone_map

    return CollisionChecker(test_zone_map(), 0.4)


def test_test_zone_room_1_through_its_door(test_zone_checker):
    from octopilot.testzone import DOORS, SCENARIOS

    sc = SCENARIOS["D"]
    (dx, dy, _), _axis = DOORS["room 1 door"]
    for seed in range(2):
        res = make_planner("rrtstar-opt", test_zone_checker).solve(sc.start, sc.goal, seed=seed)
        assert res, res.message
        assert _free(test_zone_checker, res.path)
        # it enters the room where the door is: y within the door's 1.03 m at the wall
        i = int(np.argmax(res.path[:, 0] <= dx))
        assert abs(res.path[i, 1] - dy) < 0.52 and res.path[i, 2] < 2.05
        assert res.map_queries >= res.iterations  # kernel queries are reported
        assert res.length < res.stats["raw_length"] + 1e-9


@pytest.mark.parametrize("name", ["rrtstar", "rrtstar-opt"])
def test_start_equal_to_goal_is_solved_at_once(empty_checker, name):
    res = make_planner(name, empty_checker).solve([1, 2, 1], [1, 2, 1], seed=0)
    assert res and res.length == 0.0 and res.path.shape == (2, 3)


def test_read_only_inputs_reuse_the_compiled_kernels(door_checker):
    from octopilot.planners._tree_kernels import grow_nb
    from octopilot.postprocess import _shortcut_nb, shortcut

    first = make_planner("rrtstar-opt", door_checker).solve([0.8, 3.4, 1.0], [3.2, 0.6, 1.0],
                                                            seed=0)
    assert not first.path.flags.writeable and not first.goal.flags.writeable
    # versions compiled so far (other tests may have compiled the sparse map's too)
    versions = len(grow_nb.signatures), len(_shortcut_nb.signatures)
    again = make_planner("rrtstar-opt", door_checker).solve(first.start, first.goal, seed=0)
    shortcut(first.path, door_checker)
    assert np.array_equal(first.path, again.path)
    # no new machine-code version: read-only arrays would have compiled another
    assert (len(grow_nb.signatures), len(_shortcut_nb.signatures)) == versions
