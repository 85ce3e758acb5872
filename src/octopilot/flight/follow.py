"""The setpoint schedule: a verified trajectory (take-off column, path, landing column) and
the rule that advances a setpoint along it.

Each setpoint is a position on the verified polyline (``Trajectory.point_at``) and a velocity
feed-forward (PX4 adds it to its position P loop's output: ``vel_sp = vel_ff + MPC_XY_P *
(pos_sp - pos)``). Without the feed-forward the vehicle trails a moving setpoint by about
``v / MPC_XY_P`` (1 m at 1 m/s) and cuts every bend by a fraction of that.

The setpoint's speed follows a schedule: cruise ``speed``, at most ``accel`` up and ``decel``
down, slowing before each corner to a limit set by :func:`corner_speed_limits`. PX4's velocity
loop is close to a first-order lag (time constant ``tau = 1 / MPC_XY_VEL_P_ACC`` horizontally,
``1 / MPC_Z_VEL_P_ACC`` vertically), so the feed-forward is that lag's inverse applied to the
schedule, ``v + tau * dv/dt`` (:attr:`SetpointFollower.velocity`): it brakes as the setpoint
starts braking instead of ``tau`` later, and it turns in the ``tau`` before the setpoint
reaches a vertex. Sending the setpoint's plain velocity instead left the vehicle up to 0.3 m
ahead of a braking setpoint and overshooting the corners (measured against ``octopilot sim``).
The setpoint itself never leaves the polyline and never runs more than ``lookahead`` metres of
arc ahead of the vehicle's projection on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validate import as_point, as_points
from ..errors import FlightError, InputError

__all__ = [
    "FlightPlanError",
    "Trajectory",
    "SetpointFollower",
    "build_trajectory",
    "corner_speed_limits",
    "resample",
    "polyline_distance",
    "polyline_distance_naive",
]


#: PX4 v1.14 defaults of the velocity-loop time constants, s (1 / MPC_XY_VEL_P_ACC,
#: 1 / MPC_Z_VEL_P_ACC): the feed-forward lead, horizontal and vertical.
DEFAULT_VELOCITY_LAG = (1.0 / 1.8, 1.0 / 4.0)

# The corner rule's model, fitted against `octopilot sim` (PX4 default gains) on single
# corners of 30..150 degrees at 0.1..1 m/s and on arcs of radius 0.3 and 1 m: flying a corner
# at speed v with position and velocity feed-forward, the track leaves the polyline by about
# _CORNER_GAIN * tau * v * sin(theta) (tau the horizontal velocity lag, theta the turn; at least
# that of a right angle beyond 90 degrees), where theta is the largest change of direction
# within _CORNER_WINDOW * tau seconds of travel around the vertex, so a bend rounded into many
# short segments counts as one corner.
_CORNER_GAIN = 0.45
_CORNER_WINDOW = 1.8
# dv/dt of the schedule in the feed-forward is its mean over this fraction of the lag: the
# schedule alternates between braking curves and accelerating along chains of short segments,
# and tau * dv/dt of that chatter would swing the feed-forward by +-tau * accel; over a
# whole lag the mean smooths the braking onset (measured: 0.25 keeps both small)
_RATE_WINDOW = 0.25


class FlightPlanError(FlightError):
    """The path or its take-off or landing column cannot be flown safely (failed verification)."""


def resample(path: object, max_spacing: float) -> np.ndarray:
    """Arc-length over-sampling: insert evenly spaced points so no gap exceeds ``max_spacing``.

    Uses :func:`octopilot.postprocess.oversample` (every vertex kept, in order).

    Examples
    --------
    >>> resample([[0, 0, 0], [1, 0, 0]], 0.5)[:, 0].tolist()
    [0.0, 0.5, 1.0]
    """
    from ..postprocess import oversample

    return oversample(path, max_spacing)


def polyline_distance(points: object, polyline: object, *, chunk: int = 4096) -> np.ndarray:
    """Distance from each of ``points`` ``(n, 3)`` to the polyline ``(m, 3)`` (vectorised).

    Examples
    --------
    >>> polyline_distance([[0.5, 1.0, 0.0]], [[0, 0, 0], [1, 0, 0]]).tolist()
    [1.0]
    """
    p = as_points(points, "points")
    line = as_points(polyline, "polyline")
    if len(line) == 1:
        return np.linalg.norm(p - line[0], axis=1)
    a = line[:-1]
    ab = line[1:] - a
    ab2 = np.einsum("ij,ij->i", ab, ab)
    ab2 = np.where(ab2 > 0, ab2, 1.0)
    out = np.empty(len(p))
    # chunks bound the (n, m) temporaries for long tracks against long paths
    rows = max(1, chunk * 64 // max(len(a), 1))
    for i in range(0, len(p), rows):
        q = p[i:i + rows, None, :] - a[None, :, :]
        t = np.clip(np.einsum("nmj,mj->nm", q, ab) / ab2, 0.0, 1.0)
        d = q - t[..., None] * ab[None]
        out[i:i + rows] = np.sqrt(np.einsum("nmj,nmj->nm", d, d).min(axis=1))
    return out


def polyline_distance_naive(points: object, polyline: object) -> np.ndarray:
    """Plain-Python twin of :func:`polyline_distance` (reference for the tests)."""
    p = as_points(points, "points")
    line = as_points(polyline, "polyline")
    out = []
    for q in p:
        best = math.inf
        if len(line) == 1:
            best = float(np.linalg.norm(q - line[0]))
        for a, b in zip(line[:-1], line[1:], strict=True):
            ab = b - a
            L2 = float(ab @ ab)
            t = 0.0 if L2 == 0 else min(1.0, max(0.0, float((q - a) @ ab) / L2))
            best = min(best, float(np.linalg.norm(q - (a + t * ab))))
        out.append(best)
    return np.array(out)


@dataclass(frozen=True)
class Trajectory:
    """A verified polyline in the world frame (ENU) and its speed limits.

    Attributes
    ----------
    points : (m, 3) float64, vertices: take-off point on the ground, the path, its goal.
    arc : (m,) float64, arc length at each vertex (``arc[0] = 0``).
    vertex_speed : (m,) float64, speed limit at each vertex (m/s; 0 at the last one).
    path_start : int, index in ``points`` of the path's first waypoint (top of the take-off column).
    landing : (2, 3) float64, the verified landing column (goal, lowest verified point below it).
    radius : float, the vehicle radius the trajectory was verified for.
    """

    points: np.ndarray
    arc: np.ndarray
    vertex_speed: np.ndarray
    path_start: int
    landing: np.ndarray
    radius: float

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    @property
    def goal(self) -> np.ndarray:
        return self.points[-1]

    @property
    def verified_polyline(self) -> np.ndarray:
        """Every point the vehicle is meant to be near: trajectory plus landing column."""
        return np.vstack([self.points, self.landing[1:]])

    def point_at(self, s: float) -> np.ndarray:
        """The point at arc length ``s`` (clipped to ``[0, length]``)."""
        s = min(max(float(s), 0.0), self.length)
        i = int(np.searchsorted(self.arc, s, side="right")) - 1
        i = min(max(i, 0), len(self.points) - 2)
        seg = self.arc[i + 1] - self.arc[i]
        t = 0.0 if seg <= 0 else (s - self.arc[i]) / seg
        return self.points[i] + t * (self.points[i + 1] - self.points[i])

    def tangent(self, s: float) -> np.ndarray:
        """Unit direction of the segment at arc length ``s`` (the one leaving a vertex)."""
        s = min(max(float(s), 0.0), self.length)
        i = int(np.searchsorted(self.arc, s, side="right")) - 1
        i = min(max(i, 0), len(self.points) - 2)
        d = self.points[i + 1] - self.points[i]
        n = float(np.linalg.norm(d))
        return d / n if n > 0 else np.zeros(3)

    def speed_limit(self, s: float, speed: float, decel: float) -> float:
        """Largest setpoint speed at ``s`` that can still slow to every later vertex's limit."""
        ahead = self.arc > s
        if not ahead.any():
            return 0.0
        lim = np.sqrt(self.vertex_speed[ahead] ** 2 + 2.0 * decel * (self.arc[ahead] - s))
        return float(min(speed, lim.min()))

    def project(self, p: np.ndarray, s_lo: float, s_hi: float) -> float:
        """Arc length of the point of the trajectory within ``[s_lo, s_hi]`` nearest to ``p``."""
        lo = max(int(np.searchsorted(self.arc, s_lo, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(self.arc, s_hi, side="left")), len(self.points) - 1)
        best, best_s = math.inf, s_lo
        for i in range(lo, max(hi, lo + 1)):
            a, b = self.points[i], self.points[i + 1]
            ab = b - a
            L2 = float(ab @ ab)
            t = 0.0 if L2 == 0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
            d = float(np.linalg.norm(p - (a + t * ab)))
            s = self.arc[i] + t * math.sqrt(L2)
            s = min(max(s, s_lo), s_hi)
            if d < best:
                best, best_s = d, s
        return float(best_s)

    def contains(self, p: object, tol: float = 1e-6) -> bool:
        """Whether ``p`` lies on the verified polyline (take-off column, path, landing
        column)."""
        return bool(polyline_distance(as_point(p, "point")[None],
                                      self.verified_polyline)[0] <= tol)

    def chord_reach(self, s_from: float, s_to: float, tolerance: float) -> float:
        """The largest ``s`` in ``[s_from, s_to]`` such that the trajectory between
        ``s_from`` and ``s`` stays within ``tolerance`` of the straight chord joining its
        ends.

        A vehicle pulled towards a setpoint ahead of it flies roughly along that chord, so
        the setpoint may run ahead only as far as the chord does not cut a corner by more
        than ``tolerance`` (on a straight stretch: all the way).
        """
        if s_to <= s_from:
            return s_from
        a = self.point_at(s_from)
        i0 = int(np.searchsorted(self.arc, s_from, side="right"))  # first vertex beyond
        inner: list[np.ndarray] = []
        best = s_from
        for j in range(i0, len(self.points)):
            s_j = float(self.arc[j])
            if s_j >= s_to:
                break
            # try the chord to vertex j itself: every inner vertex must stay near it
            if inner and _max_chord_gap(a, self.points[j], inner) > tolerance:
                return self._chord_bisect(a, inner, best, s_j, tolerance)
            inner.append(self.points[j])
            best = s_j
        if not inner or _max_chord_gap(a, self.point_at(s_to), inner) <= tolerance:
            return float(s_to)
        return self._chord_bisect(a, inner, best, s_to, tolerance)

    def _chord_bisect(self, a: np.ndarray, inner: list[np.ndarray], lo: float, hi: float,
                      tolerance: float) -> float:
        """Bisect for the chord end between ``lo`` (fits) and ``hi`` (does not)."""
        for _ in range(20):
            if hi - lo < 1e-3:
                break
            mid = 0.5 * (lo + hi)
            if _max_chord_gap(a, self.point_at(mid), inner) <= tolerance:
                lo = mid
            else:
                hi = mid
        return float(lo)


def _max_chord_gap(a: np.ndarray, b: np.ndarray, inner: list[np.ndarray]) -> float:
    """Largest distance of the points ``inner`` from the segment ``a -> b``."""
    ab = b - a
    L2 = float(ab @ ab)
    worst = 0.0
    for q in inner:
        t = 0.0 if L2 == 0 else min(1.0, max(0.0, float((q - a) @ ab) / L2))
        worst = max(worst, float(np.linalg.norm(q - (a + t * ab))))
    return worst


def _unit_directions(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=0)
    n = np.linalg.norm(d, axis=1)
    return d / np.where(n > 0, n, 1.0)[:, None]


def _window_turn(u: np.ndarray, arc: np.ndarray, i: int, window: float) -> float:
    """Largest angle between two segment directions within ``window`` metres of arc around
    vertex ``i`` (``u`` the unit directions; grows with ``window``)."""
    half = 0.5 * window
    j = np.flatnonzero((arc[:-1] < arc[i] + half) & (arc[1:] > arc[i] - half))
    j = np.union1d(j, [i - 1, i])
    c = np.clip(u[j] @ u[j].T, -1.0, 1.0)
    return float(np.arccos(c.min()))


def corner_speed_limits(points: object, speed: float, tolerance: float, *,
                        velocity_lag: float = DEFAULT_VELOCITY_LAG[0]) -> np.ndarray:
    """Speed limit at each vertex of a polyline so the track stays within ``tolerance``.

    The limit at vertex ``i`` is the largest ``v <= speed`` with ``_CORNER_GAIN * tau * v *
    sin(theta) <= tolerance`` (``sin`` taken as 1 beyond 90 degrees), ``tau`` the autopilot's
    horizontal velocity lag and ``theta`` the largest change of direction within ``v *
    _CORNER_WINDOW * tau`` metres of arc around the vertex (found by bisection: ``theta``
    grows with the window). The ends get ``speed`` and 0.

    Parameters
    ----------
    points : (m, 3) float, polyline vertices without repeats.
    speed : float, cruise speed, m/s.
    tolerance : float, metres the track may leave the polyline at a corner.
    velocity_lag : float, seconds, ``1 / MPC_XY_VEL_P_ACC`` (PX4 default 1 / 1.8).

    Examples
    --------
    >>> v = corner_speed_limits([[0, 0, 1], [2, 0, 1], [2, 2, 1]], 1.0, 0.05)
    >>> v.round(2).tolist()  # a right angle: 0.05 / (0.45 * 0.556 * 1)
    [1.0, 0.2, 0.0]
    """
    p = as_points(points, "points")
    for name, val in (("speed", speed), ("tolerance", tolerance),
                      ("velocity_lag", velocity_lag)):
        if not (val > 0 and math.isfinite(val)):
            raise InputError(f"{name} must be > 0, got {val!r}")
    vs = np.full(len(p), float(speed))
    if len(p) > 2:
        u = _unit_directions(p)
        arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))
        gain = _CORNER_GAIN * velocity_lag

        def fits(i: int, v: float) -> bool:
            theta = _window_turn(u, arc, i, v * _CORNER_WINDOW * velocity_lag)
            return gain * v * (math.sin(theta) if theta < math.pi / 2 else 1.0) <= tolerance

        for i in range(1, len(p) - 1):
            if fits(i, speed):
                continue
            lo, hi = 0.0, float(speed)
            while hi - lo > 1e-4 * speed:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if fits(i, mid) else (lo, mid)
            vs[i] = lo
    vs[-1] = 0.0
    return vs


