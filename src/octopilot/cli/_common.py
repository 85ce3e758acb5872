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
