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
from .collision import _cube_dist, _first_at_least, _offset_table
from .errors import InputError
from .occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap

__all__ = ["MapBuilder", "LiveMap", "PROB_HIT", "PROB_MISS", "CLAMP_MIN", "CLAMP_MAX"]

PROB_HIT, PROB_MISS = 0.7, 0.4
#: rays per traversal below which a scan is not shared between two
_THREAD_MIN_POINTS = 4096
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


@nb.njit(cache=True, nogil=True)
def _discrete_nb(pts, stamp_end, scan, okey, res):  # pragma: no cover - compiled
    """OctoMap's ``computeDiscreteUpdate``: each point moved to the centre of its cell, a
    cell's second point dropped (``stamp_end``): 1 ms a depth frame where ``np.unique`` on
    the packed keys took 7 ms. Points outside the grid are all kept, flagged in the second
    array (the caller drops their repeats: a repeat's ray is the same, but all of it is
    walked)."""
    nx, ny, nz = stamp_end.shape
    inv = 1.0 / res
    out = np.empty_like(pts)
    outside = np.zeros(pts.shape[0], np.bool_)
    n = 0
    for r in range(pts.shape[0]):
        kx = math.floor(pts[r, 0] * inv)
        ky = math.floor(pts[r, 1] * inv)
        kz = math.floor(pts[r, 2] * inv)
        a = kx + KEY_CENTER - okey[0]
        b = ky + KEY_CENTER - okey[1]
        c = kz + KEY_CENTER - okey[2]
        if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz:
            if stamp_end[a, b, c] == scan:
                continue
            stamp_end[a, b, c] = scan
        else:
            outside[n] = True
        out[n, 0] = np.float64(np.float32((kx + 0.5) * res))
        out[n, 1] = np.float64(np.float32((ky + 0.5) * res))
        out[n, 2] = np.float64(np.float32((kz + 0.5) * res))
        n += 1
    return out[:n], outside[:n]


@nb.njit(cache=True, nogil=True)
def _traverse_nb(stamp_free, stamp_occ, scan, okey, res, o, pts, max_range, free_buf,
                 occ_buf):  # pragma: no cover - compiled
    """The cells one scan observes: returns how many free and occupied (their flat indices
    first in the buffers) and the buffers (grown if needed). The updates are
    :func:`_apply_nb`'s (kept apart: with them and the discretisation in one kernel the
    traversal ran 2.5x slower at LLVM level 1).

    From a sensor inside the grid the walk keeps the cell's flat index and stops where the
    ray leaves the grid (a box: it never comes back), where it had gone on to the end cell
    checking three bounds a step: the same cells in the same order, 9.5 -> 4.2 ms a
    decimated warehouse frame (394 frames of an offline flight, measured)."""
    nx, ny, nz = stamp_free.shape
    sf = stamp_free.reshape(-1)
    so = stamp_occ.reshape(-1)
    nf = 0
    no = 0
    inv = 1.0 / res
    ox = _key(o[0], inv)
    oy = _key(o[1], inv)
    oz = _key(o[2], inv)
    a0, b0, c0 = ox - okey[0], oy - okey[1], oz - okey[2]
    inside = 0 <= a0 < nx and 0 <= b0 < ny and 0 <= c0 < nz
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
        ea, eb, ec = kx - okey[0], ky - okey[1], kz - okey[2]
        if is_hit and 0 <= ea < nx and 0 <= eb < ny and 0 <= ec < nz:
            e = (ea * ny + eb) * nz + ec
            if so[e] != scan:
                so[e] = scan
                occ_buf = _push(occ_buf, no, e)
                no += 1
        if kx == ox and ky == oy and kz == oz:
            continue
        # OctoMap's computeRayKeys: the start cell, then every cell crossed before the end
        dx, dy, dz = vx / length, vy / length, vz / length  # float32, as OctoMap's
        sx, tmx, tdx = _axis_start(ox, dx, o0, res)
        sy, tmy, tdy = _axis_start(oy, dy, o1, res)
        sz, tmz, tdz = _axis_start(oz, dz, o2, res)
        a, b, c = a0, b0, c0
        idx = (a * ny + b) * nz + c
        while True:
            if inside:
                if sf[idx] != scan:
                    sf[idx] = scan
                    free_buf = _push(free_buf, nf, idx)
                    nf += 1
            elif 0 <= a < nx and 0 <= b < ny and 0 <= c < nz:
                idx = (a * ny + b) * nz + c
                if sf[idx] != scan:
                    sf[idx] = scan
                    free_buf = _push(free_buf, nf, idx)
                    nf += 1
            if tmx < tmy:
                if tmx < tmz:
                    a += sx
                    idx += sx * ny * nz
                    tmx += tdx
                    if inside and not 0 <= a < nx:
                        break
                else:
                    c += sz
                    idx += sz
                    tmz += tdz
                    if inside and not 0 <= c < nz:
                        break
            else:
                if tmy < tmz:
                    b += sy
                    idx += sy * nz
                    tmy += tdy
                    if inside and not 0 <= b < ny:
                        break
                else:
                    c += sz
                    idx += sz
                    tmz += tdz
                    if inside and not 0 <= c < nz:
                        break
            if a == ea and b == eb and c == ec:
                break
            # rounding can step past the end cell: stop at the ray's length
            if min(tmx, min(tmy, tmz)) > length:
                break
    return nf, no, free_buf, occ_buf


