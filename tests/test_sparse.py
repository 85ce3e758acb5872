"""Sparse maps (issue 11): pages equal the dense field capped, trees read into blocks equal the
dense map read from the same file (ours and OctoMap's own), and every check and planner answers
on a sparse map what it answers on the dense map of the same grid."""

from __future__ import annotations

import os

import numpy as np
import octomap
import pytest

from octopilot import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from octopilot._geom import FAR, SOLID
from octopilot.collision import (
    CollisionChecker,
    clearance_naive,
    clearance_nb,
    point_free_nb,
    segment_free_nb,
    segment_min_distance_naive,
)
from octopilot.errors import InputError
from octopilot.planners import make_planner
from octopilot.sparse import SparseMap, cap_cells_for


def _scene(seed: int, shape=(45, 37, 48)) -> np.ndarray:
    """A floor, pillars and sprinkled cells on one side, open air on the other, an unknown
    corner: room to fly, blocks of every kind (solid, far, paged), and a grid that does not
    start on a block's face."""
    rng = np.random.default_rng(seed)
    s = np.full(shape, FREE, np.uint8)
    side = (slice(0, shape[0] // 2), slice(None), slice(None))
    s[side][rng.random(s[side].shape) < 0.003] = OCCUPIED
    for _ in range(4):
        i, j = rng.integers(0, shape[0] // 2 - 3), rng.integers(0, shape[1] - 3)
        s[i:i + 3, j:j + 3, :] = OCCUPIED
    s[:, :, :13] = OCCUPIED  # a floor: solid blocks
    s[30:, 25:, 40:] = UNKNOWN
    return s


def _maps(seed: int, unknown: str, radius: float = 0.3):
    m = OccupancyMap.from_array(_scene(seed), resolution=0.1, origin=(-1.3, 0.6, -0.4),
                                unknown=unknown)
    return m, SparseMap.from_occupancy(m, radius=radius)


def _padded(m: OccupancyMap, s: SparseMap) -> OccupancyMap:
    """The dense map of the sparse map's grid (cells beyond ``m`` unknown)."""
    st = np.full(s.shape, UNKNOWN, np.uint8)
    o = m.origin_key - s.origin_key
    st[o[0]:o[0] + m.shape[0], o[1]:o[1] + m.shape[1], o[2]:o[2] + m.shape[2]] = m.state
    return OccupancyMap(st, resolution=m.resolution, origin_key=s.origin_key, bounds=m.bounds,
                        unknown=m.unknown)


@pytest.mark.parametrize("unknown", ["free", "occupied"])
@pytest.mark.parametrize(("seed", "radius"), [(0, 0.3), (1, 0.3), (2, 0.8)])
def test_pages_hold_the_dense_field_squared_and_capped(seed, radius, unknown):
    """Caps of 6 cells (a window of one block around) and 11 (two blocks around)."""
    m, s = _maps(seed, unknown, radius=radius)
    assert s.cap == cap_cells_for(radius, 0.1)
    assert s.shape[0] % 8 == 0 and np.all(s.origin_key % 8 == 0)
    counts = s.counts()
    assert counts["solid"] > 0 and counts["paged"] > 0
    # far blocks need open air two blocks deep (three at the larger cap); with unknown space
    # occupied the outside is near everywhere in a map this small
    assert counts["far"] > 0 or unknown == "occupied" or s.cap > 8
    d = _padded(m, s).clearance_field.astype(np.float64) / m.resolution
    cap2 = s.cap * s.cap
    want = np.where(np.round(d * d) <= cap2, np.round(d * d), cap2 + 1)
    np.testing.assert_array_equal(s.squared_distances(), want)
    # memory follows the obstacles: solid and far blocks hold no page
    assert s.nbytes < s.table.size * 512
    assert s.clear_fraction(0.3) == pytest.approx(
        np.count_nonzero(d * m.resolution >= 0.3) / d.size)
    # a window counts its own cells, not the pages it shares with the map
    w = s.window([1, 0, 0], [3, 2, 2])
    dw = d[8:24, 0:16, 0:16]
    assert w.counts()["paged"] == np.count_nonzero(w.table >= 0) < counts["paged"]
    assert w.clear_fraction(0.3) == pytest.approx(
        np.count_nonzero(dw * m.resolution >= 0.3) / dw.size)


@pytest.mark.parametrize("unknown", ["free", "occupied"])
def test_the_checker_answers_on_a_sparse_map_what_it_answers_on_the_dense_one(unknown):
    m, s = _maps(2, unknown)
    dense, sparse = CollisionChecker(m, 0.3), CollisionChecker(s, 0.3)
    rng = np.random.default_rng(7)
    pts = rng.uniform(m.bounds[0] - 0.05, m.bounds[1] + 0.05, (20_000, 3))
    free = dense.points_free(pts)
    assert 0.2 < free.mean() < 0.9
    np.testing.assert_array_equal(sparse.points_free(pts), free)
    a, b = pts[:4000], pts[:4000] + rng.normal(scale=0.8, size=(4000, 3))
    segs = dense.segments_free(a, b)
    assert segs.sum() > 300
    got = sparse.segments_free(a, b)
    # sphere tracing steps by the field's lower bound, which the cap shortens: the two may
    # differ only where the segment passes within the quarter-cell band [r, r + tol)
    differ = np.flatnonzero(got != segs)
    assert len(differ) < 10
    for n in differ:
        lower, upper = segment_min_distance_naive(m, a[n], b[n], m.resolution / 400)
        assert 0.3 - 1e-9 <= upper and lower < 0.3 + sparse.tol + 1e-9, (n, lower, upper)
    inside = np.all((pts >= m.bounds[0]) & (pts <= m.bounds[1]), axis=1)
    exact = dense.clearance(pts[inside][:2000])
    if unknown == "free":  # the dense checker is itself checked against brute force
        naive = clearance_naive(m, pts[inside][:2000])
        near = naive < dense.clearance_range
        np.testing.assert_allclose(exact[near], naive[near], atol=1e-9)
    got = sparse.clearance(pts[inside][:2000])
    small = exact < sparse.clearance_range
    assert small.sum() > 1000
    np.testing.assert_allclose(got[small], exact[small], atol=1e-9)
    assert np.all(got[~small] >= sparse.clearance_range - 1e-9)


def test_kernels_on_a_sparse_map_match_their_interpreted_twins():
    """The accessors' Python bodies (picked by ``isinstance``) answer as the compiled ones."""
    m, s = _maps(3, "occupied")
    chk = CollisionChecker(s, 0.3)
    rng = np.random.default_rng(3)
    for _ in range(40):
        p = rng.uniform(m.bounds[0], m.bounds[1])
        q = np.clip(p + rng.normal(scale=0.5, size=3), m.bounds[0], m.bounds[1])
        assert point_free_nb(chk.geom, *p) == point_free_nb.py_func(chk.geom, *p)
        assert clearance_nb(chk.geom, *p, 0.6) == pytest.approx(
            clearance_nb.py_func(chk.geom, *p, 0.6), abs=1e-12)
        assert segment_free_nb(chk.geom, *p, *q) == segment_free_nb.py_func(chk.geom, *p, *q)


def _octomap_tree(m: OccupancyMap) -> octomap.OcTree:
    """The map's known cells inserted through OctoMap's own API (which prunes as it goes)."""
    t = octomap.OcTree(m.resolution)
    for value, flag in ((OCCUPIED, True), (FREE, False)):
        for c in m.cell_centers(np.argwhere(m.state == value)):
            t.updateNode(c, flag)
    t.toMaxLikelihood()
    return t


@pytest.mark.parametrize("unknown", ["free", "occupied"])
def test_a_tree_is_read_into_blocks_as_the_dense_reader_reads_it(tmp_path, unknown):
    """``.bt`` files written by our writer and by OctoMap itself (coarse leaves of whole and
    part blocks), and an ``.ot``: walked into blocks, they give the pages the dense map of the
    same file gives."""
    m = OccupancyMap.from_array(_scene(4, shape=(40, 33, 40)), resolution=0.1,
                                origin=(-1.6, 0.8, 0.0))
    ours = m.save(tmp_path / "ours.bt")
    t = _octomap_tree(m)
    assert t.getNumLeafNodes() < np.count_nonzero(m.state != UNKNOWN) / 4  # coarse leaves
    theirs = tmp_path / "theirs.bt"
    assert t.writeBinary(os.fsencode(theirs))
    full = tmp_path / "theirs.ot"
    assert t.write(os.fsencode(full))
    for p in (ours, theirs, full):
        dense = OccupancyMap.from_octomap(p, unknown=unknown)
        want = SparseMap.from_occupancy(dense, radius=0.3)
        got = SparseMap.from_octomap(p, unknown=unknown, radius=0.3)
        assert got.shape == want.shape and np.all(got.origin_key == want.origin_key), p
        np.testing.assert_array_equal(got.table < 0, want.table < 0, err_msg=str(p))
        np.testing.assert_array_equal(got.table[got.table < 0], want.table[want.table < 0])
        np.testing.assert_array_equal(got.squared_distances(), want.squared_distances())
        np.testing.assert_array_equal(got.bounds, dense.bounds)
    assert (got.table == SOLID).any() and (got.table == FAR).any() == (unknown == "free")


@pytest.mark.parametrize("unknown", ["free", "occupied"])
def test_the_shared_out_painting_paints_what_the_dense_reader_reads(tmp_path, unknown):
    """The tree's subtrees painted in parallel (each into its own mask rows) and the rest
    after them give every block the state and the mask that the dense map of the same file
    gives (its slow twin), whatever depth the subtrees are cut at (1: eight at most; 12:
    blocks of 16 cells), for .bt files of our writer and of OctoMap (coarse leaves) and an
    .ot; a list that does not match the tree is refused."""
    from octopilot._octree_io import read_tree
    from octopilot._octree_read import walk_nb
    from octopilot.occupancy import _keys_for_bounds
    from octopilot.sparse import _block_grid, _blocks_from_grid_nb, _paint_parallel_nb

    m = OccupancyMap.from_array(_scene(7, shape=(70, 45, 40)), resolution=0.1,
                                origin=(-3.3, -1.2, -0.4))
    t = _octomap_tree(m)
    paths = [m.save(tmp_path / "ours.bt"), tmp_path / "theirs.bt", tmp_path / "theirs.ot"]
    assert t.writeBinary(os.fsencode(paths[1])) and t.write(os.fsencode(paths[2]))
    init = unknown == "occupied"
    for p in paths:
        tree = read_tree(p)
        okey0, shape0 = _keys_for_bounds(tree.metric_bounds, tree.resolution,
                                         max_cells=np.inf)
        okey, shape = _block_grid(okey0, shape0)
        nblk = shape // 8
        dense = OccupancyMap.from_octomap(p, unknown=unknown)
        assert np.all(dense.origin_key == okey0)
        want = _blocks_from_grid_nb(np.ascontiguousarray(dense.blocked),
                                    dense.origin_key - okey, nblk, dense.outside_blocked)
        mixed = want[0] == 2
        assert mixed.any() and (want[0] != 2).any()
        counts = []
        for split in (1, 3, 6, 9, 12):
            r = walk_nb(tree.kind, tree.codes, tree.values, np.zeros((1, 1, 1), np.uint8),
                        np.zeros(3, np.int64), False, split)
            subs = r[4][:r[5]].copy()
            counts.append(len(subs))
            got = _paint_parallel_nb(tree.kind, tree.codes, tree.values, okey, nblk, init,
                                     subs, split)
            assert got[0] == len(tree.codes), (p, split)
            np.testing.assert_array_equal(got[1], want[0], err_msg=f"{p} {split}")
            np.testing.assert_array_equal(got[3][got[2][mixed]], want[2][want[1][mixed]])
            assert len(got[3]) == mixed.sum()  # rows of blocks that came out uniform dropped
            if len(subs) > 1:
                broken = subs.copy()
                broken[1, 1] += 1  # the second subtree said to end one record later
                assert _paint_parallel_nb(tree.kind, tree.codes, tree.values, okey, nblk,
                                          init, broken, split)[0] == -1
        assert counts == sorted(counts) and counts[0] >= 2 and counts[-1] > counts[0], counts


def test_planners_find_on_a_sparse_map_the_paths_they_find_on_the_dense_one():
    m = OccupancyMap.from_boxes([(1.5, 1.7, -3, -0.5, 0, 3), (1.5, 1.7, 0.5, 3, 0, 3),
                                 (3, 3.3, -1, 1, 0, 2)], resolution=0.1,
                                bounds=[-1, 5, -3, 3, 0, 3])
    s = SparseMap.from_occupancy(m, radius=0.4)
    same_grid = _padded(m, s)
    for name in ("thetastar", "astar", "rrtstar-opt"):
        results = []
        for mm in (same_grid, s):
            planner = make_planner(name, CollisionChecker(mm, 0.4))
            planner.prepare()
            results.append(planner.solve([0, 0, 1], [4.5, 0.5, 1.5], seed=1))
        a, b = results
        assert a.status.name == "SOLVED" and b.status.name == "SOLVED", name
        np.testing.assert_allclose(b.path, a.path, atol=1e-12, err_msg=name)
        assert a.map_queries == b.map_queries, name


def test_a_radius_beyond_the_page_cap_is_refused():
    m, s = _maps(0, "free")
    assert s.cap == cap_cells_for(0.3, 0.1)
    CollisionChecker(s, 0.3)
    with pytest.raises(InputError, match="too large for this sparse map's page cap"):
        CollisionChecker(s, 0.6)
    with pytest.raises(InputError, match="page cap must be 1..15 cells"):
        SparseMap.from_occupancy(m, cap=16)
    with pytest.raises(InputError, match="page cap must be 1..15 cells"):
        SparseMap.from_occupancy(m, radius=1.5)
