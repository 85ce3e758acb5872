"""Point-mass multirotor with PX4's cascaded position/velocity P loops (internal to the sim).

The controller is PX4's ``PositionControl`` (``src/modules/mc_pos_control/PositionControl/
PositionControl.cpp``, v1.14) without the integral and derivative terms: a setpoint is a
position, a velocity and an acceleration, each axis of each possibly NaN ("not set"), and

- ``_positionControl``: ``vel_sp = vel_ff + MPC_XY_P * (pos_sp - pos)`` per axis
  (``ControlMath::addIfNotNan``: a NaN feed-forward takes the P term alone, a NaN position
  leaves the velocity setpoint alone); the horizontal part is limited to ``MPC_XY_VEL_MAX``
  giving the P term priority over the feed-forward (``ControlMath::constrainXY``), the
  vertical part to ``MPC_Z_VEL_MAX_UP`` / ``MPC_Z_VEL_MAX_DN``;
- ``_velocityControl``: ``acc_sp = acc_ff + MPC_XY_VEL_P_ACC * (vel_sp - vel)``, the same way;
- ``_inputValid``: every axis needs a position, velocity or acceleration setpoint, and x and
  y come in pairs; otherwise PX4's ``generateFailsafeSetpoint`` stops the vehicle (zero
  velocity setpoint, "Failsafe: stop and wait").

The tilt limit is modelled as a bound on the horizontal acceleration (``acc_hor_max``).

Contact with a map (world ENU, for ``octopilot sim --map`` and the flight's own checks): the
vehicle stands on the *support surface* below it, the top of the highest blocked cell of its
column at or below it, or the ground plane where that is higher (:func:`support_height_nb`);
its ball of radius ``r`` is in *collision* when the exact clearance is below ``r``, except for
the contact from below with that surface while standing, landing or taking off (less than
``r`` above it, and the surface the nearest blocked cell): :func:`in_collision`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .._validate import as_points
from ..collision import clearance_nb

__all__ = ["MulticopterParams", "MulticopterModel", "constrain_xy", "setpoint_valid",
           "GROUND_Z", "CONTACT_TOL", "support_height_nb", "support_height_py",
           "support_heights", "contact_nb", "in_collision", "airborne"]

#: world z of the ground plane: the floor wherever a map holds no blocked cell below the
#: vehicle (the study's maps have no floor cells)
GROUND_Z = 0.0
#: metres: a point this little below a cell's top face still stands on it (rounding of the
#: ENU <-> NED round trip), and the support surface counts as the nearest blocked cell when
#: the clearance is within this of the height above it
CONTACT_TOL = 1e-6

_NAN3 = np.full(3, np.nan)
_ZERO3 = np.zeros(3)


@dataclass(frozen=True)
class MulticopterParams:
    """Control and limit figures of the simulated multirotor, named after PX4's parameters.

    Defaults are PX4 v1.14's multicopter defaults, so the sim lags behind a moving position
    setpoint the way a PX4 vehicle does (about ``v / xy_p`` metres without feed-forward).
    """

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    xy_vel_max: float = 12.0  # MPC_XY_VEL_MAX, m/s
    z_vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: float = 1.5  # MPC_Z_VEL_MAX_DN, m/s
    acc_hor_max: float = 5.0  # MPC_ACC_HOR_MAX, m/s^2
    acc_up_max: float = 4.0  # MPC_ACC_UP_MAX, m/s^2
    acc_down_max: float = 3.0  # MPC_ACC_DOWN_MAX, m/s^2
    land_speed: float = 0.7  # MPC_LAND_SPEED, m/s
    yaw_rate_max: float = math.radians(60.0)  # MPC_YAWRAUTO_MAX, rad/s


def constrain_xy(v0: np.ndarray, v1: np.ndarray, vmax: float) -> np.ndarray:
    """``v0 + v1`` limited to length ``vmax``, keeping as much of ``v0`` as fits first.

    PX4's ``ControlMath::constrainXY`` (the position P term ``v0`` has priority over the
    velocity feed-forward ``v1``).

    Examples
    --------
    >>> constrain_xy(np.array([3.0, 0.0]), np.array([0.0, 5.0]), 5.0).round(6).tolist()
    [3.0, 4.0]
    >>> constrain_xy(np.array([6.0, 0.0]), np.array([0.0, 1.0]), 5.0).tolist()
    [5.0, 0.0]
    """
    s = v0 + v1
    n0 = math.hypot(v0[0], v0[1])
    if math.hypot(s[0], s[1]) <= vmax:
        return s
    if n0 >= vmax:
        return v0 / n0 * vmax
    if math.hypot(v1[0] - v0[0], v1[1] - v0[1]) < 0.001:
        return v0 / n0 * vmax
    n1 = math.hypot(v1[0], v1[1])
    if n0 < 0.001:
        return v1 / n1 * vmax
    u1 = v1 / n1
    m = float(u1 @ v0)
    c = float(v0 @ v0) - vmax * vmax
    return v0 + u1 * (-m + math.sqrt(m * m - c))


def setpoint_valid(position: np.ndarray, velocity: np.ndarray,
                   acceleration: np.ndarray) -> bool:
    """PX4's ``PositionControl::_inputValid`` for a setpoint (NaN = not set)."""
    p, v, a = np.isfinite(position), np.isfinite(velocity), np.isfinite(acceleration)
    return bool((p | v | a).all() and p[0] == p[1] and v[0] == v[1] and a[0] == a[1])


