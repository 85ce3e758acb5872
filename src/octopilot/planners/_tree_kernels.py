"""Compiled RRT* tree growth (numba) and its plain-Python twin.

The tree lives in flat arrays owned by :class:`Tree`: positions, parent, cost-to-come, children
as doubly linked sibling lists (so a rewired subtree's costs can be propagated), and a uniform
grid of buckets (a spatial hash over the planning bounds, one singly linked list of nodes per
bucket) that answers nearest-neighbour and radius queries without a linear scan.

:func:`grow_nb` runs a batch of RRT* iterations (Karaman & Frazzoli 2011, "Sampling-based
algorithms for optimal motion planning", Alg. 6) and calls the collision checker's numba
kernels :func:`~octopilot.collision.point_free_nb` (the extension's end first: most failed
extensions end inside an obstacle) and :func:`~octopilot.collision.segment_free_nb` directly,
after :func:`~octopilot.collision.surely_blocked_nb`, a few field look-ups that reject most
edges through a wall before any sphere tracing. Each test of a point or an edge counts as one
map query. :func:`grow_py` is the same algorithm written plainly (brute-force neighbour
search, children found from the parent array); both break ties the same way (nearest:
smallest node index; near sets in bucket order, newest node first within a bucket), so from
the same samples they build the same tree, which the tests check.

Every tree edge is collision-checked from parent to child, the direction a path from the root
runs, so re-verifying a path with the same checker repeats exactly the checks made here.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .._jit import helper
from ..collision import point_free_nb, segment_free_nb, surely_blocked_nb

__all__ = ["Tree", "grow_nb", "grow_py", "nearest_nb", "near_nb"]

#: below this many nodes a brute-force scan beats walking empty buckets
_BRUTE_NODES = 64
#: the bucket grid never gets more cells than this (huge bounds get coarser buckets)
_MAX_CELLS = 1 << 21
#: slack (m^2) when culling buckets by distance, for nodes a rounding error off their bucket
_CULL_EPS = 1e-9

# indices into the int64 counter array shared by both implementations
N_NODES, GOAL_IDX, ITER, QUERIES, REWIRES = 0, 1, 2, 3, 4
# indices into the float parameter array
P_STEP, P_RMAX, P_GAMMA = 0, 1, 2
# indices into the int parameter array
P_IMIN, P_ISTOP, P_GOAL_EVERY = 0, 1, 2


@helper
def _cell(x, lo, inv, dim):  # pragma: no cover - compiled
    c = int(math.floor((x - lo) * inv))
    if c < 0:
        return 0
    if c >= dim:
        return dim - 1
    return c


@helper
def _grid_insert(cell_head, cell_next, glo, inv_cell, gdims, bbox, pos,
                 n):  # pragma: no cover - compiled
    i = _cell(pos[n, 0], glo[0], inv_cell, gdims[0])
    j = _cell(pos[n, 1], glo[1], inv_cell, gdims[1])
    k = _cell(pos[n, 2], glo[2], inv_cell, gdims[2])
    bbox[0] = min(bbox[0], i)
    bbox[1] = max(bbox[1], i)
    bbox[2] = min(bbox[2], j)
    bbox[3] = max(bbox[3], j)
    bbox[4] = min(bbox[4], k)
    bbox[5] = max(bbox[5], k)
    flat = (i * gdims[1] + j) * gdims[2] + k
    cell_next[n] = cell_head[flat]
    cell_head[flat] = n


@helper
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


@helper
def _edge_free(geom, ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    if surely_blocked_nb(geom, ax, ay, az, bx, by, bz):
        return False
    return segment_free_nb(geom, ax, ay, az, bx, by, bz)


@nb.njit(cache=True, nogil=True)
def nearest_nb(pos, n, cell_head, cell_next, glo, cell, gdims, bbox, x, y,
               z):  # pragma: no cover - compiled
    """Index and squared distance of the node nearest (x, y, z); ties go to the smaller index.

    Buckets are visited in shells of growing Chebyshev radius ``k`` around the query's bucket,
    clipped to ``bbox`` (lowest and highest bucket index holding a node, per axis). Once the
    best distance is below the distance from the query to the faces of the visited cube that
    still have buckets with nodes beyond them, no unvisited node can be nearer.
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
    lo0, hi0, lo1, hi1, lo2, hi2 = bbox[0], bbox[1], bbox[2], bbox[3], bbox[4], bbox[5]
    k = 0
    while True:
        a0 = max(ci - k, lo0)
        a1 = min(ci + k, hi0)
        b0 = max(cj - k, lo1)
        b1 = min(cj + k, hi1)
        z0 = max(ck - k, lo2)
        z1 = min(ck + k, hi2)
        if a0 <= a1 and b0 <= b1 and z0 <= z1:
            cap_lo = ck - k >= lo2
            cap_hi = k > 0 and ck + k <= hi2
            for a in range(a0, a1 + 1):
                if abs(a - ci) == k:  # a face of the shell: all of it
                    for b in range(b0, b1 + 1):
                        base = (a * gdims[1] + b) * gdims[2]
                        for c in range(z0, z1 + 1):
                            best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                    x, y, z, best, bi)
                    continue
                if not (cap_lo or cap_hi):  # k >= 1 here: only the two y faces are new
                    for b in (cj - k, cj + k):
                        if b0 <= b <= b1:
                            base = (a * gdims[1] + b) * gdims[2]
                            for c in range(z0, z1 + 1):
                                best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                        x, y, z, best, bi)
                    continue
                for b in range(b0, b1 + 1):
                    base = (a * gdims[1] + b) * gdims[2]
                    if abs(b - cj) == k:
                        for c in range(z0, z1 + 1):
                            best, bi = _scan_bucket(pos, cell_head, cell_next, base + c,
                                                    x, y, z, best, bi)
                    else:  # inside the x-y square only the z caps are new
                        if cap_lo:
                            best, bi = _scan_bucket(pos, cell_head, cell_next, base + ck - k,
                                                    x, y, z, best, bi)
                        if cap_hi:
                            best, bi = _scan_bucket(pos, cell_head, cell_next, base + ck + k,
                                                    x, y, z, best, bi)
        # distance from the query to the nearest face of the visited cube with nodes beyond
        gap = np.inf
        if ci - k > lo0:
            gap = min(gap, x - (glo[0] + (ci - k) * cell))
        if ci + k < hi0:
            gap = min(gap, glo[0] + (ci + k + 1) * cell - x)
        if cj - k > lo1:
            gap = min(gap, y - (glo[1] + (cj - k) * cell))
        if cj + k < hi1:
            gap = min(gap, glo[1] + (cj + k + 1) * cell - y)
        if ck - k > lo2:
            gap = min(gap, z - (glo[2] + (ck - k) * cell))
        if ck + k < hi2:
            gap = min(gap, glo[2] + (ck + k + 1) * cell - z)
        if gap == np.inf:
            break  # every bucket with nodes visited
        if bi >= 0 and gap > 0.0 and best < gap * gap:
            break
        k += 1
    return bi, best


