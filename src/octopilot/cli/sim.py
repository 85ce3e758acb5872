"""``octopilot sim``: a simulated PX4 multirotor on UDP, the target of ``octopilot fly``.

It binds 14580 and sends to 127.0.0.1:14540 like PX4 SITL's offboard link, so ``octopilot fly``
with its default ``--connect udpin:0.0.0.0:14540`` finds it. ``--speedup`` runs sim time
faster than wall time (every PX4 timer with it). Stops on Ctrl-C or after ``--duration``.

``--map MAP`` puts the vehicle in a map (loaded as every command loads one): it starts on the
ground below ``--start`` (world ENU, its local NED origin), stands and lands on the tops of
occupied cells, and crashes (STATUSTEXT, disarm) when its ball of ``--vehicle-radius``
touches an obstacle in the air; each collision is also printed on stderr.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ._common import allow_negative_values

__all__ = ["register", "run"]

_DEFAULT_VEHICLE_RADIUS = 0.4


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run a simulated PX4 vehicle (MAVLink over UDP) to fly against",
        description=(
            "Simulated PX4 multirotor speaking MAVLink 2 over UDP like PX4 SITL's offboard "
            "link (HEARTBEAT, Offboard rules, COMMAND_ACK, landing and auto-disarm). Not a "
            "substitute for PX4: a point mass under PX4's default position/velocity gains. "
            "Without --map it knows only the ground plane; with it, it stands on the map's "
            "obstacles and crashes into them."
        ),
    )
    allow_negative_values(p)
    p.add_argument("--bind", default="0.0.0.0:14580", metavar="HOST:PORT",
                   help="local UDP address (default 0.0.0.0:14580, PX4 SITL's)")
    p.add_argument("--target", default="127.0.0.1:14540", metavar="HOST:PORT",
                   help="where to send before anyone talks to it (default 127.0.0.1:14540)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="sim time runs K times faster than wall time (default 1, max 50)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of sim time (default: run until Ctrl-C)")
    p.add_argument("--system-id", type=int, default=1, metavar="N", help="MAVLink system id")
    p.add_argument("--map", metavar="MAP",
                   help="OctoMap .bt/.ot file (or octopilot .npz) the vehicle flies in: it "
                        "lands on occupied cells' tops and crashes into obstacles")
    p.add_argument("--bounds", metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="with --map: the part of the map to load (default: all of it)")
    p.add_argument("--unknown", choices=("free", "occupied"), default="free",
                   help="with --map: how unknown space counts (default free)")
    p.add_argument("--start", metavar="X,Y,Z",
                   help="with --map: world position the vehicle starts on (it stands on the "
                        "surface below it; its local NED origin, what `octopilot fly "
                        "--origin` names); default 0,0,0: the ground at the world origin")
    p.add_argument("--vehicle-radius", type=float, default=None, metavar="R",
                   help=f"with --map: radius of the vehicle's ball for collisions, metres "
                        f"(default {_DEFAULT_VEHICLE_RADIUS:g}; a path planned for exactly this "
                        f"radius grazes corners by the tracking error: plan with 0.1 m more)")
    p.add_argument("--nav", choices=("gps", "vision", "exact"), default="gps",
                   help="the position estimate the vehicle flies on, as PX4's EKF2 gives it "
                        "(calibrated on the real PX4 SIH): gps (default) wanders 0.4 m "
                        "(median) from the truth; vision fuses the ODOMETRY poses `octopilot "
                        "fly --vision` forwards (none: no position, arming refused); exact "
                        "is the truth")
    p.add_argument("--nav-seed", type=int, default=None, metavar="N",
                   help="seed of the estimator's error (default: random)")
    p.add_argument("--truth-target", default="127.0.0.1:19410", metavar="HOST:PORT|none",
                   help="where to send the ground truth (HIL_STATE_QUATERNION, 25 Hz, as PX4 "
                        "SIH sends to 19410; default 127.0.0.1:19410), or none")
    p.add_argument("--reject-offboard", action="store_true",
                   help="fault injection: refuse OFFBOARD (COMMAND_ACK 1)")
    p.add_argument("--reject-arm", action="store_true",
                   help="fault injection: refuse arming (COMMAND_ACK 1)")
    p.add_argument("--drop-position-after", type=float, default=None, metavar="S",
                   help="fault injection: stop sending LOCAL_POSITION_NED S sim seconds after "
                        "arming")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..flight.sim import SimConfig, SimVehicle, SimWorld, parse_address
    from ._common import load_map, point_arg

    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0 seconds, got {args.duration:g}")
    if not 1 <= args.system_id <= 255:
        raise InputError(f"--system-id must be 1..255, got {args.system_id}")
    if args.map is None:
        given = [f for f, v in (("--start", args.start), ("--bounds", args.bounds),
                                ("--vehicle-radius", args.vehicle_radius)) if v is not None]
        if given:
            raise InputError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} --map "
                             "(without a map the sim knows only the ground plane)")
    cfg = SimConfig(bind=parse_address(args.bind, "--bind", bind=True),
                    target=parse_address(args.target, "--target"), speedup=args.speedup,
                    system_id=args.system_id, reject_offboard=args.reject_offboard,
                    reject_arm=args.reject_arm,
                    drop_position_after=args.drop_position_after, nav=args.nav,
                    nav_seed=args.nav_seed,
                    truth_target=None if args.truth_target.strip().lower() == "none" else
                    parse_address(args.truth_target, "--truth-target"))
    world = None
    if args.map is not None:
        radius = _DEFAULT_VEHICLE_RADIUS if args.vehicle_radius is None else args.vehicle_radius
        start = None if args.start is None else point_arg(args.start, "--start")
        world = SimWorld(load_map(args), radius=radius, start=start)

    def report(line: str) -> None:
        print(f"octopilot sim: {line}", file=sys.stderr, flush=True)

    sim = SimVehicle(cfg, world=world, report=report)
    host, port = sim.address
    where = "" if world is None else \
        (f", map {args.map} (vehicle radius {world.radius:g} m), start world "
         f"{','.join(f'{v:g}' for v in world.start.round(3))}")
    truth = "" if cfg.truth_target is None else \
        f", truth to {cfg.truth_target[0]}:{cfg.truth_target[1]}"
    print(f"octopilot sim: PX4-like vehicle {cfg.system_id} on udp {host}:{port}, sending to "
          f"{cfg.target[0]}:{cfg.target[1]}, speed-up {cfg.speedup:g}x, {cfg.nav} "
          f"navigation{truth}{where}", flush=True)
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        print("octopilot sim: stopped", file=sys.stderr)
    finally:
        sim.close()
    return 0
