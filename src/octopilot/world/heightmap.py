"""SDF ``<heightmap>`` terrain: the collision surface Gazebo classic's physics builds from an image.

Everything here follows the Gazebo sources that build the collision, read for this module:

- ``gazebo/physics/HeightmapShape.cc`` (``Load``, ``Init``): the image must be square with
  2^n + 1 pixels a side (else Gazebo only prints "Heightmap data size must be square, with a
  size of 2^n+1"; its Ogre terrain cannot load it). It is sampled twice per pixel
  (``subSampling = 2``): ``vertSize = 2 w - 1`` vertices a side. ``scale.z = |size.z| /
  GetMaxElevation()`` (1 when that is 0).
- ``gazebo/common/ImageHeightmap.cc`` (``FillHeightMap``): vertex (x, y) takes the image
  bilinearly at (x / 2, y / 2), from the first byte of each pixel divided by 255, times
  ``scale.z``, in float32; vertex row y is image row y, the top row first (``Image::GetData``
  converts FreeImage's bottom-up bitmap top-down). So heights are normalised by the image's
  brightest pixel: it lands at ``size.z``.
- ``gazebo/common/Image.cc`` (``GetMaxColor``, ``GetPixel``) and ``common/Color.cc`` (``Clamp``,
  ignition-math's ``Color::Clamp`` is the same): the brightest pixel is the one whose channel
  sum is largest, and a channel byte above 1 is divided by 255 but a byte of exactly 1 is kept
  as 1.0. An 8-bit image holding a pixel of value 1 therefore has a maximum elevation of 1.0, as
  if it held a 255: :func:`max_elevation` reproduces this.
- ``gazebo/physics/ode/ODEHeightmapShape.cc`` (``Init``) and ``deps/opende/src/heightfield.cpp``:
  ODE, Gazebo classic's default engine, spans exactly ``size.x`` by ``size.y`` with the vertices
  (spacing ``size / (vertSize - 1)``), centred on its origin, adds ``pos.z`` to every height and
  is solid from 1 m (its ``thickness``) below ``pos.z`` up to the surface. Each grid square is two
  triangles split along the diagonal from its top-right to its bottom-left vertex (image
  orientation; ``GetHeight``: ``dx + dz <= 1``). The geom is turned so image columns run along
  +x and image rows along -y: the image's top-left pixel is at (-x, +y), as on a map.
- ``gazebo/physics/ode/ODECollision.cc``: the heightfield is created non-placeable, so nothing
  ever moves it from the world origin: the model, link and collision poses and ``pos.x``,
  ``pos.y`` do not move the collision (gazebo-classic issues #2167 and #2996; the visual does
  move by ``pos``). :mod:`octopilot.world.sdf` places the terrain the same way and says so.

Colour images: Gazebo classic reads the first byte of each pixel in FreeImage's memory order,
which is blue on little-endian (x86) machines, for the heights and the maximum alike. 16-bit
images: Gazebo classic has no 16-bit path (it would read one byte of each sample), so they follow
gz-common's ``ImageHeightmap::FillHeights`` (Gazebo Sim), which divides by 65535 and by the
image's maximum likewise. DEM files (GeoTIFF and others Gazebo reads through GDAL) are refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import WorldError

__all__ = [
    "SUBSAMPLING",
    "ODE_THICKNESS",
    "HeightmapImage",
    "read_heightmap_image",
    "max_elevation",
    "terrain_heights",
]

SUBSAMPLING = 2
"""Vertices per pixel along each axis (``HeightmapShape::Init``: ``this->subSampling = 2``)."""

ODE_THICKNESS = 1.0
"""Metres of solid under ``pos.z`` (``ODEHeightmapShape::Init``: "vertical thickness")."""

_DEM_SUFFIXES = (".tif", ".tiff", ".dem", ".hgt", ".asc", ".img", ".dt0", ".dt1", ".dt2",
                 ".adf", ".vrt", ".nc", ".grd")


@dataclass(frozen=True, eq=False)
class HeightmapImage:
    """The samples of a heightmap image Gazebo reads.

    Attributes
    ----------
    path : the file.
    pixels : (w, w, c) int64, the image's channels top row first; channel 0 is the one Gazebo
        reads (grey, palette index, or blue for colour images).
    bits : 8 or 16.
    colour : whether the channels differ somewhere (a colour image, not grey).
    palette : whether the samples are palette indices.
    """

    path: Path
    pixels: np.ndarray
    bits: int
    colour: bool
    palette: bool

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])


def _png_header(path: Path) -> tuple[int, int] | None:
    """``(bit depth, colour type)`` of a PNG file, from its IHDR chunk (None if not a PNG)."""
    with open(path, "rb") as fh:
        head = fh.read(33)
    if len(head) < 29 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return head[24], head[25]


_CACHE: dict[tuple[str, float], HeightmapImage] = {}


def read_heightmap_image(path: Path, *, referrer: str = "") -> HeightmapImage:
    """Read an 8 or 16-bit PNG, or a JPEG, as Gazebo's heightmap loader sees it.

    Raises
    ------
    WorldError
        Missing file, not an image, a DEM, an unsupported depth, or not square of 2^n + 1.
    """
    path = Path(path)
    where = f" ({referrer})" if referrer else ""
    if not path.is_file():
        raise WorldError(f"heightmap image not found: {path}{where}")
    key = (str(path.resolve()), path.stat().st_mtime)
    if key in _CACHE:
        return _CACHE[key]
    from PIL import Image, UnidentifiedImageError

    dem = ("DEM heightmaps (GeoTIFF and the other formats Gazebo reads through GDAL) are not "
           "supported: give an 8 or 16-bit PNG or a JPEG image")
    try:
        with Image.open(path) as im:
            im.load()
            fmt, mode = im.format, im.mode
            arr = np.asarray(im)
    except UnidentifiedImageError:
        if path.suffix.lower() in _DEM_SUFFIXES:
            raise WorldError(f"heightmap {path}: {dem}{where}") from None
        raise WorldError(f"heightmap {path} is not a PNG or JPEG image{where}") from None
    except (OSError, ValueError, SyntaxError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise WorldError(f"heightmap {path} cannot be read: {first}{where}") from None
    if fmt not in ("PNG", "JPEG", "MPO"):
        raise WorldError(f"heightmap {path} is a {fmt} image: {dem}{where}")
    bits = 8
    palette = mode == "P"
    if fmt == "PNG":
        header = _png_header(path)
        depth, ctype = header if header is not None else (8, 0)
        if depth < 8:
            raise WorldError(f"heightmap {path} has {depth} bits per sample: Gazebo reads 8-bit "
                             f"images (and 16-bit greyscale ones){where}")
        if depth == 16 and ctype != 0:
            raise WorldError(f"heightmap {path} is a 16-bit colour PNG: only 8-bit images and "
                             f"16-bit greyscale ones are supported{where}")
        bits = depth
    if bits == 16:
        pixels = arr.astype(np.int64)[:, :, None]
    elif mode in ("L", "P"):
        pixels = arr.astype(np.int64)[:, :, None]
    elif mode == "LA":
        pixels = arr[:, :, :1].astype(np.int64)
    elif mode in ("RGB", "RGBA"):
        # FreeImage keeps 24/32-bit pixels as B, G, R(, A) in memory on little-endian machines,
        # and Gazebo reads the first byte: blue first
        pixels = arr[:, :, [2, 1, 0]].astype(np.int64)
    else:
        raise WorldError(f"heightmap {path} is a {mode} image: give a greyscale or RGB image"
                         f"{where}")
    h, w = pixels.shape[:2]
    if h != w or w < 2 or (w - 1) & (w - 2):
        raise WorldError(f"heightmap {path} is {w}x{h} pixels: Gazebo needs a square image of "
                         f"2^n+1 pixels a side (such as 129, 257 or 513){where}")
    colour = pixels.shape[2] > 1 and bool(np.any(pixels != pixels[:, :, :1]))
    img = HeightmapImage(path=path, pixels=pixels, bits=bits, colour=colour, palette=palette)
    _CACHE[key] = img
    return img


def max_elevation(img: HeightmapImage) -> float:
    """``ImageHeightmap::GetMaxElevation`` (float32): channel 0 of the pixel with the largest sum.

    8-bit: each channel byte ``v`` counts as ``v / 255`` when above 1 and as ``v`` otherwise
    (Gazebo's ``Color::Clamp``); pixels are scanned bottom row first (FreeImage's order) and the
    first maximum wins. 16-bit: ``v / 65535`` (gz-common's ``Image::Pixel``).

    Examples
    --------
    >>> px = np.array([[[0], [200]], [[100], [50]]])
    >>> round(max_elevation(HeightmapImage(Path("x"), px, 8, False, False)) * 255, 3)
    200.0
    >>> px[0, 0, 0] = 1  # a byte of 1 counts as full scale
    >>> max_elevation(HeightmapImage(Path("x"), px, 8, False, False))
    1.0
    """
    px = img.pixels
    if img.bits == 16:
        values = (px / 65535.0).astype(np.float32)
    else:
        values = np.where(px > 1, px / 255.0, px).astype(np.float32)
    if values.shape[2] == 1:
        values = np.repeat(values, 3, axis=2)
    flat = values[::-1].reshape(-1, values.shape[2])  # bottom row first
    sums = flat[:, 0] + flat[:, 1] + flat[:, 2]
    return float(flat[int(np.argmax(sums)), 0])


def terrain_heights(img: HeightmapImage, size_z: float) -> np.ndarray:
    """Heights above ``pos.z`` at the ``2 w - 1`` vertices a side, as ``FillHeightMap`` makes them.

    Returns
    -------
    (n, n) float64 holding float32 values, row 0 the image's top row, column 0 its left column.
    """
    w = img.width
    full = 65535.0 if img.bits == 16 else 255.0
    px = img.pixels[:, :, 0] / full  # double, as "static_cast<int>(data[...]) / 255.0"
    top = max_elevation(img)
    # HeightmapShape::Init: ignition::math::equal(heightmapSizeZ, 0.0) uses a 1e-6 tolerance
    scale_z = 1.0 if abs(top) <= 1e-6 else abs(size_z) / float(top)
    n = w * SUBSAMPLING - 1
    f = np.arange(n) / float(SUBSAMPLING)
    lo = np.floor(f).astype(np.int64)
    hi = np.minimum(np.ceil(f).astype(np.int64), w - 1)
    d = f - lo
    dx, dy = d[None, :], d[:, None]
    px1, px2 = px[lo][:, lo], px[lo][:, hi]
    px3, px4 = px[hi][:, lo], px[hi][:, hi]
    h1 = (px1 - (px1 - px2) * dx).astype(np.float32)
    h2 = (px3 - (px3 - px4) * dx).astype(np.float32)
    diff = (h1 - h2).astype(np.float64)  # float - float in float32, then times a double
    h = ((h1.astype(np.float64) - diff * dy) * scale_z).astype(np.float32)
    return h.astype(np.float64)
