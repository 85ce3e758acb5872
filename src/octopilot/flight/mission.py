"""Fly a verified path with PX4 Offboard: take off, follow, land; abort safely on trouble.

Sequence: verify the path and its take-off and landing columns; connect and wait for the
HEARTBEAT; check the vehicle stands disarmed below the path start; stream the take-off point
for 1.5 s; OFFBOARD; arm; advance the setpoint (position and velocity feed-forward) up the
take-off column and along the path (:class:`~octopilot.flight.follow.SetpointFollower`), one
step per LOCAL_POSITION_NED, timed by the autopilot's clock, so a sped-up simulator gets as
many setpoints per simulated second as a real vehicle per second; at the goal
``MAV_CMD_NAV_LAND``; wait for landed state "on ground" and the auto-disarm.

Abort (position stream or heartbeat silent for ``link_timeout`` = 2 s, vehicle out of
Offboard, disarmed in the air, Ctrl-C, goal not reached in time): the setpoint stops
advancing, its feed-forward drops to zero, and it stays where it is on the path for
``hold_time``, then the client commands Land
and waits for the touchdown; :class:`FlightAbortedError` says why (for a vehicle that
disarmed in the air, with what it said: a crash, a collision). A disarmed vehicle gets no Land
command: the client waits for it to be on the ground. With the link lost there is
nobody to command: the client stops streaming so PX4's own offboard-loss failsafe takes over,
and raises at once.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import as_point, as_points
from ..errors import FlightError, InputError, VehicleTimeoutError
from ._model import GROUND_Z, airborne, support_heights
from .follow import (
    DEFAULT_VELOCITY_LAG,
    SetpointFollower,
    Trajectory,
    build_trajectory,
    polyline_distance,
)
from .frames import (
    HOLD_MODE,
    LAND_MODE,
    OFFBOARD_MODE,
    PX4_MAIN_OFFBOARD,
    enu_to_ned,
    mode_name,
    ned_to_enu,
    yaw_enu_to_ned,
)
from .log import FlightLog
from .offboard import DEFAULT_CONNECT, OffboardClient, VehicleState

__all__ = ["FlightResult", "FlightAbortedError", "fly_path", "default_origin",
           "plan_for_flight", "TRACKING_ERROR_BOUND"]

#: Largest distance (m) between the flown track and the verified path that octopilot's own
#: tests accept at speeds up to 2 m/s against ``octopilot sim`` (PX4 default gains, position
#: and velocity feed-forward); the track's clearance is then at least ``radius -
#: TRACKING_ERROR_BOUND`` because clearance is 1-Lipschitz. Measured with `octopilot fly`
#: against `octopilot sim --speedup 5`: 0.04 to 0.07 m on the test zone's scenarios A-F at 1
#: and 2 m/s (0.11 to 0.17 m with position-only setpoints; ``benchmarks/bench_flight.py``);
#: up to 0.07 m on the tests' paths.
#: A real vehicle adds its estimator's error, wind and its own gains.
TRACKING_ERROR_BOUND = 0.1



def plan_for_flight(occupancy: Any, radius: float, start: object, goal: object, *,
                    planner: str = "thetastar", margin: float = TRACKING_ERROR_BOUND,
                    seed: int | None = None, time_limit: float | None = None,
                    **options: Any) -> tuple[Any, float]:
    """Plan a path to fly, keeping ``margin`` metres of clearance beyond ``radius`` where
    there is room, so that the flown track keeps the full radius.

    A path planned for the vehicle's bare radius passes obstacles at that radius (the shortest
    paths graze corners), so any tracking error takes the vehicle inside it. This plans for
    ``radius + margin`` first (``margin`` defaults to :data:`TRACKING_ERROR_BOUND`), then, when
    no path fits (a passage narrower than the margin allows, or a start or goal closer than it
    to an obstacle), for ``radius + margin / 2`` and for ``radius`` alone; a path planned with
    less than ``margin`` is then pushed away from obstacles where there is room
    (:func:`octopilot.postprocess.add_clearance`) and verified for ``radius``.

    Returns ``(result, margin kept)``: the result (its path the one to fly; for a solved one,
    the smallest clearance along the path less ``radius``, capped at ``margin``), or the bare
    radius's unsolved result and 0 (its status says why).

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
    from ..postprocess import add_clearance, oversample

    radius = as_radius(radius, "radius")
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
        raise InputError(f"margin must be a number of metres >= 0, got {margin!r}")
    margins = [float(margin), 0.5 * float(margin), 0.0] if margin > 0 else [0.0]
    res = None
    for m in margins:
        res = make_planner(planner, CollisionChecker(occupancy, radius + m), **options).solve(
            start, goal, seed=seed, time_limit=time_limit)
        if res:
            break
    assert res is not None
    if not res:
        return res, 0.0
    if m == margin:
        return res, float(margin)  # every segment is free for radius + margin
    bare = CollisionChecker(occupancy, radius)
    path = add_clearance(res.path, bare, float(margin))
    res = dataclasses.replace(res, path=path, length=path_length(path),
                              stats={**res.stats, "planned_margin": m,
                                     "pushed_to_margin": float(margin)})
    low = float(bare.clearance(oversample(path, 0.25 * occupancy.resolution)).min())
    return res, round(min(float(margin), max(0.0, low - radius)), 3)


