"""The .bt writer: read back cell for cell by octomap-python and by Debian's octomap-tools.
The reader: every file OctoMap reads is read, every other one is one MapFormatError."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import octomap
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from octopilot import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from octopilot._octree_io import (
    _check_tree_data,
    _Header,
    _native_stderr,
    _read_with_octomap,
    read_octree,
)
from octopilot.errors import MapFormatError


def _random_map(seed: int, shape=(23, 17, 11), res=0.1, origin=(-1.1, 0.3, -0.5)):
    rng = np.random.default_rng(seed)
    s = rng.choice([FREE, OCCUPIED, UNKNOWN], p=[0.6, 0.25, 0.15], size=shape).astype(np.uint8)
    # a solid block and a free block so pruning has something to collapse
    s[0:8, 0:8, 0:8] = OCCUPIED
    s[8:16, 8:16, 0:8] = FREE
    return OccupancyMap.from_array(s, resolution=res, origin=origin)


def _independent_tree(m: OccupancyMap) -> octomap.OcTree:
    """The same cells inserted one by one through OctoMap's own API."""
    t = octomap.OcTree(m.resolution)
    for value, flag in ((OCCUPIED, True), (FREE, False)):
        idx = np.argwhere(m.state == value)
        for c in m.cell_centers(idx):
            t.updateNode(c, flag)
    t.toMaxLikelihood()
    return t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_through_octomap_python(tmp_path, seed):
    m = _random_map(seed)
    p = m.save(tmp_path / "m.bt")
    t = octomap.OcTree(0.1)
    assert t.readBinary(os.fsencode(p))
    ref = _independent_tree(m)
    assert t.size() == ref.size()  # same pruned structure as OctoMap builds
    assert t.getNumLeafNodes() == ref.getNumLeafNodes()
    centers = m.cell_centers(np.argwhere(np.ones(m.shape, bool)))
    states = m.state.ravel()
    for c, s in zip(centers[::7], states[::7], strict=True):
        node = t.search(c)
        if s == UNKNOWN:
            with pytest.raises(octomap.NullPointerException):  # no node: unknown
                t.isNodeOccupied(node)
        else:
            assert t.isNodeOccupied(node) == (s == OCCUPIED)
    back = OccupancyMap.from_octomap(p, bounds=m.bounds)
    np.testing.assert_array_equal(back.state, m.state)


