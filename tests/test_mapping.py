"""Mapping with OctoMap's sensor model: cell for cell what octomap-python's insertPointCloud
builds from the same frames, and the map written as a .bt OctoMap reads."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.mapping import MapBuilder
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.sensors import DepthCamera, rotation
from octopilot.testzone import test_zone_map

octomap = pytest.importorskip("octomap")

BOUNDS = [-20, 20, -10, 10, 0, 3]


@pytest.mark.parametrize("discretize", [False, True])
def test_the_same_map_as_octomaps_insert_point_cloud(tmp_path, discretize):
    truth = test_zone_map()
    cam = DepthCamera(width=106, height=60, noise=0.02)
    ours = MapBuilder(BOUNDS, truth.resolution, max_range=6.0, discretize=discretize)
    tree = octomap.OcTree(truth.resolution)
    poses = [([0, 0, 1], 0.0), ([0, 0, 1], 2.0), ([-3, -6, 1.5], -1.0), ([5, 5, 2.5], 0.7)]
    for k, (p, yaw) in enumerate(poses):
        f = cam.frame(truth, p, rotation(yaw, 0.2), seed=k)
        ours.insert(f.origin, f.points)
        tree.insertPointCloud(f.points, f.origin, maxrange=6.0, discretize=discretize)
    assert tree.writeBinary(str(tmp_path / "ref.bt").encode())
    ref = OccupancyMap.from_octomap(tmp_path / "ref.bt", bounds=BOUNDS)
    got = ours.occupancy()
    assert got.shape == ref.shape and (got.origin_key == ref.origin_key).all()
    assert (got.state == OCCUPIED).sum() > 1000
    assert (got.state == ref.state).all()


def test_max_range_rays_clear_and_mark_nothing(tmp_path):
    b = MapBuilder([0, 10, -1, 1, 0, 2], 0.1, max_range=3.0, discretize=False)
    b.insert([0.55, 0.05, 1.05], np.array([[9.05, 0.05, 1.05]]))  # beyond range: cut at 3 m
    m = b.occupancy()
    assert (m.state == OCCUPIED).sum() == 0
    free = m.cell_centers(np.argwhere(m.state == 0))
    assert free[:, 0].min() == pytest.approx(0.55) and free[:, 0].max() == pytest.approx(3.45)
    # written as a .bt, OctoMap reads the same cells
    path = m.save(tmp_path / "built.bt")
    tree = octomap.OcTree(str(path).encode())
    assert tree.getNumLeafNodes() > 0
    node = tree.search(np.array([2.05, 0.05, 1.05]))
    assert node is not None and not tree.isNodeOccupied(node)


def test_more_scans_than_the_stamps_count_still_match_octomap(tmp_path):
    """The per-scan stamps are a byte and wrap every 255 scans: 300 scans still give
    OctoMap's map."""
    rng = np.random.default_rng(5)
    bounds = [0, 3, 0, 3, 0, 2]
    ours = MapBuilder(bounds, 0.1, discretize=False)
    tree = octomap.OcTree(0.1)
    for _ in range(300):
        o = rng.uniform([0.2, 0.2, 0.2], [2.8, 2.8, 1.8])
        pts = rng.uniform([0.05, 0.05, 0.05], [2.95, 2.95, 1.95], size=(8, 3))
        ours.insert(o, pts)
        tree.insertPointCloud(pts, o)
    assert tree.writeBinary(str(tmp_path / "ref.bt").encode())
    ref = OccupancyMap.from_octomap(tmp_path / "ref.bt", bounds=bounds)
    got = ours.occupancy()
    assert ours.scans == 300 and (got.state == ref.state).all()
