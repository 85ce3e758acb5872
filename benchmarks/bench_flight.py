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
        r = fly_path(plan.path, checker, margin=None, connect=sim.url, speed=speed, log_path=log)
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


def px4_main(args) -> None:
    """``--px4``: the flights on the real PX4 (see ``_px4_flights.py``)."""
    import json
    import os
    from concurrent.futures import ThreadPoolExecutor, as_completed

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _px4_flights as px
    from octopilot.flight.sitl import find_px4_sitl

    root = find_px4_sitl(args.px4_root or Path(__file__).resolve().parents[2] / "shared" /
                         "px4-sitl")
    if root is None:
        sys.exit("PX4 SITL not found: give --px4-root or set OCTOPILOT_PX4_SITL")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "px4_flights.jsonl"
    done: dict[str, dict] = {}
    if args.resume and results.is_file():
        for line in results.read_text().splitlines():
            try:
                row = json.loads(line)
                done[row["case"]] = row
            except (ValueError, KeyError):
                continue  # a half-written last line
    ids = [s.strip().upper() for s in args.scenarios.split(",") if s.strip()]
    cases = []
    for mode in args.modes.split(","):
        for radius in (float(r) for r in args.radii.split(",")):
            for s in ids:
                for v in (float(x) for x in args.speeds.split(",")):
                    cid = px.case_id(s, mode, radius, v, args.px4_margin)
                    if cid not in done:
                        cases.append(dict(case=cid, scenario=s, mode=mode, radius=radius,
                                          speed=v, margin=args.px4_margin, root=str(root),
                                          sim=not args.no_sim, logs=str(out / "logs")))
    print(f"PX4 SITL {root}: {len(cases)} flights to run ({len(done)} done), "
          f"{args.jobs} at a time")
    template = None
    if any(c["mode"] == "vision" for c in cases):
        template = px.vision_template(root, out / "vision-params", 9)
    free = list(range(args.jobs))
    import threading

    lock = threading.Lock()

    def one(c: dict) -> dict:
        with lock:
            inst = free.pop()
        try:
            spec = {**c, "instance": inst, "template": str(template) if template else ""}
            env = {**os.environ, "PYTHONUNBUFFERED": "1"}
            pr = subprocess.run([sys.executable, str(Path(px.__file__))],
                                input=json.dumps(spec), capture_output=True, text=True,
                                env=env, timeout=900)
            lines = [ln for ln in pr.stdout.splitlines() if ln.startswith("RESULT ")]
            if lines:
                return json.loads(lines[-1][7:])
            return {**{k: c[k] for k in ("case", "scenario", "mode", "radius", "speed")},
                    "status": "error", "reason": (pr.stderr or pr.stdout)[-300:]}
        finally:
            with lock:
                free.append(inst)

    rows = list(done.values())
    with ThreadPoolExecutor(args.jobs) as pool, results.open("a") as f:
        futs = [pool.submit(one, c) for c in cases]
        for fut in tqdm(as_completed(futs), total=len(futs), desc="PX4 flights",
                        unit="flight", file=sys.stderr):
            row = fut.result()
            rows.append(row)
            f.write(json.dumps(row) + "\n")
            f.flush()
            tqdm.write(px4_fmt(row), file=sys.stdout)
    px4_summary(rows)


def _f(v, fmt=".3f") -> str:
    return "-" if v is None or (isinstance(v, float) and v != v) else format(v, fmt)


def px4_fmt(r: dict) -> str:
    head = (f"{r['scenario']} {r['mode']:6s} r {r['radius']:g} {r['speed']:g} m/s "
            f"need {_f(r.get('margin_needed'))} kept {_f(r.get('margin_kept'))}")
    if r.get("status") != "landed":
        return f"{head}  {r.get('status')}: {r.get('reason', '')[:160]}"
    return (f"{head}  landed: true max dev {_f(r['true_max_dev'])} min clear "
            f"{_f(r['true_min_clear'])} landing err {_f(r['landing_error'])}  time "
            f"{_f(r['flight_time'], '.1f')} s (sim {_f(r.get('sim_flight_time'), '.1f')} s)  "
            f"nav err p95/max {_f(r.get('nav_err_p95'))}/{_f(r.get('nav_err_max'))} control "
            f"p95/max {_f(r.get('control_err_p95'))}/{_f(r.get('control_err_max'))} hover "
            f"p95/max {_f(r.get('hover_err_p95'))}/{_f(r.get('hover_err_max'))}")


def px4_summary(rows: list[dict]) -> None:
    print("\nsummary (truth from SIH's HIL_STATE_QUATERNION):")
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["mode"], r["radius"]), []).append(r)
    for (mode, radius), rs in sorted(groups.items()):
        landed = [r for r in rs if r.get("status") == "landed"]
        refused = [r for r in rs if r.get("status") == "refused"]
        other = [r for r in rs if r.get("status") not in ("landed", "refused")]
        unsafe = [r for r in landed if r["true_min_clear"] < radius]
        line = (f"  {mode:6s} r {radius:g}: {len(landed)} landed, {len(refused)} refused "
                f"before arming, {len(other)} other; true clearance below the radius on "
                f"{len(unsafe)}")
        if landed:
            line += (f"; min true clearance {min(r['true_min_clear'] for r in landed):.3f} m, "
                     f"max true dev {max(r['true_max_dev'] for r in landed):.3f} m, max "
                     f"landing error {max(r['landing_error'] for r in landed):.3f} m")
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="A,B,C,D,E,F", help="comma-separated ids")
    ap.add_argument("--speeds", default="1,2", help="comma-separated m/s")
    ap.add_argument("--speedup", type=float, default=5.0, help="octopilot sim --speedup")
    ap.add_argument("--vehicle-radius", type=float, default=RADIUS,
                    help=f"octopilot sim --vehicle-radius (default {RADIUS:g}, the planned one)")
    ap.add_argument("--margin", type=float, default=TRACKING_ERROR_BOUND,
                    help="octopilot fly --margin (default TRACKING_ERROR_BOUND)")
    ap.add_argument("--px4", action="store_true",
                    help="fly the real PX4 (SIH) instead of octopilot sim, judged on its truth")
    ap.add_argument("--px4-root", default=None, help="PX4 SITL folder (default "
                    "$OCTOPILOT_PX4_SITL or ../shared/px4-sitl beside the repository)")
    ap.add_argument("--modes", default="vision,gps", help="--px4: position sources")
    ap.add_argument("--radii", default="0.25,0.4", help="--px4: vehicle radii, m")
    ap.add_argument("--px4-margin", default="auto",
                    help="--px4: auto (octopilot fly's default), a number, or none (fly "
                         "whatever the margin: calibration)")
    ap.add_argument("--jobs", type=int, default=2, help="--px4: flights at a time")
    ap.add_argument("--out", default="bench-flight-px4", help="--px4: results folder")
    ap.add_argument("--resume", action="store_true", help="--px4: skip cases in --out")
    ap.add_argument("--no-sim", action="store_true",
                    help="--px4: do not fly each path against octopilot sim for its time")
    args = ap.parse_args()
    if args.px4:
        px4_main(args)
        return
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