def _add_if_not_nan(setpoint: np.ndarray, addition: np.ndarray) -> np.ndarray:
    """PX4's ``ControlMath::addIfNotNanVector3f``, on copies."""
    out = np.where(np.isnan(setpoint), addition, setpoint + addition)
    return np.where(np.isnan(addition) & ~np.isnan(setpoint), setpoint, out)


class MulticopterModel:
    """State (NED position, velocity, yaw) of one multirotor and its controller.

    ``step(dt, target, yaw_target, velocity=..., acceleration=...)`` integrates ``dt``
    seconds under the setpoint ``target`` (NED position), ``velocity`` (NED m/s, the
    feed-forward when ``target`` is set) and ``acceleration`` (NED m/s^2); NaN entries (or
    None) are not set, as in PX4's ``trajectory_setpoint``. The ground is the plane
    ``d = floor`` (0 unless the sim sets the support surface below the vehicle each step):
    the vehicle cannot go below it and stops on it.
    """

    def __init__(self, params: MulticopterParams | None = None) -> None:
        self.params = params or MulticopterParams()
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.floor = 0.0  # NED d of the surface below the vehicle
        self.setpoint_valid = True  # whether the last step's setpoint passed _inputValid

    def velocity_setpoint(self, target: np.ndarray, velocity: np.ndarray,
                          offset: np.ndarray = _ZERO3) -> np.ndarray:
        """PX4's ``_positionControl``: the velocity setpoint (NaN where not controlled), on
        the estimate ``pos + offset``."""
        p = self.params
        gain = np.array([p.xy_p, p.xy_p, p.z_p])
        vel_sp_position = (target - (self.pos + offset)) * gain
        vel_sp = _add_if_not_nan(velocity, vel_sp_position)
        vel_sp_position = np.nan_to_num(vel_sp_position, nan=0.0)
        vel_sp[:2] = constrain_xy(vel_sp_position[:2], (vel_sp - vel_sp_position)[:2],
                                  p.xy_vel_max)
        vel_sp[2] = min(max(vel_sp[2], -p.z_vel_max_up), p.z_vel_max_dn)
        return vel_sp

    def step(self, dt: float, target: object, yaw_target: float | None = None, *,
             velocity: object = None, acceleration: object = None,
             thrust: bool = True, offset: np.ndarray | None = None,
             offset_rate: np.ndarray | None = None) -> None:
        """One integration step; the controller sees the estimate ``pos + offset``, ``vel +
        offset_rate`` (the estimator's error; None: the truth)."""
        p = self.params
        off = _ZERO3 if offset is None else offset
        off_rate = _ZERO3 if offset_rate is None else offset_rate
        if not thrust:  # disarmed: sits where it is, falls if airborne
            acc = np.array([0.0, 0.0, 9.81]) - 0.5 * self.vel
        else:
            pos_sp = np.asarray(target, dtype=np.float64).reshape(3)
            vel_ff = _NAN3 if velocity is None else \
                np.asarray(velocity, dtype=np.float64).reshape(3)
            acc_ff = _NAN3 if acceleration is None else \
                np.asarray(acceleration, dtype=np.float64).reshape(3)
            self.setpoint_valid = setpoint_valid(pos_sp, vel_ff, acc_ff)
            if not self.setpoint_valid:  # generateFailsafeSetpoint: stop and wait
                pos_sp, vel_ff, acc_ff = _NAN3, _ZERO3, _NAN3
            vel_sp = self.velocity_setpoint(pos_sp, vel_ff, off)
            gain = np.array([p.xy_vel_p, p.xy_vel_p, p.z_vel_p])
            acc = _add_if_not_nan(acc_ff, (vel_sp - (self.vel + off_rate)) * gain)
            acc = np.nan_to_num(acc, nan=0.0)
            a = math.hypot(acc[0], acc[1])
            if a > p.acc_hor_max:
                acc[:2] *= p.acc_hor_max / a
            acc[2] = min(max(acc[2], -p.acc_up_max), p.acc_down_max)
            if self.pos[2] >= self.floor and acc[2] >= 0.0:
                acc[:2] = 0.0  # standing on the ground: no sideways taxiing before lift-off
            if yaw_target is not None and math.isfinite(yaw_target):
                dyaw = math.atan2(math.sin(yaw_target - self.yaw), math.cos(yaw_target - self.yaw))
                lim = p.yaw_rate_max * dt
                self.yaw += min(max(dyaw, -lim), lim)
                self.yaw = math.atan2(math.sin(self.yaw), math.cos(self.yaw))
        self.vel += acc * dt
        self.pos += self.vel * dt
        if self.pos[2] >= self.floor:  # on the ground: no sinking, no sliding
            self.pos[2] = self.floor
            if self.vel[2] > 0.0:
                self.vel[:] = 0.0

    @property
    def on_ground(self) -> bool:
        return self.pos[2] > self.floor - 0.05 and float(np.linalg.norm(self.vel)) < 0.2


