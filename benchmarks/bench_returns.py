"""Where the depth camera's returns land, offline: how many fall beyond one cell of the truth.

Issue 14 asks that every cell the built map calls occupied be occupied in the truth or within
one cell of it. In flight the map is integrated at the vehicle's estimate, not at the true
pose: this script flies explore's own loop offline (:func:`~octopilot.flight.explore.fly_offline`,
the first ``--pairs`` random pairs of ``bench_explore.py`` per world) with an estimate error like
the sim's vision estimate's (per axis a Gauss-Markov process, ``--sigma`` metres, one second
of correlation; measured on the sim at twice real time: 1.7-2.1 cm a axis, median 2.8 cm in
norm), and counts, per flight and in all:

- returns (decimated depth-camera points, at the estimate) within the map's range whose cell
  lies beyond one cell (Chebyshev) of an occupied truth cell, and where they were seen from;
- the built map's occupied cells beyond one cell of the truth (inside the truth's grid);
- the flight's status and its flight seconds (frames / 15).

``--map-range`` and ``--near`` (``sensors.PLANAR_NEAR``) try other settings than explore's.

Run: ``python benchmarks/bench_returns.py [--worlds warehouse] [--pairs 10] [--seed 0]``
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from bench_explore import RADIUS, cases, support, truth_maps
from octopilot import sensors
from octopilot.flight.explore import Explorer, fly_offline, make_sensor
from octopilot.occupancy import OCCUPIED


class _Recorder:
    """The camera, keeping each frame's pose and points."""

    def __init__(self, cam) -> None:
        self.cam, self.frames = cam, []

    def __getattr__(self, name):
        return getattr(self.cam, name)

    def frame(self, occupancy, position, rot=None, **kw):
        f = self.cam.frame(occupancy, position, rot, **kw)
        self.frames.append((np.asarray(position, float).copy(), f.points))
        return f


def _error_process(sigma: float, rng: np.random.Generator):
    """``estimate(t, p)``: ``p`` plus a Gauss-Markov error (``sigma`` a axis, 1 s)."""
    err, last = np.zeros(3), [0.0]

    def estimate(t: float, p: np.ndarray) -> np.ndarray:
        phi = np.exp(-(t - last[0]) / 1.0)
        last[0] = t
        err[:] = phi * err + np.sqrt(1.0 - phi * phi) * sigma * rng.standard_normal(3)
        return p + err

    return estimate


def _cell_distance(m, points: np.ndarray, cheb: np.ndarray) -> np.ndarray:
    """Chebyshev cells from each point's cell to the nearest occupied truth cell (-1 outside
    the truth's grid)."""
    idx = np.floor((points - m.origin) / m.resolution).astype(np.int64)
    inside = ((idx >= 0) & (idx < np.array(m.shape))).all(axis=1)
    d = np.full(len(points), -1, np.int64)
    d[inside] = cheb[tuple(idx[inside].T)]
    return d


def fly(m, case, s, g, args, cheb, index: int) -> dict:
    kw = {} if args.map_range is None else {"map_range": args.map_range}
    cam = _Recorder(make_sensor("depth"))
    ex = Explorer(m, s, g, sensor=cam, radius=RADIUS, margin=0.31, ground=support(m, s), **kw)
    ex.warm_up()
    cam.frames.clear()
    shifts = []
    sense = ex.sense

    def sense_logged(p, rot, est=None):
        shifts.append(np.zeros(3) if est is None else np.asarray(est) - p)
        return sense(p, rot, est)

    ex.sense = sense_logged  # type: ignore[method-assign]
    estimate = _error_process(args.sigma, np.random.default_rng([args.seed, index]))
    status, _ = fly_offline(ex, args.seconds, estimate=estimate)
    rng = ex.live.builder.max_range
    n, bad = 0, []
    for (p, pts), sh in zip(cam.frames, shifts, strict=True):
        if not len(pts):
            continue
        near = np.linalg.norm(pts - p, axis=1) <= rng
        q = pts[near] + sh
        d = _cell_distance(m, q, cheb)
        n += len(q)
        for j in np.flatnonzero(d >= 2):
            bad.append((float(np.linalg.norm(pts[near][j] - p)), q[j].round(3).tolist()))
    b = ex.live.builder
    occ = np.argwhere(b.state.reshape(b.shape) == OCCUPIED)
    cells = ex.live.map.origin + (occ + 0.5) * b.resolution
    d = _cell_distance(m, cells, cheb)
    return {"case": case, "status": status, "flight_s": len(cam.frames) / 15.0,
            "returns": n, "bad_returns": bad, "cells": int(np.count_nonzero(d >= 0)),
            "bad_cells": cells[d >= 2].round(2).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", default="warehouse")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=90.0, help="longest flight, seconds")
    ap.add_argument("--sigma", type=float, default=0.02, help="estimate error a axis, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--map-range", type=float, default=None, help="explore's map range, m")
    ap.add_argument("--near", type=float, default=None, help="sensors.PLANAR_NEAR, m")
    args = ap.parse_args()
    if args.near is not None:
        sensors.PLANAR_NEAR = args.near
    worlds = args.worlds.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        maps = truth_maps(worlds, Path(tmp))
        todo = [c for c in cases(maps, args.pairs) if c[0] in worlds]
        rows = []
        for i, (tag, case, s, g) in enumerate(tqdm(todo, desc="offline flights",
                                                   unit="flight")):
            m = maps[tag][0]
            occ = m.state == OCCUPIED
            cheb = ndimage.distance_transform_cdt(~occ, metric="chessboard")
            r = fly(m, case, s, g, args, cheb, i)
            rows.append(r)
            tqdm.write(f"{tag:9s} {case:6s} {r['status']:11s} {r['flight_s']:5.1f} s flown, "
                       f"{r['returns']:>9,} returns, {len(r['bad_returns'])} beyond one cell "
                       f"{r['bad_returns'][:3]}; built {r['cells']:,} cells, "
                       f"{len(r['bad_cells'])} beyond one cell {r['bad_cells'][:3]}")
    n = sum(r["returns"] for r in rows)
    bad = sum(len(r["bad_returns"]) for r in rows)
    cells = sum(r["cells"] for r in rows)
    bad_cells = sum(len(r["bad_cells"]) for r in rows)
    t = np.array([r["flight_s"] for r in rows])
    print(f"all: {len(rows)} flights, median {np.median(t):.1f} s flown; returns within the "
          f"map range {n:,}, {bad} beyond one cell of the truth; built maps {cells:,} "
          f"occupied cells, {bad_cells} beyond one cell (issue 14: none)")


if __name__ == "__main__":
    main()
