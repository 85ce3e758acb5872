"""``octopilot info MAP``: resolution, bounds, cell counts and memory of a map."""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from ._common import add_map_args, load_map


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a map: resolution, bounds, cells, memory")
    add_map_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    t0 = time.perf_counter()
    if Path(args.map).suffix.lower() in (".bt", ".ot"):
        from .._octree_io import read_tree
        from ..geo import GeoReference
        from ..occupancy import MAX_GRID_CELLS, OccupancyMap
        from ._common import bounds_arg

        tree = read_tree(args.map)
        bounds = bounds_arg(args.bounds)
        b = tree.metric_bounds if bounds is None else bounds
        _, shape = OccupancyMap.grid_for(b, tree.resolution, max_cells=math.inf)
        cells = float(np.prod(np.array(shape, dtype=np.float64)))
        if cells > MAX_GRID_CELLS:  # too big to hold densely: what the tree itself says
            return _tree_info(args.map, tree, b, cells, GeoReference.from_comment_lines(
                list(tree.comments)), time.perf_counter() - t0)
        m = OccupancyMap.from_tree(tree, bounds=bounds, unknown=args.unknown)
    else:
        m = load_map(args)
    t_load = time.perf_counter() - t0
    c = m.counts()
    total = sum(c.values())
    b = m.bounds
    _ = m.clearance_field  # report the memory a checker needs, not just the grid
    print(f"map         {args.map}")
    print(f"resolution  {m.resolution:g} m")
    print(f"bounds      x {b[0, 0]:g}..{b[1, 0]:g}  y {b[0, 1]:g}..{b[1, 1]:g}  "
          f"z {b[0, 2]:g}..{b[1, 2]:g} m")
    print(f"grid        {m.shape[0]} x {m.shape[1]} x {m.shape[2]} = {total:,} cells")
    for k in ("occupied", "free", "unknown"):
        print(f"{k:<11} {c[k]:>12,} ({100.0 * c[k] / total:5.1f} %)")
    print(f"unknown is  {m.unknown}")
    if m.georef is not None:
        print(f"georef      {m.georef.describe()}")
    print(f"memory      {m.nbytes / 2**20:.1f} MiB (grid + clearance field)")
    print(f"loaded in   {t_load:.2f} s")
    return 0


def _tree_info(path, tree, b, cells: float, georef, t_load: float) -> int:
    """``info`` of a tree whose dense grid would not fit: its own figures."""
    print(f"map         {path}")
    print(f"resolution  {tree.resolution:g} m")
    print(f"bounds      x {b[0, 0]:g}..{b[1, 0]:g}  y {b[0, 1]:g}..{b[1, 1]:g}  "
          f"z {b[0, 2]:g}..{b[1, 2]:g} m")
    what = "inner nodes" if tree.kind == 0 else "nodes"  # .bt records inner nodes only
    print(f"tree        {tree.leaves:,} leaves, {len(tree.codes):,} {what}")
    print(f"grid        {cells:,.0f} cells: about {cells * 6 / 1e9:.3g} GB as a dense grid with "
          "its clearance field, too big to hold; plan and check read it as a sparse map "
          "(blocks near obstacles only), fly reads a part of it with --bounds")
    if georef is not None:
        print(f"georef      {georef.describe()}")
    print(f"loaded in   {t_load:.2f} s")
    return 0
