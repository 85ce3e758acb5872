"""Dense occupancy grids aligned with OctoMap's key grid.

A cell of an :class:`OccupancyMap` is exactly one finest-level voxel of an OctoMap octree of the
same resolution: the cell with index ``i`` along an axis covers
``[(origin_key + i - 32768) * res, (origin_key + i - 32767) * res)``, the cube OctoMap's key
``origin_key + i`` covers. That alignment is what lets a map round-trip through ``.bt`` cell for
cell.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from functools import cached_property
from pathlib import Path
from typing import Literal

import numba as nb
import numpy as np

from ._octree_io import (
    KEY_CENTER,
    TREE_DEPTH,
    TreeData,
    paint_tree,
    read_octree,
    read_tree,
    write_bt,
)
from ._validate import as_bounds, as_point, as_points, as_positive
from .errors import InputError, MapFormatError
from .geo import GeoReference

__all__ = ["OccupancyMap", "FREE", "OCCUPIED", "UNKNOWN"]

FREE: int = 0
OCCUPIED: int = 1
UNKNOWN: int = 2

UnknownPolicy = Literal["free", "occupied"]

#: largest grid built (a byte of state, a byte of blocked and 4 of clearance per cell)
MAX_GRID_CELLS = 400_000_000

#: metres a point may sit outside the bounds' faces and still count as inside (float rounding:
#: 0 + 3 * 0.1 is 0.30000000000000004)
BOUNDS_SLACK = 1e-9


def _check_unknown(unknown: str) -> str:
    if unknown not in ("free", "occupied"):
        raise InputError(f"unknown must be 'free' or 'occupied', got {unknown!r}")
    return unknown


def _check_resolution(resolution: object) -> float:
    return as_positive(resolution, "resolution")


def _keys_for_bounds(bounds: np.ndarray, res: float, max_cells: float = MAX_GRID_CELLS
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Key of the first cell and shape of the grid covering ``bounds`` (snapped outward)."""
    # a tiny tolerance keeps bounds that sit on cell faces from growing by one cell
    flo = np.floor(bounds[0] / res + 1e-9)
    fhi = np.ceil(bounds[1] / res - 1e-9)
    if not (np.all(np.abs(flo) <= KEY_CENTER) and np.all(np.abs(fhi) <= KEY_CENTER)):
        # checked in floats: a 1e30 m box would overflow the integer cast
        raise InputError(
            f"bounds exceed what an OctoMap of resolution {res:g} m can hold "
            f"(+-{KEY_CENTER * res:g} m per axis)")
    lo = flo.astype(np.int64)
    hi = fhi.astype(np.int64)
    hi = np.maximum(hi, lo + 1)
    cells = float(np.prod((hi - lo).astype(np.float64)))
    if cells > max_cells:
        ext = bounds[1] - bounds[0]
        raise InputError(
            f"a {ext[0]:g} x {ext[1]:g} x {ext[2]:g} m map at {res:g} m would have {cells:.3g} "
            f"cells, about {cells * 6 / 1e9:.3g} GB as a dense grid with its clearance field "
            f"(limit {max_cells:.3g} cells): give smaller --bounds, or convert at a coarser "
            "--resolution")
    okey = lo + KEY_CENTER
    if np.any(okey < 0) or np.any(hi + KEY_CENTER > (1 << TREE_DEPTH)):
        raise InputError(
            f"bounds exceed what an OctoMap of resolution {res:g} m can hold "
            f"(+-{KEY_CENTER * res:g} m per axis)"
        )
    return okey, hi - lo


@nb.njit(cache=True, nogil=True)
def _paint_cubes(state, lo, size, value):  # pragma: no cover - compiled
    nx, ny, nz = state.shape
    for m in range(lo.shape[0]):
        n = size[m]
        x0 = max(lo[m, 0], 0)
        y0 = max(lo[m, 1], 0)
        z0 = max(lo[m, 2], 0)
        x1 = min(lo[m, 0] + n, nx)
        y1 = min(lo[m, 1] + n, ny)
        z1 = min(lo[m, 2] + n, nz)
        v = value[m]
        for i in range(x0, x1):
            for j in range(y0, y1):
                for k in range(z0, z1):
                    state[i, j, k] = v


def _paint_cubes_py(state: np.ndarray, lo: np.ndarray, size: np.ndarray,
                    value: np.ndarray) -> None:
    """Plain twin of :func:`_paint_cubes`."""
    for (x, y, z), n, v in zip(lo, size, value, strict=True):
        sl = tuple(slice(max(c, 0), max(c + n, 0)) for c in (x, y, z))
        state[sl] = v


