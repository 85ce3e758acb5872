"""Fly a verified path with PX4 Offboard: take off, follow, land; abort safely on trouble.

A :class:`FlightSession` is one link to the autopilot, opened before anything is planned:

1. connect and wait for the HEARTBEAT; open the ``truth`` and ``vision`` pose links
   (:class:`~octopilot.flight.pose.PoseLink`; one link when they are the same) and wait for
   their first pose;
2. with ``vision``: set EKF2 up for it over MAVLink (:func:`~.vision.configure_ekf2`; a
   parameter that needs a restart of PX4 ends here with an error saying so) and forward each
   pose to PX4 as ODOMETRY from now until after landing;
3. wait for PX4's position estimate (:func:`~.navigation.wait_for_estimate`), then read what
   it says of its accuracy: :meth:`FlightSession.budget` is the tracking error to expect at a
   speed (:func:`~.navigation.tracking_budget`), the margin a path needs beyond the radius.

:meth:`FlightSession.fly` then verifies the path and its take-off and landing columns, refuses
before arming when the path does not keep that margin (:class:`MarginError`, naming the
narrowest passage, both figures and the ways out), streams the take-off point for 1.5 s,
OFFBOARD, arms, and advances the setpoint (position and velocity feed-forward) up the take-off
column and along the path (:class:`~octopilot.flight.follow.SetpointFollower`), one step per
LOCAL_POSITION_NED on the autopilot's clock. The goal is reached when the estimate has stayed
within the goal tolerance (default from the accuracy) for ``dwell`` seconds; the setpoint then
descends the verified landing column in Offboard and ``MAV_CMD_NAV_LAND`` puts it down there.

Abort (position stream or heartbeat silent for ``link_timeout`` = 2 s, vision source silent
for :data:`~.vision.VISION_TIMEOUT`, vehicle out of Offboard, disarmed in the air, Ctrl-C, goal
not reached in time, navigation accuracy worse than the margin allows): the setpoint stops
advancing, its feed-forward drops to zero, it holds for ``hold_time``, then Land; the
:class:`FlightAbortedError` says why. A disarmed vehicle gets no Land command. With the link
lost there is nobody to command: the client stops streaming so PX4's own offboard-loss
failsafe takes over, and raises at once.

With ``truth`` the flight log and the :class:`FlightResult` carry the true pose beside the
estimate, and the safety figures (smallest clearance to the map, largest distance from the
path, landing error) are computed on the truth.
"""

from __future__ import annotations

import gc
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import as_point, as_points
from ..errors import FlightError, InputError, VehicleTimeoutError
from ._model import GROUND_Z, airborne, support_heights
from .follow import (
    DEFAULT_VELOCITY_LAG,
    FlightPlanError,
    SetpointFollower,
    Trajectory,
    build_trajectory,
    polyline_distance,
)
from .frames import (
    HOLD_MODE,
    LAND_MODE,
    OFFBOARD_MODE,
    PX4_AUTO_LOITER,
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
    decode_custom_mode,
    enu_to_ned,
    mode_name,
    ned_to_enu,
    yaw_enu_to_ned,
)
from .log import FlightLog
from .navigation import (
    CONTROL_ERROR,
    NavAccuracy,
    TrackingBudget,
    control_error,
    read_accuracy,
    tracking_budget,
    wait_for_estimate,
)
from .offboard import DEFAULT_CONNECT, OffboardClient, VehicleState
from .pose import PoseLink, PoseSample, sih_reference

__all__ = ["FlightResult", "FlightAbortedError", "MarginError", "FlightSession", "fly_path",
           "default_origin", "plan_for_flight", "path_margin", "trajectory_margin",
           "check_margin", "check_landing_surface", "TRACKING_ERROR_BOUND", "HOVER_ERROR"]

#: Largest distance (m) between the flown track and the verified path that octopilot's own
#: tests accept at speeds up to 2 m/s against ``octopilot sim --nav exact`` (PX4 default
#: gains, position and velocity feed-forward, a perfect estimate): the controller alone, as
#: our model of PX4 flies it. Measured with `octopilot fly` against `octopilot sim --speedup
#: 5`: 0.04 to 0.07 m on the test zone's scenarios A-F at 1 and 2 m/s. The real PX4 adds its
#: estimator's error and more: ``fly`` plans with :meth:`FlightSession.budget` instead.
TRACKING_ERROR_BOUND = 0.1

#: The default goal tolerance, ``HOVER_ERROR[0] + HOVER_ERROR[1] * sigma`` metres (sigma EKF2's
#: reported 1-sigma accuracy): how far PX4's estimate wanders from a position setpoint it
#: holds. With vision (sigma 0.01 m) the estimate stayed within 0.11-0.15 m (95th percentile)
#: of the goal in the test-zone flights (the px4-sitl README: 0.15-0.23 m truth to setpoint);
#: with GPS (sigma 0.3 m) 0.65-0.85 m (the README).
HOVER_ERROR = (0.15, 2.5)


def goal_tolerance_for(accuracy: NavAccuracy | None) -> float:
    """The default goal tolerance for a vehicle of this accuracy (see :data:`HOVER_ERROR`)."""
    sigma = 0.0 if accuracy is None or not math.isfinite(accuracy.sigma) else accuracy.sigma
    return HOVER_ERROR[0] + HOVER_ERROR[1] * min(sigma, 1.0)


def plan_for_flight(occupancy: Any, radius: float, start: object, goal: object, *,
                    planner: str = "thetastar", margin: float = TRACKING_ERROR_BOUND,
                    seed: int | None = None, time_limit: float | None = None,
                    **options: Any) -> tuple[Any, float]:
    """Plan a path to fly, keeping ``margin`` metres of clearance beyond ``radius`` where
    there is room, so that the flown track keeps the full radius.

    A path planned for the vehicle's bare radius passes obstacles at that radius (the shortest
    paths graze corners), so any tracking error takes the vehicle inside it. This plans for
    ``radius + margin`` first, then, when no path fits (a passage narrower than the margin
    allows, or a start or goal closer than it to an obstacle), for ``radius + margin / 2`` and
    for ``radius`` alone; a path planned with less than ``margin`` is then pushed away from
    obstacles where there is room (:func:`octopilot.postprocess.add_clearance`) and verified
    for ``radius``.

    Returns ``(result, margin kept)``: the result (its path the one to fly), and the smallest
    clearance along the path less ``radius``, capped at ``margin`` and rounded down to the
    millimetre (:func:`path_margin`); for an unsolved result, 0 (its status says why). A
    margin kept below ``margin`` means no path keeps it: ``octopilot fly`` then refuses.

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([(1, 1.2, -2, 0.5, 0, 2)], resolution=0.1,
    ...                             bounds=[-1, 3, -2, 2, 0, 2])
    >>> res, kept = plan_for_flight(m, 0.3, [0, -1, 1], [2, -1, 1])
    >>> bool(res), kept
    (True, 0.1)
    """
    import dataclasses

    from .._validate import as_radius
    from ..collision import CollisionChecker
    from ..planners import make_planner
    from ..planners.base import path_length
    from ..postprocess import add_clearance

    radius = as_radius(radius, "radius")
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
        raise InputError(f"margin must be a number of metres >= 0, got {margin!r}")
    margins = [float(margin), 0.5 * float(margin), 0.0] if margin > 0 else [0.0]
    res = None
    for m in margins:
        try:
            chk = CollisionChecker(occupancy, radius + m)
        except InputError:  # a margin beyond what the map's clearance field holds: no path
            continue
        res = make_planner(planner, chk, **options).solve(start, goal, seed=seed,
                                                          time_limit=time_limit)
        if res:
            break
    if res is None:
        raise InputError(f"radius {radius:g} m is too large for this map's clearance field")
    if not res:
        return res, 0.0
    if m == margin:
        return res, float(margin)  # every segment is free for radius + margin
    bare = CollisionChecker(occupancy, radius)
    path = add_clearance(res.path, bare, float(margin))
    res = dataclasses.replace(res, path=path, length=path_length(path),
                              stats={**res.stats, "planned_margin": m,
                                     "pushed_to_margin": float(margin)})
    kept, _ = path_margin(path, bare)
    return res, min(float(margin), kept)


