"""``astar`` and ``thetastar`` on the test zone, scenarios A-F, against the slow reference.

Targets (issue 3), radius 0.4 m on ``octopilot.testzone.test_zone_map()`` (0.068 m cells,
unknown space free; scenario F on its z 0..5 bounds): both planners succeed on all six;
``astar`` median <= 20 ms and ``thetastar`` median <= 300 ms per scenario after JIT warm-up;
``thetastar`` within 1% of the shortest collision-free path on every scenario.

The shortest path is estimated by :func:`octopilot.planners.reference.reference_path`: the
better of two full-resolution seeds (the optimal 26-connected cell path by A*/Dijkstra, and
Lazy Theta* with the plain Euclidean heuristic), each exhaustively shortcut (dynamic
programming over every pair of vertices in sight) and polished for hundreds of sweeps down to
1.5 cm subdivision. Seconds per scenario; computed once.

Each planner is built once per map (as a user would: configure once, solve many), warmed up
on the scenario (compiles kernels, computes the per-checker cell levels), then timed over
``--runs`` solves. Times are wall-clock on a shared 2-core machine: noisy.

Run: ``python benchmarks/bench_grid_planners.py [--runs 5] [--scenarios ABCDEF]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

from octopilot.collision import CollisionChecker
from octopilot.planners import make_planner
from octopilot.planners.reference import reference_path
from octopilot.testzone import SCENARIOS, test_zone_map

RADIUS = 0.4
TARGET_MS = {"astar": 20.0, "thetastar": 300.0}
TARGET_GAP_PCT = 1.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="timed solves per planner (>= 5)")
    ap.add_argument("--scenarios", default="ABCDEF")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; radius {RADIUS} m; "
          f"median of {args.runs} runs after warm-up")
    checkers: dict[tuple, CollisionChecker] = {}
    planners: dict[tuple, dict] = {}
    ok = True
    header = (f"{'sc':2} {'planner':9} {'ok':>3} {'median ms':>9} {'length m':>9} {'rel len':>7} "
              f"{'queries':>8} {'iters':>7} {'ref m':>8} {'gap %':>6}")
    print(header)
    for sid in args.scenarios:
        sc = SCENARIOS[sid]
        if sc.bounds not in checkers:
            t = time.perf_counter()
            checkers[sc.bounds] = CollisionChecker(test_zone_map(bounds=sc.bounds), RADIUS)
            planners[sc.bounds] = {n: make_planner(n, checkers[sc.bounds]) for n in TARGET_MS}
            print(f"-- map for bounds {sc.bounds}: {time.perf_counter() - t:.1f} s")
        chk = checkers[sc.bounds]
        ref = reference_path(chk, sc.start, sc.goal)
        straight = float(np.linalg.norm(np.subtract(sc.goal, sc.start)))
        for name, planner in planners[sc.bounds].items():
            t = time.perf_counter()
            planner.solve(sc.start, sc.goal)  # warm-up: compiles, cell levels per checker
            warm = time.perf_counter() - t
            results = [planner.solve(sc.start, sc.goal) for _ in range(args.runs)]
            solved = [r for r in results if r]
            med_ms = 1e3 * statistics.median(r.time_s for r in results)
            res = solved[0] if solved else results[0]
            gap = 100 * (res.length / ref.length - 1) if solved else float("nan")
            print(f"{sid:2} {name:9} {len(solved):>3} {med_ms:9.1f} {res.length:9.3f} "
                  f"{res.length / straight - 1:7.3f} {res.map_queries:8d} {res.iterations:7d} "
                  f"{ref.length:8.3f} {gap:6.2f}   (warm-up {warm:.2f} s)")
            ok &= len(solved) == len(results) and med_ms <= TARGET_MS[name]
            if name == "thetastar":
                ok &= gap <= TARGET_GAP_PCT
        print(f"{sid:2} {'reference':9}     {1e3 * ref.time_s:9.0f} {ref.length:9.3f} "
              f"{ref.length / straight - 1:7.3f} {ref.checks:8d} {ref.expansions:7d}")
    print("all targets met" if ok else "some target missed (see above)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
