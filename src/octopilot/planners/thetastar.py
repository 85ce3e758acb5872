"""``thetastar``: any-angle search on the map's own cells, then shortcutting and polishing.

1. Lazy Theta* (Nash, Koenig & Tovey 2010, "Lazy Theta*: any-angle path planning and path
   length analysis in 3D") over the cells whose centre is free for the vehicle's radius,
   26-connected, from the start point to the goal point. Line of sight is read off the cell
   levels (see :mod:`._grid_kernels`): a walk over a byte array through cells that are wholly
   free, the exact checker being asked only for the pieces inside the start's and goal's own
   cells; where sight is blocked, Lazy Theta* falls back to grid edges, checked exactly. The
   heuristic is the distance to the goal over 4-cell blocks (an A* on the coarse grid of
   blocks holding a free centre, from the goal toward the start), interpolated without
   plateaus: it knows walls and dead ends (test zone, scenario B: 3,240 cells expanded instead
   of 273,441 with the Euclidean heuristic; E: about 20,000 instead of 378,097).
2. Greedy shortcutting (each kept vertex to the furthest later vertex in sight).
3. Vertex polishing, in rounds of finer subdivision: each inner vertex moves toward the segment
   joining its neighbours as far as its two segments stay free, which pulls the path taut around
   the obstacles (the rounded corners of obstacles inflated by the radius) and spreads vertices
   along those arcs.

Every segment of the result is checked exactly (:func:`~octopilot.collision.segment_free_nb`),
so it passes the checker's verification. The cell levels are kept per checker and
shared by every planner built on it (the levels are filled as searches meet cells).
"""

from __future__ import annotations

import math
import time
import weakref
from typing import ClassVar

import numpy as np

from ..collision import CollisionChecker
from ..errors import InputError
from . import _grid_kernels as K
from .base import Planner, PlanStatus, RawPlan, path_length, register_planner, warmup_detour
from .corridor import DEFAULT, SCHEDULE

__all__ = ["ThetaStar", "cell_levels", "lattice_joins", "lattice_path", "lattice_path_py",
           "refine_path", "REFINE_SCHEDULE"]

#: heap pops per kernel call between two looks at the clock
_BUDGET = 1 << 11

#: (subdivision spacing m, polish sweeps, smallest move m) per polishing round
REFINE_SCHEDULE: tuple[tuple[float, int, float], ...] = (
    (1.0, 30, 2e-3),
    (0.3, 40, 1e-3),
    (0.12, 40, 5e-4),
)

_LEVELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cell_levels(checker: CollisionChecker) -> np.ndarray:
    """The checker's cell levels (0 centre not free, 1 centre free, 2 cube free), one array
    per checker, filled by the kernels as they meet cells (:data:`~._grid_kernels.UNSET`
    where none has yet): a search touches a small part of a 13 M-cell grid, and classifying
    all of it up front cost a second."""
    lev = _LEVELS.get(checker)
    if lev is None:
        lev = np.full(checker.map.shape, K.UNSET, dtype=np.uint8)
        _LEVELS[checker] = lev
    return lev


#: polish sweeps per kernel call between two looks at the clock (sweeps are independent, so
#: cutting a round into calls changes no result)
_SWEEP_CHUNK = 5


def refine_path(geom, path: np.ndarray, schedule=REFINE_SCHEDULE, *,
                deadline: float = float("inf"), reach: int = 0) -> tuple[np.ndarray, int, bool]:
    """Shortcut then polish ``path`` (every segment free) in rounds; returns (path, checks,
    whether every round ran). ``reach``: the shortcuts' longest jump in vertices (0: any).

    Each round subdivides to the round's spacing, polishes, then shortcuts greedily (which
    drops the vertices a straight stretch no longer needs). Anytime: every step keeps every
    segment free, so past ``deadline`` (``time.perf_counter()`` seconds) it stops between
    polish calls and returns the path so far.
    """
    p, q = K.shortcut_greedy_nb(geom, np.ascontiguousarray(path, dtype=np.float64), reach)
    for spacing, sweeps, min_move in schedule:
        if len(p) < 3:
            break  # a straight segment: nothing to polish
        if time.perf_counter() >= deadline:
            return p, q, False
        p, dq = K.subdivide_nb(geom, p, spacing)
        q += dq
        left = sweeps
        memo = K.polish_memo(len(p))
        while left > 0 and time.perf_counter() < deadline:
            chunk = min(_SWEEP_CHUNK, left)
            dq, done = K.polish_nb(geom, p, chunk, min_move, 1e-4, memo)
            q += dq
            left = 0 if done < chunk else left - chunk  # fewer sweeps done: converged
        if left > 0 and time.perf_counter() >= deadline:
            return p, q, False  # subdivided, partly polished: longer lists, still free
        p, dq = K.shortcut_greedy_nb(geom, p, reach)
        q += dq
    return p, q, True


