"""Field data to a map: an elevation model, point clouds, or both (terrain plus trees and
buildings), in a projected CRS, shifted to a local origin the map records.

Rules, in order:

- **One working CRS**: the DEM's (a geographic DEM is first reprojected, see
  :mod:`~octopilot.world.terrain`), else the first cloud's that has one, else ``crs``. A cloud
  in another CRS is transformed into it (pyproj); an input with no CRS is taken to be in it
  (with a notice). With no CRS anywhere, the map records only its shift.
- **The local origin** is ``origin`` (CRS coordinates) or, by default, the data's horizontal
  centre rounded to 10 m at height 0, so that heights stay heights; where the heights would
  not fit the octree's key range at that resolution, the origin's height is the lowest data
  point rounded down to a metre.
- **Bounds** (local coordinates) default to the DEM's raster extent in x and y (the clouds'
  extent plus ``margin`` without a DEM) and, in z, from ``margin`` below the lowest data point
  to ``margin`` above the highest (``margin`` 5 m by default: room to fly over the top).
- **Cells**: below the terrain solid, every cell a point falls in occupied, every other cell
  free; columns beyond the DEM's edges (with larger bounds) are unknown but for their points.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._threads import physical_memory
from .._validate import as_bounds
from ..errors import InputError, WorldError
from ..geo import GeoReference, require_metric
from ..occupancy import FREE, MAX_GRID_CELLS, OCCUPIED, UNKNOWN, OccupancyMap
from .pointcloud import CLOUD_SUFFIXES, Cloud, open_cloud
from .terrain import DEM_SUFFIXES, Dem, read_dem
from .voxelize import TOL, fill_columns_nb, terrain_tops_nb

__all__ = ["FIELD_MARGIN", "SurveyConversion", "is_survey_input", "survey_to_map",
           "survey_to_bt"]

#: metres of free space around the data by default: room to fly over the highest point
FIELD_MARGIN = 5.0

#: heights keep the origin at 0 while the map's z keys stay this far inside the key range
_KEY_ROOM = 30_000


def is_survey_input(path: str | os.PathLike[str]) -> bool:
    """Whether ``convert`` reads this file as field data (a DEM or a point cloud)."""
    return Path(path).suffix.lower() in DEM_SUFFIXES + CLOUD_SUFFIXES


@dataclass(frozen=True, eq=False)
class SurveyConversion:
    """The result of :func:`survey_to_map` or :func:`survey_to_bt`.

    Attributes
    ----------
    map : the occupancy map (:func:`survey_to_map`), or None (:func:`survey_to_bt` holds no
        dense grid).
    inputs : the files read.
    shape, resolution, georef : the grid's cells, its cell size, where it lies.
    terrain_cells : cells the terrain made solid.
    points : finite points read; ``points_outside`` of them fell outside the bounds.
    occupied : occupied cells in all.
    nodes : tree nodes written (:func:`survey_to_bt`), else 0.
    seconds : wall time of reading and voxelising (and writing, for :func:`survey_to_bt`).
    notices : what was assumed or approximated, one line each.
    phases : (name, seconds) of each step, in order (``convert --verbose`` prints them).
    """

    map: OccupancyMap | None
    inputs: tuple[Path, ...]
    shape: tuple[int, int, int]
    resolution: float
    georef: GeoReference
    terrain_cells: int
    points: int
    points_outside: int
    occupied: int
    nodes: int
    seconds: float
    notices: tuple[str, ...]
    phases: tuple[tuple[str, float], ...] = ()

    def summary(self, output: str | os.PathLike[str] | None = None,
                total_seconds: float | None = None) -> str:
        shape = "x".join(str(s) for s in self.shape)
        secs = self.seconds if total_seconds is None else total_seconds
        dest = f" -> {output}" if output is not None else ""
        names = ", ".join(p.name for p in self.inputs)
        nodes = f", {self.nodes:,} tree nodes" if self.nodes else ""
        return (f"{names}: {self.terrain_cells:,} terrain cells, {self.points:,} points "
                f"({self.points_outside:,} outside the bounds), {self.occupied:,} occupied "
                f"cells of {math.prod(self.shape):,} ({shape} at {self.resolution:g} m)"
                f"{nodes}; {self.georef.describe()}, {secs:.2f} s{dest}")


def _transformer(src: str, dst: str):
    import pyproj

    try:
        return pyproj.Transformer.from_crs(pyproj.CRS.from_user_input(src),
                                           pyproj.CRS.from_user_input(dst), always_xy=True)
    except (pyproj.exceptions.CRSError, pyproj.exceptions.ProjError) as exc:
        raise WorldError(f"PROJ cannot transform {_short(src)} to {_short(dst)} ({exc})") \
            from None


def _same_crs(a: str, b: str) -> bool:
    import pyproj

    try:
        return bool(pyproj.CRS.from_user_input(a) == pyproj.CRS.from_user_input(b))
    except pyproj.exceptions.CRSError as exc:
        raise WorldError(f"a CRS PROJ does not know: {exc}") from None


@dataclass(frozen=True, eq=False)
class _Survey:
    """The inputs read and placed: what both back ends share."""

    paths: tuple[Path, ...]
    dem: Dem | None
    clouds: tuple[Cloud, ...]
    shifts: tuple[object, ...]  # per cloud: None, or a transformer into the working CRS
    origin: np.ndarray  # CRS point of local (0, 0, 0)
    bounds: np.ndarray  # local
    okey: np.ndarray
    shape: tuple[int, int, int]
    res: float
    georef: GeoReference
    notices: tuple[str, ...]

    def tops(self) -> np.ndarray:
        """Cells the terrain fills per column: (nx, ny) int32, 0 without a DEM, -1 beyond it."""
        nx, ny, nz = self.shape
        if self.dem is None:
            return np.zeros((nx, ny), dtype=np.int32)
        d, o = self.dem, self.origin
        return terrain_tops_nb(self.okey, self.res, nx, ny, nz, d.x0 - o[0], d.y0 - o[1], d.dx,
                               d.dy, d.heights - o[2], TOL)

    @property
    def total_points(self) -> int:
        return sum(c.count for c in self.clouds)

    def chunks(self, local: bool = True) -> Iterable[np.ndarray]:
        """The points by chunk, in the working CRS (``local``: minus the origin)."""
        for c, tr in zip(self.clouds, self.shifts, strict=True):
            for pts in c.chunks():
                if tr is not None:
                    x, y, z = tr.transform(pts[:, 0], pts[:, 1], pts[:, 2])  # type: ignore
                    pts = np.stack([x, y, z], axis=1)
                yield pts - self.origin if local else pts


def _read_survey(inputs: Sequence[str | os.PathLike[str]], *, resolution: float,
                 bounds: object, margin: float, origin: object, crs: str | None,
                 max_cells: float) -> _Survey:
    res = float(resolution)
    if not (math.isfinite(res) and res > 0):
        raise InputError(f"resolution must be > 0, got {resolution!r}")
    if not (math.isfinite(margin) and margin >= 0):
        raise InputError(f"margin must be >= 0, got {margin:g}")
    paths = [Path(p) for p in inputs]
    if not paths:
        raise InputError("no input: give an elevation model and/or point clouds")
    dems = [p for p in paths if p.suffix.lower() in DEM_SUFFIXES]
    clouds_in = [p for p in paths if p.suffix.lower() in CLOUD_SUFFIXES]
    other = [p for p in paths if p not in dems and p not in clouds_in]
    if other:
        raise InputError(f"{other[0]}: not an elevation model ({', '.join(DEM_SUFFIXES)}) or a "
                         f"point cloud ({', '.join(CLOUD_SUFFIXES)})")
    if len(dems) > 1:
        raise InputError("give one elevation model (merge tiles first, e.g. gdalbuildvrt into "
                         "a .vrt)")
    if crs is not None:
        from ..geo import crs_string

        try:
            crs = crs_string(crs)
        except Exception as exc:  # noqa: BLE001 - pyproj's CRSError and friends
            raise InputError(f"--crs {crs!r} is not a CRS PROJ knows ({exc})") from None
    notices: list[str] = []
    dem: Dem | None = read_dem(dems[0], crs=crs) if dems else None
    if dem is not None:
        notices.extend(dem.notices)
    clouds = [open_cloud(p) for p in clouds_in]
    work = dem.crs if dem is not None else next((c.crs for c in clouds if c.crs), crs)
    if work is not None and dem is None:  # read_dem checked the DEM's
        require_metric(work, "the point clouds")
    shifts: list[object] = []
    for c in clouds:
        given = c.crs or crs  # a file's own CRS, else the one the caller names
        if given is None or work is None or _same_crs(given, work):
            if given is None and work is not None:
                notices.append(f"{c.path.name} names no CRS: taken to be in {_short(work)}")
            shifts.append(None)
        else:
            shifts.append(_transformer(given, work))
    # the data's extent in the working CRS
    boxes = [] if dem is None else [dem.extent]
    for c, tr in zip(clouds, shifts, strict=True):
        boxes.append(c.extent if tr is None else _transformed_extent(c.extent, tr))
    ext = np.stack([np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)])
    o = _origin(ext, res, origin)
    local = ext - o
    if bounds is None:
        lo = local[0] - margin
        hi = local[1] + margin
        if dem is not None:  # beyond the raster nothing is known
            de = dem.extent - o
            lo[:2], hi[:2] = de[0, :2], de[1, :2]
        b = np.stack([lo, hi])
    else:
        b = as_bounds(bounds)
    okey, shape = OccupancyMap.grid_for(b, res, max_cells=max_cells)  # refuses a grid too big
    return _Survey(paths=tuple(paths), dem=dem, clouds=tuple(clouds), shifts=tuple(shifts),
                   origin=o, bounds=b, okey=okey, shape=shape, res=res,
                   georef=GeoReference(origin=tuple(o.tolist()), crs=work),
                   notices=tuple(notices))


def survey_to_map(inputs: Sequence[str | os.PathLike[str]], *, resolution: float,
                  bounds: object = None, margin: float = FIELD_MARGIN, origin: object = None,
                  crs: str | None = None,
                  progress: Callable[[Iterable, int], Iterable] | None = None
                  ) -> SurveyConversion:
    """Voxelise an elevation model and/or point clouds into a georeferenced dense map.

    Parameters
    ----------
    inputs : at most one DEM (``.tif`` ...) and any number of clouds (``.las``, ``.laz``,
        ``.ply``, ``.pcd``).
    resolution : metres per cell.
    bounds : local coordinates, 6 numbers or (2, 3); default: see the module docstring.
    margin : metres of free space around the data (z, and x, y without a DEM).
    origin : (3,) CRS coordinates of the local origin; default: see the module docstring.
    crs : the CRS of inputs that name none (``EPSG:32632``, WKT, a PROJ string).
    progress : ``progress(chunks, total_points)`` wraps the point chunks (a progress bar).
    """
    t0 = time.perf_counter()
    clock = _Phases()
    sv = _read_survey(inputs, resolution=resolution, bounds=bounds, margin=margin,
                      origin=origin, crs=crs, max_cells=MAX_GRID_CELLS)
    clock.lap("reading the inputs' headers and the DEM")
    state = np.zeros(sv.shape, dtype=np.uint8)
    terrain = int(fill_columns_nb(state, sv.tops(), OCCUPIED, UNKNOWN))
    clock.lap("terrain")
    read = outside = 0
    it: Iterable[np.ndarray] = sv.chunks()
    if progress is not None:
        it = progress(it, sv.total_points)
    base = (sv.okey - 32768).astype(np.float64) * sv.res
    for pts in it:
        read += len(pts)
        idx, out = _cells_of(pts, base, sv.res, sv.bounds, sv.shape)
        outside += out
        state.reshape(-1)[np.ravel_multi_index(idx.T, sv.shape)] = OCCUPIED
    clock.lap(f"points ({read:,})")
    notices = list(sv.notices) + _point_notices(read, outside, sv.bounds)
    assert FREE == 0
    m = OccupancyMap(state, resolution=sv.res, origin_key=sv.okey, bounds=sv.bounds,
                     georef=sv.georef)
    return SurveyConversion(
        map=m, inputs=sv.paths, shape=sv.shape, resolution=sv.res, georef=sv.georef,
        terrain_cells=terrain, points=read, points_outside=outside,
        occupied=int(np.count_nonzero(state == OCCUPIED)), nodes=0,
        seconds=time.perf_counter() - t0, notices=tuple(notices), phases=tuple(clock.done))


def survey_to_bt(inputs: Sequence[str | os.PathLike[str]], output: str | os.PathLike[str], *,
                 resolution: float, bounds: object = None, margin: float = FIELD_MARGIN,
                 origin: object = None, crs: str | None = None,
                 progress: Callable[[Iterable, int], Iterable] | None = None,
                 memory_limit: float | None = None) -> SurveyConversion:
    """:func:`survey_to_map` straight to a ``.bt``, holding no dense grid: per column the
    terrain's top, and the sorted Morton codes of the cells points fall in above it
    (:func:`~octopilot._octree_io.write_bt_columns`). The same cells as the dense map, for
    maps of any size the octree's keys and this machine's memory allow: the memory it will
    need is estimated before anything is allocated and refused, with the estimate, when it
    exceeds ``memory_limit`` bytes (default: 80% of the machine's physical memory).
    """
    from .._octree_io import write_bt_columns
    from .._octree_write import point_codes_nb, radix_unique_nb

    t0 = time.perf_counter()
    clock = _Phases()
    sv = _read_survey(inputs, resolution=resolution, bounds=bounds, margin=margin,
                      origin=origin, crs=crs, max_cells=math.inf)
    clock.lap("reading the inputs' headers and the DEM")
    nx, ny, nz = sv.shape
    # tops, their float work and two mip-maps per column; codes, a sort's copy and a chunk's
    # local copies per point
    need = nx * ny * 24.0 + sv.total_points * 40.0
    if sv.dem is not None:  # the heights shifted to the local origin, as the kernel reads them
        need += sv.dem.heights.size * 16.0
    limit = physical_memory() * 0.8 if memory_limit is None else float(memory_limit)
    if need > limit:
        with_pts = f" with {sv.total_points:,} points" if sv.total_points else ""
        raise InputError(
            f"converting a {nx} x {ny} x {nz}-cell map{with_pts} needs about "
            f"{need / 1e9:.3g} GB, more than the {limit / 1e9:.3g} GB this machine allows: use "
            "a coarser --resolution or smaller --bounds")
    tops = sv.tops()
    terrain = int(np.maximum(tops, 0).sum(dtype=np.int64))
    clock.lap("terrain tops")
    read = outside = end = 0
    codes = np.empty(sv.total_points, dtype=np.uint64)  # a code per point at most
    it: Iterable[np.ndarray] = sv.chunks(local=False)
    if progress is not None:
        it = progress(it, sv.total_points)
    for pts in it:
        read += len(pts)
        end, out = point_codes_nb(pts, sv.origin, sv.res, sv.bounds[0], sv.bounds[1], sv.okey,
                                  tops, nz, codes, end)
        outside += out
    clock.lap(f"points to cell codes ({read:,})")
    codes = codes[:end]
    pts_codes = codes[:radix_unique_nb(codes, np.empty_like(codes))]
    clock.lap(f"sorting the codes ({len(pts_codes):,} cells)")
    notices = list(sv.notices) + _point_notices(read, outside, sv.bounds)
    nodes = write_bt_columns(output, tops, nz, sv.okey, sv.res, pts_codes,
                             comments=sv.georef.comment_lines())
    clock.lap(f"writing the tree ({nodes:,} nodes)")
    return SurveyConversion(
        map=None, inputs=sv.paths, shape=sv.shape, resolution=sv.res, georef=sv.georef,
        terrain_cells=terrain, points=read, points_outside=outside,
        occupied=terrain + len(pts_codes), nodes=nodes, seconds=time.perf_counter() - t0,
        notices=tuple(notices), phases=tuple(clock.done))


class _Phases:
    """Wall time per step."""

    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.done: list[tuple[str, float]] = []

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.done.append((name, now - self.t))
        self.t = now


def _point_notices(read: int, outside: int, bounds: np.ndarray) -> list[str]:
    if read and read == outside:
        raise WorldError(f"none of the {read:,} points lies inside the bounds "
                         f"{np.round(bounds, 3).tolist()} (local coordinates)")
    if outside:
        return [f"{outside:,} of {read:,} points lie outside the bounds and were dropped"]
    return []


def _cells_of(pts: np.ndarray, base: np.ndarray, res: float, bounds: np.ndarray,
              shape: tuple[int, int, int]) -> tuple[np.ndarray, int]:
    """Grid indices (m, 3) of the points (local coordinates) inside the bounds, and how many
    fell outside."""
    inside = np.all((pts >= bounds[0]) & (pts <= bounds[1]), axis=1)
    q = pts[inside]
    idx = np.floor((q - base) / res).astype(np.int64)
    np.clip(idx, 0, np.array(shape) - 1, out=idx)  # a point on the top face: the last cell
    return idx, int(len(pts) - len(q))


def _transformed_extent(extent: np.ndarray, tr) -> np.ndarray:
    """Box of a box's corners and edge midpoints, transformed (a projection bends edges
    little over a survey's extent)."""
    xs = np.linspace(extent[0, 0], extent[1, 0], 9)
    ys = np.linspace(extent[0, 1], extent[1, 1], 9)
    gx, gy = np.meshgrid(xs, ys)
    gx, gy = gx.ravel(), gy.ravel()
    out = []
    for z in (extent[0, 2], extent[1, 2]):
        x, y, zz = tr.transform(gx, gy, np.full_like(gx, z))
        out.append(np.stack([x, y, zz], axis=1))
    pts = np.concatenate(out)
    return np.stack([pts.min(axis=0), pts.max(axis=0)])


def _origin(ext: np.ndarray, res: float, origin: object) -> np.ndarray:
    if origin is not None:
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise InputError(f"origin needs 3 finite numbers (E, N, H), got {origin!r}")
        return o
    centre = np.round((ext[0, :2] + ext[1, :2]) / 2.0 / 10.0) * 10.0
    z0 = 0.0
    if max(abs(ext[0, 2]), abs(ext[1, 2])) / res > _KEY_ROOM:
        z0 = float(math.floor(ext[0, 2]))
    return np.array([centre[0], centre[1], z0])


def _short(crs: str) -> str:
    return crs if len(crs) <= 40 else crs[:37] + "..."
