"""Coarse-to-fine planning on sparse maps (issue 11): the coarse search equals its twin, the
bounded flood fill tells pockets from open space, and the plans it makes are verified, near the
full search's, steer around hollow obstacles the coarse blocks pass through, and prove a cut-off
goal unreachable."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot import OccupancyMap
from octopilot.collision import CollisionChecker, connectable_nb
from octopilot.planners import corridor, make_planner
from octopilot.planners._block_kernels import FOUND, NONE, block_astar_nb, block_astar_py
from octopilot.planners._grid_kernels import new_heap
from octopilot.planners.base import PlanStatus
from octopilot.planners.corridor import Corridor, coarse_to_fine
from octopilot.planners.thetastar import ThetaStar
from octopilot.sparse import SparseMap


def _hollow(lo, hi, wall=0.2):
    """The six walls of a closed box (a hollow crown: a cloud marks only its surface)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [(x0, x1, y0, y1, z0, z0 + wall), (x0, x1, y0, y1, z1 - wall, z1),
            (x0, x0 + wall, y0, y1, z0, z1), (x1 - wall, x1, y0, y1, z0, z1),
            (x0, x1, y0, y0 + wall, z0, z1), (x0, x1, y1 - wall, y1, z0, z1)]


@pytest.fixture(scope="module")
def forest():
    """40 x 16 x 8 m at 0.2 m: a floor, pillars, a wall with a gap, and a hollow box 5 m
    across on the straight line from start to goal."""
    boxes = [(-1, 41, -1, 17, -1, 0.4)]
    rng = np.random.default_rng(5)
    for x, y in rng.uniform([2, 1], [38, 15], (30, 2)):
        if abs(y - 8) > 3.5 or x < 10 or x > 22:
            boxes.append((x, x + 0.4, y, y + 0.4, 0, 8))
    boxes += [(28, 28.4, 0, 10, 0, 8), (28, 28.4, 12, 16, 0, 8)]  # a wall, a 2 m gap at y 10-12
    boxes += _hollow((13, 5.5, 1.5), (18, 10.5, 6.5))
    m = OccupancyMap.from_boxes(boxes, resolution=0.2, bounds=[0, 40, 0, 16, 0, 8])
    return m, SparseMap.from_occupancy(m, radius=0.4)


def test_the_block_search_keeps_the_shortest_path_nearest_the_straight_line():
    """In open space every order of the same moves is a shortest path over blocks; the search
    takes the one that keeps nearest the start-goal line seen from above (first in first out
    had run 4.7 blocks beside it here), the same length, in both kernel and twin."""
    passable = np.ones((30, 12, 6), np.uint8)
    s, t = np.array([0, 0, 0]), np.array([29, 9, 5])
    n = passable.size
    g, parent, flags = np.empty(n, np.float32), np.empty(n, np.int32), np.empty(n, np.uint8)
    assert block_astar_nb(passable, s, t, g, parent, flags, *new_heap(1 << 16))[0] == FOUND
    path = np.array(block_astar_py(passable, s, t), float)
    d = (t - s)[:2] / np.linalg.norm((t - s)[:2])
    lateral = np.abs((path[:, 0] - s[0]) * d[1] - (path[:, 1] - s[1]) * d[0])
    assert lateral.max() < 0.5
    assert g[np.ravel_multi_index(tuple(t), passable.shape)] == pytest.approx(
        np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), abs=1e-4)
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() == pytest.approx(
        5 * np.sqrt(3) + 4 * np.sqrt(2) + 20, abs=1e-4)  # octile: 5 + 4 diagonal moves


def test_the_block_search_equals_its_twin():
    rng = np.random.default_rng(0)
    for trial in range(6):
        passable = (rng.random((9, 8, 7)) < 0.7).astype(np.uint8)
        s, t = np.array([0, 0, 0]), np.array([8, 7, 6])
        passable[tuple(s)] = passable[tuple(t)] = 1
        n = passable.size
        g, parent, flags = np.empty(n, np.float32), np.empty(n, np.int32), np.empty(n, np.uint8)
        code, _ = block_astar_nb(passable, s, t, g, parent, flags, *new_heap(4096))
        want = block_astar_py(passable, s, t)
        assert (code == FOUND) == (want is not None), trial
        if want is None:
            assert code == NONE
            continue
        node, got = int(np.ravel_multi_index(tuple(t), passable.shape)), []
        while node >= 0:
            got.append(tuple(int(v) for v in np.unravel_index(node, passable.shape)))
            node = int(parent[node])
        assert got[::-1] == want, trial


