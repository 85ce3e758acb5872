"""What the compiled kernels know of a map and a vehicle: one named tuple, :class:`Geom`.

Kernels take a ``Geom`` and read its fields by name (numba compiles a named tuple's attribute
access to the same code as indexing a plain tuple). :class:`~octopilot.collision.
CollisionChecker` builds it from an :class:`~octopilot.occupancy.OccupancyMap` and a radius;
a map of another layout builds its own with the same fields. It sits one floor below
``collision.py`` so that kernels of every module can name its fields.

Kernels outside this module read the map only through the accessors below (compiled into each
kernel that calls them, so they cost nothing): :func:`grid_shape`, :func:`field_at`,
:func:`blocked_at`, :func:`cell_of`, and :func:`flat_index` with :func:`blocked_step` (the
flat-index form the exact clearance's neighbour scan uses). A map of another layout changes
what these do, not the kernels that call them: :class:`SparseGeom` (a
:class:`~octopilot.sparse.SparseMap`'s blocks and pages) has the same vehicle and table fields
as :class:`Geom` and the accessors pick their body by the tuple's type when numba compiles a
kernel (``numba.extending.overload``), so a kernel never branches on the map's layout at run
time; it is compiled once per layout. Called from Python, an accessor picks by ``isinstance``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import types
from numba.extending import overload

from ._jit import helper

__all__ = ["Geom", "SparseGeom", "grid_shape", "field_at", "blocked_at", "cell_of",
           "flat_index", "blocked_step", "BLOCK", "BLOCK_SHIFT", "SOLID", "FAR"]

#: a sparse map's block edge in cells, and its log2
BLOCK = 8
BLOCK_SHIFT = 3
#: block table entries that hold no page: every cell blocked, or none within the page cap
SOLID = -2
FAR = -1


class Geom(NamedTuple):
    """A map and a vehicle radius, as the kernels read them.

    Attributes
    ----------
    field : (nx, ny, nz) float32, distance from each cell centre to the nearest blocked cell
        centre, metres (0 in blocked cells).
    blocked : (nx, ny, nz) bool, the cells that count as obstacles.
    origin : (3,) float64, lower corner of cell (0, 0, 0).
    res : cell edge, metres.
    bmin, bmax : (3,) float64, the bounds a point must lie in.
    radius : the vehicle's radius.
    tol : the segment check's tolerance (a quarter cell).
    outside_blocked : whether cells beyond the grid count as obstacles.
    offsets : (m, 3) int64, neighbour offsets sorted by centre distance.
    offdist : (m,) float64, their centre distances, metres.
    cap_max : the largest distance the exact clearance reports.
    deltas : (m,) int64, ``offsets`` as steps of a flat index.
    flat : (nx * ny * nz,) bool, ``blocked`` flattened.
    reach : the largest ``|offset|`` component.
    """

    field: np.ndarray
    blocked: np.ndarray
    origin: np.ndarray
    res: float
    bmin: np.ndarray
    bmax: np.ndarray
    radius: float
    tol: float
    outside_blocked: bool
    offsets: np.ndarray
    offdist: np.ndarray
    cap_max: float
    deltas: np.ndarray
    flat: np.ndarray
    reach: int


class SparseGeom(NamedTuple):
    """A :class:`~octopilot.sparse.SparseMap` and a vehicle radius, as the kernels read them.

    The grid is cut into blocks of ``BLOCK**3`` cells. ``table`` holds per block (flat,
    ``(bi * nby + bj) * nbz + bk``) a page number, :data:`SOLID` or :data:`FAR`; page ``p``
    (``pages[p]``, 512 bytes, cell ``(a, b, c)`` of the block at ``a * 64 + b * 8 + c``)
    holds each cell's squared centre distance to the nearest blocked cell centre in cells,
    exact up to ``cap2`` and ``cap2 + 1`` beyond (0: the cell is blocked). ``lut[v]`` is
    ``sqrt(v) * res`` (float32), so the field a kernel reads is exact below the cap and a
    lower bound above it; a :data:`FAR` block reads ``lut[cap2 + 1]``.

    The other fields are :class:`Geom`'s (``origin`` to ``reach``), except ``nx, ny, nz``
    (cells per axis) and ``nby, nbz`` (blocks along y and z) in place of the dense arrays
    (scalars, not tuples: numba's parallel loops take no tuple inside a tuple argument).
    """

    table: np.ndarray
    pages: np.ndarray
    lut: np.ndarray
    cap2: int
    nx: int
    ny: int
    nz: int
    nby: int
    nbz: int
    origin: np.ndarray
    res: float
    bmin: np.ndarray
    bmax: np.ndarray
    radius: float
    tol: float
    outside_blocked: bool
    offsets: np.ndarray
    offdist: np.ndarray
    cap_max: float
    reach: int


def _is_sparse(geom) -> bool:
    """At typing time: whether numba type ``geom`` is a :class:`SparseGeom`."""
    return isinstance(geom, types.BaseNamedTuple) and geom.instance_class is SparseGeom


@helper
def _page_value(geom, i, j, k):
    """The squared centre distance (in cells, capped) a sparse map holds for cell (i, j, k)."""
    nby, nbz = geom.nby, geom.nbz
    t = geom.table[((i >> BLOCK_SHIFT) * nby + (j >> BLOCK_SHIFT)) * nbz + (k >> BLOCK_SHIFT)]
    if t >= 0:
        return geom.pages[t, ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)]
    if t == SOLID:
        return np.uint8(0)
    return np.uint8(geom.cap2 + 1)


# -- the accessors: a dense body, a sparse body, chosen by the geom's type --------------------

@helper
def _dense_grid_shape(geom):
    return geom.field.shape


@helper
def _sparse_grid_shape(geom):
    return (geom.nx, geom.ny, geom.nz)


def grid_shape(geom):
    """``(nx, ny, nz)``: the grid's cells per axis."""
    return _sparse_grid_shape(geom) if isinstance(geom, SparseGeom) else _dense_grid_shape(geom)


@overload(grid_shape, jit_options={"cache": True})
def _grid_shape_ov(geom):
    return _sparse_grid_shape if _is_sparse(geom) else _dense_grid_shape


@helper
def _dense_field_at(geom, i, j, k):
    return geom.field[i, j, k]


@helper
def _sparse_field_at(geom, i, j, k):
    return geom.lut[_page_value(geom, i, j, k)]


def field_at(geom, i, j, k):
    """The clearance field at cell (i, j, k), metres (float32; 0 in a blocked cell); the cell
    must lie in the grid. A sparse map's field is exact below its cap and a lower bound
    (the cap) above it."""
    if isinstance(geom, SparseGeom):
        return _sparse_field_at(geom, i, j, k)
    return _dense_field_at(geom, i, j, k)


@overload(field_at, jit_options={"cache": True})
def _field_at_ov(geom, i, j, k):
    return _sparse_field_at if _is_sparse(geom) else _dense_field_at


@helper
def _dense_blocked_at(geom, i, j, k):
    return geom.blocked[i, j, k]


@helper
def _sparse_blocked_at(geom, i, j, k):
    return _page_value(geom, i, j, k) == 0


def blocked_at(geom, i, j, k):
    """Whether cell (i, j, k) of the grid is blocked."""
    if isinstance(geom, SparseGeom):
        return _sparse_blocked_at(geom, i, j, k)
    return _dense_blocked_at(geom, i, j, k)


@overload(blocked_at, jit_options={"cache": True})
def _blocked_at_ov(geom, i, j, k):
    return _sparse_blocked_at if _is_sparse(geom) else _dense_blocked_at


@helper
def cell_of(geom, x, y, z):
    """``(i, j, k, fi, fj, fk)``: the cell holding (x, y, z), clamped into the grid (a point
    on a top face belongs to the last cell), and the point in cell units."""
    nx, ny, nz = grid_shape(geom)
    origin, res = geom.origin, geom.res
    fi = (x - origin[0]) / res
    fj = (y - origin[1]) / res
    fk = (z - origin[2]) / res
    i = min(max(int(math.floor(fi)), 0), nx - 1)
    j = min(max(int(math.floor(fj)), 0), ny - 1)
    k = min(max(int(math.floor(fk)), 0), nz - 1)
    return i, j, k, fi, fj, fk


@helper
def _dense_flat_index(geom, i, j, k):
    _, ny, nz = geom.field.shape
    return (i * ny + j) * nz + k


@helper
def _sparse_flat_index(geom, i, j, k):
    return (i, j, k)


def flat_index(geom, i, j, k):
    """Cell (i, j, k) as the index :func:`blocked_step` steps from (a flat index of a dense
    grid; the cell itself on a sparse map)."""
    if isinstance(geom, SparseGeom):
        return _sparse_flat_index(geom, i, j, k)
    return _dense_flat_index(geom, i, j, k)


@overload(flat_index, jit_options={"cache": True})
def _flat_index_ov(geom, i, j, k):
    return _sparse_flat_index if _is_sparse(geom) else _dense_flat_index


@helper
def _dense_blocked_step(geom, base, q):
    return geom.flat[base + geom.deltas[q]]


@helper
def _sparse_blocked_step(geom, base, q):
    off = geom.offsets
    return _sparse_blocked_at(geom, base[0] + off[q, 0], base[1] + off[q, 1],
                              base[2] + off[q, 2])


def blocked_step(geom, base, q):
    """Whether the cell at neighbour offset ``q`` (of ``geom.offsets``) from the cell at
    ``base`` (:func:`flat_index`) is blocked; both must lie ``geom.reach`` cells inside the
    grid."""
    if isinstance(geom, SparseGeom):
        return _sparse_blocked_step(geom, base, q)
    return _dense_blocked_step(geom, base, q)


@overload(blocked_step, jit_options={"cache": True})
def _blocked_step_ov(geom, base, q):
    return _sparse_blocked_step if _is_sparse(geom) else _dense_blocked_step
