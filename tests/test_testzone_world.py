"""The embedded test-zone world: same layout as TEST_ZONE.md, and flyable where it should be.

The world is read by octopilot's SDF reader and converted by its converter (through the
converted-map cache), then checked cell by cell against the box model of ``octopilot.testzone``
and by collision queries: each scenario's start and goal are free for the 0.4 m vehicle, the
doors let it through, the windows are open (each half, beside its mullion), the walls are closed.
"""

from __future__ import annotations

import numpy as np
import pytest

from octopilot.bench.suite import data_dir, load_suite
from octopilot.collision import CollisionChecker
from octopilot.occupancy import OCCUPIED, OccupancyMap
from octopilot.testzone import DOORS, SCENARIOS, TEST_ZONE_BOXES

WORLD = data_dir() / "test_zone.world"
MODELS = data_dir() / "models"
RES = 0.068
ALL_BOUNDS = (-20.0, 20.0, -10.0, 10.0, 0.0, 5.0)  # union of the scenarios' bounds
TABLES = ((4.05, 3.0), (-3.0, 5.0))
WINDOWS_X = ((-6.44, -5.21), (-3.71, -2.48), (-0.98, 0.25), (1.82, 2.98), (4.55, 5.71))

# every wall: (name, axis the wall runs along, centre line, span, openings (a, b, zlo, zhi))
WINDOWS = tuple((a, b, 0.75, 2.05) for a, b in WINDOWS_X)
WALLS = (
    ("outer south", "x", -8.45, (-8.35, 7.35), WINDOWS),
    ("outer north", "x", 8.83, (-8.35, 7.35), WINDOWS),
    ("outer west", "y", -8.25, (-8.55, 8.93), ()),
    ("outer east", "y", 7.25, (-8.55, 8.93), ((-6.71, -5.68, 0.0, 2.05),)),
    ("room 1 south", "x", 0.83, (-6.37, -0.16), ()),
    ("room 1 north", "x", 6.85, (-6.37, -0.16), ()),
    ("room 1 west", "y", -6.27, (0.73, 6.95), ()),
    ("room 1 east", "y", -0.26, (0.73, 6.95), ((1.62, 2.65, 0.0, 2.05),)),
    ("room 2 south", "x", -6.47, (-6.37, 0.39), ()),
    ("room 2 north", "x", -1.07, (-6.37, 0.39), ((-5.48, -4.46, 0.0, 2.05),)),
    ("room 2 west", "y", -6.27, (-6.57, -0.97), ()),
    ("room 2 east", "y", 0.29, (-6.57, -0.97), ()),
)


def shrunk(boxes, e=1e-6):
    """Boxes a hair smaller, so faces lying exactly on cell faces do not claim the next cell."""
    return [(b[0] + e, b[1] - e, b[2] + e, b[3] - e, b[4] + e, b[5] - e) for b in boxes]


def test_world_solids_are_the_box_model():
    """The SDF's solids (cafe tables included via model://) cover exactly the box model's cells.

    At 0.05 m no face of the tables (yaw 1.57, not exactly pi/2) lies on a cell face, so the
    two grids must agree cell for cell.
    """
    from octopilot.world.sdf import read_world

    w = read_world(WORLD, model_paths=[MODELS])
    assert w.notices == ()
    assert {"cafe_table_1", "cafe_table_2", "cube", "pillar_1", "pillar_2",
            "room1_bench"} <= set(w.models)
    planes = [s for s in w.shapes if s.kind == "plane"]
    assert [s.source.split("::")[0] for s in planes] == ["ground"]  # Gazebo's floor at z = 0
    assert np.allclose(planes[0].center, 0.0)
    solids = [s for s in w.shapes if s.kind != "plane"]
    assert all(s.kind == "box" for s in solids)
    aabbs = [s.aabb() for s in solids]
    boxes = [(a[0, 0], a[1, 0], a[0, 1], a[1, 1], a[0, 2], a[1, 2]) for a in aabbs]
    bounds = (-9.0, 8.0, -9.0, 9.5, 0.0, 3.2)
    ours = OccupancyMap.from_boxes(shrunk(boxes), resolution=0.05, bounds=bounds)
    ref = OccupancyMap.from_boxes(shrunk(TEST_ZONE_BOXES), resolution=0.05, bounds=bounds)
    assert ref.counts()["occupied"] > 500_000
    assert np.array_equal(ours.state, ref.state)


