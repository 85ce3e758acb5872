"""Post-processing: over-sampling, the study's filter (and its twin), verified smoothing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from octopilot.collision import CollisionChecker
from octopilot.errors import InputError
from octopilot.occupancy import OccupancyMap
from octopilot.planners import make_planner
from octopilot.postprocess import _shortcut_nb, _shortcut_py, oversample, shortcut, smooth

BOX = (0.0, 4.0, 0.0, 4.0, 0.0, 2.0)


@pytest.fixture(scope="module")
def empty_checker() -> CollisionChecker:
    return CollisionChecker(OccupancyMap.from_boxes([], resolution=0.1, bounds=BOX), 0.3)


@pytest.fixture(scope="module")
def door_checker() -> CollisionChecker:
    boxes = [(1.9, 2.1, 0.0, 1.5, 0.0, 2.0), (1.9, 2.1, 2.5, 4.0, 0.0, 2.0),
             (1.9, 2.1, 1.5, 2.5, 1.6, 2.0)]
    return CollisionChecker(OccupancyMap.from_boxes(boxes, resolution=0.1, bounds=BOX), 0.3)


@pytest.fixture(scope="module")
def door_paths(door_checker) -> list[np.ndarray]:
    p = make_planner("rrtstar", door_checker)
    return [np.array(p.solve([0.8, 3.4, 1.0], [3.2, 0.6, 1.0], seed=s).path) for s in range(4)]


def _length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _free(chk: CollisionChecker, p: np.ndarray) -> bool:
    return bool(chk.segments_free(p[:-1], p[1:], count=False).all())


def _is_subsequence(small: np.ndarray, big: np.ndarray) -> bool:
    j = 0
    for row in big:
        if j < len(small) and np.array_equal(row, small[j]):
            j += 1
    return j == len(small)


# -- oversample -----------------------------------------------------------------------------

def test_oversample_known_answer():
    out = oversample([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0.5, 0]], 0.3)
    assert out[:, 0].tolist() == pytest.approx([0, 0.25, 0.5, 0.75, 1, 1, 1, 1])
    assert out[:, 1].tolist() == pytest.approx([0, 0, 0, 0, 0, 0, 0.25, 0.5])


paths_st = st.lists(st.tuples(*[st.floats(-50, 50)] * 3), min_size=2, max_size=12)


@settings(max_examples=60, deadline=None)
@given(path=paths_st, spacing=st.floats(0.05, 20))
def test_oversample_keeps_vertices_and_bounds_the_gaps(path, spacing):
    p = np.array(path, dtype=float)
    out = oversample(p, spacing)
    assert np.array_equal(out[0], p[0]) and np.array_equal(out[-1], p[-1])
    assert _is_subsequence(p, out)  # every original vertex, exactly, in order
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert gaps.max() <= spacing * (1 + 1e-9) + 1e-12
    assert _length(out) == pytest.approx(_length(p), rel=1e-9, abs=1e-9)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert len(out) == int(np.maximum(np.ceil(seg / spacing - 1e-12), 1).sum()) + 1


@pytest.mark.parametrize("bad", [[[0, 0, 0]], [[0, 0, 0], [np.nan, 0, 0]], [[0, 0], [1, 1]],
                                 "path", [[0, 0, 0], [1, 1, np.inf]]])
def test_bad_paths_are_input_errors(bad, empty_checker):
    for call in (lambda: oversample(bad, 0.5), lambda: shortcut(bad, empty_checker),
                 lambda: smooth(bad, empty_checker)):
        with pytest.raises(InputError):
            call()


@pytest.mark.parametrize("spacing", [0, -1, np.nan, np.inf, "a"])
def test_bad_spacing_is_an_input_error(spacing):
    with pytest.raises(InputError):
        oversample([[0, 0, 0], [1, 0, 0]], spacing)


def test_oversample_refuses_absurd_point_counts():
    with pytest.raises(InputError, match="max_spacing"):
        oversample([[0, 0, 0], [1000, 0, 0]], 1e-6)


def test_oversample_with_checker_stays_verified(door_checker, door_paths):
    for p in door_paths:
        q0 = door_checker.segment_queries
        out = oversample(p, 0.1, checker=door_checker)
        assert door_checker.segment_queries - q0 == len(out) - 1  # the pieces were checked
        assert _free(door_checker, out) and _is_subsequence(p, out)


def test_shortcut_and_smooth_need_a_checker():
    with pytest.raises(InputError):
        shortcut([[0, 0, 0], [1, 0, 0]], "not a checker")
    with pytest.raises(InputError):
        oversample([[0, 0, 0], [1, 0, 0]], 0.5, checker=object())


# -- shortcut (the study's filter) ----------------------------------------------------------

def test_shortcut_in_empty_space_is_the_straight_line(empty_checker):
    p = np.array([[0.5, 0.5, 0.5], [1.5, 3.0, 1.5], [3.0, 1.0, 0.5], [3.5, 3.5, 1.0]])
    for reverse in (False, True):
        out = shortcut(oversample(p, 0.2), empty_checker, reverse=reverse)
        assert out.tolist() == [p[0].tolist(), p[-1].tolist()]


def test_shortcut_counts_its_checks(empty_checker):
    q0 = empty_checker.segment_queries
    shortcut([[1, 1, 1], [2, 1.5, 1], [3, 1, 1]], empty_checker)
    assert empty_checker.segment_queries - q0 == 1  # the last waypoint was in sight at once


@pytest.mark.parametrize("reverse", [False, True])
def test_shortcut_is_verified_and_never_longer(door_checker, door_paths, reverse):
    for p in door_paths:
        dense = oversample(p, 0.1, checker=door_checker)
        out = shortcut(dense, door_checker, reverse=reverse)
        assert _free(door_checker, out)
        assert _length(out) <= _length(dense) + 1e-9
        assert _is_subsequence(out, dense)
        assert np.array_equal(out[0], dense[0]) and np.array_equal(out[-1], dense[-1])
        assert len(out) >= 3  # a door in between: no straight line


def test_shortcut_kernel_matches_its_twin(door_checker, door_paths):
    rng = np.random.default_rng(2)
    cases = [oversample(p, s) for p in door_paths for s in (0.1, 0.5)]
    # and random polylines, free or not (then both must stop at the same waypoint)
    cases += [np.array([[0.5, 0.5, 1.0], *(rng.random((6, 3)) * [4, 4, 2]), [3.5, 3.5, 1.0]])
              for _ in range(20)]
    for p in cases:
        for reverse in (False, True):
            kept, checks, stuck = _shortcut_nb(door_checker.geom, p, reverse)
            kept_py, checks_py, stuck_py = _shortcut_py(p, door_checker, reverse)
            assert (kept.tolist(), int(checks), int(stuck)) == (kept_py, checks_py, stuck_py)


def test_shortcut_of_a_colliding_path_is_an_input_error(door_checker):
    through_wall = [[1.0, 3.5, 1.0], [3.0, 3.5, 1.0]]
    with pytest.raises(InputError, match="not collision-free"):
        shortcut(through_wall, door_checker)


# -- smooth ---------------------------------------------------------------------------------

def test_smooth_is_verified_shorter_and_seeded(door_checker, door_paths):
    for p in door_paths:
        a = smooth(p, door_checker, iterations=60, seed=4)
        b = smooth(p, door_checker, iterations=60, seed=4)
        assert np.array_equal(a, b)
        assert _free(door_checker, a)
        assert _length(a) <= _length(p) + 1e-9
        assert np.array_equal(a[0], p[0]) and np.array_equal(a[-1], p[-1])
    assert any(_length(smooth(p, door_checker, iterations=60, seed=1)) < _length(p) - 1e-6
               for p in door_paths)


def test_smooth_refuses_a_colliding_path_and_bad_iterations(door_checker, door_paths):
    with pytest.raises(InputError, match="not collision-free"):
        smooth([[1.0, 3.5, 1.0], [3.0, 3.5, 1.0]], door_checker)
    with pytest.raises(InputError):
        smooth(door_paths[0], door_checker, iterations=-1)
    assert np.array_equal(smooth(door_paths[0], door_checker, iterations=0), door_paths[0])


def test_oversample_of_a_huge_path_is_an_input_error_not_an_overflow():
    with pytest.raises(InputError, match="max_spacing"):
        oversample([[0, 0, 0], [1e150, 0, 0]], 0.7)
    with pytest.raises(InputError, match="max_spacing"):
        oversample([[-1e308, 0, 0], [1e308, 0, 0]], 0.7)


def test_add_clearance_pushes_a_grazing_path_out_to_the_margin_where_there_is_room():
    from octopilot.planners import make_planner
    from octopilot.postprocess import add_clearance

    m = OccupancyMap.from_boxes([(1, 1.2, -2, 0.5, 0, 2)], resolution=0.05,
                                bounds=[-1, 3, -2, 2, 0, 2])
    chk = CollisionChecker(m, 0.3)
    tight = make_planner("thetastar", chk).solve([0, -1, 1], [2, -1, 1]).path
    assert chk.clearance(oversample(tight, 0.01)).min() < 0.3 + chk.tol + 0.01
    wide = add_clearance(tight, chk, 0.1)
    np.testing.assert_array_equal(wide[[0, -1]], tight[[0, -1]])
    assert chk.segments_free(wide[:-1], wide[1:], count=False).all()
    assert chk.clearance(oversample(wide, 0.01)).min() >= 0.3 + chk.tol + 0.1 - 0.01


def test_add_clearance_in_a_slot_narrower_than_the_margin_stays_free_and_centres():
    from octopilot.postprocess import add_clearance

    # a slot 0.8 m wide (y 0.6..1.4) through a wall: a 0.3 m ball has 0.1 m each side, less
    # than the 0.2 m margin asked; the path enters off-centre
    m = OccupancyMap.from_boxes([(1.5, 2.0, 0, 0.6, 0, 1), (1.5, 2.0, 1.4, 2, 0, 1)],
                                resolution=0.05, bounds=[0, 3.5, 0, 2, 0, 1])
    chk = CollisionChecker(m, 0.3)
    path = np.array([[0.5, 0.93, 0.5], [3.0, 0.93, 0.5]])
    assert chk.segments_free(path[:-1], path[1:], count=False).all()
    out = add_clearance(path, chk, 0.2)
    assert chk.segments_free(out[:-1], out[1:], count=False).all()
    inside = out[(out[:, 0] > 1.6) & (out[:, 0] < 1.9)]
    assert np.abs(inside[:, 1] - 1.0).max() < 0.03  # pulled to the slot's middle
    assert chk.clearance(oversample(out, 0.01)).min() > chk.clearance(
        oversample(path, 0.01)).min()


def test_add_clearance_refuses_a_path_in_collision():
    from octopilot.postprocess import add_clearance

    m = OccupancyMap.from_boxes([(1, 1.2, -2, 2, 0, 2)], resolution=0.1,
                                bounds=[-1, 3, -2, 2, 0, 2])
    with pytest.raises(InputError, match="not collision-free"):
        add_clearance([[0, 0, 1], [2, 0, 1]], CollisionChecker(m, 0.3), 0.1)
