"""``astar``: the study's A* on a 26-connected lattice anchored at the start.

The lattice is ``start + step * (i, j, k)`` for the integer triples that keep a node inside the
map's bounds; an edge is valid when its segment is collision-free for the vehicle's radius; the
heuristic is the Euclidean distance to the goal, and the goal is reached from a node within one
step of it and in line of sight. Unlike the study's set-based open list, the open list is a
binary heap (Hart, Nilsson & Raphael 1968, "A formal basis for the heuristic determination of
minimum cost paths"), and edges are checked lazily, when they could close their node (Cohen,
Phillips & Likhachev 2014, "Planning single-arm manipulations with n-arm robots", Lazy Weighted
A*): the path is the same optimal lattice path, for far fewer segment checks.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import numpy as np

from .._validate import as_radius
from ..collision import CollisionChecker
from ..errors import InputError
from . import _grid_kernels as K
from .base import Planner, PlanStatus, RawPlan, register_planner
from .corridor import Corridor

__all__ = ["AStar"]

#: heap pops per kernel call between two looks at the clock
_BUDGET = 4096
#: expansions the reverse probe from the goal may spend, taking turns with the forward search
GOAL_PROBE_EXPANSIONS = 2048
#: heap pops per turn while the probe runs
_PROBE_TURN = 256
#: refuse lattices larger than this (a step typo like 1e-4 would exhaust memory)
MAX_LATTICE_NODES = 50_000_000


def lattice_extent(start: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   step: float) -> tuple[np.ndarray, np.ndarray]:
    """First index ``imin`` (<= 0) and node counts ``dims`` of the lattice inside [lo, hi]."""
    eps = 1e-9
    imin = -np.floor((start - lo) / step + eps).astype(np.int64)
    imax = np.floor((hi - start) / step + eps).astype(np.int64)
    return imin, (imax - imin + 1).astype(np.int64)


@register_planner("astar")
class AStar(Planner):
    """The study's lattice A*.

    Parameters
    ----------
    checker : CollisionChecker
    step : float, lattice step in metres (default 0.4, the study's).
    retry_step : float or None
        Not in the study: when the lattice is exhausted without reaching the goal (a passage
        whose free band falls between two lattice rows lets no lattice line through, like the
        test zone's room-1 door from (0, 0, 1)), search once more on a lattice of this step
        (default 0.1 m), anchored at the same start. Straight to the fine lattice, not by
        halving: exhausting an intermediate lattice costs more than the fine search (scenario D:
        0.2 m lattice exhausted in 0.9 s, 0.1 m lattice solved in 7 ms). ``None`` keeps the
        study's single lattice. The retry's heuristic is the tighter lattice distance of
        :func:`~octopilot.planners._grid_kernels.lattice_h` rather than the study's Euclidean
        one: the same optimal lattice cost for 2.7 times fewer expansions on scenario D.
    goal_probe : bool
        Not in the study, and it changes no path: first search backwards from the goal for at
        most ``GOAL_PROBE_EXPANSIONS`` nodes; when the goal's side of the lattice is a pocket
        the start is not in, the lattice has no path and the forward search is skipped (test
        zone D: the room behind the door). Its expansions and checks count in the result.

    ``iterations`` in the result are node expansions (both lattices); ``map_queries`` the
    checks made: one point check per lattice node touched, and the segment checks (edges, and
    the final link to the goal). ``stats["steps_tried"]`` lists the lattice steps searched.

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> from octopilot.collision import CollisionChecker
    >>> m = OccupancyMap.from_boxes([(1, 1.2, -2, 0.5, 0, 2)], resolution=0.1,
    ...                             bounds=[-1, 3, -2, 2, 0, 2])
    >>> res = AStar(CollisionChecker(m, 0.3)).solve([0, -1, 1], [2, -1, 1])
    >>> bool(res), round(res.length, 2)  # around the wall's end at y = 0.5
    (True, 5.06)
    """

    kernels: ClassVar[tuple[tuple[str, str], ...]] = (
        ("octopilot.planners._grid_kernels", "lattice_astar_nb"),)
    compile_estimate: ClassVar[float] = 8.0
    corridor = Corridor(stagger=0)  # staggered searches: measured for thetastar only

    def __init__(self, checker: CollisionChecker, *, step: float = 0.4,
                 retry_step: float | None = 0.1, goal_probe: bool = True) -> None:
        step = as_radius(step, "astar: step")
        if retry_step is not None:
            retry_step = as_radius(retry_step, "astar: retry_step")
        super().__init__(checker, step=step, retry_step=retry_step, goal_probe=bool(goal_probe))
        self.step = step
        self.retry_step = retry_step
        self.goal_probe = bool(goal_probe)

    def _solve(self, start, goal, *, rng, deadline, max_iterations) -> RawPlan:
        raw = self._search(start, goal, self.step, deadline, max_iterations,
                           probe=self.goal_probe)
        tried = [self.step]
        raw.stats["steps_tried"] = tried
        if (raw.status is not PlanStatus.NO_PATH or self.retry_step is None
                or self.retry_step >= self.step):
            return raw
        first = raw
        left = None if max_iterations is None else max_iterations - first.iterations
        b = self.checker.map.bounds
        n_fine = math.prod(int(d) for d in lattice_extent(start, b[0], b[1],
                                                          self.retry_step)[1])
        if n_fine > MAX_LATTICE_NODES:
            first.message += (f"; the {self.retry_step:g} m retry lattice would have "
                              f"{n_fine:,} nodes, not tried")
            return first
        if left is not None and left < 1:
            first.status = PlanStatus.TIMEOUT
            first.message = f"astar: iteration limit reached after {first.iterations} expansions"
            return first
        raw = self._search(start, goal, self.retry_step, deadline, left, probe=False,
                           octile=True)
        tried.append(self.retry_step)
        raw.iterations += first.iterations
        raw.kernel_queries += first.kernel_queries
        raw.stats["goal_side_sealed"] = first.stats.get("goal_side_sealed", False)
        raw.stats["steps_tried"] = tried
        if raw.status is PlanStatus.NO_PATH:
            raw.message = (f"astar: no collision-free path on the {self.step:g} m nor the "
                           f"{self.retry_step:g} m lattice ({raw.iterations} nodes expanded)")
        elif raw.status is PlanStatus.TIMEOUT:
            why = ("iteration limit" if max_iterations is not None
                   and raw.iterations >= max_iterations else "time limit")
            raw.message = (f"astar: {why} reached after {raw.iterations} expansions "
                           "(both lattices)")
        return raw

    def _terminals(self, start, goal, step) -> tuple[list[np.ndarray], int]:
        """Lattice nodes within one step of the goal and in its line of sight (and checks)."""
        chk = self.checker
        b = chk.map.bounds
        imin, dims = lattice_extent(start, b[0], b[1], step)
        base = np.floor((goal - start) / step).astype(np.int64)
        out, queries = [], 0
        for d in np.ndindex(4, 4, 4):
            k = base + np.array(d) - 1
            if np.any(k < imin) or np.any(k >= imin + dims):
                continue
            node = start + k * step
            if np.linalg.norm(node - goal) > step * (1.0 + 1e-9):  # the kernel's goal test
                continue
            queries += 2
            if chk.point_free(node, count=False) and chk.segment_free(node, goal, count=False):
                out.append(node)
        return out, queries

    def _search(self, start, goal, step, deadline, max_iterations, *, probe: bool,
                octile: bool = False) -> RawPlan:
        """A* on the lattice of ``step`` anchored at ``start``.

        With ``probe``, a reverse search from a terminal node (a lattice node within one step
        of the goal and in its sight) toward the start runs alongside, in turns, for at most
        ``GOAL_PROBE_EXPANSIONS``: when it runs out of nodes having closed every terminal node,
        the goal's side of the lattice is a pocket the start is not in, so no lattice path
        exists and the forward search stops instead of exhausting the (much larger) start
        side (test zone D: the room behind its door, ~1,600 nodes against ~10,000). The probe
        never changes a path: it checks every edge in the direction a forward path would fly
        it, so it can only end a search that would have found none.
        """
        limit = np.iinfo(np.int64).max if max_iterations is None else int(max_iterations)
        fwd = _LatticeSearch(self.checker, start, goal, step, octile=octile)
        rev: _LatticeSearch | None = None
        terminals: list[np.ndarray] = []
        extra = 0
        if probe:
            terminals, extra = self._terminals(start, goal, step)
            if not terminals:
                return RawPlan(PlanStatus.NO_PATH, None, 0, extra,
                               f"astar: no node of the {step:g} m lattice sees the goal",
                               {"goal_side_sealed": True, "step": step})
            rev = _LatticeSearch(self.checker, terminals[0], start, step, reverse=True)
        sealed = False
        probe_done = 0  # expansions of a finished probe (they count against the limit)
        while True:
            spent = probe_done + (rev.iterations if rev is not None else 0)
            code = fwd.advance(_PROBE_TURN if rev is not None else _BUDGET, limit - spent)
            if code == K.CONTINUE and time.perf_counter() > deadline:
                code = K.MAX_ITER
            if code != K.CONTINUE:
                break
            if rev is not None:
                budget = min(GOAL_PROBE_EXPANSIONS, limit - fwd.iterations)
                rc = rev.advance(_PROBE_TURN, budget)
                if rc == K.EXHAUSTED and all(rev.closed_at(t) for t in terminals[1:]):
                    sealed = True
                    break
                if rc != K.CONTINUE:
                    extra += rev.queries
                    probe_done = rev.iterations
                    rev = None  # reachable, out of budget, or another pocket: stop probing
        if rev is not None:
            extra += rev.queries
            probe_done = rev.iterations
        iters = fwd.iterations + probe_done
        queries = fwd.queries + extra
        stats = {"lattice_nodes": fwd.n_nodes, "step": step, "goal_side_sealed": sealed,
                 "segment_checks": int(fwd.st[K.ST_EXACT]),
                 "point_checks": int(fwd.st[K.ST_POINT])}
        if sealed:
            return RawPlan(PlanStatus.NO_PATH, None, iters, queries,
                           f"astar: no collision-free path on the {step:g} m lattice (the "
                           f"goal's side is sealed; {iters} nodes expanded)", stats)
        if code == K.FOUND:
            return RawPlan(PlanStatus.SOLVED, fwd.path(), iters, queries, stats=stats)
        if code == K.EXHAUSTED:
            return RawPlan(PlanStatus.NO_PATH, None, iters, queries,
                           f"astar: no collision-free path on the {step:g} m lattice "
                           f"({iters} nodes expanded)", stats)
        why = ("iteration limit" if max_iterations is not None and iters >= max_iterations
               else "time limit")
        return RawPlan(PlanStatus.TIMEOUT, None, iters, queries,
                       f"astar: {why} reached after {iters} expansions", stats)


class _LatticeSearch:
    """One resumable lattice A* (the kernel runs in budgets of heap pops)."""

    def __init__(self, checker: CollisionChecker, start: np.ndarray, goal: np.ndarray,
                 step: float, *, reverse: bool = False, octile: bool = False) -> None:
        b = checker.map.bounds
        self.reverse = reverse
        self.octile = octile
        self.geom = checker.geom
        self.start, self.goal, self.step = start, goal, step
        self.imin, self.dims = lattice_extent(start, b[0], b[1], step)
        self.n_nodes = n = math.prod(int(d) for d in self.dims)  # Python ints: no overflow
        if n > MAX_LATTICE_NODES:
            raise InputError(
                f"astar: a {step:g} m lattice over these bounds has {n:,} nodes "
                f"(more than {MAX_LATTICE_NODES:,}); use a larger step")
        self.g = np.empty(n + 1, np.float64)
        self.parent = np.empty(n + 1, np.int64)
        self.closed = np.zeros(n + 1, np.uint8)
        self.node_ok = np.zeros(n, np.uint8)
        self.failed = np.zeros(n, np.uint32)  # per node, a bit per neighbour whose edge failed
        self.heap = K.new_heap(1 << 14)
        self.st = np.zeros(K.ST_LEN, np.int64)
        s_node = self._flat(-self.imin)
        self.node_ok[s_node] = 1  # checked by the base class (or a terminal node)
        self.g[s_node] = 0.0  # its live offer (the kernel reads offers of free nodes)
        f0 = float(K.lattice_h(start[0], start[1], start[2], goal, step, octile))
        self.st[K.ST_SIZE] = K.heap_push(*self.heap, 0, f0, 0, s_node, -1, 0.0)  # type: ignore[call-arg]
        self.st[K.ST_TIE] = 1

    def _flat(self, idx: np.ndarray) -> int:
        return int((idx[0] * self.dims[1] + idx[1]) * self.dims[2] + idx[2])

    def advance(self, pops: int, max_iter: int) -> int:
        """Run up to ``pops`` heap pops; the kernel's code (``CONTINUE`` if the budget ran out)."""
        while True:
            code = K.lattice_astar_nb(  # type: ignore[call-arg]
                self.geom, self.start, self.goal, self.step, self.imin, self.dims, self.g,
                self.parent, self.closed, self.node_ok, self.failed, *self.heap, self.st, pops,
                max_iter, self.reverse, self.octile)
            if code != K.HEAP_FULL:
                return int(code)
            self.heap = K.grow_heap(self.heap, int(self.st[K.ST_SIZE]))

    @property
    def iterations(self) -> int:
        return int(self.st[K.ST_ITER])

    @property
    def queries(self) -> int:
        return int(self.st[K.ST_EXACT] + self.st[K.ST_POINT])

    def closed_at(self, point: np.ndarray) -> bool:
        idx = np.round((point - self.start) / self.step).astype(np.int64) - self.imin
        if np.any(idx < 0) or np.any(idx >= self.dims):
            return False
        return bool(self.closed[self._flat(idx)])

    def path(self) -> np.ndarray:
        nodes = []
        n = int(self.parent[self.n_nodes])
        while n >= 0:
            nodes.append(n)
            n = int(self.parent[n])
        idx = np.array(nodes[::-1], dtype=np.int64)
        d1, d2 = self.dims[1], self.dims[2]
        ijk = np.stack([idx // (d1 * d2), (idx // d2) % d1, idx % d2], axis=1)
        return np.vstack([self.start + (self.imin + ijk) * self.step, self.goal])
