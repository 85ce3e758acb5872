"""Compiled kernels of the grid planners (``astar``, ``thetastar``, the reference), with twins.

Every search kernel is *resumable*: its whole state lives in arrays the caller owns, and it
returns after ``budget`` heap pops with :data:`CONTINUE`, so the Python side can watch the
deadline (numba cannot read the clock) and grow the heap (:data:`HEAP_FULL`) between calls.

The open lists are binary heaps held in five parallel arrays (key ``f``, a tie counter, node,
parent, ``g``) and ordered by ``(f, tie)``: the tie counter is the push order, so the compiled
kernel and its plain twin (``heapq`` on tuples) pop exactly the same sequence.

Cell levels (:func:`_classify`, filled lazily by the kernels through :func:`_level`, or all at
once by :func:`cell_levels_nb`) classify each map cell for a ball of radius ``r``:
``0`` the centre is not free (or outside the bounds), ``1`` the centre is free, ``2`` the whole
cube is free with the checker's margin to spare (the centre's exact clearance is at least
``r + tol + h*sqrt(3)``, ``h`` half a cell, ``tol`` the segment check's caution).
A segment whose cells are all level 2 is free without asking the checker (who would agree);
one that crosses a level-0 cell is taken as blocked (conservative: it only costs the search a
little optimality); one that crosses a level-1 cell is asked exactly
(:func:`~octopilot.collision.segment_free_nb`), or, in the searches' *strict* sight, taken as
blocked too: the exact check of a long segment grazing an obstacle costs hundreds of distance
evaluations, and the polishing that follows the search pulls the path close anyway.
"""

from __future__ import annotations

import heapq
import math

import numba as nb
import numpy as np

from .._geom import cell_of, field_at, grid_shape
from .._jit import helper
from ..collision import clearance_nb, point_free_nb, segment_free_nb

SQRT3 = math.sqrt(3.0)
SQRT2 = math.sqrt(2.0)

# kernel return codes
CONTINUE = 0
FOUND = 1
EXHAUSTED = 2
HEAP_FULL = 3
MAX_ITER = 4

# indices into the int64 state vector of a resumable search
ST_SIZE, ST_TIE, ST_ITER, ST_EXACT, ST_LOS, ST_POINT = 0, 1, 2, 3, 4, 5
ST_LEN = 8

#: the 26 neighbour offsets of a cell and their lengths in cells
OFFS26 = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                   if (i, j, k) != (0, 0, 0)], dtype=np.int64)
OFFLEN26 = np.sqrt((OFFS26.astype(np.float64) ** 2).sum(axis=1))
#: how far (in cells, per axis) the start and goal points look for cells to link to, first and
#: at most (an end point in a tight pocket may see no free centre close by)
LINK = 2
MAX_LINK = 8


# -- heap -------------------------------------------------------------------------------------

@helper
def _less(f1, t1, f2, t2):
    return f1 < f2 or (f1 == f2 and t1 < t2)


@helper
def heap_push(hf, ht, hn, hp, hg, size, f, tie, node, par, g):
    i = size
    while i > 0:
        up = (i - 1) >> 1
        if not _less(f, tie, hf[up], ht[up]):
            break
        hf[i] = hf[up]
        ht[i] = ht[up]
        hn[i] = hn[up]
        hp[i] = hp[up]
        hg[i] = hg[up]
        i = up
    hf[i] = f
    ht[i] = tie
    hn[i] = node
    hp[i] = par
    hg[i] = g
    return size + 1


@helper
def heap_pop(hf, ht, hn, hp, hg, size):
    """Remove the root (read it before calling); returns the new size."""
    size -= 1
    if size == 0:
        return 0
    f, tie, node, par, g = hf[size], ht[size], hn[size], hp[size], hg[size]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and _less(hf[c + 1], ht[c + 1], hf[c], ht[c]):
            c += 1
        if not _less(hf[c], ht[c], f, tie):
            break
        hf[i] = hf[c]
        ht[i] = ht[c]
        hn[i] = hn[c]
        hp[i] = hp[c]
        hg[i] = hg[c]
        i = c
    hf[i] = f
    ht[i] = tie
    hn[i] = node
    hp[i] = par
    hg[i] = g
    return size


def new_heap(capacity: int, g_dtype=np.float64):
    """The five arrays of an empty heap of ``capacity`` entries."""
    return (np.empty(capacity, np.float64), np.empty(capacity, np.int64),
            np.empty(capacity, np.int64), np.empty(capacity, np.int64),
            np.empty(capacity, g_dtype))


def grow_heap(heap, size: int):
    """A heap twice as large holding the first ``size`` entries of ``heap``."""
    out = new_heap(2 * len(heap[0]), heap[4].dtype)
    for a, b in zip(out, heap, strict=True):
        a[:size] = b[:size]
    return out


def _dist_py(p, q):
    # the kernels' formula, so twins round exactly alike (math.dist may differ in the last bit)
    dx, dy, dz = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


# -- the study's A*: a lattice anchored at the start ----------------------------------------

#: the largest ratio of the 26-connected lattice distance to the Euclidean one, minus one
#: (along (1, sqrt2 - 1, sqrt3 - sqrt2), by Cauchy-Schwarz): 0.128
OCTILE_EXCESS = math.sqrt(1.0 + (math.sqrt(2.0) - 1.0) ** 2
                          + (math.sqrt(3.0) - math.sqrt(2.0)) ** 2) - 1.0


@helper
def lattice_h(x, y, z, goal, step, octile):
    """The lattice A*'s heuristic at (x, y, z): the Euclidean distance to the goal, or with
    ``octile`` the larger of it and the 26-connected lattice distance less
    ``OCTILE_EXCESS * step``.

    The lattice term is a lower bound too: a path reaches the goal from a lattice node within
    one step of it, over a final link at most ``OCTILE_EXCESS * step`` shorter than its
    lattice distance, and the lattice distance is a norm (triangle inequality), so the
    heuristic stays consistent and the path optimal. It is much tighter off the lattice's
    axes: on test zone D's 0.1 m lattice it expands 2,065 nodes where the Euclidean one expands
    5,478.
    """
    dx = abs(x - goal[0])
    dy = abs(y - goal[1])
    dz = abs(z - goal[2])
    e = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not octile:
        return e
    hi = max(dx, max(dy, dz))
    lo = min(dx, min(dy, dz))
    mid = dx + dy + dz - hi - lo
    h = (hi + (SQRT2 - 1.0) * mid + (SQRT3 - SQRT2) * lo) - OCTILE_EXCESS * step
    return h if h > e else e


@helper
def _off_index(da, db, dc):
    """Index into :data:`OFFS26` of the offset ``(da, db, dc)`` (each in -1..1, not all 0)."""
    p = (da + 1) * 9 + (db + 1) * 3 + (dc + 1)
    return p - 1 if p > 13 else p


