"""Exploration against ``octopilot sim --map TRUTH --nav vision``: flights through unseen
worlds, beside the same flights on the full map.

Worlds (truth maps at 0.1 m): the test zone (scenarios A-F, F on its 5 m-tall bounds), the
shared maze and warehouse worlds (``OCTOPILOT_SHARED_WORLDS``, default ``../shared/worlds``),
each with 10 seeded random start/goal pairs (both ends at least 5 m apart and 0.6 m clear,
1-2.5 m above the floor). A 0.4 m vehicle at 1 m/s, depth camera (424 x 240, 87 x 58 deg,
2% noise, explore's 4 x 4 decimation filter and 5 m map range), margin ``auto`` (explore's
default: the tracking budget the vehicle's reported accuracy implies at that speed, 0.31 m on
the sim with vision at 1 m/s; ``--margin M`` for another), from an empty map, sim at real
time (``--speedup``).

Per flight, in its own sim process:
- **full map**: thetastar on the truth for radius + the explore flight's margin, flown with
  ``fly_path`` (what ``octopilot fly`` runs, vision as position source, no margin check: the
  sim's controller); a pair with no such path counts as "no path" on the full map;
- **explore**: :func:`octopilot.flight.explore.explore` with the same sim and vehicle.

Printed: each flight's outcome, flight times and their ratio, replans, the true smallest
clearance, and whether the truth grown by a cell (:func:`grown_has_path`) has a path; then the
success rate (as the issue counts it, and with the built map's one-cell allowance), the
median time ratio, the median and 95th percentile of frame integration (ray casting + map
update + clearance update) and the median replanning time, OctoMap's own
``insertPointCloud`` on one frame beside ours, and how many of the built maps' occupied
cells lie within one cell of an occupied truth cell.

Results go to ``--out`` (JSON lines, one per flight) as they come; a second run resumes.

``--px4 SCENARIO`` instead flies one test-zone scenario against the real PX4 (SIH, in
``../shared/px4-sitl``), EKF2 on external vision (SIH's ground truth fed back, as ``fly
--vision``), margin ``auto`` (PX4's tracking budget), and prints the same figures; SIH knows
no obstacles, so the clearance is the truth track's against the truth map.

``--sensor lidar`` flies the same cases with the spinning lidar (16 beams, +-15 deg, 30 m,
10 Hz) instead of the depth camera.

Run: ``python benchmarks/bench_explore.py [--worlds testzone,maze,warehouse] [--pairs 10]
[--out DIR] [--speedup 1] [--px4 A] [--sensor depth|lidar]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import edt
import numpy as np
from tqdm import tqdm

from octopilot.collision import CollisionChecker
from octopilot.errors import OctopilotError
from octopilot.flight import fly_path, plan_for_flight
from octopilot.flight.explore import MAP_RANGE, explore
from octopilot.flight.sim import SimProcess
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.testzone import SCENARIOS, STUDY_BOUNDS, STUDY_BOUNDS_F, test_zone_map

RADIUS, SPEED, RES = 0.4, 1.0, 0.1


def shared_worlds() -> Path:
    return Path(os.environ.get("OCTOPILOT_SHARED_WORLDS",
                               Path(__file__).resolve().parents[2] / "shared" / "worlds"))


def truth_maps(names: list[str], tmp: Path) -> dict[str, tuple[OccupancyMap, Path]]:
    from octopilot.world.convert import world_to_map

    out = {}
    for name in names:
        if name == "testzone":
            for tag, b in (("testzone", STUDY_BOUNDS), ("testzone-F", STUDY_BOUNDS_F)):
                m = test_zone_map(RES, bounds=b)
                p = tmp / f"{tag}.npz"
                m.save(p)
                out[tag] = (m, p)
        else:
            world = shared_worlds() / name / f"{name}.world"
            m = world_to_map(world, resolution=RES, model_paths=[shared_worlds() / "models"],
                             env={}).map
            p = tmp / f"{name}.npz"
            m.save(p)
            out[name] = (m, p)
    return out


def support(m: OccupancyMap, p: np.ndarray) -> float:
    """World z of the surface below ``p`` the vehicle stands on (a floor slab, or z = 0)."""
    from octopilot.flight._model import support_height_py

    return float(support_height_py(m, float(p[0]), float(p[1]), float(p[2]), 0.0))


def random_pairs(m: OccupancyMap, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    chk = CollisionChecker(m, RADIUS)
    rng = np.random.default_rng(seed)
    lo, hi = m.bounds[0].copy(), m.bounds[1].copy()
    lo[2], hi[2] = 1.0, min(2.5, hi[2] - 0.7)
    pts = []
    while len(pts) < 4000:
        p = rng.uniform(lo, hi)
        p[0:2] = rng.uniform(lo[0:2] + 0.7, hi[0:2] - 0.7)
        if chk.point_free(p, count=False) and chk.clearance(p[None])[0] >= 0.6:
            # the ground below must be free too: the vehicle takes off there
            ground = support(m, p)
            col = np.linspace([p[0], p[1], ground + RADIUS + 0.05], p, 8)
            if chk.points_free(col, count=False).all():
                pts.append(p)
    pairs = []
    i = 0
    while len(pairs) < n and i < len(pts) - 1:
        a, b = pts[i], pts[i + 1]
        i += 2
        if np.linalg.norm(b - a) >= 5.0:
            pairs.append((a, b))
    return pairs


def cases(maps: dict, n_pairs: int) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    out = []
    for tag, (m, _) in maps.items():
        if tag == "testzone":
            out += [(tag, k, np.array(s.start, float), np.array(s.goal, float))
                    for k, s in SCENARIOS.items() if k != "F"]
        elif tag == "testzone-F":
            s = SCENARIOS["F"]
            out.append((tag, "F", np.array(s.start, float), np.array(s.goal, float)))
        else:
            out += [(tag, f"pair{i}", a, b)
                    for i, (a, b) in enumerate(random_pairs(m, n_pairs, seed=11))]
    return out


def flight_bounds(m: OccupancyMap, start, goal, margin: float) -> np.ndarray:
    """The full-map flight's plan bounds (2, 3): the truth's, with explore's ceiling (1.5 m
    above the higher end) and floor (the ground below the start plus radius and margin)."""
    b = m.bounds.copy()
    b[1, 2] = min(b[1, 2], max(start[2], goal[2]) + 1.5)
    b[0, 2] = min(max(b[0, 2], support(m, start) + RADIUS + margin), start[2], goal[2])
    return b


def fly_full(m: OccupancyMap, path: Path, start, goal, speedup: float, margin: float) -> dict:
    b = flight_bounds(m, start, goal, margin)
    res, kept = plan_for_flight(m.cropped(b.T.ravel()), RADIUS, start, goal, margin=margin,
                                seed=0)
    if not res or kept < margin - 1e-9:
        return {"full": "no path", "full_time": None}
    chk = CollisionChecker(m, RADIUS)
    o = np.array([start[0], start[1], support(m, start)])
    with SimProcess("--map", str(path), "--start", f"{o[0]},{o[1]},{o[2]}",
                    speedup=speedup, nav="vision") as sim:
        fr = fly_path(res.path, chk, connect=sim.url, truth=sim.truth_url,
                      vision=sim.truth_url, speed=SPEED, margin=None, origin=o)
    return {"full": "flown", "full_time": fr.flight_time_s,
            "full_length": float(res.length), "full_clearance": fr.true_min_clearance}


def grown_has_path(m: OccupancyMap, start, goal, margin: float) -> bool:
    """Whether the truth with every occupied cell grown by its six face neighbours still has
    a path for radius + margin (the full-map flight's bounds): the map the issue's own target
    lets the vehicle build (every occupied cell within one cell of the truth) may be this
    one, so a way that needs every surface cell exactly where it is cannot be asked of it.
    A depth return from a surface on a cell face lands in the cell in front of it whenever
    its noise is negative: offline, half the occupied cells of warehouse flights' maps lay one
    cell in front of the truth."""
    from scipy import ndimage

    grown = ndimage.binary_dilation(m.state == OCCUPIED,
                                    structure=ndimage.generate_binary_structure(3, 1))
    st = m.state.copy()
    st[grown] = OCCUPIED
    mg = OccupancyMap(st, resolution=m.resolution, origin_key=m.origin_key,
                      bounds=m.bounds.T.ravel(), unknown="free")
    b = flight_bounds(m, start, goal, margin)
    try:
        res, kept = plan_for_flight(mg.cropped(b.T.ravel()), RADIUS, start, goal,
                                    margin=margin, seed=0)
    except OctopilotError:
        return False
    return bool(res) and kept >= margin - 1e-9


def fly_explore(m: OccupancyMap, path: Path, start, goal, speedup: float,
                out_bt: Path, margin: float | str, sensor: str = "depth") -> dict:
    o = np.array([start[0], start[1], support(m, start)])
    with SimProcess("--map", str(path), "--start", f"{o[0]},{o[1]},{o[2]}",
                    speedup=speedup, nav="vision") as sim:
        r = explore(m, start, goal, connect=sim.url, truth_link=sim.truth_url,
                    vision=sim.truth_url, radius=RADIUS, speed=SPEED, margin=margin,
                    map_out=out_bt, origin=o, log_path=out_bt.with_suffix(".csv"),
                    sensor=sensor)
    built = r.built_map
    occ = np.argwhere(built.state == OCCUPIED)
    c = built.origin + (occ + 0.5) * built.resolution
    ti = np.clip(np.floor((c - m.origin) / m.resolution).astype(int), 0,
                 np.array(m.shape) - 1)
    dist = edt.edt((m.state != OCCUPIED).view(np.uint8), black_border=False)
    d = dist[tuple(ti.T)] if len(occ) else np.zeros(0)
    return {"explore": r.status, "message": r.message, "margin": r.stats["margin"],
            "explore_time": r.flight_time_s,
            "explore_length": r.path_length, "replans": r.replans,
            "explore_clearance": r.true_min_clearance,
            "landing_clearance": r.stats.get("landing_min_clearance"), "frames": r.frames,
            "frame_rate": r.frame_rate, "frame_ms": r.frame_ms[:, 2].round(2).tolist(),
            "cast_ms": r.frame_ms[:, 0].round(2).tolist(),
            "replan_ms": r.replan_ms.round(2).tolist(), "occupied": int(len(occ)),
            "within_one": int(np.count_nonzero(d <= np.sqrt(3) + 1e-6)),
            "within_two": int(np.count_nonzero(d <= 2 * np.sqrt(3) + 1e-6)),
            "setpoint_gap": r.stats.get("setpoint_gap_max_s"),
            "vision_gap": r.stats.get("vision_gap_max_s")}


def octomap_frame_time(m: OccupancyMap, decimation: int = 1) -> float | None:
    """Seconds octomap-python's insertPointCloud takes for one depth frame at 0.1 m, its
    returns cut at explore's map range (``MAP_RANGE``): the raw 424 x 240 frame, or the frame
    through explore's decimation filter (``decimation``: what explore itself maps)."""
    try:
        import octomap
    except ImportError:
        return None
    from octopilot.sensors import DepthCamera, rotation

    f = DepthCamera(decimation=decimation).frame(m, [0.0, 0.0, 1.0], rotation(0.6), seed=0)
    tree = octomap.OcTree(RES)
    t0 = time.perf_counter()
    tree.insertPointCloud(f.points.astype(np.float64), np.array([0.0, 0.0, 1.0]),
                          maxrange=MAP_RANGE)
    return time.perf_counter() - t0


def fly_px4(scenario: str, out: Path) -> None:
    """One explore flight of a test-zone scenario on PX4 SITL with vision (see the module)."""
    import shutil
    import tempfile

    from _px4_flights import vision_template
    from octopilot.flight.sitl import PX4SITL, find_px4_sitl

    root = find_px4_sitl(Path(__file__).resolve().parents[2] / "shared" / "px4-sitl")
    if root is None:
        raise SystemExit("no PX4 SITL found (../shared/px4-sitl)")
    sc = SCENARIOS[scenario]
    m = test_zone_map(RES, bounds=sc.bounds)
    bson = vision_template(root, out / "px4-vision-template", 4)
    work = Path(tempfile.mkdtemp(prefix="bench-explore-px4-"))
    shutil.copy(bson, work / "parameters.bson")
    sitl = PX4SITL(root, 4, work)
    try:  # set up for vision, PX4 is ready only once the vision feed runs: no waiting
        sitl.start(wait_ready=False)
        s, g = np.array(sc.start, float), np.array(sc.goal, float)
        r = explore(m, s, g, connect=sitl.offboard_url, truth_link=sitl.truth_url,
                    vision=sitl.truth_url, radius=RADIUS, speed=SPEED, margin="auto",
                    map_out=out / f"px4-{scenario}.bt", log_path=out / f"px4-{scenario}.csv",
                    progress=lambda line: print(line, flush=True))
    finally:
        sitl.stop()
    fm = r.frame_ms[:, 2]
    print(f"PX4 SITL (SIH, vision), scenario {scenario}: {r.status} ({r.message}); flight "
          f"{r.flight_time_s:.1f} s, {r.path_length:.2f} m flown, {r.replans} replans, margin "
          f"{r.stats['margin']:.3f} m, true smallest clearance {r.true_min_clearance:.3f} m "
          f"(radius {RADIUS}), frames {r.frames} ({r.frame_rate:.1f} Hz), integration median "
          f"{np.median(fm):.1f} ms, replanning median {np.median(r.replan_ms):.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", default="testzone,maze,warehouse")
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--out", default="bench_explore_out")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--px4", metavar="SCENARIO", default=None)
    ap.add_argument("--margin", default="auto", help="explore's margin: auto or metres")
    ap.add_argument("--sensor", default="depth", choices=("depth", "lidar"),
                    help="explore's sensor (the issue's defaults for each)")
    args = ap.parse_args()
    margin = args.margin if args.margin == "auto" else float(args.margin)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.px4:
        fly_px4(args.px4, out)
        return
    rec_path = out / "flights.jsonl"
    done = {}
    if rec_path.exists():
        for line in rec_path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a half-written last line: run it again
            done[(r["world"], r["case"])] = r
    maps = truth_maps(args.worlds.split(","), out)
    todo = cases(maps, args.pairs)
    with rec_path.open("a") as fh:
        for world, case, s, g in tqdm(todo, desc="flights", unit="flight"):
            if (world, case) in done:
                continue
            m, p = maps[world]
            rec = {"world": world, "case": case, "start": s.tolist(), "goal": g.tolist()}
            try:
                rec.update(fly_explore(m, p, s, g, args.speedup, out / f"{world}-{case}.bt",
                                       margin, args.sensor))
            except OctopilotError as exc:
                rec.update({"explore": "failed", "message": str(exc)})
            # the full-map flight plans with the margin the explore flight used
            full_margin = rec.get("margin", 0.31 if margin == "auto" else margin)
            try:
                rec.update(fly_full(m, p, s, g, args.speedup, full_margin))
            except OctopilotError as exc:
                rec.update({"full": "failed", "full_error": str(exc), "full_time": None})
            rec["full_grown"] = "path" if grown_has_path(m, s, g, full_margin) else "no path"
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            done[(world, case)] = rec
    report(list(done.values()), maps, args.sensor)


