"""Path post-processing: over-sampling, the study's line-of-sight filter, verified smoothing.

The study's "RRT* optimised" post-processes a raw RRT* path in three steps: over-sample it to at
most 0.7 m between waypoints, *filter* it (from each kept waypoint jump to the furthest later
waypoint in line of sight, a greedy shortcut in the spirit of Geraerts & Overmars 2007,
"Creating high-quality paths for motion planning"), then over-sample again so a flight controller
gets closely spaced set-points. :func:`oversample` and :func:`shortcut` are those steps;
:func:`smooth` adds random partial shortcuts (Geraerts & Overmars' "partial shortcut").

Every function that can change where a path goes checks each new segment with the collision
checker's kernel (:func:`~octopilot.collision.segment_free_nb` on ``checker.geom``), in the
direction the path runs, so the result is free whenever it returns; the checks are added to the
checker's ``segment_queries``. They run in small serial numba loops: the checker's batch call is
multi-threaded, which costs more than it saves on the few dozen segments a path has.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._jit import helper
from ._validate import as_points, rng_from_seed
from .collision import CollisionChecker, segment_free_nb, surely_blocked_nb
from .errors import InputError, UnsafePathError

__all__ = ["oversample", "shortcut", "smooth", "add_clearance"]

#: refuse to over-sample into more points than this (a typo like spacing 1e-9 would exhaust memory)
MAX_OVERSAMPLED_POINTS = 10_000_000


def _checked(chk: CollisionChecker, a: np.ndarray, b: np.ndarray, count: bool = True):
    """``(n,) bool``: segments ``a[i] -> b[i]`` free, through the checker."""
    return chk.segments_free(np.asarray(a, dtype=np.float64).reshape(-1, 3),
                             np.asarray(b, dtype=np.float64).reshape(-1, 3), count=count)


@helper
def _sight(geom, p, i, j):  # pragma: no cover - compiled
    # the field look-ups settle most blocked candidates before any sphere tracing
    if surely_blocked_nb(geom, p[i, 0], p[i, 1], p[i, 2], p[j, 0], p[j, 1], p[j, 2]):
        return False
    return segment_free_nb(geom, p[i, 0], p[i, 1], p[i, 2], p[j, 0], p[j, 1], p[j, 2])


@nb.njit(cache=True, nogil=True)
def _shortcut_nb(geom, p, reverse):  # pragma: no cover - compiled; agreement is tested
    """Kept waypoint indices (ascending), line-of-sight checks made, and the waypoint from
    which nothing was in sight (-1 if none)."""
    n = p.shape[0]
    kept = np.empty(n, dtype=np.int64)
    m = 0
    checks = 0
    if not reverse:
        i = 0
        kept[m] = 0
        m += 1
        while i < n - 1:
            nxt = -1
            for j in range(n - 1, i, -1):  # furthest first
                checks += 1
                if _sight(geom, p, i, j):
                    nxt = j
                    break
            if nxt < 0:
                return kept[:m], checks, i
            kept[m] = nxt
            m += 1
            i = nxt
        return kept[:m], checks, -1
    i = n - 1
    kept[m] = i
    m += 1
    while i > 0:
        nxt = -1
        for j in range(0, i):  # earliest first; segments still run j -> i, the path's way
            checks += 1
            if _sight(geom, p, j, i):
                nxt = j
                break
        if nxt < 0:
            return kept[:m][::-1].copy(), checks, i
        kept[m] = nxt
        m += 1
        i = nxt
    return kept[:m][::-1].copy(), checks, -1


def _shortcut_py(path: np.ndarray, checker: CollisionChecker,
                 reverse: bool = False) -> tuple[list[int], int, int]:
    """Plain twin of :func:`_shortcut_nb` through :meth:`CollisionChecker.segment_free`."""
    n = len(path)
    checks = 0

    def sight(i: int, j: int) -> bool:
        return checker.segment_free(path[i], path[j], count=False)

    if not reverse:
        kept, i = [0], 0
        while i < n - 1:
            for j in range(n - 1, i, -1):
                checks += 1
                if sight(i, j):
                    break
            else:
                return kept, checks, i
            kept.append(j)
            i = j
        return kept, checks, -1
    kept, i = [n - 1], n - 1
    while i > 0:
        for j in range(i):
            checks += 1
            if sight(j, i):
                break
        else:
            return kept[::-1], checks, i
        kept.append(j)
        i = j
    return kept[::-1], checks, -1


def _writable(a: np.ndarray) -> np.ndarray:
    # numba compiles read-only arrays (a PlanResult's path is one) as a separate type: copy
    # them rather than pay a second compilation
    return np.require(a, dtype=np.float64, requirements=["C", "W"])


def _as_path(path: object, name: str = "path") -> np.ndarray:
    p = as_points(path, name)
    if len(p) < 2:
        raise InputError(f"{name} needs at least 2 points (start and goal), got {len(p)}")
    return _writable(p)


def _as_checker(checker: object) -> CollisionChecker:
    if not isinstance(checker, CollisionChecker):
        raise InputError(f"checker must be a CollisionChecker, got {type(checker).__name__}")
    return checker


def _pieces(length: np.ndarray, max_spacing: float) -> np.ndarray:
    # ceil of length / spacing, at least one piece per segment (zero-length ones included)
    return np.maximum(np.ceil(length / max_spacing - 1e-12), 1).astype(np.int64)


def oversample(path: object, max_spacing: float, *,
               checker: CollisionChecker | None = None) -> np.ndarray:
    """Insert evenly spaced points so that no gap between consecutive waypoints exceeds
    ``max_spacing``; every original vertex is kept, in order.

    Parameters
    ----------
    path : (n, 3) float, n >= 2.
    max_spacing : float, metres, > 0.
    checker : CollisionChecker, optional
        When given, a segment is only split if every piece checks free in the checker (the
        checker is a quarter cell over-cautious, so a piece of a free segment can, rarely,
        fail on its own). Such a segment is kept whole, so a path whose segments were free
        stays free piece by piece. These checks are counted in ``checker.segment_queries``.

    Returns
    -------
    (m, 3) float64, m >= n.

    Examples
    --------
    >>> oversample([[0, 0, 0], [1, 0, 0]], 0.3).round(2)[:, 0].tolist()
    [0.0, 0.25, 0.5, 0.75, 1.0]
    """
    p = _as_path(path)
    try:
        s = float(max_spacing)
    except (TypeError, ValueError) as exc:
        raise InputError(f"max_spacing must be a number, got {max_spacing!r}") from exc
    if not math.isfinite(s) or s <= 0:
        raise InputError(f"max_spacing must be > 0 and finite, got {s:g}")
    if checker is not None:
        _as_checker(checker)
    with np.errstate(over="ignore"):  # absurd coordinates give inf lengths, refused below
        seg = np.diff(p, axis=0)
        length = np.linalg.norm(seg, axis=1)
    estimate = float(np.ceil(length / s).sum()) + 1.0  # in floats: no int64 overflow
    if not estimate <= MAX_OVERSAMPLED_POINTS:
        raise InputError(
            f"over-sampling a {length.sum():.4g} m path at {s:g} m would make {estimate:.3g} "
            f"points (more than {MAX_OVERSAMPLED_POINTS}); use a larger max_spacing"
        )
    k = _pieces(length, s)
    total = int(k.sum()) + 1
    # point j of segment i is p[i] + (j / k[i]) * seg[i], j = 0..k[i]-1; then the last vertex
    seg_of = np.repeat(np.arange(len(seg)), k)
    first = np.concatenate(([0], np.cumsum(k)[:-1]))
    j = np.arange(total - 1) - np.repeat(first, k)
    frac = j / k[seg_of]
    out = np.empty((total, 3))
    out[:-1] = p[seg_of] + frac[:, None] * seg[seg_of]
    out[first] = p[:-1]  # original vertices exactly, not p + 0 * seg
    out[-1] = p[-1]
    if checker is None:
        return out
    ok = _checked(checker, out[:-1], out[1:])
    bad = np.unique(seg_of[~ok])
    if len(bad) == 0:
        return out
    keep = np.ones(total, dtype=bool)
    for i in bad:  # drop the inserted points of a segment that does not split cleanly
        keep[first[i] + 1:first[i] + k[i]] = False
    return out[keep]


def shortcut(path: object, checker: CollisionChecker, *, reverse: bool = False) -> np.ndarray:
    """The study's filter: from each kept waypoint go straight to the furthest later waypoint
    in line of sight.

    Starts at the first waypoint; from the current one the later waypoints are tried from the
    last backwards and the first whose segment is free becomes the next kept waypoint. The
    result keeps the first and last waypoints, is a subsequence of ``path``, every one of its
    segments was checked free, and it is never longer than ``path`` (triangle inequality).
    Each waypoint tried is one segment query added to ``checker.segment_queries``.

    Parameters
    ----------
    path : (n, 3) float, n >= 2.
    checker : CollisionChecker
    reverse : bool
        Run the filter from the last waypoint toward the first (from each kept waypoint to the
        *earliest* one in sight). Segments are still checked in the path's direction. A
        forward and a reverse pass over a finely over-sampled path straighten both ends of
        every bend.

    Returns
    -------
    (k, 3) float64, 2 <= k <= n.

    Raises
    ------
    InputError
        If from some waypoint no other waypoint ahead (not even the next) is in line of
        sight: the path given was not collision-free there.

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[0, 4, 0, 4, 0, 2])
    >>> chk = CollisionChecker(m, 0.4)
    >>> shortcut([[1, 1, 1], [2, 1.5, 1], [3, 1, 1]], chk).tolist()
    [[1.0, 1.0, 1.0], [3.0, 1.0, 1.0]]
    >>> chk.segment_queries
    1
    """
    p = _as_path(path)
    chk = _as_checker(checker)
    kept, checks, stuck = _shortcut_nb(chk.geom, p, bool(reverse))
    chk.segment_queries += int(checks)
    if stuck >= 0:
        raise InputError(
            f"path is not collision-free: no waypoint ahead is in line of sight of waypoint "
            f"{stuck} {p[stuck].round(3).tolist()} for radius {chk.radius:g} m"
        )
    return p[kept].copy()


def smooth(path: object, checker: CollisionChecker, *, iterations: int = 100,
           seed: int | np.random.Generator | None = None) -> np.ndarray:
    """Random partial shortcuts: join two random points of the path by a straight segment
    when it is free (Geraerts & Overmars 2007).

    Each iteration draws two arc-length positions ``s1 < s2`` on the path; the points there
    ``q1``, ``q2`` replace everything between them when the three segments
    ``p[i]-q1``, ``q1-q2``, ``q2-p[j]`` all check free (the pieces are re-checked because the
    checker may be a quarter cell over-cautious on a piece of a free segment). Only shorter
    paths are accepted. The input is verified first and the result again at the end, so an
    unverified path is never returned.

    Parameters
    ----------
    path : (n, 3) float, n >= 2, collision-free.
    checker : CollisionChecker
    iterations : int >= 0, number of random shortcut attempts.
    seed : int, Generator or None.

    Returns
    -------
    (k, 3) float64, same first and last point, length <= the input's.

    Raises
    ------
    InputError
        If ``path`` is not collision-free.
    """
    p = _as_path(path)
    chk = _as_checker(checker)
    if not isinstance(iterations, int | np.integer) or iterations < 0:
        raise InputError(f"iterations must be an integer >= 0, got {iterations!r}")
    rng = rng_from_seed(seed)
    ok = _checked(chk, p[:-1], p[1:], count=False)
    if not ok.all():
        i = int(np.argmin(ok))
        raise InputError(
            f"path is not collision-free: segment {i} ({p[i].round(3).tolist()} -> "
            f"{p[i + 1].round(3).tolist()}) collides for radius {chk.radius:g} m"
        )
    pts = p.copy()
    for _ in range(int(iterations)):
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate(([0.0], np.cumsum(seg)))
        total = cum[-1]
        if len(pts) < 3 or total <= 0.0:
            break
        s1, s2 = np.sort(rng.uniform(0.0, total, 2))
        i = min(int(np.searchsorted(cum, s1, side="right")) - 1, len(seg) - 1)
        j = min(int(np.searchsorted(cum, s2, side="right")) - 1, len(seg) - 1)
        if j <= i:  # same segment: already straight
            continue
        q1 = pts[i] + (s1 - cum[i]) / seg[i] * (pts[i + 1] - pts[i]) if seg[i] > 0 else pts[i]
        q2 = pts[j] + (s2 - cum[j]) / seg[j] * (pts[j + 1] - pts[j]) if seg[j] > 0 else pts[j]
        new_len = (cum[i] + np.linalg.norm(q1 - pts[i]) + np.linalg.norm(q2 - q1)
                   + np.linalg.norm(pts[j + 1] - q2) + (total - cum[j + 1]))
        if not new_len < total - 1e-9:
            continue
        a = np.stack([pts[i], q1, q2])
        b = np.stack([q1, q2, pts[j + 1]])
        if not _checked(chk, a, b).all():
            continue
        pts = np.concatenate([pts[:i + 1], [q1, q2], pts[j + 1:]])
    # drop points that coincide with their predecessor (a draw exactly on a vertex)
    keep = np.concatenate(([True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.0))
    keep[-1] = True
    pts = pts[keep]
    final = _checked(chk, pts[:-1], pts[1:], count=False)
    if not final.all():  # pragma: no cover - every segment above was checked
        raise UnsafePathError("smooth produced a segment that does not re-verify (bug)")
    return pts


def add_clearance(path: object, checker: CollisionChecker, margin: float, *,
                  spacing: float = 0.1, sweeps: int = 40) -> np.ndarray:
    """Push the path away from obstacles, where there is room, to keep ``margin`` metres of
    clearance beyond the checker's radius (for flight: a tracking error then stays outside it).

    The shortest paths graze every corner they pass at exactly the radius. This resamples the
    path to ``spacing`` and, sweep after sweep, moves each inner point whose exact clearance is
    below ``radius + tol + margin`` up the clearance gradient (central differences, half a
    cell) by at most what it lacks and at most a quarter cell a sweep; a move is kept only if
    the point's two segments stay free for the radius. Where the free space is narrower than
    the margin (a door), points settle where the clearance is largest. The result is verified
    segment by segment.

    Returns
    -------
    (k, 3) float64, same first and last point, every segment free for the checker's radius.

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([(1, 1.2, -2, 0.5, 0, 2)], resolution=0.05,
    ...                             bounds=[-1, 3, -2, 2, 0, 2])
    >>> chk = CollisionChecker(m, 0.3)
    >>> from octopilot.planners import make_planner
    >>> tight = make_planner("thetastar", chk).solve([0, -1, 1], [2, -1, 1]).path
    >>> round(float(chk.clearance(oversample(tight, 0.01)).min()), 2)  # grazes the wall's end
    0.31
    >>> wide = add_clearance(tight, chk, 0.1)
    >>> round(float(chk.clearance(oversample(wide, 0.01)).min()), 2)
    0.41
    """
    p = _as_path(path)
    chk = _as_checker(checker)
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
        raise InputError(f"margin must be a number of metres >= 0, got {margin!r}")
    if not _checked(chk, p[:-1], p[1:], count=False).all():
        raise InputError("add_clearance: the path is not collision-free for the radius")
    if margin == 0 or len(p) < 2:
        return p
    pts = oversample(p, spacing).copy()
    need = chk.radius + chk.tol + float(margin)
    res = float(chk.map.resolution)
    h, max_step = 0.5 * res, 0.25 * res
    eye = np.eye(3)
    for _ in range(int(sweeps)):
        inner = pts[1:-1]
        c = chk.clearance(inner)
        low = np.flatnonzero(c < need)
        if len(low) == 0:
            break
        q = inner[low]
        grad = np.stack([chk.clearance(q + h * eye[d]) - chk.clearance(q - h * eye[d])
                         for d in range(3)], axis=1) / (2 * h)
        norm = np.linalg.norm(grad, axis=1)
        ok = norm > 1e-6  # on a ridge of the clearance (a door's middle): stay
        if not ok.any():
            break
        step = np.minimum(need - c[low], max_step)[:, None] * grad / np.where(ok, norm, 1)[:, None]
        cand = q + np.where(ok[:, None], step, 0.0)
        idx = low[ok] + 1  # indices into pts
        new = pts.copy()
        new[idx] = cand[ok]
        # keep a move only where both of its segments stay free with the neighbours' moves;
        # undo the failures until every segment is free (each undo only restores old points)
        moved = np.zeros(len(pts), bool)
        moved[idx] = True
        while True:
            free = _checked(chk, new[:-1], new[1:], count=False)
            bad = ~free
            if not bad.any():
                break
            undo = np.zeros(len(pts), bool)
            undo[:-1] |= bad & moved[:-1]
            undo[1:] |= bad & moved[1:]
            if not undo.any():  # pragma: no cover - only moved points change segments
                raise UnsafePathError("add_clearance: a segment of unmoved points fails (bug)")
            new[undo] = pts[undo]
            moved &= ~undo
        if not moved.any():
            break
        pts = new
    final = _checked(chk, pts[:-1], pts[1:], count=False)
    if not final.all():  # pragma: no cover - every sweep ends with all segments free
        raise UnsafePathError("add_clearance produced a segment that does not re-verify (bug)")
    return pts
