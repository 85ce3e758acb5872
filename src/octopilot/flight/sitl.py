"""Start and stop PX4 SITL (the real autopilot with its SIH simulator) for tests and benchmarks.

``run.sh INSTANCE WORKDIR`` of a PX4 SITL folder (``../shared/px4-sitl`` beside this
repository; ``$OCTOPILOT_PX4_SITL`` elsewhere) runs PX4 in the foreground: instance N shifts
every port by N (Offboard link: PX4 sends to udp 14540 + N; SIH's ground truth to 19410 + N)
and is MAVLink system N + 1; a fresh WORKDIR means default parameters, a kept one keeps what
was set. :class:`PX4SITL` runs one in its own process group and stops it by its PID.

Examples
--------
>>> sitl = PX4SITL("/nonexistent/px4-sitl")  # doctest: +IGNORE_EXCEPTION_DETAIL
Traceback (most recent call last):
...
octopilot.errors.InputError: PX4 SITL not found: /nonexistent/px4-sitl/run.sh is missing
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from ..errors import FlightError, InputError

__all__ = ["PX4SITL", "find_px4_sitl", "OFFBOARD_PORT", "TRUTH_PORT"]

OFFBOARD_PORT = 14540
TRUTH_PORT = 19410
_READY = "Ready for takeoff"
_STARTED = "Startup script returned"


def find_px4_sitl(default: str | os.PathLike | None = None) -> Path | None:
    """The PX4 SITL folder: ``$OCTOPILOT_PX4_SITL``, else ``default``; None if neither holds a
    ``run.sh``."""
    for cand in (os.environ.get("OCTOPILOT_PX4_SITL"), default):
        if cand and (Path(cand) / "run.sh").is_file():
            return Path(cand).resolve()
    return None


class PX4SITL:
    """One PX4 SITL instance.

    Parameters
    ----------
    root : path, the PX4 SITL folder (holding ``run.sh``).
    instance : int, 0..9: ports shift by it, MAVLink system id ``instance + 1``.
    workdir : path, optional; default a new temporary folder (default parameters), removed by
        :meth:`cleanup`.
    """

    def __init__(self, root: str | os.PathLike, instance: int = 0,
                 workdir: str | os.PathLike | None = None) -> None:
        self.root = Path(root)
        if not (self.root / "run.sh").is_file():
            raise InputError(f"PX4 SITL not found: {self.root / 'run.sh'} is missing")
        if not (isinstance(instance, int) and 0 <= instance <= 9):
            raise InputError(f"instance must be 0..9, got {instance!r}")
        self.instance = instance
        self._own_dir = workdir is None
        self.workdir = Path(tempfile.mkdtemp(prefix=f"px4-sitl-{instance}-")) \
            if workdir is None else Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.proc: subprocess.Popen | None = None
        self._out = None

    @property
    def offboard_url(self) -> str:
        return f"udpin:127.0.0.1:{OFFBOARD_PORT + self.instance}"

    @property
    def truth_url(self) -> str:
        return f"udpin:127.0.0.1:{TRUTH_PORT + self.instance}"

    @property
    def output_path(self) -> Path:
        return self.workdir / "px4.out"

    def output(self) -> str:
        try:
            return self.output_path.read_text(errors="replace")
        except OSError:
            return ""

    def start(self, *, ready_timeout: float = 30.0, wait_ready: bool = True) -> PX4SITL:
        """Start PX4; with ``wait_ready``, wait until it says "Ready for takeoff" (about 5 s
        with GPS; a PX4 set up for vision says it only once the vision feed runs)."""
        if self.proc is not None and self.proc.poll() is None:
            return self
        if self._out is not None:
            self._out.close()
        self._out = open(self.output_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [str(self.root / "run.sh"), str(self.instance), str(self.workdir)],
            stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True)
        deadline = time.monotonic() + ready_timeout
        while True:
            out = self.output()
            if "already running" in out:  # another PX4 of this instance owns its ports
                self.stop()
                raise FlightError(f"PX4 SITL instance {self.instance} is already running "
                                  "elsewhere (its server answered); stop it or use another "
                                  "instance")
            if wait_ready and _READY in out:
                break
            if not wait_ready and _STARTED in out:
                break
            if self.proc.poll() is not None:
                self.stop()
                raise FlightError(f"PX4 SITL exited with code {self.proc.returncode}: "
                                  f"{self.output()[-400:]}")
            if time.monotonic() > deadline:
                self.stop()
                raise FlightError(f"PX4 SITL did not get ready within {ready_timeout:g} s")
            time.sleep(0.1)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL: the autopilot dies mid-flight (fault tests)."""
        if self.alive():
            assert self.proc is not None
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout`` s."""
        if self.alive():
            assert self.proc is not None
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    pass
            except ProcessLookupError:
                pass
        if self._out is not None:
            self._out.close()
            self._out = None

    def cleanup(self) -> None:
        """Stop it and remove a workdir this object made."""
        self.stop()
        if self._own_dir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> PX4SITL:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.cleanup()

    def configure_vision(self, *, timeout: float = 30.0) -> list[str]:
        """Set this instance's parameters for external vision (and SIH's IMU), store them and
        restart PX4 on them; returns what changed. Leaves PX4 running, not ready until a
        vision feed runs."""
        from .offboard import OffboardClient
        from .vision import configure_ekf2, vision_setup

        self.start(ready_timeout=timeout)
        client = OffboardClient(self.offboard_url, heartbeat_timeout=timeout)
        try:
            client.connect()
            changes, _ = configure_ekf2(client, vision_setup(sih=True))
        finally:
            client.close()
        self.stop()
        self.start(wait_ready=False)
        return [str(c) for c in changes]
