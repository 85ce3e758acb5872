"""Outdoor scale (issue 11): a seeded square-kilometre world from the field's own formats.

The world: terrain with 20-40 m of relief from a fractal height field (spectral synthesis,
power spectrum 1/f^3, a fractional Brownian surface with Hurst exponent 0.5), about 50,000
trees (a trunk cylinder and a crown sphere or cone, 5-25 m tall) and a dozen rectangular
buildings. It is written as the field delivers such worlds: a GeoTIFF DEM of 1 m posts (UTM
32N) and a LAZ point cloud of the trees and buildings, sampled on their surfaces at about one
point per 0.2 m (stratified, as a dense survey lidar gives; no ground returns, the DEM is the
ground). Both are written once per seed and size under ``--out`` and reused.

Steps (``--steps``, comma-separated):

- ``world``: write the DEM and the cloud (skipped when they exist).
- ``convert``: ``octopilot convert DEM CLOUD -o world.bt --resolution 0.2`` in its own
  process: wall time and peak resident memory (the process's ``ru_maxrss``), against
  issue 11's 120 s and 8 GB.
- ``read``: decode the ``.bt`` from its bytes with the compiled reader (no dense grid): leaves
  per second, against the 20 M leaves/s target; and octomap-python's own reading of the same
  world converted over a 200 m square (the whole tree would need some 20 GB inside OctoMap, by
  an estimate from its node layout),
  the real library's check that the writer's trees are well formed.

- ``load``: ``SparseMap.from_octomap`` of that ``.bt`` (radius 1.0 m) in its own process:
  wall time by phase and peak resident memory, against issue 11's 20 s and 4 GB.
- ``plan``: thetastar (coarse-to-fine on the sparse map) corner to corner and between
  ``--pairs`` seeded random pairs (ends 2-20 m above the ground, 100 m apart or more), each
  path verified; its length against a reference planned slowly (the same decomposition
  with runs twice as long, windows 8 blocks wide around them instead of 3, an unweighted
  search and shortcuts four times as long; it measures what the fast settings give up, not the
  distance to the shortest path, for which the straight line is printed as a lower bound);
  rrtstar-opt on the same pairs within ``--rrt-limit`` seconds and astar within
  ``--astar-limit`` (both coarse-to-fine as well).

Run: ``python benchmarks/bench_scale.py [--size 1000] [--trees 50000] [--seed 0]
[--out DIR] [--steps world,convert,read,load,plan] [--pairs 20] [--rrt-limit 10]
[--astar-limit 30] [--no-reference]``
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

E0, N0 = 500_000.0, 5_300_000.0  # the world's south-west corner, UTM zone 32N
CRS = "EPSG:32632"
BASE = 300.0  # metres: the lowest ground


def fractal_terrain(n: int, relief: float, rng: np.random.Generator) -> np.ndarray:
    """(n, n) heights from BASE to BASE + relief: white noise shaped to a 1/f^3 power
    spectrum (amplitude 1/f^1.5), row 0 north."""
    fx = np.fft.fftfreq(n)[:, None]
    fy = np.fft.fftfreq(n)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    spectrum = (rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))) / f ** 1.5
    spectrum[0, 0] = 0.0
    h = np.real(np.fft.ifft2(spectrum))
    h = (h - h.min()) / (h.max() - h.min())
    return BASE + relief * h


def ground_at(h: np.ndarray, x: np.ndarray, y: np.ndarray, size: float) -> np.ndarray:
    """Bilinear height of the DEM (posts every metre from the south-west corner) at local
    x, y."""
    n = h.shape[0]
    u = np.clip(x, 0, n - 1.000001)
    t = np.clip((n - 1) - y, 0, n - 1.000001)  # row 0 is north
    c = u.astype(int)
    r = t.astype(int)
    fu, ft = u - c, t - r
    return ((1 - fu) * (1 - ft) * h[r, c] + fu * (1 - ft) * h[r, c + 1]
            + (1 - fu) * ft * h[r + 1, c] + fu * ft * h[r + 1, c + 1])


def sphere_points(c: np.ndarray, r: float, d: float, rng) -> np.ndarray:
    n = max(int(math.ceil(4 * math.pi * r * r / (d * d))), 8)
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i + rng.uniform(0, 2 * math.pi)
    s = np.sqrt(1 - z * z)
    return c + r * np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def cylinder_points(c: np.ndarray, r: float, z0: float, z1: float, d: float) -> np.ndarray:
    nt = max(int(math.ceil(2 * math.pi * r / d)), 6)
    nz = max(int(math.ceil((z1 - z0) / d)) + 1, 2)
    th = np.linspace(0, 2 * math.pi, nt, endpoint=False)
    zs = np.linspace(z0, z1, nz)
    tt, zz = np.meshgrid(th, zs)
    return np.stack([c[0] + r * np.cos(tt.ravel()), c[1] + r * np.sin(tt.ravel()),
                     zz.ravel()], axis=1)


def cone_points(c: np.ndarray, radius: float, z0: float, z1: float, d: float) -> np.ndarray:
    """Lateral surface from a base circle of ``radius`` at z0 to the apex at z1, and the base
    disc."""
    height = z1 - z0
    slant = math.hypot(radius, height)
    out = []
    for t in np.linspace(0, 1, max(int(math.ceil(slant / d)) + 1, 2)):
        rr = radius * (1 - t)
        nt = max(int(math.ceil(2 * math.pi * rr / d)), 1)
        th = np.linspace(0, 2 * math.pi, nt, endpoint=False)
        out.append(np.stack([c[0] + rr * np.cos(th), c[1] + rr * np.sin(th),
                             np.full(nt, z0 + t * height)], axis=1))
    for rr in np.arange(d, radius, d):  # the underside
        nt = max(int(math.ceil(2 * math.pi * rr / d)), 1)
        th = np.linspace(0, 2 * math.pi, nt, endpoint=False)
        out.append(np.stack([c[0] + rr * np.cos(th), c[1] + rr * np.sin(th),
                             np.full(nt, z0)], axis=1))
    return np.concatenate(out)


def box_points(lo: np.ndarray, hi: np.ndarray, d: float) -> np.ndarray:
    """The roof and four walls of an axis-aligned box."""
    xs = np.linspace(lo[0], hi[0], max(int(math.ceil((hi[0] - lo[0]) / d)) + 1, 2))
    ys = np.linspace(lo[1], hi[1], max(int(math.ceil((hi[1] - lo[1]) / d)) + 1, 2))
    zs = np.linspace(lo[2], hi[2], max(int(math.ceil((hi[2] - lo[2]) / d)) + 1, 2))
    out = []
    gx, gy = np.meshgrid(xs, ys)
    out.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, hi[2])], axis=1))
    for x in (lo[0], hi[0]):
        gy, gz = np.meshgrid(ys, zs)
        out.append(np.stack([np.full(gy.size, x), gy.ravel(), gz.ravel()], axis=1))
    for y in (lo[1], hi[1]):
        gx, gz = np.meshgrid(xs, zs)
        out.append(np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], axis=1))
    return np.concatenate(out)


def write_world(out: Path, size: float, trees: int, seed: int, spacing: float) -> dict:
    import laspy
    import pyproj
    import rasterio
    from affine import Affine

    rng = np.random.default_rng(seed)
    n = int(round(size)) + 1
    relief = float(rng.uniform(20, 40))
    h = fractal_terrain(n, relief, rng)
    dem = out / "dem.tif"
    with rasterio.open(dem, "w", driver="GTiff", height=n, width=n, count=1, dtype="float32",
                       crs=CRS, transform=Affine(1.0, 0.0, E0 - 0.5, 0.0, -1.0, N0 + n - 0.5),
                       compress="deflate") as dst:
        dst.write(h.astype(np.float32), 1)
    # buildings first, trees kept clear of them
    boxes = []
    for _ in range(12):
        w, dpt = rng.uniform(10, 40, 2)
        x, y = rng.uniform(30, size - 70, 2)
        lo_xy = np.array([x, y])
        hi_xy = lo_xy + [w, dpt]
        gx, gy = np.meshgrid(np.linspace(x, x + w, 9), np.linspace(y, y + dpt, 9))
        g = ground_at(h, gx.ravel(), gy.ravel(), size)
        boxes.append((np.array([*lo_xy, g.min() - 0.5]),
                      np.array([*hi_xy, g.max() + rng.uniform(5, 20)])))
    xy = rng.uniform(8, size - 8, (int(trees * 1.3), 2))  # crowns (up to 7.5 m) inside
    keep = np.ones(len(xy), bool)
    for lo, hi in boxes:
        keep &= ~np.all((xy > lo[:2] - 3) & (xy < hi[:2] + 3), axis=1)
    xy = xy[keep][:trees]
    heights = rng.uniform(5, 25, len(xy))
    sphere = rng.random(len(xy)) < 0.5
    ground = ground_at(h, xy[:, 0], xy[:, 1], size)
    hdr = laspy.LasHeader(point_format=0, version="1.4")
    hdr.offsets = [E0, N0, 0.0]
    hdr.scales = [0.001, 0.001, 0.001]
    hdr.add_crs(pyproj.CRS.from_user_input(CRS))
    cloud = out / "trees.laz"
    total = 0
    with laspy.open(cloud, mode="w", header=hdr) as writer:
        batch: list[np.ndarray] = [box_points(lo, hi, spacing) for lo, hi in boxes]
        for i in tqdm(range(len(xy)), desc="trees", unit="tree", file=sys.stderr):
            c = np.array([xy[i, 0], xy[i, 1], ground[i]])
            ht = heights[i]
            trunk_r = 0.05 + 0.015 * ht
            if sphere[i]:
                cr = ht * rng.uniform(0.18, 0.25)
                centre = c + [0, 0, ht - cr]
                batch.append(sphere_points(centre, cr, spacing, rng))
                batch.append(cylinder_points(c, trunk_r, ground[i] - 0.3, centre[2] - cr + 0.2,
                                             spacing))
            else:
                cr = ht * rng.uniform(0.2, 0.3)
                z0 = ground[i] + 0.35 * ht
                batch.append(cone_points(c, cr, z0, ground[i] + ht, spacing))
                batch.append(cylinder_points(c, trunk_r, ground[i] - 0.3, z0 + 0.2, spacing))
            if len(batch) >= 4000 or i == len(xy) - 1:
                pts = np.concatenate(batch)
                pts[:, 0] += E0
                pts[:, 1] += N0
                rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=hdr)
                rec.x, rec.y, rec.z = pts[:, 0], pts[:, 1], pts[:, 2]
                writer.write_points(rec)
                total += len(pts)
                batch = []
    return {"relief": relief, "trees": len(xy), "buildings": len(boxes), "points": total,
            "top": float(max(ground.max() + heights.max(), max(b[1][2] for b in boxes)))}


def convert(out: Path, res: float, margin: float) -> tuple[float, float, str]:
    bt = out / f"world_{res:g}.bt"
    argv = [sys.executable, "-m", "octopilot", "convert", str(out / "dem.tif"),
            str(out / "trees.laz"), "-o", str(bt), "--resolution", str(res), "--margin",
            str(margin)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    r = subprocess.run(argv, capture_output=True, text=True)
    took = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB, largest child so far
    if r.returncode != 0:
        sys.exit(f"convert failed: {r.stderr.strip()}")
    if peak <= before:  # pragma: no cover - an earlier child was larger
        print("note: peak memory is that of an earlier, larger child process")
    return took, peak * 1024.0, r.stdout.strip()


def crop_of(bt: Path, res: float) -> Path:
    """The world's 200 m square crop at ``res`` beside ``bt`` (converted once)."""
    crop = bt.with_name("crop_200m.bt")
    if crop.exists():
        return crop
    r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(bt.parent / "dem.tif"),
                        str(bt.parent / "trees.laz"), "-o", str(crop), "--resolution",
                        f"{res:g}", "--bounds", "-100,100,-100,100,290,370", "-q"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"convert of the crop failed: {r.stderr.strip()}")
    return crop


