"""``octopilot demo [-o DIR]``: the study in one command.

Converts the embedded test zone (``data/test_zone.world``; cached after the first time), runs
the shipped ``test-zone`` suite with every registered planner that is not an OMPL one (the
study's ``astar``, ``rrtstar``, ``rrtstar-opt`` plus ``thetastar`` and any other), writes the
report and prints where it is with a short table of medians.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["register", "run", "demo_planners", "summary_table"]

#: the order the table lists the planners in (others follow, sorted)
_ORDER = ("astar", "thetastar", "rrtstar", "rrtstar-opt")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the study's benchmark on the embedded test zone and write its report",
        description=(
            "Convert the embedded test zone world (cached), run the test-zone suite (six "
            "scenarios) with every non-OMPL planner, write the report to DIR and print a short "
            "table. Earlier results in DIR are replaced."
        ),
    )
    p.add_argument("-o", "--output", default="octopilot-demo", metavar="DIR",
                   help="output folder (default: ./octopilot-demo)")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help="parallel worker processes (default: one per core, at most 2)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="base seed (default: 0)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def demo_planners() -> list[str]:
    """Every registered planner except OMPL's, the study's first."""
    from ..planners import available_planners

    names = [n for n in available_planners() if not n.startswith("ompl:")]
    return [n for n in _ORDER if n in names] + sorted(n for n in names if n not in _ORDER)


def _median(values: list[float]) -> float | None:
    import numpy as np

    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def summary_table(records: list[dict[str, Any]], planners: list[str]) -> str:
    """Per planner over all scenarios: solved runs and medians of the solved runs."""
    head = ("planner", "solved", "time s", "rel. length", "map queries", "min. clearance m")
    rows = [head]
    for name in planners:
        recs = [r for r in records if r["planner"] == name]
        ok = [r for r in recs if r["status"] == "solved"]

        def fmt(key: str, spec: str, ok: list[dict[str, Any]] = ok) -> str:
            m = _median([r[key] for r in ok])
            return "-" if m is None else format(m, spec)

        rows.append((name, f"{len(ok)}/{len(recs)}", fmt("time_s", ".3f"),
                     fmt("rel_length", ".3f"), fmt("map_queries", ".0f"),
                     fmt("min_clearance", ".3f")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in
                       enumerate(zip(r, widths, strict=True))) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..bench.runner import read_results, run_bench
    from ..bench.suite import load_suite
    from ..errors import InputError
    from .bench import write_report_or_say

    jobs = args.jobs if args.jobs is not None else max(1, min(2, os.cpu_count() or 1))
    if jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {jobs}")
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    suite = load_suite("test-zone")
    planners = demo_planners()
    print(f"octopilot demo: suite {suite.name} ({len(suite.scenarios)} scenarios), planners "
          f"{', '.join(planners)}, {jobs} process(es)", file=sys.stderr, flush=True)
    res = run_bench(suite, args.output, planners=planners, seed=args.seed, jobs=jobs,
                    overwrite=True, progress=not args.quiet)
    records = read_results(res.results)
    report = write_report_or_say(res.out_dir)
    print(summary_table(records, planners))
    print()
    print(f"{res.completed} runs in {res.elapsed_s:.0f} s; records: {res.results}")
    if report is not None:
        html = Path(report).with_suffix(".html")
        extra = f" (and {html})" if html.exists() else ""
        print(f"report: {report}{extra}")
    return 0
