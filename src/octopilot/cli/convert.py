"""``octopilot convert WORLD -o MAP.bt``: a Gazebo world's collision geometry as an OctoMap.

Solids are filled, every other cell inside the bounds is written as free, the tree is pruned.
``octopilot convert DEM.tif [CLOUD.laz ...] -o MAP.bt`` does the same for field data: the ground
solid below an elevation model, every cell a point falls in occupied, shifted to a local origin
that the map records with its CRS (:mod:`octopilot.world.survey`).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="voxelise a Gazebo world, an elevation model and point clouds, or a ROS 2 bag's "
             "point clouds into an OctoMap .bt",
        description="Voxelise the collision geometry of a Gazebo/SDF world into an OctoMap: "
                    "occupied where a solid overlaps a cell, free elsewhere inside the bounds. "
                    "Given a ROS 2 bag (.mcap, .db3 or a bag folder) with --cloud-topic, build "
                    "the OctoMap its point clouds see instead, with OctoMap's sensor model "
                    "(what octomap_server does, offline). Given an elevation model (GeoTIFF and "
                    "other GDAL rasters) and/or point clouds (.las, .laz, .ply, .pcd), the "
                    "ground is solid below the terrain and every cell a point falls in is "
                    "occupied; projected coordinates are shifted to a local origin that the "
                    "map records with its CRS, so plan and fly take --start-lla on it.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help=".world or .sdf file; or a ROS 2 bag; or a DEM and/or point clouds")
    p.add_argument("-o", "--output", required=True, metavar="MAP",
                   help="output map: .bt (OctoMap binary) or .npz (octopilot's own, fast)")
    p.add_argument("--resolution", type=float, default=0.05, metavar="M",
                   help="cell size in metres (default 0.05)")
    p.add_argument("--model-path", action="append", default=[], metavar="DIR",
                   help="folder of Gazebo models for model:// URIs (repeatable; searched "
                        "before GAZEBO_MODEL_PATH and SDF_PATH)")
    p.add_argument("--bounds", metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="region to map (default: the scene's extent plus --margin)")
    p.add_argument("--margin", type=float, default=None, metavar="M",
                   help="free space around the scene when --bounds is not given (default 0.5; "
                        "for field data 5: room to fly over the highest point)")
    p.add_argument("--ground", action="store_true",
                   help="turn ground planes into a floor slab one cell thick")
    p.add_argument("--surface-only", action="store_true",
                   help="hollow shells instead of filled solids (what binvox produces)")
    p.add_argument("-q", "--quiet", action="store_true", help="no notices, no progress bar")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="field data: print where the time went, step by step")
    f = p.add_argument_group("from an elevation model and point clouds "
                             "(pip install 'octopilot[geo]')")
    f.add_argument("--crs", metavar="CRS",
                   help="CRS of inputs that name none, e.g. EPSG:32632 (PLY and PCD files never "
                        "do; a LAS file or GeoTIFF names its own)")
    f.add_argument("--origin", metavar="E,N,H",
                   help="CRS point of the map's local (0, 0, 0) (default: the data's centre "
                        "rounded to 10 m, at height 0); --bounds are local coordinates")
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
    from ..errors import InputError
    from ..world.survey import is_survey_input

    if any(is_survey_input(p) for p in args.inputs):
        return _run_survey(args, bounds, t0)
    if len(args.inputs) > 1:
        raise InputError(f"convert takes one world or bag, got {len(args.inputs)} inputs "
                         "(several inputs are for an elevation model and point clouds)")
    if args.crs is not None or args.origin is not None:
        raise InputError("--crs and --origin are for elevation models and point clouds")
    args.world = args.inputs[0]
    if args.cloud_topic is not None or is_bag_path(args.world):
        return _run_bag(args, bounds, t0)
    conv = convert_world(
        args.world, args.output, resolution=args.resolution, bounds=bounds,
        margin=0.5 if args.margin is None else args.margin, ground=args.ground,
        surface_only=args.surface_only,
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


def _run_survey(args: argparse.Namespace, bounds: Any, t0: float) -> int:
    from pathlib import Path

    from .._validate import parse_floats
    from ..errors import InputError
    from ..world.survey import FIELD_MARGIN, survey_to_bt, survey_to_map
    from ._common import check_output_path

    for flag, given in (("--cloud-topic", args.cloud_topic), ("--ground", args.ground),
                        ("--surface-only", args.surface_only), ("--model-path", args.model_path)):
        if given:
            raise InputError(f"{flag} is for worlds and bags, not elevation models or clouds")
    check_output_path(args.output, "-o")
    if Path(args.output).suffix.lower() not in (".bt", ".npz"):
        raise InputError(f"-o {args.output}: the map must be a .bt or .npz file")
    origin = parse_floats(args.origin, 3, "--origin") if args.origin else None
    show = not args.quiet and sys.stderr.isatty()

    def progress(chunks, total):
        from tqdm import tqdm

        bar = tqdm(total=total, desc="points", unit="pt", unit_scale=True, file=sys.stderr,
                   disable=not show, leave=False)
        with bar:
            for c in chunks:
                bar.update(len(c))
                yield c

    margin = FIELD_MARGIN if args.margin is None else args.margin
    options = dict(resolution=args.resolution, bounds=bounds, margin=margin,
                   origin=origin, crs=args.crs, progress=progress)
    if Path(args.output).suffix.lower() == ".bt":  # written from columns: no dense grid
        conv = survey_to_bt(args.inputs, args.output, **options)
    else:
        conv = survey_to_map(args.inputs, **options)
        try:
            conv.map.save(args.output)
        except OSError as exc:
            raise InputError(f"cannot write {args.output}: {exc.strerror or exc}") from exc
    if not args.quiet:
        for note in conv.notices:
            print(f"octopilot: notice: {note}", file=sys.stderr)
    if args.verbose:
        for name, secs in conv.phases:
            print(f"octopilot: {secs:8.2f} s  {name}", file=sys.stderr)
    print(conv.summary(args.output, total_seconds=time.perf_counter() - t0))
    return 0
