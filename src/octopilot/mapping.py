"""Building an occupancy map from range frames with OctoMap's sensor model.

:class:`MapBuilder` holds per-cell log-odds on a dense grid aligned with OctoMap's keys (so a
cell here is a leaf there) and integrates one scan at a time as OctoMap's
``OcTree::insertPointCloud`` does (Hornung et al. 2013, "OctoMap: an efficient probabilistic 3D
mapping framework based on octrees"):

- each point's ray is traversed in key space from the sensor's cell to the point's cell
  (``computeRayKeys``: the sensor's cell and every cell crossed, the end cell excluded); those
  cells are observed free, the end cell occupied;
- a point farther than ``max_range`` is cut there: its ray clears up to the range and marks
  nothing (as do the no-return rays a simulated sensor reports);
- within one scan a cell is updated once, and occupied wins over free;
- updates add log-odds ``log(0.7/0.3)`` (hit) or ``log(0.4/0.6)`` (miss), clamped to
  ``[log(0.12/0.88), log(0.97/0.03)]``; a cell is occupied above probability 0.5;
- ``discretize=True`` (OctoMap's option of the same name) first reduces the scan to one point
  per end cell, at the cell's centre: the same map wherever a cell's points all see the same
  cells on their way, and much faster for dense depth images.

Cells outside the builder's bounds are not stored (a ray is followed while it is inside).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._jit import helper
from ._octree_io import KEY_CENTER
from ._validate import as_bounds, as_point
from .errors import InputError
from .occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap

__all__ = ["MapBuilder", "PROB_HIT", "PROB_MISS", "CLAMP_MIN", "CLAMP_MAX"]

PROB_HIT, PROB_MISS = 0.7, 0.4
CLAMP_MIN, CLAMP_MAX = 0.12, 0.97


def unique_cells(keys: np.ndarray) -> np.ndarray:
    """The distinct rows of (n, 3) integer cell indices (within +-2^20), sorted: packed into
    one int64 each first: ``np.unique(axis=0)`` took 5.0 s on 60 depth frames, this 0.19 s."""
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 3) + (1 << 20)
    packed = np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2])
    m = (1 << 21) - 1
    return np.stack([packed >> 42, (packed >> 21) & m, packed & m], axis=1) - (1 << 20)


def _logodds(p: float) -> float:
    return math.log(p / (1.0 - p))


@helper
def _key(coord, inv):
    """OctoMap's ``coordToKey``: the coordinate as the float OctoMap stores (``point3d`` is
    single precision), times the inverse resolution, floored, offset to the key centre, so
    a point on a cell boundary lands where OctoMap puts it."""
    return int(math.floor(np.float64(np.float32(coord)) * inv)) + KEY_CENTER


@helper
def _axis_start(key, d, o, res):
    """One axis of OctoMap's traversal start: (step, t to the first border, t per cell), with
    OctoMap's mix of precisions (the border in double plus a float half cell)."""
    if d == 0:
        return 0, np.inf, np.inf
    step = 1 if d > 0 else -1
    border = (key - KEY_CENTER + 0.5) * res + np.float64(np.float32(step * res * 0.5))
    return step, (border - np.float64(o)) / np.float64(d), res / abs(np.float64(d))


@helper
def _push(buf, n, value):
    """``buf`` with ``value`` at index ``n``, doubled first when full."""
    if n >= buf.shape[0]:
        g = np.empty(2 * buf.shape[0] + 16, np.int64)
        g[:n] = buf[:n]
        buf = g
    buf[n] = value
    return buf


