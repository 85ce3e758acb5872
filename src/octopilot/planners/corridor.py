"""Coarse-to-fine planning on maps whose grid is too large for a search state of its size.

thetastar's search state takes 10 bytes a cell of the grid (levels, costs, parents, flags),
astar's lattice and RRT*'s samples span the bounds: the 1 km world of issue 11 has 8.4 G
cells. On a :class:`~octopilot.sparse.SparseMap` larger than :data:`SEARCH_CELLS` every
planner with a ``corridor`` (thetastar, astar, rrtstar, rrtstar-opt; see
:meth:`~.base.Planner.solve`) plans in these steps:

1. **Coarse:** A* over the map's blocks (8^3 cells), passable where a block holds a cell
   whose centre clears the radius (:func:`~._block_kernels.block_astar_nb`; of the shortest
   paths over blocks, the one nearest the straight line seen from above). Every free path
   runs through passable blocks, so no coarse path proves that there is no free path.
2. **Fine:** the coarse path is cut into runs of about ``chunk`` blocks. A run ends at
   a free point of a block of the coarse path that a flood fill does not find in a pocket
   (the coarse blocks pass through hollow tree crowns: a cloud marks only their surface).
   Each run is planned at full resolution by the same planner, with the same options
   (:meth:`~.base.Planner.window_planner`), in a window of the map
   (:meth:`~octopilot.sparse.SparseMap.window`, the run's blocks plus ``margin`` blocks
   around, its bounds inset by the checks' reach so that nothing it calls free is near
   what lies outside it; twice that margin, then four times, when the window holds no
   path: the coarse passability is optimistic).
3. **Stagger** (thetastar, ``stagger`` rounds): a run's end pins the path to one point of
   one coarse block. Each round searches again from halfway along each run's path to
   halfway along the next, in a window around that stretch, and keeps what is shorter; the
   second round's stretches are centred near the runs' ends again.
4. **Join:** the runs' paths, joined, go through the planner's
   :meth:`~.base.Planner._join` on the whole map: thetastar shortcuts and polishes them
   (which straightens the joins), rrtstar-opt runs the study's filter over the whole path,
   astar and rrtstar keep them as they are. The base verifies the result like every path.

How far from the shortest path: the result is a locally shortest path (polished) through the
coarse path's corridor; where the shortest path takes another way around an obstacle than
the coarse path over whole blocks (which ignores what lies inside a block), it can be longer.
``benchmarks/bench_scale.py`` measures it against a reference searched with longer runs in
wider windows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._geom import BLOCK, FAR
from ..collision import CollisionChecker, connectable_nb
from ..sparse import SparseMap
from . import _block_kernels as B
from ._grid_kernels import new_heap
from .base import PlanStatus, RawPlan, path_length

__all__ = ["coarse_to_fine", "coarse_blocks", "at_scale", "Corridor", "SEARCH_CELLS", "SCHEDULE"]

#: larger sparse maps are planned coarse-to-fine (10 bytes a cell of search state: 600 MB)
SEARCH_CELLS = 60_000_000


@dataclass(frozen=True)
class Corridor:
    """How coarse-to-fine planning cuts and searches (the defaults are thetastar's).

    chunk : coarse blocks per run; margin : blocks of room around a run's blocks; grow :
    times the margin doubles before another end is tried; ends : ends tried per run;
    search_cap : expansions of a run's search before a flood fill asks whether its window
    joins its ends; pocket : cells a flood fill from a run's end may fill before the end
    counts as open (a crown of 5 m radius holds 65,000 cells at 0.2 m); reach : the
    refinement's longest shortcut in vertices (0: any; the checks grow with its square);
    backtracks : times a run whose start reaches none of its ends sends the run before it to
    another end; enclosure : cells a flood fill from a run's start must reach, once an end
    has failed, for the start to count as open (a hollow building 40 x 40 x 30 m holds 6 M
    cells at 0.2 m); stagger : rounds of searches across the runs' joins (each from halfway
    along a run to halfway along the next, kept where shorter).
    """

    chunk: int = 24
    margin: int = 3
    grow: int = 2
    ends: int = 4
    search_cap: int = 30_000
    pocket: int = 150_000
    reach: int = 64
    backtracks: int = 4
    enclosure: int = 8_000_000
    stagger: int = 2

    def __post_init__(self) -> None:
        # a run's ends lie in its blocks, and a window's bounds are inset by the checks'
        # reach (up to 16 cells, two blocks): a margin of 2 keeps the ends inside
        if self.chunk < 1 or self.margin < 2 or self.grow < 0 or self.ends < 1 or \
                self.stagger < 0:
            raise ValueError(f"Corridor needs chunk >= 1, margin >= 2, grow >= 0, ends >= 1, "
                             f"stagger >= 0: {self}")


DEFAULT = Corridor()
#: the refinement's rounds (subdivision spacing m, polish sweeps, smallest move m): thetastar's
#: first two; its third (0.12 m, 40 sweeps) took 1-3 s of a kilometre's plan for centimetres
SCHEDULE = ((1.0, 30, 2e-3), (0.3, 40, 1e-3))


def coarse_blocks(m: SparseMap, radius: float, start: np.ndarray, goal: np.ndarray,
                  ) -> tuple[np.ndarray | None, int]:
    """The coarse path, ``(n, 3)`` block indices from the start's block to the goal's (None
    when there is none), and the blocks expanded."""
    passable = m.passable_blocks(radius)
    bs = (m.index_of(start)[0] // BLOCK).clip(0, np.array(m.nblk) - 1)
    bt = (m.index_of(goal)[0] // BLOCK).clip(0, np.array(m.nblk) - 1)
    passable[tuple(bs)] = passable[tuple(bt)] = 1  # they hold the free end points
    n = passable.size
    g = np.empty(n, np.float32)
    parent = np.empty(n, np.int32)
    flags = np.empty(n, np.uint8)
    heap = new_heap(1 << 20)
    while True:
        code, pops = B.block_astar_nb(passable, bs, bt, g, parent, flags, *heap)
        if code != B.HEAP_FULL:
            break
        heap = new_heap(2 * len(heap[0]))
    if code != B.FOUND:
        return None, int(pops)
    nodes = []
    node = int(np.ravel_multi_index(tuple(bt), passable.shape))
    while node >= 0:
        nodes.append(node)
        node = int(parent[node])
    return np.stack(np.unravel_index(np.array(nodes[::-1]), passable.shape), axis=1), int(pops)


def _free_point(m: SparseMap, chk: CollisionChecker, block: np.ndarray) -> np.ndarray | None:
    """A free point in ``block``: the centre of its cell farthest from every blocked cell
    (the block's centre in a far block), if that point is free."""
    t = int(m.table.reshape(m.nblk)[tuple(block)])
    if t == FAR:
        cell = block * BLOCK + BLOCK // 2
    elif t >= 0:
        c = int(np.argmax(m.pages[t]))
        cell = block * BLOCK + np.array([c >> 6, (c >> 3) & 7, c & 7])
    else:
        return None
    p = m.cell_centers(cell)[0]
    return p if chk.point_free(p) else None


def _window(m: SparseMap, run: np.ndarray, margin: int, inset: int) -> SparseMap:
    """The window of ``run``'s blocks and ``margin`` blocks around them, its bounds inset
    (see :meth:`~octopilot.sparse.SparseMap.window`): checks in it read no cell beyond it."""
    return m.window(run.min(axis=0) - margin, run.max(axis=0) + margin + 1, inset)


def _flood(chk: CollisionChecker, run: np.ndarray, margin: int, a: np.ndarray,
           b: np.ndarray | None, limit: int, apron: bool = False) -> int:
    """:func:`~octopilot.collision.connectable_nb` from ``a`` to ``b`` in the window of
    ``run``'s blocks of ``chk``'s map: 1 joined, 0 cut off in the window, -1 more than
    ``limit`` cells (> 0) reached first (so ``a`` is in no pocket of that size); ``b`` None:
    0 or -1 only. ``apron``: the window grows by its inset, so that the fill has the whole
    ``margin`` of room (a pocket test; a search's own window has not)."""
    radius = chk.radius
    inset = chk.geom.reach + 1
    if apron:
        margin += -(-inset // BLOCK)
    win = _window(chk.map, run, margin, inset)
    chk = CollisionChecker(win, radius)
    ia, ib = win.index_of(np.stack([a, a if b is None else b]))
    if b is None:
        ib[:] = -1
    mark = np.zeros(win.shape, np.uint8)
    queue = np.empty(win.cells if limit <= 0 else limit + 32, np.int64)
    return int(connectable_nb(chk.geom, ia, ib, radius - 1e-6, mark, queue, limit))


def _ends(m: SparseMap, chk: CollisionChecker, blocks: np.ndarray, first: int,
          here: np.ndarray, goal: np.ndarray, how: Corridor, tally: dict,
          refused: frozenset = frozenset()):
    """Where a run from ``blocks[first]`` (the point ``here``) may end, best first: the goal
    when it is at most two runs on; else free points of the blocks a run on that
    a flood fill does not find in a pocket (the coarse blocks pass through hollow tree
    crowns: a cloud marks only their surface), but for the blocks ``refused``."""
    if len(blocks) - 1 - first <= 2 * how.chunk:
        yield len(blocks) - 1, goal
        return
    for idx in range(first + how.chunk, first + 2 * how.chunk):
        if idx in refused:
            continue
        p = _free_point(m, chk, blocks[idx])
        if p is None:
            continue
        if _flood(chk, blocks[first:idx + 1], how.margin, p, here, how.pocket,
                  apron=True) == 0:
            tally["pockets"] += 1
            continue
        yield idx, p


def _run(planner, blocks: np.ndarray, first: int, here: np.ndarray, goal: np.ndarray,
         deadline: float, max_iterations: int | None, rng: np.random.Generator, tally: dict,
         how: Corridor, refused: frozenset = frozenset()):
    """One run of the fine search: ``(last block, its end point, path)`` or the RawPlan of a
    failure. A search that has not met its end within ``how.search_cap`` iterations asks a
    flood fill whether the window joins the two at all (milliseconds, where the search would
    take seconds to exhaust the window); if not, the window grows, then another end is
    tried, unless the start itself proves shut in the largest window (the run before it
    ended inside a hollow building it had entered from far off: every end would fail,
    each after exhausting the inside)."""
    chk = planner.checker
    m: SparseMap = chk.map
    res = None
    for tried, (last, there) in enumerate(_ends(m, chk, blocks, first, here, goal, how,
                                                tally, refused)):
        if tried >= how.ends:
            break
        run = blocks[first:last + 1]
        if tried > 0 and _flood(chk, run, how.margin << how.grow, here, None,
                                how.enclosure) == 0:
            tally["shut"] += 1
            break
        margin = how.margin
        for _ in range(how.grow + 1):
            win = _window(m, run, margin, chk.geom.reach + 1)
            tally["window_cells"] = max(tally["window_cells"], win.cells)
            sub = planner.window_planner(CollisionChecker(win, chk.radius))
            for cap in (how.search_cap, max_iterations):
                left = deadline - time.perf_counter()
                if left <= 0:
                    return RawPlan(PlanStatus.TIMEOUT, None, tally["iters"], tally["queries"],
                                   f"{planner.name}: time limit reached in the fine searches")
                res = sub.solve(here, there, time_limit=left, max_iterations=cap,
                                seed=int(rng.integers(1 << 62)) if planner.randomized else None)
                tally["iters"] += res.iterations
                tally["queries"] += res.map_queries
                if res.status == PlanStatus.SOLVED:
                    return last, there, res.path
                if cap == max_iterations:
                    break
                tally["floods"] += 1
                if _flood(chk, run, margin, here, there, 0) != 1:
                    break  # cut off in this window
            margin *= 2
    why = res.message if res is not None else "no end point found"
    status = PlanStatus.TIMEOUT if res is not None and res.status == PlanStatus.TIMEOUT \
        and time.perf_counter() >= deadline else PlanStatus.NO_PATH
    return RawPlan(status, None, tally["iters"], tally["queries"],
                   f"{planner.name}: no path found along coarse blocks {first}-"
                   f"{min(first + 2 * how.chunk, len(blocks) - 1)} of {len(blocks)} ({why})")


def _halfway(chk: CollisionChecker, path: np.ndarray) -> tuple[int, np.ndarray]:
    """The point halfway along ``path`` (its arc length) and the index of the segment it
    lies on; the nearest inner vertex when that point is not free."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    i = int(np.clip(np.searchsorted(arc, arc[-1] / 2, side="right") - 1, 0, len(path) - 2))
    f = (arc[-1] / 2 - arc[i]) / max(arc[i + 1] - arc[i], 1e-12)
    p = path[i] + f * (path[i + 1] - path[i])
    if chk.point_free(p, count=False):
        return i, p
    j = min(max(int(round(i + f)), 1), len(path) - 2) if len(path) > 2 else i
    return j - 1 if j == i + 1 else j, path[j]


def _stagger(planner, runs: list[np.ndarray], deadline: float, how: Corridor,
             rng: np.random.Generator, tally: dict, stats: dict) -> list[np.ndarray]:
    """One round of searches across the runs' joins: from halfway along each run's path to
    halfway along the next, in the window of that stretch's blocks and ``how.margin``
    around, by the run's planner with at most ``how.search_cap`` expansions; each result
    kept where shorter than the stretch. A run's end pins the path to one point of one
    coarse block, which the refinement cannot move around a tree; a second round joins at
    the first round's joins' middles, near the runs' ends again, now chosen by searches.
    Returns the new pieces (the first whole, each later one without its first point)."""
    chk = planner.checker
    m: SparseMap = chk.map
    inset = chk.geom.reach + 1
    mids = [_halfway(chk, r) for r in runs]
    out = [np.vstack([runs[0][:mids[0][0] + 1], mids[0][1][None]])]
    better = 0
    for k in range(len(runs) - 1):
        (i, a), (j, b) = mids[k], mids[k + 1]
        old = np.vstack([a[None], runs[k][i + 1:], runs[k + 1][1:j + 1], b[None]])
        piece = old
        left = deadline - time.perf_counter()
        if left > 0:
            win = _window(m, m.index_of(old) // BLOCK, how.margin, inset)
            sub = planner.window_planner(CollisionChecker(win, chk.radius))
            res = sub.solve(a, b, time_limit=left, max_iterations=how.search_cap,
                            seed=int(rng.integers(1 << 62)) if planner.randomized else None)
            tally["iters"] += res.iterations
            tally["queries"] += res.map_queries
            if res.status == PlanStatus.SOLVED and path_length(res.path) < path_length(old):
                piece = res.path
                better += 1
        out.append(piece[1:])
    i, b = mids[-1]
    out.append(np.vstack([b[None], runs[-1][i + 1:]])[1:])
    stats["staggered_better"] = stats.get("staggered_better", 0) + better
    return out


def at_scale(m) -> bool:
    """Whether planners plan coarse-to-fine on ``m``: a sparse map over :data:`SEARCH_CELLS`."""
    return isinstance(m, SparseMap) and m.cells > SEARCH_CELLS


def coarse_to_fine(planner, start: np.ndarray, goal: np.ndarray, *, deadline: float,
                   max_iterations: int | None, rng: np.random.Generator | None = None,
                   how: Corridor | None = None) -> RawPlan:
    """Plan ``start`` to ``goal`` on the planner's (large, sparse) map as the module says:
    the runs are searched by :meth:`~.base.Planner.window_planner` planners, the joined path
    goes through the planner's :meth:`~.base.Planner._join`; ``how`` says how to cut
    (default: the planner's ``corridor``); ``rng`` seeds a randomised planner's runs."""
    how = planner.corridor if how is None else how
    rng = np.random.default_rng() if rng is None else rng
    chk = planner.checker
    m: SparseMap = chk.map
    if chk.segment_free(start, goal, count=False):  # in sight: every planner's answer
        return RawPlan(PlanStatus.SOLVED, np.stack([start, goal]), 0, 1,
                       stats={"search_length": float(np.linalg.norm(goal - start))})
    t0 = time.perf_counter()
    blocks, pops = coarse_blocks(m, chk.radius, start, goal)
    stats: dict = {"coarse_expansions": pops, "coarse_s": time.perf_counter() - t0}
    if blocks is None:
        return RawPlan(PlanStatus.NO_PATH, None, pops, 1,
                       f"{planner.name}: no collision-free path (the goal's blocks are cut "
                       f"off from the start's; {pops} blocks expanded)", stats)
    pieces: list[np.ndarray] = []
    tally = {"iters": pops, "queries": 1, "window_cells": 0, "floods": 0, "pockets": 0,
             "shut": 0}
    taken: list[tuple[int, np.ndarray]] = []  # each run's first block and start point
    refused: dict[int, set] = {}  # per run's first block: ends whose next run failed
    backtracks = 0
    first, here = 0, start
    while first < len(blocks) - 1:
        found = _run(planner, blocks, first, here, goal, deadline, max_iterations, rng, tally,
                     how, frozenset(refused.get(first, ())))
        if isinstance(found, RawPlan):
            if (found.status is PlanStatus.NO_PATH and taken and backtracks < how.backtracks
                    and time.perf_counter() < deadline):
                # no end reached from this run's start: the run before ends elsewhere
                prev, prev_here = taken.pop()
                pieces.pop()
                refused.setdefault(prev, set()).add(first)
                first, here = prev, prev_here
                backtracks += 1
                continue
            found.stats.update(stats, backtracks=backtracks)
            return found
        last, there, piece = found
        taken.append((first, here))
        pieces.append(piece if not pieces else piece[1:])
        first, here = last, there
    runs = len(pieces)
    for _ in range(how.stagger if runs > 1 else 0):
        full = [pieces[0]] + [np.vstack([pieces[k - 1][-1:], pieces[k]])
                              for k in range(1, len(pieces))]
        pieces = _stagger(planner, full, deadline, how, rng, tally, stats)
    iters, queries = tally["iters"], tally["queries"]
    path = np.vstack(pieces)
    if how.stagger:  # a stretch's end at a vertex repeats it
        path = path[np.r_[True, np.any(path[1:] != path[:-1], axis=1)]]
    stats.update(window_cells=tally["window_cells"], floods=tally["floods"],
                 pockets=tally["pockets"], shut=tally["shut"], backtracks=backtracks,
                 coarse_blocks=len(blocks), runs=runs,
                 search_length=path_length(path), search_vertices=len(path))
    t1 = time.perf_counter()
    path, q, more = planner._join(path, deadline, how)
    stats.update(more, join_s=time.perf_counter() - t1)
    return RawPlan(PlanStatus.SOLVED, path, iters, queries + q, stats=stats)
