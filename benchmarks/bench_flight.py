"""Flight tracking on the test zone: thetastar paths flown against ``octopilot sim --map``.

For each scenario (A-F) and speed (1 and 2 m/s): plan with thetastar for a 0.4 m vehicle as
``octopilot fly`` does (:func:`octopilot.flight.plan_for_flight`: radius 0.4 plus the
``--margin``, by default ``TRACKING_ERROR_BOUND``, halved and then dropped where no path
fits) on the test zone's box model, then fly the path with :func:`octopilot.flight.fly_path`
(what ``octopilot fly`` runs, its default setpoint rate) against ``octopilot sim --speedup 5
--map MAP --vehicle-radius 0.4`` in its own process, started on the ground below the
scenario's start. Printed per run: the margin the plan kept, the largest track-to-path
distance, the smallest clearance of the airborne track, the goal error, the flight time and
whether the sim reported a collision; then the largest deviation over the runs against
``TRACKING_ERROR_BOUND``.

The sim's vehicle is as large as the vehicle planned for, so a collision is a real one: the
tracking error exceeded the margin the path kept. ``--margin 0`` plans for the bare radius, as
the study did: the shortest paths graze corners at the radius, and every millimetre of
tracking error towards such a corner is then a crash.

Planning is deterministic (thetastar, seed 0); the flights are not quite (UDP timing, a shared
machine), so figures move by a few millimetres between runs.

Run: ``python benchmarks/bench_flight.py [--scenarios A,B,...] [--speeds 1,2] [--speedup 5]
[--vehicle-radius R]``
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from octopilot.collision import CollisionChecker
from octopilot.errors import FlightError
from octopilot.flight import TRACKING_ERROR_BOUND, build_trajectory, fly_path, plan_for_flight
from octopilot.flight.follow import polyline_distance
from octopilot.flight.log import read_flight_log
from octopilot.testzone import SCENARIOS, test_zone_map

RADIUS = 0.4
SEED = 0


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Sim:
    """``octopilot sim --map`` in its own process on loopback ports."""

    def __init__(self, map_path: Path, start: tuple[float, float, float], speedup: float,
                 vehicle_radius: float) -> None:
        self.client_port = free_port()
        cmd = [sys.executable, "-m", "octopilot", "sim", "--bind", "127.0.0.1:0",
               "--target", f"127.0.0.1:{self.client_port}", "--speedup", f"{speedup:g}",
               "--map", str(map_path), "--start", ",".join(f"{v:g}" for v in start),
               "--vehicle-radius", f"{vehicle_radius:g}"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line.startswith("octopilot sim:"):
            self.proc.kill()
            sys.exit(f"octopilot sim did not start: {line}{self.proc.communicate()[1]}")
        self.url = f"udpin:127.0.0.1:{self.client_port}"

    def stop(self) -> str:
        """Stop it; what it printed on stderr (its collision reports)."""
        if self.proc.poll() is None:
            self.proc.kill()
        _, err = self.proc.communicate(timeout=10)
        return err


def fly_one(scenario: str, speed: float, maps: dict, tmp: Path, args) -> dict:
    sc = SCENARIOS[scenario]
    occupancy, map_path = maps[sc.bounds]
    checker = CollisionChecker(occupancy, RADIUS)
    plan, used = plan_for_flight(occupancy, RADIUS, sc.start, sc.goal, planner="thetastar",
                                 margin=args.margin, seed=SEED)
    row: dict = {"scenario": scenario, "speed": speed, "length": plan.length, "margin": used}
    if not plan:
        row["error"] = f"no path ({plan.status.value})"
        return row
    takeoff = (sc.start[0], sc.start[1], 0.0)
    sim = Sim(map_path, takeoff, args.speedup, args.vehicle_radius)
    log = tmp / f"{scenario}_{speed:g}.csv"
    try:
        r = fly_path(plan.path, checker, connect=sim.url, speed=speed, log_path=log)
        row.update(deviation=r.max_deviation, clearance=r.min_clearance,
                   goal_error=r.goal_error, flight_time=r.flight_time_s)
    except FlightError as exc:  # aborted (a crash disarms it), rejected, timed out
        row["error"] = str(exc)
    finally:
        said = sim.stop()
    hits = [t.split("octopilot sim: ", 1)[-1] for t in said.splitlines() if "Collision at" in t]
    row["collision"] = hits[0].split(" (world")[0] if hits else ""
    if "error" in row and hits:  # how far the track had strayed from the path until the hit
        t_hit_ms = 1000.0 * float(hits[0].split("sim time ")[1].split()[0])
        a = read_flight_log(log)
        sel = (a["armed"] == 1) & (a["time_boot_ms"] <= t_hit_ms)
        if sel.any():
            track = np.stack([a["x"][sel], a["y"][sel], a["z"][sel]], axis=1)
            line = build_trajectory(plan.path, checker, takeoff=takeoff).verified_polyline
            row["deviation_before"] = float(polyline_distance(track, line).max())
    return row


def fmt(row: dict) -> str:
    head = (f"{row['scenario']}  {row['speed']:3g} m/s  path {row['length']:6.2f} m  "
            f"margin {row['margin']:.2f} m")
    coll = row.get("collision") or "none"
    if "deviation" not in row:
        before = row.get("deviation_before")
        dev = "" if before is None else f"  max dev until then {before:.3f} m"
        what = f"collision: {coll}" if row.get("collision") else row.get("error", "?")
        return f"{head}  aborted{dev}; {what}"
    return (f"{head}  max dev {row['deviation']:.3f} m  min clear {row['clearance']:.3f} m  "
            f"goal err {row['goal_error']:.3f} m  time {row['flight_time']:5.1f} s  "
            f"collision: {coll}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="A,B,C,D,E,F", help="comma-separated ids")
    ap.add_argument("--speeds", default="1,2", help="comma-separated m/s")
    ap.add_argument("--speedup", type=float, default=5.0, help="octopilot sim --speedup")
    ap.add_argument("--vehicle-radius", type=float, default=RADIUS,
                    help=f"octopilot sim --vehicle-radius (default {RADIUS:g}, the planned one)")
    ap.add_argument("--margin", type=float, default=TRACKING_ERROR_BOUND,
                    help="octopilot fly --margin (default TRACKING_ERROR_BOUND)")
    args = ap.parse_args()
    ids = [s.strip().upper() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in ids if s not in SCENARIOS]
    if unknown:
        sys.exit(f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}")
    speeds = [float(v) for v in args.speeds.split(",")]
    runs = [(s, v) for s in ids for v in speeds]
    print(f"thetastar radius {RADIUS:g} m + margin {args.margin:g} m; octopilot sim --speedup "
          f"{args.speedup:g} --map, vehicle radius {args.vehicle_radius:g} m; {len(runs)} flights")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        maps: dict = {}
        for s in ids:
            b = SCENARIOS[s].bounds
            if b not in maps:
                m = test_zone_map(bounds=b)
                maps[b] = (m, m.save(tmp / f"test_zone_{len(maps)}.npz"))
        rows = []
        t0 = time.perf_counter()
        for s, v in tqdm(runs, desc="flights", unit="flight", file=sys.stderr):
            row = fly_one(s, v, maps, tmp, args)
            rows.append(row)
            tqdm.write(fmt(row), file=sys.stdout)
    flown = [r for r in rows if "deviation" in r]
    hits = sum(bool(r.get("collision")) for r in rows)
    print(f"{len(flown)} of {len(rows)} flights landed, {hits} with a collision reported; "
          f"{time.perf_counter() - t0:.0f} s wall")
    if flown:
        worst = max(flown, key=lambda r: r["deviation"])
        dev = worst["deviation"]
        verdict = "within" if dev <= TRACKING_ERROR_BOUND else "OVER"
        clear = min(r["clearance"] for r in flown)
        print(f"summary: max deviation {dev:.3f} m ({worst['scenario']} at {worst['speed']:g} "
              f"m/s) vs TRACKING_ERROR_BOUND {TRACKING_ERROR_BOUND:g} m: {verdict}; min "
              f"airborne clearance {clear:.3f} m (planning radius {RADIUS:g} m)")


if __name__ == "__main__":
    main()