def path_margin(path: object, checker: Any) -> tuple[float, np.ndarray]:
    """``(margin, where)``: the smallest clearance along ``path`` less the checker's radius
    (0 at least, rounded down to the millimetre) and the point where it is smallest.

    Sampled every quarter cell with the exact clearance (1-Lipschitz), so between two samples
    it can be up to an eighth of a cell lower: that is taken off.
    """
    from ..postprocess import oversample

    p = as_points(path, "path")
    pts = oversample(p, 0.25 * float(checker.map.resolution)) if len(p) > 1 else p
    c = checker.clearance(pts)
    i = int(np.argmin(c))
    low = max(0.0, float(c[i]) - float(checker.radius) - 0.125 * float(checker.map.resolution))
    if not math.isfinite(low):  # nothing blocked anywhere near
        return math.inf, pts[i].copy()
    return math.floor(low * 1000.0 + 1e-9) / 1000.0, pts[i].copy()


def trajectory_margin(tr: Trajectory, checker: Any, skip: float | None = None
                      ) -> tuple[float, np.ndarray]:
    """:func:`path_margin` of everything the vehicle flies: the path and the take-off and
    landing columns, the columns' lowest ``skip`` metres left out (default the radius plus
    0.5 m: there the vehicle is taking off from or landing on the surface below)."""
    r = float(checker.radius)
    skip = r + 0.5 if skip is None else float(skip)
    kept, where = path_margin(tr.points[tr.path_start:], checker)
    columns = [(tr.points[0], tr.points[tr.path_start]), (tr.landing[1], tr.landing[0])]
    for bottom, top in columns:
        lo = np.array([bottom[0], bottom[1], bottom[2] + skip])
        if top[2] - lo[2] > 1e-6:
            k, w = path_margin(np.stack([lo, top]), checker)
            if k < kept:
                kept, where = k, w
    return kept, where


def check_landing_surface(occupancy: Any, goal: np.ndarray, tolerance: float) -> None:
    """Refuse (:class:`MarginError`) a goal whose landing surface (what is below it: an
    obstacle's top or the ground) ends within ``tolerance`` of it horizontally: the vehicle,
    landing up to that far off, would come down over its edge."""
    from ._model import support_heights

    g = as_point(goal, "goal")
    ground = min(GROUND_Z, float(occupancy.bounds[0, 2]))
    s0 = float(support_heights(occupancy, g[None], ground)[0])
    ang = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    for frac in (0.25, 0.5, 0.75, 1.0):
        d = frac * float(tolerance)
        ring = np.stack([g[0] + d * np.cos(ang), g[1] + d * np.sin(ang),
                         np.full_like(ang, g[2])], axis=1)
        s = support_heights(occupancy, ring, ground)
        if np.abs(s - s0).max() > 0.5 * float(occupancy.resolution):
            raise MarginError(
                f"refusing to take off: the surface below the goal (z {s0:.2f} m) ends within "
                f"{d:.2f} m of it, inside the expected landing error {tolerance:.2f} m; give "
                "a goal above a wider surface (or a smaller --goal-tolerance, with an "
                "external position source)")


_LANDED_ON_GROUND = 1
_PRESTREAM_S = 1.5  # PX4 wants > 1 s of stream before Offboard; margin for jitter
_START_TOLERANCE = 0.5  # m, vehicle vs take-off column, horizontally
_OFFBOARD_WAIT = 10.0  # s: OFFBOARD temporarily refused (estimate settling) is retried this long
#: seconds the reported accuracy must stay too poor for the path's margin before an abort
_DEGRADED_FOR = 2.0
_LAND_HEIGHT = 0.3  # m above the support surface where the Offboard descent hands over to Land
_DESCENT_SPEED = 0.5  # m/s down the landing column in Offboard
#: PX4 main modes in which a pilot flies: an abort commands nothing then
_MANUAL_MAINS = (PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_ACRO,
                 PX4_MAIN_STABILIZED)
#: words of the STATUSTEXTs that say why a vehicle disarmed in the air (``octopilot sim``'s
#: "Collision at ...", PX4's "Failure detector ..." and "Critical failure detected ...")
_CRASH_WORDS = ("collision", "crash", "failure")


class FlightAbortedError(FlightError):
    """The flight was aborted; ``reason`` says why, ``landed`` whether touchdown was confirmed."""

    def __init__(self, message: str, *, reason: str = "", landed: bool = False) -> None:
        super().__init__(message)
        self.reason = reason
        self.landed = landed


class MarginError(FlightPlanError):
    """The path does not keep the margin the expected tracking error needs: nothing flown."""


@dataclass(frozen=True)
class FlightResult:
    """What one flight did.

    Attributes
    ----------
    flight_time_s : float, vehicle seconds from arming to touchdown.
    max_deviation : float, metres, largest distance of the flown track (the estimate) from the
        verified trajectory (take-off column, path, landing column).
    min_clearance : float, metres, smallest distance of the airborne part of the estimated
        track to a blocked cell: positions less than a radius above the surface below them (a
        blocked cell's top or the ground) with that surface nearest are the vehicle standing,
        taking off or landing on it, not counted (:func:`~._model.airborne`).
    goal_error : float, metres, closest approach of the estimated track to the goal.
    track : (n, 3) float64, world ENU estimated positions from arming to touchdown.
    track_time : (n,) float64, vehicle seconds of ``track`` (from arming).
    path : (m, 3) float64, the path flown (world ENU).
    trajectory : Trajectory, the verified schedule.
    origin : (3,) float64, world position of the vehicle's local origin.
    speed : float, commanded speed, m/s.
    log_path : Path or None.
    setpoints_sent : int.
    truth : (k, 3) float64 or None, true world ENU positions from arming to touchdown
        (``fly --truth``), each pose as it came.
    true_min_clearance, true_max_deviation : float, the two figures above on the truth (nan
        without it): what safety claims rest on.
    landing_error : float, metres, horizontal distance of the touchdown point from the goal
        (the truth's, when there is one, else the estimate's).
    budget : TrackingBudget or None, the tracking error expected before take-off.
    margin : float, metres beyond the radius the path keeps (:func:`path_margin`).
    goal_tolerance : float, metres.
    stats : dict; ``setpoint_gap_max_s`` and ``vision_gap_max_s`` the longest silences of the
        setpoint stream and the vision forwarder in flight (:func:`stream_gaps`).
    """

    flight_time_s: float
    max_deviation: float
    min_clearance: float
    goal_error: float
    track: np.ndarray
    track_time: np.ndarray
    path: np.ndarray
    trajectory: Trajectory
    origin: np.ndarray
    speed: float
    log_path: Path | None = None
    setpoints_sent: int = 0
    stats: dict[str, Any] = field(default_factory=dict)
    truth: np.ndarray | None = None
    true_min_clearance: float = math.nan
    true_max_deviation: float = math.nan
    landing_error: float = math.nan
    budget: TrackingBudget | None = None
    margin: float = math.nan
    goal_tolerance: float = math.nan


