"""SDF ``<polyline>`` geometry: closed 2-D loops extruded along +z, as a closed triangle mesh.

Semantics are Gazebo classic's (``physics/PolylineShape.cc``, ``common/MeshManager.cc``
``CreateExtrudedPolyline``) and gz-common's (``graphics/src/GTSMeshUtils.cc``
``DelaunayTriangulation``), which build the collision mesh:

- a ``<geometry>`` may hold several ``<polyline>`` elements, each a list of ``<point>x y</point>``
  in the collision frame's xy plane; all are extruded together from z = 0 up to the ``<height>``
  of the *first* one (``PolylineShape::GetHeight`` reads the first, ``SetHeight`` copies it to
  all);
- a loop is closed by its first point when the last differs from it, and points closer than
  1e-4 m are one point (``ConvertPolylinesToVerticesAndEdges``);
- the solid is the set of points a ray from which crosses the loops' edges an odd number of
  times (``TriangleIsHole`` drops triangles whose centre has an even count): a loop inside
  another is a hole, an island in a hole is solid again, the winding direction does not matter.

Loops that cross or touch themselves or each other are refused: GTS drops crossing constraint
edges, so Gazebo's own mesh of such a shape is not what the points describe.

The region is cut into trapezoids by vertical lines through every vertex (a sweep; no lean
triangulation library is a core dependency, and trimesh extrudes polygons only through shapely
and a triangulation engine), each trapezoid fanned around its centre, and the walls are split
where those lines meet them. The mesh therefore has no T-junctions: it is closed and
consistently oriented, which :func:`~octopilot.world.meshes.mesh_parts` calls watertight and the
mesh voxeliser fills exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cmp_to_key

import numpy as np

from ..errors import WorldError
from .voxelize import TOL

__all__ = ["MERGE_TOL", "TOUCH_TOL", "prepare_loops", "extrude_loops"]

MERGE_TOL = 1e-4
"""Points closer than this (metres) are one point, as in Gazebo's ``CreateExtrudedPolyline``."""

TOUCH_TOL = TOL
"""Edges closer than this (metres) touch: the voxeliser's overlap tolerance."""

SNAP_X = 1e-7
"""Vertex x coordinates closer than this (metres) are made equal before the sweep."""