# -- contact with a map (world ENU) ------------------------------------------------------------

@nb.njit(cache=True)
def support_height_nb(blocked, origin, res, x, y, z, ground):
    """World z of the surface a vehicle at (x, y, z) stands on or falls to: the top of the
    highest blocked cell of its column whose top is at or below ``z`` (to ``CONTACT_TOL``),
    or the plane ``ground`` if that is higher or the column holds none (or is off the grid).
    Scans the one column down from ``z``: at most the grid's height in cells."""
    nx, ny, nz = blocked.shape
    i = int(math.floor((x - origin[0]) / res))
    j = int(math.floor((y - origin[1]) / res))
    if i < 0 or j < 0 or i >= nx or j >= ny:
        return ground
    # cells 0..k have their top face at or below z
    k = min(int(math.floor((z + CONTACT_TOL - origin[2]) / res)), nz) - 1
    while k >= 0:
        if blocked[i, j, k]:
            top = origin[2] + (k + 1) * res
            return top if top > ground else ground
        k -= 1
    return ground


def support_height_py(occupancy, x: float, y: float, z: float, ground: float) -> float:
    """Plain twin of :func:`support_height_nb` on an :class:`~octopilot.occupancy.OccupancyMap`."""
    i, j = (int(v) for v in np.floor((np.array([x, y]) - occupancy.origin[:2])
                                     / occupancy.resolution))
    if not (0 <= i < occupancy.shape[0] and 0 <= j < occupancy.shape[1]):
        return float(ground)
    tops = occupancy.origin[2] + (np.flatnonzero(occupancy.blocked[i, j]) + 1.0) \
        * occupancy.resolution
    tops = tops[tops <= z + CONTACT_TOL]
    return float(max(tops.max(initial=-math.inf), ground))


@nb.njit(cache=True)
def _support_batch(blocked, origin, res, pts, ground):
    out = np.empty(pts.shape[0])
    for n in range(pts.shape[0]):
        out[n] = support_height_nb(blocked, origin, res, pts[n, 0], pts[n, 1], pts[n, 2], ground)
    return out


def support_heights(occupancy, points: object, ground: float = GROUND_Z) -> np.ndarray:
    """``(n,)`` world z of the support surface below each of ``points`` ``(n, 3)``."""
    p = np.ascontiguousarray(as_points(points), dtype=np.float64)
    return _support_batch(occupancy.blocked, np.ascontiguousarray(occupancy.origin,
                                                                  dtype=np.float64),
                          float(occupancy.resolution), p, float(ground))


@nb.njit(cache=True)
def contact_nb(geom, x, y, z, ground, cap):
    """``(support height, clearance)`` of the point (x, y, z) on a checker's ``geom``, in one
    call (what a physics step needs). The clearance is exact below ``cap``; off the grid it is
    0 when the map blocks the outside, else ``inf`` (so pad the grid by the radius)."""
    blocked, origin, res = geom.blocked, geom.origin, geom.res
    s = support_height_nb(blocked, origin, res, x, y, z, ground)
    nx, ny, nz = blocked.shape
    if not (origin[0] <= x <= origin[0] + nx * res and origin[1] <= y <= origin[1] + ny * res
            and origin[2] <= z <= origin[2] + nz * res):
        return s, (0.0 if geom.outside_blocked else math.inf)
    return s, clearance_nb(geom, x, y, z, cap)


def in_collision(height: object, clearance: object, radius: float) -> np.ndarray:
    """Whether a ball of ``radius`` at ``height`` above its support surface with
    ``clearance`` to the nearest blocked cube touches an obstacle (element-wise).

    Contact (clearance below the radius) counts unless it is the contact from below with the
    support surface: less than a radius above it, nothing nearer than it.

    Examples
    --------
    >>> in_collision([0.0, 0.2, 0.2, 1.0], [0.0, 0.2, 0.1, 0.3], 0.4).tolist()
    [False, False, True, True]
    """
    h = np.asarray(height, dtype=np.float64)
    d = np.asarray(clearance, dtype=np.float64)
    return (d < radius) & airborne(h, d, radius)


def airborne(height: object, clearance: object, radius: float) -> np.ndarray:
    """Whether the ball is clear of contact from below with its support surface: at least
    ``radius`` above it, or something other than it nearer (element-wise)."""
    h = np.asarray(height, dtype=np.float64)
    d = np.asarray(clearance, dtype=np.float64)
    return ~((h < radius) & (d >= h - CONTACT_TOL))
