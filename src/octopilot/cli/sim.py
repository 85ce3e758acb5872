"""``octopilot sim``: a simulated PX4 multirotor on UDP, the target of ``octopilot fly``.

It binds 14580 and sends to 127.0.0.1:14540 like PX4 SITL's offboard link, so ``octopilot fly``
with its default ``--connect udpin:0.0.0.0:14540`` finds it. ``--speedup`` runs sim time
faster than wall time (every PX4 timer with it). Stops on Ctrl-C or after ``--duration``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sim",
        help="run a simulated PX4 vehicle (MAVLink over UDP) to fly against",
        description=(
            "Simulated PX4 multirotor speaking MAVLink 2 over UDP like PX4 SITL's offboard "
            "link (HEARTBEAT, Offboard rules, COMMAND_ACK, landing and auto-disarm). Not a "
            "substitute for PX4: a point mass under PX4's default position/velocity gains."
        ),
    )
    p.add_argument("--bind", default="0.0.0.0:14580", metavar="HOST:PORT",
                   help="local UDP address (default 0.0.0.0:14580, PX4 SITL's)")
    p.add_argument("--target", default="127.0.0.1:14540", metavar="HOST:PORT",
                   help="where to send before anyone talks to it (default 127.0.0.1:14540)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="sim time runs K times faster than wall time (default 1, max 50)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of sim time (default: run until Ctrl-C)")
    p.add_argument("--system-id", type=int, default=1, metavar="N", help="MAVLink system id")
    p.add_argument("--reject-offboard", action="store_true",
                   help="fault injection: refuse OFFBOARD (COMMAND_ACK 1)")
    p.add_argument("--reject-arm", action="store_true",
                   help="fault injection: refuse arming (COMMAND_ACK 1)")
    p.add_argument("--drop-position-after", type=float, default=None, metavar="S",
                   help="fault injection: stop sending LOCAL_POSITION_NED after S sim seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..flight.sim import SimConfig, SimVehicle, parse_address

    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0 seconds, got {args.duration:g}")
    if not 1 <= args.system_id <= 255:
        raise InputError(f"--system-id must be 1..255, got {args.system_id}")
    cfg = SimConfig(bind=parse_address(args.bind, "--bind", bind=True),
                    target=parse_address(args.target, "--target"), speedup=args.speedup,
                    system_id=args.system_id, reject_offboard=args.reject_offboard,
                    reject_arm=args.reject_arm,
                    drop_position_after=args.drop_position_after)
    sim = SimVehicle(cfg)
    host, port = sim.address
    print(f"octopilot sim: PX4-like vehicle {cfg.system_id} on udp {host}:{port}, sending to "
          f"{cfg.target[0]}:{cfg.target[1]}, speed-up {cfg.speedup:g}x", flush=True)
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        print("octopilot sim: stopped", file=sys.stderr)
    finally:
        sim.close()
    return 0
