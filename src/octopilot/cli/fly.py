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

from ._common import (
    add_planning_args,
    add_rerun_args,
    check_output_path,
    endpoint_args,
    geodetic_note,
    open_liveview,
    parse_options,
    resolve_endpoint,
)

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
    p.add_argument("--margin", default="auto", metavar="auto|M",
                   help="metres of clearance beyond --radius the path must keep so that "
                        "tracking errors keep the full radius; auto (default): the expected "
                        "tracking error of this vehicle at --speed, from what PX4 says of its "
                        "position accuracy plus its controller's error; fly refuses before "
                        "arming where no path keeps it, or where M is below it")
    p.add_argument("--truth", metavar="URL",
                   help="MAVLink link the vehicle's true pose arrives on (PX4 SIH: "
                        "udpin:0.0.0.0:19410 + instance, HIL_STATE_QUATERNION): recorded in "
                        "the log, and the summary's clearance and deviation are the truth's")
    p.add_argument("--vision", metavar="URL",
                   help="MAVLink link an external position source sends poses on "
                        "(HIL_STATE_QUATERNION, ATT_POS_MOCAP or ODOMETRY): forwarded to PX4 "
                        "as ODOMETRY at up to 50 Hz, EKF2 set to fuse it (the same URL as "
                        "--truth shares the link)")
    p.add_argument("--goal-tolerance", type=float, default=None, metavar="M",
                   help="the goal is reached when the estimate stays within M metres of it "
                        "for --dwell seconds (default from the position source: 0.15 m with "
                        "vision, 0.9 m with GPS)")
    p.add_argument("--dwell", type=float, default=1.0, metavar="S",
                   help="seconds within --goal-tolerance before landing (default 1)")
    p.add_argument("--estimate-timeout", type=float, default=60.0, metavar="S",
                   help="seconds to wait for PX4's position estimate before arming (default 60)")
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
    p.add_argument("--log", metavar="FLIGHT.csv|FLIGHT.mcap|FLIGHT.db3",
                   help="write the flight log: CSV, or a ROS 2 bag (PoseStamped and Odometry "
                        "of the estimate, setpoints, truth, with the plan and the map; pip "
                        "install 'octopilot[ros]')")
    add_rerun_args(p, "the map, the plan and the flight")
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


def _parse_margin(text: str) -> float | None:
    """``--margin``: None for auto, else metres >= 0."""
    from ..errors import InputError

    if str(text).strip().lower() == "auto":
        return None
    try:
        m = float(text)
    except ValueError:
        raise InputError(f"--margin must be 'auto' or metres >= 0, got {text!r}") from None
    if not (math.isfinite(m) and m >= 0):
        raise InputError(f"--margin must be 'auto' or metres >= 0, got {text!r}")
    return m


def run(args: argparse.Namespace) -> int:
    """Run ``octopilot fly`` (see :func:`register`); a live view is closed (flushed) however
    the flight ends."""
    opened: list[Any] = []
    try:
        return _run(args, opened)
    finally:
        for live in opened:
            live.close()


