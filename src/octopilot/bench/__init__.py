"""Benchmark suites, the JSONL bench runner, path metrics and the report.

A suite (``suite.py``) names a map or world, scenarios (start, goal, bounds) and the planners
to run; the runner (``runner.py``) runs every planner on every scenario and appends one flat
JSON record per run to ``results.jsonl``; ``metrics.py`` computes the per-path figures,
``cache.py`` keeps converted worlds, and ``report.py`` turns the records into figures and
tables (imported on its own: it needs the plotting extra).
"""

from .cache import converted_map
from .metrics import min_clearance, relative_length, turn_angles_deg, waypoint_distances
from .runner import BenchError, BenchRun, read_results, run_bench
from .suite import PlannerSpec, Scenario, Suite, load_suite, shipped_suites

__all__ = [
    "Suite",
    "Scenario",
    "PlannerSpec",
    "load_suite",
    "shipped_suites",
    "run_bench",
    "read_results",
    "BenchRun",
    "BenchError",
    "converted_map",
    "turn_angles_deg",
    "waypoint_distances",
    "relative_length",
    "min_clearance",
]
