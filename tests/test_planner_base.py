"""The planner interface: caller data untouched, results frozen, registry errors."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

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


# -- compilation happens before the clock --------------------------------------------------------

def _signatures():
    import numba

    from octopilot import collision, postprocess
    from octopilot.planners import _grid_kernels, _tree_kernels

    out = {}
    for mod in (_grid_kernels, _tree_kernels, collision, postprocess):
        for name, obj in vars(mod).items():
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                out[f"{mod.__name__}.{name}"] = len(obj.signatures)
    return out


@pytest.mark.parametrize("layout", ["dense", "sparse"])
@pytest.mark.parametrize("name", ["thetastar", "astar", "rrtstar"])
def test_prepare_compiles_everything_a_solve_runs(name, layout, tmp_path, monkeypatch):
    """On a dense map and on a sparse one (whose kernels numba types apart: the warm-up of
    a sparse map had been a dense one, which compiled kernels no solve ran)."""
    from octopilot.occupancy import OccupancyMap
    from octopilot.planners import base
    from octopilot.sparse import SparseMap

    if name not in available_planners():
        pytest.skip(f"{name} not registered")
    monkeypatch.setattr(base, "_PREPARED", set())
    # a map read from a file, as the CLI reads one: its arrays' kinds are the real ones
    m = OccupancyMap.from_boxes([(2, 2.4, -1, 1.5, 0, 2), (4, 4.3, -1.5, 1, 0, 2)],
                                resolution=0.1, bounds=[0, 6, -1.5, 1.5, 0, 2])
    m = OccupancyMap.load(m.save(tmp_path / "m.npz"))
    if layout == "sparse":
        m = SparseMap.from_occupancy(m, radius=0.3)
    planner = make_planner(name, CollisionChecker(m, 0.3))
    took = planner.prepare()
    assert took > 0 and planner.prepare() == 0.0  # once per process and array kinds
    before = _signatures()
    res = planner.solve([0.5, 0, 1], [5.5, 0, 1], seed=1)
    assert res, res.message
    assert _signatures() == before  # the timed solve compiled nothing
    assert "compile_s" not in res.stats


def test_first_solve_reports_its_compile_time_apart(monkeypatch):
    from octopilot.occupancy import OccupancyMap
    from octopilot.planners import base

    monkeypatch.setattr(base, "_PREPARED", set())
    m = OccupancyMap.from_boxes([(2, 2.4, -1, 1.5, 0, 2)], resolution=0.1,
                                bounds=[0, 4, -1.5, 1.5, 0, 2])
    p = make_planner("thetastar", CollisionChecker(m, 0.3))
    first = p.solve([0.5, 0, 1], [3.5, 0, 1])
    second = p.solve([0.5, 0, 1], [3.5, 0, 1])
    assert first.stats["compile_s"] > 0 and "compile_s" not in second.stats
    assert p.kernels_cached()  # numba's cache holds them now


def test_a_cold_compile_shares_the_work_with_a_helper_process(tmp_path):
    """On a new machine (a fresh cache), thetastar's search kernels are compiled by the helper
    process and loaded here; the kernels of its split (the coarse heuristic) are compiled here.
    Numba's own cache counters tell which."""
    code = """
import json, numpy as np
from octopilot.occupancy import OccupancyMap
from octopilot.collision import CollisionChecker
from octopilot.planners import make_planner, _grid_kernels as K, _compile
m = OccupancyMap.from_boxes([(2, 2.4, -1, 1.5, 0, 2)], resolution=0.1,
                            bounds=[0, 4, -1.5, 1.5, 0, 2])
p = make_planner("thetastar", CollisionChecker(m, 0.3))
assert _compile.usable() and not p.kernels_cached()
p.prepare()
r = p.solve([0.5, 0, 1], [3.5, 0, 1])
count = lambda d: (sum(d._cache_hits.values()), sum(d._cache_misses.values()))
print(json.dumps({"solved": bool(r), "compile_s": r.stats.get("compile_s", 0),
                  "search": count(K.grid_search_nb), "coarse": count(K.coarse_dijkstra_nb)}))
"""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_OPT")}
    env["OCTOPILOT_CACHE"] = str(tmp_path)
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: no helper process")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["solved"]
    assert got["search"] == [1, 0], got  # loaded: the helper compiled it
    assert got["coarse"] == [0, 1], got  # compiled here, while the helper searched


def test_a_helper_started_before_the_map_is_read_serves_the_default_options(tmp_path):
    """plan starts the compile helper on the warm-up problem of the default options before it
    reads the map; the planner's prepare takes that helper when its options are the defaults
    and starts another for other options (the first is stopped)."""
    from octopilot.occupancy import OccupancyMap
    from octopilot.planners import _compile
    from octopilot.planners.base import _array_kinds

    if not _compile.usable():
        pytest.skip("one core or no numba cache folder: no helper process")
    m = OccupancyMap.from_boxes([(2, 2.4, -1, 1.5, 0, 2)], resolution=0.1,
                                bounds=[0, 4, -1.5, 1.5, 0, 2])
    chk = CollisionChecker(m, 0.3)
    job = {"planner": "thetastar", "options": None, "resolution": 0.1, "radius": 0.3,
           "unknown": "free", "kinds": _array_kinds(chk.geom)}
    early = _compile.Helper()
    early.send({**job, "resolution": None, "kinds": None})  # as prestart sends it
    _compile._pending = early
    try:
        assert _compile.take(job) is early  # the map's resolution and arrays do not matter
        assert early.wait(120)  # it solved its warm-up problem (from the cache, here)
        _compile._pending = early
        other = _compile.take({**job, "options": {"weight": 2.0, "coarse": 4, "refine": True}})
        assert other is not None and other is not early and other.job["options"]["weight"] == 2.0
        assert other.proc.pid != early.proc.pid and other.wait(120)
        other.close()
    finally:
        _compile._pending = None
        early.close()
