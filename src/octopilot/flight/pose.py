"""Poses from outside the autopilot over MAVLink: SIH's ground truth, motion capture, odometry.

A :class:`PoseLink` listens on one MAVLink link and keeps the latest pose it hears, in the
vehicle's local NED frame (the frame of ``LOCAL_POSITION_NED``: origin where the vehicle
booted), with the wall time it arrived. It understands:

- ``HIL_STATE_QUATERNION`` (115): PX4 SIH's ground truth (``../shared/px4-sitl`` sends it to
  udp 19410 + instance at 25 Hz; ``time_usec`` 0): lat/lon in 1e-7 deg, alt in mm AMSL,
  velocity in cm/s NED. Converted to NED about a geodetic ``reference`` (``pymap3d``), by
  default SIH's own boot point (its ``SIH_LOC_LAT0/LON0/H0`` parameters, which
  :func:`sih_reference` reads), else the first sample.
- ``ATT_POS_MOCAP`` (138): a motion-capture pose, NED metres, no velocity.
- ``ODOMETRY`` (331): visual odometry or a mocap bridge; pose in ``MAV_FRAME_LOCAL_NED`` or
  ``MAV_FRAME_LOCAL_FRD``, velocity in the body frame (``MAV_FRAME_BODY_FRD``) or the local one.

Local sources (mocap, odometry) are taken in their own frame: PX4's local frame then is that
frame, and ``octopilot fly --origin`` names its origin in the map.

The reader runs in its own thread; :meth:`PoseLink.subscribe` adds a callback run on each pose
(the vision forwarder sends each one on to PX4 as it arrives, as a mocap bridge does).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import FlightError, InputError, VehicleTimeoutError
from .connection import Connection, close_mavlink, open_mavlink, parse_connection

__all__ = ["PoseSample", "PoseLink", "sih_reference", "quat_rotate", "quat_conj",
           "POSE_MESSAGES"]

#: message names a :class:`PoseLink` takes poses from
POSE_MESSAGES = ("HIL_STATE_QUATERNION", "ATT_POS_MOCAP", "ODOMETRY")
_MSG_HIL_STATE_QUATERNION = 115
_MAV_FRAME_LOCAL_NED, _MAV_FRAME_BODY_FRD, _MAV_FRAME_LOCAL_FRD = 1, 12, 20
_MAV_TYPE_ONBOARD_CONTROLLER, _MAV_AUTOPILOT_INVALID, _MAV_STATE_ACTIVE = 18, 8, 4


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate of a unit quaternion ``(w, x, y, z)``."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector ``v`` by the unit quaternion ``q = (w, x, y, z)`` (body to frame).

    Examples
    --------
    >>> h = math.sqrt(0.5)
    >>> (quat_rotate(np.array([h, 0, 0, h]), np.array([1.0, 0, 0])).round(6) + 0.0).tolist()
    [0.0, 1.0, 0.0]
    """
    w, u = float(q[0]), np.asarray(q[1:4], dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


@dataclass(frozen=True)
class PoseSample:
    """One pose from a :class:`PoseLink`.

    Attributes
    ----------
    t : float, wall seconds (``time.monotonic``) when it arrived.
    position : (3,) float64, local NED metres.
    q : (4,) float64, attitude ``(w, x, y, z)``, body FRD to local NED, ``w >= 0``.
    velocity : (3,) float64 local NED m/s, or None when the source gives none.
    rates : (3,) float64 body rad/s, or None.
    kind : str, the message it came in.
    """

    t: float
    position: np.ndarray
    q: np.ndarray
    velocity: np.ndarray | None
    rates: np.ndarray | None
    kind: str


def sih_reference(client: Any, timeout: float = 1.0) -> tuple[float, float, float] | None:
    """``(lat deg, lon deg, alt m)`` of PX4 SIH's boot point (its ``SIH_LOC_LAT0``,
    ``SIH_LOC_LON0``, ``SIH_LOC_H0`` parameters), read through an :class:`OffboardClient`;
    None when the autopilot has no such parameters (not SIH)."""
    out = []
    for name in ("SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0"):
        try:
            out.append(float(client.get_param(name, timeout=timeout)))
        except FlightError:
            return None
    lat, lon, h = out
    # PX4 declares the two as INT32 in 1e-7 deg on older builds, FLOAT degrees on newer
    if abs(lat) > 90.0:
        lat, lon = lat * 1e-7, lon * 1e-7
    return lat, lon, h


class PoseLink:
    """A MAVLink link that external poses arrive on (``fly --truth`` / ``--vision``).

    Parameters
    ----------
    url : str
        pymavlink connection string (checked by
        :func:`~octopilot.flight.connection.parse_connection`), e.g. ``udpin:0.0.0.0:19410``.
    name : str
        What the CLI calls it in errors (``"--truth"``).
    reference : (lat, lon, alt), optional
        Geodetic point that NED zero of ``HIL_STATE_QUATERNION`` poses is (the vehicle's boot
        point). Default: the first such pose. :meth:`set_reference` may set it later.
    rate : float, optional
        Hz to ask the sender for ``HIL_STATE_QUATERNION`` at (``MAV_CMD_SET_MESSAGE_INTERVAL``
        on this link, once it has heard the sender); None leaves the rate alone.
    """

    def __init__(self, url: str, *, name: str = "pose link",
                 reference: tuple[float, float, float] | None = None,
                 rate: float | None = None) -> None:
        self.connection = parse_connection(url, name)
        self.url = self.connection.text
        self.name = name
        self.rate = rate
        self._reference = reference
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: PoseSample | None = None
        self._count = 0
        self._callbacks: list[Callable[[PoseSample], None]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._sender: tuple[int, int] | None = None
        self._asked_rate = False
        self.errors = 0  # malformed or unusable messages dropped

    # -- life cycle -------------------------------------------------------------------------
    def open(self) -> PoseLink:
        """Open the link and start the reader thread (raises FlightError if it cannot)."""
        try:
            import pymap3d  # noqa: F401 - SIH's truth is geodetic: fail here, not per pose
        except ImportError:
            raise FlightError("pose links need pymap3d: pip install 'octopilot[fly]'") from None
        self._conn = open_mavlink(self.connection, source_system=255, source_component=191,
                                  what=f"{self.name} link")
        self._stop.clear()
        self._thread = threading.Thread(target=self._read, name=f"pose-{self.name}",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        close_mavlink(self._conn)
        self._conn = None

    def __enter__(self) -> PoseLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state ------------------------------------------------------------------------------
    def subscribe(self, callback: Callable[[PoseSample], None]) -> None:
        """Call ``callback(sample)`` from the reader thread on every pose from now on."""
        with self._lock:
            self._callbacks.append(callback)

    def set_reference(self, reference: tuple[float, float, float]) -> None:
        with self._lock:
            self._reference = tuple(float(v) for v in reference)  # type: ignore[assignment]

    @property
    def latest(self) -> PoseSample | None:
        with self._lock:
            return self._latest

    @property
    def count(self) -> int:
        with self._lock:
            return self._count

    @property
    def age(self) -> float:
        """Wall seconds since the last pose (inf before the first)."""
        s = self.latest
        return math.inf if s is None else time.monotonic() - s.t

    def wait_first(self, timeout: float) -> PoseSample:
        """The first pose, waiting up to ``timeout`` s; one clear error when none comes."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._latest is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise VehicleTimeoutError(
                        f"{self.name} {self.url}: no pose ({', '.join(POSE_MESSAGES)}) within "
                        f"{timeout:g} s; is the source (PX4 SIH's ground truth on udp "
                        "19410 + instance, a motion-capture bridge) sending there?")
                self._cond.wait(left)
            return self._latest

    # -- reading ----------------------------------------------------------------------------
    def _read(self) -> None:
        conn = self._conn
        last_hb = -math.inf
        while not self._stop.is_set():
            now = time.monotonic()
            if self._sender is not None and now - last_hb > 1.0:
                # be a peer on the link so the sender keeps answering commands
                self._send(lambda mav: mav.heartbeat_send(
                    _MAV_TYPE_ONBOARD_CONTROLLER, _MAV_AUTOPILOT_INVALID, 0, 0,
                    _MAV_STATE_ACTIVE))
                last_hb = now
            try:
                msg = conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            if msg is None:
                continue
            kind = msg.get_type()
            if kind not in POSE_MESSAGES:
                continue
            try:
                sample = self._convert(msg, kind, time.monotonic())
            except (ValueError, ArithmeticError, FlightError):
                sample = None
            if sample is None:
                self.errors += 1
                continue
            if self._sender is None:
                self._sender = (msg.get_srcSystem(), msg.get_srcComponent())
            if kind == "HIL_STATE_QUATERNION" and self.rate and not self._asked_rate:
                self._asked_rate = True
                sysid, compid = self._sender
                self._send(lambda mav, s=sysid, c=compid: mav.command_long_send(
                    s, c, 511, 0, float(_MSG_HIL_STATE_QUATERNION),
                    1e6 / float(self.rate), 0, 0, 0, 0, 0))
            with self._cond:
                self._latest = sample
                self._count += 1
                callbacks = list(self._callbacks)
                self._cond.notify_all()
            for cb in callbacks:
                try:
                    cb(sample)
                except Exception:  # noqa: BLE001, S110 - one bad callback must not end
                    pass  # the link for all the others

    def _send(self, fn: Callable) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            fn(conn.mav)
        except OSError:
            pass

    def _convert(self, msg: Any, kind: str, t: float) -> PoseSample | None:
        if kind == "HIL_STATE_QUATERNION":
            lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
            with self._lock:
                if self._reference is None:
                    self._reference = (lat, lon, alt)
                ref = self._reference
            pos = _geodetic_to_ned(lat, lon, alt, ref)
            q = np.array(msg.attitude_quaternion, dtype=np.float64)
            vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) * 0.01
            rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
        elif kind == "ATT_POS_MOCAP":
            pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            q = np.array(msg.q, dtype=np.float64)
            vel, rates = None, None
        else:  # ODOMETRY
            if msg.frame_id not in (_MAV_FRAME_LOCAL_NED, _MAV_FRAME_LOCAL_FRD):
                return None
            pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            q = np.array(msg.q, dtype=np.float64)
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
            rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
            if not np.isfinite(v).all():
                vel = None
            elif msg.child_frame_id == _MAV_FRAME_BODY_FRD:
                vel = None  # rotated below, once q is checked
                vel_body = v
            else:
                vel = v
            if not np.isfinite(rates).all():
                rates = None
        n = float(np.linalg.norm(q))
        if not (np.isfinite(pos).all() and np.isfinite(q).all() and 0.5 < n < 1.5):
            return None
        q = q / n
        if q[0] < 0:
            q = -q  # the same rotation; PX4's EKF2 wants w >= 0 (measured, px4-sitl README)
        if kind == "ODOMETRY" and msg.child_frame_id == _MAV_FRAME_BODY_FRD and \
                np.isfinite([msg.vx, msg.vy, msg.vz]).all():
            vel = quat_rotate(q, vel_body)
        if vel is not None and not np.isfinite(vel).all():
            vel = None
        return PoseSample(t=t, position=pos, q=q, velocity=vel, rates=rates, kind=kind)


def _geodetic_to_ned(lat: float, lon: float, alt: float,
                     ref: tuple[float, float, float]) -> np.ndarray:
    try:
        import pymap3d
    except ImportError:
        raise FlightError("geodetic poses need pymap3d: pip install 'octopilot[fly]'") from None
    n, e, d = pymap3d.geodetic2ned(lat, lon, alt, ref[0], ref[1], ref[2])
    return np.array([float(n), float(e), float(d)])


def check_pose_url(url: object, name: str) -> Connection:
    """Check a ``--truth``/``--vision`` connection string at the boundary (InputError)."""
    c = parse_connection(url, name)
    if c.kind == "serial":
        raise InputError(f"{name} {c.text!r}: poses come over UDP or TCP, not a serial port")
    return c
