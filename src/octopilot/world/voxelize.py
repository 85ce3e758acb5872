"""Voxelising collision shapes onto the OctoMap key grid: solids filled, cells conservative.

A cell is occupied when the solid overlaps it by more than :data:`TOL` (so a box whose face
lies exactly on a cell face does not spill into the next cell, while any real overlap counts,
and a wall never has gaps). Cell ``i`` of a grid with first key ``okey`` covers
``[(okey + i - 32768) res, (okey + i - 32767) res)``.

- Boxes: separating-axis test of the oriented box against each cell (Ericson, *Real-Time
  Collision Detection*, 2005, sec. 4.4.1).
- Spheres: closest point of the cell to the centre.
- Cylinders, capsules, ellipsoids: GJK intersection test on support functions (Gilbert,
  Johnson & Keerthi, IEEE J. Robotics & Automation 4(2), 1988), after cheap inside/outside tests.
- Meshes: triangle-box overlap for the surface (Akenine-Moeller, *Fast 3D triangle-box overlap
  testing*, JGT 2001); the inside of each closed part is filled by labelling the face-connected
  regions the surface leaves and classifying each with the generalised winding number (Jacobson
  et al., SIGGRAPH 2013), so no ray parity or flood from a border is needed. Extruded polylines
  arrive here as closed meshes.
- Heightmaps: one column at a time, the highest point of the piecewise-linear surface over the
  cell's footprint, found exactly among the footprint's corners, the grid vertices inside it and
  the points where its sides cross the grid's lines and diagonals (a linear function on a
  convex polygon peaks at a vertex). The twin clips every triangle to the footprint instead.

Each numba kernel has a plain numpy twin (``*_py``) that tests check it against.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .geometry import Box, Capsule, Cylinder, Ellipsoid, Heightmap, Mesh, Shape, Sphere

__all__ = ["TOL", "voxelize_shape", "cell_range"]

TOL = 1e-6
"""Metres a solid must overlap a cell by before the cell counts as occupied."""

_KEY = 32768
_CYL, _CAP, _ELL = 0, 1, 2


def cell_range(lo: np.ndarray, hi: np.ndarray, okey: np.ndarray, res: float,
               shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Index range ``[i0, i1)`` of the cells a world AABB may touch, clipped to the grid."""
    # clip in floating point first: a huge solid (1e19 m) would overflow the int64 cast
    base = (okey - _KEY).astype(np.float64)
    n = np.asarray(shape, dtype=np.float64)
    i0 = np.clip(np.floor(np.asarray(lo, dtype=np.float64) / res) - base - 1, 0, n)
    i1 = np.clip(np.floor(np.asarray(hi, dtype=np.float64) / res) - base + 2, 0, n)
    return i0.astype(np.int64), i1.astype(np.int64)


# -- boxes -----------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _box_cell_nb(tx, ty, tz, rot, absr, h, e):
    """Whether a cell of half size ``e`` centred ``-t`` from the box overlaps it (SAT)."""
    t = (tx, ty, tz)
    for i in range(3):
        if abs(t[i]) > e + h[0] * absr[i, 0] + h[1] * absr[i, 1] + h[2] * absr[i, 2]:
            return False
    for j in range(3):
        if abs(tx * rot[0, j] + ty * rot[1, j] + tz * rot[2, j]) > \
                e * (absr[0, j] + absr[1, j] + absr[2, j]) + h[j]:
            return False
    for i in range(3):
        i1 = (i + 1) % 3
        i2 = (i + 2) % 3
        for j in range(3):
            j1 = (j + 1) % 3
            j2 = (j + 2) % 3
            ra = e * (absr[i1, j] + absr[i2, j])
            rb = h[j1] * absr[i, j2] + h[j2] * absr[i, j1]
            if abs(t[i2] * rot[i1, j] - t[i1] * rot[i2, j]) > ra + rb:
                return False
    return True


@nb.njit(cache=True)
def _box_nb(occ, okey, res, i0, i1, c, rot, h, shrink, surface_only):
    absr = np.abs(rot) + 1e-12  # guards the cross axes of near-parallel edges (Ericson)
    e = res / 2.0 - shrink
    hin = h - TOL
    count = 0
    for i in range(i0[0], i1[0]):
        qx = (okey[0] + i - _KEY + 0.5) * res
        for j in range(i0[1], i1[1]):
            qy = (okey[1] + j - _KEY + 0.5) * res
            for k in range(i0[2], i1[2]):
                if occ[i, j, k]:
                    continue
                qz = (okey[2] + k - _KEY + 0.5) * res
                tx, ty, tz = c[0] - qx, c[1] - qy, c[2] - qz
                if not _box_cell_nb(tx, ty, tz, rot, absr, h, e):
                    continue
                if surface_only:
                    inside = True
                    for cx in (-1.0, 1.0):
                        for cy in (-1.0, 1.0):
                            for cz in (-1.0, 1.0):
                                dx = qx + cx * res / 2 - c[0]
                                dy = qy + cy * res / 2 - c[1]
                                dz = qz + cz * res / 2 - c[2]
                                for a in range(3):
                                    u = dx * rot[0, a] + dy * rot[1, a] + dz * rot[2, a]
                                    if abs(u) > hin[a]:
                                        inside = False
                    if inside:
                        continue
                occ[i, j, k] = 1
                count += 1
    return count