def _seg_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance between segments ``ab`` and ``cd`` (arrays of 2-D points, broadcast)."""

    def cross(o, p, q):
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - \
               (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

    def point_seg(p, s0, s1):
        v = s1 - s0
        vv = np.maximum((v * v).sum(-1), 1e-300)
        t = np.clip(((p - s0) * v).sum(-1) / vv, 0.0, 1.0)
        return np.linalg.norm(p - (s0 + t[..., None] * v), axis=-1)

    o1, o2 = cross(a, b, c), cross(a, b, d)
    o3, o4 = cross(c, d, a), cross(c, d, b)
    crossing = (o1 * o2 < 0) & (o3 * o4 < 0)
    dist = np.minimum(np.minimum(point_seg(a, c, d), point_seg(b, c, d)),
                      np.minimum(point_seg(c, a, b), point_seg(d, a, b)))
    return np.where(crossing, 0.0, dist)


def prepare_loops(loops: Sequence[object], where: str) -> list[np.ndarray]:
    """Merge near points, close the loops and check they are simple and apart.

    Parameters
    ----------
    loops : sequence of (k, 2) float, the points of each ``<polyline>``.
    where : ``model::link::collision``, for the error messages.

    Returns
    -------
    list of (k, 2) float64, each loop without its closing point.

    Raises
    ------
    WorldError
        A loop with fewer than 3 distinct points or no area, an edge crossing, touching or
        doubling back on another.
    """
    if not loops:
        raise WorldError(f"{where}: polyline without points")
    from scipy.spatial import cKDTree

    arrays = [np.asarray(raw, dtype=np.float64).reshape(-1, 2) for raw in loops]
    for n, pts in enumerate(arrays, 1):
        if not np.all(np.isfinite(pts)):
            raise WorldError(f"{where}: polyline {n} has non-finite points")
    allpts = np.concatenate(arrays)
    if len(allpts) == 0:
        raise WorldError(f"{where}: polyline has 0 distinct points, needs at least 3")
    # each point becomes the first earlier distinct point within MERGE_TOL, across loops, as
    # Gazebo's list of distinct vertices does
    rep = np.arange(len(allpts))
    for a, near in enumerate(cKDTree(allpts).query_ball_point(allpts, MERGE_TOL)):
        firsts = [b for b in sorted(near) if b < a and rep[b] == b
                  and np.hypot(*(allpts[a] - allpts[b])) < MERGE_TOL]
        if firsts:
            rep[a] = firsts[0]
    snapped_all = allpts[rep].copy()
    # x coordinates closer than SNAP_X become one, so the sweep has no sliver slabs in which
    # rounding could misorder two edges meeting at a vertex
    xs = np.unique(snapped_all[:, 0])
    lead = np.concatenate([[True], np.diff(xs) >= SNAP_X])
    snapped_all[:, 0] = xs[np.flatnonzero(lead)[np.cumsum(lead) - 1]][
        np.searchsorted(xs, snapped_all[:, 0])]
    offsets = np.cumsum([0] + [len(a) for a in arrays])
    out: list[np.ndarray] = []
    for n, (o0, o1) in enumerate(zip(offsets[:-1], offsets[1:], strict=True), 1):
        loop: list[np.ndarray] = []
        for snapped in snapped_all[o0:o1]:
            if not loop or np.any(loop[-1] != snapped):
                loop.append(snapped)
        if len(loop) > 1 and np.all(loop[0] == loop[-1]):
            loop.pop()  # the closing point
        if len(loop) < 3:
            raise WorldError(f"{where}: polyline {n} has {len(loop)} distinct point(s), "
                             "needs at least 3")
        arr = np.array(loop)
        # collinear: every point within TOUCH_TOL of the line through the two farthest apart
        d = arr - arr[0]
        axis = d[np.argmax(np.hypot(d[:, 0], d[:, 1]))]
        off = np.abs(d[:, 0] * axis[1] - d[:, 1] * axis[0]) / np.hypot(*axis)
        if off.max() <= TOUCH_TOL:
            raise WorldError(f"{where}: polyline {n} encloses no area (its points are collinear)")
        out.append(arr)
    _check_simple(out, where)
    return out


def _check_simple(loops: list[np.ndarray], where: str) -> None:
    """Refuse edges that cross, touch or double back (adjacent edges share only their joint)."""
    starts = np.concatenate(loops)
    ends = np.concatenate([np.roll(lp, -1, axis=0) for lp in loops])
    owner = np.concatenate([np.full(len(lp), i) for i, lp in enumerate(loops)])
    index = np.concatenate([np.arange(len(lp)) for lp in loops])
    size = np.concatenate([np.full(len(lp), len(lp)) for lp in loops])
    m = len(starts)
    lo = np.minimum(starts, ends) - TOUCH_TOL
    hi = np.maximum(starts, ends) + TOUCH_TOL
    rows = max(1, 1_000_000 // m)  # pairs are checked a block of rows at a time: bounded memory
    for r0 in range(0, m, rows):
        r = np.arange(r0, min(r0 + rows, m))
        # only pairs whose boxes meet can touch
        near = (r[:, None] < np.arange(m)[None, :]) \
            & np.all(lo[r][:, None, :] <= hi[None, :, :], axis=2) \
            & np.all(lo[None, :, :] <= hi[r][:, None, :], axis=2)
        i, j = np.nonzero(near)
        i = i + r0
        same = owner[i] == owner[j]
        gap = (index[j] - index[i]) % size[i]
        after = same & (gap == 1)  # edge j starts where edge i ends
        before = same & (gap == size[i] - 1)  # edge i starts where edge j ends
        d = _seg_distance(starts[i], ends[i], starts[j], ends[j])
        bad = ~(after | before) & (d < TOUCH_TOL)
        # adjacent edges: the far end of each must stay clear of the other (no doubling back)
        bad |= after & ((_seg_distance(starts[i], starts[i], starts[j], ends[j]) < TOUCH_TOL)
                        | (_seg_distance(ends[j], ends[j], starts[i], ends[i]) < TOUCH_TOL))
        bad |= before & ((_seg_distance(ends[i], ends[i], starts[j], ends[j]) < TOUCH_TOL)
                         | (_seg_distance(starts[j], starts[j], starts[i], ends[i]) < TOUCH_TOL))
        if not np.any(bad):
            continue
        k = int(np.flatnonzero(bad)[0])
        a, b = int(i[k]), int(j[k])
        pa, pb = starts[a], starts[b]
        pair = f"(edges from ({pa[0]:g}, {pa[1]:g}) and ({pb[0]:g}, {pb[1]:g}))"
        if owner[a] == owner[b]:
            raise WorldError(f"{where}: polyline {owner[a] + 1} crosses or touches itself {pair}")
        raise WorldError(f"{where}: polylines {owner[a] + 1} and {owner[b] + 1} cross or touch "
                         f"{pair}")


def extrude_loops(loops: Sequence[np.ndarray], height: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle mesh of the even-odd region of ``loops`` extruded from z = 0 to ``height``.

    Parameters
    ----------
    loops : checked loops from :func:`prepare_loops`.
    height : float > 0.

    Returns
    -------
    vertices : (n, 3) float64, merged (one index per point).
    faces : (m, 3) int64, outward normals (counter-clockwise seen from outside).

    Examples
    --------
    >>> v, f = extrude_loops([np.array([[0., 0], [1, 0], [1, 1], [0, 1]])], 2.0)
    >>> from octopilot.world.meshes import mesh_parts
    >>> bool(mesh_parts(f, len(v))[1].all())
    True
    """
    pts = np.concatenate(loops)
    nxt = np.concatenate([np.roll(lp, -1, axis=0) for lp in loops])
    xs = np.unique(pts[:, 0])
    # the non-vertical edges, left end first
    keep = pts[:, 0] != nxt[:, 0]
    flip = nxt[:, 0] < pts[:, 0]
    left = np.where(flip[:, None], nxt, pts)[keep]
    right = np.where(flip[:, None], pts, nxt)[keep]
    cache: dict[tuple[int, int], float] = {}

    def y_at(e: int, k: int) -> float:
        """y of edge ``e`` on vertical line ``k``; computed once, so every use is the same."""
        got = cache.get((e, k))
        if got is None:
            x = xs[k]
            (x0, y0), (x1, y1) = left[e], right[e]
            if x == x0:
                got = float(y0)
            elif x == x1:
                got = float(y1)
            else:
                got = float(y0 + (y1 - y0) * (x - x0) / (x1 - x0))
            cache[(e, k)] = got
        return got

    # every point on each vertical line: where edges meet it, and the vertices on it
    on_line: list[list[float]] = []
    for k, x in enumerate(xs):
        meet = np.flatnonzero((left[:, 0] <= x) & (right[:, 0] >= x))
        ys = {y_at(int(e), k) for e in meet}
        ys.update(float(y) for y in pts[pts[:, 0] == x, 1])
        on_line.append(sorted(ys))

    def side(k: int, y_from: float, y_to: float) -> list[tuple[float, float]]:
        """Points of line ``k`` strictly between ``y_from`` and ``y_to``, in that order."""
        lo, hi = min(y_from, y_to), max(y_from, y_to)
        inner = [y for y in on_line[k] if lo < y < hi]
        if y_from > y_to:
            inner.reverse()
        return [(float(xs[k]), y) for y in inner]

    polygons: list[list[tuple[float, float]]] = []
    for k in range(len(xs) - 1):
        xa, xb = float(xs[k]), float(xs[k + 1])

        def below(e: int, f: int, k: int = k) -> int:
            # edges cross nowhere, so their gaps at the two ends of the slab never have
            # opposite signs; the sum is decided by the wider one even where they meet
            gap = (y_at(e, k) - y_at(f, k)) + (y_at(e, k + 1) - y_at(f, k + 1))
            return -1 if gap < 0 else (1 if gap > 0 else 0)

        span = np.flatnonzero((left[:, 0] <= xa) & (right[:, 0] >= xb))
        active = sorted((int(e) for e in span), key=cmp_to_key(below))
        for lo_e, hi_e in zip(active[0::2], active[1::2], strict=True):
            bl, br = (xa, y_at(lo_e, k)), (xb, y_at(lo_e, k + 1))
            tr, tl = (xb, y_at(hi_e, k + 1)), (xa, y_at(hi_e, k))
            ring = [bl, br, *side(k + 1, br[1], tr[1]), tr, tl, *side(k, tl[1], bl[1])]
            poly = [p for n, p in enumerate(ring) if p != ring[n - 1]]
            polygons.append(poly)

    index: dict[tuple[float, float, float], int] = {}
    verts: list[tuple[float, float, float]] = []

    def vid(x: float, y: float, z: float) -> int:
        key = (x, y, z)
        if key not in index:
            index[key] = len(verts)
            verts.append(key)
        return index[key]

    h = float(height)
    faces: list[tuple[int, int, int]] = []
    # a dict as an ordered set, so the mesh comes out the same every run
    directed: dict[tuple[tuple[float, float], tuple[float, float]], None] = {}
    for poly in polygons:
        cx = float(np.mean([p[0] for p in poly]))
        cy = float(np.mean([p[1] for p in poly]))
        top_c, bot_c = vid(cx, cy, h), vid(cx, cy, 0.0)
        for n, p in enumerate(poly):
            q = poly[(n + 1) % len(poly)]
            faces.append((top_c, vid(*p, h), vid(*q, h)))
            faces.append((bot_c, vid(*q, 0.0), vid(*p, 0.0)))
            directed[(p, q)] = None
    # pieces walked once (the inner sides of trapezoids are walked both ways) bound the region,
    # counter-clockwise: the solid is on their left, so the wall faces their right
    for p, q in directed:
        if (q, p) in directed:
            continue
        p0, q0, q1, p1 = vid(*p, 0.0), vid(*q, 0.0), vid(*q, h), vid(*p, h)
        faces.append((p0, q0, q1))
        faces.append((p0, q1, p1))
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)
