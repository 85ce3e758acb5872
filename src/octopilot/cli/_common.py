"""Arguments and helpers shared by the subcommands (one place for map loading and parsing)."""

from __future__ import annotations

import argparse

import numpy as np

from .._validate import as_bounds, parse_floats
from ..errors import InputError


def point_arg(text: str, name: str) -> np.ndarray:
    return np.array(parse_floats(text, 3, name))


def bounds_arg(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    return as_bounds(parse_floats(text, 6, "--bounds"), "--bounds")


def add_map_args(p: argparse.ArgumentParser) -> None:
    """MAP positional plus --bounds and --unknown, as every map-reading command takes them."""
    p.add_argument("map", metavar="MAP", help="OctoMap .bt/.ot file (or octopilot .npz)")
    p.add_argument("--bounds", metavar="XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX",
                   help="planning bounds (default: the map's bounding box)")
    p.add_argument("--unknown", choices=("free", "occupied"), default="free",
                   help="how unknown space counts (default free, as in the study)")


def allow_negative_values(p: argparse.ArgumentParser) -> None:
    """Let coordinates like ``-1,2,0.5`` be option values rather than unknown options."""
    import re

    p._negative_number_matcher = re.compile(r"^-[0-9.]")  # type: ignore[attr-defined]


def add_planning_args(p: argparse.ArgumentParser, *, points_required: bool,
                      planner_default: str | None, planner_help: str,
                      radius_default: str | None, radius_help: str) -> None:
    """What ``plan`` and ``fly`` both take to plan: MAP, --bounds, --unknown, --start, --goal,
    --planner, --radius, --seed, --time-limit and --option (one declaration, so the two
    commands cannot drift apart; ``fly`` may read its path from a file instead, so there the
    points are optional and the defaults come from that file)."""
    allow_negative_values(p)
    add_map_args(p)
    p.set_defaults(points_required=points_required)
    p.add_argument("--start", metavar="X,Y,Z", help="start point, metres (the map's frame)")
    p.add_argument("--goal", metavar="X,Y,Z", help="goal point, metres")
    p.add_argument("--start-lla", metavar="LAT,LON,ALT",
                   help="start as a geodetic point instead (degrees, degrees, metres), on a map "
                        "converted from georeferenced data (pip install 'octopilot[geo]')")
    p.add_argument("--goal-lla", metavar="LAT,LON,ALT", help="goal as a geodetic point")
    p.add_argument("--planner", default=planner_default, metavar="NAME", help=planner_help)
    p.add_argument("--radius", default=radius_default, metavar="R", help=radius_help)
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of randomised planners (same seed, same path)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop the planner after S seconds")
    add_option_arg(p)


def endpoint_args(args: argparse.Namespace) -> dict[str, np.ndarray | None]:
    """The cheap checks of --start/--goal and --start-lla/--goal-lla: one of each pair (both
    required where ``points_required``); returns the parsed values by name."""
    from ..geo import parse_lla

    out: dict[str, np.ndarray | None] = {}
    for end in ("start", "goal"):
        xyz = getattr(args, end)
        lla = getattr(args, f"{end}_lla")
        if xyz is not None and lla is not None:
            raise InputError(f"give --{end} or --{end}-lla, not both")
        if xyz is None and lla is None and getattr(args, "points_required", False):
            raise InputError(f"--{end} X,Y,Z (or --{end}-lla LAT,LON,ALT) is required")
        out[end] = None if xyz is None else point_arg(xyz, f"--{end}")
        out[f"{end}_lla"] = None if lla is None else parse_lla(lla, f"--{end}-lla")
    return out


def resolve_endpoint(points: dict[str, np.ndarray | None], end: str, occupancy) -> np.ndarray:
    """The local point of an end: given as X,Y,Z, or converted from LAT,LON,ALT through the
    map's georeference."""
    lla = points[f"{end}_lla"]
    if lla is None:
        value = points[end]
        assert value is not None
        return value
    if occupancy.georef is None:
        raise InputError(f"--{end}-lla: the map has no georeference (it was not converted from "
                         f"georeferenced data); give --{end} X,Y,Z")
    return occupancy.georef.to_local(lla)


def geodetic_note(occupancy, points: dict[str, np.ndarray]) -> str | None:
    """``start 47.3977 N, ...; goal ...`` for a georeferenced map (None without pyproj or a
    CRS, so plain --start/--goal keep working there)."""
    g = occupancy.georef
    if g is None or g.crs is None:
        return None
    from ..geo import format_lla

    try:
        parts = [f"{name} {format_lla(g.to_lla(p))}" for name, p in points.items()]
    except InputError:
        return None
    return "geodetic: " + "; ".join(parts)


def load_map(args: argparse.Namespace):
    from ..occupancy import OccupancyMap

    return OccupancyMap.load(args.map, bounds=bounds_arg(args.bounds), unknown=args.unknown)


def add_option_arg(p: argparse.ArgumentParser) -> None:
    """``--option NAME=VALUE`` (repeatable): a planner option, as the Python API takes it."""
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="planner option, repeatable (e.g. --option i_min=5000)")


