"""Voxelisation: exact cells for each primitive, kernels against their twins, solids filled."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.world import (
    TOL,
    Box,
    Capsule,
    Cylinder,
    Ellipsoid,
    Sphere,
    read_world,
    voxelize_shape,
    world_to_map,
)
from octopilot.world import voxelize as vx
from octopilot.world.geometry import pose_matrix, rpy_matrix

DATA = Path(__file__).parent / "data" / "worlds"
RES = 0.125  # a power of two, so cell faces are exact and face-on-face cases really occur


def grid(bounds, res=RES):
    m = OccupancyMap.empty(bounds, resolution=res)
    return np.zeros(m.shape, np.uint8), np.asarray(m.origin_key), m


def centres(m):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in m.shape], indexing="ij"), axis=-1)
    return (m.origin[None, None, None, :] + (idx + 0.5) * m.resolution), idx


def expected_boxes(m, boxes):
    """Cells that axis-aligned boxes overlap by more than TOL, by the map's own box painter."""
    shrunk = [(b[0] + TOL, b[1] - TOL, b[2] + TOL, b[3] - TOL, b[4] + TOL, b[5] - TOL)
              for b in boxes]
    ref = OccupancyMap.from_boxes(shrunk, resolution=m.resolution, bounds=m.bounds)
    assert ref.shape == m.shape
    return ref.state == OCCUPIED


def box_distance(q, lo, hi):
    """Distance from points to the axis-aligned box [lo, hi] (0 inside)."""
    return np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0), axis=-1)


def rot(r, p, y):
    return rpy_matrix(r, p, y)


# -- exact cells of each primitive --------------------------------------------------------

@pytest.fixture(scope="module")
def primitives():
    return world_to_map(DATA / "primitives.world", resolution=RES, margin=0.25)


def region(m, lo, hi):
    """Boolean mask of cells whose centre lies in [lo, hi] (selects one shape's neighbourhood)."""
    c, _ = centres(m)
    return np.all((c >= lo) & (c <= hi), axis=-1)


def test_aligned_box_is_exact(primitives):
    m = primitives.map
    occ = m.state == OCCUPIED
    exp = expected_boxes(m, [(0.5, 1.5, -0.25, 0.25, 0.0, 1.0)])
    near = region(m, [0, -1, -1], [2, 1, 3])
    assert np.array_equal(occ & near, exp & near)
    assert (occ & near).sum() == 8 * 4 * 8  # faces on cell faces: no spill into neighbours


def test_sphere_cells_are_those_it_overlaps(primitives):
    m = primitives.map
    c, _ = centres(m)
    lo, hi = c - (RES / 2 - TOL), c + (RES / 2 - TOL)
    exp = box_distance(np.array([3, 0, 0.5]), lo, hi) <= 0.5
    near = region(m, [2.2, -1, -1], [3.8, 1, 3])
    assert np.array_equal((m.state == OCCUPIED) & near, exp & near)
    assert exp.sum() > 0


def test_upright_cylinder_is_exact(primitives):
    m = primitives.map
    c, _ = centres(m)
    e = RES / 2 - TOL
    dxy = np.linalg.norm(np.maximum(np.abs(c[..., :2] - [5, 0]) - e, 0), axis=-1)
    exp = (dxy <= 0.5) & (np.abs(c[..., 2] - 0.5) < 0.5 + e)
    near = region(m, [4.2, -1, -1], [5.8, 1, 3])
    assert np.array_equal((m.state == OCCUPIED) & near, exp & near)


def test_upright_capsule_is_exact(primitives):
    m = primitives.map
    c, _ = centres(m)
    e = RES / 2 - TOL
    dxy = np.linalg.norm(np.maximum(np.abs(c[..., :2] - [7, 0]) - e, 0), axis=-1)
    dz = np.maximum(np.abs(c[..., 2] - 1.0) - e - 0.5, 0)  # axis segment z 0.5..1.5
    exp = dxy ** 2 + dz ** 2 <= 0.25 ** 2
    near = region(m, [6.2, -1, -1], [7.8, 1, 3])
    assert np.array_equal((m.state == OCCUPIED) & near, exp & near)


