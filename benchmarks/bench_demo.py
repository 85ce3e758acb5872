"""``octopilot demo`` wall time, first run and cached (issue 5's targets).

Targets on the project's 2-core machine: <= 180 s from a fresh install (world conversion and
every numba compilation included) and <= 90 s when cached.

"Fresh install" is imitated with an empty converted-map cache (``OCTOPILOT_CACHE``) and an
empty numba cache (``NUMBA_CACHE_DIR``), so every ``cache=True`` kernel is compiled again; the
"cached" run reuses both. Each run is the real command in its own process, timed from outside.
Also printed: how much of the bench was planning (sum of the records' ``time_s``) and the
demo's own table. The machine is shared: figures are noisy, the load average is printed.

Run: ``python benchmarks/bench_demo.py [--cached-only] [--jobs J]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_COLD_S = 180.0
TARGET_CACHED_S = 90.0


def run_demo(out: Path, env: dict[str, str], jobs: int | None) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "octopilot", "demo", "-o", str(out), "-q"]
    if jobs is not None:
        cmd += ["--jobs", str(jobs)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"demo failed (exit {proc.returncode}):\n{proc.stderr}")
    return wall, proc.stdout


def planning_seconds(out: Path) -> tuple[int, float]:
    recs = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    return len(recs), sum(r["time_s"] or 0.0 for r in recs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cached-only", action="store_true",
                    help="skip the fresh run (reuse the caches already there)")
    ap.add_argument("--jobs", type=int, default=None, help="passed to octopilot demo")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        env = dict(os.environ)
        if not args.cached_only:
            env["OCTOPILOT_CACHE"] = str(tmp / "octopilot-cache")
            env["NUMBA_CACHE_DIR"] = str(tmp / "numba-cache")
        runs = [] if args.cached_only else [("first run (empty caches)", TARGET_COLD_S)]
        runs.append(("cached", TARGET_CACHED_S))
        for label, target in runs:
            out = tmp / label.split()[0]
            load = os.getloadavg()[0]
            wall, table = run_demo(out, env, args.jobs)
            n, plan_s = planning_seconds(out)
            verdict = "ok" if wall <= target else "OVER"
            print(f"{label}: {wall:.1f} s (target <= {target:.0f} s: {verdict}); {n} runs, "
                  f"{plan_s:.1f} s of planning; load average before {load:.1f}")
        print()
        print(table)


if __name__ == "__main__":
    main()