def _box_py(occ, okey, res, i0, i1, c, rot, h, shrink, surface_only):
    """numpy twin of :func:`_box_nb`: the same separating axes, on all cells at once."""
    idx = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(i0, i1, strict=True)],
                               indexing="ij"), axis=-1).reshape(-1, 3)
    if len(idx) == 0:
        return 0
    q = (okey + idx - _KEY + 0.5) * res
    t = c[None, :] - q
    absr = np.abs(rot) + 1e-12
    e = res / 2.0 - shrink
    sep = np.zeros(len(idx), bool)
    sep |= np.any(np.abs(t) > e + absr @ h, axis=1)
    sep |= np.any(np.abs(t @ rot) > e * absr.sum(axis=0) + h, axis=1)
    for i in range(3):
        for j in range(3):
            axis = np.cross(np.eye(3)[i], rot[:, j])
            ra = e * np.abs(axis).sum()
            rb = np.abs(axis @ rot) @ h
            sep |= np.abs(t @ axis) > ra + rb + 1e-12 * (h.sum() + e)
    hit = ~sep
    if surface_only:
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        inside = np.ones(len(idx), bool)
        for cc in corners:
            u = (q + cc * res / 2 - c) @ rot
            inside &= np.all(np.abs(u) <= h - TOL, axis=1)
        hit &= ~inside
    new = hit & (occ[idx[:, 0], idx[:, 1], idx[:, 2]] == 0)
    occ[idx[new, 0], idx[new, 1], idx[new, 2]] = 1
    return int(new.sum())


# -- spheres ---------------------------------------------------------------------------------

@nb.njit(cache=True)
def _sphere_nb(occ, okey, res, i0, i1, c, r, shrink, surface_only):
    e = res / 2.0 - shrink
    rin2 = (r - TOL) ** 2
    count = 0
    for i in range(i0[0], i1[0]):
        qx = (okey[0] + i - _KEY + 0.5) * res
        dx = max(abs(qx - c[0]) - e, 0.0)
        fx = abs(qx - c[0]) + res / 2
        for j in range(i0[1], i1[1]):
            qy = (okey[1] + j - _KEY + 0.5) * res
            dy = max(abs(qy - c[1]) - e, 0.0)
            fy = abs(qy - c[1]) + res / 2
            for k in range(i0[2], i1[2]):
                if occ[i, j, k]:
                    continue
                qz = (okey[2] + k - _KEY + 0.5) * res
                dz = max(abs(qz - c[2]) - e, 0.0)
                if dx * dx + dy * dy + dz * dz > r * r:
                    continue
                if surface_only:
                    fz = abs(qz - c[2]) + res / 2
                    if fx * fx + fy * fy + fz * fz <= rin2:
                        continue
                occ[i, j, k] = 1
                count += 1
    return count


def _sphere_py(occ, okey, res, i0, i1, c, r, shrink, surface_only):
    """numpy twin of :func:`_sphere_nb`."""
    idx = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(i0, i1, strict=True)],
                               indexing="ij"), axis=-1).reshape(-1, 3)
    q = (okey + idx - _KEY + 0.5) * res
    d = np.maximum(np.abs(q - c) - (res / 2 - shrink), 0.0)
    hit = (d ** 2).sum(axis=1) <= r * r
    if surface_only:
        far = ((np.abs(q - c) + res / 2) ** 2).sum(axis=1)
        hit &= ~(far <= (r - TOL) ** 2)
    new = hit & (occ[idx[:, 0], idx[:, 1], idx[:, 2]] == 0)
    occ[idx[new, 0], idx[new, 1], idx[new, 2]] = 1
    return int(new.sum())


# -- cylinders, capsules, ellipsoids (GJK) ----------------------------------------------------

@nb.njit(cache=True, inline="always")
def _support_local(kind, p, dx, dy, dz):
    """Support point of a shape centred at its origin along local direction ``d``."""
    if kind == _CYL:
        n = math.sqrt(dx * dx + dy * dy)
        sx = p[0] * dx / n if n > 0 else 0.0
        sy = p[0] * dy / n if n > 0 else 0.0
        sz = p[1] if dz > 0 else -p[1]
        return sx, sy, sz
    if kind == _CAP:
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        sz = p[1] if dz > 0 else -p[1]
        if n == 0:
            return 0.0, 0.0, sz
        return p[0] * dx / n, p[0] * dy / n, sz + p[0] * dz / n
    # ellipsoid: A^2 d / |A d|
    ax, ay, az = p[0] * dx, p[1] * dy, p[2] * dz
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n == 0:
        return 0.0, 0.0, 0.0
    return p[0] * ax / n, p[1] * ay / n, p[2] * az / n


@nb.njit(cache=True, inline="always")
def _support_md(kind, p, c, rot, q, e, d):
    """Support of (shape - cell) along world direction ``d``."""
    lx = rot[0, 0] * d[0] + rot[1, 0] * d[1] + rot[2, 0] * d[2]
    ly = rot[0, 1] * d[0] + rot[1, 1] * d[1] + rot[2, 1] * d[2]
    lz = rot[0, 2] * d[0] + rot[1, 2] * d[1] + rot[2, 2] * d[2]
    sx, sy, sz = _support_local(kind, p, lx, ly, lz)
    out = np.empty(3)
    for a in range(3):
        w = c[a] + rot[a, 0] * sx + rot[a, 1] * sy + rot[a, 2] * sz
        cell = q[a] - e if d[a] > 0 else q[a] + e  # the cell's support along -d
        out[a] = w - cell
    return out


