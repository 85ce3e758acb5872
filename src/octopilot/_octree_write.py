"""Writing a ``.bt`` straight from columns and points, without a dense grid (compiled).

:func:`~octopilot._octree_io.write_bt` prunes a dense grid of codes, one byte a cell: a square
kilometre at 0.2 m and 70 m of height is 8.75 G cells, more than this machine holds. Field data
has a simpler shape: per column the terrain is solid from the bottom of the grid up to a
height, and above it only the cells points fall in are occupied. So the tree is built here
top-down from that description, classifying each octree node in constant time:

- its footprint's lowest and highest column top come from min/max mip-maps of the tops (a node
  of level ``l``, ``2**l`` keys a side, is one texel of level ``l`` when the maps are aligned to
  the key grid);
- the points inside it are a contiguous run of the sorted Morton codes of their keys (a node's
  keys are one Morton range), narrowed from its parent's run by bisection.

A node is occupied when it lies wholly below the lowest top, or holds a point in every cell;
free when it lies wholly above the highest top and holds no point; unknown when it lies
outside the grid or over unknown columns only with no point; and an inner node otherwise.
The nodes are written depth-first in pre-order (an explicit stack), two bytes each, the
layout of ``OccupancyOcTreeBase::writeBinaryNode`` (see :mod:`octopilot._octree_read`). The
tree is pruned wherever these tests can tell a node is uniform, which is everywhere except
where the terrain crosses a node whose other cells points fill; OctoMap reads such an
unpruned node like any other.

Memory: the tops (4 bytes a column), their two mip-maps (level 0 copied into each: about
10.7 bytes a column) and the points' codes (8 bytes each); time: 17.8 s for the 787 M nodes
of ``benchmarks/bench_scale.py``'s square kilometre, 23 ns a node.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ._octree_io import _spread_bits
from .collision import _first_at_least

__all__ = ["column_tree_nb", "morton_keys", "mip_maps", "point_codes_nb", "radix_unique_nb"]

TREE_DEPTH = 16
_NONE, _FREE, _OCC, _INNER = 0, 1, 2, 3
#: neutral values of padding texels: no column there
_PAD_MIN = np.int32(2**31 - 1)
_PAD_MAX = np.int32(-2)


def morton_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique Morton codes (x at bit 0, y bit 1, z bit 2) of (n, 3) octree keys."""
    k = np.asarray(keys)
    m = (_spread_bits(k[:, 0]) | (_spread_bits(k[:, 1]) << np.uint64(1))
         | (_spread_bits(k[:, 2]) << np.uint64(2)))
    return m[:radix_unique_nb(m, np.empty_like(m))]


@nb.njit(cache=True)
def radix_unique_nb(a, buf):
    """Sort the 48-bit codes ``a`` in place (LSD radix, 12-bit digits, a digit every code shares
    skipped) and move the distinct ones to its front; returns how many. ``buf`` is scratch of
    the same length. Written here for memory more than time: numpy's ``unique`` sorts a copy
    and builds a mask and a result (four arrays of the codes' size; 238 M codes are 1.9 GB
    each), this holds two; 3.9 s for 60 M random codes against 4.9 s for numpy's stable sort
    of 64 M alone, on this machine (numpy 2's hash-based ``unique`` took 11 s for 6 M)."""
    n = a.shape[0]
    src = a
    dst = buf
    counts = np.empty(4096, dtype=np.int64)
    for shift in range(0, 48, 12):
        counts[:] = 0
        for q in range(n):
            counts[(src[q] >> np.uint64(shift)) & np.uint64(0xFFF)] += 1
        if n == 0 or counts.max() == n:  # every code has this digit: already in order by it
            continue
        total = 0
        for d in range(4096):
            c = counts[d]
            counts[d] = total
            total += c
        for q in range(n):
            d = (src[q] >> np.uint64(shift)) & np.uint64(0xFFF)
            dst[counts[d]] = src[q]
            counts[d] += 1
        src, dst = dst, src
    if src is not a:
        a[:] = src
    m = 0
    for q in range(n):
        if m == 0 or a[q] != a[m - 1]:
            a[m] = a[q]
            m += 1
    return m


