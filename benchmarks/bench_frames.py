"""Sensor frames and their integration, offline: what a frame costs with nothing else running.

``bench_explore.py`` measures frame integration in flight, the sim sharing the machine's two
cores with the explorer; this script measures the same work alone, part by part, so that a
change to the cast, the map update or the field update can be judged on its own.

1. **Ray casting on one core** (issue 14: at least 5 M rays/s): the depth camera's 101,760
   rays (424 x 240) from the test-zone scenarios' starts and the warehouse pairs' starts, at
   eight headings each, cast to the camera's 8 m range and to explore's cast limit
   (``cast_limit`` of the 5 m map range), ``threads=1``.
2. **Frame integration offline** (issue 14: median under 30 ms, 95th percentile under 60):
   explore's own loop without a vehicle (the vehicle where its setpoint is, a frame every
   1/15 s, as the tests fly it) from the first warehouse and maze pairs of
   ``bench_explore.py`` for ``--seconds`` each; per frame the cast (with noise and the 4 x 4
   decimation filter) and the map update (log-odds and the clearance field), as explore
   records them.

Run: ``python benchmarks/bench_frames.py [--seconds 40]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench_explore import RADIUS, cases, support, truth_maps
from octopilot.flight.explore import Explorer, fly_offline, make_sensor
from octopilot.sensors import cast_rays, rotation


def ray_rate(maps: dict, all_cases: list) -> None:
    cam = make_sensor("depth")
    limit = cam.cast_limit(5.0)
    for tag in ("testzone", "warehouse"):
        m = maps[tag][0]
        starts = [s for w, _, s, _ in all_cases if w == tag]
        poses = [(s, rotation(2 * np.pi * k / 8)) for s in starts for k in range(8)]
        cast_rays(m, poses[0][0], cam._dirs, 1.0, threads=1)  # compiled before timing
        for rng in (cam.max_range, limit):
            t0 = time.perf_counter()
            for p, r in tqdm(poses, desc=f"cast {tag} {rng:g} m", unit="frame", leave=False):
                cast_rays(m, p, cam._dirs, rng * cam._norm_max, threads=1, rot=r,
                          scale=cam._inv_norm)
            dt = time.perf_counter() - t0
            n = len(poses) * len(cam._dirs)
            print(f"cast      {tag:9s} to {rng:4.2f} m: {n / dt / 1e6:5.2f} M rays/s on one "
                  f"core ({1e3 * dt / len(poses):.1f} ms a frame; target 5 M rays/s)")


def integration(maps: dict, all_cases: list, seconds: float) -> None:
    rows = []
    for tag in ("warehouse", "maze"):
        m = maps[tag][0]
        _, case, s, g = next(c for c in all_cases if c[0] == tag)
        ex = Explorer(m, s, g, sensor=make_sensor("depth"), radius=RADIUS, margin=0.31,
                      ground=support(m, s))
        ex.warm_up()
        with tqdm(total=int(seconds), desc=f"offline flight {tag}", unit="s",
                  leave=False) as bar:
            fly_offline(ex, seconds, progress=lambda t: bar.update(int(t) - bar.n))
        f = np.asarray(ex.frame_ms)
        rows.append(f)
        print(f"frames    {tag:9s} {case}: {len(f)} frames ({ex.status}); integration median "
              f"{np.median(f[:, 2]):.1f} ms, 95th percentile {np.percentile(f[:, 2], 95):.1f}"
              f" ms; cast {np.median(f[:, 0]):.1f} ms, map and field {np.median(f[:, 1]):.1f}"
              f" ms")
    f = np.vstack(rows)
    print(f"frames    all: median {np.median(f[:, 2]):.1f} ms (target 30), 95th percentile "
          f"{np.percentile(f[:, 2], 95):.1f} ms (target 60), offline with nothing else "
          f"running")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        maps = truth_maps(["testzone", "maze", "warehouse"], Path(tmp))
        all_cases = cases(maps, 10)
        ray_rate(maps, all_cases)
        integration(maps, all_cases, args.seconds)


if __name__ == "__main__":
    main()
