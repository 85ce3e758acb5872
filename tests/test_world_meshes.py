"""Meshes: COLLADA unit and up axis, submeshes, STL, OBJ; closed parts filled, open ones shells."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octopilot.errors import WorldError
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.world import TOL, world_to_map
from octopilot.world.meshes import load_mesh, mesh_parts

DATA = Path(__file__).parent / "data" / "worlds"
MESHES = DATA / "meshes"
RES = 0.125


def expected_boxes(m, boxes):
    shrunk = [(b[0] + TOL, b[1] - TOL, b[2] + TOL, b[3] - TOL, b[4] + TOL, b[5] - TOL)
              for b in boxes]
    return OccupancyMap.from_boxes(shrunk, resolution=m.resolution, bounds=m.bounds).state == 1


def centres(m):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in m.shape], indexing="ij"), axis=-1)
    return m.origin + (idx + 0.5) * m.resolution


def region(m, lo, hi):
    c = centres(m)
    return np.all((c >= lo) & (c <= hi), axis=-1)


@pytest.fixture(scope="module")
def meshes_map():
    return world_to_map(DATA / "meshes.world", resolution=RES, margin=0.5)


def test_collada_unit_and_up_axis_are_applied():
    d = load_mesh(MESHES / "box_yup_cm.dae")
    # 100 x 50 x 25 cm in a Y_UP file: x 0..1, y = -z_file -0.25..0, z = y_file 0..0.5;
    # node "b" is 200 cm further along x
    assert np.allclose(d.vertices.min(axis=0), [0, -0.25, 0])
    assert np.allclose(d.vertices.max(axis=0), [3, 0, 0.5])
    assert len(d.faces) == 24 and d.watertight.tolist() == [True, True]


def test_submesh_by_node_name_and_centre():
    d = load_mesh(MESHES / "box_yup_cm.dae", submesh="b", center=True)
    assert np.allclose(d.vertices.min(axis=0), [-0.5, -0.125, -0.25])
    assert np.allclose(d.vertices.max(axis=0), [0.5, 0.125, 0.25])
    with pytest.raises(WorldError, match="no submesh 'c'.*a, b"):
        load_mesh(MESHES / "box_yup_cm.dae", submesh="c")


def test_scaled_collada_solid_is_filled_exactly(meshes_map):
    m = meshes_map.map
    occ = m.state == OCCUPIED
    # ycm: pose (2 2 0), scale (1 2 1): y -0.25..0 becomes -0.5..0
    exp = expected_boxes(m, [(2, 3, 1.5, 2, 0, 0.5), (4, 5, 1.5, 2, 0, 0.5)])
    near = region(m, [1.5, 1.0, -1], [5.5, 2.5, 2])
    assert np.array_equal(occ & near, exp)
    assert exp.sum() == 2 * 8 * 4 * 4


def test_submesh_lands_where_the_sdf_says(meshes_map):
    m = meshes_map.map
    occ = m.state == OCCUPIED
    exp = expected_boxes(m, [(-0.5, 0.5, 5.875, 6.125, 0.75, 1.25)])
    near = region(m, [-1, 5.4, -1], [1, 6.6, 2])
    assert np.array_equal(occ & near, exp)


def test_stl_cube_rotated(meshes_map):
    m = meshes_map.map
    occ = m.state == OCCUPIED
    exp = expected_boxes(m, [(3.5, 4, 0, 0.5, 0, 0.5)])  # yaw 90: x' = -y
    near = region(m, [3.1, -0.4, -1], [4.4, 0.9, 2])
    assert np.array_equal(occ & near, exp)


def test_obj_tetrahedron_is_filled(meshes_map):
    m = meshes_map.map
    occ = m.state == OCCUPIED
    near = region(m, [5.5, -0.5, -0.5], [6.9, 0.9, 0.9])
    c = centres(m) - [6, 0, 0]
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])

    def inside(p):
        return np.all(p > 1e-9, axis=-1) & (p.sum(axis=-1) < 0.5 - 1e-9)

    # cells with a corner strictly inside overlap the solid: occupied
    touched = np.zeros(m.shape, bool)
    for k in corners:
        touched |= inside(c + k * RES / 2)
    assert np.all(occ[touched & near])
    # cells wholly beyond the slanted face or outside the octant: free
    beyond = (c - RES / 2).sum(axis=-1) > 0.5 + 1e-9
    outside = np.any(c + RES / 2 < -1e-9, axis=-1)
    assert not np.any(occ & near & (beyond | outside))
    # the interior is solid, not a shell
    i = m.index_of([[6.07, 0.07, 0.07]])[0]
    assert occ[tuple(i)]


def test_open_surface_is_a_shell_with_a_notice(meshes_map):
    m = meshes_map.map
    occ = m.state == OCCUPIED
    near = region(m, [7.4, -0.6, -0.6], [9.1, 1.1, 1.1])
    # the square z = 0.25 lies on a cell face: both layers touch it; a surface has no
    # inside, so touching is all the overlap it has, and both count (conservative)
    exp = expected_boxes(m, [(7.875, 8.625, -0.125, 0.625, 0.125, 0.375)])
    assert np.array_equal(occ & near, exp)
    assert any("not watertight" in n and "open::link::c" in n for n in meshes_map.notices)


def test_mesh_parts_and_watertightness():
    import trimesh

    box = trimesh.creation.box()
    f = np.asarray(box.faces)
    part, ok = mesh_parts(f, 8)
    assert ok.tolist() == [True] and np.all(part == 0)
    part, ok = mesh_parts(f[:-1], 8)  # a missing triangle opens it
    assert ok.tolist() == [False]
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]  # one face the wrong way round: not consistently oriented
    assert mesh_parts(flipped, 8)[1].tolist() == [False]
    two = np.vstack([f, f + 8])
    part, ok = mesh_parts(two, 16)
    assert ok.tolist() == [True, True] and len(set(part[:12])) == 1 and part[0] != part[12]
    # two cubes sharing an edge: one part, each edge walked equally both ways, still closed
    v = np.asarray(box.vertices)
    other = trimesh.creation.box(transform=trimesh.transformations.translation_matrix([1, 1, 0]))
    vv = np.vstack([v, np.asarray(other.vertices)])
    merged = trimesh.Trimesh(vv, np.vstack([f, np.asarray(other.faces) + 8]), process=True)
    part, ok = mesh_parts(np.asarray(merged.faces), len(merged.vertices))
    assert len(merged.vertices) == 14 and ok.tolist() == [True] and np.all(part == 0)


def test_surface_only_hollows_meshes():
    full = world_to_map(DATA / "meshes.world", resolution=RES, margin=0.5)
    hollow = world_to_map(DATA / "meshes.world", resolution=RES, margin=0.5, surface_only=True)
    assert hollow.occupied < full.occupied
    assert np.all(full.map.state[hollow.map.state == OCCUPIED] == OCCUPIED)


def test_unreadable_collada(tmp_path):
    bad = tmp_path / "bad.dae"
    bad.write_text("<COLLADA><library_geometries><geometry></COLLADA>")
    with pytest.raises(WorldError, match="cannot be read"):
        load_mesh(bad)


@pytest.mark.parametrize("up, expect_lo, expect_hi", [
    ("Z_UP", [0, 0, 0], [1, 0.5, 0.25]),
    ("Y_UP", [0, -0.25, 0], [1, 0, 0.5]),
    ("X_UP", [-0.5, -0.25, 0], [0, 0, 1]),
])
def test_up_axes_are_proper_rotations(tmp_path, up, expect_lo, expect_hi):
    from octopilot.world import meshes

    assert np.isclose(np.linalg.det(meshes._UP_AXIS[up]), 1.0)
    text = (MESHES / "box_yup_cm.dae").read_text().replace("<up_axis>Y_UP", f"<up_axis>{up}")
    text = text.replace('<unit name="centimeter" meter="0.01"/>', '<unit meter="0.01"/>')
    f = tmp_path / f"box_{up}.dae"
    f.write_text(text)
    d = load_mesh(f, submesh="a")
    assert np.allclose(d.vertices.min(axis=0), expect_lo)
    assert np.allclose(d.vertices.max(axis=0), expect_hi)


def test_cubes_sharing_an_edge_are_both_filled():
    import trimesh

    from octopilot.world import Mesh, voxelize_shape
    from octopilot.world.geometry import pose_matrix

    a = trimesh.creation.box(transform=trimesh.transformations.translation_matrix([0.5, 0.5, 0.5]))
    b = trimesh.creation.box(transform=trimesh.transformations.translation_matrix([1.5, 1.5, 0.5]))
    both = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]),
                           np.vstack([a.faces, b.faces + 8]), process=True)
    v, f = np.asarray(both.vertices), np.asarray(both.faces, np.int64)
    part, closed = mesh_parts(f, len(v))
    mesh = Mesh(pose=pose_matrix(), source="two", vertices=v, faces=f, part=part,
                watertight=closed)
    m = OccupancyMap.empty([-0.5, 2.5, -0.5, 2.5, -0.5, 1.5], resolution=RES)
    occ = np.zeros(m.shape, np.uint8)
    voxelize_shape(occ, m.origin_key, RES, mesh)
    assert np.array_equal(occ == 1, expected_boxes(m, [(0, 1, 0, 1, 0, 1), (1, 2, 1, 2, 0, 1)]))
