"""What streaming to rerun costs a flight's setpoint timing (issue 12: at most 5% more jitter).

Flies a door world (a wall with a 1.4 m door, radius 0.2 m, 1 m/s, 50 Hz setpoints) against
``octopilot sim`` (real MAVLink over loopback UDP, sim time 4x), alternately without and with
a :class:`~octopilot.liveview.LiveView` saving an ``.rrd`` (map, plan, and every flight-log
row: vehicle, track, setpoint), ``--flights`` times each. Jitter is the standard deviation of
the intervals between setpoints sent (``OffboardClient.setpoint_times``), and its 99th
percentile deviation from the period; printed per mode as the median over flights, and the
ratio with / without.

Run: ``python benchmarks/bench_liveview.py [--flights 3]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from octopilot.collision import CollisionChecker
from octopilot.flight.mission import FlightSession
from octopilot.flight.sim import SimProcess
from octopilot.liveview import LiveView
from octopilot.occupancy import OccupancyMap
from octopilot.planners import make_planner

RATE = 50.0
TARGET = 1.05


def fly_once(bt: Path, chk: CollisionChecker, path: np.ndarray, live: LiveView | None):
    with SimProcess("--map", str(bt), "--start", "0,-1.5,0", "--vehicle-radius", "0.2",
                    speedup=4.0, nav="exact") as sim:
        session = FlightSession(sim.url, setpoint_rate=RATE)
        with session:
            if live is not None:
                live.map(chk.map)
                live.plan(path, radius=chk.radius)
            session.fly(path, chk, speed=1.0,
                        listeners=[live.flight_row] if live is not None else [])
            times = np.array(session.client.setpoint_times)
    if live is not None:
        live.close()
    dt = np.diff(times) * 1000.0
    return float(dt.std()), float(np.percentile(np.abs(dt - 1000.0 / RATE), 99)), len(dt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=3)
    args = ap.parse_args()
    m = OccupancyMap.from_boxes([(1.5, 1.7, -3, -0.7, 0, 3), (1.5, 1.7, 0.7, 3, 0, 3)],
                                resolution=0.1, bounds=[-1, 5, -3, 3, 0, 3])
    chk = CollisionChecker(m, 0.2)
    # planned with the tracking margin fly asks of the sim's estimate (0.214 m at 1 m/s)
    res = make_planner("thetastar", CollisionChecker(m, 0.2 + 0.25)).solve([0, -1.5, 1],
                                                                           [4, 1.5, 1.5])
    assert res, res.message
    out: dict[str, list[tuple[float, float, int]]] = {"without": [], "with rerun": []}
    with tempfile.TemporaryDirectory() as d:
        bt = m.save(Path(d) / "door.bt")
        for i in tqdm(range(args.flights), desc="flight pairs"):
            out["without"].append(fly_once(bt, chk, res.path, None))
            out["with rerun"].append(fly_once(bt, chk, res.path,
                                              LiveView(save=Path(d) / f"f{i}.rrd")))
    print(f"{'mode':12s} {'setpoints':>9s} {'std ms':>8s} {'p99 |dt-T| ms':>14s}")
    med = {}
    for k, v in out.items():
        std = statistics.median(x[0] for x in v)
        p99 = statistics.median(x[1] for x in v)
        med[k] = std
        print(f"{k:12s} {int(statistics.median(x[2] for x in v)):9d} {std:8.3f} {p99:14.3f}")
    print(f"jitter with / without rerun: {med['with rerun'] / med['without']:.3f}x "
          f"(target <= {TARGET})")


if __name__ == "__main__":
    main()
