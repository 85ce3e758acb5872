"""octopilot: collision-free UAV paths from Gazebo worlds to PX4 flights.

>>> import octopilot
>>> m = octopilot.OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
...                                       bounds=[-2, 4, -2, 2, 0, 2])
>>> chk = octopilot.CollisionChecker(m, radius=0.4)
>>> chk.point_free([0, 0, 1])
True
"""

from __future__ import annotations

import time as _time

#: when octopilot's import began (``plan --verbose`` reports the imports from here)
IMPORT_T0 = _time.perf_counter()

from importlib.metadata import PackageNotFoundError, version  # noqa: E402

from ._numba_cache import configure as _configure_numba_cache  # noqa: E402

_configure_numba_cache()  # before any module decorates a kernel

from .collision import CollisionChecker  # noqa: E402 - after the cache is configured
from .errors import (  # noqa: E402
    InputError,
    InvalidGoalError,
    InvalidStartError,
    MapFormatError,
    NoPathError,
    OctopilotError,
    PlanningError,
    PlanningTimeoutError,
    UnsafePathError,
)
from .occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap  # noqa: E402
from .planners import (  # noqa: E402
    PlanResult,
    PlanStatus,
    available_planners,
    make_planner,
    plan,
)

try:
    __version__ = version("octopilot")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = [
    "__version__",
    "OccupancyMap",
    "CollisionChecker",
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "plan",
    "make_planner",
    "available_planners",
    "PlanResult",
    "PlanStatus",
    "OctopilotError",
    "InputError",
    "MapFormatError",
    "PlanningError",
    "NoPathError",
    "InvalidStartError",
    "InvalidGoalError",
    "PlanningTimeoutError",
    "UnsafePathError",
    "explore",
]


def explore(truth, start, goal, **options):  # noqa: ANN001, ANN003, ANN201 - see the target
    """Fly to ``goal`` through ``truth`` seen only by a simulated sensor, building the map in
    flight: :func:`octopilot.flight.explore.explore` (imported on first use, as the flight
    modules are)."""
    from .flight.explore import explore as _explore

    return _explore(truth, start, goal, **options)
