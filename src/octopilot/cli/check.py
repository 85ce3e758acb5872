"""``octopilot check MAP --point X,Y,Z [--radius R]``: clearance and whether the vehicle fits."""

from __future__ import annotations

import argparse

from .._validate import as_radius
from ._common import add_map_args, bounds_arg, point_arg


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="clearance at a point and whether a vehicle of radius R fits")
    add_map_args(p)
    p.add_argument("--point", required=True, metavar="X,Y,Z")
    p.add_argument("--radius", default="0.4", help="vehicle radius in metres (default 0.4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..collision import CollisionChecker
    from ..sparse import open_map

    point = point_arg(args.point, "--point")
    radius = as_radius(args.radius, "--radius")
    m = open_map(args.map, bounds=bounds_arg(args.bounds), unknown=args.unknown, radius=radius)
    chk = CollisionChecker(m, radius, clearance_range=max(2.0, 2 * radius))
    inside = m.contains(point)
    clearance = float(chk.clearance(point.reshape(1, 3))[0])
    free = chk.point_free(point)
    shown = (f"{clearance:.3f} m" if clearance < chk.clearance_range
             else f">= {chk.clearance_range:.3f} m")
    where = "" if inside else " (outside the bounds)"
    verdict = "free" if free else "NOT free"
    print(f"point {point.tolist()}{where}: clearance {shown}; {verdict} for radius {radius:g} m")
    return 0 if free else 1
