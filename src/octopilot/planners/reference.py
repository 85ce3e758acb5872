"""A slow, thorough estimate of the shortest collision-free path (the benchmarks' yardstick).

Not a planner for use (it is not registered): it answers "how short can a path be here?" so the
benchmark can say how far ``thetastar`` is from it.

1. Two seeds at the map's full resolution, over the cells whose centre is free: the optimal
   26-connected path (A* with the Euclidean heuristic, admissible and consistent here, so the
   path is the one Dijkstra's algorithm finds; every grid edge checked exactly), and the
   Lazy Theta* path with the plain Euclidean heuristic (no coarse guidance, no weight). The
   grid metric can favour another way around an obstacle than the Euclidean one (it does
   in the test zone's 3D scenario F), hence two.
2. Exhaustive shortcutting of each seed: the shortest sub-path of its vertices, by dynamic
   programming over every pair of vertices in sight (O(n^2) exact segment checks).
3. Heavy vertex polishing in rounds of ever finer subdivision (0.5 m down to 1.5 cm), hundreds of
   sweeps each, down to sub-millimetre moves. The shorter polished seed is the answer.

The result is a collision-free path whose length is an upper bound on the true shortest length
(within the checker's quarter-cell caution), tight to a fraction of a percent when the polished
vertices wrap each inflated corner finely.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .._validate import as_point
from ..collision import CollisionChecker
from ..errors import InputError, InvalidGoalError, InvalidStartError, NoPathError
from . import _grid_kernels as K
from .base import path_length as _length
from .thetastar import _Workspace, grid_search, refine_path

__all__ = ["ReferencePath", "reference_path", "REFERENCE_SCHEDULE"]

#: (subdivision spacing m, polish sweeps, smallest move m) per polishing round
REFERENCE_SCHEDULE: tuple[tuple[float, int, float], ...] = (
    (0.5, 300, 1e-4),
    (0.2, 400, 1e-4),
    (0.1, 400, 5e-5),
    (0.04, 400, 1e-5),
    (0.015, 400, 5e-6),
)


@dataclass(frozen=True)
class ReferencePath:
    """The reference's answer.

    Attributes
    ----------
    path : (n, 3) float64, collision-free, start and goal included.
    length : float, metres.
    grid_length : float, length of the chosen seed path (before shortcutting).
    shortcut_length : float, after exhaustive shortcutting (before polishing).
    expansions : int, cells the two searches expanded.
    checks : int, exact segment checks made.
    time_s : float.
    """

    path: np.ndarray
    length: float
    grid_length: float
    shortcut_length: float
    expansions: int
    checks: int
    time_s: float




def reference_path(checker: CollisionChecker, start: object, goal: object, *,
                   schedule=REFERENCE_SCHEDULE) -> ReferencePath:
    """The reference path from ``start`` to ``goal`` (seconds on the test zone).

    Raises
    ------
    InvalidStartError, InvalidGoalError : an endpoint outside the bounds or in collision.
    NoPathError : no path over the free cells.

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.empty([0, 2, 0, 1, 0, 1], resolution=0.1)
    >>> ref = reference_path(CollisionChecker(m, 0.2), [0.3, 0.5, 0.5], [1.7, 0.5, 0.5])
    >>> round(ref.length, 6)
    1.4
    """
    if not isinstance(checker, CollisionChecker):
        raise InputError(f"checker must be a CollisionChecker, got {type(checker).__name__}")
    t0 = time.perf_counter()
    s = as_point(start, "start")
    g = as_point(goal, "goal")
    if not checker.point_free(s, count=False):
        raise InvalidStartError(f"start {s.tolist()} is outside the bounds or in collision")
    if not checker.point_free(g, count=False):
        raise InvalidGoalError(f"goal {g.tolist()} is outside the bounds or in collision")
    geom = checker.geom
    if K.segment_free_nb(geom, *s, *g):
        p = np.stack([s, g])
        d = _length(p)
        return ReferencePath(p, d, d, d, 0, 1, time.perf_counter() - t0)
    best = None
    expansions = checks = 0
    ws = _Workspace(checker.map.state.size)  # one set of search arrays for both seeds
    for theta in (False, True):
        code, path, iters, q, _ = grid_search(checker, s, g, theta=theta, weight=1.0,
                                              workspace=ws)
        expansions += iters
        checks += q
        if code != K.FOUND:
            raise NoPathError(f"reference: no path over the free cells ({iters} cells expanded)")
        seed_len = _length(path)
        path, q = K.shortcut_optimal_nb(geom, path)
        checks += q
        cut_len = _length(path)
        path, q, _ = refine_path(geom, path, schedule)
        checks += q
        path[0], path[-1] = s, g
        cand = (_length(path), seed_len, cut_len, path)
        if best is None or cand[0] < best[0]:
            best = cand
    assert best is not None  # at least one seed path was refined above
    length, seed_len, cut_len, path = best
    return ReferencePath(path, length, seed_len, cut_len, expansions, checks,
                         time.perf_counter() - t0)
