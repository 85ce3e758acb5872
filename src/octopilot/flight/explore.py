"""Fly to a goal through a world never seen before: sense, map, replan, never enter the unseen.

The vehicle starts with an empty map. Each sensor frame (:mod:`octopilot.sensors`, ray-cast
against the ground-truth map from the vehicle's *true* pose, as a real camera sees from where
the vehicle really is) is integrated at the vehicle's *estimated* pose into its own map
(:class:`~octopilot.mapping.LiveMap`: OctoMap's sensor model, the clearance field updated for
the cells that changed). Plans are made on that map with unknown space free (optimistic).

Safety rule (stated, and checked by :meth:`Explorer.setpoint_gate` on every setpoint):

- the setpoint only moves along the current plan, and only as far as a ball of the vehicle's
  radius plus its tracking budget stays inside cells the map has *observed free*
  (:meth:`~octopilot.mapping.LiveMap.known_free_reach`);
- its speed is at most ``sqrt(2 a d)``, ``d`` the observed-free distance left ahead and ``a``
  the braking the explorer counts on (1 m/s^2, a third of PX4's ``MPC_ACC_HOR``): wherever
  it is, it can stop inside observed-free space;
- with a depth camera the vehicle yaws to look along the path and does not advance while the
  path ahead lies more than 25 degrees off its heading (the camera sees 43.5 degrees to
  each side); where nothing ahead can be observed it stops, turns a full circle to look, and
  then plans through observed-free space only;
- the take-off column above the start, and a ball around the start (:func:`start_room`:
  1.4 m for the depth camera and a 0.45 m ball at 0.1 m) cut to the layer the vehicle's ball
  sweeps at the start's height, are the one space taken on trust: the operator puts the
  vehicle where it can take off and start moving (a forward camera cannot see straight up,
  nor the top, bottom and sides of the vehicle's own ball until it has moved most of a
  metre). They are marked observed free before the flight; what a frame then sees occupied
  there is occupied, and the setpoint leaves the start only after :data:`FIRST_LOOK` frames
  from the start's height have looked. A climb beside the start is not taken on trust.

Replanning: when a frame makes the rest of the plan collide on the vehicle's map, every
``replan_period`` seconds of vehicle time (the map grew), and when the setpoint is held.
Every replan is bounded by the planner's ``time_limit``. When the optimistic map has no path
twice in a row, the goal is unreachable: the vehicle stops where it is (observed free), and
lands. A held vehicle (thetastar) whose search ran out of time asks thetastar's graph next:
not joined, that is the search's NO_PATH; joined, a breadth-first path over it
(:func:`~octopilot.planners.thetastar.lattice_path`), straightened and verified, is the plan.

Attitude: the vehicle's heading is read from the truth's attitude (an autopilot's attitude
estimate is within a degree or two; the position estimate is what matters and is used).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import as_point, as_radius
from ..errors import FlightError, InputError, PlanningError, VehicleTimeoutError
from ..occupancy import OCCUPIED, OccupancyMap

__all__ = ["Explorer", "ExploreResult", "explore", "fly_offline", "make_sensor", "SENSORS",
           "quaternion_to_enu_rotation"]

SENSORS = ("depth", "lidar")
#: braking the safety rule counts on, m/s^2 (PX4's MPC_ACC_HOR is 3)
BRAKE = 1.0
#: heading error beyond which a depth-camera vehicle turns before it advances, rad
TURN_FIRST = math.radians(25.0)
#: a new way leaving the current motion by more than this is taken from a stop, rad
BRAKE_TURN = math.radians(45.0)
#: speed under which the vehicle counts as stopped (and a setpoint as not moving), m/s
BRAKED = 0.15
#: vetoes of everything unobserved that a held plan waits on, before "stuck"
MAX_BLIND_VETOES = 6
#: how far ahead along the plan the vehicle looks (its yaw target), m
LOOK_AHEAD = 1.5
#: the longest step the setpoint takes in one call of :meth:`Explorer.advance`, s
MAX_STEP = 0.1
#: frames taken at the start's height (within :data:`FIRST_LOOK_DZ`) before the setpoint
#: leaves the start: the room around it is trusted only until a look from there says what it
#: holds (on PX4, a test zone D flight began its plan before any frame, moved into the
#: trusted room towards a pillar 0.71 m from the start, and came within 0.30 m of it)
FIRST_LOOK = 2
FIRST_LOOK_DZ = 0.3
#: how many times a held vehicle's replan may double its time limit after running out of it
HELD_DOUBLINGS = 4
#: seconds a plan from a lattice path is kept without replanning while its setpoint has not
#: left its start (see :meth:`Explorer._lattice_kept`)
LATTICE_KEEP = 3.0
#: metres beyond which returns clear space but mark nothing. 3.5, not 5: with the sim's
#: vision estimate error (about 2 cm a axis, slowly varying) returns from 3.5-5 m put cells
#: two cells in front of surfaces (offline, 10 warehouse flights with that error, two seeds:
#: 16 and 19 of 7.4-7.7 M returns, 2 built-map cells each time; 3.5 m with
#: ``sensors.PLANAR_NEAR`` at 2 m: none of 7.2 M, no built-map cell; flights 21% longer)
MAP_RANGE = 3.5
#: the depth camera's decimation filter (RealSense's, k x k blocks to their median) before
#: mapping: 4, so a 424 x 240 frame maps 106 x 60 rays
DECIMATION = 4


def _kind(sensor: Any) -> str:
    """``lidar`` or ``depth``: what kind of sensor ``sensor`` is."""
    return "lidar" if type(sensor).__name__ == "Lidar" else "depth"


def start_room(radius: float, resolution: float, half_vfov: float) -> float:
    """Radius of the ball around the start taken on trust: the cells the vehicle's ball
    touches reach ``radius + sqrt(3) res`` above and below it, and a sensor that sees at most
    ``half_vfov`` up or down observes the top of that from ``(radius + sqrt(3) res) / tan``
    away only. 1.4 m for a 0.45 m ball at 0.1 m with the depth camera (29 deg)."""
    reach = radius + math.sqrt(3.0) * resolution
    return reach / math.sin(max(half_vfov, math.radians(5.0))) + resolution
_LANDED_ON_GROUND = 1
#: how far above the higher of start and goal plans may rise by default, m: the camera sees
#: 29 deg up, so a plan over the unseen (optimistic: unknown is free) climbs into what it
#: cannot observe, up to the map's top, where it waits
CEILING = 1.5


def make_sensor(kind: str, *, max_range: float | None = None, fov_deg: float | None = None,
                noise: float | None = None, seed: int | None = None,
                decimation: int = DECIMATION) -> Any:
    """The sensor named ``kind`` (``depth`` or ``lidar``) with the issue's defaults; a depth
    camera's frames pass its decimation filter (``decimation``, 1 for the raw image)."""
    from ..sensors import DepthCamera, Lidar

    if kind not in SENSORS:
        raise InputError(f"unknown sensor {kind!r}: choose depth or lidar")
    for name, v in (("sensor range", max_range), ("field of view", fov_deg)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise InputError(f"the {name} must be positive, got {v!r}")
    if kind == "depth":
        kw: dict[str, Any] = {}
        if max_range is not None:
            kw["max_range"] = max_range
        if fov_deg is not None:
            if fov_deg >= 180:
                raise InputError(f"a depth camera's field of view must be below 180 deg, got "
                                 f"{fov_deg:g}")
            kw["hfov_deg"] = fov_deg
            kw["vfov_deg"] = fov_deg * 58.0 / 87.0
        if noise is not None:
            kw["noise"] = noise
        return DepthCamera(decimation=decimation, **kw)
    kw = {}
    if max_range is not None:
        kw["max_range"] = max_range
    if fov_deg is not None:
        kw["vfov_deg"] = fov_deg
    if noise is not None:
        kw["noise"] = noise
    return Lidar(**kw)


def quaternion_to_enu_rotation(q: np.ndarray) -> np.ndarray:
    """Body FLU -> world ENU rotation from a PX4 attitude ``(w, x, y, z)``, body FRD -> NED."""
    w, x, y, z = (float(v) for v in q)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    ned_to_enu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    flu_to_frd = np.diag([1.0, -1.0, -1.0])
    return ned_to_enu @ r @ flu_to_frd


def _yaw_of(rot: np.ndarray) -> float:
    return math.atan2(rot[1, 0], rot[0, 0])


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _rounded(p: np.ndarray) -> list[float]:
    """A point as a JSON-ready list, to the millimetre."""
    return [round(float(v), 3) for v in np.asarray(p).reshape(-1)]


def _arc(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def _point_at(path: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    s = min(max(s, 0.0), float(arc[-1]))
    i = int(np.searchsorted(arc, s, side="right") - 1)
    i = min(max(i, 0), len(path) - 2)
    ln = arc[i + 1] - arc[i]
    u = 0.0 if ln <= 0 else (s - arc[i]) / ln
    return path[i] + u * (path[i + 1] - path[i])


def _on_polyline(p: np.ndarray, poly: np.ndarray, tol: float = 1e-6) -> bool:
    a, b = poly[:-1], poly[1:]
    d = b - a
    ln2 = np.maximum((d * d).sum(axis=1), 1e-18)
    u = np.clip(((p - a) * d).sum(axis=1) / ln2, 0.0, 1.0)
    return bool((np.linalg.norm(a + u[:, None] * d - p, axis=1) <= tol).any())


@dataclass(frozen=True)
class ExploreResult:
    """What one exploration flight did.

    Attributes
    ----------
    status : ``"reached"`` (at the goal, landed), ``"unreachable"`` (the map proved no way to
        the goal: stopped in observed-free space, landed), ``"stuck"`` (no way through
        observed space could be seen), ``"timeout"``.
    message : str, one line saying what happened.
    flight_time_s : float, vehicle seconds from arming to touchdown.
    path_length : float, metres flown (the truth's track when there is one, else the
        estimate's).
    replans : int, plans made after the first.
    plans : tuple of (n, 3) arrays, every plan adopted, in order (world ENU).
    track : (n, 3) estimated positions (world ENU) from arming on; ``truth`` the true ones
        (or None without a truth link).
    true_min_clearance : float, smallest clearance of the airborne true track to the
        ground-truth map from take-off to the stop before landing (nan without truth; the
        landing's own is ``stats["landing_min_clearance"]``); ``min_clearance`` the same of
        the estimate over the whole flight.
    frame_ms : (k, 3) per sensor frame: ray casting, map update (with the clearance field),
        total, milliseconds.
    replan_ms : (m,) milliseconds per replan.
    frames : int; frame_rate : float, frames per vehicle second in flight.
    built_map : OccupancyMap, the vehicle's map at the end (unknown cells UNKNOWN).
    map_path : Path or None, where the built map was written (``.bt``).
    log_path : Path or None.
    radius, speed : float.
    stats : dict; among others ``setpoint_gap_max_s`` and ``vision_gap_max_s``, the longest
        silences of the setpoint stream and the vision forwarder in flight
        (:func:`~.mission.stream_gaps`).
    """

    status: str
    message: str
    flight_time_s: float
    path_length: float
    replans: int
    plans: tuple[np.ndarray, ...]
    track: np.ndarray
    truth: np.ndarray | None
    true_min_clearance: float
    min_clearance: float
    frame_ms: np.ndarray
    replan_ms: np.ndarray
    frames: int
    frame_rate: float
    built_map: OccupancyMap
    map_path: Path | None = None
    log_path: Path | None = None
    radius: float = math.nan
    speed: float = math.nan
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def reached(self) -> bool:
        return self.status == "reached"


def check_ends(truth: OccupancyMap, start: np.ndarray, goal: np.ndarray,
               radius: float) -> None:
    """Start and goal inside the map and clear of the truth's obstacles for ``radius``
    (:class:`~octopilot.errors.InputError` naming which and why): the truth's own words,
    before anything flies."""
    from ..collision import CollisionChecker

    tchk = CollisionChecker(truth, radius)
    for what, p in (("start", start), ("goal", goal)):
        if not truth.contains(p):
            lo, hi = truth.bounds
            raise InputError(f"the {what} {p.round(3).tolist()} is outside the map (x "
                             f"{lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g}, z "
                             f"{lo[2]:g}..{hi[2]:g})")
        if not tchk.point_free(p, count=False):
            c = float(tchk.clearance(p.reshape(1, 3))[0])
            raise InputError(f"the {what} {p.round(3).tolist()} is inside an obstacle of the "
                             f"truth for radius {radius:g} m (clearance {c:.3f} m)")


class Explorer:
    """The exploring vehicle's mind: its sensor, its map, its plan and its setpoint.

    Usable without a vehicle: :meth:`sense` takes a pose, :meth:`advance` gives the next
    setpoint; :func:`explore` drives it with PX4 over MAVLink.

    Parameters
    ----------
    truth : OccupancyMap, what the sensor sees (never read by the planning side).
    start, goal : (3,) world ENU; the vehicle takes off below ``start``.
    sensor : DepthCamera or Lidar.
    radius : float, the vehicle's radius, m.
    margin : float, metres added to the radius for planning and for the observed-free ball
        (the tracking budget).
    speed : float, m/s.
    resolution : float, the vehicle map's cell (default the truth's).
    planner : str, registry name (default ``thetastar``); ``time_limit`` s bounds each replan.
    replan_period : float, vehicle seconds between periodic replans.
    ground : float, world z the vehicle stands on at the start.
    map_range : float, metres: returns beyond are cut (they clear, mark nothing); default
        :data:`MAP_RANGE` for a depth camera (or its range if shorter), a lidar's range.
    ceiling : float, world z plans stay below (default :data:`CEILING` above the higher of
        start and goal, at most the map's top).
    goal_tolerance : float, metres (default a cell of the vehicle's map): where the map has
        an obstacle nearer the goal than a plan's end keeps, plans end at the free point
        nearest the goal within this distance (:meth:`_aim`).
    """

    def __init__(self, truth: OccupancyMap, start: object, goal: object, *, sensor: Any,
                 radius: float = 0.4, margin: float = 0.05, speed: float = 1.0,
                 resolution: float | None = None, planner: str = "thetastar",
                 time_limit: float = 0.3, replan_period: float = 2.0, ground: float = 0.0,
                 map_range: float | None = None, seed: int | None = 0,
                 planner_options: dict[str, Any] | None = None,
                 ceiling: float | None = None,
                 goal_tolerance: float | None = None) -> None:
        from ..collision import CollisionChecker
        from ..mapping import LiveMap
        from ..planners import get_planner

        if not isinstance(truth, OccupancyMap):
            raise InputError(f"expected an OccupancyMap truth, got {type(truth).__name__}")
        self.truth = truth
        self.radius = as_radius(radius, "radius")
        if not (margin >= 0 and math.isfinite(margin)):
            raise InputError(f"margin must be metres >= 0, got {margin!r}")
        self.margin = float(margin)
        if not (speed > 0 and math.isfinite(speed)):
            raise InputError(f"speed must be > 0 m/s, got {speed!r}")
        self.speed = float(speed)
        if not (time_limit > 0 and math.isfinite(time_limit)):
            raise InputError(f"time limit must be > 0 s, got {time_limit!r}")
        self.time_limit = float(time_limit)
        self.replan_period = float(replan_period)
        get_planner(planner)  # unknown names fail here, with the list
        self.planner_name = planner
        self.planner_options = dict(planner_options or {})
        self.sensor = sensor
        self.start = as_point(start, "start")
        self.goal = as_point(goal, "goal")
        res = truth.resolution if resolution is None else float(resolution)
        self.r_plan = self.radius + self.margin
        #: the radius plans keep (that of the observed-free ball: doors a vehicle fits through
        #: with a few centimetres to spare must stay open to it)
        self.r_search = self.r_plan
        b = truth.bounds
        if map_range is None:  # a depth camera's noise grows with depth, a lidar's does not
            map_range = sensor.max_range if _kind(sensor) == "lidar" \
                else min(MAP_RANGE, sensor.max_range)
        rng = float(map_range)
        if not (rng > 0 and math.isfinite(rng)):
            raise InputError(f"the mapping range must be positive, got {map_range!r}")
        top = max(self.start[2], self.goal[2]) + CEILING if ceiling is None else float(ceiling)
        if not (math.isfinite(top) and top > max(self.start[2], self.goal[2])):
            raise InputError(f"the ceiling must lie above the start and the goal, got {top!r}")
        top = min(top, float(b[1, 2]))
        self.ceiling = top
        pb = np.stack([b[0], b[1]], axis=1).ravel()
        pb[5] = top
        # the vehicle's grid reaches past the truth's by the ball and two cells, so the ball of
        # a plan anywhere in the truth's bounds lies on it, where frames can observe it (rays
        # that leave the truth are misses and clear what they cross). The grid had been the
        # truth's, the plans then inset by the ball: a warehouse aisle between the shelves and
        # the map's face, which the full-map flight takes, was closed to the explorer
        pad = self.r_plan + 2.0 * res
        grid = np.stack([b[0] - pad, b[1] + pad], axis=1).ravel()
        # nor below the ground the vehicle stands on (a world may have no floor cells)
        pb[4] = min(max(pb[4], float(ground) + self.r_plan),
                    min(self.start[2], self.goal[2]))
        # the map ignores returns beyond its range: frames are cast no further (plus noise)
        limit = getattr(sensor, "cast_limit", None)
        self.cast_range = float(limit(rng)) if limit is not None else None
        self.live = LiveMap(grid, res,
                            field_cap=LiveMap.cap_for(self.r_search, res) + 0.05,
                            max_range=rng, discretize=True, plan_bounds=pb)
        check_ends(truth, self.start, self.goal, self.radius)
        self.ground = float(ground)
        self.takeoff = np.array([self.start[0], self.start[1], self.ground])
        self.rng = np.random.default_rng(seed)
        # the take-off column and room to start moving, taken on trust (module docstring)
        self.live.mark_free(self.live.cells_near_segment(
            self.takeoff, self.start, self.r_plan + 0.5 * res))
        self.trusted_room = start_room(self.r_plan, res, float(sensor.half_vfov))
        room = self.live.cells_near_segment(self.start, self.start, self.trusted_room)
        # ... but only in the layer the vehicle's ball sweeps at the start's height: trusting
        # the room above let a plan climb beside the start into a pillar never seen (the
        # camera sees 29 deg up; a flight of test zone D touched it, clearance 0.399 m)
        zc = self.live.map.origin[2] + (np.unravel_index(room, self.live.builder.shape)[2]
                                        + 0.5) * res
        self.live.mark_free(room[np.abs(zc - self.start[2]) < self.r_plan + res])
        self.checker = CollisionChecker(self.live.map, self.r_search)
        tol = res if goal_tolerance is None else float(goal_tolerance)
        if not (tol >= 0 and math.isfinite(tol)):
            raise InputError(f"goal tolerance must be metres >= 0, got {goal_tolerance!r}")
        self.goal_tolerance = tol
        # the offsets _aim tries, nearest first: a lattice of an eighth of the tolerance
        step = tol / 8.0
        g = np.arange(-8, 9) * step
        off = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        off = off[np.linalg.norm(off, axis=1) <= tol + 1e-12] if tol > 0 else np.zeros((0, 3))
        self._aim_offsets = off[np.argsort(np.linalg.norm(off, axis=1), kind="stable")]
        #: where plans end: the goal, or the point :meth:`_aim` found near it
        self.aim = self.goal.copy()
        self.path: np.ndarray = np.stack([self.start, self.start])
        self.arc = _arc(self.path)
        self.s = 0.0  # setpoint's arc length on the plan
        self.v = 0.0  # setpoint's speed
        self.plans: list[np.ndarray] = []
        self.replan_ms: list[float] = []
        self.frame_ms: list[tuple[float, float, float]] = []
        self.t_plan = -math.inf
        self.first_looks = 0  # frames taken at the start's height (FIRST_LOOK)
        self.no_path = 0
        self.timeouts = 0  # replans in a row that ran out of time
        #: (vehicle time, setpoint) when the plan last came from a lattice path, else None
        self._lattice_since: tuple[float, np.ndarray] | None = None
        self.status = "exploring"
        self.message = ""
        self.need_replan = True
        self._plan_note: dict[str, Any] = {}
        self.hold_since: float | None = None
        self.look_until: float | None = None
        self.look_yaw = 0.0
        self.looked = False
        self.vetoed = 0
        #: vetoes of every unknown cell the plan waits on, after the look-around
        self.blind_vetoes = 0
        #: setpoints sent (each observed free when sent): the way back when the map changes
        #: around the vehicle
        self.history: list[np.ndarray] = [self.start.copy()]
        self.retreating = False
        self.retreats = 0
        self.braking = False
        self.brake_since = -math.inf
        self.last_dir: np.ndarray | None = None  # unit direction the setpoint last moved in
        self.yaw_target = math.atan2(self.goal[1] - self.start[1], self.goal[0] - self.start[0])
        self.heading = self.yaw_target
        #: what the explorer decided and why, in order (:meth:`_event`): every replan with
        #: its search's outcome, vetoes, looks around, retreats, and how the flight ended
        self.events: list[dict[str, Any]] = []
        self._end_recorded = False  # see end_event
        #: called with each event as it happens (``explore`` writes them to a file)
        self.on_event: Callable[[dict[str, Any]], None] | None = None

    def _event(self, kind: str, t: float, **fields: Any) -> None:
        """Record an event: ``kind``, the flight time ``t`` and JSON-ready ``fields``."""
        ev = {"kind": kind, "t": round(float(t), 3), **fields}
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def end_event(self, t: float, status: str | None = None, message: str | None = None,
                  ) -> None:
        """Record the flight's end (``status`` and ``message``, by default the explorer's),
        once: the first caller that sees the flight over records it, later ones do
        nothing."""
        if self._end_recorded:
            return
        self._end_recorded = True
        self._event("end", t, status=self.status if status is None else status,
                    message=self.message if message is None else message)

    def warm_up(self) -> float:
        """Compile (or load) every kernel a flight runs, before the clock starts; returns the
        seconds it took.

        numba compiles under the GIL: a kernel first met in flight would silence the setpoint
        stream and the vision forwarder for a second or more, and PX4 fails safe (a CI run
        landed this way, compiling the decimation filter and a read-only-path variant of
        :func:`~octopilot.mapping.known_free_reach_nb` just after take-off). So this runs the
        flight's own calls: the sensor on the truth from the start (a pure read), the map
        update on a small map built like the vehicle's, and the queries with the argument
        kinds a flight passes (plans are read-only arrays, fresh segments writable)."""
        from ..collision import CollisionChecker
        from ..mapping import LiveMap
        from ..planners import make_planner

        t0 = time.perf_counter()
        res = self.live.resolution
        kw = {} if self.cast_range is None else {"cast_range": self.cast_range}
        fr = self.sensor.frame(self.truth, self.start, np.eye(3),
                               seed=np.random.default_rng(0), **kw)
        live = self.live
        small = LiveMap([0, 2, 0, 2, 0, 2], res, field_cap=live.field_cap,
                        max_range=live.builder.max_range, discretize=True,
                        plan_bounds=[0.2, 1.8, 0.2, 1.8, 0.2, 1.8])
        centre = np.array([1.0, 1.0, 1.0])
        shift = centre - self.start
        small.insert(centre, fr.points + shift, misses=fr.misses)
        small.insert(centre, np.array([[1.55, 1.0, 1.0], [1.55, 1.2, 1.0]]))
        small.insert(centre, np.array([[1.95, 1.0, 1.0]]))  # a cell freed again
        line = np.array([[0.5, 1.0, 1.0], [1.0, 1.0, 1.0]])
        frozen = line.copy()
        frozen.setflags(write=False)
        chk = CollisionChecker(small.map, self.r_search)
        for p in (line, frozen):
            small.known_free_reach(p, _arc(p), 0.0, 0.5, self.r_plan)
            chk.segments_free(p[:-1], p[1:], count=False)
            chk.clearance(p)
        chk.connectable(line[0], line[1])
        if self.planner_name == "thetastar":
            from ..planners.thetastar import lattice_joins, lattice_path

            lattice_joins(chk, line[0], line[1])
            lattice_path(chk, line[0], line[1])
        # once per planner, options and array kinds (the small map's are the live map's)
        make_planner(self.planner_name, self.checker, **self.planner_options).prepare()
        return time.perf_counter() - t0

    # -- sensing --------------------------------------------------------------------------
    def sense(self, true_position: object, true_rotation: np.ndarray,
              est_position: object | None = None) -> tuple[float, float]:
        """One sensor frame from the true pose, integrated at the estimated one; returns
        (ray casting ms, map update ms). A frame whose sensor lies outside the map is
        skipped (0, 0)."""
        p = np.asarray(true_position, dtype=np.float64).reshape(3)
        rot = np.asarray(true_rotation, dtype=np.float64).reshape(3, 3)
        self.heading = _yaw_of(rot)
        if not self.truth.contains(p) or not self.live.map.contains(p):
            return 0.0, 0.0
        if abs(p[2] - self.start[2]) <= FIRST_LOOK_DZ:
            self.first_looks += 1
        t0 = time.perf_counter()
        kw = {} if self.cast_range is None else {"cast_range": self.cast_range}
        fr = self.sensor.frame(self.truth, p, rot, seed=self.rng, **kw)
        t1 = time.perf_counter()
        est = p if est_position is None else np.asarray(est_position, dtype=np.float64)
        shift = est - p
        self.live.insert(est, fr.points + shift, misses=fr.misses)
        t2 = time.perf_counter()
        ms = (1e3 * (t1 - t0), 1e3 * (t2 - t1))
        self.frame_ms.append((ms[0], ms[1], ms[0] + ms[1]))
        if self.status == "exploring" and not self._rest_free():
            self.need_replan = True
        return ms

    def _rest_free(self) -> bool:
        """Whether the plan from the setpoint on is still collision-free on the map."""
        if self.arc[-1] <= 0:
            return True
        here = _point_at(self.path, self.arc, self.s)
        i = int(np.searchsorted(self.arc, self.s, side="right"))
        rest = np.vstack([here, self.path[i:]]) if i < len(self.path) else np.stack(
            [here, self.path[-1]])
        if len(rest) < 2:
            return True
        return bool(self.checker.segments_free(rest[:-1], rest[1:], count=False).all())

    # -- planning ---------------------------------------------------------------------------
    @property
    def setpoint(self) -> np.ndarray:
        return _point_at(self.path, self.arc, self.s)

    def replan(self, t: float) -> bool:
        """Plan from the setpoint to the goal on the vehicle's map; adopt it when found.
        Returns whether a new plan was adopted. Each call's wall time goes to
        :attr:`replan_ms`."""
        self.t_plan = t
        self.need_replan = False
        self._plan_note = {}
        here = self.setpoint
        t0 = time.perf_counter()
        adopted = False
        try:
            adopted = self._replan(t)
            return adopted
        finally:
            ms = 1e3 * (time.perf_counter() - t0)
            self.replan_ms.append(ms)
            self._event("plan", t, at=_rounded(here), ms=round(ms, 2), adopted=adopted,
                        **self._plan_note)
            if self.status != "exploring":
                self.end_event(t)

    def _replan(self, t: float) -> bool:
        from ..collision import CollisionChecker
        from ..planners import make_planner

        here = self.setpoint
        chk = CollisionChecker(self.live.map, self.r_search)
        lead: list[np.ndarray] = []
        aim = self._aim(chk)
        if aim is None:
            # the map has seen an obstacle within the planning radius of the goal and of every
            # point within the tolerance: no plan can end there, as none can through a wall
            # (the old plan would hold the vehicle short of it for ever)
            self._plan_note = {"search": "goal crowded"}
            return self._no_path(here, float(chk.clearance(self.goal.reshape(1, 3))[0]))
        if not chk.point_free(here, count=False):
            out = self._escape_point(chk, here)
            if out is None:
                self._plan_note = {"search": "no start: retreat"}
                self._retreat()
                return False
            lead, here = [self.setpoint], out
        held = self.v < BRAKED
        if not held and self.timeouts > 0 and not self._rest_free():
            # moving, after a search that ran out of time, on a plan the map now blocks
            # ahead: the vehicle will stop at the block, so it is taken as held (the floods
            # and the longer searches). Counted moving, a maze flight crept on at 0.3 m/s
            # behind 0.3 s searches that all ran out, back to back, for 25 s, frames at 3 Hz
            # (maze pair 2: "timeout" after 97 s where the full map has no path)
            held = True
        lattice = self.planner_name == "thetastar"
        if held and self._lattice_kept(t, here, aim):
            # the lattice plan is still free and the setpoint has not left its start (the
            # way ahead waits on the camera): a search would run out of time and the flood
            # give the same cells again (maze pair 2 did, 0.5-0.9 s a round for 8 s)
            self._plan_note["search"] = "lattice path kept"
            return False
        asked = held and self.timeouts > 0
        if asked:
            # held behind a search that ran out of time, the next gets twice as long and
            # frames wait on it: first ask whether it could find anything at all (the cells'
            # flood), then, for thetastar, take a breadth-first path over its graph, edges
            # checked: a flood's work where the search may again run out of time (on PX4,
            # scenario D held for six 4.8 s searches with the graph joined and timed out).
            # Only when that finds none does the graph's unchecked flood decide between
            # "cut off" and the longer search (each flood took 0.8-1.8 s there)
            joined = self._joins(chk, here, aim, False)
            if joined and lattice:
                way = self._lattice_way(chk, here, aim)
                if way is not None:
                    self.timeouts = 0
                    self._adopt(t, lead, way, aim)
                    self._lattice_since = (t, self.setpoint.copy())
                    return True
                joined = self._graph_joins(chk, here, aim)
            if not joined:
                self._plan_note["search"] = "cut off"
                return self._no_path(here)
        # held still, a search that ran out of time gets twice as long the next time, up to
        # 16x (4.8 s): hovering costs nothing, and the plan it waits for may need the search
        # to cover most of the map (warehouse flights held for ever at 0.3 s a try)
        limit = self.time_limit * 2.0 ** (min(self.timeouts, HELD_DOUBLINGS) if held else 0)
        try:
            pl = make_planner(self.planner_name, chk, **self.planner_options)
            res = pl.solve(here, aim, seed=int(self.rng.integers(1 << 31)),
                           time_limit=limit)
        except PlanningError as exc:
            self._plan_note.update(search="error", why=str(exc))
            return False
        self._plan_note.update(search=res.status.value, limit_s=round(limit, 3),
                               search_s=round(float(res.time_s), 4))
        self.timeouts = self.timeouts + 1 if res.status.name == "TIMEOUT" else 0
        if res.status.name == "TIMEOUT" and not asked and \
                not self._joins(chk, here, aim, lattice and held):
            # out of time, but the goal is cut off: what the search would prove given
            # seconds (a flood fill proves it in tens of milliseconds)
            return self._no_path(here)
        if res.status.name == "NO_PATH":
            return self._no_path(here)
        if not res:
            return False
        return self._adopt(t, lead, res.path, aim)

    def _adopt(self, t: float, lead: list[np.ndarray], path: np.ndarray,
               aim: np.ndarray) -> bool:
        """Make ``path`` (after the ``lead`` points, if any) the plan; True."""
        self._lattice_since = None
        self.no_path = 0
        self.aim = aim
        self.path = np.ascontiguousarray(np.vstack([*lead, path]) if lead else path,
                                         dtype=np.float64)
        self.arc = _arc(self.path)
        self.s = 0.0
        self.plans.append(self.path.copy())
        self._brake_if_turning(t)
        return True

    def _lattice_kept(self, t: float, here: np.ndarray, aim: np.ndarray) -> bool:
        """Whether the plan adopted from a lattice path stays, unsearched: adopted at most
        :data:`LATTICE_KEEP` seconds ago, toward the same aim, its setpoint still where it
        started, every segment still free on the map."""
        if self._lattice_since is None:
            return False
        t0, at = self._lattice_since
        return (t - t0 <= LATTICE_KEEP and self.aim is not None
                and bool(np.array_equal(self.aim, aim)) and bool(np.array_equal(here, at))
                and self._rest_free())

    def _lattice_way(self, chk: Any, here: np.ndarray, aim: np.ndarray) -> np.ndarray | None:
        """A plan from ``here`` to ``aim`` without a search: thetastar's graph flooded breadth
        first with its edges checked (:func:`~octopilot.planners.thetastar.lattice_path`),
        shortcut and polished within the planner's time limit, every segment verified on the
        map; None when the flood finds none. Noted in the plan's event (``search``
        ``"lattice path"``, its time and cells)."""
        from ..planners.thetastar import lattice_path, refine_path

        t0 = time.perf_counter()
        way, _ = lattice_path(chk, here, aim)
        note: dict[str, Any] = {"lattice_path": way is not None}
        if way is not None:
            note["lattice_cells"] = len(way) - 2
            way, _, _ = refine_path(chk.geom, way, deadline=time.perf_counter() +
                                    self.time_limit, reach=64)
            if not chk.segments_free(way[:-1], way[1:], count=False).all():
                way = None  # refine_path keeps every segment free: never seen
                note["lattice_path"] = False
        note["lattice_s"] = round(time.perf_counter() - t0, 4)
        if way is not None:
            note["search"] = "lattice path"
        self._plan_note.update(note)
        return way

    def _joins(self, chk: Any, here: np.ndarray, aim: np.ndarray, lattice: bool) -> bool:
        """Whether a path from ``here`` to ``aim`` may exist (False is a proof, as a search's
        NO_PATH is), noted in the plan's event: the flood of
        :meth:`~octopilot.collision.CollisionChecker.connectable` (cell centres by the field;
        tens of milliseconds), then with ``lattice`` thetastar's own graph
        (:func:`~octopilot.planners.thetastar.lattice_joins`: the flood is a superset that
        can join the ends past cells no lattice node holds; on PX4, scenario D held behind
        4.8 s searches with it joined). The graph's flood took 0.08-0.57 s a call in the sim's
        maze and warehouse flights and 0.8-1.8 s in test zone D on PX4 (its cells' levels are
        classified as it meets them), so only a held vehicle asks
        it: moving, it slowed every replan of a maze flight to 0.57 s, which then timed out."""
        joined = bool(chk.connectable(here, aim))
        self._plan_note["flood_joins"] = joined
        return self._graph_joins(chk, here, aim) if joined and lattice else joined

    def _graph_joins(self, chk: Any, here: np.ndarray, aim: np.ndarray) -> bool:
        """thetastar's graph's flood (:func:`~octopilot.planners.thetastar.lattice_joins`),
        noted in the plan's event; False is a proof."""
        from ..planners.thetastar import lattice_joins

        joined = bool(lattice_joins(chk, here, aim))
        self._plan_note["lattice_joins"] = joined
        return joined

    def _aim(self, chk: Any) -> np.ndarray | None:
        """Where the next plan ends: the goal when the map leaves it free for the planning
        radius, else the free point nearest it within :attr:`goal_tolerance` (a lattice of an
        eighth of it), else None. The built map may call a cell in front of a surface
        occupied (a depth return from a surface on a cell face lands in front of it whenever
        its noise is negative): a goal 0.826 m from a warehouse shelf lay 0.729 m from the
        built map's nearest obstacle, 6 mm inside what a plan's end keeps, and the flight
        ended "unreachable" 9 m from it. Every point a plan ends at keeps the planning radius
        on the map, as every plan does."""
        if chk.point_free(self.goal, count=False):
            return self.goal
        if not len(self._aim_offsets):
            return None
        pts = self.goal + self._aim_offsets
        ok = chk.points_free(pts, count=False)
        return pts[int(np.argmax(ok))].copy() if ok.any() else None

    def _no_path(self, here: np.ndarray, goal_clearance: float | None = None) -> bool:
        """A plan that could not be: the second in a row ends the flight "unreachable"
        (``goal_clearance``: the goal itself is too near an observed obstacle). False."""
        self.no_path += 1
        if self.no_path >= 2:
            self.status = "unreachable"
            vetoed = f" ({self.vetoed} cells it could not observe vetoed)" if self.vetoed else ""
            why = (f"the map built so far has no path for radius {self.r_plan:g} m"
                   if goal_clearance is None else
                   f"the map built so far has an obstacle {goal_clearance:.3f} m from the goal,"
                   f" nearer than the {self.checker.radius + self.checker.tol:.3f} m a plan's "
                   f"end keeps (radius {self.r_plan:g} m), and so has every point within "
                   f"{self.goal_tolerance:g} m of it")
            self.message = f"goal unreachable: {why}{vetoed}; stopped at {here.round(2).tolist()}"
        return False

    # -- the setpoint -------------------------------------------------------------------------
    def reach(self, s_to: float) -> float:
        """How far along the plan from the setpoint the vehicle's ball stays observed free."""
        return self.live.known_free_reach(self.path, self.arc, self.s, min(s_to, self.arc[-1]),
                                          self.r_plan)

    def setpoint_gate(self, point: np.ndarray, previous: np.ndarray | None = None) -> bool:
        """Whether moving the setpoint from ``previous`` to ``point`` keeps the vehicle's ball
        in observed-free cells (:meth:`~octopilot.mapping.LiveMap.known_free_reach`; cells
        it touches at ``previous`` only while it moves no nearer to them); ``point`` on the
        take-off column (taken on trust) or on the way back (:meth:`_retreat`) passes."""
        if self.retreating and _on_polyline(point, self.retreat_path):
            return True
        c0, c1 = self.takeoff, self.start
        if abs(point[0] - c0[0]) <= 1e-9 and abs(point[1] - c0[1]) <= 1e-9 and \
                min(c0[2], c1[2]) - 1e-9 <= point[2] <= max(c0[2], c1[2]) + 1e-9:
            return True
        a = point if previous is None else np.asarray(previous, dtype=np.float64)
        p = np.stack([a, point])
        arc = _arc(p)
        return self.live.known_free_reach(p, arc, 0.0, float(arc[-1]), self.r_plan) >= \
            float(arc[-1]) - 1e-9 and (previous is not None or self._ball_free(point))

    def _ball_free(self, point: np.ndarray) -> bool:
        """Whether every cell the vehicle's ball at ``point`` touches is observed free."""
        lv = self.live
        cells = lv.cells_near_segment(point, point, self.r_plan + 0.125 * lv.resolution)
        return bool(np.all(lv.builder.state[cells] == 0))

    def advance(self, t: float, dt: float, position: np.ndarray,
                velocity: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray]:
        """The next setpoint ``(point, yaw, velocity)`` (world ENU) after ``dt`` vehicle
        seconds, the vehicle (estimated) at ``position`` moving at ``velocity``. A ``dt``
        above :data:`MAX_STEP` (the caller was busy: a long replan, a slow frame) counts as
        that much: the setpoint never jumps ahead of a vehicle that could not follow it (a
        maze flight's setpoint leapt 0.5 m after a stall; the vehicle, 0.8 m behind at 1.5
        m/s, overshot it when it stopped and touched a wall)."""
        dt = min(dt, MAX_STEP)
        if self.status != "exploring" or self.first_looks < FIRST_LOOK:
            self.v = 0.0
            return self.setpoint, self.yaw_target, np.zeros(3)
        if self.braking:
            # a new way that turns back on the motion: the setpoint waits, no feed-forward,
            # until the vehicle has stopped (else it runs on past the setpoint by its stopping
            # distance, towards whatever made the way turn)
            speed = 0.0 if velocity is None else float(np.linalg.norm(velocity))
            if speed > BRAKED and t - self.brake_since < 3.0:
                return self.setpoint, self.yaw_target, np.zeros(3)
            self.braking = False
        if self.retreating and self.s >= self.arc[-1] - 1e-9:
            self.retreating = False
            self.need_replan = True
        if not self.retreating and not self.at_goal() and (
                self.need_replan or t - self.t_plan >= self.replan_period):
            self.replan(t)
        if self.braking:
            return self.setpoint, self.yaw_target, np.zeros(3)
        length = float(self.arc[-1])
        stop = self.v * self.v / (2.0 * BRAKE)
        s_free = length if self.retreating else self.reach(self.s + stop + 2.0)
        avail = max(0.0, s_free - self.s)
        v_safe = math.sqrt(2.0 * BRAKE * avail)
        # look along the plan
        here = self.setpoint
        ahead = _point_at(self.path, self.arc, self.s + LOOK_AHEAD) - here
        if self.look_until is not None:
            if t < self.look_until:
                self.yaw_target = self.look_yaw + 2.0 * math.pi * (
                    1.0 - (self.look_until - t) / 6.0)
                v_safe = 0.0
            else:
                self.look_until = None
                self.need_replan = True
        elif math.hypot(ahead[0], ahead[1]) > 0.2 and not self.retreating:
            self.yaw_target = math.atan2(ahead[1], ahead[0])
        err = abs(_wrap(self.yaw_target - self.heading))
        v_turn = self.speed if self.sensor_kind == "lidar" or err <= 0.5 * TURN_FIRST else (
            0.0 if err >= TURN_FIRST else self.speed * (TURN_FIRST - err) / (0.5 * TURN_FIRST))
        v_goal = math.sqrt(2.0 * BRAKE * max(0.0, length - self.s))
        target = min(self.speed, v_safe, v_turn, v_goal, self._corner_limit())
        a = BRAKE * dt
        self.v = min(target, self.v + a) if target >= self.v else max(target, self.v - 2 * a)
        self.v = min(self.v, v_safe)
        # a step never passes a vertex: the move from one setpoint to the next is then a
        # straight piece of the plan, the very segment the gate checks
        k = int(np.searchsorted(self.arc, self.s, side="right"))
        nxt = float(self.arc[k]) if k < len(self.arc) else length
        s_before = self.s
        self.s = min(self.s + self.v * dt, max(s_free, self.s), length, nxt)
        # the feed-forward is the speed the setpoint really moves at: held at the edge of
        # what is observed free, or at a vertex, it moves slower than v (a feed-forward of v
        # there carried a maze flight's vehicle 0.66 m ahead of its setpoint)
        moved = (self.s - s_before) / dt if dt > 0 else 0.0
        if self.v < 0.02 and not self.at_goal():
            if self.hold_since is None:
                self.hold_since = t
            elif t - self.hold_since > 1.0 and self.look_until is None and err < TURN_FIRST:
                self.hold_since = t
                before = self.vetoed
                if self._veto_unobservable(position, s_free):
                    self.need_replan = True
                    self._event("veto", t, at=_rounded(self.setpoint),
                                cells=self.vetoed - before, every=False)
                elif not self.looked:
                    self.looked = True
                    self.look_until, self.look_yaw = t + 6.0, self.heading
                    self._event("look", t, at=_rounded(self.setpoint))
                elif self.blind_vetoes < MAX_BLIND_VETOES and self._veto_unobservable(
                        position, s_free, every=True):
                    self.blind_vetoes += 1
                    self.need_replan = True
                    self._event("veto", t, at=_rounded(self.setpoint),
                                cells=self.vetoed - before, every=True)
                elif not self.checker.point_free(self.setpoint, count=False):
                    # no plan can start here, and no observed-free way leads to where one
                    # can (escape and retreat found none): for this planning radius the goal
                    # is out of reach from here (a start in a corridor narrower than the
                    # planning ball: test zone C)
                    c = float(self.checker.clearance(self.setpoint.reshape(1, 3))[0])
                    keep = self.checker.radius + self.checker.tol
                    self.status = "unreachable"
                    what = self._what_blocks(keep, c)
                    self.message = (
                        f"goal unreachable: no plan can start where the vehicle is ({what}, "
                        f"nearer than the {keep:.3f} m a plan keeps, radius {self.r_plan:g} m)"
                        f" and no observed-free way leads out; stopped at "
                        f"{self.setpoint.round(2).tolist()}")
                else:
                    self.status = "stuck"
                    self.message = (f"stuck: the way ahead stays unobserved (a look around "
                                    f"did not show it; {self.blind_vetoes} vetoes of what it "
                                    f"could not observe found no other way)")
                if self.status != "exploring":
                    self.end_event(t)
            elif t - self.t_plan > 0.5:
                self.need_replan = True
        else:
            self.hold_since = None
        point = self.setpoint
        step = point - here
        if float(np.linalg.norm(step)) > 1e-6:
            self.last_dir = step / float(np.linalg.norm(step))
        if not self.retreating and (not self.history or float(
                np.linalg.norm(point - self.history[-1])) >= 0.5 * self.live.resolution):
            self.history.append(point.copy())
            del self.history[:-400]
        tangent = _point_at(self.path, self.arc, self.s + 0.05) - point
        n = float(np.linalg.norm(tangent))
        vel = tangent / n * min(self.v, moved) if n > 1e-9 else np.zeros(3)
        return point, self.yaw_target, vel

    def _brake_if_turning(self, t: float) -> None:
        """Stop first when the new way leaves at more than :data:`BRAKE_TURN` from the
        current motion at speed (see :meth:`advance`)."""
        if self.v < BRAKED or self.last_dir is None:
            return
        d = _point_at(self.path, self.arc, 0.05) - self.path[0]
        n = float(np.linalg.norm(d))
        if n < 1e-9 or float(d @ self.last_dir) / n < math.cos(BRAKE_TURN):
            self.braking = True
            self.brake_since = t
            self.v = 0.0

    def _escape_point(self, chk: Any, here: np.ndarray) -> np.ndarray | None:
        """A point within 0.3 m from which a plan can start, reached from ``here`` by moving
        away from the cells that crowd it (the observed-free rule of :meth:`setpoint_gate`):
        a cell of depth noise beside the vehicle must not end its flight."""
        dirs = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                         if (i, j, k) != (0, 0, 0)], dtype=np.float64)
        dirs /= np.linalg.norm(dirs, axis=1)[:, None]
        g = self.goal - here
        order = np.argsort(-(dirs @ (g / max(float(np.linalg.norm(g)), 1e-9))))
        for step in (0.05, 0.1, 0.2, 0.3):
            for d in dirs[order]:
                p = here + step * d
                if chk.point_free(p, count=False) and self.setpoint_gate(p, here):
                    return p
        return None

    def _retreat(self) -> None:
        """Back along the setpoints already flown to the nearest one whose ball is observed
        free and from which a plan can start: the vehicle's own way there, the one space it
        has been through (a new obstacle cell near the setpoint, a cell of depth noise, must
        not leave it stuck). Holds where it is when no such point is within 400 setpoints."""
        from ..collision import CollisionChecker

        chk = CollisionChecker(self.live.map, self.r_search)
        here = self.setpoint
        way = [here]
        for p in reversed(self.history):
            way.append(p)
            if self._ball_free(p) and chk.point_free(p, count=False):
                break
        else:
            return
        path = np.array(way)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
        path = path[keep]
        if len(path) < 2:
            return
        self.path, self.arc, self.s = np.ascontiguousarray(path), _arc(path), 0.0
        self._lattice_since = None
        self.retreating = True
        self.retreats += 1
        self._event("retreat", self.t_plan, at=_rounded(here), to=_rounded(path[-1]),
                    setpoints=len(path))
        self._brake_if_turning(self.t_plan)
        self.retreat_path = self.path

    def _what_blocks(self, within: float, clearance: float) -> str:
        """What keeps a plan from starting at the setpoint, ``clearance`` metres away: a cell
        the map observed occupied within ``within``, else vetoed unknown cells (a way the
        sensor could not observe; the map holds no obstacle there), else the map's bounds."""
        near = self.live.cells_near_segment(self.setpoint, self.setpoint, within)
        if (self.live.builder.state[near] == OCCUPIED).any():
            return f"an obstacle {clearance:.3f} m away"
        if self.live.is_vetoed(near).any():
            return (f"unknown cells {clearance:.3f} m away that its sensor could not observe "
                    f"from here, vetoed; no obstacle observed")
        return f"the map's bounds {clearance:.3f} m away"

    def _veto_unobservable(self, camera: np.ndarray, s_free: float, *,
                           every: bool = False) -> bool:
        """Veto (for planning) the unknown cells that hold the plan up: those the plan needs
        in the next metre that lie steeper above or below ``camera`` than the sensor's
        vertical field of view (never observable from the plan), else those where the ball
        first meets unknown space (hidden behind something: a corner the plan hugs, whose far
        side the camera sees only once the vehicle is past it). The next plan then swings
        wide enough to see. Cells inside the vehicle's ball now are never vetoed.
        ``every`` (held still after a look around): every unknown cell the plan waits on in
        the next metre, those of the ball's margin shell around the vehicle included (the
        vehicle's own radius plus a cell excepted): a way the sensor cannot observe from here
        is no way for this vehicle; the planner then finds another, or proves the goal
        unreachable. True when it vetoed any."""
        lv = self.live
        b = lv.builder
        res = lv.resolution
        s0 = max(self.s, s_free)
        s1 = min(s0 + 1.0, float(self.arc[-1]))
        a, c = _point_at(self.path, self.arc, s0), _point_at(self.path, self.arc, s1)
        cells = lv.cells_near_segment(a, c, self.r_plan + 0.25 * res)
        cells = cells[b.state[cells] == 2]  # UNKNOWN
        inner = self.radius + res if every else self.r_plan - 0.5 * res
        here = lv.cells_near_segment(self.setpoint, self.setpoint, inner)
        cells = np.setdiff1d(cells, here)
        if every:
            shell = lv.cells_near_segment(self.setpoint, self.setpoint, self.r_plan + 0.25 * res)
            shell = shell[b.state[shell] == 2]
            cells = np.union1d(cells, np.setdiff1d(shell, here))
            n = lv.veto(cells) if len(cells) else 0
            self.vetoed += n
            return n > 0
        if len(cells) == 0:
            return False
        ijk = np.stack(np.unravel_index(cells, b.shape), axis=1)
        d = lv.map.origin + (ijk + 0.5) * res - camera
        elev = np.arctan2(np.abs(d[:, 2]), np.hypot(d[:, 0], d[:, 1]))
        pick = cells[elev > float(self.sensor.half_vfov) - math.radians(2.0)]
        if len(pick) == 0:  # hidden, not out of view: the cells where the ball meets them
            m = _point_at(self.path, self.arc, min(s0 + 0.25, float(self.arc[-1])))
            near = lv.cells_near_segment(a, m, self.r_plan + 0.25 * res)
            pick = np.intersect1d(cells, near)
        n = lv.veto(pick) if len(pick) else 0
        self.vetoed += n
        return n > 0

    @property
    def sensor_kind(self) -> str:
        return _kind(self.sensor)

    def _corner_limit(self) -> float:
        """Slower into a bend of the plan: the speed whose braking reaches the bend's speed
        (speed times the cosine of half the turn, at least a fifth) by the bend."""
        i = int(np.searchsorted(self.arc, self.s, side="right"))
        best = self.speed
        for j in range(i, min(i + 3, len(self.path) - 1)):
            u = self.path[j] - self.path[j - 1]
            w = self.path[j + 1] - self.path[j]
            nu, nw = np.linalg.norm(u), np.linalg.norm(w)
            if nu < 1e-9 or nw < 1e-9:
                continue
            turn = math.acos(min(1.0, max(-1.0, float(u @ w) / (nu * nw))))
            vc = self.speed * max(0.2, math.cos(0.5 * turn) ** 2)
            d = max(0.0, self.arc[j] - self.s)
            best = min(best, math.sqrt(vc * vc + 2.0 * BRAKE * d))
        return best

    def at_goal(self) -> bool:
        return self.status == "exploring" and self.s >= self.arc[-1] - 1e-6 and \
            float(np.linalg.norm(self.path[-1] - self.aim)) < 1e-6

    def built_map(self) -> OccupancyMap:
        return self.live.builder.occupancy(unknown="free")


def fly_offline(ex: Explorer, seconds: float = 60.0, dt: float = 0.02, *,
                progress: Any = None,
                estimate: Callable[[float, np.ndarray], np.ndarray] | None = None,
                ) -> tuple[str, np.ndarray]:
    """The explorer's loop without a vehicle: the vehicle is where its setpoint is, its
    heading turns towards the yaw target at 1.5 rad/s, a frame every 1/15 s from the true
    pose, for at most ``seconds`` of flight in steps of ``dt``. Returns the status
    (``"reached"`` once the setpoint rests within 0.1 m of the goal) and the last position.
    What tests and benchmarks fly to study the explorer alone (no sim, no MAVLink);
    ``progress``: called with the flight time after each step; ``estimate(t, position)``:
    the estimated position each frame is integrated at (default: the true one)."""
    from ..sensors import rotation

    pos, heading, t, last = ex.start.copy(), ex.yaw_target, 0.0, -1.0
    while t < seconds and ex.status == "exploring":
        if t - last >= 1 / 15:
            last = t
            ex.sense(pos, rotation(heading), None if estimate is None else estimate(t, pos))
        pos, yaw, _ = ex.advance(t, dt, pos)
        heading += max(-1.5 * dt, min(1.5 * dt, _wrap(yaw - heading)))
        t += dt
        if progress is not None:
            progress(t)
        if ex.at_goal() and np.linalg.norm(pos - ex.goal) < 0.1:
            return "reached", pos
    return ex.status, pos


def explore(truth: OccupancyMap, start: object, goal: object, *,
            connect: str = "udpin:0.0.0.0:14540", truth_link: str | None = None,
            vision: str | None = None, sensor: str | Any = "depth", radius: float = 0.4,
            speed: float = 1.0, origin: object | None = None,
            resolution: float | None = None, planner: str = "thetastar",
            time_limit: float = 0.3, replan_period: float = 2.0,
            map_range: float | None = None, margin: float | str = "auto",
            map_out: str | Path | None = None, log_path: str | Path | None = None,
            timeout: float | None = None, seed: int | None = 0,
            progress: Callable[[str], None] | None = None,
            listeners: Sequence[Callable[[dict[str, Any]], None]] = (),
            heartbeat_timeout: float = 10.0, ceiling: float | None = None,
            live: Any = None, goal_tolerance: float | None = None) -> ExploreResult:
    """Fly from ``start`` to ``goal`` (world ENU) through ``truth``, seen only by the sensor.

    The vehicle (PX4 or ``octopilot sim --map TRUTH``) stands on the ground below ``start``
    (its local origin ``origin``, default that ground point at z = 0). ``truth_link`` is
    required: the sensor sees from the true pose (PX4 SIH's and the sim's
    HIL_STATE_QUATERNION). ``vision`` flies PX4 on an external position source as ``fly
    --vision`` does. ``margin`` ``"auto"``: the tracking budget PX4's accuracy implies at
    ``speed``. Returns an :class:`ExploreResult`; ``progress`` is told a line now and then.
    ``live``: a :class:`~octopilot.liveview.LiveView` shown the truth, every plan and the
    map as it is built (give it the flight rows too: ``listeners=[live.flight_row]``).
    ``goal_tolerance``: see :class:`Explorer` (default a cell of the vehicle's map).
    With ``log_path``, the explorer's decisions (:attr:`Explorer.events`: each replan and its
    search's outcome, vetoes, looks, retreats, the end) go to the same name with the suffix
    ``.events.jsonl``, a line each as they happen.
    """
    from .log import FlightLog
    from .mission import FlightSession, release_collector

    if truth_link is None:
        raise InputError("explore needs the vehicle's true pose (--truth URL): the simulated "
                         "sensor sees from where the vehicle really is")
    sens = make_sensor(sensor) if isinstance(sensor, str) else sensor
    from ..planners import get_planner

    s = as_point(start, "start")
    o = np.array([s[0], s[1], 0.0]) if origin is None else as_point(origin, "origin")
    # what the explorer checks, before touching the vehicle
    if not isinstance(truth, OccupancyMap):
        raise InputError(f"expected an OccupancyMap truth, got {type(truth).__name__}")
    check_ends(truth, s, as_point(goal, "goal"), as_radius(radius, "radius"))
    get_planner(planner)
    if margin != "auto" and not (isinstance(margin, int | float) and margin >= 0):
        raise InputError(f"margin must be 'auto' or metres >= 0, got {margin!r}")
    out = None if map_out is None else Path(map_out)
    if out is not None and out.suffix.lower() not in (".bt", ".npz"):
        raise InputError(f"--map-out must end in .bt or .npz, got {out.name!r}")
    session = FlightSession(connect, truth=truth_link, vision=vision,
                            heartbeat_timeout=heartbeat_timeout, progress=progress)
    with session:
        if margin == "auto":
            m = session.budget(speed).total if session.accuracy is not None else 0.05
        else:
            m = float(margin)
        explorer = Explorer(truth, start, goal, sensor=sens, radius=radius, margin=m,
                            speed=speed, resolution=resolution, planner=planner,
                            time_limit=time_limit, replan_period=replan_period,
                            ground=o[2], map_range=map_range, seed=seed, ceiling=ceiling,
                            goal_tolerance=goal_tolerance)
        log = FlightLog(log_path, listeners=listeners)
        # the explorer's decisions, a JSON line each as they happen, beside the flight log
        events = None if log_path is None else \
            Path(log_path).with_suffix(".events.jsonl").open("w")
        if events is not None:
            def write(ev: dict[str, Any]) -> None:
                events.write(json.dumps(ev) + "\n")
                events.flush()

            explorer.on_event = write
        if live is not None:
            live.map(truth, translucent=True)
        try:
            res = _drive(explorer, session, o, log, timeout=timeout, progress=progress,
                         map_out=out, live=live)
            explorer.end_event(res.flight_time_s, res.status, res.message)
            return res
        finally:
            release_collector()
            session.client.on_position = None
            log.close()
            if events is not None:
                events.close()


class _ExploreFlight:
    """The flight's state as :func:`~.mission._abort` and the log read it."""

    def __init__(self, session: Any, explorer: Explorer, origin: np.ndarray, log: Any) -> None:
        self.session = session
        self.client = session.client
        self.explorer = explorer
        self.checker = explorer.checker
        self.origin = origin
        self.log = log
        self.yaw = 0.0
        self.phase = "connect"
        self.setpoint: np.ndarray | None = None
        self.feedforward = True
        self.t_arm = math.nan
        self.t_touchdown = math.nan
        self.t_land = math.nan

    def record(self, st: Any) -> None:
        from .mission import _Flight

        _Flight.record(self, st)  # type: ignore[arg-type]

    def world(self, st: Any) -> np.ndarray:
        from .frames import ned_to_enu

        return ned_to_enu(st.position, self.origin)[0]

    def vision_fault(self) -> str:
        from .mission import _Flight

        return _Flight.vision_fault(self)  # type: ignore[arg-type]

    def send(self, world_point: np.ndarray, world_velocity: np.ndarray | None,
             yaw_enu: float | None = None) -> None:
        """Stream a setpoint: only where the vehicle's ball is in observed-free space (the
        safety rule's one gate)."""
        from .frames import enu_to_ned, yaw_enu_to_ned

        p = np.asarray(world_point, dtype=np.float64)
        holding = self.setpoint is not None and bool(np.all(p == self.setpoint))
        if not holding and not self.explorer.setpoint_gate(p, self.setpoint):
            raise FlightError(f"internal error: setpoint {p.round(3).tolist()} is not in "
                              "observed-free space; refusing to send it")
        if yaw_enu is not None:
            self.yaw = yaw_enu_to_ned(yaw_enu)
        self.setpoint = p.copy()
        vel = None if world_velocity is None else enu_to_ned(world_velocity)[0]
        self.client.set_setpoint(enu_to_ned(p, self.origin)[0], self.yaw, velocity=vel)


def _true_pose(session: Any, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The latest true pose (world ENU position moved on by its velocity, rotation)."""
    from .frames import ned_to_enu

    s = session.truth.latest if session.truth is not None else None
    if s is None:
        return None
    age = max(0.0, time.monotonic() - s.t)
    if age > 0.5:
        return None
    ned = s.position if s.velocity is None else s.position + s.velocity * age
    return ned_to_enu(ned, origin)[0], quaternion_to_enu_rotation(s.q)


def _drive(ex: Explorer, session: Any, origin: np.ndarray, log: Any, *,
           timeout: float | None, progress: Callable[[str], None] | None,
           map_out: Path | None, live: Any = None) -> ExploreResult:
    from .frames import ned_to_enu
    from .mission import _abort, _arm_in_offboard, _mode_fault, _wait

    client = session.client
    fl = _ExploreFlight(session, ex, origin, log)
    client.on_position = fl.record
    st = client.wait_position()
    if st.armed or st.landed_state not in (0, _LANDED_ON_GROUND):
        raise FlightError(f"the vehicle is already {'armed' if st.armed else 'in the air'} "
                          f"(mode {st.mode}); octopilot flies from the ground, disarmed")
    pose = _true_pose(session, origin)
    if pose is None:
        raise FlightError(f"no true pose from {session.truth.url}: explore's sensor needs it")
    here = pose[0]
    off = float(np.hypot(*(here[:2] - ex.takeoff[:2])))
    if off > 0.3:
        raise FlightError(f"the vehicle stands at world {here.round(2).tolist()}, {off:.2f} m "
                          f"from the ground below the start {ex.start.round(2).tolist()}; move "
                          "it there or give the right --origin")
    rate = float(ex.sensor.rate_hz)
    ground_pt = np.array([here[0], here[1], ex.ground]) if abs(here[2] - ex.ground) < 0.3 \
        else ex.takeoff
    ex.warm_up()
    ex.sense(pose[0], pose[1], fl.world(st))  # a first look from the ground
    ex.replan(0.0)
    fl.yaw = 0.0
    first = ex.takeoff if ex.setpoint_gate(ex.takeoff) else ground_pt
    st = _arm_in_offboard(fl,  # type: ignore[arg-type]
                          lambda: fl.send(first, np.zeros(3), ex.yaw_target))
    t_arm_ms = st.time_boot_ms
    fl.t_arm = time.monotonic()
    straight = float(np.linalg.norm(ex.goal - ex.start))
    budget_s = timeout if timeout is not None else 4.0 * straight / ex.speed + 60.0
    last_ms = st.time_boot_ms
    last_frame_ms = -10 ** 9
    reason = ""
    inside_since: int | None = None
    last_print = time.monotonic()
    tol = max(0.15, ex.margin + 0.05)
    z = ex.ground
    feed = None if live is None else _LiveFeed(live)
    fl.phase = "takeoff"
    try:
        while True:
            try:
                st = client.check_link()
            except VehicleTimeoutError as exc:
                reason = str(exc)
                break
            why = fl.vision_fault()
            if why:
                reason = why
                break
            reason = _mode_fault(client, st)
            if reason:
                break
            t = (st.time_boot_ms - t_arm_ms) / 1000.0
            dt = max(st.time_boot_ms - last_ms, 0) / 1000.0
            last_ms = st.time_boot_ms
            pos = fl.world(st)
            if st.time_boot_ms - last_frame_ms >= 1000.0 / rate:
                pose = _true_pose(session, origin)
                if pose is not None:
                    last_frame_ms = st.time_boot_ms
                    ex.sense(pose[0], pose[1], pos)
            if fl.phase == "takeoff":
                z = min(z + min(ex.speed, 1.0) * dt, float(ex.start[2]))
                fl.send(np.array([ex.start[0], ex.start[1], z]),
                        np.array([0.0, 0.0, 0.0 if z >= ex.start[2] else min(ex.speed, 1.0)]),
                        ex.yaw_target)
                if z >= ex.start[2] and abs(pos[2] - ex.start[2]) < 0.3:
                    fl.phase = "explore"
                    ex.t_plan = -math.inf  # plan again from the air, with what it saw
            else:
                point, yaw, vel = ex.advance(t, dt, pos, ned_to_enu(st.velocity)[0]
                                             if st.velocity is not None else None)
                fl.send(point, vel, yaw)
                if ex.status != "exploring":
                    break
                if ex.at_goal() and float(np.linalg.norm(pos - ex.goal)) <= tol:
                    inside_since = st.time_boot_ms if inside_since is None else inside_since
                    if (st.time_boot_ms - inside_since) / 1000.0 >= 0.5:
                        ex.status = "reached"
                        ex.message = "reached the goal"
                        break
                else:
                    inside_since = None
            if t > budget_s:
                ex.status = "timeout"
                ex.message = (f"the goal was not reached within {budget_s:.0f} s (setpoint "
                              f"{float(np.linalg.norm(ex.setpoint - ex.goal)):.2f} m from it)")
                break
            if feed is not None:
                feed.send(ex, log)
            if progress is not None and time.monotonic() - last_print >= 2.0:
                last_print = time.monotonic()
                progress(f"t {t:5.1f} s  at {np.round(pos, 1).tolist()}  "
                         f"{float(np.linalg.norm(pos - ex.goal)):.1f} m to go  "
                         f"plans {len(ex.plans)}  frames {len(ex.frame_ms)}")
            client.wait_position_after(last_ms, timeout=0.05)
    except KeyboardInterrupt:
        reason = "interrupted (Ctrl-C)"
    except Exception as exc:  # noqa: BLE001 - whatever broke, the vehicle is held and landed
        reason = f"internal error in the explore loop ({type(exc).__name__}: {exc})"
    if reason:
        _abort(fl, reason, 1.0)  # type: ignore[arg-type]
    # hold a moment where it stopped, then land straight down (PX4's Land)
    fl.t_land = time.monotonic()
    fl.phase = "land"
    try:
        if fl.setpoint is not None:
            fl.send(fl.setpoint, np.zeros(3))
        time.sleep(0.5)
        client.land()
        st = _wait(client, "touchdown and auto-disarm", 10.0 + float(ex.goal[2]) / 0.3,
                   lambda s: s.landed_state == _LANDED_ON_GROUND and not s.armed,
                   vehicle_clock=True)
        fl.record(st)  # the log ends on the ground, disarmed (as mission._fly's)
    except FlightError as exc:
        _abort(fl, f"landing: {exc}", 0.0)  # type: ignore[arg-type]
    fl.t_touchdown = time.monotonic()
    client.stop_stream()
    fl.phase = "done"
    if feed is not None:
        feed.send(ex, log, final=True)
    return _result(ex, fl, t_arm_ms, st.time_boot_ms, map_out)


class _LiveFeed:
    """What the live view is sent in flight: each plan once it is adopted, and a snapshot of
    the built map every :data:`~octopilot.liveview.BUILT_EVERY` seconds (the view meshes it
    on its own thread)."""

    def __init__(self, live: Any) -> None:
        from ..liveview import BUILT_EVERY

        self.live = live
        self.every = BUILT_EVERY
        self.plans = 0
        self.t_built = -math.inf

    def send(self, ex: Explorer, log: Any, *, final: bool = False) -> None:
        for p in ex.plans[self.plans:]:
            self.live.plan(p, radius=ex.radius, t=log.elapsed())
        self.plans = len(ex.plans)
        now = time.monotonic()
        if final or now - self.t_built >= self.every:
            self.t_built = now
            self.live.built(ex.built_map(), log.elapsed())


def _result(ex: Explorer, fl: _ExploreFlight, t_arm_ms: int, t_end_ms: int,
            map_out: Path | None) -> ExploreResult:
    from ..collision import CollisionChecker
    from ._model import GROUND_Z, airborne, support_heights
    from .frames import ned_to_enu
    from .mission import grown_checker, stream_gaps

    a = fl.log.arrays()
    sel = (a["time_boot_ms"] >= t_arm_ms) & (a["time_boot_ms"] <= t_end_ms)
    track = np.stack([a["x"][sel], a["y"][sel], a["z"][sel]], axis=1)
    t_ned, ned = fl.session.truth_since(fl.t_arm, fl.t_touchdown)
    truth = ned_to_enu(ned, fl.origin) if len(ned) else None
    chk = grown_checker(CollisionChecker(ex.truth, ex.radius),
                        track if truth is None else np.vstack([track, truth]))
    ground = min(GROUND_Z, float(fl.origin[2]))

    def min_clear(points: np.ndarray) -> float:
        if len(points) == 0:
            return math.nan
        c = chk.clearance(points)
        up = airborne(points[:, 2] - support_heights(ex.truth, points, ground), c, ex.radius)
        return float(c[up].min() if up.any() else c.min())

    true_clear = landing_clear = math.nan
    if truth is not None:
        flying = t_ned < fl.t_land
        # in flight (take-off to the stop before landing): what the safety rule answers for;
        # PX4's Land puts it down straight below, a surface it may sit on
        true_clear = min_clear(truth[flying]) if flying.any() else math.nan
        landing_clear = min_clear(truth[~flying]) if (~flying).any() else math.nan
        truth.setflags(write=False)
    flown = truth if truth is not None else track
    length = float(np.linalg.norm(np.diff(flown, axis=0), axis=1).sum()) if len(flown) > 1 \
        else 0.0
    built = ex.built_map()
    if map_out is not None:
        built.save(map_out)
    fm = np.array(ex.frame_ms, dtype=np.float64).reshape(-1, 3)
    t_flight = (t_end_ms - t_arm_ms) / 1000.0
    in_air = max(t_flight, 1e-9)
    track.setflags(write=False)
    return ExploreResult(
        status=ex.status, message=ex.message, flight_time_s=t_flight, path_length=length,
        replans=max(0, len(ex.plans) - 1), plans=tuple(ex.plans), track=track, truth=truth,
        true_min_clearance=true_clear, min_clearance=min_clear(track), frame_ms=fm,
        replan_ms=np.array(ex.replan_ms, dtype=np.float64), frames=len(fm),
        frame_rate=len(fm) / in_air, built_map=built, map_path=map_out,
        log_path=fl.log.path, radius=ex.radius, speed=ex.speed,
        stats={"margin": ex.margin, "resolution": ex.live.resolution,
               "vetoed_cells": ex.vetoed, "retreats": ex.retreats,
               "landing_min_clearance": landing_clear,
               "trusted_room": ex.trusted_room, **stream_gaps(fl)})
