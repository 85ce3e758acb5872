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


def test_the_decimation_filter_equals_its_twin_and_averages_one_surface():
    """The compiled filter against numpy's sorted blocks; every output is the mean of a
    block whose valid pixels all lie within the band about their lower median (one surface:
    never a depth between two surfaces farther apart than the band), NaN where no pixel
    returned, dropped (-1) where the block straddles surfaces or its central pixels did not
    return."""
    from octopilot.sensors import _decimate_nb, decimate_py

    rng = np.random.default_rng(5)
    depth = rng.uniform(0.5, 6.0, (48, 64))
    depth[rng.random(depth.shape) < 0.3] = np.nan
    depth[:8, :8] = np.nan  # blocks with no return at all
    depth[8:16, 8:16] = np.where(np.arange(8)[None, :] < 3, 1.0, 4.0)  # an edge
    depth[16:48, 16:64] = rng.normal(3.0, 0.06, (32, 48))  # one surface, 2% noise
    depth[16:48, 40:48] = np.nan  # no returns...
    depth[20:28, 40:48] = 3.0  # ...but about some centres
    for k in (2, 3, 4, 8):
        out = np.empty((48 // k, 64 // k))
        _decimate_nb(depth, k, 0.08, out)
        np.testing.assert_array_equal(out, decimate_py(depth, k, 0.08))
        assert (out == -1).any()
        out[out == -1] = np.inf  # dropped: the checks below are on the others
        blocks = depth[:out.shape[0] * k, :out.shape[1] * k].reshape(
            out.shape[0], k, out.shape[1], k).transpose(0, 2, 1, 3).reshape(*out.shape, -1)
        fin = np.isfinite(out)
        kept, val = blocks[fin], out[fin]
        lo, hi = np.nanmin(kept, axis=1), np.nanmax(kept, axis=1)
        assert len(val) >= 20  # the surface's blocks are kept
        assert np.all((lo - 1e-12 <= val) & (val <= hi + 1e-12) & (hi <= lo * 1.17))
        np.testing.assert_allclose(val, np.nanmean(kept, axis=1), rtol=1e-12)
        assert np.array_equal(np.isnan(out), np.isnan(blocks).all(axis=2))
    edge = np.full((8, 8), 4.0)
    edge[:, :3] = 1.0  # 3 of 8 columns see a pole at 1 m, the others a wall at 4 m
    out = np.empty((1, 1))
    _decimate_nb(edge, 8, 0.08, out)
    assert out[0, 0] == -1.0  # two surfaces: neither 4 m (the pole's cells) nor 2.875 m
    edge[:, :5] = 1.0  # the pole covers the centre too: the centre ray would cross it
    _decimate_nb(edge, 8, 0.08, out)
    assert out[0, 0] == -1.0  # but the block still straddles the wall: dropped
    edge[:, 3:5], edge[:, :3] = 1.0, 4.0  # a thin pole across the centre only
    _decimate_nb(edge, 8, 0.08, out)
    assert out[0, 0] == -1.0  # read at 4 m the centre ray would clear the pole: dropped
    edge[:, :4], edge[:, 4:] = 4.0, 1.0  # half and half, the pole's edge through the centre
    _decimate_nb(edge, 8, 0.08, out)
    assert out[0, 0] == -1.0  # the median is the pole's 1 m, the centre ray may pass beside it
    edge[:] = 4.0
    edge[::2] = 4.1  # one surface, its pixels within the band: their mean, not the median
    _decimate_nb(edge, 8, 0.08, out)
    assert out[0, 0] == pytest.approx(4.05, abs=1e-12)


def test_the_neighbourhood_rule_equals_its_twin_reads_planes_and_drops_far_steps():
    """Blocks whose 3 x 3 neighbourhood lies on one plane (in inverse depth) are read at the
    plane; far blocks that do not (a step, a neighbour without a return, the image's border)
    are dropped, near ones kept as they are; the compiled rule equals its twin."""
    from octopilot.sensors import _planar_nb, planar_py

    rng = np.random.default_rng(3)
    u, v = np.meshgrid(np.arange(40), np.arange(30))
    plane = 1.0 / (0.25 + 0.002 * u - 0.001 * v)  # a tilted wall, 3.3-5.3 m
    img = plane * (1 + rng.normal(0, 0.005, plane.shape))  # blocks' means: 0.5% noise
    img[10:20, 25:] *= 1.15  # a step of 15% (a shelf's front and the boards behind)
    true = plane.copy()
    true[10:20, 25:] *= 1.15
    img[3, 3] = np.nan  # no return
    img[5, 30] = -1.0  # dropped by the decimation
    near = img.copy()
    near[:, :12] = 1.0 / (1.0 + 0.01 * u[:, :12])  # a near surface, ~1 m
    near[15, 5] = 1.3  # something nearer than 3 m off its neighbours' plane
    for x in (img, near):
        out = np.empty_like(x)
        _planar_nb(x, 3.0, 0.02, out)
        np.testing.assert_array_equal(out, planar_py(x, 3.0, 0.02))
    out = np.empty_like(img)
    _planar_nb(img, 3.0, 0.02, out)
    read = out > 0
    assert read.mean() > 0.7  # most of the wall is read...
    inner = read.copy()
    inner[9:21, 24:] = False
    assert np.std(out[inner] / plane[inner] - 1) < 0.0025  # ...at a third of the noise
    assert np.abs(out[read] / true[read] - 1).max() < 0.01  # none between the step's faces
    assert not read[0].any() and not read[:, -1].any()  # the border: too far to keep alone
    assert not read[2:5, 2:5].any() and np.isnan(out[3, 3])  # beside the hole, the hole NaN
    assert not read[9, 24:].any() and not read[19:21, 25:].any()  # the step's edges dropped
    out = np.empty_like(near)
    _planar_nb(near, 3.0, 0.02, out)
    assert out[15, 5] == 1.3  # near: kept as it is, not read on its neighbours' plane
    assert out[0, 0] == near[0, 0]  # the near border too


def test_a_decimated_camera_sees_the_wall_with_less_noise_through_block_centres():
    m = OccupancyMap.from_boxes([(3, 3.5, -4, 4, 0, 3)], resolution=0.1,
                                bounds=[0, 12, -4, 4, 0, 3])
    raw = DepthCamera(width=128, height=96)
    dec = DepthCamera(width=128, height=96, decimation=4)
    fr, fd = raw.frame(m, [1.5, 0, 1.5], seed=2), dec.frame(m, [1.5, 0, 1.5], seed=2)
    assert fd.depth.shape == (24, 32) and len(fd.points) == 24 * 32
    # a block on the image's border (1.5 m away, nearer than PLANAR_NEAR: kept alone) reads
    # the mean of 16 Gaussian depths: 1 / 4 of one's sigma (the median's would be 1.25 / 4);
    # one inside it reads the plane of its 3 x 3 blocks' means: 1 / 12
    err = (fd.points[:, 0] - 3.0).reshape(24, 32)
    border = np.ones((24, 32), bool)
    border[1:-1, 1:-1] = False
    raw_sigma = np.std(fr.points[:, 0] - 3.0)
    assert 0.2 < np.std(err[border]) / raw_sigma < 0.3
    assert 0.06 < np.std(err[~border]) / raw_sigma < 0.11
    exact = DepthCamera(width=128, height=96, decimation=4, noise=0.0).frame(m, [1.5, 0, 1.5])
    np.testing.assert_allclose(exact.points[:, 0], 3.0, atol=1e-3)
    # the rays of the filtered image pass through the blocks' centres
    u = (np.arange(32) * 4 + 2.0 - 64.0) / dec.fx
    np.testing.assert_allclose(exact.points_body[:32, 1], -u * exact.points_body[:32, 0],
                               atol=1e-9)
    back = dec.frame(m, [4, 0, 1.5])
    assert len(back.points) == 0 and len(back.misses) == 24 * 32


@pytest.mark.parametrize("k", [0, 9, 2.5, "4"])
def test_a_decimation_that_is_not_a_whole_1_to_8_is_refused(k):
    with pytest.raises(InputError, match="decimation"):
        DepthCamera(decimation=k)
