"""``octopilot bench SUITE -o DIR``: run a benchmark suite and write its report.

SUITE is a suite file (TOML, see :mod:`octopilot.bench.suite`) or the name of a shipped suite
(``test-zone``). Records go to ``DIR/results.jsonl`` as each run finishes; the report
(``DIR/report.md`` and figures) is written at the end.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["register", "run", "write_report_or_say"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "bench",
        help="run a benchmark suite (every planner on every scenario) and write its report",
        description=(
            "Run every planner of SUITE on every scenario, RUNS times each, appending one JSON "
            "record per run to DIR/results.jsonl as it finishes, then write the report. SUITE "
            "is a suite .toml file or a shipped suite name (test-zone). A crash or Ctrl-C loses "
            "at most the runs in flight; --resume goes on where a run stopped."
        ),
    )
    p.add_argument("suite", metavar="SUITE", help="suite file (.toml) or shipped suite name")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--runs", type=_run_count, default=None, metavar="N",
                   help="runs per planner and scenario, for every planner (default: the suite's)")
    p.add_argument("--planners", default=None, metavar="A,B",
                   help="comma-separated planners to run (default: the suite's)")
    p.add_argument("--seed", type=_nonneg_int, default=0, metavar="S",
                   help="base seed the runs' seeds are derived from (default: 0)")
    p.add_argument("--jobs", type=_positive_int, default=1, metavar="J",
                   help="parallel worker processes (default: 1; timings are fairest with 1)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the runs as Ray tasks: on a local Ray instance (--jobs workers, "
                        "default one per CPU), or on the cluster at ADDRESS (HOST:PORT of its "
                        "head, or ray://HOST:PORT); needs octopilot[cluster]")
    p.add_argument("--resume", action="store_true",
                   help="skip runs already recorded in DIR/results.jsonl")
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def _run_count(text: str) -> int:
    from ..bench.suite import MAX_RUNS

    v = _positive_int(text)
    if v > MAX_RUNS:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_RUNS:,}, got {text!r}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return v


def write_report_or_say(out_dir: Path) -> Path | None:
    """Write the report of ``out_dir``; when the report module or its plotting libraries are
    missing, say so on stderr and return ``None`` (the records are complete either way)."""
    try:
        from ..bench.report import write_report
    except ImportError as exc:
        print(f"octopilot: report unavailable ({exc}); the records are in "
              f"{out_dir / 'results.jsonl'}", file=sys.stderr)
        return None
    try:
        return Path(write_report(out_dir))
    except ImportError as exc:  # plotting extra not installed
        print(f"octopilot: report unavailable ({exc}; install octopilot[plot])", file=sys.stderr)
        return None


def run(args: argparse.Namespace) -> int:
    from ..bench.runner import run_bench
    from ..bench.suite import load_suite

    suite = load_suite(args.suite)
    planners = None
    if args.planners:
        planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    res = run_bench(suite, args.output, runs=args.runs, planners=planners, seed=args.seed,
                    jobs=args.jobs, resume=args.resume, progress=not args.quiet,
                    ray=args.ray is not None, ray_address=args.ray or None)
    from ..bench.report import engine_text

    print(f"{res.completed} runs done ({res.skipped} already recorded) in {res.elapsed_s:.1f} s "
          f"by {engine_text(res.engine)}; records: {res.results}")
    if not args.no_report:
        report = write_report_or_say(res.out_dir)
        if report is not None:
            print(f"report: {report}")
    return 0
