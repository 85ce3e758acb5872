"""The coarse search of coarse-to-fine planning: A* over a sparse map's blocks (compiled).

A block is passable when it holds a cell whose centre is at least the radius from every
blocked cell's centre (:meth:`~octopilot.sparse.SparseMap.passable_blocks`): every free path
runs through such blocks, 26-connected, so no path here proves no free path at all, and the
path found is a corridor the fine search then works in.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._grid_kernels import OFFLEN26, OFFS26, heap_pop, heap_push

__all__ = ["block_astar_nb", "block_astar_py", "FOUND", "NONE", "HEAP_FULL"]

FOUND, NONE, HEAP_FULL = 0, 1, 2
SQRT2 = math.sqrt(2.0)
SQRT3 = math.sqrt(3.0)


def _octile(dx: float, dy: float, dz: float) -> float:
    """The length of the shortest 26-connected path across (dx, dy, dz) blocks (consistent
    with Euclidean edge lengths): diagonal moves first, then face-diagonal, then straight."""
    a, b, c = abs(dx), abs(dy), abs(dz)
    if a < b:
        a, b = b, a
    if b < c:
        b, c = c, b
    if a < b:
        a, b = b, a
    return c * SQRT3 + (b - c) * SQRT2 + (a - b)


_octile_nb = nb.njit(cache=True, nogil=True)(_octile)

#: f is compared in steps of 1/QUANT block: paths within a step of the same length tie
QUANT = 256.0
#: ties are broken by the distance to the start-goal line seen from above, in steps of
#: 1/LINE_STEP block
LINE_STEP = 1024.0


def _line_key(a: float, b: float, s0: float, s1: float, d0: float, d1: float) -> int:
    """The tie key of block column (a, b): its horizontal distance to the line from the start
    block's column (s0, s1) along the horizontal unit vector (d0, d1), in steps of
    1/LINE_STEP block. (Measured in 3D, the key made the path follow the line's slope through
    the canopy: one 137 m pair descending 25 m came out 8% longer, a 803 m pair found no way
    within 30 s.)"""
    x, y = a - s0, b - s1
    t = x * d0 + y * d1
    x, y = x - t * d0, y - t * d1
    return int(math.sqrt(x * x + y * y) * LINE_STEP)


def _quant(f: float) -> float:
    return math.floor(f * QUANT + 0.5) / QUANT


_line_key_nb = nb.njit(cache=True, nogil=True)(_line_key)
_quant_nb = nb.njit(cache=True, nogil=True)(_quant)


def _unit(s, t) -> tuple[float, float]:
    """The horizontal unit vector from block ``s`` to block ``t`` ((0, 0) straight above)."""
    d0, d1 = float(t[0]) - float(s[0]), float(t[1]) - float(s[1])
    n = math.sqrt(d0 * d0 + d1 * d1)
    return (d0 / n, d1 / n) if n > 0 else (0.0, 0.0)


_unit_nb = nb.njit(cache=True, nogil=True)(_unit)


@nb.njit(cache=True, nogil=True)
def block_astar_nb(passable, s, t, g, parent, flags, hf, ht, hn, hp, hg
                   ):  # pragma: no cover - compiled
    """A* from block ``s`` to block ``t`` (3,) over the blocks ``passable`` (3D uint8) marks,
    26-connected, Euclidean edge lengths in blocks, the octile heuristic. Octile lengths
    tie between many paths (every order of the same moves); ties (f within 1/:data:`QUANT`
    block) go to the block nearer the straight line from ``s`` to ``t`` seen from above,
    then first in first out: of the shortest paths over whole blocks, the one that keeps
    near the line, where the fine search's windows can follow the straight way (first in
    first out, the path of a 440 m pair ran 42 m beside the line, which windows 3 blocks
    wide around it could not leave). ``g`` float32, ``parent`` int32, ``flags`` uint8 (0
    unseen, 1 open, 2 closed) are flat scratch of the blocks' number; the heap's five arrays as
    ``_grid_kernels.new_heap`` makes them. Returns ``(code, expansions)``; on FOUND the path
    runs back from ``t`` through ``parent`` to ``s`` (whose parent is -1)."""
    nx, ny, nz = passable.shape
    nyz = ny * nz
    flags[:] = 0
    src = (s[0] * ny + s[1]) * nz + s[2]
    dst = (t[0] * ny + t[1]) * nz + t[2]
    g[src] = 0.0
    parent[src] = -1
    flags[src] = 1
    d0, d1 = _unit_nb(s, t)
    size = heap_push(hf, ht, hn, hp, hg, 0,
                     _quant_nb(_octile_nb(s[0] - t[0], s[1] - t[1], s[2] - t[2])), 0, src, -1,
                     0.0)
    tie = 1
    cap = hf.shape[0]
    pops = 0
    while size > 0:
        node, gent = hn[0], hg[0]
        size = heap_pop(hf, ht, hn, hp, hg, size)
        if flags[node] == 2 or gent != g[node]:
            continue
        flags[node] = 2
        pops += 1
        if node == dst:
            return FOUND, pops
        i = node // nyz
        j = (node // nz) % ny
        k = node % nz
        for o in range(26):
            a = i + OFFS26[o, 0]
            b = j + OFFS26[o, 1]
            c = k + OFFS26[o, 2]
            if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
                continue
            if not passable[a, b, c]:
                continue
            n = (a * ny + b) * nz + c
            if flags[n] == 2:
                continue
            gn = np.float32(gent + OFFLEN26[o])
            if flags[n] == 1 and g[n] <= gn:
                continue
            if size + 1 > cap:
                return HEAP_FULL, pops
            g[n] = gn
            parent[n] = node
            flags[n] = 1
            f = _quant_nb(np.float64(gn) + _octile_nb(a - t[0], b - t[1], c - t[2]))
            key = (_line_key_nb(a, b, s[0], s[1], d0, d1) << 32) + tie
            size = heap_push(hf, ht, hn, hp, hg, size, f, key, n, node, np.float64(gn))
            tie += 1
    return NONE, pops


def block_astar_py(passable: np.ndarray, s, t) -> list[tuple[int, int, int]] | None:
    """Plain twin of :func:`block_astar_nb` (heapq; the same order of pops): the path of
    blocks from ``s`` to ``t``, or None."""
    import heapq

    s, t = tuple(int(v) for v in s), tuple(int(v) for v in t)
    g = {s: 0.0}
    parent: dict = {s: None}
    closed = set()
    d = _unit(s, t)
    heap = [(_quant(_octile(*(np.subtract(s, t)))), 0, s, 0.0)]
    tie = 1
    while heap:
        _, _, node, gent = heapq.heappop(heap)
        if node in closed or gent != g[node]:
            continue
        closed.add(node)
        if node == t:
            path = [node]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])
            return path[::-1]
        for o in range(26):
            n = tuple(int(node[d] + OFFS26[o, d]) for d in range(3))
            if min(n) < 0 or any(n[d] >= passable.shape[d] for d in range(3)):
                continue
            if not passable[n] or n in closed:
                continue
            gn = float(np.float32(gent + OFFLEN26[o]))
            if n in g and g[n] <= gn:
                continue
            g[n] = gn
            parent[n] = node
            f = _quant(gn + _octile(*np.subtract(n, t)))
            heapq.heappush(heap, (f, (_line_key(n[0], n[1], s[0], s[1], *d) << 32) + tie, n, gn))
            tie += 1
    return None