@pytest.fixture(scope="module")
def zone_bt(tmp_path_factory) -> str:
    """The world converted at the study's resolution through the converted-map cache."""
    pytest.importorskip("octopilot.world.convert", reason="the world converter is not built")
    from octopilot.bench.cache import converted_map

    mp = pytest.MonkeyPatch()
    mp.setenv("OCTOPILOT_CACHE", str(tmp_path_factory.mktemp("cache")))
    try:
        first = converted_map(WORLD, resolution=RES, bounds=ALL_BOUNDS)
        again = converted_map(WORLD, resolution=RES, bounds=ALL_BOUNDS)
        assert again == first  # served from the cache the second time
        yield str(first)
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def zone(zone_bt) -> OccupancyMap:
    return OccupancyMap.from_octomap(zone_bt, bounds=ALL_BOUNDS)


@pytest.fixture(scope="module")
def vehicle(zone) -> CollisionChecker:
    return CollisionChecker(zone.cropped((-20, 20, -10, 10, 0, 3)), 0.4)


@pytest.fixture(scope="module")
def probe(zone) -> CollisionChecker:
    """A 5 cm ball: finds any gap in a wall or any blocked window."""
    return CollisionChecker(zone, 0.05)


def test_converted_map_matches_the_box_model(zone):
    ref = OccupancyMap.from_boxes(shrunk(TEST_ZONE_BOXES), resolution=RES, bounds=ALL_BOUNDS)
    ours, theirs = zone.state == OCCUPIED, ref.state == OCCUPIED
    assert not np.any(theirs & ~ours)  # every solid of the box model is in the converted map
    extra = np.argwhere(ours & ~theirs)
    # the only extra cells are where a table base's face lies on a cell face (yaw 1.57 rotates
    # it by a fraction of a millimetre): in the bottom layer, within a cell of a base's edge
    assert len(extra) <= 40
    c = zone.cell_centers(extra)
    assert np.all(c[:, 2] < RES)
    near_base = np.zeros(len(c), bool)
    for tx, ty in TABLES:
        d = np.max(np.abs(c[:, :2] - (tx, ty)), axis=1)
        near_base |= np.abs(d - 0.28) <= RES
    assert near_base.all()


@pytest.mark.parametrize("sid", list(SCENARIOS))
def test_scenario_endpoints_free_for_the_vehicle(zone, sid):
    sc = SCENARIOS[sid]
    chk = CollisionChecker(zone.cropped(sc.bounds), 0.4)
    for p in (sc.start, sc.goal):
        assert chk.map.contains(p)
        assert chk.point_free(p), f"scenario {sid}: {p} clearance {chk.clearance([p])[0]:.3f}"


def test_suite_scenarios_are_the_same(zone):
    s = load_suite("test-zone")
    for sc in s.scenarios:
        assert np.allclose(sc.start, SCENARIOS[sc.id].start)
        assert np.allclose(sc.goal, SCENARIOS[sc.id].goal)


@pytest.mark.parametrize("door", list(DOORS))
def test_doors_let_the_vehicle_through(vehicle, door):
    (x, y, z), axis = DOORS[door]
    n = np.array([1.0, 0, 0]) if axis == "x" else np.array([0, 1.0, 0])
    c = np.array([x, y, z])
    for dz in (-0.3, 0.0, 0.4):  # at several heights under the lintel (2.05 m)
        cz = c + [0, 0, dz]
        assert vehicle.segment_free(cz - 0.7 * n, cz + 0.7 * n), (door, dz)
    # the lintel stops it above 2.05 m
    top = c.copy()
    top[2] = 2.5
    assert not vehicle.segment_free(top - 0.7 * n, top + 0.7 * n)