@nb.njit(cache=True, inline="always")
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@nb.njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@nb.njit(cache=True)
def _line_case(a, b):
    """Simplex {b, a} (a newest): new simplex size and direction towards the origin."""
    ab = b - a
    ao = -a
    if _dot(ab, ao) > 0:
        return 2, _cross(_cross(ab, ao), ab)
    return 1, ao


@nb.njit(cache=True)
def _triangle_case(simplex):
    """Simplex {C, B, A} = rows 0, 1, 2 (A newest): reduce it, return (size, direction, hit)."""
    A, B, C = simplex[2].copy(), simplex[1].copy(), simplex[0].copy()
    ab, ac, ao = B - A, C - A, -A
    abc = _cross(ab, ac)
    if _dot(abc, abc) < 1e-30:  # degenerate: keep the newest edge
        m, d = _line_case(A, B)
        simplex[0] = B if m == 2 else A
        simplex[1] = A
        return m, d, False
    if _dot(_cross(abc, ac), ao) > 0:
        if _dot(ac, ao) > 0:
            simplex[0] = C
            simplex[1] = A
            return 2, _cross(_cross(ac, ao), ac), False
        m, d = _line_case(A, B)
        simplex[0] = B if m == 2 else A
        simplex[1] = A
        return m, d, False
    if _dot(_cross(ab, abc), ao) > 0:
        m, d = _line_case(A, B)
        simplex[0] = B if m == 2 else A
        simplex[1] = A
        return m, d, False
    s = _dot(abc, ao)
    if s == 0:
        return 3, abc, True  # the origin lies in the triangle
    simplex[0] = C
    simplex[1] = B
    simplex[2] = A
    return 3, (abc if s > 0 else -abc), False


@nb.njit(cache=True)
def _gjk_nb(kind, p, c, rot, q, e):
    """Whether the convex shape and the cell (centre ``q``, half size ``e``) intersect."""
    simplex = np.zeros((4, 3))
    d = c - q
    if _dot(d, d) < 1e-24:
        return True
    simplex[0] = _support_md(kind, p, c, rot, q, e, d)
    n = 1
    d = -simplex[0]
    for _ in range(96):
        dd = _dot(d, d)
        if dd < 1e-24:
            return True  # the origin lies on the simplex
        a = _support_md(kind, p, c, rot, q, e, d)
        if _dot(a, d) <= 1e-10 * math.sqrt(dd):
            return False  # a separating plane: no support point passes the origin
        simplex[n] = a
        n += 1
        if n == 2:
            m, d = _line_case(simplex[1], simplex[0])
            if m == 1:
                simplex[0] = simplex[1]
            n = m
        elif n == 3:
            n, d, hit = _triangle_case(simplex)
            if hit:
                return True
        else:  # tetrahedron: the origin is inside, or beyond one of the faces through A
            A = simplex[3].copy()
            ao = -A
            beyond = -1
            for f in range(3):
                B = simplex[f]
                C = simplex[(f + 1) % 3]
                D = simplex[(f + 2) % 3]
                nrm = _cross(B - A, C - A)
                if _dot(nrm, D - A) > 0:
                    nrm = -nrm
                if _dot(nrm, ao) > 0:
                    beyond = f
                    break
            if beyond < 0:
                return True
            B = simplex[beyond].copy()
            C = simplex[(beyond + 1) % 3].copy()
            simplex[0] = C
            simplex[1] = B
            simplex[2] = A
            n, d, hit = _triangle_case(simplex)
            if hit:
                return True
    return True  # no decision after many steps: the cell is within rounding of the shape


@nb.njit(cache=True, inline="always")
def _inside_local(kind, p, x, y, z, tol):
    """Whether a local point is inside the shape shrunk by ``tol``."""
    if kind == _CYL:
        return x * x + y * y <= (p[0] - tol) ** 2 and abs(z) <= p[1] - tol
    if kind == _CAP:
        zz = min(max(z, -p[1]), p[1])
        return x * x + y * y + (z - zz) ** 2 <= (p[0] - tol) ** 2
    return (x / (p[0] - tol)) ** 2 + (y / (p[1] - tol)) ** 2 + (z / (p[2] - tol)) ** 2 <= 1.0


@nb.njit(cache=True, inline="always")
def _far_local(kind, p, x, y, z, rho):
    """Whether every point within ``rho`` of the local point is outside the shape."""
    if kind == _CYL:
        radial = math.sqrt(x * x + y * y) - p[0]
        return radial > rho or abs(z) - p[1] > rho
    if kind == _CAP:
        zz = min(max(z, -p[1]), p[1])
        return math.sqrt(x * x + y * y + (z - zz) ** 2) - p[0] > rho
    amin = min(p[0], min(p[1], p[2]))
    g = (x / p[0]) ** 2 + (y / p[1]) ** 2 + (z / p[2]) ** 2
    return g > (1.0 + rho / amin) ** 2  # E + ball(rho) lies inside E scaled by 1 + rho/amin


