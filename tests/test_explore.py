"""Exploration: the map built in flight, its incremental clearance field, the observed-free
rule, and flights through unseen worlds against ``octopilot sim`` over real MAVLink."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import time

import edt
import numpy as np
import pytest

from octopilot.collision import CollisionChecker, _offset_table
from octopilot.flight.explore import LATTICE_KEEP, Explorer, explore, fly_offline, make_sensor
from octopilot.flight.sim import SimProcess
from octopilot.mapping import LiveMap, MapBuilder, known_free_reach_nb
from octopilot.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from octopilot.planners import PlanStatus, make_planner
from octopilot.planners.thetastar import lattice_joins, lattice_path
from octopilot.sensors import DepthCamera, rotation
from octopilot.testzone import test_zone_map


def _frames(n=30, seed=0):
    truth = test_zone_map(0.1)
    cam = DepthCamera()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        p = np.array([1.5 + 0.1 * i, 2.0 - 0.05 * i, 1.0 + 0.02 * i])
        out.append((p, cam.frame(truth, p, rotation(0.5 * np.sin(i / 4.0), 0.1), seed=rng)))
    return truth, out


def test_incremental_field_equals_a_full_distance_transform():
    """After every frame, the field kept by LiveMap is edt's, capped, in every cell; cells
    turned both ways (occupied and back) on the way."""
    truth, frames = _frames()
    cap = LiveMap.cap_for(0.45, 0.1) + 0.05
    lm = LiveMap(truth.bounds.T.ravel(), 0.1, field_cap=cap, max_range=5.0)
    was_occ = np.zeros(lm.builder.state.size, bool)
    back = 0
    for k, (p, f) in enumerate(frames):
        lm.insert(p, f.points, misses=f.misses)
        occ = lm.builder.state == OCCUPIED
        back += int(np.count_nonzero(was_occ & ~occ))
        was_occ |= occ
        if k % 10 == 9 or k == len(frames) - 1:
            blocked = lm.map.blocked
            assert np.array_equal(blocked.ravel(), occ)
            full = edt.edt((~blocked).view(np.uint8), anisotropy=(0.1,) * 3,
                           black_border=False).astype(np.float32)
            want = np.minimum(full, np.float32(lm.field_cap))
            got = lm.map.clearance_field
            assert np.abs(got - want).max() <= 2e-6
    assert back > 0  # noise freed some cells it had marked: the removal path was exercised


def test_the_field_stays_exact_as_walls_fill_in_and_empty_out():
    """Batches of cells turned occupied and back, as walls fill in (cells whose face
    neighbours are blocked, whose ball passes skip the side nearer those neighbours) and
    empty out, with scattered cells and cells on the grid's faces: after every batch the
    field is edt's, capped, in every cell."""
    rng = np.random.default_rng(1)
    for _ in range(6):
        lm = LiveMap([0, 3.0, 0, 2.5, 0, 2.0], 0.1, field_cap=LiveMap.cap_for(0.45, 0.1))
        shape = lm.builder.shape
        state = lm.builder.state.reshape(shape)
        for _ in range(10):
            lo = rng.integers(0, 12, 3)
            box = np.zeros(shape, bool)
            box[tuple(slice(a, a + int(rng.integers(3, 20))) for a in lo)] = True
            ax, at = int(rng.integers(3)), int(rng.integers(shape[0]))
            slab = np.zeros(shape, bool)
            slab[(slice(None),) * ax + (slice(at % shape[ax], at % shape[ax] + 1),)] = True
            occ = state == OCCUPIED
            freed = occ & ((rng.random(shape) < 0.3) | (box if rng.random() < 0.3 else False))
            target = (occ | (slab & box) | (rng.random(shape) < 0.002)) & ~freed
            flips = np.flatnonzero((target != occ).ravel())
            state[...] = np.where(target, OCCUPIED, FREE)
            lm._update(flips)
            full = edt.edt((~target).view(np.uint8), anisotropy=(0.1,) * 3,
                           black_border=False).astype(np.float32)
            want = np.minimum(full, np.float32(lm.field_cap))
            assert np.abs(lm.map.clearance_field - want).max() <= 2e-6


