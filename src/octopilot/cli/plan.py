"""``octopilot plan``: one collision-free path on a map, printed, saved as JSON and drawn.

Exit codes: 0 a path was found, 1 no path (or the time limit ran out first), 2 bad input
(unreadable map, malformed point, start or goal outside the bounds or in collision, unknown
planner). The JSON written by ``-o`` (:func:`result_to_json`) is what ``octopilot fly --path``
reads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from ._common import (
    add_planning_args,
    add_rerun_args,
    check_output_path,
    compile_with_notice,
    endpoint_args,
    geodetic_note,
    open_liveview,
    parse_options,
    resolve_endpoint,
)

__all__ = ["register", "result_to_json", "write_result_json", "run"]

_PLOT_SUFFIXES = (".png", ".html")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "plan",
        help="plan a collision-free path on a map",
        description=(
            "Plan a collision-free path for a spherical vehicle of --radius on MAP "
            "(.bt/.ot OctoMap or octopilot .npz). Prints one summary line. Exit code 0 when a "
            "path is found, 1 when there is none, 2 on bad input."
        ),
    )
    add_planning_args(
        p, points_required=True, planner_default="thetastar",
        planner_help="planner registry name (default: thetastar; an unknown name lists them)",
        radius_default="0.4", radius_help="vehicle radius in metres (default: 0.4)")
    p.add_argument("-o", "--output", metavar="PATH.json|PATH.mcap|PATH.db3",
                   help="write the result as JSON, or as a ROS 2 bag (nav_msgs/Path, the map "
                        "as octomap_msgs/Octomap and PointCloud2; pip install "
                        "'octopilot[ros]')")
    p.add_argument("--plot", action="append", default=[], metavar="FILE.png|FILE.html",
                   help="draw the map with the path: .png top view coloured by height, .html "
                        "interactive 3D view (self-contained); may be given twice for both")
    add_rerun_args(p, "the map and the path")
    p.add_argument("--verbose", action="store_true",
                   help="print where the wall time went (imports, reading the map, the "
                        "clearance field, compiling or loading kernels, planning, output)")
    p.set_defaults(func=run)


class _Clock:
    """Wall time per phase, for ``--verbose``."""

    def __init__(self) -> None:
        import time

        from .. import IMPORT_T0

        self.t = time.perf_counter()
        self.phases: list[tuple[str, float]] = [("imports and arguments", self.t - IMPORT_T0)]
        self.t0 = IMPORT_T0

    def lap(self, name: str) -> None:
        import time

        now = time.perf_counter()
        self.phases.append((name, now - self.t))
        self.t = now

    def report(self) -> str:
        total = self.t - self.t0
        parts = ", ".join(f"{name} {s:.3f} s" for name, s in self.phases)
        return f"octopilot: time: {parts}; total {total:.3f} s (from octopilot's import)"


def _json_value(v: Any) -> Any:
    """Options and stats as plain JSON (numpy scalars and arrays, enums, paths, inf)."""
    import enum

    import numpy as np

    if isinstance(v, enum.Enum):
        return _json_value(v.value)
    if isinstance(v, np.ndarray):
        return _json_value(v.tolist())
    if isinstance(v, np.generic):
        return _json_value(v.item())
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    if v is None or isinstance(v, bool | int | str):
        return v
    return str(v)


def result_to_json(result: Any, radius: float) -> dict[str, Any]:
    """A :class:`~octopilot.planners.base.PlanResult` as a JSON-ready dict.

    Keys: ``status`` ("solved", "no_path", ...), ``planner``, ``path`` (list of [x, y, z], empty
    when not solved), ``length`` (metres, None when not solved), ``time_s``, ``map_queries``,
    ``iterations``, ``seed``, ``radius``, ``start``, ``goal``, ``options``, ``message``,
    ``stats`` and ``octopilot_version``.

    Examples
    --------
    >>> import numpy as np
    >>> from octopilot.planners.base import PlanResult, PlanStatus
    >>> r = PlanResult(status=PlanStatus.SOLVED, path=np.array([[0., 0, 1], [3, 4, 1]]),
    ...                length=5.0, time_s=0.01, map_queries=7, iterations=2, seed=3,
    ...                planner="astar", options={}, start=np.array([0., 0, 1]),
    ...                goal=np.array([3., 4, 1]))
    >>> d = result_to_json(r, 0.4)
    >>> d["status"], d["path"], d["length"], d["radius"]
    ('solved', [[0.0, 0.0, 1.0], [3.0, 4.0, 1.0]], 5.0, 0.4)
    """
    from .. import __version__

    length = float(result.length)
    return {
        "status": result.status.value,
        "planner": result.planner,
        "path": [[float(c) for c in p] for p in result.path],
        "length": length if math.isfinite(length) else None,
        "time_s": float(result.time_s),
        "map_queries": int(result.map_queries),
        "iterations": int(result.iterations),
        "seed": None if result.seed is None else int(result.seed),
        "radius": float(radius),
        "start": [float(c) for c in result.start],
        "goal": [float(c) for c in result.goal],
        "options": _json_value(dict(result.options)),
        "message": result.message,
        "stats": _json_value(dict(result.stats)),
        "octopilot_version": __version__,
    }


def write_result_json(path: str | os.PathLike[str], result: Any, radius: float,
                      georef: Any = None) -> Path:
    """Write :func:`result_to_json` to ``path`` (atomically: a reader never sees half a file).

    With a ``georef`` (a :class:`~octopilot.geo.GeoReference` with a CRS) the record also holds
    the ends and the path as latitude, longitude, altitude (``start_lla``, ``goal_lla``,
    ``path_lla``: what a PX4 mission takes) and the georeference itself."""
    import numpy as np

    from ..errors import InputError

    out = Path(path)
    tmp = out.with_name(out.name + ".part")
    record = result_to_json(result, radius)
    if georef is not None and georef.crs is not None:
        record["georef"] = {"crs": georef.crs, "origin": list(georef.origin)}
        try:  # without pyproj, or outside the CRS's area: the local record still stands
            ends = georef.to_lla(np.stack([result.start, result.goal]))
            path = georef.to_lla(result.path) if len(result.path) else np.zeros((0, 3))
        except InputError:
            ends = path = None
        if ends is not None and np.all(np.isfinite(ends)) and np.all(np.isfinite(path)):
            record["start_lla"] = [round(float(v), 9) for v in ends[0]]
            record["goal_lla"] = [round(float(v), 9) for v in ends[1]]
            if len(path):
                record["path_lla"] = [[round(float(v), 9) for v in p] for p in path]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # the CLI refuses missing folders first
        tmp.write_text(_dumps(record))
        os.replace(tmp, out)
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from None
    return out


def _dumps(record: dict[str, Any]) -> str:
    """One key per line, each value compact: a path of 500 waypoints stays 500 short lines."""
    lines = []
    for k, v in record.items():
        if k in ("path", "path_lla"):
            body = ",\n  ".join(json.dumps(p) for p in v)
            lines.append(f'{json.dumps(k)}: [\n  {body}\n ]' if v else f'{json.dumps(k)}: []')
        else:
            lines.append(f"{json.dumps(k)}: {json.dumps(v)}")
    return "{\n " + ",\n ".join(lines) + "\n}\n"


def _check_plot_targets(targets: list[str]) -> list[Path]:
    from ..errors import InputError
    from ..viz import require_plotting

    out = []
    for t in targets:
        p = Path(t)
        suffix = p.suffix.lower()
        if suffix not in _PLOT_SUFFIXES:
            raise InputError(f"--plot must end in .png (top view) or .html (3D view), got {t!r}")
        require_plotting(suffix[1:])
        out.append(p)
    return out


def _summary(result: Any) -> str:
    import numpy as np

    straight = float(np.linalg.norm(result.goal - result.start))
    rel = result.length / straight - 1 if straight > 0 else 0.0
    seed = "" if result.seed is None else f", seed {result.seed}"
    return (f"{result.planner}: solved, length {result.length:.3f} m "
            f"(straight {straight:.3f} m, +{100 * rel:.1f}%), {len(result.path)} waypoints, "
            f"{result.time_s:.3f} s, {result.map_queries} map queries{seed}")


def run(args: argparse.Namespace) -> int:
    """Run ``octopilot plan`` (see :func:`register` for the arguments)."""
    opened: list[Any] = []
    try:
        return _run(args, opened)
    finally:
        for live in opened:  # a live view is flushed however the command ends
            live.close()


def _run(args: argparse.Namespace, opened: list[Any]) -> int:

    from .._validate import as_bounds, as_radius, parse_floats
    from ..collision import CollisionChecker
    from ..errors import InputError, MapFormatError
    from ..planners import available_planners, make_planner
    from ..sparse import SparseMap, open_map

    # all the cheap checks first, so a typo fails before a big map is read
    points = endpoint_args(args)
    radius = as_radius(args.radius, "--radius")
    bounds = as_bounds(parse_floats(args.bounds, 6, "--bounds"), "--bounds") if args.bounds \
        else None
    if args.seed is not None and args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    if args.time_limit is not None and not (args.time_limit > 0 and math.isfinite(args.time_limit)):
        raise InputError(f"--time-limit must be seconds > 0, got {args.time_limit:g}")
    names = available_planners()
    if args.planner not in names:
        raise InputError(f"unknown planner {args.planner!r}; available: {', '.join(names)}")
    options = parse_options(args.option)
    plots = _check_plot_targets(args.plot)
    for target in [*args.plot, *([args.output] if args.output is not None else [])]:
        check_output_path(target, "--plot" if target in args.plot else "-o")
    map_path = Path(args.map)
    if not map_path.is_file():
        raise MapFormatError(f"map file not found: {map_path}")
    if map_path.suffix.lower() not in (".bt", ".ot", ".npz"):
        raise MapFormatError(f"{map_path}: map must be a .bt, .ot or .npz file")
    live = open_liveview(args)
    if live is not None:
        opened.append(live)

    from ..planners import _compile, get_planner

    clock = _Clock()
    # a cold compile's helper starts on the warm-up problem while the map is read
    _compile.prestart(get_planner(args.planner), radius, defaults=not options)
    occupancy = open_map(map_path, bounds=bounds, unknown=args.unknown, radius=radius)
    clock.lap("reading the map")
    if isinstance(occupancy, SparseMap):
        _sparse_outputs(args, occupancy, plots, live)
    start = resolve_endpoint(points, "start", occupancy)
    goal = resolve_endpoint(points, "goal", occupancy)
    checker = CollisionChecker(occupancy, radius)  # computes the clearance field
    clock.lap("clearance field")
    planner = make_planner(args.planner, checker, **options)
    compiled = compile_with_notice(planner)
    clock.lap("compiling kernels" if compiled > 1.0 else "loading kernels")
    result = planner.solve(start, goal, seed=args.seed, time_limit=args.time_limit)
    clock.lap("planning")
    try:
        if live is not None:
            live.map(occupancy)
            live.plan(result.path, radius=radius)
        return _finish(args, result, occupancy, radius, plots, map_path, start, goal)
    finally:
        clock.lap("output")
        if args.verbose:
            print(clock.report(), file=sys.stderr)


def _finish(args, result, occupancy, radius, plots, map_path, start, goal) -> int:
    import numpy as np

    from ..errors import InvalidGoalError, InvalidStartError
    from ..planners import PlanStatus

    if result.status is PlanStatus.INVALID_START:
        raise InvalidStartError(result.message + _unknown_hint(occupancy, start))
    if result.status is PlanStatus.INVALID_GOAL:
        raise InvalidGoalError(result.message + _unknown_hint(occupancy, goal))
    if args.output is not None and Path(args.output).suffix.lower() in (".mcap", ".db3"):
        from ..bags import BagWriter

        bag = BagWriter(args.output)
        try:
            bag.map(occupancy)
            if len(result.path):
                bag.plan(result.path)
        finally:
            bag.close()
    elif args.output is not None:
        write_result_json(args.output, result, radius, georef=occupancy.georef)
    if plots:
        _draw(plots, occupancy, result, map_path)
    if result.status is PlanStatus.SOLVED:
        print(_summary(result))
        note = geodetic_note(occupancy, {"start": result.start, "goal": result.goal})
        if note is not None:
            print(note)
        return 0
    reason = "time limit reached" if result.status is PlanStatus.TIMEOUT else "no path"
    print(f"octopilot: {reason}: {args.planner} found no path from {np.round(start, 3).tolist()} "
          f"to {np.round(goal, 3).tolist()} ({result.message or result.status.value}; "
          f"{result.time_s:.3f} s)", file=sys.stderr)
    return 1


def _sparse_outputs(args, occupancy: Any, plots: list, live: Any) -> None:
    """Refuse the outputs that draw or send the whole map, for a map too large to be dense."""
    from ..errors import InputError

    wanted = [name for name, on in (
        ("--plot", bool(plots)), ("--rerun", live is not None),
        ("a bag (-o .mcap/.db3)", args.output is not None
         and Path(args.output).suffix.lower() in (".mcap", ".db3"))) if on]
    if wanted:
        raise InputError(
            f"{' and '.join(wanted)}: this map is read as a sparse map ({occupancy.cells:.3g} "
            "cells, too many for a dense grid), and only dense maps are drawn or written "
            "out whole; plan without it, or give smaller --bounds")


def _unknown_hint(occupancy: Any, point: Any) -> str:
    """Why a point in open space is 'in collision': its cell is unknown, counted as blocked."""
    from ..occupancy import UNKNOWN

    if occupancy.unknown != "occupied" or not occupancy.contains(point) or \
            not hasattr(occupancy, "state"):
        return ""
    i = occupancy.index_of(point.reshape(1, 3))[0]
    i = [min(max(int(c), 0), n - 1) for c, n in zip(i, occupancy.shape, strict=True)]
    if occupancy.state[i[0], i[1], i[2]] == UNKNOWN:
        return "; its cell is unknown space, which --unknown occupied counts as blocked"
    return ""


def _draw(plots: list[Path], occupancy: Any, result: Any, map_path: Path) -> None:
    from .. import viz

    paths = {result.planner: result.path} if len(result.path) else {}
    title = f"{map_path.name}: {result.planner}, {result.status.value}"
    if len(result.path):
        title += f", {result.length:.2f} m"
    for p in plots:
        if p.suffix.lower() == ".png":
            viz.plot_top_view(occupancy, paths, result.start, result.goal, p, title=title)
        else:
            viz.plot_3d_html(occupancy, paths, result.start, result.goal, p, title=title)