@nb.njit(cache=True)
def _convex_nb(occ, okey, res, i0, i1, kind, p, c, rot, shrink, surface_only):
    e = res / 2.0 - shrink
    rho = e * math.sqrt(3.0)
    q = np.empty(3)
    count = 0
    for i in range(i0[0], i1[0]):
        q[0] = (okey[0] + i - _KEY + 0.5) * res
        for j in range(i0[1], i1[1]):
            q[1] = (okey[1] + j - _KEY + 0.5) * res
            for k in range(i0[2], i1[2]):
                if occ[i, j, k]:
                    continue
                q[2] = (okey[2] + k - _KEY + 0.5) * res
                dx, dy, dz = q[0] - c[0], q[1] - c[1], q[2] - c[2]
                lx = rot[0, 0] * dx + rot[1, 0] * dy + rot[2, 0] * dz
                ly = rot[0, 1] * dx + rot[1, 1] * dy + rot[2, 1] * dz
                lz = rot[0, 2] * dx + rot[1, 2] * dy + rot[2, 2] * dz
                if _far_local(kind, p, lx, ly, lz, rho):
                    continue
                # all eight corners inside a convex solid: the cell is inside
                allin = True
                for cx in (-1.0, 1.0):
                    for cy in (-1.0, 1.0):
                        for cz in (-1.0, 1.0):
                            ox, oy, oz = cx * res / 2, cy * res / 2, cz * res / 2
                            ux = lx + rot[0, 0] * ox + rot[1, 0] * oy + rot[2, 0] * oz
                            uy = ly + rot[0, 1] * ox + rot[1, 1] * oy + rot[2, 1] * oz
                            uz = lz + rot[0, 2] * ox + rot[1, 2] * oy + rot[2, 2] * oz
                            if not _inside_local(kind, p, ux, uy, uz, TOL):
                                allin = False
                if allin:
                    if surface_only:
                        continue
                elif not _gjk_nb(kind, p, c, rot, q, e):
                    continue
                occ[i, j, k] = 1
                count += 1
    return count


def _convex_py(occ, okey, res, i0, i1, kind, p, c, rot, shrink, surface_only, *,
               margin=None):
    """Plain twin of :func:`_convex_nb` by another route: convex minimisation, not GJK.

    A cell overlaps the solid when the least value over the (shrunk) cell of a convex
    function of the solid reaches its threshold: the exact Euclidean distance (0) for
    cylinders and capsules, the ellipsoid's quadratic gauge (1) for ellipsoids; L-BFGS-B finds
    it. Returns the cells' decisions and, per cell, how far the minimum is from the threshold
    (``margin``, so a test can skip cells the optimiser cannot decide).
    """
    from scipy.optimize import minimize

    def local(x):
        return (np.asarray(x) - c) @ rot

    def value(x):
        u = local(x)
        if kind == _CYL:
            a = max(math.hypot(u[0], u[1]) - p[0], 0.0)
            b = max(abs(u[2]) - p[1], 0.0)
            return math.hypot(a, b)
        if kind == _CAP:
            zz = min(max(u[2], -p[1]), p[1])
            return max(math.sqrt(u[0] ** 2 + u[1] ** 2 + (u[2] - zz) ** 2) - p[0], 0.0)
        return float(((u / p[:3]) ** 2).sum())

    threshold = 1.0 if kind == _ELL else 0.0
    e = res / 2.0 - shrink
    gaps = {}
    for i in range(i0[0], i1[0]):
        for j in range(i0[1], i1[1]):
            for k in range(i0[2], i1[2]):
                q = (okey + np.array([i, j, k]) - _KEY + 0.5) * res
                rho = e * math.sqrt(3.0) + 1e-9  # cells farther than this are clear
                if kind == _ELL:
                    if value(q) > (1.0 + rho / float(np.min(p))) ** 2:
                        continue
                elif value(q) > rho:
                    continue
                best = minimize(value, q, method="L-BFGS-B",
                                bounds=list(zip(q - e, q + e, strict=True)),
                                options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 500})
                v = min(float(best.fun), value(q))
                hit = v <= threshold + 1e-12
                gaps[(i, j, k)] = v - threshold
                if hit and surface_only:
                    corners = [q + np.array([a, b, cc]) * res / 2
                               for a in (-1, 1) for b in (-1, 1) for cc in (-1, 1)]
                    u = [local(x) for x in corners]
                    if all(_inside_local(kind, p, *uu, TOL) for uu in u):
                        hit = False
                if hit:
                    occ[i, j, k] = 1
    if margin is not None:
        margin.update(gaps)


# -- meshes ----------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _tri_box_nb(v0, v1, v2, e):
    """Akenine-Moeller triangle / box (centred at the origin, half size ``e``) overlap."""
    for a in range(3):
        lo = min(v0[a], min(v1[a], v2[a]))
        hi = max(v0[a], max(v1[a], v2[a]))
        if lo > e or hi < -e:
            return False
    f = np.empty((3, 3))
    for a in range(3):
        f[0, a] = v1[a] - v0[a]
        f[1, a] = v2[a] - v1[a]
        f[2, a] = v0[a] - v2[a]
    for i in range(3):
        i1 = (i + 1) % 3
        i2 = (i + 2) % 3
        for j in range(3):
            # axis = e_i x f_j
            ax = np.zeros(3)
            ax[i1] = -f[j, i2]
            ax[i2] = f[j, i1]
            p0 = ax[0] * v0[0] + ax[1] * v0[1] + ax[2] * v0[2]
            p1 = ax[0] * v1[0] + ax[1] * v1[1] + ax[2] * v1[2]
            p2 = ax[0] * v2[0] + ax[1] * v2[1] + ax[2] * v2[2]
            r = e * (abs(ax[0]) + abs(ax[1]) + abs(ax[2]))
            if min(p0, min(p1, p2)) > r or max(p0, max(p1, p2)) < -r:
                return False
    nx = f[0, 1] * f[1, 2] - f[0, 2] * f[1, 1]
    ny = f[0, 2] * f[1, 0] - f[0, 0] * f[1, 2]
    nz = f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]
    dist = nx * v0[0] + ny * v0[1] + nz * v0[2]
    return abs(dist) <= e * (abs(nx) + abs(ny) + abs(nz))


