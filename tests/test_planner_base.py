"""The planner interface: caller data untouched, results frozen, registry errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from octopilot import CollisionChecker, OccupancyMap, available_planners, make_planner, plan
from octopilot.errors import InvalidStartError, UnknownPlannerError


@pytest.fixture(scope="module")
def checker():
    m = OccupancyMap.from_boxes([(1.0, 1.2, -2, 0.5, 0, 2)], resolution=0.1,
                                bounds=[-1, 3, -2, 2, 0, 2])
    return CollisionChecker(m, 0.3)


def test_solve_leaves_caller_arrays_writable(checker):
    start, goal = np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    res = make_planner("astar", checker).solve(start, goal)
    assert res
    assert start.flags.writeable and goal.flags.writeable
    start[0] = 5.0  # the result keeps its own copy
    assert res.start[0] == 0.0
    with pytest.raises(ValueError):
        res.path[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.length = 0.0  # type: ignore[misc]


def test_every_registered_planner_has_the_same_call_shape(checker):
    for name in available_planners():
        opts = {"time_limit": 0.5} if name.startswith("ompl:") else {}
        res = make_planner(name, checker, **opts).solve([0, 0, 1], [2, 0, 1], seed=1,
                                                        time_limit=5.0)
        assert res.planner == name
        assert res.path.shape[1] == 3
        assert res or name.startswith("ompl:"), (name, res.status, res.message)
        if res:
            assert res.path[0].tolist() == [0, 0, 1] and res.path[-1].tolist() == [2, 0, 1]
            assert res.length >= 2.0 and res.map_queries > 0


def test_plan_raises_and_registry_errors(checker):
    with pytest.raises(InvalidStartError, match="in collision"):
        plan(checker, [1.1, 0, 1], [2, 0, 1], planner="astar")
    with pytest.raises(UnknownPlannerError, match="available"):
        make_planner("dijkstra-but-misspelt", checker)


@pytest.mark.parametrize("kw", [{"time_limit": 0}, {"time_limit": float("nan")},
                                {"time_limit": "1"}, {"max_iterations": 2.7},
                                {"max_iterations": True}, {"max_iterations": 0}])
def test_stopping_conditions_are_validated(checker, kw):
    from octopilot.errors import InputError

    with pytest.raises(InputError, match=next(iter(kw))):
        make_planner("astar", checker).solve([0, 0, 1], [2, 0, 1], **kw)
