"""Test-zone flights against the real PX4 (SIH), judged on SIH's ground truth: the ``--px4``
part of ``bench_flight.py``.

One flight per case (scenario, position source, vehicle radius, speed), each on a fresh PX4
SITL instance (default parameters for GPS; the parameters ``octopilot fly --vision`` sets, from
a template folder configured once, for vision) started on the ground below the scenario's
start, so its local origin is there. Each case runs what ``octopilot fly`` runs: a
:class:`~octopilot.flight.FlightSession` (``--truth`` and, for vision, ``--vision`` on SIH's
ground-truth link), :func:`~octopilot.flight.plan_for_flight` with the session's tracking
budget as the margin, a refusal before arming where the path keeps less, else the flight.
Cases run in worker processes (``--jobs``), one PX4 instance each; results are JSONL, one
line per case as it ends, and ``--resume`` skips cases already there.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def case_id(scenario: str, mode: str, radius: float, speed: float, margin: str) -> str:
    return f"{scenario}-{mode}-r{radius:g}-v{speed:g}-m{margin}"


def vision_template(root: Path, dest: Path, instance: int) -> Path:
    """A folder holding the parameters.bson of a PX4 set up for vision (made once)."""
    from octopilot.flight.sitl import PX4SITL

    bson = dest / "parameters.bson"
    if bson.is_file():
        return bson
    dest.mkdir(parents=True, exist_ok=True)
    sitl = PX4SITL(root, instance, dest)
    try:
        sitl.configure_vision()
        time.sleep(1.0)
    finally:
        sitl.stop()
    if not bson.is_file():
        raise RuntimeError(f"PX4 wrote no {bson}")
    return bson


def _stats(x: np.ndarray) -> tuple[float, float, float]:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    return float(np.median(x)), float(np.percentile(x, 95)), float(x.max())


def log_figures(log_path: Path, polyline: np.ndarray, goal: np.ndarray, dwell: float) -> dict:
    """Navigation, control and hover errors from a flight log with truth columns."""
    from octopilot.flight.follow import polyline_distance
    from octopilot.flight.log import read_flight_log

    a = read_flight_log(log_path)
    est = np.stack([a["x"], a["y"], a["z"]], axis=1)
    true = np.stack([a["true_x"], a["true_y"], a["true_z"]], axis=1)
    follow = a["phase"] == "follow"
    out: dict = {}
    # in flight only: SIH puts its vehicle back at its boot point once it has landed
    flying = np.isin(a["phase"], ("follow", "descend"))
    med, p95, mx = _stats(np.linalg.norm(est - true, axis=1)[flying])
    out.update(nav_err_med=med, nav_err_p95=p95, nav_err_max=mx)
    if follow.any():
        _, p95, mx = _stats(polyline_distance(est[follow], polyline))
        out.update(control_err_p95=p95, control_err_max=mx)
        t = a["time_boot_ms"][follow] / 1000.0
        hover = t >= t[-1] - max(dwell, 1.0)
        _, p95, mx = _stats(np.linalg.norm(est[follow][hover] - goal, axis=1))
        out.update(hover_err_p95=p95, hover_err_max=mx)
    return out


def run_case(spec: dict) -> dict:
    """One flight (in a worker process): PX4 up, session, plan, refuse or fly, PX4 down."""
    from octopilot.collision import CollisionChecker
    from octopilot.errors import FlightError
    from octopilot.flight import FlightSession, MarginError, plan_for_flight
    from octopilot.flight.sitl import PX4SITL
    from octopilot.testzone import SCENARIOS, test_zone_map

    sc = SCENARIOS[spec["scenario"]]
    row: dict = {k: spec[k] for k in ("case", "scenario", "mode", "radius", "speed")}
    occupancy = test_zone_map(bounds=sc.bounds)
    checker = CollisionChecker(occupancy, spec["radius"])
    work = Path(tempfile.mkdtemp(prefix=f"bench-px4-{spec['instance']}-"))
    if spec["mode"] == "vision":
        shutil.copy(spec["template"], work / "parameters.bson")
    sitl = PX4SITL(spec["root"], spec["instance"], work)
    tmp = Path(tempfile.mkdtemp(prefix="bench-flight-"))
    try:
        sitl.start(wait_ready=spec["mode"] != "vision")
        truth = sitl.truth_url
        session = FlightSession(sitl.offboard_url, truth=truth,
                                vision=truth if spec["mode"] == "vision" else None,
                                estimate_timeout=90.0)
        with session:
            budget = session.budget(spec["speed"])
            need = budget.total if spec["margin"] in ("auto", "none") else float(spec["margin"])
            row.update(nav_budget=budget.navigation, control_budget=budget.control,
                       accuracy_h=budget.accuracy.horizontal,
                       accuracy_v=budget.accuracy.vertical, margin_needed=need)
            plan, kept = plan_for_flight(occupancy, spec["radius"], sc.start, sc.goal,
                                         planner="thetastar", margin=need, seed=0)
            if not plan:
                row.update(status="no path", reason=plan.message)
                return row
            row.update(margin_kept=kept, path_length=plan.length)
            margin = None if spec["margin"] == "none" else \
                ("auto" if spec["margin"] == "auto" else float(spec["margin"]))
            log = tmp / "flight.csv"
            origin = (sc.start[0], sc.start[1], 0.0)
            try:  # what `octopilot fly` runs: it refuses before arming where it must
                r = session.fly(plan.path, checker, origin=origin, speed=spec["speed"],
                                margin=margin, log_path=log)
            except MarginError as exc:
                row.update(status="refused", reason=str(exc))
                return row
            except FlightError as exc:
                row.update(status="aborted", reason=str(exc))
                return row
            row.update(status="landed", flight_time=r.flight_time_s,
                       true_max_dev=r.true_max_deviation, true_min_clear=r.true_min_clearance,
                       landing_error=r.landing_error, est_max_dev=r.max_deviation,
                       est_min_clear=r.min_clearance)
            row.update(log_figures(log, r.trajectory.verified_polyline, r.trajectory.goal,
                                   1.0))
            if spec.get("logs"):
                Path(spec["logs"]).mkdir(parents=True, exist_ok=True)
                shutil.copy(log, Path(spec["logs"]) / f"{spec['case']}.csv")
                np.save(Path(spec["logs"]) / f"{spec['case']}.path.npy",
                        r.trajectory.verified_polyline)
            row["_path"] = r.path.tolist()
    except FlightError as exc:
        row.update(status="error", reason=str(exc))
    finally:
        sitl.stop()
        shutil.rmtree(work, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
    return row


def sim_time(path: list, scenario: str, speed: float, radius: float) -> float:
    """The same path flown against ``octopilot sim --map`` (exact navigation): flight time."""
    import socket

    from octopilot.collision import CollisionChecker
    from octopilot.flight import fly_path
    from octopilot.testzone import SCENARIOS, test_zone_map

    sc = SCENARIOS[scenario]
    occupancy = test_zone_map(bounds=sc.bounds)
    with tempfile.TemporaryDirectory() as d:
        mp = occupancy.save(Path(d) / "tz.npz")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        proc = subprocess.Popen(
            [sys.executable, "-m", "octopilot", "sim", "--bind", "127.0.0.1:0", "--target",
             f"127.0.0.1:{port}", "--speedup", "5", "--map", str(mp), "--start",
             f"{sc.start[0]:g},{sc.start[1]:g},0", "--vehicle-radius", f"{radius:g}",
             "--nav", "exact"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            proc.stdout.readline()
            r = fly_path(np.array(path), CollisionChecker(occupancy, radius), margin=None,
                         connect=f"udpin:127.0.0.1:{port}", speed=speed,
                         origin=(sc.start[0], sc.start[1], 0.0))
            return r.flight_time_s
        except Exception:  # noqa: BLE001 - a figure for the table, never fatal
            return math.nan
        finally:
            proc.kill()
            proc.communicate(timeout=10)


def worker_main() -> None:
    """``python _px4_flights.py`` reads one case spec (JSON) on stdin, prints its row."""
    spec = json.loads(sys.stdin.read())
    row = run_case(spec)
    path = row.pop("_path", None)
    if path is not None and spec.get("sim", True):
        row["sim_flight_time"] = sim_time(path, spec["scenario"], spec["speed"],
                                          spec["radius"])
    print("RESULT " + json.dumps(row), flush=True)


if __name__ == "__main__":
    worker_main()
