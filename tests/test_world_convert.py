"""End to end: the real Gazebo worlds converted, checked cell by cell, read back by OctoMap.

The walls and shelves are described here straight from the SDF text (ElementTree and trimesh,
not octopilot's reader), so a pose or scale bug in the converter cannot hide in the check.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import octomap
import pytest

from octopilot.cli import main
from octopilot.occupancy import FREE, OCCUPIED, OccupancyMap
from octopilot.world import TOL, world_to_map

DATA = Path(__file__).parent / "data" / "worlds"
RES = 0.05


def centres(m, lo, hi):
    """Centres and indices of the map cells in index box [lo, hi)."""
    idx = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)],
                               indexing="ij"), axis=-1).reshape(-1, 3)
    return m.origin + (idx + 0.5) * m.resolution, idx


def index_box(m, lo, hi):
    a = np.clip(np.floor((np.asarray(lo) - m.origin) / m.resolution).astype(int) - 1, 0, m.shape)
    b = np.clip(np.floor((np.asarray(hi) - m.origin) / m.resolution).astype(int) + 2, 0, m.shape)
    return a, b


# -- the maze: 22 grey walls -------------------------------------------------------------

def maze_walls(worlds):
    """(centre, yaw) of each grey_wall box, read from maze.world with ElementTree."""
    root = ET.parse(worlds / "maze" / "maze.world").getroot()
    walls = []
    for inc in root.iter("include"):
        if (inc.findtext("uri") or "").strip() != "model://grey_wall":
            continue
        x, y, z, roll, pitch, yaw = (float(v) for v in inc.findtext("pose").split())
        assert roll == 0 and pitch == 0
        walls.append((np.array([x, y, z + 1.4]), yaw))  # link pose 0 0 1.4 in model.sdf
    return walls


HALF = np.array([7.5, 0.2, 2.8]) / 2  # grey_wall's collision box


@pytest.fixture(scope="module")
def maze(shared_worlds, tmp_path_factory):
    out = tmp_path_factory.mktemp("maze") / "maze.bt"
    rc = main([
        "convert", str(shared_worlds / "maze" / "maze.world"), "-o", str(out),
        "--model-path", str(shared_worlds / "models"), "--resolution", str(RES), "-q",
    ])
    assert rc == 0
    return out, OccupancyMap.load(out), maze_walls(shared_worlds)


def test_maze_every_wall_is_solid_and_nothing_else_is(maze):
    from scipy.optimize import linprog

    _, m, walls = maze
    assert len(walls) == 22
    occ = m.state == OCCUPIED
    e = RES / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    frames, near_cells, bands = [], [], []
    for c, yaw in walls:
        r = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        frames.append((c, r))
        ext = np.abs(r) @ HALF
        lo, hi = index_box(m, c - ext, c + ext)
        q, idx = centres(m, lo, hi)
        u = (q - c) @ r
        inner = np.ones(len(q), bool)
        for k in corners:
            inner &= np.all(np.abs(u + (k * e) @ r) <= HALF - TOL, axis=1)
        # distance from the centre to the box bounds the cell's distance from below
        dist = np.linalg.norm(np.maximum(np.abs(u) - HALF, 0), axis=1)
        near = dist <= e * np.sqrt(3) + 1e-9
        assert np.all(occ[tuple(idx[inner].T)]), "a cell inside a wall is free"
        flat = np.ravel_multi_index(tuple(idx.T), m.shape)
        near_cells.append(np.sort(flat[near]))
        bands.append(flat[near & ~inner])
    explained = np.zeros(occ.size, bool)
    for cells in near_cells:
        explained[cells] = True
    # free space between the walls is free: no occupied cell away from every wall
    assert not np.any(occ.ravel() & ~explained)
    assert np.all(m.state[~occ] == FREE)

    def meets(cell, c, r):
        """LP: does the cell, shrunk by TOL, share a point with the wall box?"""
        q = m.origin + (np.array(np.unravel_index(cell, m.shape)) + 0.5) * RES
        res = linprog(np.zeros(3), A_ub=np.vstack([r.T, -r.T]),
                      b_ub=np.concatenate([HALF + r.T @ c, HALF - r.T @ c]), method="highs",
                      bounds=list(zip(q - e + TOL, q + e - TOL, strict=True)))
        assert res.status in (0, 2)
        return res.status == 0

    def meets_2d(cells, c, yaw):
        """The walls only turn about z: a rotated rectangle against the cells' squares
        (separating axes x, y and the rectangle's two sides), and an interval in z."""
        q = m.origin + (np.stack(np.unravel_index(cells, m.shape), axis=1) + 0.5) * RES
        d = q - c
        es = e - TOL
        co, si = abs(np.cos(yaw)), abs(np.sin(yaw))
        du = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        dv = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        return ((np.abs(d[:, 0]) <= es + HALF[0] * co + HALF[1] * si)
                & (np.abs(d[:, 1]) <= es + HALF[0] * si + HALF[1] * co)
                & (np.abs(du) <= HALF[0] + es * (co + si))
                & (np.abs(dv) <= HALF[1] + es * (co + si))
                & (np.abs(d[:, 2]) <= HALF[2] + es))

    # every cell near a wall's faces: occupied exactly when some wall overlaps it
    band_all = np.unique(np.concatenate(bands))
    want = np.zeros(len(band_all), bool)
    for (c, yaw) in walls:
        want |= meets_2d(band_all, c, yaw)
    got = occ.ravel()[band_all]
    assert np.array_equal(got, want), np.unravel_index(band_all[got != want][:5], m.shape)
    # and the 2D test itself agrees with a linear programme on a sample of those cells
    rng = np.random.default_rng(0)
    for band in bands:
        for cell in rng.choice(band, size=8, replace=False):
            owners = [w for w, cells in enumerate(near_cells)
                      if cells[min(np.searchsorted(cells, cell), len(cells) - 1)] == cell]
            lp = any(meets(cell, *frames[w]) for w in owners)
            assert lp == bool(want[np.searchsorted(band_all, cell)])


def test_maze_bt_reads_back_in_octomap_python(maze):
    path, m, _ = maze
    t = octomap.OcTree(0.1)
    assert t.readBinary(os.fsencode(path))
    assert t.getResolution() == pytest.approx(RES)
    rng = np.random.default_rng(3)
    idx = np.stack([rng.integers(0, n, 3000) for n in m.shape], axis=1)
    occ_idx = np.argwhere(m.state == OCCUPIED)
    idx = np.vstack([idx, occ_idx[rng.choice(len(occ_idx), 1000)]])
    for c, s in zip(m.cell_centers(idx), m.state[tuple(idx.T)], strict=True):
        assert t.isNodeOccupied(t.search(c)) == (s == OCCUPIED)
    # a wall centre, and the corridor beside it (grey_wall2 at 0 2 0: y 1.9..2.1)
    assert t.isNodeOccupied(t.search(np.array([0.0, 2.0, 1.0])))
    assert not t.isNodeOccupied(t.search(np.array([0.0, 1.0, 1.0])))


def test_maze_bt_read_by_octomap_tools(maze, octomap_tools, tmp_path):
    path, _, _ = maze
    r = subprocess.run([octomap_tools["convert_octree"], str(path), str(tmp_path / "maze.ot")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "maze.ot").stat().st_size > 0


# -- the warehouse: shelves from scaled COLLADA meshes, pallets, nested includes -----------

SHELVES = ((1, 3.4, 0), (-4.13394, 3.4, 0), (1, 4.7, 0), (-4.13394, 4.7, 0))
SCALE = np.array([1, 1.2, 1.2])


@pytest.fixture(scope="module")
def warehouse(shared_worlds):
    return world_to_map(shared_worlds / "warehouse" / "warehouse.world", resolution=RES,
                        model_paths=[shared_worlds / "models"], env={})


def shelf_parts(worlds):
    """World-free boxes of the shelves' collision mesh: (lo, hi) in the model frame, scaled."""
    import trimesh
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    scene = trimesh.load(worlds / "models" / "shelves_high2" / "meshes"
                         / "shelves_high2_collision.dae")
    mesh = scene.to_geometry()
    mesh.merge_vertices()
    f = mesh.faces
    n = len(mesh.vertices)
    g = coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, axis=1).ravel())), (n, n))
    _, lab = connected_components(g, directed=False)
    parts = []
    for p in np.unique(lab):
        v = mesh.vertices[lab == p] * SCALE
        axis_aligned = len(v) == 8 and all(len(np.unique(np.round(v[:, a], 9))) == 2
                                           for a in range(3))
        parts.append((v.min(axis=0), v.max(axis=0), axis_aligned))
    return parts


