"""OccupancyMap: construction, key-grid alignment, reading real OctoMap files, bad files."""

from __future__ import annotations

import os

import numpy as np
import octomap
import pytest
from scipy import ndimage

from octopilot import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from octopilot.errors import InputError, MapFormatError
from octopilot.occupancy import _paint_cubes, _paint_cubes_py


def test_from_boxes_marks_exactly_the_overlapped_cells():
    m = OccupancyMap.from_boxes([(0.2, 0.4, 0.0, 0.1, 0.0, 0.1)], resolution=0.1,
                                bounds=[0, 1, 0, 1, 0, 1])
    occ = np.argwhere(m.state == OCCUPIED)
    # faces on cell faces do not grow the box: cells x 2..3, y 0, z 0
    assert occ.tolist() == [[2, 0, 0], [3, 0, 0]]
    m2 = OccupancyMap.from_boxes([(0.25, 0.31, 0.0, 0.1, 0.0, 0.1)], resolution=0.1,
                                 bounds=[0, 1, 0, 1, 0, 1])
    assert np.argwhere(m2.state == OCCUPIED)[:, 0].tolist() == [2, 3]


def test_grid_is_the_octree_key_grid():
    m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[-0.25, 0.25, 0, 0.1, 0, 0.1])
    assert m.shape == (6, 1, 1)
    assert m.origin == pytest.approx([-0.3, 0, 0])
    assert m.origin_key.tolist() == [32768 - 3, 32768, 32768]
    # the planning bounds are kept as asked, the grid covers them
    assert m.bounds[0].tolist() == [-0.25, 0, 0]
    tree = octomap.OcTree(0.1)
    key = tree.coordToKey(np.array([-0.25, 0.05, 0.05]))
    assert int(key[0]) == m.origin_key[0] + m.index_of([[-0.25, 0.05, 0.05]])[0, 0]


def test_from_array_checks_alignment_and_values():
    s = np.zeros((2, 2, 2), np.uint8)
    with pytest.raises(InputError, match="multiple of the resolution"):
        OccupancyMap.from_array(s, resolution=0.1, origin=(0.05, 0, 0))
    with pytest.raises(InputError, match="FREE=0"):
        OccupancyMap.from_array(s + 7, resolution=0.1)
    with pytest.raises(InputError, match="resolution"):
        OccupancyMap.from_array(s, resolution=0)
    m = OccupancyMap.from_array(np.ones((2, 2, 2), bool), resolution=0.1, origin=(-0.2, 0, 0))
    assert m.counts() == {"free": 0, "occupied": 8, "unknown": 0}


def test_bounds_validation():
    with pytest.raises(InputError, match="xmin must be < xmax"):
        OccupancyMap.empty([1, 0, 0, 1, 0, 1], resolution=0.1)
    with pytest.raises(InputError, match="finite"):
        OccupancyMap.empty([0, np.nan, 0, 1, 0, 1], resolution=0.1)
    with pytest.raises(InputError):
        OccupancyMap.empty([0, 1, 0, 1], resolution=0.1)


def test_unknown_policy_sets_blocked():
    s = np.full((3, 3, 3), FREE, np.uint8)
    s[1, 1, 1] = UNKNOWN
    s[0, 0, 0] = OCCUPIED
    free = OccupancyMap.from_array(s, resolution=0.1)
    occ = free.with_unknown("occupied")
    assert free.blocked.sum() == 1 and occ.blocked.sum() == 2
    with pytest.raises(InputError, match="unknown must be"):
        free.with_unknown("maybe")


def test_clearance_field_matches_scipy_twin():
    rng = np.random.default_rng(3)
    s = np.where(rng.random((20, 17, 9)) < 0.05, OCCUPIED, FREE).astype(np.uint8)
    m = OccupancyMap.from_array(s, resolution=0.05)
    ref = ndimage.distance_transform_edt(s != OCCUPIED, sampling=0.05)
    np.testing.assert_allclose(m.clearance_field, ref, rtol=1e-5, atol=1e-6)
    assert m.clearance_field.dtype == np.float32


def test_clearance_field_unknown_occupied_counts_outside_as_blocked():
    m = OccupancyMap.empty([0, 1, 0, 1, 0, 1], resolution=0.1, unknown="occupied")
    assert m.clearance_field[0, 5, 5] == pytest.approx(0.1)
    assert np.isinf(OccupancyMap.empty([0, 1, 0, 1, 0, 1], resolution=0.1).clearance_field).all()


def test_paint_kernel_matches_twin():
    rng = np.random.default_rng(0)
    lo = rng.integers(-4, 12, size=(40, 3))
    n = 2 ** rng.integers(0, 3, size=40)
    v = rng.integers(0, 3, size=40).astype(np.uint8)
    a = np.full((10, 9, 8), 9, np.uint8)
    b = a.copy()
    _paint_cubes(a, lo, n, v)
    _paint_cubes_py(b, lo, n, v)
    np.testing.assert_array_equal(a, b)


