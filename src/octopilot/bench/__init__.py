"""Benchmark suites, the JSONL bench runner, path metrics and the report.

A suite (``suite.py``) names a map or world, scenarios (start, goal, bounds) and the planners
to run; the runner (``runner.py``) runs every planner on every scenario and appends one flat
JSON record per run to ``results.jsonl``; ``metrics.py`` computes the per-path figures and
``report.py`` turns the records into figures and tables.
"""