def test_a_bounded_flood_fill_tells_a_pocket_from_open_space(forest):
    m, s = forest
    chk = CollisionChecker(s, 0.4)
    inside, outside, far = [15.5, 8, 4], [5, 8, 4], [38, 14, 4]
    ia, ib, ic = s.index_of(np.array([inside, outside, far]))

    def flood(a, b, limit):
        mark = np.zeros(s.shape, np.uint8)
        queue = np.empty(s.cells if limit == 0 else limit + 32, np.int64)
        return connectable_nb(chk.geom, a, b, 0.4 - 1e-6, mark, queue, limit)

    assert flood(ia, ib, 0) == 0  # the hollow box is closed
    assert flood(ia, ib, 200_000) == 0  # and small: the limit is not reached
    assert flood(ib, ia, 1000) == -1  # open space: undecided within 1,000 cells
    assert flood(ib, ic, 0) == 1  # through the gap in the wall
    assert CollisionChecker(m, 0.4).connectable(outside, far)


def test_coarse_to_fine_plans_around_what_the_blocks_pass_through(forest, monkeypatch):
    """Runs of 4 blocks put run ends inside the hollow box unless the flood fill refuses
    them; the plan is verified and within 2% of thetastar's on the whole grid."""
    m, s = forest
    monkeypatch.setattr("octopilot.planners.corridor.SEARCH_CELLS", 1000)
    start, goal = np.array([2.0, 8.0, 4.0]), np.array([38.0, 11.0, 4.0])
    chk = CollisionChecker(s, 0.4)
    planner = ThetaStar(chk)
    how = Corridor(chunk=4, margin=2)
    raw = coarse_to_fine(planner, start, goal, deadline=float("inf"), max_iterations=None,
                         how=how)
    assert raw.status == PlanStatus.SOLVED, raw.message
    assert raw.stats["runs"] >= 3
    assert raw.stats["pockets"] >= 1  # ends in the hollow box were refused
    path = raw.path
    assert np.all(chk.segments_free(path[:-1], path[1:], count=False))
    inside = np.all((path > [13, 5.5, 1.5]) & (path < [18, 10.5, 6.5]), axis=1)
    assert not inside.any()
    full = make_planner("thetastar", CollisionChecker(m, 0.4)).solve(start, goal)
    got = planner.solve(start, goal)  # through Planner.solve: the same decomposition
    assert got.stats["runs"] >= 1 and got.length <= 1.02 * full.length, (got.length, full.length)
    # runs of 4 blocks pin the path every 6.4 m to blocks near the line, which runs under the
    # hollow box here: 2.6% longer than the whole grid's (the default runs, above, 2%)
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() <= 1.03 * full.length


def test_searches_across_the_joins_only_shorten_the_runs_path(forest, monkeypatch):
    """Runs of 3 blocks pin the path to a point of every third coarse block; staggered
    rounds search again from halfway along each run to halfway along the next and keep what
    is shorter: the joined search path is no longer with them (two rounds no longer than
    one), some stretch is shorter, and the plan is verified."""
    m, s = forest
    monkeypatch.setattr("octopilot.planners.corridor.SEARCH_CELLS", 1000)
    start, goal = np.array([2.0, 8.0, 4.0]), np.array([38.0, 11.0, 4.0])
    chk = CollisionChecker(s, 0.4)
    lengths = {}
    for rounds in (0, 1, 2):
        raw = coarse_to_fine(ThetaStar(chk), start, goal, deadline=float("inf"),
                             max_iterations=None, how=Corridor(chunk=3, margin=2,
                                                               stagger=rounds))
        assert raw.status == PlanStatus.SOLVED, raw.message
        assert np.all(chk.segments_free(raw.path[:-1], raw.path[1:], count=False))
        assert raw.stats["runs"] >= 4
        lengths[rounds] = raw.stats["search_length"]
        assert (raw.stats.get("staggered_better", 0) > 0) == (rounds > 0)
    assert lengths[2] <= lengths[1] + 1e-9 and lengths[1] < lengths[0] - 1e-6, lengths
    with pytest.raises(ValueError):
        Corridor(stagger=-1)


