"""The benchmark runner: every planner of a suite on every scenario, one JSONL record per run.

``results.jsonl`` in the output folder gets one flat JSON object per finished run, appended,
flushed and fsync'ed before the next run starts, so a crash or Ctrl-C loses at most the runs in
flight. ``resume=True`` skips the ``(scenario, planner, run)`` triples already recorded and
drops a truncated last line (a run killed while its record was being written).

Fairness: each process reads the map once, builds its planners before timing and warms every
planner up first (a tiny query around a wall, a short query on each real map, one iteration of
every scenario), so neither numba's compilation (or loading from its cache) nor a planner's
lazy per-map set-up is timed. Seeds come from one base seed through
:class:`numpy.random.SeedSequence` keyed by (planner, scenario, run), so a run's seed does not
depend on which other planners or scenarios are in the study; deterministic planners get
``seed = null``. A record's ``options`` are the planner's keyword options plus ``time_limit``
and ``max_iterations`` when the suite sets them.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import signal
import socket
import sys
import time
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OctopilotError, SuiteError
from .metrics import (
    min_clearance,
    path_length,
    relative_length,
    turn_angles_deg,
    waypoint_distances,
)
from .suite import PlannerSpec, Scenario, Suite, check_endpoints, check_planners

__all__ = ["BenchError", "BenchRun", "Task", "run_bench", "read_results", "run_seed",
           "machine_info", "RESULTS", "SUITE_JSON"]

RESULTS = "results.jsonl"
SUITE_JSON = "suite.json"

#: record keys, in the order they are written (the contract with ``bench/report.py``)
RECORD_KEYS = (
    "suite", "scenario", "planner", "options", "run", "seed", "status", "message", "time_s",
    "length", "straight", "rel_length", "turn_angles_deg", "waypoint_dists", "map_queries",
    "iterations", "min_clearance", "path", "start", "goal", "radius", "octopilot_version",
    "machine", "timestamp",
)


class BenchError(OctopilotError):
    """The benchmark cannot run as asked (output folder holds other results, corrupt records)."""


@dataclass(frozen=True)
class Task:
    """One run: planner ``planner`` on scenario ``scenario``, run index ``run``, with ``seed``."""

    scenario: str
    planner: str
    run: int
    seed: int | None

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.scenario, self.planner, self.run)


@dataclass(frozen=True)
class BenchRun:
    """What :func:`run_bench` did: where the records are and how many runs it made."""

    out_dir: Path
    results: Path
    suite: Suite
    map_path: Path
    total: int
    skipped: int
    completed: int
    elapsed_s: float
    #: what ran the runs: ``{"name": "serial" | "processes" | "ray", "workers": n, ...}``
    engine: Mapping[str, Any] = field(default_factory=dict)


def _stable_int(text: str) -> int:
    # crc32 is stable across processes and Python versions (hash() is salted)
    return zlib.crc32(text.encode("utf-8"))


def run_seed(base_seed: int, planner: str, scenario: str, run: int) -> int:
    """The seed of one run, derived from ``base_seed`` by ``SeedSequence`` (planner, scenario, run).

    Examples
    --------
    >>> run_seed(0, "rrtstar", "A", 0) == run_seed(0, "rrtstar", "A", 0)
    True
    >>> run_seed(0, "rrtstar", "A", 0) != run_seed(0, "rrtstar", "A", 1)
    True
    """
    ss = np.random.SeedSequence(int(base_seed),
                                spawn_key=(_stable_int(planner), _stable_int(scenario), int(run)))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def machine_info() -> dict[str, Any]:
    """Hostname, CPU model, core count, Python version and platform of this machine."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "hostname": socket.gethostname(),
        "cpu": cpu or platform.machine(),
        "cores": os.cpu_count() or 1,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def _version() -> str:
    from .. import __version__

    return str(__version__)


# -- reading records ------------------------------------------------------------------------------

