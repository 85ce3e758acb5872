"""Where a map lies on the Earth: its coordinate reference system and local origin.

Maps converted from field data (a GeoTIFF elevation model, LAS/LAZ/PLY/PCD point clouds) are in
a projected CRS whose coordinates (a UTM easting of 500 km, say) are far outside an octree's key
range (+-6.5 km at 0.2 m). The converter shifts them by an ``origin`` and the map records both:
local ``x, y, z`` = CRS ``E, N, H`` minus ``origin``. So the map's axes are the CRS's grid axes,
not a tangent plane: grid north differs from true north by the meridian convergence, and
distances by the projection's scale factor (UTM: 0.9996 on the central meridian). Geodetic
points (``--start-lla LAT,LON,ALT``) therefore go through the CRS itself (pyproj, PROJ's
bindings), which is exact; a tangent plane (pymap3d's ENU) about the origin would be off by the
convergence angle, metres over a kilometre. The altitude is the CRS's vertical coordinate as
the data gives it (orthometric, near AMSL, for the usual DEMs; what PX4 missions use); no
geoid model is applied.

The record travels with the map: in a ``.bt`` as header comment lines, which OctoMap's reader
skips (``AbstractOcTree::readHeader``: a token starting with ``#`` skips its line), and in an
``.npz`` as two fields.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["GeoReference", "parse_lla"]

#: header comment lines of a ``.bt`` that carry the record
_COMMENT = "# octopilot georef"


def _pyproj():
    try:
        import pyproj
    except ImportError:
        raise InputError("coordinate reference systems need pyproj: pip install "
                         "'octopilot[geo]'") from None
    return pyproj


@functools.lru_cache(maxsize=8)
def _transformers(crs: str):
    """(geodetic -> CRS, CRS -> geodetic) transformers, longitude first on both sides."""
    pyproj = _pyproj()
    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"the map's CRS {crs[:60]!r} is not one PROJ knows ({exc})") from None
    geod = c.geodetic_crs
    if geod is None:
        raise InputError(f"the map's CRS {c.name!r} has no geodetic datum: no geodetic points")
    try:
        fwd = pyproj.Transformer.from_crs(geod, c, always_xy=True)
        inv = pyproj.Transformer.from_crs(c, geod, always_xy=True)
    except pyproj.exceptions.ProjError as exc:
        raise InputError(f"PROJ cannot convert between {c.name!r} and its datum ({exc})") \
            from None
    return fwd, inv


def crs_string(crs: object) -> str:
    """A CRS as the shortest text PROJ reads back: its authority code (``EPSG:32632``) when it
    has one, else its WKT (one line)."""
    pyproj = _pyproj()
    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"{str(crs)[:60]!r} is not a CRS PROJ knows ({exc})") from None
    auth = c.to_authority(min_confidence=100)
    if auth is not None:
        return f"{auth[0]}:{auth[1]}"
    return c.to_wkt()


def require_metric(crs: str, what: str) -> None:
    """Refuse a CRS whose coordinates are not metres: geographic (degrees) or in feet."""
    pyproj = _pyproj()
    c = pyproj.CRS.from_user_input(crs)
    name = crs if len(crs) <= 40 else crs[:37] + "..."
    if c.is_geographic:
        raise InputError(f"{what}: the CRS {name} is geographic (degrees): reproject it to a "
                         "projected CRS in metres (its UTM zone, say)")
    units = {a.unit_name.lower() for a in c.axis_info[:2]}
    if not units <= {"metre", "meter"}:
        raise InputError(f"{what}: the CRS {name} is in {', '.join(sorted(units))}; octopilot "
                         "maps are in metres (reproject to a metric CRS, its UTM zone, say)")


def parse_lla(text: str, name: str) -> np.ndarray:
    """``"LAT,LON,ALT"`` (degrees, degrees, metres) checked: (3,) float64."""
    from ._validate import parse_floats

    lat, lon, alt = parse_floats(text, 3, name)
    if not -90.0 <= lat <= 90.0:
        raise InputError(f"{name}: latitude {lat:g} is outside -90..90 degrees (give LAT,LON,ALT)")
    if not -180.0 <= lon <= 180.0:
        raise InputError(f"{name}: longitude {lon:g} is outside -180..180 degrees")
    return np.array([lat, lon, alt])


@dataclass(frozen=True)
class GeoReference:
    """A map's place on the Earth.

    Attributes
    ----------
    origin : (E, N, H) in the CRS's units (metres): the CRS point at the map's local (0, 0, 0).
    crs : the CRS (``EPSG:32632`` or WKT), or None when the data carried none (then only the
        shift is known and geodetic points are refused).

    Examples
    --------
    >>> g = GeoReference(origin=(500000.0, 5300000.0, 0.0), crs="EPSG:32632")
    >>> lat, lon, alt = g.to_lla([0.0, 0.0, 412.0])
    >>> round(float(lon), 6), round(float(alt), 1)  # on the zone's central meridian
    (9.0, 412.0)
    >>> np.allclose(g.to_local([lat, lon, alt]), [0, 0, 412], atol=1e-6)
    True
    """

    origin: tuple[float, float, float]
    crs: str | None = None

    def __post_init__(self) -> None:
        o = tuple(float(v) for v in self.origin)
        if len(o) != 3 or not all(math.isfinite(v) for v in o):
            raise InputError(f"a georeference origin needs 3 finite numbers, got {self.origin!r}")
        object.__setattr__(self, "origin", o)
        if self.crs is not None and (not isinstance(self.crs, str) or "\n" in self.crs
                                     or "\r" in self.crs or not self.crs.strip()):
            raise InputError("a georeference CRS must be one line of text")

    # -- conversions ------------------------------------------------------------------------
    def _need_crs(self) -> str:
        if self.crs is None:
            raise InputError("the map has a local origin but no CRS (its data carried none; "
                             "convert with --crs): geodetic points cannot be placed on it")
        return self.crs

    def to_local(self, lla: object) -> np.ndarray:
        """Latitude, longitude (degrees), altitude (m): (3,) or (n, 3) -> local x, y, z."""
        a = np.asarray(lla, dtype=np.float64)
        pts = a.reshape(-1, 3)
        fwd, _ = _transformers(self._need_crs())
        e, n = fwd.transform(pts[:, 1], pts[:, 0])
        out = np.stack([np.asarray(e, float), np.asarray(n, float), pts[:, 2]], axis=1)
        out -= np.asarray(self.origin)
        if not np.all(np.isfinite(out)):
            raise InputError("a geodetic point lies outside the area of the map's CRS")
        return out.reshape(a.shape)

    def to_lla(self, xyz: object) -> np.ndarray:
        """Local x, y, z: (3,) or (n, 3) -> latitude, longitude (degrees), altitude (m)."""
        a = np.asarray(xyz, dtype=np.float64)
        pts = a.reshape(-1, 3) + np.asarray(self.origin)
        _, inv = _transformers(self._need_crs())
        lon, lat = inv.transform(pts[:, 0], pts[:, 1])
        out = np.stack([np.asarray(lat, float), np.asarray(lon, float), pts[:, 2]], axis=1)
        return out.reshape(a.shape)

    # -- records ----------------------------------------------------------------------------
    def comment_lines(self) -> list[str]:
        """The ``.bt`` header lines that carry this record."""
        lines = [f"{_COMMENT} origin {self.origin[0]!r} {self.origin[1]!r} {self.origin[2]!r}"]
        if self.crs is not None:
            lines.append(f"{_COMMENT} crs {self.crs}")
        return lines

    @classmethod
    def from_comment_lines(cls, lines: list[str]) -> GeoReference | None:
        """The record in a ``.bt``'s header comments, or None; a damaged one is ignored."""
        origin = None
        crs = None
        for line in lines:
            if not line.startswith(_COMMENT + " "):
                continue
            rest = line[len(_COMMENT) + 1:].strip()
            if rest.startswith("origin "):
                try:
                    origin = tuple(float(v) for v in rest[7:].split())
                except ValueError:
                    origin = None
            elif rest.startswith("crs "):
                crs = rest[4:].strip() or None
        if origin is None or len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            return None
        return cls(origin=origin, crs=crs)  # type: ignore[arg-type]

    def describe(self) -> str:
        """One line for ``info`` and summaries."""
        o = ", ".join(f"{v:.3f}" for v in self.origin)
        if self.crs is None:
            return f"local origin ({o}) in unnamed coordinates"
        name = self.crs if len(self.crs) <= 40 else self.crs[:37] + "..."
        return f"{name}, local origin ({o})"


def format_lla(lla: object) -> str:
    """``47.397742 N, 8.545594 E, 488.0 m``."""
    lat, lon, alt = (float(v) for v in np.asarray(lla, float).reshape(3))
    return (f"{abs(lat):.7f} {'N' if lat >= 0 else 'S'}, {abs(lon):.7f} "
            f"{'E' if lon >= 0 else 'W'}, {alt:.2f} m")