@nb.njit(cache=True)
def _insert_nb(L, seen, stamp_free, stamp_occ, scan, okey, res, o, pts, max_range,
               hit, miss, lo, hi, free_buf, occ_buf):  # pragma: no cover - compiled
    """One scan into log-odds ``L`` (flat), ``seen`` (flat); returns the cells updated
    (free, occupied) and the buffers (grown if needed)."""
    nx, ny, nz = stamp_free.shape
    nf = 0
    no = 0
    inv = 1.0 / res
    ox = _key(o[0], inv)
    oy = _key(o[1], inv)
    oz = _key(o[2], inv)
    # OctoMap computes rays in single precision (point3d): so does this, to the same cells
    o0, o1, o2 = np.float32(o[0]), np.float32(o[1]), np.float32(o[2])
    for r in range(pts.shape[0]):
        ex, ey, ez = np.float32(pts[r, 0]), np.float32(pts[r, 1]), np.float32(pts[r, 2])
        vx, vy, vz = ex - o0, ey - o1, ez - o2
        length = np.float32(math.sqrt(vx * vx + vy * vy + vz * vz))
        if not (length > 0.0):
            continue
        is_hit = True
        if max_range >= 0.0 and length > max_range:
            # new_end = origin + direction * (float) maxrange, then the ray to it
            ux, uy, uz = vx / length, vy / length, vz / length
            mr = np.float32(max_range)
            ex, ey, ez = o0 + ux * mr, o1 + uy * mr, o2 + uz * mr
            vx, vy, vz = ex - o0, ey - o1, ez - o2
            length = np.float32(math.sqrt(vx * vx + vy * vy + vz * vz))
            is_hit = False
        kx = _key(ex, inv)
        ky = _key(ey, inv)
        kz = _key(ez, inv)
        if is_hit:
            a, b, c = kx - okey[0], ky - okey[1], kz - okey[2]
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and stamp_occ[a, b, c] != scan:
                stamp_occ[a, b, c] = scan
                occ_buf = _push(occ_buf, no, (a * ny + b) * nz + c)
                no += 1
        if kx == ox and ky == oy and kz == oz:
            continue
        # OctoMap's computeRayKeys: the start cell, then every cell crossed before the end
        dx, dy, dz = vx / length, vy / length, vz / length  # float32, as OctoMap's
        cx, cy, cz = ox, oy, oz
        sx, tmx, tdx = _axis_start(cx, dx, o0, res)
        sy, tmy, tdy = _axis_start(cy, dy, o1, res)
        sz, tmz, tdz = _axis_start(cz, dz, o2, res)
        while True:
            a, b, c = cx - okey[0], cy - okey[1], cz - okey[2]
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and stamp_free[a, b, c] != scan:
                stamp_free[a, b, c] = scan
                free_buf = _push(free_buf, nf, (a * ny + b) * nz + c)
                nf += 1
            if tmx < tmy:
                if tmx < tmz:
                    cx += sx
                    tmx += tdx
                else:
                    cz += sz
                    tmz += tdz
            else:
                if tmy < tmz:
                    cy += sy
                    tmy += tdy
                else:
                    cz += sz
                    tmz += tdz
            if cx == kx and cy == ky and cz == kz:
                break
            # rounding can step past the end cell: stop at the ray's length
            if min(tmx, min(tmy, tmz)) > length:
                break
    flat_occ = stamp_occ.reshape(-1)
    for q in range(no):
        idx = occ_buf[q]
        v = L[idx] + hit
        L[idx] = min(max(v, lo), hi)
        seen[idx] = 1
    for q in range(nf):
        idx = free_buf[q]
        if flat_occ[idx] == scan:
            continue  # occupied wins within a scan
        v = L[idx] + miss
        L[idx] = min(max(v, lo), hi)
        seen[idx] = 1
    return nf, no, free_buf, occ_buf


