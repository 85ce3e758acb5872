"""The seed study's indoor test zone as axis-aligned boxes, and its scenarios A-F.

The figures are those of ``TEST_ZONE.md`` (measured from the study's ground-truth octomap). The
embedded SDF world ``data/test_zone.world`` is the source of truth for the demo; this box model is
the same layout built without the converter, for planner tests and benchmarks, and as a check on
the world file.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .occupancy import OccupancyMap

__all__ = ["Scenario", "SCENARIOS", "TEST_ZONE_BOXES", "DOORS", "test_zone_map", "STUDY_BOUNDS"]

WALL = 0.2  # wall thickness
H = 3.0  # wall height
DOOR_TOP = 2.05
WIN_LO, WIN_HI = 0.75, 2.05
MULLION = 0.07
WINDOWS_X = ((-6.44, -5.21), (-3.71, -2.48), (-0.98, 0.25), (1.82, 2.98), (4.55, 5.71))

#: planning bounds of the study, xmin, xmax, ymin, ymax, zmin, zmax
STUDY_BOUNDS = (-20.0, 20.0, -10.0, 10.0, 0.0, 3.0)
STUDY_BOUNDS_F = (-20.0, 20.0, -10.0, 10.0, 0.0, 5.0)


@dataclass(frozen=True)
class Scenario:
    id: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    bounds: tuple[float, float, float, float, float, float]
    description: str


SCENARIOS: dict[str, Scenario] = {
    s.id: s
    for s in (
        Scenario("A", (0, 0, 1), (6, 7, 1), STUDY_BOUNDS, "goal in line of sight, diagonal"),
        Scenario("B", (0, 0, 1), (-5, -7.5, 1), STUDY_BOUNDS, "goal in the corner behind room 2"),
        Scenario("C", (1, 7, 1), (6, -7.5, 1), STUDY_BOUNDS,
                 "long diagonal in line of sight, small obstacles"),
        Scenario("D", (0, 0, 1), (-4, 5.5, 1), STUDY_BOUNDS,
                 "goal inside room 1, through its door"),
        Scenario("E", (-5, -7.5, 1), (-4, 5.5, 1), STUDY_BOUNDS,
                 "from behind room 2 into room 1: two narrow passages"),
        Scenario("F", (-5, -7.5, 1), (1.83, 6.83, 4), STUDY_BOUNDS_F, "3D: to the top of pillar 1"),
    )
}


def _wall_x(x0: float, x1: float, y0: float, y1: float,
            openings: tuple[tuple[float, float, float, float], ...] = ()) -> list[tuple]:
    """Boxes of a wall running along x over [x0, x1], minus openings (xa, xb, za, zb)."""
    boxes = []
    xs = sorted({x0, x1, *[o[0] for o in openings], *[o[1] for o in openings]})
    for a, b in zip(xs[:-1], xs[1:], strict=True):
        mid = 0.5 * (a + b)
        cut = [o for o in openings if o[0] <= mid <= o[1]]
        if not cut:
            boxes.append((a, b, y0, y1, 0.0, H))
        else:
            za, zb = cut[0][2], cut[0][3]
            if za > 0:
                boxes.append((a, b, y0, y1, 0.0, za))
            if zb < H:
                boxes.append((a, b, y0, y1, zb, H))
    return boxes


def _swap_xy(boxes: list[tuple]) -> list[tuple]:
    return [(b[2], b[3], b[0], b[1], b[4], b[5]) for b in boxes]


def _windows(xs=WINDOWS_X) -> tuple[tuple[float, float, float, float], ...]:
    out = []
    for a, b in xs:
        m = 0.5 * (a + b)
        out += [(a, m - MULLION / 2, WIN_LO, WIN_HI), (m + MULLION / 2, b, WIN_LO, WIN_HI)]
    return tuple(out)


def _build_boxes() -> tuple[tuple[float, ...], ...]:
    boxes: list[tuple] = []
    x0, x1, y0, y1 = -8.35, 7.35, -8.55, 8.93
    boxes += _wall_x(x0, x1, y0, y0 + WALL, _windows())  # south, centre y = -8.45
    boxes += _wall_x(x0, x1, y1 - WALL, y1, _windows())  # north, centre y = 8.83
    boxes += _swap_xy(_wall_x(y0 + WALL, y1 - WALL, x0, x0 + WALL))  # west
    boxes += _swap_xy(_wall_x(y0 + WALL, y1 - WALL, x1 - WALL, x1,
                              ((-6.71, -5.68, 0.0, DOOR_TOP),)))  # east, door to the outside
    # room 1 (north-west), door in its east wall
    rx0, rx1, ry0, ry1 = -6.37, -0.16, 0.73, 6.95
    boxes += _wall_x(rx0, rx1, ry0, ry0 + WALL) + _wall_x(rx0, rx1, ry1 - WALL, ry1)
    boxes += _swap_xy(_wall_x(ry0 + WALL, ry1 - WALL, rx0, rx0 + WALL))
    boxes += _swap_xy(_wall_x(ry0 + WALL, ry1 - WALL, rx1 - WALL, rx1,
                              ((1.62, 2.65, 0.0, DOOR_TOP),)))
    boxes.append((-6.10, -5.00, 1.00, 6.70, 0.0, 0.75))  # bench
    # room 2 (south-west), door in its north wall
    sx0, sx1, sy0, sy1 = -6.37, 0.39, -6.57, -0.97
    boxes += _wall_x(sx0, sx1, sy0, sy0 + WALL)
    boxes += _wall_x(sx0, sx1, sy1 - WALL, sy1, ((-5.48, -4.46, 0.0, DOOR_TOP),))
    boxes += _swap_xy(_wall_x(sy0 + WALL, sy1 - WALL, sx0, sx0 + WALL))
    boxes += _swap_xy(_wall_x(sy0 + WALL, sy1 - WALL, sx1 - WALL, sx1))
    boxes.append((1.55, 1.96, 6.54, 6.95, 0.0, H))  # pillar 1
    boxes.append((2.16, 2.57, -6.57, -6.16, 0.0, H))  # pillar 2
    for cx, cy in ((4.05, 3.0), (-3.0, 5.0)):  # cafe tables (yaw is irrelevant: square parts)
        boxes.append((cx - 0.4565, cx + 0.4565, cy - 0.4565, cy + 0.4565, 0.735, 0.775))  # top
        boxes.append((cx - 0.021, cx + 0.021, cy - 0.021, cy + 0.021, 0.0, 0.755))  # column
        boxes.append((cx - 0.28, cx + 0.28, cy - 0.28, cy + 0.28, 0.0, 0.04))  # base
    boxes.append((3.75, 3.85, 3.10, 3.20, 0.78, 0.88))  # cube on table 1
    return tuple(tuple(float(v) for v in b) for b in boxes)


#: every solid of the test zone, (xmin, xmax, ymin, ymax, zmin, zmax)
TEST_ZONE_BOXES: tuple[tuple[float, ...], ...] = _build_boxes()

#: the openings a vehicle must pass: name -> (centre point, axis normal to the wall)
DOORS: dict[str, tuple[tuple[float, float, float], str]] = {
    "east door": ((7.25, -6.195, 1.0), "x"),
    "room 1 door": ((-0.26, 2.135, 1.0), "x"),
    "room 2 door": ((-4.97, -1.07, 1.0), "y"),
}


@lru_cache(maxsize=8)
def _cached_map(resolution: float, bounds: tuple[float, ...], unknown: str) -> OccupancyMap:
    return OccupancyMap.from_boxes(TEST_ZONE_BOXES, resolution=resolution, bounds=bounds,
                                   unknown=unknown)


def test_zone_map(resolution: float = 0.068, *, bounds: object = STUDY_BOUNDS,
                  unknown: str = "free") -> OccupancyMap:
    """The test zone built from :data:`TEST_ZONE_BOXES` (cached per arguments).

    Examples
    --------
    >>> m = test_zone_map()
    >>> m.shape
    (590, 296, 45)
    """
    b = tuple(float(v) for v in np.asarray(bounds, dtype=float).ravel())
    return _cached_map(float(resolution), b, unknown)


test_zone_map.__test__ = False  # type: ignore[attr-defined]  # not a pytest test