@helper
def _update_cell(L, state, idx, dv, lo, hi, flips, nflip):
    was = state[idx] == OCCUPIED
    v = min(max(L[idx] + dv, lo), hi)
    L[idx] = v
    state[idx] = OCCUPIED if v > 0.0 else FREE
    if was != (v > 0.0):
        flips = _push(flips, nflip, idx)
        nflip += 1
    return flips, nflip


@nb.njit(cache=True, nogil=True)
def _apply_nb(L, state, stamp_occ, stamp_free, scan, free0, nf0, occ0, no0, free1, nf1, occ1,
              no1, hit, miss, lo, hi, flips):  # pragma: no cover - compiled
    """The log-odds updates of one traversed scan, from one traversal (``*0``) or two that
    shared its rays (``*1``, their own stamps): a cell once, occupied winning within the scan
    (the first traversal's stamps mark what is done). Returns how many cells changed between
    occupied and not (their flat indices first in ``flips``), ``flips`` (grown if needed),
    and how many distinct cells the scan saw free and occupied."""
    so = stamp_occ.reshape(-1)
    sf = stamp_free.reshape(-1)
    nflip = 0
    nf, no = nf0, no0  # distinct cells the scan saw free / occupied
    for q in range(no0):
        flips, nflip = _update_cell(L, state, occ0[q], hit, lo, hi, flips, nflip)
    for q in range(no1):
        idx = occ1[q]
        if so[idx] == scan:
            continue
        so[idx] = scan
        no += 1
        flips, nflip = _update_cell(L, state, idx, hit, lo, hi, flips, nflip)
    for q in range(nf0):
        idx = free0[q]
        if so[idx] == scan:
            continue  # occupied wins within a scan
        flips, nflip = _update_cell(L, state, idx, miss, lo, hi, flips, nflip)
    for q in range(nf1):
        idx = free1[q]
        if sf[idx] != scan:
            nf += 1
        if so[idx] == scan or sf[idx] == scan:
            continue  # occupied, or done by the first traversal
        flips, nflip = _update_cell(L, state, idx, miss, lo, hi, flips, nflip)
    return nflip, flips, nf, no


