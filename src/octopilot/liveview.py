"""A live 3D view in rerun (``--rerun``, ``--rerun-connect ADDR``, ``--rerun-save F``; extra
``viz``): the map, the plan, and in flight the vehicle, its track and its setpoints.

Entities (world ENU metres, z up; one timeline ``flight``, seconds since the log began):

- ``world/map``: the occupied cells' exposed faces as one mesh (``viz.surface_mesh``,
  coarsened to at most 200,000 faces), static;
- ``world/plan``: the path as a line strip, static (again when the flight replans);
- ``world/vehicle``: a sphere of the vehicle's radius at its estimated position;
- ``world/track``: the estimated track so far, ``world/truth``: the true one (``fly --truth``);
- ``world/setpoint``: the setpoint being streamed.

``explore`` adds, on the ``flight`` timeline: ``world/built``, the vehicle's map as it grows
(every :data:`BUILT_EVERY` seconds, meshed on a worker thread from a snapshot, so the flight
loop only copies the grid), and every plan adopted as ``world/plan``; its truth is
``world/map``, translucent.

rerun's SDK batches and sends from its own threads; a flight row costs a few tens of
microseconds here (``benchmarks/bench_liveview.py`` measures what it does to the setpoint
stream's timing).
"""

from __future__ import annotations

import socket
import threading
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["LiveView", "LiveViewError", "DEFAULT_ADDRESS"]

#: where a rerun viewer listens by default (``rerun`` started with no arguments)
DEFAULT_ADDRESS = "127.0.0.1:9876"
#: the track is sent again after this many new points (a line strip of the whole track)
TRACK_EVERY = 10
MAX_MAP_FACES = 200_000
#: seconds between two meshes of the map explore builds
BUILT_EVERY = 2.0


class LiveViewError(InputError):
    """rerun is not installed, or its viewer cannot be reached."""


def _url(address: str) -> tuple[str, str, int]:
    """(gRPC URL, host, port) of ``HOST:PORT`` or a ``rerun+http://HOST:PORT/proxy`` URL."""
    rest = address
    for prefix in ("rerun+http://", "rerun+https://", "rerun://", "http://"):
        if rest.startswith(prefix):
            rest = rest[len(prefix):]
            break
    hostport = rest.split("/", 1)[0]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise LiveViewError(f"--rerun-connect {address}: expected HOST:PORT or "
                            "rerun+http://HOST:PORT/proxy")
    return f"rerun+http://{host}:{int(port)}/proxy", host, int(port)