def _run(args: argparse.Namespace, opened: list[Any]) -> int:
    """Run ``octopilot fly`` (see :func:`register`)."""
    import sys

    import numpy as np

    from .._validate import as_bounds, as_radius, parse_floats
    from ..errors import InputError, MapFormatError
    from ..flight.connection import parse_connection
    from ..flight.pose import check_pose_url

    # every cheap check before reading the map or touching the vehicle
    points = endpoint_args(args)
    if args.path is None and (
            (points["start"] is None and points["start_lla"] is None)
            or (points["goal"] is None and points["goal_lla"] is None)):
        raise InputError("fly needs --start and --goal (to plan) or --path PATH.json")
    if args.path is not None and (args.start or args.goal or args.start_lla or args.goal_lla
                                  or args.planner):
        raise InputError("--path flies a planned path: leave out --start, --goal and --planner")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise InputError(f"--speed must be > 0 m/s, got {args.speed:g}")
    if not (args.setpoint_rate > 2 and math.isfinite(args.setpoint_rate)):
        raise InputError(f"--setpoint-rate must be > 2 Hz, got {args.setpoint_rate:g}")
    if not (args.heartbeat_timeout > 0):
        raise InputError(f"--heartbeat-timeout must be > 0 s, got {args.heartbeat_timeout:g}")
    if not (args.estimate_timeout > 0 and math.isfinite(args.estimate_timeout)):
        raise InputError(f"--estimate-timeout must be > 0 s, got {args.estimate_timeout:g}")
    if args.goal_tolerance is not None and not (args.goal_tolerance > 0 and
                                                math.isfinite(args.goal_tolerance)):
        raise InputError(f"--goal-tolerance must be metres > 0, got {args.goal_tolerance:g}")
    if not (args.dwell >= 0 and math.isfinite(args.dwell)):
        raise InputError(f"--dwell must be seconds >= 0, got {args.dwell:g}")
    given_margin = _parse_margin(args.margin)
    connect = parse_connection(args.connect, "--connect")
    truth = check_pose_url(args.truth, "--truth") if args.truth else None
    vision = check_pose_url(args.vision, "--vision") if args.vision else None
    for c, flag in ((truth, "--truth"), (vision, "--vision")):
        if c is not None and (c.kind, c.port) == (connect.kind, connect.port):
            raise InputError(f"{flag} {c.text} is the --connect link's port: poses come on a "
                             "link of their own (PX4 SIH's ground truth: udp 19410 + instance)")
    if truth and vision and truth.text != vision.text and \
            (truth.kind, truth.port) == (vision.kind, vision.port):
        raise InputError(f"--truth {truth.text} and --vision {vision.text} listen on the same "
                         "port: give both the same URL to share one link")
    truth_url = truth.text if truth else None
    vision_url = vision.text if vision else None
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
    if args.log is not None:
        check_output_path(args.log, "--log")
    map_path = Path(args.map)
    if not map_path.is_file():
        raise MapFormatError(f"map file not found: {map_path}")
    live = open_liveview(args)
    if live is not None:
        opened.append(live)
    bag = None
    if args.log is not None and Path(args.log).suffix.lower() in (".mcap", ".db3"):
        from ..bags import BagWriter

        bag = BagWriter(args.log)  # here: a missing rosbags fails before any flying
        opened.append(bag)

    if args.path is not None:
        path, json_radius, planner = read_path_json(args.path)
        radius = as_radius(args.radius if args.radius is not None else
                           (json_radius if json_radius is not None else 0.4), "--radius")
    else:
        radius = as_radius(args.radius if args.radius is not None else 0.4, "--radius")
        _check_planner_args(args)

    from ..collision import CollisionChecker
    from ..flight.mission import FlightSession, check_margin, path_margin
    from ..occupancy import OccupancyMap

    occupancy = OccupancyMap.load(map_path, bounds=bounds, unknown=args.unknown)
    checker = CollisionChecker(occupancy, radius)
    if args.path is None:  # the points themselves, before anything is asked of the vehicle
        start = resolve_endpoint(points, "start", occupancy)
        goal = resolve_endpoint(points, "goal", occupancy)
        _check_endpoints(checker, start, goal)
        note = geodetic_note(occupancy, {"start": start, "goal": goal})
        if note is not None:
            print(note)

    def progress(text: str) -> None:
        print(f"octopilot: {text}", file=sys.stderr, flush=True)

    session = FlightSession(args.connect, truth=truth_url, vision=vision_url,
                            heartbeat_timeout=args.heartbeat_timeout,
                            setpoint_rate=args.setpoint_rate,
                            estimate_timeout=args.estimate_timeout, progress=progress)
    with session:
        budget = session.budget(args.speed)
        print(f"vehicle: {session.accuracy}; expected tracking error at {args.speed:g} m/s "
              f"{budget.describe()}")
        need = budget.total if given_margin is None else given_margin
        # a given margin below what the vehicle needs is refused before planning
        check_margin(math.inf, np.zeros(3), budget, given_margin, radius=radius)
        if args.path is None:
            path, planner, kept = _plan(args, checker, start, goal, need)
            if path is None:
                return 1
        else:
            from ..planners.base import path_length

            kept = path_margin(path, checker)[0]
            print(f"path from {args.path}: {planner}, {len(path)} waypoints, "
                  f"{path_length(path):.3f} m; keeps {kept:.3f} m beyond the radius")
        listeners = []
        for sink in (live, bag):
            if sink is not None:
                sink.map(occupancy)
                if sink is live:
                    live.plan(path, radius=radius)
                else:
                    sink.plan(path)
                listeners.append(sink.flight_row)
        result = session.fly(path, checker, origin=origin, speed=args.speed,
                             margin="auto" if given_margin is None else given_margin,
                             goal_tolerance=args.goal_tolerance, dwell=args.dwell,
                             log_path=None if bag is not None else args.log,
                             listeners=listeners)
    truth = result.truth is not None
    which = "true" if truth else "estimated"
    dev = result.true_max_deviation if truth else result.max_deviation
    clear = result.true_min_clearance if truth else result.min_clearance
    print(f"flight: {result.flight_time_s:.1f} s from arming to touchdown at "
          f"{args.speed:g} m/s; max distance track to path {dev:.3f} m ({which}); "
          f"min clearance of the track {clear:.3f} m ({which}; radius {radius:g} m); "
          f"landed {result.landing_error:.3f} m from the goal ({which})")
    if truth:
        print(f"estimate: max distance to path {result.max_deviation:.3f} m, min clearance "
              f"{result.min_clearance:.3f} m")
    else:
        print("note: no --truth: these figures are PX4's estimate, which can be off by "
              f"{budget.navigation:.2f} m; safety is judged on the truth")
    if clear < radius:
        print(f"warning: the {which} track came {radius - clear:.3f} m inside the radius "
              f"(expected tracking error {budget.describe()}; the path kept {kept:.3f} m)")
    if session.param_changes:
        print("PX4 parameters set: " + ", ".join(str(c) for c in session.param_changes))
    if args.log:
        print(f"flight log: {args.log} ({len(result.track)} positions in flight)")
    if args.plot:
        from .. import viz

        tracks = {"path": result.path, "flown (estimate)": result.track}
        if truth:
            tracks["flown (truth)"] = result.truth
        draw = viz.plot_top_view if args.plot.lower().endswith(".png") else viz.plot_3d_html
        draw(occupancy, tracks, path[0], path[-1],
             args.plot, title=f"{map_path.name}: {planner}, flown at {args.speed:g} m/s")
        print(f"plot: {args.plot}")
    return 0