def read(bt: Path) -> None:
    from octopilot._octree_io import read_tree

    read_tree(bt)  # the kernels' first load
    t0 = time.perf_counter()
    tree = read_tree(bt)
    took = time.perf_counter() - t0
    print(f"read      {bt.name}: {tree.leaves:,} leaves in {took:.2f} s = "
          f"{tree.leaves / took / 1e6:.1f} M leaves/s (target 20), compiled reader, no grid")
    # OctoMap's nodes take about 16 B each and 64 B more per inner node (an estimate from its
    # layout, not measured): some 20 GB for this tree, so the real library reads the same
    # world's tree over a 200 m square
    crop = crop_of(bt, tree.resolution)
    code = ("import octomap, sys, time; t = time.perf_counter(); "
            "tr = octomap.OcTree(sys.argv[1].encode()); "
            "print(tr.size(), tr.getResolution(), round(time.perf_counter() - t, 2))")
    r = subprocess.run([sys.executable, "-c", code, str(crop)], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"octomap-python could not read {crop}: {r.stderr.strip() or r.returncode}")
    nodes, res, secs = r.stdout.split()
    ours = read_tree(crop)
    print(f"octomap   octomap-python read the 200 m crop: {int(nodes):,} nodes at {float(res):g} m "
          f"in {float(secs):.1f} s ({ours.leaves:,} leaves by our reader)")


