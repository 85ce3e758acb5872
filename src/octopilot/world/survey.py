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
  to ``margin`` above the highest.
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

from .._validate import as_bounds
from ..errors import InputError, WorldError
from ..geo import GeoReference
from ..occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from .pointcloud import CLOUD_SUFFIXES, Cloud, open_cloud
from .terrain import DEM_SUFFIXES, Dem, read_dem
from .voxelize import TOL, terrain_nb

__all__ = ["SurveyConversion", "is_survey_input", "survey_to_map"]

#: heights keep the origin at 0 while the map's z keys stay this far inside the key range
_KEY_ROOM = 30_000


def is_survey_input(path: str | os.PathLike[str]) -> bool:
    """Whether ``convert`` reads this file as field data (a DEM or a point cloud)."""
    return Path(path).suffix.lower() in DEM_SUFFIXES + CLOUD_SUFFIXES


@dataclass(frozen=True, eq=False)
class SurveyConversion:
    """The result of :func:`survey_to_map`.

    Attributes
    ----------
    map : the occupancy map, with its :class:`~octopilot.geo.GeoReference`.
    inputs : the files read.
    terrain_cells : cells the terrain made solid.
    points : finite points read; ``points_outside`` of them fell outside the bounds.
    occupied : occupied cells in all.
    seconds : wall time of reading and voxelising (not writing).
    notices : what was assumed or approximated, one line each.
    """

    map: OccupancyMap
    inputs: tuple[Path, ...]
    terrain_cells: int
    points: int
    points_outside: int
    occupied: int
    seconds: float
    notices: tuple[str, ...]

    def summary(self, output: str | os.PathLike[str] | None = None,
                total_seconds: float | None = None) -> str:
        m = self.map
        shape = "x".join(str(s) for s in m.shape)
        secs = self.seconds if total_seconds is None else total_seconds
        dest = f" -> {output}" if output is not None else ""
        names = ", ".join(p.name for p in self.inputs)
        where = "" if m.georef is None else f"; {m.georef.describe()}"
        return (f"{names}: {self.terrain_cells:,} terrain cells, {self.points:,} points "
                f"({self.points_outside:,} outside the bounds), {self.occupied:,} occupied "
                f"cells of {int(np.prod(m.shape)):,} ({shape} at {m.resolution:g} m){where}, "
                f"{secs:.2f} s{dest}")


def _transformer(src: str, dst: str):
    import pyproj

    return pyproj.Transformer.from_crs(pyproj.CRS.from_user_input(src),
                                       pyproj.CRS.from_user_input(dst), always_xy=True)


def _same_crs(a: str, b: str) -> bool:
    import pyproj

    return bool(pyproj.CRS.from_user_input(a) == pyproj.CRS.from_user_input(b))


def survey_to_map(inputs: Sequence[str | os.PathLike[str]], *, resolution: float,
                  bounds: object = None, margin: float = 0.5, origin: object = None,
                  crs: str | None = None,
                  progress: Callable[[Iterable, int], Iterable] | None = None
                  ) -> SurveyConversion:
    """Voxelise an elevation model and/or point clouds into a georeferenced map.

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
    clouds: list[Cloud] = [open_cloud(p) for p in clouds_in]
    work = dem.crs if dem is not None else next((c.crs for c in clouds if c.crs), crs)
    if work is not None:
        _check_metric(work)
    shifts: list[object] = []  # per cloud: None (same CRS) or a transformer into the working one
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
    okey, shape = OccupancyMap.grid_for(b, res)  # refuses a grid too big, with the estimate
    state = np.zeros(shape, dtype=np.uint8)
    terrain = 0
    if dem is not None:
        terrain = int(terrain_nb(state, okey, res, dem.x0 - o[0], dem.y0 - o[1], dem.dx, dem.dy,
                                 dem.heights - o[2], TOL, OCCUPIED, UNKNOWN))
    total = sum(c.count for c in clouds)
    read = 0
    outside = 0

    def chunks():
        for c, tr in zip(clouds, shifts, strict=True):
            for pts in c.chunks():
                if tr is not None:
                    x, y, z = tr.transform(pts[:, 0], pts[:, 1], pts[:, 2])
                    pts = np.stack([x, y, z], axis=1)
                yield pts

    it: Iterable[np.ndarray] = chunks()
    if progress is not None:
        it = progress(it, total)
    base = (okey - 32768).astype(np.float64) * res
    for pts in it:
        read += len(pts)
        outside += _mark_points(state, pts - o, base, res, b)
    if total and read == outside:
        raise WorldError(f"none of the {read:,} points lies inside the bounds "
                         f"{np.round(b, 3).tolist()} (local coordinates)")
    if outside:
        notices.append(f"{outside:,} of {read:,} points lie outside the bounds and were dropped")
    assert FREE == 0
    georef = GeoReference(origin=tuple(o.tolist()), crs=work)
    m = OccupancyMap(state, resolution=res, origin_key=okey, bounds=b, georef=georef)
    occupied = int(np.count_nonzero(state == OCCUPIED))
    return SurveyConversion(map=m, inputs=tuple(paths), terrain_cells=terrain, points=read,
                            points_outside=outside, occupied=occupied,
                            seconds=time.perf_counter() - t0, notices=tuple(notices))


def _mark_points(state: np.ndarray, pts: np.ndarray, base: np.ndarray, res: float,
                 bounds: np.ndarray) -> int:
    """Mark the cells the points (local coordinates) fall in; returns how many fell outside
    the bounds."""
    inside = np.all((pts >= bounds[0]) & (pts <= bounds[1]), axis=1)
    q = pts[inside]
    idx = np.floor((q - base) / res).astype(np.int64)
    np.clip(idx, 0, np.array(state.shape) - 1, out=idx)  # a point on the top face: last cell
    state.reshape(-1)[np.ravel_multi_index(idx.T, state.shape)] = OCCUPIED
    return int(len(pts) - len(q))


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


def _check_metric(crs: str) -> None:
    import pyproj

    c = pyproj.CRS.from_user_input(crs)
    if c.is_geographic:
        raise WorldError(f"the data's CRS {_short(crs)} is geographic (degrees): reproject the "
                         "point clouds to a projected CRS in metres, or give a DEM")
    units = {a.unit_name.lower() for a in c.axis_info[:2]}
    if not units <= {"metre", "meter"}:
        raise WorldError(f"the data's CRS {_short(crs)} is in {', '.join(sorted(units))}; "
                         "octopilot maps are in metres (reproject to a metric CRS)")


def _short(crs: str) -> str:
    return crs if len(crs) <= 40 else crs[:37] + "..."