_LANDED_ON_GROUND = 1
_PRESTREAM_S = 1.5  # PX4 wants > 1 s of stream before Offboard; margin for jitter
_START_TOLERANCE = 0.5  # m, vehicle vs take-off column, horizontally
#: words of the STATUSTEXTs that say why a vehicle disarmed in the air (``octopilot sim``'s
#: "Collision at ...", PX4's "Failure detector ..." and "Critical failure detected ...")
_CRASH_WORDS = ("collision", "crash", "failure")


class FlightAbortedError(FlightError):
    """The flight was aborted; ``reason`` says why, ``landed`` whether touchdown was confirmed."""

    def __init__(self, message: str, *, reason: str = "", landed: bool = False) -> None:
        super().__init__(message)
        self.reason = reason
        self.landed = landed


@dataclass(frozen=True)
class FlightResult:
    """What one flight did.

    Attributes
    ----------
    flight_time_s : float, vehicle seconds from arming to touchdown.
    max_deviation : float, metres, largest distance of the flown track from the verified
        trajectory (take-off column, path, landing column).
    min_clearance : float, metres, smallest distance of the airborne part of the flown track
        to a blocked cell: positions less than a radius above the surface below them (a
        blocked cell's top or the ground) with that surface nearest are the vehicle standing,
        taking off or landing on it, not counted (:func:`~._model.airborne`).
    goal_error : float, metres, closest approach of the track to the goal.
    track : (n, 3) float64, world ENU positions from arming to touchdown.
    track_time : (n,) float64, vehicle seconds of ``track`` (from arming).
    path : (m, 3) float64, the path flown (world ENU).
    trajectory : Trajectory, the verified schedule.
    origin : (3,) float64, world position of the vehicle's local origin.
    speed : float, commanded speed, m/s.
    log_path : Path or None.
    setpoints_sent : int.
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


def default_origin(path: object) -> np.ndarray:
    """The ground point (z = 0) below the path's start: where the study's vehicle started."""
    p = as_points(path, "path")
    return np.array([p[0, 0], p[0, 1], 0.0])


class _Flight:
    """State of one flight (the phase and setpoint the log records)."""

    def __init__(self, client: OffboardClient, checker: Any, trajectory: Trajectory,
                 origin: np.ndarray, log: FlightLog, yaw: float) -> None:
        self.client = client
        self.checker = checker
        self.tr = trajectory
        self.origin = origin
        self.log = log
        self.yaw = yaw
        self.phase = "connect"
        self.setpoint: np.ndarray | None = None
        # what the corner speed limits and the feed-forward lead assume (PX4 defaults until
        # the vehicle tells its MPC_XY_VEL_P_ACC and MPC_Z_VEL_P_ACC)
        self.velocity_lag = DEFAULT_VELOCITY_LAG
        self.feedforward = True

    def record(self, st: VehicleState) -> None:
        if st.position is None:
            return
        self.log.record(
            time_boot_ms=st.time_boot_ms, phase=self.phase, custom_mode=st.custom_mode,
            armed=st.armed, landed_state=st.landed_state,
            world=ned_to_enu(st.position, self.origin)[0],
            world_vel=ned_to_enu(st.velocity, (0.0, 0.0, 0.0))[0], ned=st.position,
            setpoint=self.setpoint)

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
             origin: object | None = None, speed: float = 1.0, acceptance: float = 0.05,
             log_path: str | Path | None = None, heartbeat_timeout: float = 10.0,
             link_timeout: float = 2.0, setpoint_rate: float = 20.0, hold_time: float = 1.0,
             feedforward: bool = True, client: OffboardClient | None = None,
             on_step: Callable[[SetpointFollower, VehicleState], None] | None = None
             ) -> FlightResult:
    """Verify ``path`` (world ENU) against ``checker``, fly it with PX4 Offboard, land.

    Parameters
    ----------
    path : (n, 3) float, world ENU waypoints (from a planner: start and goal included).
    checker : CollisionChecker, the map and radius the path was planned with.
    connect : str, pymavlink connection string.
    origin : (3,) float, optional
        World position of the vehicle's local NED origin (where it started). Default
        :func:`default_origin`.
    speed : float, commanded speed, m/s. acceptance : float, goal acceptance radius, m.
    log_path : str or Path, optional, CSV flight log (:mod:`~octopilot.flight.log`).
    heartbeat_timeout, link_timeout : float, seconds (see :class:`OffboardClient`).
    setpoint_rate : float, Hz (PX4 needs > 2; 20 by default).
    hold_time : float, seconds of holding before landing on an abort.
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
        The path or a column fails verification (nothing was sent).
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
    takeoff = np.array([p[0, 0], p[0, 1], o[2]])
    tr = build_trajectory(p, checker, takeoff=takeoff, speed=speed)
    d = p[-1, :2] - p[0, :2]
    yaw = yaw_enu_to_ned(math.atan2(d[1], d[0])) if np.hypot(*d) > 1e-6 else 0.0

    log = FlightLog(log_path)
    if client is None:
        client = OffboardClient(connect, heartbeat_timeout=heartbeat_timeout,
                                link_timeout=link_timeout, setpoint_rate=setpoint_rate)
    fl = _Flight(client, checker, tr, o, log, yaw)
    client.on_position = fl.record
    try:
        client.connect()
        return _fly(fl, speed=speed, acceptance=acceptance, hold_time=hold_time,
                    feedforward=feedforward, on_step=on_step, log_path=log.path)
    finally:
        client.close()
        log.close()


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


