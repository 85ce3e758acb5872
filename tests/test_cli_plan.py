"""``octopilot plan`` end to end: real .bt files (ours, octomap-python's), JSON, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from octopilot.cli import main
from octopilot.cli.plan import result_to_json, write_result_json
from octopilot.collision import CollisionChecker
from octopilot.occupancy import OccupancyMap
from octopilot.planners import available_planners, make_planner

RES = 0.1
WALL = (1.0, 2.0, -1.0, 1.0, 0.0, 2.0)  # a block in the way, passable around its ends
BOUNDS = "-2,4,-2,2,0,2"
START, GOAL = "-1,0,1", "3,0,1"
#: the installed console script, beside the interpreter running the tests (the venv's bin)
OCTOPILOT = Path(sys.executable).with_name("octopilot")


def _pick_planner() -> tuple[str, list[str]]:
    """A registered planner for these tests (grid planners preferred: deterministic and quick)."""
    names = available_planners()
    for name in ("thetastar", "astar"):
        if name in names:
            return name, []
    if not names:
        pytest.skip("no planner registered")
    # sampling planners: a fixed seed and a short budget keep the test quick
    return names[-1], ["--seed", "3", "--time-limit", "0.5"]


@pytest.fixture(scope="module")
def planner() -> tuple[str, list[str]]:
    return _pick_planner()


@pytest.fixture(scope="module")
def maps(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("maps")
    m = OccupancyMap.from_boxes([WALL], resolution=RES, bounds=[-2, 4, -2, 2, 0, 2])
    out = {"ours": m.save(d / "ours.bt"), "npz": m.save(d / "ours.npz")}

    # the same block written by OctoMap itself, occupied cells only (the rest is unknown)
    import octomap

    tree = octomap.OcTree(RES)
    ix, iy, iz = np.meshgrid(np.arange(10, 20), np.arange(-10, 10), np.arange(0, 20),
                             indexing="ij")
    centres = (np.stack([ix, iy, iz], axis=-1).reshape(-1, 3) + 0.5) * RES
    for c in centres:
        tree.updateNode(c, True)
    tree.updateInnerOccupancy()
    assert tree.writeBinary(str(d / "octomap.bt").encode())
    out["octomap"] = d / "octomap.bt"
    assert tree.write(str(d / "octomap.ot").encode())  # the full (.ot) format too
    out["octomap_ot"] = d / "octomap.ot"

    # a goal sealed in a hollow box: reachable by no planner
    box = [(2.0, 3.6, -0.8, 0.8, 0.0, 0.2), (2.0, 3.6, -0.8, 0.8, 1.8, 2.0),
           (2.0, 2.2, -0.8, 0.8, 0.0, 2.0), (3.4, 3.6, -0.8, 0.8, 0.0, 2.0),
           (2.0, 3.6, -0.8, -0.6, 0.0, 2.0), (2.0, 3.6, 0.6, 0.8, 0.0, 2.0)]
    sealed = OccupancyMap.from_boxes(box, resolution=RES, bounds=[-2, 4, -2, 2, 0, 2])
    out["sealed"] = sealed.save(d / "sealed.bt")
    return out


def _run(capsys, *argv: str) -> tuple[int, list[str], list[str]]:
    rc = main(["plan", *argv])
    cap = capsys.readouterr()
    return rc, cap.out.splitlines(), cap.err.splitlines()


def _check_path_json(path_json: Path, map_path: Path, bounds: str | None) -> dict:
    data = json.loads(path_json.read_text())
    for key in ("status", "planner", "path", "length", "time_s", "map_queries", "seed", "radius"):
        assert key in data
    assert data["status"] == "solved"
    p = np.asarray(data["path"], float)
    assert p.ndim == 2 and p.shape[1] == 3 and len(p) >= 3  # the block is in the way
    assert p[0].tolist() == [-1.0, 0.0, 1.0] and p[-1].tolist() == [3.0, 0.0, 1.0]
    assert data["length"] == pytest.approx(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    assert data["length"] > 4.0
    assert data["radius"] == 0.4 and data["map_queries"] > 0
    # the path really clears the block by the radius on the map read back independently
    b = [float(v) for v in bounds.split(",")] if bounds else None
    chk = CollisionChecker(OccupancyMap.load(map_path, bounds=b), 0.4)
    assert chk.segments_free(p[:-1], p[1:], count=False).all()
    return data


@pytest.mark.parametrize("which", ["ours", "octomap", "octomap_ot", "npz"])
def test_plan_solves_and_writes_json(capsys, tmp_path, maps, planner, which) -> None:
    name, extra = planner
    out = tmp_path / "p.json"
    rc, lines, err = _run(capsys, str(maps[which]), "--start", START, "--goal", GOAL,
                          "--planner", name, "--bounds", BOUNDS, "-o", str(out), *extra)
    assert rc == 0, err
    assert len(lines) == 1 and lines[0].startswith(f"{name}: solved, length ")
    data = _check_path_json(out, maps[which], BOUNDS)
    assert data["planner"] == name
    if extra:
        assert data["seed"] == 3


def test_plan_default_bounds_from_the_tree(capsys, tmp_path, maps, planner) -> None:
    # our .bt stores free cells too, so the tree's extent is the whole planning box
    name, extra = planner
    out = tmp_path / "p.json"
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                      "--planner", name, "-o", str(out), *extra)
    assert rc == 0, err
    _check_path_json(out, maps["ours"], None)


def test_plan_draws_png_and_html(capsys, tmp_path, maps, planner) -> None:
    name, extra = planner
    png, html = tmp_path / "top.png", tmp_path / "view.html"
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                      "--planner", name, "--plot", str(png), "--plot", str(html), *extra)
    assert rc == 0, err
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[0] > 300
    text = html.read_text()
    assert f'"{name}"' in text and '"start"' in text and '"goal"' in text


def test_plan_negative_coordinates_as_values(capsys, tmp_path, maps, planner) -> None:
    name, extra = planner
    out = tmp_path / "p.json"
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", "-1,-1.5,1", "--goal", "-1.5,1.5,1",
                      "--planner", name, "-o", str(out), *extra)
    assert rc == 0, err
    assert json.loads(out.read_text())["start"] == [-1.0, -1.5, 1.0]


def test_plan_default_planner_is_thetastar(capsys, maps) -> None:
    if "thetastar" not in available_planners():
        pytest.skip("thetastar not registered in this build")
    rc, lines, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL)
    assert rc == 0, err
    assert lines[0].startswith("thetastar: solved")


def test_plan_verbose_says_where_the_time_went(capsys, maps, planner) -> None:
    name, extra = planner
    rc, lines, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                          "--planner", name, "--verbose", *extra)
    assert rc == 0 and any(": solved," in ln for ln in lines)
    times = [ln for ln in err if ln.startswith("octopilot: time: ")]
    assert len(times) == 1, err
    phases = dict(p.rsplit(" ", 2)[:2] for p in times[0][len("octopilot: time: "):]
                  .split("; total")[0].split(", "))
    assert {"imports and arguments", "reading the map", "clearance field", "planning",
            "output"} <= set(phases) and ({"compiling kernels", "loading kernels"} & set(phases))
    total = float(times[0].split("; total ")[1].split()[0])
    assert all(float(v) >= 0 for v in phases.values())
    assert sum(float(v) for v in phases.values()) == pytest.approx(total, abs=0.01)


def test_plan_subprocess(tmp_path, maps, planner) -> None:
    name, extra = planner
    out = tmp_path / "p.json"
    proc = subprocess.run(
        [str(OCTOPILOT), "plan", str(maps["octomap"]), "--start", START, "--goal", GOAL,
         "--planner", name, "--bounds", BOUNDS, "-o", str(out), *extra],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.splitlines()) == 1 and "solved" in proc.stdout
    _check_path_json(out, maps["octomap"], BOUNDS)


def test_plan_subprocess_bad_input_is_one_line(maps) -> None:
    proc = subprocess.run(
        [str(OCTOPILOT), "plan", str(maps["ours"]), "--start", "0,0", "--goal", GOAL],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        "octopilot: error: --start needs 3 comma-separated numbers, got 2: '0,0'"]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--start", "nan,0,1"], "--start must be finite"),
        (["--start", "1,2"], "--start needs 3"),
        (["--goal", "1,2,3,4"], "--goal needs 3"),
        (["--goal", "a,b,c"], "--goal must be numbers"),
        (["--start", "1.5,0,1"], "start [1.5, 0.0, 1.0] is in collision for radius 0.4"),
        (["--goal", "1.2,1.2,1"], "goal [1.2, 1.2, 1.0] is in collision"),
        (["--goal", "9,0,1"], "goal [9.0, 0.0, 1.0] is outside the bounds"),
        (["--planner", "no-such-planner"], "unknown planner 'no-such-planner'; available: "),
        (["--radius", "-1"], "--radius must be > 0"),
        (["--bounds", "4,-2,-2,2,0,2"], "xmin must be < xmax"),
        (["--plot", "x.jpg"], "--plot must end in .png"),
        (["--time-limit", "0"], "--time-limit must be seconds > 0"),
        (["--seed", "-3"], "--seed must be >= 0"),
    ],
)
def test_plan_bad_input_exit_2_one_line(capsys, maps, planner, args, needle) -> None:
    name, _ = planner
    base = {"--start": START, "--goal": GOAL, "--planner": name}
    for k, v in zip(args[::2], args[1::2], strict=True):
        base[k] = v
    argv = [str(maps["ours"])] + [x for kv in base.items() for x in kv]
    rc, lines, err = _run(capsys, *argv)
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("octopilot: error: ")
    assert needle in err[0]
    assert lines == []
    if "unknown planner" in needle:
        for known in available_planners():
            assert known in err[0]


def test_plan_unknown_as_occupied_says_why(capsys, maps, planner) -> None:
    # octomap-python's tree holds only the block: with unknown counted as blocked the start's
    # open space is "in collision", and the message says it is unknown space
    rc, _, err = _run(capsys, str(maps["octomap"]), "--start", START, "--goal", GOAL,
                      "--planner", planner[0], "--bounds", BOUNDS, "--unknown", "occupied")
    assert rc == 2 and len(err) == 1
    assert "start [-1.0, 0.0, 1.0] is in collision" in err[0]
    assert "unknown space, which --unknown occupied counts as blocked" in err[0]


def test_plan_missing_map_exit_2(capsys, tmp_path, planner) -> None:
    rc, _, err = _run(capsys, str(tmp_path / "nope.bt"), "--start", START, "--goal", GOAL,
                      "--planner", planner[0])
    assert rc == 2
    assert err == [f"octopilot: error: map file not found: {tmp_path / 'nope.bt'}"]


def test_plan_not_a_map_exit_2(capsys, tmp_path, planner) -> None:
    junk = tmp_path / "junk.bt"
    junk.write_bytes(b"this is not an octree\n" * 10)
    rc, _, err = _run(capsys, str(junk), "--start", START, "--goal", GOAL,
                      "--planner", planner[0])
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("octopilot: error: ")


def test_plan_bad_option_value_exit_2(maps) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["plan", str(maps["ours"]), "--start", START, "--goal", GOAL, "--seed", "x"])
    assert exc.value.code == 2


def test_plan_no_path_exit_1(capsys, tmp_path, maps, planner) -> None:
    name, extra = planner
    out = tmp_path / "p.json"
    png = tmp_path / "nopath.png"
    rc, lines, err = _run(capsys, str(maps["sealed"]), "--start", "-1,0,1", "--goal", "2.8,0,1",
                          "--planner", name, "-o", str(out), "--plot", str(png), *extra)
    assert rc == 1
    assert png.stat().st_size > 0  # the map, start and goal are drawn to show why
    assert lines == []
    assert len(err) == 1
    assert err[0].startswith("octopilot: no path: ") or err[0].startswith(
        "octopilot: time limit reached: ")
    assert f"{name} found no path from [-1.0, 0.0, 1.0] to [2.8, 0.0, 1.0]" in err[0]
    data = json.loads(out.read_text())
    assert data["status"] in ("no_path", "timeout")
    assert data["path"] == [] and data["length"] is None


def test_result_to_json_round_trip(tmp_path, maps, planner) -> None:
    name, extra = planner
    m = OccupancyMap.load(maps["ours"])
    p = make_planner(name, CollisionChecker(m, 0.3))
    seed = 5 if extra else None
    res = p.solve([-1, 0, 1], [3, 0, 1], seed=seed, time_limit=0.5 if extra else None)
    d = result_to_json(res, 0.3)
    assert json.loads(json.dumps(d, allow_nan=False)) == d  # strict JSON: no NaN/inf
    assert d["radius"] == 0.3 and d["seed"] == seed and d["planner"] == name
    assert np.allclose(d["path"], res.path)
    written = write_result_json(tmp_path / "deep" / "r.json", res, 0.3)
    assert json.loads(written.read_text()) == d
    assert not list((tmp_path / "deep").glob("*.part"))


def test_plan_passes_planner_options(capsys, tmp_path, maps) -> None:
    out = tmp_path / "p.json"
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                      "--planner", "rrtstar", "--bounds", BOUNDS, "--seed", "2",
                      "--option", "i_min=700", "--option", "step=0.5", "-o", str(out))
    assert rc == 0, err
    data = json.loads(out.read_text())
    assert data["options"]["i_min"] == 700 and data["options"]["step"] == 0.5
    assert data["iterations"] >= 700
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                      "--planner", "rrtstar", "--bounds", BOUNDS, "--option", "no_such=1")
    assert rc == 2 and len(err) == 1 and "no_such" in err[0]
    rc, _, err = _run(capsys, str(maps["ours"]), "--start", START, "--goal", GOAL,
                      "--option", "i_min")
    assert rc == 2 and err == ["octopilot: error: --option must be NAME=VALUE, got 'i_min'"]


def test_the_console_lets_numbas_blas_probe_fail_and_blas_still_works() -> None:
    """The console entry imports numba's arraymath with scipy's BLAS hidden (0.15-0.22 s of a
    warm plan); scipy.linalg stays unimported, and a kernel that calls np.dot still gets it."""
    code = """
