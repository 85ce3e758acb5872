"""Map and collision-checker speed on the study's extent (issue 2's targets).

Targets: load .bt <= 1 s, clearance field <= 1 s, batched point checks >= 5 M/s, batched
1 m segment checks >= 1 M/s, peak memory for map + field <= 200 MB.

Run: python benchmarks/bench_map.py [--resolution 0.068]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from octopilot import CollisionChecker, OccupancyMap
from octopilot.testzone import test_zone_map


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=float, default=0.068)
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--segments", type=int, default=1_000_000)
    args = ap.parse_args()
    bounds = (-20, 20, -10, 10, 0, 5)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "study_extent.bt"
        src = test_zone_map(args.resolution, bounds=bounds)
        t = time.perf_counter()
        src.save(path)
        t_save = time.perf_counter() - t
        del src
        base = rss_mb()
        t = time.perf_counter()
        m = OccupancyMap.from_octomap(path, bounds=bounds)
        t_load = time.perf_counter() - t
    t = time.perf_counter()
    _ = m.clearance_field
    t_field = time.perf_counter() - t
    mem_map = rss_mb() - base
    chk = CollisionChecker(m, 0.4)
    rng = np.random.default_rng(0)
    lo, hi = m.bounds
    pts = lo + rng.random((args.points, 3)) * (hi - lo)
    # warm up the parallel kernels (small batches take the serial ones), then best of 3
    chk.points_free(pts[:20_000])
    t_pts = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        free = chk.points_free(pts)
        t_pts = min(t_pts, time.perf_counter() - t)
    a = lo + 0.5 + rng.random((args.segments, 3)) * (hi - lo - 1.0)
    d = rng.normal(size=(args.segments, 3))
    b = a + d / np.linalg.norm(d, axis=1, keepdims=True)  # 1 m segments
    chk.segments_free(a[:20_000], b[:20_000])
    t_seg = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        sfree = chk.segments_free(a, b)
        t_seg = min(t_seg, time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"map: {m.shape} = {np.prod(m.shape) / 1e6:.1f} M cells at {m.resolution} m")
    print(f"save .bt                {t_save:6.2f} s")
    print(f"load .bt                {t_load:6.2f} s   (target <= 1 s)")
    print(f"clearance field         {t_field:6.2f} s   (target <= 1 s)")
    print(f"points free             {args.points / t_pts / 1e6:6.2f} M/s ({free.mean():.0%} free) "
          "(target >= 5 M/s)")
    print(f"1 m segments free       {args.segments / t_seg / 1e6:6.2f} M/s "
          f"({sfree.mean():.0%} free)"
          " (target >= 1 M/s)")
    print(f"map + field memory      {mem_map:6.1f} MB  (target <= 200 MB; RSS growth over load)")
    print(f"process peak RSS        {peak:6.1f} MB  (includes benchmark inputs)")


if __name__ == "__main__":
    main()