def test_a_veto_blocks_unknown_cells_until_a_frame_observes_them():
    """Vetoed cells are blocked for planning (the field counts them) while unknown; a frame
    that observes one, free or occupied, gives it back to the map (it was observable after
    all), and the field is edt's again; an observed cell is never vetoed. (Vetoes had held
    whatever was observed: a climb vetoed at a warehouse start closed the way the full map
    takes, seen free from afar later.)"""
    lm = LiveMap([0, 4, -2, 2, 0, 2], 0.1, field_cap=LiveMap.cap_for(0.5, 0.1) + 0.05,
                 max_range=5.0)
    shape = lm.builder.shape

    def flat(lo, hi):
        i0, i1 = np.floor((np.array(lo) - lm.map.origin) / 0.1).astype(int), \
            np.floor((np.array(hi) - lm.map.origin) / 0.1).astype(int)
        ijk = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(i0, i1, strict=True)],
                                   indexing="ij"), axis=-1).reshape(-1, 3)
        return np.ravel_multi_index(tuple(ijk.T), shape)

    def field_is_edt():
        blocked = lm.map.blocked
        full = edt.edt((~blocked).view(np.uint8), anisotropy=(0.1,) * 3,
                       black_border=False).astype(np.float32)
        assert np.abs(lm.map.clearance_field - np.minimum(full, lm.field_cap)).max() <= 2e-6

    crossed, aside = flat((1.8, -0.2, 0.9), (2.2, 0.2, 1.1)), flat((2.0, 1.5, 1.7), (2.3, 1.8, 1.9))
    assert lm.veto(np.concatenate([crossed, aside])) == len(crossed) + len(aside)
    assert lm.map.blocked.ravel()[crossed].all() and lm.map.blocked.ravel()[aside].all()
    field_is_edt()
    # a wall at x = 3.85 seen from (0.5, 0, 1): the rays to its middle cross the first cube
    y, z = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(0.6, 1.4, 33), indexing="ij")
    pts = np.stack([np.full(y.size, 3.85), y.ravel(), z.ravel()], axis=1)
    lm.insert(np.array([0.5, 0.0, 1.0]), pts)
    assert np.all(lm.builder.state[crossed] == FREE)
    assert not lm.map.blocked.ravel()[crossed].any()  # observed: the veto is gone
    assert np.all(lm.builder.state[aside] == UNKNOWN) and lm.map.blocked.ravel()[aside].all()
    field_is_edt()
    assert lm.veto(crossed) == 0  # observed cells are the map's, not vetoed


def test_two_traversals_build_the_same_map_as_one():
    truth, frames = _frames(12, seed=3)
    b1 = MapBuilder(truth.bounds.T.ravel(), 0.1, max_range=5.0, threads=1)
    b2 = MapBuilder(truth.bounds.T.ravel(), 0.1, max_range=5.0, threads=2)
    for p, f in frames:
        r1 = b1.insert(p, f.points, misses=f.misses)
        r2 = b2.insert(p, f.points, misses=f.misses)
        assert r1 == r2
        assert np.array_equal(np.sort(b1.flipped), np.sort(b2.flipped))
    assert np.array_equal(b1.logodds, b2.logodds)
    assert np.array_equal(b1.state, b2.state)


def _reach_brute(state, origin, res, a, b, radius, step):
    """Walk a-b in steps; stop where a cell not FREE within radius + step/2 comes nearer
    than at a (the rule of known_free_reach_nb), by brute force over all cells."""
    idx = np.argwhere(np.ones(state.shape, bool))
    lo = origin + idx * res
    bad = state[tuple(idx.T)] != FREE
    rr = radius + 0.5 * step

    def dist(p):
        d = np.maximum(np.maximum(lo - p, p - (lo + res)), 0.0)
        return np.sqrt((d * d).sum(axis=1))

    d0 = dist(a)
    length = float(np.linalg.norm(b - a))
    s, last = 0.0, 0.0
    while True:
        if s > 0:
            d = dist(a + (b - a) * (s / length))
            stop = bad & (d < rr) & ~((d0 < rr) & (d >= d0 - 1e-12))
            if stop.any():
                return last
        last = s
        if s >= length:
            return length
        s = min(s + step, length)


def test_known_free_reach_matches_brute_force():
    rng = np.random.default_rng(7)
    res = 0.1
    state = np.full((30, 30, 20), FREE, np.uint8)
    state[rng.random(state.shape) < 0.004] = OCCUPIED
    state[rng.random(state.shape) < 0.004] = UNKNOWN
    state[:, :, :2] = UNKNOWN
    origin = np.zeros(3)
    offsets = _offset_table(0.3 / res + 2.0, strict=True)[0]
    for _ in range(25):
        a = rng.uniform([0.5, 0.5, 0.5], [2.5, 2.5, 1.5])
        b = rng.uniform([0.5, 0.5, 0.5], [2.5, 2.5, 1.5])
        path = np.stack([a, b])
        arc = np.array([0.0, float(np.linalg.norm(b - a))])
        got = known_free_reach_nb(state, origin, res, path, arc, 0.0, arc[1], 0.3, offsets)
        want = _reach_brute(state, origin, res, a, b, 0.3, 0.25 * res)
        assert got == pytest.approx(want, abs=1e-9)


def _corridor(tmp_path, *, sealed: bool):
    """A 10 x 4 x 2.4 m corridor, a wall across it at x = 4 with a 1.6 m gap (or none)."""
    boxes = [(-1, 11, -2.2, -2.0, 0, 2.4), (-1, 11, 2.0, 2.2, 0, 2.4),
             (4.0, 4.3, -2.0, -0.4 if not sealed else 2.0, 0, 2.4)]
    if not sealed:
        boxes.append((4.0, 4.3, 1.2, 2.0, 0, 2.4))
    m = OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=[-1, 11, -2.2, 2.2, 0, 2.4])
    path = tmp_path / ("sealed.npz" if sealed else "gap.npz")
    m.save(path)
    return m, path