def _check_endpoints(checker: Any, start: Any, goal: Any) -> None:
    """Start and goal inside the bounds and free for the radius (as the planners check them),
    before the vehicle is contacted."""
    from ..errors import InvalidGoalError, InvalidStartError

    for what, p, err in (("start", start, InvalidStartError), ("goal", goal, InvalidGoalError)):
        if not checker.map.contains(p):
            b = checker.map.bounds
            raise err(f"{what} {p.round(3).tolist()} is outside the bounds x {b[0, 0]:g}.."
                      f"{b[1, 0]:g}, y {b[0, 1]:g}..{b[1, 1]:g}, z {b[0, 2]:g}..{b[1, 2]:g}")
        if not checker.point_free(p, count=False):
            c = float(checker.clearance(p.reshape(1, 3))[0])
            raise err(f"{what} {p.round(3).tolist()} is in collision for radius "
                      f"{checker.radius:g} m (clearance {c:.3f} m)")


def _check_planner_args(args: argparse.Namespace) -> None:
    from ..errors import InputError
    from ..planners import available_planners

    names = available_planners()
    name = args.planner or _DEFAULT_PLANNER
    if name not in names:
        raise InputError(f"unknown planner {name!r}; available: {', '.join(names)}")
    if args.seed is not None and args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise InputError(f"--time-limit must be seconds > 0, got {args.time_limit:g}")
    parse_options(args.option)


def _plan(args: argparse.Namespace, checker: Any, start: Any, goal: Any,
          margin: float) -> tuple[Any, str, float]:
    """Plan for the checker's radius plus ``margin``: (path or None, planner name, margin the
    path keeps)."""
    import sys

    from ..errors import InvalidGoalError, InvalidStartError
    from ..flight.mission import plan_for_flight
    from ..planners import PlanStatus, make_planner
    from ._common import compile_with_notice

    name = args.planner or _DEFAULT_PLANNER
    compile_with_notice(make_planner(name, checker, **parse_options(args.option)))
    res, kept = plan_for_flight(checker.map, checker.radius, start, goal, planner=name,
                                margin=margin, seed=args.seed, time_limit=args.time_limit,
                                **parse_options(args.option))
    if res.status is PlanStatus.INVALID_START:
        raise InvalidStartError(res.message)
    if res.status is PlanStatus.INVALID_GOAL:
        raise InvalidGoalError(res.message)
    if not res:
        print(f"octopilot: no path: {name} found no path ({res.message or res.status.value}); "
              "nothing flown", file=sys.stderr)
        return None, name, 0.0
    print(f"plan: {name}, length {res.length:.3f} m, {len(res.path)} waypoints, "
          f"{res.time_s:.3f} s; clearance at least radius {checker.radius:g} + {kept:.3f} m "
          f"(margin needed {margin:.3f} m)")
    return res.path, name, kept