def default_origin(path: object) -> np.ndarray:
    """The ground point (z = 0) below the path's start: where the study's vehicle started."""
    p = as_points(path, "path")
    return np.array([p[0, 0], p[0, 1], 0.0])


class FlightSession:
    """One link to a PX4 autopilot for planning and flying (see the module docstring).

    Parameters
    ----------
    connect : str, pymavlink connection string of the Offboard link.
    truth : str or PoseLink, optional
        Where the vehicle's true pose arrives (``udpin:0.0.0.0:19410`` for PX4 SIH instance 0).
    vision : str or PoseLink, optional
        Where the external position source's poses arrive; forwarded to PX4 as ODOMETRY. The
        same string as ``truth`` shares one link.
    heartbeat_timeout, link_timeout, setpoint_rate : see :class:`OffboardClient`.
    estimate_timeout : float, seconds to wait for PX4's position estimate.
    pose_timeout : float, seconds to wait for the first pose of each pose link.
    vision_timeout : float, seconds of silence of the vision source that abort a flight.
    configure : bool, with ``vision``: set EKF2's parameters for it (default True).
    progress : callable(str), optional, told what is being waited for (the CLI prints it).
    client : OffboardClient, optional, an unconnected client to use.
    """

    def __init__(self, connect: str = DEFAULT_CONNECT, *, truth: str | PoseLink | None = None,
                 vision: str | PoseLink | None = None, heartbeat_timeout: float = 10.0,
                 link_timeout: float = 2.0, setpoint_rate: float = 20.0,
                 estimate_timeout: float = 60.0, pose_timeout: float = 5.0,
                 vision_timeout: float | None = None, configure: bool = True,
                 progress: Callable[[str], None] | None = None,
                 client: OffboardClient | None = None) -> None:
        from .vision import VISION_TIMEOUT

        for name, v in (("estimate_timeout", estimate_timeout), ("pose_timeout", pose_timeout)):
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be > 0 s, got {v!r}")
        self.client = client if client is not None else OffboardClient(
            connect, heartbeat_timeout=heartbeat_timeout, link_timeout=link_timeout,
            setpoint_rate=setpoint_rate)
        same = isinstance(truth, str) and isinstance(vision, str) and truth == vision
        self.vision = PoseLink(vision, name="--vision") if isinstance(vision, str) else vision
        if same:
            self.truth: PoseLink | None = self.vision
        else:
            self.truth = PoseLink(truth, name="--truth") if isinstance(truth, str) else truth
        self.estimate_timeout = float(estimate_timeout)
        self.pose_timeout = float(pose_timeout)
        self.vision_timeout = VISION_TIMEOUT if vision_timeout is None else float(vision_timeout)
        if not (self.vision_timeout > 0 and math.isfinite(self.vision_timeout)):
            raise InputError(f"vision_timeout must be > 0 s, got {vision_timeout!r}")
        self.configure = configure
        self.progress = progress
        self.param_changes: list[Any] = []
        self.sih = False
        self.forwarder: Any = None
        self.accuracy: NavAccuracy | None = None
        #: the vehicle's velocity-loop time constants (read in :meth:`open`): what the corner
        #: speed limits and the feed-forward lead assume
        self.velocity_lag = DEFAULT_VELOCITY_LAG
        self._opened = False
        self._truth_track: list[tuple[float, np.ndarray, np.ndarray | None]] = []
        self._truth_lock = threading.Lock()

    @property
    def source(self) -> str:
        """The position source PX4 flies on: ``"vision"`` (``vision`` given), ``"gps"`` (a
        GPS with a 3D fix reporting), else ``"unknown"``."""
        if self.vision is not None:
            return "vision"
        gps = self.client.nav_message("GPS_RAW_INT")
        return "gps" if gps is not None and int(gps[1].fix_type) >= 3 else "unknown"

    # -- life cycle -------------------------------------------------------------------------
    def open(self) -> FlightSession:
        from .vision import VisionForwarder, configure_ekf2, is_sih, vision_setup

        self._opened = True
        client = self.client
        client.connect()
        links = [lk for lk in (self.vision, self.truth) if lk is not None]
        self.sih = is_sih(client)
        if links:
            ref = sih_reference(client) if self.sih else None
            for lk in dict.fromkeys(links):  # a shared link once
                if ref is not None:
                    lk.set_reference(ref)
                lk.open()
            if self.truth is not None:
                self.truth.subscribe(self._on_truth)
            for lk in dict.fromkeys(links):
                lk.wait_first(self.pose_timeout)
        if self.vision is not None:
            if self.configure:
                self.param_changes, restart = configure_ekf2(client, vision_setup(self.sih))
                if self.param_changes and self.progress is not None:
                    self.progress("set PX4 for external vision: " +
                                  ", ".join(str(c) for c in self.param_changes))
                if restart:
                    changed = ", ".join(map(str, self.param_changes))
                    raise FlightError(
                        f"PX4 was set up for external vision ({changed}; stored), but "
                        f"{', '.join(restart)} takes effect only after a restart of PX4: "
                        "restart it (same parameters) and run fly again")
            self.forwarder = VisionForwarder(client, self.vision)
            self.forwarder.start()
        wait_for_estimate(client, self.estimate_timeout, self.progress)
        self.accuracy = read_accuracy(client, self.source, seconds=1.0)
        self.velocity_lag = _velocity_lag(client)
        return self

    def close(self) -> None:
        if self.forwarder is not None:
            self.forwarder.stop()
        for lk in dict.fromkeys(x for x in (self.vision, self.truth) if x is not None):
            lk.close()
        self.client.close()

    def __enter__(self) -> FlightSession:
        try:
            return self.open()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_truth(self, s: PoseSample) -> None:
        with self._truth_lock:
            self._truth_track.append((s.t, s.position, s.velocity))

    def truth_since(self, t0: float, t1: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        """``(times (k,), local NED positions (k, 3))`` of the true poses with ``t0 <= t <=
        t1`` (wall ``time.monotonic``)."""
        with self._truth_lock:
            rows = [(t, p) for t, p, _ in self._truth_track if t0 <= t <= t1]
        if not rows:
            return np.zeros(0), np.zeros((0, 3))
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])

    def truth_at(self, t: float) -> np.ndarray | None:
        """The true local NED position at wall time ``t`` (the latest pose moved on by its
        velocity), or None."""
        with self._truth_lock:
            if not self._truth_track:
                return None
            ts, p, v = self._truth_track[-1]
        age = t - ts
        if age > 0.5:
            return None
        return p if v is None else p + v * max(age, 0.0)

    # -- figures ----------------------------------------------------------------------------
    def budget(self, speed: float) -> TrackingBudget:
        """The tracking error to expect at ``speed`` m/s on this vehicle (:meth:`open` read its
        accuracy)."""
        if self.accuracy is None:
            raise FlightError("the session is not open: no accuracy read yet")
        return tracking_budget(self.accuracy, speed)

    def refresh_accuracy(self) -> NavAccuracy:
        """Read PX4's accuracy again (the worse of the last two ESTIMATOR_STATUS)."""
        now = read_accuracy(self.client, self.source, seconds=0.0)
        old = self.accuracy
        if old is not None and old.sigma > now.sigma and now.sigma < 0.5 * old.sigma:
            now = old  # a momentary flicker down is no reason to plan tighter
        self.accuracy = now
        return now

    # -- flying -----------------------------------------------------------------------------
    def fly(self, path: object, checker: Any, *, origin: object | None = None,
            speed: float = 1.0, margin: float | str | None = "auto",
            goal_tolerance: float | None = None, dwell: float = 1.0,
            log_path: str | Path | None = None, hold_time: float = 1.0,
            feedforward: bool = True,
            on_step: Callable[[SetpointFollower, VehicleState], None] | None = None,
            listeners: Sequence[Callable[[dict[str, Any]], None]] = ()
            ) -> FlightResult:
        """Verify ``path`` (world ENU) against ``checker``, check its margin, fly it, land.

        Parameters
        ----------
        path : (n, 3) float, world ENU waypoints (from a planner: start and goal included).
        checker : CollisionChecker, the map and the vehicle's radius.
        origin : (3,) float, optional, world position of the vehicle's local NED origin
            (where it booted). Default :func:`default_origin`.
        speed : float, commanded speed, m/s.
        margin : "auto", float or None
            ``"auto"``: the path must keep :meth:`budget` beyond the radius. A number: the
            margin to hold the path to; below the budget it is refused. None: no margin check
            (the controller alone: tests against a perfect estimate).
        goal_tolerance : float, optional, metres; default :data:`HOVER_ERROR` of the source.
        dwell : float, seconds the estimate must stay within the tolerance of the goal.
        log_path, hold_time, feedforward, on_step : see :func:`fly_path`.
        listeners : callables given each flight-log row as a dict (:class:`FlightLog`).

        Raises
        ------
        MarginError
            The path does not keep the margin (nothing was sent).
        FlightPlanError, CommandRejectedError, FlightAbortedError, VehicleTimeoutError
        """
        if not self._opened:
            self.__enter__()
        p = as_points(path, "path")
        o = default_origin(p) if origin is None else as_point(origin, "origin")
        if not (speed > 0 and math.isfinite(speed)):
            raise InputError(f"speed must be > 0 m/s, got {speed!r}")
        if not (dwell >= 0 and math.isfinite(dwell)):
            raise InputError(f"dwell must be seconds >= 0, got {dwell!r}")
        if isinstance(margin, str) and margin.strip().lower() != "auto":
            raise InputError(f"margin must be 'auto', metres >= 0 or None, got {margin!r}")
        given = None if margin is None or isinstance(margin, str) else float(margin)
        if self.accuracy is not None:
            self.refresh_accuracy()  # planning took time: what PX4 says now
        budget = self.budget(speed) if self.accuracy is not None else None
        takeoff = np.array([p[0, 0], p[0, 1], o[2]])
        tr = build_trajectory(p, checker, takeoff=takeoff, speed=speed,
                              velocity_lag=self.velocity_lag[0])
        need = budget.total if budget is not None else 0.0
        # the columns' lowest radius + margin (and a cell) are taking off and landing
        kept, where = trajectory_margin(tr, checker, skip=float(checker.radius) + max(
            need, given or 0.0) + float(checker.map.resolution))
        if margin is not None:
            check_margin(kept, where, budget, given, radius=float(checker.radius))
        tol = goal_tolerance_for(self.accuracy) if goal_tolerance is None else \
            float(goal_tolerance)
        if not (tol > 0 and math.isfinite(tol)):
            raise InputError(f"goal tolerance must be > 0 m, got {goal_tolerance!r}")
        check_landing_surface(checker.map, tr.goal, tol)
        d = p[-1, :2] - p[0, :2]
        yaw = yaw_enu_to_ned(math.atan2(d[1], d[0])) if np.hypot(*d) > 1e-6 else 0.0
        log = FlightLog(log_path, listeners=listeners)
        fl = _Flight(self, checker, tr, o, log, yaw)
        self.client.on_position = fl.record
        try:
            return _fly(fl, speed=speed, tolerance=tol, dwell=dwell, hold_time=hold_time,
                        feedforward=feedforward, on_step=on_step, log_path=log.path,
                        budget=budget, kept=kept)
        finally:
            release_collector()
            self.client.on_position = None
            log.close()