def parse_options(items: list[str]) -> dict[str, object]:
    """``["i_min=5000", "reverse=true"]`` -> ``{"i_min": 5000, "reverse": True}``."""
    out: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name.isidentifier():
            raise InputError(f"--option must be NAME=VALUE, got {item!r}")
        out[name] = _option_value(text.strip())
    return out


def _option_value(text: str) -> object:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def check_output_path(text: str, flag: str) -> None:
    """Refuse, before any work, an output path that cannot be written: empty, a folder, in a
    folder that does not exist or is not writable (every command follows ``convert`` here)."""
    import os
    from pathlib import Path

    if not text:
        raise InputError(f"{flag} needs a file name")
    p = Path(text)
    if p.is_dir():
        raise InputError(f"{flag} {text} is a folder, not a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{flag}: output folder does not exist: {parent}")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise InputError(f"{flag}: cannot write {text} (permission denied)")


def add_rerun_args(p: argparse.ArgumentParser, what: str) -> None:
    """``--rerun``, ``--rerun-connect ADDR``, ``--rerun-save F.rrd`` (extra ``viz``)."""
    g = p.add_argument_group("live view (rerun; pip install 'octopilot[viz]')")
    g.add_argument("--rerun", action="store_true",
                   help=f"stream {what} to the rerun viewer on this machine (127.0.0.1:9876)")
    g.add_argument("--rerun-connect", metavar="ADDR",
                   help="stream to the rerun viewer at HOST:PORT (or its rerun+http:// URL)")
    g.add_argument("--rerun-save", metavar="FILE.rrd", help="save the stream as an .rrd file")


def open_liveview(args: argparse.Namespace):
    """The :class:`~octopilot.liveview.LiveView` the arguments ask for, or None; a viewer
    that does not answer is refused here, before any work."""
    connect = args.rerun_connect
    if connect is None and args.rerun:
        from ..liveview import DEFAULT_ADDRESS

        connect = DEFAULT_ADDRESS
    if connect is None and args.rerun_save is None:
        return None
    if args.rerun_save is not None:
        check_output_path(args.rerun_save, "--rerun-save")
    from ..liveview import LiveView

    return LiveView(connect=connect, save=args.rerun_save)


def compile_with_notice(planner) -> float:
    """Compile the planner's kernels before it plans (so its time excludes it), saying so once
    on stderr, with a progress bar on a terminal, when numba's cache does not hold them yet:
    the first run on a new machine. Returns the seconds it took."""
    import sys
    import threading
    import time

    if not planner.kernels or planner.kernels_cached():
        return planner.prepare()
    est = max(float(planner.compile_estimate), 1.0)
    print(f"octopilot: compiling octopilot's kernels for this machine, once: about {est:.0f} s",
          file=sys.stderr, flush=True)
    from tqdm import tqdm

    done = threading.Event()
    t0 = time.monotonic()
    with tqdm(total=round(est), unit="s", desc="compiling", file=sys.stderr, disable=None,
              leave=False, bar_format="{desc}: {bar} {n_fmt}/{total_fmt} s") as bar:
        def tick() -> None:
            while not done.wait(0.5):
                bar.n = min(int(time.monotonic() - t0), bar.total)
                bar.refresh()

        th = threading.Thread(target=tick, daemon=True)
        th.start()
        try:
            return planner.prepare()
        finally:
            done.set()
            th.join(1.0)
