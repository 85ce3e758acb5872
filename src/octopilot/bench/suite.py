"""Scenario suites: one TOML file naming a map (or a Gazebo world), scenarios and planners.

A suite is the unit the benchmark runs: every planner of the suite on every scenario, ``runs``
times each. The format (read with the standard library's :mod:`tomllib`)::

    name = "test-zone"
    world = "test_zone.world"     # or: map = "path.bt"
    resolution = 0.068            # metres per voxel when converting a world
    model_paths = ["../models"]   # optional: folders of model:// models (besides models/
                                  # next to the world and GAZEBO_MODEL_PATH)
    radius = 0.4                  # vehicle radius, metres
    unknown = "free"              # how unknown space counts: "free" or "occupied"
    bounds = [-20, 20, -10, 10, 0, 3]     # xmin, xmax, ymin, ymax, zmin, zmax

    [[scenarios]]
    id = "A"
    start = [0, 0, 1]
    goal = [6, 7, 1]
    description = "goal in line of sight"
    bounds = [-20, 20, -10, 10, 0, 5]     # optional, overrides the suite's bounds

    [[planners]]
    name = "rrtstar"
    runs = 10
    options = {}                  # keyword options of the planner
    time_limit = 30.0             # optional, seconds per solve
    max_iterations = 100000       # optional

Relative ``world`` and ``map`` paths resolve against the suite file's folder first, then against
the package data folder (where the embedded test zone lives); relative ``model_paths`` against
the suite file's folder. Every malformed field raises one
:class:`~octopilot.errors.SuiteError` that names the file, the field and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, SuiteError

__all__ = [
    "Scenario",
    "PlannerSpec",
    "Suite",
    "load_suite",
    "parse_suite",
    "shipped_suites",
    "data_dir",
    "check_planners",
    "check_endpoints",
    "resolve_planner_names",
]

_TOP_KEYS = {"name", "world", "map", "resolution", "radius", "unknown", "bounds", "description",
             "model_paths", "scenarios", "planners"}
_SCENARIO_KEYS = {"id", "start", "goal", "description", "bounds"}
#: runs per planner and scenario at most (the run list is built before the first run)
MAX_RUNS = 100_000

_PLANNER_KEYS = {"name", "runs", "options", "time_limit", "max_iterations"}


def data_dir() -> Path:
    """The package data folder (embedded test zone world, its models and the shipped suites)."""
    # next to the package sources, both for an editable and for a wheel install
    return Path(__file__).resolve().parent.parent / "data"


def shipped_suites() -> list[str]:
    """Names of the suites shipped with octopilot (``octopilot bench NAME``)."""
    folder = data_dir() / "suites"
    return sorted(p.stem for p in folder.glob("*.toml"))


@dataclass(frozen=True)
class Scenario:
    """One query of a suite: start and goal (``(3,)`` float64) inside ``bounds`` (``(2, 3)``)."""

    id: str
    start: np.ndarray
    goal: np.ndarray
    bounds: np.ndarray
    description: str = ""

    @property
    def straight(self) -> float:
        """Straight-line distance from start to goal, metres."""
        return float(np.linalg.norm(self.goal - self.start))

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "bounds": _bounds_list(self.bounds),
            "description": self.description,
        }


@dataclass(frozen=True)
class PlannerSpec:
    """A planner of a suite: registry name, runs per scenario, options and stopping limits."""

    name: str
    runs: int = 1
    options: Mapping[str, Any] = field(default_factory=dict)
    time_limit: float | None = None
    max_iterations: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "runs": self.runs,
            "options": dict(self.options),
            "time_limit": self.time_limit,
            "max_iterations": self.max_iterations,
        }


@dataclass(frozen=True)
class Suite:
    """A parsed, type-checked suite (see the module docstring for the file format).

    Exactly one of ``world`` (a Gazebo world to convert at ``resolution``) and ``map``
    (an OctoMap ``.bt`` file) is set; both are absolute paths to existing files.
    """

    name: str
    scenarios: tuple[Scenario, ...]
    planners: tuple[PlannerSpec, ...]
    radius: float
    bounds: np.ndarray
    resolution: float | None = None
    unknown: str = "free"
    world: Path | None = None
    map: Path | None = None
    source: Path | None = None
    description: str = ""
    model_paths: tuple[Path, ...] = ()

    def scenario(self, scenario_id: str) -> Scenario:
        for s in self.scenarios:
            if s.id == scenario_id:
                return s
        raise SuiteError(f"suite {self.name!r} has no scenario {scenario_id!r}; "
                         f"it has {', '.join(s.id for s in self.scenarios)}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "source": str(self.source) if self.source else None,
            "world": str(self.world) if self.world else None,
            "map": str(self.map) if self.map else None,
            "resolution": self.resolution,
            "model_paths": [str(p) for p in self.model_paths],
            "radius": self.radius,
            "unknown": self.unknown,
            "bounds": _bounds_list(self.bounds),
            "scenarios": [s.to_dict() for s in self.scenarios],
            "planners": [p.to_dict() for p in self.planners],
        }


def _bounds_list(b: np.ndarray) -> list[float]:
    """``(2, 3)`` bounds back to the file order ``xmin, xmax, ymin, ymax, zmin, zmax``."""
    return [float(v) for v in np.asarray(b).T.ravel()]


def load_suite(suite: str | Path) -> Suite:
    """Read a suite from a TOML file, or a shipped suite by name (``"test-zone"``).

    Parameters
    ----------
    suite : str or Path
        A path to a ``.toml`` file, or the name of a shipped suite (see :func:`shipped_suites`).

    Raises
    ------
    SuiteError
        The file is missing, is not valid TOML, or a field is missing or malformed.

    Examples
    --------
    >>> s = load_suite("test-zone")
    >>> [sc.id for sc in s.scenarios]
    ['A', 'B', 'C', 'D', 'E', 'F']
    """
    path = Path(suite)
    if not path.is_file():
        shipped = data_dir() / "suites" / f"{suite}.toml"
        if isinstance(suite, str) and "/" not in suite and shipped.is_file():
            path = shipped
        else:
            raise SuiteError(
                f"suite {str(suite)!r} is neither a file nor a shipped suite "
                f"(shipped: {', '.join(shipped_suites()) or 'none'})"
            )
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SuiteError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise SuiteError(f"{path}: not valid TOML (not UTF-8 text)") from None
    except OSError as exc:
        raise SuiteError(f"{path}: cannot read suite: {exc.strerror}") from None
    return parse_suite(data, base_dir=path.parent, source=path.resolve())


def parse_suite(data: Mapping[str, Any], *, base_dir: str | Path | None = None,
                source: Path | None = None) -> Suite:
    """Check and convert the table of a suite file (already parsed TOML) into a :class:`Suite`.

    ``base_dir`` is where relative ``world``/``map`` paths are looked up first (the package data
    folder is searched second).
    """
    where = str(source) if source else "suite"
    if not isinstance(data, Mapping):
        raise SuiteError(f"{where}: a suite must be a TOML table, got {type(data).__name__}")
    _no_unknown_keys(data, _TOP_KEYS, where)
    name = _string(data, "name", where)
    description = _optional_string(data, "description", where) or ""
    radius = _positive(data, "radius", where)
    unknown = _optional_string(data, "unknown", where) or "free"
    if unknown not in ("free", "occupied"):
        raise SuiteError(f"{where}: unknown must be \"free\" or \"occupied\", got {unknown!r}")
    bounds = _bounds(data.get("bounds"), f"{where}: bounds")

    has_world, has_map = "world" in data, "map" in data
    if has_world == has_map:
        raise SuiteError(f"{where}: give exactly one of world = \"...\" (a Gazebo world) or "
                         f"map = \"...\" (an OctoMap .bt file)")
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    world = map_path = None
    resolution = None
    model_paths: tuple[Path, ...] = ()
    if has_world:
        world = _find_file(_string(data, "world", where), base, where, "world")
        resolution = _positive(data, "resolution", where)
        model_paths = _folders(data.get("model_paths", []), base, where)
    else:
        map_path = _find_file(_string(data, "map", where), base, where, "map")
        for key in ("resolution", "model_paths"):
            if key in data:
                raise SuiteError(f"{where}: {key} applies to a world; a map file needs none")

    scenarios = tuple(_scenario(s, i, bounds, where) for i, s in
                      enumerate(_table_list(data, "scenarios", where)))
    ids = [s.id for s in scenarios]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise SuiteError(f"{where}: scenario ids must be unique, repeated: {', '.join(dupes)}")
    planners = tuple(_planner(p, i, where) for i, p in
                     enumerate(_table_list(data, "planners", where)))
    names = [p.name for p in planners]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise SuiteError(f"{where}: each planner may appear once, repeated: {', '.join(dupes)}")
    check_planners(names, where)
    return Suite(name=name, scenarios=scenarios, planners=planners, radius=radius, bounds=bounds,
                 resolution=resolution, unknown=unknown, world=world, map=map_path,
                 source=source, description=description, model_paths=model_paths)


def check_planners(names: list[str] | tuple[str, ...], where: str = "suite") -> None:
    """Raise :class:`SuiteError` naming the first planner that is not registered."""
    from ..planners import available_planners

    known = available_planners()
    for n in names:
        if n not in known:
            hint = " (OMPL planners need the ompl package)" if n.startswith("ompl:") else ""
            raise SuiteError(f"{where}: unknown planner {n!r}{hint}; available: "
                             f"{', '.join(known)}")


def check_endpoints(scenario: Scenario, checker: Any, where: str = "suite") -> None:
    """Raise :class:`SuiteError` when a scenario's start or goal is outside or in collision.

    ``checker`` is a :class:`~octopilot.collision.CollisionChecker` on the map built for the
    scenario's bounds.
    """
    for what, p in (("start", scenario.start), ("goal", scenario.goal)):
        if not checker.map.contains(p):
            raise SuiteError(f"{where}: scenario {scenario.id}: {what} {p.tolist()} is outside "
                             f"its bounds {_bounds_list(scenario.bounds)}")
        if not checker.point_free(p, count=False):
            c = float(checker.clearance(p.reshape(1, 3))[0])
            raise SuiteError(f"{where}: scenario {scenario.id}: {what} {p.tolist()} is in "
                             f"collision for radius {checker.radius:g} m "
                             f"(clearance {c:.3f} m)")


# -- field helpers -------------------------------------------------------------------------------

def _no_unknown_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise SuiteError(f"{where}: unknown field(s) {', '.join(extra)}; "
                         f"allowed: {', '.join(sorted(allowed))}")


def _string(table: Mapping[str, Any], key: str, where: str) -> str:
    """A required, non-empty string field."""
    if key not in table:
        raise SuiteError(f"{where}: missing field {key!r}")
    v = table[key]
    if not isinstance(v, str) or not v.strip():
        raise SuiteError(f"{where}: {key} must be a non-empty string, got {v!r}")
    return v


def _optional_string(table: Mapping[str, Any], key: str, where: str) -> str | None:
    if key not in table:
        return None
    v = table[key]
    if not isinstance(v, str):
        raise SuiteError(f"{where}: {key} must be a string, got {v!r}")
    return v


def _positive(table: Mapping[str, Any], key: str, where: str) -> float:
    if key not in table:
        raise SuiteError(f"{where}: missing field {key!r}")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise SuiteError(f"{where}: {key} must be a number > 0, got {v!r}")
    return float(v)


def _point(v: Any, what: str) -> np.ndarray:
    if (not isinstance(v, list) or len(v) != 3
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)):
        raise SuiteError(f"{what} must be 3 numbers [x, y, z], got {v!r}")
    arr = np.asarray(v, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise SuiteError(f"{what} must be finite, got {v!r}")
    return arr


def _bounds(v: Any, what: str) -> np.ndarray:
    from .._validate import as_bounds

    if v is None:
        raise SuiteError(f"{what}: missing (6 numbers xmin, xmax, ymin, ymax, zmin, zmax)")
    if (not isinstance(v, list) or len(v) != 6
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in v)):
        raise SuiteError(f"{what} must be 6 numbers [xmin, xmax, ymin, ymax, zmin, zmax], "
                         f"got {v!r}")
    try:
        return as_bounds(v, "bounds")
    except InputError as exc:
        raise SuiteError(f"{what}: {exc}") from None


def _table_list(data: Mapping[str, Any], key: str, where: str) -> list[Mapping[str, Any]]:
    v = data.get(key)
    if v is None:
        raise SuiteError(f"{where}: missing [[{key}]] (at least one is needed)")
    if not isinstance(v, list) or not v or not all(isinstance(t, Mapping) for t in v):
        raise SuiteError(f"{where}: {key} must be a non-empty array of tables [[{key}]]")
    return v


def _scenario(t: Mapping[str, Any], i: int, default_bounds: np.ndarray, where: str) -> Scenario:
    label = f"{where}: scenarios[{i}]"
    _no_unknown_keys(t, _SCENARIO_KEYS, label)
    sid = t.get("id")
    if isinstance(sid, int) and not isinstance(sid, bool):
        sid = str(sid)
    if not isinstance(sid, str) or not sid.strip():
        raise SuiteError(f"{label}: id must be a non-empty string, got {sid!r}")
    label = f"{where}: scenario {sid}"
    for k in ("start", "goal"):
        if k not in t:
            raise SuiteError(f"{label}: missing field {k!r}")
    start = _point(t["start"], f"{label}: start")
    goal = _point(t["goal"], f"{label}: goal")
    bounds = _bounds(t["bounds"], f"{label}: bounds") if "bounds" in t else default_bounds.copy()
    desc = t.get("description", "")
    if not isinstance(desc, str):
        raise SuiteError(f"{label}: description must be a string, got {desc!r}")
    for k, p in (("start", start), ("goal", goal)):
        if np.any(p < bounds[0]) or np.any(p > bounds[1]):
            raise SuiteError(f"{label}: {k} {p.tolist()} is outside its bounds "
                             f"{_bounds_list(bounds)}")
    for arr in (start, goal, bounds):
        arr.setflags(write=False)
    return Scenario(id=sid, start=start, goal=goal, bounds=bounds, description=desc)


def _planner(t: Mapping[str, Any], i: int, where: str) -> PlannerSpec:
    label = f"{where}: planners[{i}]"
    _no_unknown_keys(t, _PLANNER_KEYS, label)
    name = t.get("name")
    if not isinstance(name, str) or not name.strip():
        raise SuiteError(f"{label}: name must be a planner name (string), got {name!r}")
    label = f"{where}: planner {name}"
    runs = t.get("runs", 1)
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
        raise SuiteError(f"{label}: runs must be an integer from 1 to {MAX_RUNS:,}, "
                         f"got {runs!r}")
    options = t.get("options", {})
    if not isinstance(options, Mapping):
        raise SuiteError(f"{label}: options must be a table, got {options!r}")
    time_limit = t.get("time_limit")
    if time_limit is not None and (isinstance(time_limit, bool)
                                   or not isinstance(time_limit, int | float)
                                   or not math.isfinite(time_limit) or time_limit <= 0):
        raise SuiteError(f"{label}: time_limit must be seconds > 0, got {time_limit!r}")
    max_it = t.get("max_iterations")
    if max_it is not None and (isinstance(max_it, bool) or not isinstance(max_it, int)
                               or max_it < 1):
        raise SuiteError(f"{label}: max_iterations must be an integer >= 1, got {max_it!r}")
    return PlannerSpec(name=name, runs=runs, options=dict(options),
                       time_limit=float(time_limit) if time_limit is not None else None,
                       max_iterations=max_it)


def _folders(v: Any, base: Path, where: str) -> tuple[Path, ...]:
    if not isinstance(v, list) or not all(isinstance(p, str) and p for p in v):
        raise SuiteError(f"{where}: model_paths must be a list of folder names, got {v!r}")
    out = []
    for p in v:
        d = Path(p).expanduser()
        d = d if d.is_absolute() else base / d
        if not d.is_dir():
            raise SuiteError(f"{where}: model_paths folder {p!r} not found (looked for {d})")
        out.append(d.resolve())
    return tuple(out)


def _find_file(rel: str, base: Path, where: str, what: str) -> Path:
    p = Path(rel).expanduser()
    candidates = [p] if p.is_absolute() else [base / p, data_dir() / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise SuiteError(f"{where}: {what} file {rel!r} not found (looked in "
                     f"{', '.join(str(c.parent) for c in candidates)})")


def resolve_planner_names(suite: Suite, planners: list[str] | None) -> tuple[PlannerSpec, ...]:
    """The suite's planner specs, restricted to (or extended with) ``planners`` when given.

    Names not in the suite run with their default options, once per scenario.
    """
    if not planners:
        return suite.planners
    by_name = {p.name: p for p in suite.planners}
    out: list[PlannerSpec] = []
    for n in planners:
        if n in [p.name for p in out]:
            continue
        out.append(by_name.get(n, PlannerSpec(name=n)))
    return tuple(out)

