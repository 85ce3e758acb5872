"""The benchmark runner end to end through the CLI on a tiny real .bt map.

Covers: the JSONL record contract (every field, recomputed metrics, derived seeds), suite.json,
resume after a really killed process (SIGKILL mid-study, plus a half-written last line), the
same records from parallel workers as from one process, and one clear error for bad input.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from octopilot.bench.metrics import sample_path
from octopilot.bench.runner import RECORD_KEYS, BenchError, read_results, run_bench, run_seed
from octopilot.bench.suite import load_suite
from octopilot.collision import CollisionChecker, clearance_naive
from octopilot.errors import SuiteError
from octopilot.occupancy import OccupancyMap

SUITE = """
name = "tiny"
map = "tiny.bt"
radius = 0.3
unknown = "free"
bounds = [0, 4, 0, 3, 0, 2]

[[scenarios]]
id = "wall"
start = [0.5, 0.5, 1]
goal = [3.5, 0.5, 1]
description = "around the end of a wall"

[[scenarios]]
id = "up"
start = [0.5, 2.5, 1]
goal = [3.5, 2.5, 2.5]
bounds = [0, 4, 0, 3, 0, 3]
description = "over the wall, higher bounds"

[[planners]]
name = "rrtstar"
runs = 2
"""

WALL = (1.5, 2.0, 0.0, 2.0, 0.0, 2.0)


@pytest.fixture()
def tiny(tmp_path: Path) -> Path:
    """A folder with a real .bt (one wall) and a suite file using it."""
    m = OccupancyMap.from_boxes([WALL], resolution=0.1, bounds=[0, 4, 0, 3, 0, 2])
    m.save(tmp_path / "tiny.bt")
    (tmp_path / "tiny.toml").write_text(textwrap.dedent(SUITE))
    return tmp_path


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "octopilot", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def check_record(rec: dict, suite) -> None:
    assert tuple(rec) == RECORD_KEYS
    sc = suite.scenario(rec["scenario"])
    assert rec["suite"] == "tiny" and rec["planner"] == "rrtstar"
    assert rec["status"] == "solved", rec["message"]
    assert rec["seed"] == run_seed(5, "rrtstar", sc.id, rec["run"])
    path = np.asarray(rec["path"])
    assert path.shape[1] == 3 and len(path) >= 2
    assert np.allclose(path[0], sc.start) and np.allclose(path[-1], sc.goal)
    assert rec["start"] == sc.start.tolist() and rec["goal"] == sc.goal.tolist()
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert rec["waypoint_dists"] == pytest.approx(seg.tolist())
    assert rec["length"] == pytest.approx(seg.sum())
    assert rec["straight"] == pytest.approx(np.linalg.norm(sc.goal - sc.start))
    assert rec["rel_length"] == pytest.approx(rec["length"] / rec["straight"] - 1)
    d = np.diff(path, axis=0)
    cos = np.einsum("ij,ij->i", d[:-1], d[1:]) / (seg[:-1] * seg[1:])
    assert rec["turn_angles_deg"] == pytest.approx(
        np.degrees(np.arccos(np.clip(cos, -1, 1))).tolist(), abs=1e-4)
    assert rec["time_s"] > 0 and rec["map_queries"] > 0 and rec["iterations"] > 0
    # clearance recomputed by brute force on the scenario's own map
    m = OccupancyMap.from_octomap(suite.map, bounds=sc.bounds)
    brute = float(clearance_naive(m, sample_path(path, 0.025)).min())
    assert rec["min_clearance"] == pytest.approx(brute, abs=1e-6)
    assert rec["min_clearance"] >= 0.3 - 1e-9  # the vehicle never touches the wall
    assert rec["radius"] == 0.3 and isinstance(rec["octopilot_version"], str)
    assert set(rec["machine"]) == {"hostname", "cpu", "cores", "python", "platform"}
    assert rec["options"] == {} and isinstance(rec["timestamp"], str)


def check_report(out: Path, recs: list[dict]) -> None:
    """The report's files exist and its per-scenario medians are the records' medians."""
    assert (out / "report.md").is_file()
    assert (out / "report.html").is_file()
    assert list((out / "figures").glob("*.png"))
    rows = [line for line in (out / "report.md").read_text().splitlines()
            if line.startswith("| wall | rrtstar |")]
    assert rows, "no per-scenario row for wall / rrtstar in report.md"
    header = next(line for line in (out / "report.md").read_text().splitlines()
                  if line.startswith("| scenario | planner |"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    wall = [x for x in recs if x["scenario"] == "wall"]
    for name, key in (("planning time (s)", "time_s"), ("relative length", "rel_length"),
                      ("map queries", "map_queries")):
        shown = float(cells[cols.index(name)])
        assert shown == pytest.approx(float(np.median([x[key] for x in wall])), rel=1e-3), name


def test_bench_cli_end_to_end(tiny):
    out = tiny / "study"
    r = cli("bench", "tiny.toml", "-o", str(out), "--seed", "5", "-q", cwd=tiny)
    assert r.returncode == 0, r.stderr
    assert "4 runs done" in r.stdout
    suite = load_suite(tiny / "tiny.toml")
    recs = read_results(out / "results.jsonl")
    assert sorted((x["scenario"], x["run"]) for x in recs) == [
        ("up", 0), ("up", 1), ("wall", 0), ("wall", 1)]
    for rec in recs:
        check_record(rec, suite)
    # the higher bounds of scenario "up" let the path go over the 2 m wall
    assert max(p[2] for x in recs if x["scenario"] == "up" for p in x["path"]) <= 3.0
    meta = json.loads((out / "suite.json").read_text())
    assert meta["name"] == "tiny" and meta["seed"] == 5 and meta["radius"] == 0.3
    assert meta["map"] == str((tiny / "tiny.bt").resolve())
    assert [s["id"] for s in meta["scenarios"]] == ["wall", "up"]
    assert meta["scenarios"][1]["bounds"] == [0, 4, 0, 3, 0, 3]
    assert meta["planners"][0]["name"] == "rrtstar" and meta["planners"][0]["runs"] == 2
    # the report is written at the end when the report module is there
    try:
        import octopilot.bench.report  # noqa: F401
    except ImportError:
        assert "report unavailable" in r.stderr
    else:
        check_report(out, recs)
    # a second bench into the same folder without --resume is refused, nothing is lost
    r2 = cli("bench", "tiny.toml", "-o", str(out), "-q", "--no-report", cwd=tiny)
    assert r2.returncode == 2
    assert r2.stderr.strip().splitlines() == [
        f"octopilot: error: {out} already holds benchmark results; pass --resume to go on "
        "with them or choose another output folder"]
    assert len(read_results(out / "results.jsonl")) == 4


def test_resume_after_a_killed_run(tiny):
    out = tiny / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "octopilot", "bench", "tiny.toml", "-o", str(out), "--seed", "5",
         "--runs", "5000", "-q", "--no-report"],
        cwd=tiny, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and results.read_bytes().count(b"\n") >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()  # still running: kill it
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = read_results(results)
    assert len(before) >= 3
    assert all(x["scenario"] == "wall" for x in before)  # planner, scenario, run order
    # a kill during a write leaves half a line: resume must drop it and go on
    with results.open("ab") as fh:
        fh.write(b'{"suite": "tiny", "scenario": "wall", "planner": "rrt')
    assert len(read_results(results)) == len(before)

    r = cli("bench", "tiny.toml", "-o", str(out), "--seed", "5", "--runs", "3", "--resume",
            "-q", "--no-report", cwd=tiny)
    assert r.returncode == 0, r.stderr
    recs = read_results(results)
    text = results.read_text()
    assert text.endswith("\n") and "rrt\n" not in text and '"rrt{' not in text
    keys = [(x["scenario"], x["run"]) for x in recs]
    assert len(keys) == len(set(keys))  # no run recorded twice
    assert recs[:len(before)] == before  # the killed study's records are kept as they were
    wanted = {("wall", i) for i in range(3)} | {("up", i) for i in range(3)}
    assert wanted <= set(keys)
    new = recs[len(before):]
    assert {(x["scenario"], x["run"]) for x in new} == wanted - {
        (x["scenario"], x["run"]) for x in before}
    suite = load_suite(tiny / "tiny.toml")
    for rec in new:
        check_record(rec, suite)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_stops_cleanly(tiny, jobs):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) ends the study with
    one line and exit code 130, no worker traceback, and every finished record intact."""
    out = tiny / f"ctrl-c-{jobs}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "octopilot", "bench", "tiny.toml", "-o", str(out), "--runs",
         "5000", "--jobs", jobs, "-q", "--no-report"],
        cwd=tiny, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        # a terminal's Ctrl-C reaches a process that listens: under a background job (CI
        # started with &) SIGINT is inherited ignored, and Python then leaves it ignored
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    results = out / "results.jsonl"
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and results.read_bytes().count(b"\n") >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130
    assert err.decode().strip().splitlines() == ["octopilot: interrupted"]
    recs = read_results(results)
    assert len(recs) >= 2 and results.read_bytes().endswith(b"\n")