class MapBuilder:
    """Log-odds occupancy over ``bounds`` at ``resolution``, built scan by scan.

    Parameters
    ----------
    bounds : (xmin, xmax, ymin, ymax, zmin, zmax) metres; the grid covers them in whole cells
        aligned with OctoMap's keys.
    resolution : float, metres.
    max_range : float, rays are cut at this range (default: no limit).
    discretize : bool, one ray per end cell per scan (OctoMap's ``discretize``).
    threads : int or None, 1 (default) or 2: two traversals share the rays of a large scan,
        each with its own stamps, merged so that the map is the same cell for cell (1.3x on
        this 2-core machine's depth frames); None: 2 where the machine has two cores.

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
                 discretize: bool = True, threads: int | None = 1) -> None:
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
        from ._threads import workers

        #: traversals sharing a scan's rays (1 or 2; two halves of a large scan run at once)
        self.threads = min(2, workers(threads))
        self.logodds = np.zeros(n, np.float32)
        #: (n,) uint8, FREE / OCCUPIED / UNKNOWN of each cell (flat, C order of ``shape``):
        #: occupied above probability 0.5, free where observed, unknown where never observed
        self.state = np.full(n, UNKNOWN, np.uint8)
        # which scan last marked a cell (free / occupied / end cell), modulo 255: a byte a
        # cell keeps the traversal's random accesses in cache (measured: int32 stamps took
        # 1.15x as long)
        self._stamp_free = np.zeros(self.shape, np.uint8)
        self._stamp_occ = np.zeros(self.shape, np.uint8)
        self._stamp_end = np.zeros(self.shape, np.uint8)
        self._scan = 0
        self._free_buf = np.empty(1 << 16, np.int64)
        self._occ_buf = np.empty(1 << 14, np.int64)
        # the second traversal's own stamps and buffers (made when first needed)
        self._second: list[np.ndarray] = []
        self._flips = np.empty(1 << 12, np.int64)
        self.hit, self.miss = _logodds(PROB_HIT), _logodds(PROB_MISS)
        self.lo, self.hi = _logodds(CLAMP_MIN), _logodds(CLAMP_MAX)
        self.scans = 0
        self._nflip = 0

    @property
    def seen(self) -> np.ndarray:
        """(n,) bool, flat: cells observed at least once."""
        return self.state != UNKNOWN

    @property
    def flipped(self) -> np.ndarray:
        """Flat indices of the cells the last :meth:`insert` turned occupied or back (what a
        distance field must update; read :attr:`state` for which way)."""
        return self._flips[:self._nflip]

    def insert(self, origin: object, points: np.ndarray, *,
               misses: np.ndarray | None = None) -> tuple[int, int]:
        """Integrate one scan: sensor ``origin`` (3,), world ``points`` (n, 3) (NaN rows are
        dropped); ``misses`` (k, 3) unit directions of no-return rays, cleared up to
        ``max_range``. Returns (free, occupied) cells updated; :attr:`flipped` lists the cells
        whose occupancy changed."""
        o = as_point(origin, "sensor origin")
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        if misses is not None and len(misses) and self.max_range > 0:
            m = np.asarray(misses, dtype=np.float64).reshape(-1, 3)
            p = np.vstack([p, o + m * (self.max_range * 1.000001 + self.resolution)])
        # OctoMap holds coordinates as single-precision floats: so do its rays here
        p = p.astype(np.float32).astype(np.float64)
        o = o.astype(np.float32).astype(np.float64)
        self._scan += 1
        if self._scan > 255:  # the byte wraps: start the stamps afresh
            self._stamp_free[...] = 0
            self._stamp_occ[...] = 0
            self._stamp_end[...] = 0
            for a in self._second[:2]:
                a[...] = 0
            self._scan = 1
        self.scans += 1
        p = np.ascontiguousarray(p)
        if self.discretize:
            p, out = _discrete_nb(p, self._stamp_end, self._scan, self.origin_key,
                                  self.resolution)
            if out.any():  # cell centres: their keys come back exactly
                keys = unique_cells(np.floor(p[out] * (1.0 / self.resolution)))
                far = ((keys + 0.5) * self.resolution).astype(np.float32).astype(np.float64)
                p = np.ascontiguousarray(np.vstack([p[~out], far]))
        n_threads = self.threads if len(p) >= 2 * _THREAD_MIN_POINTS else 1
        if n_threads == 1:
            nf, no, self._free_buf, self._occ_buf = _traverse_nb(
                self._stamp_free, self._stamp_occ, self._scan, self.origin_key,
                self.resolution, o, p, self.max_range, self._free_buf, self._occ_buf)
            nf1 = no1 = 0
            free1 = occ1 = self._free_buf[:0]
        else:
            from ._threads import pool

            if not self._second:
                self._second = [np.zeros(self.shape, np.uint8), np.zeros(self.shape, np.uint8),
                                np.empty(1 << 16, np.int64), np.empty(1 << 14, np.int64)]
            s2 = self._second
            half = len(p) // 2
            job = pool(2).submit(_traverse_nb, s2[0], s2[1], self._scan, self.origin_key,
                                 self.resolution, o, p[half:], self.max_range, s2[2], s2[3])
            nf, no, self._free_buf, self._occ_buf = _traverse_nb(
                self._stamp_free, self._stamp_occ, self._scan, self.origin_key,
                self.resolution, o, p[:half], self.max_range, self._free_buf, self._occ_buf)
            nf1, no1, s2[2], s2[3] = job.result()
            free1, occ1 = s2[2], s2[3]
        self._nflip, self._flips, nf, no = _apply_nb(
            self.logodds, self.state, self._stamp_occ, self._stamp_free, self._scan,
            self._free_buf, nf, self._occ_buf, no, free1, nf1, occ1, no1, self.hit, self.miss,
            self.lo, self.hi, self._flips)
        return int(nf), int(no)

    def mark_free(self, cells: np.ndarray) -> None:
        """Declare flat cell indices observed free where nothing was observed yet (what an
        operator vouches for, e.g. the take-off column); observed cells are left as they
        are."""
        idx = np.asarray(cells, dtype=np.int64).ravel()
        idx = idx[self.state[idx] == UNKNOWN]
        self.state[idx] = FREE
        self.logodds[idx] = np.minimum(self.logodds[idx], np.float32(self.miss))

    def occupancy(self, *, unknown: str = "free") -> OccupancyMap:
        """The map so far: occupied above probability 0.5, free where observed, unknown where
        never observed."""
        return OccupancyMap(self.state.reshape(self.shape).copy(), resolution=self.resolution,
                            origin_key=self.origin_key, bounds=self.bounds, unknown=unknown)


@nb.njit(cache=True, nogil=True)
def _field_update_nb(field, blocked, state, veto, shape, flips, nflip, offsets, offdist, deltas,
                     moffsets, mdist, mdeltas, rows, reach, cap, mark, epoch,
                     dirty):  # pragma: no cover - compiled
    """Bring the capped distance field up to date after ``flips`` (cells that turned occupied
    or back); returns how many cells it rewrote and ``dirty`` (grown if needed).

    ``field`` holds, per cell, the distance from its centre to the nearest blocked cell
    centre when that is below ``cap``, else ``cap``; ``offsets`` are every offset closer than
    ``cap`` sorted by ``offdist`` (float32 metres), ``deltas`` the same as flat-index steps,
    ``reach`` their largest component; ``moffsets``, ``mdist``, ``mdeltas`` the same offsets
    in the order of their flat steps (memory order), for the two passes that visit a whole
    ball in any order. A cell that turned blocked lowers the field within
    ``cap`` of it (a ball of minima). A cell that turned free can only raise the cells whose
    value is its distance from them (it was their nearest); those alone are recomputed, by
    scanning the sorted offsets from that distance on (nothing was blocked nearer) to the
    first blocked cell; cells of this batch that turned blocked nearer lower them after.
    A cell at least ``reach`` from every face of the grid takes its ball by flat steps, with
    no bounds checks. Both changes together: 39 -> 7.2 ms median a frame (offline, a maze
    flight at margin 0.31 m).

    Both ball passes skip the part of the ball nearer to a blocked face neighbour of the cell
    than to the cell (``rows``: the ball's (dx, dy) rows in ``moffsets``, which are in
    lexicographic order; a blocked neighbour at +x leaves dx <= 0, and so on). Exact: a cell x
    takes its value from a blocked cell b* nearest to it, and no neighbour of b* is strictly
    nearer to x, so b*'s pass never skips x; a cell skipped in a freed cell's pass is nearer
    to a neighbour blocked after the batch, which lowers it (already, or in the last pass).
    A cell filled into a wall with its four in-plane neighbours blocked visits only the line
    along the wall's normal."""
    nx, ny, nz = shape[0], shape[1], shape[2]
    nq = offsets.shape[0]
    for q in range(nflip):
        f = flips[q]
        blocked[f] = state[f] == OCCUPIED or veto[f] != 0
    nd = 0
    for q in range(nflip):
        f = flips[q]
        if blocked[f]:
            continue
        i, j, k = _cell_ijk(f, ny, nz)
        fast = _inside(i, j, k, reach, nx, ny, nz)
        lx, hx, ly, hy, lz, hz = _open_box(blocked, i, j, k, nx, ny, nz, reach)
        for u in range(lx, hx + 1):
            for v in range(ly, hy + 1):
                for t in range(*_row_span(rows, reach, u, v, lz, hz)):
                    x = f + mdeltas[t] if fast else _offset_cell(i, j, k, moffsets, t, nx, ny,
                                                                nz)
                    if x >= 0 and field[x] == mdist[t] and mark[x] != epoch:
                        mark[x] = epoch
                        dirty = _push(dirty, nd, x)
                        nd += 1
    for q in range(nd):
        x = dirty[q]
        i, j, k = _cell_ijk(x, ny, nz)
        best = cap
        fast = _inside(i, j, k, reach, nx, ny, nz)
        for t in range(_first_at_least(offdist, 0, nq, field[x]), nq):
            y = x + deltas[t] if fast else _offset_cell(i, j, k, offsets, t, nx, ny, nz)
            if y >= 0 and blocked[y]:
                best = offdist[t]  # sorted: the first blocked cell is the nearest
                break
        field[x] = best
    n = nd
    for q in range(nflip):
        f = flips[q]
        if not blocked[f]:
            continue
        i, j, k = _cell_ijk(f, ny, nz)
        fast = _inside(i, j, k, reach, nx, ny, nz)
        lx, hx, ly, hy, lz, hz = _open_box(blocked, i, j, k, nx, ny, nz, reach)
        for u in range(lx, hx + 1):
            for v in range(ly, hy + 1):
                for t in range(*_row_span(rows, reach, u, v, lz, hz)):
                    x = f + mdeltas[t] if fast else _offset_cell(i, j, k, moffsets, t, nx, ny,
                                                                nz)
                    if x >= 0 and mdist[t] < field[x]:
                        field[x] = mdist[t]
                        n += 1
    return n, dirty


