"""Figures of one path, as the benchmark records them.

All functions take a path as an ``(n, 3)`` array of waypoints (start first, goal last). They are
vectorised numpy; a path has at most a few thousand waypoints, so none of them is a hot loop.

Examples
--------
>>> import numpy as np
>>> path = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
>>> turn_angles_deg(path)
[90.0]
>>> waypoint_distances(path)
[1.0, 1.0]
>>> round(relative_length(path), 4)
0.4142
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import as_points
from ..planners.base import path_length as _path_length

__all__ = ["path_length", "turn_angles_deg", "waypoint_distances", "relative_length",
           "min_clearance", "sample_path"]

#: segments shorter than this (metres) carry no direction: turn angles skip them
_MIN_SEGMENT = 1e-9


def path_length(path: object) -> float:
    """Sum of the segment lengths of ``path`` (0 for fewer than two waypoints)."""
    return _path_length(as_points(path, "path"))


def waypoint_distances(path: object) -> list[float]:
    """Distances (metres) between consecutive waypoints, ``n - 1`` values."""
    p = as_points(path, "path")
    if len(p) < 2:
        return []
    return np.linalg.norm(np.diff(p, axis=0), axis=1).tolist()


def turn_angles_deg(path: object) -> list[float]:
    """Angle in degrees between each pair of consecutive segments (0 = straight on, 180 = back).

    Zero-length segments (repeated waypoints) have no direction and are skipped, so a path with
    ``m`` non-degenerate segments gives ``m - 1`` angles.
    """
    p = as_points(path, "path")
    if len(p) < 3:
        return []
    d = np.diff(p, axis=0)
    n = np.linalg.norm(d, axis=1)
    keep = n > _MIN_SEGMENT
    d = d[keep]
    if len(d) < 2:
        return []
    # atan2(|a x b|, a . b) stays accurate near 0 and 180 degrees, where arccos loses digits
    a, b = d[:-1], d[1:]
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    dot = np.einsum("ij,ij->i", a, b)
    return np.degrees(np.arctan2(cross, dot)).tolist()


def relative_length(path: object) -> float | None:
    """``length / straight - 1``, straight being the start-goal distance (the study's measure).

    ``None`` when the path has fewer than two waypoints or starts where it ends.
    """
    p = as_points(path, "path")
    if len(p) < 2:
        return None
    straight = float(np.linalg.norm(p[-1] - p[0]))
    if straight <= _MIN_SEGMENT:
        return None
    return path_length(p) / straight - 1.0


def sample_path(path: object, spacing: float) -> np.ndarray:
    """Points along ``path`` no more than ``spacing`` apart, every waypoint included.

    Returns an ``(m, 3)`` array.
    """
    p = as_points(path, "path")
    if not (spacing > 0 and math.isfinite(spacing)):
        from ..errors import InputError

        raise InputError(f"spacing must be > 0 metres, got {spacing!r}")
    if len(p) < 2:
        return p.copy()
    seg = np.diff(p, axis=0)
    steps = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / spacing).astype(np.int64), 1)
    # for segment i, the fractions 0, 1/k, ..., (k-1)/k; the goal is appended once at the end
    seg_idx = np.repeat(np.arange(len(seg)), steps)
    offsets = np.arange(len(seg_idx)) - np.repeat(np.cumsum(steps) - steps, steps)
    t = offsets / steps[seg_idx]
    pts = p[seg_idx] + seg[seg_idx] * t[:, None]
    return np.vstack([pts, p[-1:]])


def min_clearance(path: object, checker: object, spacing: float | None = None) -> float | None:
    """Smallest exact distance (metres) from points along ``path`` to the nearest blocked cube.

    The path is sampled every ``spacing`` metres (default a quarter of the map resolution, the
    collision checker's own tolerance), waypoints included. A path the vehicle of radius ``r``
    can fly has ``min_clearance >= r`` up to that sampling. ``None`` for an empty path.
    Distances beyond the checker's ``clearance_range`` are reported as that lower bound.

    Parameters
    ----------
    path : (n, 3) float
    checker : CollisionChecker
    spacing : float, metres, optional
    """
    p = as_points(path, "path") if len(np.asarray(path)) else np.zeros((0, 3))
    if len(p) == 0:
        return None
    if spacing is None:
        spacing = checker.map.resolution / 4.0  # type: ignore[attr-defined]
    pts = sample_path(p, spacing)
    return float(np.min(checker.clearance(pts)))  # type: ignore[attr-defined]
