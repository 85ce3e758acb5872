"""`octopilot info` and `octopilot check`: output, and one clear line with exit 2 on bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import octomap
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


def _octopilot(*args) -> subprocess.CompletedProcess:
    """The real CLI in its own process: its stderr is fd 2, where OctoMap's C++ code prints."""
    return subprocess.run([sys.executable, "-m", "octopilot", *(str(a) for a in args)],
                          capture_output=True, text=True)


def _header_edit(data: bytes, old: bytes, new: bytes) -> bytes:
    at = data.index(b"\ndata\n")
    assert old in data[:at]
    return data[:at].replace(old, new) + data[at:]


def _octomap_bt(tmp_path):
    """A .bt written by OctoMap itself (octomap-python), not by octopilot's writer."""
    t = octomap.OcTree(0.1)
    for i, c in enumerate(np.random.default_rng(4).uniform(-1, 1, (300, 3))):
        t.updateNode(c, i % 3 != 0)
    p = tmp_path / "octomap.bt"
    assert t.writeBinary(os.fsencode(p))
    return p


BAD_BT = [
    ("empty", "map file is empty"),
    ("wrong-first-line", "not an OctoMap file"),
    ("garbage", "not an OctoMap file"),
    ("ot-color", "unsupported octree type 'ColorOcTree' in an .ot file"),
    ("res-0", "res '0' is not a resolution"),
    ("res-nan", "res 'nan' is not a resolution"),
    ("size-text", "size 'many' is not a node count"),
    ("no-data-line", "truncated .bt header (no 'data' line)"),
    ("half", "truncated .bt: the tree data stops after"),
    ("octomap-half", "truncated .bt: the tree data stops after"),
    ("one-byte-short", "truncated .bt"),
    ("size-mismatch", "corrupt .bt: the header says"),
]


@pytest.mark.parametrize("command", ["info", "plan"])
@pytest.mark.parametrize("case, expect", BAD_BT, ids=[b[0] for b in BAD_BT])
def test_bad_bt_in_a_real_process_is_one_line_exit_2(case, expect, command, map_bt, tmp_path):
    data = map_bt.read_bytes()
    content = {
        "empty": b"",
        "wrong-first-line": b"# Octomap OcTree\n" + data.split(b"\n", 1)[1],
        "garbage": bytes(np.random.default_rng(3).integers(0, 256, 3000, dtype=np.uint8)),
        "ot-color": b"# Octomap OcTree file\nid ColorOcTree\nsize 1\nres 0.1\ndata\n" + bytes(8),
        "res-0": _header_edit(data, b"res 0.1", b"res 0"),
        "res-nan": _header_edit(data, b"res 0.1", b"res nan"),
        "size-text": _header_edit(data, b"size ", b"size many # "),
        "no-data-line": data[: data.index(b"\ndata\n") + 1],
        "half": data[: len(data) // 2],
        "one-byte-short": data[:-1],
        "size-mismatch": _header_edit(data, b"size ", b"size 1"),  # 1045 -> 11045
    }.get(case)
    if content is None:  # octomap-half
        content = _octomap_bt(tmp_path).read_bytes()
        content = content[: len(content) // 2]
        assert b"\ndata\n" in content  # cut in the tree data, not in the header
    p = tmp_path / "bad.bt"
    p.write_bytes(content)
    args = ["info", p] if command == "info" else [
        "plan", p, "--start", "0,-1.8,1", "--goal", "3,-1.8,1", "--planner", "astar"]
    r = _octopilot(*args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr  # nothing from OctoMap before or after our line
    assert lines[0].startswith(f"octopilot: error: {p}: ") or lines[0].startswith(
        f"octopilot: error: map file is empty: {p}"), lines[0]
    assert expect in lines[0], lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""


@pytest.mark.parametrize("case", ["octopilot", "octomap", "octomap-warns"])
def test_good_bt_in_a_real_process_loads_with_nothing_on_stderr(case, map_bt, tmp_path):
    if case == "octopilot":
        p = map_bt
    else:
        p = _octomap_bt(tmp_path)
    if case == "octomap-warns":  # OctoMap reads it, warning about both lines on stderr
        data = _header_edit(p.read_bytes(), b"id OcTree", b"id 1\ncolour none")
        p.write_bytes(data)
        r = subprocess.run([sys.executable, "-c", "import octomap, sys; "
                            "print(octomap.OcTree(0.1).readBinary(sys.argv[1].encode()))", p],
                           capture_output=True, text=True)
        assert r.stdout.strip() == "True" and "Unknown keyword" in r.stderr
    r = _octopilot("info", p)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert "resolution  0.1 m" in r.stdout and "occupied" in r.stdout


def test_check_reads_bounds_too_large_for_a_dense_grid_as_a_sparse_map(map_bt, capsys):
    """Bounds of 8e9 cells (once refused: a dense grid would need 48 GB) are read sparse."""
    code, out, err = run(["check", map_bt, "--point", "0,0,1", "--bounds",
                          "-1000,1000,-1000,1000,0,2"], capsys)
    assert code in (0, 1), err
    assert "clearance" in out


@pytest.mark.parametrize("case", ["huge-radius", "empty-npz", "junk-npz",
                                  "plot-unwritable", "suite-not-utf8", "astar-tiny-step"])
def test_review_cases_one_line_exit_2(case, map_bt, tmp_path, capsys):
    """Inputs found in review that used to end in a traceback or a memory blow-up."""
    if case == "huge-radius":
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
    # (the first plan on a machine also says, once, that it compiles: not an error line)
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("octopilot: compiling")]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("octopilot: error: ") and expect in lines[0], lines[0]


@pytest.mark.parametrize("out, expect", [("", "-o needs a file name"),
                                         ("/nonexistent-octopilot/x.json",
                                          "output folder does not exist")])
def test_plan_refuses_unwritable_outputs_before_planning(out, expect, map_bt, capsys):
    code, stdout, err = run(["plan", map_bt, "--start", "0,-1.8,1", "--goal", "3,-1.8,1",
                             "--planner", "astar", "-o", out], capsys)
    assert code == 2 and stdout == "" and expect in err.strip(), err


def test_info_and_plan_on_a_tree_too_big_to_hold_densely(tmp_path, capsys):
    """A 400 x 400 x 40 m tree at 0.1 m (6.4 G cells): info reports the tree without a grid;
    plan reads it as a sparse map and goes round the wall's end, and plans on a part of it
    given --bounds as before."""
    from octopilot._octree_io import write_bt_columns

    tops = np.full((4000, 4000), 10, dtype=np.int32)  # 1 m of ground, free above
    tops[1000:1010, :3950] = 400  # a wall 40 m tall, with a 5 m gap at its end
    okey = np.array([32768 - 2000, 32768 - 2000, 32768])
    p = tmp_path / "big.bt"
    write_bt_columns(p, tops, 400, okey, 0.1, np.zeros(0, np.uint64))
    code, out, err = run(["info", p], capsys)
    assert code == 0, err
    assert "too big to hold" in out and "6,400,000,000 cells" in out and "leaves" in out
    path = tmp_path / "round.json"
    code, out, err = run(["plan", p, "--start", "-110,150,5", "--goal", "-90,150,5", "-o",
                          path], capsys)
    assert code == 0, err
    pts = np.asarray(json.loads(path.read_text())["path"])
    assert pts[:, 1].max() > 195.0  # through the gap at the wall's end
    code, out, err = run(["plan", p, "--bounds", "-120,-80,140,200,0,8", "--start",
                          "-110,150,5", "--goal", "-90,150,5", "--radius", "0.5"], capsys)
    assert code == 0, err
    assert "solved" in out
