"""`octopilot info` and `octopilot check`: output, and one clear line with exit 2 on bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from octopilot import OccupancyMap
from octopilot.cli import main


@pytest.fixture(scope="module")
def map_bt(tmp_path_factory):
    p = tmp_path_factory.mktemp("maps") / "wall.bt"
    OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
                            bounds=[-2, 4, -2, 2, 0, 2]).save(p)
    return p


def run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_info(map_bt, capsys):
    code, out, err = run(["info", map_bt], capsys)
    assert code == 0, err
    assert "resolution  0.1 m" in out
    assert "occupied" in out and "4,000" in out
    assert "x -2..4" in out and "MiB" in out


def test_info_with_negative_bounds_and_unknown(map_bt, capsys):
    code, out, _ = run(["info", map_bt, "--bounds", "-3,4,-2,2,0,2", "--unknown", "occupied"],
                       capsys)
    assert code == 0
    assert "x -3..4" in out and "unknown is  occupied" in out
    # the extra metre at x -3..-2 is not in the tree: 10 x 40 x 20 unknown cells
    assert [ln for ln in out.splitlines() if ln.startswith("unknown ")][0].split()[1] == "8,000"


def test_check_free_and_not_free(map_bt, capsys):
    code, out, _ = run(["check", map_bt, "--point", "0,0,1"], capsys)
    assert code == 0 and "clearance 1.000 m; free for radius 0.4 m" in out
    code, out, _ = run(["check", map_bt, "--point", "0.7,0,1", "--radius", "0.4"], capsys)
    assert code == 1 and "NOT free" in out and "clearance 0.300 m" in out
    code, out, _ = run(["check", map_bt, "--point", "-2.5,0,1"], capsys)
    assert code == 1 and "outside the bounds" in out


def _bad(tmp_path, name, content: bytes):
    p = tmp_path / name
    p.write_bytes(content)
    return p


@pytest.mark.parametrize(
    "case",
    ["missing", "truncated", "text", "random", "color-ot", "nan", "two-coords", "bounds",
     "radius-zero", "radius-negative", "radius-text"],
)
def test_bad_input_one_line_exit_2(case, map_bt, tmp_path, capsys):
    args = ["check", map_bt, "--point", "0,0,1"]
    expect = None
    if case == "missing":
        args[1], expect = tmp_path / "nope.bt", "not found"
    elif case == "truncated":
        data = map_bt.read_bytes()
        args[1], expect = _bad(tmp_path, "t.bt", data[: len(data) // 2]), "truncated"
    elif case == "text":
        args[1], expect = _bad(tmp_path, "t.bt", b"just some text\n"), "not an OctoMap file"
    elif case == "random":
        rnd = bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8))
        args[1], expect = _bad(tmp_path, "r.bt", rnd), "not an OctoMap file"
    elif case == "color-ot":
        hdr = b"# Octomap OcTree file\nid ColorOcTree\nsize 1\nres 0.1\ndata\n" + bytes(40)
        args[1], expect = _bad(tmp_path, "c.ot", hdr), "unsupported octree type 'ColorOcTree'"
    elif case == "nan":
        args[3], expect = "0,nan,1", "finite"
    elif case == "two-coords":
        args[3], expect = "0,1", "3 comma-separated numbers"
    elif case == "bounds":
        args += ["--bounds", "3,-3,-2,2,0,2"]
        expect = "xmin must be < xmax"
    elif case == "radius-zero":
        args += ["--radius", "0"]
        expect = "radius must be > 0"
    elif case == "radius-negative":
        args += ["--radius", "-0.4"]
        expect = "radius must be > 0"
    elif case == "radius-text":
        args += ["--radius", "wide"]
        expect = "radius must be a number"
    code, out, err = run(args, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("octopilot: error: ") and expect in lines[0], lines[0]


def test_real_subprocess_has_no_traceback(tmp_path):
    p = _bad(tmp_path, "r.bt", b"\x00\x01garbage")
    r = subprocess.run([sys.executable, "-m", "octopilot", "info", str(p)], capture_output=True,
                       text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.startswith("octopilot: error:")


@pytest.mark.parametrize("case", ["huge-bounds", "huge-radius", "empty-npz", "junk-npz",
                                  "plot-unwritable", "suite-not-utf8", "astar-tiny-step"])
def test_review_cases_one_line_exit_2(case, map_bt, tmp_path, capsys):
    """Inputs found in review that used to end in a traceback or a memory blow-up."""
    if case == "huge-bounds":
        args, expect = ["check", map_bt, "--point", "0,0,1",
                        "--bounds", "-1000,1000,-1000,1000,0,2"], "would have"
    elif case == "huge-radius":
        args, expect = ["check", map_bt, "--point", "0,0,1", "--radius", "50"], "too large"
    elif case == "empty-npz":
        args, expect = ["info", _bad(tmp_path, "e.npz", b"")], "not an octopilot .npz map"
    elif case == "junk-npz":
        args, expect = ["info", _bad(tmp_path, "j.npz", b"PK\x03\x04junk")], ".npz map"
    elif case == "plot-unwritable":
        args = ["plan", map_bt, "--start", "0,-1.8,1", "--goal", "3,-1.8,1", "--planner",
                "astar", "--plot", "/proc/octopilot-test.png"]
        expect = "/proc/octopilot-test.png"
    elif case == "suite-not-utf8":
        args = ["bench", _bad(tmp_path, "s.toml", bytes(range(128, 256))), "-o", tmp_path / "o"]
        expect = "not UTF-8"
    else:
        args = ["plan", map_bt, "--start", "0,-1.8,1", "--goal", "3,-1.8,1", "--planner",
                "astar", "--option", "step=1e-7"]
        expect = "use a larger step"
    code, _, err = run(args, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("octopilot: error: ") and expect in lines[0], lines[0]


@pytest.mark.parametrize("out, expect", [("", "-o needs a file name"),
                                         ("/nonexistent-octopilot/x.json",
                                          "output folder does not exist")])
def test_plan_refuses_unwritable_outputs_before_planning(out, expect, map_bt, capsys):
    code, stdout, err = run(["plan", map_bt, "--start", "0,-1.8,1", "--goal", "3,-1.8,1",
                             "--planner", "astar", "-o", out], capsys)
    assert code == 2 and stdout == "" and expect in err.strip(), err
