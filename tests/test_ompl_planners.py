"""OMPL's planners through octopilot's interface, on real maps and the real collision checker."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("ompl", reason="OMPL's Python bindings are not installed (extra 'bench')")

from octopilot.collision import CollisionChecker, segment_min_distance_naive  # noqa: E402
from octopilot.errors import InputError, PlanningTimeoutError  # noqa: E402
from octopilot.occupancy import OccupancyMap  # noqa: E402
from octopilot.planners import PlanStatus, available_planners, make_planner  # noqa: E402

OMPL_PLANNERS = ["ompl:RRTstar", "ompl:InformedRRTstar", "ompl:BITstar"]
RADIUS = 0.3
BOUNDS = (0, 10, 0, 10, 0, 3)
# A wall across x = 4.5..5.5 with one door at y 4..6, z 0.5..2.5; start and goal sit on either
# side of the wall, so the straight line between them is blocked and every path uses the door.
WALL = [
    (4.5, 5.5, 0, 4, 0, 3),
    (4.5, 5.5, 6, 10, 0, 3),
    (4.5, 5.5, 4, 6, 0, 0.5),
    (4.5, 5.5, 4, 6, 2.5, 3),
]
START, GOAL = (1.0, 1.0, 1.5), (9.0, 1.0, 1.5)
# Solving tests stop on an iteration budget (with a time limit far above what it needs), so a
# loaded machine cannot turn them into timeouts and the seeded runs are reproducible.
ITERATIONS = 3000


@pytest.fixture(scope="module")
def door_checker() -> CollisionChecker:
    m = OccupancyMap.from_boxes(WALL, resolution=0.1, bounds=BOUNDS)
    return CollisionChecker(m, RADIUS)


@pytest.fixture(scope="module")
def closed_checker() -> CollisionChecker:
    m = OccupancyMap.from_boxes([(4.5, 5.5, 0, 10, 0, 3)], resolution=0.1, bounds=BOUNDS)
    return CollisionChecker(m, RADIUS)


def _door_crossings(path: np.ndarray) -> list[np.ndarray]:
    """Points where the path crosses the wall's mid-plane x = 5."""
    out = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        if (a[0] - 5.0) * (b[0] - 5.0) <= 0 and a[0] != b[0]:
            t = (5.0 - a[0]) / (b[0] - a[0])
            out.append(a + t * (b - a))
    return out


def test_registered():
    names = available_planners()
    for name in OMPL_PLANNERS:
        assert name in names


