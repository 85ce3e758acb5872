"""The setpoint schedule: a verified trajectory (take-off column, path, landing column) and
the rule that advances a position setpoint along it.

A position-only setpoint (PX4 ``type_mask`` 2552) is chased by PX4's position P loop, so the
vehicle lags the setpoint by about ``v / MPC_XY_P`` and cuts corners by a fraction of that lag.
Two rules keep the flown track near the path: the setpoint slows down before each corner
(a speed limit that falls with the turning angle, reached at a constant deceleration), and it
never runs more than ``lookahead`` metres of arc ahead of the vehicle's projection on the
path. Every setpoint is a point of the verified polyline (``Trajectory.point_at``); the study
over-sampled its path so that waypoint spacing set the speed, which is the same schedule
sampled at the setpoint rate.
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
    "resample",
    "polyline_distance",
    "polyline_distance_naive",
]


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
        """Whether ``p`` lies on the verified polyline (take-off column and path)."""
        return bool(polyline_distance(as_point(p, "point")[None], self.points)[0] <= tol)


def _turn_angles(points: np.ndarray) -> np.ndarray:
    """Turning angle at each interior vertex (0 straight on, pi reversing)."""
    d = np.diff(points, axis=0)
    n = np.linalg.norm(d, axis=1)
    d = d / np.where(n > 0, n, 1.0)[:, None]
    cos = np.clip(np.einsum("ij,ij->i", d[:-1], d[1:]), -1.0, 1.0)
    return np.arccos(cos)


def _drop_repeats(points: np.ndarray) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    return points[keep]


def build_trajectory(path: object, checker, *, takeoff: object, speed: float = 1.0,
                     corner_tolerance: float = 0.1, position_gain: float = 0.95,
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
        How far (metres) the vehicle may cut a corner: the speed limit at a vertex turning by
        theta is ``position_gain * corner_tolerance / sin(theta / 2)`` (at least 10 % of
        ``speed``).
    position_gain : float
        The autopilot's position P gain, 1/s (PX4 ``MPC_XY_P``, 0.95 by default).
    ground_clearance : float, optional
        Height above the take-off point below which the columns are not verified (the vehicle
        stands on the ground there). Default: the radius plus half a cell when the ground
        itself is blocked in the map, else 0 (the whole column is verified).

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

    def column(top: np.ndarray, what: str) -> np.ndarray:
        lo = max(t0[2], float(checker.map.bounds[0, 2]))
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
        return np.array([top[0], top[1], t0[2]])

    ground_at_start = column(p[0], "take-off")
    ground_at_goal = column(p[-1], "landing")
    pts = _drop_repeats(np.vstack([ground_at_start[None], p]))
    if len(pts) < 2:  # already at the goal, on the ground
        pts = np.vstack([pts, pts])
    path_start = len(pts) - len(_drop_repeats(p))
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    vs = np.full(len(pts), float(speed))
    if len(pts) > 2:
        # the vehicle trails the setpoint by about v / gain and cuts a corner of turning
        # angle theta by about that lag times sin(theta / 2): cap v so the cut stays ~tolerance
        half = np.sin(_turn_angles(pts) / 2.0)
        with np.errstate(divide="ignore"):
            vcap = np.where(half > 1e-9, position_gain * corner_tolerance / half, np.inf)
        vs[1:-1] = np.clip(vcap, 0.1 * speed, speed)
    vs[-1] = 0.0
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
    decel : float, deceleration used to slow before corners and the goal, m/s^2.
    lookahead : float, the setpoint stays at most this far (arc length) ahead of the vehicle.
    acceptance : float, the goal is reached when the vehicle is this close to it, metres.
    """

    def __init__(self, trajectory: Trajectory, *, speed: float = 1.0, decel: float = 0.5,
                 lookahead: float = 1.5, acceptance: float = 0.1) -> None:
        for name, v in (("speed", speed), ("decel", decel), ("lookahead", lookahead),
                        ("acceptance", acceptance)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be > 0, got {v!r}")
        self.trajectory = trajectory
        self.speed = float(speed)
        self.decel = float(decel)
        self.lookahead = float(lookahead)
        self.acceptance = float(acceptance)
        self.s = 0.0  # arc length of the setpoint
        self.s_vehicle = 0.0  # arc length of the vehicle's projection

    @property
    def setpoint(self) -> np.ndarray:
        return self.trajectory.point_at(self.s)

    @property
    def at_end(self) -> bool:
        return self.s >= self.trajectory.length

    def reached(self, position: np.ndarray) -> bool:
        """Whether the setpoint is at the goal and the vehicle within the acceptance radius."""
        return self.at_end and float(np.linalg.norm(position - self.trajectory.goal)) \
            <= self.acceptance

    def step(self, position: object, dt: float) -> np.ndarray:
        """Advance by ``dt`` seconds (vehicle clock) given the vehicle's world position."""
        tr = self.trajectory
        pos = as_point(position, "position")
        self.s_vehicle = tr.project(pos, max(self.s - self.lookahead - 1.0, 0.0), self.s)
        v = tr.speed_limit(self.s, self.speed, self.decel)
        # a small floor keeps the setpoint creeping when a vertex limit is ~0 (the goal)
        ds = max(v, 0.05 * self.speed) * max(float(dt), 0.0)
        # never backwards: a vehicle that fell behind gets a setpoint that waits for it
        self.s = max(self.s, min(self.s + ds, self.s_vehicle + self.lookahead, tr.length))
        return self.setpoint
