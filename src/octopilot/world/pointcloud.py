"""Point clouds from the field: LAS/LAZ (laspy, LAZ through lazrs), PLY (trimesh), PCD (pypcd4).

Each point marks the cell it falls in occupied, nothing more: no dilation, no ray clearing, so
a sparse cloud leaves gaps that the map then calls free (a cloud from a survey lidar is dense
enough at 0.2 m; say what resolution your cloud supports). Points with a non-finite coordinate
are dropped and counted. LAS files are read in chunks of :data:`CHUNK` points; PLY and PCD
files are read whole (the libraries have no chunked reader).

A LAS file's CRS comes from its header (WKT or GeoTIFF keys, ``laspy``'s ``parse_crs``, which
uses pyproj); PLY and PCD carry none.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import WorldError, first_line

__all__ = ["CLOUD_SUFFIXES", "CHUNK", "Cloud", "open_cloud"]

CLOUD_SUFFIXES = (".las", ".laz", ".ply", ".pcd")
CHUNK = 4_000_000


@dataclass(frozen=True, eq=False)
class Cloud:
    """A point cloud file, opened: its CRS, point count and extent, and its points by chunk.

    Attributes
    ----------
    path : the file.
    crs : its CRS as PROJ reads it back, or None.
    count : points in the file (before non-finite ones are dropped).
    extent : (2, 3) bounding box of the finite points, in the file's coordinates.
    """

    path: Path
    crs: str | None
    count: int
    extent: np.ndarray
    _points: np.ndarray | None = field(default=None, repr=False)

    def chunks(self, size: int = CHUNK) -> Iterator[np.ndarray]:
        """The finite points, (n, 3) float64 arrays of at most ``size`` rows."""
        if self._points is not None:
            for i in range(0, len(self._points), size):
                yield self._points[i:i + size]
            return
        laspy = _laspy()
        try:
            with laspy.open(self.path) as f:
                for pts in f.chunk_iterator(size):
                    # scaled integers: always finite
                    xyz = np.empty((len(pts), 3), dtype=np.float64)
                    xyz[:, 0] = pts.x
                    xyz[:, 1] = pts.y
                    xyz[:, 2] = pts.z
                    yield xyz
        except (laspy.errors.LaspyException, OSError, ValueError, RuntimeError) as exc:
            # lazrs raises its LazrsError (a RuntimeError) on a truncated or corrupt LAZ
            raise WorldError(f"{self.path}: cannot read its points ({first_line(exc)})") \
                from None


def _laspy():
    try:
        import laspy
    except ImportError:
        raise WorldError("LAS/LAZ point clouds need laspy: pip install 'octopilot[geo]'") \
            from None
    return laspy


def open_cloud(path: str | os.PathLike[str]) -> Cloud:
    """Open a ``.las``/``.laz``/``.ply``/``.pcd`` point cloud; refuse an empty or unreadable one."""
    p = Path(path)
    if not p.is_file():
        raise WorldError(f"point cloud not found: {p}")
    suffix = p.suffix.lower()
    if suffix in (".las", ".laz"):
        return _open_las(p)
    if suffix == ".ply":
        pts = _read_ply(p)
    elif suffix == ".pcd":
        pts = _read_pcd(p)
    else:
        raise WorldError(f"{p}: not a point cloud octopilot reads (.las, .laz, .ply, .pcd)")
    count = len(pts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise WorldError(f"{p}: the point cloud has no points" if count == 0 else
                         f"{p}: none of its {count} points has finite coordinates")
    return Cloud(path=p, crs=None, count=count,
                 extent=np.stack([pts.min(axis=0), pts.max(axis=0)]), _points=pts)


def _open_las(p: Path) -> Cloud:
    laspy = _laspy()
    try:
        with laspy.open(p) as f:
            h = f.header
            count = int(h.point_count)
            mins = np.asarray(h.mins, np.float64)
            maxs = np.asarray(h.maxs, np.float64)
            try:
                crs = h.parse_crs()
            except ImportError:
                raise WorldError(f"{p}: reading a LAS file's CRS needs pyproj: pip install "
                                 "'octopilot[geo]'") from None
            except Exception:  # noqa: BLE001 - a damaged CRS record: the file has no usable CRS
                crs = None
    except (laspy.errors.LaspyException, OSError, ValueError, RuntimeError) as exc:
        raise WorldError(f"{p}: cannot read it as a LAS/LAZ point cloud ({first_line(exc)})") \
            from None
    if count == 0:
        raise WorldError(f"{p}: the point cloud has no points")
    if not (np.all(np.isfinite(mins)) and np.all(np.isfinite(maxs)) and np.all(mins <= maxs)):
        raise WorldError(f"{p}: its header's bounding box is not finite ({mins}, {maxs})")
    from ..geo import crs_string

    return Cloud(path=p, crs=None if crs is None else crs_string(crs), count=count,
                 extent=np.stack([mins, maxs]))


def _read_ply(p: Path) -> np.ndarray:
    import trimesh

    try:
        obj = trimesh.load(p, file_type="ply", process=False)
        pts = np.asarray(getattr(obj, "vertices", np.zeros((0, 3))), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types on a malformed file
        raise WorldError(f"{p}: cannot read it as a PLY point cloud ({first_line(exc)})") \
            from None
    return pts.reshape(-1, 3)


def _read_pcd(p: Path) -> np.ndarray:
    try:
        from pypcd4 import PointCloud
    except ImportError:
        raise WorldError("PCD point clouds need pypcd4: pip install 'octopilot[geo]'") from None
    try:
        pc = PointCloud.from_path(p)
        pts = np.asarray(pc.numpy(("x", "y", "z")), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - pypcd4 raises many types on a malformed file
        raise WorldError(f"{p}: cannot read it as a PCD point cloud ({first_line(exc)})") \
            from None
    return pts.reshape(-1, 3)

