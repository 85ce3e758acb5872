"""``octopilot convert WORLD -o MAP.bt``: a Gazebo world's collision geometry as an OctoMap.

Solids are filled, every other cell inside the bounds is written as free, the tree is pruned.
"""

from __future__ import annotations

import argparse
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="voxelise a Gazebo world into an OctoMap .bt (or .npz)",
        description="Voxelise the collision geometry of a Gazebo/SDF world into an OctoMap: "
                    "occupied where a solid overlaps a cell, free elsewhere inside the bounds.",
    )
    p.add_argument("world", metavar="WORLD", help=".world or .sdf file")
    p.add_argument("-o", "--output", required=True, metavar="MAP",
                   help="output map: .bt (OctoMap binary) or .npz (octopilot's own, fast)")
    p.add_argument("--resolution", type=float, default=0.05, metavar="M",
                   help="cell size in metres (default 0.05)")
    p.add_argument("--model-path", action="append", default=[], metavar="DIR",
                   help="folder of Gazebo models for model:// URIs (repeatable; searched "
                        "before GAZEBO_MODEL_PATH and SDF_PATH)")
    p.add_argument("--bounds", metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="region to map (default: the scene's extent plus --margin)")
    p.add_argument("--margin", type=float, default=0.5, metavar="M",
                   help="free space around the scene when --bounds is not given (default 0.5)")
    p.add_argument("--ground", action="store_true",
                   help="turn ground planes into a floor slab one cell thick")
    p.add_argument("--surface-only", action="store_true",
                   help="hollow shells instead of filled solids (what binvox produces)")
    p.add_argument("-q", "--quiet", action="store_true", help="no notices, no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .._validate import parse_floats
    from ..world import convert_world

    t0 = time.perf_counter()
    bounds = parse_floats(args.bounds, 6, "--bounds") if args.bounds else None
    conv = convert_world(
        args.world, args.output, resolution=args.resolution, bounds=bounds,
        margin=args.margin, ground=args.ground, surface_only=args.surface_only,
        model_paths=args.model_path, progress=not args.quiet and sys.stderr.isatty(),
    )
    if not args.quiet:
        for note in conv.notices:
            print(f"octopilot: notice: {note}", file=sys.stderr)
    print(conv.summary(args.output, total_seconds=time.perf_counter() - t0))
    return 0
