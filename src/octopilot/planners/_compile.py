"""The first compile on a new machine, in two processes.

numba compiles one function at a time under the GIL, so a cold ``plan`` uses one core for
20 s. A planner that names a split (:meth:`~.base.Planner._helper_job`) compiles in two
processes instead: a helper process (``python -m octopilot.planners._compile``) runs the
planner's own search and verification on the small warm-up problem with the options the split
gives (for thetastar, without its coarse heuristic), while this process compiles the endpoint
checks and the kernels those options leave out (the coarse heuristic), then the ones the helper
reaches last, last first (:meth:`~.base.Planner._compile_own_share`). Both write numba's cache;
each kernel is compiled by whichever process gets there first and loaded by the other. This
process then waits for the helper and solves the warm-up problem itself, loading what the
helper compiled. A helper that fails or never answers costs nothing but the wait: this process
then compiles what is missing itself.

The helper can be started, and given the problem of a planner's default options, before the
map is read (:func:`prestart`, as the CLI does): the warm-up problem does not depend on the
map (the checker's arrays are always of the same kinds), so the helper compiles while this
process reads the map and computes its clearance.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from typing import Any

__all__ = ["Helper", "prestart", "take"]

#: seconds this process waits for a helper after its own share
HELPER_WAIT_S = 300.0

_pending: Helper | None = None


def _cache_dir() -> str:
    from numba.core import config

    return str(getattr(config, "CACHE_DIR", "") or "")


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class Helper:
    """A helper process compiling into this process's numba cache."""

    def __init__(self) -> None:
        env = {**os.environ, "NUMBA_CACHE_DIR": _cache_dir()}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "octopilot.planners._compile"], stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        self.job: dict[str, Any] | None = None

    def send(self, job: dict[str, Any]) -> bool:
        """Give the helper its problem; False when it is gone."""
        self.job = job
        try:
            assert self.proc.stdin is not None
            self.proc.stdin.write(pickle.dumps(job))
            self.proc.stdin.close()
            return True
        except (OSError, ValueError):
            return False

    def wait(self, timeout: float = HELPER_WAIT_S) -> bool:
        """Wait for the helper; True when it compiled its share."""
        try:
            return self.proc.wait(timeout) == 0
        except subprocess.TimeoutExpired:
            self.close()
            return False

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:  # pragma: no cover - already broken
                pass


def usable() -> bool:
    """Whether a helper can help: two cores, and a numba cache folder both processes use."""
    return _cores() >= 2 and bool(_cache_dir()) and os.environ.get(
        "OCTOPILOT_COMPILE_HELPER", "1") != "0"


def prestart(planner_cls: type, radius: float, *, defaults: bool = True,
             unknown: str = "free") -> None:
    """Start a helper now, if the planner has a split and its kernels are not in the cache yet
    (else do nothing); with ``defaults`` (the planner will have its default options), give it
    the warm-up problem at once."""
    global _pending
    if _pending is not None or not usable() or not planner_cls._has_compile_split():
        return
    if planner_cls.kernels_cached_for_class():
        return
    _pending = Helper()
    if defaults:
        _pending.send({"planner": planner_cls.name, "options": None, "resolution": None,
                       "radius": float(radius), "unknown": unknown, "kinds": None})


def take(job: dict[str, Any]) -> Helper | None:
    """A helper working on ``job``: the one :func:`prestart` started (then forgotten here) if
    it has no problem yet or the same one (the warm-up problem does not depend on the map),
    else a new one; None when no helper can help."""
    global _pending
    h, _pending = _pending, None
    if h is not None and (h.proc.poll() not in (None, 0) or h.job is not None
                          and not _same(h.job, job)):
        h.close()  # it failed, or it compiles for other options
        h = None
    if h is None:
        if not usable():
            return None
        h = Helper()
    if h.job is None and not h.send(job):
        h.close()
        return None
    return h


def _same(sent: dict[str, Any], job: dict[str, Any]) -> bool:
    # radius, resolution and the unknown policy only size the warm-up map: the kernels'
    # types are those of the planner, its options and the checker's arrays
    return sent["planner"] == job["planner"] and sent["options"] == job["options"] \
        and sent["kinds"] in (None, job["kinds"])


def _main() -> int:
    # numba's own start-up (its first compile initialises the target) before the problem
    # arrives, while the parent reads its map
    import numba

    numba.njit(lambda x: x + 1)(1)
    data = sys.stdin.buffer.read()
    if not data:
        return 0
    job = pickle.loads(data)
    from .base import _warmup_for, get_planner

    # no resolution (a job sent before the map was read): the warm-up map's size only
    chk, start, goal = _warmup_for(job["resolution"] or 0.1, job["radius"], job["unknown"],
                                   job["kinds"])
    real = get_planner(job["planner"])(chk, **(job["options"] or {}))
    name, options = real._helper_job()
    warm = get_planner(name)(chk, **options)
    warm._warming = True
    warm._warm_solve(start, goal)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
