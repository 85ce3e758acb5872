"""``octopilot fly``: plan (or read) a path, verify it, fly it with PX4 Offboard, land.

Prints the plan, then the flight time, the largest distance between the flown track and the
path, and the smallest clearance of the flown track. Exit 0 after a landed flight, 1 when the
planner finds no path, 2 on bad input or an aborted flight (the error says why).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from ._common import add_planning_args, check_output_path, parse_options

__all__ = ["register", "run", "read_path_json"]

_DEFAULT_PLANNER = "thetastar"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "fly",
        help="plan, verify and fly a path with PX4 Offboard (MAVLink), then land",
        description=(
            "Plan a path on MAP (or read one with --path), verify it and the vertical take-off "
            "and landing columns, fly it with PX4 in Offboard mode over MAVLink (PX4 SITL or "
            "`octopilot sim`), land, and print the flight time, the largest track-to-path "
            "distance and the smallest clearance of the flown track."
        ),
    )
    add_planning_args(
        p, points_required=False, planner_default=None,
        planner_help=f"planner registry name (default: {_DEFAULT_PLANNER})",
        radius_default=None, radius_help="vehicle radius in metres (default: 0.4, or the "
                                         "radius in --path)")
    p.add_argument("--path", metavar="PATH.json",
                   help="fly a path written by `octopilot plan -o` instead of planning")
    p.add_argument("--margin", type=float, default=None, metavar="M",
                   help="plan for --radius + M so tracking errors keep the full radius "
                        "(default: the stated tracking-error bound, 0.1 m; halved, then 0, "
                        "where no path fits; ignored with --path)")
    p.add_argument("--speed", type=float, default=1.0, metavar="V",
                   help="commanded speed along the path, m/s (default 1.0)")
    p.add_argument("--connect", default="udpin:0.0.0.0:14540", metavar="URL",
                   help="MAVLink link: udpin:HOST:PORT (listen), udpout:HOST:PORT, "
                        "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device such as "
                        "/dev/ttyACM0 or COM3, optionally DEVICE,BAUD (needs pyserial); "
                        "default udpin:0.0.0.0:14540, where PX4 SITL's offboard link sends")
    p.add_argument("--origin", metavar="X,Y,Z",
                   help="world position of the vehicle's local origin, where it started "
                        "(default: the ground point below the path start)")
    p.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the autopilot's HEARTBEAT (default 10)")
    p.add_argument("--setpoint-rate", type=float, default=20.0, metavar="HZ",
                   help="setpoint stream rate, Hz (default 20; PX4 needs more than 2)")
    p.add_argument("--log", metavar="FLIGHT.csv", help="write the flight log (CSV)")
    p.add_argument("--plot", metavar="FILE.png|FILE.html",
                   help="draw the map, the path and the flown track: .png top view or .html "
                        "interactive 3D view")
    p.set_defaults(func=run)


def read_path_json(path: str | Path) -> tuple[Any, float | None, str]:
    """Read a ``octopilot plan -o`` file: ``(path (n, 3), radius or None, planner)``."""
    import numpy as np

    from .._validate import as_points
    from ..errors import InputError

    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"cannot read --path {p}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"--path {p} is not JSON: {exc}") from None
    if not isinstance(data, dict) or "path" not in data:
        raise InputError(f"--path {p} has no 'path' key (write it with `octopilot plan -o`)")
    if data.get("status", "solved") != "solved":
        raise InputError(f"--path {p} holds no path: status {data.get('status')!r} "
                         f"({data.get('message', '')})")
    pts = as_points(data["path"], f"--path {p}: path")
    if len(pts) < 2:
        raise InputError(f"--path {p}: a path needs at least 2 waypoints, got {len(pts)}")
    radius = data.get("radius")
    if radius is not None:
        try:
            radius = float(radius)
        except (TypeError, ValueError):
            raise InputError(f"--path {p}: radius must be a number, got {radius!r}") from None
    return np.ascontiguousarray(pts), radius, str(data.get("planner", "?"))


def run(args: argparse.Namespace) -> int:
    """Run ``octopilot fly`` (see :func:`register`)."""
    import numpy as np

    from .._validate import as_bounds, as_radius, parse_floats
    from ..errors import InputError, MapFormatError
    from ..flight.connection import parse_connection

    # every cheap check before reading the map or touching the vehicle
    if args.path is None and (args.start is None or args.goal is None):
        raise InputError("fly needs --start and --goal (to plan) or --path PATH.json")
    if args.path is not None and (args.start or args.goal or args.planner):
        raise InputError("--path flies a planned path: leave out --start, --goal and --planner")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise InputError(f"--speed must be > 0 m/s, got {args.speed:g}")
    if not (args.setpoint_rate > 2 and math.isfinite(args.setpoint_rate)):
        raise InputError(f"--setpoint-rate must be > 2 Hz, got {args.setpoint_rate:g}")
    if not (args.heartbeat_timeout > 0):
        raise InputError(f"--heartbeat-timeout must be > 0 s, got {args.heartbeat_timeout:g}")
    parse_connection(args.connect, "--connect")
    origin = np.array(parse_floats(args.origin, 3, "--origin")) if args.origin else None
    bounds = as_bounds(parse_floats(args.bounds, 6, "--bounds"), "--bounds") \
        if args.bounds else None
    if args.plot is not None:
        check_output_path(args.plot, "--plot")
        kind = Path(args.plot).suffix.lower()[1:]
        if kind not in ("png", "html"):
            raise InputError(f"--plot must end in .png (top view) or .html (3D view), "
                             f"got {args.plot!r}")
        from ..viz import require_plotting

        require_plotting(kind)
    map_path = Path(args.map)
    if not map_path.is_file():
        raise MapFormatError(f"map file not found: {map_path}")

    if args.path is not None:
        path, json_radius, planner = read_path_json(args.path)
        radius = as_radius(args.radius if args.radius is not None else
                           (json_radius if json_radius is not None else 0.4), "--radius")
    else:
        radius = as_radius(args.radius if args.radius is not None else 0.4, "--radius")
        start = np.array(parse_floats(args.start, 3, "--start"))
        goal = np.array(parse_floats(args.goal, 3, "--goal"))

    from ..collision import CollisionChecker
    from ..occupancy import OccupancyMap

    occupancy = OccupancyMap.load(map_path, bounds=bounds, unknown=args.unknown)
    checker = CollisionChecker(occupancy, radius)
    if args.path is None:
        path, planner, used = _plan(args, checker, start, goal)
        if path is None:
            return 1
    else:
        from ..planners.base import path_length

        used = 0.0  # a path planned elsewhere: its margin is unknown
        print(f"path from {args.path}: {planner}, {len(path)} waypoints, "
              f"{path_length(path):.3f} m")

    from ..flight.mission import TRACKING_ERROR_BOUND, fly_path

    result = fly_path(path, checker, connect=args.connect, origin=origin, speed=args.speed,
                      log_path=args.log, heartbeat_timeout=args.heartbeat_timeout,
                      setpoint_rate=args.setpoint_rate)
    print(f"flight: {result.flight_time_s:.1f} s from arming to touchdown at "
          f"{args.speed:g} m/s; max distance track to path {result.max_deviation:.3f} m; "
          f"min clearance of the track {result.min_clearance:.3f} m (radius {radius:g} m); "
          f"closest to goal {result.goal_error:.3f} m")
    if result.min_clearance < radius:
        print(f"note: the track came {radius - result.min_clearance:.3f} m inside the radius "
              f"(tracking error: at most {TRACKING_ERROR_BOUND:g} m against `octopilot sim` in "
              f"octopilot's tests, more on a real vehicle in wind; the path kept a {used:g} m "
              "margin); fly with a larger --margin (or plan with a larger --radius) to keep "
              "the full radius")
    if args.log:
        print(f"flight log: {args.log} ({len(result.track)} positions in flight)")
    if args.plot:
        from .. import viz

        draw = viz.plot_top_view if args.plot.lower().endswith(".png") else viz.plot_3d_html
        draw(occupancy, {"path": result.path, "flown": result.track}, path[0], path[-1],
             args.plot, title=f"{map_path.name}: {planner}, flown at {args.speed:g} m/s")
        print(f"plot: {args.plot}")
    return 0


def _plan(args: argparse.Namespace, checker: Any, start: Any,
          goal: Any) -> tuple[Any, str, float]:
    """Plan for the checker's radius plus the tracking margin: (path or None, planner name,
    margin used)."""
    import sys

    from ..errors import InputError, InvalidGoalError, InvalidStartError
    from ..planners import PlanStatus, available_planners

    names = available_planners()
    name = args.planner or _DEFAULT_PLANNER
    if name not in names:
        raise InputError(f"unknown planner {name!r}; available: {', '.join(names)}")
    if args.seed is not None and args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise InputError(f"--time-limit must be seconds > 0, got {args.time_limit:g}")
    from ..flight.mission import TRACKING_ERROR_BOUND, plan_for_flight

    margin = TRACKING_ERROR_BOUND if args.margin is None else args.margin
    if not (math.isfinite(margin) and margin >= 0):
        raise InputError(f"--margin must be metres >= 0, got {margin:g}")
    res, used = plan_for_flight(checker.map, checker.radius, start, goal, planner=name,
                                margin=margin, seed=args.seed, time_limit=args.time_limit,
                                **parse_options(args.option))
    if res.status is PlanStatus.INVALID_START:
        raise InvalidStartError(res.message)
    if res.status is PlanStatus.INVALID_GOAL:
        raise InvalidGoalError(res.message)
    if not res:
        print(f"octopilot: no path: {name} found no path ({res.message or res.status.value}); "
              "nothing flown", file=sys.stderr)
        return None, name, used
    print(f"plan: {name}, length {res.length:.3f} m, {len(res.path)} waypoints, "
          f"{res.time_s:.3f} s; clearance at least radius {checker.radius:g} + {used:g} m "
          f"(tracking margin {margin:g} m)")
    if used < margin:
        print(f"note: the free space allows only {used:g} m of the {margin:g} m tracking margin "
              f"somewhere on this path, so the track may come up to "
              f"{max(TRACKING_ERROR_BOUND - used, 0.0):.3f} m inside the radius there")
    return res.path, name, used