@nb.njit(cache=True, nogil=True)
def near_nb(pos, cell_head, cell_next, glo, cell, gdims, x, y, z, r, out_idx,
            out_d2):  # pragma: no cover
    """Write the nodes within ``r`` of (x, y, z) and their squared distances into
    ``out_idx`` / ``out_d2``; return how many.

    Order (it decides the rewiring order, so the twin reproduces it): buckets by flat index
    ascending, nodes within a bucket newest first. Buckets whose box is farther than ``r``
    are skipped.
    """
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
        ex = max(glo[0] + a * cell - x, 0.0, x - (glo[0] + (a + 1) * cell))
        ex2 = ex * ex
        for b in range(b0, b1 + 1):
            ey = max(glo[1] + b * cell - y, 0.0, y - (glo[1] + (b + 1) * cell))
            exy2 = ex2 + ey * ey
            if exy2 > r2 + _CULL_EPS:
                continue
            base = (a * gdims[1] + b) * gdims[2]
            for c in range(c0, c1 + 1):
                ez = max(glo[2] + c * cell - z, 0.0, z - (glo[2] + (c + 1) * cell))
                if exy2 + ez * ez > r2 + _CULL_EPS:
                    continue  # the bucket's box is out of reach
                q = cell_head[base + c]
                while q >= 0:
                    dx = pos[q, 0] - x
                    dy = pos[q, 1] - y
                    dz = pos[q, 2] - z
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 <= r2:
                        out_idx[m] = q
                        out_d2[m] = d2
                        m += 1
                    q = cell_next[q]
    return m


