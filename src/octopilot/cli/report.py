"""``octopilot report DIR``: the figures, tables and views of a benchmark folder.

DIR is a folder ``octopilot bench`` wrote (``results.jsonl``, ``suite.json``). The report
(``report.md``, ``report.html``, ``figures/``, ``summary.json``) is written into it; see
:mod:`octopilot.bench.report`.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "report",
        help="write the figures and tables of a benchmark folder",
        description=(
            "Read DIR/results.jsonl (and DIR/suite.json) and write DIR/report.md, "
            "DIR/report.html, DIR/summary.json and the figures in DIR/figures: box plots of "
            "time, turn angle, relative length, waypoint distance and map queries, success "
            "rates, and a top view and an interactive 3D view of every scenario with each "
            "planner's median path."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="benchmark folder (written by octopilot bench)")
    p.add_argument("--no-views", action="store_true",
                   help="skip the per-scenario top and 3D views (no map is read)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Write the report and print where it is, with one line of figures."""
    from ..bench.report import load_run, summarize, write_report

    out = write_report(args.dir, views=not args.no_views)
    data = load_run(args.dir)
    overall = [s for s in summarize(data) if s.scenario == "all"]
    rates = ", ".join(f"{s.planner} {s.solved}/{s.runs}" for s in overall)
    print(f"report: {out} ({len(data.records)} runs; solved: {rates})")
    return 0
