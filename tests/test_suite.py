"""The suite format: the shipped test-zone suite, path resolution, one clear error per mistake."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from octopilot.bench.suite import (
    check_endpoints,
    check_planners,
    data_dir,
    load_suite,
    resolve_planner_names,
    shipped_suites,
)
from octopilot.collision import CollisionChecker
from octopilot.errors import SuiteError
from octopilot.occupancy import OccupancyMap
from octopilot.testzone import SCENARIOS

BASE = """
name = "tiny"
map = "tiny.bt"
radius = 0.3
bounds = [0, 4, 0, 3, 0, 2]
[[scenarios]]
id = "A"
start = [0.5, 0.5, 1]
goal = [3.5, 0.5, 1]
[[planners]]
name = "rrtstar"
runs = 2
"""


@pytest.fixture()
def tiny_dir(tmp_path: Path) -> Path:
    m = OccupancyMap.from_boxes([(1.5, 2.0, 0, 2.0, 0, 2)], resolution=0.1,
                                bounds=[0, 4, 0, 3, 0, 2])
    m.save(tmp_path / "tiny.bt")
    return tmp_path


def write(folder: Path, text: str, name: str = "s.toml") -> Path:
    p = folder / name
    p.write_text(textwrap.dedent(text))
    return p


def test_shipped_test_zone_suite_matches_the_study():
    assert "test-zone" in shipped_suites()
    s = load_suite("test-zone")
    assert s.name == "test-zone"
    assert s.world == (data_dir() / "test_zone.world").resolve()
    assert s.map is None and s.resolution == pytest.approx(0.068)
    assert s.radius == pytest.approx(0.4) and s.unknown == "free"
    assert [sc.id for sc in s.scenarios] == list(SCENARIOS)
    for sc in s.scenarios:  # same scenarios as the lead's box model of the zone
        ref = SCENARIOS[sc.id]
        assert np.allclose(sc.start, ref.start) and np.allclose(sc.goal, ref.goal)
        assert np.allclose(sc.bounds.T.ravel(), ref.bounds)
    assert s.scenario("F").bounds[1, 2] == 5.0 and s.scenario("A").bounds[1, 2] == 3.0
    runs = {p.name: p.runs for p in s.planners}
    assert runs == {"astar": 1, "thetastar": 1, "rrtstar": 10, "rrtstar-opt": 10}


def test_relative_map_resolves_against_the_suite_file(tiny_dir):
    s = load_suite(write(tiny_dir, BASE))
    assert s.map == (tiny_dir / "tiny.bt").resolve()
    assert s.scenarios[0].straight == pytest.approx(3.0)
    assert s.planners[0].runs == 2 and dict(s.planners[0].options) == {}
    d = s.to_dict()
    assert d["scenarios"][0]["bounds"] == [0, 4, 0, 3, 0, 2]


def test_relative_world_falls_back_to_package_data(tmp_path):
    text = BASE.replace('map = "tiny.bt"', 'world = "test_zone.world"\nresolution = 0.1')
    s = load_suite(write(tmp_path, text))
    assert s.world == (data_dir() / "test_zone.world").resolve()


def test_scenario_bounds_override(tiny_dir):
    text = BASE.replace('goal = [3.5, 0.5, 1]', 'goal = [3.5, 0.5, 4]\nbounds = [0, 4, 0, 3, 0, 5]')
    s = load_suite(write(tiny_dir, text))
    assert s.scenarios[0].bounds.tolist() == [[0, 0, 0], [4, 3, 5]]
    assert s.bounds.tolist() == [[0, 0, 0], [4, 3, 2]]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('name = "tiny"\n', ""), "missing field 'name'"),
        (("radius = 0.3", 'radius = "big"'), "radius must be a number > 0"),
        (("radius = 0.3", "radius = -1"), "radius must be a number > 0"),
        (("bounds = [0, 4, 0, 3, 0, 2]", "bounds = [0, 4, 0, 3]"), "bounds must be 6 numbers"),
        (("bounds = [0, 4, 0, 3, 0, 2]", "bounds = [4, 0, 0, 3, 0, 2]"), "xmin must be < xmax"),
        (('map = "tiny.bt"', 'map = "nothere.bt"'), "map file 'nothere.bt' not found"),
        (('map = "tiny.bt"', ""), "give exactly one of world"),
        (('map = "tiny.bt"', 'map = "tiny.bt"\nworld = "test_zone.world"'),
         "give exactly one of world"),
        (("start = [0.5, 0.5, 1]", "start = [0.5, 0.5]"), "start must be 3 numbers"),
        (("start = [0.5, 0.5, 1]", 'start = [0.5, "a", 1]'), "start must be 3 numbers"),
        (("start = [0.5, 0.5, 1]", ""), "missing field 'start'"),
        (("goal = [3.5, 0.5, 1]", "goal = [3.5, 0.5, 9]"), "goal [3.5, 0.5, 9.0] is outside"),
        (('name = "rrtstar"', 'name = "warp-drive"'), "unknown planner 'warp-drive'; available:"),
        (("runs = 2", "runs = 0"), "runs must be an integer from 1 to"),
        (("runs = 2", "runs = 1.5"), "runs must be an integer from 1 to"),
        (("runs = 2", "runs = 100001"), "runs must be an integer from 1 to 100,000"),
        (("runs = 2", 'options = "fast"'), "options must be a table"),
        (("runs = 2", "time_limit = -1"), "time_limit must be seconds > 0"),
        (("runs = 2", "speed = 3"), "unknown field(s) speed"),
        (("radius = 0.3", 'radius = 0.3\nunknown = "maybe"'), "unknown must be"),
        (("radius = 0.3", "radius = 0.3\nresolution = 0.1"), "resolution applies to a world"),
        (("radius = 0.3", "radius = 0.3\nmodel_paths = [\".\"]"), "model_paths applies to a world"),
        (("radius = 0.3", "radius = 0.3\ncolour = 1"), "unknown field(s) colour"),
        (('id = "A"', 'id = ""'), "id must be a non-empty string"),
    ],
)
def test_malformed_suites_raise_one_clear_error(tiny_dir, change, message):
    old, new = change
    text = textwrap.dedent(BASE)
    assert old in text
    p = write(tiny_dir, text.replace(old, new))
    with pytest.raises(SuiteError) as info:
        load_suite(p)
    assert message in str(info.value)
    assert str(p) in str(info.value)  # the error names the file


def test_duplicates_are_rejected(tiny_dir):
    text = BASE + '\n[[scenarios]]\nid = "A"\nstart = [1, 1, 1]\ngoal = [2, 2, 1]\n'
    with pytest.raises(SuiteError, match="scenario ids must be unique, repeated: A"):
        load_suite(write(tiny_dir, text))
    text = BASE + '\n[[planners]]\nname = "rrtstar"\n'
    with pytest.raises(SuiteError, match="each planner may appear once"):
        load_suite(write(tiny_dir, text))


def test_no_scenarios_or_planners(tiny_dir):
    text = BASE.split("[[scenarios]]")[0]
    with pytest.raises(SuiteError, match=r"missing \[\[scenarios\]\]"):
        load_suite(write(tiny_dir, text))


def test_not_toml_and_not_found(tiny_dir):
    with pytest.raises(SuiteError, match="not valid TOML"):
        load_suite(write(tiny_dir, "name = = 3"))
    with pytest.raises(SuiteError, match="neither a file nor a shipped suite"):
        load_suite("no-such-suite")


def test_unknown_planner():
    check_planners(["rrtstar"])
    with pytest.raises(SuiteError, match="unknown planner 'warp-drive'; available:"):
        check_planners(["warp-drive"])


def test_start_in_collision_is_a_suite_error(tiny_dir):
    s = load_suite(write(tiny_dir, BASE.replace("start = [0.5, 0.5, 1]", "start = [1.4, 0.5, 1]")))
    m = OccupancyMap.from_octomap(s.map, bounds=s.scenarios[0].bounds)
    with pytest.raises(SuiteError, match=r"scenario A: start \[1.4, 0.5, 1.0\] is in collision"):
        check_endpoints(s.scenarios[0], CollisionChecker(m, s.radius))
    ok = load_suite(write(tiny_dir, BASE))
    check_endpoints(ok.scenarios[0], CollisionChecker(m, ok.radius))


def test_planner_selection(tiny_dir):
    s = load_suite(write(tiny_dir, BASE))
    assert resolve_planner_names(s, None) == s.planners
    specs = resolve_planner_names(s, ["astar", "rrtstar"])
    assert [p.name for p in specs] == ["astar", "rrtstar"]
    assert specs[0].runs == 1 and specs[1].runs == 2  # suite settings kept
