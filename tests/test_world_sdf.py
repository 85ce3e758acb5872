"""Reading SDF: pose composition, includes, model lookup, frames, geometry and its errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octopilot.errors import ModelNotFoundError, WorldError
from octopilot.world import Box, Cylinder, Plane, read_world
from octopilot.world.geometry import quat_matrix, rpy_matrix
from octopilot.world.models import ModelResolver

DATA = Path(__file__).parent / "data" / "worlds"
MODELS = DATA / "models"


def shape(world, source):
    found = [s for s in world.shapes if s.source == source]
    assert len(found) == 1, [s.source for s in world.shapes]
    return found[0]


def test_rpy_is_fixed_axes_x_then_y_then_z():
    r = rpy_matrix(0.1, 0.2, 0.3)
    rx = rpy_matrix(0.1, 0, 0)
    ry = rpy_matrix(0, 0.2, 0)
    rz = rpy_matrix(0, 0, 0.3)
    assert np.allclose(r, rz @ ry @ rx)
    assert np.allclose(rx @ [0, 1, 0], [0, np.cos(0.1), np.sin(0.1)])
    assert np.allclose(ry @ [0, 0, 1], [np.sin(0.2), 0, np.cos(0.2)])
    assert np.allclose(r @ r.T, np.eye(3))


def test_quaternion_matches_rpy():
    yaw = 0.7
    assert np.allclose(quat_matrix(0, 0, np.sin(yaw / 2), np.cos(yaw / 2)), rpy_matrix(0, 0, yaw))


def test_nested_model_link_collision_poses_compose_in_order():
    w = read_world(DATA / "nested.world")
    box = shape(w, "outer::inner::link::c")
    assert isinstance(box, Box)
    # outer (0, 3, 0) yaw 90 <- inner (1, 0, 0) <- link (0, 0, 0.5) <- collision (0.5, 0, 0)
    assert np.allclose(box.center, [0.0, 4.5, 0.5])
    assert np.allclose(box.aabb(), [[-0.25, 4.0, 0.0], [0.25, 5.0, 1.0]])


def test_roll_pitch_yaw_of_a_collision():
    w = read_world(DATA / "nested.world")
    box = shape(w, "rpy::link::c")
    # Rz(90) Rx(90): local x -> world y, local y -> world z, local z -> world x
    assert np.allclose(box.aabb(), [[4.875, 4.5, 0.75], [5.125, 5.5, 1.25]])


def test_plane_is_kept_as_a_plane():
    w = read_world(DATA / "nested.world")
    p = shape(w, "ground_plane::link::c")
    assert isinstance(p, Plane)
    assert np.allclose(p.slab(0.125).aabb(), [[-2, -2, -0.125], [2, 2, 0]])


def test_relative_to_frames():
    w = read_world(DATA / "relative_to.world")
    # site (2,0,0) <- model (0,1,0) <- base (1,0,0) <- shelf (0,0,1) <- top (0,0,0.5)
    assert np.allclose(shape(w, "m::top::c").center, [3, 1, 1.5])
    # collision d is placed relative to link base, not its own link
    assert np.allclose(shape(w, "m::top::d").center, [3, 1, 0.25])


def test_relative_to_unknown_frame_and_cycle(tmp_path):
    def world(body):
        f = tmp_path / "w.world"
        f.write_text(f'<sdf version="1.8"><world name="w"><model name="m">{body}'
                     "</model></world></sdf>")
        return f

    coll = ('<collision name="c"><geometry><box><size>1 1 1</size></box></geometry>'
            "</collision>")
    f = world(f'<link name="a"><pose relative_to="nowhere">0 0 0 0 0 0</pose>{coll}</link>')
    with pytest.raises(WorldError, match="unknown frame 'nowhere'"):
        read_world(f)
    f = world(f'<link name="a"><pose relative_to="b">0 0 0 0 0 0</pose>{coll}</link>'
              '<link name="b"><pose relative_to="a">0 0 0 0 0 0</pose></link>')
    with pytest.raises(WorldError, match="cycle"):
        read_world(f)


def test_degrees_and_quaternion_poses(tmp_path):
    f = tmp_path / "w.world"
    f.write_text(
        '<sdf version="1.9"><world name="w">'
        '<model name="d"><pose degrees="true">0 0 0 0 0 90</pose><link name="l">'
        '<collision name="c"><pose>1 0 0 0 0 0</pose>'
        "<geometry><box><size>1 1 1</size></box></geometry></collision></link></model>"
        '<model name="q"><pose rotation_format="quat_xyzw">0 0 0 0 0 0.7071067811865476 '
        '0.7071067811865476</pose><link name="l">'
        '<collision name="c"><pose>1 0 0 0 0 0</pose>'
        "<geometry><box><size>1 1 1</size></box></geometry></collision></link></model>"
        "</world></sdf>")
    w = read_world(f)
    assert np.allclose(shape(w, "d::l::c").center, [0, 1, 0])
    assert np.allclose(shape(w, "q::l::c").center, [0, 1, 0])


def test_include_replaces_model_pose_and_name_and_picks_newest_sdf():
    w = read_world(DATA / "include.world", model_paths=[MODELS])
    assert set(w.models) == {"table_a", "table_b"}
    top = shape(w, "table_a::link::surface")
    # the include pose (1 1 0) replaces the model file's own pose (10 10 0)
    assert np.allclose(top.center, [1, 1, 0.75])
    # model.config lists 1.4 (a 10 m box) and 1.6: the newest is read
    assert np.allclose(top.size, [1, 1, 0.25])
    assert isinstance(shape(w, "table_a::link::column"), Cylinder)
    # without an include pose the model's own pose applies
    assert np.allclose(shape(w, "table_b::link::surface").center, [10, 10, 0.75])
    assert len(w.shapes) == 6


def test_model_lookup_order_and_environment(tmp_path):
    first = tmp_path / "first"
    (first / "cafe_table").mkdir(parents=True)
    r = ModelResolver([first], env={"GAZEBO_MODEL_PATH": str(MODELS), "SDF_PATH": "/nope"})
    assert r.search_dirs == (first, MODELS, Path("/nope"))
    assert r.model_dir("cafe_table") == first / "cafe_table"
    assert r.model_dir("sun_like_light") == MODELS / "sun_like_light"
    w = read_world(DATA / "include.world", env={"SDF_PATH": str(MODELS)})
    assert len(w.shapes) == 6


def test_unknown_model_names_it_and_the_folders(tmp_path):
    with pytest.raises(ModelNotFoundError) as err:
        read_world(DATA / "bad" / "unknown_model.world", model_paths=[MODELS], env={})
    msg = str(err.value)
    assert "no_such_model_anywhere" in msg and str(MODELS) in msg and "\n" not in msg


@pytest.mark.parametrize("name, pattern", [
    ("malformed.world", "malformed XML"),
    ("missing_mesh.world", "mesh file not found"),
    ("unreadable_mesh.world", "cannot be read"),
    ("negative_size.world", "box size must be > 0"),
    ("negative_scale.world", "mesh scale must be > 0"),
    ("no_collision.world", "no collision geometry"),
])
def test_bad_worlds_raise_one_line(name, pattern):
    with pytest.raises(WorldError, match=pattern) as err:
        read_world(DATA / "bad" / name, env={})
    assert "\n" not in str(err.value)


def test_unsupported_geometry_is_reported_by_name():
    w = read_world(DATA / "bad" / "unsupported.world", env={})
    assert any("image" in n and "terrain" in n and "unsupported" in n for n in w.notices)
    assert [s.source for s in w.shapes] == ["block::l::c"]


def test_model_without_collision_is_a_notice_and_lights_are_skipped():
    w = read_world(DATA / "include.world", model_paths=[MODELS])
    assert w.notices == ()  # the light is not a model
    f = DATA / "bad" / "unsupported.world"
    assert any("without collision" in n and "terrain" in n for n in read_world(f).notices)


def test_bare_model_file_is_read_as_a_scene():
    w = read_world(MODELS / "cafe_table" / "model-1_6.sdf")
    assert len(w.shapes) == 3
    assert np.allclose(shape(w, "cafe_table::link::surface").center, [10, 10, 0.75])


def test_warehouse_nested_includes(shared_worlds):
    w = read_world(shared_worlds / "warehouse" / "warehouse.world",
                   model_paths=[shared_worlds / "models"], env={})
    boxes = [s for s in w.shapes if s.source.startswith("pallet 5 multi boxes::")]
    # pallet_full = a europallet (13 boxes) + 27 small boxes, each its own nested include
    assert len(boxes) == 13 + 27
    small = [s for s in boxes if "small_box_5_lvl_1" in s.source]
    assert len(small) == 1
    # pallet pose (0.334986 3.337637 1.63184, yaw -1.57575) <- small box include (0 0 0.172)
    assert np.allclose(small[0].center, [0.334986, 3.337637, 1.63184 + 0.172])
    assert any("shelves 5" in n for n in w.notices)  # shelves without collision


def test_include_placement_frame(tmp_path):
    """SDF 1.8: the include's pose places the named frame of the model, not its origin."""
    model = tmp_path / "models" / "crate"
    model.mkdir(parents=True)
    (model / "model.sdf").write_text(
        '<sdf version="1.8"><model name="crate">'
        '<frame name="bottom"><pose>0 0 -0.5 0 0 0</pose></frame>'
        '<link name="l"><collision name="c"><geometry><box><size>1 1 1</size></box>'
        "</geometry></collision></link></model></sdf>")
    world = tmp_path / "w.world"
    world.write_text(
        '<sdf version="1.8"><world name="w"><include><uri>model://crate</uri>'
        "<pose>1 2 0 0 0 1.5707963267948966</pose><placement_frame>bottom</placement_frame>"
        "</include></world></sdf>")
    w = read_world(world, model_paths=[tmp_path / "models"], env={})
    assert np.allclose(shape(w, "crate::l::c").center, [1, 2, 0.5])


