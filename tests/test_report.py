"""``octopilot report`` and ``write_report``: a hand-written study in, every file and number out."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from octopilot.bench.metrics import relative_length, turn_angles_deg, waypoint_distances
from octopilot.bench.report import (
    METRICS,
    ReportError,
    load_run,
    median_runs,
    summarize,
    write_report,
)
from octopilot.cli import main
from octopilot.occupancy import OccupancyMap

pytest.importorskip("matplotlib")
pytest.importorskip("plotly")

START, GOAL = [-1.0, 0.0, 1.0], [3.0, 0.0, 1.0]


def _record(scenario: str, planner: str, run: int, status: str, time_s: float,
            path: list[list[float]] | None, queries: int, options: dict | None = None) -> dict:
    p = np.asarray(path or [], dtype=np.float64).reshape(-1, 3)
    solved = status == "solved"
    straight = float(np.linalg.norm(np.subtract(GOAL, START)))
    return {
        "suite": "test-zone", "scenario": scenario, "planner": planner,
        "options": options or {}, "run": run, "seed": 100 + run if "rrt" in planner else None,
        "status": status, "message": "" if solved else "no path: goal unreachable",
        "time_s": time_s,
        "length": float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if solved else None,
        "straight": straight, "rel_length": relative_length(p) if solved else None,
        "turn_angles_deg": turn_angles_deg(p) if solved else [],
        "waypoint_dists": waypoint_distances(p) if solved else [],
        "map_queries": queries, "iterations": 10 * queries, "min_clearance":
            0.45 if solved else None,
        "path": p.tolist(), "start": START, "goal": GOAL, "radius": 0.4,
        "octopilot_version": "0.1.0",
        "machine": {"hostname": "box", "cpu": "test cpu", "cores": 2, "python": "3.11",
                    "platform": "Linux"},
        "timestamp": f"2026-12-13T00:0{run % 10}:00+00:00",
    }


def _around(dy: float) -> list[list[float]]:
    return [START, [0.6, dy, 1.0], [2.4, dy, 1.0], GOAL]


@pytest.fixture
def run_dir(tmp_path) -> Path:
    d = tmp_path / "study"
    d.mkdir()
    m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
                                bounds=[-2, 4, -2, 2, 0, 2])
    map_path = m.save(tmp_path / "map.bt")
    suite = {
        "name": "test-zone", "map": str(map_path), "radius": 0.4, "unknown": "free",
        "bounds": [-2, 4, -2, 2, 0, 2],
        "scenarios": [
            {"id": "A", "start": START, "goal": GOAL, "bounds": [-2, 4, -2, 2, 0, 2],
             "description": "around the block"},
            {"id": "B", "start": START, "goal": GOAL, "bounds": [-2, 4, -2, 2, 0, 1.8],
             "description": "lower ceiling"},
        ],
        "planners": [{"name": "astar", "runs": 1, "options": {}},
                     {"name": "rrtstar", "runs": 4, "options": {}}],
        "seed": 0,
    }
    (d / "suite.json").write_text(json.dumps(suite))
    recs = [
        _record("A", "astar", 0, "solved", 0.5, _around(1.5), 800),
        _record("B", "astar", 0, "solved", 0.7, _around(-1.5), 900),
        # rrtstar on A: four runs, one failed (its 9.9 s must not enter the median)
        _record("A", "rrtstar", 0, "solved", 2.0, _around(1.6), 15000),
        _record("A", "rrtstar", 1, "solved", 3.0, _around(-1.9), 14000),
        _record("A", "rrtstar", 2, "no_path", 9.9, None, 50000),
        _record("A", "rrtstar", 3, "solved", 2.2, _around(1.45), 16000),
        _record("B", "rrtstar", 0, "solved", 2.5, _around(1.7), 20000),
        _record("B", "rrtstar", 1, "timeout", 30.0, None, 90000),
        _record("B", "rrtstar", 2, "solved", 2.7, _around(-1.6), 21000),
        _record("B", "rrtstar", 3, "solved", 2.6, _around(1.8), 22000),
    ]
    with (d / "results.jsonl").open("w") as fh:
        for r in recs:
            fh.write(json.dumps(r) + "\n")
    return d


def _jsonl(d: Path) -> list[dict]:
    return [json.loads(line) for line in (d / "results.jsonl").read_text().splitlines()
            if line.strip()]


def _table(md: str, heading: str) -> tuple[list[str], list[list[str]]]:
    """The first Markdown table after ``heading``: header cells and rows of cells."""
    part = md.split(heading, 1)[1]
    lines = [ln for ln in part.splitlines() if ln.startswith("|")]
    block = []
    for ln in part.splitlines()[1:]:
        if ln.startswith("|"):
            block.append(ln)
        elif block:
            break
    assert block and lines
    cells = [[c.strip() for c in ln.strip("|").split(" | ")] for ln in block]
    return cells[0], cells[2:]


def test_write_report_files(run_dir: Path) -> None:
    out = write_report(run_dir)
    assert out == run_dir / "report.md"
    fig = run_dir / "figures"
    for m in METRICS:
        assert (fig / f"box_{m.key}_all.png").stat().st_size > 1000
        assert (fig / f"box_{m.key}_by_scenario.png").stat().st_size > 1000
    for name in ("success_rate.png", "top_A.png", "top_B.png", "view3d_A.html",
                 "view3d_B.html", "plotly.min.js"):
        assert (fig / name).stat().st_size > 1000, name
    md = out.read_text()
    html = (run_dir / "report.html").read_text()
    # every figure the documents point to exists
    for src in re.findall(r"\]\(([^)]+)\)", md) + re.findall(r'(?:src|href)="([^"]+)"', html):
        assert (run_dir / src).is_file(), src
    assert md.count("![") == 1 + 2 * len(METRICS) + 2  # success, boxes, two top views
    # the 3D view uses the plotly.js beside it (offline), not a CDN
    view = (fig / "view3d_A.html").read_text()
    assert 'src="plotly.min.js"' in view and "cdn.plot.ly" not in view
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["runs"] == 10


def test_medians_in_report_equal_the_jsonl(run_dir: Path) -> None:
    md = write_report(run_dir, views=False).read_text()
    recs = _jsonl(run_dir)
    header, rows = _table(md, "## Medians per scenario")
    row = next(r for r in rows if r[0] == "A" and r[1] == "rrtstar")
    # recomputed from the JSONL: solved runs only
    times = [r["time_s"] for r in recs
             if r["scenario"] == "A" and r["planner"] == "rrtstar" and r["status"] == "solved"]
    assert float(row[header.index("planning time (s)")]) == pytest.approx(np.median(times),
                                                                          rel=5e-4)
    assert np.median(times) == pytest.approx(2.2)  # 9.9 s of the failed run left out
    assert row[header.index("solved")] == "3/4 (75%)"
    angles = [a for r in recs if r["scenario"] == "A" and r["planner"] == "rrtstar"
              for a in r["turn_angles_deg"]]
    assert float(row[header.index("turn angle (deg)")]) == pytest.approx(np.median(angles),
                                                                         rel=5e-4)
    q = [r["map_queries"] for r in recs
         if r["scenario"] == "A" and r["planner"] == "rrtstar" and r["status"] == "solved"]
    assert row[header.index("map queries")] == str(int(np.median(q)))

    header, rows = _table(md, "## Medians over all scenarios")
    row = next(r for r in rows if r[0] == "rrtstar")
    rel = [r["rel_length"] for r in recs if r["planner"] == "rrtstar" and r["status"] == "solved"]
    assert float(row[header.index("relative length")]) == pytest.approx(np.median(rel),
                                                                        rel=5e-4)
    assert row[header.index("solved")] == "6/8 (75%)"


def test_study_medians_beside_ours(run_dir: Path) -> None:
    md = write_report(run_dir, views=False).read_text()
    header, rows = _table(md, "## Test zone: the study's medians beside ours")
    row = next(r for r in rows if r[0] == "A" and r[1] == "RRT*")
    assert row[header.index("ours")] == "rrtstar"
    assert row[header.index("study time s")] == "2.64"
    assert row[header.index("study rel. length")] == "0.011"
    assert float(row[header.index("our time s")]) == pytest.approx(2.2)
    a_star = next(r for r in rows if r[0] == "B" and r[1] == "A*")
    assert a_star[header.index("study time s")] == "4.52"
    assert a_star[header.index("our map queries")] == "900"
    assert not any(r[1] == "RRT* opt." for r in rows)  # no rrtstar-opt in this study


def test_success_rate_table(run_dir: Path) -> None:
    md = write_report(run_dir, views=False).read_text()
    header, rows = _table(md, "## Success rate")
    assert header == ["planner", "A", "B", "all"]
    assert rows[0] == ["astar", "1/1 (100%)", "1/1 (100%)", "2/2 (100%)"]
    assert rows[1] == ["rrtstar", "3/4 (75%)", "3/4 (75%)", "6/8 (75%)"]
    assert "## Runs without a path (2)" in md


def test_median_path_is_a_real_run(run_dir: Path) -> None:
    data = load_run(run_dir)
    med = median_runs(data)
    # solved lengths on A: runs 3 (dy 1.45) < 0 (1.6) < 1 (1.9): the middle one is run 0
    assert med[("A", "rrtstar")]["run"] == 0
    # B: runs 2 (dy 1.6) < 0 (1.7) < 3 (1.8): run 0
    assert med[("B", "rrtstar")]["run"] == 0
    assert med[("A", "astar")]["run"] == 0
    assert ("A", "nothing") not in med


def test_median_path_of_an_even_count_is_the_shorter_middle(tmp_path) -> None:
    d = tmp_path / "even"
    d.mkdir()
    recs = [_record("A", "rrtstar", i, "solved", 1.0, _around(dy), 10)
            for i, dy in enumerate([1.9, 1.5, 1.7, 1.6])]
    recs.append(_record("A", "astar", 0, "no_path", 1.0, None, 10))
    (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    med = median_runs(load_run(d))
    assert med[("A", "rrtstar")]["run"] == 3  # lengths by dy: 1.5, 1.6, 1.7, 1.9
    assert ("A", "astar") not in med  # never solved: nothing to draw


def test_same_planner_with_two_option_sets_is_two_planners(tmp_path) -> None:
    d = tmp_path / "opts"
    d.mkdir()
    recs = [_record("A", "rrtstar", 0, "solved", 1.0, _around(1.5), 10, {"step": 0.7}),
            _record("A", "rrtstar", 0, "solved", 3.0, _around(1.6), 30, {"step": 0.3})]
    (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    data = load_run(d)
    assert set(data.planners) == {"rrtstar (step=0.7)", "rrtstar (step=0.3)"}
    s = {x.planner: x for x in summarize(data) if x.scenario == "A"}
    assert s["rrtstar (step=0.3)"].medians["time_s"] == 3.0
    md = write_report(d).read_text()  # no suite.json: report without map views, with a note
    assert "No suite.json" in md
    assert not (d / "figures" / "top_A.png").exists()


def test_truncated_last_line_is_left_out(run_dir: Path) -> None:
    with (run_dir / "results.jsonl").open("a") as fh:
        fh.write('{"suite": "test-zone", "scenario": "A", "pla')
    md = write_report(run_dir, views=False).read_text()
    assert "incomplete" in md
    assert json.loads((run_dir / "summary.json").read_text())["runs"] == 10


def test_cli_report(run_dir: Path, capsys) -> None:
    rc = main(["report", str(run_dir), "--no-views"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert out == [f"report: {run_dir / 'report.md'} (10 runs; solved: astar 2/2, rrtstar 6/8)"]


@pytest.mark.parametrize("case", ["missing", "not_a_dir", "empty_dir", "empty_file",
                                  "blank_lines", "corrupt_line", "no_planner"])
def test_cli_report_bad_folder_exit_2(tmp_path, capsys, case) -> None:
    d = tmp_path / "d"
    if case == "not_a_dir":
        d.write_text("x")
    elif case != "missing":
        d.mkdir()
    if case == "empty_file":
        (d / "results.jsonl").write_text("")
    elif case == "blank_lines":
        (d / "results.jsonl").write_text("\n\n")
    elif case == "corrupt_line":
        good = json.dumps(_record("A", "astar", 0, "solved", 0.5, _around(1.5), 8))
        (d / "results.jsonl").write_text("{not json\n" + good + "\n")
    elif case == "no_planner":
        (d / "results.jsonl").write_text(json.dumps({"scenario": "A", "status": "solved"})
                                         + "\n")
    rc = main(["report", str(d)])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("octopilot: error: ")
    assert str(d) in err[0]
    with pytest.raises(ReportError if case != "corrupt_line" else Exception):
        load_run(d)


# -- bad fields in a real bench's records: one error line, exit 2, never a traceback ---------------

TINY_SUITE = """
name = "tiny"
map = "tiny.bt"
radius = 0.3
unknown = "free"
bounds = [0, 4, 0, 3, 0, 2]