def check_margin(kept: float, where: np.ndarray, budget: TrackingBudget | None,
                 given: float | None, *, radius: float) -> None:
    """Refuse (:class:`MarginError`, one line) a path whose ``kept`` margin is below what the
    tracking budget needs, or a ``given`` margin below the budget."""
    if given is not None and not (math.isfinite(given) and given >= 0):
        raise InputError(f"margin must be metres >= 0, got {given!r}")
    need = budget.total if budget is not None else 0.0
    if given is not None and budget is not None and given < need:
        raise MarginError(
            f"refusing to fly: --margin {given:g} m is below the expected tracking error "
            f"{budget.describe()}; give --margin {math.ceil(need * 100) / 100:g} or more, "
            f"{_ways_out(budget, given)}")
    binding_given = given is not None and (budget is None or given > budget.total)
    need = max(need, given or 0.0)
    if kept + 1e-9 < need:
        at = ", ".join(f"{c:.2f}" for c in where)
        what = f"--margin {need:g} m" if binding_given or budget is None else \
            f"the expected tracking error {budget.describe()}"
        raise MarginError(
            f"refusing to take off: the narrowest passage of the path, at ({at}), leaves "
            f"{kept:.3f} m beyond the {radius:g} m radius, less than {what}; "
            f"{_ways_out(budget, kept)}")


def _ways_out(budget: TrackingBudget | None, room: float) -> str:
    """What would make ``room`` metres of margin enough."""
    if budget is None:
        return "plan with a smaller radius or through wider passages"
    src = budget.accuracy.source
    c0 = control_error(0.0, budget.accuracy.sigma)
    c1 = CONTROL_ERROR[1]
    v = (room - budget.navigation - c0) / c1 if c1 > 0 else math.inf
    slower = (f"a slower --speed ({math.floor(v * 10) / 10:g} m/s or less)"
              if v >= 0.1 else "no speed is slow enough")
    other = "an external position source (--vision: motion capture or visual odometry)" \
        if src != "vision" else "a smaller vehicle or a wider passage"
    return f"ways out: {slower}, {other}"