def test_octomap_tools_read_it_and_find_no_difference(tmp_path, octomap_tools):
    m = _random_map(5)
    ours = m.save(tmp_path / "ours.bt")
    ref = _independent_tree(m)
    ref.writeBinary(os.fsencode(tmp_path / "ref.bt"))
    conv = octomap_tools["convert_octree"]
    for name in ("ours", "ref"):
        r = subprocess.run([conv, str(tmp_path / f"{name}.bt"), str(tmp_path / f"{name}.ot")],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    r = subprocess.run([octomap_tools["compare_octrees"], str(tmp_path / "ours.ot"),
                        str(tmp_path / "ref.ot")], capture_output=True, text=True)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "KLD: 0" in out and "rror" not in out, out
    assert ours.stat().st_size == (tmp_path / "ref.bt").stat().st_size


def test_compare_octrees_sees_a_difference(tmp_path, octomap_tools):
    """The comparison above can fail: one flipped cell is found."""
    m = _random_map(6)
    m.save(tmp_path / "a.bt")
    s = np.array(m.state)
    s[20, 10, 5] = OCCUPIED if s[20, 10, 5] == FREE else FREE
    OccupancyMap.from_array(s, resolution=m.resolution, origin=m.origin).save(tmp_path / "b.bt")
    for name in ("a", "b"):
        subprocess.run([octomap_tools["convert_octree"], str(tmp_path / f"{name}.bt"),
                        str(tmp_path / f"{name}.ot")], check=True, capture_output=True)
    r = subprocess.run([octomap_tools["compare_octrees"], str(tmp_path / "a.ot"),
                        str(tmp_path / "b.ot")], capture_output=True, text=True)
    out = r.stdout + r.stderr
    assert "KLD: 0\n" not in out or r.returncode != 0, out


def test_all_unknown_map_cannot_be_saved(tmp_path):
    from octopilot.errors import MapFormatError

    m = OccupancyMap.empty([0, 1, 0, 1, 0, 1], resolution=0.1, fill=UNKNOWN)
    with pytest.raises(MapFormatError, match="unknown"):
        m.save(tmp_path / "u.bt")


# --- reading ------------------------------------------------------------------------------------

def _wall(tmp_path: Path) -> tuple[OccupancyMap, Path]:
    m = OccupancyMap.from_boxes([(0.2, 0.5, -0.3, 0.3, 0, 0.4)], resolution=0.1,
                                bounds=[-0.6, 1, -0.6, 0.6, 0, 0.8])
    return m, m.save(tmp_path / "wall.bt")


def _split(data: bytes) -> tuple[bytes, int, bytes]:
    """(header lines before 'data', node count, tree data) of a .bt."""
    at = data.index(b"\ndata\n")
    size = int(data[data.index(b"\nsize ") + 6:].split(b"\n", 1)[0])
    return data[:at + 1], size, data[at + 6:]


def _variant(name: str, data: bytes) -> bytes:
    head, size, body = _split(data)
    if name == "crlf":
        return head.replace(b"\n", b"\r\n") + b"data\r\n" + body
    if name == "comments-and-unknown-keyword":
        return head.replace(b"id OcTree\n", b"#more\n  # indented comment\nid OcTree\n"
                            b"origin 0 0 0\n") + b"data\n" + body
    if name == "one-line-header":
        return (b"# Octomap OcTree binary file\nid OcTree size " + str(size).encode()
                + b" res 1e-1 data\n" + body)
    if name == "deprecated-id":
        return head.replace(b"id OcTree", b"id 1") + b"data\n" + body
    if name == "repeated-keyword":  # the last one wins, in OctoMap too
        return head.replace(b"res 0.1", b"res 7\nres 0.1") + b"data\n" + body
    if name == "legacy-binary-header":  # the format before the text header
        return b"\x03\x00\x00\x00" + struct.pack("<dI", 0.1, size) + body
    assert name == "trailing-bytes"
    return data + b"\xff\xff\xff\n"


@pytest.mark.parametrize("name", ["crlf", "comments-and-unknown-keyword", "one-line-header",
                                  "deprecated-id", "repeated-keyword", "legacy-binary-header",
                                  "trailing-bytes"])
def test_reads_every_header_variant_octomap_reads(tmp_path, name, capfd):
    m, p = _wall(tmp_path)
    q = tmp_path / "v.bt"
    q.write_bytes(_variant(name, p.read_bytes()))
    t = octomap.OcTree(0.1)
    assert t.readBinary(os.fsencode(q)) and t.size() > 1  # OctoMap itself takes this file
    capfd.readouterr()  # (and may have warned about it)
    back = OccupancyMap.from_octomap(q, bounds=m.bounds)
    np.testing.assert_array_equal(back.state, m.state)
    assert capfd.readouterr().err == ""  # OctoMap's warnings about a file it read stay unshown


def test_reads_a_color_octree_bt_whose_tree_data_is_occupancy_only(tmp_path):
    """A .bt's tree data is the same for every occupancy tree type, so the id is not checked."""
    points = np.array([[0, 0, 0], [0.5, 0.2, 0.1], [-0.3, 0.4, 0.2]], float)
    trees = (octomap.ColorOcTree(0.1), octomap.OcTree(0.1))
    for name, t in zip(("color.bt", "plain.bt"), trees, strict=True):
        for c in points:
            t.updateNode(c, True)
        t.updateNode(np.array([0.2, 0.2, 0.2]), False)
        assert t.writeBinary(os.fsencode(tmp_path / name))
    assert b"\nid ColorOcTree\n" in (tmp_path / "color.bt").read_bytes()
    a = OccupancyMap.from_octomap(tmp_path / "color.bt")
    b = OccupancyMap.from_octomap(tmp_path / "plain.bt")
    np.testing.assert_array_equal(a.state, b.state)
    assert a.counts()["occupied"] == 3


def _bad_bt(name: str, data: bytes) -> bytes:
    head, size, body = _split(data)
    if name == "wrong-first-line":
        return b"# Octomap tree\n" + data.split(b"\n", 1)[1]
    if name == "no-data-line":
        return head
    if name == "no-id":
        return head.replace(b"id OcTree\n", b"") + b"data\n" + body
    if name.startswith("ot-"):
        return (b"# Octomap OcTree file\nid " + name[3:].encode() + b"\nsize 1\nres 0.1\ndata\n"
                + bytes(5))
    if name == "no-size":
        return head.replace(b"size ", b"# size ") + b"data\n" + body
    if name.startswith("size "):
        return head.replace(b"size %d" % size, name.encode()) + b"data\n" + body
    if name == "no-res":
        return head.replace(b"res 0.1\n", b"") + b"data\n" + body
    if name.startswith("res "):
        return head.replace(b"res 0.1", name.encode()) + b"data\n" + body
    if name == "no-tree-data":
        return head + b"data\n"
    if name == "half":
        return data[: len(data) // 2]
    if name == "one-byte-short":
        return data[:-1]
    if name == "size-mismatch":
        return head.replace(b"size %d" % size, b"size %d" % (size + 1)) + b"data\n" + body
    if name == "legacy-nan-res":
        return b"\x03\x00\x00\x00" + struct.pack("<dI", float("nan"), size) + body
    assert name == "legacy-cut"
    return b"\x03\x00\x00\x00\x9a\x99"


BAD_BT = [
    ("wrong-first-line", "not an OctoMap file"),
    ("no-data-line", r"truncated \.bt header \(no 'data' line\)"),
    ("no-id", "no 'id' line"),
    ("ot-ColorOcTree", r"unsupported octree type 'ColorOcTree' in an \.ot file"),
    ("ot-OcTreeStamped", "unsupported octree type 'OcTreeStamped'"),
    ("no-size", "no 'size' line"),
    ("size x", "size 'x' is not a node count"),
    ("size -3", "size '-3' is not a node count"),
    ("size 4294967296", "is not a node count"),
    ("size 0", "the octree is empty"),
    ("no-res", "no 'res' line"),
    ("res 0", "res '0' is not a resolution"),
    ("res -0.1", "res '-0.1' is not a resolution"),
    ("res nan", "res 'nan' is not a resolution"),
    ("res inf", "res 'inf' is not a resolution"),
    ("res 1e999", "res '1e999' is not a resolution"),
    ("res 0.1abc", "res '0.1abc' is not a resolution"),
    ("no-tree-data", r"truncated \.bt: the tree data stops after 0 bytes"),
    ("half", r"truncated \.bt"),
    ("one-byte-short", r"truncated \.bt"),
    ("size-mismatch", r"corrupt \.bt: the header says \d+ nodes, the tree data holds \d+"),
    ("legacy-nan-res", r"corrupt \.bt \(old binary format\): resolution nan"),
    ("legacy-cut", "header cut short"),
]


@pytest.mark.parametrize("name, match", BAD_BT, ids=[b[0] for b in BAD_BT])
def test_bad_files_are_one_map_format_error_and_octomap_prints_nothing(tmp_path, name, match,
                                                                          capfd):
    _, p = _wall(tmp_path)
    q = tmp_path / "bad.bt"
    q.write_bytes(_bad_bt(name, p.read_bytes()))
    with pytest.raises(MapFormatError, match=match) as info:
        read_octree(q)
    assert "\n" not in str(info.value)
    assert capfd.readouterr().err == ""


def _bt_nodes_naive(body: bytes) -> int | None:
    """Nodes in .bt tree data read record by record as OctoMap does; None if it is cut short."""
    pos, pending, nodes = 0, 1, 1
    while pending:
        if pos + 2 > len(body):
            return None
        for byte in body[pos:pos + 2]:
            for i in range(4):
                code = (byte >> (2 * i)) & 3
                nodes += code != 0
                pending += code == 3
        pos += 2
        pending -= 1
    return nodes


def _ot_nodes_naive(body: bytes) -> int | None:
    """The same for .ot OcTree data: every node is 4 bytes of log-odds and a child bit mask."""
    pos, pending, nodes = 0, 1, 0
    while pending:
        if pos + 5 > len(body):
            return None
        pending += bin(body[pos + 4]).count("1") - 1
        nodes += 1
        pos += 5
    return nodes


def _agrees_with_naive(kind: str, body: bytes, tmp: Path) -> None:
    naive = (_bt_nodes_naive if kind == ".bt" else _ot_nodes_naive)(body)
    data = b"header\n" + body
    if naive is None:
        with pytest.raises(MapFormatError, match="truncated"):
            _check_tree_data(tmp, data, _Header(kind, "OcTree", 1, 0.1, 7))
        return
    _check_tree_data(tmp, data, _Header(kind, "OcTree", naive, 0.1, 7))
    with pytest.raises(MapFormatError, match="corrupt"):
        _check_tree_data(tmp, data, _Header(kind, "OcTree", naive + 1, 0.1, 7))


def test_tree_data_check_agrees_with_a_naive_reader_at_every_cut(tmp_path):
    m, p = _wall(tmp_path)
    body = _split(p.read_bytes())[2]
    assert _bt_nodes_naive(body) == _split(p.read_bytes())[1]  # the twin itself is right
    for n in range(len(body) + 1):
        _agrees_with_naive(".bt", body[:n], p)
    t = octomap.OcTree(0.1)
    t.updateNode(np.array([0.1, 0.2, 0.3]), True)
    t.updateNode(np.array([-0.4, 0.2, 0.3]), False)
    t.write(os.fsencode(tmp_path / "t.ot"))
    ot = (tmp_path / "t.ot").read_bytes()
    body = ot[ot.index(b"\ndata\n") + 6:]
    assert _ot_nodes_naive(body) == t.size()
    for n in range(len(body) + 1):
        _agrees_with_naive(".ot", body[:n], p)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from([".bt", ".ot"]), data=st.data())
def test_tree_data_check_agrees_with_a_naive_reader_on_random_trees(kind, data):
    # about one child with children per record: complete and cut-short trees are both common
    if kind == ".bt":
        codes = data.draw(st.lists(st.sampled_from([0, 0, 0, 1, 1, 2, 2, 3]), max_size=400))
        codes += [0] * (-len(codes) % 4)
        body = bytes(sum(c << (2 * k) for k, c in enumerate(codes[at:at + 4]))
                     for at in range(0, len(codes), 4))
    else:
        masks = data.draw(st.lists(st.sampled_from([0, 0, 0x01, 0x10, 0x81, 0x07]), max_size=80))
        body = b"".join(b"\x00\x00\x80\x3f" + bytes([m]) for m in masks)
    body += data.draw(st.binary(max_size=6))  # a partial record, or bytes after the tree
    _agrees_with_naive(kind, body, Path("r"))


def test_what_octomap_prints_becomes_part_of_the_one_error(tmp_path, capfd):
    """Past the checks, a refusal by OctoMap itself is reported with its own words."""
    _, p = _wall(tmp_path)
    q = tmp_path / "mismatch.bt"
    q.write_bytes(_bad_bt("size-mismatch", p.read_bytes()))
    size = _split(q.read_bytes())[1]
    wrong = _Header(".bt", "OcTree", size, 0.1, 0)  # as if the checks had missed it
    with pytest.raises(MapFormatError, match=r"could not read this \.bt file \(Tree size "
                                             r"mismatch: .*\)$") as info:
        _read_with_octomap(q, wrong)
    assert "ERROR" not in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(MapFormatError, match=r"could not read this \.ot file \(First line"):
        _read_with_octomap(p, _Header(".ot", "OcTree", size, 0.1, 0))
    assert capfd.readouterr().err == ""


def test_native_stderr_collects_fd_2_and_puts_it_back(capfd):
    with _native_stderr() as said:
        os.write(2, b"from C++\n")
    os.write(2, b"after\n")
    assert said == ["from C++\n"]
    assert capfd.readouterr().err == "after\n"
    with pytest.raises(RuntimeError), _native_stderr() as said:
        os.write(2, b"lost\n")
        raise RuntimeError("boom")
    os.write(2, b"still after\n")
    assert said == ["lost\n"]
    assert capfd.readouterr().err == "still after\n"


SCRIPT = """
import sys, warnings
from pathlib import Path
from octopilot import _octree_io as io
from octopilot.errors import MapFormatError
good, bad, size = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
if sys.argv[4] == "close-fd-2":
    import os
    os.close(2)
try:  # a file OctoMap refuses, as if the checks had missed it
    io._read_with_octomap(bad, io._Header(".bt", "OcTree", size + 1, 0.1, 0))
except MapFormatError as exc:
    print("refused:", exc)
print("nodes:", io.read_octree(good).size())
warnings.warn("a Python warning after the reads")
"""


@pytest.mark.parametrize("mode", ["normal", "close-fd-2"])
def test_python_warnings_are_shown_after_a_read_and_no_fd_2_is_fine(tmp_path, mode):
    _, p = _wall(tmp_path)
    size = _split(p.read_bytes())[1]
    q = tmp_path / "mismatch.bt"
    q.write_bytes(_bad_bt("size-mismatch", p.read_bytes()))
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(p), str(q), str(size), mode],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "refused:" in r.stdout and f"nodes: {size}" in r.stdout
    if mode == "normal":
        assert "Tree size mismatch" in r.stdout
        assert r.stderr.strip().endswith("UserWarning: a Python warning after the reads"), r.stderr
        assert "ERROR" not in r.stderr


