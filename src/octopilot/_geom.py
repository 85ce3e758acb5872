"""What the compiled kernels know of a map and a vehicle: one named tuple, :class:`Geom`.

Kernels take a ``Geom`` and read its fields by name (numba compiles a named tuple's attribute
access to the same code as indexing a plain tuple). :class:`~octopilot.collision.
CollisionChecker` builds it from an :class:`~octopilot.occupancy.OccupancyMap` and a radius;
a map of another layout builds its own with the same fields. It sits one floor below
``collision.py`` so that kernels of every module can name its fields.

Kernels outside this module read the map only through the accessors below (compiled into each
kernel that calls them, so they cost nothing): :func:`grid_shape`, :func:`field_at`,
:func:`blocked_at`, :func:`cell_of`, and :func:`flat_index` with :func:`blocked_step` (the
flat-index form the exact clearance's neighbour scan uses). A map of another layout (blocks
with pages, say) then changes what these do, not the kernels that call them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._jit import helper

__all__ = ["Geom", "grid_shape", "field_at", "blocked_at", "cell_of", "flat_index",
           "blocked_step"]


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


@helper
def grid_shape(geom):
    """``(nx, ny, nz)``: the grid's cells per axis."""
    return geom.field.shape


@helper
def field_at(geom, i, j, k):
    """The clearance field at cell (i, j, k), metres (float32; 0 in a blocked cell); the cell
    must lie in the grid."""
    return geom.field[i, j, k]


@helper
def blocked_at(geom, i, j, k):
    """Whether cell (i, j, k) of the grid is blocked."""
    return geom.blocked[i, j, k]


@helper
def cell_of(geom, x, y, z):
    """``(i, j, k, fi, fj, fk)``: the cell holding (x, y, z), clamped into the grid (a point
    on a top face belongs to the last cell), and the point in cell units."""
    nx, ny, nz = geom.field.shape
    origin, res = geom.origin, geom.res
    fi = (x - origin[0]) / res
    fj = (y - origin[1]) / res
    fk = (z - origin[2]) / res
    i = min(max(int(math.floor(fi)), 0), nx - 1)
    j = min(max(int(math.floor(fj)), 0), ny - 1)
    k = min(max(int(math.floor(fk)), 0), nz - 1)
    return i, j, k, fi, fj, fk


@helper
def flat_index(geom, i, j, k):
    """Cell (i, j, k) as the flat index :func:`blocked_step` steps from."""
    _, ny, nz = geom.field.shape
    return (i * ny + j) * nz + k


@helper
def blocked_step(geom, base, q):
    """Whether the cell at neighbour offset ``q`` (of ``geom.offsets``) from the cell at flat
    index ``base`` is blocked; both must lie ``geom.reach`` cells inside the grid."""
    return geom.flat[base + geom.deltas[q]]
