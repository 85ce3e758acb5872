"""How well the vehicle knows where it is, and how far from the path it will fly.

PX4 says how accurate its position estimate is in ``ESTIMATOR_STATUS`` (``pos_horiz_accuracy``,
``pos_vert_accuracy``: EKF2's 1-sigma), and, with GPS, in ``GPS_RAW_INT`` (``h_acc``/``v_acc``,
``eph``/``epv``). :func:`read_accuracy` reads them (:class:`NavAccuracy`).

The flown track's distance from the path is the estimate's error (navigation) plus how far the
controller lets the estimate stray from the setpoint path (control). :func:`tracking_budget`
adds the two; ``octopilot fly`` plans with that margin beyond the vehicle's radius and refuses
to take off where the map has no path that keeps it (:class:`TrackingBudget`).

The figures come from flights of ``octopilot fly`` against the real PX4 in
``../shared/px4-sitl`` (SIH quadrotor), ground truth from SIH's ``HIL_STATE_QUATERNION``,
recorded by ``benchmarks/bench_flight.py --px4`` and stated beside each constant below.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import FlightError

__all__ = ["NavAccuracy", "TrackingBudget", "read_accuracy", "tracking_budget",
           "estimate_ready", "NAV_SIGMAS", "NAV_FLOOR", "CONTROL_ERROR", "CONTROL_JUMP",
           "ESTIMATOR_POS_HORIZ_REL", "ESTIMATOR_POS_HORIZ_ABS", "ESTIMATOR_POS_VERT_ABS"]

# ESTIMATOR_STATUS_FLAGS (MAVLink common.xml)
ESTIMATOR_POS_HORIZ_REL = 8
ESTIMATOR_POS_HORIZ_ABS = 16
ESTIMATOR_POS_VERT_ABS = 32

#: EKF2's reported accuracy is a 1-sigma figure; the navigation error bound is this many of it.
#: Measured with GPS (default parameters): EKF2 reports 0.28-0.31 m horizontally and
#: vertically while the estimate is up to 0.81 m (horizontal) and 0.97 m (vertical) from the
#: truth: 2.8 and 3.3 sigma.
NAV_SIGMAS = 3.5

#: metres: the navigation error seen whatever EKF2 reports, per position source. With vision
#: (SIH's truth forwarded at 50 Hz, EKF2_EVP_NOISE 0.02) EKF2 reports 0.006-0.04 m while its
#: estimate is 0.03 m (median), 0.06 m (95th percentile) and up to 0.097 m (3D) from the
#: truth, over 23 test-zone flights at 1 and 2 m/s: the fusion lags a moving vehicle by a few
#: tens of milliseconds. With GPS the sigma rule above holds.
NAV_FLOOR = {"vision": 0.10, "gps": 0.0, "unknown": 0.0}

#: How far PX4's controller lets its estimate stray from the setpoint path (cross-track,
#: metres): ``CONTROL_ERROR[0] + CONTROL_ERROR[1] * speed + CONTROL_JUMP * max(sigma -
#: SMOOTH_SIGMA, 0)``. The first two are the floor measured with a smooth estimate (vision,
#: SIH's controller parameters of :mod:`.vision`) on the test zone's scenarios A-F, 23
#: flights: the estimate's largest distance from the path 0.15-0.22 m at 1 m/s and 0.16-0.24 m
#: at 2 m/s (the truth's 0.16-0.23 and 0.16-0.26 m). SIH's noisy IMU keeps PX4 wandering
#: 0.1-0.2 m even in a hover (the px4-sitl README's 0.27 m), so slower is hardly better.
#: With GPS the estimate jumps as fixes arrive and the controller chases each jump: 0.63 m
#: at 1 m/s with EKF2 reporting 0.29 m, the third term.
CONTROL_ERROR = (0.18, 0.03)
CONTROL_JUMP = 1.7
#: EKF2's 1-sigma below which the estimate counts as smooth (vision reports 0.006-0.04 m)
SMOOTH_SIGMA = 0.05


@dataclass(frozen=True)
class NavAccuracy:
    """What the autopilot says of its position estimate.

    Attributes
    ----------
    horizontal, vertical : float, metres, 1-sigma (EKF2's ``pos_horiz_accuracy`` /
        ``pos_vert_accuracy``, or GPS ``h_acc`` / ``v_acc`` when there is no
        ESTIMATOR_STATUS); inf when nothing was said.
    source : str, ``"vision"``, ``"gps"`` or ``"unknown"``: what the position comes from.
    flags : int, ESTIMATOR_STATUS flags (0 if none).
    gps_h_acc, gps_v_acc : float, metres, the GPS receiver's own figures (nan without GPS).
    origin : str, the messages the figures came from.
    """

    horizontal: float
    vertical: float
    source: str
    flags: int = 0
    gps_h_acc: float = math.nan
    gps_v_acc: float = math.nan
    origin: str = ""

    @property
    def sigma(self) -> float:
        """The larger of the two 1-sigma figures."""
        return max(self.horizontal, self.vertical)

    def __str__(self) -> str:
        gps = "" if math.isnan(self.gps_h_acc) else \
            f"; GPS h_acc {self.gps_h_acc:.2f} m, v_acc {self.gps_v_acc:.2f} m"
        return (f"{self.source} navigation, EKF2 1-sigma {self.horizontal:.3f} m horizontal, "
                f"{self.vertical:.3f} m vertical{gps}")


@dataclass(frozen=True)
class TrackingBudget:
    """The expected largest distance between the flown track (truth) and the path.

    ``total = navigation + control``: the margin beyond the radius a path needs so that the
    vehicle keeps its radius clear of every obstacle.
    """

    navigation: float
    control: float
    speed: float
    accuracy: NavAccuracy

    @property
    def total(self) -> float:
        return self.navigation + self.control

    def describe(self) -> str:
        return (f"{self.total:.3f} m (navigation {self.navigation:.3f} m: "
                f"{self.accuracy.source}, EKF2 reports {self.accuracy.sigma:.3f} m 1-sigma; "
                f"controller {self.control:.3f} m at {self.speed:g} m/s)")


def tracking_budget(accuracy: NavAccuracy, speed: float) -> TrackingBudget:
    """The tracking error to plan for at ``speed`` m/s with ``accuracy``.

    Examples
    --------
    >>> b = tracking_budget(NavAccuracy(0.006, 0.004, "vision"), 1.0)
    >>> round(b.navigation, 3), round(b.control, 3), round(b.total, 3)
    (0.1, 0.21, 0.31)
    >>> round(tracking_budget(NavAccuracy(0.29, 0.3, "gps"), 1.0).total, 2)
    1.69
    """
    src = accuracy.source if accuracy.source in NAV_FLOOR else "unknown"
    sigma = accuracy.sigma if math.isfinite(accuracy.sigma) else 1e3
    nav = max(NAV_SIGMAS * sigma, NAV_FLOOR[src])
    control = control_error(float(speed), sigma)
    return TrackingBudget(navigation=nav, control=control, speed=float(speed),
                          accuracy=accuracy)


def control_error(speed: float, sigma: float) -> float:
    """The controller's part of the budget at ``speed`` m/s with EKF2 reporting ``sigma``."""
    return CONTROL_ERROR[0] + CONTROL_ERROR[1] * speed + \
        CONTROL_JUMP * max(sigma - SMOOTH_SIGMA, 0.0)