def test_shelves_mesh_scale_and_pose(warehouse, shared_worlds):
    m = warehouse.map
    occ = m.state == OCCUPIED
    parts = shelf_parts(shared_worlds)
    aligned = [p for p in parts if p[2]]
    assert len(parts) == 63 and len(aligned) > 30
    others = [s.aabb() for s in warehouse.world.shapes  # pallets, boxes, the asphalt floor
              if not s.source.startswith("shelves ") and s.kind != "plane"]
    for pose in SHELVES:
        t = np.array(pose, float)
        lo_all = np.min([p[0] for p in parts], axis=0) + t
        hi_all = np.max([p[1] for p in parts], axis=0) + t
        # the mesh's scaled extent: x -2.55..2.55, y 1.2 * (-0.55..0.52), z 1.2 * (0..5.04)
        assert np.allclose(hi_all - lo_all, [5.106, 1.289, 6.044], atol=1e-3)
        a, b = index_box(m, lo_all, hi_all)
        axes = [m.origin[k] + (np.arange(a[k], b[k]) + 0.5) * RES for k in range(3)]
        sub = occ[a[0]:b[0], a[1]:b[1], a[2]:b[2]]

        def cells(lo, hi, axes=axes):
            """Slices of the sub-grid cells that the box [lo, hi] overlaps by more than TOL."""
            out = []
            for k in range(3):
                hit = np.flatnonzero((axes[k] - RES / 2 + TOL < hi[k])
                                     & (axes[k] + RES / 2 - TOL > lo[k]))
                if len(hit) == 0:
                    return None
                out.append(slice(hit[0], hit[-1] + 1))
            return tuple(out)

        touched = np.zeros(sub.shape, bool)
        for plo, phi, is_box in parts:
            sl = cells(plo + t, phi + t)
            assert sl is not None
            touched[sl] = True
            if is_box:  # every cell an axis-aligned board or post overlaps is occupied
                assert np.all(sub[sl]), (pose, plo)
        for olo, ohi in others:
            sl = cells(olo, ohi)
            if sl is not None:
                touched[sl] = True
        for other in SHELVES:  # the neighbouring shelves' posts reach into this one's box
            if other != pose:
                for plo, phi, _ in parts:
                    sl = cells(plo + other, phi + other)
                    if sl is not None:
                        touched[sl] = True
        # cells clear of every part's box and every other shape: the open shelf space
        assert np.count_nonzero(~touched) > 10000
        assert not np.any(sub[~touched]), pose


