"""``octopilot convert`` wall time and peak memory on the real worlds (issue 4's targets).

Targets on the project's 2-core machine, end to end (process start, world reading, mesh
loading, voxelising and the ``.bt`` write): ``warehouse.world`` at 0.05 m in <= 15 s,
``maze.world`` at 0.05 m in <= 5 s, peak memory <= 2 GB; a generated 513 x 513 heightmap over
500 m x 500 m x 30 m (fixed seed) at 0.5 m in <= 10 s.

Each run is the real command in its own process, timed from outside; peak memory is the
child's maximum resident set size. The first run of a fresh checkout also compiles the numba
kernels (``cache=True`` keeps them), so the first repetition is reported apart: ``--cold``
empties the numba cache first to measure that. The machine is shared: figures are noisy, the
load average is printed.

Run: ``python benchmarks/bench_convert.py [--repeat N] [--cold] [--worlds DIR]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGETS = {"warehouse": 15.0, "maze": 5.0}
TARGET_MEM_GB = 2.0
RES = 0.05
TERRAIN_TARGET, TERRAIN_RES = 10.0, 0.5


def terrain_world(folder: Path) -> Path:
    """A 500 m square heightmap world from a 513 x 513 PNG of smooth random hills (seed 0)."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:513, 0:513] / 512.0
    f = sum(rng.uniform(-1, 1) * np.sin(rng.uniform(2, 12) * x + rng.uniform(0, 6))
            * np.cos(rng.uniform(2, 12) * y + rng.uniform(0, 6)) for _ in range(6))
    Image.fromarray(np.round((f - f.min()) / np.ptp(f) * 255).astype(np.uint8)).save(
        folder / "terrain.png")
    world = folder / "terrain.world"
    world.write_text('<sdf version="1.6"><world name="terrain"><model name="terrain">'
                     '<static>true</static><link name="l"><collision name="c"><geometry>'
                     '<heightmap><uri>terrain.png</uri><size>500 500 30</size></heightmap>'
                     '</geometry></collision></link></model></world></sdf>')
    return world


def run(world: Path, models: Path, out: Path, env: dict[str, str], res: float = RES
        ) -> tuple[float, float, str]:
    """(wall seconds, peak RSS in GB, summary line) of one conversion in a fresh process."""
    cmd = [sys.executable, "-c",
           "import resource, sys; from octopilot.cli import main; rc = main(sys.argv[1:]); "
           "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); "
           "sys.exit(rc)",
           "convert", str(world), "-o", str(out), "--model-path", str(models),
           "--resolution", str(res), "-q"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"convert failed (exit {proc.returncode}):\n{proc.stderr}")
    peak_kb = int(proc.stderr.strip().splitlines()[-1])
    return wall, peak_kb / 2**20, proc.stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cold", action="store_true", help="start with an empty numba cache")
    ap.add_argument("--worlds", type=Path, default=Path(os.environ.get(
        "OCTOPILOT_WORLDS", REPO.parent / "shared" / "worlds")))
    args = ap.parse_args()
    models = args.worlds / "models"
    env = dict(os.environ)
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    if args.cold:
        env["NUMBA_CACHE_DIR"] = str(tmp / "numba")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"resolution {RES} m; {args.repeat} runs each")
    ok = True
    for name, target in TARGETS.items():
        world = args.worlds / name / f"{name}.world"
        out = tmp / f"{name}.bt"
        runs = [run(world, models, out, env) for _ in range(args.repeat)]
        walls = [r[0] for r in runs]
        peak = max(r[1] for r in runs)
        best = min(walls[1:]) if len(walls) > 1 else walls[0]
        print(f"{name:<10} first {walls[0]:6.2f} s, then best {best:6.2f} s "
              f"(all: {', '.join(f'{w:.2f}' for w in walls)}); peak RSS {peak:.2f} GB; "
              f".bt {out.stat().st_size / 2**20:.1f} MiB; target {target:g} s, "
              f"{TARGET_MEM_GB:g} GB")
        print(f"           {runs[-1][2]}")
        ok &= best <= target and peak <= TARGET_MEM_GB
    world, out = terrain_world(tmp), tmp / "terrain.bt"
    runs = [run(world, models, out, env, TERRAIN_RES) for _ in range(args.repeat)]
    walls = [r[0] for r in runs]
    best = min(walls[1:]) if len(walls) > 1 else walls[0]
    print(f"{'terrain':<10} first {walls[0]:6.2f} s, then best {best:6.2f} s at {TERRAIN_RES} m; "
          f"peak RSS {max(r[1] for r in runs):.2f} GB; target {TERRAIN_TARGET:g} s")
    ok &= best <= TERRAIN_TARGET
    print("targets met" if ok else "TARGETS MISSED")


if __name__ == "__main__":
    main()
