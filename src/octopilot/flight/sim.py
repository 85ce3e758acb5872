"""A simulated PX4 multirotor that speaks MAVLink 2 over UDP like PX4 SITL's offboard link.

What it reproduces of PX4 (v1.14 defaults), because the Offboard client depends on it:

- UDP: binds local port 14580 and sends to 127.0.0.1:14540 (PX4 SITL's ``-u 14580 -o 14540``),
  and answers whichever address last sent to it.
- HEARTBEAT at 1 Hz from system 1, component 1: ``type`` 2 (quadrotor), ``autopilot`` 12
  (PX4), ``base_mode`` with CUSTOM_MODE_ENABLED and SAFETY_ARMED, ``custom_mode`` =
  ``(main << 16) | (sub << 24)``. It boots in Hold (AUTO.LOITER).
- Offboard: setpoints (``SET_POSITION_TARGET_LOCAL_NED``) count as a stream while they come
  faster than 2 Hz; they are decoded as PX4's ``mavlink_receiver`` does (each ignored field
  NaN; frame ``MAV_FRAME_LOCAL_NED``; a message that sets nothing, or sets an acceleration
  flagged as force, is dropped and does not count) and flown by PX4's position controller
  (:mod:`._model`): position only, position with velocity feed-forward, velocity, and
  acceleration feed-forward; OFFBOARD is accepted only after more than 1 s of such a stream
  (otherwise COMMAND_ACK 1, temporarily rejected), arming in OFFBOARD needs a live stream
  (else 1), and when setpoints stop for ``COM_OF_LOSS_T`` = 1 s in OFFBOARD the failsafe
  switches to Hold (no RC, so ``COM_OBL_RC_ACT`` = Position falls back to Hold).
- ``MAV_CMD_DO_SET_MODE`` (176), ``MAV_CMD_COMPONENT_ARM_DISARM`` (400, disarming in the air
  needs the force magic 21196), ``MAV_CMD_NAV_LAND`` (21, descends at ``MPC_LAND_SPEED``),
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` (511), ``MAV_CMD_REQUEST_MESSAGE`` (512); anything else
  gets ``MAV_RESULT_UNSUPPORTED`` (3). Every COMMAND_LONG gets a COMMAND_ACK.
- Landing: EXTENDED_SYS_STATE ``landed_state`` (1 on ground, 2 in air, 4 landing); auto-disarm
  ``COM_DISARM_LAND`` = 2 s after touchdown, and ``COM_DISARM_PRFLT`` = 10 s after arming
  without taking off.
- Parameters: PARAM_REQUEST_READ of a few parameters, integers bit-packed in the float field
  as PX4 does.

It is not PX4: there is no estimator and no mixer. Positions are exact, the vehicle is a
point mass under PX4's position/velocity P loops (:mod:`._model`). Sim time runs ``speedup``
times faster than wall time, every PX4 timer (rates, loss and disarm times) in sim time, as
PX4 SITL's lock-step does with ``PX4_SIM_SPEED_FACTOR``.

The world: without a map, the ground plane through the start point. With a :class:`SimWorld`
(``octopilot sim --map``) the vehicle lives in the map's world frame (ENU), its local NED
origin the point it started on: it stands and lands on the top of the occupied cells below it
(a pillar, a shelf) or the ground plane z = 0, and each physics step checks its ball against
the map with the exact clearance. Touching an obstacle while airborne (clearance below the
radius, other than the contact from below with the surface it lands on or takes off from) is
a crash, as Gazebo and PX4's failure detector would make it: STATUSTEXT "Collision at x,y,z:
clearance c m" (world ENU, severity critical), the vehicle stops dead and disarms, and falls.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validate import as_point, as_radius
from ..errors import FlightError, InputError
from ._model import (
    CONTACT_TOL,
    GROUND_Z,
    MulticopterModel,
    MulticopterParams,
    contact_nb,
    in_collision,
    support_height_py,
)
from .connection import _check_host, _check_port
from .frames import (
    HOLD_MODE,
    LAND_MODE,
    MAV_FRAME_LOCAL_NED,
    OFFBOARD_MODE,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    mode_name,
    px4_custom_mode,
)

__all__ = ["SimConfig", "SimVehicle", "SimWorld", "SimCollision", "SimProcess", "run_sim",
           "parse_address", "free_udp_port"]

# MAVLink enum values used here (common.xml)
_MAV_TYPE_QUADROTOR = 2
_MAV_AUTOPILOT_PX4 = 12
_FLAG_CUSTOM = 1
_FLAG_AUTO = 4
_FLAG_GUIDED = 8
_FLAG_STABILIZE = 16
_FLAG_ARMED = 128
_STATE_STANDBY, _STATE_ACTIVE = 3, 4
_SEVERITY_CRITICAL, _SEVERITY_WARNING, _SEVERITY_INFO = 2, 4, 6
_ACCEPTED, _TEMP_REJECTED, _DENIED, _UNSUPPORTED = 0, 1, 2, 3
_LANDED_ON_GROUND, _LANDED_IN_AIR, _LANDED_LANDING = 1, 2, 4
_CMD_NAV_LAND, _CMD_DO_SET_MODE, _CMD_ARM = 21, 176, 400
_CMD_SET_INTERVAL, _CMD_REQUEST_MESSAGE = 511, 512
_FORCE_MAGIC = 21196
_MSG_HEARTBEAT, _MSG_LOCAL_POSITION_NED, _MSG_EXTENDED_SYS_STATE = 0, 32, 245
_MSG_GPS_RAW_INT, _MSG_ESTIMATOR_STATUS, _MSG_HIL_STATE_QUATERNION = 24, 230, 115
_CMD_PREFLIGHT_STORAGE = 245
# ESTIMATOR_STATUS flags: attitude, velocity horiz/vert, position horiz rel/abs, vert abs
_EST_ATTITUDE_VELOCITY = 1 | 2 | 4
_EST_POSITION = 8 | 16 | 32
_MAV_FRAME_LOCAL_NED, _MAV_FRAME_LOCAL_FRD, _MAV_FRAME_BODY_FRD = 1, 20, 12
#: PX4 SIH's default boot point (SIH_LOC_LAT0, SIH_LOC_LON0, SIH_LOC_H0): the sim's truth
#: is geodetic about it, as SIH's is (a pose link takes its first pose, the vehicle standing
#: at its origin, as its reference)
SIH_REFERENCE = tuple(float(np.float32(v)) for v in (47.397742, 8.545594, 489.4))  # float32,
# as SIH reads its parameters
#: EKF2 parameters the sim knows: PX4's defaults (GPS), and what ``fly --vision`` sets
_EKF2_GPS = {"EKF2_EV_CTRL": 0, "EKF2_HGT_REF": 1, "EKF2_GPS_CTRL": 7, "EKF2_EV_DELAY": 0.0,
             "EKF2_EVP_NOISE": 0.1, "EKF2_EVV_NOISE": 0.1, "EKF2_ACC_NOISE": 0.35,
             "EKF2_GYR_NOISE": 0.015}
_EKF2_VISION = {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_EV_DELAY": 0.0,
                "EKF2_EVP_NOISE": 0.02, "EKF2_EVV_NOISE": 0.05, "EKF2_ACC_NOISE": 1.1,
                "EKF2_GYR_NOISE": 0.09}
_PARAM_INT32, _PARAM_REAL32 = 6, 9
_TYPEMASK_FORCE_SET, _TYPEMASK_YAW_IGNORE = 512, 1024  # POSITION_TARGET_TYPEMASK

_PHYSICS_DT = 1.0 / 250.0  # s of sim time per physics step
_MAX_CATCH_UP = 0.1  # s of sim time per loop wake-up


def parse_address(text: str, name: str, *, bind: bool = False) -> tuple[str, int]:
    """``"host:port"`` -> ``(host, port)``; raises :class:`InputError`.

    The host is an IPv4 address or a name that resolves to one; the port is 1..65535, or
    0..65535 for an address to ``bind`` (0: any free port).
    """
    s = str(text)
    host, sep, port = s.rpartition(":")
    if not sep or ":" in host:
        raise InputError(f"{name} must be HOST:PORT, got {s!r}")
    where = f"{name} {s!r}"
    return _check_host(host, where), _check_port(port, where, lowest=0 if bind else 1)


@dataclass(frozen=True)
class SimConfig:
    """Settings of one simulated vehicle (``octopilot sim`` options)."""

    bind: tuple[str, int] = ("0.0.0.0", 14580)
    target: tuple[str, int] = ("127.0.0.1", 14540)
    speedup: float = 1.0
    system_id: int = 1
    component_id: int = 1
    #: fault injection for tests and demos: refuse OFFBOARD / arming (COMMAND_ACK 1)
    reject_offboard: bool = False
    reject_arm: bool = False
    #: fault injection: stop sending LOCAL_POSITION_NED this many sim seconds after the first
    #: arming (an estimator failure in flight; HEARTBEAT and commands go on)
    drop_position_after: float | None = None
    params: MulticopterParams = field(default_factory=MulticopterParams)
    offboard_loss_timeout: float = 1.0  # COM_OF_LOSS_T, s
    disarm_land_delay: float = 2.0  # COM_DISARM_LAND, s
    disarm_preflight_delay: float = 10.0  # COM_DISARM_PRFLT, s
    # default rates (Hz, sim time) of PX4's "onboard" MAVLink profile for what we model
    position_rate: float = 30.0
    extended_state_rate: float = 5.0
    estimator_rate: float = 1.0
    gps_rate: float = 8.0
    #: the position estimate's model (:mod:`._estimator`): ``gps`` (PX4's default: a wandering
    #: estimate), ``vision`` (fused ODOMETRY poses, the feed ``fly --vision`` sends; none:
    #: no position), ``exact`` (the truth)
    nav: str = "gps"
    nav_seed: int | None = None
    #: where the ground truth goes (HIL_STATE_QUATERNION at 25 Hz, as PX4 SIH sends to
    #: 19410); None: nowhere
    truth_target: tuple[str, int] | None = ("127.0.0.1", 19410)
    truth_rate: float = 25.0

    def __post_init__(self) -> None:
        from ._estimator import NAV_MODELS

        if not (self.speedup > 0 and math.isfinite(self.speedup)) or self.speedup > 50:
            raise InputError(f"speedup must be in (0, 50], got {self.speedup!r}")
        if self.nav not in NAV_MODELS:
            raise InputError(f"nav must be one of {', '.join(NAV_MODELS)}, got {self.nav!r}")


class SimWorld:
    """The map a simulated vehicle flies in (world frame ENU) and the point it starts on.

    The vehicle's local NED origin is :attr:`start` (PX4's estimator origin: where it booted),
    so ``octopilot fly --origin`` must name that point; fly's default origin, the ground
    below the path start, is it when the sim starts on the ground there.

    Parameters
    ----------
    occupancy : OccupancyMap
        Blocked cells (occupied, and unknown ones when ``unknown="occupied"``) are solid.
    radius : float
        Metres, the vehicle's ball for collisions (:func:`~._model.in_collision`).
    start : (3,) float, optional
        World ENU point; the vehicle stands on the support surface below it (default (0, 0,
        0): the map's ground at the world origin). A point inside a blocked cell is refused.

    Attributes
    ----------
    start : (3,) float64, world ENU, on the support surface.
    ground : float, world z of the ground plane: ``min(0, z of the given start)``.
    checker : CollisionChecker on the map padded by the radius (cells within reach of the ball
        are all on the grid, so the clearance there is exact).

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 1)], resolution=0.1,
    ...                             bounds=[-1, 3, -2, 2, 0, 2])
    >>> w = SimWorld(m, 0.3, start=(1.5, 0, 2))
    >>> w.start.tolist()  # dropped onto the box's top
    [1.5, 0.0, 1.0]
    >>> [round(v, 6) for v in w.contact([0.8, 0.0, 0.5])]  # on the ground, 0.2 m from the box
    [0.0, 0.2]
    """

    def __init__(self, occupancy: Any, radius: float = 0.4, start: object = None) -> None:
        from ..collision import CollisionChecker
        from ..occupancy import OccupancyMap

        if not isinstance(occupancy, OccupancyMap):
            raise InputError(f"expected an OccupancyMap, got {type(occupancy).__name__}")
        self.radius = as_radius(radius, "vehicle radius")
        given = np.zeros(3) if start is None else as_point(start, "start")
        self.ground = min(GROUND_Z, float(given[2]))
        res = occupancy.resolution
        grid_lo = occupancy.origin
        grid_hi = occupancy.origin + np.array(occupancy.shape) * res
        pad = self.radius + 2.0 * res
        self.map = occupancy.cropped(np.stack([grid_lo - pad, grid_hi + pad]))
        self.checker = CollisionChecker(self.map, self.radius)
        ijk = np.floor((given + [0.0, 0.0, CONTACT_TOL] - self.map.origin) / res).astype(int)
        if np.all(ijk >= 0) and np.all(ijk < self.map.shape) and self.map.blocked[tuple(ijk)]:
            raise InputError(f"the start {given.round(3).tolist()} lies in an occupied cell of "
                             "the map; give a point on or above the ground")
        z = support_height_py(self.map, given[0], given[1], given[2], self.ground)
        self.start = np.array([given[0], given[1], z])
        self.start.setflags(write=False)
        self.contact(self.start)  # load (or compile) the kernel before the clock runs

    def to_world(self, ned: np.ndarray) -> np.ndarray:
        """World ENU of a local NED position (the local origin is :attr:`start`)."""
        s = self.start
        return np.array([s[0] + ned[1], s[1] + ned[0], s[2] - ned[2]])

    def contact(self, point: np.ndarray) -> tuple[float, float]:
        """``(world z of the support surface below point, clearance)``: one kernel call; the
        clearance is exact below the radius, a lower bound of at least the radius beyond."""
        s, d = contact_nb(self.checker.geom, float(point[0]), float(point[1]), float(point[2]),
                          self.ground, self.radius)
        return float(s), float(d)

    def __repr__(self) -> str:
        return (f"SimWorld(radius={self.radius:g}, start={self.start.round(3).tolist()}, "
                f"{self.map!r})")


@dataclass(frozen=True)
class SimCollision:
    """A collision the sim detected: sim time (s), world ENU position, clearance (m)."""

    t: float
    position: np.ndarray
    clearance: float


class SimVehicle:
    """One simulated vehicle bound to a UDP port; :meth:`run` serves until :meth:`stop`.

    ``world`` (a :class:`SimWorld`) gives it a map to stand on and collide with; ``report``
    is called with a line for each collision (the CLI prints it).
    """

    def __init__(self, config: SimConfig | None = None, *, world: SimWorld | None = None,
                 report: Callable[[str], None] | None = None) -> None:
        try:
            from pymavlink.dialects.v20 import common as mavlink2
        except ImportError:
            raise FlightError("the simulated vehicle needs pymavlink: "
                              "pip install 'octopilot[fly]'") from None

        self.cfg = cfg = config or SimConfig()
        self._ml = mavlink2
        self.mav = mavlink2.MAVLink(None, srcSystem=cfg.system_id, srcComponent=cfg.component_id)
        self._rx = self._new_parser()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(cfg.bind)
        except OSError as exc:
            self.sock.close()
            raise FlightError(f"sim cannot bind UDP {cfg.bind[0]}:{cfg.bind[1]}: {exc}") from None
        self.sock.setblocking(False)
        self.peer = cfg.target
        self.truth_sock: socket.socket | None = None
        self.truth_peer = cfg.truth_target
        if cfg.truth_target is not None:
            self.truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.truth_sock.bind((cfg.bind[0], 0))
            self.truth_sock.setblocking(False)
        from ._estimator import NAV_MODELS, EstimatorModel

        self.estimator = EstimatorModel(NAV_MODELS[cfg.nav], cfg.nav_seed)
        self._odom: tuple[float, np.ndarray, np.ndarray] | None = None  # t, NED pos, vel
        self.offset = np.zeros(3)  # estimate - truth, NED
        self.offset_rate = np.zeros(3)
        self._position_valid = cfg.nav != "vision"
        self.model = MulticopterModel(cfg.params)
        self.world = world
        self.report = report
        self.collision: SimCollision | None = None  # the last one
        self._crashed = False  # since arming
        self.custom_mode = HOLD_MODE
        self.armed = False
        self.landed = True
        self.airborne_since_arm = False
        self.t = 0.0  # sim time, s
        self._t_armed = 0.0
        self._t_first_arm: float | None = None
        self._t_touchdown: float | None = None
        self._ground_since: float | None = None
        self.hold_target = np.zeros(3)
        self.setpoint: np.ndarray | None = None  # NED position, NaN where not set
        self.setpoint_velocity = np.full(3, np.nan)  # NED m/s, NaN where not set
        self.setpoint_acceleration = np.full(3, np.nan)  # NED m/s^2, NaN where not set
        self.setpoint_yaw = math.nan
        self._sp_last = -math.inf
        self._sp_stream_start = -math.inf
        self._running = False
        self._intervals = {
            _MSG_HEARTBEAT: 1.0,
            _MSG_LOCAL_POSITION_NED: 1.0 / cfg.position_rate,
            _MSG_EXTENDED_SYS_STATE: 1.0 / cfg.extended_state_rate,
            _MSG_ESTIMATOR_STATUS: 1.0 / cfg.estimator_rate,
            _MSG_GPS_RAW_INT: 1.0 / cfg.gps_rate if cfg.nav == "gps" else math.inf,
            _MSG_HIL_STATE_QUATERNION: 1.0 / cfg.truth_rate,
        }
        self._default_intervals = dict(self._intervals)
        self._next_send = dict.fromkeys(self._intervals, 0.0)
        self._params = {
            "COM_OF_LOSS_T": (cfg.offboard_loss_timeout, _PARAM_REAL32),
            "COM_DISARM_LAND": (cfg.disarm_land_delay, _PARAM_REAL32),
            "COM_OBL_RC_ACT": (0, _PARAM_INT32),
            "MPC_XY_P": (cfg.params.xy_p, _PARAM_REAL32),
            "MPC_Z_P": (cfg.params.z_p, _PARAM_REAL32),
            "MPC_XY_VEL_P_ACC": (cfg.params.xy_vel_p, _PARAM_REAL32),
            "MPC_Z_VEL_P_ACC": (cfg.params.z_vel_p, _PARAM_REAL32),
            "MPC_XY_VEL_MAX": (cfg.params.xy_vel_max, _PARAM_REAL32),
            "MPC_LAND_SPEED": (cfg.params.land_speed, _PARAM_REAL32),
            "MAV_SYS_ID": (cfg.system_id, _PARAM_INT32),
            "SYS_AUTOSTART": (0, _PARAM_INT32),  # not SIH: fly leaves SIH's tuning alone
            "SYS_HITL": (0, _PARAM_INT32),
        }
        ekf2 = _EKF2_VISION if cfg.nav == "vision" else _EKF2_GPS
        for name, value in ekf2.items():
            self._params[name] = (value, _PARAM_INT32 if isinstance(value, int) else
                                  _PARAM_REAL32)

    def _new_parser(self):
        rx = self._ml.MAVLink(None)
        rx.robust_parsing = True
        return rx

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    # -- sending ------------------------------------------------------------------------
    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.peer)
        except OSError:
            pass  # nobody listening yet: UDP drops it, as PX4's link does

    def _heartbeat(self) -> None:
        # every modelled mode (Hold, Land, Offboard) is auto + guided + stabilised in PX4
        base = _FLAG_CUSTOM | _FLAG_AUTO | _FLAG_GUIDED | _FLAG_STABILIZE
        if self.armed:
            base |= _FLAG_ARMED
        status = _STATE_ACTIVE if self.armed else _STATE_STANDBY
        self._send(self.mav.heartbeat_encode(_MAV_TYPE_QUADROTOR, _MAV_AUTOPILOT_PX4, base,
                                             self.custom_mode, status))

    def _local_position(self) -> None:
        if self.cfg.drop_position_after is not None and self._t_first_arm is not None and \
                self.t >= self._t_first_arm + self.cfg.drop_position_after:
            return
        if not self._position_valid:  # PX4 sends LOCAL_POSITION_NED only while it is valid
            return
        p, v = self.model.pos + self.offset, self.model.vel + self.offset_rate
        self._send(self.mav.local_position_ned_encode(
            self._boot_ms(), float(p[0]), float(p[1]), float(p[2]),
            float(v[0]), float(v[1]), float(v[2])))

    def _estimator_status(self) -> None:
        m = self.estimator.model
        flags = _EST_ATTITUDE_VELOCITY | (_EST_POSITION if self._position_valid else 0)
        h, v = m.reported if self._position_valid else (math.inf, math.inf)
        self._send(self.mav.estimator_status_encode(
            int(self.t * 1e6), flags, 0.05, 0.03, 0.03, 0.05, 0.0, math.nan, float(h),
            float(v)))

    def _gps_raw(self) -> None:
        g = self.estimator.model.gps
        if g is None:
            return
        lat, lon, alt = self._geodetic(self.model.pos)
        self._send(self.mav.gps_raw_int_encode(
            int(self.t * 1e6), 3, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1e3)), g[0], g[1], 0, 0, 10, 0, g[2], g[3], 400, 0, 0))

    def _geodetic(self, ned: np.ndarray) -> tuple[float, float, float]:
        import pymap3d

        ref = SIH_REFERENCE
        lat, lon, alt = pymap3d.ned2geodetic(float(ned[0]), float(ned[1]), float(ned[2]),
                                             ref[0], ref[1], ref[2])
        return float(lat), float(lon), float(alt)

    def _truth(self) -> None:
        """HIL_STATE_QUATERNION of the true state on the truth link, as PX4 SIH sends it
        (``time_usec`` 0, lat/lon 1e-7 deg, alt mm, velocity cm/s)."""
        if self.truth_sock is None or self.truth_peer is None:
            return
        m = self.model
        lat, lon, alt = self._geodetic(m.pos)
        half = 0.5 * m.yaw
        q = [math.cos(half), 0.0, 0.0, math.sin(half)]
        msg = self.mav.hil_state_quaternion_encode(
            0, q, 0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1e3)), *(int(round(c * 100.0)) for c in m.vel), 0, 0, 0, 0, 0)
        try:
            self.truth_sock.sendto(msg.pack(self.mav), self.truth_peer)
        except OSError:
            pass

    def _extended_state(self) -> None:
        if self.landed:
            ls = _LANDED_ON_GROUND
        elif self.custom_mode == LAND_MODE:
            ls = _LANDED_LANDING
        else:
            ls = _LANDED_IN_AIR
        self._send(self.mav.extended_sys_state_encode(3, ls))  # 3 = VTOL state MC

    def _statustext(self, text: str, severity: int = _SEVERITY_WARNING) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent()))

    def _boot_ms(self) -> int:
        return int(self.t * 1000.0) & 0xFFFFFFFF

    # -- receiving ----------------------------------------------------------------------
    def _for_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.cfg.system_id) and tc in (0, self.cfg.component_id)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED" and self._for_me(msg):
            self._on_setpoint(msg)
        elif kind == "COMMAND_LONG" and self._for_me(msg):
            self._on_command(msg)
        elif kind == "PARAM_REQUEST_READ" and self._for_me(msg):
            self._on_param_request(msg)
        elif kind == "PARAM_SET" and self._for_me(msg):
            self._on_param_set(msg)
        elif kind == "ODOMETRY":
            self._on_odometry(msg)

    def _stream_alive(self) -> bool:
        return self.t - self._sp_last < self.cfg.offboard_loss_timeout

    def _stream_present(self) -> bool:  # faster than 2 Hz right now
        return self.t - self._sp_last < 0.5

    def _on_setpoint(self, msg) -> None:
        # PX4 v1.14 MavlinkReceiver::handle_message_set_position_target_local_ned: each field
        # whose POSITION_TARGET_TYPEMASK bit is set becomes NaN; a message with no position,
        # velocity or acceleration left ("invalid"), or with an acceleration flagged as force
        # ("force not supported"), is dropped before offboard_control_mode is published, so it
        # does not count as proof of life either. MAV_FRAME_BODY_NED, which PX4 also takes,
        # is not modelled: dropped here.
        if msg.coordinate_frame != MAV_FRAME_LOCAL_NED:
            return
        mask = int(msg.type_mask)

        def field(values: tuple[float, ...], first_bit: int) -> np.ndarray:
            return np.array([math.nan if mask >> (first_bit + i) & 1 else float(v)
                             for i, v in enumerate(values)])

        pos = field((msg.x, msg.y, msg.z), 0)
        vel = field((msg.vx, msg.vy, msg.vz), 3)
        acc = field((msg.afx, msg.afy, msg.afz), 6)
        has_acc = not np.isnan(acc).all()
        if has_acc and mask & _TYPEMASK_FORCE_SET:
            return
        if np.isnan(pos).all() and np.isnan(vel).all() and not has_acc:
            return
        if self.t - self._sp_last >= 0.5:  # slower than 2 Hz: a new stream begins
            self._sp_stream_start = self.t
        self._sp_last = self.t
        self.setpoint = pos
        self.setpoint_velocity = vel
        self.setpoint_acceleration = acc
        self.setpoint_yaw = float(msg.yaw) if not mask & _TYPEMASK_YAW_IGNORE else math.nan

    def _offboard_available(self) -> bool:
        return self._stream_present() and self.t - self._sp_stream_start > 1.0

    def _on_command(self, msg) -> None:
        cmd = msg.command
        if cmd == _CMD_DO_SET_MODE:
            self._ack(msg, cmd, self._set_mode(msg))
        elif cmd == _CMD_ARM:
            self._ack(msg, cmd, self._arm_disarm(msg))
        elif cmd == _CMD_NAV_LAND:
            if not self.armed:
                self._statustext("Land denied: vehicle not armed")
                self._ack(msg, cmd, _TEMP_REJECTED)
            else:
                self._enter(LAND_MODE)
                self._ack(msg, cmd, _ACCEPTED)
        elif cmd == _CMD_SET_INTERVAL:
            mid, us = int(msg.param1), float(msg.param2)
            if mid not in self._intervals:
                self._ack(msg, cmd, _UNSUPPORTED)
                return
            if us < 0:
                self._intervals[mid] = math.inf
            elif us == 0:  # default rate
                self._intervals[mid] = self._default_intervals[mid]
            else:
                self._intervals[mid] = us * 1e-6
            self._next_send[mid] = self.t
            self._ack(msg, cmd, _ACCEPTED)
        elif cmd == _CMD_REQUEST_MESSAGE:
            sender = self._senders().get(int(msg.param1))
            self._ack(msg, cmd, _ACCEPTED if sender else _UNSUPPORTED)
            if sender:
                sender()
        elif cmd == _CMD_PREFLIGHT_STORAGE:
            self._ack(msg, cmd, _ACCEPTED)  # nothing to keep across runs of the sim
        else:
            self._ack(msg, cmd, _UNSUPPORTED)

    def _senders(self) -> dict[int, Callable[[], None]]:
        return {_MSG_HEARTBEAT: self._heartbeat, _MSG_LOCAL_POSITION_NED: self._local_position,
                _MSG_EXTENDED_SYS_STATE: self._extended_state,
                _MSG_ESTIMATOR_STATUS: self._estimator_status, _MSG_GPS_RAW_INT: self._gps_raw,
                _MSG_HIL_STATE_QUATERNION: self._truth}

    def _set_mode(self, msg) -> int:
        if not int(msg.param1) & _FLAG_CUSTOM:
            self._statustext("Mode change denied: only custom modes")
            return _DENIED
        main, sub = int(msg.param2), int(msg.param3)
        if main == PX4_MAIN_OFFBOARD:
            if self.cfg.reject_offboard or not self._offboard_available() or \
                    not self._position_valid:
                self._statustext("Switching to Offboard is currently not available")
                return _TEMP_REJECTED
            self._enter(OFFBOARD_MODE)
            return _ACCEPTED
        if main == PX4_MAIN_AUTO and sub in (PX4_AUTO_LOITER, PX4_AUTO_LAND):
            self._enter(px4_custom_mode(main, sub))
            return _ACCEPTED
        self._statustext(f"Mode {mode_name(px4_custom_mode(main, sub))} not available")
        return _TEMP_REJECTED  # manual modes need RC, others are not modelled

    def _arm_disarm(self, msg) -> int:
        if float(msg.param1) >= 0.5:
            if self.armed:
                return _ACCEPTED
            if self.cfg.reject_arm:
                self._statustext("Arming denied: preflight checks failed")
                return _TEMP_REJECTED
            if not self._position_valid:
                self._statustext("Arming denied: Resolve system health failures first")
                return _TEMP_REJECTED
            if self.custom_mode == OFFBOARD_MODE and not self._stream_present():
                self._statustext("Arming denied: no offboard signal")
                return _TEMP_REJECTED
            self.armed = True
            if self._t_first_arm is None:
                self._t_first_arm = self.t
            self._crashed = False
            self.airborne_since_arm = False
            self._t_armed = self.t
            self._statustext("Armed by external command", _SEVERITY_INFO)
            return _ACCEPTED
        if not self.armed:
            return _ACCEPTED
        if not self.landed and int(msg.param2) != _FORCE_MAGIC:
            self._statustext("Disarming denied: not landed")
            return _TEMP_REJECTED
        self._disarm("external command")
        return _ACCEPTED

    def _on_odometry(self, msg) -> None:
        """A vision pose (what ``fly --vision`` forwards): in ``nav=vision`` the estimate."""
        if self.cfg.nav != "vision" or msg.frame_id not in (_MAV_FRAME_LOCAL_NED,
                                                            _MAV_FRAME_LOCAL_FRD):
            return
        pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        if not np.isfinite(pos).all():
            return
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        if not np.isfinite(v).all():
            v = np.zeros(3)
        elif msg.child_frame_id == _MAV_FRAME_BODY_FRD:
            from .pose import quat_rotate

            q = np.array(msg.q, dtype=np.float64)
            if np.isfinite(q).all() and abs(float(np.linalg.norm(q)) - 1.0) < 0.5:
                v = quat_rotate(q / np.linalg.norm(q), v)
        self._odom = (self.t, pos, v)

    def _on_param_set(self, msg) -> None:
        pid = msg.param_id
        if isinstance(pid, bytes):
            pid = pid.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if pid not in self._params:
            return  # PX4 stays silent for unknown names
        _, ptype = self._params[pid]
        if ptype == _PARAM_INT32:
            value: float | int = struct.unpack("<i", struct.pack("<f", float(msg.param_value)))[0]
        else:
            value = float(msg.param_value)
        self._params[pid] = (value, ptype)
        self._send_param(pid)

    def _send_param(self, pid: str) -> None:
        names = list(self._params)
        value, ptype = self._params[pid]
        if ptype == _PARAM_INT32:  # PX4 sends integers bit-packed in the float field
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            wire = float(value)
        self._send(self.mav.param_value_encode(pid.encode(), wire, ptype, len(names),
                                               names.index(pid)))

    def _on_param_request(self, msg) -> None:
        names = list(self._params)
        pid = msg.param_id
        if isinstance(pid, bytes):
            pid = pid.decode(errors="replace")
        pid = pid.rstrip("\x00")
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return
            pid = names[msg.param_index]
        if pid not in self._params:
            return  # PX4 stays silent for unknown names
        self._send_param(pid)

    # -- the vehicle --------------------------------------------------------------------
    def _enter(self, mode: int) -> None:
        if mode != self.custom_mode:
            self.hold_target = self.model.pos + self.offset  # where it believes it is
            self.custom_mode = mode
            self._statustext(f"Mode: {mode_name(mode)}", 6)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._t_touchdown = None
        self._statustext(f"Disarmed by {why}", 6)

    def _update_modes(self) -> None:
        if self.custom_mode == OFFBOARD_MODE and not self._stream_alive():
            self._statustext("Failsafe: offboard control lost, holding", 3)
            self._enter(HOLD_MODE)
        if not self.armed:
            return
        if self.landed and self.airborne_since_arm:
            if self._t_touchdown is None:
                self._t_touchdown = self.t
            elif self.t - self._t_touchdown >= self.cfg.disarm_land_delay:
                self._disarm("auto disarm on land")
        elif not self.airborne_since_arm and \
                self.t - self._t_armed >= self.cfg.disarm_preflight_delay:
            self._disarm("auto disarm, no takeoff")
        if self.armed and self.landed and self.custom_mode == LAND_MODE and \
                not self.airborne_since_arm:
            self._disarm("auto disarm on land")

    def _navigate(self, dt: float) -> None:
        """Step the estimator: the estimate's offset from the truth, and whether there is a
        position at all (``nav=vision``: a pose within VISION_LOSS)."""
        from ._estimator import VISION_LOSS

        est = self.estimator
        est.step(dt)
        m = self.model
        if self.cfg.nav != "vision":
            # no velocity error: PX4's velocity comes from the IMU and the GPS's Doppler, far
            # better than its position; the position error's own rate is seconds-slow
            self.offset, self.offset_rate = est.error, np.zeros(3)
            return
        odom = self._odom
        valid = odom is not None and self.t - odom[0] <= VISION_LOSS
        if not valid:
            if self._position_valid:
                self._statustext("Local position estimate invalid: no vision data", 3)
            self._position_valid = False
            return
        assert odom is not None
        self._position_valid = True
        pose = odom[1] + odom[2] * (self.t - odom[0])
        self.offset = pose + est.error - m.pos
        self.offset_rate = odom[2] - m.vel  # it flies on the fused velocity

    def _physics(self, dt: float) -> None:
        m = self.model
        self._navigate(dt)
        nav = {"offset": self.offset, "offset_rate": self.offset_rate}
        if self.armed and not self._position_valid and not self.landed and \
                self.custom_mode != LAND_MODE:
            self._statustext("Failsafe: no local position, descending", 2)
            self._enter(LAND_MODE)
        if not self.armed:
            m.step(dt, m.pos, thrust=False)
        elif not self._position_valid:  # PX4's descend failsafe: level, down, no position
            m.step(dt, [math.nan] * 3, velocity=[0.0, 0.0, m.params.land_speed],
                   offset=None, offset_rate=np.zeros(3))
        elif self.custom_mode == OFFBOARD_MODE and self.setpoint is not None:
            m.step(dt, self.setpoint, self.setpoint_yaw, velocity=self.setpoint_velocity,
                   acceleration=self.setpoint_acceleration, **nav)
        elif self.custom_mode == LAND_MODE:  # hold x, y; descend at MPC_LAND_SPEED
            m.step(dt, [self.hold_target[0], self.hold_target[1], math.nan],
                   velocity=[math.nan, math.nan, m.params.land_speed], **nav)
        else:  # Hold: where the mode was entered (on the ground: stays there)
            if self.landed:
                m.step(dt, m.pos)
            else:
                m.step(dt, self.hold_target, **nav)
        if self.world is not None:
            self._contact()
        # land detector: airborne at once when lifting off, landed after 0.5 s on the ground
        if m.pos[2] < m.floor - 0.05:
            if self.landed:
                self.landed = False
                self.airborne_since_arm = self.armed
                self._t_touchdown = None
            self._ground_since = None
        elif not self.landed and m.on_ground:
            if self._ground_since is None:
                self._ground_since = self.t
            elif self.t - self._ground_since >= 0.5:
                self.landed = True
                self._t_touchdown = self.t
        if not self.landed and self.armed:
            self.airborne_since_arm = True

    def _contact(self) -> None:
        """The map under and around the vehicle: the floor of the next step, and collisions."""
        w, m = self.world, self.model
        assert w is not None
        p = w.to_world(m.pos)
        support, d = w.contact(p)
        m.floor = float(w.start[2] - support)
        if d >= w.radius or self._crashed:
            return
        if not in_collision(p[2] - support, d, w.radius):
            return  # standing on, landing on or taking off from the surface below
        self._crashed = True
        self.collision = SimCollision(self.t, p, d)
        # rounded down: the first step inside the radius has a clearance just below it
        text = (f"Collision at {p[0]:.2f},{p[1]:.2f},{p[2]:.2f}: clearance "
                f"{math.floor(d * 1000.0) / 1000.0:.3f} m")
        self._statustext(text, _SEVERITY_CRITICAL)
        m.vel[:] = 0.0  # it hit something: stops dead, then falls
        if self.armed:
            self._disarm("collision")
        if self.report is not None:
            self.report(f"{text} (world ENU, radius {w.radius:g} m, sim time {self.t:.2f} s); "
                        "disarmed")

    def _emit(self) -> None:
        for mid, send in self._senders().items():
            if self.t >= self._next_send[mid]:
                send()
                # catch up without bursts after a stall: next slot from now
                self._next_send[mid] = max(self._next_send[mid] + self._intervals[mid], self.t)

    def _receive(self, timeout: float) -> None:
        socks = [self.sock] if self.truth_sock is None else [self.sock, self.truth_sock]
        r, _, _ = select.select(socks, [], [], max(timeout, 0.0))
        if not r:
            return
        if self.truth_sock is not None and self.truth_sock in r:
            self._receive_truth_link()
        if self.sock not in r:
            return
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                continue
            self.peer = addr  # PX4 answers whoever talks to it
            try:
                msgs = self._rx.parse_buffer(data) or []
            except self._ml.MAVError:
                msgs = []
            if self._rx.buf_len():
                # a UDP datagram holds whole packets: drop what a broken one left behind so
                # it cannot swallow the next datagram
                self._rx = self._new_parser()
            for msg in msgs:
                if msg.get_type() != "BAD_DATA":
                    self._handle(msg)

    def _receive_truth_link(self) -> None:
        """The truth link takes MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION, as
        SIH's does (the rate of the truth stream)."""
        assert self.truth_sock is not None
        while True:
            try:
                data, addr = self.truth_sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.truth_peer = addr
            rx = self._new_parser()
            try:
                msgs = rx.parse_buffer(data) or []
            except self._ml.MAVError:
                msgs = []
            for msg in msgs:
                if msg.get_type() == "COMMAND_LONG" and msg.command == _CMD_SET_INTERVAL and \
                        int(msg.param1) == _MSG_HIL_STATE_QUATERNION and msg.param2 > 0:
                    self._intervals[_MSG_HIL_STATE_QUATERNION] = float(msg.param2) * 1e-6

    def advance_to(self, t: float) -> None:
        """Step physics, mode logic and the message streams up to sim time ``t``."""
        while self.t + _PHYSICS_DT <= t:
            self.t += _PHYSICS_DT
            self._physics(_PHYSICS_DT)
            self._update_modes()
            self._emit()

    def handle(self, msg) -> None:
        """Act on one received MAVLink message (what :meth:`run` does with each packet)."""
        self._handle(msg)

    def run(self, duration: float | None = None) -> None:
        """Serve until :meth:`stop` or for ``duration`` seconds of sim time."""
        self._running = True
        k = self.cfg.speedup
        last = time.monotonic()
        target_t = self.t
        while self._running:
            now = time.monotonic()
            # Like PX4's lock-step SITL, sim time waits when this process is starved of CPU
            # (at most _MAX_CATCH_UP per wake-up), so a stall here never looks like a gap in
            # the client's setpoint stream.
            target_t += min((now - last) * k, _MAX_CATCH_UP)
            last = now
            self.advance_to(target_t)
            if duration is not None and self.t >= duration:
                break
            self._receive(min(0.005, _PHYSICS_DT / k))

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self.sock.close()
        if self.truth_sock is not None:
            self.truth_sock.close()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 nobody uses right now (for tests and benchmarks)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
    finally:
        sock.close()


