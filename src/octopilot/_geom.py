"""What the compiled kernels know of a map and a vehicle: one named tuple, :class:`Geom`.

Kernels take a ``Geom`` and read its fields by name (numba compiles a named tuple's attribute
access to the same code as indexing a plain tuple). :class:`~octopilot.collision.
CollisionChecker` builds it from an :class:`~octopilot.occupancy.OccupancyMap` and a radius;
a map of another layout builds its own with the same fields. It sits one floor below
``collision.py`` so that kernels of every module can name its fields.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Geom"]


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
