"""One planner interface: configure once, solve many queries, get a frozen :class:`PlanResult`.

A planner subclass implements :meth:`Planner._solve`; the public :meth:`Planner.solve` validates
the query, measures time, counts map queries and re-verifies every path with the collision
checker before returning it, so a planner bug becomes an :class:`~octopilot.errors.UnsafePathError`,
never an unsafe path (the split follows OMPL's Planner / ProblemDefinition).
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .._validate import as_point, rng_from_seed
from ..collision import CollisionChecker
from ..errors import (
    InputError,
    InvalidGoalError,
    InvalidStartError,
    NoPathError,
    PlanningTimeoutError,
    UnknownPlannerError,
    UnsafePathError,
)

__all__ = [
    "PlanStatus",
    "PlanResult",
    "RawPlan",
    "Planner",
    "register_planner",
    "get_planner",
    "available_planners",
    "make_planner",
    "plan",
]


class PlanStatus(enum.Enum):
    SOLVED = "solved"
    NO_PATH = "no_path"
    INVALID_START = "invalid_start"
    INVALID_GOAL = "invalid_goal"
    TIMEOUT = "timeout"


@dataclass(frozen=True)
class PlanResult:
    """What a planner returns for one query.

    Attributes
    ----------
    status : PlanStatus
    path : (n, 3) float64 array, start and goal included exactly; (0, 3) when not solved.
    length : float, metres (``inf`` when not solved).
    time_s : float, wall time of the whole solve (post-processing and verification included;
        compiling the planner's kernels for this machine excluded: ``stats["compile_s"]``).
    map_queries : int, point and segment queries the planner made (the study's "octomap checks").
    iterations : int, iterations (sampling planners) or node expansions (search planners).
    seed : int or None, the seed the planner was given.
    planner : str, registry name.
    options : mapping of the planner's options.
    start, goal : (3,) float64.
    message : str, a human-readable reason when not solved.
    stats : mapping of planner-specific extra figures (e.g. cost before post-processing).
    """

    status: PlanStatus
    path: np.ndarray
    length: float
    time_s: float
    map_queries: int
    iterations: int
    seed: int | None
    planner: str
    options: Mapping[str, Any]
    start: np.ndarray
    goal: np.ndarray
    message: str = ""
    stats: Mapping[str, Any] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.status is PlanStatus.SOLVED

    def raise_for_status(self) -> PlanResult:
        """Return self when solved, else raise the matching :class:`PlanningError`."""
        if self.status is PlanStatus.SOLVED:
            return self
        exc = {
            PlanStatus.NO_PATH: NoPathError,
            PlanStatus.INVALID_START: InvalidStartError,
            PlanStatus.INVALID_GOAL: InvalidGoalError,
            PlanStatus.TIMEOUT: PlanningTimeoutError,
        }[self.status]
        raise exc(self.message or f"{self.planner}: {self.status.value}")


@dataclass
class RawPlan:
    """What :meth:`Planner._solve` hands back to the base class (mutable, internal)."""

    status: PlanStatus
    path: np.ndarray | None = None
    iterations: int = 0
    kernel_queries: int = 0  # queries made inside compiled kernels, not seen by the checker
    message: str = ""
    stats: dict[str, Any] = field(default_factory=dict)


def path_length(path: np.ndarray) -> float:
    """Sum of segment lengths of an ``(n, 3)`` path."""
    if len(path) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


class Planner:
    """Base class of every planner.

    Parameters
    ----------
    checker : CollisionChecker
        The map and vehicle radius the planner plans on.
    **options
        Planner-specific keyword-only options (see each planner's docstring).
    """

    name: ClassVar[str] = "planner"
    #: whether the planner uses randomness (then ``seed`` matters)
    randomized: ClassVar[bool] = False
    #: the compiled kernels it runs, as (module, function) names: :meth:`kernels_cached` looks
    #: for them in numba's cache; empty for planners with nothing to compile
    kernels: ClassVar[tuple[tuple[str, str], ...]] = ()
    #: seconds a cold compile of those kernels took on a 2-core machine (what the CLI announces)
    compile_estimate: ClassVar[float] = 0.0

    #: how the planner plans coarse-to-fine on a sparse map too large for a search state of
    #: its grid (:mod:`.corridor`); None: it plans on the whole map, however large
    corridor: ClassVar[Any] = None

    def __init__(self, checker: CollisionChecker, **options: Any) -> None:
        if not isinstance(checker, CollisionChecker):
            raise InputError(f"checker must be a CollisionChecker, got {type(checker).__name__}")
        self.checker = checker
        self.options: dict[str, Any] = dict(options)
        #: plan on the whole map even where it is large (a coarse-to-fine run's window is)
        self._whole = False

    # -- coarse-to-fine at scale (see :mod:`.corridor`) ----------------------------------------
    def _at_scale(self) -> bool:
        from .corridor import at_scale

        return self.corridor is not None and not self._whole and at_scale(self.checker.map)

    def window_planner(self, checker: CollisionChecker) -> Planner:
        """A planner of this kind and options for ``checker`` (a window of this planner's
        map) that plans on it whole: what coarse-to-fine runs search with."""
        sub = type(self)(checker, **self._window_options())
        sub._whole = True
        return sub

    def _window_options(self) -> dict[str, Any]:
        return dict(self.options)

    def _join(self, path: np.ndarray, deadline: float, how: Any) -> tuple[np.ndarray, int, dict]:
        """What coarse-to-fine (cutting as ``how`` says) does with the runs' paths joined, on
        the whole map: the path, the checks it made and stats. As they are, by default."""
        return path, 0, {}

    # -- compiling, once, outside the clock -------------------------------------------------
    def prepare(self) -> float:
        """Compile (or load from numba's cache) every kernel a solve on this checker will run,
        by solving a small query around a wall on a small map whose arrays are of the same
        kinds as this checker's; once per planner class and array kinds in a process.

        Returns the seconds it took (0 when it was already done). :meth:`solve` calls it
        before its clock starts, so ``time_s`` never includes compilation.
        """
        if not self.kernels or getattr(self, "_warming", False):
            return 0.0
        key = (type(self), tuple(sorted(self.options.items(), key=str)),
               _array_kinds(self.checker.geom))
        if key in _PREPARED:
            return 0.0
        _PREPARED.add(key)
        t0 = time.perf_counter()
        chk, start, goal = _warmup_problem(self.checker)
        if self._has_compile_split() and not self.kernels_cached():
            self._compile_in_two(chk, start, goal)
        warm = type(self)(chk, **self.options)
        warm._warming = True
        warm.solve(start, goal, seed=0)
        return time.perf_counter() - t0

    def _helper_job(self) -> tuple[str, dict[str, Any]] | None:
        """How a cold compile splits over two processes (see :mod:`._compile`): the planner
        and options a helper process solves the warm-up problem with (its own search and the
        path's verification; not the endpoint checks, which this process compiles). None: one
        process."""
        return None

    def _compile_own_share(self, chk: CollisionChecker, start: np.ndarray,
                           goal: np.ndarray) -> None:
        """What this process runs meanwhile on ``(checker, start, goal)`` of the warm-up
        problem: the endpoint checks, the kernels the helper's job leaves out, then those the
        helper reaches last, last first (each kernel is compiled by whichever process gets
        there first)."""
        chk.point_free(start, count=False)  # as solve checks the ends

    @classmethod
    def _has_compile_split(cls) -> bool:
        return cls._helper_job is not Planner._helper_job

    def _compile_in_two(self, chk, start, goal) -> None:
        from . import _compile

        defaults = type(self)(chk).options == self.options
        job = {"planner": self.name, "options": None if defaults else dict(self.options),
               "resolution": float(chk.map.resolution), "radius": float(chk.radius),
               "unknown": chk.map.unknown, "kinds": _array_kinds(chk.geom)}
        helper = _compile.take(job)
        if helper is None:
            return
        try:
            self._compile_own_share(chk, start, goal)
            helper.wait()
        finally:
            helper.close()

    def _warm_solve(self, start: np.ndarray, goal: np.ndarray) -> None:
        """A compile helper's warm-up: :meth:`_solve` and :meth:`verify`, without the
        endpoint checks (see :meth:`_helper_job`)."""
        raw = self._solve(start, goal, rng=rng_from_seed(0), deadline=float("inf"),
                          max_iterations=None)
        if raw.status is PlanStatus.SOLVED and raw.path is not None:
            path = np.array(raw.path, dtype=np.float64).reshape(-1, 3)
            path[0], path[-1] = start, goal
            self.verify(path)

    def kernels_cached(self) -> bool:
        """Whether numba's cache holds this planner's kernels for this machine (some version
        of each): False means the first solve compiles them (:attr:`compile_estimate`)."""
        return self.kernels_cached_for_class()

    @classmethod
    def kernels_cached_for_class(cls) -> bool:
        """:meth:`kernels_cached`, before a planner is made."""
        import importlib
        import os

        for mod, fn in cls.kernels:
            disp = getattr(importlib.import_module(mod), fn, None)
            cache = getattr(disp, "_cache", None)
            index = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
            if index is None or not os.path.exists(index):
                return False
        return True

    # -- to implement -----------------------------------------------------------------------
    def _solve(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        *,
        rng: np.random.Generator,
        deadline: float,
        max_iterations: int | None,
    ) -> RawPlan:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- the one call shape -----------------------------------------------------------------
    def solve(
        self,
        start: object,
        goal: object,
        *,
        seed: int | None = None,
        time_limit: float | None = None,
        max_iterations: int | None = None,
    ) -> PlanResult:
        """Plan from ``start`` to ``goal``; never raises for planning failures (see status).

        ``time_limit`` (seconds) and ``max_iterations`` stop the search; ``None`` means the
        planner's own default. The same ``seed`` gives the same path. The first solve of a
        process compiles the kernels first (:meth:`prepare`), outside ``time_s``.
        """
        compile_s = self.prepare()
        t0 = time.perf_counter()
        # copies: the result freezes its start and goal, never the caller's own arrays
        s = as_point(start, "start").copy()
        g = as_point(goal, "goal").copy()
        if time_limit is not None:
            if isinstance(time_limit, bool) or not isinstance(time_limit, int | float) or not (
                    time_limit > 0):  # NaN fails this too
                raise InputError(f"time_limit must be a number of seconds > 0, got "
                                 f"{time_limit!r}")
        if max_iterations is not None and (
                isinstance(max_iterations, bool) or not isinstance(max_iterations, int | np.integer)
                or max_iterations < 1):
            raise InputError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
        rng = rng_from_seed(seed)
        chk = self.checker
        q0 = chk.queries
        bad = self._endpoint_problem(s, "start")
        if bad:
            return self._result(PlanStatus.INVALID_START, None, t0, q0, 0, seed, s, g, bad)
        bad = self._endpoint_problem(g, "goal")
        if bad:
            return self._result(PlanStatus.INVALID_GOAL, None, t0, q0, 0, seed, s, g, bad)
        deadline = t0 + float(time_limit) if time_limit is not None else float("inf")
        if self._at_scale():
            from .corridor import coarse_to_fine

            raw = coarse_to_fine(self, s, g, rng=rng, deadline=deadline,
                                 max_iterations=max_iterations)
        else:
            raw = self._solve(s, g, rng=rng, deadline=deadline, max_iterations=max_iterations)
        if compile_s > 0:
            raw.stats = {**raw.stats, "compile_s": compile_s}
        if raw.status is not PlanStatus.SOLVED:
            return self._result(raw.status, None, t0, q0, raw.iterations, seed, s, g,
                                raw.message or f"{self.name}: {raw.status.value}",
                                raw.kernel_queries, raw.stats)
        path = np.array(raw.path, dtype=np.float64, copy=True).reshape(-1, 3)
        path[0], path[-1] = s, g  # start and goal included exactly
        self.verify(path)
        return self._result(PlanStatus.SOLVED, path, t0, q0, raw.iterations, seed, s, g,
                            raw.message, raw.kernel_queries, raw.stats)

    def verify(self, path: np.ndarray) -> None:
        """Raise :class:`UnsafePathError` unless every segment of ``path`` is collision-free."""
        if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.isfinite(path).all():
            raise UnsafePathError(f"{self.name} returned a malformed path of shape {path.shape}")
        # verification is octopilot's guarantee, not the planner's work: not counted as queries
        ok = self.checker.segments_free(path[:-1], path[1:], count=False)
        if not ok.all():
            i = int(np.argmin(ok))
            raise UnsafePathError(
                f"{self.name} returned a path whose segment {i} "
                f"({path[i].round(3).tolist()} -> {path[i + 1].round(3).tolist()}) is not "
                f"collision-free for radius {self.checker.radius:g} m (planner bug)"
            )

    def _endpoint_problem(self, p: np.ndarray, what: str) -> str:
        chk = self.checker
        if not chk.map.contains(p):
            b = chk.map.bounds
            return (f"{what} {p.round(3).tolist()} is outside the bounds "
                    f"x {b[0, 0]:g}..{b[1, 0]:g}, y {b[0, 1]:g}..{b[1, 1]:g}, "
                    f"z {b[0, 2]:g}..{b[1, 2]:g}")
        if not chk.point_free(p, count=False):
            c = float(chk.clearance(p.reshape(1, 3))[0])
            return (f"{what} {p.round(3).tolist()} is in collision for radius {chk.radius:g} m "
                    f"(clearance {c:.3f} m)")
        return ""

    def _result(self, status, path, t0, q0, iterations, seed, s, g, message="",
                kernel_queries=0, stats=None) -> PlanResult:
        if path is None:
            path = np.zeros((0, 3))
            length = float("inf")
        else:
            length = path_length(path)
        path.setflags(write=False)
        s.setflags(write=False)
        g.setflags(write=False)
        return PlanResult(
            status=status,
            path=path,
            length=length,
            time_s=time.perf_counter() - t0,
            map_queries=int(self.checker.queries - q0 + kernel_queries),
            iterations=int(iterations),
            seed=seed if not isinstance(seed, np.random.Generator) else None,
            planner=self.name,
            options=dict(self.options),
            start=s,
            goal=g,
            message=message,
            stats=dict(stats or {}),
        )


_REGISTRY: dict[str, Callable[..., Planner]] = {}
#: (planner class, options, array kinds) already compiled in this process
_PREPARED: set[tuple] = set()


def _array_kinds(obj: Any) -> Any:
    """What numba's typing sees of a (nested tuple of) arrays and scalars; a named tuple (a
    :class:`~octopilot._geom.Geom` or ``SparseGeom``) as ``(its class name, its fields' kinds)``."""
    if isinstance(obj, np.ndarray):
        return ("array", obj.dtype.str, obj.ndim, bool(obj.flags.writeable),
                bool(obj.flags.c_contiguous))
    if isinstance(obj, tuple):
        inner = tuple(_array_kinds(o) for o in obj)
        return (type(obj).__name__, inner) if hasattr(obj, "_fields") else inner
    return type(obj).__name__


def _match_kinds(warm: Any, kinds: Any) -> None:
    """Make ``warm``'s arrays read-only where ``kinds`` (of :func:`_array_kinds`) says the real
    ones are (numba types them apart)."""
    if isinstance(warm, np.ndarray) and isinstance(kinds, tuple) and kinds[:1] == ("array",):
        if not kinds[3] and warm.flags.writeable:
            warm.setflags(write=False)
    elif hasattr(warm, "_fields") and isinstance(kinds, tuple) and len(kinds) == 2 \
            and kinds[0] == type(warm).__name__:
        _match_kinds(tuple(warm), kinds[1])
    elif isinstance(warm, tuple) and isinstance(kinds, tuple):
        for w, k in zip(warm, kinds, strict=False):
            _match_kinds(w, k)


def _warmup_problem(checker: CollisionChecker) -> tuple[CollisionChecker, np.ndarray,
                                                         np.ndarray]:
    """A small map at the checker's resolution with a wall and a way around it (every kernel
    of a planner runs on it), a checker of the same radius whose arrays are of the same kinds,
    and a query around the wall."""
    return _warmup_for(float(checker.map.resolution), float(checker.radius),
                       checker.map.unknown, _array_kinds(checker.geom))


def _warmup_for(res: float, radius: float, unknown: str,
                kinds: Any) -> tuple[CollisionChecker, np.ndarray, np.ndarray]:
    """:func:`_warmup_problem` from figures a helper process is given."""
    from ..occupancy import OccupancyMap

    # numba types the kernels by their arrays, not by the radius: a modest one keeps the
    # map small whatever radius (plus flight margin) the real checker has
    r = min(float(radius), 0.5)
    unit = max(r, 4.0 * res)
    bounds = (0.0, 10 * unit, 0.0, 7 * unit, 0.0, 6 * unit)
    wall = (4.5 * unit, 5.5 * unit, 0.0, 3.5 * unit, 0.0, 6 * unit)
    m = OccupancyMap.from_boxes([wall], resolution=res, bounds=bounds, unknown=unknown)
    if isinstance(kinds, tuple) and kinds[:1] == ("SparseGeom",):
        # a sparse map's kernels are typed apart from a dense one's: warming a dense map for
        # a sparse checker compiled every kernel once more, for arrays no solve passes (its
        # fields made read-only by position), and left the sparse ones to the first solve
        from ..sparse import SparseMap

        m = SparseMap.from_occupancy(m, radius=r)
    chk = CollisionChecker(m, r)
    _match_kinds(chk.geom, kinds)
    return chk, np.array([1.5, 1.5, 3.0]) * unit, np.array([8.5, 1.5, 3.0]) * unit


def warmup_detour(chk: CollisionChecker, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """A free path round the wall of :func:`_warmup_for`'s problem (for its radius), for a
    planner's share of a compile in two processes to post-process."""
    unit = float(chk.map.bounds[1, 0] - chk.map.bounds[0, 0]) / 10.0
    return np.array([start, [4.0 * unit, 5.5 * unit, start[2]],
                     [6.0 * unit, 5.5 * unit, start[2]], goal])


def register_planner(name: str) -> Callable[[type[Planner]], type[Planner]]:
    """Class decorator: make a planner available under ``name`` to the CLI, bench and flight."""

    def deco(cls: type[Planner]) -> type[Planner]:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def register_planner_factory(name: str, factory: Callable[..., Planner]) -> None:
    """Register a factory ``(checker, **options) -> Planner`` (for planners found at run time)."""
    _REGISTRY[name] = factory


def available_planners() -> list[str]:
    """Names of every registered planner, sorted."""
    from . import _load_all

    _load_all()
    return sorted(_REGISTRY)


def get_planner(name: str) -> Callable[..., Planner]:
    from . import _load_all

    _load_all()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownPlannerError(
            f"unknown planner {name!r}; available: {', '.join(sorted(_REGISTRY))}"
        ) from None


def make_planner(name: str, checker: CollisionChecker, **options: Any) -> Planner:
    """Build the planner registered as ``name`` on ``checker`` with ``options``."""
    factory = get_planner(name)
    try:
        return factory(checker, **options)
    except TypeError as exc:  # unknown option names
        raise InputError(f"planner {name!r}: {exc}") from exc


def plan(
    occupancy: Any,
    start: object,
    goal: object,
    *,
    planner: str = "thetastar",
    radius: float = 0.4,
    seed: int | None = None,
    time_limit: float | None = None,
    max_iterations: int | None = None,
    **options: Any,
) -> PlanResult:
    """Plan a verified collision-free path or raise (``NoPathError``, ``InvalidStartError``...).

    ``occupancy`` is an :class:`~octopilot.occupancy.OccupancyMap` or a
    :class:`CollisionChecker` (whose radius then wins).
    """
    if isinstance(occupancy, CollisionChecker):
        checker = occupancy
    else:
        checker = CollisionChecker(occupancy, radius)
    p = make_planner(planner, checker, **options)
    res = p.solve(start, goal, seed=seed, time_limit=time_limit, max_iterations=max_iterations)
    return res.raise_for_status()
