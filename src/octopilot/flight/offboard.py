"""PX4 Offboard client over MAVLink (pymavlink), no ROS.

The client is a companion computer (``MAV_TYPE_ONBOARD_CONTROLLER``, component 191): it sends
its own HEARTBEAT at 1 Hz, streams ``SET_POSITION_TARGET_LOCAL_NED`` (frame 1, type_mask 2496:
position + velocity feed-forward + yaw, or 2552: position + yaw) at 20 Hz from its own thread
and once more each time the setpoint changes, and sends commands that each wait for their
COMMAND_ACK. A reader thread keeps the latest HEARTBEAT, LOCAL_POSITION_NED and
EXTENDED_SYS_STATE of the autopilot (system 1, component 1, ``autopilot`` 12 = PX4).

PX4 rules this follows (PX4 user guide, "Offboard Mode"): Offboard engages only after more than
1 s of setpoints faster than 2 Hz, arming in Offboard without a stream is rejected, and PX4
leaves Offboard when setpoints stop for ``COM_OF_LOSS_T``; so the stream starts before the mode
request and never stops while in Offboard.

pymavlink is imported when a client is created, so the CLI works without it installed.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CommandRejectedError, FlightError, InputError, VehicleTimeoutError
from .connection import close_mavlink, open_mavlink, parse_connection
from .frames import (
    MAV_FRAME_LOCAL_NED,
    TYPE_MASK_POSITION_YAW,
    decode_custom_mode,
    mode_name,
)

__all__ = ["OffboardClient", "VehicleState", "MAV_RESULT_NAMES", "decode_param_value",
           "DEFAULT_CONNECT", "TYPE_MASK_POSITION_VELOCITY_YAW"]

DEFAULT_CONNECT = "udpin:0.0.0.0:14540"

#: seconds after which the stream sends a setpoint not renewed by ``set_setpoint`` without
#: its velocity feed-forward (five periods of the 20 Hz stream)
FEED_FORWARD_STALE = 0.25

#: ``SET_POSITION_TARGET_LOCAL_NED.type_mask`` using position, velocity and yaw: the
#: acceleration (64, 128, 256) and yaw-rate (2048) ignore bits set, nothing else (no FORCE,
#: 512). PX4 (v1.14 ``MavlinkReceiver::handle_message_set_position_target_local_ned``) turns
#: each ignored field into NaN and hands position and velocity to ``PositionControl``, whose
#: ``_positionControl`` adds the velocity to the position P term as a feed-forward:
#: ``vel_sp = vel + MPC_XY_P * (pos_sp - pos)`` (PX4 user guide, "Offboard Mode": "Position
#: setpoint and velocity setpoint (the velocity setpoint is used as feedforward; it is added
#: to the output of the position controller ...)").
TYPE_MASK_POSITION_VELOCITY_YAW = 2496

MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
_COMMAND_NAMES = {
    21: "MAV_CMD_NAV_LAND",
    176: "MAV_CMD_DO_SET_MODE",
    400: "MAV_CMD_COMPONENT_ARM_DISARM",
    245: "MAV_CMD_PREFLIGHT_STORAGE",
    511: "MAV_CMD_SET_MESSAGE_INTERVAL",
    512: "MAV_CMD_REQUEST_MESSAGE",
}
#: what the autopilot says of its position accuracy (kept by the reader thread)
_NAV_MESSAGES = ("ESTIMATOR_STATUS", "GPS_RAW_INT", "LOCAL_POSITION_NED_COV")
_MAV_AUTOPILOT_PX4 = 12
_MAV_TYPE_ONBOARD_CONTROLLER = 18
_MAV_AUTOPILOT_INVALID = 8
_MAV_STATE_ACTIVE = 4
_MAV_COMP_ID_ONBOARD_COMPUTER = 191
_FLAG_ARMED = 128
_RESULT_IN_PROGRESS = 5
# MAV_PARAM_TYPE values and the struct codes PX4 packs them with into PARAM_VALUE's float
_PARAM_TYPE_CODES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}


def decode_param_value(value: float, param_type: int) -> float | int:
    """Decode PARAM_VALUE's ``param_value`` as PX4 sends it.

    PX4 copies the bytes of integer parameters into the float field (bit-packing, not a
    numeric conversion), so an INT32 of 1 arrives as the float 1.4e-45.

    Examples
    --------
    >>> import struct
    >>> decode_param_value(struct.unpack("<f", struct.pack("<i", 7))[0], 6)
    7
    >>> decode_param_value(0.5, 9)
    0.5
    """
    code = _PARAM_TYPE_CODES.get(int(param_type))
    if code is None:
        return float(value)
    raw = struct.pack("<f", float(value))
    size = struct.calcsize(code)
    return int(struct.unpack(code, raw[:size])[0])


@dataclass(frozen=True)
class VehicleState:
    """Snapshot of what the autopilot last reported.

    Attributes
    ----------
    custom_mode : int, PX4 custom mode from HEARTBEAT.
    armed : bool
    landed_state : int, EXTENDED_SYS_STATE ``landed_state`` (0 unknown, 1 on ground, 2 in air,
        3 taking off, 4 landing).
    position : (3,) float64 NED metres, or None before the first LOCAL_POSITION_NED.
    velocity : (3,) float64 NED m/s, or None.
    time_boot_ms : int, the autopilot's clock at ``position``.
    heartbeat_age : float, wall seconds since the last autopilot HEARTBEAT.
    position_age : float, wall seconds since the last LOCAL_POSITION_NED (inf if none yet).
    """

    custom_mode: int
    armed: bool
    landed_state: int
    position: np.ndarray | None
    velocity: np.ndarray | None
    time_boot_ms: int
    heartbeat_age: float
    position_age: float

    @property
    def mode(self) -> str:
        return mode_name(self.custom_mode)


class OffboardClient:
    """One MAVLink link to a PX4 autopilot.

    Parameters
    ----------
    connect : str
        pymavlink connection string (default ``udpin:0.0.0.0:14540``, where PX4 SITL's
        offboard link sends); checked by
        :func:`~octopilot.flight.connection.parse_connection`.
    heartbeat_timeout : float
        Seconds :meth:`connect` waits for the autopilot's first HEARTBEAT.
    link_timeout : float
        Seconds of silence (HEARTBEAT or LOCAL_POSITION_NED) after which :meth:`check_link`
        raises :class:`VehicleTimeoutError`.
    setpoint_rate, position_rate : float
        Setpoint stream rate and requested LOCAL_POSITION_NED rate, Hz.
    command_timeout : float, command_retries : int
        Wait per COMMAND_ACK and number of sends of a command before giving up.
    target_system, target_component : int
        The autopilot's ids; ``target_system`` None (default) takes the system id of the
        first PX4 autopilot (component 1) heard: PX4 SITL instance N is system N + 1.
    on_position : callable, optional
        Called from the reader thread with each :class:`VehicleState` that carries a new
        position (the flight log).
    """

    def __init__(self, connect: str = DEFAULT_CONNECT, *, heartbeat_timeout: float = 10.0,
                 link_timeout: float = 2.0, setpoint_rate: float = 20.0,
                 position_rate: float = 20.0, command_timeout: float = 1.0,
                 command_retries: int = 3, target_system: int | None = None,
                 target_component: int = 1,
                 source_system: int = 255,
                 on_position: Callable[[VehicleState], None] | None = None) -> None:
        for name, v in (("heartbeat_timeout", heartbeat_timeout), ("link_timeout", link_timeout),
                        ("setpoint_rate", setpoint_rate), ("position_rate", position_rate),
                        ("command_timeout", command_timeout)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be > 0, got {v!r}")
        if setpoint_rate <= 2.0:
            raise InputError(f"setpoint_rate must be > 2 Hz for PX4 Offboard, got {setpoint_rate}")
        if int(command_retries) < 1:
            raise InputError(f"command_retries must be >= 1, got {command_retries!r}")
        self.connection = parse_connection(connect, "connect")
        self.url = self.connection.text
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.link_timeout = float(link_timeout)
        self.setpoint_rate = float(setpoint_rate)
        self.position_rate = float(position_rate)
        self.command_timeout = float(command_timeout)
        self.command_retries = int(command_retries)
        self._auto_system = target_system is None
        self.target_system = 1 if target_system is None else int(target_system)
        self.target_component = int(target_component)
        self.source_system = int(source_system)
        self.on_position = on_position
        self.conn: Any = None
        self._lock = threading.Lock()  # state below
        self._send_lock = threading.Lock()  # pymavlink's sequence counter and socket
        self._stream_gate = threading.Lock()  # held by the streamer around each setpoint
        self._ack_cond = threading.Condition(self._lock)
        self._acks: dict[int, tuple[int, float]] = {}
        self._params: dict[str, tuple[float | int, float]] = {}
        self._param_types: dict[str, int] = {}
        # latest ESTIMATOR_STATUS / GPS_RAW_INT / LOCAL_POSITION_NED_COV (wall time, message)
        self._nav: dict[str, tuple[float, Any]] = {}
        self._statustexts: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._setpoint: tuple[np.ndarray, float, np.ndarray | None] | None = None
        self._t_setpoint_sent = -math.inf
        self._t_setpoint_set = -math.inf  # when set_setpoint last gave a setpoint
        self._streaming = False
        self._stream_started = math.inf
        self._custom_mode = 0
        self._armed = False
        self._landed_state = 0
        self._pos: np.ndarray | None = None
        self._vel: np.ndarray | None = None
        self._boot_ms = 0
        self._t_hb = -math.inf
        self._t_pos = -math.inf
        self._t0 = time.monotonic()
        self.setpoints_sent = 0
        #: ``time.monotonic()`` of every setpoint sent (the stream's timing, for its jitter)
        self.setpoint_times: list[float] = []

    # -- life cycle -----------------------------------------------------------------------
    def connect(self) -> OffboardClient:
        """Open the link, wait for the PX4 HEARTBEAT, start the threads, request positions."""
        self.conn = open_mavlink(self.connection, source_system=self.source_system,
                                 source_component=_MAV_COMP_ID_ONBOARD_COMPUTER,
                                 what="MAVLink connection")
        self._wait_first_heartbeat()
        self._stop.clear()
        for target, name in ((self._reader, "mavlink-reader"), (self._sender, "mavlink-sender")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self.set_message_interval(32, self.position_rate)  # LOCAL_POSITION_NED
        self.set_message_interval(245, 5.0)  # EXTENDED_SYS_STATE (landed state)
        # what the autopilot says of its accuracy: asked for, not required (PX4 streams
        # ESTIMATOR_STATUS at 1 Hz and GPS_RAW_INT at 8 Hz on its onboard link by default)
        for mid, rate in ((230, 4.0), (24, 2.0)):  # ESTIMATOR_STATUS, GPS_RAW_INT
            try:
                self.set_message_interval(mid, rate)
            except FlightError:
                pass
        return self

    def _wait_first_heartbeat(self) -> None:
        deadline = time.monotonic() + self.heartbeat_timeout
        others: set[str] = set()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                seen = f"; heard only {', '.join(sorted(others))}" if others else ""
                who = "" if self._auto_system else f"system {self.target_system}, "
                self.close()
                raise VehicleTimeoutError(
                    f"no HEARTBEAT from a PX4 autopilot ({who}component "
                    f"{self.target_component}) on {self.url} within {self.heartbeat_timeout:g} s"
                    f"{seen}; is PX4 (or `octopilot sim`) running and sending to this port?")
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=min(left, 0.5))
            if msg is None:
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if self._auto_system and src[1] == self.target_component and \
                    msg.autopilot == _MAV_AUTOPILOT_PX4:
                self.target_system = src[0]
            if src == (self.target_system, self.target_component) and \
                    msg.autopilot == _MAV_AUTOPILOT_PX4:
                self._on_heartbeat(msg)
                return
            others.add(f"system {src[0]} component {src[1]} autopilot {msg.autopilot}")

    def close(self) -> None:
        """Stop the threads and close the link (idempotent)."""
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()
        close_mavlink(self.conn)
        self.conn = None

    def __enter__(self) -> OffboardClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- threads --------------------------------------------------------------------------
    def _reader(self) -> None:
        conn = self.conn
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):  # socket closed under us at shutdown
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            if msg is None:
                continue
            if (msg.get_srcSystem(), msg.get_srcComponent()) != \
                    (self.target_system, self.target_component):
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self._on_heartbeat(msg)
            elif kind == "LOCAL_POSITION_NED":
                with self._ack_cond:
                    self._pos = np.array([msg.x, msg.y, msg.z])
                    self._vel = np.array([msg.vx, msg.vy, msg.vz])
                    self._boot_ms = int(msg.time_boot_ms)
                    self._t_pos = time.monotonic()
                    self._ack_cond.notify_all()
                cb = self.on_position  # read once: the flight may unset it meanwhile
                if cb is not None:
                    try:
                        cb(self.state())
                    except Exception:  # noqa: BLE001, S110 - a log row that cannot be
                        pass  # written must not stop the reader: the link would look lost
            elif kind == "EXTENDED_SYS_STATE":
                with self._lock:
                    self._landed_state = int(msg.landed_state)
            elif kind == "COMMAND_ACK":
                with self._ack_cond:
                    self._acks[int(msg.command)] = (int(msg.result), time.monotonic())
                    self._ack_cond.notify_all()
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                with self._lock:
                    self._statustexts.append((time.monotonic(), text.rstrip("\x00")))
                    del self._statustexts[:-20]
            elif kind == "PARAM_VALUE":
                pid = msg.param_id if isinstance(msg.param_id, str) else \
                    msg.param_id.decode(errors="replace")
                pid = pid.rstrip("\x00")
                with self._ack_cond:
                    self._params[pid] = (
                        decode_param_value(msg.param_value, msg.param_type), time.monotonic())
                    self._param_types[pid] = int(msg.param_type)
                    self._ack_cond.notify_all()
            elif kind in _NAV_MESSAGES:
                with self._lock:
                    self._nav[kind] = (time.monotonic(), msg)

    def _on_heartbeat(self, msg) -> None:
        if msg.autopilot != _MAV_AUTOPILOT_PX4:
            return
        with self._lock:
            self._custom_mode = int(msg.custom_mode)
            self._armed = bool(msg.base_mode & _FLAG_ARMED)
            self._t_hb = time.monotonic()

    def _sender(self) -> None:
        period = 1.0 / self.setpoint_rate
        next_sp = next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self._send(lambda mav: mav.heartbeat_send(
                    _MAV_TYPE_ONBOARD_CONTROLLER, _MAV_AUTOPILOT_INVALID, 0, 0,
                    _MAV_STATE_ACTIVE))
                next_hb = max(next_hb + 1.0, now)
            if now >= next_sp:
                with self._stream_gate:
                    with self._lock:
                        # a setpoint that set_setpoint sent lately counts for this period
                        due = now - self._t_setpoint_sent >= 0.5 * period
                        sp = self._setpoint if self._streaming and due else None
                        stale = now - self._t_setpoint_set > FEED_FORWARD_STALE
                    if sp is not None:
                        # a setpoint nobody has renewed lately is held, not flown through:
                        # its velocity feed-forward would carry the vehicle past it (the
                        # controller settles where the position term cancels it, ~1 m
                        # beyond at 1 m/s) while the caller is busy (a long replan)
                        self._send_setpoint(sp[0], sp[1], None if stale else sp[2])
                next_sp = max(next_sp + period, time.monotonic())
            self._stop.wait(max(min(next_sp, next_hb) - time.monotonic(), 0.0))

    def _send(self, fn: Callable) -> None:
        conn = self.conn
        if conn is None:
            return
        with self._send_lock:
            try:
                fn(conn.mav)
            except OSError:
                pass  # a UDP send to a vanished peer; the watchdog reports the silence

    def _send_setpoint(self, ned: np.ndarray, yaw: float, vel: np.ndarray | None) -> None:
        ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        mask = TYPE_MASK_POSITION_YAW if vel is None else TYPE_MASK_POSITION_VELOCITY_YAW
        v = (0.0, 0.0, 0.0) if vel is None else (float(vel[0]), float(vel[1]), float(vel[2]))
        self._send(lambda mav: mav.set_position_target_local_ned_send(
            ms, self.target_system, self.target_component, MAV_FRAME_LOCAL_NED, mask,
            float(ned[0]), float(ned[1]), float(ned[2]), *v, 0.0, 0.0, 0.0, float(yaw), 0.0))
        with self._lock:
            self.setpoints_sent += 1
            self._t_setpoint_sent = time.monotonic()
            self.setpoint_times.append(self._t_setpoint_sent)

    # -- state ----------------------------------------------------------------------------
    def state(self) -> VehicleState:
        """A consistent snapshot of the autopilot's last reports."""
        now = time.monotonic()
        with self._lock:
            return VehicleState(
                custom_mode=self._custom_mode, armed=self._armed,
                landed_state=self._landed_state,
                position=None if self._pos is None else self._pos.copy(),
                velocity=None if self._vel is None else self._vel.copy(),
                time_boot_ms=self._boot_ms, heartbeat_age=now - self._t_hb,
                position_age=now - self._t_pos)

    def statustexts(self) -> list[str]:
        """The autopilot's last STATUSTEXT messages (up to 20), oldest first."""
        with self._lock:
            return [t for _, t in self._statustexts]

    def check_link(self, *, require_position: bool = True) -> VehicleState:
        """Return the state, or raise :class:`VehicleTimeoutError` if the vehicle went silent
        (no HEARTBEAT, or no LOCAL_POSITION_NED when ``require_position``, for
        ``link_timeout`` seconds)."""
        st = self.state()
        if st.heartbeat_age > self.link_timeout:
            raise VehicleTimeoutError(
                f"lost the vehicle: no HEARTBEAT for {st.heartbeat_age:.1f} s "
                f"(limit {self.link_timeout:g} s)")
        if require_position and st.position_age > self.link_timeout:
            raise VehicleTimeoutError(
                f"lost the vehicle: no LOCAL_POSITION_NED for {st.position_age:.1f} s "
                f"(limit {self.link_timeout:g} s)")
        return st

    def wait_position_after(self, time_boot_ms: int, timeout: float) -> bool:
        """Wait up to ``timeout`` wall seconds for a LOCAL_POSITION_NED stamped later than
        ``time_boot_ms``; whether one came."""
        deadline = time.monotonic() + timeout
        with self._ack_cond:
            while self._pos is None or self._boot_ms <= time_boot_ms:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._ack_cond.wait(left)
            return True

    def wait_position(self, timeout: float = 3.0) -> VehicleState:
        """Wait for the first LOCAL_POSITION_NED."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.state()
            if st.position is not None:
                return st
            time.sleep(0.02)
        raise VehicleTimeoutError(
            f"the autopilot sends no LOCAL_POSITION_NED (waited {timeout:g} s after asking for "
            f"{self.position_rate:g} Hz); has its position estimate converged?")

    # -- setpoints ------------------------------------------------------------------------
    def set_setpoint(self, ned: object, yaw: float, *, velocity: object = None) -> None:
        """The position (NED, m), yaw (rad) and velocity feed-forward (NED, m/s; None: position
        only) the stream sends from now on; while streaming, sent at once too (unless the
        streamer is stuck for 50 ms: then it sends it next)."""
        p = np.asarray(ned, dtype=np.float64).reshape(3).copy()
        v = None if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(3).copy()
        if not (np.isfinite(p).all() and math.isfinite(yaw) and
                (v is None or np.isfinite(v).all())):
            raise InputError(f"setpoint must be finite, got {p.tolist()} yaw {yaw!r} "
                             f"velocity {None if v is None else v.tolist()}")
        with self._lock:
            self._setpoint = (p, float(yaw), v)
            self._t_setpoint_set = time.monotonic()
            streaming = self._streaming
        if streaming and self._stream_gate.acquire(timeout=0.05):
            try:
                self._send_setpoint(p, float(yaw), v)
            finally:
                self._stream_gate.release()

    def start_stream(self) -> None:
        """Start streaming the current setpoint (one must have been set)."""
        with self._lock:
            if self._setpoint is None:
                raise FlightError("start_stream: no setpoint set")
            if not self._streaming:
                self._streaming = True
                self._stream_started = time.monotonic()

    def stop_stream(self) -> None:
        with self._lock:
            self._streaming = False
            self._stream_started = math.inf

    @property
    def stream_age(self) -> float:
        """Seconds since the setpoint stream started (0 when not streaming)."""
        with self._lock:
            return max(time.monotonic() - self._stream_started, 0.0) if self._streaming else 0.0

    # -- commands -------------------------------------------------------------------------
    def command(self, command: int, *params: float, name: str | None = None) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; retries when no ACK comes.

        Raises
        ------
        CommandRejectedError
            The ACK's result is not ACCEPTED (the message names the command and the result).
        VehicleTimeoutError
            No ACK after ``command_retries`` sends.
        """
        label = name or _COMMAND_NAMES.get(command, f"MAV_CMD {command}")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for confirmation in range(self.command_retries):
            sent = time.monotonic()
            with self._ack_cond:
                self._acks.pop(command, None)
            self._send(lambda mav, c=confirmation: mav.command_long_send(
                self.target_system, self.target_component, command, c, *p))
            deadline = sent + self.command_timeout
            with self._ack_cond:
                while True:
                    ack = self._acks.get(command)
                    if ack is not None and ack[0] == _RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + self.command_timeout
                        self._acks.pop(command)
                        ack = None
                    if ack is not None:
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._ack_cond.wait(left)
            if ack is None:
                continue
            result = ack[0]
            if result == 0:
                return result
            said = self._recent_text(sent)
            raise CommandRejectedError(
                f"{label} ({command}) rejected by the vehicle: COMMAND_ACK result {result} "
                f"({MAV_RESULT_NAMES.get(result, 'unknown')}){said}")
        raise VehicleTimeoutError(
            f"{label} ({command}): no COMMAND_ACK after {self.command_retries} tries "
            f"{self.command_timeout:g} s apart")

    def _recent_text(self, since: float) -> str:
        time.sleep(0.05)  # PX4 sends the reason as STATUSTEXT next to the ACK
        with self._lock:
            texts = [t for ts, t in self._statustexts if ts >= since]
        return f"; vehicle says: {'; '.join(texts[-2:])!r}" if texts else ""

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """``MAV_CMD_SET_MESSAGE_INTERVAL`` (511): stream ``message_id`` at ``rate_hz``."""
        self.command(511, float(message_id), 1e6 / float(rate_hz))

    def set_mode(self, main: int, sub: int = 0) -> None:
        """``MAV_CMD_DO_SET_MODE`` (176) to PX4 custom mode ``main``/``sub``."""
        from .frames import px4_custom_mode

        self.command(176, 1.0, float(main), float(sub),
                     name=f"MAV_CMD_DO_SET_MODE to {mode_name(px4_custom_mode(main, sub))}")

    def arm(self) -> None:
        self.command(400, 1.0, name="MAV_CMD_COMPONENT_ARM_DISARM (arm)")

    def disarm(self) -> None:
        self.command(400, 0.0, name="MAV_CMD_COMPONENT_ARM_DISARM (disarm)")

    def land(self) -> None:
        """``MAV_CMD_NAV_LAND`` (21) at the current position (lat/lon/alt NaN: PX4 keeps them)."""
        nan = math.nan
        self.command(21, 0.0, 0.0, 0.0, nan, nan, nan, nan)

    def get_param(self, name: str, timeout: float = 1.0) -> float | int:
        """Read one parameter (PARAM_REQUEST_READ), integers decoded from PX4's bit-packing."""
        sent = time.monotonic()
        self._send(lambda mav: mav.param_request_read_send(
            self.target_system, self.target_component, name.encode(), -1))
        deadline = sent + timeout
        with self._ack_cond:
            while True:
                got = self._params.get(name)
                if got is not None and got[1] >= sent:
                    return got[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise VehicleTimeoutError(f"parameter {name} not received in {timeout:g} s")
                self._ack_cond.wait(left)

    def set_param(self, name: str, value: float | int, timeout: float = 1.0,
                  retries: int = 3) -> float | int:
        """Set one parameter (PARAM_SET, PX4's bit-packing for integers) and return the value
        the autopilot reports back in PARAM_VALUE.

        The type is the one the autopilot reported for ``name`` (read first if unknown).

        Raises
        ------
        VehicleTimeoutError
            No PARAM_VALUE came back.
        CommandRejectedError
            The value read back differs (the autopilot refused or clamped it).
        """
        if name not in self._param_types:
            self.get_param(name, timeout=timeout)
        ptype = self._param_types[name]
        if ptype in _PARAM_TYPE_CODES:
            raw = struct.pack(_PARAM_TYPE_CODES[ptype], int(value)).ljust(4, b"\x00")
            wire = struct.unpack("<f", raw)[0]  # PX4's bit-packing, as decode_param_value
        else:
            wire = float(value)
        for _ in range(max(int(retries), 1)):
            sent = time.monotonic()
            self._send(lambda mav: mav.param_set_send(
                self.target_system, self.target_component, name.encode(), wire, ptype))
            deadline = sent + timeout
            with self._ack_cond:
                while True:
                    got = self._params.get(name)
                    if got is not None and got[1] >= sent:
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        got = None
                        break
                    self._ack_cond.wait(left)
            if got is None:
                continue
            back = got[0]
            ok = back == int(value) if ptype in _PARAM_TYPE_CODES else \
                math.isclose(float(back), float(value), rel_tol=1e-6, abs_tol=1e-9)
            if not ok:
                raise CommandRejectedError(f"PARAM_SET {name} = {value}: the vehicle kept {back}")
            return back
        raise VehicleTimeoutError(f"PARAM_SET {name}: no PARAM_VALUE after {retries} tries")

    def store_params(self) -> None:
        """``MAV_CMD_PREFLIGHT_STORAGE`` (245): write the parameters to permanent storage now
        (PX4 would otherwise save them a few seconds after a change)."""
        self.command(245, 1.0, 0.0, 0.0, name="MAV_CMD_PREFLIGHT_STORAGE (write parameters)")

    def nav_message(self, kind: str) -> tuple[float, Any] | None:
        """``(wall seconds since it came, message)`` of the last ESTIMATOR_STATUS,
        GPS_RAW_INT or LOCAL_POSITION_NED_COV, or None."""
        with self._lock:
            got = self._nav.get(kind)
        return None if got is None else (time.monotonic() - got[0], got[1])

    def send_message(self, fn: Callable[[Any], None]) -> None:
        """Send one message through this link: ``fn(mav)`` with pymavlink's MAVLink object,
        serialised with the setpoint stream (e.g. the vision forwarder's ODOMETRY)."""
        self._send(fn)

    def mode_main_sub(self) -> tuple[int, int]:
        return decode_custom_mode(self.state().custom_mode)
