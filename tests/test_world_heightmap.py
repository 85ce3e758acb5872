"""Heightmap terrain: Gazebo's mapping from image to heights, orientation, placement, bad files.

The expected surfaces are computed here another way than octopilot's: scipy's bilinear grid
interpolator for the twice-per-pixel vertices and matplotlib's linear triangle interpolator
for the surface between them, on triangles written out from ODE's split.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import octomap
import pytest
from PIL import Image

from octopilot.cli import main
from octopilot.errors import WorldError
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.world import Heightmap, read_world, world_to_map
from octopilot.world import voxelize as vx
from octopilot.world.heightmap import (
    HeightmapImage,
    max_elevation,
    read_heightmap_image,
    terrain_heights,
)

RES = 0.25


def terrain_world(tmp_path, image, *, size=(8, 8, 4), pos=(0, 0, 0), pose="", uri=None,
                  name="terrain.png", extra=""):
    """A world with one static heightmap model (the image saved beside it)."""
    if image is not None:
        (image if isinstance(image, Image.Image) else Image.fromarray(image)).save(
            tmp_path / name)
    pose_el = f"<pose>{pose}</pose>" if pose else ""
    w = tmp_path / "terrain.world"
    w.write_text(f"""<sdf version="1.6"><world name="w">
      <model name="hills"><static>true</static>{pose_el}<link name="l"><collision name="c">
        <geometry><heightmap><uri>{uri or name}</uri>
          <size>{' '.join(map(str, size))}</size><pos>{' '.join(map(str, pos))}</pos>
        </heightmap></geometry></collision></link></model>{extra}
    </world></sdf>""")
    return w


def expected_surface(pixels, size, pos_z, top, x, y):
    """World z of Gazebo's terrain at points (x, y), computed independently.

    pixels : (w, w) values, top row first; ``top`` the value that maps to ``size[2]``.
    """
    import matplotlib.tri as mtri
    from scipy.interpolate import RegularGridInterpolator

    w = pixels.shape[0]
    n = 2 * w - 1
    bilinear = RegularGridInterpolator((np.arange(w), np.arange(w)), pixels / top * size[2])
    r, c = np.mgrid[0:n, 0:n]
    vert = bilinear(np.stack([r.ravel() / 2.0, c.ravel() / 2.0], axis=1)) + pos_z
    vx_ = -size[0] / 2 + c.ravel() * size[0] / (n - 1)
    vy_ = size[1] / 2 - r.ravel() * size[1] / (n - 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()  # (r, c), (r, c+1)
    cc, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()  # (r+1, c), (r+1, c+1)
    tris = np.concatenate([np.stack([a, b, cc], 1), np.stack([d, b, cc], 1)])
    interp = mtri.LinearTriInterpolator(mtri.Triangulation(vx_, vy_, tris), vert)
    return np.asarray(interp(x, y).filled(np.nan))


def smooth_image(w, seed, lo=10, hi=250):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:w, 0:w] / (w - 1)
    f = sum(rng.uniform(-1, 1) * np.sin(rng.uniform(1, 3) * x + rng.uniform(0, 6))
            * np.cos(rng.uniform(1, 3) * y + rng.uniform(0, 6)) for _ in range(4))
    f = (f - f.min()) / (f.max() - f.min())
    return np.round(lo + f * (hi - lo)).astype(np.uint8)


def column_check(m, surface_of, base, hx, hy, slack):
    """Cells well under the surface (and over the base) must be occupied, well over it free."""
    occ = m.state == OCCUPIED
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in m.shape], indexing="ij"), -1)
    cen = m.origin + (idx + 0.5) * m.resolution
    x, y, z = cen[..., 0], cen[..., 1], cen[..., 2]
    inside = (np.abs(x) < hx - m.resolution) & (np.abs(y) < hy - m.resolution)
    s = np.full(x.shape[:2], np.nan)
    cols = inside[:, :, 0]
    s[cols] = surface_of(x[:, :, 0][cols], y[:, :, 0][cols])
    s = s[:, :, None]
    lo, hi = z - m.resolution / 2, z + m.resolution / 2
    must = inside & (hi <= s - slack) & (lo >= base)
    never = inside & (lo >= s + slack)
    outside = (np.abs(x) > hx + m.resolution) | (np.abs(y) > hy + m.resolution)
    assert must.sum() > 100 and never.sum() > 100
    assert np.all(occ[must]), f"{int((~occ[must]).sum())} cells under the surface are free"
    assert not np.any(occ[never]), f"{int(occ[never].sum())} cells over the surface occupied"
    assert not np.any(occ[outside]), "cells beyond the terrain's edge are occupied"
    return occ


# -- the mapping from pixels to heights ---------------------------------------------------

def test_heights_follow_the_image_bilinearly_under_odes_triangles(tmp_path):
    img = smooth_image(17, seed=4, hi=255)
    assert img.max() == 255 and 1 not in img  # the brightest pixel maps to size z
    size, pos_z = (16.0, 12.0, 3.0), 2.0
    w = terrain_world(tmp_path, img, size=size, pos=(0, 0, pos_z))
    conv = world_to_map(w, resolution=RES, env={})
    (hm,) = conv.world.shapes
    assert isinstance(hm, Heightmap) and hm.heights.shape == (33, 33)
    assert hm.base == pytest.approx(pos_z - 1.0)  # ODE's 1 m thickness under pos.z
    # the vertices themselves, against the independent surface
    n = 33
    r, c = np.mgrid[0:n, 0:n]
    xv = -size[0] / 2 + c * size[0] / (n - 1)
    yv = size[1] / 2 - r * size[1] / (n - 1)
    ref = expected_surface(img.astype(float), size, pos_z, 255.0, xv.ravel(), yv.ravel())
    np.testing.assert_allclose(hm.heights.ravel(), ref, atol=1e-5)
    # the cells: solid under the surface, free over it (one cell of slack on slopes, enough
    # while the terrain is no steeper than 1: a cell's corner is res / sqrt(2) from its centre)
    slope = max(np.abs(np.diff(hm.heights, axis=1)).max() / (size[0] / (n - 1)),
                np.abs(np.diff(hm.heights, axis=0)).max() / (size[1] / (n - 1)))
    assert 0.1 < slope < 1.0
    column_check(conv.map, lambda x, y: expected_surface(img.astype(float), size, pos_z, 255.0,
                                                         x, y),
                 hm.base, size[0] / 2, size[1] / 2, slack=RES)


def test_heights_are_normalised_by_the_brightest_pixel(tmp_path):
    img = np.full((9, 9), 40, np.uint8)
    img[4, 4] = 160  # no pixel of 1 or 255: the maximum is 160/255
    w = terrain_world(tmp_path, img, size=(8, 8, 5))
    (hm,) = read_world(w, env={}).shapes
    assert hm.heights.max() == pytest.approx(5.0, abs=1e-5)
    assert hm.heights.min() == pytest.approx(40 / 160 * 5.0, abs=1e-5)
    m = world_to_map(w, resolution=RES, env={}).map
    top = np.argwhere(m.state == OCCUPIED)[:, 2].max()
    assert m.origin[2] + (top + 1) * RES == pytest.approx(5.0)  # the peak's cell reaches 5 m


def test_a_pixel_of_one_counts_as_full_scale_as_in_gazebo_classic():
    # Color::Clamp divides a channel by 255 only when it is above 1
    px = np.full((5, 5, 1), 100)
    img = HeightmapImage(path=None, pixels=px, bits=8, colour=False, palette=False)
    assert max_elevation(img) == pytest.approx(100 / 255, abs=1e-7)
    assert terrain_heights(img, 3.0).max() == pytest.approx(3.0, abs=1e-5)
    px[2, 2, 0] = 1
    assert max_elevation(img) == 1.0
    assert terrain_heights(img, 3.0).max() == pytest.approx(100 / 255 * 3.0, abs=1e-5)
    assert terrain_heights(HeightmapImage(None, np.zeros((3, 3, 1), int), 8, False, False),
                           3.0).max() == 0.0


def test_sixteen_bit_greyscale(tmp_path):
    img16 = (np.arange(25, dtype=np.uint16).reshape(5, 5) * 1500 + 1000)
    Image.fromarray(img16).save(tmp_path / "t16.png")
    hi = read_heightmap_image(tmp_path / "t16.png")
    assert hi.bits == 16 and hi.pixels[..., 0].max() == 37000
    h = terrain_heights(hi, 10.0)
    np.testing.assert_allclose(h[::2, ::2], img16 / 37000 * 10.0, atol=1e-5)


def test_rgb_grey_equals_greyscale_and_colour_uses_blue(tmp_path):
    img = smooth_image(9, seed=2)
    Image.fromarray(img).save(tmp_path / "l.png")
    Image.fromarray(np.repeat(img[:, :, None], 3, axis=2)).save(tmp_path / "rgb.png")
    Image.fromarray(img).save(tmp_path / "l.jpg", quality=100)
    grey = terrain_heights(read_heightmap_image(tmp_path / "l.png"), 4.0)
    rgb = read_heightmap_image(tmp_path / "rgb.png")
    assert not rgb.colour
    np.testing.assert_array_equal(terrain_heights(rgb, 4.0), grey)
    jpg = terrain_heights(read_heightmap_image(tmp_path / "l.jpg"), 4.0)
    assert np.abs(jpg - grey).max() < 0.2  # JPEG is lossy, but it is read
    colour = np.zeros((9, 9, 3), np.uint8)
    colour[..., 0] = 250  # red: ignored by Gazebo classic on x86
    colour[..., 2] = img  # blue: the heights
    w = terrain_world(tmp_path, colour, size=(8, 8, 4), name="colour.png")
    world = read_world(w, env={})
    np.testing.assert_array_equal(world.shapes[0].heights, grey)
    assert any("colour" in n and "blue" in n for n in world.notices)


# -- orientation and placement ------------------------------------------------------------

def test_top_left_pixel_is_the_minus_x_plus_y_corner(tmp_path):
    img = np.zeros((5, 5), np.uint8)
    img[0, 0] = 255  # top-left: 4 m at (-4, +4)
    img[0, 4] = 128  # top-right: 2 m at (+4, +4), so a transpose or a flip shows
    w = terrain_world(tmp_path, img, size=(8, 8, 4))
    m = world_to_map(w, resolution=RES, env={}).map
    occ = m.state == OCCUPIED
    tops = np.where(occ.any(axis=2), occ.shape[2] - 1 - np.argmax(occ[:, :, ::-1], axis=2), -1)
    top_z = m.origin[2] + (tops + 1) * RES

    def at(x, y):
        i, j, _ = m.index_of([[x, y, 0.0]])[0]
        return top_z[i, j]

    e = 4 - RES / 2
    assert at(-e, e) == pytest.approx(4.0, abs=RES)
    assert at(e, e) == pytest.approx(2.0, abs=RES)
    assert at(-e, -e) <= RES and at(e, -e) <= RES and at(0, 0) <= RES
    assert top_z.max() == pytest.approx(4.0, abs=RES)
    i, j = np.unravel_index(np.argmax(top_z), top_z.shape)
    assert m.origin[0] + i * RES < -3.5 and m.origin[1] + (j + 1) * RES > 3.5


def test_terrain_stays_on_the_world_origin_whatever_the_pose_as_gazebo_physics(tmp_path):
    img = smooth_image(9, seed=7)
    plain = world_to_map(terrain_world(tmp_path, img), resolution=RES, env={})
    moved = world_to_map(terrain_world(tmp_path, img, pose="10 -3 0 0 0 0.7", pos=(5, 1, 0)),
                         resolution=RES, env={})
    np.testing.assert_array_equal(moved.map.state, plain.map.state)
    np.testing.assert_allclose(moved.map.bounds, plain.map.bounds)
    (note,) = [n for n in moved.notices if "heightmap" in n]
    assert "hills::l::c" in note and "#2167" in note and "#2996" in note and "pos" in note
    assert not [n for n in plain.notices if "heightmap" in n]
    raised = world_to_map(terrain_world(tmp_path, img, pos=(0, 0, 3.5)), resolution=RES, env={})
    assert raised.map.bounds[0, 2] == pytest.approx(plain.map.bounds[0, 2] + 3.5)


def test_default_bounds_cover_the_surface_and_the_bottom_layer_is_solid(tmp_path):
    img = smooth_image(9, seed=3, lo=60, hi=200)
    w = terrain_world(tmp_path, img, size=(6, 4, 2), pos=(0, 0, 1),
                      extra="""<model name="post"><pose>0 0 5 0 0 0</pose><link name="l">
                      <collision name="c"><geometry><box><size>0.5 0.5 1</size></box>
                      </geometry></collision></link></model>""")
    conv = world_to_map(w, resolution=RES, env={}, margin=0.5)
    hm = next(s for s in conv.world.shapes if isinstance(s, Heightmap))
    b = conv.map.bounds
    np.testing.assert_allclose(b[:, :2], [[-3.5, -2.5], [3.5, 2.5]])
    assert b[0, 2] == pytest.approx(hm.heights.min() - 0.5)  # the surface, not the 1 m slab
    assert b[1, 2] == pytest.approx(5.5 + 0.5)  # the post on top
    m = conv.map
    i0, j0, _ = m.index_of([[-2.9, -1.9, b[0, 2] + 0.01]])[0]
    i1, j1, _ = m.index_of([[2.9, 1.9, b[0, 2] + 0.01]])[0]
    assert np.all(m.state[i0:i1 + 1, j0:j1 + 1, 0] == OCCUPIED)  # no free gap under the ground


def test_heightmap_kernel_equals_clipping_twin():
    rng = np.random.default_rng(11)
    for trial in range(30):
        n = int(rng.choice([3, 5, 9]))
        hts = rng.uniform(1.0, 3.0, (n, n))
        if trial % 3 == 0:
            hts = np.round(hts * 4) / 4  # flat parts and heights on cell faces
        hx, hy = (1.0, 1.0) if trial % 2 else tuple(rng.uniform(0.5, 2.0, 2))
        res = float(rng.choice([0.125, 0.25, 0.3]))
        okey = np.array([32768 - int(2 * hx / res) - 2, 32768 - int(2 * hy / res) - 2, 32766])
        shape = (int(4 * hx / res) + 6, int(4 * hy / res) + 6, int(4 / res) + 4)
        i0, i1 = np.zeros(3, np.int64), np.array(shape, np.int64)
        for surface in (False, True):
            a, b = np.zeros(shape, np.uint8), np.zeros(shape, np.uint8)
            vx._heightmap_nb(a, okey, res, i0, i1, hts, hx, hy, 0.5, vx.TOL, surface)
            vx._heightmap_py(b, okey, res, i0, i1, hts, hx, hy, 0.5, vx.TOL, surface)
            assert a.sum() > 0
            np.testing.assert_array_equal(a, b, err_msg=f"trial {trial}, surface {surface}")


def test_flat_terrain_on_cell_faces_is_exact_and_surface_only_is_a_shell(tmp_path):
    # 1 m of solid under pos.z, a 1 m plateau (all pixels equal): faces on cell faces
    w = terrain_world(tmp_path, np.full((5, 5), 200, np.uint8), size=(4, 4, 1), pos=(0, 0, 0))
    conv = world_to_map(w, resolution=RES, env={}, bounds=[-3, 3, -3, 3, -2, 2])
    occ = conv.map.state == OCCUPIED
    cen = conv.map.cell_centers(np.argwhere(np.ones(occ.shape, bool)))
    expect = ((np.abs(cen[:, 0]) < 2) & (np.abs(cen[:, 1]) < 2) & (cen[:, 2] > -1)
              & (cen[:, 2] < 1)).reshape(occ.shape)
    np.testing.assert_array_equal(occ, expect)
    hollow = world_to_map(w, resolution=RES, env={}, bounds=[-3, 3, -3, 3, -2, 2],
                          surface_only=True).map.state == OCCUPIED
    assert 0 < hollow.sum() < occ.sum() and np.all(occ[hollow])
    assert hollow.sum() == occ.sum() - (16 - 2) ** 2 * (8 - 2)  # the inner cells are gone


# -- the command line, the Python API and OctoMap ------------------------------------------

def test_cli_and_api_agree_and_octomap_reads_the_bt(tmp_path, capsys):
    img = smooth_image(17, seed=9)
    w = terrain_world(tmp_path, img, size=(12, 12, 3), pos=(0, 0, 0.5))
    out = tmp_path / "terrain.bt"
    assert main(["convert", str(w), "-o", str(out), "--resolution", str(RES)]) == 0
    assert capsys.readouterr().out.startswith("terrain.world: 1 models, 1 shapes, ")
    api = world_to_map(w, resolution=RES, env={})
    back = OccupancyMap.load(out)
    np.testing.assert_array_equal(back.state, api.map.state)
    tree = octomap.OcTree(0.1)
    assert tree.readBinary(os.fsencode(out))
    top = float(img.max())
    rng = np.random.default_rng(1)
    occ_idx = np.argwhere(back.state == OCCUPIED)
    idx = np.vstack([np.stack([rng.integers(0, n, 1500) for n in back.shape], axis=1),
                     occ_idx[rng.choice(len(occ_idx), 500)]])
    for c, s in zip(back.cell_centers(idx), back.state[tuple(idx.T)], strict=True):
        assert tree.isNodeOccupied(tree.search(c)) == (s == OCCUPIED)
    # and octomap's own view of one column: solid under the surface, free over it
    z = expected_surface(img.astype(float), (12, 12, 3), 0.5, top, np.array([1.1]),
                         np.array([-2.3]))[0]
    assert tree.isNodeOccupied(tree.search(np.array([1.1, -2.3, z - 2 * RES])))
    assert not tree.isNodeOccupied(tree.search(np.array([1.1, -2.3, z + 3 * RES])))


@pytest.mark.parametrize("case, pattern", [
    ("missing", "heightmap image not found"),
    ("text", "is not a PNG or JPEG image"),
    ("nonsquare", "is 5x9 pixels: Gazebo needs a square image of 2^n+1 pixels"),
    ("six", "is 6x6 pixels: Gazebo needs a square image of 2^n+1 pixels"),
    ("tiff", "DEM heightmaps (GeoTIFF"),
    ("negative", "heightmap size z must be >= 0"),
    ("nouri", "heightmap without <uri>"),
])
def test_bad_heightmaps_are_one_line_and_exit_2(tmp_path, case, pattern):
    img = np.zeros((5, 5), np.uint8)
    kw: dict = {}
    if case == "missing":
        img = None
    elif case == "text":
        (tmp_path / "terrain.png").write_text("not an image")
        img = None
    elif case == "nonsquare":
        img = np.zeros((9, 5), np.uint8)
    elif case == "six":
        img = np.zeros((6, 6), np.uint8)
    elif case == "tiff":
        kw["name"] = "dem.tif"
    elif case == "negative":
        kw["size"] = (8, 8, -2)
    elif case == "nouri":
        kw["uri"] = " "
    w = terrain_world(tmp_path, img, **kw)
    with pytest.raises(WorldError, match=pattern.replace("(", r"\(").replace("^", r"\^")
                       .replace("+", r"\+")) as err:
        read_world(w, env={})
    assert "\n" not in str(err.value) and "hills::l::c" in str(err.value)
    r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(w), "-o",
                        str(tmp_path / "out.bt")], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("octopilot: error: ")
    assert pattern in lines[0]
    assert not (tmp_path / "out.bt").exists()