class OccupancyMap:
    """A dense voxel grid of FREE / OCCUPIED / UNKNOWN cells over axis-aligned bounds.

    Build one with :meth:`from_octomap`, :meth:`from_array`, :meth:`from_boxes` or :meth:`load`.

    Attributes
    ----------
    resolution : float, edge of a cell in metres.
    origin_key : (3,) int64, OctoMap key of cell (0, 0, 0).
    origin : (3,) float64, lower corner of cell (0, 0, 0) in metres.
    shape : (nx, ny, nz).
    state : (nx, ny, nz) uint8 array of FREE, OCCUPIED, UNKNOWN (read-only).
    bounds : (2, 3) float64, ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``: where the vehicle may go.
    unknown : ``"free"`` (the study's choice) or ``"occupied"`` (the safe choice).
    georef : :class:`~octopilot.geo.GeoReference` or None: where the map lies on the Earth
        (maps converted from elevation models and point clouds carry one).

    Examples
    --------
    >>> import numpy as np
    >>> m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
    ...                             bounds=[-2, 4, -2, 2, 0, 2])
    >>> m.shape
    (60, 40, 20)
    >>> m.counts()["occupied"]
    4000
    """

    def __init__(self, state: np.ndarray, *, resolution: float, origin_key: Iterable[int],
                 bounds: object = None, unknown: str = "free",
                 georef: GeoReference | None = None) -> None:
        state = np.ascontiguousarray(state, dtype=np.uint8)
        if state.ndim != 3 or min(state.shape) < 1:
            raise InputError(f"state must be a non-empty 3D array, got shape {state.shape}")
        if state.max(initial=0) > UNKNOWN:
            raise InputError("state values must be FREE=0, OCCUPIED=1 or UNKNOWN=2")
        self.resolution = _check_resolution(resolution)
        self.origin_key = np.asarray(list(origin_key), dtype=np.int64).reshape(3)
        self.origin = (self.origin_key - KEY_CENTER) * self.resolution
        self.shape: tuple[int, int, int] = tuple(int(s) for s in state.shape)  # type: ignore
        self.unknown = _check_unknown(unknown)
        grid_bounds = np.stack([self.origin, self.origin + np.array(self.shape) * self.resolution])
        if bounds is None:
            self.bounds = grid_bounds
        else:
            b = as_bounds(bounds)
            tol = 1e-6 * self.resolution
            if np.any(b[0] < grid_bounds[0] - tol) or np.any(b[1] > grid_bounds[1] + tol):
                raise InputError("bounds must lie inside the grid")
            self.bounds = b
        state.setflags(write=False)
        self.state = state
        self.bounds.setflags(write=False)
        if georef is not None and not isinstance(georef, GeoReference):
            raise InputError(f"georef must be a GeoReference, got {type(georef).__name__}")
        self.georef = georef

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_array(cls, state: object, *, resolution: float, origin: object = (0.0, 0.0, 0.0),
                   bounds: object = None, unknown: str = "free") -> OccupancyMap:
        """A map from a dense array of cell states.

        Parameters
        ----------
        state : (nx, ny, nz) array of FREE=0, OCCUPIED=1, UNKNOWN=2 (or bool: True = occupied).
        resolution : float, metres per cell.
        origin : (3,) float, lower corner of cell (0, 0, 0); must be a multiple of the
            resolution so the grid is the octree's key grid.
        bounds : optional, 6 numbers or (2, 3); defaults to the grid's extent.
        """
        res = _check_resolution(resolution)
        o = as_point(origin, "origin")
        k = o / res
        if np.any(np.abs(k - np.round(k)) > 1e-6):
            raise InputError(
                f"origin {o.tolist()} must be a multiple of the resolution {res:g} "
                "(cells must be OctoMap voxels)"
            )
        arr = np.asarray(state)
        if arr.dtype == bool:
            arr = np.where(arr, OCCUPIED, FREE).astype(np.uint8)
        return cls(arr, resolution=res, origin_key=np.round(k).astype(np.int64) + KEY_CENTER,
                   bounds=bounds, unknown=unknown)

    @staticmethod
    def grid_for(bounds: object, resolution: float, *, max_cells: float = MAX_GRID_CELLS
                 ) -> tuple[np.ndarray, tuple[int, int, int]]:
        """The octree key of cell (0, 0, 0) and the grid shape that cover ``bounds``.

        Bounds are snapped outward to whole cells of the key grid (a face lying on a cell face,
        to 1e-9 of a cell, does not add a layer). Every constructor uses this rule. A grid of
        more than ``max_cells`` is refused with its size (``math.inf``: grids that are never
        held densely).
        """
        okey, shape = _keys_for_bounds(as_bounds(bounds), _check_resolution(resolution),
                                       max_cells)
        return okey, (int(shape[0]), int(shape[1]), int(shape[2]))

    @classmethod
    def empty(cls, bounds: object, *, resolution: float, fill: int = FREE,
              unknown: str = "free") -> OccupancyMap:
        """A map over ``bounds`` with every cell ``fill``."""
        res = _check_resolution(resolution)
        b = as_bounds(bounds)
        okey, shape = _keys_for_bounds(b, res)
        state = np.full(tuple(int(s) for s in shape), fill, dtype=np.uint8)
        return cls(state, resolution=res, origin_key=okey, bounds=b, unknown=unknown)

    @classmethod
    def from_boxes(cls, boxes: Iterable[object], *, resolution: float, bounds: object,
                   unknown: str = "free") -> OccupancyMap:
        """A map where every cell an axis-aligned box overlaps is occupied, every other free.

        ``boxes`` are ``(xmin, xmax, ymin, ymax, zmin, zmax)``.
        """
        m = cls.empty(bounds, resolution=resolution, unknown=unknown)
        state = np.array(m.state)
        for i, box in enumerate(boxes):
            b = as_bounds(box, f"box {i}")
            # clipped to the grid in floats first: a huge box must not overflow the cast
            lim = np.array(m.shape, dtype=np.float64) + 1.0
            lo = np.clip(np.floor((b[0] - m.origin) / m.resolution), -1.0, lim).astype(np.int64)
            hi = np.clip(np.ceil((b[1] - m.origin) / m.resolution), -1.0, lim).astype(np.int64)
            lo = np.clip(lo, 0, m.shape)
            hi = np.clip(hi, 0, m.shape)
            state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = OCCUPIED
        return cls(state, resolution=m.resolution, origin_key=m.origin_key, bounds=m.bounds,
                   unknown=unknown)

    @classmethod
    def from_octomap(cls, path: str | os.PathLike[str], *, bounds: object = None,
                     unknown: str = "free") -> OccupancyMap:
        """Read a real OctoMap ``.bt`` or ``.ot`` (OcTree) file.

        The tree is decoded from the file's bytes by compiled code (:func:`~._octree_io.
        read_tree`; octomap-python, :meth:`from_octomap_library`, is its cross-check). Leaves
        at every depth fill their whole cube. ``bounds`` default to the tree's metric bounding
        box and may be larger than the tree: cells the tree does not cover are UNKNOWN.
        """
        return cls.from_tree(read_tree(path), bounds=bounds, unknown=unknown)

    @classmethod
    def from_tree(cls, tree: TreeData, *, bounds: object = None,
                  unknown: str = "free") -> OccupancyMap:
        """:meth:`from_octomap` of a tree already read (:func:`~._octree_io.read_tree`)."""
        _check_unknown(unknown)
        res = float(tree.resolution)
        b = tree.metric_bounds if bounds is None else as_bounds(bounds)
        okey, shape = _keys_for_bounds(b, res)
        state = np.full(tuple(int(s) for s in shape), UNKNOWN, dtype=np.uint8)
        paint_tree(tree, state, okey)
        return cls(state, resolution=res, origin_key=okey, bounds=b, unknown=unknown,
                   georef=GeoReference.from_comment_lines(list(tree.comments)))

    @classmethod
    def from_octomap_library(cls, path: str | os.PathLike[str], *, bounds: object = None,
                             unknown: str = "free") -> OccupancyMap:
        """:meth:`from_octomap` through OctoMap's own bindings (octomap-python), leaf by leaf:
        about 1 us a leaf; the cross-check of the compiled reader."""
        _check_unknown(unknown)
        tree = read_octree(path)
        res = float(tree.getResolution())
        if tree.size() == 0:
            raise MapFormatError(f"{path}: the octree is empty")
        if bounds is None:
            b = np.stack([np.asarray(tree.getMetricMin(), float),
                          np.asarray(tree.getMetricMax(), float)])
        else:
            b = as_bounds(bounds)
        okey, shape = _keys_for_bounds(b, res)
        state = np.full(tuple(int(s) for s in shape), UNKNOWN, dtype=np.uint8)
        centers, sizes, occ = _leaves(tree, okey, shape, res)
        if len(sizes):
            n = np.round(sizes / res).astype(np.int64)
            lo = np.round(centers / res - n[:, None] / 2.0).astype(np.int64) + KEY_CENTER - okey
            val = np.where(occ, OCCUPIED, FREE).astype(np.uint8)
            _paint_cubes(state, lo, n, val)
        return cls(state, resolution=res, origin_key=okey, bounds=b, unknown=unknown)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, bounds: object = None,
             unknown: str = "free") -> OccupancyMap:
        """Read a ``.bt``/``.ot`` (OctoMap) or ``.npz`` (written by :meth:`save`) map."""
        p = Path(path)
        if p.suffix.lower() == ".npz":
            return cls._from_npz(p, bounds=bounds, unknown=unknown)
        return cls.from_octomap(p, bounds=bounds, unknown=unknown)

    @classmethod
    def _from_npz(cls, p: Path, *, bounds: object, unknown: str) -> OccupancyMap:
        if not p.exists():
            raise MapFormatError(f"map file not found: {p}")
        import zipfile

        try:
            with np.load(p, allow_pickle=False) as z:
                state = z["state"]
                res = float(z["resolution"])
                okey = z["origin_key"]
                saved_bounds = z["bounds"]
                georef = None
                if "georef_origin" in z.files:
                    crs = str(z["georef_crs"]) if "georef_crs" in z.files else ""
                    georef = GeoReference(origin=tuple(z["georef_origin"].tolist()),
                                          crs=crs or None)
            if np.asarray(okey).size != 3:
                raise ValueError(f"origin_key has {np.asarray(okey).size} values, not 3")
            m = cls(state, resolution=res, origin_key=okey, bounds=saved_bounds,
                    unknown=unknown, georef=georef)
        except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            raise MapFormatError(f"{p}: not an octopilot .npz map ({exc})") from exc
        return m if bounds is None else m.cropped(bounds)

    def cropped(self, bounds: object) -> OccupancyMap:
        """This map on other bounds: cells outside the old grid are UNKNOWN."""
        b = as_bounds(bounds)
        okey, shape = _keys_for_bounds(b, self.resolution)
        state = np.full(tuple(int(s) for s in shape), UNKNOWN, dtype=np.uint8)
        d = self.origin_key - okey  # where our cell 0 lands in the new grid
        src_lo = np.maximum(-d, 0)
        dst_lo = np.maximum(d, 0)
        n = np.minimum(np.array(self.shape) - src_lo, shape - dst_lo)
        if np.all(n > 0):
            state[dst_lo[0]:dst_lo[0] + n[0], dst_lo[1]:dst_lo[1] + n[1],
                  dst_lo[2]:dst_lo[2] + n[2]] = self.state[
                src_lo[0]:src_lo[0] + n[0], src_lo[1]:src_lo[1] + n[1], src_lo[2]:src_lo[2] + n[2]]
        return OccupancyMap(state, resolution=self.resolution, origin_key=okey, bounds=b,
                            unknown=self.unknown, georef=self.georef)

    def with_unknown(self, unknown: str) -> OccupancyMap:
        """The same cells with another policy for unknown space."""
        return OccupancyMap(self.state, resolution=self.resolution, origin_key=self.origin_key,
                            bounds=self.bounds, unknown=unknown, georef=self.georef)

    # -- output ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the map: ``.bt`` (OctoMap binary, pruned; UNKNOWN cells are left out of the
        tree) or ``.npz`` (octopilot's own, keeps the bounds). Returns the path."""
        p = Path(path)
        suffix = p.suffix.lower()
        if suffix == ".npz":
            tmp = p.with_name(p.name + ".part.npz")
            extra = {} if self.georef is None else {
                "georef_origin": np.asarray(self.georef.origin, dtype=np.float64),
                "georef_crs": np.asarray(self.georef.crs or "")}
            np.savez_compressed(tmp, state=self.state, resolution=self.resolution,
                                origin_key=self.origin_key, bounds=self.bounds, **extra)
            os.replace(tmp, p)
            return p
        if suffix != ".bt":
            raise InputError(f"can only save .bt or .npz maps, got {p.name!r}")
        codes = np.zeros(self.shape, dtype=np.uint8)  # 0 = unknown, 1 = free, 2 = occupied
        codes[self.state == FREE] = 1
        codes[self.state == OCCUPIED] = 2
        write_bt(p, codes, self.origin_key, self.resolution,
                 comments=() if self.georef is None else self.georef.comment_lines())
        return p

    # -- queries --------------------------------------------------------------------------
    def contains(self, point: object) -> bool:
        """Whether ``point`` (3,) lies inside :attr:`bounds` (faces included)."""
        p = as_point(point)
        return bool(np.all(p >= self.bounds[0] - BOUNDS_SLACK)
                    and np.all(p <= self.bounds[1] + BOUNDS_SLACK))

    def index_of(self, points: object) -> np.ndarray:
        """Cell indices ``(n, 3) int64`` of ``points`` (may be outside the grid)."""
        pts = as_points(points)
        return np.floor((pts - self.origin) / self.resolution).astype(np.int64)

    def cell_centers(self, idx: object) -> np.ndarray:
        """Centres ``(n, 3)`` of cells with indices ``idx`` ``(n, 3)``."""
        i = np.asarray(idx, dtype=np.float64).reshape(-1, 3)
        return self.origin + (i + 0.5) * self.resolution

    def counts(self) -> dict[str, int]:
        """Number of free, occupied and unknown cells."""
        c = np.bincount(self.state.ravel(), minlength=3)
        return {"free": int(c[FREE]), "occupied": int(c[OCCUPIED]), "unknown": int(c[UNKNOWN])}

    @property
    def outside_blocked(self) -> bool:
        """Whether space outside the grid counts as blocked (only when unknown is occupied)."""
        return self.unknown == "occupied"

    @cached_property
    def occupied(self) -> np.ndarray:
        """(nx, ny, nz) bool, read-only: the OCCUPIED cells (what stops a sensor's ray)."""
        o = self.state == OCCUPIED
        o.setflags(write=False)
        return o

    @cached_property
    def blocked(self) -> np.ndarray:
        """(nx, ny, nz) bool: cells the vehicle may not touch."""
        b = self.state == OCCUPIED
        if self.unknown == "occupied":
            b |= self.state == UNKNOWN
        b.setflags(write=False)
        return b

    @cached_property
    def clearance_field(self) -> np.ndarray:
        """(nx, ny, nz) float32: metres from each cell centre to the nearest blocked cell centre.

        0 in blocked cells, ``inf`` when nothing is blocked. Computed once, with ``edt``
        (seung-lab's, 6x faster than ``scipy.ndimage.distance_transform_edt`` here).
        """
        import edt

        blocked = self.blocked
        if not blocked.any() and not self.outside_blocked:
            field = np.full(self.shape, np.inf, dtype=np.float32)
        else:
            field = edt.edt(
                (~blocked).view(np.uint8),
                anisotropy=(self.resolution,) * 3,
                black_border=self.outside_blocked,
                parallel=max(1, min(4, os.cpu_count() or 1)),
            ).astype(np.float32, copy=False)
        field.setflags(write=False)
        return field

    def clear_fraction(self, radius: float) -> float:
        """The fraction of the grid's cells whose centre is at least ``radius`` from every
        blocked cell's centre."""
        field = self.clearance_field
        return float(np.count_nonzero(field >= radius)) / field.size

    @property
    def nbytes(self) -> int:
        """Memory held by the grid and whatever derived arrays are computed so far."""
        n = self.state.nbytes
        for name in ("blocked", "clearance_field"):
            if name in self.__dict__:
                n += self.__dict__[name].nbytes
        return n

    def __repr__(self) -> str:
        b = self.bounds
        return (f"OccupancyMap(resolution={self.resolution:g}, shape={self.shape}, bounds=x "
                f"{b[0, 0]:g}..{b[1, 0]:g} y {b[0, 1]:g}..{b[1, 1]:g} z {b[0, 2]:g}..{b[1, 2]:g}, "
                f"unknown={self.unknown!r})")


def _leaves(tree, okey: np.ndarray, shape: np.ndarray, res: float):
    """Centres, sizes and occupancy of the tree's leaves that touch the grid."""
    lo = (okey - KEY_CENTER) * res
    hi = lo + shape * res
    eps = 1e-9 * res
    it = tree.begin_leafs_bbx(np.asarray(lo + eps, float), np.asarray(hi - eps, float))
    centers: list[list[float]] = []
    sizes: list[float] = []
    occ: list[bool] = []
    # the leaf iterator is octomap-python's; about 1 us per leaf on this machine
    for leaf in it:
        centers.append(leaf.getCoordinate())
        sizes.append(leaf.getSize())
        occ.append(tree.isNodeOccupied(leaf))
    return (np.asarray(centers, dtype=np.float64).reshape(-1, 3),
            np.asarray(sizes, dtype=np.float64), np.asarray(occ, dtype=bool))
