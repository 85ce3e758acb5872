"""A 60 s ROS 2 bag of 15 Hz depth clouds over the test zone, converted back (issue 12: at most
30 s).

The simulated depth camera (424 x 240 px, 87 x 58 deg, 0.2-8 m, 2% depth noise) flies a
lawn-mower track over the test zone at 1.2 m, turning, for 60 s: 900 PointCloud2 frames (in the
camera's frame) plus odometry at 30 Hz, written as an MCAP bag with rosbags. Then ``octopilot
convert BAG --cloud-topic --pose-topic`` runs as a user runs it (its own process, the numba
cache warm), exact rays and with ``--discretize``. Printed: bag size, write and convert
times, and the share of the true surface cells the camera saw (its pixels cast without noise)
that the map holds occupied.

Run: ``python benchmarks/bench_bags.py [--seconds 60]``
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from octopilot.bags import cloud_message, odometry_message, typestore
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.sensors import DepthCamera, rotation
from octopilot.testzone import test_zone_map

TARGET_S = 30.0


def pose_at(t: float) -> tuple[np.ndarray, float]:
    """A slow sweep through the zone's open middle, turning all the time."""
    return np.array([-8.0 + 16.0 * t / 60.0, 3.0 * math.sin(t / 9.0) - 2.0, 1.2]), 0.35 * t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    from rosbags.rosbag2 import StoragePlugin, Writer

    truth = test_zone_map()
    cam = DepthCamera()
    exact = DepthCamera(noise=0.0)  # the true cells each pixel sees, for the found share
    ts = typestore()
    frames = int(round(args.seconds * 15))
    hit = np.zeros(truth.shape, bool)
    with tempfile.TemporaryDirectory() as d:
        bag = Path(d) / "zone"
        t0 = time.perf_counter()
        with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w:
            cc = w.add_connection("/camera/points", "sensor_msgs/msg/PointCloud2",
                                  typestore=ts)
            oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
            for k in range(2 * frames + 2):
                t = (k - 0.5) / 30.0
                pos, yaw = pose_at(t)
                ns = int((1000 + t) * 1e9)
                q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
                w.write(oc, ns, ts.serialize_cdr(odometry_message(ts, ns, pos, q),
                                                 "nav_msgs/msg/Odometry"))
            for k in tqdm(range(frames), desc="writing depth frames"):
                t = k / 15.0
                pos, yaw = pose_at(t)
                f = cam.frame(truth, pos, rotation(yaw), seed=k)
                idx = truth.index_of(exact.frame(truth, pos, rotation(yaw)).points)
                ok = ((idx >= 0) & (idx < np.array(truth.shape))).all(axis=1)
                hit[tuple(idx[ok].T)] = True
                ns = int((1000 + t) * 1e9)
                w.write(cc, ns, ts.serialize_cdr(
                    cloud_message(ts, f.points_body, ns, "base_link"),
                    "sensor_msgs/msg/PointCloud2"))
        t_write = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in bag.iterdir())
        print(f"bag: {frames} depth clouds + {2 * frames + 2} odometry, {args.seconds:g} s, "
              f"{size / 1e6:.0f} MB, written in {t_write:.1f} s")
        for extra in ([], ["--discretize"]):
            out = Path(d) / "built.bt"
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(bag),
                                "--cloud-topic", "/camera/points", "--pose-topic", "/odom",
                                "--resolution", str(truth.resolution), "-o", str(out), "-q",
                                *extra], capture_output=True, text=True)
            took = time.perf_counter() - t0
            if r.returncode != 0:
                sys.exit(r.stderr)
            built = OccupancyMap.load(out)
            occ = built.state == OCCUPIED
            bi = built.index_of(truth.cell_centers(np.argwhere(hit)))
            ok = ((bi >= 0) & (bi < np.array(built.shape))).all(axis=1)
            found = np.zeros(len(bi), bool)
            found[ok] = occ[tuple(bi[ok].T)]
            print(f"convert{' ' + extra[0] if extra else ''}: {took:.1f} s (target "
                  f"{TARGET_S:g}); surface cells hit found occupied {found.mean():.1%}; "
                  f"{r.stdout.strip()}")


if __name__ == "__main__":
    main()