def test_parallel_jobs_give_the_same_records(tiny):
    suite = load_suite(tiny / "tiny.toml")
    one = run_bench(suite, tiny / "one", seed=5, jobs=1, progress=False)
    two = run_bench(suite, tiny / "two", seed=5, jobs=2, progress=False)
    assert one.completed == two.completed == 4 and one.total == 4

    def by_key(path):
        return {(x["scenario"], x["run"]): x for x in read_results(path)}

    a, b = by_key(one.results), by_key(two.results)
    assert a.keys() == b.keys()
    for k in a:  # same seed, same path, whichever process ran it
        assert a[k]["seed"] == b[k]["seed"]
        assert np.allclose(a[k]["path"], b[k]["path"])
        assert a[k]["map_queries"] == b[k]["map_queries"]


def test_runs_and_planner_overrides(tiny):
    suite = load_suite(tiny / "tiny.toml")
    res = run_bench(suite, tiny / "o", runs=1, planners=["rrtstar-opt", "rrtstar"], seed=1,
                    progress=False)
    recs = read_results(res.results)
    assert sorted((x["planner"], x["scenario"]) for x in recs) == [
        ("rrtstar", "up"), ("rrtstar", "wall"), ("rrtstar-opt", "up"), ("rrtstar-opt", "wall")]
    # resuming with nothing left to do runs nothing
    again = run_bench(suite, tiny / "o", runs=1, planners=["rrtstar-opt", "rrtstar"], seed=1,
                      resume=True, progress=False)
    assert again.completed == 0 and again.skipped == 4