@nb.njit(cache=True, nogil=True)
def lattice_astar_nb(geom, start, goal, step, imin, dims, g, parent, closed, node_ok, failed,
                     hf, ht, hn, hp, hg, st, budget, max_iter, reverse, octile):
    """Lazy A* on the lattice ``start + step * (imin + idx)``, ``0 <= idx < dims``.

    Entries carry their parent; the edge parent -> node is checked when the entry is popped,
    so an edge is checked only when it could close its node (Lazy Weighted A*, Cohen et al.
    2014): far fewer segment checks than checking all 26 edges of every expansion, and the
    same optimal lattice path. A node is pushed only if its point is free (``node_ok``: 0 not
    asked yet, 1 free, 2 not free), so a node in collision costs one point check, not one
    failed edge per neighbour. The goal is a virtual node ``N`` linked to every lattice node
    within one step of it. ``st`` holds size, tie, expansions, segment and point checks.
    With ``reverse`` every edge is checked node -> parent: a search from the goal's side then
    checks each edge in the direction a forward path would fly it.

    A lattice node holds at most one live entry: ``g[n]`` is its best offer so far, and an
    expansion pushes only an offer strictly below it (pushing every offer made the heap the
    search's main cost: 73,000 pushes for 5,500 expansions on test zone D's 0.1 m lattice).
    When a popped offer's edge fails, the edge's bit is set in ``failed[n]`` (bit ``o`` for the
    neighbour at ``OFFS26[o]``) and the best offer of the node's other closed neighbours is
    pushed instead: every offer the full open list would have held is still made, in the
    same order of ``(f, push order)`` whenever ``f`` values differ, so the path is the same
    optimal lattice path.
    """
    nx, ny, nz = dims[0], dims[1], dims[2]
    nyz = ny * nz
    n_nodes = nx * nyz
    gnode = n_nodes
    size, tie, iters, queries = st[ST_SIZE], st[ST_TIE], st[ST_ITER], st[ST_EXACT]
    points = st[ST_POINT]
    cap = hf.shape[0]
    code = CONTINUE
    pops = 0
    while True:
        if size == 0:
            code = EXHAUSTED
            break
        if size + 27 > cap:
            code = HEAP_FULL
            break
        if pops >= budget:
            break
        node, par, gv = hn[0], hp[0], hg[0]
        if not closed[node] and node != gnode and iters >= max_iter:
            code = MAX_ITER
            break
        pops += 1
        size = heap_pop(hf, ht, hn, hp, hg, size)
        if closed[node]:
            continue
        if par >= 0:
            bit = 0
            a2 = b2 = c2 = 0
            a = par // nyz
            b = (par // nz) % ny
            c = par % nz
            ax = start[0] + (imin[0] + a) * step
            ay = start[1] + (imin[1] + b) * step
            az = start[2] + (imin[2] + c) * step
            if node == gnode:
                bx, by, bz = goal[0], goal[1], goal[2]
            else:
                a2 = node // nyz
                b2 = (node // nz) % ny
                c2 = node % nz
                bit = _off_index(a - a2, b - b2, c - c2)
                if (failed[node] >> bit) & 1:
                    continue  # a repeat of an offer whose edge failed
                bx = start[0] + (imin[0] + a2) * step
                by = start[1] + (imin[1] + b2) * step
                bz = start[2] + (imin[2] + c2) * step
            queries += 1
            if reverse:
                ok = segment_free_nb(geom, bx, by, bz, ax, ay, az)
            else:
                ok = segment_free_nb(geom, ax, ay, az, bx, by, bz)
            if not ok:
                if node != gnode:
                    failed[node] |= np.uint32(1) << np.uint32(bit)
                    best = np.inf
                    bpar = -1
                    for o in range(26):
                        if (failed[node] >> o) & 1:
                            continue
                        a3 = a2 + OFFS26[o, 0]
                        b3 = b2 + OFFS26[o, 1]
                        c3 = c2 + OFFS26[o, 2]
                        if a3 < 0 or b3 < 0 or c3 < 0 or a3 >= nx or b3 >= ny or c3 >= nz:
                            continue
                        n3 = a3 * nyz + b3 * nz + c3
                        if not closed[n3]:
                            continue
                        g3 = g[n3] + step * OFFLEN26[o]
                        if g3 < best:
                            best = g3
                            bpar = n3
                    g[node] = best
                    if bpar >= 0:
                        size = heap_push(hf, ht, hn, hp, hg, size,
                                         best + lattice_h(bx, by, bz, goal, step, octile),
                                         tie, node, bpar, best)
                        tie += 1
                continue
        closed[node] = 1
        g[node] = gv
        parent[node] = par
        if node == gnode:
            code = FOUND
            break
        iters += 1
        a = node // nyz
        b = (node // nz) % ny
        c = node % nz
        px = start[0] + (imin[0] + a) * step
        py = start[1] + (imin[1] + b) * step
        pz = start[2] + (imin[2] + c) * step
        for o in range(26):
            a2 = a + OFFS26[o, 0]
            b2 = b + OFFS26[o, 1]
            c2 = c + OFFS26[o, 2]
            if a2 < 0 or b2 < 0 or c2 < 0 or a2 >= nx or b2 >= ny or c2 >= nz:
                continue
            n2 = a2 * nyz + b2 * nz + c2
            if closed[n2]:
                continue
            if node_ok[n2] == 0:
                points += 1
                x2 = start[0] + (imin[0] + a2) * step
                y2 = start[1] + (imin[1] + b2) * step
                z2 = start[2] + (imin[2] + c2) * step
                if point_free_nb(geom, x2, y2, z2):
                    node_ok[n2] = 1
                    g[n2] = np.inf
                else:
                    node_ok[n2] = 2
            if node_ok[n2] == 2:
                continue
            g2 = gv + step * OFFLEN26[o]
            if g2 >= g[n2]:
                continue  # no better than the node's live offer
            g[n2] = g2
            f2 = g2 + lattice_h(start[0] + (imin[0] + a2) * step,
                                start[1] + (imin[1] + b2) * step,
                                start[2] + (imin[2] + c2) * step, goal, step, octile)
            size = heap_push(hf, ht, hn, hp, hg, size, f2, tie, n2, node, g2)
            tie += 1
        dx = px - goal[0]
        dy = py - goal[1]
        dz = pz - goal[2]
        dg = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dg <= step * (1.0 + 1e-9) and not closed[gnode]:
            size = heap_push(hf, ht, hn, hp, hg, size, gv + dg, tie, gnode, node, gv + dg)
            tie += 1
    st[ST_SIZE] = size
    st[ST_TIE] = tie
    st[ST_ITER] = iters
    st[ST_EXACT] = queries
    st[ST_POINT] = points
    return code


def lattice_astar_py(geom, start, goal, step, imin, dims, max_iter=None, octile=False):
    """Plain twin of :func:`lattice_astar_nb` (``heapq``, dictionaries, one call to the end;
    it shares the kernel's heuristic so that keys round alike).

    Returns ``(status, path or None, expansions, segment checks, point checks)`` with status
    one of :data:`FOUND`, :data:`EXHAUSTED`, :data:`MAX_ITER`.
    """
    dims = tuple(int(d) for d in dims)
    imin = tuple(int(i) for i in imin)
    goal_node = "goal"

    def xyz(node):
        if node == goal_node:
            return tuple(float(v) for v in goal)
        return tuple(float(start[d] + (imin[d] + node[d]) * step) for d in range(3))

    def inside(n):
        return all(0 <= n[d] < dims[d] for d in range(3))

    def h(node):
        return lattice_h(*xyz(node), goal, step, octile)

    dist = _dist_py
    offsets = [tuple(int(v) for v in o) for o in OFFS26]
    s_node = tuple(-i for i in imin)
    openl = [(h(s_node), 0, s_node, None, 0.0)]
    tie = 1
    closed: dict = {}      # node -> parent
    g_closed: dict = {}    # node -> final cost
    offer: dict = {s_node: 0.0}  # node -> cost of its live offer
    failed: dict = {}      # node -> parents whose edge to it failed
    node_ok: dict = {s_node: True}
    iters = queries = points = 0
    while openl:
        f, _, node, par, gv = openl[0]
        if node not in closed and node != goal_node and max_iter is not None \
                and iters >= max_iter:
            return MAX_ITER, None, iters, queries, points
        heapq.heappop(openl)
        if node in closed:
            continue
        if par is not None:
            if node != goal_node and par in failed.get(node, ()):
                continue
            queries += 1
            if not segment_free_nb(geom, *xyz(par), *xyz(node)):
                if node != goal_node:
                    failed.setdefault(node, set()).add(par)
                    # the best offer of the other closed neighbours (first in offset order)
                    best, bpar = math.inf, None
                    for o, off in enumerate(offsets):
                        n3 = tuple(node[d] + off[d] for d in range(3))
                        if n3 in failed[node] or not inside(n3) or n3 not in closed:
                            continue
                        g3 = g_closed[n3] + step * OFFLEN26[o]
                        if g3 < best:
                            best, bpar = g3, n3
                    offer[node] = best
                    if bpar is not None:
                        heapq.heappush(openl, (best + h(node), tie, node, bpar,
                                               best))
                        tie += 1
                continue
        closed[node] = par
        g_closed[node] = gv
        if node == goal_node:
            path = [xyz(goal_node)]
            while par is not None:
                path.append(xyz(par))
                par = closed[par]
            return FOUND, np.array(path[::-1]), iters, queries, points
        iters += 1
        p = xyz(node)
        for o, off in enumerate(offsets):
            n2 = tuple(node[d] + off[d] for d in range(3))
            if not inside(n2) or n2 in closed:
                continue
            if n2 not in node_ok:
                points += 1
                node_ok[n2] = point_free_nb(geom, *xyz(n2))
            if not node_ok[n2]:
                continue
            g2 = gv + step * OFFLEN26[o]
            if g2 >= offer.get(n2, math.inf):
                continue
            offer[n2] = g2
            heapq.heappush(openl, (g2 + h(n2), tie, n2, node, g2))
            tie += 1
        dg = dist(p, goal)
        if dg <= step * (1.0 + 1e-9) and goal_node not in closed:
            heapq.heappush(openl, (gv + dg, tie, goal_node, node, gv + dg))
            tie += 1
    return EXHAUSTED, None, iters, queries, points


# -- cell levels ----------------------------------------------------------------------------

UNSET = 255  #: a cell level not computed yet (levels are filled on first use)


@helper
def _classify(geom, i, j, k):
    """The level of cell (i, j, k) (see the module docstring; level 2 asks for
    ``r + tol + h*sqrt(3)``, so that :func:`segment_free_nb`, a quarter cell cautious, also
    accepts every segment through level-2 cells).

    The clearance field settles most cells (``D - h*sqrt(3) <= d <= D - h`` at a centre);
    the band in between, and every cell near the grid's faces when outside counts as
    blocked, gets the exact distance."""
    origin, res = geom.origin, geom.res
    bmin, bmax, r = geom.bmin, geom.bmax, geom.radius
    nx, ny, nz = grid_shape(geom)
    h = 0.5 * res
    h3 = h * SQRT3
    r2 = r + geom.tol + h3  # + tol: the checker's sphere tracing then accepts every point
    x = origin[0] + (i + 0.5) * res
    y = origin[1] + (j + 0.5) * res
    z = origin[2] + (k + 0.5) * res
    if not (bmin[0] <= x <= bmax[0] and bmin[1] <= y <= bmax[1] and bmin[2] <= z <= bmax[2]):
        return 0
    d = field_at(geom, i, j, k)
    edge = int(math.ceil((r2 + h3) / res)) + 1  # cells this close to a face: ask exactly
    near_face = geom.outside_blocked and (i < edge or j < edge or k < edge
                             or i >= nx - edge or j >= ny - edge or k >= nz - edge)
    if not near_face:
        if d - h3 >= r2:
            return 2
        if d - h < r:
            return 0
    c = clearance_nb(geom, x, y, z, r2 + res)
    return 2 if c >= r2 else (1 if c >= r else 0)


@helper
def _level(geom, levels, i, j, k):
    """``levels[i, j, k]``, computed and kept on first use."""
    v = levels[i, j, k]
    if v == UNSET:
        v = _classify(geom, i, j, k)
        levels[i, j, k] = v
    return v


@nb.njit(cache=True, nogil=True)
def cell_levels_nb(geom, levels):
    """Fill ``levels`` (the map's shape, uint8) with every cell's level at once."""
    nx, ny, nz = levels.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                levels[i, j, k] = _classify(geom, i, j, k)


def cell_levels_py(occupancy, radius: float, tol: float) -> np.ndarray:
    """Plain twin of :func:`cell_levels_nb` by brute force over every blocked cube.

    Only for maps whose outside is free (``unknown="free"``), as
    :func:`~octopilot.collision.clearance_naive` ignores the outside.
    """
    from ..collision import clearance_naive

    idx = np.indices(occupancy.shape).reshape(3, -1).T
    centres = occupancy.cell_centers(idx)
    d = clearance_naive(occupancy, centres)
    inside = np.all((centres >= occupancy.bounds[0]) & (centres <= occupancy.bounds[1]), axis=1)
    h3 = 0.5 * occupancy.resolution * SQRT3
    lev = np.where(d >= radius + tol + h3, 2, np.where(d >= radius, 1, 0))
    lev[~inside] = 0
    return lev.reshape(occupancy.shape).astype(np.uint8)


# -- line of sight on the levels ------------------------------------------------------------

@nb.njit(cache=True, nogil=True)
def los_nb(geom, levels, ax, ay, az, bx, by, bz, a_cell, b_cell, strict):
    """Line of sight a -> b: 0 blocked, 1 free by the levels alone, 2 free asked exactly,
    3 blocked asked exactly. ``a_cell``/``b_cell`` say whether an end is a cell centre (whose
    level is then its own); a free point that is not a centre may lie in a level-0 cell, so
    such a segment is asked exactly. ``strict``: a level-1 cell blocks the sight instead of
    sending the segment to the exact check (sight only through wholly free cells: the exact
    check of a long segment grazing an obstacle costs hundreds of distance evaluations).

    Walks every cell the segment touches (Amanatides & Woo 1987, one axis per step, so
    cells met only at an edge or corner are visited too).
    """
    i, j, k, ux, uy, uz = cell_of(geom, ax, ay, az)
    i1, j1, k1, vx, vy, vz = cell_of(geom, bx, by, bz)
    dx, dy, dz = vx - ux, vy - uy, vz - uz
    inf = np.inf
    si = 1 if i1 > i else -1
    sj = 1 if j1 > j else -1
    sk = 1 if k1 > k else -1
    ti = ((i + (1 if si > 0 else 0)) - ux) / dx if i1 != i else inf
    tj = ((j + (1 if sj > 0 else 0)) - uy) / dy if j1 != j else inf
    tk = ((k + (1 if sk > 0 else 0)) - uz) / dz if k1 != k else inf
    di = 1.0 / abs(dx) if i1 != i else inf
    dj = 1.0 / abs(dy) if j1 != j else inf
    dk = 1.0 / abs(dz) if k1 != k else inf
    n = abs(i1 - i) + abs(j1 - j) + abs(k1 - k)
    lev = _level(geom, levels, i, j, k)
    need_mid = False
    if a_cell and lev == 0:
        return 0
    if a_cell and lev == 1:
        if strict:
            return 0
        need_mid = True
    for s in range(n):
        if ti <= tj and ti <= tk:
            i += si
            ti += di
            if i == i1:
                ti = inf
        elif tj <= tk:
            j += sj
            tj += dj
            if j == j1:
                tj = inf
        else:
            k += sk
            tk += dk
            if k == k1:
                tk = inf
        if s == n - 1 and not b_cell:
            break
        lev = _level(geom, levels, i, j, k)
        if lev == 0:
            return 0
        if lev == 1:
            if strict:
                return 0
            need_mid = True
    if need_mid:
        return 2 if segment_free_nb(geom, ax, ay, az, bx, by, bz) else 3
    if a_cell and b_cell:
        return 1
    return _end_pieces_free(geom, ax, ay, az, bx, by, bz, a_cell, b_cell)


@helper
def _end_pieces_free(geom, ax, ay, az, bx, by, bz, a_cell, b_cell):
    """Exact check of the pieces of a-b inside the cells of its ends that are not centres
    (every other cell is known wholly free): a cell's part of the segment lies within one
    cell diagonal of the end. Returns 2 (free) or 3 (blocked)."""
    length = _dist(ax, ay, az, bx, by, bz)
    u = 1.0 if length == 0.0 else min(1.0, geom.res * SQRT3 / length)
    if not a_cell:
        if not segment_free_nb(geom, ax, ay, az, ax + u * (bx - ax), ay + u * (by - ay),
                               az + u * (bz - az)):
            return 3
    if not b_cell:
        if not segment_free_nb(geom, bx + u * (ax - bx), by + u * (ay - by),
                               bz + u * (az - bz), bx, by, bz):
            return 3
    return 2


def los_py(geom, levels, a, b, a_cell, b_cell, strict, grow=0.0):
    """Plain twin of :func:`los_nb`: the cells whose cube, grown by ``grow`` metres (shrunk
    when negative), the segment meets, by a slab test over every cell of its bounding box,
    then the same classification. The kernel's walk meets every cell the segment passes
    through (``grow < 0``) and no cell it does not touch (``grow > 0``)."""
    origin, res = geom.origin, geom.res
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    shape = np.array(levels.shape)
    first = tuple(np.clip(np.floor((a - origin) / res).astype(np.int64), 0, shape - 1))
    last = tuple(np.clip(np.floor((b - origin) / res).astype(np.int64), 0, shape - 1))
    lo = np.minimum(first, last)
    hi = np.maximum(first, last)
    cells = []
    d = b - a
    for c in np.ndindex(*(hi - lo + 1)):
        c = tuple(int(v) for v in lo + np.array(c))
        t0, t1 = 0.0, 1.0
        for ax in range(3):
            c_lo = origin[ax] + c[ax] * res - grow
            c_hi = c_lo + res + 2 * grow
            if d[ax] == 0.0:
                if not c_lo <= a[ax] <= c_hi:
                    t0, t1 = 1.0, 0.0
                continue
            u0, u1 = sorted(((c_lo - a[ax]) / d[ax], (c_hi - a[ax]) / d[ax]))
            t0, t1 = max(t0, u0), min(t1, u1)
        if t0 <= t1:
            cells.append(c)
    cells.extend([first, last])
    need_mid = False
    for c in set(cells):
        if c == first and a_cell:
            pass  # a centre's own cell counts, even when the other end shares it
        elif (c == first and not a_cell) or (c == last and not b_cell):
            continue
        lev = levels[c]
        if lev == 0 or (lev == 1 and strict):
            return 0
        if lev == 1:
            need_mid = True
    if need_mid:
        return 2 if segment_free_nb(geom, *a, *b) else 3
    if a_cell and b_cell:
        return 1
    return _end_pieces_free(geom, *a, *b, a_cell, b_cell)


# -- links from the start and goal points to nearby cells -----------------------------------

@nb.njit(cache=True, nogil=True)
def endpoint_links_nb(geom, levels, px, py, pz, to_p, out):
    """``out[w, w, w]`` (uint8, ``w = 2 L + 1``): which cells within L of the cell holding p (per
    axis) have a free centre joined to p by a free segment, checked in the direction the path
    runs (``to_p``: centre to p, for the goal): the checker's sphere tracing is not symmetric
    near an end whose clearance is within its caution. Returns (cell i, j, k, checks)."""
    origin, res = geom.origin, geom.res
    nx, ny, nz = levels.shape
    ci = min(max(int(math.floor((px - origin[0]) / res)), 0), nx - 1)
    cj = min(max(int(math.floor((py - origin[1]) / res)), 0), ny - 1)
    ck = min(max(int(math.floor((pz - origin[2]) / res)), 0), nz - 1)
    lw = out.shape[0]
    link = lw // 2
    q = 0
    for a in range(lw):
        for b in range(lw):
            for c in range(lw):
                out[a, b, c] = 0
                i = ci + a - link
                j = cj + b - link
                k = ck + c - link
                if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
                    continue
                if _level(geom, levels, i, j, k) == 0:
                    continue
                x = origin[0] + (i + 0.5) * res
                y = origin[1] + (j + 0.5) * res
                z = origin[2] + (k + 0.5) * res
                q += 1
                if to_p:
                    ok = segment_free_nb(geom, x, y, z, px, py, pz)
                else:
                    ok = segment_free_nb(geom, px, py, pz, x, y, z)
                if ok:
                    out[a, b, c] = 1
    return ci, cj, ck, q


@nb.njit(cache=True, nogil=True)
def lattice_flood_nb(geom, levels, slink, scell, glink, gcell, mark, queue, parent, edges,
                     st):  # pragma: no cover - compiled
    """A breadth-first flood of the grid search's graph from the cells the start links to
    (``slink`` around ``scell``, as :func:`endpoint_links_nb` gives them) through
    26-connected cells with a free centre (level 1 or 2) to a cell the goal links to.
    Returns that cell's flat index, or -1 when the flood closes first.

    ``edges`` False: no edge checks, so a superset of the graph the search expands: -1 means
    the search could only exhaust. ``edges`` True: each grid edge checked as the search
    checks it (:func:`_edge_ok`, counted in ``st``), so the cells back through ``parent``
    (int32 of the grid's size; a start-linked cell's parent is -1) are a path every segment
    of which is free; -1 is then no proof (the search's sight lines can pass where no grid
    edge does). ``mark`` (the map's shape, uint8 zeros) and ``queue`` (int64, the grid's
    size) are scratch."""
    nx, ny, nz = levels.shape
    nyz = ny * nz
    origin, res = geom.origin, geom.res
    lg = glink.shape[0] // 2
    for a in range(glink.shape[0]):
        for b in range(glink.shape[1]):
            for c in range(glink.shape[2]):
                i, j, k = gcell[0] + a - lg, gcell[1] + b - lg, gcell[2] + c - lg
                if glink[a, b, c] and 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                    mark[i, j, k] = 2
    ls = slink.shape[0] // 2
    tail = 0
    for a in range(slink.shape[0]):
        for b in range(slink.shape[1]):
            for c in range(slink.shape[2]):
                i, j, k = scell[0] + a - ls, scell[1] + b - ls, scell[2] + c - ls
                if not (slink[a, b, c] and 0 <= i < nx and 0 <= j < ny and 0 <= k < nz):
                    continue
                x = (i * ny + j) * nz + k
                if mark[i, j, k] == 2:
                    parent[x] = -1
                    return x
                if mark[i, j, k] == 0:
                    mark[i, j, k] = 1
                    parent[x] = -1
                    queue[tail] = x
                    tail += 1
    head = 0
    while head < tail:
        x = queue[head]
        head += 1
        i, j, k = x // nyz, (x // nz) % ny, x % nz
        for q in range(26):
            u, v, w = i + OFFS26[q, 0], j + OFFS26[q, 1], k + OFFS26[q, 2]
            if u < 0 or v < 0 or w < 0 or u >= nx or v >= ny or w >= nz or mark[u, v, w] == 1:
                continue
            if _level(geom, levels, u, v, w) == 0:
                continue
            y = (u * ny + v) * nz + w
            if edges and not _edge_ok(
                    geom, levels, nyz, nz, x, y, origin[0] + (i + 0.5) * res,
                    origin[1] + (j + 0.5) * res, origin[2] + (k + 0.5) * res,
                    origin[0] + (u + 0.5) * res, origin[1] + (v + 0.5) * res,
                    origin[2] + (w + 0.5) * res, st):
                continue
            parent[y] = x
            if mark[u, v, w] == 2:
                return y
            mark[u, v, w] = 1
            queue[tail] = y
            tail += 1
    return -1


# -- an obstacle-aware heuristic: distances to the goal on a coarse grid --------------------

@nb.njit(cache=True, nogil=True)
def coarse_free_nb(geom, f, out):
    """``out`` (coarse shape, uint8): 1 where any of the ``f**3`` cells may have a free centre
    (in the bounds, clearance field ``D - h >= r``, an upper bound of the exact clearance).

    Optimistic on purpose: every free path of cells maps to a path of such coarse cells."""
    origin, res = geom.origin, geom.res
    bmin, bmax, r = geom.bmin, geom.bmax, geom.radius
    nx, ny, nz = grid_shape(geom)
    h = 0.5 * res
    out[:] = 0
    for i in range(nx):
        x = origin[0] + (i + 0.5) * res
        if not bmin[0] <= x <= bmax[0]:
            continue
        for j in range(ny):
            y = origin[1] + (j + 0.5) * res
            if not bmin[1] <= y <= bmax[1]:
                continue
            for k in range(nz):
                z = origin[2] + (k + 0.5) * res
                if bmin[2] <= z <= bmax[2] and field_at(geom, i, j, k) - h >= r:
                    out[i // f, j // f, k // f] = 1


@nb.njit(cache=True, nogil=True)
def coarse_dijkstra_nb(cfree, cres, origin, goal, start, slack, dist, done,
                       hf, ht, hn, hp, hg):
    """A* from the goal toward the start over the free coarse cells (26-connected, centre to
    centre), into ``dist`` (float32 distances to the goal, ``inf`` where unreached; ``done`` a
    uint8 scratch of one byte per coarse cell). It stops once every cell with
    ``dist + |c - start|`` up to ``slack`` times the start's distance (plus two blocks) is
    settled: the fine search needs no other. Returns that bound (``inf`` when it ran out of
    cells: unreached cells cannot reach the goal), or -1 when the heap filled up (grow it and
    call again)."""
    cx, cy, cz = cfree.shape
    cyz = cy * cz
    dist[:] = np.inf
    done[:] = 0
    si = min(max(int(math.floor((start[0] - origin[0]) / cres)), 0), cx - 1)
    sj = min(max(int(math.floor((start[1] - origin[1]) / cres)), 0), cy - 1)
    sk = min(max(int(math.floor((start[2] - origin[2]) / cres)), 0), cz - 1)
    snode = si * cyz + sj * cz + sk
    limit = np.inf
    i = min(max(int(math.floor((goal[0] - origin[0]) / cres)), 0), cx - 1)
    j = min(max(int(math.floor((goal[1] - origin[1]) / cres)), 0), cy - 1)
    k = min(max(int(math.floor((goal[2] - origin[2]) / cres)), 0), cz - 1)
    d0 = _dist(goal[0], goal[1], goal[2], origin[0] + (i + 0.5) * cres,
               origin[1] + (j + 0.5) * cres, origin[2] + (k + 0.5) * cres)
    sx, sy, sz = start[0], start[1], start[2]
    f0 = d0 + _dist(origin[0] + (i + 0.5) * cres, origin[1] + (j + 0.5) * cres,
                    origin[2] + (k + 0.5) * cres, sx, sy, sz)
    # typed zeros: a literal argument compiles the callee once more for that literal
    size = heap_push(hf, ht, hn, hp, hg, np.int64(0), f0, np.int64(0), i * cyz + j * cz + k,
                     np.int64(-1), d0)
    tie = 1
    cap = hf.shape[0]
    while size > 0:
        if size + 27 > cap:
            return -1.0
        node, f, d = hn[0], hf[0], hg[0]
        if f > limit:
            return limit
        size = heap_pop(hf, ht, hn, hp, hg, size)
        if done[node]:
            continue
        done[node] = 1
        if node == snode:
            limit = slack * f + 2.0 * cres
        i = node // cyz
        j = (node // cz) % cy
        k = node % cz
        dist[i, j, k] = d
        for o in range(26):
            a = i + OFFS26[o, 0]
            b = j + OFFS26[o, 1]
            c = k + OFFS26[o, 2]
            if a < 0 or b < 0 or c < 0 or a >= cx or b >= cy or c >= cz:
                continue
            n2 = a * cyz + b * cz + c
            if done[n2] or not cfree[a, b, c]:
                continue
            d2 = d + cres * OFFLEN26[o]
            if d2 < dist[a, b, c]:
                dist[a, b, c] = d2
                f2 = d2 + _dist(origin[0] + (a + 0.5) * cres, origin[1] + (b + 0.5) * cres,
                                origin[2] + (c + 0.5) * cres, sx, sy, sz)
                size = heap_push(hf, ht, hn, hp, hg, size, f2, tie, n2, np.int64(-1), d2)
                tie += 1
    return np.inf


@helper
def _heuristic(hfield, cres, hfloor, origin, x, y, z, gx, gy, gz, sx, sy, sz):
    """Distance to the goal: the Euclidean distance, or with a coarse field (``cres > 0``) the
    least ``field[c] + |p - centre(c)|`` over the 8 coarse centres around p (no plateaus),
    never below the Euclidean distance. When none of the 8 was reached: ``hfloor - |p - s|``
    (s the start; the coarse search settled every cell with distance + |c - s| below
    ``hfloor``); ``inf`` when ``hfloor`` is: then they cannot reach the goal."""
    e = _dist(x, y, z, gx, gy, gz)
    if cres <= 0.0:
        return e
    cx, cy, cz = hfield.shape
    u = (x - origin[0]) / cres - 0.5
    v = (y - origin[1]) / cres - 0.5
    w = (z - origin[2]) / cres - 0.5
    i0 = int(math.floor(u))
    j0 = int(math.floor(v))
    k0 = int(math.floor(w))
    best = np.inf
    for a in range(i0, i0 + 2):
        if a < 0 or a >= cx:
            continue
        for b in range(j0, j0 + 2):
            if b < 0 or b >= cy:
                continue
            for c in range(k0, k0 + 2):
                if c < 0 or c >= cz:
                    continue
                # as float64 in both: a float32 plus a float stays float32 in NumPy 2 (the
                # slow twin runs this as Python), while numba widens it
                d = np.float64(hfield[a, b, c])
                if d == np.inf:
                    continue
                d += _dist(x, y, z, origin[0] + (a + 0.5) * cres, origin[1] + (b + 0.5) * cres,
                           origin[2] + (c + 0.5) * cres)
                if d < best:
                    best = d
    if best == np.inf:
        best = hfloor - _dist(x, y, z, sx, sy, sz)
    return best if best > e else e


# -- any-angle (Lazy Theta*) and grid (A* / Dijkstra) search on the cells -------------------

@helper
def _node_xyz(node, n_cells, nyz, nz, origin, res, start, goal):
    if node == n_cells:
        return start[0], start[1], start[2]
    if node == n_cells + 1:
        return goal[0], goal[1], goal[2]
    i = node // nyz
    rem = node - i * nyz
    j = rem // nz
    k = rem - j * nz
    return origin[0] + (i + 0.5) * res, origin[1] + (j + 0.5) * res, origin[2] + (k + 0.5) * res


@helper
def _dist(ax, ay, az, bx, by, bz):
    dx = ax - bx
    dy = ay - by
    dz = az - bz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@nb.njit(cache=True, nogil=True)
def grid_search_init_nb(geom, levels, start, goal, slink, scell, g, parent, flags,
                        hf, ht, hn, hp, hg, st, weight, hfield, cres, hfloor):
    """Reset the search arrays and push the cells the start point links to."""
    nx, ny, nz = levels.shape
    nyz = ny * nz
    n_cells = nx * nyz
    flags[:] = 0
    root = n_cells
    g[root] = 0.0
    parent[root] = -1
    flags[root] = 2
    size = 0
    tie = 0
    lw = slink.shape[0]
    link = lw // 2
    for a in range(lw):
        for b in range(lw):
            for c in range(lw):
                if not slink[a, b, c]:
                    continue
                i = scell[0] + a - link
                j = scell[1] + b - link
                k = scell[2] + c - link
                node = i * nyz + j * nz + k
                x = geom.origin[0] + (i + 0.5) * geom.res
                y = geom.origin[1] + (j + 0.5) * geom.res
                z = geom.origin[2] + (k + 0.5) * geom.res
                g[node] = _dist(start[0], start[1], start[2], x, y, z)
                parent[node] = root
                flags[node] = 1
                gv = np.float64(g[node])
                f = gv + weight * _heuristic(hfield, cres, hfloor, geom.origin, x, y, z,
                                             goal[0], goal[1], goal[2], start[0], start[1],
                                             start[2])
                size = heap_push(hf, ht, hn, hp, hg, size, f, tie, node, root, gv)
                tie += 1
    st[:] = 0
    st[ST_SIZE] = size
    st[ST_TIE] = tie


@helper
def _edge_ok(geom, levels, nyz, nz, a, b, ax, ay, az, bx, by, bz, st):
    """Whether the grid edge between neighbouring cells a and b is free."""
    ny = nyz // nz
    la = _level(geom, levels, a // nyz, (a // nz) % ny, a % nz)
    lb = _level(geom, levels, b // nyz, (b // nz) % ny, b % nz)
    if la == 2 and lb == 2:
        return True
    st[ST_EXACT] += 1
    return segment_free_nb(geom, ax, ay, az, bx, by, bz)


@nb.njit(cache=True, nogil=True)
def grid_search_nb(geom, levels, start, goal, slink, scell, glink, gcell, theta, weight,
                   hfield, cres, hfloor, g, parent, flags, hf, ht, hn, hp, hg, st, budget,
                   max_iter):
    """Lazy Theta* (``theta=True``; Nash, Koenig & Tovey 2010) or A* (``theta=False``; with
    ``weight=0`` Dijkstra) over the cells of level >= 1, 26-connected.

    Node ``N`` (the number of cells) is the start point, ``N + 1`` the goal point; they link to
    the cells ``slink`` / ``glink`` mark (see :func:`endpoint_links_nb`). ``g`` is float32,
    ``parent`` int32, ``flags`` uint8 (0 unseen, 1 open, 2 closed), all of size N + 2. The
    heuristic is ``weight`` times :func:`_heuristic` (Euclidean when ``cres <= 0``).

    Lazy Theta* assumes line of sight to the parent's parent when it pushes a cell and checks it
    (:func:`los_nb`) when it pops it; when the sight is blocked the cell takes its best closed
    neighbour instead, whose grid edge is then checked. The A* mode checks each grid edge
    before it relaxes it, so its path is the optimal 26-connected path over the level >= 1
    cells.
    """
    origin, res = geom.origin, geom.res
    nx, ny, nz = levels.shape
    nyz = ny * nz
    n_cells = nx * nyz
    root = n_cells
    gnode = n_cells + 1
    size = st[ST_SIZE]
    tie = st[ST_TIE]
    cap = hf.shape[0]
    code = CONTINUE
    pops = 0
    slw = slink.shape[0]
    slk = slw // 2
    glw = glink.shape[0]
    glk = glw // 2
    cand_n = np.empty(max(glw * glw * glw, 26) + 1, np.int64)
    cand_c = np.empty(max(glw * glw * glw, 26) + 1, np.float64)
    while True:
        if size == 0:
            code = EXHAUSTED
            break
        if size + 28 > cap:
            code = HEAP_FULL
            break
        if pops >= budget:
            break
        node, gent = hn[0], hg[0]
        if flags[node] != 2 and gent == g[node] and node != gnode and st[ST_ITER] >= max_iter:
            code = MAX_ITER
            break
        pops += 1
        size = heap_pop(hf, ht, hn, hp, hg, size)
        if flags[node] == 2 or gent != g[node]:
            continue  # closed already, or a stale entry
        sx, sy, sz = _node_xyz(node, n_cells, nyz, nz, origin, res, start, goal)
        if node < n_cells:
            si = node // nyz
            sj = (node // nz) % ny
            sk = node % nz
        else:
            si = sj = sk = 0
        if theta:
            p = np.int64(parent[node])
            px, py, pz = _node_xyz(p, n_cells, nyz, nz, origin, res, start, goal)
            st[ST_LOS] += 1
            res_los = los_nb(geom, levels, px, py, pz, sx, sy, sz, p < n_cells, node < n_cells,
                             True)
            if res_los >= 2:
                st[ST_EXACT] += 1
            if res_los == 0 or res_los == 3:
                # path 1: the best closed neighbour whose edge is free
                m = 0
                if node == gnode:
                    for a in range(glw):
                        for b in range(glw):
                            for c in range(glw):
                                if not glink[a, b, c]:
                                    continue
                                i = gcell[0] + a - glk
                                j = gcell[1] + b - glk
                                k = gcell[2] + c - glk
                                nb_ = i * nyz + j * nz + k
                                if flags[nb_] != 2:
                                    continue
                                x, y, z = _node_xyz(nb_, n_cells, nyz, nz, origin, res,
                                                    start, goal)
                                cand_n[m] = nb_
                                cand_c[m] = g[nb_] + _dist(x, y, z, sx, sy, sz)
                                m += 1
                else:
                    for o in range(26):
                        i = si + OFFS26[o, 0]
                        j = sj + OFFS26[o, 1]
                        k = sk + OFFS26[o, 2]
                        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
                            continue
                        nb_ = i * nyz + j * nz + k
                        if flags[nb_] != 2:
                            continue
                        cand_n[m] = nb_
                        cand_c[m] = g[nb_] + res * OFFLEN26[o]
                        m += 1
                    a = si - scell[0] + slk
                    b = sj - scell[1] + slk
                    c = sk - scell[2] + slk
                    if 0 <= a < slw and 0 <= b < slw and 0 <= c < slw and slink[a, b, c]:
                        cand_n[m] = root
                        cand_c[m] = _dist(start[0], start[1], start[2], sx, sy, sz)
                        m += 1
                best = -1
                for _ in range(m):
                    q = 0
                    for t in range(1, m):
                        if cand_c[t] < cand_c[q]:
                            q = t
                    if cand_c[q] == np.inf:
                        break
                    cn = cand_n[q]
                    if cn == root or node == gnode:
                        best = q
                        break
                    x, y, z = _node_xyz(cn, n_cells, nyz, nz, origin, res, start, goal)
                    if _edge_ok(geom, levels, nyz, nz, cn, node, x, y, z, sx, sy, sz, st):
                        best = q
                        break
                    cand_c[q] = np.inf
                if best < 0:
                    g[node] = np.inf  # no free way in yet; a later expansion may offer one
                    flags[node] = 1
                    continue
                g[node] = cand_c[best]
                parent[node] = cand_n[best]
        flags[node] = 2
        if node == gnode:
            code = FOUND
            break
        st[ST_ITER] += 1
        # relax the neighbours: from the parent (any-angle, checked lazily) or from the node
        if theta:
            p = np.int64(parent[node])
        else:
            p = node
        gp = np.float64(g[p])
        px, py, pz = _node_xyz(p, n_cells, nyz, nz, origin, res, start, goal)
        for o in range(26):
            i = si + OFFS26[o, 0]
            j = sj + OFFS26[o, 1]
            k = sk + OFFS26[o, 2]
            if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
                continue
            if _level(geom, levels, i, j, k) == 0:
                continue
            nb_ = i * nyz + j * nz + k
            fl = flags[nb_]
            if fl == 2:
                continue
            if fl == 0:
                g[nb_] = np.inf
                flags[nb_] = 1
            x = origin[0] + (i + 0.5) * res
            y = origin[1] + (j + 0.5) * res
            z = origin[2] + (k + 0.5) * res
            if theta:
                gn = gp + _dist(px, py, pz, x, y, z)
            else:
                gn = gp + res * OFFLEN26[o]
            if not gn < g[nb_]:
                continue
            if not theta and not _edge_ok(geom, levels, nyz, nz, node, nb_, sx, sy, sz,
                                          x, y, z, st):
                continue
            hv = _heuristic(hfield, cres, hfloor, origin, x, y, z, goal[0], goal[1], goal[2],
                            start[0], start[1], start[2])
            if hv == np.inf:
                continue  # no coarse way to the goal from here
            g[nb_] = gn
            parent[nb_] = p
            gv = np.float64(g[nb_])
            f = gv + weight * hv
            size = heap_push(hf, ht, hn, hp, hg, size, f, tie, nb_, p, gv)
            tie += 1
        a = si - gcell[0] + glk
        b = sj - gcell[1] + glk
        c = sk - gcell[2] + glk
        if node < n_cells and 0 <= a < glw and 0 <= b < glw and 0 <= c < glw \
                and glink[a, b, c] and flags[gnode] != 2:
            if flags[gnode] == 0:
                g[gnode] = np.inf
                flags[gnode] = 1
            if not theta:
                p = node
                px, py, pz = sx, sy, sz
                gp = np.float64(g[node])
            gn = gp + _dist(px, py, pz, goal[0], goal[1], goal[2])
            if gn < g[gnode]:
                g[gnode] = gn
                parent[gnode] = p
                gv = np.float64(g[gnode])
                size = heap_push(hf, ht, hn, hp, hg, size, gv, tie, gnode, p, gv)
                tie += 1
    st[ST_SIZE] = size
    st[ST_TIE] = tie
    return code


def grid_search_py(geom, levels, start, goal, theta, weight, max_iter=None, hfield=None,
                   cres=0.0, hfloor=np.inf):
    """Plain twin of :func:`endpoint_links_nb` + :func:`grid_search_nb` (``heapq``, dicts, one
    call to the end). Returns ``(status, path or None, expansions, exact checks, sight checks)``.
    """
    origin, res = geom.origin, geom.res
    shape = levels.shape
    start = tuple(float(v) for v in start)
    goal = tuple(float(v) for v in goal)
    root, gnode = "start", "goal"
    f32 = np.float32
    if hfield is None:
        hfield = np.zeros((1, 1, 1), np.float32)

    def heur(p):
        return _heuristic(hfield, cres, hfloor, origin, *p, *goal, *start)

    def xyz(n):
        if n == root:
            return start
        if n == gnode:
            return goal
        return tuple(float(origin[d] + (n[d] + 0.5) * res) for d in range(3))

    dist = _dist_py

    counts = {"exact": 0, "los": 0}

    def cell_of(p):
        return tuple(min(max(int(math.floor((p[d] - origin[d]) / res)), 0), shape[d] - 1)
                     for d in range(3))

    def links(p, to_p):
        c0 = cell_of(p)
        for link in range(LINK, MAX_LINK + 1, LINK):
            out = links_within(p, c0, link, to_p)
            if out:
                return out, link
        return out, MAX_LINK

    def links_within(p, c0, link, to_p):
        out = set()
        lw = 2 * link + 1
        for off in np.ndindex(lw, lw, lw):
            c = tuple(c0[d] + off[d] - link for d in range(3))
            if any(c[d] < 0 or c[d] >= shape[d] for d in range(3)) or levels[c] == 0:
                continue
            counts["exact"] += 1
            if segment_free_nb(geom, *xyz(c), *p) if to_p else segment_free_nb(geom, *p, *xyz(c)):
                out.add(c)
        return out

    (slinks, slk), (glinks, _) = links(start, False), links(goal, True)

    def edge_ok(a, b):
        if levels[a] == 2 and levels[b] == 2:
            return True
        counts["exact"] += 1
        return segment_free_nb(geom, *xyz(a), *xyz(b))

    g: dict = {root: f32(0.0)}
    parent: dict = {root: None}
    closed = {root}
    openl = []
    tie = 0
    for off in np.ndindex(2 * slk + 1, 2 * slk + 1, 2 * slk + 1):  # the kernel's order
        c0 = cell_of(start)
        c = tuple(c0[d] + off[d] - slk for d in range(3))
        if c in slinks:
            g[c] = f32(dist(start, xyz(c)))
            parent[c] = root
            heapq.heappush(openl, (float(g[c]) + weight * heur(xyz(c)), tie, c, float(g[c])))
            tie += 1
    iters = 0
    while openl:
        f, _, node, gent = openl[0]
        stale = node in closed or gent != g[node]
        if not stale and node != gnode and max_iter is not None and iters >= max_iter:
            return MAX_ITER, None, iters, counts["exact"], counts["los"]
        heapq.heappop(openl)
        if stale:
            continue
        s = xyz(node)
        if theta:
            p = parent[node]
            counts["los"] += 1
            lo = los_nb(geom, levels, *xyz(p), *s, isinstance(p, tuple), isinstance(node, tuple),
                        True)
            if lo >= 2:
                counts["exact"] += 1
            if lo in (0, 3):
                cands = []
                if node == gnode:
                    cands = [(float(g[c]) + dist(xyz(c), s), c) for c in sorted(glinks)
                             if c in closed]
                else:
                    for o in range(26):
                        c = tuple(int(node[d] + OFFS26[o, d]) for d in range(3))
                        if c in closed:
                            cands.append((float(g[c]) + res * OFFLEN26[o], c))
                    if node in slinks:
                        cands.append((dist(start, s), root))
                best = None
                for cost, c in sorted(cands, key=lambda t: t[0]):
                    if c == root or node == gnode or edge_ok(c, node):
                        best = (cost, c)
                        break
                if best is None:
                    g[node] = f32(np.inf)
                    continue
                g[node], parent[node] = f32(best[0]), best[1]
        closed.add(node)
        if node == gnode:
            path = []
            n = node
            while n is not None:
                path.append(xyz(n))
                n = parent[n]
            return FOUND, np.array(path[::-1]), iters, counts["exact"], counts["los"]
        iters += 1
        p = parent[node] if theta else node
        gp = float(g[p])
        for o in range(26):
            c = tuple(int(node[d] + OFFS26[o, d]) for d in range(3))
            if any(c[d] < 0 or c[d] >= shape[d] for d in range(3)) or levels[c] == 0:
                continue
            if c in closed:
                continue
            gc = float(g.get(c, np.inf))
            gn = gp + (dist(xyz(p), xyz(c)) if theta else res * OFFLEN26[o])
            if not gn < gc:
                continue
            if not theta and not edge_ok(node, c):
                continue
            hv = heur(xyz(c))
            if hv == np.inf:
                continue
            g[c] = f32(gn)
            parent[c] = p
            heapq.heappush(openl, (float(g[c]) + weight * hv, tie, c, float(g[c])))
            tie += 1
        if node in glinks and gnode not in closed:
            q = p if theta else node
            gn = float(g[q]) + dist(xyz(q), goal)
            if gn < float(g.get(gnode, np.inf)):
                g[gnode] = f32(gn)
                parent[gnode] = q
                heapq.heappush(openl, (float(g[gnode]), tie, gnode, float(g[gnode])))
                tie += 1
    return EXHAUSTED, None, iters, counts["exact"], counts["los"]


# -- refinement: shortcutting and vertex polishing ------------------------------------------

@helper
def _rows(dst, d0, src, s0, n):
    """``dst[d0:d0 + n] = src[s0:s0 + n]`` for (m, 3) arrays, written out: numba compiles an
    array-to-array assignment with its shape checks and their error texts (measured: about
    3 s of a cold ``plan``), a loop of scalars in a fraction of that."""
    for t in range(n):
        dst[d0 + t, 0] = src[s0 + t, 0]
        dst[d0 + t, 1] = src[s0 + t, 1]
        dst[d0 + t, 2] = src[s0 + t, 2]


@helper
def _grown(out, m, need):
    """``out`` if it holds ``need`` rows, else a copy of its first ``m`` rows with room for
    twice ``need``."""
    if need <= out.shape[0]:
        return out
    grown = np.empty((2 * need, 3))
    _rows(grown, 0, out, 0, m)
    return grown


@helper
def _head(out, m):
    """A copy of the first ``m`` rows of ``out``."""
    res = np.empty((m, 3))
    _rows(res, 0, out, 0, m)
    return res


@nb.njit(cache=True, nogil=True)
def shortcut_greedy_nb(geom, path, reach):
    """From each kept vertex jump to the furthest later vertex in sight (consecutive vertices
    are taken as joined), at most ``reach`` vertices on (0: any). Returns (path, segment
    checks). Without a reach the checks grow with the square of the path's vertices: on a
    250 m path of 2,000 vertices, 0.7 s a call."""
    n = path.shape[0]
    keep = np.empty(n, np.int64)
    m = 0
    q = 0
    i = 0
    keep[m] = 0
    m += 1
    while i < n - 1:
        j = n - 1 if reach <= 0 else min(n - 1, i + reach)
        while j > i + 1:
            q += 1
            if segment_free_nb(geom, path[i, 0], path[i, 1], path[i, 2],
                               path[j, 0], path[j, 1], path[j, 2]):
                break
            j -= 1
        keep[m] = j
        m += 1
        i = j
    out = np.empty((m, 3))
    for t in range(m):
        _rows(out, t, path, keep[t], 1)
    return out, q


@nb.njit(cache=True, nogil=True)
def shortcut_optimal_nb(geom, path):
    """The shortest sub-path of ``path`` (a subsequence of its vertices, first and last kept,
    consecutive vertices taken as joined): dynamic programming over every pair in sight.
    O(n^2) segment checks. Returns (path, segment checks)."""
    n = path.shape[0]
    best = np.empty(n)
    prev = np.empty(n, np.int64)
    for i in range(n):
        best[i] = np.inf
        prev[i] = -1
    best[0] = 0.0
    q = 0
    for j in range(1, n):
        for i in range(j):
            d = _dist(path[i, 0], path[i, 1], path[i, 2], path[j, 0], path[j, 1], path[j, 2])
            c = best[i] + d
            if c >= best[j]:
                continue
            if i + 1 < j:
                q += 1
                if not segment_free_nb(geom, path[i, 0], path[i, 1], path[i, 2],
                                       path[j, 0], path[j, 1], path[j, 2]):
                    continue
            best[j] = c
            prev[j] = i
    m = 1
    j = n - 1
    while j > 0:
        j = prev[j]
        m += 1
    out = np.empty((m, 3))
    j = n - 1
    for t in range(m - 1, -1, -1):
        _rows(out, t, path, j, 1)
        j = prev[j]
    return out, q


@helper
def _piece_free(geom, path, s, u0, u1):
    ax = path[s, 0] + u0 * (path[s + 1, 0] - path[s, 0])
    ay = path[s, 1] + u0 * (path[s + 1, 1] - path[s, 1])
    az = path[s, 2] + u0 * (path[s + 1, 2] - path[s, 2])
    bx = path[s, 0] + u1 * (path[s + 1, 0] - path[s, 0])
    by = path[s, 1] + u1 * (path[s + 1, 1] - path[s, 1])
    bz = path[s, 2] + u1 * (path[s + 1, 2] - path[s, 2])
    return segment_free_nb(geom, ax, ay, az, bx, by, bz)


@nb.njit(cache=True, nogil=True)
def subdivide_nb(geom, path, spacing):
    """Split every segment into pieces no longer than ``spacing`` (about), keeping only cuts
    whose pieces check free: the checker is a quarter cell cautious, so a piece of a free
    segment that grazes an obstacle can fail on its own. Each cut is tried at its even place,
    then nudged along the segment (by a quarter, then an eighth of a piece) when the piece
    after it fails. Returns (path, segment checks)."""
    n = path.shape[0]
    out = np.empty((n, 3))
    m = 0
    q = 0
    for s in range(n - 1):
        d = _dist(path[s, 0], path[s, 1], path[s, 2], path[s + 1, 0], path[s + 1, 1],
                  path[s + 1, 2])
        k = max(1, int(math.ceil(d / spacing - 1e-9)))
        out = _grown(out, m, m + k + 1)
        for c in range(3):
            out[m, c] = path[s, c]
        m += 1
        u_prev = 0.0
        for t in range(1, k):
            placed = False
            for nudge in (0.0, -0.25, 0.25, -0.125, 0.125):
                u = (t + nudge) / k
                if u <= u_prev:
                    continue
                q += 1
                if not _piece_free(geom, path, s, u_prev, u):
                    continue
                q += 1
                if not _piece_free(geom, path, s, u, 1.0):
                    continue
                placed = True
                break
            if not placed:
                continue
            for c in range(3):
                out[m, c] = path[s, c] + u * (path[s + 1, c] - path[s, c])
            m += 1
            u_prev = u
    _rows(out, m, path, n - 1, 1)
    return _head(out, m + 1), q


@nb.njit(cache=True, nogil=True)
def make_checked_nb(geom, path, max_depth):
    """The same path with every segment passing :func:`segment_free_nb`: a segment known free
    by other means (the cell levels) that the cautious checker rejects is split in halves,
    recursively, up to ``max_depth`` times. Returns (path, segment checks, ok)."""
    n = path.shape[0]
    out = np.empty((n, 3))
    m = 0
    q = 0
    stack_a = np.empty((max_depth + 2, 3))
    stack_b = np.empty((max_depth + 2, 3))
    stack_d = np.empty(max_depth + 2, np.int64)
    for s in range(n - 1):
        _rows(stack_a, 0, path, s, 1)
        _rows(stack_b, 0, path, s + 1, 1)
        stack_d[0] = 0
        top = 1
        while top > 0:
            top -= 1
            ax, ay, az = stack_a[top, 0], stack_a[top, 1], stack_a[top, 2]
            bx, by, bz = stack_b[top, 0], stack_b[top, 1], stack_b[top, 2]
            depth = stack_d[top]
            q += 1
            if segment_free_nb(geom, ax, ay, az, bx, by, bz):
                out = _grown(out, m, m + 2)
                out[m, 0], out[m, 1], out[m, 2] = ax, ay, az
                m += 1
                continue
            if depth >= max_depth:
                return path, q, False
            mx, my, mz = 0.5 * (ax + bx), 0.5 * (ay + by), 0.5 * (az + bz)
            # second half below the first so the first is handled first
            stack_a[top, 0], stack_a[top, 1], stack_a[top, 2] = mx, my, mz
            stack_b[top, 0], stack_b[top, 1], stack_b[top, 2] = bx, by, bz
            stack_d[top] = depth + 1
            stack_a[top + 1, 0], stack_a[top + 1, 1], stack_a[top + 1, 2] = ax, ay, az
            stack_b[top + 1, 0], stack_b[top + 1, 1], stack_b[top + 1, 2] = mx, my, mz
            stack_d[top + 1] = depth + 1
            top += 2
    out = _grown(out, m, m + 1)
    _rows(out, m, path, n - 1, 1)
    return _head(out, m + 1), q, True


def polish_memo(n: int) -> np.ndarray:
    """A fresh memo for :func:`polish_nb` on a path of ``n`` vertices (every vertex to try)."""
    return np.zeros(2 * n + 1, np.int64)


@nb.njit(cache=True, nogil=True)
def polish_nb(geom, path, sweeps, min_move, gain_tol, memo):
    """Vertex polishing, in place: move each inner vertex toward a point of the segment joining
    its neighbours (its projection on it, or its midpoint), as far as the two new segments stay
    free (halving the move down to ``min_move`` metres), sweep after sweep until a sweep gains
    less than ``gain_tol`` metres. Every point of that segment minimises the vertex's two
    segment lengths, and the length is convex along the move, so each accepted move shortens
    the path; midpoint moves spread the vertices along the arcs the path wraps around
    obstacles. Returns (segment checks, sweeps done).

    A vertex that did not move is not tried again until it or a neighbour moves: the try
    would compute the same, so the result is that of trying every vertex every sweep (as
    :func:`polish_py`, the twin, does), with fewer checks: a long path is straight but where
    it bends (polishing took 4.7 s of 13 s of six plans at 1 km before).
    ``memo`` (:func:`polish_memo`, kept from call to call on the same path) holds per vertex
    the change count at its last move and at its last unmoved try, and the count itself."""
    n = path.shape[0]
    q = 0
    done = 0
    ver = memo[2 * n]
    for _ in range(sweeps):
        done += 1
        gain = 0.0
        for i in range(1, n - 1):
            last = max(memo[i - 1], memo[i], memo[i + 1])
            if memo[n + i] > last:
                continue  # unmoved, and nothing around it has moved since
            ax, ay, az = path[i - 1, 0], path[i - 1, 1], path[i - 1, 2]
            vx, vy, vz = path[i, 0], path[i, 1], path[i, 2]
            bx, by, bz = path[i + 1, 0], path[i + 1, 1], path[i + 1, 2]
            l0 = _dist(ax, ay, az, vx, vy, vz) + _dist(vx, vy, vz, bx, by, bz)
            ux, uy, uz = bx - ax, by - ay, bz - az
            uu = ux * ux + uy * uy + uz * uz
            best_l = l0
            nx_, ny_, nz_ = vx, vy, vz
            for target in range(2):
                if target == 0:
                    t = 0.0
                    if uu > 0.0:
                        t = ((vx - ax) * ux + (vy - ay) * uy + (vz - az) * uz) / uu
                    t = min(max(t, 0.0), 1.0)
                else:
                    t = 0.5
                tx, ty, tz = ax + t * ux, ay + t * uy, az + t * uz
                move = _dist(vx, vy, vz, tx, ty, tz)
                f = 1.0
                while move * f >= min_move:
                    cx = vx + f * (tx - vx)
                    cy = vy + f * (ty - vy)
                    cz = vz + f * (tz - vz)
                    lc = _dist(ax, ay, az, cx, cy, cz) + _dist(cx, cy, cz, bx, by, bz)
                    if not lc < best_l - 1e-12:
                        break
                    q += 1
                    if segment_free_nb(geom, ax, ay, az, cx, cy, cz):
                        q += 1
                        if segment_free_nb(geom, cx, cy, cz, bx, by, bz):
                            best_l = lc
                            nx_, ny_, nz_ = cx, cy, cz
                            break
                    f *= 0.5
            if best_l < l0:
                path[i, 0], path[i, 1], path[i, 2] = nx_, ny_, nz_
                ver += 1
                memo[i] = ver
                memo[n + i] = 0
            else:
                memo[n + i] = ver + 1
            gain += l0 - best_l
        if gain < gain_tol:
            break
    memo[2 * n] = ver
    return q, done


def shortcut_greedy_py(geom, path, reach=0):
    """Plain twin of :func:`shortcut_greedy_nb`."""
    path = np.asarray(path, float)
    keep, q, i = [0], 0, 0
    while i < len(path) - 1:
        j = len(path) - 1 if reach <= 0 else min(len(path) - 1, i + reach)
        while j > i + 1:
            q += 1
            if segment_free_nb(geom, *path[i], *path[j]):
                break
            j -= 1
        keep.append(j)
        i = j
    return path[keep], q


def shortcut_optimal_py(geom, path):
    """Plain twin of :func:`shortcut_optimal_nb` (Dijkstra over the pairs in sight)."""
    path = np.asarray(path, float)
    n = len(path)
    dist = {0: 0.0}
    prev = {0: None}
    heap = [(0.0, 0)]
    done = set()
    while heap:
        d, i = heapq.heappop(heap)
        if i in done:
            continue
        done.add(i)
        for j in range(i + 1, n):
            if j > i + 1 and not segment_free_nb(geom, *path[i], *path[j]):
                continue
            c = d + float(np.linalg.norm(path[j] - path[i]))
            if c < dist.get(j, np.inf):
                dist[j], prev[j] = c, i
                heapq.heappush(heap, (c, j))
    out, j = [], n - 1
    while j is not None:
        out.append(path[j])
        j = prev[j]
    return np.array(out[::-1])


def polish_py(geom, path, sweeps, min_move, gain_tol):
    """Plain twin of :func:`polish_nb` (returns the polished copy)."""
    p = np.array(path, dtype=float)
    for _ in range(sweeps):
        gain = 0.0
        for i in range(1, len(p) - 1):
            a, v, b = p[i - 1].copy(), p[i].copy(), p[i + 1].copy()

            def length(c, a=a, b=b):
                return _dist_py(a, c) + _dist_py(c, b)

            l0 = best_l = length(v)
            best = v
            u = b - a
            uu = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
            w = v - a
            t_proj = 0.0
            if uu > 0:
                t_proj = min(max((w[0] * u[0] + w[1] * u[1] + w[2] * u[2]) / uu, 0.0), 1.0)
            for t in (t_proj, 0.5):
                target = a + t * u
                move, f = _dist_py(v, target), 1.0
                while move * f >= min_move:
                    c = v + f * (target - v)
                    lc = length(c)
                    if not lc < best_l - 1e-12:
                        break
                    if segment_free_nb(geom, *a, *c) and segment_free_nb(geom, *c, *b):
                        best_l, best = lc, c
                        break
                    f *= 0.5
            p[i] = best
            gain += l0 - best_l
        if gain < gain_tol:
            break
    return p