class MapBuilder:
    """Log-odds occupancy over ``bounds`` at ``resolution``, built scan by scan.

    Parameters
    ----------
    bounds : (xmin, xmax, ymin, ymax, zmin, zmax) metres; the grid covers them in whole cells
        aligned with OctoMap's keys.
    resolution : float, metres.
    max_range : float, rays are cut at this range (default: no limit).
    discretize : bool, one ray per end cell per scan (OctoMap's ``discretize``).

    Examples
    --------
    >>> import numpy as np
    >>> b = MapBuilder([0, 4, -1, 1, 0, 2], 0.1)
    >>> b.insert([0.5, 0.05, 1.05], np.array([[3.05, 0.05, 1.05]]))  # cells (free, occupied)
    (25, 1)
    >>> m = b.occupancy()
    >>> m.counts()["occupied"], m.counts()["free"]
    (1, 25)
    """

    def __init__(self, bounds: object, resolution: float, *, max_range: float = -1.0,
                 discretize: bool = True) -> None:
        b = as_bounds(bounds, "bounds")
        if not (resolution > 0 and math.isfinite(resolution)):
            raise InputError(f"resolution must be > 0, got {resolution!r}")
        self.resolution = float(resolution)
        lo_key = np.floor(b[0] / resolution + 1e-9).astype(np.int64) + KEY_CENTER
        hi_key = np.ceil(b[1] / resolution - 1e-9).astype(np.int64) + KEY_CENTER
        self.origin_key = lo_key
        self.shape = tuple(int(v) for v in np.maximum(hi_key - lo_key, 1))
        n = int(np.prod(self.shape))
        if n > 4e8:
            raise InputError(f"a {self.shape} grid at {resolution:g} m has {n:.2g} cells: use a "
                             "coarser resolution or smaller bounds")
        self.bounds = b
        self.max_range = float(max_range) if max_range is not None else -1.0
        self.discretize = bool(discretize)
        self.logodds = np.zeros(n, np.float32)
        self.seen = np.zeros(n, np.uint8)
        # which scan last marked a cell (free / occupied), modulo 255: a byte a cell keeps
        # the traversal's random accesses in cache (measured: int32 stamps took 1.15x as long)
        self._stamp_free = np.zeros(self.shape, np.uint8)
        self._stamp_occ = np.zeros(self.shape, np.uint8)
        self._scan = 0
        self._free_buf = np.empty(1 << 16, np.int64)
        self._occ_buf = np.empty(1 << 14, np.int64)
        self.hit, self.miss = _logodds(PROB_HIT), _logodds(PROB_MISS)
        self.lo, self.hi = _logodds(CLAMP_MIN), _logodds(CLAMP_MAX)
        self.scans = 0

    def insert(self, origin: object, points: np.ndarray, *,
               misses: np.ndarray | None = None) -> tuple[int, int]:
        """Integrate one scan: sensor ``origin`` (3,), world ``points`` (n, 3) (NaN rows are
        dropped); ``misses`` (k, 3) unit directions of no-return rays, cleared up to
        ``max_range``. Returns (free, occupied) cells updated."""
        o = as_point(origin, "sensor origin")
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        if misses is not None and len(misses) and self.max_range > 0:
            m = np.asarray(misses, dtype=np.float64).reshape(-1, 3)
            p = np.vstack([p, o + m * (self.max_range * 1.000001 + self.resolution)])
        # OctoMap holds coordinates as single-precision floats: so do its rays here
        p = p.astype(np.float32).astype(np.float64)
        o = o.astype(np.float32).astype(np.float64)
        if self.discretize and len(p):
            # OctoMap's computeDiscreteUpdate: one point per cell, at its centre, then the
            # range cut as for any point
            keys = unique_cells(np.floor(p * (1.0 / self.resolution)))
            p = ((keys + 0.5) * self.resolution).astype(np.float32).astype(np.float64)
        self._scan += 1
        if self._scan > 255:  # the byte wraps: start the stamps afresh
            self._stamp_free[...] = 0
            self._stamp_occ[...] = 0
            self._scan = 1
        self.scans += 1
        nf, no, self._free_buf, self._occ_buf = _insert_nb(
            self.logodds, self.seen, self._stamp_free, self._stamp_occ, self._scan,
            self.origin_key, self.resolution, o, np.ascontiguousarray(p),
            self.max_range, self.hit, self.miss, self.lo, self.hi, self._free_buf,
            self._occ_buf)
        return int(nf), int(no)

    def occupancy(self, *, unknown: str = "free") -> OccupancyMap:
        """The map so far: occupied above probability 0.5, free where observed, unknown where
        never observed."""
        state = np.full(self.shape, UNKNOWN, np.uint8)
        seen = self.seen.reshape(self.shape).astype(bool)
        L = self.logodds.reshape(self.shape)
        state[seen & (L > 0)] = OCCUPIED
        state[seen & (L <= 0)] = FREE
        return OccupancyMap(state, resolution=self.resolution, origin_key=self.origin_key,
                            bounds=self.bounds, unknown=unknown)
