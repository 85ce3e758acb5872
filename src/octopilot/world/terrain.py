"""Digital elevation models (GeoTIFF and the other rasters GDAL reads, through rasterio).

A DEM is a raster of heights on a grid of posts. Read here with its CRS: band 1, the pixel
centre is the post (GDAL's geotransform already moves ``AREA_OR_POINT=Point`` rasters so that
this holds), row 0 north. The surface between posts is piecewise linear (each square split
along one diagonal, :func:`~octopilot.world.voxelize.terrain_nb`); the ground is solid below it.

- Nodata pixels (the band's nodata value, its mask, or NaN) take the height of the nearest
  valid pixel (``scipy.ndimage.distance_transform_edt``), with a notice; a raster with no
  valid pixel is refused.
- A raster in a geographic CRS (degrees, as SRTM or Copernicus DEMs come) is first reprojected
  (bilinear, ``rasterio.warp.reproject``) to an azimuthal equidistant projection about its
  centre, in metres: the projection PX4 uses for its local frame.
- A raster without a CRS is refused unless the caller names one, a rotated or sheared one is
  refused, and one whose CRS is not in metres too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import WorldError, first_line

__all__ = ["DEM_SUFFIXES", "Dem", "read_dem"]

DEM_SUFFIXES = (".tif", ".tiff", ".vrt", ".asc", ".img", ".hgt", ".dem")
"""File endings ``convert`` reads as elevation models."""


@dataclass(frozen=True, eq=False)
class Dem:
    """An elevation model in a projected CRS (metres).

    Attributes
    ----------
    heights : (rows, cols) float64, row 0 north; nodata already filled.
    x0, y0 : CRS coordinates of the centre of pixel (0, 0), the north-west one.
    dx, dy : post spacing east and south, > 0.
    crs : the CRS as PROJ reads it back (``EPSG:32632``, a WKT or a PROJ string).
    filled : nodata pixels that took their nearest valid neighbour's height.
    notices : what was approximated, one line each.
    """

    path: Path
    heights: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float
    crs: str
    filled: int
    notices: tuple[str, ...]

    @property
    def extent(self) -> np.ndarray:
        """(2, 3) CRS box of the raster: pixel edges in x, y; lowest and highest post in z."""
        rows, cols = self.heights.shape
        return np.array([
            [self.x0 - self.dx / 2, self.y0 - (rows - 0.5) * self.dy, float(self.heights.min())],
            [self.x0 + (cols - 0.5) * self.dx, self.y0 + self.dy / 2, float(self.heights.max())],
        ])


def _rasterio():
    try:
        import rasterio
    except ImportError:
        raise WorldError("elevation models need rasterio: pip install 'octopilot[geo]'") \
            from None
    return rasterio


def read_dem(path: str | os.PathLike[str], *, crs: str | None = None) -> Dem:
    """Read band 1 of a DEM raster with its georeference.

    Parameters
    ----------
    crs : the CRS to assume when the file names none (else such a file is refused).
    """
    from ..geo import crs_string, require_metric

    rasterio = _rasterio()
    p = Path(path)
    if not p.is_file():
        raise WorldError(f"elevation model not found: {p}")
    try:
        with rasterio.open(p) as src:
            band = src.read(1, masked=True)
            transform = src.transform
            src_crs = src.crs
    except rasterio.errors.RasterioError as exc:
        raise WorldError(f"{p}: cannot read it as an elevation model ({first_line(exc)})") \
            from None
    if src_crs is None:
        if crs is None:
            raise WorldError(f"{p}: the raster has no CRS (coordinate reference system), so it "
                             "cannot be placed; give --crs (e.g. --crs EPSG:32632) if you know it")
        try:
            src_crs = rasterio.crs.CRS.from_user_input(crs)
        except rasterio.errors.CRSError as exc:
            raise WorldError(f"--crs {crs[:60]!r}: not a CRS GDAL knows ({exc})") from None
    if transform.b != 0 or transform.d != 0:
        six = tuple(transform)[:6]
        raise WorldError(f"{p}: the raster is rotated or sheared (geotransform {six}); warp it "
                         "north-up first, e.g. with gdalwarp")
    heights = np.ma.filled(band.astype(np.float64), np.nan)
    valid = np.isfinite(heights)
    if not valid.any():
        raise WorldError(f"{p}: the raster holds no elevation (every pixel is nodata)")
    notices: list[str] = []
    if src_crs.is_geographic:
        heights, transform, src_crs = _to_local_projection(rasterio, heights, transform, src_crs)
        notices.append(f"{p.name}: reprojected from geographic coordinates to an azimuthal "
                       "equidistant projection about its centre (bilinear); the corners of the "
                       "new raster beyond the old footprint count as nodata below")
        valid = np.isfinite(heights)
    crs_text = crs_string(src_crs.to_wkt())
    require_metric(crs_text, str(p))
    filled = int(heights.size - np.count_nonzero(valid))
    if filled:
        from scipy.ndimage import distance_transform_edt

        idx = distance_transform_edt(~valid, return_distances=False, return_indices=True)
        heights = heights[tuple(idx)]
        notices.append(f"{p.name}: {filled} nodata pixels took the height of their nearest "
                       "valid pixel")
    if min(heights.shape) < 2:
        raise WorldError(f"{p}: the raster is {heights.shape[1]} x {heights.shape[0]} pixels; "
                         "an elevation model needs at least 2 x 2")
    a, e = float(transform.a), float(transform.e)
    x0 = float(transform.c) + a / 2
    y0 = float(transform.f) + e / 2
    if a < 0:  # columns run west: flip them east
        heights = heights[:, ::-1]
        x0 += (heights.shape[1] - 1) * a
        a = -a
    if e > 0:  # rows run north: flip them south
        heights = heights[::-1, :]
        y0 += (heights.shape[0] - 1) * e
        e = -e
    return Dem(path=p, heights=np.ascontiguousarray(heights), x0=x0, y0=y0, dx=a, dy=-e,
               crs=crs_text, filled=filled, notices=tuple(notices))


def _to_local_projection(rasterio, heights, transform, src_crs):
    """Reproject a geographic raster to an azimuthal equidistant projection about its centre."""
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    rows, cols = heights.shape

    def at(col: float, row: float) -> tuple[float, float]:  # north-up: no rotation terms
        return transform.c + col * transform.a, transform.f + row * transform.e

    lon, lat = at(cols / 2, rows / 2)
    dst_crs = rasterio.crs.CRS.from_proj4(
        f"+proj=aeqd +lat_0={lat:.9f} +lon_0={lon:.9f} +x_0=0 +y_0=0 +datum=WGS84 +units=m "
        "+no_defs")
    left, top = at(0, 0)
    right, bottom = at(cols, rows)
    dst_transform, w, h = calculate_default_transform(
        src_crs, dst_crs, cols, rows, left=min(left, right), bottom=min(top, bottom),
        right=max(left, right), top=max(top, bottom))
    # square pixels of the finer of the two spacings the default transform proposes
    step = min(abs(dst_transform.a), abs(dst_transform.e))
    dst_transform, w, h = calculate_default_transform(
        src_crs, dst_crs, cols, rows, left=min(left, right), bottom=min(top, bottom),
        right=max(left, right), top=max(top, bottom), resolution=step)
    out = np.full((h, w), np.nan, dtype=np.float64)
    reproject(source=heights, destination=out, src_transform=transform, src_crs=src_crs,
              src_nodata=np.nan, dst_transform=dst_transform, dst_crs=dst_crs,
              dst_nodata=np.nan, resampling=Resampling.bilinear)
    return out, dst_transform, dst_crs