@pytest.mark.parametrize("name", OMPL_PLANNERS)
def test_solves_wall_with_door(name, door_checker):
    planner = make_planner(name, door_checker, time_limit=60.0)
    res = planner.solve(START, GOAL, seed=3, max_iterations=ITERATIONS)
    assert res.status is PlanStatus.SOLVED, res.message
    assert res.stats["ompl_status"] == "Exact solution"
    assert res.planner == name and res.seed == 3
    path = res.path
    np.testing.assert_array_equal(path[0], START)
    np.testing.assert_allclose(path[-1], GOAL, atol=1e-9)
    # collision-free for the radius, checked independently of the planner's own checks: by the
    # checker, and by the brute-force distance to every blocked cube
    assert door_checker.segments_free(path[:-1], path[1:], count=False).all()
    for a, b in zip(path[:-1], path[1:], strict=True):
        lower, _ = segment_min_distance_naive(door_checker.map, a, b)
        assert lower >= RADIUS - 0.01
    crossings = _door_crossings(path)
    assert len(crossings) >= 1
    for c in crossings:
        assert 4.0 + RADIUS - 1e-6 <= c[1] <= 6.0 - RADIUS + 1e-6
        assert 0.5 + RADIUS - 1e-6 <= c[2] <= 2.5 - RADIUS + 1e-6
    straight = float(np.linalg.norm(np.subtract(GOAL, START)))
    assert res.length > straight
    # the length the result reports is the length of the returned polyline
    assert res.length == pytest.approx(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@pytest.mark.parametrize("name", OMPL_PLANNERS)
def test_every_query_goes_through_the_checker(name, door_checker):
    door_checker.reset_counts()
    res = make_planner(name, door_checker, time_limit=60.0).solve(
        START, GOAL, seed=5, max_iterations=1000)
    # every motion OMPL checked was a segment_free query of octopilot's exact checker
    assert res.stats["motion_checks"] > 0
    assert door_checker.segment_queries == res.stats["motion_checks"]
    assert res.map_queries == door_checker.queries
    assert res.iterations > 0


@pytest.mark.parametrize("name", OMPL_PLANNERS)
def test_time_limit_ends_in_timeout(name, closed_checker):
    planner = make_planner(name, closed_checker, time_limit=0.2)
    res = planner.solve(START, GOAL, seed=1)
    assert res.status is PlanStatus.TIMEOUT
    # OMPL itself stopped on the time limit: no exact solution, at most an approximate one
    assert res.stats["ompl_status"] in ("Timeout", "Approximate solution")
    assert res.stats["time_budget_s"] == pytest.approx(0.2)
    assert "no exact solution within 0.2 s" in res.message
    assert len(res.path) == 0 and res.length == float("inf")
    with pytest.raises(PlanningTimeoutError):
        res.raise_for_status()


def test_solve_deadline_caps_the_ompl_time(closed_checker):
    planner = make_planner("ompl:BITstar", closed_checker, time_limit=30.0)
    res = planner.solve(START, GOAL, seed=1, time_limit=0.1)
    assert res.status is PlanStatus.TIMEOUT
    assert 0 < res.stats["time_budget_s"] <= 0.1


@pytest.mark.parametrize("name", OMPL_PLANNERS)
def test_max_iterations_and_seed_reproduce(name, door_checker):
    planner = make_planner(name, door_checker, time_limit=60.0)
    a = planner.solve(START, GOAL, seed=11, max_iterations=1500)
    b = planner.solve(START, GOAL, seed=11, max_iterations=1500)
    c = planner.solve(START, GOAL, seed=12, max_iterations=1500)
    assert a and b and c
    assert a.iterations == b.iterations == 1500
    assert a.stats["ompl_seed"] == b.stats["ompl_seed"] != c.stats["ompl_seed"]
    np.testing.assert_array_equal(a.path, b.path)  # OMPL's global RNG re-seeded per solve
    assert a.path.shape != c.path.shape or not np.array_equal(a.path, c.path)


def test_range_bounds_every_edge(door_checker):
    res = make_planner("ompl:RRTstar", door_checker, time_limit=60.0, range=0.75).solve(
        START, GOAL, seed=2, max_iterations=ITERATIONS)
    assert res, res.message
    assert res.options["range"] == 0.75
    edges = np.linalg.norm(np.diff(res.path, axis=0), axis=1)
    assert edges.max() <= 0.75 + 1e-9


def test_start_equal_goal(door_checker):
    res = make_planner("ompl:InformedRRTstar", door_checker).solve(START, START, seed=0)
    assert res and res.length == 0.0 and res.path.shape == (2, 3)


def test_invalid_start_is_a_status(door_checker):
    res = make_planner("ompl:BITstar", door_checker).solve((5.0, 1.0, 1.5), GOAL, seed=0)
    assert res.status is PlanStatus.INVALID_START


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("ompl:RRTstar", {"time_limit": 0}, "time_limit must be > 0"),
        ("ompl:RRTstar", {"time_limit": float("nan")}, "time_limit must be > 0"),
        ("ompl:InformedRRTstar", {"time_limit": "soon"}, "time_limit must be a number"),
        ("ompl:RRTstar", {"range": -1.0}, "range must be > 0"),
        ("ompl:BITstar", {"range": 1.0}, "has no range option"),
        ("ompl:BITstar", {"samples": 100}, "samples"),
    ],
)
def test_bad_options(name, options, match, door_checker):
    with pytest.raises(InputError, match=match):
        make_planner(name, door_checker, **options)


def test_without_ompl_nothing_is_registered():
    # A fresh interpreter in which importing ompl fails: octopilot still imports and plans,
    # and no ompl:* planner is registered.
    code = (
        "import sys; sys.modules['ompl'] = None\n"
        "from octopilot.planners import available_planners\n"
        "names = available_planners()\n"
        "assert not any(n.startswith('ompl:') for n in names), names\n"
        "from octopilot.planners import ompl_planners\n"
        "assert not ompl_planners.HAVE_OMPL\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_seeded_path_is_the_same_in_a_fresh_process(door_checker):
    # The documented guarantee: same seed + iteration budget -> the same path in any process
    # (OMPL's seed generator is global, so a fresh interpreter is the real test).
    res = make_planner("ompl:RRTstar", door_checker, time_limit=60.0).solve(
        START, GOAL, seed=4, max_iterations=800)
    assert res
    code = (
        "from octopilot.collision import CollisionChecker\n"
        "from octopilot.occupancy import OccupancyMap\n"
        "from octopilot.planners import make_planner\n"
        f"m = OccupancyMap.from_boxes({WALL!r}, resolution=0.1, bounds={BOUNDS!r})\n"
        f"chk = CollisionChecker(m, {RADIUS!r})\n"
        f"r = make_planner('ompl:RRTstar', chk, time_limit=60.0).solve({START!r}, {GOAL!r}, "
        "seed=4, max_iterations=800)\n"
        "print(r.path.tobytes().hex())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    other = np.frombuffer(bytes.fromhex(out.stdout.strip()), dtype=np.float64).reshape(-1, 3)
    np.testing.assert_array_equal(other, res.path)
