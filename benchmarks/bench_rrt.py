"""Benchmark ``rrtstar`` and ``rrtstar-opt`` on the test zone's scenarios A-F.

For every scenario and seed ``0 .. N-1`` both planners solve the study's query on the test
zone (0.068 m, vehicle radius 0.4 m); the script prints the success rate, median planning time,
median relative length (length / straight line - 1) and median map queries next to the study's
medians (``../shared/TEST_ZONE.md`` beside the repository). Times are measured after one
warm-up solve per planner, so numba's compilation (or loading from its cache) is not
counted. Besides the wall time the planner reports, the CPU time of the process is shown:
on a shared machine it is the steadier figure (the planners are single-threaded).

Usage::

    python benchmarks/bench_rrt.py              # 50 seeds per scenario
    python benchmarks/bench_rrt.py --seeds 10 --scenarios D,E
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from octopilot.collision import CollisionChecker
from octopilot.planners import make_planner
from octopilot.testzone import SCENARIOS, test_zone_map

#: the study's medians: scenario -> planner -> (time s, relative length, octomap checks or None)
STUDY = {
    "A": {"rrtstar-opt": (2.54, 0.000, 15226), "rrtstar": (2.64, 0.011, None)},
    "B": {"rrtstar-opt": (2.41, 0.882, 15048), "rrtstar": (2.45, 1.305, None)},
    "C": {"rrtstar-opt": (2.64, 0.007, 13561), "rrtstar": (2.64, 0.021, None)},
    "D": {"rrtstar-opt": (2.67, 0.231, 23779), "rrtstar": (2.49, 1.197, None)},
    "E": {"rrtstar-opt": (3.31, 0.802, 22459), "rrtstar": (5.75, 0.805, None)},
    "F": {"rrtstar-opt": (3.23, 0.196, 34125), "rrtstar": (3.03, 0.249, None)},
}
PLANNERS = ("rrtstar", "rrtstar-opt")


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def run(seeds: int, scenarios: list[str], resolution: float, radius: float,
        options: dict[str, float] | None = None,
        opt_options: dict[str, float] | None = None) -> int:
    checkers: dict[tuple, CollisionChecker] = {}
    rows = []
    worst = {p: 1.0 for p in PLANNERS}
    warmed = False
    for sid in scenarios:
        sc = SCENARIOS[sid]
        if sc.bounds not in checkers:
            checkers[sc.bounds] = CollisionChecker(
                test_zone_map(resolution, bounds=sc.bounds), radius)
        chk = checkers[sc.bounds]
        straight = float(np.linalg.norm(np.subtract(sc.goal, sc.start)))
        for name in PLANNERS:
            extra = (opt_options or {}) if name == "rrtstar-opt" else {}
            planner = make_planner(name, chk, **(options or {}), **extra)
            if not warmed:
                planner.solve(sc.start, sc.goal, seed=10_000)  # JIT (or cache load)
            ok, times, cpu, rel, queries, iters = 0, [], [], [], [], []
            t_all = time.perf_counter()
            for seed in range(seeds):
                c0 = time.process_time()
                res = planner.solve(sc.start, sc.goal, seed=seed)
                cpu.append(time.process_time() - c0)
                times.append(res.time_s)
                queries.append(res.map_queries)
                iters.append(res.iterations)
                if res:
                    ok += 1
                    rel.append(res.length / straight - 1.0)
            rate = ok / seeds
            worst[name] = min(worst[name], rate)
            rows.append((sid, name, rate, _median(times), _median(cpu), max(times), _median(rel),
                         _median(queries), _median(iters), STUDY[sid][name],
                         time.perf_counter() - t_all))
        warmed = True

    head = (f"{'scn':3} {'planner':11} {'success':>7} {'med ms':>7} {'cpu ms':>7} {'max ms':>7} "
            f"{'med rel':>7} {'med queries':>11} {'med iter':>8} | {'study s':>7} "
            f"{'study rel':>9} {'study checks':>12}")
    print(f"RRT* on the test zone ({resolution:g} m, radius {radius:g} m), {seeds} seeds "
          f"per scenario, times after warm-up, options {options or 'default'}"
          f"{f', rrtstar-opt {opt_options}' if opt_options else ''}")
    print(head)
    print("-" * len(head))
    for sid, name, rate, tmed, cmed, tmax, rmed, qmed, imed, study, _wall in rows:
        st, sr, sq = study
        print(f"{sid:3} {name:11} {100 * rate:6.0f}% {1e3 * tmed:7.1f} {1e3 * cmed:7.1f} "
              f"{1e3 * tmax:7.0f} "
              f"{rmed:7.3f} {qmed:11.0f} {imed:8.0f} | {st:7.2f} {sr:9.3f} "
              f"{'' if sq is None else f'{sq:,}':>12}")
    print()
    for name in PLANNERS:
        print(f"{name}: lowest success rate over the scenarios {100 * worst[name]:.0f}%")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=50, help="seeds per scenario (default 50)")
    ap.add_argument("--scenarios", default="A,B,C,D,E,F", help="comma-separated ids")
    ap.add_argument("--resolution", type=float, default=0.068)
    ap.add_argument("--radius", type=float, default=0.4)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="planner option for both planners, e.g. --set i_min=10000")
    ap.add_argument("--opt-set", action="append", default=[], metavar="NAME=VALUE",
                    help="option for rrtstar-opt only, e.g. --opt-set filter_spacing=0.7")
    args = ap.parse_args(argv)

    def parse(items: list[str]) -> dict[str, float]:
        out: dict[str, float] = {}
        for item in items:
            name, _, value = item.partition("=")
            try:
                out[name.strip()] = int(value) if value.strip().lstrip("-").isdigit() \
                    else float(value)
            except ValueError:
                ap.error(f"{item!r}: expected NAME=NUMBER")
        return out

    options, opt_options = parse(args.set), parse(args.opt_set)
    ids = [s.strip().upper() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in ids if s not in SCENARIOS]
    if unknown or args.seeds < 1:
        ap.error(f"unknown scenario(s) {unknown}" if unknown else "--seeds must be >= 1")
    return run(args.seeds, ids, args.resolution, args.radius, options, opt_options)


if __name__ == "__main__":
    sys.exit(main())
