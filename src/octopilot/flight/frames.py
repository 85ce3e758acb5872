"""Frames and PX4 mode numbers shared by the Offboard client and the simulated vehicle.

World frame (maps, paths): ENU, x east, y north, z up. MAVLink ``MAV_FRAME_LOCAL_NED``: x north,
y east, z down, relative to the vehicle's local origin (where its estimator started). With the
local origin at world point ``origin``: ``n = y - oy``, ``e = x - ox``, ``d = -(z - oz)``.

PX4 reports its mode in HEARTBEAT ``custom_mode`` as ``(main << 16) | (sub << 24)`` and takes it
in ``MAV_CMD_DO_SET_MODE`` as param2 = main, param3 = sub (PX4 ``px4_custom_mode.h``).

Examples
--------
>>> enu_to_ned([[1.0, 2.0, 3.0]]).tolist()
[[2.0, 1.0, -3.0]]
>>> px4_custom_mode(PX4_MAIN_OFFBOARD)
393216
>>> mode_name(px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND))
'AUTO.LAND'
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import as_point, as_points

__all__ = [
    "enu_to_ned",
    "ned_to_enu",
    "yaw_enu_to_ned",
    "px4_custom_mode",
    "decode_custom_mode",
    "mode_name",
    "MAV_FRAME_LOCAL_NED",
    "TYPE_MASK_POSITION_YAW",
    "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_AUTO",
    "PX4_AUTO_LOITER",
    "PX4_AUTO_LAND",
    "OFFBOARD_MODE",
    "HOLD_MODE",
    "LAND_MODE",
]

#: ``MAV_FRAME_LOCAL_NED``
MAV_FRAME_LOCAL_NED = 1
#: ``SET_POSITION_TARGET_LOCAL_NED.type_mask`` using position and yaw only: the velocity
#: (8, 16, 32), acceleration (64, 128, 256) and yaw-rate (2048) bits set, nothing else.
TYPE_MASK_POSITION_YAW = 2552

# PX4 main modes (px4_custom_mode.h, PX4_CUSTOM_MAIN_MODE_*)
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_MAIN_RATTITUDE = 8
# PX4 sub modes of AUTO (PX4_CUSTOM_SUB_MODE_AUTO_*)
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6
PX4_AUTO_FOLLOW_TARGET = 8
PX4_AUTO_PRECLAND = 9

_MAIN_NAMES = {
    PX4_MAIN_MANUAL: "MANUAL",
    PX4_MAIN_ALTCTL: "ALTCTL",
    PX4_MAIN_POSCTL: "POSCTL",
    PX4_MAIN_AUTO: "AUTO",
    PX4_MAIN_ACRO: "ACRO",
    PX4_MAIN_OFFBOARD: "OFFBOARD",
    PX4_MAIN_STABILIZED: "STABILIZED",
    PX4_MAIN_RATTITUDE: "RATTITUDE",
}
_AUTO_NAMES = {
    PX4_AUTO_READY: "READY",
    PX4_AUTO_TAKEOFF: "TAKEOFF",
    PX4_AUTO_LOITER: "LOITER",
    PX4_AUTO_MISSION: "MISSION",
    PX4_AUTO_RTL: "RTL",
    PX4_AUTO_LAND: "LAND",
    PX4_AUTO_FOLLOW_TARGET: "FOLLOW_TARGET",
    PX4_AUTO_PRECLAND: "PRECLAND",
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of PX4 main mode ``main`` and sub mode ``sub``."""
    if not (0 <= int(main) <= 255 and 0 <= int(sub) <= 255):
        raise ValueError(f"PX4 main and sub modes are bytes, got main={main!r} sub={sub!r}")
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main, sub)`` of a PX4 HEARTBEAT ``custom_mode``."""
    cm = int(custom_mode)
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


#: custom_mode of the modes the flight code uses
OFFBOARD_MODE = px4_custom_mode(PX4_MAIN_OFFBOARD)
HOLD_MODE = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
LAND_MODE = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)


def mode_name(custom_mode: int) -> str:
    """Readable PX4 mode name (``'OFFBOARD'``, ``'AUTO.LOITER'``...) of a ``custom_mode``."""
    main, sub = decode_custom_mode(custom_mode)
    name = _MAIN_NAMES.get(main, f"MAIN{main}")
    if main == PX4_MAIN_AUTO:
        return f"{name}.{_AUTO_NAMES.get(sub, f'SUB{sub}')}"
    return name


def enu_to_ned(points: object, origin: object = (0.0, 0.0, 0.0)) -> np.ndarray:
    """World ENU points ``(n, 3)`` to local NED relative to the world point ``origin``."""
    p = as_points(points, "points") - as_point(origin, "origin")
    return np.ascontiguousarray(np.stack([p[:, 1], p[:, 0], -p[:, 2]], axis=1))


def ned_to_enu(points: object, origin: object = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Local NED points ``(n, 3)`` to world ENU, the local origin being world point ``origin``."""
    p = as_points(points, "points")
    enu = np.stack([p[:, 1], p[:, 0], -p[:, 2]], axis=1)
    return np.ascontiguousarray(enu + as_point(origin, "origin"))


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading from ENU (anticlockwise from east) to NED (clockwise from north), in (-pi, pi]."""
    y = math.pi / 2 - float(yaw)
    return math.atan2(math.sin(y), math.cos(y))