def _check_convex(m, inside, far):
    """Cells with a sample strictly inside must be occupied; cells far from it must be free.

    ``inside(points)`` says which points are in the solid; ``far(centres)`` which cells are
    certainly clear of it. 4^3 samples per cell, strictly inside the cell.
    """
    occ = m.state == OCCUPIED
    c, _ = centres(m)
    t = (np.arange(4) + 0.5) / 4 - 0.5
    offsets = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3) * m.resolution
    hit = np.zeros(m.shape, bool)
    for o in offsets:
        hit |= inside(c + o)
    assert np.all(occ[hit]), "a cell containing a point of the solid is free"
    assert not np.any(occ & far(c)), "a cell clear of the solid is occupied"
    assert occ.sum() >= hit.sum()


def test_ellipsoid_cells(primitives):
    m = primitives.map
    a = np.array([1, 0.5, 0.25])
    near = region(m, [8.8, -1, -1], [11.2, 1, 3])

    def inside(p):
        return (((p - [10, 0, 1]) / a) ** 2).sum(-1) < 1 - 1e-9

    def far(c):
        g = np.sqrt((((c - [10, 0, 1]) / a) ** 2).sum(-1))
        return near & (g > 1 + RES * np.sqrt(3) / 2 / a.min() + 1e-9)

    _check_convex(m, lambda p: inside(p) & near, far)


def test_tilted_cylinder_cells(primitives):
    m = primitives.map
    r = rot(0.3, 0.4, 0.5)
    centre = np.array([13, 0, 1])
    near = region(m, [11.9, -1.5, -1], [14.5, 1.5, 3])

    def local(p):
        return (p - centre) @ r

    def inside(p):
        u = local(p)
        return near & (np.hypot(u[..., 0], u[..., 1]) < 0.3 - 1e-9) & (np.abs(u[..., 2]) < 0.6)

    def far(c):
        u = local(c)
        rho = RES * np.sqrt(3) / 2 + 1e-9
        radial = np.hypot(u[..., 0], u[..., 1])
        return near & ((radial > 0.3 + rho) | (np.abs(u[..., 2]) > 0.6 + rho))

    _check_convex(m, inside, far)


# -- kernels against their twins and independent references ---------------------------------

rotations = st.tuples(*[st.floats(-np.pi, np.pi)] * 3)
sizes = st.tuples(*[st.floats(0.01, 0.8)] * 3)


@settings(max_examples=25, deadline=None)
@given(rpy=rotations, size=sizes, offset=st.tuples(*[st.floats(-0.1, 0.1)] * 3),
       surface=st.booleans())
def test_box_kernel_equals_numpy_twin(rpy, size, offset, surface):
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    c = np.array(offset)
    r = rot(*rpy)
    h = np.array(size) / 2
    i0, i1 = vx.cell_range(c - 1, c + 1, okey, RES, occ.shape)
    n = vx._box_nb(occ, okey, RES, i0, i1, c, r, h, TOL, surface)
    twin = np.zeros_like(occ)
    n_py = vx._box_py(twin, okey, RES, i0, i1, c, r, h, TOL, surface)
    assert n == n_py == occ.sum()
    assert np.array_equal(occ, twin)


def test_box_kernel_agrees_with_linear_programming():
    """Cell/box overlap decided by an LP (is there a point in both?) on the boundary cells."""
    from scipy.optimize import linprog

    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    r = rot(0.4, -0.3, 1.1)
    c = np.array([0.03, -0.07, 0.02])
    h = np.array([0.6, 0.15, 0.35])
    voxelize_shape(occ, okey, RES, Box(pose=pose_matrix(c, r), source="b", size=2 * h))
    cc, idx = centres(m)
    u = (cc - c) @ r
    d = np.abs(u) - h
    band = (np.max(d, axis=-1) > -RES) & (np.max(d, axis=-1) < RES)  # near the surface
    cells = np.argwhere(band)
    rng = np.random.default_rng(1)
    cells = cells[rng.choice(len(cells), size=min(200, len(cells)), replace=False)]
    # variables x (3); constraints: |R^T (x - c)| <= h - TOL*0, cell shrunk by TOL
    A = np.vstack([r.T, -r.T])
    for i, j, k in cells:
        q = cc[i, j, k]
        b = np.concatenate([h + r.T @ c, h - r.T @ c])
        e = RES / 2 - TOL
        res = linprog(np.zeros(3), A_ub=A, b_ub=b, bounds=list(zip(q - e, q + e, strict=True)),
                      method="highs")
        assert res.status in (0, 2)
        assert bool(occ[i, j, k]) == (res.status == 0), (i, j, k)