@nb.njit(cache=True)
def _triangles_nb(occ, okey, res, lo_idx, vertices, faces, shrink):
    """Mark the cells of the sub-grid ``occ`` (first cell ``lo_idx``) each triangle overlaps."""
    e = res / 2.0 - shrink
    v0 = np.empty(3)
    v1 = np.empty(3)
    v2 = np.empty(3)
    for t in range(faces.shape[0]):
        a = vertices[faces[t, 0]]
        b = vertices[faces[t, 1]]
        c = vertices[faces[t, 2]]
        r0 = np.empty(3, np.int64)
        r1 = np.empty(3, np.int64)
        for ax in range(3):
            lo = min(a[ax], min(b[ax], c[ax]))
            hi = max(a[ax], max(b[ax], c[ax]))
            r0[ax] = max(int(math.floor(lo / res)) - (okey[ax] - _KEY) - lo_idx[ax] - 1, 0)
            r1[ax] = min(int(math.floor(hi / res)) - (okey[ax] - _KEY) - lo_idx[ax] + 2,
                         occ.shape[ax])
        for i in range(r0[0], r1[0]):
            qx = (okey[0] + lo_idx[0] + i - _KEY + 0.5) * res
            for j in range(r0[1], r1[1]):
                qy = (okey[1] + lo_idx[1] + j - _KEY + 0.5) * res
                for k in range(r0[2], r1[2]):
                    if occ[i, j, k]:
                        continue
                    qz = (okey[2] + lo_idx[2] + k - _KEY + 0.5) * res
                    v0[0], v0[1], v0[2] = a[0] - qx, a[1] - qy, a[2] - qz
                    v1[0], v1[1], v1[2] = b[0] - qx, b[1] - qy, b[2] - qz
                    v2[0], v2[1], v2[2] = c[0] - qx, c[1] - qy, c[2] - qz
                    if _tri_box_nb(v0, v1, v2, e):
                        occ[i, j, k] = 1


def _triangles_py(occ, okey, res, lo_idx, vertices, faces, shrink):
    """numpy twin of :func:`_triangles_nb`: every triangle against every sub-grid cell."""
    e = res / 2.0 - shrink
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in occ.shape], indexing="ij"),
                   axis=-1).reshape(-1, 3)
    q = (okey + lo_idx + idx - _KEY + 0.5) * res
    hit = np.zeros(len(idx), bool)
    for f in faces:
        v = vertices[f][None, :, :] - q[:, None, :]  # (cells, 3 vertices, 3)
        ok = np.all((v.min(axis=1) <= e) & (v.max(axis=1) >= -e), axis=1)
        edges = np.roll(v, -1, axis=1) - v
        for i in range(3):
            for j in range(3):
                axis = np.cross(np.eye(3)[i], edges[:, j, :])
                p = np.einsum("ck,cvk->cv", axis, v)
                r = e * np.abs(axis).sum(axis=1)
                ok &= ~((p.min(axis=1) > r) | (p.max(axis=1) < -r))
        nrm = np.cross(edges[:, 0, :], edges[:, 1, :])
        ok &= np.abs(np.einsum("ck,ck->c", nrm, v[:, 0, :])) <= e * np.abs(nrm).sum(axis=1)
        hit |= ok
    occ[idx[hit, 0], idx[hit, 1], idx[hit, 2]] = 1


@nb.njit(cache=True)
def _winding_nb(points, vertices, faces, part, n_parts):
    """Generalised winding number of each point with respect to each part: (n, parts)."""
    out = np.zeros((points.shape[0], n_parts))
    for n in range(points.shape[0]):
        for t in range(faces.shape[0]):
            a = vertices[faces[t, 0]] - points[n]
            b = vertices[faces[t, 1]] - points[n]
            c = vertices[faces[t, 2]] - points[n]
            la = math.sqrt(_dot(a, a))
            lb = math.sqrt(_dot(b, b))
            lc = math.sqrt(_dot(c, c))
            num = _dot(a, _cross(b, c))
            den = la * lb * lc + _dot(a, b) * lc + _dot(a, c) * lb + _dot(b, c) * la
            out[n, part[t]] += 2.0 * math.atan2(num, den)
    return out / (4.0 * math.pi)


def _winding_py(points, vertices, faces, part, n_parts):
    """numpy twin of :func:`_winding_nb` (Van Oosterom & Strackee solid angles)."""
    out = np.zeros((len(points), n_parts))
    tri = vertices[faces]
    for n, pt in enumerate(points):
        a, b, c = (tri[:, i, :] - pt for i in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc
               + np.einsum("ij,ij->i", a, c) * lb + np.einsum("ij,ij->i", b, c) * la)
        np.add.at(out[n], part, 2.0 * np.arctan2(num, den))
    return out / (4.0 * np.pi)