@nb.njit(cache=True, nogil=True)
def grow_nb(geom, samples, goal, fpar, ipar, counters, pos, parent, cost, first_child,
            next_sib, prev_sib, cell_head, cell_next, glo, cell, gdims, bbox, near_idx,
            near_d2, near_cc, stack):  # pragma: no cover - compiled; twin agreement is tested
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
        j, d2 = nearest_nb(pos, n, cell_head, cell_next, glo, cell, gdims, bbox, tx, ty, tz)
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
        # most failed extensions end inside an obstacle: the point test is ~15x cheaper than
        # tracing the segment up to it
        queries += 1
        if not point_free_nb(geom, nx, ny, nz):
            continue
        queries += 1
        if not _edge_free(geom, px, py, pz, nx, ny, nz):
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
            if _edge_free(geom, pos[q, 0], pos[q, 1], pos[q, 2], nx, ny, nz):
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
        _grid_insert(cell_head, cell_next, glo, inv_cell, gdims, bbox, pos, n)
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
            if not _edge_free(geom, nx, ny, nz, pos[q, 0], pos[q, 1], pos[q, 2]):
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


def grow_py(geom, samples, goal, fpar, ipar, counters, pos, parent, cost, first_child, next_sib,
            prev_sib, cell_head, cell_next, glo, cell, gdims, *_unused) -> None:
    """Plain twin of :func:`grow_nb` (same arguments; the linked lists are left untouched).

    Neighbours come from a brute-force scan over all nodes, put in the kernel's bucket order
    by sorting, and a rewired node's descendants from the parent array, so only the
    algorithm, not its data structures, is shared.
    """
    step, r_max, gamma = float(fpar[P_STEP]), float(fpar[P_RMAX]), float(fpar[P_GAMMA])
    i_min, i_stop, goal_every = (int(v) for v in ipar[:3])
    n, goal_idx, it, queries, rewires = (int(v) for v in counters[:5])
    inv = 1.0 / cell
    dims = np.asarray(gdims, dtype=np.int64)

    def bucket(p: np.ndarray) -> np.ndarray:
        ijk = np.clip(np.floor((p - glo) * inv).astype(np.int64), 0, dims - 1)
        return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]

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
        if not point_free_nb(geom, new_p[0], new_p[1], new_p[2]):
            continue
        queries += 1
        if not free(p, new_p):
            continue
        r = min(r_max, gamma * (math.log(n) / n) ** (1.0 / 3.0))
        d2near = sqdist(*new_p)
        near = np.nonzero(d2near <= r * r)[0] if r > 0 else np.zeros(0, dtype=np.int64)
        near = near[np.lexsort((-near, bucket(pos[near])))]  # the kernel's visiting order
        e = new_p - p
        best = j
        best_cost = cost[j] + math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        # cheapest first; equal costs keep the near-set order (a stable sort), as the kernel does
        cands = sorted(((float(cost[q] + math.sqrt(d2near[q])), int(q)) for q in near if q != j),
                       key=lambda c: c[0])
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
        for q in near.tolist():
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
        self.glo = np.array(lo)  # writable: numba types read-only arrays apart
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
        # bucket index range holding nodes, (xlo, xhi, ylo, yhi, zlo, zhi); empty to start
        big = int(dims.max()) + 1
        self.bbox = np.array([big, -1, big, -1, big, -1], dtype=np.int64)
        _grid_insert(self.cell_head, self.cell_next, self.glo, 1.0 / self.cell, self.gdims,
                     self.bbox, self.pos, 0)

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
           self.glo, self.cell, self.gdims, self.bbox, self.near_idx, self.near_d2,
           self.near_cc, self.stack)

    def path_to(self, idx: int) -> np.ndarray:
        """Waypoints ``(k, 3)`` from the root to node ``idx``."""
        chain = []
        q = int(idx)
        while q >= 0:
            chain.append(q)
            q = int(self.parent[q])
        return self.pos[chain[::-1]].copy()
