"""First contact: cold and warm wall times of octopilot's commands, and the .bt reader's speed.

Cold: a fresh ``$OCTOPILOT_CACHE`` (numba compiles every kernel the command runs, as on a new
machine); warm: the same command again with that cache. Each command runs as a user runs it
(``python -m octopilot ...`` in its own process), on the test zone converted at the study's
0.068 m, scenario B (0, 0, 1) -> (-5, -7.5, 1). Printed beside issue 13's targets: cold
``plan --planner thetastar`` at most 12 s, warm at most 1.0 s; the planning time the command
prints (compilation excluded); reading the test zone's ``.bt`` at most 0.2 s, and at least 20 M
leaves/s on a large tree (a 512 x 512 x 64 grid of random cells, 16 M leaves, against
octomap-python's leaf iterator on the test zone in the same run).

Run: ``python benchmarks/bench_startup.py [--commands plan:thetastar,plan:astar,...]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
START, GOAL = "0,0,1", "-5,-7.5,1"
DEFAULT = "plan:thetastar,plan:astar,plan:rrtstar,plan:rrtstar-opt,check,convert,info"


def run(argv: list[str], cache: Path) -> tuple[float, str]:
    env = {**os.environ, "OCTOPILOT_CACHE": str(cache)}
    env.pop("NUMBA_CACHE_DIR", None)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "octopilot", *argv], capture_output=True,
                       text=True, env=env, timeout=900)
    took = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        sys.exit(f"octopilot {' '.join(argv)} failed: {r.stderr.strip()}")
    return took, r.stdout + r.stderr


def command(name: str, bt: Path, out: Path) -> list[str]:
    world = REPO / "src" / "octopilot" / "data" / "test_zone.world"
    models = REPO / "src" / "octopilot" / "data" / "models"
    if name.startswith("plan:"):
        return ["plan", str(bt), "--start", START, "--goal", GOAL, "--planner",
                name.split(":", 1)[1], "--seed", "0"]
    return {
        "check": ["check", str(bt), "--point", START, "--radius", "0.4"],
        "info": ["info", str(bt)],
        "convert": ["convert", str(world), "--model-path", str(models), "-o",
                    str(out / "tz2.bt"), "--resolution", "0.068"],
    }[name]


def reader_figures(bt: Path, tmp: Path) -> None:
    from octopilot._octree_io import read_tree
    from octopilot.occupancy import OccupancyMap

    OccupancyMap.from_octomap(bt)  # compile or load the kernels first
    fast = min(_timed(lambda: OccupancyMap.from_octomap(bt)) for _ in range(5))
    lib = _timed(lambda: OccupancyMap.from_octomap_library(bt))
    leaves = read_tree(bt).leaves
    print(f"test zone .bt ({leaves:,} leaves): compiled reader {fast:.3f} s (target 0.2 s), "
          f"octomap-python {lib:.3f} s: {lib / fast:.0f}x")
    rng = np.random.default_rng(0)
    big = OccupancyMap.from_array((rng.random((512, 512, 64)) < 0.3).astype(np.uint8),
                                  resolution=0.1)
    path = big.save(tmp / "big.bt")
    n = read_tree(path).leaves
    t = min(_timed(lambda: OccupancyMap.from_octomap(path)) for _ in range(3))
    print(f"large tree ({n / 1e6:.1f} M leaves): {t:.3f} s, {n / t / 1e6:.1f} M leaves/s "
          "(target 20)")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", default=DEFAULT, help=f"comma-separated (default {DEFAULT})")
    args = ap.parse_args()
    names = [c.strip() for c in args.commands.split(",") if c.strip()]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        warm_cache = tmp / "warm"
        print("converting the test zone at 0.068 m ...", flush=True)
        run(command("convert", tmp / "unused.bt", tmp), warm_cache)
        bt = tmp / "tz2.bt"
        reader_figures(bt, tmp)
        rows = []
        for name in tqdm(names, desc="commands", unit="command", file=sys.stderr):
            cold_cache = tmp / f"cold-{name.replace(':', '-')}"
            cold, out = run(command(name, bt, tmp), cold_cache)
            warm = min(run(command(name, bt, tmp), cold_cache)[0] for _ in range(3))
            planned = next((ln for ln in out.splitlines() if ": solved," in ln), "")
            t_plan = planned.split(" waypoints, ")[1].split()[0] if planned else "-"
            rows.append((name, cold, warm, t_plan, "compiling" in out))
        print(f"{'command':22s} {'cold s':>8s} {'warm s':>8s} {'plan s':>8s}  said compiling")
        for name, cold, warm, t_plan, said in rows:
            print(f"{name:22s} {cold:8.1f} {warm:8.2f} {t_plan:>8s}  {'yes' if said else 'no'}")
        for name, cold, warm, _, _ in rows:
            if name == "plan:thetastar":
                print(f"targets: cold plan thetastar {cold:.1f} s (target 12), warm "
                      f"{warm:.2f} s (target 1.0)")


if __name__ == "__main__":
    main()