@nb.njit(cache=True)
def point_codes_nb(pts, shift, res, blo, bhi, okey, tops, nz, out, at):
    """Morton codes of the keys of the cells the points fall in, for points inside the bounds
    ``[blo, bhi]`` (faces included) and above their column's terrain top (cells below it are
    filled already); ``pts - shift`` are local coordinates, grid cell 0 has key ``okey``.

    The codes go to ``out[at:]`` (room for every point needed). Returns ``(end, outside)``:
    the index after the last code written, and how many points lay outside the bounds.
    """
    n = pts.shape[0]
    m = at
    outside = 0
    nx, ny = tops.shape
    base0 = (okey[0] - 32768) * res
    base1 = (okey[1] - 32768) * res
    base2 = (okey[2] - 32768) * res
    for q in range(n):
        x = pts[q, 0] - shift[0]
        y = pts[q, 1] - shift[1]
        z = pts[q, 2] - shift[2]
        if not (blo[0] <= x <= bhi[0] and blo[1] <= y <= bhi[1] and blo[2] <= z <= bhi[2]):
            outside += 1
            continue
        i = min(max(int(np.floor((x - base0) / res)), 0), nx - 1)  # a top face: the last cell
        j = min(max(int(np.floor((y - base1) / res)), 0), ny - 1)
        k = min(max(int(np.floor((z - base2) / res)), 0), nz - 1)
        if k < tops[i, j]:
            continue
        out[m] = (_spread1(okey[0] + i) | (_spread1(okey[1] + j) << np.uint64(1))
                  | (_spread1(okey[2] + k) << np.uint64(2)))
        m += 1
    return m, outside


def mip_maps(tops: np.ndarray, okey_xy: np.ndarray) -> tuple:
    """Min and max mip-maps of the column tops, aligned to the key grid.

    Level ``l`` has one texel per ``2**l`` x ``2**l`` block of column keys that meets the grid:
    texel ``(a, b)`` is block ``(first_x[l] + a, first_y[l] + b)``, i.e. the columns of keys
    ``(first_x[l] + a) * 2**l`` onward. Padding texels (blocks partly beyond the grid) take
    neutral values, so a texel's min and max are over the grid's columns only.

    Returns ``(mins, maxs, offsets, dims, top_level)``: level ``l`` is
    ``mins[offsets[l]:offsets[l + 1]]`` reshaped ``(dims[l], dims[17 + l])``; ``dims[34 + l]``
    and ``dims[51 + l]`` are ``first_x[l]`` and ``first_y[l]``; ``top_level`` is the first level
    of one texel.
    """
    nx, ny = tops.shape
    ox, oy = int(okey_xy[0]), int(okey_xy[1])
    lo = np.ascontiguousarray(tops, dtype=np.int32)
    hi = lo
    mins, maxs = [lo.ravel()], [hi.ravel()]
    dims = np.zeros(68, dtype=np.int64)
    dims[0], dims[17], dims[34], dims[51] = nx, ny, ox, oy
    level = 0
    while dims[level] > 1 or dims[17 + level] > 1:
        level += 1
        fx, fy = ox >> level, oy >> level
        w = ((ox + nx - 1) >> level) - fx + 1
        h = ((oy + ny - 1) >> level) - fy + 1
        pre_x = int(dims[34 + level - 1]) - 2 * fx  # 0 or 1 texel of padding in front
        pre_y = int(dims[51 + level - 1]) - 2 * fy
        post_x = 2 * w - pre_x - lo.shape[0]
        post_y = 2 * h - pre_y - lo.shape[1]
        pw = ((pre_x, post_x), (pre_y, post_y))
        lo = np.pad(lo, pw, constant_values=_PAD_MIN).reshape(w, 2, h, 2).min(axis=(1, 3))
        hi = np.pad(hi, pw, constant_values=_PAD_MAX).reshape(w, 2, h, 2).max(axis=(1, 3))
        mins.append(lo.ravel())
        maxs.append(hi.ravel())
        dims[level], dims[17 + level], dims[34 + level], dims[51 + level] = w, h, fx, fy
    offsets = np.zeros(len(mins) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(m) for m in mins])
    return np.concatenate(mins), np.concatenate(maxs), offsets, dims, level


@nb.njit(cache=True, inline="always")
def _spread1(v):
    v = np.uint64(v) & np.uint64(0xFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x249249249249)
    return v


