"""``octopilot convert WORLD -o MAP.bt``: a Gazebo world's collision geometry as an OctoMap.

Solids are filled, every other cell inside the bounds is written as free, the tree is pruned.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="voxelise a Gazebo world (or map a ROS 2 bag's point clouds) into an OctoMap .bt",
        description="Voxelise the collision geometry of a Gazebo/SDF world into an OctoMap: "
                    "occupied where a solid overlaps a cell, free elsewhere inside the bounds. "
                    "Given a ROS 2 bag (.mcap, .db3 or a bag folder) with --cloud-topic, build "
                    "the OctoMap its point clouds see instead, with OctoMap's sensor model "
                    "(what octomap_server does, offline).",
    )
    p.add_argument("world", metavar="WORLD|BAG", help=".world or .sdf file, or a ROS 2 bag")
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
    g = p.add_argument_group("from a ROS 2 bag (pip install 'octopilot[ros]')")
    g.add_argument("--cloud-topic", metavar="TOPIC",
                   help="sensor_msgs/PointCloud2 topic (points in the pose's child frame)")
    g.add_argument("--pose-topic", metavar="TOPIC",
                   help="the sensor's pose: nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                        "PoseWithCovarianceStamped or TransformStamped")
    g.add_argument("--tf", metavar="PARENT:CHILD",
                   help="the sensor's pose from /tf instead, e.g. map:base_link")
    g.add_argument("--max-range", type=float, default=-1.0, metavar="M",
                   help="cut rays at this range: cleared, not marked (default: no limit)")
    g.add_argument("--pose-tolerance", type=float, default=0.05, metavar="S",
                   help="skip a cloud with no pose within this many seconds (default 0.05)")
    g.add_argument("--discretize", action="store_true",
                   help="one ray per end cell (OctoMap's discretize: faster on dense clouds, "
                        "clears some surface cells that rays graze)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .._validate import parse_floats
    from ..world import convert_world

    t0 = time.perf_counter()
    bounds = parse_floats(args.bounds, 6, "--bounds") if args.bounds else None
    from ..bags import is_bag_path

    if args.cloud_topic is not None or is_bag_path(args.world):
        return _run_bag(args, bounds, t0)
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


def _run_bag(args: argparse.Namespace, bounds: Any, t0: float) -> int:
    from pathlib import Path

    from ..bags import bag_to_map
    from ..errors import InputError
    from ._common import check_output_path

    if args.cloud_topic is None:
        raise InputError(f"{args.world} is a ROS 2 bag: name its point clouds with --cloud-topic")
    check_output_path(args.output, "-o")
    if Path(args.output).suffix.lower() not in (".bt", ".npz"):
        raise InputError(f"-o {args.output}: the map must be a .bt or .npz file")
    show = not args.quiet and sys.stderr.isatty()

    def progress(items, total):
        from tqdm import tqdm

        return tqdm(items, total=total, desc="clouds", unit="frame", file=sys.stderr,
                    disable=not show, leave=False)

    occ, conv = bag_to_map(args.world, cloud_topic=args.cloud_topic, pose_topic=args.pose_topic,
                           tf=args.tf, resolution=args.resolution, bounds=bounds,
                           max_range=args.max_range, tolerance=args.pose_tolerance,
                           discretize=args.discretize, progress=progress)
    occ.save(args.output)
    c = occ.counts()
    print(f"{args.output}: {conv.frames} clouds ({conv.bag_seconds:.1f} s of bag, "
          f"{conv.points:,} points; {conv.skipped} skipped, no pose within "
          f"{args.pose_tolerance:g} s) at {args.resolution:g} m: {c['occupied']:,} occupied, "
          f"{c['free']:,} free cells, {time.perf_counter() - t0:.1f} s")
    return 0
