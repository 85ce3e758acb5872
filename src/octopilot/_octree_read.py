"""Reading an OctoMap tree's data straight from its bytes into a dense grid (compiled).

Walking the leaves through octomap-python costs about 1 us a leaf in Python (0.37 s for our
252 k-leaf test-zone .bt against 0.010 s here, ``benchmarks/bench_startup.py``; issue 13
reported 1.9 s for the study's 826 k-leaf octomap), so the tree data is decoded here by a
numba kernel instead, and octomap-python stays as the cross-check the tests run. The layouts
are OctoMap 1.9/1.10's, both depth-first in pre-order from the root (depth 0, the whole key cube of
2**16 keys per axis); child ``i`` of a node covers its octant ``x + 2 y + 4 z`` (the key bit of
that depth):

- ``.bt`` (``OccupancyOcTreeBase::writeBinaryNode``): per node with children two bytes, child
  ``i`` at bits ``2 (i % 4)`` of byte ``i // 4``: 00 none, 01 free leaf, 10 occupied leaf, 11
  a node with children, whose own two bytes come next (after the subtrees of the siblings
  before it).
- ``.ot`` (``OcTreeBase::writeNodesRecurs`` of an OcTree): per node a float32 log-odds then a
  byte of child-exists bits; a node without children is a leaf, occupied when its log-odds
  is at least 0 (OctoMap's default threshold, probability 0.5).

Each kernel walks the tree twice at most: once for the bounding box of the leaves (what
``getMetricMin/Max`` give), once to paint the leaves into the grid, clipped to it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["bt_records", "ot_records", "walk_nb", "walk_py", "tree_extent_nb", "FREE_CODE",
           "OCC_CODE", "SPLIT_DEPTH", "BLOCK_DEPTH"]

TREE_DEPTH = 16
#: what the walk paints (the map's FREE and OCCUPIED)
FREE_CODE, OCC_CODE = 0, 1


def bt_records(body: np.ndarray, n_records: int) -> tuple[np.ndarray, np.ndarray]:
    """``(codes, values)`` of a ``.bt`` body: per record the 16 bits of its 8 child codes
    (uint32), and no values."""
    pairs = np.ascontiguousarray(body[: 2 * n_records]).view("<u2")  # byte 0 low, as written
    return pairs.astype(np.uint32), np.zeros(0, dtype=np.float32)


def ot_records(body: np.ndarray, n_records: int) -> tuple[np.ndarray, np.ndarray]:
    """``(masks, log-odds)`` of an ``.ot`` body: per record its child-exists byte (uint32)
    and its float32 value."""
    rec = np.asarray(body[: 5 * n_records]).reshape(-1, 5)
    values = np.ascontiguousarray(rec[:, :4]).view("<f4").reshape(-1).astype(np.float32)
    return np.ascontiguousarray(rec[:, 4].astype(np.uint32)), values


@nb.njit(cache=True, nogil=True)
def tree_extent_nb(body, kind, children, inner):  # pragma: no cover - compiled
    """Where the tree ends in ``body`` (uint8, the data after the header): ``(records,
    nodes, pending)``. The tree is complete after the first ``records`` records exactly when
    the root plus the children announced as having records of their own is ``records``;
    ``nodes`` counts the root and every child the records create. ``records`` is -1 when the
    data ends first, with ``pending`` records still owed. ``kind`` 0 ``.bt`` (two bytes a
    record; ``children``/``inner``: per byte value, how many of its four child codes exist /
    have records), 1 ``.ot`` (five bytes a record, the child bits last; ``children`` then per
    byte its set bits). One pass: the numpy form of this check held four arrays of the
    records' size and took 10.6 s of a 212 MB file's 14.6 s read (issue 11's 1 km world)."""
    pending = 1
    nodes = 1
    records = 0
    if kind == 0:
        for pos in range(0, body.shape[0] - 1, 2):
            a, b = body[pos], body[pos + 1]
            nodes += children[a] + children[b]
            pending += inner[a] + inner[b] - 1
            records += 1
            if pending == 0:
                return records, nodes, 0
    else:
        for pos in range(0, body.shape[0] - 4, 5):
            c = children[body[pos + 4]]
            nodes += c
            pending += c - 1
            records += 1
            if pending == 0:
                return records, nodes, 0
    return -1, nodes, pending


#: the depth of the subtrees :func:`walk_nb` lists (nodes of 1024 cells a side): a 1 km world
#: at 0.2 m holds a few dozen, which the sparse map's painting shares out to the threads
SPLIT_DEPTH = 6
#: the depth of a sparse map's block (8**3 cells)
BLOCK_DEPTH = TREE_DEPTH - 3


@nb.njit(cache=True)
def _grown(subs):  # pragma: no cover - compiled
    out = np.zeros((2 * subs.shape[0], subs.shape[1]), np.int64)
    out[:subs.shape[0]] = subs
    return out


@nb.njit(cache=True)
def walk_nb(kind, codes, values, state, okey, paint, split=SPLIT_DEPTH
            ):  # pragma: no cover - compiled
    """Walk the records; paint leaves into ``state`` (grid cell 0 at key ``okey``) when
    ``paint``, else only measure. ``kind`` 0 ``.bt``, 1 ``.ot``.

    Returns ``(records used, leaves, kmin (3,), kmax (3,), subtrees, count)``: ``kmax``
    exclusive keys; -1 records when the data ends before the tree does. ``subtrees`` lists,
    in walk order, the ``count`` nodes with children at depth ``split`` (1 .. 12), a row
    each: its record, the record after its subtree, its key (3), and how many nodes with
    children its subtree holds at a block's depth (:data:`BLOCK_DEPTH`: a block's mask at
    most each; see :func:`~octopilot.sparse._paint_parallel_nb`).
    """
    # scalar loops, not np.full / slice assignment: a quarter of this kernel's cold compile
    subs = np.zeros((64, 6), np.int64)
    nsub = 0
    cur = -1  # the row of the subtree being walked
    n = codes.shape[0]
    kmin = np.empty(3, dtype=np.int64)
    kmax = np.empty(3, dtype=np.int64)
    for a in range(3):
        kmin[a] = 1 << TREE_DEPTH
        kmax[a] = 0
    keys = np.empty((TREE_DEPTH + 1, 3), dtype=np.int64)
    keys[0, 0], keys[0, 1], keys[0, 2] = 0, 0, 0
    bits = np.empty(TREE_DEPTH + 1, dtype=np.uint32)
    nxt = np.empty(TREE_DEPTH + 1, dtype=np.int64)
    nx, ny, nz = state.shape
    leaves = 0
    if n == 0:
        return -1, 0, kmin, kmax, subs, 0
    pos = 1
    if kind == 1 and codes[0] == 0:  # an .ot root without children: one leaf, everything
        leaves = 1
        for a in range(3):
            kmin[a] = 0
            kmax[a] = 1 << TREE_DEPTH
        if paint:
            v = OCC_CODE if values[0] >= 0.0 else FREE_CODE
            for a in range(nx):
                for b in range(ny):
                    for c in range(nz):
                        state[a, b, c] = v
        return 1, leaves, kmin, kmax, subs, 0
    sp = 0
    bits[0] = codes[0]
    nxt[0] = 0
    while sp >= 0:
        i = nxt[sp]
        if i == 8:
            if sp == split:
                subs[cur, 1] = pos
            sp -= 1
            continue
        nxt[sp] = i + 1
        if kind == 0:
            code = (bits[sp] >> (2 * i)) & 3
        else:
            code = 3 if (bits[sp] >> i) & 1 else 0
        if code == 0:
            continue
        half = np.int64(1) << (TREE_DEPTH - 1 - sp)  # the child's size in keys
        cx = keys[sp, 0] + (i & 1) * half
        cy = keys[sp, 1] + ((i >> 1) & 1) * half
        cz = keys[sp, 2] + ((i >> 2) & 1) * half
        leaf_value = -1
        if kind == 0:
            if code == 3:
                if pos >= n or sp + 1 >= TREE_DEPTH:  # data ends / a node below the finest
                    return -1, leaves, kmin, kmax, subs, nsub
                if sp + 2 == TREE_DEPTH:
                    # the child's children are cells: its record says all of them at once
                    # (most records of a fine map are these; no stack push and pop for them)
                    rec = codes[pos]
                    pos += 1
                    for c in range(8):
                        cc = (rec >> (2 * c)) & 3
                        if cc == 0:
                            continue
                        if cc == 3:
                            return -1, leaves, kmin, kmax, subs, nsub  # below the finest
                        leaves += 1
                        qx = cx + (c & 1)
                        qy = cy + ((c >> 1) & 1)
                        qz = cz + ((c >> 2) & 1)
                        kmin[0] = min(kmin[0], qx)
                        kmin[1] = min(kmin[1], qy)
                        kmin[2] = min(kmin[2], qz)
                        kmax[0] = max(kmax[0], qx + 1)
                        kmax[1] = max(kmax[1], qy + 1)
                        kmax[2] = max(kmax[2], qz + 1)
                        if paint:
                            a, b, d = qx - okey[0], qy - okey[1], qz - okey[2]
                            if 0 <= a < nx and 0 <= b < ny and 0 <= d < nz:
                                state[a, b, d] = OCC_CODE if cc == 2 else FREE_CODE
                    continue
                sp += 1
                if sp == split or sp == BLOCK_DEPTH:
                    cur, nsub, subs = _listed(subs, cur, nsub, sp == split, pos, cx, cy, cz)
                keys[sp, 0] = cx
                keys[sp, 1] = cy
                keys[sp, 2] = cz
                bits[sp] = codes[pos]
                nxt[sp] = 0
                pos += 1
                continue
            leaf_value = OCC_CODE if code == 2 else FREE_CODE
        else:
            if pos >= n:
                return -1, leaves, kmin, kmax, subs, nsub
            mask = codes[pos]
            val = values[pos]
            pos += 1
            if mask != 0 and sp + 1 < TREE_DEPTH:
                sp += 1
                if sp == split or sp == BLOCK_DEPTH:
                    cur, nsub, subs = _listed(subs, cur, nsub, sp == split, pos - 1, cx, cy,
                                              cz)
                keys[sp, 0] = cx
                keys[sp, 1] = cy
                keys[sp, 2] = cz
                bits[sp] = mask
                nxt[sp] = 0
                continue
            leaf_value = OCC_CODE if val >= 0.0 else FREE_CODE
        leaves += 1
        kmin[0] = min(kmin[0], cx)
        kmin[1] = min(kmin[1], cy)
        kmin[2] = min(kmin[2], cz)
        kmax[0] = max(kmax[0], cx + half)
        kmax[1] = max(kmax[1], cy + half)
        kmax[2] = max(kmax[2], cz + half)
        if paint:
            x0 = max(cx - okey[0], 0)
            y0 = max(cy - okey[1], 0)
            z0 = max(cz - okey[2], 0)
            x1 = min(cx + half - okey[0], nx)
            y1 = min(cy + half - okey[1], ny)
            z1 = min(cz + half - okey[2], nz)
            for a in range(x0, x1):
                for b in range(y0, y1):
                    for c in range(z0, z1):
                        state[a, b, c] = leaf_value
    return pos, leaves, kmin, kmax, subs, nsub


@nb.njit(cache=True)
def _listed(subs, cur, nsub, start, rec, cx, cy, cz):  # pragma: no cover - compiled
    """:func:`walk_nb`'s subtree list met a node: one at the split depth (``start``) opens a
    row (record ``rec``, key ``c``), one at a block's depth counts in the open row."""
    if not start:
        if cur >= 0:
            subs[cur, 5] += 1
        return cur, nsub, subs
    if nsub == subs.shape[0]:
        subs = _grown(subs)
    subs[nsub, 0] = rec
    subs[nsub, 2] = cx
    subs[nsub, 3] = cy
    subs[nsub, 4] = cz
    return nsub, nsub + 1, subs


def walk_py(kind: int, codes: np.ndarray, values: np.ndarray, state: np.ndarray,
            okey: np.ndarray, paint: bool):
    """Plain twin of :func:`walk_nb` (recursive; for the tests)."""
    kmin = [1 << TREE_DEPTH] * 3
    kmax = [0] * 3
    counters = {"pos": 1, "leaves": 0, "short": False}

    def leaf(c: tuple[int, int, int], size: int, value: int) -> None:
        counters["leaves"] += 1
        for a in range(3):
            kmin[a] = min(kmin[a], c[a])
            kmax[a] = max(kmax[a], c[a] + size)
        if paint:
            sl = tuple(slice(max(c[a] - int(okey[a]), 0),
                             max(min(c[a] + size - int(okey[a]), state.shape[a]), 0))
                       for a in range(3))
            state[sl] = value

    def node(key: tuple[int, int, int], depth: int, bits: int) -> None:
        half = 1 << (TREE_DEPTH - 1 - depth)
        for i in range(8):
            c = (key[0] + (i & 1) * half, key[1] + ((i >> 1) & 1) * half,
                 key[2] + ((i >> 2) & 1) * half)
            if kind == 0:
                code = (bits >> (2 * i)) & 3
                if code == 0:
                    continue
                if code == 3:
                    if counters["pos"] >= len(codes) or depth + 1 >= TREE_DEPTH:
                        counters["short"] = True
                        return
                    p = counters["pos"]
                    counters["pos"] += 1
                    node(c, depth + 1, int(codes[p]))
                else:
                    leaf(c, half, OCC_CODE if code == 2 else FREE_CODE)
            else:
                if not (bits >> i) & 1:
                    continue
                if counters["pos"] >= len(codes):
                    counters["short"] = True
                    return
                p = counters["pos"]
                counters["pos"] += 1
                if codes[p] != 0 and depth + 1 < TREE_DEPTH:
                    node(c, depth + 1, int(codes[p]))
                else:
                    leaf(c, half, OCC_CODE if values[p] >= 0 else FREE_CODE)
            if counters["short"]:
                return

    if len(codes) == 0:
        return -1, 0, np.array(kmin), np.array(kmax)
    if kind == 1 and codes[0] == 0:
        leaf((0, 0, 0), 1 << TREE_DEPTH, OCC_CODE if values[0] >= 0 else FREE_CODE)
        return 1, 1, np.array(kmin), np.array(kmax)
    node((0, 0, 0), 0, int(codes[0]))
    pos = -1 if counters["short"] else counters["pos"]
    return pos, counters["leaves"], np.array(kmin), np.array(kmax)
