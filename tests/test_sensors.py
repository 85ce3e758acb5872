"""Simulated sensors: the compiled ray caster against its slow twin, and frames with known
answers."""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.errors import InputError
from octopilot.occupancy import OccupancyMap
from octopilot.sensors import DepthCamera, Lidar, cast_rays, cast_rays_py, rotation
from octopilot.testzone import test_zone_map


def test_the_caster_equals_its_twin_on_the_test_zone():
    m = test_zone_map()
    rng = np.random.default_rng(3)
    d = rng.normal(size=(120, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for origin in ([0, 0, 1], [-5, -7.5, 2.2], [12.3, 4.1, 0.4]):
        fast = cast_rays(m, origin, d, 8.0)
        slow = cast_rays_py(m, np.asarray(origin, float), d, 8.0)
        assert (np.isfinite(fast) == np.isfinite(slow)).all()
        fin = np.isfinite(fast)
        # the twin steps a hundredth of a cell: it finds the face up to that late; the
        # caster reports a ten-thousandth of a cell past the face
        eps = 1e-4 * m.resolution + 1e-9
        assert np.all(fast[fin] <= slow[fin] + eps)
        assert np.all(slow[fin] - fast[fin] <= m.resolution / 100 + eps)


def test_a_depth_camera_sees_a_wall_at_its_distance_and_nothing_beyond_range():
    m = OccupancyMap.from_boxes([(3, 3.5, -4, 4, 0, 3)], resolution=0.1,
                                bounds=[0, 12, -4, 4, 0, 3])
    cam = DepthCamera(width=64, height=48, noise=0.0)
    f = cam.frame(m, [1, 0, 1.5])
    assert np.nanmax(np.abs(f.depth - 2.0)) < 1e-3  # the wall fills the view, 2 m ahead
    assert np.allclose(f.points[:, 0], 3.0, atol=1e-3) and len(f.misses) == 0
    back = cam.frame(m, [4, 0, 1.5])  # beyond the wall: nothing within 8 m
    assert np.isnan(back.depth).all() and len(back.points) == 0
    assert len(back.misses) == 64 * 48
    noisy = DepthCamera(width=64, height=48).frame(m, [1, 0, 1.5], seed=1)
    assert np.nanstd(noisy.depth) / 2.0 == pytest.approx(0.02, rel=0.05)  # 2% at 1 sigma


def test_a_lidar_in_a_box_sees_its_walls():
    walls = [(-5, -4.9, -5, 5, 0, 4), (4.9, 5, -5, 5, 0, 4), (-5, 5, -5, -4.9, 0, 4),
             (-5, 5, 4.9, 5, 0, 4)]
    m = OccupancyMap.from_boxes(walls, resolution=0.1, bounds=[-5, 5, -5, 5, 0, 4])
    f = Lidar().frame(m, [0.05, 0.05, 2.0], rotation(0.3))
    assert len(f.points) == 16 * 1800  # every ray returns
    r = np.abs(f.points[:, :2]).max(axis=1)
    assert np.all(np.abs(r - 4.9) < 1e-3)  # on the walls' inner faces
    with pytest.raises(InputError, match="outside the map"):
        Lidar().frame(m, [9, 0, 2])


@pytest.mark.parametrize("sensor", [DepthCamera(width=64, height=36, noise=0.0),
                                    Lidar(beams=8, az_step_deg=2.0)])
def test_a_shorter_cast_range_keeps_the_near_returns_and_turns_the_far_ones_into_misses(sensor):
    """Frames cast only as far as the mapper looks (explore's cast_limit): returns within the
    range are the same points, those beyond it come back as misses."""
    m = OccupancyMap.from_boxes([(2.0, 2.3, -3, 3, 0, 3), (5.0, 5.3, -9, 9, 0, 3)],
                                resolution=0.1, bounds=[-6, 6, -9, 9, 0, 3])
    p, rot = [0.0, 1.5, 1.5], rotation(0.0)
    full = sensor.frame(m, p, rot)
    near = sensor.frame(m, p, rot, cast_range=3.0)
    r_full = np.linalg.norm(full.points - p, axis=1)
    assert (r_full < 3.0).any() and (r_full > 3.5).any()  # both walls in view
    # the camera's range is depth along its axis, the lidar's along each beam
    measure = full.points_body[:, 0] if isinstance(sensor, DepthCamera) else r_full
    keep = full.points[measure <= 3.0]
    np.testing.assert_allclose(np.sort(near.points, axis=0), np.sort(keep, axis=0), atol=1e-9)
    assert len(near.misses) == len(full.misses) + len(full.points) - len(keep)
    assert sensor.cast_limit(3.0) >= 3.0