class _Flight:
    """State of one flight (the phase and setpoint the log records)."""

    def __init__(self, session: FlightSession, checker: Any, trajectory: Trajectory,
                 origin: np.ndarray, log: FlightLog, yaw: float) -> None:
        self.session = session
        self.client = session.client
        self.checker = checker
        self.tr = trajectory
        self.origin = origin
        self.log = log
        self.yaw = yaw
        self.phase = "connect"
        self.setpoint: np.ndarray | None = None
        self.feedforward = True
        self.t_arm = math.nan
        self.t_touchdown = math.nan

    def record(self, st: VehicleState) -> None:
        if st.position is None:
            return
        now = time.monotonic()
        true = self.session.truth_at(now)
        acc = None
        got = self.client.nav_message("ESTIMATOR_STATUS")
        if got is not None:
            acc = (float(got[1].pos_horiz_accuracy), float(got[1].pos_vert_accuracy))
        self.log.record(
            time_boot_ms=st.time_boot_ms, phase=self.phase, custom_mode=st.custom_mode,
            armed=st.armed, landed_state=st.landed_state,
            world=ned_to_enu(st.position, self.origin)[0],
            world_vel=ned_to_enu(st.velocity, (0.0, 0.0, 0.0))[0], ned=st.position,
            setpoint=self.setpoint,
            truth=None if true is None else ned_to_enu(true, self.origin)[0],
            accuracy=acc, t=now)

    def send(self, world_point: np.ndarray, world_velocity: np.ndarray | None) -> None:
        """Set the streamed setpoint: a point of the verified polyline and a velocity
        feed-forward (world ENU m/s; None streams position only)."""
        # the one gate every setpoint passes: it must lie on the verified polyline
        if not self.tr.contains(world_point, tol=1e-6):
            raise FlightError(f"internal error: setpoint {world_point.round(3).tolist()} is not "
                              "on the verified trajectory; refusing to send it")
        self.setpoint = np.array(world_point, dtype=np.float64)
        vel = None if world_velocity is None else enu_to_ned(world_velocity)[0]
        self.client.set_setpoint(enu_to_ned(world_point, self.origin)[0], self.yaw,
                                 velocity=vel)

    def world(self, st: VehicleState) -> np.ndarray:
        return ned_to_enu(st.position, self.origin)[0]

    def vision_fault(self) -> str:
        """Why the vision source counts as lost, or ''."""
        s = self.session
        if s.vision is None:
            return ""
        age = s.vision.age
        if age > s.vision_timeout:
            return (f"the vision source {s.vision.url} went silent ({age:.1f} s without a "
                    f"pose, limit {s.vision_timeout:g} s)")
        return ""


def _wait(client: OffboardClient, what: str, timeout: float,
          done: Callable[[VehicleState], bool], *, vehicle_clock: bool = False,
          require_position: bool = True) -> VehicleState:
    """Poll until ``done(state)``; link loss raises; ``timeout`` in wall or vehicle seconds
    (the vehicle's clock comes with its positions, so without them it is wall time)."""
    vehicle_clock = vehicle_clock and require_position
    t_start = time.monotonic()
    st = client.check_link(require_position=require_position)
    boot0 = st.time_boot_ms
    while True:
        st = client.check_link(require_position=require_position)
        if done(st):
            return st
        elapsed = (st.time_boot_ms - boot0) / 1000.0 if vehicle_clock else \
            time.monotonic() - t_start
        if elapsed > timeout:
            raise VehicleTimeoutError(f"timed out after {timeout:g} s waiting for {what} "
                                      f"(mode {st.mode}, armed {st.armed}, landed state "
                                      f"{st.landed_state})")
        time.sleep(0.02)


def fly_path(path: object, checker: Any, *, connect: str = DEFAULT_CONNECT,
             origin: object | None = None, speed: float = 1.0,
             margin: float | str | None = "auto", goal_tolerance: float | None = None,
             dwell: float = 1.0, truth: str | PoseLink | None = None,
             vision: str | PoseLink | None = None,
             log_path: str | Path | None = None, heartbeat_timeout: float = 10.0,
             link_timeout: float = 2.0, setpoint_rate: float = 20.0, hold_time: float = 1.0,
             estimate_timeout: float = 60.0, feedforward: bool = True,
             client: OffboardClient | None = None,
             on_step: Callable[[SetpointFollower, VehicleState], None] | None = None
             ) -> FlightResult:
    """Open a :class:`FlightSession`, fly ``path`` (world ENU) with it, land, close.

    Parameters
    ----------
    path : (n, 3) float, world ENU waypoints (from a planner: start and goal included).
    checker : CollisionChecker, the map and radius the path was planned with.
    connect : str, pymavlink connection string.
    origin : (3,) float, optional
        World position of the vehicle's local NED origin (where it started). Default
        :func:`default_origin`.
    speed : float, commanded speed, m/s.
    margin : "auto" (default), float or None (no margin check: the controller alone), see
        :meth:`FlightSession.fly`.
    goal_tolerance, dwell : the goal counts as reached when the estimate stays within
        ``goal_tolerance`` m of it for ``dwell`` s.
    truth, vision : pose links, see :class:`FlightSession`.
    log_path : str or Path, optional, CSV flight log (:mod:`~octopilot.flight.log`).
    heartbeat_timeout, link_timeout : float, seconds (see :class:`OffboardClient`).
    setpoint_rate : float, Hz (PX4 needs > 2; 20 by default).
    hold_time : float, seconds of holding before landing on an abort.
    estimate_timeout : float, seconds to wait for PX4's position estimate.
    feedforward : bool
        Stream position and velocity feed-forward (``type_mask`` 2496, default) or position
        only (2552, the vehicle then trails the setpoint by ``v / MPC_XY_P``).
    client : OffboardClient, optional, an unconnected client to use instead of a new one.
    on_step : callable, optional, called each control step with the follower and the state.

    Returns
    -------
    FlightResult

    Raises
    ------
    FlightPlanError
        The path or a column fails verification, or keeps too little margin (nothing sent).
    VehicleTimeoutError
        No heartbeat at the start.
    CommandRejectedError
        OFFBOARD or arming refused (the message names the command and the result).
    FlightAbortedError
        The flight was aborted after take-off (its message says why and whether it landed).
    """
    p = as_points(path, "path")
    o = default_origin(p) if origin is None else as_point(origin, "origin")
    if not (speed > 0 and math.isfinite(speed)):
        raise InputError(f"speed must be > 0 m/s, got {speed!r}")
    # verify before touching the vehicle
    build_trajectory(p, checker, takeoff=np.array([p[0, 0], p[0, 1], o[2]]), speed=speed)
    session = FlightSession(connect, truth=truth, vision=vision,
                            heartbeat_timeout=heartbeat_timeout, link_timeout=link_timeout,
                            setpoint_rate=setpoint_rate, estimate_timeout=estimate_timeout,
                            client=client)
    with session:
        return session.fly(p, checker, origin=o, speed=speed, margin=margin,
                           goal_tolerance=goal_tolerance, dwell=dwell, log_path=log_path,
                           hold_time=hold_time, feedforward=feedforward, on_step=on_step)


def _velocity_lag(client: OffboardClient) -> tuple[float, float]:
    """The vehicle's velocity-loop time constants (1 / MPC_XY_VEL_P_ACC, 1 / MPC_Z_VEL_P_ACC),
    PX4's defaults for what it does not tell."""
    out = list(DEFAULT_VELOCITY_LAG)
    for i, name in enumerate(("MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC")):
        try:
            gain = float(client.get_param(name, timeout=1.0))
        except FlightError:
            continue
        if math.isfinite(gain) and gain > 0:
            out[i] = 1.0 / gain
    return out[0], out[1]


def _retry_temporary(what: Callable[[], None], hint: str) -> None:
    """Run a command, retried while PX4 says "temporarily rejected" (its estimate or its
    health checks are settling) for up to :data:`_OFFBOARD_WAIT` s; then one clear error."""
    from ..errors import CommandRejectedError

    t0 = time.monotonic()
    while True:
        try:
            what()
            return
        except CommandRejectedError as exc:
            if "TEMPORARILY_REJECTED" not in str(exc) or time.monotonic() - t0 > _OFFBOARD_WAIT:
                raise CommandRejectedError(
                    f"{exc} (waited {time.monotonic() - t0:.0f} s; {hint})") from None
            time.sleep(0.5)


def _engage_offboard(fl: _Flight) -> None:
    """OFFBOARD, retried while PX4 says "temporarily rejected"."""
    _retry_temporary(lambda: fl.client.set_mode(PX4_MAIN_OFFBOARD),
                     "PX4 takes OFFBOARD only with a valid local position estimate and a "
                     "setpoint stream")