class SimProcess:
    """``octopilot sim`` in its own process on loopback ports: what tests and benchmarks fly
    against (``with SimProcess("--map", path) as sim: fly_path(..., connect=sim.url)``).

    Parameters
    ----------
    *flags : str, more ``octopilot sim`` options (``--map``, ``--start``, fault injection).
    speedup : float, ``--speedup``.
    nav : str, ``--nav`` (``exact`` by default here: the controller alone).
    truth : bool, send the ground truth to a port of its own (:attr:`truth_url`).

    Attributes
    ----------
    url : str, the Offboard link to give ``fly --connect``.
    truth_url : str or None, the truth link to give ``fly --truth`` / ``--vision``.
    """

    def __init__(self, *flags: str, speedup: float = 4.0, nav: str = "exact",
                 truth: bool = True) -> None:
        import subprocess
        import sys

        self.client_port = free_udp_port()
        self.truth_port = free_udp_port() if truth else None
        cmd = [sys.executable, "-m", "octopilot", "sim", "--bind", "127.0.0.1:0", "--target",
               f"127.0.0.1:{self.client_port}", "--speedup", f"{speedup:g}", "--nav", nav,
               "--truth-target",
               f"127.0.0.1:{self.truth_port}" if self.truth_port is not None else "none",
               *flags]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()  # printed once the socket is bound
        if not line.startswith("octopilot sim:"):
            err = self.stderr()
            raise FlightError(f"octopilot sim did not start: {line}{err}".strip())
        self.banner = line.strip()
        self.url = f"udpin:127.0.0.1:{self.client_port}"
        self.truth_url = None if self.truth_port is None else \
            f"udpin:127.0.0.1:{self.truth_port}"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)

    def stderr(self) -> str:
        """What it printed on stderr (kills it first)."""
        self.kill()
        assert self.proc.stderr is not None
        out = self.proc.stderr.read()
        self.proc.stderr.close()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return out

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


def run_sim(config: SimConfig, *, world: SimWorld | None = None,
            duration: float | None = None) -> None:
    """Run one simulated vehicle in this process (``octopilot sim``)."""
    sim = SimVehicle(config, world=world)
    try:
        sim.run(duration)
    finally:
        sim.close()