[[scenarios]]
id = "wall"
start = [0.5, 0.5, 1]
goal = [3.5, 0.5, 1]

[[scenarios]]
id = "up"
start = [0.5, 2.5, 1]
goal = [3.5, 2.5, 2.5]
bounds = [0, 4, 0, 3, 0, 3]

[[planners]]
name = "astar"
runs = 1

# three iterations reach no goal: failed runs, with their null metrics and empty paths
[[planners]]
name = "rrtstar"
runs = 2
max_iterations = 3
"""


@pytest.fixture(scope="module")
def bench_out(tmp_path_factory) -> Path:
    """What ``octopilot bench`` really writes: solved runs (astar) and failed runs (rrtstar)."""
    from octopilot.bench.runner import run_bench
    from octopilot.bench.suite import load_suite

    d = tmp_path_factory.mktemp("bench")
    m = OccupancyMap.from_boxes([(1.5, 2.0, 0.0, 2.0, 0.0, 2.0)], resolution=0.1,
                                bounds=[0, 4, 0, 3, 0, 2])
    m.save(d / "tiny.bt")
    (d / "tiny.toml").write_text(TINY_SUITE)
    run_bench(load_suite(d / "tiny.toml"), d / "out", seed=0, progress=False)
    recs = _jsonl(d / "out")
    assert {r["status"] for r in recs} == {"solved", "timeout"}
    return d / "out"


def _copy(bench_out: Path, dest: Path) -> Path:
    dest.mkdir()
    for name in ("results.jsonl", "suite.json"):
        (dest / name).write_bytes((bench_out / name).read_bytes())
    return dest


def _write(d: Path, recs: list) -> None:
    # json.dumps writes NaN and Infinity as Python's json reads them
    (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


def _one_error(capsys, argv: list[str]) -> str:
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2, cap.out
    assert cap.out == ""
    assert "Traceback" not in cap.err
    err = cap.err.splitlines()
    assert len(err) == 1, cap.err
    assert err[0].startswith("octopilot: error: ")
    return err[0]


def test_real_bench_output_reports(bench_out: Path, tmp_path, capsys) -> None:
    d = _copy(bench_out, tmp_path / "d")
    assert main(["report", str(d)]) == 0
    assert "solved: astar 2/2, rrtstar 0/4" in capsys.readouterr().out
    assert (d / "figures" / "top_wall.png").is_file()


def test_optional_fields_may_be_null_or_absent(bench_out: Path, tmp_path, capsys) -> None:
    d = _copy(bench_out, tmp_path / "d")
    recs = _jsonl(d)
    failed = [r for r in recs if r["status"] != "solved"]
    optional = [k for k in failed[0] if k not in ("scenario", "planner", "status")]
    for k in optional:
        failed[0][k] = None
        del failed[1][k]
    _write(d, recs)
    assert main(["report", str(d), "--no-views"]) == 0, capsys.readouterr().err


SOLVED, FAILED = "solved", "failed"

#: (which record, field, bad value, what the message must say was received)
BAD_FIELDS = [
    (SOLVED, "time_s", "fast", 'the string "fast"'),
    (FAILED, "time_s", "fast", 'the string "fast"'),  # the table of runs without a path
    (SOLVED, "time_s", True, "the boolean true"),
    (SOLVED, "time_s", float("nan"), "got NaN"),
    (SOLVED, "time_s", float("inf"), "got Infinity"),
    (FAILED, "time_s", float("-inf"), "got -Infinity"),
    (SOLVED, "map_queries", "12", 'the string "12"'),
    (SOLVED, "map_queries", 10**400, "got 1000000000"),
    (SOLVED, "min_clearance", 1e200, "got 1e+200"),
    (SOLVED, "iterations", False, "the boolean false"),
    (SOLVED, "length", [1, 2], "a list [1, 2]"),
    (SOLVED, "rel_length", {"x": 1}, 'an object {"x": 1}'),
    (SOLVED, "straight", "3 m", 'the string "3 m"'),
    (SOLVED, "turn_angles_deg", "abc", 'the string "abc"'),
    (SOLVED, "turn_angles_deg", 5, "got 5"),
    (SOLVED, "waypoint_dists", ["x"], 'the string "x"'),
    (SOLVED, "waypoint_dists", [1.0, None], "got null"),
    (SOLVED, "path", 3, "got 3"),
    (SOLVED, "path", [[1, 2], [3, 4]], "a list [1, 2]"),
    (SOLVED, "path", ["ab", "cd"], 'the string "ab"'),
    (SOLVED, "path", [[0, 0, 0], [1, float("nan"), 0]], "got NaN"),
    (FAILED, "path", {"points": []}, "an object"),
    (SOLVED, "start", "origin", 'the string "origin"'),
    (SOLVED, "goal", [1, 2], "a list [1, 2]"),
    (SOLVED, "planner", 7, "got 7"),
    (SOLVED, "planner", "", 'the string ""'),
    (SOLVED, "scenario", {}, "an object {}"),
    (FAILED, "status", None, "got null"),
    (SOLVED, "run", "0", 'the string "0"'),
    (SOLVED, "run", 1.5, "got 1.5"),
    (SOLVED, "options", [1], "a list [1]"),
    (SOLVED, "machine", "box", 'the string "box"'),
    (SOLVED, "message", 404, "got 404"),
    (SOLVED, "timestamp", 1765000000, "got 1765000000"),
    (FAILED, "radius", "0.3", 'the string "0.3"'),
]


@pytest.mark.parametrize(("which", "key", "value", "got"), BAD_FIELDS,
                         ids=[f"{w}-{k}-{v!r}"[:40] for w, k, v, _ in BAD_FIELDS])
def test_bad_field_is_one_error_line(bench_out: Path, tmp_path, capsys, which, key, value,
                                     got) -> None:
    d = _copy(bench_out, tmp_path / "d")
    recs = _jsonl(d)
    i = next(j for j, r in enumerate(recs) if (r["status"] == "solved") == (which == SOLVED))
    if key == "path" and which == SOLVED:
        assert len(recs[i]["path"]) >= 2  # a path the views would draw
    recs[i][key] = value
    _write(d, recs)
    err = _one_error(capsys, ["report", str(d)])
    assert f"{d / 'results.jsonl'}: record {i + 1}: {key}" in err
    assert re.search(rf"record {i + 1}: {key}(\[\d+\])* must be ", err), err
    assert got in err
    with pytest.raises(ReportError):
        load_run(d)


def test_bad_field_message_says_expected_and_received(bench_out: Path, tmp_path,
                                                      capsys) -> None:
    d = _copy(bench_out, tmp_path / "d")
    recs = _jsonl(d)
    i = next(j for j, r in enumerate(recs) if r["status"] == "solved")
    recs[i]["time_s"] = "fast"
    recs[i]["path"][1] = [1.0, "x", 2.0]
    _write(d, recs)
    res = d / "results.jsonl"
    assert _one_error(capsys, ["report", str(d)]) == (
        f'octopilot: error: {res}: record {i + 1}: time_s must be a finite number or null, '
        f'got the string "fast"')
    recs[i]["time_s"] = 1.0
    _write(d, recs)
    assert _one_error(capsys, ["report", str(d)]) == (
        f'octopilot: error: {res}: record {i + 1}: path[1][1] must be a finite number, '
        f'got the string "x"')


def test_record_that_is_a_list_is_one_error_line(bench_out: Path, tmp_path, capsys) -> None:
    d = _copy(bench_out, tmp_path / "d")
    lines = (d / "results.jsonl").read_text().splitlines()
    lines[2] = json.dumps(list(json.loads(lines[2]).values())[:3])
    (d / "results.jsonl").write_text("\n".join(lines) + "\n")
    err = _one_error(capsys, ["report", str(d)])
    assert f"{d / 'results.jsonl'}: line 3 is not a JSON object" in err
    with pytest.raises(ReportError):
        load_run(d)


@pytest.mark.parametrize("line", ['{"time_s": ' + "1" * 5000 + "}", "[" * 100000])
def test_number_past_json_limits_is_one_error_line(bench_out: Path, tmp_path, capsys,
                                                    line) -> None:
    d = _copy(bench_out, tmp_path / "d")
    with (d / "results.jsonl").open("a") as fh:
        fh.write(line + "\n")
    assert str(d / "results.jsonl") in _one_error(capsys, ["report", str(d)])


#: (path of the field in suite.json, bad value, what the message names)
BAD_SUITE = [
    (("planners",), 5, "planners must be a list of JSON objects or null, got 5"),
    (("scenarios",), "AB", 'scenarios must be a list of JSON objects or null, got the string'),
    (("scenarios", 0), ["wall"], 'scenarios[0] must be a JSON object, got a list'),
    (("scenarios", 0, "id"), None, "scenarios[0].id must be a non-empty string, got null"),
    (("scenarios", 0, "start"), [1, 2], "scenarios[0].start must be [x, y, z]"),
    (("scenarios", 1, "bounds"), {"x": [0, 4]}, "scenarios[1].bounds must be 6 finite numbers"),
    (("scenarios", 1, "goal"), [1, 2, float("nan")], "scenarios[1].goal[2] must be a finite"),
    (("bounds",), "0 4 0 3 0 2", "bounds must be 6 finite numbers"),
    (("planners", 0, "name"), 3, "planners[0].name must be a non-empty string, got 3"),
    (("map",), 5, "map must be a string or null, got 5"),
    (("radius",), "0.3", 'radius must be a finite number or null, got the string "0.3"'),
]


@pytest.mark.parametrize(("where", "value", "message"), BAD_SUITE,
                         ids=[".".join(map(str, w)) for w, _, _ in BAD_SUITE])
def test_bad_suite_json_is_one_error_line(bench_out: Path, tmp_path, capsys, where, value,
                                          message) -> None:
    d = _copy(bench_out, tmp_path / "d")
    suite = json.loads((d / "suite.json").read_text())
    obj = suite
    for k in where[:-1]:
        obj = obj[k]
    obj[where[-1]] = value
    (d / "suite.json").write_text(json.dumps(suite))
    err = _one_error(capsys, ["report", str(d)])
    assert err.startswith(f"octopilot: error: {d / 'suite.json'}: ")
    assert message in err


def test_suite_json_that_is_a_list_is_one_error_line(bench_out: Path, tmp_path,
                                                     capsys) -> None:
    d = _copy(bench_out, tmp_path / "d")
    (d / "suite.json").write_text("[1, 2]\n")
    err = _one_error(capsys, ["report", str(d)])
    assert "suite.json: must be a suite JSON object, got a list [1, 2]" in err