def settle_collector() -> None:
    """Collect Python's cyclic garbage now, on the ground, and freeze what survives, so that no
    full collection in flight walks it (undone by :func:`release_collector`).

    A full collection runs under the GIL and silences the setpoint stream and the vision
    forwarder for as long as it takes. After numba has compiled a flight's kernels, the garbage
    it leaves (typing records, LLVM modules whose finalizers dispose of them) took 0.97 s to
    collect: a CI run met that collection in flight (a 0.85 s setpoint silence at twice real
    time, where PX4 holds after half a second). Collected here it costs the same, before the
    stream starts; frozen, the objects alive at take-off are not walked again."""
    gc.collect()
    gc.freeze()


def release_collector() -> None:
    """Return the objects :func:`settle_collector` froze to the collector (after a flight)."""
    gc.unfreeze()


def _arm_in_offboard(fl: _Flight, first_setpoint: Callable[[], None]) -> VehicleState:
    """Take off's preliminaries, shared by ``fly`` and ``explore``: send the first setpoint,
    stream it for :data:`_PRESTREAM_S`, switch to OFFBOARD and arm (each retried while PX4
    says "temporarily rejected"; each failure raises naming the command). Returns the armed
    state; on any failure the stream stops and the vehicle is left disarmed."""
    client = fl.client
    try:
        settle_collector()
        fl.phase = "prestream"
        first_setpoint()
        client.start_stream()
        _wait(client, "the setpoint stream to run 1.5 s", _PRESTREAM_S + 5.0,
              lambda s: client.stream_age >= _PRESTREAM_S)
        fl.phase = "offboard"
        _engage_offboard(fl)
        _wait(client, "the HEARTBEAT to show OFFBOARD", 3.0,
              lambda s: s.custom_mode == OFFBOARD_MODE)
        fl.phase = "arm"
        _retry_temporary(client.arm, "PX4 arms only when its preflight and health checks pass")
        return _wait(client, "the HEARTBEAT to show armed", 3.0, lambda s: s.armed)
    except BaseException:
        _stand_down(fl)
        raise


def _fly(fl: _Flight, *, speed: float, tolerance: float, dwell: float, hold_time: float,
         feedforward: bool, on_step: Callable | None, log_path: Path | None,
         budget: TrackingBudget | None, kept: float) -> FlightResult:
    client = fl.client
    st = client.wait_position()
    fl.feedforward = feedforward
    tr = fl.tr
    still = np.zeros(3) if feedforward else None
    if st.armed or st.landed_state not in (0, _LANDED_ON_GROUND):
        raise FlightError(f"the vehicle is already {'armed' if st.armed else 'in the air'} "
                          f"(mode {st.mode}); octopilot flies from the ground, disarmed")
    here = fl.world(st)
    true_ned = fl.session.truth_at(time.monotonic())
    start_tol = _START_TOLERANCE + (budget.navigation if budget is not None else 0.0)
    if true_ned is not None:  # the truth knows better where the vehicle stands
        here, start_tol = ned_to_enu(true_ned, fl.origin)[0], _START_TOLERANCE
    off = float(np.hypot(*(here[:2] - tr.points[0, :2])))
    if off > start_tol:
        raise FlightError(
            f"the vehicle is at world {here.round(2).tolist()} (origin "
            f"{fl.origin.round(3).tolist()} + its local position), {off:.2f} m from the "
            f"take-off column below the path start {tr.points[tr.path_start].round(3).tolist()}; "
            "move it there or give the right --origin")

    # stream the take-off point (on the ground, on the verified column) before Offboard
    st = _arm_in_offboard(fl, lambda: fl.send(tr.points[0], still))
    t_arm_ms = st.time_boot_ms
    fl.t_arm = time.monotonic()

    follower = SetpointFollower(tr, speed=speed, acceptance=tolerance,
                                velocity_lag=fl.session.velocity_lag)
    fl.phase = "follow"
    # vehicle seconds before giving up on the goal: PX4's take-off ramp and the dwell included
    budget_s = 3.0 * tr.length / speed + 30.0 + dwell
    reason = ""
    positions = True  # whether the position stream is still alive
    last_ms = st.time_boot_ms
    inside_since: int | None = None  # time_boot_ms the estimate entered the goal tolerance
    nav_limit = None if budget is None else max(kept, budget.total)
    degraded_since: float | None = None  # wall time the accuracy first exceeded the limit
    try:
        while True:
            try:
                st = client.check_link()
            except VehicleTimeoutError as exc:
                if client.state().heartbeat_age <= client.link_timeout:
                    # positions stopped but the autopilot still talks: hold and land it
                    reason, positions = str(exc), False
                    break
                client.stop_stream()  # blind: let PX4's offboard-loss failsafe act
                fl.phase = "lost"
                raise FlightAbortedError(
                    f"flight aborted: {exc}; stopped advancing and stopped the setpoint stream "
                    "so the autopilot's own offboard-loss failsafe takes over",
                    reason=str(exc)) from None
            reason = fl.vision_fault()  # first: PX4's own failsafe follows from it
            if reason:
                _raise_if_autopilot_silent(fl)
                break
            reason = _mode_fault(client, st)
            if reason:
                break
            if nav_limit is not None:
                why = _accuracy_fault(fl, budget, nav_limit)
                now = time.monotonic()
                if not why:
                    degraded_since = None
                elif degraded_since is None:
                    degraded_since = now
                elif now - degraded_since >= _DEGRADED_FOR:  # EKF2's figure flickers
                    reason = why
                    break
            pos = fl.world(st)
            dt = max(st.time_boot_ms - last_ms, 0) / 1000.0
            last_ms = st.time_boot_ms
            if follower.at_end and float(np.linalg.norm(pos - tr.goal)) <= tolerance:
                if inside_since is None:
                    inside_since = st.time_boot_ms
                if (st.time_boot_ms - inside_since) / 1000.0 >= dwell:
                    break
            else:
                inside_since = None
            point = follower.step(pos, dt)
            fl.send(point, follower.velocity if feedforward else None)
            if on_step is not None:
                on_step(follower, st)
            if (st.time_boot_ms - t_arm_ms) / 1000.0 > budget_s:
                reason = (f"the goal was not reached within {budget_s:.0f} s (vehicle "
                          f"{float(np.linalg.norm(pos - tr.goal)):.2f} m from it, tolerance "
                          f"{tolerance:g} m held {dwell:g} s)")
                break
            # one step per position report: the vehicle's clock sets the setpoint rate
            client.wait_position_after(last_ms, timeout=0.05)
    except KeyboardInterrupt:
        reason = "interrupted (Ctrl-C)"
    except FlightAbortedError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever broke, the vehicle is held and landed
        reason = f"internal error in the flight loop ({type(exc).__name__}: {exc})"

    if reason:
        _abort(fl, reason, hold_time, positions=positions)
    # 3. down the verified landing column in Offboard, then Land for the last few decimetres
    try:
        _descend(fl, tolerance)
    except KeyboardInterrupt:
        _abort(fl, "interrupted (Ctrl-C) while descending", hold_time)
    except FlightAbortedError:
        raise
    except Exception as exc:  # noqa: BLE001
        _abort(fl, f"internal error while descending ({type(exc).__name__}: {exc})", 0.0)
    fl.phase = "land"
    try:
        client.land()
        st = _wait(client, "touchdown and auto-disarm", 10.0 + tr.goal[2] / 0.3,
                   lambda s: s.landed_state == _LANDED_ON_GROUND and not s.armed,
                   vehicle_clock=True)
        # the log ends on the ground, disarmed: the heartbeat that said so may come after
        # the last position row
        fl.record(st)
    except KeyboardInterrupt:
        raise FlightAbortedError("interrupted while landing: the vehicle is in AUTO.LAND, "
                                 "watch it", reason="interrupted") from None
    except FlightError as exc:  # Land refused, no ACK, no touchdown seen: _abort retries
        _abort(fl, f"landing: {exc}", 0.0)
    fl.t_touchdown = time.monotonic()
    client.stop_stream()
    fl.phase = "done"
    return _result(fl, t_arm_ms, st.time_boot_ms, speed, log_path, budget=budget, kept=kept,
                   tolerance=tolerance)