def load(bt: Path, res: float) -> None:
    """``SparseMap.from_octomap`` in a process of its own: its wall time by phase and its
    peak resident memory (the process's ``ru_maxrss``), against 20 s and 4 GB."""
    code = ("import json, os, resource, sys, time; from octopilot.sparse import SparseMap; "
            "SparseMap.from_octomap(sys.argv[2], radius=1.0, bounds=[[0, 0, 0], [1, 1, 1]]); "
            "t = time.perf_counter(); m = SparseMap.from_octomap(sys.argv[1], radius=1.0); "
            "took = time.perf_counter() - t; "
            "rss = int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE');"
            "print(json.dumps({'took': took, 'timings': m.timings, 'counts': m.counts(), "
            "'nbytes': m.nbytes, 'cells': m.cells, 'cap': m.cap, 'rss': rss, "
            "'peak': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))")
    import json

    # the kernels' first load happens on the crop (small), the timed load is the world's
    r = subprocess.run([sys.executable, "-c", code, str(bt), str(crop_of(bt, res))],
                       capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"load failed: {r.stderr.strip()}")
    d = json.loads(r.stdout.strip().splitlines()[-1])
    t = d["timings"]
    c = d["counts"]
    print(f"load      {bt.name} into a sparse map with its clearance (radius 1.0 m, page cap "
          f"{d['cap']} cells): {d['took']:.1f} s (target 20 s): reading and checking the file "
          f"{t['read']:.1f} s, blocks {t['blocks']:.1f} s, pages {t['pages']:.1f} s")
    print(f"load      peak {d['peak'] / 1e9:.2f} GB resident (target 4 GB), "
          f"{d['rss'] / 1e9:.2f} GB after; the map holds {d['nbytes'] / 1e9:.2f} GB for "
          f"{d['cells'] / 1e9:.2f} G cells: {c['paged']:,} paged blocks, {c['solid']:,} "
          f"solid, {c['far']:,} far")