# -- the compiled reader, against OctoMap's own --------------------------------------------------

def _octomap_tree(seed: int, resolution: float = 0.1) -> octomap.OcTree:
    """A tree OctoMap builds itself: occupied blobs, free space around, pruned (big leaves)."""
    rng = np.random.default_rng(seed)
    t = octomap.OcTree(resolution)
    lo = rng.uniform(-3, 0, 3)
    for _ in range(300):  # free points filling a box, pruned into larger leaves
        c = lo + rng.uniform(0, 3, 3)
        t.updateNode(c, False)
    # a free cube of 16^3 cells on a 16-cell key boundary: OctoMap prunes it into big leaves
    edge = 16 * resolution
    for x in np.arange(0.5, 16) * resolution:
        for y in np.arange(0.5, 16) * resolution:
            for z in np.arange(0.5, 16) * resolution:
                t.updateNode(np.array([x - edge, y, z]), False)
    for _ in range(200):
        c = lo + rng.uniform(0, 3, 3)
        t.updateNode(c, True)
    t.updateInnerOccupancy()
    return t


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("ext", ["bt", "ot"])
def test_compiled_reader_equals_octomap_cell_for_cell(tmp_path, seed, ext):
    t = _octomap_tree(seed)
    p = tmp_path / f"t.{ext}"
    if ext == "bt":
        assert t.writeBinary(os.fsencode(p))
    else:
        assert t.write(os.fsencode(p))
    fast = OccupancyMap.from_octomap(p)
    ref = OccupancyMap.from_octomap_library(p)
    assert t.getNumLeafNodes() < np.count_nonzero(ref.state != UNKNOWN)  # pruned: big leaves
    np.testing.assert_allclose(fast.bounds, ref.bounds)  # OctoMap's getMetricMin/Max
    np.testing.assert_array_equal(fast.origin_key, ref.origin_key)
    np.testing.assert_array_equal(fast.state, ref.state)
    assert (fast.state == OCCUPIED).any() and (fast.state == FREE).any()
    # and within other bounds: a part of the tree, and a box larger than it
    for b in (ref.bounds[0] + [[0.3, 0.2, 0.1], [1.5, 1.2, 2.0]],
              [ref.bounds[0] - 1.0, ref.bounds[1] + 0.5]):
        f = OccupancyMap.from_octomap(p, bounds=np.array(b))
        r = OccupancyMap.from_octomap_library(p, bounds=np.array(b))
        np.testing.assert_array_equal(f.state, r.state)


