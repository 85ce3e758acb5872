"""``octopilot info MAP``: resolution, bounds, cell counts and memory of a map."""

from __future__ import annotations

import argparse
import time

from ._common import add_map_args, load_map


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a map: resolution, bounds, cells, memory")
    add_map_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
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