class _Workspace:
    """Search arrays sized to one grid, reused from solve to solve (9 bytes a cell: 12.9 M
    cells, the test zone up to z = 5 m, take 116 MB)."""

    def __init__(self, n_cells: int) -> None:
        self.g = np.empty(n_cells + 2, np.float32)
        self.parent = np.empty(n_cells + 2, np.int32)
        self.flags = np.zeros(n_cells + 2, np.uint8)
        self.heap = K.new_heap(1 << 16)
        self.st = np.zeros(K.ST_LEN, np.int64)


_COARSE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def coarse_distances(checker: CollisionChecker, start: np.ndarray, goal: np.ndarray,
                     factor: int, slack: float = 1.5):
    """Distances (float32, on blocks of ``factor`` cells) from ``goal`` over the blocks holding
    a free cell centre, settled up to ``slack`` times the start's; returns (field, block size
    in metres, settled range)."""
    cache = _COARSE.setdefault(checker, {})
    if factor not in cache:
        shape = tuple(-(-s // factor) for s in checker.map.shape)
        cfree = np.empty(shape, np.uint8)
        K.coarse_free_nb(checker.geom, factor, cfree)
        cache[factor] = [cfree, np.empty(shape, np.float32), np.empty(cfree.size, np.uint8),
                         K.new_heap(2 * cfree.size + 32)]
    entry = cache[factor]
    cfree, dist, done = entry[:3]
    cres = checker.map.resolution * factor
    while True:
        hfloor = K.coarse_dijkstra_nb(cfree, cres, checker.geom.origin, goal, start, slack, dist,
                                      done, *entry[3])
        if hfloor >= 0:
            return dist, cres, float(hfloor)
        entry[3] = K.new_heap(2 * len(entry[3][0]))  # rare: start again with twice the room


def _links(geom, levels, p, to_p):
    """Cells the point ``p`` links to: within LINK cells, or twice, ... up to MAX_LINK."""
    q = 0
    for link in range(K.LINK, K.MAX_LINK + 1, K.LINK):
        out = np.zeros((2 * link + 1,) * 3, np.uint8)
        *cell, dq = K.endpoint_links_nb(geom, levels, p[0], p[1], p[2], to_p, out)
        q += dq
        if out.any():
            break
    return out, np.array(cell, np.int64), q


def _lattice_flood(checker: CollisionChecker, start: object, goal: object, edges: bool,
                   ) -> tuple[np.ndarray | None, int]:
    """:func:`~._grid_kernels.lattice_flood_nb` between two points: the path it found
    (start, cell centres, goal) or None, and the exact checks made."""
    geom = checker.geom
    levels = cell_levels(checker)
    a = np.asarray(start, dtype=np.float64).reshape(3)
    b = np.asarray(goal, dtype=np.float64).reshape(3)
    slink, scell, q1 = _links(geom, levels, a, False)
    glink, gcell, q2 = _links(geom, levels, b, True)
    if not slink.any() or not glink.any():
        return None, q1 + q2
    mark = np.zeros(levels.shape, np.uint8)
    queue = np.empty(levels.size, np.int64)
    parent = np.empty(levels.size, np.int32)
    st = np.zeros(K.ST_LEN, np.int64)
    last = int(K.lattice_flood_nb(geom, levels, slink, scell, glink, gcell, mark, queue,
                                  parent, edges, st))
    checks = q1 + q2 + int(st[K.ST_EXACT])
    if last < 0:
        return None, checks
    cells = []
    while last >= 0:
        cells.append(last)
        last = int(parent[last])
    idx = np.stack(np.unravel_index(np.array(cells[::-1]), levels.shape), axis=1)
    return np.vstack([a, geom.origin + (idx + 0.5) * geom.res, b]), checks


def lattice_joins(checker: CollisionChecker, start: object, goal: object) -> bool:
    """False when thetastar's search from ``start`` to ``goal`` could only exhaust (end
    ``NO_PATH``) unless the straight segment is free: no cell the start links to reaches one
    the goal links to through the 26-connected cells with a free centre, the graph the search
    expands (:func:`~._grid_kernels.lattice_flood_nb` without the edge checks: True only
    says a path may exist). Tens of milliseconds where the search takes seconds to
    exhaust a large optimistic map; tighter than :meth:`CollisionChecker.connectable`, which
    floods cell centres by the clearance field alone (a superset that can join the ends
    past cells no plan may hold: an explorer held on real PX4 ran out of time behind
    4.8 s searches with that flood joined)."""
    return _lattice_flood(checker, start, goal, False)[0] is not None


def lattice_path(checker: CollisionChecker, start: object, goal: object,
                 ) -> tuple[np.ndarray | None, int]:
    """A path from ``start`` to ``goal`` over thetastar's own graph with every grid edge
    checked, found breadth first (:func:`~._grid_kernels.lattice_flood_nb` with its edge
    checks): ``(points, exact checks)``, the points the start, cell centres, the goal (every
    segment free), or None when no path of grid edges joins them (no proof: sight lines
    pass where grid edges do not). Fewest cells, not shortest: :func:`refine_path`
    straightens it. What a held explorer flies when its search has run out of time with the
    graph joined: the flood ends where the search had not in 4.8 s (test zone D, real PX4)."""
    return _lattice_flood(checker, start, goal, True)


def lattice_path_py(checker: CollisionChecker, start: object, goal: object) -> np.ndarray | None:
    """Plain twin of :func:`lattice_path`: a dict-and-deque breadth-first search over the same
    graph in the same order (levels from :func:`~._grid_kernels.cell_levels_nb`, edges by
    :func:`~octopilot.collision.segment_free_nb` unless both cubes are free)."""
    from collections import deque

    geom = checker.geom
    levels = np.full(checker.map.shape, K.UNSET, dtype=np.uint8)
    K.cell_levels_nb(geom, levels)
    a = np.asarray(start, dtype=np.float64).reshape(3)
    b = np.asarray(goal, dtype=np.float64).reshape(3)
    slink, scell, _ = _links(geom, levels, a, False)
    glink, gcell, _ = _links(geom, levels, b, True)

    def linked(mask, cell):
        w = mask.shape[0] // 2
        out = []
        for o in np.argwhere(mask):  # C order, as the kernel's loops
            c = tuple(int(v) for v in cell + o - w)
            if all(0 <= c[d] < levels.shape[d] for d in range(3)):
                out.append(c)
        return out

    def centre(c):
        return geom.origin + (np.array(c) + 0.5) * geom.res

    goals = set(linked(glink, gcell))
    parent: dict = {}
    queue: deque = deque()
    found = None
    for c in linked(slink, scell):
        if c in goals:
            parent[c], found = None, c
            break
        if c not in parent:
            parent[c] = None
            queue.append(c)
    while queue and found is None:
        c = queue.popleft()
        for o in K.OFFS26:
            n = tuple(int(v) for v in np.add(c, o))
            if not all(0 <= n[d] < levels.shape[d] for d in range(3)) or n in parent:
                continue
            if levels[n] == 0:
                continue
            both_free = levels[c] == 2 and levels[n] == 2
            if not both_free and not K.segment_free_nb(geom, *centre(c), *centre(n)):
                continue
            parent[n] = c
            if n in goals:
                found = n
                break
            queue.append(n)
    if found is None:
        return None
    cells = [found]
    while parent[cells[-1]] is not None:
        cells.append(parent[cells[-1]])
    return np.vstack([a, *[centre(c) for c in cells[::-1]], b])


def grid_search(checker: CollisionChecker, start: np.ndarray, goal: np.ndarray, *,
                theta: bool, weight: float, coarse: int = 0, deadline: float = float("inf"),
                max_iterations: int | None = None, workspace: _Workspace | None = None,
                heuristic: tuple | None = None):
    """Run :func:`~._grid_kernels.grid_search_nb` to the end (``coarse`` > 0: with the
    heuristic of :func:`coarse_distances` on blocks of that many cells, or the one given as
    ``heuristic``, that function's result for the same ends). Every segment of the returned
    path passes :func:`~octopilot.collision.segment_free_nb`.

    Returns ``(code, path or None, expansions, exact checks, sight checks)``.
    """
    geom = checker.geom
    levels = cell_levels(checker)
    n_cells = levels.size
    if workspace is None:
        workspace = _Workspace(n_cells)
    ws = workspace
    if heuristic is not None:
        hfield, cres, hfloor = heuristic
    elif coarse > 0:
        hfield, cres, hfloor = coarse_distances(checker, start, goal, coarse)
    else:
        hfield, cres, hfloor = _no_coarse()
    slink, scell, q1 = _links(geom, levels, start, False)
    glink, gcell, q2 = _links(geom, levels, goal, True)
    K.grid_search_init_nb(geom, levels, start, goal, slink, scell, ws.g, ws.parent, ws.flags,  # type: ignore[call-arg]
                          *ws.heap, ws.st, weight, hfield, cres, hfloor)
    max_iter = np.iinfo(np.int64).max if max_iterations is None else int(max_iterations)
    code = K.MAX_ITER  # the heuristic may have used the time up already
    while time.perf_counter() <= deadline:
        code = K.grid_search_nb(geom, levels, start, goal, slink, scell, glink, gcell, theta,  # type: ignore[call-arg]
                                weight, hfield, cres, hfloor, ws.g, ws.parent, ws.flags, *ws.heap,
                                ws.st, _BUDGET, max_iter)
        if code == K.HEAP_FULL:
            ws.heap = K.grow_heap(ws.heap, int(ws.st[K.ST_SIZE]))
        elif code != K.CONTINUE:
            break
        elif time.perf_counter() > deadline:
            code = K.MAX_ITER
            break
    st = ws.st
    path = None
    if code == K.FOUND:
        nodes = []
        n = n_cells + 1
        while n >= 0:
            nodes.append(n)
            n = int(ws.parent[n])
        cells = np.array(nodes[::-1][1:-1], dtype=np.int64)
        ijk = np.stack(np.unravel_index(cells, levels.shape), axis=1)
        path = np.vstack([start, checker.map.cell_centers(ijk), goal])
        # segments the levels proved free, made to pass the (cautious) checker as well
        path, q3, ok = K.make_checked_nb(geom, path, 8)
        q2 += q3
        if not ok:  # pragma: no cover - a free segment the checker keeps rejecting
            code, path = K.EXHAUSTED, None
    return code, path, int(st[K.ST_ITER]), int(st[K.ST_EXACT]) + q1 + q2, int(st[K.ST_LOS])


def _no_coarse() -> tuple[np.ndarray, float, float]:
    """The heuristic arguments of a search without the coarse heuristic (field, block size,
    settled range): plain Euclidean."""
    return np.zeros((1, 1, 1), np.float32), 0.0, np.inf


def compile_search(checker: CollisionChecker, start: np.ndarray, goal: np.ndarray, *,
                   theta: bool, weight: float, init: bool = False) -> None:
    """Compile (or load) :func:`~._grid_kernels.grid_search_nb` (``init``: its set-up,
    ``grid_search_init_nb``) for the arguments :func:`grid_search` gives it, by one call with
    no links on an empty heap (it returns at once): a cold compile's helper starts with the
    search, the largest kernel (5 s of a 15 s compile), and this process compiles the set-up."""
    levels = cell_levels(checker)
    ws = _Workspace(levels.size)
    link = np.zeros((1, 1, 1), np.uint8)
    cell = np.zeros(3, np.int64)
    if init:
        K.grid_search_init_nb(checker.geom, levels, start, goal, link, cell, ws.g, ws.parent,  # type: ignore[call-arg]
                              ws.flags, *ws.heap, ws.st, weight, *_no_coarse())
        return
    K.grid_search_nb(checker.geom, levels, start, goal, link, cell, link, cell, theta,  # type: ignore[call-arg]
                     weight, *_no_coarse(), ws.g, ws.parent, ws.flags, *ws.heap, ws.st,
                     _BUDGET, np.iinfo(np.int64).max)


@register_planner("thetastar")
class ThetaStar(Planner):
    """Lazy Theta* on the full-resolution grid, then shortcutting and vertex polishing.

    Parameters
    ----------
    checker : CollisionChecker
    weight : float, heuristic weight (default 1.1: on the test zone it cuts the cells expanded
        3 to 20 times, E from 19,893 to 1,020, for paths within 0.2% of those of weight 1, as
        the polishing pulls them taut; a large weight may pick a longer way around an
        obstacle).
    coarse : int, block size in cells of the coarse-grid heuristic (default 4; 0 for the plain
        Euclidean heuristic, admissible but blind to walls).
    refine : bool, shortcut and polish the searched path (default True).
    alternate : bool or number, also search with weight 1 (when ``weight`` is not 1; reusing
        the coarse heuristic), and refine the shorter of the two searched paths after greedy
        shortcutting (default False). A number caps that search at that many times the
        cells the weighted search expanded (True: no cap); a search the cap stops keeps the
        weighted path. A weighted search can commit to a longer way around an obstacle that
        polishing cannot leave: on 20 random warehouse pairs (0.1 m, radius 0.4 m,
        ``benchmarks/bench_quality.py``) the default came within 1.35% of the best path any
        planner found, with ``alternate`` True or 4 within 0.61% (2: 1.35%; median 13.3 ms
        against 12.5 ms, largest 46.8 ms with 4 and 50.8 ms uncapped against 35.7 ms). On
        the test zone it gains 0.16% on scenario F and nothing elsewhere, for 1.6-2.3 times
        the time with 4 (scenario E 192 against 85 ms; 570 ms uncapped): the search at
        weight 1 costs 16-57 us a cell expanded, as at weight 1.1.

    ``iterations`` are cell expansions; ``map_queries`` count exact checks (endpoint links,
    sight lines crossing cells that are not wholly free, grid edges, refinement) plus the sight
    lines read off the cell levels; ``stats`` splits them and gives the searched length.

    A time limit is checked after the coarse heuristic, between search batches of 2,048 heap
    pops and between refinement kernel calls: a limit the search cannot meet is a timeout;
    one that falls in the refinement returns the searched path refined so far
    (``stats["refined"]`` False). A limit is overrun by at most one kernel call (the coarse
    heuristic's Dijkstra, about 14 ms on the test zone, is the longest).

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> from octopilot.collision import CollisionChecker
    >>> m = OccupancyMap.from_boxes([(1, 1.2, -2, 0.5, 0, 2)], resolution=0.1,
    ...                             bounds=[-1, 3, -2, 2, 0, 2])
    >>> res = ThetaStar(CollisionChecker(m, 0.3)).solve([0, -1, 1], [2, -1, 1])
    >>> bool(res), round(res.length, 1)  # around the wall's end at y = 0.5
    (True, 4.5)
    """

    kernels: ClassVar[tuple[tuple[str, str], ...]] = tuple(
        ("octopilot.planners._grid_kernels", f) for f in (
            "grid_search_nb", "polish_nb", "endpoint_links_nb", "coarse_dijkstra_nb"))
    compile_estimate: ClassVar[float] = 10.0

    def __init__(self, checker: CollisionChecker, *, weight: float = 1.1, coarse: int = 4,
                 refine: bool = True, alternate: bool = False) -> None:
        try:
            weight = float(weight)
        except (TypeError, ValueError) as exc:
            raise InputError(f"thetastar: weight must be a number, got {weight!r}") from exc
        if not np.isfinite(weight) or weight < 0:
            raise InputError(f"thetastar: weight must be >= 0, got {weight:g}")
        if not isinstance(coarse, int | np.integer) or coarse < 0:
            raise InputError(f"thetastar: coarse must be an integer >= 0, got {coarse!r}")
        if isinstance(alternate, bool | np.bool_):
            alt = math.inf if alternate else 0.0
        else:
            try:
                alt = float(alternate)
            except (TypeError, ValueError):
                alt = math.nan
            if not alt >= 0:
                raise InputError(f"thetastar: alternate must be true, false or a number >= 0 "
                                 f"(times the weighted search's expansions), got "
                                 f"{alternate!r}")
        super().__init__(checker, weight=weight, coarse=int(coarse), refine=bool(refine),
                         alternate=alternate)
        self.weight = weight
        self.coarse = int(coarse)
        self.refine = bool(refine)
        self.alternate = alt if weight != 1.0 else 0.0
        self._ws: _Workspace | None = None

    corridor = DEFAULT

    def _window_options(self):
        # the joined path is refined whole; a window's search is not searched again
        return {**self.options, "refine": False, "alternate": False}

    def _join(self, path, deadline, how):
        if not self.refine or time.perf_counter() >= deadline:
            return path, 0, {"refined": False}
        path, q, complete = refine_path(self.checker.geom, path, SCHEDULE, deadline=deadline,
                                        reach=how.reach)
        return path, q, {"refined": complete}

    def _helper_job(self):
        # the helper searches without the coarse heuristic (its hfield argument is of the same
        # type), then refines and verifies; this process compiles the endpoint checks and that
        # heuristic, then what the helper reaches last, last first
        return self.name, {**self.options, "coarse": 0}

    def _warm_solve(self, start: np.ndarray, goal: np.ndarray) -> None:
        compile_search(self.checker, start, goal, theta=True, weight=self.weight)
        super()._warm_solve(start, goal)

    def _compile_own_share(self, chk: CollisionChecker, start: np.ndarray,
                           goal: np.ndarray) -> None:
        # the helper compiles the search, then runs _solve forward: the sight check, the
        # endpoint links, the search's set-up, make_checked, the refinement, the verification
        # (this process: those last first, down to the set-up)
        super()._compile_own_share(chk, start, goal)
        if self.coarse > 0:
            coarse_distances(chk, start, goal, self.coarse)
        around = warmup_detour(chk, start, goal)
        chk.segments_free(around[:-1], around[1:], count=False)  # as Planner.verify does
        if self.refine:  # refine_path's kernels, last first
            p = np.ascontiguousarray(around, dtype=np.float64)
            K.polish_nb(chk.geom, p.copy(), 1, 1e-3, 1e-4, K.polish_memo(len(p)))
            K.subdivide_nb(chk.geom, p, 0.5)
            K.shortcut_greedy_nb(chk.geom, p, 0)
        K.make_checked_nb(chk.geom, around, 8)
        compile_search(chk, start, goal, theta=True, weight=self.weight, init=True)

    def _solve(self, start, goal, *, rng, deadline, max_iterations) -> RawPlan:
        chk = self.checker
        geom = chk.geom
        # in sight already: the search would return this segment
        if K.segment_free_nb(geom, *start, *goal):
            return RawPlan(PlanStatus.SOLVED, np.stack([start, goal]), 0, 1,
                           stats={"exact_checks": 1, "sight_checks": 0,
                                  "search_length": float(np.linalg.norm(goal - start))})
        levels = cell_levels(chk)
        if self._ws is None:
            self._ws = _Workspace(levels.size)
        heuristic = (coarse_distances(chk, start, goal, self.coarse) if self.coarse > 0
                     else _no_coarse())
        code, path, iters, exact, los = grid_search(
            chk, start, goal, theta=True, weight=self.weight, deadline=deadline,
            max_iterations=max_iterations, workspace=self._ws, heuristic=heuristic)
        exact += 1
        stats = {"exact_checks": exact, "sight_checks": los}
        now = time.perf_counter()
        if code == K.FOUND and self.alternate > 0 and now < deadline:
            left = None if max_iterations is None else max(max_iterations - iters, 1)
            if math.isfinite(self.alternate):  # a few times the weighted search's work
                cap = max(int(self.alternate * iters), 1)
                left = cap if left is None else min(left, cap)
            # half the time left at most: the refinement keeps the other half
            code2, path2, iters2, exact2, los2 = grid_search(
                chk, start, goal, theta=True, weight=1.0, deadline=now + (deadline - now) / 2,
                max_iterations=left, workspace=self._ws, heuristic=heuristic)
            iters += iters2
            exact += exact2
            los += los2
            stats["alternate_expansions"] = iters2
            if code2 == K.FOUND:
                a, qa = K.shortcut_greedy_nb(geom, np.ascontiguousarray(path, np.float64), 0)
                b, qb = K.shortcut_greedy_nb(geom, np.ascontiguousarray(path2, np.float64), 0)
                exact += qa + qb
                stats["alternate_length"] = path_length(path2)
                if path_length(b) < path_length(a):
                    path = path2
                    stats["alternate_chosen"] = True
            stats.update(exact_checks=exact, sight_checks=los)
        if code == K.EXHAUSTED:
            return RawPlan(PlanStatus.NO_PATH, None, iters, exact + los,
                           f"thetastar: no collision-free path ({iters} cells expanded)", stats)
        if code != K.FOUND:
            why = ("iteration limit" if max_iterations is not None and iters >= max_iterations
                   else "time limit")
            return RawPlan(PlanStatus.TIMEOUT, None, iters, exact + los,
                           f"thetastar: {why} reached after {iters} expansions", stats)
        stats["search_length"] = path_length(path)
        stats["search_vertices"] = len(path)
        if self.refine and time.perf_counter() >= deadline:
            stats["refined"] = False  # anytime: the searched path is verified and returned
        elif self.refine:
            path, q, complete = refine_path(geom, path, deadline=deadline)
            exact += q
            stats["exact_checks"] = exact
            stats["refined"] = complete
        return RawPlan(PlanStatus.SOLVED, path, iters, exact + los, stats=stats)