import sys
from octopilot.cli import _import_arraymath_without_blas_probe
_import_arraymath_without_blas_probe()
import numba, numpy as np
import numba.np.arraymath as am
assert not am._HAVE_BLAS
assert "scipy.linalg" not in sys.modules and "scipy.linalg.cython_blas" not in sys.modules
dot = numba.njit(lambda a, b: np.dot(a, b))
assert dot(np.ones(3), np.arange(3.0)) == 3.0
import scipy.linalg.cython_blas  # importable again
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_plan_subprocess_no_path_exits_1_with_its_outputs(tmp_path, maps) -> None:
    """A quick command ends without the interpreter's teardown: its exit code, its line on
    stderr and the files it wrote (JSON, a PNG) are all there."""
    out, png = tmp_path / "p.json", tmp_path / "nopath.png"
    proc = subprocess.run(
        [str(OCTOPILOT), "plan", str(maps["sealed"]), "--start", "-1,0,1", "--goal", "2.8,0,1",
         "-o", str(out), "--plot", str(png)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout == "" and proc.stderr.startswith("octopilot: no path: ")
    assert json.loads(out.read_text())["status"] == "no_path"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000


@pytest.fixture(scope="module")
def wide_bt(tmp_path_factory) -> Path:
    """A .bt 500 x 200 x 40 m at 0.2 m (5e8 cells: beyond the dense grid's limit) written by
    OctoMap itself: a corner post at each end and a wall across the middle, 30 m high."""
    import octomap

    t = octomap.OcTree(0.2)
    for c in ([0.1, 0.1, 0.1], [499.9, 199.9, 39.9]):
        t.updateNode(np.array(c), True)
    ys, zs = np.meshgrid(np.arange(0.1, 200, 0.2), np.arange(0.1, 30, 0.2), indexing="ij")
    for x in (250.1, 250.3):
        for y, z in zip(ys.ravel(), zs.ravel(), strict=True):
            t.updateNode(np.array([x, y, z]), True)
    p = tmp_path_factory.mktemp("wide") / "wide.bt"
    assert t.writeBinary(str(p).encode())
    return p


def test_plan_reads_a_map_too_large_for_a_dense_grid_as_a_sparse_map(capsys, tmp_path,
                                                                      wide_bt) -> None:
    """The layout is chosen by size: 5e8 cells go sparse, and thetastar plans coarse to fine
    over the wall; drawing the whole map is refused in one line."""
    from octopilot.sparse import SparseMap

    out = tmp_path / "path.json"
    rc, lines, err = _run(capsys, str(wide_bt), "--start", "10,100,10", "--goal", "490,100,10",
                          "--radius", "1.0", "-o", str(out))
    assert rc == 0, err
    data = json.loads(out.read_text())
    p = np.asarray(data["path"], float)
    assert p[:, 2].max() > 30.0  # over the wall
    assert data["length"] < 1.05 * (480.0 + 2 * 21.0)
    m = SparseMap.from_octomap(wide_bt, radius=1.0)
    assert m.cells > 4e8
    assert CollisionChecker(m, 1.0).segments_free(p[:-1], p[1:], count=False).all()
    rc, lines, err = _run(capsys, str(wide_bt), "--start", "10,100,10", "--goal", "490,100,10",
                          "--radius", "1.0", "--plot", str(tmp_path / "p.png"))
    assert rc == 2 and len(err) == 1 and "sparse map" in err[0], err
    # the lattice and the sampling planners plan it coarse to fine too
    for name in ("astar", "rrtstar-opt"):
        rc, lines, err = _run(capsys, str(wide_bt), "--start", "10,100,10", "--goal",
                              "490,100,10", "--radius", "1.0", "--planner", name, "-o", str(out))
        assert rc == 0, (name, err)
        p = np.asarray(json.loads(out.read_text())["path"], float)
        assert p[:, 2].max() > 30.0, name
        assert CollisionChecker(m, 1.0).segments_free(p[:-1], p[1:], count=False).all()
