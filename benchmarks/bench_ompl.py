"""OMPL's Informed RRT* and BIT* next to octopilot's planners on the test zone, scenarios A-F.

Every planner plans on the same map (``octopilot.testzone.test_zone_map``, 0.068 m cells,
unknown space free) with the same exact collision checker (radius 0.4 m), so the figures
compare search strategies, not collision models. OMPL's planners get ``--time-limit`` seconds
(2 s by default) per run; they are anytime planners, so they use all of it unless BIT* proves its
path optimal earlier. octopilot's planners run with their default options. Randomised planners
run ``--runs`` times with seeds ``0 .. runs-1``; deterministic ones run once (their time varies
only with machine load).

Printed per scenario: success count, median length and relative length (length / straight
line - 1) of the solved runs, median wall time and map queries of all runs; then, per OMPL planner,
``thetastar time / OMPL time`` and ``OMPL length / octopilot length`` for each octopilot planner.
Times are wall-clock on a shared machine: noisy, compare orders of magnitude.

Run: ``python benchmarks/bench_ompl.py [--runs 5] [--scenarios ABCDEF] [--time-limit 2]
[--range M]`` (``--range`` sets Informed RRT*'s steering range; BIT* has none).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import dataclass, field

import numpy as np

from octopilot.collision import CollisionChecker
from octopilot.errors import UnsafePathError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import available_planners, make_planner
from octopilot.testzone import SCENARIOS, test_zone_map

OMPL_PLANNERS = ("ompl:InformedRRTstar", "ompl:BITstar")
OCTOPILOT_PLANNERS = ("thetastar", "astar", "rrtstar", "rrtstar-opt")


@dataclass
class Runs:
    """Outcome of every run of one planner on one scenario."""

    planner: str
    lengths: list[float] = field(default_factory=list)  # solved runs only
    times: list[float] = field(default_factory=list)  # every run
    queries: list[int] = field(default_factory=list)  # every run
    runs: int = 0
    unsafe: int = 0  # planner returned a path the re-verification rejected (a bug)

    @property
    def solved(self) -> int:
        return len(self.lengths)

    def median_length(self) -> float:
        return statistics.median(self.lengths) if self.lengths else float("nan")

    def median_time(self) -> float:
        return statistics.median(self.times) if self.times else float("nan")

    def median_queries(self) -> float:
        return statistics.median(self.queries) if self.queries else float("nan")


def _warm_up(names: list[str], time_limit: float) -> None:
    """Solve one small query with every planner so numba compilation is not timed."""
    wall = [(4.5, 5.5, 0, 4, 0, 3), (4.5, 5.5, 6, 10, 0, 3)]
    m = OccupancyMap.from_boxes(wall, resolution=0.1, bounds=(0, 10, 0, 10, 0, 3))
    chk = CollisionChecker(m, 0.3)
    for name in names:
        opts = {"time_limit": min(time_limit, 0.2)} if name.startswith("ompl:") else {}
        make_planner(name, chk, **opts).solve((1, 1, 1.5), (9, 1, 1.5), seed=0)


def run_scenario(sid: str, names: list[str], *, runs: int, time_limit: float, radius: float,
                 resolution: float, ompl_range: float | None = None) -> dict[str, Runs]:
    sc = SCENARIOS[sid]
    checker = CollisionChecker(test_zone_map(resolution, bounds=sc.bounds), radius)
    out: dict[str, Runs] = {}
    for name in names:
        opts: dict[str, float] = {}
        if name.startswith("ompl:"):
            opts["time_limit"] = time_limit
            if ompl_range is not None and name != "ompl:BITstar":  # BIT* has no steering range
                opts["range"] = ompl_range
        planner = make_planner(name, checker, **opts)
        rec = Runs(name)
        for seed in range(runs if planner.randomized else 1):
            try:
                res = planner.solve(sc.start, sc.goal, seed=seed)
            except UnsafePathError as exc:
                rec.unsafe += 1
                rec.runs += 1
                print(f"  !! {name} seed {seed}: {exc}", file=sys.stderr)
                continue
            rec.runs += 1
            rec.times.append(res.time_s)
            rec.queries.append(res.map_queries)
            if res:
                rec.lengths.append(res.length)
        out[name] = rec
    return out


def _fmt(v: float, spec: str) -> str:
    return "-" if not np.isfinite(v) else format(v, spec)


def print_scenario(sid: str, results: dict[str, Runs]) -> None:
    sc = SCENARIOS[sid]
    straight = float(np.linalg.norm(np.subtract(sc.goal, sc.start)))
    print(f"\nScenario {sid}: {sc.start} -> {sc.goal}, straight line {straight:.2f} m "
          f"({sc.description})")
    print(f"  {'planner':<22}{'solved':>8}{'length m':>10}{'rel.len':>9}{'time s':>9}"
          f"{'queries':>10}")
    for name, r in results.items():
        rel = r.median_length() / straight - 1 if straight > 0 else float("nan")
        note = f"  ({r.unsafe} unsafe)" if r.unsafe else ""
        print(f"  {name:<22}{f'{r.solved}/{r.runs}':>8}{_fmt(r.median_length(), '.2f'):>10}"
              f"{_fmt(rel, '.3f'):>9}{_fmt(r.median_time(), '.3f'):>9}"
              f"{_fmt(r.median_queries(), '.0f'):>10}{note}")
    theta = results.get("thetastar")
    mine = [n for n in results if not n.startswith("ompl:")]
    for name in results:
        if not name.startswith("ompl:"):
            continue
        r = results[name]
        parts = []
        if theta is not None:
            parts.append(f"thetastar time / {name} time = "
                         f"{_fmt(theta.median_time() / r.median_time(), '.3f')}")
        for m in mine:
            parts.append(f"L/L({m}) = "
                         f"{_fmt(r.median_length() / results[m].median_length(), '.3f')}")
        if parts:
            print(f"  {name}: " + ", ".join(parts))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="runs per randomised planner (>= 1)")
    ap.add_argument("--scenarios", default="ABCDEF", help="scenario ids, e.g. ADE")
    ap.add_argument("--time-limit", type=float, default=2.0, help="OMPL solve time per run, s")
    ap.add_argument("--range", type=float, default=None, dest="ompl_range",
                    help="steering range of OMPL's Informed RRT*, m (default: OMPL's, 20%% of "
                         "the bounds' diagonal)")
    ap.add_argument("--radius", type=float, default=0.4)
    ap.add_argument("--resolution", type=float, default=0.068)
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    if args.time_limit <= 0:
        ap.error("--time-limit must be > 0")
    if args.ompl_range is not None and not args.ompl_range > 0:
        ap.error("--range must be > 0")
    unknown = [s for s in args.scenarios if s not in SCENARIOS]
    if unknown:
        ap.error(f"unknown scenario(s) {''.join(unknown)}; known: {''.join(SCENARIOS)}")

    have = set(available_planners())
    missing_ompl = [n for n in OMPL_PLANNERS if n not in have]
    if missing_ompl:
        print(f"OMPL planners not available ({', '.join(missing_ompl)}): pip install ompl",
              file=sys.stderr)
        return 1
    names = [n for n in OCTOPILOT_PLANNERS if n in have] + list(OMPL_PLANNERS)
    absent = [n for n in OCTOPILOT_PLANNERS if n not in have]
    print(f"planners: {', '.join(names)}" + (f" (not registered: {', '.join(absent)})"
                                               if absent else ""))
    print(f"radius {args.radius} m, resolution {args.resolution} m, OMPL time limit "
          f"{args.time_limit} s, {args.runs} runs per randomised planner "
          f"(seeds 0..{args.runs - 1}), Informed RRT* range "
          f"{'OMPL default' if args.ompl_range is None else f'{args.ompl_range} m'}")
    _warm_up(names, args.time_limit)
    for sid in args.scenarios:
        results = run_scenario(sid, names, runs=args.runs, time_limit=args.time_limit,
                               radius=args.radius, resolution=args.resolution,
                               ompl_range=args.ompl_range)
        print_scenario(sid, results)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