def test_cannot_resume_another_study(tiny):
    suite = load_suite(tiny / "tiny.toml")
    run_bench(suite, tiny / "o", runs=1, seed=1, progress=False)
    with pytest.raises(BenchError, match="was run with --seed 1, not 2"):
        run_bench(suite, tiny / "o", runs=1, seed=2, resume=True, progress=False)
    other = textwrap.dedent(SUITE).replace("runs = 2", "runs = 2\noptions = { step = 0.5 }")
    (tiny / "other.toml").write_text(other)
    with pytest.raises(BenchError, match="planner rrtstar ran with other settings"):
        run_bench(load_suite(tiny / "other.toml"), tiny / "o", runs=1, seed=1, resume=True,
                  progress=False)
    moved = textwrap.dedent(SUITE).replace("goal = [3.5, 0.5, 1]", "goal = [3.5, 0.6, 1]")
    (tiny / "moved.toml").write_text(moved)
    with pytest.raises(BenchError, match="scenario wall has changed"):
        run_bench(load_suite(tiny / "moved.toml"), tiny / "o", runs=1, seed=1, resume=True,
                  progress=False)
    # starting afresh with a suite that cannot run keeps the earlier records
    bad = textwrap.dedent(SUITE).replace("start = [0.5, 0.5, 1]", "start = [1.6, 0.5, 1]")
    (tiny / "bad.toml").write_text(bad)
    with pytest.raises(SuiteError, match="in collision"):
        run_bench(load_suite(tiny / "bad.toml"), tiny / "o", runs=1, seed=1, overwrite=True,
                  progress=False)
    assert len(read_results(tiny / "o" / "results.jsonl")) == 2
    # resuming with a subset of planners keeps the others in suite.json
    run_bench(suite, tiny / "o", runs=1, planners=["rrtstar-opt"], seed=1, resume=True,
              progress=False)
    meta = json.loads((tiny / "o" / "suite.json").read_text())
    assert [p["name"] for p in meta["planners"]] == ["rrtstar-opt", "rrtstar"]


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('name = "rrtstar"', 'name = "warp-drive"', "unknown planner 'warp-drive'; available:"),
        ("start = [0.5, 0.5, 1]", "start = [1.6, 0.5, 1]",
         "scenario wall: start [1.6, 0.5, 1.0] is in collision for radius 0.3 m"),
        ("runs = 2", "runs = 2\noptions = { step = -1 }", "planner rrtstar:"),
    ],
)
def test_bad_suites_give_one_error_line(tiny, old, new, message):
    (tiny / "bad.toml").write_text(textwrap.dedent(SUITE).replace(old, new))
    r = cli("bench", "bad.toml", "-o", str(tiny / "bad"), "-q", cwd=tiny)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("octopilot: error: ")
    assert message in lines[0]
    assert not (tiny / "bad" / "results.jsonl").exists()


