"""Path quality in 3D (issue 11): thetastar against the best path any planner finds.

On the shared warehouse world (PX4's, ``OCTOPILOT_SHARED_WORLDS``, default ``../shared/worlds``)
converted at ``--resolution`` (0.1 m), 20 seeded random pairs anywhere in its free space (ends
between and above the shelves, each 0.6 m clear, at least 3 m apart), a 0.4 m vehicle. Every
planner plans on the same map with the same exact checker: thetastar and astar (default
options; ``thetastar-alt`` is thetastar with ``alternate=4``), rrtstar-opt (seed 0), OMPL's
Informed RRT* given ``--ompl-time`` seconds (10), and the slow reference
(:func:`octopilot.planners.reference.reference_path`: optimal grid seeds, exhaustive
shortcutting, heavy polishing). Printed per pair: each planner's length, and thetastar's excess
over the best of them; the target is at most 1% on every pair.

Results go to ``--out`` (JSONL, one record per pair and planner) as they come; a rerun with
the same ``--out`` skips what is there.

Run: ``python benchmarks/bench_quality.py [--pairs 20] [--seed 3] [--ompl-time 10]
[--resolution 0.1] [--out FILE.jsonl]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from octopilot.collision import CollisionChecker
from octopilot.errors import OctopilotError
from octopilot.planners import make_planner
from octopilot.planners.reference import reference_path
from octopilot.world.convert import world_to_map

RADIUS = 0.4
PLANNERS = ("thetastar", "thetastar-alt", "astar", "rrtstar-opt", "ompl:InformedRRTstar",
            "reference")
#: planners run with options: name -> (registry name, options)
VARIANTS = {"thetastar-alt": ("thetastar", {"alternate": 4})}


def shared_worlds() -> Path:
    return Path(os.environ.get("OCTOPILOT_SHARED_WORLDS",
                               Path(__file__).resolve().parents[2] / "shared" / "worlds"))


def random_pairs(chk: CollisionChecker, n: int, seed: int) -> list[tuple[np.ndarray, ...]]:
    m = chk.map
    rng = np.random.default_rng(seed)
    lo = m.bounds[0] + 0.7
    hi = m.bounds[1] - 0.7
    pairs: list[tuple[np.ndarray, ...]] = []
    while len(pairs) < n:
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        if np.linalg.norm(b - a) < 3.0:
            continue
        if all(chk.point_free(p, count=False) and chk.clearance(p[None])[0] >= 0.6
               for p in (a, b)):
            pairs.append((a, b))
    return pairs


def solve(name: str, chk: CollisionChecker, a, b, ompl_time: float) -> dict:
    t0 = time.perf_counter()
    try:
        if name == "reference":
            ref = reference_path(chk, a, b)
            return {"length": ref.length, "time_s": ref.time_s, "waypoints": len(ref.path)}
        reg, opts = VARIANTS.get(name, (name, {}))
        if name.startswith("ompl:"):
            opts = {"time_limit": ompl_time}
        res = make_planner(reg, chk, **opts).solve(a, b, seed=0)
    except OctopilotError as exc:
        return {"length": None, "time_s": time.perf_counter() - t0, "error": str(exc)}
    return {"length": res.length if res else None, "time_s": res.time_s,
            "waypoints": len(res.path)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--ompl-time", type=float, default=10.0)
    ap.add_argument("--resolution", type=float, default=0.1)
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument("--out", type=Path,
                    default=Path(tempfile.gettempdir()) / "octopilot-quality.jsonl")
    a = ap.parse_args()
    names = a.planners.split(",")
    world = shared_worlds() / "warehouse" / "warehouse.world"
    m = world_to_map(world, resolution=a.resolution, model_paths=[shared_worlds() / "models"],
                     env={}).map
    chk = CollisionChecker(m, RADIUS)
    pairs = random_pairs(chk, a.pairs, a.seed)
    done: dict[tuple[int, str], dict] = {}
    if a.out.exists():
        for line in a.out.read_text().splitlines():
            r = json.loads(line)
            if r.get("resolution") == a.resolution and r.get("seed") == a.seed:
                done[(r["pair"], r["planner"])] = r
    # compile outside the timings
    for name in names:
        if name != "reference" and not any(k[1] == name for k in done):
            solve(name, chk, *pairs[0], min(a.ompl_time, 0.5))
    todo = [(i, n) for i in range(len(pairs)) for n in names if (i, n) not in done]
    with a.out.open("a") as fh:
        for i, name in tqdm(todo, desc="plans", unit="plan", file=sys.stderr):
            r = {"pair": i, "planner": name, "seed": a.seed, "resolution": a.resolution,
                 "start": pairs[i][0].tolist(), "goal": pairs[i][1].tolist(),
                 **solve(name, chk, *pairs[i], a.ompl_time)}
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            done[(i, name)] = r
    print(f"warehouse at {a.resolution:g} m ({m.shape[0]}x{m.shape[1]}x{m.shape[2]}), radius "
          f"{RADIUS:g} m, {len(pairs)} pairs (seed {a.seed}); OMPL given {a.ompl_time:g} s")
    print("pair " + " ".join(f"{n.replace('ompl:', ''):>16}" for n in names) + "   theta/best")
    excess: dict[str, list[float]] = {n: [] for n in names if n.startswith("thetastar")}
    for i in range(len(pairs)):
        lens = [done[(i, n)].get("length") for n in names]
        ok = [v for v in lens if v is not None]
        best = min(ok) if ok else None
        for n in excess:
            th = done[(i, n)].get("length")
            excess[n].append((th / best - 1.0) * 100.0 if th is not None and best
                             else float("nan"))
        who = names[lens.index(best)] if best is not None else "-"
        first = next(iter(excess), None)
        ex = f"   {excess[first][-1]:+6.2f}% (best: {who})" if first else ""
        print(f"{i:>4} " + " ".join(f"{v:16.3f}" if v is not None else f"{'-':>16}"
                                    for v in lens) + ex)
    for n, vals in excess.items():
        valid = [e for e in vals if e == e]
        if valid:
            print(f"{n} excess over the best: median {statistics.median(valid):+.2f}%, max "
                  f"{max(valid):+.2f}%, pairs above 1%: {sum(e > 1.0 for e in valid)} of "
                  f"{len(valid)} (target: none)")
    for n in names:
        ts = [done[(i, n)]["time_s"] for i in range(len(pairs))]
        print(f"time {n:>22}: median {statistics.median(ts):.3f} s, max {max(ts):.3f} s")


if __name__ == "__main__":
    main()