def _estimator(client: Any) -> tuple[float, Any] | None:
    return client.nav_message("ESTIMATOR_STATUS")


def estimate_ready(client: Any) -> tuple[bool, str]:
    """Whether PX4 has a horizontal and vertical position estimate good to fly on, and if not,
    what is missing (for the error after a wait)."""
    st = client.state()
    if st.position is None:
        return False, "no LOCAL_POSITION_NED yet"
    got = _estimator(client)
    if got is None:
        return True, ""  # an autopilot that does not stream it: the position must do
    age, msg = got
    flags = int(msg.flags)
    if not flags & (ESTIMATOR_POS_HORIZ_REL | ESTIMATOR_POS_HORIZ_ABS):
        return False, f"EKF2 has no horizontal position (ESTIMATOR_STATUS flags {flags})"
    if not flags & ESTIMATOR_POS_VERT_ABS:
        return False, f"EKF2 has no vertical position (ESTIMATOR_STATUS flags {flags})"
    acc = float(msg.pos_horiz_accuracy)
    if not (math.isfinite(acc) and acc < 5.0):
        return False, f"EKF2's horizontal accuracy is {acc:.2f} m (not converged)"
    return True, ""


def read_accuracy(client: Any, source: str, *, seconds: float = 1.0) -> NavAccuracy:
    """What PX4 says of its accuracy: the median ESTIMATOR_STATUS figures over ``seconds`` (at
    least one message; waits up to 3 s for it), the GPS figures from GPS_RAW_INT.

    Raises
    ------
    FlightError
        Neither ESTIMATOR_STATUS nor GPS_RAW_INT arrived.
    """
    deadline = time.monotonic() + max(seconds, 0.0)
    give_up = time.monotonic() + max(seconds, 3.0)
    hs: list[float] = []
    vs: list[float] = []
    flags = 0
    seen = set()
    while True:
        got = _estimator(client)
        if got is not None:
            msg = got[1]
            key = int(msg.time_usec)
            if key not in seen:
                seen.add(key)
                hs.append(float(msg.pos_horiz_accuracy))
                vs.append(float(msg.pos_vert_accuracy))
                flags = int(msg.flags)
        now = time.monotonic()
        if (seen and now >= deadline) or now >= give_up:
            break
        time.sleep(0.05)
    gps = client.nav_message("GPS_RAW_INT")
    h_acc = v_acc = math.nan
    if gps is not None:
        m = gps[1]
        h_acc = float(m.h_acc) * 1e-3 if getattr(m, "h_acc", 0) else float(m.eph) * 1e-2
        v_acc = float(m.v_acc) * 1e-3 if getattr(m, "v_acc", 0) else float(m.epv) * 1e-2
    if seen:
        # the median: EKF2's figure flickers by a factor of several from one message to the
        # next with vision (0.006-0.045 m); the in-flight check catches a lasting change
        return NavAccuracy(float(np.median(hs)), float(np.median(vs)), source, flags, h_acc,
                           v_acc,
                           origin="ESTIMATOR_STATUS")
    if gps is not None:
        return NavAccuracy(h_acc, v_acc, source, 0, h_acc, v_acc, origin="GPS_RAW_INT")
    raise FlightError("the autopilot says nothing of its position accuracy (no ESTIMATOR_STATUS "
                      "or GPS_RAW_INT in 3 s, even when asked for them)")