@helper
def _row_span(rows, reach, u, v, lz, hz):
    """The indices (start, stop) of the ball's row (dx, dy) = (u, v) with lz <= dz <= hz in
    the lexicographic offsets (an empty row gives an empty span)."""
    row = (u + reach) * (2 * reach + 1) + v + reach
    w = rows[row, 1]
    return rows[row, 0] + max(lz, -w) + w, rows[row, 0] + min(hz, w) + w + 1


@helper
def _open_box(blocked, i, j, k, nx, ny, nz, reach):
    """The offsets' box (dx, dy, dz bounds) a ball pass of cell (i, j, k) must visit: a
    blocked face neighbour on a side takes away that side (its cells are nearer to it)."""
    f = (i * ny + j) * nz + k
    lx = 0 if i > 0 and blocked[f - ny * nz] else -reach
    hx = 0 if i < nx - 1 and blocked[f + ny * nz] else reach
    ly = 0 if j > 0 and blocked[f - nz] else -reach
    hy = 0 if j < ny - 1 and blocked[f + nz] else reach
    lz = 0 if k > 0 and blocked[f - 1] else -reach
    hz = 0 if k < nz - 1 and blocked[f + 1] else reach
    return lx, hx, ly, hy, lz, hz


@helper
def _cell_ijk(f, ny, nz):
    return f // (ny * nz), (f // nz) % ny, f % nz


