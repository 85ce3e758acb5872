"""Sparse maps: memory that follows what lies near obstacles, not the volume (issue 11).

A :class:`SparseMap` cuts the grid into blocks of 8**3 cells, aligned to OctoMap's key grid
(a block is one node of the tree at depth 13). Per block the table holds an int32:

- :data:`~octopilot._geom.SOLID`: every cell blocked (the ground below the terrain);
- :data:`~octopilot._geom.FAR`: no blocked cell within the cap of any of its cells (open air);
- otherwise a page number: the page holds, per cell, the squared distance from its centre to
  the nearest blocked cell's centre in cells (a byte; 0 = blocked), exact up to ``cap**2``
  and ``cap**2 + 1`` beyond.

Squared centre distances are integers, so a page is as exact as the dense float32 field
where it matters, at one byte a paged cell and nothing for the others (the dense map holds
six bytes a cell). What the cap must be: the checker's bounds and the planners' cell levels
ask the field for ``r + tol + h*sqrt(3)`` at most, and a field capped lower still gives right
answers (it is a lower bound, and the exact point-to-cube scan reads ``blocked_at``, exact
everywhere) only slower. :func:`cap_cells_for` picks it from the largest radius to serve.

Building (compiled): the blocked cells per block as 512-bit masks for the blocks that are
neither all blocked nor all clear (read from a ``.bt``/``.ot`` by a walk of the tree's bytes
that paints whole blocks from coarse leaves, or taken from a dense map), then a page for every
block with a non-clear block within the cap: an exact separable Euclidean distance transform,
computed per x-slab of blocks (along z per cell column from the masks' bytes, then along y,
into a ring of slabs; then along x per paged block), the lower envelopes by brute force over
the ``2 cap + 1`` cells within the cap, which at caps of 5-15 cells beats the linear-time
parabola envelope's bookkeeping. Runs of slabs go to the threads. ``docs/DESIGN.md`` has the
figures.

The collision checker and every kernel read a sparse map through the accessors of
:mod:`octopilot._geom` (:class:`~octopilot._geom.SparseGeom`).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numba as nb
import numpy as np
from numba.cpython.unsafe.numbers import leading_zeros, trailing_zeros

from ._geom import BLOCK, FAR, SOLID
from ._jit import helper
from ._octree_io import KEY_CENTER, TREE_DEPTH, TreeData, read_tree
from ._octree_read import SPLIT_DEPTH
from ._threads import physical_memory
from ._validate import as_bounds, as_point, as_points, as_positive
from .errors import InputError
from .geo import GeoReference
from .occupancy import BOUNDS_SLACK, OccupancyMap, _check_unknown

__all__ = ["SparseMap", "open_map", "cap_cells_for", "MAX_CAP_CELLS"]

#: a page byte holds squared distances up to cap**2 + 1 <= 255
MAX_CAP_CELLS = 15
#: block states while building: no blocked cell, every cell blocked, a mask says
EMPTY, FULL, MIXED = 0, 1, 2
SQRT3 = math.sqrt(3.0)


def cap_cells_for(radius: float, resolution: float) -> int:
    """The page cap (cells) that serves a vehicle of ``radius`` at full speed: the field must
    reach ``r + tol + res*sqrt(3)`` (the thetastar cell levels' test) plus a cell."""
    need = (radius + 0.25 * resolution + SQRT3 * resolution) / resolution
    return int(math.ceil(need)) + 1


def _block_grid(okey: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The key of the first cell and the cells per axis of the block-aligned grid that covers
    the grid starting at key ``okey`` with ``shape`` cells."""
    lo = okey - okey % BLOCK
    hi = okey + shape
    hi = hi + (-hi) % BLOCK
    if np.any(hi > (1 << TREE_DEPTH)):
        raise InputError("bounds exceed the OctoMap key range")
    return lo.astype(np.int64), (hi - lo).astype(np.int64)


# -- blocks from a dense grid (the slow twin of the tree walk's painting) ---------------------

@helper
def _mask_of(state, slot, masks, used, blk):
    """``(mask slot, masks, used)``: block ``blk``'s mask, made (filled as the block's uniform
    state, the masks grown when full) if it has none yet."""
    s = slot[blk]
    if s >= 0:
        return s, masks, used
    if used == masks.shape[0]:
        grown = np.zeros((2 * used, 8), np.uint64)
        grown[:used] = masks
        masks = grown
    s = used
    fill = ~np.uint64(0) if state[blk] == FULL else np.uint64(0)
    for a in range(8):
        masks[s, a] = fill
    slot[blk] = s
    state[blk] = MIXED
    return s, masks, used + 1


@nb.njit(cache=True, nogil=True)
def _blocks_from_grid_nb(blocked, off, nblk, pad_blocked):  # pragma: no cover - compiled
    """Block states and masks of the dense ``blocked`` grid placed at cell ``off`` of the
    block grid (``nblk`` blocks per axis); cells it does not cover are ``pad_blocked``."""
    nbx, nby, nbz = nblk[0], nblk[1], nblk[2]
    nx, ny, nz = blocked.shape
    nb_all = nbx * nby * nbz
    state = np.empty(nb_all, np.int8)
    slot = np.full(nb_all, -1, np.int32)
    masks = np.zeros((16, 8), np.uint64)
    used = 0
    for bi in range(nbx):
        for bj in range(nby):
            for bk in range(nbz):
                m = np.zeros(8, np.uint64)
                ones = 0
                for a in range(BLOCK):
                    for b in range(BLOCK):
                        for c in range(BLOCK):
                            i = bi * BLOCK + a - off[0]
                            j = bj * BLOCK + b - off[1]
                            k = bk * BLOCK + c - off[2]
                            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                                v = blocked[i, j, k]
                            else:
                                v = pad_blocked
                            if v:
                                m[a] |= np.uint64(1) << np.uint64(b * 8 + c)
                                ones += 1
                n = (bi * nby + bj) * nbz + bk
                if ones == 0:
                    state[n] = EMPTY
                elif ones == BLOCK ** 3:
                    state[n] = FULL
                else:
                    state[n] = EMPTY
                    sl, masks, used = _mask_of(state, slot, masks, used, n)
                    masks[sl] = m
    return state, slot, masks[:used].copy()


# -- blocks from a tree's bytes ---------------------------------------------------------------

@helper
def _row_of(state, slot, masks, rows, blk, row, row_end):
    """``(mask row, next row)``: block ``blk``'s row of ``masks``, taken from ``row`` (filled
    as the block's uniform state) if it has none yet; ``(-1, row)`` past ``row_end``."""
    s = slot[blk]
    if s >= 0:
        return s, row
    if row >= row_end:
        return -1, row
    fill = ~np.uint64(0) if state[blk] == FULL else np.uint64(0)
    for a in range(8):
        masks[row, a] = fill
    slot[blk] = row
    rows[row] = blk
    state[blk] = MIXED
    return row, row + 1


@nb.njit(cache=True, nogil=True)
def _paint_walk_nb(kind, codes, values, okey, nblk, init_blocked, state, slot, masks, rows,
                   row0, row_end, rec0, depth0, key0, skip, split
                   ):  # pragma: no cover - compiled
    """Walk an OctoMap tree's records (as :func:`~octopilot._octree_read.walk_nb`) and paint
    its leaves into blocks: a leaf of a block or more sets whole blocks, a smaller one bits
    of its block's mask. Blocks start ``init_blocked`` (the unknown policy); only leaves that
    change that are painted (free leaves on an unknown-is-occupied map, else occupied ones);
    records whose children are cells are painted at once (most records of a fine map are
    these). What is walked: the subtree of the node at depth ``depth0`` >= 1 whose record is
    ``rec0`` and key ``key0`` (absolute), its blocks' masks taken from rows ``row0 ..
    row_end - 1``; or, ``depth0`` 0, the whole tree but the subtrees ``skip`` lists
    (:func:`~octopilot._octree_read.walk_nb`'s rows, at depth ``split``, met in its order).
    Returns ``(record after, next row)``; -1 records where the tree does not match its list
    or is cut short."""
    nby, nbz = nblk[1], nblk[2]
    gx, gy, gz = nblk[0] * BLOCK, nby * BLOCK, nbz * BLOCK
    n = codes.shape[0]
    keys = np.zeros((TREE_DEPTH + 1, 3), np.int64)
    bits = np.zeros(TREE_DEPTH + 1, np.uint32)
    nxt = np.zeros(TREE_DEPTH + 1, np.int64)
    row = row0
    if rec0 >= n:
        return -1, row
    sp = depth0
    for a in range(3):
        keys[sp, a] = key0[a]
    bits[sp] = codes[rec0]
    pos = rec0 + 1
    k = 0
    top = depth0 == 0
    while sp >= depth0:
        i = nxt[sp]
        if i == 8:
            sp -= 1
            continue
        nxt[sp] = i + 1
        if kind == 0:
            code = (bits[sp] >> (2 * i)) & 3
        else:
            code = 3 if (bits[sp] >> i) & 1 else 0
        if code == 0:
            continue
        half = np.int64(1) << (TREE_DEPTH - 1 - sp)
        cx = keys[sp, 0] + (i & 1) * half - okey[0]
        cy = keys[sp, 1] + ((i >> 1) & 1) * half - okey[1]
        cz = keys[sp, 2] + ((i >> 2) & 1) * half - okey[2]
        if kind == 0:
            if code == 3:
                if pos >= n or sp + 1 >= TREE_DEPTH:
                    return -1, row
                if top and sp + 1 == split:  # a listed subtree: painted on its own
                    if k >= skip.shape[0] or skip[k, 0] != pos:
                        return -1, row
                    pos = skip[k, 1]
                    k += 1
                    continue
                if sp + 2 == TREE_DEPTH:
                    rec = codes[pos]
                    pos += 1
                    if (rec >> 1) & rec & 0x5555:
                        return -1, row
                    want = 1 if init_blocked else 2
                    m8 = 0
                    for c in range(8):
                        if ((rec >> (2 * c)) & 3) == want:
                            m8 |= 1 << c
                    if m8 == 0 or cx < 0 or cy < 0 or cz < 0 or cx >= gx or cy >= gy \
                            or cz >= gz:
                        continue
                    blk = ((cx // BLOCK) * nby + cy // BLOCK) * nbz + cz // BLOCK
                    s, row = _row_of(state, slot, masks, rows, blk, row, row_end)
                    if s < 0:
                        return -1, row
                    x0, y0, z0 = cx % BLOCK, cy % BLOCK, cz % BLOCK
                    for c in range(8):
                        if (m8 >> c) & 1:
                            bit = np.uint64(1) << np.uint64((y0 + ((c >> 1) & 1)) * 8 + z0
                                                            + ((c >> 2) & 1))
                            if init_blocked:
                                masks[s, x0 + (c & 1)] &= ~bit
                            else:
                                masks[s, x0 + (c & 1)] |= bit
                    continue
                sp += 1
                keys[sp, 0] = cx + okey[0]
                keys[sp, 1] = cy + okey[1]
                keys[sp, 2] = cz + okey[2]
                bits[sp] = codes[pos]
                nxt[sp] = 0
                pos += 1
                continue
            occ = code == 2
        else:
            if pos >= n:
                return -1, row
            mask = codes[pos]
            val = values[pos]
            pos += 1
            if mask != 0 and sp + 1 < TREE_DEPTH:
                if top and sp + 1 == split:
                    if k >= skip.shape[0] or skip[k, 0] != pos - 1:
                        return -1, row
                    pos = skip[k, 1]
                    k += 1
                    continue
                sp += 1
                keys[sp, 0] = cx + okey[0]
                keys[sp, 1] = cy + okey[1]
                keys[sp, 2] = cz + okey[2]
                bits[sp] = mask
                nxt[sp] = 0
                continue
            occ = val >= 0.0
        if occ == init_blocked:
            continue
        x0, y0, z0 = max(cx, 0), max(cy, 0), max(cz, 0)
        x1, y1, z1 = min(cx + half, gx), min(cy + half, gy), min(cz + half, gz)
        if x0 >= x1 or y0 >= y1 or z0 >= z1:
            continue
        if half >= BLOCK:
            v = FULL if occ else EMPTY
            for a in range(x0 // BLOCK, x1 // BLOCK):
                for b in range(y0 // BLOCK, y1 // BLOCK):
                    for c in range(z0 // BLOCK, z1 // BLOCK):
                        state[(a * nby + b) * nbz + c] = v
            continue
        blk = ((x0 // BLOCK) * nby + y0 // BLOCK) * nbz + z0 // BLOCK
        s, row = _row_of(state, slot, masks, rows, blk, row, row_end)
        if s < 0:
            return -1, row
        for a in range(x0 % BLOCK, x0 % BLOCK + (x1 - x0)):
            for b in range(y0 % BLOCK, y0 % BLOCK + (y1 - y0)):
                for c in range(z0 % BLOCK, z0 % BLOCK + (z1 - z0)):
                    bit = np.uint64(1) << np.uint64(b * 8 + c)
                    if occ:
                        masks[s, a] |= bit
                    else:
                        masks[s, a] &= ~bit
    if top and k != skip.shape[0]:
        return -1, row
    return pos, row


@nb.njit(cache=True, nogil=True, parallel=True)
def _paint_parallel_nb(kind, codes, values, okey, nblk, init_blocked, subs, split
                       ):  # pragma: no cover - compiled
    """A tree's leaves painted into blocks (:func:`_paint_walk_nb`), the work shared out:
    the subtrees ``subs`` lists (:func:`~octopilot._octree_read.walk_nb`'s, at depth
    ``split`` <= 12: each covers whole blocks, so no two write the same block) are painted
    in parallel, each into its own rows of the masks (as many as its nodes at a block's
    depth: a mask at most each), then the rest of the tree (leaves above ``split``: whole
    blocks). Masks that came out uniform make their block uniform; the others are packed
    into rows in walk order. Returns ``(records used, state, slot, masks)``: per block its
    state and mask row (-1 none), the masks (n, 8) uint64 (bit ``y * 8 + z`` of word ``x``);
    -1 records where the tree does not match its list. The slow twin is the dense map's
    :func:`_blocks_from_grid_nb` on the same file (the tests compare them)."""
    nb_all = nblk[0] * nblk[1] * nblk[2]
    state = np.full(nb_all, FULL if init_blocked else EMPTY, np.int8)
    slot = np.full(nb_all, -1, np.int32)
    m = subs.shape[0]
    base = np.zeros(m + 1, np.int64)
    for k in range(m):
        base[k + 1] = base[k] + subs[k, 5]
    total = base[m]
    masks = np.empty((total, 8), np.uint64)
    rows = np.full(total, -1, np.int64)
    ok = np.zeros(m, np.bool_)
    for k in nb.prange(m):
        e, _ = _paint_walk_nb(kind, codes, values, okey, nblk, init_blocked, state, slot,
                              masks, rows, base[k], base[k + 1], subs[k, 0], split,
                              subs[k, 2:5], subs[:0], split)
        ok[k] = e == subs[k, 1]
    n = codes.shape[0]
    root_leaf = kind == 1 and n > 0 and codes[0] == 0
    used = -1
    if root_leaf:
        used = 1
        state[:] = FULL if values[0] >= 0.0 else EMPTY
    elif n > 0:
        used, _ = _paint_walk_nb(kind, codes, values, okey, nblk, init_blocked, state, slot,
                                 masks, rows, total, total, 0, 0, np.zeros(3, np.int64),
                                 subs, split)
    for k in range(m):
        if not ok[k]:
            used = -1
    keep = np.zeros(total, np.bool_)
    for r in nb.prange(total):
        blk = rows[r]
        if blk < 0:
            continue
        anyb = np.uint64(0)
        allb = ~np.uint64(0)
        for a in range(8):
            anyb |= masks[r, a]
            allb &= masks[r, a]
        if anyb == 0:
            state[blk] = EMPTY
        elif allb == ~np.uint64(0):
            state[blk] = FULL
        else:
            keep[r] = True
    kept = 0
    for r in range(total):
        if keep[r]:
            kept += 1
    out = np.empty((kept, 8), np.uint64)
    j = 0
    for r in range(total):
        if keep[r]:
            for a in range(8):
                out[j, a] = masks[r, a]
            slot[rows[r]] = j
            j += 1
        elif rows[r] >= 0:
            slot[rows[r]] = -1
    return used, state, slot, out


# -- pages ------------------------------------------------------------------------------------

@nb.njit(cache=True, nogil=True, parallel=True)
def _need_pages_nb(state, nblk, rb, pad_blocked):  # pragma: no cover - compiled
    """Per block: 1 when it needs a page (not all blocked, and a block with a blocked cell,
    or the outside when it counts as blocked, lies within ``rb`` blocks)."""
    nbx, nby, nbz = nblk[0], nblk[1], nblk[2]
    need = np.zeros(nbx * nby * nbz, np.int8)
    for bi in nb.prange(nbx):
        for bj in range(nby):
            for bk in range(nbz):
                n = (bi * nby + bj) * nbz + bk
                if state[n] == FULL:
                    continue
                hit = False
                for a in range(bi - rb, bi + rb + 1):
                    for b in range(bj - rb, bj + rb + 1):
                        for c in range(bk - rb, bk + rb + 1):
                            if a < 0 or b < 0 or c < 0 or a >= nbx or b >= nby or c >= nbz:
                                if pad_blocked:
                                    hit = True
                            elif state[(a * nby + b) * nbz + c] != EMPTY:
                                hit = True
                need[n] = 1 if hit else 0
    return need


@nb.njit(cache=True, nogil=True)
def _slab_passes(bi, state, slot, masks, need, nblk, rb, cap, pad_blocked, g, gany, h,
                 hany):  # pragma: no cover - compiled
    """The first two passes of the transform for the blocks of x-slab ``bi`` that the last
    pass will read: ``g`` (nby, nbz, 512) uint8, per cell (y-major) the squared distance
    along z to the nearest blocked cell; ``h`` (nby, nbz, 512) uint8, per cell (x-major) the
    lower envelope of ``g`` along y
    (both capped at ``cap**2 + 1``, which keeps every final value up to ``cap**2`` exact);
    ``gany``/``hany`` (nby, nbz) flag the blocks whose values are not all capped."""
    nbx, nby, nbz = nblk[0], nblk[1], nblk[2]
    far = cap * cap + 1
    p2 = np.zeros((nby, nbz), np.bool_)  # read by the last pass of a paged block
    for bj in range(nby):
        for bk in range(nbz):
            hany[bj, bk] = False
            for a in range(max(0, bi - rb), min(nbx, bi + rb + 1)):
                if need[(a * nby + bj) * nbz + bk]:
                    p2[bj, bk] = True
                    break
    # along z, for blocks within rb (in y) of one the second pass computes
    kinds = np.empty(2 * rb + 1, np.int8)
    slots = np.zeros(2 * rb + 1, np.int32)
    words = np.empty(2 * rb + 1, np.uint64)
    for bj in range(nby):
        for bk in range(nbz):
            gany[bj, bk] = False
            used = False
            for b in range(max(0, bj - rb), min(nby, bj + rb + 1)):
                if p2[b, bk]:
                    used = True
                    break
            if not used:
                continue
            # the column of blocks bk - rb .. bk + rb: a byte of each holds a cell column
            for c in range(2 * rb + 1):
                z = bk + c - rb
                if z < 0 or z >= nbz:
                    kinds[c] = FULL if pad_blocked else EMPTY
                else:
                    blk = (bi * nby + bj) * nbz + z
                    kinds[c] = state[blk]
                    slots[c] = slot[blk]
            for u in range(BLOCK):
                for c in range(2 * rb + 1):
                    words[c] = masks[slots[c], u] if kinds[c] == MIXED else (
                        ~np.uint64(0) if kinds[c] == FULL else np.uint64(0))
                for w in range(BLOCK):
                    col = np.uint64(0)  # bit z: cell (u, w, z) of the column is blocked
                    for c in range(2 * rb + 1):
                        col |= ((words[c] >> np.uint64(w * 8)) & np.uint64(0xFF)) \
                            << np.uint64(c * BLOCK)
                    base = w * 64 + u * 8  # y-major: the pass along y reads 64 in a row
                    if col == 0:
                        for t in range(BLOCK):
                            g[bj, bk, base + t] = far
                        continue
                    gany[bj, bk] = True
                    for t in range(BLOCK):
                        z = rb * BLOCK + t
                        up = col >> np.uint64(z)  # bit 0: cell z itself
                        dn = col << np.uint64(63 - z)  # bit 63: cell z itself
                        d = cap + 1
                        if up != 0:
                            d = min(d, trailing_zeros(up))
                        if dn != 0:
                            d = min(d, leading_zeros(dn))
                        g[bj, bk, base + t] = d * d if d <= cap else far
    # along y
    best = np.empty(BLOCK * BLOCK, np.int16)
    ny = nby * BLOCK
    for bj in range(nby):
        for bk in range(nbz):
            if not p2[bj, bk]:
                continue
            anyv = False
            for a in range(BLOCK):
                y = bj * BLOCK + a
                for ut in range(BLOCK * BLOCK):
                    best[ut] = far
                for q in range(y - cap, y + cap + 1):
                    dq = np.int16((q - y) * (q - y))
                    if q < 0 or q >= ny:
                        if pad_blocked:  # the outside is blocked: g = 0 there
                            for ut in range(BLOCK * BLOCK):
                                best[ut] = min(best[ut], dq)
                        continue
                    qb = q >> 3
                    if not gany[qb, bk]:
                        continue
                    base = (q & 7) * 64
                    for ut in range(BLOCK * BLOCK):
                        v = np.int16(np.int16(g[qb, bk, base + ut]) + dq)
                        best[ut] = min(best[ut], v)
                for u in range(BLOCK):
                    for t in range(BLOCK):
                        v = best[u * BLOCK + t]
                        h[bj, bk, u * 64 + a * 8 + t] = v  # x-major, for the pass along x
                        if v < far:
                            anyv = True
            hany[bj, bk] = anyv


@nb.njit(cache=True, nogil=True)
def _pages_of_slabs(b0, b1, state, slot, masks, need, table, pages, pmax, nblk, cap,
                    pad_blocked):  # pragma: no cover - compiled
    """The pages of the paged blocks of x-slabs ``b0 .. b1 - 1``: the first two passes per
    slab (:func:`_slab_passes`) into a ring of ``2 rb + 1`` slabs, then along x."""
    nbx, nby, nbz = nblk[0], nblk[1], nblk[2]
    rb = (cap + BLOCK - 1) // BLOCK
    ring = 2 * rb + 1
    far = cap * cap + 1
    g = np.empty((nby, nbz, BLOCK ** 3), np.uint8)
    gany = np.zeros((nby, nbz), np.bool_)
    h = np.empty((ring, nby, nbz, BLOCK ** 3), np.uint8)
    hany = np.zeros((ring, nby, nbz), np.bool_)
    for s in range(max(0, b0 - rb), min(nbx, b0 + rb)):
        _slab_passes(s, state, slot, masks, need, nblk, rb, cap, pad_blocked, g, gany,
                     h[s % ring], hany[s % ring])
    best = np.empty(BLOCK * BLOCK, np.int16)
    nx = nbx * BLOCK
    for bi in range(b0, b1):
        if bi + rb < nbx:
            _slab_passes(bi + rb, state, slot, masks, need, nblk, rb, cap, pad_blocked, g,
                         gany, h[(bi + rb) % ring], hany[(bi + rb) % ring])
        for bj in range(nby):
            for bk in range(nbz):
                p = table[(bi * nby + bj) * nbz + bk]
                if p < 0:
                    continue
                top = np.int16(0)
                for u in range(BLOCK):
                    x = bi * BLOCK + u
                    for at in range(BLOCK * BLOCK):
                        best[at] = far
                    for q in range(x - cap, x + cap + 1):
                        dq = np.int16((q - x) * (q - x))
                        if q < 0 or q >= nx:
                            if pad_blocked:
                                for at in range(BLOCK * BLOCK):
                                    best[at] = min(best[at], dq)
                            continue
                        r = (q >> 3) % ring
                        if not hany[r, bj, bk]:
                            continue
                        base = (q & 7) * 64
                        for at in range(BLOCK * BLOCK):
                            v = np.int16(np.int16(h[r, bj, bk, base + at]) + dq)
                            best[at] = min(best[at], v)
                    for at in range(BLOCK * BLOCK):
                        pages[p, u * 64 + at] = best[at]
                    for at in range(BLOCK * BLOCK):
                        top = max(top, best[at])
                pmax[p] = top


@nb.njit(cache=True, nogil=True)
def _table_nb(state, need):  # pragma: no cover - compiled
    """The block table (pages numbered in block order) and the number of pages."""
    table = np.empty(state.shape[0], np.int32)
    count = 0
    for n in range(state.shape[0]):
        if need[n]:
            table[n] = count
            count += 1
        else:
            table[n] = SOLID if state[n] == FULL else FAR
    return table, count


@nb.njit(cache=True, nogil=True, parallel=True)
def _fill_pages_nb(state, slot, masks, need, table, pages, pmax, nblk, cap, pad_blocked,
                   runs):  # pragma: no cover - compiled
    """Every page, the x-slabs cut into ``runs`` runs computed in parallel (each recomputes
    the 2 rb slabs before it)."""
    nbx = nblk[0]
    runs = max(1, min(nbx, runs))
    for r in nb.prange(runs):
        _pages_of_slabs(r * nbx // runs, (r + 1) * nbx // runs, state, slot, masks, need,
                        table, pages, pmax, nblk, cap, pad_blocked)


def _pages(state, slot, masks, nblk, cap: int, pad_blocked: bool,
           timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The block table, the pages of painted blocks and each page's largest value; refuses
    pages that would not fit in memory before allocating them."""
    t = time.perf_counter()
    rb = (cap + BLOCK - 1) // BLOCK
    need = _need_pages_nb(state, nblk, rb, pad_blocked)
    table, count = _table_nb(state, need)
    need_bytes = float(count) * BLOCK ** 3
    mem = physical_memory()
    if need_bytes > 0.6 * mem:
        raise InputError(
            f"the sparse map would need {need_bytes / 1e9:.3g} GB of pages ({count:,} blocks "
            f"near obstacles; this machine has {mem / 1e9:.3g} GB): give smaller --bounds, a "
            "coarser map or a smaller radius")
    pages = np.empty((count, BLOCK ** 3), np.uint8)
    pmax = np.empty(count, np.uint8)
    _fill_pages_nb(state, slot, masks, need, table, pages, pmax, nblk, cap, pad_blocked,
                   4 * nb.get_num_threads())
    timings["pages"] = time.perf_counter() - t
    return table, pages, pmax


# -- the map ----------------------------------------------------------------------------------

@nb.njit(cache=True, nogil=True)
def _clear_cells_nb(table, pages, need):  # pragma: no cover - compiled
    """Cells of the pages ``table`` refers to whose squared distance is at least ``need``."""
    n = 0
    for b in range(table.size):
        t = table[b]
        if t >= 0:
            for c in range(pages.shape[1]):
                if pages[t, c] >= need:
                    n += 1
    return n


class SparseMap:
    """An occupancy map of blocks and pages (see the module docstring), read by
    :class:`~octopilot.collision.CollisionChecker` like an
    :class:`~octopilot.occupancy.OccupancyMap`.

    Build one with :meth:`from_octomap` (a ``.bt``/``.ot`` read from its bytes, never as a
    dense grid) or :meth:`from_occupancy`. ``cap`` is the page cap in cells
    (:func:`cap_cells_for` of the largest radius it will serve, by default 1.0 m).

    Attributes
    ----------
    resolution, origin_key, origin, shape, bounds, unknown, georef : as an OccupancyMap's;
        the grid is snapped outward to whole blocks (``shape`` a multiple of 8).
    nblk : blocks per axis.
    table : (nbx * nby * nbz,) int32; pages : (n, 512) uint8; page_max : (n,) uint8, each
        page's largest value; cap : int, cells.
    """

    def __init__(self, *, resolution: float, origin_key: np.ndarray, nblk: np.ndarray,
                 table: np.ndarray, pages: np.ndarray, page_max: np.ndarray, cap: int,
                 bounds: np.ndarray, unknown: str, georef: GeoReference | None = None) -> None:
        self.resolution = float(resolution)
        self.origin_key = np.asarray(origin_key, np.int64).reshape(3)
        self.origin = (self.origin_key - KEY_CENTER) * self.resolution
        self.nblk: tuple[int, int, int] = tuple(int(b) for b in nblk)  # type: ignore
        self.shape: tuple[int, int, int] = tuple(b * BLOCK for b in self.nblk)  # type: ignore
        self.table = table
        self.pages = pages
        self.page_max = page_max
        self.cap = int(cap)
        self.bounds = np.asarray(bounds, np.float64)
        self.bounds.setflags(write=False)
        self.unknown = _check_unknown(unknown)
        self.georef = georef
        #: seconds per build phase (``read``, ``blocks``, ``pages``), where it was built
        self.timings: dict[str, float] = {}
        self._passable: dict[int, np.ndarray] = {}

    # -- construction ---------------------------------------------------------------------
    @staticmethod
    def _cap(cap: int | None, radius: float | None, res: float) -> int:
        if cap is None:
            cap = cap_cells_for(1.0 if radius is None else as_positive(radius, "radius"), res)
        cap = int(cap)
        if not 1 <= cap <= MAX_CAP_CELLS:
            most = (MAX_CAP_CELLS - 1 - 0.25 - SQRT3) * res
            raise InputError(
                f"a sparse map's page cap must be 1..{MAX_CAP_CELLS} cells, got {cap} (a "
                f"{res:g} m map serves radii up to {most:.2f} m; use a coarser map)")
        return cap

    @classmethod
    def from_occupancy(cls, occupancy: OccupancyMap, *, cap: int | None = None,
                       radius: float | None = None) -> SparseMap:
        """The same cells as a dense map (its bounds, policy and georeference)."""
        res = occupancy.resolution
        c = cls._cap(cap, radius, res)
        t = time.perf_counter()
        okey, shape = _block_grid(occupancy.origin_key, np.asarray(occupancy.shape))
        nblk = shape // BLOCK
        state, slot, masks = _blocks_from_grid_nb(
            np.ascontiguousarray(occupancy.blocked), occupancy.origin_key - okey, nblk,
            occupancy.outside_blocked)
        timings = {"blocks": time.perf_counter() - t}
        table, pages, pmax = _pages(state, slot, masks, nblk, c, occupancy.outside_blocked,
                                   timings)
        m = cls(resolution=res, origin_key=okey, nblk=nblk, table=table, pages=pages,
                page_max=pmax, cap=c,
                bounds=occupancy.bounds, unknown=occupancy.unknown, georef=occupancy.georef)
        m.timings = timings
        return m

    @classmethod
    def from_octomap(cls, path: str | os.PathLike[str], *, bounds: object = None,
                     unknown: str = "free", cap: int | None = None,
                     radius: float | None = None) -> SparseMap:
        """Read a ``.bt``/``.ot`` file: its bytes are checked and walked by compiled code,
        once for the leaves' bounding box and once into blocks (no dense grid at any point;
        the tree's records are let go before the pages are made). ``bounds`` default to the
        leaves' bounding box. :attr:`timings` says where the time went."""
        t = time.perf_counter()
        tree = read_tree(Path(path))
        timings = {"read": time.perf_counter() - t}
        built = cls._blocks_of(tree, bounds, unknown, cap, radius, timings)
        del tree
        return cls._from_blocks(*built, timings)

    @classmethod
    def _blocks_of(cls, tree: TreeData, bounds: object, unknown: str, cap: int | None,
                   radius: float | None, timings: dict[str, float]) -> tuple:
        from .errors import MapFormatError
        from .occupancy import _keys_for_bounds

        _check_unknown(unknown)
        t = time.perf_counter()
        res = float(tree.resolution)
        c = cls._cap(cap, radius, res)
        b = tree.metric_bounds if bounds is None else as_bounds(bounds)
        okey0, shape0 = _keys_for_bounds(b, res, max_cells=math.inf)
        okey, shape = _block_grid(okey0, shape0)
        nblk = shape // BLOCK
        _check_memory(float(np.prod(nblk.astype(np.float64))), res, b)
        init = unknown == "occupied"
        # the subtrees the file's check listed, shared out to the threads
        used, state, slot, masks = _paint_parallel_nb(
            tree.kind, tree.codes, tree.values, okey, nblk, init, tree.subtrees, SPLIT_DEPTH)
        if used < 0:
            raise MapFormatError(f"{tree.path}: corrupt tree data (it ends inside the tree)")
        timings["blocks"] = time.perf_counter() - t
        georef = GeoReference.from_comment_lines(list(tree.comments))
        return res, okey, nblk, state, slot, masks, c, b, unknown, georef

    @classmethod
    def _from_blocks(cls, res, okey, nblk, state, slot, masks, c, b, unknown, georef,
                     timings) -> SparseMap:
        table, pages, pmax = _pages(state, slot, masks, nblk, c, unknown == "occupied",
                                   timings)
        m = cls(resolution=res, origin_key=okey, nblk=nblk, table=table, pages=pages,
                page_max=pmax, cap=c,
                bounds=b, unknown=unknown, georef=georef)
        m.timings = timings
        return m

    # -- queries --------------------------------------------------------------------------
    @property
    def outside_blocked(self) -> bool:
        """Whether space outside the grid counts as blocked (only when unknown is occupied)."""
        return self.unknown == "occupied"

    def contains(self, point: object) -> bool:
        """Whether ``point`` (3,) lies inside :attr:`bounds` (faces included)."""
        p = as_point(point)
        return bool(np.all(p >= self.bounds[0] - BOUNDS_SLACK)
                    and np.all(p <= self.bounds[1] + BOUNDS_SLACK))

    def index_of(self, points: object) -> np.ndarray:
        """Cell indices ``(n, 3) int64`` of ``points`` (may be outside the grid)."""
        return np.floor((as_points(points) - self.origin) / self.resolution).astype(np.int64)

    def cell_centers(self, idx: object) -> np.ndarray:
        """Centres ``(n, 3)`` of cells with indices ``idx`` ``(n, 3)``."""
        i = np.asarray(idx, dtype=np.float64).reshape(-1, 3)
        return self.origin + (i + 0.5) * self.resolution

    def counts(self) -> dict[str, int]:
        """Blocks of this map's table by kind: ``solid``, ``far`` and ``paged`` (a window
        counts its own blocks, not every page it shares)."""
        return {"solid": int(np.count_nonzero(self.table == SOLID)),
                "far": int(np.count_nonzero(self.table == FAR)),
                "paged": int(np.count_nonzero(self.table >= 0))}

    def clear_fraction(self, radius: float) -> float:
        """The fraction of the grid's cells whose centre is at least ``radius`` from every
        blocked cell's centre (a radius beyond the cap counts every cell beyond the cap)."""
        need = min(math.ceil((radius / self.resolution) ** 2 - 1e-9), self.cap * self.cap + 1)
        far = int(np.count_nonzero(self.table == FAR)) * BLOCK ** 3
        # compiled, over this table's pages only: a window shares every page of its map, and
        # numpy's ``pages >= need`` on the 1 km world is a 3.2 GB temporary
        paged = int(_clear_cells_nb(self.table, self.pages, need))
        return (far + paged) / float(self.table.size * BLOCK ** 3)

    @property
    def nbytes(self) -> int:
        """Memory held: the block table and the pages."""
        return int(self.table.nbytes + self.pages.nbytes)

    @property
    def cells(self) -> int:
        """Cells of the grid (present or not)."""
        return int(np.prod(np.asarray(self.shape, dtype=np.int64)))

    def window(self, lo: object, hi: object, inset: int = 0) -> SparseMap:
        """The blocks ``lo <= b < hi`` (block indices per axis, clipped to the grid) as a map
        of their own, sharing this map's pages (a copy of their part of the table only), with
        the bounds cut to the window and ``inset`` cells more where the window's face is
        inside this map. A search whose state is sized to the grid runs in a window of a map
        too large for it.

        Beyond its grid a window knows nothing: with unknown space free, a check near its
        face would miss what lies just outside (an astar path at 1 km once touched a crown
        one cell past the face). Points and segments are checked only inside the bounds, and
        the checks read cells up to the checker's table reach (``geom.reach``) away from
        them: an ``inset`` of that many cells keeps every read inside the window."""
        lo = np.clip(np.asarray(lo, np.int64), 0, self.nblk)
        hi = np.clip(np.asarray(hi, np.int64), lo + 1, self.nblk)
        t = self.table.reshape(self.nblk)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        okey = self.origin_key + lo * BLOCK
        wlo = (okey - KEY_CENTER) * self.resolution
        whi = wlo + (hi - lo) * BLOCK * self.resolution
        cut = inset * self.resolution
        wlo = np.where(lo > 0, wlo + cut, wlo)
        whi = np.where(hi < np.asarray(self.nblk), whi - cut, whi)
        b = np.stack([np.maximum(self.bounds[0], wlo), np.minimum(self.bounds[1], whi)])
        b[1] = np.maximum(b[1], b[0])
        m = SparseMap(resolution=self.resolution, origin_key=okey, nblk=hi - lo,
                      table=np.ascontiguousarray(t).reshape(-1), pages=self.pages,
                      page_max=self.page_max, cap=self.cap, bounds=b, unknown=self.unknown,
                      georef=self.georef)
        return m

    def passable_blocks(self, radius: float) -> np.ndarray:
        """``nblk`` uint8: 1 where a block holds a cell whose centre is at least ``radius``
        from every blocked cell's centre (every far block; no solid one). A free path of a
        ball of that radius passes only through such cells (see
        :meth:`~octopilot.collision.CollisionChecker.connectable`), so a path over these
        blocks, 26-connected, exists wherever a free path does."""
        need = min(math.ceil((radius / self.resolution) ** 2 - 1e-9), self.cap * self.cap + 1)
        if need not in self._passable:  # kept: 0.2 s a call on the 1 km world's 16 M blocks
            t = self.table
            out = (t == FAR).astype(np.uint8)
            paged = t >= 0
            out[paged] = self.page_max[t[paged]] >= need
            out.setflags(write=False)
            self._passable[need] = out.reshape(self.nblk)
        return self._passable[need].copy()

    def squared_distances(self) -> np.ndarray:
        """The whole grid's page values (``shape`` uint8): for tests and small maps only."""
        nbx, nby, nbz = self.nblk
        far = self.cap * self.cap + 1
        t = self.table.reshape(self.nblk)
        out = np.empty(self.shape, np.uint8)
        view = out.reshape(nbx, BLOCK, nby, BLOCK, nbz, BLOCK).transpose(0, 2, 4, 1, 3, 5)
        pages = self.pages.reshape(-1, BLOCK, BLOCK, BLOCK)
        view[t == SOLID] = 0
        view[t == FAR] = far
        paged = t >= 0
        view[paged] = pages[t[paged]]
        return out

    def __repr__(self) -> str:
        b, c = self.bounds, self.counts()
        return (f"SparseMap(resolution={self.resolution:g}, shape={self.shape}, bounds=x "
                f"{b[0, 0]:g}..{b[1, 0]:g} y {b[0, 1]:g}..{b[1, 1]:g} z {b[0, 2]:g}..{b[1, 2]:g}, "
                f"unknown={self.unknown!r}, cap={self.cap}, {c['paged']} pages)")


def _runs() -> int:
    """Runs of slabs for the page kernel: a few per thread, so that the threads finish
    together."""
    return 4 * nb.get_num_threads()


def open_map(path: str | os.PathLike[str], *, bounds: object = None, unknown: str = "free",
             radius: float = 1.0) -> OccupancyMap | SparseMap:
    """Read a map as the layout that suits its size: a dense
    :class:`~octopilot.occupancy.OccupancyMap` (faster to query) up to its cell limit, a
    :class:`SparseMap` whose pages serve ``radius`` beyond it (a ``.npz`` is always dense)."""
    from .occupancy import MAX_GRID_CELLS, _keys_for_bounds

    p = Path(path)
    if p.suffix.lower() == ".npz":
        return OccupancyMap.load(p, bounds=bounds, unknown=unknown)
    _check_unknown(unknown)
    tree = read_tree(p)
    b = tree.metric_bounds if bounds is None else as_bounds(bounds)
    _, shape = _keys_for_bounds(b, tree.resolution, max_cells=math.inf)
    if float(np.prod(shape.astype(np.float64))) <= MAX_GRID_CELLS:
        return OccupancyMap.from_tree(tree, bounds=b, unknown=unknown)
    timings: dict[str, float] = {}
    built = SparseMap._blocks_of(tree, b, unknown, None, radius, timings)
    del tree
    return SparseMap._from_blocks(*built, timings)


def _check_memory(blocks: float, res: float, bounds: np.ndarray) -> None:
    """Refuse, before anything is allocated, a block table that would not fit (the pages
    are sized only once the blocks are known, and are checked then)."""
    need = blocks * 6.0  # int8 state, int32 slot (the table takes the slot's place later)
    mem = physical_memory()
    if mem and need > 0.5 * mem:
        ext = bounds[1] - bounds[0]
        raise InputError(
            f"a {ext[0]:g} x {ext[1]:g} x {ext[2]:g} m sparse map at {res:g} m needs "
            f"{need / 1e9:.3g} GB for its block table alone ({blocks:.3g} blocks; this "
            f"machine has {mem / 1e9:.3g} GB): give smaller --bounds or a coarser map")
