"""OMPL's asymptotically optimal planners on octopilot's map and collision checker.

When the Open Motion Planning Library's Python bindings are importable (``pip install ompl``,
the ``bench`` extra), this module registers three planners that behave like any other
octopilot planner (same call shape, same :class:`~octopilot.planners.base.PlanResult`, same
re-verification of the returned path):

``ompl:RRTstar``
    RRT* (Karaman & Frazzoli, "Sampling-based algorithms for optimal motion planning",
    IJRR 30(7), 2011).
``ompl:InformedRRTstar``
    Informed RRT* (Gammell, Srinivasa & Barfoot, "Informed RRT*: Optimal sampling-based path
    planning focused via direct sampling of an admissible ellipsoidal heuristic", IROS 2014).
``ompl:BITstar``
    Batch Informed Trees (Gammell, Srinivasa & Barfoot, "Batch Informed Trees (BIT*):
    Sampling-based optimal planning via the heuristically guided search of implicit random
    geometric graphs", ICRA 2015).

Without OMPL the module imports cleanly and registers nothing, so octopilot works as before.

How the problem is handed to OMPL
---------------------------------
- State space: :math:`\\mathbb{R}^3` bounded by the map's planning bounds (``map.bounds``).
- State validity: :meth:`CollisionChecker.point_free` (radius and unknown-cell policy included).
- Motion validity: a :class:`ompl.base.MotionValidator` that calls
  :meth:`CollisionChecker.segment_free`, so OMPL uses octopilot's exact swept-sphere test instead
  of sampling states along the motion at its discrete resolution. OMPL therefore cannot accept a
  segment that octopilot's verification would reject.
- Objective: path length (:class:`ompl.base.PathLengthOptimizationObjective`).
- Every map query goes through the checker, so ``PlanResult.map_queries`` counts them like for
  octopilot's own planners.
- The solution path is returned as OMPL produced it (no simplification, no interpolation).
  Only an *exact* solution counts: when OMPL ends with an approximate solution or none, the
  status is ``TIMEOUT`` (the time or iteration budget ran out; a sampling planner cannot prove
  that no path exists) or ``NO_PATH`` (OMPL reported the problem infeasible or failed).
- Cost: every check is a call from OMPL's C++ back into Python (about 10 us of overhead on top
  of the check itself), so these planners make some 10^4 to 10^5 checks per second, far fewer
  than OMPL with a C++ checker. On the test zone, Informed RRT* with OMPL's default range spends
  most of its time inside ``segment_free`` (long edges); BIT* mostly in its own bookkeeping.
  OMPL tests its termination condition between steps, so a solve can overrun its time limit
  by the length of one step (a BIT* batch, typically well under a second).

Determinism
-----------
OMPL draws every random number from ``ompl::RNG`` instances whose seeds come from one
process-wide seed generator. Before each solve this module re-seeds that generator
(``ompl.util.RNG.setSeed``) with a value drawn from the solve's ``seed`` and then builds the
state space, problem and planner afresh, so the planner's generators are created in the same
order from the same seeds. What this gives:

- same ``seed`` and a run stopped by ``max_iterations`` (not by time): bit-identical paths,
  in the same process and across processes with the same OMPL build;
- same ``seed`` and a run stopped by the time limit: the same sample sequence, but how far
  along it the planner gets depends on machine speed and load, so paths differ;
- ``seed=None``: a fresh OMPL seed from entropy on every solve.

The generator is global to the process: concurrent OMPL solves in several threads (of
octopilot or of other code) break the guarantee. OMPL logs an error whenever the seed is
changed after the first random number was drawn; the re-seeding still takes effect (checked by
``tests/test_ompl_planners.py``), and the message is silenced around the call.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np

from .._validate import as_positive
from ..collision import CollisionChecker
from ..errors import InputError
from .base import Planner, PlanStatus, RawPlan, register_planner

try:  # the optional "bench" extra
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou
except ImportError:  # pragma: no cover - exercised only where OMPL is absent
    ob = og = ou = None

__all__ = ["HAVE_OMPL", "OmplPlanner", "OmplRRTstar", "OmplInformedRRTstar", "OmplBITstar"]

#: whether OMPL's Python bindings could be imported (then the ``ompl:*`` planners exist)
HAVE_OMPL: bool = ob is not None

# OMPL seeds must be in 1 .. 2**32 - 1 (0 is rejected); stay below 2**31 for signed bindings.
_MAX_OMPL_SEED = 2**31 - 1


@contextlib.contextmanager
def _ompl_log_level(level: Any) -> Iterator[None]:
    """Lower OMPL's console output to ``level`` for the block, unless it is already quieter.

    OMPL's default level in the wheels prints several Info/Debug lines per solve, which would
    flood the CLI and benchmark output; the caller's own setting is restored afterwards.
    """
    previous = ou.getLogLevel()
    if previous.value < level.value:
        ou.setLogLevel(level)
    try:
        yield
    finally:
        ou.setLogLevel(previous)


def _seed_ompl(seed: int) -> None:
    """Re-seed OMPL's process-wide seed generator (see the module docstring)."""
    # OMPL reports an error when seeds were already drawn, yet still re-seeds the generator.
    with _ompl_log_level(ou.LOG_NONE):
        ou.RNG.setSeed(int(seed))


