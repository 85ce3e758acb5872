"""Field data to maps: GeoTIFF elevation models (rasterio), LAS/LAZ (laspy), PLY, PCD, their
CRS and local origin, geodetic points in plan, and one clear line for bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

rasterio = pytest.importorskip("rasterio")
laspy = pytest.importorskip("laspy")
pyproj = pytest.importorskip("pyproj")

from affine import Affine  # noqa: E402

from octopilot import OccupancyMap  # noqa: E402
from octopilot.cli import main  # noqa: E402
from octopilot.geo import GeoReference  # noqa: E402
from octopilot.occupancy import OCCUPIED, UNKNOWN  # noqa: E402
from octopilot.world.survey import survey_to_bt, survey_to_map  # noqa: E402
from octopilot.world.voxelize import TOL, fill_columns_nb, terrain_tops_nb  # noqa: E402

E0, N0 = 500_000.0, 5_300_000.0  # UTM 32N, on the zone's central meridian


def write_dem(path, heights, *, crs="EPSG:32632", west=E0, north=N0 + 30.0, step=1.0,
              nodata=None):
    h = np.asarray(heights, dtype=np.float32)
    profile = dict(driver="GTiff", height=h.shape[0], width=h.shape[1], count=1,
                   dtype="float32", transform=Affine(step, 0.0, west, 0.0, -step, north))
    if crs is not None:
        profile["crs"] = crs
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(h, 1)
    return path


def write_las(path, points, *, crs="EPSG:32632"):
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    hdr = laspy.LasHeader(point_format=3, version="1.4")
    hdr.offsets = pts.min(axis=0) if len(pts) else np.zeros(3)
    hdr.scales = [0.001, 0.001, 0.001]
    if crs is not None:
        hdr.add_crs(pyproj.CRS.from_user_input(crs))
    las = laspy.LasData(hdr)
    if len(pts):
        las.x, las.y, las.z = pts.T
    las.write(path)
    return path


def stored(path):
    """The points as the file holds them (quantised to its scale)."""
    las = laspy.read(path)
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)


def hill(rows=30, cols=40, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:rows, 0:cols]
    return 400.0 + 3.0 * np.exp(-((xx - 20) ** 2 + (yy - 15) ** 2) / 50.0) + rng.uniform(
        0, 0.3, (rows, cols))


def surface(h, u, t):
    """The DEM surface at raster coordinates (u east along columns, t south along rows), each
    square split along the diagonal from its (r, c + 1) to its (r + 1, c) post; written here
    apart from the kernel."""
    rows, cols = h.shape
    u = np.clip(u, 0, cols - 1)
    t = np.clip(t, 0, rows - 1)
    c = np.minimum(np.floor(u).astype(int), cols - 2)
    r = np.minimum(np.floor(t).astype(int), rows - 2)
    fu, ft = u - c, t - r
    a, b, d, e = h[r, c], h[r, c + 1], h[r + 1, c], h[r + 1, c + 1]
    lower = fu + ft <= 1
    return np.where(lower, a + (b - a) * fu + (d - a) * ft,
                    e + (b - e) * (1 - ft) + (d - e) * (1 - fu))


def test_terrain_is_solid_below_the_surface_and_no_higher(tmp_path):
    h = hill()
    dem = write_dem(tmp_path / "dem.tif", h)
    conv = survey_to_map([dem], resolution=0.25, origin=(E0, N0, 395.0))
    m = conv.map
    assert m.georef == GeoReference(origin=(E0, N0, 395.0), crs="EPSG:32632")
    occ = m.state == OCCUPIED
    # posts at pixel centres: x = 0.5 + c, y = 29.5 - r in local metres
    res = m.resolution
    lo = m.origin
    slope = np.abs(np.diff(h, axis=0)).max() + np.abs(np.diff(h, axis=1)).max()
    s = np.linspace(0, 1, 11)
    for i in range(0, m.shape[0], 3):
        for j in range(0, m.shape[1], 3):
            x = lo[0] + (i + s) * res
            y = lo[1] + (j + s) * res
            gx, gy = np.meshgrid(x, y)
            top = surface(h, gx - 0.5, 29.5 - gy).max() - 395.0  # sampled: <= the true maximum
            bottoms = lo[2] + np.arange(m.shape[2]) * res
            column = occ[i, j]
            assert np.all(column[bottoms < top - 1e-9]), (i, j)  # no gap below the surface
            # nothing above the true maximum, which is within slope * spacing of the sampled one
            assert not np.any(column[bottoms > top + slope * res / 10 + 1e-9]), (i, j)
            assert column.any()


def test_terrain_kernels_equal_their_twins():
    rng = np.random.default_rng(3)
    h = rng.uniform(0, 2, (9, 13))
    okey = np.array([32768 - 6, 32768 - 5, 32768 - 2])
    args = (okey, 0.3, 20, 14, 12, -1.2, 2.1, 0.7, 0.45, h, TOL)
    tops = terrain_tops_nb(*args)
    assert np.array_equal(tops, terrain_tops_nb.py_func(*args))
    assert (tops == -1).any() and (tops > 0).any()  # columns beyond the raster are unknown
    a = np.zeros((20, 14, 12), np.uint8)
    b = np.zeros_like(a)
    assert fill_columns_nb(a, tops, 1, 2) == fill_columns_nb.py_func(b, tops, 1, 2)
    assert np.array_equal(a, b) and (a == 2).any() and (a == 1).any()


def test_points_mark_their_cells_and_clouds_in_other_crs_are_moved(tmp_path):
    rng = np.random.default_rng(1)
    dem = write_dem(tmp_path / "dem.tif", hill())
    trees = np.array([E0 + 10, N0 + 10, 404.0]) + rng.uniform(-0.6, 0.6, (500, 3))
    las = write_las(tmp_path / "trees.laz", trees)  # LAZ, through lazrs
    # the same kind of points in Web Mercator: they must land where pyproj puts them
    merc = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:3857", always_xy=True)
    other = np.array([E0 + 30, N0 + 20, 404.0]) + rng.uniform(-0.3, 0.3, (300, 3))
    mx, my = merc.transform(other[:, 0], other[:, 1])
    las2 = write_las(tmp_path / "more.las", np.stack([mx, my, other[:, 2]], axis=1),
                     crs="EPSG:3857")
    trees = stored(las)
    back = stored(las2)
    ox, oy = merc.transform(back[:, 0], back[:, 1], direction="INVERSE")
    other = np.stack([ox, oy, back[:, 2]], axis=1)
    conv = survey_to_map([dem, las, las2], resolution=0.2, origin=(E0, N0, 0.0))
    m = conv.map
    assert conv.points == 800 and conv.points_outside == 0
    for pts in (trees, other):
        local = pts - [E0, N0, 0.0]
        idx = np.floor((local - m.origin) / m.resolution).astype(int)
        assert np.all(m.state[idx[:, 0], idx[:, 1], idx[:, 2]] == OCCUPIED)
    # the cloud-only map: exactly the points' cells are occupied, the rest free
    only = survey_to_map([las], resolution=0.2, origin=(E0, N0, 0.0)).map
    idx = np.floor((trees - [E0, N0, 0.0] - only.origin) / only.resolution).astype(int)
    cells = {tuple(c) for c in idx}
    assert only.counts()["occupied"] == len(cells)
    assert only.georef.crs == "EPSG:32632"


def test_bt_keeps_the_georeference_and_octomap_reads_it(tmp_path):
    import octomap

    dem = write_dem(tmp_path / "dem.tif", hill())
    conv = survey_to_map([dem], resolution=0.2)
    out = conv.map.save(tmp_path / "t.bt")
    tree = octomap.OcTree(str(out).encode())
    assert tree.size() > 0 and math.isclose(tree.getResolution(), 0.2)
    back = OccupancyMap.load(out)
    assert back.georef == conv.map.georef
    assert np.array_equal(back.cropped(conv.map.bounds).state == OCCUPIED,
                          conv.map.state == OCCUPIED)
    # the library's own reading agrees cell for cell
    lib = OccupancyMap.from_octomap_library(out, bounds=conv.map.bounds)
    assert np.array_equal(lib.state, back.cropped(conv.map.bounds).state)
    z = conv.map.save(tmp_path / "t.npz")
    assert OccupancyMap.load(z).georef == conv.map.georef
    assert back.with_unknown("occupied").georef == back.georef
    # default origin: the centre rounded to 10 m, heights kept
    assert conv.map.georef.origin == (E0 + 20.0, N0 + 20.0, 0.0)


@pytest.mark.parametrize("bounds", [None, [-25, 25, -22, 12, 399, 407],
                                    [-13, -6.9, -12.3, -7.1, 401, 405]])
def test_bt_from_columns_is_the_dense_maps_tree(bounds, tmp_path):
    """The column writer holds no dense grid and writes the same bytes as pruning the dense
    map (bounds past the raster give unknown columns; small bounds cut nodes)."""
    import octomap

    rng = np.random.default_rng(0)
    dem = write_dem(tmp_path / "dem.tif", hill())
    pts = np.array([E0 + 10, N0 + 10, 404.0]) + rng.uniform(-2, 2, (20000, 3))
    las = write_las(tmp_path / "t.las", pts)
    dense = survey_to_map([dem, las], resolution=0.2, bounds=bounds)
    dense.map.save(tmp_path / "dense.bt")
    cols = survey_to_bt([dem, las], tmp_path / "cols.bt", resolution=0.2, bounds=bounds)
    assert (tmp_path / "cols.bt").read_bytes() == (tmp_path / "dense.bt").read_bytes()
    assert cols.occupied == dense.occupied and cols.georef == dense.georef
    assert cols.points_outside == dense.points_outside
    lib = OccupancyMap.from_octomap_library(tmp_path / "cols.bt", bounds=dense.map.bounds)
    assert np.array_equal(lib.state, dense.map.state)
    assert octomap.OcTree(str(tmp_path / "cols.bt").encode()).size() == cols.nodes


def test_column_writer_prunes_nodes_points_fill_like_the_dense_writer(tmp_path):
    """Blocks of 4 x 4 x 4 cells aligned to octree nodes, every cell a point, over unknown
    columns and over free ones: the same bytes as the dense writer. (A block the terrain
    crosses, its other cells points, is the one node left unpruned; see the module.)"""
    from octopilot._octree_io import write_bt, write_bt_columns
    from octopilot._octree_write import morton_keys

    nx = ny = nz = 16
    okey = np.array([32768, 32768, 32768])  # aligned: cell 0 starts a node of every size
    tops = np.full((nx, ny), 2, dtype=np.int32)
    tops[:8] = -1  # unknown columns
    block = np.argwhere(np.ones((4, 4, 4), bool))
    cells = np.concatenate([block + [0, 0, 4], block + [8, 8, 8], block + [12, 0, 4]])
    codes = np.where(np.arange(nz)[None, None, :] < tops[:, :, None], 2, 1).astype(np.uint8)
    codes[tops < 0] = 0
    codes[cells[:, 0], cells[:, 1], cells[:, 2]] = 2
    n_dense = write_bt(tmp_path / "a.bt", codes, okey, 0.1)
    above = cells[cells[:, 2] >= tops[cells[:, 0], cells[:, 1]]]
    n_cols = write_bt_columns(tmp_path / "b.bt", tops, nz, okey, 0.1, morton_keys(above + okey))
    assert n_cols == n_dense
    assert (tmp_path / "a.bt").read_bytes() == (tmp_path / "b.bt").read_bytes()


def test_column_writer_matches_the_dense_writer_on_random_columns(tmp_path):
    from octopilot._octree_io import write_bt, write_bt_columns
    from octopilot._octree_write import morton_keys

    rng = np.random.default_rng(7)
    for trial in range(20):
        nx, ny, nz = rng.integers(1, 40, 3)
        okey = np.array([32768, 32768, 32768]) + rng.integers(-70, 70, 3)
        tops = rng.integers(-1, nz + 1, (nx, ny)).astype(np.int32)
        if trial % 2:  # smooth terrain, as a DEM gives
            tops = np.clip(np.cumsum(rng.integers(-1, 2, (nx, ny)), axis=1), -1, nz)
            tops = tops.astype(np.int32)
        cells = rng.integers(0, [nx, ny, nz], (int(rng.integers(0, 300)), 3))
        if trial % 5 == 0:  # a block filled with points: a node they occupy wholly
            block = np.ones((min(nx, 4), min(ny, 4), min(nz, 4)), bool)
            cells = np.concatenate([cells, np.argwhere(block)])
        codes = np.where(np.arange(nz)[None, None, :] < tops[:, :, None], 2, 1).astype(np.uint8)
        codes[tops < 0] = 0
        codes[cells[:, 0], cells[:, 1], cells[:, 2]] = 2
        if not codes.any():
            continue
        write_bt(tmp_path / "a.bt", codes, okey, 0.1)
        above = cells[cells[:, 2] >= tops[cells[:, 0], cells[:, 1]]]
        write_bt_columns(tmp_path / "b.bt", tops, nz, okey, 0.1, morton_keys(above + okey))
        a = OccupancyMap.load(tmp_path / "a.bt")
        b = OccupancyMap.load(tmp_path / "b.bt", bounds=a.bounds)
        assert np.array_equal(a.state, b.state), trial
        # the one node it may leave unpruned: terrain crossed, the rest filled by points
        assert (tmp_path / "b.bt").stat().st_size >= (tmp_path / "a.bt").stat().st_size


def test_radix_unique_equals_numpy_unique():
    from octopilot._octree_write import radix_unique_nb

    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 7, 1000, 50_000):
        a = rng.integers(0, 1 << 48, n, dtype=np.uint64)
        a = np.concatenate([a, a[: n // 3], a[:1]])
        if n == 1000:  # codes that share digits: passes skipped
            a &= np.uint64(0xFFF000FFF)
        ref = np.unique(a)
        for fn in (radix_unique_nb, radix_unique_nb.py_func):
            b = a.copy()
            m = fn(b, np.empty_like(b))
            assert np.array_equal(b[:m], ref), (n, fn)


def test_ply_and_pcd_clouds(tmp_path):
    import trimesh

    pypcd4 = pytest.importorskip("pypcd4")
    pts = np.array([[1.0, 2.0, 3.0], [1.5, 2.0, 3.0], [4.0, 4.0, 4.0]])
    trimesh.PointCloud(pts).export(tmp_path / "c.ply")
    pypcd4.PointCloud.from_xyz_points(pts.astype(np.float32)).save(tmp_path / "c.pcd")
    for name in ("c.ply", "c.pcd"):
        conv = survey_to_map([tmp_path / name], resolution=0.5, margin=1.0, origin=(0, 0, 0))
        assert conv.points == 3 and conv.map.counts()["occupied"] == 3
        assert conv.map.georef.crs is None
        assert conv.map.state[tuple(np.floor((pts[0] - conv.map.origin) / 0.5).astype(int))] \
            == OCCUPIED


def test_geographic_dem_is_reprojected_about_its_centre(tmp_path):
    import pymap3d

    h = np.full((41, 41), 200.0)
    h[8:13, 28:33] = 230.0  # a tower, 5 pixels wide: bilinear resampling keeps its middle
    step = 0.00002  # degrees: about 2.2 m north, 1.5 m east at 47 N
    dem = write_dem(tmp_path / "geo.tif", h, crs="EPSG:4326", west=8.5, north=47.4, step=step)
    conv = survey_to_map([dem], resolution=0.5)
    m = conv.map
    lat, lon = 47.4 - 10.5 * step, 8.5 + 30.5 * step
    p = m.georef.to_local([lat, lon, 229.0])
    # the spike stands where the geodetic point is, and a tangent plane puts it there too
    col = np.floor((p - m.origin) / m.resolution).astype(int)
    assert m.state[col[0], col[1], col[2]] == OCCUPIED
    c = m.georef.to_lla([0.0, 0.0, 0.0])
    e, n, _ = pymap3d.geodetic2enu(lat, lon, 0, c[0], c[1], 0)
    centre = np.array(m.georef.to_local([c[0], c[1], 0.0]))
    assert np.hypot(p[0] - centre[0] - e, p[1] - centre[1] - n) < 0.05
    assert any("reprojected" in s for s in conv.notices)


def test_plan_with_geodetic_ends(tmp_path, capsys):
    dem = write_dem(tmp_path / "dem.tif", hill())
    out = tmp_path / "m.bt"
    assert main(["convert", str(dem), "-o", str(out), "--resolution", "0.2", "--margin", "3",
                 "-q"]) == 0
    m = OccupancyMap.load(out)
    start, goal = np.array([-15.0, -15.0, 404.5]), np.array([15.0, 5.0, 404.5])
    lla_s, lla_g = m.georef.to_lla(start), m.georef.to_lla(goal)
    capsys.readouterr()
    code = main(["plan", str(out), "--start-lla", ",".join(f"{v:.10f}" for v in lla_s),
                 "--goal-lla", ",".join(f"{v:.10f}" for v in lla_g), "--radius", "0.4",
                 "-o", str(tmp_path / "p.json")])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "geodetic: start" in text and " N, " in text
    rec = json.loads((tmp_path / "p.json").read_text())
    assert np.allclose(rec["start"], start, atol=1e-4)
    assert np.allclose(rec["start_lla"], lla_s, atol=1e-8)
    assert len(rec["path_lla"]) == len(rec["path"]) and rec["georef"]["crs"] == "EPSG:32632"
    code = main(["plan", str(out), "--start", "-15,-15,404.5", "--goal", "15,5,404.5",
                 "--radius", "0.4", "-o", str(tmp_path / "q.json")])
    assert code == 0
    assert np.allclose(json.loads((tmp_path / "q.json").read_text())["path"], rec["path"],
                       atol=1e-5)


def _bad_cases(tmp_path):
    h = hill()
    cases = {
        "no CRS": (["convert", write_dem(tmp_path / "nocrs.tif", h, crs=None)], "has no CRS"),
        "all nodata": (["convert", write_dem(tmp_path / "void.tif", np.full((5, 5), -9999.0),
                                              nodata=-9999.0)], "every pixel is nodata"),
        "empty las": (["convert", write_las(tmp_path / "empty.las", np.zeros((0, 3)))],
                      "no points"),
        "garbage las": (["convert", tmp_path / "junk.las"], "cannot read it as a LAS"),
        "garbage tif": (["convert", tmp_path / "junk.tif"], "cannot read it as an elevation"),
        "feet": (["convert", write_dem(tmp_path / "ft.tif", h, crs="EPSG:2229",
                                       west=6.4e6, north=1.8e6)], "metres"),
        # 1.3 km at 0.025 m: 2.7 G columns, refused before anything is allocated
        "too big": (["convert", write_dem(tmp_path / "big.tif", np.zeros((1300, 1300))),
                     "--resolution", "0.025"], "needs about 64.9 GB"),
        "too big dense": (["convert", tmp_path / "big.tif", "--resolution", "0.025", "-o",
                           tmp_path / "big.npz"], "GB as a dense grid"),
        "two dems": (["convert", tmp_path / "nocrs.tif", tmp_path / "void.tif"],
                     "one elevation model"),
        "world flag": (["convert", tmp_path / "nocrs.tif", "--ground"], "--ground is for"),
    }
    (tmp_path / "junk.las").write_bytes(b"LASF" + b"\x00" * 50)
    # a LAZ cut in half: its header reads, its points do not (lazrs's own error)
    rng = np.random.default_rng(2)
    whole = write_las(tmp_path / "whole.laz", np.array([E0 + 10, N0 + 10, 404.0])
                      + rng.uniform(-2, 2, (200_000, 3)))
    data = whole.read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[: len(data) // 2])
    cases["truncated laz"] = (["convert", write_dem(tmp_path / "ok.tif", h),
                               tmp_path / "cut.laz"], "cannot read its points")
    (tmp_path / "junk.tif").write_bytes(b"II*\x00garbage")
    return cases


def test_bad_field_data_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    import octopilot.world.survey as survey

    monkeypatch.setattr(survey, "physical_memory", lambda: 16e9)  # any machine: too big
    cases = _bad_cases(tmp_path)
    for name, (argv, expect) in cases.items():
        if "-o" not in argv:
            argv = [*argv, "-o", tmp_path / f"{len(name)}.bt"]
        code = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        assert code == 2, (name, out, err)
        lines = [ln for ln in err.splitlines() if ln]
        assert len(lines) == 1 and lines[0].startswith("octopilot: error:"), (name, err)
        assert expect in lines[0], (name, lines[0])


def test_geodetic_ends_on_a_map_without_georeference(tmp_path, capsys):
    p = tmp_path / "w.bt"
    OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
                            bounds=[-2, 4, -2, 2, 0, 2]).save(p)
    for argv, expect in (
            (["--start-lla", "47.1,8.5,400", "--goal", "3,0,1"], "has no georeference"),
            (["--start-lla", "97,8.5,400", "--goal", "3,0,1"], "latitude 97"),
            (["--start", "0,0,1", "--start-lla", "47,8,1", "--goal", "3,0,1"], "not both"),
            (["--goal", "3,0,1"], "--start X,Y,Z (or --start-lla"),
    ):
        code = main(["plan", str(p), *argv])
        err = capsys.readouterr().err
        assert code == 2 and expect in err, (argv, err)
    # fly converts its ends before it asks anything of a vehicle (none listens here)
    code = main(["fly", str(p), "--start-lla", "47.1,8.5,400", "--goal", "3,0,1",
                 "--connect", "udp:127.0.0.1:14999", "--heartbeat-timeout", "0.5"])
    err = capsys.readouterr().err
    assert code == 2 and "has no georeference" in err, err


def test_convert_in_a_real_process_shows_no_traceback(tmp_path):
    dem = write_dem(tmp_path / "nocrs.tif", hill(), crs=None)
    r = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(dem), "-o",
                        str(tmp_path / "x.bt")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "--crs" in r.stderr
    ok = subprocess.run([sys.executable, "-m", "octopilot", "convert", str(dem), "-o",
                         str(tmp_path / "x.bt"), "--crs", "EPSG:32632", "--resolution", "0.5",
                         "--verbose"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "EPSG:32632, local origin" in ok.stdout
    assert "terrain tops" in ok.stderr and "writing the tree" in ok.stderr
    assert OccupancyMap.load(tmp_path / "x.bt").georef.crs == "EPSG:32632"
    assert (OccupancyMap.load(tmp_path / "x.bt").state == UNKNOWN).sum() == 0
