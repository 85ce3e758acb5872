"""``octopilot explore``: fly to a goal through a world seen only by a simulated sensor.

Prints a progress line while it flies, then the outcome, the flight time, the path length,
the replans, the largest and median mapping and replanning latencies and the true smallest
clearance. Exit 0 when the goal was reached, 1 when it proved unreachable or no way could be
seen (the vehicle stopped in observed-free space and landed), 2 on bad input or an aborted
flight.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ._common import (
    add_rerun_args,
    allow_negative_values,
    check_output_path,
    open_liveview,
    point_arg,
)

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "explore",
        help="fly to a goal through an unseen world: simulated depth camera or lidar, map "
             "built in flight, replanning",
        description=(
            "Fly from --start to --goal through TRUTH_MAP, which the vehicle never reads: a "
            "simulated depth camera or lidar sees it from the vehicle's true pose, an OctoMap "
            "is built in flight, plans are made on it (unknown space free) and remade as it "
            "grows, and the vehicle only enters space it has observed free. Flies against "
            "`octopilot sim --map TRUTH_MAP` or PX4 SITL (their HIL_STATE_QUATERNION is the "
            "true pose: --truth)."
        ),
    )
    allow_negative_values(p)
    p.add_argument("map", metavar="TRUTH_MAP",
                   help="the world the sensor sees: OctoMap .bt/.ot, octopilot .npz, or a "
                        "Gazebo .world/.sdf (converted at --resolution)")
    p.add_argument("--start", required=True, metavar="X,Y,Z",
                   help="where the flight starts, in the air above the vehicle (world ENU)")
    p.add_argument("--goal", required=True, metavar="X,Y,Z", help="the goal, metres")
    p.add_argument("--sensor", default="depth", metavar="depth|lidar",
                   help="depth: 424x240 px, 87x58 deg, 0.2-8 m, 15 Hz, sigma 2%% of depth; "
                        "lidar: 16 beams +-15 deg, 0.2 deg steps, 30 m, 10 Hz (default depth)")
    p.add_argument("--range", type=float, default=None, metavar="M",
                   help="the sensor's maximum range, metres")
    p.add_argument("--fov", type=float, default=None, metavar="DEG",
                   help="the sensor's field of view: horizontal (depth) or vertical (lidar)")
    p.add_argument("--map-range", type=float, default=None, metavar="M",
                   help="returns beyond M metres clear space but mark nothing (default 3.5 "
                        "for the depth camera: farther returns, placed at the vehicle's "
                        "estimate, put cells in front of surfaces; the lidar's range)")
    # the literal is flight.explore.DECIMATION (importing it here would load numpy and the
    # flight stack for every command's parser); a test holds the two equal
    p.add_argument("--decimation", type=int, default=4, metavar="K",
                   help="the depth camera's decimation filter: each K x K block of pixels "
                        "to the median of its depths before mapping (default 4; 1: raw)")
    p.add_argument("--radius", type=float, default=0.4, metavar="R",
                   help="vehicle radius, metres (default 0.4)")
    p.add_argument("--speed", type=float, default=1.0, metavar="V",
                   help="top speed, m/s (default 1.0)")
    p.add_argument("--resolution", type=float, default=None, metavar="M",
                   help="the vehicle map's cell, metres (default the truth's; 0.1 for a world)")
    p.add_argument("--planner", default="thetastar", metavar="NAME",
                   help="planner of every (re)plan (default thetastar)")
    p.add_argument("--time-limit", type=float, default=0.3, metavar="S",
                   help="bound on each replan, seconds (default 0.3)")
    p.add_argument("--replan-period", type=float, default=2.0, metavar="S",
                   help="replan at least every S vehicle seconds (default 2)")
    p.add_argument("--margin", default="auto", metavar="auto|M",
                   help="metres beyond --radius plans keep and the observed-free ball holds "
                        "(auto: the tracking error PX4's accuracy implies at --speed)")
    p.add_argument("--connect", default="udpin:0.0.0.0:14540", metavar="URL",
                   help="MAVLink Offboard link (default udpin:0.0.0.0:14540: PX4 SITL's)")
    p.add_argument("--truth", default="udpin:0.0.0.0:19410", metavar="URL",
                   help="where the true pose arrives (HIL_STATE_QUATERNION; default "
                        "udpin:0.0.0.0:19410, PX4 SIH's and the sim's)")
    p.add_argument("--vision", metavar="URL",
                   help="external position source for PX4 (as fly --vision; the same URL as "
                        "--truth shares the link)")
    p.add_argument("--origin", metavar="X,Y,Z",
                   help="world position of the vehicle's local origin (default: the ground "
                        "point below --start)")
    p.add_argument("--ceiling", type=float, default=None, metavar="Z",
                   help="world z plans stay below (default 1.5 m above the higher of start and "
                        "goal: the camera cannot see what a steep climb enters)")
    p.add_argument("--goal-tolerance", type=float, default=None, metavar="M",
                   help="where the built map has an obstacle nearer the goal than a plan's "
                        "end keeps, plans end at the free point nearest it within M (default "
                        "a cell of the map)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="vehicle seconds before giving up (default 4x the straight line at "
                        "--speed, plus 60)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="sensor noise seed")
    p.add_argument("--map-out", metavar="MAP.bt", help="write the built map (.bt or .npz)")
    p.add_argument("--log", metavar="FLIGHT.csv",
                   help="write the flight log (CSV), and the explorer's decisions (each "
                        "replan and its outcome, vetoes, retreats) to FLIGHT.events.jsonl")
    p.add_argument("--plot", metavar="FILE.html",
                   help="3D view of the truth, the built map, every plan and the flown track")
    p.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the autopilot's HEARTBEAT (default 10)")
    add_rerun_args(p, "the truth, the map as it is built, every plan and the flight")
    p.set_defaults(func=run)


def _positive(name: str, v: float | None) -> None:
    from ..errors import InputError

    if v is not None and not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be positive, got {v:g}")


def load_truth(path: str, resolution: float | None):
    """The truth map: a map file, or a Gazebo world converted at ``resolution`` (0.1 m)."""
    from ..occupancy import OccupancyMap

    if Path(path).suffix.lower() in (".world", ".sdf"):
        from ..world.convert import world_to_map

        return world_to_map(path, resolution=resolution or 0.1).map
    return OccupancyMap.load(path)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..errors import InputError
    from ..flight.connection import parse_connection
    from ..flight.explore import explore, make_sensor
    from ..flight.pose import check_pose_url

    start = point_arg(args.start, "--start")
    goal = point_arg(args.goal, "--goal")
    for name, v in (("--radius", args.radius), ("--speed", args.speed),
                    ("--resolution", args.resolution), ("--time-limit", args.time_limit),
                    ("--replan-period", args.replan_period), ("--map-range", args.map_range),
                    ("--timeout", args.timeout)):
        _positive(name, v)
    margin: float | str = "auto"
    if str(args.margin).strip().lower() != "auto":
        try:
            margin = float(args.margin)
        except ValueError:
            raise InputError(f"--margin must be 'auto' or metres >= 0, got {args.margin!r}")\
                from None
        if not (math.isfinite(margin) and margin >= 0):
            raise InputError(f"--margin must be 'auto' or metres >= 0, got {args.margin!r}")
    sensor = make_sensor(args.sensor, max_range=args.range, fov_deg=args.fov,
                         decimation=args.decimation)
    parse_connection(args.connect, "--connect")
    truth_url = check_pose_url(args.truth, "--truth").text
    vision_url = check_pose_url(args.vision, "--vision").text if args.vision else None
    origin = point_arg(args.origin, "--origin") if args.origin else None
    for flag, out in (("--map-out", args.map_out), ("--log", args.log), ("--plot", args.plot)):
        if out is not None:
            check_output_path(out, flag)
    if args.plot is not None and not args.plot.lower().endswith(".html"):
        raise InputError(f"--plot must end in .html, got {args.plot!r}")
    if args.plot is not None:
        from ..viz import require_plotting

        require_plotting("html")
    truth = load_truth(args.map, args.resolution)
    live = open_liveview(args)  # a viewer that does not answer is refused before flying
    try:
        res = explore(truth, start, goal, connect=args.connect, truth_link=truth_url,
                      vision=vision_url, sensor=sensor, radius=args.radius, speed=args.speed,
                      origin=origin, resolution=args.resolution, planner=args.planner,
                      time_limit=args.time_limit, replan_period=args.replan_period,
                      map_range=args.map_range, margin=margin, map_out=args.map_out,
                      log_path=args.log, timeout=args.timeout, seed=args.seed,
                      progress=lambda line: print(line, flush=True),
                      heartbeat_timeout=args.heartbeat_timeout, ceiling=args.ceiling,
                      goal_tolerance=args.goal_tolerance, live=live,
                      listeners=[live.flight_row] if live is not None else ())
    finally:
        if live is not None:
            live.close()
    fm = res.frame_ms
    print(f"{res.status}: {res.message}")
    print(f"flight {res.flight_time_s:.1f} s, {res.path_length:.2f} m flown, "
          f"{res.replans} replans, {res.frames} frames ({res.frame_rate:.1f} Hz)")
    if len(fm):
        print(f"frame integration (ray casting + map + clearance): median "
              f"{np.median(fm[:, 2]):.1f} ms, 95th percentile {np.percentile(fm[:, 2], 95):.1f} "
              f"ms, largest {fm[:, 2].max():.1f} ms")
    if len(res.replan_ms):
        print(f"replanning: median {np.median(res.replan_ms):.1f} ms, largest "
              f"{res.replan_ms.max():.1f} ms ({len(res.replan_ms)} plans)")
    if math.isfinite(res.true_min_clearance):
        flag = "" if res.true_min_clearance >= args.radius else \
            f"  WARNING: inside the {args.radius:g} m radius"
        print(f"true smallest clearance {res.true_min_clearance:.3f} m{flag}")
    if res.map_path is not None:
        print(f"built map: {res.map_path}")
    if args.plot:
        from ..viz import plot_3d_html

        paths = {f"plan {i + 1}": p for i, p in enumerate(res.plans)}
        paths["flown (estimate)"] = res.track
        if res.truth is not None:
            paths["flown (truth)"] = res.truth
        plot_3d_html(res.built_map, paths, start, goal, args.plot, overlay=truth,
                     title=f"explore: {Path(args.map).name}, {args.sensor}, {res.status}")
        print(f"plot: {args.plot}")
    return 0 if res.reached else 1