def test_include_of_a_missing_model_config_target(tmp_path):
    model = tmp_path / "models" / "broken"
    model.mkdir(parents=True)
    (model / "model.config").write_text('<model><sdf version="1.6">nothere.sdf</sdf></model>')
    world = tmp_path / "w.world"
    world.write_text('<sdf version="1.6"><world name="w"><include><uri>model://broken</uri>'
                     "</include></world></sdf>")
    with pytest.raises(WorldError, match="nothere.sdf"):
        read_world(world, model_paths=[tmp_path / "models"], env={})


def test_two_unnamed_includes_of_one_model_are_both_kept():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "w.world"
        f.write_text('<sdf version="1.6"><world name="w">'
                     "<include><uri>model://cafe_table</uri><pose>0 0 0 0 0 0</pose></include>"
                     "<include><uri>model://cafe_table</uri><pose>5 0 0 0 0 0</pose></include>"
                     "</world></sdf>")
        w = read_world(f, model_paths=[MODELS], env={})
    assert set(w.models) == {"cafe_table", "cafe_table_1"}
    assert np.allclose(shape(w, "cafe_table_1::link::surface").center, [5, 0, 0.75])
    assert any("renaming" in n and "cafe_table_1" in n for n in w.notices)


def test_saved_world_state_moves_models_and_population_is_reported(tmp_path):
    f = tmp_path / "saved.world"
    f.write_text(
        '<sdf version="1.6"><world name="w">'
        '<model name="crate"><pose>0 0 0.5 0 0 0</pose><link name="l"><collision name="c">'
        "<geometry><box><size>1 1 1</size></box></geometry></collision></link></model>"
        '<population name="crowd"><model name="tree"><link name="l"/></model></population>'
        '<state world_name="w"><model name="crate"><pose>4 5 0.5 0 0 0</pose></model></state>'
        "</world></sdf>")
    w = read_world(f)
    assert np.allclose(shape(w, "crate::l::c").center, [4, 5, 0.5])
    assert any("population" in n and "tree" in n for n in w.notices)