def read_results(path: str | os.PathLike[str], *, repair: bool = False) -> list[dict[str, Any]]:
    """The records of a ``results.jsonl``; a truncated last line (killed run) is ignored.

    With ``repair=True`` that partial line is also cut from the file, so appending can go on.
    A malformed line anywhere else raises :class:`BenchError`.
    """
    p = Path(path)
    if not p.exists():
        return []
    data = p.read_bytes()
    lines = data.split(b"\n")
    # everything after the last newline is a record whose write did not finish
    complete, tail = lines[:-1], lines[-1]
    records = []
    for i, line in enumerate(complete, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise BenchError(f"{p}: line {i} is not a JSON record ({exc.msg})") from None
        except (ValueError, RecursionError) as exc:  # bad UTF-8, huge integers, deep nesting
            why = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
            raise BenchError(f"{p}: line {i} is not a JSON record ({why})") from None
        if not isinstance(rec, dict):
            raise BenchError(f"{p}: line {i} is not a JSON object")
        records.append(rec)
    if tail and repair:
        with p.open("r+b") as fh:
            fh.truncate(len(data) - len(tail))
    return records


# -- one process's view of the study --------------------------------------------------------------

@dataclass(frozen=True)
class _Job:
    """Everything a worker needs, picklable (sent once per worker)."""

    suite: Suite
    map_path: Path
    specs: tuple[PlannerSpec, ...]
    warmup: bool


def _bounds_key(b: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(b).ravel())


def _union_bounds(scenarios: Iterable[Scenario]) -> np.ndarray:
    """``(2, 3)`` bounds holding every scenario's bounds."""
    scs = list(scenarios)
    return np.stack([np.min([s.bounds[0] for s in scs], axis=0),
                     np.max([s.bounds[1] for s in scs], axis=0)])


def _warmup_map(radius: float, resolution: float) -> Any:
    """A small map (a wall with a way around it) that exercises every kernel of a planner."""
    from ..occupancy import OccupancyMap

    r = radius
    bounds = (0.0, 10 * r, 0.0, 7 * r, 0.0, 6 * r)
    wall = (4.5 * r, 5.5 * r, 0.0, 3.5 * r, 0.0, 6 * r)
    return OccupancyMap.from_boxes([wall], resolution=resolution, bounds=bounds)


def _nearby_free(checker: Any, start: np.ndarray) -> np.ndarray | None:
    """A point about a metre from ``start`` in free sight of it, or ``None``."""
    for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
              (0.5, 0, 0), (-0.5, 0, 0), (0, 0.5, 0), (0, -0.5, 0)):
        goal = np.asarray(start, dtype=np.float64) + d
        if (checker.map.contains(goal) and checker.point_free(goal, count=False)
                and checker.segment_free(start, goal, count=False)):
            return goal
    return None


