"""ROS 2 bags in and out, without ROS (extra ``ros``: the ``rosbags`` library).

Out (:class:`BagWriter`): ``plan -o PATH.mcap`` and ``fly --log FLIGHT.mcap`` (or ``.db3``)
write one storage file, the kind RViz 2 (``ros2 bag play``) and Foxglove open, with these
topics (frame ``map``, ENU):

- ``/octopilot/plan`` ``nav_msgs/msg/Path``;
- ``/octopilot/octomap`` ``octomap_msgs/msg/Octomap`` (binary, the ``.bt`` tree data, as
  ``octomap_msgs::binaryMapToMsg`` fills it; the type is registered from its definition) and
  ``/octopilot/map_cloud`` ``sensor_msgs/msg/PointCloud2`` of the occupied cells' centres
  (for viewers without an OctoMap plug-in);
- in flight, per flight-log row: ``/octopilot/pose`` ``geometry_msgs/msg/PoseStamped`` and
  ``/octopilot/odom`` ``nav_msgs/msg/Odometry`` (PX4's estimate), ``/octopilot/setpoint``
  ``geometry_msgs/msg/PoseStamped``, ``/octopilot/truth`` ``geometry_msgs/msg/PoseStamped``
  (``fly --truth``).

In (:func:`bag_to_map`, ``octopilot convert BAG --cloud-topic T --pose-topic T | --tf A:B``):
an OctoMap from recorded ``sensor_msgs/msg/PointCloud2`` frames, each placed by the pose at its
stamp (``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped``,
``PoseWithCovarianceStamped`` or ``TransformStamped`` on a topic, or the ``/tf`` transform
``A -> B``; interpolated between the two poses around the stamp, linearly and by spherical
interpolation); a frame whose stamp has no pose within the tolerance is skipped and counted.
The cloud's points are taken in the pose's child frame (the sensor's). The frames go through
:class:`~octopilot.mapping.MapBuilder` (OctoMap's sensor model), as ``octomap_server`` would
build the map offline; ``discretize`` (OctoMap's option: one ray per end cell, to its centre)
is off by default: measured on a depth bag of the test zone it found 92% of the surface cells
the camera hit, where exact rays found all of them (rays to cell centres clear surface cells
they graze).
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, MapFormatError

__all__ = ["BagWriter", "BagError", "BagConversion", "bag_to_map", "cloud_message",
           "cloud_points", "is_bag_path", "odometry_message", "typestore"]

OCTOMAP_MSG = """std_msgs/Header header
bool binary
string id
float64 resolution
int8[] data
"""
FRAME = "map"
PREFIX = "/octopilot"
_POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
               "geometry_msgs/msg/PoseWithCovarianceStamped",
               "geometry_msgs/msg/TransformStamped")


class BagError(MapFormatError):
    """A bag that cannot be read as asked (missing topic, wrong type, no poses)."""


def typestore() -> Any:
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise InputError("ROS 2 bags need rosbags: pip install 'octopilot[ros]'") from None
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(OCTOMAP_MSG, "octomap_msgs/msg/Octomap"))
    return ts


def _storage(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".mcap", ".db3"):
        raise InputError(f"{path}: a ROS 2 bag file must end in .mcap or .db3")
    return suffix


def is_bag_path(path: str | Path) -> bool:
    """Whether ``path`` names a ROS 2 bag: a ``.mcap``/``.db3`` file or a bag folder."""
    p = Path(path)
    return p.suffix.lower() in (".mcap", ".db3") or (p.is_dir() and
                                                     (p / "metadata.yaml").exists())


# -- writing ------------------------------------------------------------------------------------

class BagWriter:
    """One ROS 2 bag file (``.mcap`` or ``.db3``) of a plan and, optionally, a flight.

    rosbags writes a bag folder (storage file + ``metadata.yaml``); it is written beside the
    target and its storage file moved to ``path`` at :meth:`close`.
    """

    def __init__(self, path: str | Path) -> None:
        self.ts = typestore()
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        suffix = _storage(self.path)
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent
                                          if str(self.path.parent) else "."))
        self._dir = self._tmp / self.path.stem
        plugin = StoragePlugin.MCAP if suffix == ".mcap" else StoragePlugin.SQLITE3
        self._w = Writer(self._dir, version=8, storage_plugin=plugin)
        self._w.open()
        self._conns: dict[str, Any] = {}
        self._t0_wall = time.time()
        self.messages = 0
        self._closed = False

    # helpers
    def _conn(self, topic: str, msgtype: str) -> Any:
        c = self._conns.get(topic)
        if c is None:
            c = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts)
        return c

    def _write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        c = self._conn(topic, msg.__msgtype__)
        self._w.write(c, stamp_ns, self.ts.serialize_cdr(msg, msg.__msgtype__))
        self.messages += 1

    def _header(self, stamp_ns: int) -> Any:
        return _header(self.ts.types, stamp_ns, FRAME)

    def _pose(self, p: np.ndarray, q: tuple[float, float, float, float] = (0, 0, 0, 1)):
        return _pose(self.ts.types, p, q)

    def _now_ns(self) -> int:
        return int(time.time() * 1e9)

    # content
    def plan(self, path: np.ndarray, *, stamp_ns: int | None = None) -> None:
        """The path as ``nav_msgs/msg/Path`` (orientations along each segment, yaw only)."""
        T = self.ts.types
        ns = self._now_ns() if stamp_ns is None else int(stamp_ns)
        h = self._header(ns)
        p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        poses = []
        for i, pt in enumerate(p):
            d = p[min(i + 1, len(p) - 1)] - p[max(i - 1, 0)] if len(p) > 1 else np.zeros(3)
            yaw = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 0 else 0.0
            q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            poses.append(T["geometry_msgs/msg/PoseStamped"](header=h, pose=self._pose(pt, q)))
        self._write(f"{PREFIX}/plan", T["nav_msgs/msg/Path"](header=h, poses=poses), ns)

    def map(self, occupancy: Any, *, stamp_ns: int | None = None) -> None:
        """The map as ``octomap_msgs/msg/Octomap`` and as a cloud of occupied cell centres."""
        T = self.ts.types
        ns = self._now_ns() if stamp_ns is None else int(stamp_ns)
        h = self._header(ns)
        with tempfile.TemporaryDirectory() as d:
            raw = occupancy.save(Path(d) / "m.bt").read_bytes()
        data = raw[raw.index(b"\ndata\n") + len(b"\ndata\n"):]  # the tree data only
        self._write(f"{PREFIX}/octomap", T["octomap_msgs/msg/Octomap"](
            header=h, binary=True, id="OcTree", resolution=float(occupancy.resolution),
            data=np.frombuffer(data, dtype=np.int8).copy()), ns)
        centres = occupancy.cell_centers(np.argwhere(occupancy.occupied))
        self._write(f"{PREFIX}/map_cloud", _cloud(T, h, centres.astype(np.float32)), ns)

    def flight_row(self, row: Mapping[str, Any]) -> None:
        """One flight-log row (:data:`octopilot.flight.log.COLUMNS`): pose, odometry,
        setpoint and truth at ``t`` seconds after the log began."""
        T = self.ts.types
        ns = int((self._t0_wall + float(row["t"])) * 1e9)
        h = self._header(ns)
        pos = np.array([row["x"], row["y"], row["z"]], dtype=np.float64)
        if np.isfinite(pos).all():
            self._write(f"{PREFIX}/pose", T["geometry_msgs/msg/PoseStamped"](
                header=h, pose=self._pose(pos)), ns)
            vel = np.nan_to_num(np.array([row["vx"], row["vy"], row["vz"]], dtype=np.float64))
            self._write(f"{PREFIX}/odom", odometry_message(self.ts, ns, pos, velocity=vel), ns)
        for key, topic in (("sp", "setpoint"), ("true", "truth")):
            p = np.array([row[f"{key}_x"], row[f"{key}_y"], row[f"{key}_z"]], dtype=np.float64)
            if np.isfinite(p).all():
                self._write(f"{PREFIX}/{topic}", T["geometry_msgs/msg/PoseStamped"](
                    header=h, pose=self._pose(p)), ns)

    def close(self) -> Path:
        """Finish the bag and move its storage file to ``path`` (once)."""
        if self._closed:
            return self.path
        self._closed = True
        self._w.close()
        files = [f for f in self._dir.iterdir() if f.suffix in (".mcap", ".db3")]
        try:
            shutil.move(str(files[0]), self.path)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path


def _cloud(T: Any, header: Any, pts: np.ndarray) -> Any:
    """``sensor_msgs/msg/PointCloud2`` of float32 x, y, z."""
    F = T["sensor_msgs/msg/PointField"]
    fields = [F(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    data = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 3)
    return T["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=len(data), fields=fields, is_bigendian=False,
        point_step=12, row_step=12 * len(data), data=data.view(np.uint8).reshape(-1),
        is_dense=True)


def _header(T: Any, stamp_ns: int, frame: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
        sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9)), frame_id=frame)


def _pose(T: Any, p: Any, q: Any = (0.0, 0.0, 0.0, 1.0)) -> Any:
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                      z=float(q[2]), w=float(q[3])))


def cloud_message(ts: Any, points: np.ndarray, stamp_ns: int, frame: str) -> Any:
    """A ``sensor_msgs/msg/PointCloud2`` (float32 x, y, z) of ``points`` in ``frame``."""
    return _cloud(ts.types, _header(ts.types, stamp_ns, frame), points)


def odometry_message(ts: Any, stamp_ns: int, position: Any, quaternion: Any = (0, 0, 0, 1),
                     *, velocity: Any = (0.0, 0.0, 0.0), frame: str = FRAME,
                     child: str = "base_link") -> Any:
    """A ``nav_msgs/msg/Odometry``: ``child`` at ``position`` / ``quaternion`` (x, y, z, w) in
    ``frame``, moving at ``velocity`` (no covariance)."""
    T = ts.types
    V = T["geometry_msgs/msg/Vector3"]
    v = [float(c) for c in velocity]
    return T["nav_msgs/msg/Odometry"](
        header=_header(T, stamp_ns, frame), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(T, position, quaternion),
                                                       covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=v[0], y=v[1], z=v[2]),
                                               angular=V(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36)))


# -- reading ------------------------------------------------------------------------------------

_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def cloud_points(msg: Any) -> np.ndarray:
    """(n, 3) float64 x, y, z of a ``sensor_msgs/msg/PointCloud2`` (NaN points dropped)."""
    fields = {f.name: f for f in msg.fields}
    if not all(k in fields for k in "xyz"):
        raise BagError(f"a PointCloud2 without x, y, z fields (it has "
                       f"{', '.join(fields) or 'none'})")
    end = ">" if msg.is_bigendian else "<"
    dt = np.dtype({"names": list("xyz"),
                   "formats": [end + _PF_DTYPES[fields[k].datatype] for k in "xyz"],
                   "offsets": [fields[k].offset for k in "xyz"],
                   "itemsize": int(msg.point_step)})
    n = int(msg.width) * int(msg.height)
    buf = np.asarray(msg.data, dtype=np.uint8)
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        rows = buf.reshape(msg.height, msg.row_step)[:, :msg.width * msg.point_step]
        buf = np.ascontiguousarray(rows).reshape(-1)
    rec = np.frombuffer(buf.tobytes(), dtype=dt, count=n)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    return pts[np.isfinite(pts).all(axis=1)]


def _stamp(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _slerp(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + f * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - f) * th) * a + math.sin(f * th) * b) / math.sin(th)


def _pose_of(msg: Any, msgtype: str) -> tuple[np.ndarray, np.ndarray]:
    if msgtype == "geometry_msgs/msg/TransformStamped":
        tr = msg.transform
        p, q = tr.translation, tr.rotation
    else:
        pose = msg.pose.pose if msgtype in ("nav_msgs/msg/Odometry",
                                            "geometry_msgs/msg/PoseWithCovarianceStamped") \
            else msg.pose
        p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z], float), np.array([q.x, q.y, q.z, q.w], float)


@dataclass(frozen=True)
class BagConversion:
    """What :func:`bag_to_map` did."""

    frames: int
    skipped: int
    points: int
    seconds: float
    bag_seconds: float


def _bag_paths(bag: str | Path) -> list[Path]:
    p = Path(bag)
    if not p.exists():
        raise BagError(f"bag not found: {p}")
    return [p]


def bag_to_map(bag: str | Path, *, cloud_topic: str, pose_topic: str | None = None,
               tf: str | None = None, resolution: float = 0.1, bounds: object = None,
               max_range: float = -1.0, tolerance: float = 0.05, discretize: bool = False,
               progress: Callable[[Iterable], Iterable] | None = None
               ) -> tuple[Any, BagConversion]:
    """An :class:`~octopilot.occupancy.OccupancyMap` built from a bag's clouds and poses
    (see the module docstring). ``bounds`` default: the box of every sensor origin and point
    used."""
    from rosbags.highlevel import AnyReader

    from .mapping import MapBuilder, unique_cells

    ts = typestore()
    if (pose_topic is None) == (tf is None):
        raise InputError("give the poses as --pose-topic TOPIC or --tf PARENT:CHILD (one)")
    if tf is not None and (tf.count(":") != 1 or "" in tf.split(":")):
        raise InputError(f"--tf {tf}: expected PARENT:CHILD, e.g. map:base_link")
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise InputError(f"pose tolerance must be > 0 s, got {tolerance!r}")
    t0 = time.perf_counter()
    try:
        reader = AnyReader(_bag_paths(bag), default_typestore=ts)
        reader.open()
    except BagError:
        raise
    except Exception as exc:  # rosbags raises its own errors for malformed bags
        raise BagError(f"{bag}: not a readable ROS 2 bag ({exc})") from None
    try:
        by_topic = {c.topic: c for c in reader.connections}
        cloud_c = [c for c in reader.connections if c.topic == cloud_topic]
        if not cloud_c:
            raise BagError(f"{bag}: no topic {cloud_topic}; it has "
                           f"{', '.join(sorted(by_topic)) or 'none'}")
        if cloud_c[0].msgtype != "sensor_msgs/msg/PointCloud2":
            raise BagError(f"{bag}: {cloud_topic} is {cloud_c[0].msgtype}, not "
                           "sensor_msgs/msg/PointCloud2")
        if pose_topic is not None:
            pose_c = [c for c in reader.connections if c.topic == pose_topic]
            if not pose_c:
                raise BagError(f"{bag}: no topic {pose_topic}; it has "
                               f"{', '.join(sorted(by_topic)) or 'none'}")
            if pose_c[0].msgtype not in _POSE_TYPES:
                raise BagError(f"{bag}: {pose_topic} is {pose_c[0].msgtype}, not a pose "
                               f"({', '.join(_POSE_TYPES)})")
        else:
            pose_c = [c for c in reader.connections if c.topic in ("/tf", "/tf_static")
                      and c.msgtype == "tf2_msgs/msg/TFMessage"]
            if not pose_c:
                raise BagError(f"{bag}: no /tf topic for --tf {tf}")
        stamps, pos, quats = [], [], []
        parent, child = tf.split(":") if tf is not None else ("", "")
        for conn, _, raw in reader.messages(connections=pose_c):
            msg = reader.deserialize(raw, conn.msgtype)
            if tf is not None:
                for tr in msg.transforms:
                    if tr.header.frame_id.lstrip("/") == parent and \
                            tr.child_frame_id.lstrip("/") == child:
                        p, q = _pose_of(tr, "geometry_msgs/msg/TransformStamped")
                        stamps.append(_stamp(tr.header))
                        pos.append(p)
                        quats.append(q)
            else:
                p, q = _pose_of(msg, conn.msgtype)
                stamps.append(_stamp(msg.header))
                pos.append(p)
                quats.append(q)
        if not stamps:
            raise BagError(f"{bag}: no poses on {pose_topic or '/tf ' + tf}")
        order = np.argsort(stamps)
        st = np.asarray(stamps)[order]
        P = np.asarray(pos)[order]
        Q = np.asarray(quats)[order]
        frames: list[tuple[np.ndarray, np.ndarray]] = []
        skipped = 0
        n_points = 0
        t_first, t_last = math.inf, -math.inf
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)  # of every origin and point used
        msgs = reader.messages(connections=cloud_c)
        total = sum(c.msgcount for c in cloud_c)
        it = progress(msgs, total) if progress is not None else msgs
        for conn, _, raw in it:
            msg = reader.deserialize(raw, conn.msgtype)
            t = _stamp(msg.header)
            i = int(np.searchsorted(st, t))
            near = min(abs(st[j] - t) for j in (i - 1, i) if 0 <= j < len(st))
            if near > tolerance:
                skipped += 1
                continue
            if 0 < i < len(st) and st[i] > st[i - 1]:
                f = (t - st[i - 1]) / (st[i] - st[i - 1])
                p = P[i - 1] + f * (P[i] - P[i - 1])
                q = _slerp(Q[i - 1], Q[i], f)
            else:  # before the first pose, after the last, or on a repeated stamp
                j = min(i, len(st) - 1)
                p, q = P[j], Q[j]
            pts = cloud_points(msg)
            world = pts @ _quat_matrix(q).T + p
            lo = np.minimum(np.minimum(lo, world.min(axis=0) if len(world) else p), p)
            hi = np.maximum(np.maximum(hi, world.max(axis=0) if len(world) else p), p)
            if discretize:  # now (MapBuilder would do the same): a frame's memory is its cells
                keys = unique_cells(np.floor(world.astype(np.float32).astype(np.float64)
                                             * (1.0 / resolution))).astype(np.int32)
                frames.append((p, keys))
            else:
                frames.append((p, world.astype(np.float32)))
            n_points += len(pts)
            t_first, t_last = min(t_first, t), max(t_last, t)
    finally:
        reader.close()
    if not frames:
        raise BagError(f"{bag}: no {cloud_topic} frame has a pose within {tolerance:g} s "
                       f"({skipped} skipped)")
    if bounds is None:  # a cell beyond the highest point, so its own cell is inside
        b = [lo[0], hi[0] + resolution, lo[1], hi[1] + resolution, lo[2], hi[2] + resolution]
    else:
        b = bounds
    builder = MapBuilder(b, resolution, max_range=max_range, discretize=discretize)
    for o, k in frames:
        builder.insert(o, (k + 0.5) * resolution if discretize else k)
    occ = builder.occupancy()
    return occ, BagConversion(len(frames), skipped, n_points, time.perf_counter() - t0,
                              max(t_last - t_first, 0.0))
