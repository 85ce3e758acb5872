"""The .bt writer: read back cell for cell by octomap-python and by Debian's octomap-tools."""

from __future__ import annotations

import os
import subprocess

import numpy as np
import octomap
import pytest

from octopilot import FREE, OCCUPIED, UNKNOWN, OccupancyMap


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