@pytest.mark.parametrize("name", ["astar", "rrtstar", "rrtstar-opt"])
def test_every_planner_family_plans_coarse_to_fine(forest, monkeypatch, name):
    """astar and the RRT* family search the same runs in windows (rrtstar-opt filters the
    joined path on the whole map): verified, out of the hollow box, near the whole-map
    plan's length."""
    m, s = forest
    monkeypatch.setattr("octopilot.planners.corridor.SEARCH_CELLS", 1000)
    start, goal = np.array([2.0, 8.0, 4.0]), np.array([38.0, 11.0, 4.0])
    planner = make_planner(name, CollisionChecker(s, 0.4))
    planner.corridor = Corridor(chunk=4, margin=2)
    res = planner.solve(start, goal, seed=1, time_limit=60)
    assert res.status == PlanStatus.SOLVED, res.message
    assert res.stats["runs"] >= 3 and res.stats["pockets"] >= 1
    inside = np.all((res.path > [13, 5.5, 1.5]) & (res.path < [18, 10.5, 6.5]), axis=1)
    assert not inside.any()
    whole = make_planner(name, CollisionChecker(m, 0.4)).solve(start, goal, seed=1)
    assert res.length <= 1.1 * whole.length, (res.length, whole.length)
    if name == "rrtstar-opt":  # the joins filtered: spacing as the study's, no kink left
        assert np.diff(res.path, axis=0).max() <= 0.7 + 1e-9
        assert res.stats["filtered_waypoints"] < res.stats["raw_waypoints"]


def test_coarse_to_fine_finds_no_path_to_a_sealed_goal(forest, monkeypatch):
    m, s = forest
    monkeypatch.setattr("octopilot.planners.corridor.SEARCH_CELLS", 1000)
    res = ThetaStar(CollisionChecker(s, 0.4)).solve([2.0, 8.0, 4.0], [15.5, 8.0, 4.0],
                                                    time_limit=60)
    assert res.status == PlanStatus.NO_PATH, res.message
    # a wall a block thick (cells 48-55 along x): the coarse search proves it
    boxes = [(9.6, 11.2, -1, 9, -1, 9)]
    wall = OccupancyMap.from_boxes(boxes, resolution=0.2, bounds=[0, 20, 0, 8, 0, 8])
    chk = CollisionChecker(SparseMap.from_occupancy(wall, radius=0.4), 0.4)
    res = ThetaStar(chk).solve([2.0, 4.0, 4.0], [18.0, 4.0, 4.0], time_limit=60)
    assert res.status == PlanStatus.NO_PATH
    assert "cut off" in res.message
    assert corridor.coarse_blocks(chk.map, 0.4, np.array([2.0, 4, 4]),
                                  np.array([18.0, 4, 4]))[0] is None


def test_a_flood_fill_without_a_target_says_whether_it_closes(forest):
    m, s = forest
    chk = CollisionChecker(s, 0.4)
    none = np.array([-1, -1, -1])
    for p, want in (([15.5, 8, 4], 0), ([5, 8, 4], -1)):
        mark = np.zeros(s.shape, np.uint8)
        queue = np.empty(200_032, np.int64)
        got = connectable_nb(chk.geom, s.index_of(np.array(p))[0], none, 0.4 - 1e-6, mark,
                             queue, 200_000)
        assert got == want, p


def test_a_window_calls_free_only_what_the_whole_map_calls_free(forest):
    """A window knows nothing beyond its grid: with its bounds inset by the checks' reach,
    every point and segment it calls free is free on the whole map; without the inset some
    near its faces are not (what once made an astar plan at 1 km fail verification)."""
    m, s = forest
    chk = CollisionChecker(s, 0.4)
    rng = np.random.default_rng(3)
    missed = {0: 0, chk.geom.reach + 1: 0}
    for _ in range(12):
        lo = rng.integers([0, 0, 0], np.array(s.nblk) - 3)
        hi = lo + rng.integers(2, 5, 3)
        for inset in missed:
            win = s.window(lo, hi, inset)
            wc = CollisionChecker(win, 0.4)
            b = win.bounds
            a = rng.uniform(b[0], b[1], (400, 3))
            z = np.clip(a + rng.normal(0, 1.0, a.shape), b[0], b[1])
            for p in (a, z):
                ok = wc.points_free(p, count=False)
                missed[inset] += int(np.count_nonzero(ok & ~chk.points_free(p, count=False)))
            ok = wc.segments_free(a, z, count=False)
            missed[inset] += int(np.count_nonzero(ok & ~chk.segments_free(a, z, count=False)))
    inset = chk.geom.reach + 1
    assert missed[inset] == 0, missed
    assert missed[0] > 0, missed  # the hazard is real: the test could fail