def test_compiled_reader_equals_octomap_on_our_own_test_zone_bt(tmp_path):
    from octopilot.testzone import test_zone_map

    p = test_zone_map(resolution=0.1).save(tmp_path / "tz.bt")
    fast, ref = OccupancyMap.from_octomap(p), OccupancyMap.from_octomap_library(p)
    np.testing.assert_array_equal(fast.state, ref.state)
    np.testing.assert_allclose(fast.bounds, ref.bounds)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from([0, 1]), data=st.data())
def test_walk_kernel_equals_its_plain_twin(kind, data):
    from octopilot._octree_read import walk_nb, walk_py

    # records of random trees near the finest depth, so leaves land on a small grid
    n = data.draw(st.integers(1, 60))
    if kind == 0:
        codes = np.array(data.draw(st.lists(st.integers(0, 0xFFFF), min_size=n, max_size=n)),
                         dtype=np.uint32)
        values = np.zeros(0, dtype=np.float32)
    else:
        codes = np.array(data.draw(st.lists(st.sampled_from([0, 0, 1, 3, 0x81, 0xFF]),
                                            min_size=n, max_size=n)), dtype=np.uint32)
        values = np.array(data.draw(st.lists(st.floats(-2, 2, width=32), min_size=n,
                                             max_size=n)), dtype=np.float32)
    okey = np.array(data.draw(st.lists(st.integers(0, 65530), min_size=3, max_size=3)),
                    dtype=np.int64)
    a = np.full((4, 5, 6), 2, dtype=np.uint8)
    b = a.copy()
    ra = walk_nb(kind, codes, values, a, okey, True)
    rb = walk_py(kind, codes, values, b, okey, True)
    assert ra[0] == rb[0] and ra[1] == rb[1]
    np.testing.assert_array_equal(ra[2], rb[2])
    np.testing.assert_array_equal(ra[3], rb[3])
    np.testing.assert_array_equal(a, b)