def test_warehouse_pallets_with_repeated_names_are_all_kept(shared_worlds):
    """PX4's warehouse names two pairs of pallets twice; all four stay in the map."""
    w = read_world(shared_worlds / "warehouse" / "warehouse.world",
                   model_paths=[shared_worlds / "models"], env={})
    tops = [s for s in w.shapes if s.source.split("::")[0].startswith("pallet B-1-2 support")
            and s.source.endswith("::top")]
    assert sorted(round(float(s.center[2]), 4) for s in tops) == [
        round(1.60 + 0.0625, 4), round(3.27 + 0.0625, 4)]
    assert any("pallet B-1-2 support_1" in n for n in w.notices)


def test_repeated_link_names_keep_both_links(tmp_path):
    f = tmp_path / "w.world"
    coll = '<collision name="c"><geometry><box><size>1 1 1</size></box></geometry></collision>'
    f.write_text(f'<sdf version="1.6"><world name="w"><model name="m">'
                 f'<link name="l"><pose>0 0 0 0 0 0</pose>{coll}</link>'
                 f'<link name="l"><pose>3 0 0 0 0 0</pose>{coll}</link>'
                 "</model></world></sdf>")
    w = read_world(f)
    assert sorted(float(s.center[0]) for s in w.shapes) == [0.0, 3.0]