#: seconds over which EKF2's reported accuracy must have stopped improving (it converges from
#: metres to its steady figure in the first seconds after a GPS fix)
SETTLE_S = 2.0


def wait_for_estimate(client: Any, timeout: float,
                      progress: Callable[[str], None] | None = None) -> None:
    """Wait until :func:`estimate_ready` and EKF2's horizontal accuracy has settled (the best
    of the last second no better than 90 % of the best of a second :data:`SETTLE_S` earlier:
    it converges from metres with GPS, from decimetres with vision, after PX4 starts); raise
    one clear FlightError after ``timeout`` s."""
    t0 = time.monotonic()
    told = False
    history: list[tuple[float, float]] = []
    while True:
        ok, why = estimate_ready(client)
        got = _estimator(client)
        now = time.monotonic()
        if ok and got is None:
            return
        if ok:
            acc = float(got[1].pos_horiz_accuracy)
            history.append((now, acc))
            then = [a for t, a in history if now - SETTLE_S - 1.0 <= t <= now - SETTLE_S]
            recent = [a for t, a in history if t >= now - 1.0]
            # EKF2's figure flickers: the best of the last second against the best of a second
            # SETTLE_S earlier
            if then and min(recent) >= 0.9 * min(then):
                return
            why = f"EKF2's accuracy is still settling ({acc:.2f} m)"
        else:
            history.clear()
        waited = time.monotonic() - t0
        if waited > timeout:
            raise FlightError(f"no position estimate to fly on after {timeout:g} s: {why}")
        if progress is not None and not told and waited > SETTLE_S + 1.5:
            progress(f"waiting for PX4's position estimate ({why})")
            told = True
        client.check_link(require_position=False)
        time.sleep(0.1)