def _fly(fl: _Flight, *, speed: float, acceptance: float, hold_time: float,
         feedforward: bool, on_step: Callable | None, log_path: Path | None) -> FlightResult:
    client = fl.client
    st = client.wait_position()
    # corner speed limits and the feed-forward lead assume the vehicle's velocity loop: ask it
    lag = _velocity_lag(client)
    if abs(lag[0] - fl.velocity_lag[0]) > 1e-3:
        fl.tr = build_trajectory(fl.tr.points[fl.tr.path_start:], fl.checker,
                                 takeoff=fl.tr.points[0], speed=speed, velocity_lag=lag[0])
    fl.velocity_lag = lag
    fl.feedforward = feedforward
    tr = fl.tr
    still = np.zeros(3) if feedforward else None
    if st.armed or st.landed_state not in (0, _LANDED_ON_GROUND):
        raise FlightError(f"the vehicle is already {'armed' if st.armed else 'in the air'} "
                          f"(mode {st.mode}); octopilot flies from the ground, disarmed")
    here = fl.world(st)
    off = float(np.hypot(*(here[:2] - tr.points[0, :2])))
    if off > _START_TOLERANCE:
        raise FlightError(
            f"the vehicle is at world {here.round(2).tolist()} (origin "
            f"{fl.origin.round(3).tolist()} + its local position), {off:.2f} m from the "
            f"take-off column below the path start {tr.points[tr.path_start].round(3).tolist()}; "
            "move it there or give the right --origin")

    # 1. stream the take-off point (on the ground, on the verified column) before Offboard
    fl.phase = "prestream"
    fl.send(tr.points[0], still)
    client.start_stream()
    _wait(client, "the setpoint stream to run 1.5 s", _PRESTREAM_S + 5.0,
          lambda s: client.stream_age >= _PRESTREAM_S)
    # 2. OFFBOARD, then arm (both raise CommandRejectedError naming the command and result)
    fl.phase = "offboard"
    client.set_mode(PX4_MAIN_OFFBOARD)
    _wait(client, "the HEARTBEAT to show OFFBOARD", 3.0,
          lambda s: s.custom_mode == OFFBOARD_MODE)
    fl.phase = "arm"
    client.arm()
    st = _wait(client, "the HEARTBEAT to show armed", 3.0, lambda s: s.armed)
    t_arm_ms = st.time_boot_ms

    follower = SetpointFollower(tr, speed=speed, acceptance=acceptance,
                                velocity_lag=fl.velocity_lag)
    fl.phase = "follow"
    budget = 3.0 * tr.length / speed + 30.0  # vehicle seconds before giving up on the goal
    reason = ""
    positions = True  # whether the position stream is still alive
    last_ms = st.time_boot_ms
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
            if st.custom_mode != OFFBOARD_MODE:
                reason = f"the vehicle left Offboard (now {st.mode})"
                break
            if not st.armed:
                reason = "the vehicle disarmed in flight" + _crash_texts(client)
                break
            pos = fl.world(st)
            vel = None if st.velocity is None else ned_to_enu(st.velocity)[0]
            if follower.reached(pos, vel):
                break
            dt = max(st.time_boot_ms - last_ms, 0) / 1000.0
            last_ms = st.time_boot_ms
            point = follower.step(pos, dt)
            fl.send(point, follower.velocity if feedforward else None)
            if on_step is not None:
                on_step(follower, st)
            if (st.time_boot_ms - t_arm_ms) / 1000.0 > budget:
                reason = (f"the goal was not reached within {budget:.0f} s "
                          f"(vehicle {float(np.linalg.norm(pos - tr.goal)):.2f} m from it)")
                break
            # one step per position report: the vehicle's clock sets the setpoint rate
            client.wait_position_after(last_ms, timeout=0.05)
    except KeyboardInterrupt:
        reason = "interrupted (Ctrl-C)"

    if reason:
        _abort(fl, reason, hold_time, positions=positions)
    # 3. land at the goal (PX4 AUTO.LAND, vertical; the column below the goal was verified)
    fl.phase = "land"
    try:
        client.land()
        st = _wait(client, "touchdown and auto-disarm", 10.0 + tr.goal[2] / 0.3,
                   lambda s: s.landed_state == _LANDED_ON_GROUND and not s.armed,
                   vehicle_clock=True)
    except KeyboardInterrupt:
        raise FlightAbortedError("interrupted while landing: the vehicle is in AUTO.LAND, "
                                 "watch it", reason="interrupted") from None
    client.stop_stream()
    fl.phase = "done"
    return _result(fl, t_arm_ms, st.time_boot_ms, speed, log_path)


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
    if fl.setpoint is not None:  # hold where the setpoint is: no feed-forward any more
        fl.send(fl.setpoint, np.zeros(3) if fl.feedforward else None)
    try:
        st = client.check_link(require_position=positions)
        if not st.armed:  # nothing flies it any more, Land would be refused: wait for it
            _wait(client, "the disarmed vehicle to be on the ground", 30.0,
                  lambda s: s.landed_state == _LANDED_ON_GROUND, vehicle_clock=True,
                  require_position=positions)
            detail = "disarmed, so no landing commanded; it is on the ground"
        else:
            if st.custom_mode not in (OFFBOARD_MODE, HOLD_MODE, LAND_MODE):
                try:  # in Offboard the frozen setpoint holds it where it is
                    client.set_mode(4, 3)  # AUTO.LOITER: hold before landing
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
    where = "" if st.position is None else \
        f" at world {fl.world(st).round(2).tolist()} ({mode_name(st.custom_mode)})"
    raise FlightAbortedError(f"flight aborted: {reason}; {detail}{where}", reason=reason,
                             landed=landed)