def _drop_repeats(points: np.ndarray) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    return points[keep]


def build_trajectory(path: object, checker, *, takeoff: object, speed: float = 1.0,
                     corner_tolerance: float = 0.04,
                     velocity_lag: float = DEFAULT_VELOCITY_LAG[0],
                     ground_clearance: float | None = None
                     ) -> Trajectory:
    """Verify ``path`` and the vertical take-off and landing columns; return the schedule.

    Parameters
    ----------
    path : (n, 3) float, world ENU waypoints, n >= 2 (n = 1 is a hover point).
    checker : CollisionChecker
        Map and vehicle radius to verify against (queries not counted).
    takeoff : (3,) float
        Ground point the vehicle takes off from; must lie directly below the path's start.
    speed : float
        Commanded cruise speed, m/s (speed limits at the vertices derive from it).
    corner_tolerance : float
        How far (metres) the vehicle may leave the path at a corner: sets the speed limit at
        each vertex (:func:`corner_speed_limits`).
    velocity_lag : float
        The autopilot's horizontal velocity-loop time constant, s (PX4 ``1 /
        MPC_XY_VEL_P_ACC``, 1 / 1.8 by default).
    ground_clearance : float, optional
        Height above the column's bottom (the take-off point; below the goal, the top of the
        highest blocked cell under it, or the ground plane z = 0 if higher) below which
        the columns are not verified (the vehicle stands there). Default: the radius plus half
        a cell when the bottom itself is blocked in the map, else 0 (the whole column is
        verified).

    Raises
    ------
    FlightPlanError
        A path segment or a column is not collision-free for the checker's radius.
    """
    p = as_points(path, "path")
    t0 = as_point(takeoff, "takeoff")
    if not (speed > 0 and math.isfinite(speed)):
        raise InputError(f"speed must be > 0 m/s, got {speed!r}")
    r = float(checker.radius)
    if math.hypot(*(p[0, :2] - t0[:2])) > 1e-6:
        raise FlightPlanError(
            f"the take-off point {t0.round(3).tolist()} is not below the path start "
            f"{p[0].round(3).tolist()}")
    if t0[2] > p[0, 2] + 1e-9:
        raise FlightPlanError(
            f"the path starts at z {p[0, 2]:g}, below the take-off point's z {t0[2]:g}")
    ok = checker.segments_free(p[:-1], p[1:], count=False) if len(p) > 1 else \
        np.array([checker.point_free(p[0], count=False)])
    if not ok.all():
        i = int(np.argmin(ok))
        raise FlightPlanError(
            f"path segment {i} ({p[i].round(3).tolist()} -> "
            f"{p[min(i + 1, len(p) - 1)].round(3).tolist()}) is not collision-free for radius "
            f"{r:g} m; refusing to fly it")

    def column(top: np.ndarray, what: str, ground: float) -> np.ndarray:
        lo = max(ground, float(checker.map.bounds[0, 2]))
        gc = ground_clearance
        if gc is None:
            # half a cell above the radius: the segment check is a quarter cell over-cautious
            gc = 0.0 if checker.point_free([top[0], top[1], lo], count=False) else \
                r + 0.5 * float(checker.map.resolution)
        z_lo = min(lo + gc, top[2])
        bottom = np.array([top[0], top[1], z_lo])
        if z_lo < top[2] and not checker.segment_free(bottom, top, count=False):
            c = float(checker.clearance(np.linspace(bottom, top, 50)).min())
            raise FlightPlanError(
                f"the vertical {what} column at x {top[0]:.3f}, y {top[1]:.3f} from z "
                f"{z_lo:.3f} to {top[2]:.3f} is not clear for radius {r:g} m "
                f"(clearance down to {c:.3f} m)")
        return np.array([top[0], top[1], ground])

    ground_at_start = column(p[0], "take-off", float(t0[2]))
    # the vehicle lands on what is below the goal: an obstacle's top (a pillar, a shelf) or
    # the ground plane, as `octopilot sim --map` puts it down
    from ._model import GROUND_Z, support_height_py

    ground_at_goal = column(p[-1], "landing", support_height_py(
        checker.map, p[-1, 0], p[-1, 1], p[-1, 2], min(GROUND_Z, float(t0[2]))))
    pts = _drop_repeats(np.vstack([ground_at_start[None], p]))
    if len(pts) < 2:  # already at the goal, on the ground
        pts = np.vstack([pts, pts])
    path_start = len(pts) - len(_drop_repeats(p))
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    vs = corner_speed_limits(pts, speed, corner_tolerance, velocity_lag=velocity_lag)
    landing = np.vstack([p[-1], ground_at_goal])
    for a in (pts, arc, vs, landing):
        a.setflags(write=False)
    return Trajectory(points=pts, arc=arc, vertex_speed=vs, path_start=path_start,
                      landing=landing, radius=r)


