"""The study's RRT* and "RRT* optimised" (RRT* plus the study's post-processing).

``rrtstar``
    RRT* (Karaman & Frazzoli 2011, "Sampling-based algorithms for optimal motion planning",
    IJRR 30(7)) as the study ran it: samples drawn uniformly in the map's planning bounds, every
    ``goal_every``-th iteration steered toward the goal instead, extensions of at most ``step``
    metres, a new node's parent chosen and its neighbours rewired within
    ``r(n) = min(rewire_radius, gamma * (log n / n) ** (1/3))`` of it (``n`` nodes in the tree).
    The search runs at least ``i_min`` iterations, then stops as soon as the goal is in the
    tree, and gives up after ``i_max`` (status ``TIMEOUT``: a sampling planner cannot prove
    that no path exists).
``rrtstar-opt``
    ``rrtstar`` followed by the study's post-processing (:mod:`octopilot.postprocess`):
    over-sample, keep from each waypoint the furthest later one in line of sight (by default
    on a 0.1 m over-sampling, forward then in reverse, see :class:`RRTStarOpt`), over-sample
    again to at most ``spacing`` metres. Planning time and map queries include it.

The iterations run in the compiled kernel :func:`~octopilot.planners._tree_kernels.grow_nb`
(bucket-grid nearest neighbours, lazy choose-parent, rewiring with cost propagation), which
calls the collision checker's numba kernels itself; its point and segment checks are
reported in ``map_queries``. Samples come from the solve's seeded generator in batches, so
the same seed gives the same path however the batches fall (unless a time limit cuts the
search short).
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np

from .._validate import as_positive
from ..collision import CollisionChecker
from ..errors import InputError
from ..postprocess import oversample, shortcut
from ._tree_kernels import Tree
from .base import Planner, PlanStatus, RawPlan, path_length, register_planner, warmup_detour
from .corridor import Corridor

__all__ = ["RRTStar", "RRTStarOpt", "default_gamma"]

#: OMPL's default: gamma is this factor above Karaman & Frazzoli's lower bound gamma*
REWIRE_FACTOR = 1.1
#: iterations per kernel call after the first ``i_min`` (how often the time limit is looked at)
_BATCH = 1024
#: bucket edge of the neighbour grid in steps (measured on the test zone: finer buckets scan
#: fewer far nodes, coarser ones walk fewer empty buckets)
_BUCKET = 1.0


def default_gamma(checker: CollisionChecker) -> float:
    """Karaman & Frazzoli's rewiring constant for the checker's free space, times 1.1.

    ``gamma* = 2 (1 + 1/d)^(1/d) (mu(X_free) / zeta_d)^(1/d)`` with ``d = 3``, ``zeta_3`` the
    unit ball's volume and ``mu(X_free)`` the bounds' volume times the fraction of grid cells
    whose centre is at least the vehicle radius from every blocked cell centre.
    """
    m = checker.map
    free_fraction = m.clear_fraction(checker.radius)
    b = m.bounds
    volume = float(np.prod(b[1] - b[0])) * free_fraction
    d = 3.0
    zeta = 4.0 / 3.0 * math.pi
    gamma_star = 2.0 * (1.0 + 1.0 / d) ** (1.0 / d) * (volume / zeta) ** (1.0 / d)
    return REWIRE_FACTOR * gamma_star


def _positive(name: str, value: object) -> float:
    return as_positive(value, name)


def _count(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


@register_planner("rrtstar")
class RRTStar(Planner):
    """The study's RRT*.

    Parameters
    ----------
    checker : CollisionChecker
    step : float, metres, longest extension toward a sample (0.7).
    rewire_radius : float, metres, cap of the choose-parent / rewire neighbourhood (2.0).
    gamma : float or None, the neighbourhood constant; ``None`` derives it from the free
        volume (:func:`default_gamma`).
    i_min : int, iterations run before the search may stop at the first path (500).
    i_max : int, iterations after which the search gives up (100,000); a ``max_iterations``
        given to :meth:`solve` replaces it.
    goal_every : int, every this many iterations the goal is the sample (20).

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[0, 4, 0, 4, 0, 2])
    >>> planner = RRTStar(CollisionChecker(m, 0.4), i_min=100)
    >>> res = planner.solve([1, 1, 1], [3, 3, 1], seed=0)
    >>> bool(res), res.length >= 8 ** 0.5
    (True, True)
    """

    kernels: ClassVar[tuple[tuple[str, str], ...]] = (
        ("octopilot.planners._tree_kernels", "grow_nb"),)
    compile_estimate: ClassVar[float] = 9.0

    randomized: ClassVar[bool] = True
    corridor = Corridor(stagger=0)  # staggered searches: measured for thetastar only

    def __init__(self, checker: CollisionChecker, *, step: float = 0.7,
                 rewire_radius: float = 2.0, gamma: float | None = None, i_min: int = 500,
                 i_max: int = 100_000, goal_every: int = 20) -> None:
        super().__init__(checker, step=step, rewire_radius=rewire_radius, gamma=gamma,
                         i_min=i_min, i_max=i_max, goal_every=goal_every)
        self.step = _positive("step", step)
        self.rewire_radius = _positive("rewire_radius", rewire_radius)
        self.gamma = default_gamma(checker) if gamma is None else _positive("gamma", gamma)
        self.i_min = _count("i_min", i_min, 0)
        self.i_max = _count("i_max", i_max, 1)
        self.goal_every = _count("goal_every", goal_every, 1)

    def _grow(self, start: np.ndarray, goal: np.ndarray, *, rng: np.random.Generator,
              deadline: float, max_iterations: int | None) -> tuple[Tree, str]:
        """Grow the tree until the stop rule; return it and why it stopped."""
        i_stop = self.i_max if max_iterations is None else int(max_iterations)
        b = self.checker.map.bounds
        lo = np.ascontiguousarray(b[0], dtype=np.float64)
        span = b[1] - b[0]
        tree = Tree(start, b, cell=_BUCKET * self.step,
                    capacity=min(i_stop, 4 * _BATCH) + 1)
        fpar = np.array([self.step, self.rewire_radius, self.gamma], dtype=np.float64)
        ipar = np.array([self.i_min, i_stop, self.goal_every], dtype=np.int64)
        geom = self.checker.geom
        # writable copies: numba compiles read-only arrays as another type
        goal = np.array(goal, dtype=np.float64)
        # batches, with a look at the clock between them (the compulsory i_min too: a time
        # limit caps it); the random stream is the same however it is cut into batches
        batch = _BATCH
        while True:
            it = tree.iterations
            if tree.goal_index >= 0 and it >= self.i_min:
                return tree, "goal reached"
            if it >= i_stop:
                return tree, f"iteration limit {i_stop}"
            if time.perf_counter() >= deadline:
                return tree, "time limit"
            k = min(batch, i_stop - it)
            samples = lo + rng.random((k, 3)) * span
            tree.grow(geom, samples, goal, fpar, ipar)

    def _solve(self, start: np.ndarray, goal: np.ndarray, *, rng: np.random.Generator,
               deadline: float, max_iterations: int | None) -> RawPlan:
        if np.array_equal(start, goal):  # the tree would never add a zero-length edge
            return RawPlan(PlanStatus.SOLVED, path=np.stack([start, goal]),
                           stats={"nodes": 1, "rewires": 0, "stop": "start is the goal",
                                  "gamma": self.gamma, "tree_cost": 0.0})
        tree, why = self._grow(start, goal, rng=rng, deadline=deadline,
                               max_iterations=max_iterations)
        stats: dict[str, Any] = {"nodes": tree.n, "rewires": tree.rewires, "stop": why,
                                 "gamma": self.gamma}
        if tree.goal_index < 0:
            return RawPlan(PlanStatus.TIMEOUT, iterations=tree.iterations,
                           kernel_queries=tree.queries, stats=stats,
                           message=(f"{self.name}: goal not reached after {tree.iterations} "
                                    f"iterations ({why})"))
        path = tree.path_to(tree.goal_index)
        stats["tree_cost"] = float(tree.cost[tree.goal_index])
        return RawPlan(PlanStatus.SOLVED, path=path, iterations=tree.iterations,
                       kernel_queries=tree.queries, stats=stats)


@register_planner("rrtstar-opt")
class RRTStarOpt(RRTStar):
    """RRT* followed by the study's post-processing: over-sample, filter, over-sample.

    The filter (:func:`~octopilot.postprocess.shortcut`) can only keep waypoints of the path
    it is given, so it is run on a path over-sampled more finely than the study did
    (``filter_spacing``) and, by default, once forward and once in reverse: the bends then
    sit where the obstacles are rather than where RRT* happened to put a node. With
    ``filter_spacing=0.7, filter_passes=1`` it is exactly the study's pipeline.

    The filter cannot change which way round the obstacles the path goes. With the study's
    ``i_min=500`` the search stops at the first path once 500 samples are drawn; on the test
    zone's scenario F that path runs along the corridor behind room 2 rather than over its
    walls (within 0.23 of the straight line at best, the study reports 0.196). So this planner
    defaults to ``i_min=5000``, which finds the way over the walls (median 0.10, about 30 ms;
    ``benchmarks/bench_rrt.py``); pass ``i_min=500`` for the study's setting.

    Parameters
    ----------
    spacing : float, metres, largest gap between waypoints of the returned path (0.7).
    filter_spacing : float, metres, largest gap between the waypoints the filter may keep (0.1).
    filter_passes : int >= 1, filter passes, alternately forward and reverse (2).
    **rrt_options
        The options of :class:`RRTStar`.
    """

    kernels: ClassVar[tuple[tuple[str, str], ...]] = (
        *RRTStar.kernels, ("octopilot.postprocess", "_shortcut_nb"))

    def __init__(self, checker: CollisionChecker, *, spacing: float = 0.7,
                 filter_spacing: float = 0.1, filter_passes: int = 2,
                 **rrt_options: Any) -> None:
        rrt_options.setdefault("i_min", 5000)  # see the class docstring (scenario F)
        super().__init__(checker, **rrt_options)
        self.spacing = _positive("spacing", spacing)
        self.filter_spacing = _positive("filter_spacing", filter_spacing)
        self.filter_passes = _count("filter_passes", filter_passes, 1)
        self.options.update(spacing=spacing, filter_spacing=filter_spacing,
                            filter_passes=filter_passes)

    def _helper_job(self):
        # the helper grows plain RRT* trees; this process compiles the filter meanwhile
        mine = ("spacing", "filter_spacing", "filter_passes")
        return "rrtstar", {k: v for k, v in self.options.items() if k not in mine}

    def _compile_own_share(self, chk: CollisionChecker, start: np.ndarray,
                           goal: np.ndarray) -> None:
        super()._compile_own_share(chk, start, goal)
        path = warmup_detour(chk, start, goal)
        for k in range(2):
            path = shortcut(oversample(path, self.filter_spacing, checker=chk), chk,
                            reverse=k % 2 == 1)
        path = oversample(path, self.spacing, checker=chk)
        chk.segments_free(path[:-1], path[1:], count=False)  # as Planner.verify does

    def _solve(self, start: np.ndarray, goal: np.ndarray, *, rng: np.random.Generator,
               deadline: float, max_iterations: int | None) -> RawPlan:
        raw = super()._solve(start, goal, rng=rng, deadline=deadline,
                             max_iterations=max_iterations)
        if raw.status is not PlanStatus.SOLVED or raw.path is None:
            return raw
        raw.path, more = self._postprocess(raw.path)
        raw.stats.update(more)
        return raw

    def _postprocess(self, path: np.ndarray) -> tuple[np.ndarray, dict]:
        """The study's post-processing of ``path``, and its stats."""
        t0 = time.perf_counter()
        chk = self.checker
        stats = {"raw_length": path_length(path), "raw_waypoints": len(path)}
        # every step checks what it adds, so the path stays verified from one step to the next
        for k in range(self.filter_passes):
            path = shortcut(oversample(path, self.filter_spacing, checker=chk), chk,
                            reverse=k % 2 == 1)
        stats["filtered_waypoints"] = len(path)
        path = oversample(path, self.spacing, checker=chk)
        stats["postprocess_s"] = time.perf_counter() - t0
        return path, stats

    def _join(self, path, deadline, how):
        # each run's path is post-processed in its window; the joins are filtered once more
        # on the whole map (the filter's checks are counted by the checker, not here), unless
        # the time is up: the runs' paths are verified as they are
        if time.perf_counter() >= deadline:
            return path, 0, {"joins_filtered": False}
        path, stats = self._postprocess(path)
        return path, 0, {**stats, "joins_filtered": True}
