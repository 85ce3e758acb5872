"""Benchmark runs as Ray tasks (``octopilot bench ... --ray [ADDRESS]``; extra ``cluster``).

Ray, not a home-made scheduler: a local Ray instance when no address is given, an existing
cluster (``HOST:PORT`` of its head, or a ``ray://HOST:PORT`` client address) otherwise. Each
worker is a Ray actor that builds the same :class:`~.runner._Context` a ``--jobs`` worker
builds (map read once, planners built and warmed up before any run is timed), so its records
are the ones a serial run writes, timings and timestamps aside. The map's ``.bt`` bytes go
through Ray's object store once (``ray.put``); an actor on another node writes them to a
temporary file of its own, so the cluster needs no shared file system.

One run is in flight per actor; records come back as runs finish and the runner writes each
before the next arrives (``--resume`` works as with processes). An actor that dies (its node
lost, its process killed) loses only the run it held: that run is given to a new actor, up to
:data:`RETRIES` times.
"""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from ..errors import OctopilotError

__all__ = ["RayUnavailable", "ray_records", "check_address"]

#: how often one run is given to a new actor after the one holding it died
RETRIES = 2
#: seconds to reach a cluster's head before ``--ray ADDRESS`` is refused
CONNECT_TIMEOUT_S = 5.0


class RayUnavailable(OctopilotError):
    """Ray is not installed, or the cluster named cannot be reached."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayUnavailable("--ray needs Ray: pip install 'octopilot[cluster]'") from None
    return ray


def check_address(address: str) -> None:
    """Refuse, in a few seconds, an address nothing answers on (Ray itself retries for
    minutes)."""
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise RayUnavailable(f"--ray {address}: expected HOST:PORT or ray://HOST:PORT")
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise RayUnavailable(f"--ray {address}: cannot reach a Ray cluster there "
                             f"({exc.strerror or exc})") from None


def _worker_class(ray: Any) -> Any:
    @ray.remote(num_cpus=1, max_restarts=0)
    class BenchWorker:  # pragma: no cover - runs in Ray's worker processes (tested end to end)
        def __init__(self, job: Any, map_bytes: bytes, suffix: str) -> None:
            from .runner import _Context

            # the context reads the map once, here: the file is gone before any run
            with tempfile.TemporaryDirectory(prefix="octopilot-map-") as d:
                path = Path(d) / f"map{suffix}"
                path.write_bytes(map_bytes)
                self.ctx = _Context(replace(job, map_path=path))

        def run(self, task: Any) -> dict[str, Any]:
            return self.ctx.run(task)

        def pid(self) -> int:
            return os.getpid()

    return BenchWorker


class RayPool:
    """Ray started (or joined) for one benchmark, and its actors."""

    def __init__(self, job: Any, workers: int | None, address: str | None) -> None:
        ray = self.ray = _import_ray()
        if address:
            check_address(address)
        self.started = not ray.is_initialized()
        if self.started:
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
            if address:
                kw["address"] = address
            elif workers:
                kw["num_cpus"] = workers
            try:
                ray.init(**kw)
            except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ...
                raise RayUnavailable(f"--ray {address or '(local)'}: Ray did not start "
                                     f"({str(exc).splitlines()[0] if str(exc) else exc})") \
                    from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = max(1, min(workers or cpus, cpus))
        self.address = address or "local"
        self._cls = _worker_class(ray)
        self._job = job
        self._map = ray.put(Path(job.map_path).read_bytes())
        self._suffix = Path(job.map_path).suffix
        self.actors: list[Any] = []

    def new_actor(self) -> Any:
        a = self._cls.remote(self._job, self._map, self._suffix)
        self.actors.append(a)
        return a

    def close(self) -> None:
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:  # noqa: BLE001 - already gone
                pass
        self.actors.clear()
        if self.started:
            self.ray.shutdown()


def ray_records(pool: RayPool, tasks: list[Any]) -> Iterator[dict[str, Any]]:
    """Run ``tasks`` on ``pool``'s actors, one in flight per actor; yield records as they
    finish."""
    ray = pool.ray
    from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError, RayTaskError

    lost = (RayActorError, ActorDiedError, ActorUnavailableError)
    queue = list(reversed(tasks))
    tries: dict[Any, int] = {}
    inflight: dict[Any, tuple[Any, Any]] = {}  # ref -> (actor, task)

    def give(actor: Any) -> None:
        if queue:
            task = queue.pop()
            inflight[actor.run.remote(task)] = (actor, task)

    for _ in range(min(pool.workers, len(tasks))):
        give(pool.new_actor())
    while inflight:
        done, _ = ray.wait(list(inflight), num_returns=1)
        ref = done[0]
        actor, task = inflight.pop(ref)
        try:
            rec = ray.get(ref)
        except lost as exc:
            n = tries.get(task.key, 0) + 1
            tries[task.key] = n
            if n > RETRIES:
                raise RayUnavailable(f"run {task.key} lost {n} Ray workers: {exc}") from None
            queue.append(task)  # this run again, first, on a new actor
            give(pool.new_actor())
            continue
        except RayTaskError as exc:
            raise exc.as_instanceof_cause() from None
        yield rec
        give(actor)