@settings(max_examples=25, deadline=None)
@given(c=st.tuples(*[st.floats(-0.2, 0.2)] * 3), r=st.floats(0.01, 0.7), surface=st.booleans())
def test_sphere_kernel_equals_twin(c, r, surface):
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    c = np.array(c)
    i0, i1 = vx.cell_range(c - r, c + r, okey, RES, occ.shape)
    vx._sphere_nb(occ, okey, RES, i0, i1, c, r, TOL, surface)
    twin = np.zeros_like(occ)
    vx._sphere_py(twin, okey, RES, i0, i1, c, r, TOL, surface)
    assert np.array_equal(occ, twin)


@settings(max_examples=20, deadline=None)
@given(c=st.tuples(*[st.floats(-0.2, 0.2)] * 3), r=st.floats(0.05, 0.7), rpy=rotations)
def test_gjk_ellipsoid_and_capsule_of_a_sphere_equal_the_sphere(c, r, rpy):
    """GJK on an ellipsoid with equal radii, or a capsule of length 0, is the exact sphere test."""
    c = np.array(c)
    ref, okey, m = grid([-1, 1, -1, 1, -1, 1])
    voxelize_shape(ref, okey, RES, Sphere(pose=pose_matrix(c), source="s", radius=r))
    pose = pose_matrix(c, rot(*rpy))
    ell = np.zeros_like(ref)
    voxelize_shape(ell, okey, RES, Ellipsoid(pose=pose, source="e", radii=np.full(3, r)))
    cap = np.zeros_like(ref)
    voxelize_shape(cap, okey, RES, Capsule(pose=pose, source="c", radius=r, length=0.0))
    # rounding may flip a cell that touches the sphere within 1e-9 m; nothing more
    for got in (ell, cap):
        diff = np.argwhere(got != ref)
        cc, _ = centres(m)
        for i, j, k in diff:
            e = RES / 2 - TOL
            q = cc[i, j, k]
            d = box_distance(c, q - e, q + e)
            assert abs(d - r) < 1e-9, (d, r)


@settings(max_examples=15, deadline=None)
@given(rpy=rotations, rad=st.floats(0.05, 0.5), length=st.floats(0.05, 1.2))
def test_gjk_cylinder_is_between_inner_and_outer_samples(rpy, rad, length):
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    r = rot(*rpy)
    voxelize_shape(occ, okey, RES, Cylinder(pose=pose_matrix((0, 0, 0), r), source="c",
                                            radius=rad, length=length))
    mm = OccupancyMap(np.where(occ > 0, OCCUPIED, 0).astype(np.uint8), resolution=RES,
                      origin_key=okey)

    def inside(p):
        u = p @ r
        return (np.hypot(u[..., 0], u[..., 1]) < rad - 1e-9) & (np.abs(u[..., 2]) < length / 2)

    def far(cc):
        u = cc @ r
        rho = RES * np.sqrt(3) / 2 + 1e-9
        return (np.hypot(u[..., 0], u[..., 1]) > rad + rho) | (np.abs(u[..., 2]) > length / 2 + rho)

    _check_convex(mm, inside, far)


def _random_mesh(rng):
    from octopilot.world.meshes import mesh_parts

    v = rng.uniform(-0.6, 0.6, (12, 3))
    f = np.array([rng.choice(12, 3, replace=False) for _ in range(10)])
    return v, f, mesh_parts(f, len(v))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("shrink", [TOL, -TOL])