def _mode_fault(client: OffboardClient, st: VehicleState) -> str:
    """Why a flight in Offboard must stop (it left Offboard, it disarmed: what PX4 said of
    it), or ""."""
    if st.custom_mode != OFFBOARD_MODE:
        return f"the vehicle left Offboard (now {st.mode})"
    if not st.armed:
        return "the vehicle disarmed in flight" + _crash_texts(client)
    return ""


def _stand_down(fl: _Flight) -> None:
    """Before take-off something failed: disarm a vehicle still on the ground (best effort),
    stop the stream."""
    client = fl.client
    try:
        st = client.state()
        if st.armed and st.landed_state in (0, _LANDED_ON_GROUND):
            client.disarm()
    except FlightError:
        pass
    finally:
        client.stop_stream()


def _descend(fl: _Flight, tolerance: float) -> None:
    """Lower the setpoint down the landing column to :data:`_LAND_HEIGHT` above its bottom at
    :data:`_DESCENT_SPEED`, and wait (up to a few seconds) for the vehicle to follow; the
    abort rules of the flight hold throughout."""
    client, tr = fl.client, fl.tr
    top, bottom = tr.landing[0], tr.landing[1]
    z_end = min(top[2], bottom[2] + _LAND_HEIGHT)
    if top[2] - z_end < 1e-3:
        return
    fl.phase = "descend"
    last_ms = client.state().time_boot_ms
    z = float(top[2])
    settle_ms = None
    while True:
        try:
            st = client.check_link()
        except VehicleTimeoutError as exc:
            if client.state().heartbeat_age <= client.link_timeout:
                _abort(fl, f"{exc} while descending", 1.0, positions=False)
            client.stop_stream()
            fl.phase = "lost"
            raise FlightAbortedError(f"flight aborted while descending: {exc}; stopped the "
                                     "setpoint stream so the autopilot's own offboard-loss "
                                     "failsafe takes over", reason=str(exc)) from None
        if not st.armed:
            _abort(fl, "the vehicle disarmed while descending" + _crash_texts(client), 1.0)
        if st.custom_mode != OFFBOARD_MODE:
            _abort(fl, f"the vehicle left Offboard while descending (now {st.mode})", 1.0)
        why = fl.vision_fault()
        if why:
            _raise_if_autopilot_silent(fl)
            _abort(fl, why, 1.0)
        dt = max(st.time_boot_ms - last_ms, 0) / 1000.0
        last_ms = st.time_boot_ms
        z = max(z - _DESCENT_SPEED * dt, z_end)
        at_end = z <= z_end
        point = np.array([top[0], top[1], z])
        fl.send(point, np.array([0.0, 0.0, 0.0 if at_end else -_DESCENT_SPEED])
                if fl.feedforward else None)
        if at_end:
            settle_ms = st.time_boot_ms if settle_ms is None else settle_ms
            if abs(fl.world(st)[2] - z_end) <= max(tolerance, 0.1) or \
                    (st.time_boot_ms - settle_ms) / 1000.0 > 3.0:
                return
        client.wait_position_after(last_ms, timeout=0.05)


#: seconds to keep watching the positions after the vision source fell silent (above)
_SILENT_AUTOPILOT_WAIT = 0.3
#: the slowest position stream period a live PX4 gives, seconds (LOCAL_POSITION_NED at 20 Hz+)
_POSITION_PERIOD = 0.05


def _raise_if_autopilot_silent(fl: _Flight) -> None:
    """The vision source fell silent: if the autopilot did too (PX4 SIH's truth comes from
    PX4 itself), nobody can be commanded: stop streaming and raise at once."""
    st = fl.client.state()
    limit = fl.session.vision_timeout
    # positions come at 20-30 Hz and EKF2 coasts for seconds without vision: positions gone
    # as long as the vision source means the link or the autopilot is gone. When both stop
    # at once (PX4 killed, with SIH's truth as the vision source), the last position may be a
    # few ms younger than the last pose: watch the positions a little longer before deciding
    end = time.monotonic() + _SILENT_AUTOPILOT_WAIT
    while st.position_age <= limit and st.position_age > 2.0 * _POSITION_PERIOD \
            and time.monotonic() < end:
        time.sleep(0.01)
        st = fl.client.state()
    if st.position_age > limit:
        fl.client.stop_stream()
        fl.phase = "lost"
        msg = (f"lost the vehicle: no LOCAL_POSITION_NED for {st.position_age:.1f} s and no "
               f"pose from the vision source either")
        raise FlightAbortedError(f"flight aborted: {msg}; stopped advancing and stopped the "
                                 "setpoint stream so the autopilot's own offboard-loss "
                                 "failsafe takes over", reason=msg)


def _accuracy_fault(fl: _Flight, budget: TrackingBudget, limit: float) -> str:
    """Why the navigation accuracy is now too poor for the margin the path keeps, or ''."""
    got = fl.client.nav_message("ESTIMATOR_STATUS")
    if got is None or got[0] > 2.0:
        return ""
    acc = NavAccuracy(float(got[1].pos_horiz_accuracy), float(got[1].pos_vert_accuracy),
                      budget.accuracy.source)
    now = tracking_budget(acc, budget.speed)
    if now.total > limit + 1e-9:
        return (f"the navigation accuracy degraded in flight: the expected tracking error is "
                f"now {now.describe()}, more than the {limit:.3f} m the path keeps")
    return ""


def _crash_texts(client: OffboardClient) -> str:
    """What the vehicle said about a crash (its last two such STATUSTEXTs), or ''."""
    said = [t for t in client.statustexts() if any(w in t.lower() for w in _CRASH_WORDS)]
    return f"; vehicle says: {'; '.join(said[-2:])!r}" if said else ""