def test_truncated_line_in_the_middle_is_an_error(tmp_path):
    p = tmp_path / "results.jsonl"
    p.write_text('{"a": 1}\n{"b": \n{"c": 3}\n')
    with pytest.raises(BenchError, match="line 2 is not a JSON record"):
        read_results(p)


def test_checker_clearance_agrees_with_metric_on_tiny_map(tiny):
    # guards the brute-force reference used above against a map read the wrong way round
    m = OccupancyMap.from_octomap(tiny / "tiny.bt", bounds=[0, 4, 0, 3, 0, 2])
    chk = CollisionChecker(m, 0.3)
    p = np.array([[1.0, 1.0, 1.0]])
    assert chk.clearance(p)[0] == pytest.approx(0.5, abs=1e-9)
    assert clearance_naive(m, p)[0] == pytest.approx(0.5, abs=1e-9)


TINY_WORLD = """<?xml version="1.0" ?>
<sdf version="1.6"><world name="w">
  <include><name>b1</name><uri>model://tinybox</uri><pose>1 1 0 0 0 0</pose></include>
</world></sdf>
"""
TINY_MODEL = """<?xml version="1.0" ?>
<sdf version="1.6"><model name="tinybox"><static>true</static><link name="l">
  <collision name="c"><pose>0 0 0.5 0 0 0</pose>
    <geometry><box><size>SIZE</size></box></geometry></collision>
</link></model></sdf>
"""


