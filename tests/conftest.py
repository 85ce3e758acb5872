"""Shared fixtures: where the real Gazebo worlds are, and whether Debian's octomap-tools exist."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def worlds_dir() -> Path:
    """``$OCTOPILOT_WORLDS``, defaulting to ``../shared/worlds`` beside the repository."""
    return Path(os.environ.get("OCTOPILOT_WORLDS", REPO.parent / "shared" / "worlds")).resolve()


@pytest.fixture(scope="session")
def shared_worlds() -> Path:
    d = worlds_dir()
    if not d.is_dir():
        pytest.skip(f"real Gazebo worlds not found at {d} (set OCTOPILOT_WORLDS)")
    return d


@pytest.fixture(scope="session")
def octomap_tools() -> dict[str, str]:
    tools = {name: shutil.which(name) for name in ("convert_octree", "compare_octrees")}
    missing = [n for n, p in tools.items() if p is None]
    if missing:
        pytest.skip(f"Debian octomap-tools not installed ({', '.join(missing)} missing)")
    return tools  # type: ignore[return-value]


def px4_sitl_dir() -> Path:
    """``$OCTOPILOT_PX4_SITL``, defaulting to ``../shared/px4-sitl`` beside the repository."""
    return Path(os.environ.get("OCTOPILOT_PX4_SITL", REPO.parent / "shared" / "px4-sitl"))


@pytest.fixture(scope="session")
def px4_root() -> Path:
    d = px4_sitl_dir()
    if not (d / "run.sh").is_file():
        pytest.skip(f"the real PX4 (SITL) is not at {d} (set OCTOPILOT_PX4_SITL)")
    return d.resolve()


class UdpRelay:
    """Forwards UDP datagrams arriving on ``listen`` to each of ``outs`` (loopback ports) and
    answers go back to whoever sent last, until :meth:`cut` stops the ``cuttable`` ones: a
    pose source that goes silent mid-flight."""

    def __init__(self, listen: int, outs: list[int], cuttable: set[int] | None = None) -> None:
        import socket
        import threading

        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.bind(("127.0.0.1", listen))
        self.up.settimeout(0.05)
        self.downs = []
        for port in outs:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            while s.getsockname()[1] in outs:  # the kernel may hand out a port a test chose
                s.close()
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
            s.settimeout(0.0)
            self.downs.append((s, port))
        self.cuttable = set(cuttable or ())
        self.cut_ports: set[int] = set()
        self.source = None
        self.forwarded = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def cut(self) -> None:
        self.cut_ports = set(self.cuttable)

    def _run(self) -> None:

        while not self._stop.is_set():
            try:
                data, addr = self.up.recvfrom(65535)
                self.source = addr
                for s, port in self.downs:
                    if port not in self.cut_ports:
                        s.sendto(data, ("127.0.0.1", port))
                        self.forwarded += 1
            except (TimeoutError, BlockingIOError):
                pass
            except OSError:
                pass
            for s, port in self.downs:  # commands back to the source (stream rates)
                try:
                    while True:
                        data, _ = s.recvfrom(65535)
                        if self.source is not None and port not in self.cut_ports:
                            self.up.sendto(data, self.source)
                except (BlockingIOError, OSError):
                    pass

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.up.close()
        for s, _ in self.downs:
            s.close()


@pytest.fixture(scope="session")
def door_bt(tmp_path_factory) -> Path:
    """A .bt of a wall at x 1.5..1.7 with a 1 m door at y -0.5..0.5 (the flight tests' door
    world), for the tests that fly it against ``octopilot sim`` and record the flight."""
    from octopilot.occupancy import OccupancyMap

    m = OccupancyMap.from_boxes([(1.5, 1.7, -3, -0.5, 0, 3), (1.5, 1.7, 0.5, 3, 0, 3)],
                                resolution=0.1, bounds=[-1, 5, -3, 3, 0, 3])
    return m.save(tmp_path_factory.mktemp("door") / "door.bt")
