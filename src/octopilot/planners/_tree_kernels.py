"""Compiled RRT* tree growth (numba) and its plain-Python twin.

The tree lives in flat arrays owned by :class:`Tree`: positions, parent, cost-to-come, children
as doubly linked sibling lists (so a rewired subtree's costs can be propagated), and a uniform
grid of buckets (a spatial hash over the planning bounds, one singly linked list of nodes per
bucket) that answers nearest-neighbour and radius queries without a linear scan.

:func:`grow_nb` runs a batch of RRT* iterations (Karaman & Frazzoli 2011, "Sampling-based
algorithms for optimal motion planning", Alg. 6) and calls the collision checker's numba
kernel :func:`~octopilot.collision.segment_free_nb` directly. :func:`grow_py` is the same
algorithm written plainly (brute-force neighbour search, children found from the parent array);
both break ties the same way (smallest node index; near sets processed in index order), so
from the same samples they build the same tree, which the tests check.

Every tree edge is collision-checked from parent to child, the direction a path from the root
runs, so re-verifying a path with the same checker repeats exactly the checks made here.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..collision import segment_free_nb

__all__ = ["Tree", "grow_nb", "grow_py", "nearest_nb", "near_nb"]

#: below this many nodes a brute-force scan beats walking empty buckets
_BRUTE_NODES = 64
#: the bucket grid never gets more cells than this (huge bounds get coarser buckets)
_MAX_CELLS = 1 << 21

# indices into the int64 counter array shared by both implementations
N_NODES, GOAL_IDX, ITER, QUERIES, REWIRES = 0, 1, 2, 3, 4
# indices into the float parameter array
P_STEP, P_RMAX, P_GAMMA = 0, 1, 2
# indices into the int parameter array
P_IMIN, P_ISTOP, P_GOAL_EVERY = 0, 1, 2


@nb.njit(cache=True, inline="always")
def _cell(x, lo, inv, dim):  # pragma: no cover - compiled
    c = int(math.floor((x - lo) * inv))
    if c < 0:
        return 0
    if c >= dim:
        return dim - 1
    return c


@nb.njit(cache=True)
def _grid_insert(cell_head, cell_next, glo, inv_cell, gdims, pos, n):  # pragma: no cover
    i = _cell(pos[n, 0], glo[0], inv_cell, gdims[0])
    j = _cell(pos[n, 1], glo[1], inv_cell, gdims[1])
    k = _cell(pos[n, 2], glo[2], inv_cell, gdims[2])
    flat = (i * gdims[1] + j) * gdims[2] + k
    cell_next[n] = cell_head[flat]
    cell_head[flat] = n


@nb.njit(cache=True, inline="always")
def _scan_bucket(pos, cell_head, cell_next, flat, x, y, z, best, bi):  # pragma: no cover
    q = cell_head[flat]
    while q >= 0:
        dx = pos[q, 0] - x
        dy = pos[q, 1] - y
        dz = pos[q, 2] - z
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best or (d2 == best and q < bi):
            best = d2
            bi = q
        q = cell_next[q]
    return best, bi


@nb.njit(cache=True)
def nearest_nb(pos, n, cell_head, cell_next, glo, cell, gdims, x, y, z):  # pragma: no cover
    """Index and squared distance of the node nearest (x, y, z); ties go to the smaller index.

    Buckets are visited in shells of growing Chebyshev radius ``k`` around the query's bucket;
    every node in shell ``k + 1`` or beyond is at least ``k * cell`` away, which stops the walk.
    """
    best = np.inf
    bi = -1
    if n <= _BRUTE_NODES:
        for q in range(n):
            dx = pos[q, 0] - x
            dy = pos[q, 1] - y
            dz = pos[q, 2] - z
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best:
                best = d2
                bi = q
        return bi, best
    inv = 1.0 / cell
    ci = _cell(x, glo[0], inv, gdims[0])
    cj = _cell(y, glo[1], inv, gdims[1])
    ck = _cell(z, glo[2], inv, gdims[2])
    kmax = max(gdims[0], max(gdims[1], gdims[2]))
    for k in range(kmax + 1):
        a0 = max(ci - k, 0)
        a1 = min(ci + k, gdims[0] - 1)
        b0 = max(cj - k, 0)
        b1 = min(cj + k, gdims[1] - 1)
        for a in range(a0, a1 + 1):
            for b in range(b0, b1 + 1):
                base = (a * gdims[1] + b) * gdims[2]
                if abs(a - ci) == k or abs(b - cj) == k:
                    for c in range(max(ck - k, 0), min(ck + k, gdims[2] - 1) + 1):
                        best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                x, y, z, best, bi)
                else:  # inside the shell's x-y square only its z caps are new
                    c = ck - k
                    if c >= 0:
                        best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                x, y, z, best, bi)
                    c = ck + k
                    if k > 0 and c < gdims[2]:
                        best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                x, y, z, best, bi)
        lim = k * cell
        if bi >= 0 and best < lim * lim:
            break
    return bi, best


@nb.njit(cache=True)
def near_nb(pos, cell_head, cell_next, glo, cell, gdims, x, y, z, r, out_idx,
            out_d2):  # pragma: no cover
    """Write the nodes within ``r`` of (x, y, z), sorted by index, and their squared
    distances into ``out_idx`` / ``out_d2``; return how many."""
    if not r > 0.0:
        return 0
    inv = 1.0 / cell
    r2 = r * r
    a0 = _cell(x - r, glo[0], inv, gdims[0])
    a1 = _cell(x + r, glo[0], inv, gdims[0])
    b0 = _cell(y - r, glo[1], inv, gdims[1])
    b1 = _cell(y + r, glo[1], inv, gdims[1])
    c0 = _cell(z - r, glo[2], inv, gdims[2])
    c1 = _cell(z + r, glo[2], inv, gdims[2])
    m = 0
    for a in range(a0, a1 + 1):
        for b in range(b0, b1 + 1):
            base = (a * gdims[1] + b) * gdims[2]
            for c in range(c0, c1 + 1):
                q = cell_head[base + c]
                while q >= 0:
                    dx = pos[q, 0] - x
                    dy = pos[q, 1] - y
                    dz = pos[q, 2] - z
                    if dx * dx + dy * dy + dz * dz <= r2:
                        out_idx[m] = q
                        m += 1
                    q = cell_next[q]
    if m > 1:
        out_idx[:m] = np.sort(out_idx[:m])
    for t in range(m):
        q = out_idx[t]
        dx = pos[q, 0] - x
        dy = pos[q, 1] - y
        dz = pos[q, 2] - z
        out_d2[t] = dx * dx + dy * dy + dz * dz
    return m


@nb.njit(cache=True)
def grow_nb(geom, samples, goal, fpar, ipar, counters, pos, parent, cost, first_child,
            next_sib, prev_sib, cell_head, cell_next, glo, cell, gdims, near_idx, near_d2,
            near_cc, stack):  # pragma: no cover - compiled; agreement with grow_py is tested
    """Run RRT* iterations, one per row of ``samples``, until the stop rule holds.

    Iteration ``it`` (1-based, counted over calls in ``counters[ITER]``) steers toward the goal
    when ``it % goal_every == 0`` and toward ``samples[row]`` otherwise. Stops when
    ``it == i_stop`` or when the goal is in the tree and ``it >= i_min``. Arrays are updated in
    place; ``counters`` holds the node count, goal node (-1 if none), iterations, segment
    queries and rewires.
    """
    step, r_max, gamma = fpar[P_STEP], fpar[P_RMAX], fpar[P_GAMMA]
    i_min, i_stop, goal_every = ipar[P_IMIN], ipar[P_ISTOP], ipar[P_GOAL_EVERY]
    n = counters[N_NODES]
    goal_idx = counters[GOAL_IDX]
    it = counters[ITER]
    queries = counters[QUERIES]
    rewires = counters[REWIRES]
    inv_cell = 1.0 / cell
    third = 1.0 / 3.0
    for row in range(samples.shape[0]):
        if it >= i_stop or (goal_idx >= 0 and it >= i_min):
            break
        it += 1
        to_goal = it % goal_every == 0
        if to_goal:
            tx, ty, tz = goal[0], goal[1], goal[2]
        else:
            tx, ty, tz = samples[row, 0], samples[row, 1], samples[row, 2]
        j, d2 = nearest_nb(pos, n, cell_head, cell_next, glo, cell, gdims, tx, ty, tz)
        if d2 == 0.0:
            continue
        d = math.sqrt(d2)
        px, py, pz = pos[j, 0], pos[j, 1], pos[j, 2]
        reached = d <= step
        if reached:
            nx, ny, nz = tx, ty, tz
        else:
            f = step / d
            nx = px + (tx - px) * f
            ny = py + (ty - py) * f
            nz = pz + (tz - pz) * f
        queries += 1
        if not segment_free_nb(geom, px, py, pz, nx, ny, nz):
            continue
        # choose parent: the near node of least cost-to-come whose edge is free, checked lazily
        r = min(r_max, gamma * (math.log(n) / n) ** third)
        m = near_nb(pos, cell_head, cell_next, glo, cell, gdims, nx, ny, nz, r, near_idx,
                    near_d2)
        ex, ey, ez = nx - px, ny - py, nz - pz
        best = j
        best_cost = cost[j] + math.sqrt(ex * ex + ey * ey + ez * ez)
        for t in range(m):
            q = near_idx[t]
            near_cc[t] = np.inf if q == j else cost[q] + math.sqrt(near_d2[t])
        while True:
            tsel = -1
            csel = best_cost
            for t in range(m):
                if near_cc[t] < csel:
                    csel = near_cc[t]
                    tsel = t
            if tsel < 0:
                break
            q = near_idx[tsel]
            near_cc[tsel] = np.inf
            queries += 1
            if segment_free_nb(geom, pos[q, 0], pos[q, 1], pos[q, 2], nx, ny, nz):
                best = q
                best_cost = csel
                break
        # add the node
        pos[n, 0] = nx
        pos[n, 1] = ny
        pos[n, 2] = nz
        parent[n] = best
        cost[n] = best_cost
        first_child[n] = -1
        prev_sib[n] = -1
        nxt = first_child[best]
        next_sib[n] = nxt
        if nxt >= 0:
            prev_sib[nxt] = n
        first_child[best] = n
        _grid_insert(cell_head, cell_next, glo, inv_cell, gdims, pos, n)
        new = n
        n += 1
        if to_goal and reached:
            goal_idx = new
        # rewire: near nodes reached more cheaply through the new node
        for t in range(m):
            q = near_idx[t]
            if q == best:
                continue
            nc = best_cost + math.sqrt(near_d2[t])
            if not nc < cost[q]:
                continue
            queries += 1
            if not segment_free_nb(geom, nx, ny, nz, pos[q, 0], pos[q, 1], pos[q, 2]):
                continue
            rewires += 1
            delta = cost[q] - nc
            old = parent[q]
            if prev_sib[q] >= 0:
                next_sib[prev_sib[q]] = next_sib[q]
            else:
                first_child[old] = next_sib[q]
            if next_sib[q] >= 0:
                prev_sib[next_sib[q]] = prev_sib[q]
            nxt = first_child[new]
            next_sib[q] = nxt
            prev_sib[q] = -1
            if nxt >= 0:
                prev_sib[nxt] = q
            first_child[new] = q
            parent[q] = new
            cost[q] = nc
            # every descendant's cost-to-come drops by the same amount
            top = 0
            c = first_child[q]
            while c >= 0:
                stack[top] = c
                top += 1
                c = next_sib[c]
            while top > 0:
                top -= 1
                u = stack[top]
                cost[u] -= delta
                c = first_child[u]
                while c >= 0:
                    stack[top] = c
                    top += 1
                    c = next_sib[c]
    counters[N_NODES] = n
    counters[GOAL_IDX] = goal_idx
    counters[ITER] = it
    counters[QUERIES] = queries
    counters[REWIRES] = rewires


def grow_py(geom, samples, goal, fpar, ipar, counters, pos, parent, cost, *_unused) -> None:
    """Plain twin of :func:`grow_nb` (same arguments; the linked lists and buckets are unused).

    Neighbours come from a brute-force scan over all nodes and a rewired node's descendants
    from the parent array, so only the algorithm, not its data structures, is shared.
    """
    step, r_max, gamma = float(fpar[P_STEP]), float(fpar[P_RMAX]), float(fpar[P_GAMMA])
    i_min, i_stop, goal_every = (int(v) for v in ipar[:3])
    n, goal_idx, it, queries, rewires = (int(v) for v in counters[:5])

    def free(a, b) -> bool:
        return bool(segment_free_nb(geom, a[0], a[1], a[2], b[0], b[1], b[2]))

    def sqdist(x: float, y: float, z: float) -> np.ndarray:
        dx = pos[:n, 0] - x
        dy = pos[:n, 1] - y
        dz = pos[:n, 2] - z
        return dx * dx + dy * dy + dz * dz

    for row in range(samples.shape[0]):
        if it >= i_stop or (goal_idx >= 0 and it >= i_min):
            break
        it += 1
        to_goal = it % goal_every == 0
        target = np.array(goal if to_goal else samples[row], dtype=np.float64)
        d2all = sqdist(*target)
        j = int(np.argmin(d2all))
        if d2all[j] == 0.0:
            continue
        d = math.sqrt(d2all[j])
        p = pos[j].copy()
        reached = d <= step
        if reached:
            new_p = target
        else:
            f = step / d
            new_p = np.array([p[0] + (target[0] - p[0]) * f, p[1] + (target[1] - p[1]) * f,
                              p[2] + (target[2] - p[2]) * f])
        queries += 1
        if not free(p, new_p):
            continue
        r = min(r_max, gamma * (math.log(n) / n) ** (1.0 / 3.0))
        d2near = sqdist(*new_p)
        near = np.nonzero(d2near <= r * r)[0] if r > 0 else np.zeros(0, dtype=np.int64)
        e = new_p - p
        best = j
        best_cost = cost[j] + math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        cands = sorted((float(cost[q] + math.sqrt(d2near[q])), int(q)) for q in near if q != j)
        for cc, q in cands:
            if not cc < best_cost:
                break
            queries += 1
            if free(pos[q], new_p):
                best, best_cost = q, cc
                break
        pos[n] = new_p
        parent[n] = best
        cost[n] = best_cost
        new = n
        n += 1
        if to_goal and reached:
            goal_idx = new
        for q in near:
            q = int(q)
            if q == best:
                continue
            nc = best_cost + math.sqrt(d2near[q])
            if not nc < cost[q]:
                continue
            queries += 1
            if not free(new_p, pos[q]):
                continue
            rewires += 1
            delta = cost[q] - nc
            parent[q] = new
            cost[q] = nc
            frontier = [q]
            while frontier:
                kids = np.nonzero(np.isin(parent[:n], frontier))[0]
                kids = kids[kids != 0]
                cost[kids] -= delta
                frontier = kids.tolist()
    counters[:5] = (n, goal_idx, it, queries, rewires)


class Tree:
    """The arrays of one RRT* tree rooted at ``root``, with buckets over ``bounds``.

    Parameters
    ----------
    root : (3,) float
    bounds : (2, 3) float, the sampling bounds (nodes never leave them).
    cell : float, bucket edge in metres (about the rewiring radius: a near query then
        visits at most 3 x 3 x 3 buckets).
    capacity : int, initial node capacity (grown on demand).
    """

    def __init__(self, root: np.ndarray, bounds: np.ndarray, cell: float,
                 capacity: int = 1024) -> None:
        lo = np.asarray(bounds[0], dtype=np.float64)
        ext = np.asarray(bounds[1], dtype=np.float64) - lo
        cell = float(cell)
        while True:
            dims = np.maximum(np.ceil(ext / cell - 1e-9), 1).astype(np.int64)
            if int(np.prod(dims)) <= _MAX_CELLS:
                break
            cell *= 1.5
        self.glo = np.ascontiguousarray(lo)
        self.cell = cell
        self.gdims = dims
        self.cell_head = np.full(int(np.prod(dims)), -1, dtype=np.int64)
        cap = max(int(capacity), 2)
        self.pos = np.zeros((cap, 3))
        self.parent = np.full(cap, -1, dtype=np.int64)
        self.cost = np.zeros(cap)
        self.first_child = np.full(cap, -1, dtype=np.int64)
        self.next_sib = np.full(cap, -1, dtype=np.int64)
        self.prev_sib = np.full(cap, -1, dtype=np.int64)
        self.cell_next = np.full(cap, -1, dtype=np.int64)
        self._scratch(cap)
        self.counters = np.zeros(5, dtype=np.int64)
        self.pos[0] = root
        self.counters[N_NODES] = 1
        self.counters[GOAL_IDX] = -1
        _grid_insert(self.cell_head, self.cell_next, self.glo, 1.0 / self.cell, self.gdims,
                     self.pos, 0)

    def _scratch(self, cap: int) -> None:
        self.near_idx = np.zeros(cap, dtype=np.int64)
        self.near_d2 = np.zeros(cap)
        self.near_cc = np.zeros(cap)
        self.stack = np.zeros(cap, dtype=np.int64)

    @property
    def n(self) -> int:
        return int(self.counters[N_NODES])

    @property
    def goal_index(self) -> int:
        return int(self.counters[GOAL_IDX])

    @property
    def iterations(self) -> int:
        return int(self.counters[ITER])

    @property
    def queries(self) -> int:
        return int(self.counters[QUERIES])

    @property
    def rewires(self) -> int:
        return int(self.counters[REWIRES])

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more nodes (one per iteration at most)."""
        need = self.n + int(extra)
        cap = len(self.parent)
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)

        def grow(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((new_cap,) + a.shape[1:], fill, dtype=a.dtype)
            out[:cap] = a
            return out

        self.pos = grow(self.pos, 0.0)
        self.parent = grow(self.parent, -1)
        self.cost = grow(self.cost, 0.0)
        self.first_child = grow(self.first_child, -1)
        self.next_sib = grow(self.next_sib, -1)
        self.prev_sib = grow(self.prev_sib, -1)
        self.cell_next = grow(self.cell_next, -1)
        self._scratch(new_cap)

    def grow(self, geom: tuple, samples: np.ndarray, goal: np.ndarray, fpar: np.ndarray,
             ipar: np.ndarray, *, compiled: bool = True) -> None:
        """Run up to ``len(samples)`` iterations with :func:`grow_nb` (or :func:`grow_py`)."""
        self.reserve(len(samples))
        fn = grow_nb if compiled else grow_py
        fn(geom, samples, goal, fpar, ipar, self.counters, self.pos, self.parent, self.cost,
           self.first_child, self.next_sib, self.prev_sib, self.cell_head, self.cell_next,
           self.glo, self.cell, self.gdims, self.near_idx, self.near_d2, self.near_cc,
           self.stack)

    def path_to(self, idx: int) -> np.ndarray:
        """Waypoints ``(k, 3)`` from the root to node ``idx``."""
        chain = []
        q = int(idx)
        while q >= 0:
            chain.append(q)
            q = int(self.parent[q])
        return self.pos[chain[::-1]].copy()