_MOTION_VALIDATOR_CLASS: type | None = None


def _motion_validator_class() -> type:
    """The :class:`ompl.base.MotionValidator` subclass that asks octopilot's checker.

    Built once: nanobind creates a new bound type for every Python subclass, so defining the
    class per solve would pile up types.
    """
    global _MOTION_VALIDATOR_CLASS
    if _MOTION_VALIDATOR_CLASS is None:

        class _CheckerMotionValidator(ob.MotionValidator):
            """Exact swept-sphere motion test through :meth:`CollisionChecker.segment_free`."""

            def __init__(self, si: Any, checker: CollisionChecker) -> None:
                super().__init__(si)
                self._segment_free = checker.segment_free
                self.checked = 0

            def checkMotion(self, s1: Any, s2: Any) -> bool:  # the name OMPL calls
                self.checked += 1
                return bool(self._segment_free((s1[0], s1[1], s1[2]), (s2[0], s2[1], s2[2])))

        _MOTION_VALIDATOR_CLASS = _CheckerMotionValidator
    return _MOTION_VALIDATOR_CLASS


def _positive_float(value: object, name: str, planner: str) -> float:
    return as_positive(value, f"{planner}: {name}")


class OmplPlanner(Planner):
    """An OMPL geometric planner solving octopilot queries (base of the ``ompl:*`` planners).

    Parameters
    ----------
    checker : CollisionChecker
        Map, radius and bounds; OMPL's state and motion validity both come from it.
    time_limit : float, default 2.0
        Seconds of OMPL solve time. The ``time_limit`` given to :meth:`solve` also caps it
        (OMPL then gets whatever remains of that deadline).
    range : float, optional
        Longest edge the tree grows in one step, metres (RRT* family only); by default OMPL
        picks 20 % of the bounds' diagonal.

    Notes
    -----
    The planner builds a fresh OMPL problem for every query (see the module docstring for why
    that is needed for reproducible seeds). ``PlanResult.iterations`` is OMPL's iteration count;
    ``PlanResult.stats`` holds ``ompl_status``, ``ompl_seed``, ``ompl_time_s`` (time spent in
    OMPL's ``solve``), ``time_budget_s``, ``motion_checks``, ``states`` and, when OMPL found only
    an approximate solution, ``approximate_gap_m`` (its distance to the goal).

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> from octopilot.collision import CollisionChecker
    >>> from octopilot.planners import make_planner
    >>> wall = [(4.5, 5.5, 0, 4, 0, 3), (4.5, 5.5, 6, 10, 0, 3)]  # a door at y 4..6
    >>> m = OccupancyMap.from_boxes(wall, resolution=0.1, bounds=(0, 10, 0, 10, 0, 3))
    >>> planner = make_planner("ompl:BITstar", CollisionChecker(m, 0.3), time_limit=0.5)
    >>> result = planner.solve((1, 1, 1.5), (9, 9, 1.5), seed=1)
    >>> result.status.value, bool(result.length < 13)
    ('solved', True)
    """

    randomized: ClassVar[bool] = True
    #: name of the class in ``ompl.geometric``
    _ompl_class: ClassVar[str] = ""
    #: whether the OMPL planner has a steering range (``setRange``)
    _has_range: ClassVar[bool] = False

    def __init__(
        self,
        checker: CollisionChecker,
        *,
        time_limit: float = 2.0,
        range: float | None = None,  # OMPL's parameter name, hence the shadowed builtin
    ) -> None:
        if not HAVE_OMPL:  # pragma: no cover - the classes are registered only with OMPL
            raise InputError(f"{self.name} needs OMPL's Python bindings: pip install ompl")
        time_limit = _positive_float(time_limit, "time_limit", self.name)
        if range is not None:
            if not self._has_range:
                raise InputError(f"{self.name} has no range option (it is not a tree-growing "
                                 "planner); leave range unset")
            range = _positive_float(range, "range", self.name)
        super().__init__(checker, time_limit=time_limit, range=range)
        self.time_limit = time_limit
        self.range = range

    # -- one query ---------------------------------------------------------------------------
    def _solve(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        *,
        rng: np.random.Generator,
        deadline: float,
        max_iterations: int | None,
    ) -> RawPlan:
        budget = min(self.time_limit, deadline - time.perf_counter())
        ompl_seed = int(rng.integers(1, _MAX_OMPL_SEED, endpoint=True))
        stats: dict[str, Any] = {"ompl_seed": ompl_seed, "time_budget_s": max(budget, 0.0)}
        if budget <= 0:
            return RawPlan(PlanStatus.TIMEOUT, message=f"{self.name}: no time left before "
                           "the deadline", stats=stats)
        if np.array_equal(start, goal):
            # Nothing to plan (the base class checked the point is free), and OMPL's informed
            # samplers raise on the degenerate ellipsoid of a zero start-goal distance.
            stats["ompl_status"] = "not called: start equals goal"
            return RawPlan(PlanStatus.SOLVED, path=np.vstack([start, goal]), stats=stats)

        _seed_ompl(ompl_seed)  # before any OMPL object that owns a random generator exists
        checker = self.checker
        bounds = checker.map.bounds
        space = ob.RealVectorStateSpace(3)
        rv_bounds = ob.RealVectorBounds(3)
        for axis in range(3):
            rv_bounds.setLow(axis, float(bounds[0, axis]))
            rv_bounds.setHigh(axis, float(bounds[1, axis]))
        space.setBounds(rv_bounds)

        si = ob.SpaceInformation(space)
        point_free = checker.point_free
        si.setStateValidityChecker(lambda s: bool(point_free((s[0], s[1], s[2]))))
        validator = _motion_validator_class()(si, checker)
        si.setMotionValidator(validator)
        si.setup()

        s_state = space.allocState()
        g_state = space.allocState()
        for axis in range(3):
            s_state[axis] = float(start[axis])
            g_state[axis] = float(goal[axis])
        pdef = ob.ProblemDefinition(si)
        pdef.setStartAndGoalStates(s_state, g_state)
        pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))

        planner = getattr(og, self._ompl_class)(si)
        if self.range is not None:
            planner.setRange(self.range)
        planner.setProblemDefinition(pdef)

        with _ompl_log_level(ou.LOG_ERROR):
            planner.setup()
            ptc = ob.timedPlannerTerminationCondition(budget)
            if max_iterations is not None:
                limit = int(max_iterations)
                ptc = ob.plannerOrTerminationCondition(
                    ptc, ob.PlannerTerminationCondition(lambda: planner.numIterations() >= limit)
                )
            t0 = time.perf_counter()
            status = planner.solve(ptc)
            stats["ompl_time_s"] = time.perf_counter() - t0

        code = status.getStatus()
        stats["ompl_status"] = status.asString()
        stats["motion_checks"] = validator.checked
        iterations = int(planner.numIterations())
        if pdef.hasExactSolution():
            states = pdef.getSolutionPath().getStates()
            path = np.array([[st[0], st[1], st[2]] for st in states], dtype=np.float64)
            stats["states"] = len(path)
            if len(path) == 1:  # start already satisfies the goal: a zero-length segment
                path = np.vstack([path, goal])
            return RawPlan(PlanStatus.SOLVED, path=path, iterations=iterations, stats=stats)

        if pdef.hasApproximateSolution():
            stats["approximate_gap_m"] = float(pdef.getSolutionDifference())
        if code in (ob.PlannerStatus.TIMEOUT, ob.PlannerStatus.APPROXIMATE_SOLUTION):
            why = f"{self.name}: no exact solution within {budget:.3g} s"
            if max_iterations is not None:
                why += f" / {int(max_iterations)} iterations"
            if "approximate_gap_m" in stats:
                why += f" (best approximate path ends {stats['approximate_gap_m']:.3f} m " \
                       "from the goal)"
            return RawPlan(PlanStatus.TIMEOUT, iterations=iterations, message=why, stats=stats)
        if code == ob.PlannerStatus.INVALID_START:
            return RawPlan(PlanStatus.INVALID_START, iterations=iterations, stats=stats,
                           message=f"{self.name}: OMPL rejected the start state")
        if code == ob.PlannerStatus.INVALID_GOAL:
            return RawPlan(PlanStatus.INVALID_GOAL, iterations=iterations, stats=stats,
                           message=f"{self.name}: OMPL rejected the goal state")
        return RawPlan(PlanStatus.NO_PATH, iterations=iterations, stats=stats,
                       message=f"{self.name}: OMPL ended with status {status.asString()!r}")


class OmplRRTstar(OmplPlanner):
    """OMPL's RRT* (Karaman & Frazzoli 2011); see :class:`OmplPlanner` for the options."""

    _ompl_class = "RRTstar"
    _has_range = True


class OmplInformedRRTstar(OmplPlanner):
    """OMPL's Informed RRT* (Gammell et al. 2014); see :class:`OmplPlanner` for the options."""

    _ompl_class = "InformedRRTstar"
    _has_range = True


class OmplBITstar(OmplPlanner):
    """OMPL's BIT* (Gammell et al. 2015); see :class:`OmplPlanner` (no ``range`` option)."""

    _ompl_class = "BITstar"
    _has_range = False


if HAVE_OMPL:
    for _cls in (OmplRRTstar, OmplInformedRRTstar, OmplBITstar):
        register_planner(f"ompl:{_cls._ompl_class}")(_cls)
    del _cls
