"""The demo's 132 runs on Ray against ``--jobs 2`` (issue 12's target: within 1.3x).

The shipped ``test-zone`` suite with the demo's planners (astar, thetastar, rrtstar x 10,
rrtstar-opt x 10 on scenarios A-F: 132 runs), in this process's ``run_bench`` as
``octopilot bench`` runs it: once with 2 local worker processes, once as Ray tasks on a local
Ray instance of 2 workers (Ray's start-up included in its wall time), and with ``--serial``
also in one process. Records are compared field by field, timings (``time_s``,
``timestamp``) aside. The map is converted (or taken from the cache) before anything is timed.

Run: ``python benchmarks/bench_ray.py [--serial]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from octopilot.bench.runner import read_results, resolve_map, run_bench
from octopilot.bench.suite import load_suite

PLANNERS = ["astar", "thetastar", "rrtstar", "rrtstar-opt"]
TIMING = {"time_s", "timestamp"}
TARGET = 1.3


def records(path: Path) -> dict:
    return {(r["scenario"], r["planner"], r["run"]): {k: v for k, v in r.items()
                                                     if k not in TIMING}
            for r in read_results(path)}


def timed(suite, out: Path, **kw) -> tuple[float, object]:
    t0 = time.perf_counter()
    res = run_bench(suite, out, planners=PLANNERS, seed=0, **kw)
    return time.perf_counter() - t0, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serial", action="store_true", help="also run in one process")
    args = ap.parse_args()
    suite = load_suite("test-zone")
    resolve_map(suite, progress=True)  # the conversion is not what is measured
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t_jobs, r_jobs = timed(suite, tmp / "jobs2", jobs=2)
        t_ray, r_ray = timed(suite, tmp / "ray", jobs=2, ray=True)
        # Ray's own start-up apart: the same runs on an instance started beforehand
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
        t_init = time.perf_counter() - t0
        try:
            t_up, r_up = timed(suite, tmp / "ray-up", jobs=2, ray=True)
        finally:
            ray.shutdown()
        rows = [("--jobs 2", t_jobs, r_jobs), ("--ray (local, 2 workers)", t_ray, r_ray),
                ("--ray, Ray already up", t_up, r_up)]
        if args.serial:
            t_one, r_one = timed(suite, tmp / "serial", jobs=1)
            rows.append(("serial", t_one, r_one))
        print(f"{'engine':28s} {'runs':>5s} {'wall s':>8s}")
        for name, t, r in rows:
            print(f"{name:28s} {r.completed:5d} {t:8.1f}")
        base = records(r_jobs.results)
        same = records(r_ray.results) == base
        print(f"ray / jobs 2: {t_ray / t_jobs:.2f}x (target <= {TARGET}); with Ray already up: "
              f"{t_up / t_jobs:.2f}x (starting Ray took {t_init:.1f} s); records identical to "
              f"--jobs 2 but for timings: {'yes' if same else 'NO'}")
        if args.serial:
            print("records identical to serial but for timings: "
                  f"{'yes' if records(rows[3][2].results) == records(r_ray.results) else 'NO'}")
        if not same:
            sys.exit(1)


if __name__ == "__main__":
    main()