def _mesh(occ, okey, res, mesh: Mesh, surface_only: bool) -> tuple[int, bool]:
    """Voxelise a mesh into ``occ``; returns (cells added, whether some part was open)."""
    lo_w, hi_w = mesh.aabb()
    i0, i1 = cell_range(lo_w, hi_w, okey, res, occ.shape)
    if np.any(i1 <= i0):
        return 0, False
    sub = np.zeros(tuple(int(x) for x in i1 - i0), np.uint8)
    closed_face = mesh.watertight[mesh.part]
    open_faces = mesh.faces[~closed_face]
    closed_faces = mesh.faces[closed_face]
    verts = mesh.vertices
    if len(open_faces):
        _triangles_nb(sub, okey, res, i0, verts, open_faces, -TOL)
    if len(closed_faces):
        from scipy import ndimage

        barrier = np.zeros_like(sub)
        _triangles_nb(barrier, okey, res, i0, verts, closed_faces, -TOL)
        shell = np.zeros_like(sub)
        _triangles_nb(shell, okey, res, i0, verts, closed_faces, TOL)
        labels, n_labels = ndimage.label(barrier == 0)
        part = mesh.part[closed_face]
        # renumber the closed parts 0..p-1
        uniq, part = np.unique(part, return_inverse=True)
        n_parts = len(uniq)
        flat = labels.ravel()
        _, first = np.unique(flat, return_index=True)
        reps = first[flat[first] > 0]
        rep_labels = flat[reps]
        ambiguous = np.flatnonzero(((barrier == 1) & (shell == 0)).ravel())
        cells = np.concatenate([reps, ambiguous])
        idx = np.stack(np.unravel_index(cells, sub.shape), axis=1)
        centres = (okey + i0 + idx - _KEY + 0.5) * res
        w = _winding_nb(np.ascontiguousarray(centres), verts, closed_faces, part, n_parts)
        inside = np.any(np.abs(w) > 0.5, axis=1)
        label_in = np.zeros(n_labels + 1, bool)
        label_in[rep_labels] = inside[: len(reps)]
        solid = label_in[labels] | (shell == 1)
        solid.ravel()[ambiguous[inside[len(reps):]]] = True
        if surface_only:  # the solid's cells that touch its surface: a one-cell shell
            solid &= barrier == 1
        sub |= solid.astype(np.uint8)
    view = occ[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
    added = int(np.count_nonzero(sub & (view == 0)))
    view |= sub
    return added, bool(np.any(~mesh.watertight))


# -- heightmaps ------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _hm_height(hts, u, t):
    """Surface at grid coordinates (u along columns, t along rows), ODE's triangle split."""
    c = min(max(int(math.floor(u)), 0), hts.shape[1] - 2)
    r = min(max(int(math.floor(t)), 0), hts.shape[0] - 2)
    dx = u - c
    dz = t - r
    if dx + dz <= 1.0:  # heightfield.cpp GetHeight: the triangle of the top-left vertex
        a = hts[r, c]
        return a + (hts[r, c + 1] - a) * dx + (hts[r + 1, c] - a) * dz
    d = hts[r + 1, c + 1]
    return d + (hts[r, c + 1] - d) * (1.0 - dz) + (hts[r + 1, c] - d) * (1.0 - dx)


@nb.njit(cache=True)
def _hm_extrema(hts, ua, ub, ta, tb):
    """(max, min) of the surface over the grid rectangle [ua, ub] x [ta, tb]."""
    hi = -np.inf
    lo = np.inf
    for u in (ua, ub):
        for t in (ta, tb):
            h = _hm_height(hts, u, t)
            hi = max(hi, h)
            lo = min(lo, h)
    c0 = int(math.ceil(ua))
    c1 = int(math.floor(ub))
    r0 = int(math.ceil(ta))
    r1 = int(math.floor(tb))
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            h = hts[r, c]
            hi = max(hi, h)
            lo = min(lo, h)
    for t in (ta, tb):  # the rectangle's sides along u: crossings of u = c and u + t = k
        for c in range(c0, c1 + 1):
            h = _hm_height(hts, float(c), t)
            hi = max(hi, h)
            lo = min(lo, h)
        for k in range(int(math.ceil(ua + t)), int(math.floor(ub + t)) + 1):
            h = _hm_height(hts, min(max(k - t, ua), ub), t)
            hi = max(hi, h)
            lo = min(lo, h)
    for u in (ua, ub):  # the sides along t: crossings of t = r and u + t = k
        for r in range(r0, r1 + 1):
            h = _hm_height(hts, u, float(r))
            hi = max(hi, h)
            lo = min(lo, h)
        for k in range(int(math.ceil(ta + u)), int(math.floor(tb + u)) + 1):
            h = _hm_height(hts, u, min(max(k - u, ta), tb))
            hi = max(hi, h)
            lo = min(lo, h)
    return hi, lo


@nb.njit(cache=True)
def _heightmap_nb(occ, okey, res, i0, i1, hts, hx, hy, base, shrink, surface_only):
    """Cells whose shrunk box meets {base <= z <= surface(x, y), |x| <= hx, |y| <= hy}."""
    top = hts.shape[0] - 1.0
    sw = 2.0 * hx / top  # vertex spacing along x and y
    sd = 2.0 * hy / top
    e = res / 2.0 - shrink
    h2 = res / 2.0
    count = 0
    for i in range(i0[0], i1[0]):
        qx = (okey[0] + i - _KEY + 0.5) * res
        xa = max(qx - e, -hx)
        xb = min(qx + e, hx)
        if xa > xb:
            continue
        ua = min(max((xa + hx) / sw, 0.0), top)
        ub = min(max((xb + hx) / sw, 0.0), top)
        inner_x = qx - h2 >= -hx + TOL and qx + h2 <= hx - TOL
        for j in range(i0[1], i1[1]):
            qy = (okey[1] + j - _KEY + 0.5) * res
            ya = max(qy - e, -hy)
            yb = min(qy + e, hy)
            if ya > yb:
                continue
            ta = min(max((hy - yb) / sd, 0.0), top)
            tb = min(max((hy - ya) / sd, 0.0), top)
            smax, _ = _hm_extrema(hts, ua, ub, ta, tb)
            floor_ = -np.inf  # lowest surface over the whole cell (-inf: it reaches an edge)
            if surface_only and inner_x and qy - h2 >= -hy + TOL and qy + h2 <= hy - TOL:
                _, floor_ = _hm_extrema(hts, (qx - h2 + hx) / sw, (qx + h2 + hx) / sw,
                                        (hy - qy - h2) / sd, (hy - qy + h2) / sd)
            for k in range(i0[2], i1[2]):
                if occ[i, j, k]:
                    continue
                qz = (okey[2] + k - _KEY + 0.5) * res
                if qz - e > smax or qz + e < base:
                    continue
                if surface_only and qz - h2 >= base + TOL and qz + h2 <= floor_ - TOL:
                    continue
                occ[i, j, k] = 1
                count += 1
    return count


def _clip_extrema(tri_uv, tri_h, ua, ub, ta, tb):
    """(max, min) of the plane through a triangle over its part inside a rectangle (or None)."""
    poly = [tuple(p) for p in tri_uv]
    for axis, bound, keep_above in ((0, ua, True), (0, ub, False), (1, ta, True),
                                    (1, tb, False)):
        out = []
        for n, p in enumerate(poly):
            q = poly[(n + 1) % len(poly)]
            pin = p[axis] >= bound if keep_above else p[axis] <= bound
            qin = q[axis] >= bound if keep_above else q[axis] <= bound
            if pin:
                out.append(p)
            if pin != qin:
                s = (bound - p[axis]) / (q[axis] - p[axis])
                out.append((p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])))
        poly = out
        if not poly:
            return None
    a, b, c = np.asarray(tri_uv, float)
    m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    vals = []
    for p in poly:
        wb, wc = np.linalg.solve(m, np.asarray(p) - a)
        vals.append(tri_h[0] + wb * (tri_h[1] - tri_h[0]) + wc * (tri_h[2] - tri_h[0]))
    return max(vals), min(vals)