def test_triangle_kernel_equals_twin(seed, shrink):
    v, f, _ = _random_mesh(np.random.default_rng(seed))
    occ, okey, _m = grid([-1, 1, -1, 1, -1, 1])
    lo = np.zeros(3, np.int64)
    vx._triangles_nb(occ, okey, RES, lo, v, f, shrink)
    twin = np.zeros_like(occ)
    vx._triangles_py(twin, okey, RES, lo, v, f, shrink)
    assert np.array_equal(occ, twin)
    assert occ.sum() > 0


def test_winding_kernel_equals_twin_and_counts_a_closed_box():
    v, f, (part, _) = _random_mesh(np.random.default_rng(7))
    pts = np.random.default_rng(8).uniform(-1, 1, (30, 3))
    n = int(part.max()) + 1
    assert np.allclose(vx._winding_nb(pts, v, f, part, n), vx._winding_py(pts, v, f, part, n))
    # a closed box: winding number 1 inside, 0 outside
    import trimesh

    box = trimesh.creation.box(extents=(1, 1, 1))
    bf = np.asarray(box.faces, np.int64)
    bv = np.asarray(box.vertices, float)
    w = vx._winding_nb(np.array([[0.1, 0.2, 0.3], [0.7, 0, 0]]), bv, bf,
                       np.zeros(len(bf), np.int64), 1)
    assert np.allclose(w[:, 0], [1, 0])


# -- solids, surfaces, tolerance ------------------------------------------------------------

def test_box_filled_and_surface_only():
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    b = Box(pose=pose_matrix((0, 0, 0)), source="b", size=np.array([1.0, 1.0, 1.0]))
    voxelize_shape(occ, okey, RES, b)
    assert occ.sum() == 8 ** 3  # filled: 1 m cube at 0.125 m, faces on cell faces
    shell = np.zeros_like(occ)
    voxelize_shape(shell, okey, RES, b, surface_only=True)
    assert shell.sum() == 8 ** 3 - 6 ** 3  # one cell thick, like binvox's hollow shells
    assert not shell[8, 8, 8]


def test_tolerance_touching_is_not_overlap_but_any_real_overlap_is():
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    voxelize_shape(occ, okey, RES, Box(pose=pose_matrix((0.25, 0, 0)), source="b",
                                       size=np.array([0.5, 0.25, 0.25])))
    assert occ.sum() == 4 * 2 * 2
    occ[:] = 0
    voxelize_shape(occ, okey, RES, Box(pose=pose_matrix((0.25, 0, 0)), source="b",
                                       size=np.array([0.5 + 1e-4, 0.25, 0.25])))
    assert occ.sum() == 6 * 2 * 2  # 0.05 mm past each face claims the next layer


def test_thin_rotated_wall_has_no_gaps():
    """A 2 cm wall at an odd angle: every cell column it crosses is occupied (no holes)."""
    occ, okey, m = grid([-2, 2, -2, 2, 0, 1], res=0.05)
    wall = Box(pose=pose_matrix((0, 0, 0.5), rot(0, 0, 0.37)), source="w",
               size=np.array([3.0, 0.02, 1.0]))
    voxelize_shape(occ, okey, 0.05, wall)
    # sample the wall's mid-plane densely: every sample's cell is occupied
    s = np.linspace(-1.5, 1.5, 2000)
    pts = np.stack([s * np.cos(0.37), s * np.sin(0.37), np.full_like(s, 0.5)], 1)
    idx = m.index_of(pts)
    assert np.all(occ[idx[:, 0], idx[:, 1], idx[:, 2]] == 1)