class LiveView:
    """One rerun recording, streamed to a viewer (``connect``) and/or saved (``save``).

    Parameters
    ----------
    connect : str, optional, ``HOST:PORT`` (or a rerun URL) of a running viewer; refused at
        once, with one line, when nothing listens there.
    save : path, optional, an ``.rrd`` file to write.
    name : str, the recording's application id.
    """

    def __init__(self, *, connect: str | None = None, save: str | Path | None = None,
                 name: str = "octopilot") -> None:
        if connect is None and save is None:
            raise InputError("LiveView needs a viewer address or an .rrd file")
        try:
            import rerun as rr
        except ImportError:
            raise LiveViewError("--rerun needs rerun: pip install 'octopilot[viz]'") from None
        self.rr = rr
        url = None
        if connect is not None:
            url, host, port = _url(connect)
            try:
                with socket.create_connection((host, port), timeout=3.0):
                    pass
            except OSError as exc:
                raise LiveViewError(f"--rerun-connect {connect}: no rerun viewer there "
                                    f"({exc.strerror or exc})") from None
        self.rec = rr.RecordingStream(name)
        sinks: list[Any] = []
        if save is not None:
            p = Path(save)
            if p.suffix.lower() != ".rrd":
                raise InputError(f"--rerun-save {save}: the file must end in .rrd")
            sinks.append(rr.FileSink(str(p)))
        if url is not None:
            sinks.append(rr.GrpcSink(url))
        self.rec.set_sinks(*sinks)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._track: list[np.ndarray] = []
        self._truth: list[np.ndarray] = []
        self._radius = 0.0
        self._closed = False
        self._built_lock = threading.Condition()
        self._built_queue: deque[tuple[Any, float]] = deque()
        self._built_worker: threading.Thread | None = None

    # -- static content ----------------------------------------------------------------------
    def map(self, occupancy: Any, *, translucent: bool = False) -> None:
        """The occupied cells (their exposed faces) as one static mesh (``translucent``:
        the truth behind a map being built)."""
        from .viz import surface_mesh

        verts, tris, k = surface_mesh(occupancy, max_faces=MAX_MAP_FACES)
        if len(tris):
            self.rec.log("world/map", self.rr.Mesh3D(
                vertex_positions=verts, triangle_indices=tris,
                albedo_factor=[0.55, 0.55, 0.6, 0.25 if translucent else 1.0]), static=True)

    def plan(self, path: np.ndarray, *, radius: float | None = None,
             t: float | None = None) -> None:
        """The planned path: static (a replan replaces it), or at ``t`` seconds of the
        ``flight`` timeline (explore: every plan stays in the recording)."""
        p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
        if radius is not None:
            self._radius = float(radius)
        if len(p):
            if t is not None:
                self.rec.set_time("flight", duration=float(t))
            self.rec.log("world/plan", self.rr.LineStrips3D([p], colors=[[40, 120, 230]],
                                                            radii=0.03), static=t is None)

    def built(self, occupancy: Any, t: float) -> None:
        """The map built so far, at ``t`` seconds of the ``flight`` timeline: meshed and sent
        by a worker thread, in order (a mesh takes tens of milliseconds, a snapshot comes every
        :data:`BUILT_EVERY` seconds). ``occupancy`` must be a snapshot the caller no longer
        changes."""
        with self._built_lock:
            self._built_queue.append((occupancy, float(t)))
            if self._built_worker is None:
                self._built_worker = threading.Thread(target=self._mesh_built, daemon=True,
                                                      name="liveview-built")
                self._built_worker.start()
            self._built_lock.notify()

    def _mesh_built(self) -> None:
        from .viz import surface_mesh

        while True:
            with self._built_lock:
                while not self._built_queue and not self._closed:
                    self._built_lock.wait()
                if not self._built_queue:
                    return
                job = self._built_queue.popleft()
            verts, tris, _ = surface_mesh(job[0], max_faces=MAX_MAP_FACES)
            self.rec.set_time("flight", duration=job[1])
            if len(tris):
                self.rec.log("world/built", self.rr.Mesh3D(
                    vertex_positions=verts, triangle_indices=tris,
                    albedo_factor=[0.85, 0.55, 0.25, 1.0]))

    # -- in flight ---------------------------------------------------------------------------
    def flight_row(self, row: Mapping[str, Any]) -> None:
        """One flight-log row (:data:`octopilot.flight.log.COLUMNS` as keys)."""
        rr = self.rr
        self.rec.set_time("flight", duration=float(row["t"]))
        pos = np.array([row["x"], row["y"], row["z"]], dtype=np.float64)
        if np.isfinite(pos).all():
            self.rec.log("world/vehicle", rr.Ellipsoids3D(
                centers=[pos], half_sizes=[[max(self._radius, 0.05)] * 3],
                colors=[[240, 140, 30]]))
            self._track.append(pos)
            if len(self._track) % TRACK_EVERY == 1:
                self.rec.log("world/track", rr.LineStrips3D([np.array(self._track)],
                                                            colors=[[240, 140, 30]]))
        sp = np.array([row["sp_x"], row["sp_y"], row["sp_z"]], dtype=np.float64)
        if np.isfinite(sp).all():
            self.rec.log("world/setpoint", rr.Points3D([sp], colors=[[30, 200, 90]],
                                                       radii=0.06))
        tr = np.array([row["true_x"], row["true_y"], row["true_z"]], dtype=np.float64)
        if np.isfinite(tr).all():
            self._truth.append(tr)
            if len(self._truth) % TRACK_EVERY == 1:
                self.rec.log("world/truth", rr.LineStrips3D([np.array(self._truth)],
                                                            colors=[[200, 40, 40]]))

    def close(self) -> None:
        """Send the whole tracks once more and flush everything to the sinks (once)."""
        if self._closed:
            return
        with self._built_lock:  # the worker meshes what is queued, then ends
            self._closed = True
            self._built_lock.notify()
        if self._built_worker is not None:
            self._built_worker.join()
        rr = self.rr
        if self._track:
            self.rec.log("world/track", rr.LineStrips3D([np.array(self._track)],
                                                        colors=[[240, 140, 30]]))
        if self._truth:
            self.rec.log("world/truth", rr.LineStrips3D([np.array(self._truth)],
                                                        colors=[[200, 40, 40]]))
        self.rec.flush()
        self.rec.disconnect()


def entity_paths(rrd: str | Path) -> set[str]:
    """The entity paths an ``.rrd`` file holds (read back with rerun's own reader)."""
    from rerun.chunk import RrdReader

    schema = RrdReader(str(rrd)).store().schema()
    return {str(c.entity_path) for c in schema.component_columns()}