def _heightmap_py(occ, okey, res, i0, i1, hts, hx, hy, base, shrink, surface_only):
    """Plain twin of :func:`_heightmap_nb`: every triangle clipped to each cell's footprint."""
    top = hts.shape[0] - 1
    sw, sd = 2.0 * hx / top, 2.0 * hy / top

    def extrema(ua, ub, ta, tb):
        hi, lo = -np.inf, np.inf
        for r in range(max(int(np.floor(ta)) - 1, 0), min(int(np.ceil(tb)) + 1, top)):
            for c in range(max(int(np.floor(ua)) - 1, 0), min(int(np.ceil(ub)) + 1, top)):
                # the two triangles of square (r, c): around its top-left and bottom-right
                for uv, hh in ((((c, r), (c + 1, r), (c, r + 1)),
                                (hts[r, c], hts[r, c + 1], hts[r + 1, c])),
                               (((c + 1, r + 1), (c + 1, r), (c, r + 1)),
                                (hts[r + 1, c + 1], hts[r, c + 1], hts[r + 1, c]))):
                    got = _clip_extrema(uv, hh, ua, ub, ta, tb)
                    if got is not None:
                        hi, lo = max(hi, got[0]), min(lo, got[1])
        return hi, lo

    e = res / 2.0 - shrink
    h2 = res / 2.0
    for i in range(i0[0], i1[0]):
        qx = (okey[0] + i - _KEY + 0.5) * res
        xa, xb = max(qx - e, -hx), min(qx + e, hx)
        for j in range(i0[1], i1[1]):
            qy = (okey[1] + j - _KEY + 0.5) * res
            ya, yb = max(qy - e, -hy), min(qy + e, hy)
            if xa > xb or ya > yb:
                continue
            smax, _ = extrema((xa + hx) / sw, (xb + hx) / sw, (hy - yb) / sd, (hy - ya) / sd)
            qz = (okey[2] + np.arange(i0[2], i1[2]) - _KEY + 0.5) * res
            hit = ~((qz - e > smax) | (qz + e < base))
            corners = np.array([[qx + a * h2, qy + b * h2] for a in (-1, 1) for b in (-1, 1)])
            if surface_only and np.all(np.abs(corners) <= [hx - TOL, hy - TOL]):
                # the whole cell inside the solid shrunk by TOL: not on the surface
                _, floor_ = extrema((qx - h2 + hx) / sw, (qx + h2 + hx) / sw,
                                    (hy - qy - h2) / sd, (hy - qy + h2) / sd)
                hit &= ~((qz - h2 >= base + TOL) & (qz + h2 <= floor_ - TOL))
            occ[i, j, i0[2]:i1[2]] |= hit.astype(np.uint8)