def _result(fl: _Flight, t_arm_ms: int, t_end_ms: int, speed: float,
            log_path: Path | None) -> FlightResult:
    a = fl.log.arrays()
    sel = (a["time_boot_ms"] >= t_arm_ms) & (a["time_boot_ms"] <= t_end_ms)
    track = np.stack([a["x"][sel], a["y"][sel], a["z"][sel]], axis=1)
    times = (a["time_boot_ms"][sel] - t_arm_ms) / 1000.0
    if len(track) == 0:
        raise FlightError("the flight log holds no position between arming and touchdown")
    dev = polyline_distance(track, fl.tr.verified_polyline)
    clearance = fl.checker.clearance(track)
    height = track[:, 2] - support_heights(fl.checker.map, track, min(GROUND_Z, fl.origin[2]))
    up = airborne(height, clearance, fl.checker.radius)
    origin = fl.origin.copy()
    for arr in (track, times, origin):
        arr.setflags(write=False)
    return FlightResult(
        flight_time_s=(t_end_ms - t_arm_ms) / 1000.0,
        max_deviation=float(dev.max()),
        min_clearance=float(clearance[up].min() if up.any() else clearance.min()),
        goal_error=float(np.linalg.norm(track - fl.tr.goal, axis=1).min()),
        track=track, track_time=times, path=fl.tr.points[fl.tr.path_start:],
        trajectory=fl.tr, origin=origin, speed=speed, log_path=log_path,
        setpoints_sent=fl.client.setpoints_sent)
