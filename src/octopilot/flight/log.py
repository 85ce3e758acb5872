"""Flight log: one CSV row per LOCAL_POSITION_NED the autopilot sent, from connection to the end.

Columns (:data:`COLUMNS`): wall time since the log began, the autopilot's ``time_boot_ms``,
the flight phase, PX4 mode, armed flag, landed state, the vehicle's world ENU position and
velocity (its estimate), its local NED position, the setpoint being streamed (world ENU; empty
when none), the true world ENU position from ``fly --truth`` (the latest true pose moved on by
its velocity to the row's time; empty without one) and EKF2's reported 1-sigma horizontal and
vertical accuracy.
Rows are flushed as they come, so a log of an aborted flight holds everything up to the abort.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .frames import mode_name

__all__ = ["COLUMNS", "FlightLog", "read_flight_log"]

COLUMNS = ("t", "time_boot_ms", "phase", "mode", "armed", "landed_state",
           "x", "y", "z", "vx", "vy", "vz", "n", "e", "d", "sp_x", "sp_y", "sp_z",
           "true_x", "true_y", "true_z", "acc_h", "acc_v")


class FlightLog:
    """Collects the rows in memory and, when ``path`` is given, writes them to a CSV file;
    each of ``listeners`` is called with every row as a dict (:data:`COLUMNS` as keys), after
    it is recorded (a live view, a bag writer); a listener that raises is dropped, with its
    error kept in :attr:`listener_errors`, so it never stops a flight."""

    def __init__(self, path: str | Path | None = None, *,
                 listeners: Sequence[Callable[[dict[str, Any]], None]] = ()) -> None:
        self.path = Path(path) if path is not None else None
        self.listeners = list(listeners)
        self.listener_errors: list[str] = []
        self._lock = threading.Lock()
        self._rows: list[tuple] = []
        self._t0 = time.monotonic()
        self._file: Any = None
        self._writer: Any = None
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file = self.path.open("w", newline="")
            except OSError as exc:
                raise InputError(f"cannot write the flight log {self.path}: "
                                 f"{exc.strerror or exc}") from None
            self._writer = csv.writer(self._file)
            self._writer.writerow(COLUMNS)
            self._file.flush()

    def elapsed(self, t: float | None = None) -> float:
        """The log's ``t`` (seconds since it began) of the ``time.monotonic()`` ``t``
        (default: now)."""
        return (time.monotonic() if t is None else float(t)) - self._t0

    def record(self, *, time_boot_ms: int, phase: str, custom_mode: int, armed: bool,
               landed_state: int, world: np.ndarray, world_vel: np.ndarray, ned: np.ndarray,
               setpoint: np.ndarray | None, truth: np.ndarray | None = None,
               accuracy: tuple[float, float] | None = None, t: float | None = None) -> None:
        """One row; ``t`` is the ``time.monotonic()`` it describes (default: now)."""
        sp = (math.nan,) * 3 if setpoint is None else tuple(float(c) for c in setpoint)
        tr = (math.nan,) * 3 if truth is None else tuple(float(c) for c in truth)
        acc = (math.nan,) * 2 if accuracy is None else tuple(float(c) for c in accuracy)
        now = time.monotonic() if t is None else float(t)
        row = (round(now - self._t0, 4), int(time_boot_ms), phase,
               mode_name(custom_mode), int(bool(armed)), int(landed_state),
               *(float(c) for c in world), *(float(c) for c in world_vel),
               *(float(c) for c in ned), *sp, *tr, *acc)
        with self._lock:
            self._rows.append(row)
            if self._writer is not None:
                self._writer.writerow(["" if isinstance(v, float) and math.isnan(v) else
                                       (f"{v:.4f}" if isinstance(v, float) else v) for v in row])
                self._file.flush()
        if self.listeners:
            d = dict(zip(COLUMNS, row, strict=True))
            for fn in list(self.listeners):
                try:
                    fn(d)
                except Exception as exc:  # noqa: BLE001 - a viewer must never stop a flight
                    self.listeners.remove(fn)
                    self.listener_errors.append(f"{type(exc).__name__}: {exc}")

    @property
    def t0(self) -> float:
        """``time.monotonic()`` at which column ``t`` is 0."""
        return self._t0

    def rows(self) -> list[tuple]:
        with self._lock:
            return list(self._rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns as arrays (strings for phase and mode)."""
        return _to_arrays(self.rows())

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
                self._writer = None


def _to_arrays(rows: list) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(COLUMNS):
        vals = [r[i] for r in rows]
        if name in ("phase", "mode"):
            out[name] = np.array(vals, dtype=str)
        elif name in ("time_boot_ms", "armed", "landed_state"):
            out[name] = np.array(vals, dtype=np.int64)
        else:
            out[name] = np.array([math.nan if v in ("", None) else float(v) for v in vals])
    return out


def read_flight_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a CSV written by :class:`FlightLog` into column arrays."""
    p = Path(path)
    try:
        with p.open(newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None or tuple(header) != COLUMNS:
                raise InputError(f"{p} is not an octopilot flight log (header {header!r})")
            rows = [tuple(r) for r in reader]
    except OSError as exc:
        raise InputError(f"cannot read the flight log {p}: {exc.strerror or exc}") from None
    return _to_arrays(rows)