def report(recs: list[dict], maps: dict, sensor: str = "depth") -> None:
    print(f"\n{'world':11s} {'case':6s} {'full map':>9s} {'grown':>7s} {'explore':>12s} "
          f"{'ratio':>6s} {'replans':>7s} {'clear':>6s} {'Hz':>5s}  message")
    ratios, ok, n_ok_target, n_ok_grown = [], 0, 0, 0
    frames, casts, replans = [], [], []
    occ = one = two = 0
    for r in recs:
        ft, et = r.get("full_time"), r.get("explore_time")
        ratio = et / ft if ft and et and r.get("explore") == "reached" else None
        if ratio is not None:
            ratios.append(ratio)
        good = (r.get("explore") == "reached") or (
            r.get("explore") == "unreachable" and r.get("full") == "no path")
        n_ok_target += good
        n_ok_grown += (r.get("explore") == "reached") or (
            r.get("explore") == "unreachable" and r.get("full_grown") == "no path")
        ok += r.get("explore") == "reached"
        frames += r.get("frame_ms", [])
        casts += r.get("cast_ms", [])
        replans += r.get("replan_ms", [])
        occ += r.get("occupied", 0)
        one += r.get("within_one", 0)
        two += r.get("within_two", 0)
        full = f"{ft:7.1f} s" if ft else f"{r.get('full', '?'):>9s}"
        ex = f"{r.get('explore', '?')[:5]} {et:5.1f}" if et else f"{r.get('explore', '?'):>12s}"
        grown = r.get("full_grown", "?")
        print(f"{r['world']:11s} {r['case']:6s} {full:>9s} {grown:>7s} {ex:>12s} "
              f"{ratio if ratio else float('nan'):6.2f} {r.get('replans', 0):7d} "
              f"{r.get('explore_clearance', float('nan')):6.3f} "
              f"{r.get('frame_rate', float('nan')):5.1f}  {r.get('message', '')[:70]}")
    n = len(recs)
    clear = [r.get("explore_clearance", np.nan) for r in recs]
    print(f"\nflights {n}: reached {ok}; as the target asks (reached, or unreachable where the "
          f"full map has no path either) {n_ok_target}/{n}; with the built map's one-cell "
          f"allowance (unreachable where the truth grown by a cell has no path either) "
          f"{n_ok_grown}/{n}")
    print(f"true smallest clearance over all explore flights: {np.nanmin(clear):.3f} m "
          f"(radius {RADIUS} m)")
    if ratios:
        print(f"flight time explore / full map: median {np.median(ratios):.2f}x (target "
              f"<= 1.5x), max {max(ratios):.2f}x over {len(ratios)} reached flights")
    if frames:
        print(f"frame integration (cast + map + clearance): median {np.median(frames):.1f} ms "
              f"(target < 30), 95th percentile {np.percentile(frames, 95):.1f} ms (target < 60)"
              f"; ray casting alone median {np.median(casts):.1f} ms")
    if replans:
        print(f"replanning: median {np.median(replans):.1f} ms (target < 50), 95th "
              f"percentile {np.percentile(replans, 95):.1f} ms, over {len(replans)} plans")
    gaps = [(r["setpoint_gap"], r["vision_gap"]) for r in recs
            if r.get("setpoint_gap") is not None]
    if gaps:
        g = np.array(gaps, dtype=np.float64)
        print(f"longest silences in flight (PX4 fails safe after 1 s): setpoint stream "
              f"{np.nanmax(g[:, 0]):.3f} s, vision forwarder {np.nanmax(g[:, 1]):.3f} s")
    tz = maps.get("testzone", next(iter(maps.values())))[0]
    from octopilot.flight.explore import DECIMATION

    if sensor != "depth":
        frames = []  # OctoMap's time is for a depth frame

    t_raw, t_dec = octomap_frame_time(tz), octomap_frame_time(tz, DECIMATION)
    if t_raw is not None and t_dec is not None and frames:
        print(f"octomap-python insertPointCloud at {RES} m, returns cut at {MAP_RANGE:g} m: "
              f"the raw 424x240 frame {1e3 * t_raw:.0f} ms, the "
              f"{DECIMATION}x{DECIMATION}-decimated frame explore maps {1e3 * t_dec:.1f} ms "
              f"(our whole frame, casting included: "
              f"{np.median(frames):.1f} ms median)")
    if occ:
        print(f"built maps: {occ} occupied cells, {occ - one} beyond one cell of an occupied "
              f"truth cell ({100 * one / occ:.3f}% within one), {occ - two} beyond two")


if __name__ == "__main__":
    main()