def _abort(fl: _Flight, reason: str, hold_time: float, *, positions: bool = True) -> None:
    """Stop advancing, hold, land; always raises :class:`FlightAbortedError`.

    ``positions`` False: the position stream is gone, only HEARTBEAT and EXTENDED_SYS_STATE
    tell how the landing goes."""
    client = fl.client
    fl.phase = "abort"
    landed = False
    detail = ""
    if fl.session.vision is not None and fl.vision_fault():
        positions = False  # PX4's estimate fades without the vision it was fusing
    if fl.setpoint is not None:  # hold where the setpoint is: no feed-forward any more
        fl.send(fl.setpoint, np.zeros(3) if fl.feedforward else None)
    try:
        st = client.check_link(require_position=positions)
        if not st.armed:  # nothing flies it any more, Land would be refused: wait for it
            _wait(client, "the disarmed vehicle to be on the ground", 30.0,
                  lambda s: s.landed_state == _LANDED_ON_GROUND, vehicle_clock=True,
                  require_position=positions)
            detail = "disarmed, so no landing commanded; it is on the ground"
        elif decode_custom_mode(st.custom_mode)[0] in _MANUAL_MAINS:
            detail = (f"the pilot has it in {st.mode}: octopilot commands nothing more "
                      "(stopped its setpoint stream)")
            client.stop_stream()
            raise FlightAbortedError(f"flight aborted: {reason}; {detail}", reason=reason)
        else:
            if st.custom_mode not in (OFFBOARD_MODE, HOLD_MODE, LAND_MODE):
                try:  # in Offboard the frozen setpoint holds it where it is
                    client.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)  # hold before landing
                except FlightError:
                    pass
            time.sleep(hold_time)
            client.land()
            _wait(client, "touchdown and auto-disarm", 30.0,
                  lambda s: s.landed_state == _LANDED_ON_GROUND and not s.armed,
                  vehicle_clock=True, require_position=positions)
            detail = "held, then landed"
        landed = True
    except KeyboardInterrupt:
        detail = "interrupted again while landing: check the vehicle"
    except FlightError as exc:
        detail = f"could not confirm the landing: {exc}"
    finally:
        client.stop_stream()
    st = client.state()
    where = ""
    true_ned = fl.session.truth_at(time.monotonic())
    if true_ned is not None:
        where = f" at world {ned_to_enu(true_ned, fl.origin)[0].round(2).tolist()} (truth)"
    elif st.position is not None:
        where = f" at world {fl.world(st).round(2).tolist()} ({mode_name(st.custom_mode)})"
    raise FlightAbortedError(f"flight aborted: {reason}; {detail}{where}", reason=reason,
                             landed=landed)


def _until_touchdown(truth: np.ndarray, fl: _Flight) -> np.ndarray:
    """The true track up to its touchdown on the surface below the goal.

    A simulator that does not know the map (PX4 SIH: flat ground) lets the vehicle sink
    through an obstacle it lands on, or 0.1-0.2 m into its ground; the flight ended when the
    truth reached the surface it lands on, so the track is cut there."""
    from ._model import support_height_py

    goal = fl.tr.goal
    surface = support_height_py(fl.checker.map, goal[0], goal[1], goal[2],
                                min(GROUND_Z, float(fl.origin[2])))
    # the landing column's end: within a cell of it horizontally, at or below its surface
    near = np.hypot(truth[:, 0] - goal[0], truth[:, 1] - goal[1]) <= \
        max(fl.tr.radius, 4 * float(fl.checker.map.resolution))
    below = np.flatnonzero(near & (truth[:, 2] <= surface + 0.02))
    past_climb = np.flatnonzero(truth[:, 2] > surface + 0.1)
    if len(below) and len(past_climb):
        later = below[below > past_climb[0]]
        if len(later):
            return truth[: max(int(later[0]), 1)]
    return truth


def largest_gap(times: list[float], t0: float, t1: float) -> float:
    """The longest wall-clock silence in ``times`` (sorted) over [t0, t1], the window's ends
    counting as sends (nan for an empty window)."""
    if not (t1 > t0):
        return math.nan
    t = np.asarray(times, dtype=np.float64)
    t = np.concatenate([[t0], t[(t > t0) & (t < t1)], [t1]])
    return float(np.diff(t).max())


def grown_checker(checker: Any, points: np.ndarray) -> Any:
    """``checker``, or where ``points`` come within its ball and two cells of its dense map's
    faces, a checker of its radius on that map grown past every point by as much (the sim's
    own padding, unknown cells as the map counts them): outside its grid a checker answers 0,
    and flights go to the map's faces (a warehouse explore flight 0.11 m past one had read
    "clearance 0.000 m" where the sim, padded, saw 0.423 m)."""
    from ..collision import CollisionChecker
    from ..occupancy import OccupancyMap

    m = checker.map
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not isinstance(m, OccupancyMap) or not len(pts):
        return checker
    reach = checker.radius + 2.0 * m.resolution
    lo, hi = m.origin, m.origin + np.array(m.shape) * m.resolution
    if np.all(pts.min(axis=0) - reach >= lo) and np.all(pts.max(axis=0) + reach <= hi):
        return checker
    lo = np.minimum(lo, pts.min(axis=0) - reach)
    hi = np.maximum(hi, pts.max(axis=0) + reach)
    return CollisionChecker(m.cropped(np.stack([lo, hi])), checker.radius)


def stream_gaps(fl: Any) -> dict[str, float]:
    """The largest silence of the setpoint stream and of the vision forwarder (nan without
    one) from arming to touchdown, wall seconds. PX4 holds after COM_OF_LOSS_T (1 s) without
    setpoints and loses its position a second after the last vision pose."""
    t0, t1 = fl.t_arm, fl.t_touchdown
    fw = fl.session.forwarder
    return {"setpoint_gap_max_s": largest_gap(fl.client.setpoint_times, t0, t1),
            "vision_gap_max_s": largest_gap(fw.send_times, t0, t1) if fw is not None
            else math.nan}


def _result(fl: _Flight, t_arm_ms: int, t_end_ms: int, speed: float,
            log_path: Path | None, *, budget: TrackingBudget | None, kept: float,
            tolerance: float) -> FlightResult:
    a = fl.log.arrays()
    sel = (a["time_boot_ms"] >= t_arm_ms) & (a["time_boot_ms"] <= t_end_ms)
    track = np.stack([a["x"][sel], a["y"][sel], a["z"][sel]], axis=1)
    times = (a["time_boot_ms"][sel] - t_arm_ms) / 1000.0
    if len(track) == 0:
        raise FlightError("the flight log holds no position between arming and touchdown")
    polyline = fl.tr.verified_polyline
    r = fl.checker.radius
    ground = min(GROUND_Z, fl.origin[2])

    def figures(points: np.ndarray) -> tuple[float, float]:
        dev = polyline_distance(points, polyline)
        clearance = grown_checker(fl.checker, points).clearance(points)
        height = points[:, 2] - support_heights(fl.checker.map, points, ground)
        up = airborne(height, clearance, r)
        return float(dev.max()), float(clearance[up].min() if up.any() else clearance.min())

    max_dev, min_clear = figures(_until_touchdown(track, fl))
    truth = None
    true_dev = true_clear = math.nan
    end = track[-1]
    if fl.session.truth is not None:
        _, ned = fl.session.truth_since(fl.t_arm, fl.t_touchdown)
        if len(ned):
            truth = _until_touchdown(ned_to_enu(ned, fl.origin), fl)
            true_dev, true_clear = figures(truth)
            end = truth[-1]
            truth.setflags(write=False)
    origin = fl.origin.copy()
    for arr in (track, times, origin):
        arr.setflags(write=False)
    return FlightResult(
        flight_time_s=(t_end_ms - t_arm_ms) / 1000.0,
        max_deviation=max_dev, min_clearance=min_clear,
        goal_error=float(np.linalg.norm(track - fl.tr.goal, axis=1).min()),
        track=track, track_time=times, path=fl.tr.points[fl.tr.path_start:],
        trajectory=fl.tr, origin=origin, speed=speed, log_path=log_path,
        setpoints_sent=fl.client.setpoints_sent, truth=truth, true_min_clearance=true_clear,
        true_max_deviation=true_dev,
        landing_error=float(np.hypot(*(end[:2] - fl.tr.goal[:2]))),
        budget=budget, margin=kept, goal_tolerance=tolerance, stats=stream_gaps(fl))
