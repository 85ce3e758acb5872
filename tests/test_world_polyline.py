"""Extruded polylines: Gazebo's even-odd loops as closed prisms, cells checked point by point.

The cells are checked against a point-in-polygon test at the cell centres written here (ray
crossing parity, matplotlib's ``Path.contains_points`` for a second opinion), not against the
mesh octopilot builds.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import octomap
import pytest
import trimesh
from matplotlib.path import Path as MplPath

from octopilot.cli import main
from octopilot.errors import WorldError
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.world import Mesh, read_world, world_to_map
from octopilot.world.meshes import mesh_parts
from octopilot.world.polyline import extrude_loops, prepare_loops

SQUARE = [(0, 0), (4, 0), (4, 4), (0, 4)]
HOLE = [(1, 1), (1, 3), (3, 3), (3, 1)]  # clockwise or not, a loop inside another is a hole
ISLAND = [(1.5, 1.5), (2.5, 1.5), (2.5, 2.5), (1.5, 2.5)]


def polyline_world(tmp_path, loops, *, height=1.5, pose="1 2 0.5 0 0 0", heights=None):
    body = "".join(
        "<polyline>" + "".join(f"<point>{x} {y}</point>" for x, y in lp)
        + f"<height>{height if heights is None else heights[k]}</height></polyline>"
        for k, lp in enumerate(loops))
    w = tmp_path / "walls.world"
    w.write_text(f"""<sdf version="1.6"><world name="w">
      <model name="walls"><static>true</static><pose>{pose}</pose><link name="l">
        <collision name="c"><geometry>{body}</geometry></collision></link></model>
    </world></sdf>""")
    return w


def even_odd(points, loops):
    """Ray-crossing parity at 2-D points over all loops (matplotlib per loop, XOR)."""
    inside = np.zeros(len(points), bool)
    for lp in loops:
        inside ^= MplPath(np.asarray(lp, float)).contains_points(points)
    return inside


def distance_to_edges(points, loops):
    d = np.full(len(points), np.inf)
    for lp in loops:
        a = np.asarray(lp, float)
        b = np.roll(a, -1, axis=0)
        for p, q in zip(a, b, strict=True):
            v = q - p
            t = np.clip(((points - p) @ v) / (v @ v), 0, 1)
            d = np.minimum(d, np.linalg.norm(points - (p + t[:, None] * v), axis=1))
    return d


def test_prism_mesh_is_closed_with_holes_and_islands():
    for loops, area in (([SQUARE], 16), ([SQUARE, HOLE], 12), ([SQUARE, HOLE, ISLAND], 13),
                        ([SQUARE, [(5, 0), (6, 0), (5.5, 1)]], 16.5),
                        ([[(0, 0), (3, 0), (3, 1), (1, 1), (1, 3), (0, 3)]], 5)):
        v, f = extrude_loops(prepare_loops(loops, "m::l::c"), 2.0)
        part, closed = mesh_parts(f, len(v))
        assert closed.all(), loops
        mesh = trimesh.Trimesh(v, f, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume == pytest.approx(2.0 * area)  # outward normals: positive volume
        assert v[:, 2].min() == 0 and v[:, 2].max() == 2.0


def test_random_star_polygon_prism_is_closed_and_has_its_area():
    rng = np.random.default_rng(5)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 60))
    r = rng.uniform(1, 3, 60)
    pts = np.c_[r * np.cos(ang), r * np.sin(ang)]
    v, f = extrude_loops(prepare_loops([pts], "m::l::c"), 0.7)
    assert mesh_parts(f, len(v))[1].all()
    area = 0.5 * abs(np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1)
                            * pts[:, 1]))
    assert trimesh.Trimesh(v, f, process=False).volume == pytest.approx(0.7 * area)


def test_on_grid_polyline_cells_are_exactly_the_centres_inside(tmp_path):
    # vertices and pose on cell faces (res 0.25): the cells are exactly those whose centre is
    # inside the even-odd region and between z = 0.5 and 0.5 + 1.5
    loops = [SQUARE, HOLE, ISLAND, [(4.5, 0), (5.5, 0), (5.5, 3.25), (4.5, 3.25)]]
    w = polyline_world(tmp_path, loops)
    conv = world_to_map(w, resolution=0.25, env={}, margin=0.5)
    assert conv.notices == ()
    (mesh,) = conv.world.shapes
    assert isinstance(mesh, Mesh) and mesh.watertight.all()
    m = conv.map
    idx = np.argwhere(np.ones(m.shape, bool))
    c = m.cell_centers(idx)
    local = c - [1, 2, 0.5]
    expect = even_odd(local[:, :2], loops) & (local[:, 2] > 0) & (local[:, 2] < 1.5)
    np.testing.assert_array_equal(m.state.reshape(-1) == OCCUPIED, expect)
    assert expect.sum() == (12 + 1 + 3.25) * 16 * 6  # area in cells of 1/16 m2, 6 layers


def test_rotated_non_convex_polyline_matches_point_in_polygon(tmp_path):
    star = [(2 * np.cos(a) * (1 if k % 2 else 0.45), 2 * np.sin(a) * (1 if k % 2 else 0.45))
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 14, endpoint=False))]
    hole = [(-0.3, -0.3), (0.3, -0.3), (0.3, 0.3), (-0.3, 0.3)]
    yaw, h, res = 0.4, 1.3, 0.1
    w = polyline_world(tmp_path, [star, hole], height=h, pose=f"0.33 -0.21 0.07 0 0 {yaw}")
    m = world_to_map(w, resolution=res, env={}).map
    idx = np.argwhere(np.ones(m.shape, bool))
    c = m.cell_centers(idx)
    rz = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local_xy = (c[:, :2] - [0.33, -0.21]) @ rz  # rotate back: R^T p as a row vector p R
    z = c[:, 2] - 0.07
    inside = even_odd(local_xy, [star, hole])
    far = distance_to_edges(local_xy, [star, hole]) > res / np.sqrt(2) + 1e-9
    z_in, z_out = (z > res / 2) & (z < h - res / 2), (z < -res / 2) | (z > h + res / 2)
    occ = m.state.reshape(-1) == OCCUPIED
    assert np.all(occ[inside & far & z_in]), "cells well inside the prism are free"
    assert not np.any(occ[(~inside & far) | z_out]), "cells well outside the prism occupied"
    band = ~far & z_in
    assert 0 < occ[band].sum() < band.sum()  # the boundary cells really are decided


def test_heights_follow_the_first_polyline_with_a_notice(tmp_path):
    w = polyline_world(tmp_path, [SQUARE, HOLE], heights=[1.5, 3.0])
    world = read_world(w, env={})
    assert world.shapes[0].vertices[:, 2].max() == pytest.approx(0.5 + 1.5)
    assert any("heights differ" in n and "1.5" in n for n in world.notices)


def test_open_loops_are_closed_and_near_points_merge(tmp_path):
    closed = world_to_map(polyline_world(tmp_path, [SQUARE + [(0, 0)]]), resolution=0.25,
                          env={})
    nearly = world_to_map(polyline_world(tmp_path, [SQUARE[:2] + [(4, 0.00005)] + SQUARE[2:]]),
                          resolution=0.25, env={})
    plain = world_to_map(polyline_world(tmp_path, [SQUARE]), resolution=0.25, env={})
    np.testing.assert_array_equal(closed.map.state, plain.map.state)
    np.testing.assert_array_equal(nearly.map.state, plain.map.state)


def test_cli_and_api_agree_and_octomap_reads_the_bt(tmp_path, capsys):
    loops = [SQUARE, HOLE]
    w = polyline_world(tmp_path, loops)
    out = tmp_path / "walls.bt"
    assert main(["convert", str(w), "-o", str(out), "--resolution", "0.25", "-q"]) == 0
    api = world_to_map(w, resolution=0.25, env={})
    back = OccupancyMap.load(out)
    np.testing.assert_array_equal(back.state, api.map.state)
    tree = octomap.OcTree(0.1)
    assert tree.readBinary(os.fsencode(out))
    idx = np.argwhere(np.ones(back.shape, bool))
    for c, s in zip(back.cell_centers(idx), back.state.reshape(-1), strict=True):
        assert tree.isNodeOccupied(tree.search(c)) == (s == OCCUPIED)
    assert tree.isNodeOccupied(tree.search(np.array([1.5, 2.5, 1.0])))  # in the wall
    assert not tree.isNodeOccupied(tree.search(np.array([3.0, 4.0, 1.0])))  # in the hole


@pytest.mark.parametrize("loops, height, pattern", [
    ([[(0, 0), (1, 0)]], 1, "polyline 1 has 2 distinct point(s), needs at least 3"),
    ([[(0, 0), (1, 0), (1.00001, 0.00001)]], 1, "polyline 1 has 2 distinct point(s)"),
    ([SQUARE], 0, "polyline height must be > 0, got 0"),
    ([SQUARE], -1, "polyline height must be > 0, got -1"),
    ([[(0, 0), (1, 1), (2, 2)]], 1, "polyline 1 encloses no area"),
    ([[(0, 0), (2, 2), (2, 0), (0, 2)]], 1, "polyline 1 crosses or touches itself"),
    ([[(0, 0), (2, 0), (2, 2), (1, 0), (0, 2)]], 1, "polyline 1 crosses or touches itself"),
    ([SQUARE, [(3, 1), (5, 1), (5, 3), (3, 3)]], 1, "polylines 1 and 2 cross or touch"),
    ([SQUARE, [(4, 1), (5, 1), (5, 3), (4, 3)]], 1, "polylines 1 and 2 cross or touch"),
    ([[]], 1, "polyline has 0 distinct points"),
])
def test_bad_polylines_are_one_line_and_exit_2(tmp_path, loops, height, pattern):
    w = polyline_world(tmp_path, loops, height=height)
    with pytest.raises(WorldError) as err:
        read_world(w, env={})
    msg = str(err.value)
    assert pattern in msg and "walls::l::c" in msg and "\n" not in msg
    r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(w), "-o",
                        str(tmp_path / "out.bt")], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("octopilot: error: ")
    assert pattern in lines[0]
    assert not (tmp_path / "out.bt").exists()


def test_a_point_with_three_numbers_is_refused(tmp_path):
    w = polyline_world(tmp_path, [SQUARE])
    w.write_text(w.read_text().replace("<point>0 0</point>", "<point>0 0 1</point>"))
    with pytest.raises(WorldError, match="polyline 1 point: expected 2 numbers"):
        read_world(w, env={})