def _fly(path, truth, start, goal, **kw):
    with SimProcess("--map", str(path), "--start", f"{start[0]},{start[1]},0",
                    speedup=2.0, nav="vision") as sim:
        return explore(truth, start, goal, connect=sim.url, truth_link=sim.truth_url,
                       vision=sim.truth_url, margin=0.05, **kw)


def _kernel_overloads():
    """Every compiled kernel of octopilot's loaded modules and the signatures it holds."""
    from numba.core.registry import CPUDispatcher

    return {f"{name}.{k}": set(v.overloads) for name, mod in list(sys.modules.items())
            if name.startswith("octopilot") for k, v in vars(mod).items()
            if isinstance(v, CPUDispatcher)}


def _watch_kernels(monkeypatch):
    """Snapshots of the kernels after the warm-up and when the flight's result is made."""
    import octopilot.flight.explore as fe

    seen = {}
    warm, result = fe.Explorer.warm_up, fe._result

    def warm_up(self):
        out = warm(self)
        seen["before"] = _kernel_overloads()
        return out

    def make_result(*a, **kw):
        seen["after"] = _kernel_overloads()
        return result(*a, **kw)

    monkeypatch.setattr(fe.Explorer, "warm_up", warm_up)
    monkeypatch.setattr(fe, "_result", make_result)
    return seen


class _Cycle:
    """Cyclic garbage that says when the collector finalised it."""

    def __init__(self, times):
        self.me, self.times = self, times

    def __del__(self):
        self.times.append(time.monotonic())


def _old_garbage(n=2000):
    """``n`` reference cycles in the collector's oldest generation, unreachable from now on:
    only a full collection frees them (as it frees what numba's compiles leave)."""
    times = []
    keep = [_Cycle(times) for _ in range(n)]
    gc.collect()  # they survive into the oldest generation
    del keep
    return times


def _watch_arming(monkeypatch):
    """When the vehicle was armed, and how many objects the collector held frozen then."""
    import octopilot.flight.mission as fm

    seen = {}
    arm = fm._arm_in_offboard

    def arm_in_offboard(*a, **kw):
        st = arm(*a, **kw)
        seen["t_arm"], seen["frozen"] = time.monotonic(), gc.get_freeze_count()
        return st

    monkeypatch.setattr(fm, "_arm_in_offboard", arm_in_offboard)
    return seen


def test_explore_through_a_gap_it_has_never_seen(tmp_path, monkeypatch):
    truth, path = _corridor(tmp_path, sealed=False)
    seen = _watch_kernels(monkeypatch)
    armed = _watch_arming(monkeypatch)
    finalised = _old_garbage()
    res = _fly(path, truth, np.array([0.0, -1.0, 1.0]), np.array([8.0, -1.0, 1.0]),
               map_out=tmp_path / "built.bt")
    # the garbage left before the flight was collected on the ground, not in flight (a full
    # collection after numba's compiles took 0.97 s under the GIL and a CI run met it in
    # flight), and what was alive at arming was frozen out of the collections in flight
    assert len(finalised) == 2000 and max(finalised) < armed["t_arm"]
    assert armed["frozen"] > 1000 and gc.get_freeze_count() == 0
    # no kernel met for the first time in flight: numba compiles under the GIL, and a CI run
    # on a fresh cache had PX4's vision fail safe while the decimation filter compiled
    new = {k: v - seen["before"].get(k, set()) for k, v in seen["after"].items()}
    assert not {k: v for k, v in new.items() if v}
    # the setpoint stream and the vision forwarder never fell silent for long (the sim runs
    # at twice real time: PX4's one-second vision timeout is half a second here)
    assert res.stats["setpoint_gap_max_s"] < 0.25 and res.stats["vision_gap_max_s"] < 0.25
    assert res.status == "reached", res.message
    assert res.replans >= 1  # the wall came into view: the straight plan was replaced
    assert res.truth is not None and res.true_min_clearance >= 0.4
    # the flown track went through the gap (y between -0.4 and 1.2 at the wall)
    at_wall = res.truth[np.abs(res.truth[:, 0] - 4.15) < 0.05]
    assert len(at_wall) and np.all((at_wall[:, 1] > -0.4) & (at_wall[:, 1] < 1.2))
    # the cells the built map calls occupied against the truth: with 2% depth noise at 1
    # sigma and OctoMap's one hit per scan, outliers stand in front of surfaces seen at a
    # grazing angle; measured on this flight and its offline twin: 83-86% within one cell
    # (diagonals included), all but a few within three (one of 15,236 once at sqrt(10))
    built = OccupancyMap.load(tmp_path / "built.bt")
    occ = np.argwhere(built.state == OCCUPIED)
    assert len(occ) > 500
    centres = built.origin + (occ + 0.5) * built.resolution
    t_idx = np.floor((centres - truth.origin) / truth.resolution).astype(int)
    dist = edt.edt((truth.state != OCCUPIED).view(np.uint8), black_border=False)
    d = dist[tuple(np.clip(t_idx, 0, np.array(truth.shape) - 1).T)]
    assert np.mean(d <= np.sqrt(3) + 1e-6) >= 0.8
    assert np.mean(d <= 3.0 + 1e-6) >= 0.999 and d.max() <= 4.0
    assert len(res.frame_ms) == res.frames > 20


