"""External vision, the PX4 way to fly indoors: poses from a :class:`~.pose.PoseLink` sent on
to PX4 as ``ODOMETRY``, and EKF2 set to fuse them.

What PX4 needs (PX4 user guide, "Using Vision or Motion Capture Systems"; measured on the
SIH build in ``../shared/px4-sitl``, see its README):

- ``ODOMETRY`` (MAVLink 2) at 30-50 Hz: ``frame_id`` ``MAV_FRAME_LOCAL_FRD``, ``child_frame_id``
  ``MAV_FRAME_BODY_FRD``, ``q`` with ``w >= 0``, velocity in the body frame, ``estimator_type``
  ``MAV_ESTIMATOR_TYPE_VISION`` (2: EKF2 ignores MOCAP-typed odometry, which PX4 routes to
  another topic), quality 100, covariances NaN (EKF2 then uses ``EKF2_EVP_NOISE`` and
  ``EKF2_EVV_NOISE``). ``time_usec`` is our clock: PX4 stamps a sample on arrival while its
  time sync with us has not converged, which with ``EKF2_EV_DELAY`` 0 is what it should do.
- Parameters (:data:`VISION_PARAMS`): ``EKF2_EV_CTRL`` 15 (horizontal and vertical position,
  velocity, yaw), ``EKF2_HGT_REF`` 3 (height from vision; EKF2 reads it only at start, so a
  change needs a restart of PX4), ``EKF2_GPS_CTRL`` 0 (no GPS: a GPS estimate 0.5 m off the
  vision one would fight it), and the vision noise figures.
- On SIH (``SYS_AUTOSTART`` 10040 or an ``SIH_*`` parameter present) also
  :data:`SIH_IMU_PARAMS`: SIH's simulated IMU is noisier than EKF2's defaults assume. With them
  the ground truth held a 1 m/s line within 0.16 m and a hover within 0.27 m; without them,
  0.50 m and 0.74 m (the px4-sitl README's table). And :data:`SIH_CONTROL_PARAMS`, a stiffer
  position controller for SIH's vehicle (measured below). Every change is reported.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import FlightError
from .pose import PoseLink, PoseSample, quat_conj, quat_rotate

__all__ = ["VISION_PARAMS", "SIH_IMU_PARAMS", "SIH_CONTROL_PARAMS", "RESTART_PARAMS",
           "VisionForwarder", "configure_ekf2", "vision_setup", "ParamChange", "is_sih",
           "VISION_TIMEOUT"]

#: EKF2 parameters for external vision (name, value)
VISION_PARAMS: tuple[tuple[str, float], ...] = (
    ("EKF2_EV_CTRL", 15),
    ("EKF2_HGT_REF", 3),
    ("EKF2_GPS_CTRL", 0),
    ("EKF2_EV_DELAY", 0.0),
    ("EKF2_EVP_NOISE", 0.02),
    ("EKF2_EVV_NOISE", 0.05),
)
#: EKF2 IMU noise for SIH's simulated IMU (measured best tracking, px4-sitl README)
SIH_IMU_PARAMS: tuple[tuple[str, float], ...] = (
    ("EKF2_ACC_NOISE", 1.1),
    ("EKF2_GYR_NOISE", 0.09),
)
#: PX4's position controller stiffened for SIH's vehicle: with PX4's defaults the truth strayed
#: 0.28-0.42 m from the test zone's paths at 1 m/s (estimate 0.28-0.42 m, so the controller,
#: not the estimate), overshooting every stop by 0.25-0.4 m as the velocity integrator
#: unwound; with these 0.16-0.26 m at 1 and 2 m/s (``benchmarks/bench_flight.py --px4``)
SIH_CONTROL_PARAMS: tuple[tuple[str, float], ...] = (
    ("MPC_XY_P", 1.8),
    ("MPC_XY_VEL_P_ACC", 2.5),
    ("MPC_XY_VEL_I_ACC", 1.0),
    ("MPC_Z_P", 1.5),
)
#: parameters EKF2 reads only when it starts: a change needs a restart of PX4
RESTART_PARAMS = ("EKF2_HGT_REF",)
#: seconds without a pose from the vision source after which a flight is aborted (the source
#: sends at 25-50 Hz; EKF2 coasts on the IMU for a few seconds without it, then loses
#: its position)
VISION_TIMEOUT = 0.5
_MAV_FRAME_LOCAL_FRD, _MAV_FRAME_BODY_FRD = 20, 12
_MAV_ESTIMATOR_TYPE_VISION = 2


@dataclass(frozen=True)
class ParamChange:
    """One parameter ``configure_ekf2`` set: name, value before, value after."""

    name: str
    before: float | int
    after: float | int

    def __str__(self) -> str:
        return f"{self.name} {_fmt(self.before)} -> {_fmt(self.after)}"


def _fmt(v: float | int) -> str:
    return str(v) if isinstance(v, int) else f"{v:.4g}"


def is_sih(client: Any) -> bool:
    """Whether the autopilot runs PX4's SIH simulator: a SITL SIH airframe (``SYS_AUTOSTART``
    10040-10049) or SIH on a flight controller (``SYS_HITL`` 2). Having SIH's parameters is
    not enough: boards compile the module in."""
    for name, ok in (("SYS_AUTOSTART", lambda v: 10040 <= int(v) <= 10049),
                     ("SYS_HITL", lambda v: int(v) == 2)):
        try:
            if ok(client.get_param(name, timeout=1.0)):
                return True
        except FlightError:
            pass
    return False


def vision_setup(sih: bool) -> tuple[tuple[str, float], ...]:
    """The parameters ``fly --vision`` sets: :data:`VISION_PARAMS`, and on SIH its IMU noise
    and controller."""
    return VISION_PARAMS + (SIH_IMU_PARAMS + SIH_CONTROL_PARAMS if sih else ())


def configure_ekf2(client: Any, wanted: tuple[tuple[str, float], ...]
                   ) -> tuple[list[ParamChange], list[str]]:
    """Set each parameter of ``wanted`` that differs, store them, and return ``(changes,
    names changed that need a restart)``."""
    changes: list[ParamChange] = []
    for name, value in wanted:
        try:
            before = client.get_param(name, timeout=1.0)
        except FlightError:
            raise FlightError(f"the autopilot has no parameter {name} (is it PX4 with EKF2?); "
                              "cannot set it up for external vision") from None
        same = before == int(value) if isinstance(before, int) else \
            math.isclose(float(before), float(value), rel_tol=1e-5, abs_tol=1e-7)
        if same:
            continue
        after = client.set_param(name, int(value) if isinstance(before, int) else float(value))
        changes.append(ParamChange(name, before, after))
    if changes:
        try:
            client.store_params()
        except FlightError:
            time.sleep(5.0)  # PX4 saves changed parameters on its own a few seconds later
    restart = [c.name for c in changes if c.name in RESTART_PARAMS]
    return changes, restart


class VisionForwarder:
    """Sends each pose of ``source`` to the autopilot as ``ODOMETRY`` (at most ``max_rate``).

    Runs on the source's reader thread from :meth:`start` until :meth:`stop`. Positions are
    sent in the source's local NED frame (PX4's local frame becomes it), velocity rotated into
    the body frame.
    """

    def __init__(self, client: Any, source: PoseLink, *, max_rate: float = 50.0) -> None:
        self.client = client
        self.source = source
        self.min_period = 1.0 / float(max_rate)
        self._lock = threading.Lock()
        self._active = False
        self._t_last = -math.inf
        self._t0 = time.monotonic()
        #: monotonic time of every ODOMETRY sent (the flight reports the largest gap)
        self.send_times: list[float] = []
        source.subscribe(self._on_pose)

    def start(self) -> None:
        with self._lock:
            self._active = True

    def stop(self) -> None:
        with self._lock:
            self._active = False

    @property
    def sent(self) -> int:
        """ODOMETRY messages sent so far."""
        with self._lock:
            return len(self.send_times)

    @property
    def age(self) -> float:
        """Wall seconds since the last ODOMETRY sent (inf before the first)."""
        with self._lock:
            return time.monotonic() - self._t_last

    def _on_pose(self, s: PoseSample) -> None:
        with self._lock:
            if not self._active or s.t - self._t_last < 0.9 * self.min_period:
                return
            self._t_last = s.t
        nan = math.nan
        if s.velocity is not None:
            vb = quat_rotate(quat_conj(s.q), s.velocity)
        else:
            vb = np.full(3, nan)
        rates = s.rates if s.rates is not None else np.full(3, nan)
        usec = int((s.t - self._t0) * 1e6) + 1
        cov = [nan] + [0.0] * 20
        p, q = s.position, s.q
        self.client.send_message(lambda mav: mav.odometry_send(
            usec, _MAV_FRAME_LOCAL_FRD, _MAV_FRAME_BODY_FRD,
            float(p[0]), float(p[1]), float(p[2]), [float(c) for c in q],
            float(vb[0]), float(vb[1]), float(vb[2]),
            float(rates[0]), float(rates[1]), float(rates[2]), cov, list(cov), 0,
            _MAV_ESTIMATOR_TYPE_VISION, 100))
        with self._lock:
            self.send_times.append(time.monotonic())