def _crossings(axis, centre, span, openings, step=0.2):
    """Crossing segments through a wall, with whether each must be free for a 5 cm probe."""
    margin = 0.05 + 1.5 * RES  # probe radius plus voxel growth: too close to call
    out = []
    for u in np.arange(span[0] + 0.1, span[1] - 0.1, step):
        for z in (0.3, 1.0, 1.7, 2.6):
            inside = [o for o in openings if o[0] + margin <= u <= o[1] - margin
                      and o[2] + margin <= z <= o[3] - margin]
            near = [o for o in openings if o[0] - margin < u < o[1] + margin
                    and o[2] - margin < z < o[3] + margin]
            if near and not inside:
                continue
            if inside and openings is WINDOWS:
                mid = 0.5 * (inside[0][0] + inside[0][1])
                if abs(u - mid) < 0.035 + margin:
                    continue  # at the mullion: checked on its own
            if axis == "x":
                a, b = (u, centre - 0.35, z), (u, centre + 0.35, z)
            else:
                a, b = (centre - 0.35, u, z), (centre + 0.35, u, z)
            out.append((np.array(a), np.array(b), bool(inside)))
    return out


@pytest.mark.parametrize("wall", WALLS, ids=[w[0] for w in WALLS])
def test_walls_closed_and_openings_open(probe, wall):
    name, axis, centre, span, openings = wall
    segs = _crossings(axis, centre, span, openings)
    assert len(segs) > 20
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    want = np.array([s[2] for s in segs])
    got = probe.segments_free(a, b)
    wrong = np.flatnonzero(got != want)
    assert not len(wrong), f"{name}: " + "; ".join(
        f"{a[i].round(2).tolist()} free={got[i]} expected {want[i]}" for i in wrong[:5])
    if openings:
        assert want.any() and (~want).any()


@pytest.mark.parametrize("y", [-8.45, 8.83])
def test_each_window_is_split_by_a_mullion(probe, y):
    for a, b in WINDOWS_X:
        mid = 0.5 * (a + b)
        p, q = np.array([mid, y - 0.35, 1.4]), np.array([mid, y + 0.35, 1.4])
        assert not probe.segment_free(p, q)  # the mullion
        for half in (0.5 * (a + mid - 0.035), 0.5 * (mid + 0.035 + b)):
            p[0] = q[0] = half
            assert probe.segment_free(p, q)  # each half is open
            assert not probe.segment_free(p - [0, 0, 1.0], q - [0, 0, 1.0])  # sill below


def test_windows_too_narrow_for_the_vehicle(vehicle):
    # each window half is 0.58 m wide: the 0.8 m vehicle cannot leave through a window
    a, b = WINDOWS_X[2]
    half = 0.5 * (a + 0.5 * (a + b) - 0.035)
    assert not vehicle.segment_free([half, -7.9, 1.4], [half, -9.0, 1.4])


def test_cafe_tables_and_cube(zone):
    def state(p):
        i = zone.index_of(np.array([p]))[0]
        return int(zone.state[tuple(i)])

    for tx, ty in TABLES:
        assert state((tx, ty, 0.755)) == OCCUPIED  # top
        assert state((tx + 0.43, ty - 0.43, 0.755)) == OCCUPIED  # top corner
        assert state((tx, ty, 0.4)) == OCCUPIED  # column
        assert state((tx + 0.2, ty, 0.4)) != OCCUPIED  # beside the column, under the top
        assert state((tx + 0.25, ty + 0.25, 0.02)) == OCCUPIED  # base
        assert state((tx, ty, 0.9)) != OCCUPIED  # above the top
    assert state((3.8, 3.15, 0.83)) == OCCUPIED  # the cube on table 1
    assert state((3.8, 3.15, 0.95)) != OCCUPIED