def _tree_with_depths(path):
    """A real tree made by octomap-python: an 8-cell block (pruned to one depth-15 leaf),
    a single occupied voxel, and free voxels."""
    t = octomap.OcTree(0.1)
    for x in (0.05, 0.15):
        for y in (0.05, 0.15):
            for z in (0.05, 0.15):
                t.updateNode(np.array([x, y, z]), True)
    t.updateNode(np.array([0.55, 0.05, 0.05]), True)
    for x in np.arange(0.25, 0.5, 0.1):
        t.updateNode(np.array([x, 0.05, 0.05]), False)
    t.writeBinary(os.fsencode(path))
    return t


def test_from_octomap_reads_real_tree_with_leaves_at_every_depth(tmp_path):
    p = tmp_path / "t.bt"
    t = _tree_with_depths(p)
    assert t.getNumLeafNodes() < 8 + 1 + 3  # the block was pruned into a bigger leaf
    m = OccupancyMap.from_octomap(p, bounds=[0, 0.6, 0, 0.2, 0, 0.2])
    assert m.shape == (6, 2, 2)
    assert (m.state[0:2, 0:2, 0:2] == OCCUPIED).all()  # whole cube of the depth-15 leaf
    assert m.state[5, 0, 0] == OCCUPIED
    assert (m.state[2:5, 0, 0] == FREE).all()
    assert m.state[3, 1, 1] == UNKNOWN


def test_bounds_larger_than_tree_are_unknown(tmp_path):
    p = tmp_path / "t.bt"
    _tree_with_depths(p)
    m = OccupancyMap.from_octomap(p, bounds=[-1, 1, -1, 1, -1, 1])
    c = m.counts()
    assert c["occupied"] == 9 and c["free"] == 3
    assert c["unknown"] == 20 * 20 * 20 - 12
    default = OccupancyMap.from_octomap(p)  # the tree's bounding box
    assert default.bounds.tolist() == [[0, 0, 0], [0.6, 0.2, 0.2]]


def test_reads_ot_files(tmp_path, octomap_tools):
    import subprocess

    bt = tmp_path / "t.bt"
    _tree_with_depths(bt)
    ot = tmp_path / "t.ot"
    subprocess.run([octomap_tools["convert_octree"], str(bt), str(ot)], check=True,
                   capture_output=True)
    a = OccupancyMap.from_octomap(bt)
    b = OccupancyMap.from_octomap(ot)
    np.testing.assert_array_equal(a.state, b.state)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "empty"),
        (b"hello, I am a text file\nnothing to see\n", "not an OctoMap file"),
        (bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8)),
         "not an OctoMap file"),
        (b"# Octomap OcTree binary file\nid OcTree\nsize 10\nres 0.1\n", "truncated"),
        (b"# Octomap OcTree file\nid ColorOcTree\nsize 1\nres 0.1\ndata\n\x00", "unsupported"),
    ],
    ids=["empty", "text", "random", "no-data", "color-ot"],
)
def test_bad_files_raise_map_format_error(tmp_path, content, match):
    p = tmp_path / "bad.bt"
    p.write_bytes(content)
    with pytest.raises(MapFormatError, match=match):
        OccupancyMap.from_octomap(p)


def test_truncated_bt_is_refused(tmp_path):
    p = tmp_path / "t.bt"
    m = OccupancyMap.from_boxes([(0.2, 0.5, 0.2, 0.5, 0, 0.3)], resolution=0.1,
                                bounds=[0, 1, 0, 1, 0, 1])
    m.save(p)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 7])
    with pytest.raises(MapFormatError, match="truncated|corrupt"):
        OccupancyMap.from_octomap(p)


def test_missing_file(tmp_path):
    with pytest.raises(MapFormatError, match="not found"):
        OccupancyMap.from_octomap(tmp_path / "nope.bt")


def test_npz_round_trip_and_crop(tmp_path):
    m = OccupancyMap.from_boxes([(0.2, 0.5, 0.2, 0.5, 0, 0.3)], resolution=0.1,
                                bounds=[0, 1, 0, 1, 0, 1])
    p = m.save(tmp_path / "m.npz")
    back = OccupancyMap.load(p)
    np.testing.assert_array_equal(back.state, m.state)
    assert back.bounds.tolist() == m.bounds.tolist()
    crop = OccupancyMap.load(p, bounds=[-0.5, 0.5, 0, 1, 0, 1])
    assert crop.shape == (10, 10, 10)
    assert (crop.state[:5] == UNKNOWN).all()
    np.testing.assert_array_equal(crop.state[5:], m.state[:5])


def test_huge_extents_are_one_clear_error_without_numpy_warnings():
    import warnings

    from octopilot.errors import InputError

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "invalid value encountered in cast" fails
        with pytest.raises(InputError, match="bounds exceed what an OctoMap"):
            OccupancyMap.empty([-1e30, 1e30, -1, 1, 0, 1], resolution=0.05)
        m = OccupancyMap.from_boxes([(-1e30, 1e30, -0.5, 0.5, 0, 1)], resolution=0.1,
                                    bounds=[-1, 1, -1, 1, 0, 1])
        assert m.state[:, 5:15, :].all()