def _above_ground(chk, x: float, y: float, height: float):
    """A free point about ``height`` metres above the lowest free point of column (x, y)
    (lower, a metre at a time, where a crown is in the way), or None."""
    b = chk.map.bounds
    for z in np.arange(b[0, 2] + 1.2, b[1, 2] - 1.2, 0.4):
        if chk.point_free([x, y, z], count=False):
            for h in np.arange(height, -0.5, -1.0):
                p = np.array([x, y, min(z + h, b[1, 2] - 1.2)])
                if chk.point_free(p, count=False):
                    return p
            return None
    return None


#: cells a flood fill from an end must reach to call it open: more than the largest hollow
#: building holds (40 x 40 x 30 m, 6 M cells at 0.2 m)
OPEN_CELLS = 8_000_000


def _open(chk, p: np.ndarray) -> bool:
    """Whether ``p`` is in open space, not in a hollow tree crown or building (the cloud
    marks their surfaces only, so their inside is free but shut): a flood fill from it over
    the cells that clear the radius does not close within 150,000 cells (a crown; quick),
    then within :data:`OPEN_CELLS` (a building; a 304 m pair's goal was inside one)."""
    from octopilot.planners.corridor import DEFAULT, _flood

    block = (chk.map.index_of(p)[0] // 8)[None, :]
    return (_flood(chk, block, 8, p, None, DEFAULT.pocket, apron=True) != 0
            and _flood(chk, block, 24, p, None, OPEN_CELLS, apron=True) != 0)


def scale_pairs(chk, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The diagonal (corners 20 m in, 3 m above the ground) and ``n`` seeded random pairs:
    ends 2-20 m above the ground, free and in open space (not inside a hollow crown or
    building), at least 100 m apart."""
    b = chk.map.bounds
    lo, hi = b[0, :2] + 20.0, b[1, :2] - 20.0
    pairs = [(_above_ground(chk, lo[0], lo[1], 3.0), _above_ground(chk, hi[0], hi[1], 3.0))]
    rng = np.random.default_rng(seed)
    while len(pairs) < n + 1:
        ends = []
        while len(ends) < 2:
            xy = rng.uniform(lo, hi)
            p = _above_ground(chk, xy[0], xy[1], rng.uniform(2.0, 20.0))
            if p is not None and _open(chk, p):
                ends.append(p)
        if np.linalg.norm(ends[1] - ends[0]) >= 100.0:
            pairs.append((ends[0], ends[1]))
    return pairs


def plan(bt: Path, n_pairs: int, seed: int, rrt_limit: float, reference: bool,
         astar_limit: float) -> None:
    """thetastar (coarse-to-fine) on the diagonal and the random pairs, each path verified,
    against a reference planned slowly; rrtstar-opt on the same pairs within ``rrt_limit``
    and astar within ``astar_limit`` (both coarse-to-fine too)."""
    from octopilot.collision import CollisionChecker
    from octopilot.planners import make_planner
    from octopilot.planners.base import path_length
    from octopilot.planners.corridor import Corridor, coarse_to_fine
    from octopilot.planners.thetastar import ThetaStar
    from octopilot.sparse import SparseMap

    m = SparseMap.from_octomap(bt, radius=1.0)
    chk = CollisionChecker(m, 1.0)
    pairs = scale_pairs(chk, n_pairs, seed)
    fast = make_planner("thetastar", chk)
    # the reference: the same decomposition with runs twice as long, windows of 8 blocks
    # (12.8 m) around them instead of 3, an unweighted search, shortcuts 4 times as long
    # (unlimited, the greedy shortcut of a 1.4 km path of 11,000 vertices would make some
    # 60 M segment checks)
    slow = ThetaStar(chk, weight=1.0)
    slow_how = Corridor(chunk=48, margin=8, reach=256)
    rrt = make_planner("rrtstar-opt", chk)
    lattice = make_planner("astar", chk)
    a, b = pairs[1]
    fast.solve(a, b, time_limit=60)  # compiles (or loads) every kernel a solve runs
    for p in (rrt, lattice):
        p.solve(a, a + [1.0, 0, 0], time_limit=60)  # compiles theirs (in sight: nothing else)
    rows = []
    for i, (a, b) in enumerate(tqdm(pairs, desc="plan", unit="pair")):
        r = fast.solve(a, b, time_limit=30.0)
        ok = bool(r) and bool(np.all(chk.segments_free(r.path[:-1], r.path[1:], count=False)))
        ref, ref_s = float("nan"), float("nan")
        if reference:
            t0 = time.perf_counter()
            raw = coarse_to_fine(slow, a, b, deadline=time.perf_counter() + 300.0,
                                 max_iterations=None, how=slow_how)
            ref_s = time.perf_counter() - t0
            ref = path_length(raw.path) if raw.path is not None else float("inf")
            if raw.path is not None and not np.all(chk.segments_free(
                    raw.path[:-1], raw.path[1:], count=False)):
                ref = float("inf")  # the reference is verified like every path
        q = rrt.solve(a, b, time_limit=rrt_limit, seed=i) if rrt_limit > 0 else None
        z = lattice.solve(a, b, time_limit=astar_limit) if astar_limit > 0 else None
        w = {"pair": "diagonal" if i == 0 else f"random {i}",
             "straight": float(np.linalg.norm(b - a)), "solved": bool(r), "verified": ok,
             "time": r.time_s, "length": r.length, "ref": ref, "ref_s": ref_s,
             "rrt_length": q.length if q else float("nan"),
             "rrt_s": q.time_s if q else float("nan"),
             "astar_length": z.length if z else float("nan"),
             "astar_s": z.time_s if z else float("nan")}
        rows.append(w)
        if i == 0:
            tqdm.write(f"plan      {'pair':<10} {'straight m':>10} {'thetastar m':>11} "
                       f"{'s':>6} {'reference m':>11} {'ratio':>7} {'rrtstar-opt m':>13} "
                       f"{'s':>6} {'astar m':>8} {'s':>6}")
        tqdm.write(f"plan      {w['pair']:<10} {w['straight']:10.1f} {w['length']:11.1f} "
                   f"{w['time']:6.2f} {w['ref']:11.1f} {w['length'] / w['ref']:7.4f} "
                   f"{w['rrt_length']:13.1f} {w['rrt_s']:6.2f} {w['astar_length']:8.1f} "
                   f"{w['astar_s']:6.2f}")
    solved = sum(w["solved"] and w["verified"] for w in rows)
    times = [w["time"] for w in rows if w["solved"]]
    ratios = [w["length"] / w["ref"] for w in rows if w["solved"] and np.isfinite(w["ref"])] \
        or [float("nan")]
    to_line = [w["length"] / w["straight"] for w in rows if w["solved"]]
    print(f"plan      thetastar: {solved}/{len(rows)} solved and verified; time median "
          f"{np.median(times):.2f} s, largest {max(times):.2f} s (target: median 2 s); length "
          f"over the reference median {np.median(ratios):.4f}, largest {max(ratios):.4f} "
          f"(target 1.02); over the straight line (a lower bound of the shortest) median "
          f"{np.median(to_line):.4f}, largest {max(to_line):.4f}")
    if reference:
        print(f"plan      reference: {sum(np.isfinite(w['ref']) for w in rows)}/{len(rows)} "
              f"solved, {np.median([w['ref_s'] for w in rows]):.1f} s median")
    if rrt_limit > 0:
        _summary(rows, "rrt", "rrtstar-opt", rrt_limit, 90.0)
    if astar_limit > 0:
        _summary(rows, "astar", "astar", astar_limit)


def _summary(rows: list[dict], key: str, label: str, limit: float,
             target: float | None = None) -> None:
    """The plan step's line for a planner: the pairs solved within ``limit`` (a plan that
    overran it by its last kernel call is not), then the time and the length over the
    straight line of every plan it returned."""
    solved = [w for w in rows if np.isfinite(w[f"{key}_length"])]
    ok = sum(w[f"{key}_s"] <= limit for w in solved)
    times = [w[f"{key}_s"] for w in solved] or [float("nan")]
    ratios = [w[f"{key}_length"] / w["straight"] for w in solved] or [float("nan")]
    aim = f", target {target:g}%" if target is not None else ""
    print(f"plan      {label} within {limit:g} s: {ok}/{len(rows)} solved "
          f"({100.0 * ok / len(rows):.0f}%{aim}); time median {np.median(times):.2f} s, "
          f"largest {max(times):.2f} s; length over the straight line median "
          f"{np.median(ratios):.4f}, largest {max(ratios):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=float, default=1000.0, help="side of the world, metres")
    ap.add_argument("--trees", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spacing", type=float, default=0.2, help="cloud point spacing, metres")
    ap.add_argument("--resolution", type=float, default=0.2)
    ap.add_argument("--margin", type=float, default=5.0,
                    help="free space above the highest point, metres")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "octopilot-scale")
    ap.add_argument("--steps", default="world,convert,read,load,plan")
    ap.add_argument("--pairs", type=int, default=20, help="random pairs to plan")
    ap.add_argument("--rrt-limit", type=float, default=10.0,
                    help="rrtstar-opt's seconds (0: leave it out)")
    ap.add_argument("--astar-limit", type=float, default=30.0,
                    help="astar's seconds (0: leave it out)")
    ap.add_argument("--no-reference", action="store_true",
                    help="leave the slow reference out (it takes about a minute a pair)")
    a = ap.parse_args()
    steps = set(a.steps.split(","))
    out = a.out / f"s{a.size:g}_t{a.trees}_seed{a.seed}"
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine   {os.cpu_count()} cores; world {a.size:g} m square, {a.trees:,} trees, "
          f"seed {a.seed}, in {out}")
    if "world" in steps:
        if (out / "dem.tif").exists() and (out / "trees.laz").exists():
            print("world     (written before; reused)")
        else:
            t0 = time.perf_counter()
            info = write_world(out, a.size, a.trees, a.seed, a.spacing)
            print(f"world     relief {info['relief']:.1f} m, {info['trees']:,} trees, "
                  f"{info['buildings']} buildings, {info['points']:,} cloud points, highest "
                  f"point {info['top']:.1f} m; written in {time.perf_counter() - t0:.0f} s")
        sizes = {p.name: p.stat().st_size / 1e6 for p in (out / "dem.tif", out / "trees.laz")}
        print("files     " + ", ".join(f"{k} {v:.1f} MB" for k, v in sizes.items()))
    if "convert" in steps:
        took, peak, line = convert(out, a.resolution, a.margin)
        print(f"convert   {line}")
        print(f"convert   {took:.1f} s wall (target 120 s), peak {peak / 1e9:.2f} GB resident "
              "(target 8 GB)")
    if "read" in steps:
        read(out / f"world_{a.resolution:g}.bt")
    if "load" in steps:
        load(out / f"world_{a.resolution:g}.bt", a.resolution)
    if "plan" in steps:
        plan(out / f"world_{a.resolution:g}.bt", a.pairs, a.seed, a.rrt_limit,
             not a.no_reference, a.astar_limit)


if __name__ == "__main__":
    main()