def test_warehouse_pallet_full_and_no_collision_shelves(warehouse):
    m = warehouse.map
    occ = m.state == OCCUPIED
    # pallet 5 (0.334986 3.337637 1.63184, yaw ~ -pi/2): middle small box of level 2 at
    # 1.63184 + 0.353, 0.18 m tall: its centre cell is occupied
    assert occ[tuple(m.index_of([[0.334986, 3.337637, 1.63184 + 0.353]])[0])]
    # shelves 5 (1 -1.5 0) has no collision: the shelf boards' height there is free unless a
    # pallet stands in it; x = -1 (between the pallets at 1.5 and 2.9) is clear of all
    col = m.index_of([[-1.0, -1.5, z] for z in np.arange(0.2, 6.0, 0.1)])
    assert not np.any(occ[tuple(col.T)])
    assert any("shelves 5" in n for n in warehouse.notices)
    # the 200 m asphalt box is ground: it does not stretch the bounds, but is voxelised
    assert m.bounds[1, 0] - m.bounds[0, 0] < 20
    assert occ[tuple(m.index_of([[-7.0, 0.0, 0.0]])[0])]
    assert not occ[tuple(m.index_of([[-7.0, 0.0, 0.1]])[0])]


# -- a tree built independently, compared by octomap-tools ----------------------------------