def test_nested_world_cells_with_ground_slab():
    conv = world_to_map(DATA / "nested.world", resolution=RES, ground=True, margin=0.25)
    m = conv.map
    exp = expected_boxes(m, [
        (-0.25, 0.25, 4.0, 5.0, 0.0, 1.0),  # outer::inner (rotated nesting)
        (4.875, 5.125, 4.5, 5.5, 0.75, 1.25),  # rpy box
        (-2, 2, -2, 2, -RES, 0.0),  # ground slab, one cell under the plane
    ])
    assert np.array_equal(m.state == OCCUPIED, exp)
    no_ground = world_to_map(DATA / "nested.world", resolution=RES, margin=0.25)
    assert any("plane" in n for n in no_ground.notices)
    assert no_ground.occupied == conv.occupied - 32 * 32


def test_relative_to_and_include_worlds_cells():
    m = world_to_map(DATA / "relative_to.world", resolution=RES).map
    exp = expected_boxes(m, [(2.75, 3.25, 0.75, 1.25, 1.25, 1.75),
                             (2.75, 3.25, 0.75, 1.25, 0.0, 0.5)])
    assert np.array_equal(m.state == OCCUPIED, exp)
    conv = world_to_map(DATA / "include.world", resolution=RES,
                        model_paths=[DATA / "models"])
    m = conv.map
    occ = m.state == OCCUPIED
    for x, y in ((1, 1), (10, 10)):
        boxes = expected_boxes(m, [(x - 0.5, x + 0.5, y - 0.5, y + 0.5, 0.625, 0.875),
                                   (x - 0.25, x + 0.25, y - 0.25, y + 0.25, 0.0, 0.125)])
        assert np.all(occ[boxes])
        # the column (r = 0.125 at the table centre) fills the 2 x 2 cells around the axis
        col = m.index_of([[x - 0.06, y - 0.06, 0.3], [x + 0.06, y + 0.06, 0.5]])
        assert np.all(occ[col[:, 0], col[:, 1], col[:, 2]])
    assert conv.models == 2 and conv.shapes == 6


def test_explicit_bounds_clip_and_default_bounds_cover_the_scene():
    conv = world_to_map(DATA / "nested.world", resolution=RES, margin=0.5)
    b = conv.map.bounds
    assert np.allclose(b, [[-0.75, 3.5, -0.5], [5.625, 6.0, 1.75]])  # plane not in the extent
    clipped = world_to_map(DATA / "nested.world", resolution=RES,
                           bounds=(-1, 1, 3, 6, 0, 2)).map
    assert np.allclose(clipped.bounds, [[-1, 3, 0], [1, 6, 2]])
    assert (clipped.state == OCCUPIED).sum() == 4 * 8 * 8


def test_read_world_then_map(tmp_path):
    w = read_world(DATA / "primitives.world")
    conv = world_to_map(w, resolution=0.25)
    assert conv.world is w and conv.shapes == 6 and conv.occupied > 0


@pytest.mark.parametrize("kind, p, rpy", [
    (vx._CYL, (0.3, 0.35, 0.0), (0.3, 0.4, 0.5)),
    (vx._CYL, (0.22, 0.1, 0.0), (1.2, -0.3, 2.0)),
    (vx._CAP, (0.2, 0.3, 0.0), (-0.7, 0.9, 0.1)),
    (vx._ELL, (0.45, 0.25, 0.15), (0.2, -1.1, 0.6)),
])
@pytest.mark.parametrize("surface", [False, True])
def test_convex_kernel_equals_minimisation_twin(kind, p, rpy, surface):
    """GJK against L-BFGS-B on the solid's distance (or gauge), cell by cell."""
    occ, okey, _m = grid([-0.75, 0.75, -0.75, 0.75, -0.75, 0.75], res=0.125)
    p = np.array(p)
    c = np.array([0.013, -0.021, 0.034])
    r = rot(*rpy)
    i0, i1 = np.zeros(3, np.int64), np.array(occ.shape, np.int64)
    vx._convex_nb(occ, okey, RES, i0, i1, kind, p, c, r, TOL, surface)
    twin = np.zeros_like(occ)
    gaps: dict = {}
    vx._convex_py(twin, okey, RES, i0, i1, kind, p, c, r, TOL, surface, margin=gaps)
    differ = np.argwhere(occ != twin)
    # the optimiser decides every cell it is not within 1e-7 of the threshold on
    assert all(abs(gaps.get(tuple(d), 1.0)) < 1e-7 for d in differ), differ
    assert occ.sum() > 0 and len(differ) <= 2