def voxelize_shape(occ: np.ndarray, okey: np.ndarray, res: float, shape: Shape, *,
                   surface_only: bool = False) -> int:
    """Mark the cells ``shape`` occupies in ``occ`` (uint8, in place); returns cells added.

    Parameters
    ----------
    occ : (nx, ny, nz) uint8, 1 where occupied; the grid's first cell has key ``okey``.
    okey : (3,) int64.
    res : float, metres.
    shape : a :class:`~octopilot.world.geometry.Box`, ``Sphere``, ``Cylinder``, ``Capsule``,
        ``Ellipsoid``, ``Mesh`` or ``Heightmap`` (planes are turned into slabs by the caller).
    surface_only : mark only the cells the surface passes through (hollow, like binvox).
    """
    okey = np.asarray(okey, dtype=np.int64)
    lo, hi = shape.aabb()
    i0, i1 = cell_range(lo, hi, okey, res, occ.shape)
    if np.any(i1 <= i0):
        return 0
    c = np.ascontiguousarray(shape.center, dtype=np.float64)
    rot = np.ascontiguousarray(shape.rotation, dtype=np.float64)
    if isinstance(shape, Box):
        return int(_box_nb(occ, okey, res, i0, i1, c, rot, np.asarray(shape.size, float) / 2,
                           TOL, surface_only))
    if isinstance(shape, Sphere):
        return int(_sphere_nb(occ, okey, res, i0, i1, c, float(shape.radius), TOL,
                              surface_only))
    if isinstance(shape, Cylinder | Capsule | Ellipsoid):
        if isinstance(shape, Cylinder):
            kind, p = _CYL, np.array([shape.radius, shape.length / 2, 0.0])
        elif isinstance(shape, Capsule):
            kind, p = _CAP, np.array([shape.radius, shape.length / 2, 0.0])
        else:
            kind, p = _ELL, np.asarray(shape.radii, dtype=np.float64)
        # only cells whose shrunk cube meets the exact bounding box: implied by the overlap
        # the kernel tests, and a guard against its GJK, which called a cell 1.8 cm below a
        # thin tilted ellipsoid (radii 0.25, 0.31, 0.03 m) overlapping
        base = (okey - _KEY).astype(np.float64)
        t0 = np.ceil((np.asarray(lo, dtype=np.float64) + TOL) / res - base - 1.0)
        t1 = np.floor((np.asarray(hi, dtype=np.float64) - TOL) / res - base) + 1.0
        i0 = np.maximum(i0, np.clip(t0, 0, np.asarray(occ.shape)).astype(np.int64))
        i1 = np.minimum(i1, np.clip(t1, 0, np.asarray(occ.shape)).astype(np.int64))
        if np.any(i1 <= i0):
            return 0
        return int(_convex_nb(occ, okey, res, i0, i1, kind, p, c, rot, TOL, surface_only))
    if isinstance(shape, Mesh):
        return _mesh(occ, okey, res, shape, surface_only)[0]
    if isinstance(shape, Heightmap):
        hx, hy = (float(v) / 2.0 for v in shape.size)
        hts = np.ascontiguousarray(shape.heights, dtype=np.float64)
        return int(_heightmap_nb(occ, okey, res, i0, i1, hts, hx, hy, float(shape.base), TOL,
                                 surface_only))
    raise TypeError(f"cannot voxelise {type(shape).__name__}")


# -- elevation models ------------------------------------------------------------------------

@nb.njit(cache=True)
def terrain_tops_nb(okey, res, nx, ny, nz, x0, y0, dx, dy, hts, shrink):
    """Per column of a grid ``(nx, ny, nz)`` (cell 0 at key ``okey``), how many cells from its
    bottom the terrain fills: (nx, ny) int32, -1 for columns wholly beyond the raster.

    The terrain is the elevation model's piecewise-linear surface through its posts: post
    (r, c) at ``(x0 + c dx, y0 - r dy)`` (row 0 north), each square split along one diagonal as
    :func:`_hm_height` does, held at the edge posts' heights out to the raster's pixel edges
    (half a post spacing beyond the outer posts). Cell ``k`` is filled where its box, shrunk by
    ``shrink``, reaches below the highest point of the surface over its footprint; the
    footprint's maximum is exact (:func:`_hm_extrema`).
    """
    rows, cols = hts.shape
    ucap = cols - 1.0
    tcap = rows - 1.0
    e = res / 2.0 - shrink
    xlo = x0 - dx / 2.0
    xhi = x0 + ucap * dx + dx / 2.0
    ylo = y0 - tcap * dy - dy / 2.0
    yhi = y0 + dy / 2.0
    zb = (okey[2] - _KEY) * res
    tops = np.empty((nx, ny), dtype=np.int32)
    for i in range(nx):
        qx = (okey[0] + i - _KEY + 0.5) * res
        ua = min(max((qx - e - x0) / dx, 0.0), ucap)
        ub = min(max((qx + e - x0) / dx, 0.0), ucap)
        x_out = qx + e <= xlo or qx - e >= xhi
        for j in range(ny):
            qy = (okey[1] + j - _KEY + 0.5) * res
            if x_out or qy + e <= ylo or qy - e >= yhi:
                tops[i, j] = -1
                continue
            ta = min(max((y0 - qy - e) / dy, 0.0), tcap)
            tb = min(max((y0 - qy + e) / dy, 0.0), tcap)
            smax, _ = _hm_extrema(hts, ua, ub, ta, tb)
            # cell k meets the solid when its shrunk bottom zb + (k + 0.5) res - e <= smax
            top = math.floor((smax + e - zb) / res - 0.5) + 1.0
            tops[i, j] = int(min(max(top, 0.0), float(nz)))
    return tops


@nb.njit(cache=True)
def fill_columns_nb(state, tops, solid, outside):
    """Set cells ``k < tops[i, j]`` to ``solid``; columns with top -1 to ``outside`` where
    they hold 0. Returns the number of cells set ``solid``."""
    count = 0
    for i in range(state.shape[0]):
        for j in range(state.shape[1]):
            t = tops[i, j]
            if t < 0:
                for k in range(state.shape[2]):
                    if state[i, j, k] == 0:
                        state[i, j, k] = outside
                continue
            for k in range(t):
                if state[i, j, k] != solid:
                    state[i, j, k] = solid
                    count += 1
    return count