class SetpointFollower:
    """Advance a setpoint along a :class:`Trajectory` (a state machine fed vehicle positions).

    Parameters
    ----------
    trajectory : Trajectory
    speed : float, cruise speed of the setpoint, m/s.
    accel, decel : float, m/s^2, how fast the setpoint speeds up, and slows before corners
        and the goal.
    lookahead : float, the setpoint stays at most this far (arc length) ahead of the vehicle.
    acceptance, settle_speed : float, m and m/s: the goal is reached when the vehicle is this
        close to it and, when its velocity is known, this slow (the landing holds where the
        vehicle is when it begins, so a vehicle still moving would land off the goal).
    velocity_lag : (2,) float, seconds, the autopilot's velocity-loop time constants
        (horizontal, vertical): how far ahead the feed-forward looks (PX4 ``1 /
        MPC_XY_VEL_P_ACC``, ``1 / MPC_Z_VEL_P_ACC``; 0 gives the setpoint's own velocity).
    chord_tolerance : float, metres, or None
        The setpoint runs ahead of the vehicle only as far as the straight line between them
        stays this close to the trajectory (:meth:`Trajectory.chord_reach`): a vehicle that
        lags (PX4's take-off ramp, drag) is led round a corner, not across it. None: only the
        ``lookahead`` limit.

    Examples
    --------
    >>> import numpy as np
    >>> from octopilot.collision import CollisionChecker
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([], resolution=0.1, bounds=[-1, 3, -1, 1, 0, 2])
    >>> tr = build_trajectory([[0, 0, 1], [2, 0, 1]], CollisionChecker(m, 0.2), takeoff=[0, 0, 0])
    >>> f = SetpointFollower(tr)
    >>> for _ in range(20):  # 1 s while the vehicle keeps up
    ...     sp = f.step(f.setpoint, 0.05)
    >>> sp.round(2).tolist(), f.velocity.round(2).tolist()  # climbing, braking for the corner
    ([0.0, 0.0, 0.53], [0.0, 0.0, 0.75])
    """

    def __init__(self, trajectory: Trajectory, *, speed: float = 1.0, accel: float = 1.0,
                 decel: float = 1.0, lookahead: float = 1.5, acceptance: float = 0.05,
                 settle_speed: float = 0.05,
                 velocity_lag: tuple[float, float] = DEFAULT_VELOCITY_LAG,
                 chord_tolerance: float | None = 0.05) -> None:
        for name, v in (("speed", speed), ("accel", accel), ("decel", decel),
                        ("lookahead", lookahead), ("acceptance", acceptance),
                        ("settle_speed", settle_speed)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be > 0, got {v!r}")
        lag = tuple(float(x) for x in velocity_lag)
        if len(lag) != 2 or not all(x >= 0 and math.isfinite(x) for x in lag):
            raise InputError(f"velocity_lag must be two seconds >= 0, got {velocity_lag!r}")
        self.trajectory = trajectory
        self.speed = float(speed)
        self.accel = float(accel)
        self.decel = float(decel)
        self.lookahead = float(lookahead)
        self.acceptance = float(acceptance)
        self.settle_speed = float(settle_speed)
        self.velocity_lag = lag
        if chord_tolerance is not None and not (chord_tolerance > 0 and
                                                math.isfinite(chord_tolerance)):
            raise InputError(f"chord_tolerance must be > 0 m or None, got {chord_tolerance!r}")
        self.chord_tolerance = chord_tolerance
        self.s = 0.0  # arc length of the setpoint
        self.v = 0.0  # speed of the setpoint along the trajectory, m/s
        self.s_vehicle = 0.0  # arc length of the vehicle's projection
        self._held = False  # the last step was stopped by the lookahead (vehicle behind)

    @property
    def setpoint(self) -> np.ndarray:
        return self.trajectory.point_at(self.s)

    @property
    def at_end(self) -> bool:
        return self.s >= self.trajectory.length

    def reached(self, position: np.ndarray, velocity: np.ndarray | None = None) -> bool:
        """Whether the setpoint is at the goal and the vehicle within the acceptance radius
        (and, given its velocity, slower than ``settle_speed``)."""
        return self.at_end and float(np.linalg.norm(position - self.trajectory.goal)) \
            <= self.acceptance and \
            (velocity is None or float(np.linalg.norm(velocity)) <= self.settle_speed)

    def _next_speed(self, s: float, v: float, dt: float) -> float:
        """The schedule: accelerate at ``accel`` towards the speed limit at ``s``."""
        if s >= self.trajectory.length:
            return 0.0
        lim = self.trajectory.speed_limit(s, self.speed, self.decel)
        # a small floor keeps the setpoint creeping where the limit is ~0 (at the goal)
        return max(min(lim, v + self.accel * dt), 0.01 * self.speed)

    def _speed_rate(self, window: float, steps: int = 8) -> float:
        """Mean dv/dt of the schedule over the next ``window`` seconds (until the goal, if
        it comes first): -decel on a braking curve, up to +accel below the limit."""
        s, v = self.s, self.v
        h = window / steps
        for k in range(1, steps + 1):
            v = self._next_speed(s, v, h)
            s += v * h
            if s >= self.trajectory.length:
                return max(-self.v / (k * h), -self.decel)
        return min(max((v - self.v) / window, -self.decel), self.accel)

    def _turns(self, horizon: float, steps: int = 8) -> np.ndarray:
        """Sum of the velocity jumps ``v (u_out - u_in)`` at the vertices the schedule
        crosses within ``horizon`` seconds (the goal excluded: the speed is 0 there)."""
        tr = self.trajectory
        out = np.zeros(3)
        s, v = self.s, self.v
        i = int(np.searchsorted(tr.arc, s, side="right")) - 1  # segment of s
        h = horizon / steps
        for _ in range(steps if horizon > 0 else 0):
            v = self._next_speed(s, v, h)
            s = min(s + v * h, tr.length)
            while i + 2 < len(tr.points) and tr.arc[i + 1] <= s:
                out += v * (tr.tangent(tr.arc[i + 1]) - tr.tangent(tr.arc[i]))
                i += 1
        return out

    @property
    def velocity(self) -> np.ndarray:
        """The velocity feed-forward, world ENU m/s.

        The inverse of a first-order velocity lag ``tau``: ``v + tau * dv/dt`` along the
        current segment, plus each vertex's velocity jump ``v (u_out - u_in)`` spread over
        the ``tau`` before the schedule reaches it (so the feed-forward turns a little before
        the setpoint does). Horizontal and vertical components each use their own lag. It is
        the setpoint's own velocity while the setpoint waits for the vehicle, 0 at the goal.
        """
        tr = self.trajectory
        if self.at_end:
            return np.zeros(3)
        u = tr.tangent(self.s)
        if self._held:
            return self.v * u
        out = np.empty(3)
        for axes, tau in ((slice(0, 2), self.velocity_lag[0]), (slice(2, 3), self.velocity_lag[1])):
            rate = self._speed_rate(_RATE_WINDOW * tau) if tau > 0 else 0.0
            out[axes] = ((self.v + tau * rate) * u + self._turns(tau))[axes]
        return out

    def step(self, position: object, dt: float) -> np.ndarray:
        """Advance by ``dt`` seconds (vehicle clock) given the vehicle's world position."""
        tr = self.trajectory
        pos = as_point(position, "position")
        dt = max(float(dt), 0.0)
        self.s_vehicle = tr.project(pos, max(self.s - self.lookahead - 1.0, 0.0), self.s)
        v = self._next_speed(self.s, self.v, dt)
        ahead = min(self.s + v * dt, tr.length)
        reach = self.s_vehicle + self.lookahead
        if self.chord_tolerance is not None:
            reach = tr.chord_reach(self.s_vehicle, min(reach, ahead), self.chord_tolerance)
        # never backwards: a vehicle that fell behind gets a setpoint that waits for it
        s_new = max(self.s, min(ahead, reach))
        self._held = s_new < ahead - 1e-12
        if dt > 0:
            self.v = 0.0 if s_new >= tr.length else (s_new - self.s) / dt
        self.s = s_new
        return self.setpoint
