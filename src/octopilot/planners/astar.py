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

import time

import numpy as np

from .._validate import as_radius
from ..collision import CollisionChecker
from ..errors import InputError
from . import _grid_kernels as K
from .base import Planner, PlanStatus, RawPlan, register_planner

__all__ = ["AStar"]

#: heap pops per kernel call between two looks at the clock
_BUDGET = 4096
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
        0.2 m lattice exhausted in 0.9 s, 0.1 m lattice solved in 22 ms). ``None`` keeps the
        study's single lattice.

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

    def __init__(self, checker: CollisionChecker, *, step: float = 0.4,
                 retry_step: float | None = 0.1) -> None:
        step = as_radius(step, "astar: step")
        if retry_step is not None:
            retry_step = as_radius(retry_step, "astar: retry_step")
        super().__init__(checker, step=step, retry_step=retry_step)
        self.step = step
        self.retry_step = retry_step

    def _solve(self, start, goal, *, rng, deadline, max_iterations) -> RawPlan:
        raw = self._search(start, goal, self.step, deadline, max_iterations)
        tried = [self.step]
        if (raw.status is PlanStatus.NO_PATH and self.retry_step is not None
                and self.retry_step < self.step):
            first = raw
            left = None if max_iterations is None else max_iterations - first.iterations
            raw = self._search(start, goal, self.retry_step, deadline, left)
            tried.append(self.retry_step)
            raw.iterations += first.iterations
            raw.kernel_queries += first.kernel_queries
            if raw.status is PlanStatus.NO_PATH:
                raw.message = (f"astar: no collision-free path on the {self.step:g} m nor the "
                               f"{self.retry_step:g} m lattice ({raw.iterations} nodes expanded)")
        raw.stats["steps_tried"] = tried
        return raw

    def _search(self, start, goal, step, deadline, max_iterations) -> RawPlan:
        b = self.checker.map.bounds
        imin, dims = lattice_extent(start, b[0], b[1], step)
        n_nodes = int(np.prod(dims))
        if n_nodes > MAX_LATTICE_NODES:
            raise InputError(
                f"astar: a {step:g} m lattice over these bounds has {n_nodes:,} nodes "
                f"(more than {MAX_LATTICE_NODES:,}); use a larger step")
        g = np.empty(n_nodes + 1, np.float64)
        parent = np.empty(n_nodes + 1, np.int64)
        closed = np.zeros(n_nodes + 1, np.uint8)
        node_ok = np.zeros(n_nodes, np.uint8)
        heap = K.new_heap(1 << 14)
        st = np.zeros(K.ST_LEN, np.int64)
        s_idx = -imin
        s_node = int((s_idx[0] * dims[1] + s_idx[1]) * dims[2] + s_idx[2])
        node_ok[s_node] = 1  # the base class checked the start
        f0 = float(np.linalg.norm(start - goal))
        st[K.ST_SIZE] = K.heap_push(*heap, 0, f0, 0, s_node, -1, 0.0)  # type: ignore[call-arg]
        st[K.ST_TIE] = 1
        max_iter = np.iinfo(np.int64).max if max_iterations is None else int(max_iterations)
        geom = self.checker.geom
        while True:
            code = K.lattice_astar_nb(geom, start, goal, step, imin, dims, g, parent,  # type: ignore[call-arg]
                                      closed, node_ok, *heap, st, _BUDGET, max_iter)
            if code == K.HEAP_FULL:
                heap = K.grow_heap(heap, int(st[K.ST_SIZE]))
            elif code != K.CONTINUE:
                break
            elif time.perf_counter() > deadline:
                code = K.MAX_ITER
                break
        iters = int(st[K.ST_ITER])
        queries = int(st[K.ST_EXACT] + st[K.ST_POINT])
        stats = {"lattice_nodes": n_nodes, "step": step,
                 "segment_checks": int(st[K.ST_EXACT]), "point_checks": int(st[K.ST_POINT])}
        if code == K.FOUND:
            nodes = []
            n = int(parent[n_nodes])
            while n >= 0:
                nodes.append(n)
                n = int(parent[n])
            idx = np.array(nodes[::-1], dtype=np.int64)
            ijk = np.stack([idx // (dims[1] * dims[2]), (idx // dims[2]) % dims[1],
                            idx % dims[2]], axis=1)
            path = np.vstack([start + (imin + ijk) * step, goal])
            return RawPlan(PlanStatus.SOLVED, path, iters, queries, stats=stats)
        if code == K.EXHAUSTED:
            return RawPlan(PlanStatus.NO_PATH, None, iters, queries,
                           f"astar: no collision-free path on the {step:g} m lattice "
                           f"({iters} nodes expanded)", stats)
        why = ("iteration limit" if max_iterations is not None and iters >= max_iterations
               else "time limit")
        return RawPlan(PlanStatus.TIMEOUT, None, iters, queries,
                       f"astar: {why} reached after {iters} expansions", stats)