@nb.njit(cache=True)
def _classify(kx, ky, kz, level, okey, nx, ny, nz, mins, maxs, offsets, dims, top_level,
              npts):
    """Code of the node of ``level`` whose lowest key is ``(kx, ky, kz)``."""
    s = 1 << level
    gx0 = kx - okey[0]
    gy0 = ky - okey[1]
    gz0 = kz - okey[2]
    if gx0 >= nx or gy0 >= ny or gz0 >= nz or gx0 + s <= 0 or gy0 + s <= 0 or gz0 + s <= 0:
        return _NONE
    lv = min(level, top_level)
    a = min(max((kx >> lv) - dims[34 + lv], 0), dims[lv] - 1)
    b = min(max((ky >> lv) - dims[51 + lv], 0), dims[17 + lv] - 1)
    at = offsets[lv] + a * dims[17 + lv] + b  # texel (a, b) of a (width, height) array
    tmn = mins[at]
    tmx = maxs[at]
    if tmx == -1 and npts == 0:  # unknown columns only, no point
        return _NONE
    inside = (gx0 >= 0 and gy0 >= 0 and gz0 >= 0 and gx0 + s <= nx and gy0 + s <= ny
              and gz0 + s <= nz)
    if inside and npts == s * s * s:  # a point in every cell (codes are above the tops only)
        return _OCC
    if inside and tmn >= 0:
        if gz0 + s <= tmn:
            return _OCC
        if gz0 >= tmx and npts == 0:  # wholly above the terrain, no point
            return _FREE
    if level == 0:
        return _OCC if npts > 0 else _FREE if tmn >= 0 else _NONE
    return _INNER


@nb.njit(cache=True)
def column_tree_nb(okey, nx, ny, nz, mins, maxs, offsets, dims, top_level, pts):
    """The ``.bt`` body of the tree over grid ``(nx, ny, nz)`` (cell 0 at key ``okey``) whose
    column ``(i, j)`` is solid below cell ``tops[i, j]`` (-1: unknown) and whose cells with a
    Morton code in ``pts`` (sorted, unique) are occupied.

    ``mins`` ... ``top_level`` are :func:`mip_maps` of the tops.
    Returns ``(body bytes, number of nodes)``; ``nodes == 0``: no known cell at all.
    """
    buf = np.empty(1 << 20, dtype=np.uint8)
    used = 0
    nodes = 1
    # stack of nodes to expand: key, level, point run
    sk = np.empty((8 * TREE_DEPTH + 8, 3), dtype=np.int64)
    sl = np.empty(8 * TREE_DEPTH + 8, dtype=np.int64)
    sp = np.empty((8 * TREE_DEPTH + 8, 2), dtype=np.int64)
    sk[0, 0] = 0
    sk[0, 1] = 0
    sk[0, 2] = 0
    sl[0] = TREE_DEPTH
    sp[0, 0] = 0
    sp[0, 1] = pts.shape[0]
    top = 1
    codes = np.empty(8, dtype=np.int64)
    ckeys = np.empty((8, 3), dtype=np.int64)
    cruns = np.empty((8, 2), dtype=np.int64)
    any_known = False
    while top > 0:
        top -= 1
        kx, ky, kz = sk[top, 0], sk[top, 1], sk[top, 2]
        level = sl[top]
        plo, phi = sp[top, 0], sp[top, 1]
        cl = level - 1
        cs = 1 << cl
        cvol = np.uint64(1) << np.uint64(3 * cl)
        base = _spread1(kx) | (_spread1(ky) << np.uint64(1)) | (_spread1(kz) << np.uint64(2))
        lo = plo
        b0 = 0
        b1 = 0
        for c in range(8):
            cx = kx + (c & 1) * cs
            cy = ky + ((c >> 1) & 1) * cs
            cz = kz + ((c >> 2) & 1) * cs
            end = base + np.uint64(c + 1) * cvol
            hi = _first_at_least(pts, lo, phi, end)
            code = _classify(cx, cy, cz, cl, okey, nx, ny, nz, mins, maxs, offsets, dims,
                             top_level, hi - lo)
            codes[c] = code
            ckeys[c, 0] = cx
            ckeys[c, 1] = cy
            ckeys[c, 2] = cz
            cruns[c, 0] = lo
            cruns[c, 1] = hi
            lo = hi
            if code != _NONE:
                nodes += 1
                if code != _INNER:
                    any_known = True
            if c < 4:
                b0 |= code << (2 * c)
            else:
                b1 |= code << (2 * (c - 4))
        if used + 2 > buf.shape[0]:
            grown = np.empty(buf.shape[0] * 2, dtype=np.uint8)
            grown[:used] = buf[:used]
            buf = grown
        buf[used] = b0
        buf[used + 1] = b1
        used += 2
        for c in range(7, -1, -1):  # child 0 on top: pre-order
            if codes[c] == _INNER:
                sk[top, 0] = ckeys[c, 0]
                sk[top, 1] = ckeys[c, 1]
                sk[top, 2] = ckeys[c, 2]
                sl[top] = cl
                sp[top, 0] = cruns[c, 0]
                sp[top, 1] = cruns[c, 1]
                top += 1
    if not any_known:
        return buf[:0], 0
    return buf[:used], nodes