def test_converted_map_cache(tmp_path, monkeypatch):
    pytest.importorskip("octopilot.world.convert", reason="the world converter is not built")
    from octopilot.bench.cache import cache_dir, converted_map

    monkeypatch.delenv("OCTOPILOT_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "octopilot"
    monkeypatch.setenv("OCTOPILOT_CACHE", str(tmp_path / "cache"))
    assert cache_dir() == tmp_path / "cache"

    world = tmp_path / "w" / "tiny.world"
    model = tmp_path / "w" / "models" / "tinybox"
    model.mkdir(parents=True)
    world.write_text(TINY_WORLD)
    (model / "model.sdf").write_text(TINY_MODEL.replace("SIZE", "1 1 1"))
    (model / "model.config").write_text(
        '<?xml version="1.0"?><model><name>t</name><sdf version="1.6">model.sdf</sdf></model>')

    first = converted_map(world, resolution=0.1)
    assert first.parent == tmp_path / "cache" / "maps" and first.suffix == ".bt"
    m = OccupancyMap.from_octomap(first)
    assert m.counts()["occupied"] == 1000  # the 1 m cube found through models/ beside the world
    stamp = first.stat().st_mtime_ns
    assert converted_map(world, resolution=0.1) == first
    assert first.stat().st_mtime_ns == stamp  # served from the cache, not converted again

    # anything the conversion depends on gives another entry
    assert converted_map(world, resolution=0.2) != first
    assert converted_map(world, resolution=0.1, bounds=[0, 2, 0, 2, 0, 1]) != first
    (model / "model.sdf").write_text(TINY_MODEL.replace("SIZE", "0.5 0.5 1"))
    changed_model = converted_map(world, resolution=0.1)
    assert changed_model != first
    # 0.75..1.25 m spans 6 cells of 0.1 m in x and y
    assert OccupancyMap.from_octomap(changed_model).counts()["occupied"] == 6 * 6 * 10
    world.write_text(TINY_WORLD.replace("1 1 0 0 0 0", "2 1 0 0 0 0"))
    assert converted_map(world, resolution=0.1) not in (first, changed_model)
    assert not list((tmp_path / "cache" / "maps").glob("*.part*"))  # no temporary left over


def test_ompl_planner_with_a_time_limit(tiny):
    pytest.importorskip("ompl", reason="OMPL is not installed")
    text = textwrap.dedent(SUITE).replace('name = "rrtstar"\nruns = 2',
                                          'name = "ompl:RRTstar"\nruns = 1\ntime_limit = 0.3')
    (tiny / "ompl.toml").write_text(text)
    res = run_bench(load_suite(tiny / "ompl.toml"), tiny / "o", seed=2, progress=False)
    recs = read_results(res.results)
    assert len(recs) == 2
    for rec in recs:
        assert rec["planner"] == "ompl:RRTstar" and rec["options"] == {"time_limit": 0.3}
        assert rec["status"] == "solved", rec["message"]
        assert isinstance(rec["seed"], int)  # OMPL planners are randomised: seeds derived
        assert rec["min_clearance"] >= 0.3 - 1e-9


def test_demo_planners_and_table():
    from octopilot.cli.demo import demo_planners, summary_table
    from octopilot.planners import available_planners

    names = demo_planners()
    assert set(names) == {n for n in available_planners() if not n.startswith("ompl:")}
    study = [n for n in ("astar", "thetastar", "rrtstar", "rrtstar-opt") if n in names]
    assert names[:len(study)] == study

    def rec(planner, status, t, rel, q, c):
        return {"planner": planner, "status": status, "time_s": t, "rel_length": rel,
                "map_queries": q, "min_clearance": c}

    records = [rec("a", "solved", 1.0, 0.1, 10, 0.5), rec("a", "solved", 3.0, 0.3, 30, 0.7),
               rec("a", "timeout", 9.0, None, 99, None), rec("b", "no_path", 0.5, None, 5, None)]
    lines = summary_table(records, ["a", "b"]).splitlines()
    assert lines[0].split()[:2] == ["planner", "solved"]
    # medians over solved runs only: time 2.0, rel. length 0.2, queries 20, clearance 0.6
    assert lines[2].split() == ["a", "2/3", "2.000", "0.200", "20", "0.600"]
    assert lines[3].split() == ["b", "0/1", "-", "-", "-", "-"]


def test_suite_on_a_real_gazebo_world(tmp_path, monkeypatch, shared_worlds):
    """A suite naming a real world (the maze, models from the shared model folder): converted
    through the cache with the suite's model_paths, planned on, every path clear of the walls."""
    pytest.importorskip("octopilot.world.convert", reason="the world converter is not built")
    monkeypatch.setenv("OCTOPILOT_CACHE", str(tmp_path / "cache"))
    (tmp_path / "maze.toml").write_text(textwrap.dedent(f"""
        name = "maze"
        world = "{shared_worlds / 'maze' / 'maze.world'}"
        model_paths = ["{shared_worlds / 'models'}"]
        resolution = 0.2
        radius = 0.3
        bounds = [-4, 12, -15, 4, 0, 2.5]
        [[scenarios]]
        id = "corridor"
        start = [0, 0, 1]
        goal = [7, -4, 1]
        [[planners]]
        name = "rrtstar-opt"
        runs = 2
    """))
    suite = load_suite(tmp_path / "maze.toml")
    assert suite.model_paths == ((shared_worlds / "models").resolve(),)
    res = run_bench(suite, tmp_path / "o", seed=0, progress=False)
    assert res.map_path.parent == tmp_path / "cache" / "maps"
    m = OccupancyMap.from_octomap(res.map_path)
    assert m.counts()["occupied"] > 1000  # the maze's walls, found through model_paths
    for rec in read_results(res.results):
        assert rec["status"] == "solved", rec["message"]
        assert rec["min_clearance"] >= 0.3 - 1e-9
        assert rec["rel_length"] > 0.01  # the straight line crosses the end of a wall


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    """``octopilot demo``: converts the embedded world, runs the test-zone suite with every
    non-OMPL planner, writes the report, prints the table and where the report is."""
    from octopilot.cli.demo import demo_planners

    env = dict(os.environ, OCTOPILOT_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "octopilot", "demo", "-o", str(out), "-q"],
                       env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    planners = demo_planners()
    recs = read_results(out / "results.jsonl")
    runs = {"rrtstar": 10, "rrtstar-opt": 10}
    assert len(recs) == 6 * sum(runs.get(p, 1) for p in planners)
    assert {x["planner"] for x in recs} == set(planners)
    assert all(x["suite"] == "test-zone" for x in recs)
    solved = [x for x in recs if x["status"] == "solved"]
    for name in planners:  # every planner solves the study's scenarios (nearly) every time
        mine = [x for x in recs if x["planner"] == name]
        ok = [x for x in mine if x["status"] == "solved"]
        assert len(ok) >= 0.9 * len(mine), (name, {x["status"] for x in mine})
    assert all(x["min_clearance"] >= 0.4 - 1e-9 for x in solved)
    lines = r.stdout.splitlines()
    assert lines[0].split()[:2] == ["planner", "solved"]
    assert [line.split()[0] for line in lines[2:2 + len(planners)]] == planners
    assert list((tmp_path / "cache" / "maps").glob("test_zone-0.068m-*.bt"))
    try:
        import octopilot.bench.report  # noqa: F401
    except ImportError:
        assert "report unavailable" in r.stderr
    else:
        assert f"report: {out / 'report.md'}" in r.stdout
        check_report_files = [out / "report.md", out / "report.html"]
        assert all(p.is_file() for p in check_report_files)


def test_progress_bar_shows_runs_elapsed_and_eta(tiny, capsys):
    run_bench(load_suite(tiny / "tiny.toml"), tiny / "o", runs=2, seed=0, progress=True)
    err = capsys.readouterr().err
    assert "tiny: 4/4 runs" in err
    assert "elapsed" in err and "ETA" in err


@pytest.mark.parametrize("line, why", [
    (b'{"scenario": "A", "x": ' + b"9" * 5000 + b"}", "digits"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"scenario": "\xff"}', "utf-8"),
    (b"[1, 2]", "not a JSON object"),
])
def test_unreadable_lines_are_one_bench_error(tmp_path, line, why):
    """What --resume and report read: a line json cannot hold is an error naming the line."""
    p = tmp_path / "results.jsonl"
    p.write_bytes(b'{"scenario": "A"}\n' + line + b"\n")
    with pytest.raises(BenchError, match=rf"line 2 .*{why}") as exc:
        read_results(p)
    assert "\n" not in str(exc.value)


def _obj_box(size: float) -> str:
    """A closed axis-aligned cube of edge ``size`` with a corner at the origin, as OBJ text."""
    v = [(x, y, z) for x in (0, size) for y in (0, size) for z in (0, size)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    return "".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(
        f"f {a} {b} {c}\nf {a} {c} {d}\n" for a, b, c, d in faces)


def test_a_mesh_beside_the_world_is_part_of_the_cache_key(tmp_path, monkeypatch):
    """A mesh named by a relative <uri> (not in a model folder): editing it must convert again."""
    from octopilot.bench.cache import converted_map

    monkeypatch.setenv("OCTOPILOT_CACHE", str(tmp_path / "cache"))
    world = tmp_path / "w" / "mesh.world"
    world.parent.mkdir()
    world.write_text("""<?xml version="1.0" ?><sdf version="1.6"><world name="m">
  <model name="blob"><static>true</static><link name="l"><collision name="c">
    <geometry><mesh><uri>parts/box.obj</uri></mesh></geometry></collision></link></model>
</world></sdf>""")
    (world.parent / "parts").mkdir()
    mesh = world.parent / "parts" / "box.obj"
    mesh.write_text(_obj_box(1.0))
    first = converted_map(world, resolution=0.1)
    assert OccupancyMap.from_octomap(first).counts()["occupied"] == 1000
    mesh.write_text(_obj_box(0.5))
    second = converted_map(world, resolution=0.1)
    assert second != first
    assert OccupancyMap.from_octomap(second).counts()["occupied"] == 125