@helper
def _inside(i, j, k, reach, nx, ny, nz):
    return reach <= i < nx - reach and reach <= j < ny - reach and reach <= k < nz - reach


@helper
def _offset_cell(i, j, k, offsets, t, nx, ny, nz):
    """The flat index of cell (i, j, k) + offset ``t``, or -1 outside the grid."""
    a = i + offsets[t, 0]
    b = j + offsets[t, 1]
    c = k + offsets[t, 2]
    if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
        return -1
    return (a * ny + b) * nz + c


@nb.njit(cache=True, nogil=True)
def known_free_reach_nb(state, origin, res, pts, arc, s0, s1, radius,
                        offsets):  # pragma: no cover - compiled
    """How far along the polyline ``pts`` (cumulative length ``arc``) from arc length ``s0``
    towards ``s1`` a ball of ``radius`` can slide into cells observed FREE only: the largest
    ``s`` (``s0 <= s <= s1``) it reaches. A cell not observed free that the ball at ``s0``
    already touches does not stop it while the ball moves no nearer to that cell (the vehicle
    may always back away from what it has just seen beside it). Samples every quarter cell
    and widens the ball by half that step, so the continuous sweep between samples is
    covered; ``offsets`` reach ``radius`` plus two cells."""
    nx, ny, nz = state.shape
    step = 0.25 * res
    rr = radius + 0.5 * step
    n = pts.shape[0]
    seg = 0
    s = s0
    last_ok = s0
    qx, qy, qz = 0.0, 0.0, 0.0
    first = True
    while True:
        while seg < n - 2 and arc[seg + 1] < s:
            seg += 1
        ln = arc[seg + 1] - arc[seg]
        u = 0.0 if ln <= 0.0 else min(max((s - arc[seg]) / ln, 0.0), 1.0)
        px = pts[seg, 0] + u * (pts[seg + 1, 0] - pts[seg, 0])
        py = pts[seg, 1] + u * (pts[seg + 1, 1] - pts[seg, 1])
        pz = pts[seg, 2] + u * (pts[seg + 1, 2] - pts[seg, 2])
        if first:
            qx, qy, qz = px, py, pz
        i = int(math.floor((px - origin[0]) / res))
        j = int(math.floor((py - origin[1]) / res))
        k = int(math.floor((pz - origin[2]) / res))
        ox, oy, oz = origin[0], origin[1], origin[2]
        for t in range(offsets.shape[0]):
            a = i + offsets[t, 0]
            b = j + offsets[t, 1]
            c = k + offsets[t, 2]
            d = _cube_dist(px, py, pz, ox, oy, oz, res, a, b, c)
            if d >= rr:
                continue
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and state[a, b, c] == FREE:
                continue
            if not first:
                d0 = _cube_dist(qx, qy, qz, ox, oy, oz, res, a, b, c)
                if d0 < rr and d >= d0 - 1e-12:
                    continue  # touched at s0 already, and no nearer now
            if first:
                continue  # the ball at s0 is where the vehicle is: only moving on counts
            return last_ok
        first = False
        last_ok = s
        if s >= s1:
            return s1
        s = min(s + step, s1)