def _inside_fn(shape):
    """Exact membership test of a shape, written from its definition (local coordinates)."""
    r, c = shape.rotation, shape.center

    def inside(p):
        u = (p - c) @ r
        if isinstance(shape, Box):
            return np.all(np.abs(u) < np.asarray(shape.size) / 2, axis=-1)
        if isinstance(shape, Sphere):
            return np.linalg.norm(u, axis=-1) < shape.radius
        if isinstance(shape, Cylinder):
            return ((np.hypot(u[..., 0], u[..., 1]) < shape.radius)
                    & (np.abs(u[..., 2]) < shape.length / 2))
        if isinstance(shape, Capsule):
            z = np.clip(u[..., 2], -shape.length / 2, shape.length / 2)
            return np.sqrt(u[..., 0] ** 2 + u[..., 1] ** 2 + (u[..., 2] - z) ** 2) < shape.radius
        return (((u / np.asarray(shape.radii)) ** 2).sum(-1)) < 1

    return inside


shapes = st.builds(
    lambda kind, rpy, a, b, cc, off: {
        "box": lambda: Box(pose=pose_matrix(off, rot(*rpy)), source="s", size=np.array([a, b, cc])),
        "sphere": lambda: Sphere(pose=pose_matrix(off), source="s", radius=a / 2),
        "cylinder": lambda: Cylinder(pose=pose_matrix(off, rot(*rpy)), source="s", radius=a / 2,
                                     length=b),
        "capsule": lambda: Capsule(pose=pose_matrix(off, rot(*rpy)), source="s", radius=a / 3,
                                   length=b),
        "ellipsoid": lambda: Ellipsoid(pose=pose_matrix(off, rot(*rpy)), source="s",
                                       radii=np.array([a, b, cc]) / 2),
    }[kind](),
    st.sampled_from(["box", "sphere", "cylinder", "capsule", "ellipsoid"]),
    rotations, st.floats(0.05, 0.9), st.floats(0.05, 0.9), st.floats(0.05, 0.9),
    st.tuples(*[st.floats(-0.15, 0.15)] * 3),
)


@settings(max_examples=30, deadline=None)
@given(shape=shapes)
@example(shape=Ellipsoid(  # a thin tilted ellipsoid: GJK once marked a cell 1.8 cm below it
    pose=np.array([[0.72597999, 0.68305849, -0.07990088, 0.0],
                   [0.67632039, -0.73017812, -0.09711154, 0.0],
                   [-0.12467473, 0.01646244, -0.99206109, 0.0625],
                   [0.0, 0.0, 0.0, 1.0]]), source="s", radii=np.array([0.25, 0.3125, 0.03125])))
def test_any_primitive_covers_its_points_and_its_shell_is_inside_it(shape):
    occ, okey, m = grid([-1, 1, -1, 1, -1, 1])
    voxelize_shape(occ, okey, RES, shape)
    inside = _inside_fn(shape)
    c, _ = centres(m)
    t = (np.arange(3) + 0.5) / 3 - 0.5
    hit = np.zeros(m.shape, bool)
    for o in np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3) * RES:
        hit |= inside(c + o)
    assert np.all(occ[hit] == 1)  # a cell holding a point of the solid is occupied
    lo, hi = shape.aabb()
    outside_box = np.any((c + RES / 2 <= lo) | (c - RES / 2 >= hi), axis=-1)
    assert not np.any(occ[outside_box])  # nothing beyond the exact bounding box
    shell = np.zeros_like(occ)
    voxelize_shape(shell, okey, RES, shape, surface_only=True)
    assert np.all(occ[shell == 1] == 1) and shell.sum() > 0
    # the shell encloses: no occupied cell of the solid is 6-connected to the outside
    from scipy import ndimage

    labels, _ = ndimage.label(shell == 0)
    outside = labels == labels[0, 0, 0]
    assert not np.any(outside & (occ == 1))
