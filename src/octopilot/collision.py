"""Exact, conservative collision checking for a spherical vehicle of radius r.

A point is *free* when it lies inside the map's bounds and the ball of radius ``r`` around it
touches no blocked cell's cube: its exact distance to the union of blocked cubes is ``>= r``
(with the quarter-cell margin below). A segment is free when every point on it is.

How it stays exact and fast
---------------------------
The map's clearance field ``D`` (distance from a cell centre to the nearest blocked cell
centre, from ``edt``) bounds the true distance ``d(p)`` of a point ``p`` in cell ``c``
(``e = |p - c|``, ``h = res / 2``)::

    D - e - h*sqrt(3)  <=  d(p)  <=  D + e - h

Most queries are settled by these bounds. The rest (points within about a cell of distance
``r`` of an obstacle) get the exact point-to-cube distance from a table of neighbour offsets
sorted by centre distance, scanned from ``D`` outward and stopped as soon as no further cell can
be closer. Segments are checked by sphere tracing (Hart 1996, "Sphere tracing"): from a point
at distance ``d >= r + tol`` the next ``d - r`` metres are safe, so we step that far.

Margins (state them, the planners rely on them)
-----------------------------------------------
* ``point_free``: free exactly when the distance to every blocked cube is ``>= r + tol``,
  ``tol = res / 4`` (0.017 m at 0.068 m): at most a quarter cell over-cautious. The margin is
  what lets every free point start a segment: sphere tracing must step at least ``tol``.
* ``segment_free``: never calls free a segment any point of which is closer than ``r``; may call
  non-free a segment whose closest approach is in ``[r, r + tol)``: at most a quarter cell
  over-cautious. From a free point, ``segment_free(a, b)`` and ``segment_free(b, a)`` can only
  differ in that quarter-cell band.
* Cells outside the grid count as blocked only when the map's ``unknown`` policy is
  ``"occupied"``; points outside the map's bounds are never free.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._geom import (
    Geom,
    SparseGeom,
    blocked_at,
    blocked_step,
    cell_of,
    field_at,
    flat_index,
    grid_shape,
)
from ._jit import helper
from ._validate import as_point, as_points, as_radius
from .occupancy import BOUNDS_SLACK, OccupancyMap
from .sparse import SparseMap, cap_cells_for

__all__ = [
    "CollisionChecker",
    "point_free_nb",
    "segment_free_nb",
    "clearance_nb",
    "surely_blocked_nb",
    "clearance_naive",
    "segment_min_distance_naive",
]

SQRT3 = math.sqrt(3.0)
#: the clearance field is float32: bound its relative rounding error (a few ulp) from both sides
FIELD_LO = 1.0 - 1e-6
FIELD_HI = 1.0 + 1e-6
#: largest neighbour table, in cells of radius (1.1 M offsets, 44 MB at 64)
MAX_TABLE_CELLS = 64.0
#: segment over-caution as a fraction of the resolution (one place for the tolerance)
SEGMENT_TOL_CELLS = 0.25

# the kernels' view of a map and a radius: octopilot._geom.Geom (fields read by name)


@helper
def _cube_dist(px, py, pz, ox, oy, oz, res, i, j, k):
    """Exact distance from point p to the cube of cell (i, j, k)."""
    lo = ox + i * res
    dx = max(lo - px, 0.0, px - (lo + res))
    lo = oy + j * res
    dy = max(lo - py, 0.0, py - (lo + res))
    lo = oz + k * res
    dz = max(lo - pz, 0.0, pz - (lo + res))
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@helper
def _first_at_least(a, lo, hi, v):
    """The first index ``q`` in ``[lo, hi)`` of the sorted ``a`` with ``a[q] >= v``
    (``np.searchsorted``'s left side; ``hi`` when there is none). Written out: numba's generic
    ``searchsorted`` took 0.45 s of the first compile of every kernel that checks clearance
    (numba's compile, instrumented)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@nb.njit(cache=True, nogil=True)
def clearance_nb(geom, x, y, z, cap):
    """Exact distance from (x, y, z) to the nearest blocked cube if it is below ``cap``;
    otherwise some value ``>= min(cap, geom cap_max)`` (a valid lower bound). 0 outside the grid."""
    origin, res = geom.origin, geom.res
    outside_blocked, offsets = geom.outside_blocked, geom.offsets
    offdist, cap_max = geom.offdist, geom.cap_max
    if cap > cap_max:
        cap = cap_max
    nx, ny, nz = grid_shape(geom)
    fi = (x - origin[0]) / res
    fj = (y - origin[1]) / res
    fk = (z - origin[2]) / res
    i = int(math.floor(fi))
    j = int(math.floor(fj))
    k = int(math.floor(fk))
    # a point on the grid's top face (the bounds' top face, often) belongs to the last cell
    if i == nx and fi <= nx + 1e-9:
        i = nx - 1
    if j == ny and fj <= ny + 1e-9:
        j = ny - 1
    if k == nz and fk <= nz + 1e-9:
        k = nz - 1
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return 0.0
    dcen = float(field_at(geom, i, j, k)) * FIELD_LO
    if dcen == 0.0:
        return 0.0
    h = 0.5 * res
    cx = fi - i - 0.5
    cy = fj - j - 0.5
    cz = fk - k - 0.5
    e = math.sqrt(cx * cx + cy * cy + cz * cz) * res
    slack = e + h * SQRT3
    if dcen - slack >= cap:
        return dcen - slack
    # first offset whose centre distance can hold a blocked cell: centre distances < D are free
    lo_i = _first_at_least(offdist, 0, offdist.shape[0], dcen - 1e-9 * res)
    best = cap
    ox, oy, oz = origin[0], origin[1], origin[2]
    n = offdist.shape[0]
    reach = geom.reach
    if reach <= i < nx - reach and reach <= j < ny - reach and reach <= k < nz - reach:
        # the whole table lies inside the grid: flat indexing, no bounds checks
        base = flat_index(geom, i, j, k)
        for q in range(lo_i, n):
            if offdist[q] - slack >= best:
                return best
            if blocked_step(geom, base, q):
                d = _cube_dist(x, y, z, ox, oy, oz, res, i + offsets[q, 0], j + offsets[q, 1],
                               k + offsets[q, 2])
                if d < best:
                    best = d
        rest = offdist[n - 1] - slack
        return best if best < rest else rest
    for q in range(lo_i, n):
        if offdist[q] - slack >= best:
            return best
        a = i + offsets[q, 0]
        b = j + offsets[q, 1]
        c = k + offsets[q, 2]
        if a < 0 or b < 0 or c < 0 or a >= nx or b >= ny or c >= nz:
            if not outside_blocked:
                continue
        elif not blocked_at(geom, a, b, c):
            continue
        d = _cube_dist(x, y, z, ox, oy, oz, res, a, b, c)
        if d < best:
            best = d
    # table exhausted: every cell beyond it is at least this far
    rest = offdist[n - 1] - slack
    return best if best < rest else rest


@helper
def _in_bounds(geom, x, y, z):
    # a nanometre of slack: 0 + 3 * 0.1 is 0.30000000000000004, and a lattice node on the face
    # of bounds [0, 0.3] must not count as outside
    bmin, bmax = geom.bmin, geom.bmax
    t = BOUNDS_SLACK
    return ((bmin[0] - t <= x <= bmax[0] + t) and (bmin[1] - t <= y <= bmax[1] + t)
            and (bmin[2] - t <= z <= bmax[2] + t))


@helper
def _field_bounds(geom, x, y, z):
    """Lower and upper bounds on the distance from (x, y, z) to the nearest blocked cube, from
    the field at the point's cell (``-1, -1`` inside a blocked cell). The point must be inside
    the bounds; indices are clamped because the bounds' top faces may be the grid's end."""
    res = geom.res
    i, j, k, fi, fj, fk = cell_of(geom, x, y, z)
    dcen = float(field_at(geom, i, j, k))
    if dcen == 0.0:
        return -1.0, -1.0
    cx = fi - i - 0.5
    cy = fj - j - 0.5
    cz = fk - k - 0.5
    e = math.sqrt(cx * cx + cy * cy + cz * cz) * res
    return dcen * FIELD_LO - e - 0.5 * res * SQRT3, dcen * FIELD_HI + e - 0.5 * res


@helper
def surely_blocked_nb(geom, ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    """Whether some point of segment a-b is certainly in collision, by field look-ups alone.

    Points spaced at most half the radius apart are tested with the clearance field's upper
    bound ``D + e - h`` on the true distance (see :mod:`octopilot.collision`): below the radius
    the vehicle surely touches a blocked cube there. ``True`` is always right (then
    :func:`segment_free_nb` would say not free too); ``False`` decides nothing. Rejecting a
    segment through a wall this way takes a few look-ups, where sphere tracing slows to its
    minimum step as it nears the wall.
    """
    res, r = geom.res, geom.radius
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    pieces = int(length / max(0.5 * r, res)) + 1
    h = 0.5 * res
    for s in range(1, pieces):
        t = s / pieces
        i, j, k, fi, fj, fk = cell_of(geom, ax + dx * t, ay + dy * t, az + dz * t)
        dcen = field_at(geom, i, j, k)
        if dcen == 0.0:
            return True
        cx = fi - i - 0.5
        cy = fj - j - 0.5
        cz = fk - k - 0.5
        if dcen + math.sqrt(cx * cx + cy * cy + cz * cz) * res - h < r:
            return True
    return False


@nb.njit(cache=True, nogil=True)
def point_free_nb(geom, x, y, z):
    """Whether (x, y, z) is inside the bounds and at least ``r + tol`` from every blocked cube."""
    if not _in_bounds(geom, x, y, z):
        return False
    need = geom.radius + geom.tol  # r + tol: every free point can start a free segment
    lower, upper = _field_bounds(geom, x, y, z)
    if lower >= need:
        return True
    if upper < need:
        return False
    return clearance_nb(geom, x, y, z, need) >= need


@nb.njit(cache=True, nogil=True)
def segment_free_nb(geom, ax, ay, az, bx, by, bz):
    """Whether every point of segment a-b is free (at most ``tol`` over-cautious)."""
    if not (_in_bounds(geom, ax, ay, az) and _in_bounds(geom, bx, by, bz)):
        return False  # bounds are a box: both ends inside means the whole segment is
    r, tol = geom.radius, geom.tol
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    if length > 0.0:
        dx /= length
        dy /= length
        dz /= length
    need = r + tol
    t = 0.0
    while True:
        x = ax + t * dx
        y = ay + t * dy
        z = az + t * dz
        lower, upper = _field_bounds(geom, x, y, z)
        if lower >= need:
            step = lower - r
        else:
            if upper < r:
                return False
            # exact distance; a larger cap buys longer steps for a few more table entries
            d = clearance_nb(geom, x, y, z, need + 4.0 * tol)
            if d < need:
                return False
            step = d - r
        t += step
        if t >= length:
            return True


#: batches smaller than this run on one thread: waking the thread pool costs more than it saves
PARALLEL_MIN_BATCH = 4096


@nb.njit(cache=True, nogil=True)
def _points_free_serial(geom, pts):
    out = np.empty(pts.shape[0], dtype=np.bool_)
    for n in range(pts.shape[0]):
        out[n] = point_free_nb(geom, pts[n, 0], pts[n, 1], pts[n, 2])
    return out


@nb.njit(cache=True, nogil=True)
def _segments_free_serial(geom, a, b):
    out = np.empty(a.shape[0], dtype=np.bool_)
    for n in range(a.shape[0]):
        out[n] = segment_free_nb(geom, a[n, 0], a[n, 1], a[n, 2], b[n, 0], b[n, 1], b[n, 2])
    return out


def _kernel_input(arr: np.ndarray) -> np.ndarray:
    # numba compiles a second specialisation for read-only arrays (frozen results are):
    # hand it a writable copy instead of paying seconds of compilation
    return arr if arr.flags.writeable else arr.copy()


@nb.njit(cache=True, nogil=True, parallel=True)
def _points_free_batch(geom, pts):
    out = np.empty(pts.shape[0], dtype=np.bool_)
    for n in nb.prange(pts.shape[0]):
        out[n] = point_free_nb(geom, pts[n, 0], pts[n, 1], pts[n, 2])
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _segments_free_batch(geom, a, b):
    out = np.empty(a.shape[0], dtype=np.bool_)
    for n in nb.prange(a.shape[0]):
        out[n] = segment_free_nb(geom, a[n, 0], a[n, 1], a[n, 2], b[n, 0], b[n, 1], b[n, 2])
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _clearance_batch(geom, pts, cap):
    out = np.empty(pts.shape[0], dtype=np.float64)
    for n in nb.prange(pts.shape[0]):
        out[n] = clearance_nb(geom, pts[n, 0], pts[n, 1], pts[n, 2], cap)
    return out


@nb.njit(cache=True, nogil=True)
def connectable_nb(geom, a, b, need, mark, queue, limit):  # pragma: no cover - compiled
    """Whether cell ``b`` (3,) int64 is reached from cell ``a`` through 26-connected cells
    of the bounds' cells whose field is at least ``need``: a flood fill over a superset of
    the cells any free path crosses (see :meth:`CollisionChecker.connectable`). ``mark``
    (nx, ny, nz) uint8 zeros, ``queue`` flat int64 scratch of the grid's size (``limit``
    + 27 with a limit). Returns 1 reached, 0 cut off, -1 when ``limit`` cells (> 0) were
    marked first: undecided (a small pocket around ``a`` is found in a few milliseconds).
    ``b`` = (-1, -1, -1) sets no target: 0 when the flood closes, -1 at the limit."""
    origin, res = geom.origin, geom.res
    nx, ny, nz = grid_shape(geom)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    n = (nx, ny, nz)
    for d in range(3):
        # the cells whose closed cube holds a point of the bounds: a bound on a cell face
        # does not bring in the layer beyond it (that layer had let the flood over a wall's
        # unseen top just above an explorer's ceiling, where no plan may go)
        lo[d] = max(0, int(math.floor((geom.bmin[d] - origin[d]) / res)))
        hi[d] = min(n[d] - 1, int(math.ceil((geom.bmax[d] - origin[d]) / res)) - 1)
    aim = b[0] >= 0  # b (-1, -1, -1): no target, only whether the flood closes
    for d in range(3):
        if not (lo[d] <= a[d] <= hi[d] and (not aim or lo[d] <= b[d] <= hi[d])):
            return 0
    if field_at(geom, a[0], a[1], a[2]) < need or \
            (aim and field_at(geom, b[0], b[1], b[2]) < need):
        return 0
    head, tail = 0, 0
    mark[a[0], a[1], a[2]] = 1
    queue[tail] = (a[0] * ny + a[1]) * nz + a[2]
    tail += 1
    target = (b[0] * ny + b[1]) * nz + b[2] if aim else -1
    while head < tail:
        x = queue[head]
        head += 1
        if x == target:
            return 1
        if 0 < limit <= tail:
            return -1
        i, j, k = x // (ny * nz), (x // nz) % ny, x % nz
        for di in range(-1, 2):
            u = i + di
            if u < lo[0] or u > hi[0]:
                continue
            for dj in range(-1, 2):
                v = j + dj
                if v < lo[1] or v > hi[1]:
                    continue
                for dk in range(-1, 2):
                    w = k + dk
                    if w < lo[2] or w > hi[2] or mark[u, v, w] or \
                            field_at(geom, u, v, w) < need:
                        continue
                    mark[u, v, w] = 1
                    queue[tail] = (u * ny + v) * nz + w
                    tail += 1
    return 0


def _offset_table(radius_cells: float, *,
                  strict: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """All integer offsets within ``radius_cells`` (``strict``: strictly within) sorted by
    length, and their lengths (in cells)."""
    n = int(math.ceil(radius_cells))
    ax = np.arange(-n, n + 1)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    d = np.sqrt((g.astype(np.float64) ** 2).sum(axis=1))
    keep = d < radius_cells if strict else d <= radius_cells
    g, d = g[keep], d[keep]
    order = np.argsort(d, kind="stable")
    return np.ascontiguousarray(g[order], dtype=np.int64), np.ascontiguousarray(d[order])


class CollisionChecker:
    """Collision checks for a ball of ``radius`` metres on an :class:`OccupancyMap`.

    See the module docstring for the margins. Every query method counts what it answers
    (``point_queries``, ``segment_queries``; their sum is ``queries``, the study's
    "octomap checks"); pass ``count=False`` for checks that are not the caller's work.

    Parameters
    ----------
    occupancy : OccupancyMap
    radius : float, metres, > 0.
    clearance_range : float, metres; :meth:`clearance` is exact below this distance
        (default ``max(radius, 1.0)``) and reports a lower bound beyond it.

    Examples
    --------
    >>> m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
    ...                             bounds=[-2, 4, -2, 2, 0, 2])
    >>> chk = CollisionChecker(m, 0.4)
    >>> chk.point_free([0.57, 0, 1]), chk.point_free([0.59, 0, 1])  # margin tol = 0.025
    (True, False)
    >>> chk.segment_free([0, -1.5, 1], [3, -1.5, 1])
    True
    >>> chk.queries
    3
    """

    def __init__(self, occupancy: OccupancyMap, radius: float, *,
                 clearance_range: float | None = None) -> None:
        if not isinstance(occupancy, OccupancyMap | SparseMap):
            from .errors import InputError

            raise InputError(f"expected an OccupancyMap or a SparseMap, got "
                             f"{type(occupancy).__name__}")
        self.map = occupancy
        self.radius = as_radius(radius)
        res = occupancy.resolution
        self.tol = SEGMENT_TOL_CELLS * res
        rng = max(self.radius, 1.0) if clearance_range is None else as_radius(
            clearance_range, "clearance_range")
        # table reach: the largest cap plus the bound's slack (e + h*sqrt(3) <= res*sqrt(3))
        reach = max(rng, self.radius + 5.0 * self.tol) + SQRT3 * res
        if reach / res + 1.0 > MAX_TABLE_CELLS:
            from .errors import InputError

            most = (MAX_TABLE_CELLS - 1.0) * res - SQRT3 * res - 5.0 * self.tol
            raise InputError(
                f"radius {self.radius:g} m (clearance range {rng:g} m) is too large for a "
                f"{res:g} m map: at most {most:.2f} m (use a coarser map)")
        offsets, offdist_cells = _offset_table(reach / res + 1.0)
        offdist = offdist_cells * res
        cap_max = float(offdist[-1] - SQRT3 * res)
        self.clearance_range = cap_max
        origin = np.ascontiguousarray(occupancy.origin, dtype=np.float64)
        bmin = np.ascontiguousarray(occupancy.bounds[0], dtype=np.float64)
        bmax = np.ascontiguousarray(occupancy.bounds[1], dtype=np.float64)
        vehicle = (float(res), bmin, bmax, float(self.radius), float(self.tol),
                   bool(occupancy.outside_blocked), offsets, offdist, cap_max)
        reach_cells = int(np.abs(offsets).max())
        if isinstance(occupancy, SparseMap):
            self.geom = _sparse_geom(occupancy, origin, vehicle, reach_cells)
        else:
            self.geom = Geom(
                occupancy.clearance_field,
                occupancy.blocked,
                origin,
                *vehicle,
                (offsets[:, 0] * occupancy.shape[1] + offsets[:, 1]) * occupancy.shape[2]
                + offsets[:, 2],
                occupancy.blocked.reshape(-1),
                reach_cells,
            )
        self.point_queries = 0
        self.segment_queries = 0

    @property
    def queries(self) -> int:
        """Point plus segment queries answered so far."""
        return self.point_queries + self.segment_queries

    def reset_counts(self) -> None:
        self.point_queries = 0
        self.segment_queries = 0

    def point_free(self, point: object, *, count: bool = True) -> bool:
        """Whether the vehicle at ``point`` (3,) is collision-free (margin ``tol``, see module)."""
        p = as_point(point)
        if count:
            self.point_queries += 1
        return bool(point_free_nb(self.geom, p[0], p[1], p[2]))

    def points_free(self, points: object, *, count: bool = True) -> np.ndarray:
        """``(n,) bool`` for ``points`` ``(n, 3)``."""
        p = _kernel_input(as_points(points))
        if count:
            self.point_queries += len(p)
        if len(p) < PARALLEL_MIN_BATCH:
            return _points_free_serial(self.geom, p)
        return _points_free_batch(self.geom, p)

    def segment_free(self, a: object, b: object, *, count: bool = True) -> bool:
        """Whether the straight segment ``a``-``b`` is collision-free."""
        pa = as_point(a, "a")
        pb = as_point(b, "b")
        if count:
            self.segment_queries += 1
        return bool(segment_free_nb(self.geom, pa[0], pa[1], pa[2], pb[0], pb[1], pb[2]))

    def segments_free(self, a: object, b: object, *, count: bool = True) -> np.ndarray:
        """``(n,) bool`` for segments ``a[i]``-``b[i]``, ``a``, ``b`` ``(n, 3)``."""
        pa = _kernel_input(as_points(a, "a"))
        pb = _kernel_input(as_points(b, "b"))
        if pa.shape != pb.shape:
            from .errors import InputError

            raise InputError(f"a and b must have the same shape, got {pa.shape} and {pb.shape}")
        if count:
            self.segment_queries += len(pa)
        if len(pa) < PARALLEL_MIN_BATCH:
            return _segments_free_serial(self.geom, pa, pb)
        return _segments_free_batch(self.geom, pa, pb)

    def connectable(self, a: object, b: object) -> bool:
        """False when no collision-free path within the bounds can join ``a`` and ``b``: a
        proof that a planner may take long to reach by search (it must exhaust the free
        space). True: a path may exist.

        The proof: a point ``p`` of cell ``c`` is no farther from the cube of ``c``'s
        nearest blocked cell ``b`` than the two centres are apart (per axis, ``|p - b|``
        less the half cell is at most ``|c - b|``), so a point at least ``radius`` from
        every blocked cube lies only in cells whose field (centre to nearest blocked centre)
        is at least ``radius``; moving on, a path goes from a cell to one sharing a face,
        edge or corner with it. A flood fill over those cells (26 neighbours) that does not
        reach ``b``'s cell from ``a``'s leaves no free path. 25 ms on a 2.4 M-cell grid of
        which it floods most, where thetastar took 8 s to exhaust the same space (measured
        on an explore map of the test zone)."""
        pa, pb = as_point(a, "a"), as_point(b, "b")
        m = self.map
        # a point on the bounds' top face lies in the closed cube of the cell below it (the
        # flood's last layer; see connectable_nb)
        top = np.ceil((m.bounds[1] - m.origin) / m.resolution).astype(np.int64) - 1

        def cell(p: np.ndarray) -> np.ndarray:
            c = np.floor((p - m.origin) / m.resolution).astype(np.int64)
            return np.where(p <= m.bounds[1], np.minimum(c, top), c)

        ia, ib = cell(pa), cell(pb)
        need = self.radius - 1e-6  # the field is float32: a hair less
        mark = np.zeros(m.shape, np.uint8)
        queue = np.empty(int(np.prod(m.shape)), np.int64)
        return bool(connectable_nb(self.geom, ia, ib, need, mark, queue, 0) == 1)

    def clearance(self, points: object) -> np.ndarray:
        """``(n,)`` exact distance in metres from each point to the nearest blocked cube.

        Exact below :attr:`clearance_range`; beyond it a lower bound of at least that range.
        0 for points outside the grid or inside a blocked cell. Not counted as queries.
        """
        p = _kernel_input(as_points(points))
        return _clearance_batch(self.geom, p, np.inf)

    def __repr__(self) -> str:
        return f"CollisionChecker(radius={self.radius:g}, {self.map!r})"


def _sparse_geom(m: SparseMap, origin: np.ndarray, vehicle: tuple, reach: int) -> SparseGeom:
    """A :class:`SparseGeom` of sparse map ``m``; refuses a radius its page cap cannot serve
    (the field's cap, less the half cell of the bounds, must reach ``r + tol``)."""
    res, radius, tol = vehicle[0], vehicle[3], vehicle[4]
    cap2 = m.cap * m.cap
    lut = (np.sqrt(np.arange(256, dtype=np.float64)) * res).astype(np.float32)
    if float(lut[cap2 + 1]) * FIELD_LO - 0.5 * res < radius + tol:
        from .errors import InputError

        raise InputError(
            f"radius {radius:g} m is too large for this sparse map's page cap of {m.cap} "
            f"cells: build it with cap={cap_cells_for(radius, res)} (or radius={radius:g})")
    return SparseGeom(m.table, m.pages, lut, cap2, *m.shape, m.nblk[1], m.nblk[2], origin,
                      *vehicle, reach)


# -- slow twins (brute force over every blocked cube; for tests and references) ---------------

def _blocked_cubes(occupancy: OccupancyMap) -> np.ndarray:
    idx = np.argwhere(occupancy.blocked)
    return occupancy.origin + idx * occupancy.resolution  # lower corners (m, 3)


def clearance_naive(occupancy: OccupancyMap, points: object) -> np.ndarray:
    """Brute-force twin of :meth:`CollisionChecker.clearance` (no range cap, no outside cells)."""
    p = as_points(points)
    lo = _blocked_cubes(occupancy)
    if len(lo) == 0:
        return np.full(len(p), np.inf)
    hi = lo + occupancy.resolution
    out = np.empty(len(p))
    for n, q in enumerate(p):
        d = np.maximum(np.maximum(lo - q, 0.0), q - hi)
        out[n] = np.sqrt((d * d).sum(axis=1)).min()
    return out


def segment_min_distance_naive(occupancy: OccupancyMap, a: object, b: object,
                               spacing: float | None = None) -> tuple[float, float]:
    """Brute-force bounds ``(lower, upper)`` on the distance from segment a-b to blocked cubes.

    Samples the segment every ``spacing`` (default res / 20): the true minimum lies within
    ``spacing / 2`` below the sampled minimum.
    """
    pa, pb = as_point(a, "a"), as_point(b, "b")
    s = occupancy.resolution / 20 if spacing is None else float(spacing)
    n = max(2, int(math.ceil(np.linalg.norm(pb - pa) / s)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    d = clearance_naive(occupancy, pa + t * (pb - pa))
    step = np.linalg.norm(pb - pa) / (n - 1)
    return float(d.min() - step / 2), float(d.min())