def test_compare_octrees_against_an_independent_tree(tmp_path, octomap_tools):
    """nested.world voxelised; the same cells decided from hand-written boxes and inserted
    into a tree node by node through octomap-python; compare_octrees finds no difference."""
    res = 0.125
    ours = tmp_path / "ours.bt"
    assert main(["convert", str(DATA / "nested.world"), "-o", str(ours), "--resolution",
                 str(res), "--ground", "-q", "--bounds", "-2.5,6,-2.5,6,-0.5,1.5"]) == 0
    boxes = [(-0.25, 0.25, 4.0, 5.0, 0.0, 1.0), (4.875, 5.125, 4.5, 5.5, 0.75, 1.25),
             (-2, 2, -2, 2, -res, 0.0)]
    ref = octomap.OcTree(res)
    xs, ys, zs = (np.arange(a, b, res) + res / 2 for a, b in ((-2.5, 6), (-2.5, 6), (-0.5, 1.5)))
    for x in xs:
        for y in ys:
            for z in zs:
                inside = any(b[0] < x < b[1] and b[2] < y < b[3] and b[4] < z < b[5]
                             for b in boxes)
                ref.updateNode(np.array([x, y, z]), inside)
    ref.toMaxLikelihood()
    ref.writeBinary(os.fsencode(tmp_path / "ref.bt"))
    for name in ("ours", "ref"):
        r = subprocess.run([octomap_tools["convert_octree"], str(tmp_path / f"{name}.bt"),
                            str(tmp_path / f"{name}.ot")], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    r = subprocess.run([octomap_tools["compare_octrees"], str(tmp_path / "ours.ot"),
                        str(tmp_path / "ref.ot")], capture_output=True, text=True)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "KLD: 0" in out and "rror" not in out, out
    back = OccupancyMap.load(ours)
    assert (back.state == OCCUPIED).sum() == 4 * 8 * 8 + 2 * 8 * 4 + 32 * 32


# -- the command line ---------------------------------------------------------------------

@pytest.mark.parametrize("name, pattern", [
    ("malformed.world", "malformed XML"),
    ("unknown_model.world", "model 'no_such_model_anywhere' not found"),
    ("missing_mesh.world", "mesh file not found"),
    ("unreadable_mesh.world", "cannot be read"),
    ("negative_size.world", "box size must be > 0"),
    ("negative_scale.world", "mesh scale must be > 0"),
    ("no_collision.world", "no collision geometry"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, name, pattern):
    env = {k: v for k, v in os.environ.items() if k not in ("GAZEBO_MODEL_PATH", "SDF_PATH")}
    r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(DATA / "bad" / name),
                        "-o", str(tmp_path / "out.bt")], capture_output=True, text=True, env=env)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("octopilot: error: "), r.stderr
    assert pattern in lines[0]
    assert not (tmp_path / "out.bt").exists()


def test_cli_bad_options(tmp_path, capsys):
    w = str(DATA / "nested.world")
    assert main(["convert", w, "-o", str(tmp_path / "x.png")]) == 2
    assert main(["convert", w, "-o", str(tmp_path / "x.bt"), "--resolution", "-1"]) == 2
    assert main(["convert", w, "-o", str(tmp_path / "x.bt"), "--bounds", "0,1,2"]) == 2
    assert main(["convert", w, "-o", str(tmp_path / "x.bt"), "--bounds", "1,0,0,1,0,1"]) == 2
    assert main(["convert", w, "-o", str(tmp_path / "nope" / "x.bt")]) == 2
    assert main(["convert", w, "-o", str(tmp_path / "x.bt"), "--bounds",
                 "-1000,1000,-1000,1000,0,10"]) == 2  # refused, not a MemoryError
    (tmp_path / "dir.bt").mkdir()
    assert main(["convert", w, "-o", str(tmp_path / "dir.bt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 7 and all(e.startswith("octopilot: error: ") for e in err)
    assert "coarser --resolution" in err[-2] and "is a folder" in err[-1]


def test_cli_npz_and_summary(tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["convert", str(DATA / "include.world"), "-o", str(out), "--model-path",
                 str(DATA / "models"), "--resolution", "0.125"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("include.world: 2 models, 6 shapes, ") and "occupied" in line
    m = OccupancyMap.load(out)
    assert m.resolution == 0.125 and (m.state == OCCUPIED).sum() > 0
    with np.load(out) as z:
        assert set(z.files) == {"state", "resolution", "origin_key", "bounds"}
    full, hollow = tmp_path / "full.npz", tmp_path / "hollow.npz"
    for out, extra in ((full, []), (hollow, ["--surface-only"])):
        assert main(["convert", str(DATA / "primitives.world"), "-o", str(out),
                     "--resolution", "0.125", "-q", *extra]) == 0
    f, h = OccupancyMap.load(full), OccupancyMap.load(hollow)
    assert 0 < (h.state == OCCUPIED).sum() < (f.state == OCCUPIED).sum()
    assert np.all(f.state[h.state == OCCUPIED] == OCCUPIED)


def test_warehouse_bt_read_back(warehouse, tmp_path, octomap_tools):
    m = warehouse.map
    p = m.save(tmp_path / "warehouse.bt")
    t = octomap.OcTree(0.1)
    assert t.readBinary(os.fsencode(p))
    rng = np.random.default_rng(5)
    occ_idx = np.argwhere(m.state == OCCUPIED)
    idx = np.vstack([np.stack([rng.integers(0, n, 2000) for n in m.shape], axis=1),
                     occ_idx[rng.choice(len(occ_idx), 2000)]])
    for c, s in zip(m.cell_centers(idx), m.state[tuple(idx.T)], strict=True):
        assert t.isNodeOccupied(t.search(c)) == (s == OCCUPIED)
    r = subprocess.run([octomap_tools["convert_octree"], str(p), str(tmp_path / "w.ot")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_maze_ground_slab_only_when_asked(shared_worlds, maze):
    _, plain, _ = maze
    conv = world_to_map(shared_worlds / "maze" / "maze.world", resolution=RES,
                        model_paths=[shared_worlds / "models"], env={}, ground=True)
    m = conv.map
    # the 100 m ground plane is ground: it does not stretch the bounds sideways
    assert m.shape[:2] == plain.shape[:2] and np.allclose(m.origin[:2], plain.origin[:2])
    below = m.index_of([[0.0, -5.0, -0.01]])[0]
    above = m.index_of([[0.0, -5.0, 0.01]])[0]
    assert np.all(m.state[:, :, below[2]] == OCCUPIED)  # one full floor layer under z = 0
    assert plain.state[tuple(below)] == FREE and m.state[tuple(above)] == FREE
    n_layer = m.shape[0] * m.shape[1]
    assert conv.occupied == int((plain.state == OCCUPIED).sum()) + n_layer
    with pytest.raises(AttributeError):
        conv.occupied = 0  # results are frozen