class _Context:
    """Maps, checkers and planners of one process, built once and reused for every run."""

    def __init__(self, job: _Job) -> None:
        from ..collision import CollisionChecker
        from ..occupancy import OccupancyMap

        self.job = job
        suite = job.suite
        self.checkers: dict[tuple[float, ...], Any] = {}
        # read the file once over all scenarios' bounds, then crop (reading is the slow part)
        whole_bounds = _union_bounds(suite.scenarios)
        whole = OccupancyMap.from_octomap(job.map_path, bounds=whole_bounds, unknown=suite.unknown)
        for sc in suite.scenarios:
            k = _bounds_key(sc.bounds)
            if k not in self.checkers:
                same = np.array_equal(sc.bounds, whole_bounds)
                # a writable copy: numba compiles every kernel taking the checker's geometry
                # again for read-only arrays (the suite's are), which would land in a timed run
                m = whole if same else whole.cropped(np.array(sc.bounds))
                m.clearance_field  # noqa: B018 - build the lazy field now, not in the first run
                self.checkers[k] = CollisionChecker(m, suite.radius)
        self.resolution = next(iter(self.checkers.values())).map.resolution
        self.specs = {s.name: s for s in job.specs}
        self.planners: dict[tuple[str, tuple[float, ...]], Any] = {}
        self.machine = machine_info()
        self.version = _version()
        if job.warmup:
            self._warm_up()

    def checker(self, scenario: Scenario) -> Any:
        return self.checkers[_bounds_key(scenario.bounds)]

    def planner(self, name: str, scenario: Scenario) -> Any:
        from ..planners import make_planner

        key = (name, _bounds_key(scenario.bounds))
        if key not in self.planners:
            spec = self.specs[name]
            self.planners[key] = make_planner(name, self.checker(scenario), **dict(spec.options))
        return self.planners[key]

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) everything a timed run will call.

        Every planner solves a query around a wall on a small map, then a short query near a
        scenario's start on each real map (whose arrays may differ in type from the small
        one's), then one iteration of every scenario's query with the planner the runs use.
        """
        from ..collision import CollisionChecker
        from ..planners import make_planner

        radius = self.job.suite.radius
        chk = CollisionChecker(_warmup_map(radius, self.resolution), radius)
        queries = [(chk, np.array([1.5, 1.5, 3.0]) * radius, np.array([8.5, 1.5, 3.0]) * radius)]
        seen = set()
        for sc in self.job.suite.scenarios:
            real = self.checker(sc)
            if id(real) not in seen:
                seen.add(id(real))
                goal = _nearby_free(real, sc.start)
                if goal is not None:
                    queries.append((real, np.array(sc.start), goal))
        for spec in self.specs.values():
            limit = spec.time_limit if spec.time_limit is None else min(spec.time_limit, 1.0)
            for c, start, goal in queries:
                p = make_planner(spec.name, c, **dict(spec.options))
                # fresh writable copies each time, like the timed runs (solve() marks the
                # arrays it is given read-only, and numba compiles read-only arrays separately)
                res = p.solve(start.copy(), goal.copy(), seed=0, time_limit=limit,
                              max_iterations=spec.max_iterations)
                if len(res.path):
                    min_clearance(res.path, c)
            # one iteration of every scenario's query (on its real map): builds what a planner
            # prepares lazily per map (cell levels, workspaces) before timing, and stops at once;
            # every scenario, as a query in sight of its goal may skip the search altogether
            for sc in self.job.suite.scenarios:
                p = self.planner(spec.name, sc)
                try:
                    p.solve(np.array(sc.start), np.array(sc.goal), seed=0, max_iterations=1)
                except OctopilotError:
                    pass  # e.g. a planner whose minimum iterations exceed 1: nothing to prepare
        for c in self.checkers.values():  # the metrics' clearance kernel on the real maps too
            c.clearance(np.array([c.map.bounds.mean(axis=0)]))

    def run(self, task: Task) -> dict[str, Any]:
        suite = self.job.suite
        sc = suite.scenario(task.scenario)
        spec = self.specs[task.planner]
        chk = self.checker(sc)
        options = dict(spec.options)
        if spec.time_limit is not None:
            options["time_limit"] = spec.time_limit
        if spec.max_iterations is not None:
            options["max_iterations"] = spec.max_iterations
        rec: dict[str, Any] = {
            "suite": suite.name, "scenario": sc.id, "planner": task.planner,
            "options": options, "run": task.run, "seed": task.seed,
        }
        path = np.zeros((0, 3))
        t0 = time.perf_counter()
        q0 = chk.queries
        try:
            planner = self.planner(task.planner, sc)
            # writable copies: numba compiles separately for read-only arrays (the suite's are),
            # and the warm-up compiled the writable variant
            res = planner.solve(sc.start.copy(), sc.goal.copy(), seed=task.seed,
                                time_limit=spec.time_limit, max_iterations=spec.max_iterations)
        except Exception as exc:  # noqa: BLE001 - a crashing planner is a result, not the end
            rec.update(status="error", message=f"{type(exc).__name__}: {exc}",
                       time_s=time.perf_counter() - t0,
                       map_queries=int(chk.queries - q0),
                       iterations=0)
        else:
            path = np.asarray(res.path, dtype=np.float64)
            rec.update(status=res.status.value, message=res.message, time_s=float(res.time_s),
                       map_queries=int(res.map_queries), iterations=int(res.iterations))
        solved = rec["status"] == "solved" and len(path) >= 2
        rec.update(
            length=path_length(path) if solved else None,
            straight=sc.straight,
            rel_length=relative_length(path) if solved else None,
            turn_angles_deg=turn_angles_deg(path) if solved else [],
            waypoint_dists=waypoint_distances(path) if solved else [],
            min_clearance=min_clearance(path, chk) if solved else None,
            path=path.tolist(),
            start=sc.start.tolist(),
            goal=sc.goal.tolist(),
            radius=suite.radius,
            octopilot_version=self.version,
            machine=self.machine,
            timestamp=datetime.now(UTC).isoformat(timespec="seconds"),
        )
        return {k: rec[k] for k in RECORD_KEYS}


# worker side of the process pool (module level so "spawn" can pickle it)
_WORKER: _Context | None = None


def _worker_init(job: _Job) -> None:
    global _WORKER
    # Ctrl-C reaches the whole process group: only the parent handles it (it terminates the
    # pool), so workers do not print a traceback each
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER = _Context(job)


def _worker_run(task: Task) -> dict[str, Any]:
    assert _WORKER is not None
    return _WORKER.run(task)


# -- the study ------------------------------------------------------------------------------------

def _tasks(suite: Suite, specs: Sequence[PlannerSpec], base_seed: int,
           randomized: Mapping[str, bool]) -> list[Task]:
    out = []
    for spec in specs:
        for sc in suite.scenarios:
            for r in range(spec.runs):
                seed = run_seed(base_seed, spec.name, sc.id, r) if randomized[spec.name] else None
                out.append(Task(sc.id, spec.name, r, seed))
    return out


def _randomized(specs: Iterable[PlannerSpec], suite: Suite) -> dict[str, bool]:
    """Whether each planner uses randomness, asked of a planner built on a tiny map.

    Building it also checks the options early, before any map is loaded.
    """
    from ..collision import CollisionChecker
    from ..planners import make_planner

    chk = CollisionChecker(_warmup_map(suite.radius, suite.resolution or 0.1), suite.radius)
    out = {}
    for spec in specs:
        try:
            p = make_planner(spec.name, chk, **dict(spec.options))
        except OctopilotError as exc:
            raise SuiteError(f"suite {suite.name}: planner {spec.name}: {exc}") from None
        out[spec.name] = bool(getattr(p, "randomized", False))
    return out


def _effective_specs(suite: Suite, runs: int | None,
                     planners: Sequence[str] | None) -> tuple[PlannerSpec, ...]:
    from .suite import resolve_planner_names

    specs = resolve_planner_names(suite, list(planners) if planners else None)
    if runs is not None:
        if isinstance(runs, bool) or int(runs) != runs or runs < 1:
            raise SuiteError(f"runs must be an integer >= 1, got {runs!r}")
        specs = tuple(replace(s, runs=int(runs)) for s in specs)
    return specs


def resolve_map(suite: Suite, *, progress: bool = False) -> Path:
    """The ``.bt`` file the suite plans on: its ``map``, or its ``world`` converted (cached)."""
    if suite.map is not None:
        return suite.map
    from .cache import converted_map

    assert suite.world is not None and suite.resolution is not None
    # convert the union of the scenarios' bounds, so every cell a planner can reach is known
    return converted_map(suite.world, resolution=suite.resolution,
                         model_paths=suite.model_paths, bounds=_union_bounds(suite.scenarios),
                         progress=progress)


def run_bench(
    suite: Suite,
    out_dir: str | os.PathLike[str],
    *,
    runs: int | None = None,
    planners: Sequence[str] | None = None,
    seed: int = 0,
    jobs: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    warmup: bool = True,
    map_path: str | os.PathLike[str] | None = None,
    ray: bool = False,
    ray_address: str | None = None,
) -> BenchRun:
    """Run ``suite`` and append one record per run to ``out_dir/results.jsonl``.

    Parameters
    ----------
    suite : Suite
    out_dir : path, created if missing.
    runs : int, optional, runs per planner and scenario for every planner (overrides the suite).
    planners : names, optional, the planners to run (suite planners keep their settings; others
        run with default options, once per scenario unless ``runs`` says otherwise).
    seed : int, base seed every run's seed is derived from (:func:`run_seed`).
    jobs : int, parallel worker processes (1: run in this process).
    resume : bool, skip runs already in ``results.jsonl``; otherwise a folder that already
        holds results is an error unless ``overwrite``.
    overwrite : bool, start afresh, discarding earlier ``results.jsonl`` and ``suite.json``.
    progress : bool, show a progress bar on stderr.
    warmup : bool, solve a tiny query with every planner before timing (keep it on).
    map_path : path, optional, a ``.bt`` to use instead of resolving the suite's map or world.
    ray : bool, run the runs as Ray tasks (:mod:`.ray_engine`): on a local Ray instance with
        ``jobs`` workers (``jobs`` 1: one per CPU), or on the cluster at ``ray_address``.
    ray_address : str, optional, ``HOST:PORT`` or ``ray://HOST:PORT`` of a Ray cluster.

    Raises
    ------
    SuiteError
        Unknown planner, bad options, a start or goal outside its bounds or in collision.
    BenchError
        ``out_dir`` holds results of another study, or results without ``resume``.
    """
    t0 = time.perf_counter()
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SuiteError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise SuiteError(f"jobs must be an integer >= 1, got {jobs!r}")
    specs = _effective_specs(suite, runs, planners)
    check_planners([s.name for s in specs], f"suite {suite.name}")
    randomized = _randomized(specs, suite)

    out = Path(out_dir)
    results = out / RESULTS
    suite_json = out / SUITE_JSON
    if out.exists() and not out.is_dir():
        raise BenchError(f"output {out} exists and is not a folder")
    done_keys: set[tuple[str, str, int]] = set()
    discard = False
    previous: dict[str, Any] | None = None
    if results.exists() and results.stat().st_size > 0:
        if overwrite:
            discard = True  # once the suite is known to be runnable
        elif not resume:
            raise BenchError(f"{out} already holds benchmark results; pass --resume to go on "
                             f"with them or choose another output folder")
        else:
            previous = _check_same_study(suite_json, suite, specs, seed)
            recs = read_results(results, repair=True)
            done_keys = {(str(r.get("scenario")), str(r.get("planner")), int(r.get("run", -1)))
                         for r in recs}

    mpath = Path(map_path) if map_path is not None else resolve_map(suite, progress=progress)
    job = _Job(suite=suite, map_path=mpath, specs=specs, warmup=warmup)
    all_tasks = _tasks(suite, specs, seed, randomized)
    tasks = [t for t in all_tasks if t.key not in done_keys]
    total = len(all_tasks)

    # the main process checks every start and goal before anything is run or written
    ctx = _Context(replace(job, warmup=False))
    for sc in suite.scenarios:
        check_endpoints(sc, ctx.checker(sc), f"suite {suite.name}")

    pool = None
    if ray and tasks:
        from .ray_engine import RayPool

        pool = RayPool(job, jobs if jobs > 1 else None, ray_address)  # refuses a bad address
        engine = {"name": "ray", "workers": pool.workers, "address": pool.address}
    elif jobs > 1 and len(tasks) > 1:
        engine = {"name": "processes", "workers": min(jobs, len(tasks))}
    else:
        engine = {"name": "serial", "workers": 1}
    try:
        out.mkdir(parents=True, exist_ok=True)
        if discard:
            results.unlink()
        _write_suite_json(suite_json, suite, specs, mpath, seed, previous, engine)
        completed = 0
        bar = _progress_bar(total, total - len(tasks), suite.name, progress)
        try:
            with results.open("a", encoding="utf-8") as fh:
                for rec in _records(ctx, job, tasks, jobs, pool):
                    fh.write(json.dumps(rec, allow_nan=False) + "\n")
                    fh.flush()
                    os.fsync(fh.fileno())
                    completed += 1
                    bar.update(1)
        finally:
            bar.close()
    finally:
        if pool is not None:
            pool.close()
    return BenchRun(out_dir=out, results=results, suite=suite, map_path=mpath, total=total,
                    skipped=total - len(tasks), completed=completed,
                    elapsed_s=time.perf_counter() - t0, engine=engine)


def _records(ctx: _Context, job: _Job, tasks: list[Task], jobs: int,
             pool: Any = None) -> Iterable[dict[str, Any]]:
    if not tasks:
        return
    if pool is not None:
        from .ray_engine import ray_records

        yield from ray_records(pool, tasks)
        return
    if jobs == 1 or len(tasks) == 1:
        if job.warmup:
            ctx._warm_up()
        for t in tasks:
            yield ctx.run(t)
        return
    # spawn: a clean interpreter per worker (fork would copy numba's and BLAS's threads' state)
    pool = mp.get_context("spawn").Pool(processes=min(jobs, len(tasks)),
                                        initializer=_worker_init, initargs=(job,))
    try:
        yield from pool.imap_unordered(_worker_run, tasks, chunksize=1)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _progress_bar(total: int, initial: int, name: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=name, unit="run", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True,
                bar_format="{desc}: {n_fmt}/{total_fmt} runs |{bar}| {elapsed} elapsed, "
                           "ETA {remaining}")


def _check_same_study(suite_json: Path, suite: Suite, specs: Sequence[PlannerSpec],
                      seed: int) -> dict[str, Any] | None:
    """The earlier ``suite.json`` if resuming with ``suite`` cannot mix incomparable runs."""
    if not suite_json.exists():
        return None
    try:
        old = json.loads(suite_json.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise BenchError(f"{suite_json}: cannot read ({exc})") from None
    where = f"cannot resume: {suite_json.parent}"
    if old.get("name") != suite.name:
        raise BenchError(f"{where} holds results of suite {old.get('name')!r}, "
                         f"not {suite.name!r}")
    if old.get("seed") != seed:
        raise BenchError(f"{where} was run with --seed {old.get('seed')}, not {seed}")
    old_sc = {s.get("id"): s for s in old.get("scenarios", [])}
    for sc in suite.scenarios:
        o = old_sc.get(sc.id)
        if o is not None and (o.get("start") != sc.start.tolist()
                              or o.get("goal") != sc.goal.tolist()
                              or o.get("bounds") != sc.to_dict()["bounds"]):
            raise BenchError(f"{where}: scenario {sc.id} has changed since (start, goal or "
                             "bounds)")
    old_pl = {p.get("name"): p for p in old.get("planners", [])}
    for spec in specs:
        o = old_pl.get(spec.name)
        d = spec.to_dict()
        if o is not None and any(o.get(k) != d[k] for k in ("options", "time_limit",
                                                            "max_iterations")):
            raise BenchError(f"{where}: planner {spec.name} ran with other settings "
                             f"({o.get('options')}, time_limit {o.get('time_limit')}, "
                             f"max_iterations {o.get('max_iterations')})")
    return old


def _write_suite_json(path: Path, suite: Suite, specs: Sequence[PlannerSpec], map_path: Path,
                      seed: int, previous: Mapping[str, Any] | None = None,
                      engine: Mapping[str, Any] | None = None) -> None:
    d = suite.to_dict()
    d["map"] = str(map_path)
    planners = [s.to_dict() for s in specs]
    if previous:  # resumed with fewer planners: the folder still holds the others' records
        names = {p["name"] for p in planners}
        planners += [p for p in previous.get("planners", []) if p.get("name") not in names]
    d["planners"] = planners
    d["seed"] = seed
    d["octopilot_version"] = _version()
    # every session that added runs to the folder, in order (a resumed study may mix engines)
    engines = list((previous or {}).get("engines", [])) if previous else []
    if engine:
        engines.append(dict(engine))
    d["engines"] = engines
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