class LiveMap:
    """A vehicle's own map while it is built: :class:`MapBuilder`'s cells, the
    :class:`~octopilot.occupancy.OccupancyMap` planners read (unknown counted free: the
    optimistic map) and its clearance field, kept up to date frame by frame.

    The field is capped at ``field_cap`` metres: exact (as ``edt`` computes it) wherever the
    nearest occupied cell centre is closer, ``field_cap`` elsewhere, which is all a
    :class:`~octopilot.collision.CollisionChecker` of radius ``r`` needs while ``field_cap``
    exceeds ``r`` plus its margins (:meth:`cap_for`). Each :meth:`insert` updates only what
    the cells that changed can reach (:func:`_field_update_nb`), never the whole grid; a
    checker built on :attr:`map` sees every update (it reads the same arrays).

    Parameters
    ----------
    bounds, resolution, max_range, discretize, threads : as :class:`MapBuilder` (two
        traversals share a large scan by default here).
    field_cap : float, metres.
    """

    def __init__(self, bounds: object, resolution: float, *, field_cap: float,
                 max_range: float = -1.0, discretize: bool = True,
                 threads: int | None = None, plan_bounds: object = None) -> None:
        self.builder = MapBuilder(bounds, resolution, max_range=max_range,
                                  discretize=discretize, threads=threads)
        b = self.builder
        if not (field_cap > resolution and math.isfinite(field_cap)):
            raise InputError(f"field cap must exceed the resolution, got {field_cap!r}")
        self.field_cap = float(np.float32(field_cap))
        offsets, d = _offset_table(field_cap / b.resolution, strict=True)
        self._offsets = offsets
        self._offdist = (d * b.resolution).astype(np.float32)
        ny, nz = b.shape[1], b.shape[2]
        self._deltas = np.ascontiguousarray((offsets[:, 0] * ny + offsets[:, 1]) * nz
                                            + offsets[:, 2])
        # the passes that take a whole ball in any order take it in memory order: a
        # warehouse flight's field updates 6.9 -> 6.1 ms median a frame, the same fields
        # (measured; freed cells cost 81 us each against 11-13 for new ones, most of it
        # finding and rescanning the cells they were nearest to)
        # (lexicographic order, which is memory order on any grid wider than the ball); the
        # ball's rows (dx, dy): where each starts in that order and its half-length in dz
        order = np.lexsort((offsets[:, 2], offsets[:, 1], offsets[:, 0]))
        self._moffsets = np.ascontiguousarray(offsets[order])
        self._mdist = np.ascontiguousarray(self._offdist[order])
        self._mdeltas = np.ascontiguousarray(self._deltas[order])
        self._reach = reach = int(np.abs(offsets).max()) if len(offsets) else 0
        side = 2 * reach + 1
        self._rows = np.zeros((side * side, 2), np.int64)
        self._rows[:, 1] = -1  # an empty row
        mo = self._moffsets
        row = (mo[:, 0] + reach) * side + mo[:, 1] + reach
        first = np.r_[True, row[1:] != row[:-1]]
        self._rows[row[first], 0] = np.flatnonzero(first)
        self._rows[row[first], 1] = -mo[first, 2]
        n = b.state.size
        self._blocked = np.zeros(n, np.bool_)
        self._veto = np.zeros(n, np.uint8)
        self._vetoed = np.zeros(0, np.int64)  # the vetoed cells, sorted
        self._field = np.full(n, self.field_cap, np.float32)
        self._mark = np.zeros(n, np.uint32)
        self._epoch = 0
        self._dirty = np.empty(1 << 12, np.int64)
        pb = b.bounds if plan_bounds is None else as_bounds(plan_bounds, "plan bounds")
        self.map = OccupancyMap(b.state.reshape(b.shape), resolution=b.resolution,
                                origin_key=b.origin_key, bounds=pb, unknown="free")
        # the planners' views of the arrays this class updates (read-only to them)
        for name, arr in (("blocked", self._blocked), ("occupied", self._blocked),
                          ("clearance_field", self._field)):
            v = arr.reshape(b.shape).view()
            v.setflags(write=False)
            self.map.__dict__[name] = v
        self._reach_offsets = np.zeros((0, 3), np.int64)  # per radius: known_free_reach
        self._reach_radius = math.nan
        self.last_update = 0

    @staticmethod
    def cap_for(radius: float, resolution: float) -> float:
        """The smallest field cap a checker of ``radius`` on this grid is exact with: its
        radius and margin (a quarter cell), four margins of sphere-tracing step, and twice the
        bound's slack (a cell's half diagonal at each end)."""
        tol = 0.25 * resolution
        return float(radius + 5.0 * tol + 2.0 * math.sqrt(3.0) * resolution)

    @property
    def resolution(self) -> float:
        return self.builder.resolution

    def insert(self, origin: object, points: np.ndarray, *,
               misses: np.ndarray | None = None) -> int:
        """Integrate one scan (:meth:`MapBuilder.insert`) and update the field; returns the
        number of cells whose occupancy changed."""
        b = self.builder
        b.insert(origin, points, misses=misses)
        flips = b.flipped
        if len(self._vetoed):  # vetoes end where a frame has observed the cell
            seen = b.state[self._vetoed] != UNKNOWN
            if seen.any():
                lifted = self._vetoed[seen]
                self._veto[lifted] = 0
                self._vetoed = self._vetoed[~seen]
                flips = np.union1d(flips, lifted)
        self._update(flips)
        return len(flips)

    def _update(self, flips: np.ndarray) -> None:
        if len(flips):
            b = self.builder
            self._epoch += 1
            self.last_update, self._dirty = _field_update_nb(
                self._field, self._blocked, b.state, self._veto, np.array(b.shape, np.int64),
                flips, len(flips), self._offsets, self._offdist, self._deltas,
                self._moffsets, self._mdist, self._mdeltas, self._rows, self._reach,
                np.float32(self.field_cap),
                self._mark, np.uint32(self._epoch), self._dirty)

    def veto(self, cells: np.ndarray) -> int:
        """Block unknown cells (flat indices) for planning until a frame observes them: cells
        the sensor cannot observe from where the vehicle is (a plan through them would wait
        for ever). A vetoed cell a later frame observes, free or occupied, is the map's again
        (:meth:`insert`): it was observable after all. The built map is not changed. Returns
        how many were not blocked yet."""
        idx = np.unique(np.asarray(cells, dtype=np.int64).ravel())
        idx = idx[~self._blocked[idx] & (self.builder.state[idx] == UNKNOWN)]
        self._veto[idx] = 1
        self._vetoed = np.union1d(self._vetoed, idx)
        self._update(np.ascontiguousarray(idx))
        return len(idx)

    def is_vetoed(self, cells: np.ndarray) -> np.ndarray:
        """Whether each cell (flat indices) is vetoed now (:meth:`veto`)."""
        return self._veto[np.asarray(cells, dtype=np.int64)] != 0

    def mark_free(self, cells: np.ndarray) -> None:
        """:meth:`MapBuilder.mark_free` (unknown cells only: the field does not change)."""
        self.builder.mark_free(cells)

    def cells_near_segment(self, a: object, b: object, radius: float) -> np.ndarray:
        """Flat indices of the grid cells whose cube comes within ``radius`` of segment a-b."""
        pa, pb = as_point(a, "a"), as_point(b, "b")
        bl = self.builder
        res = bl.resolution
        org = (bl.origin_key - KEY_CENTER) * res
        lo = np.floor((np.minimum(pa, pb) - radius - org) / res).astype(int)
        hi = np.floor((np.maximum(pa, pb) + radius - org) / res).astype(int)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, np.array(bl.shape) - 1)
        if np.any(hi < lo):
            return np.zeros(0, np.int64)
        ax = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        ijk = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
        cmin = org + ijk * res
        # the segment sampled every tenth of a cell, the ball widened by half that: the
        # distance to a cube changes no faster than the point moves, so no cube is missed
        length = float(np.linalg.norm(pb - pa))
        n = max(2, int(math.ceil(length / (0.1 * res))) + 1)
        reach = radius + 0.5 * length / (n - 1)
        keep = np.zeros(len(ijk), bool)
        for t in np.linspace(0.0, 1.0, n):
            p = pa + t * (pb - pa)
            d = np.maximum(np.maximum(cmin - p, p - (cmin + res)), 0.0)
            keep |= (d * d).sum(axis=1) < reach * reach
        sel = ijk[keep]
        return (sel[:, 0] * bl.shape[1] + sel[:, 1]) * bl.shape[2] + sel[:, 2]

    def known_free_reach(self, path: np.ndarray, arc: np.ndarray, s0: float, s1: float,
                         radius: float) -> float:
        """:func:`known_free_reach_nb` on this map: how far along ``path`` from ``s0`` (up to
        ``s1``) a ball of ``radius`` stays in cells observed free."""
        if radius != self._reach_radius:
            self._reach_offsets = _offset_table(radius / self.resolution + 2.0, strict=True)[0]
            self._reach_radius = radius
        bl = self.builder
        org = (bl.origin_key - KEY_CENTER) * bl.resolution
        return float(known_free_reach_nb(
            bl.state.reshape(bl.shape), org.astype(np.float64), bl.resolution,
            np.ascontiguousarray(path, dtype=np.float64),
            np.ascontiguousarray(arc, dtype=np.float64), float(s0), float(s1), float(radius),
            self._reach_offsets))