def test_explore_ends_stopped_when_the_goal_is_sealed_off(tmp_path):
    truth, path = _corridor(tmp_path, sealed=True)
    res = _fly(path, truth, np.array([0.0, -1.0, 1.0]), np.array([8.0, -1.0, 1.0]),
               log_path=tmp_path / "flight.csv")
    assert res.status == "unreachable", res.message
    assert "goal unreachable" in res.message
    assert res.true_min_clearance >= 0.4
    assert res.truth[:, 0].max() < 4.0 - 0.4  # never went near the wall's far side
    # the explorer's decisions beside the log, a line each: every replan with its search's
    # outcome, and the end with the flight's own message
    events = [json.loads(line)
              for line in (tmp_path / "flight.events.jsonl").read_text().splitlines()]
    plans = [e for e in events if e["kind"] == "plan"]
    assert len(plans) == len(res.replan_ms)
    assert sum(e["adopted"] for e in plans) == len(res.plans)
    # (a vehicle held, or moving on a plan the map blocks ahead, after a search out of time
    # floods first: "cut off", or the graph's path, "lattice path", perhaps kept)
    assert {e["search"] for e in plans} <= {"solved", "no_path", "timeout", "invalid_start",
                                            "invalid_goal", "goal crowded",
                                            "no start: retreat", "error", "cut off",
                                            "lattice path", "lattice path kept"}
    assert sum(e["search"] in ("solved", "lattice path") for e in plans) >= len(res.plans)
    assert [e["t"] for e in events] == sorted(e["t"] for e in events)
    assert events[-1] == {**events[-1], "kind": "end", "status": "unreachable",
                          "message": res.message}
    assert sum(e["kind"] == "end" for e in events) == 1


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "octopilot", "explore", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("extra, words", [
    (["--sensor", "sonar"], "unknown sensor"),
    (["--fov", "0"], "field of view must be positive"),
    (["--range", "-3"], "sensor range must be positive"),
    (["--start", "0,-1.9,1"], "inside an obstacle of the truth"),
    (["--goal", "30,0,1"], "outside the map"),
])
def test_explore_bad_input_is_one_line(tmp_path, extra, words):
    _, path = _corridor(tmp_path, sealed=False)
    args = [str(path), "--start", "0,-1,1", "--goal", "8,-1,1", "--connect",
            "udpin:127.0.0.1:9", "--heartbeat-timeout", "1"]
    for i in range(0, len(extra), 2):
        if extra[i] in args:
            args[args.index(extra[i]) + 1] = extra[i + 1]
        else:
            args += extra[i:i + 2]
    r = _cli(*args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_the_cli_defaults_are_the_explorers():
    """The CLI's parser holds literals (importing the flight stack for every command's parser
    would slow them all); they must stay the explorer's own defaults."""
    from octopilot.cli import build_parser
    from octopilot.flight.explore import DECIMATION

    args = build_parser().parse_args(["explore", "m.bt", "--start", "0,0,1", "--goal", "1,0,1"])
    assert args.decimation == DECIMATION


def test_explorer_rule_holds_on_its_own():
    """Without a vehicle: from a pose, the explorer plans, and its setpoint never advances
    past what its map has observed free (the first look, two frames from the start, maps 5 m
    ahead: it may go about that far, not beyond)."""
    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 3, 0, 3)], resolution=0.1,
                                    bounds=[-1, 12, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (10, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.05, map_range=5.0)
    for _ in range(2):  # FIRST_LOOK
        ex.sense(np.array([0.0, 0.0, 1.0]), rotation(0.0))
    assert ex.replan(0.0)
    prev = ex.setpoint.copy()
    t = 0.0
    for _ in range(600):
        t += 1 / 30
        point, _, _ = ex.advance(t, 1 / 30, prev)
        assert ex.setpoint_gate(point, prev)
        prev = point
    # no frame since the first look: the setpoint stopped inside the observed 5 m
    assert 3.0 < prev[0] < 5.0
    assert ex.v < 0.05


def test_the_vehicles_grid_reaches_past_the_truth_so_a_way_along_its_face_is_observed():
    """The vehicle's grid reaches past the truth's by the planning ball and two cells, and its
    plans may use the truth's whole bounds, as the full-map flight's do: the only way past
    the wall runs between its end and the truth's face. Rays that leave the truth are misses,
    so the cells beyond it are observed free and the flight passes there. (With the grid
    the truth's and the plans inset by the ball, such a warehouse aisle between the shelves
    and the map's face, which the full-map flight takes, was closed to the explorer.)"""
    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 2.0, 0, 3)], resolution=0.1,
                                    bounds=[-1, 12, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (10, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.1, map_range=5.0)
    plan, grid = ex.live.map.bounds, ex.live.builder.bounds
    assert np.allclose(plan[:, :2], truth.bounds[:, :2])
    assert np.all(grid[0] <= plan[0] - 0.6 + 1e-9) and np.all(grid[1] >= plan[1] + 0.6 - 1e-9)
    status, pos = fly_offline(ex, seconds=90.0)
    assert status == "reached", ex.message
    flown = np.vstack(ex.history)
    at_wall = flown[np.abs(flown[:, 0] - 6.15) < 0.1]
    assert len(at_wall) and np.all(at_wall[:, 1] > 2.4)  # beyond the old inset (3 - 0.6)
    # the ball there lay in cells observed free, beyond the truth's face among them
    assert ex._ball_free(at_wall[len(at_wall) // 2])
    assert CollisionChecker(truth, 0.4).clearance(flown).min() >= 0.4


def test_explore_cli_against_the_sim(tmp_path):
    """The command as a user runs it: sealed corridor, exit 1, its summary, the built map,
    the 3D view and the rerun recording written."""
    from octopilot.liveview import entity_paths

    _, path = _corridor(tmp_path, sealed=True)
    rrd = tmp_path / "explore.rrd"
    with SimProcess("--map", str(path), "--start", "0,-1,0", speedup=2.0, nav="vision") as sim:
        r = _cli(str(path), "--start", "0,-1,1", "--goal", "8,-1,1", "--connect", sim.url,
                 "--truth", sim.truth_url, "--vision", sim.truth_url, "--margin", "0.05",
                 "--map-out", str(tmp_path / "built.bt"), "--plot", str(tmp_path / "x.html"),
                 "--rerun-save", str(rrd))
    # the truth, the map as it was built, the plans, the vehicle and both tracks
    assert {"/world/map", "/world/built", "/world/plan", "/world/vehicle", "/world/track",
            "/world/truth"} <= entity_paths(rrd)
    assert r.returncode == 1, r.stdout + r.stderr
    out = r.stdout
    assert "unreachable: goal unreachable" in out
    assert "frame integration (ray casting + map + clearance): median" in out
    assert "true smallest clearance" in out and "WARNING" not in out
    assert (tmp_path / "built.bt").stat().st_size > 1000
    assert "plotly" in (tmp_path / "x.html").read_text()[:200000].lower()


def _fly_to_wall(goal_x):
    """Offline, from (0, 0, 1) to (goal_x, 0, 1) before a wall whose face is at x = 6 m (a
    0.4 m vehicle, margin 0.31 m): the truth, the explorer, its status and end."""
    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 3, 0, 3)], resolution=0.1,
                                    bounds=[-1, 8, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (goal_x, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31)
    return (truth, ex, *fly_offline(ex))


def test_a_goal_nearer_an_obstacle_than_the_planning_radius_ends_unreachable():
    """The goal is clear for the vehicle (0.4 m) but not for its planning radius (0.71 m):
    once the map has seen the wall, no plan can end there; the flight ends "unreachable"
    naming the obstacle, stopped in observed-free space (it had waited short of the goal
    for ever: test zone B and C)."""
    truth, ex, status, pos = _fly_to_wall(5.4)
    assert status == "unreachable", ex.message
    assert "from the goal" in ex.message  # 0.6 m from the wall's face, or a cell or two less
    d = float(ex.message.split("an obstacle ")[1].split(" m")[0])
    assert 0.39 <= d <= 0.6 + 1e-9
    assert ex._ball_free(pos)


def test_the_true_clearance_counts_the_space_past_the_truths_face_as_free():
    """The explorer flies to the truth's faces, and tracking takes the vehicle a little past
    them: the true clearance there is the distance to what the truth holds, as the sim
    (padded by the ball) sees it, not the 0 a checker gives outside its grid."""
    from octopilot.flight.mission import grown_checker

    truth = OccupancyMap.from_boxes([(3, 3.5, -1, 1, 0, 2)], resolution=0.1,
                                    bounds=[0, 4, -1, 1, 0, 2])
    pts = np.array([[3.9, 0.0, 1.0], [3.9, 1.15, 1.0], [4.2, 0.0, 1.0]])
    plain = CollisionChecker(truth, 0.4).clearance(pts)
    assert plain[1] == 0.0 and plain[2] == 0.0  # outside the grid: what the flights read
    got = grown_checker(CollisionChecker(truth, 0.4), pts).clearance(pts)
    assert np.allclose(got, [0.4, np.hypot(0.4, 0.15), 0.7], atol=1e-6)


def test_a_goal_a_built_cell_in_front_of_a_surface_crowds_is_reached_within_a_cell():
    """The goal keeps 0.78 m from the wall in the truth, more than the 0.735 m a plan's end
    keeps; the built map calls the cells in front of the wall's face occupied (depth noise
    lands half the returns there), which leaves the goal 0.68 m from an obstacle. The plan
    then ends at the free point nearest the goal within a cell (the goal tolerance), and the
    flight is reached there; the end keeps the planning radius on the map. (A warehouse
    flight had ended "unreachable" 9 m short of a goal 0.826 m from a shelf, 0.729 m on
    its map.)"""
    truth, ex, status, pos = _fly_to_wall(5.22)
    assert status == "reached", ex.message
    chk = CollisionChecker(ex.live.map, ex.r_search)
    assert not chk.point_free(ex.goal, count=False)  # the built map crowds the goal
    assert chk.point_free(ex.aim, count=False)
    assert 0.0 < float(np.linalg.norm(ex.aim - ex.goal)) <= ex.goal_tolerance + 1e-9
    assert np.allclose(ex.path[-1], ex.aim)
    assert CollisionChecker(truth, 0.4).clearance(np.vstack(ex.history)).min() >= 0.4


def _door_wall():
    """A wall across the whole map (y from -6 to 6 m, up to the truth's top) with a door 1 m
    wide: too narrow for the 0.71 m planning ball of a 0.4 m vehicle with margin 0.31 m."""
    return OccupancyMap.from_boxes([(5, 5.3, -6, -0.5, 0, 3), (5, 5.3, 0.5, 6, 0, 3)],
                                   resolution=0.1, bounds=[-1, 11, -6, 6, 0, 3])


def test_a_goal_the_search_cannot_rule_out_in_time_is_proved_cut_off():
    """The wall observed from end to end: a search that runs out of its time limit without
    exhausting the optimistic map (the unknown beyond the wall is free to it) cannot rule the
    goal out, and the flood fill (CollisionChecker.connectable) proves it cut off: the
    second such replan ends the flight "unreachable", not held for ever (test zone D)."""
    ex = Explorer(_door_wall(), (0, 0, 1), (9, 0, 1), sensor=make_sensor("depth"),
                  radius=0.4, margin=0.31)
    for y in (-5.0, -3.0, -1.0, 1.0, 3.0, 5.0):  # 1.5 m before the wall, its face in view
        for z in (1.0, 2.0):
            ex.sense(np.array([3.5, y, z]), rotation(0.0))
    ex.time_limit = 1e-6  # no search can finish
    assert not ex.checker.connectable(ex.setpoint, ex.goal)
    ex.replan(0.0)
    assert ex.status == "exploring" and ex.timeouts == 1  # one failed plan is not a proof
    ex.replan(1.0)
    assert ex.status == "unreachable" and ex.timeouts == 1, ex.message
    assert "no path for radius 0.71 m" in ex.message
    # what decided it, as the events record it: a search out of time, then (held) no second
    # search: the flood's "no" both times
    plans = [e for e in ex.events if e["kind"] == "plan"]
    assert [(e["search"], e["flood_joins"], e["adopted"]) for e in plans] == \
        [("timeout", False, False), ("cut off", False, False)]
    assert ex.events[-1]["kind"] == "end" and ex.events[-1]["message"] == ex.message


def _looked_at_the_wall(truth: OccupancyMap) -> Explorer:
    """An explorer from (0, 0, 1) to (9, 0, 1) whose map has seen the wall at x = 5 from
    x = 3.5 (every 2 m along it, at two heights), its searches given no time at all."""
    ex = Explorer(truth, (0, 0, 1), (9, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.29)
    for y in (-5.0, -3.0, -1.0, 1.0, 3.0, 5.0):
        for z in (1.0, 2.0):
            ex.sense(np.array([3.5, y, z]), rotation(0.0))
    ex.time_limit = 1e-6
    return ex


def test_a_held_vehicle_whose_searches_run_out_of_time_asks_the_search_graph():
    """A door 1.4 m wide for a 0.69 m planning ball: the flood of connectable passes it
    (the door's middle cells lie 0.7 m from the jambs' cells, centre to centre) but no
    lattice node of thetastar lies in it (their centres keep 0.65 m from the jambs), so the
    search could only exhaust. Held (as on PX4 in test zone D, behind 4.8 s searches), the
    explorer floods the graph with its edges checked after a search out of time, finds no
    path, then asks lattice_joins before the next, longer, search: its "no" twice ends the
    flight; moving, it does not ask (0.08-1.8 s a call would slow every replan) and flies
    on."""
    truth = OccupancyMap.from_boxes([(5, 5.3, -6, -0.6, 0, 3), (5, 5.3, 0.8, 6, 0, 3)],
                                    resolution=0.1, bounds=[-1, 11, -6, 6, 0, 3])
    ex = _looked_at_the_wall(truth)
    assert ex.checker.connectable(ex.setpoint, ex.goal)
    assert not lattice_joins(ex.checker, ex.setpoint, ex.goal)
    full = make_planner("thetastar", ex.checker).solve(ex.setpoint, ex.goal)
    assert full.status is PlanStatus.NO_PATH  # what the "no" stands for
    ex.replan(0.0)
    ex.replan(1.0)
    assert ex.status == "unreachable" and ex.timeouts == 1, ex.message
    plans = [e for e in ex.events if e["kind"] == "plan"]
    assert [(e["search"], e["flood_joins"], e["lattice_joins"]) for e in plans] == \
        [("timeout", True, False), ("cut off", True, False)]
    assert plans[1]["lattice_path"] is False  # the checked flood ran first, and found none
    assert "search_s" not in plans[1]  # the second, longer, search was not run
    moving = _looked_at_the_wall(truth)
    moving.v = 0.5
    moving.replan(0.0)
    moving.replan(1.0)
    assert moving.status == "exploring"
    assert all("lattice_joins" not in e for e in moving.events if e["kind"] == "plan")


def test_a_held_vehicle_whose_search_runs_out_of_time_flies_the_search_graphs_path():
    """A door 2.4 m wide, off the straight line, that the 0.69 m planning ball passes. Held
    (as on PX4 in test zone D, where six 4.8 s searches ran out of time with the graph
    joined), the explorer's next replan after a search out of time asks the graph and,
    joined, floods it breadth first with its edges checked: the path, shortcut and
    polished, is the plan, collision-free on the vehicle's map and ending at the goal; the
    longer search is not run. Moving, it searches as before."""
    truth = OccupancyMap.from_boxes([(5, 5.3, -6, 1.0, 0, 3), (5, 5.3, 3.4, 6, 0, 3)],
                                    resolution=0.1, bounds=[-1, 11, -6, 6, 0, 3])
    ex = _looked_at_the_wall(truth)
    way, _ = lattice_path(ex.checker, ex.setpoint, ex.goal)
    assert way is not None and not ex.checker.segment_free(ex.setpoint, ex.goal, count=False)
    ex.replan(0.0)
    assert ex.timeouts == 1 and not ex.plans  # out of time: no plan yet
    ex.replan(1.0)
    assert ex.status == "exploring" and ex.timeouts == 0, ex.message
    plans = [e for e in ex.events if e["kind"] == "plan"]
    assert [(e["search"], e["adopted"]) for e in plans] == [("timeout", False),
                                                            ("lattice path", True)]
    assert plans[1]["lattice_cells"] > 40 and "search_s" not in plans[1]
    # the path found, the graph's unchecked flood (0.8-1.8 s on PX4) was not run
    assert plans[1]["flood_joins"] and "lattice_joins" not in plans[1]
    p = ex.plans[-1]
    assert ex.checker.segments_free(p[:-1], p[1:], count=False).all()
    assert np.allclose(p[0], ex.setpoint) and np.allclose(p[-1], ex.goal)
    assert len(p) < plans[1]["lattice_cells"] / 4  # straightened
    # the setpoint held at the plan's start (the way waits on the camera): the plan stays,
    # no search, no flood; once the setpoint has moved, or LATTICE_KEEP later, it replans
    ex.replan(2.0)
    assert ex.events[-1]["search"] == "lattice path kept" and len(ex.plans) == 1
    assert ex.replan(1.0 + LATTICE_KEEP + 0.1) is False
    assert ex.events[-1]["search"] == "timeout"
    ex._lattice_since = (3.0, ex.setpoint.copy())
    ex.s = 0.2
    ex.replan(3.5)
    assert ex.events[-1]["search"] != "lattice path kept"
    moving = _looked_at_the_wall(truth)
    moving.v = 0.5
    moving.replan(0.0)
    moving.replan(1.0)
    assert all(e.get("search") == "timeout" for e in moving.events if e["kind"] == "plan")


def test_a_wall_whose_door_the_ball_cannot_pass_ends_the_flight_unreachable():
    """Flown offline with a short time limit: the flight ends "unreachable", on a proof
    whichever way it came. A search that exhausts the optimistic map proves it (the map's
    unseen far ends may leave the flood's superset a way round that no plan fits); a search
    that ran out of time leaves it to the flood."""
    truth = _door_wall()
    assert not CollisionChecker(truth, 0.71).connectable((0, 0, 1), (9, 0, 1))
    ex = Explorer(truth, (0, 0, 1), (9, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31, time_limit=0.02)
    status, pos = fly_offline(ex, seconds=90.0)
    assert status == "unreachable", ex.message
    # after a search out of time, the proof is the cells' flood or thetastar's graph's flood
    # (a vehicle held, or moving on a plan the map blocks ahead, asks it: "cut off")
    last = [e for e in ex.events if e["kind"] == "plan"][-1]
    assert ex.timeouts == 0 or not ex.checker.connectable(ex.setpoint, ex.goal) or (
        last["search"] == "cut off" and last["lattice_joins"] is False)
    assert ex._ball_free(pos) and pos[0] < 5.0 - 0.71


def test_what_keeps_a_plan_from_starting_is_named_as_it_is():
    """The "no plan can start" ending names what is near: an obstacle the map observed,
    else vetoed unknown cells (a forward camera that cannot observe a climb vetoes them; a
    flight on a full-width wall ended calling them "an obstacle 0.729 m away"), else the
    bounds."""
    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 3, 0, 3)], resolution=0.1,
                                    bounds=[-1, 8, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (5, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31)
    keep = ex.checker.radius + ex.checker.tol

    def hold_at(p):
        ex.path = np.array([p, p], dtype=np.float64)
        ex.arc = np.zeros(2)
        ex.s = 0.0

    hold_at((3.0, 0.0, 1.5))  # unknown all round, far from the start's trusted room
    assert ex._what_blocks(keep, 0.7).startswith("the map's bounds")
    shell = np.setdiff1d(ex.live.cells_near_segment(ex.setpoint, ex.setpoint, 0.72),
                         ex.live.cells_near_segment(ex.setpoint, ex.setpoint, 0.6))
    assert ex.live.veto(shell) > 0
    assert not ex.checker.point_free(ex.setpoint, count=False)
    assert ex._what_blocks(keep, 0.6).startswith("unknown cells 0.600 m away")
    ex.sense(np.array([5.0, 0.0, 1.5]), rotation(0.0))  # the wall, 1 m ahead of it
    hold_at((5.4, 0.0, 1.5))
    assert ex._what_blocks(keep, 0.6).startswith("an obstacle 0.600 m away")


def test_the_trusted_room_is_the_layer_of_the_start_not_the_space_above_it():
    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 3, 0, 3)], resolution=0.1,
                                    bounds=[-1, 8, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (5, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31)
    st = ex.live.builder.state.reshape(ex.live.builder.shape)

    def ijk(p):
        return tuple(np.floor((np.asarray(p) - ex.live.map.origin) / 0.1).astype(int))

    assert st[ijk((1.2, 0.0, 1.0))] == FREE  # ahead in the start's layer: on trust
    assert st[ijk((1.2, 0.0, 1.0 + 0.71 + 0.05))] == FREE  # the ball's top as it moves
    assert st[ijk((0.8, 0.0, 2.0))] == UNKNOWN  # above the layer: to be seen, not trusted
    assert st[ijk((0.0, 0.0, 2.5))] == UNKNOWN


def test_the_setpoint_neither_leaps_after_a_stall_nor_feeds_forward_faster_than_it_moves():
    """The feed-forward sent is the speed the setpoint really moves at (held at the edge of
    what is observed free it moves slower than its speed v), and a long gap between calls
    (the caller busy) advances it by at most MAX_STEP seconds' worth."""
    from octopilot.flight.explore import MAX_STEP

    truth = OccupancyMap.from_boxes([(6, 6.3, -3, 3, 0, 3)], resolution=0.1,
                                    bounds=[-1, 12, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (10, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.05, map_range=5.0)
    for _ in range(2):  # FIRST_LOOK
        ex.sense(np.array([0.0, 0.0, 1.0]), rotation(0.0))
    assert ex.replan(0.0)
    prev, t, dt = ex.setpoint.copy(), 0.0, 1 / 30
    for i in range(400):
        t += dt
        gap = 2.0 if i == 60 else dt  # one stall of 2 s
        point, _, vel = ex.advance(t, gap, prev)
        step = float(np.linalg.norm(point - prev))
        assert float(np.linalg.norm(vel)) <= step / min(gap, MAX_STEP) + 1e-9
        if i == 60:
            assert step <= MAX_STEP * ex.speed + 1e-9
        prev = point
    assert prev[0] > 3.0  # it did fly (not held at the start)
    assert float(np.linalg.norm(vel)) < 1e-9  # stopped at the edge of the observed 5 m


def test_a_start_in_a_corridor_narrower_than_the_planning_ball_ends_unreachable():
    """1.2 m between two walls: room for the 0.4 m vehicle, not for its 0.71 m planning
    ball. No plan can start, nothing observed free leads out: "unreachable", not "stuck"
    (test zone C's start lies so)."""
    truth = OccupancyMap.from_boxes([(-1, 8, -3, -0.6, 0, 3), (-1, 8, 0.6, 3, 0, 3)],
                                    resolution=0.1, bounds=[-1, 8, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (6, 0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31)
    status, _ = fly_offline(ex)
    assert status == "unreachable", ex.message
    assert "no plan can start" in ex.message


def test_the_setpoint_leaves_the_start_only_after_a_look_from_there():
    """A pillar inside the trusted room, between the start and the goal: before any frame
    from the start's height the setpoint stays at the start (on PX4 the plan had begun before
    the first frame and flown into the room towards a pillar, clearance 0.30 m); once the
    vehicle has looked, it never comes within its radius of the pillar."""
    truth = OccupancyMap.from_boxes([(0.55, 0.85, 0.25, 0.55, 0, 3)], resolution=0.1,
                                    bounds=[-2, 8, -3, 3, 0, 3])
    ex = Explorer(truth, (0, 0, 1), (6, 1.0, 1), sensor=make_sensor("depth"), radius=0.4,
                  margin=0.31)
    assert ex.trusted_room > 0.8  # the pillar's near face lies inside the trusted room
    for i in range(100):  # two seconds of vehicle time without a frame
        point, _, vel = ex.advance(0.02 * i, 0.02, ex.start)
        assert np.allclose(point, ex.start) and not vel.any()
    fly_offline(ex, seconds=40.0)
    track = np.array(ex.history)
    chk = CollisionChecker(truth, 0.4)
    assert chk.clearance(track).min() >= 0.4
