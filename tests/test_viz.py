"""Drawing maps and paths: known column heights, a closed outward mesh, real PNG and HTML files."""

from __future__ import annotations

import re
import sys

import numpy as np
import pytest

from octopilot import viz
from octopilot.errors import InputError, OctopilotError
from octopilot.occupancy import OCCUPIED, UNKNOWN, OccupancyMap

matplotlib = pytest.importorskip("matplotlib")
pytest.importorskip("plotly")

RES = 0.1


@pytest.fixture
def box_map() -> OccupancyMap:
    # one 10 x 20 x 20-cell block (x 1..2, y -1..1, z 0..2) in a 6 x 4 x 3 m room
    return OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=RES,
                                   bounds=(-2, 4, -2, 2, 0, 3))


def test_column_heights_known_answer(box_map: OccupancyMap) -> None:
    top, unknown_only = viz.column_heights(box_map)
    assert top.shape == box_map.shape[:2]
    inside = box_map.index_of([[1.5, 0.0, 1.0]])[0]
    outside = box_map.index_of([[-1.0, 0.0, 1.0]])[0]
    assert top[inside[0], inside[1]] == pytest.approx(2.0)
    assert np.isnan(top[outside[0], outside[1]])
    assert np.count_nonzero(np.isfinite(top)) == 10 * 20
    assert not unknown_only.any()


def test_column_heights_step_and_unknown() -> None:
    state = np.zeros((4, 3, 5), np.uint8)
    state[0, 0, :2] = OCCUPIED  # top face at z = 0.2
    state[1, 0, 1] = OCCUPIED
    state[1, 0, 4] = OCCUPIED  # highest wins even with a gap below: 0.5
    state[2, 1, :] = UNKNOWN  # only unknown: flagged, no height
    m = OccupancyMap.from_array(state, resolution=RES, origin=(0, 0, 0))
    top, unknown_only = viz.column_heights(m)
    assert top[0, 0] == pytest.approx(0.2)
    assert top[1, 0] == pytest.approx(0.5)
    assert np.isnan(top[2, 1]) and unknown_only[2, 1]
    assert unknown_only.sum() == 1


def test_column_fill_tells_doors_from_walls() -> None:
    state = np.zeros((3, 1, 10), np.uint8)
    state[0, 0, :] = OCCUPIED  # wall: solid to its top
    state[1, 0, 7:] = OCCUPIED  # lintel over a door: 3 of 10 cells
    m = OccupancyMap.from_array(state, resolution=RES)
    fill = viz.column_fill(m)
    assert fill[:, 0].tolist() == pytest.approx([1.0, 0.3, 0.0])
    top, _ = viz.column_heights(m)
    assert top[0, 0] == pytest.approx(top[1, 0]) == pytest.approx(1.0)


def _block_any_loop(occ: np.ndarray, k: int) -> np.ndarray:
    shape = [-(-n // k) for n in occ.shape]
    out = np.zeros(shape, bool)
    for i, j, l in np.argwhere(occ):
        out[i // k, j // k, l // k] = True
    return out


@pytest.mark.parametrize("k", [1, 2, 3])
def test_block_any_matches_loop(k: int) -> None:
    occ = np.random.default_rng(4).random((7, 5, 8)) > 0.9
    assert np.array_equal(viz._block_any(occ, k), _block_any_loop(occ, k))


def _signed_volume(v: np.ndarray, t: np.ndarray) -> float:
    a, b, c = (v[t[:, i]].astype(np.float64) for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_surface_mesh_of_a_box_is_closed_and_outward(box_map: OccupancyMap) -> None:
    v, t, k = viz.surface_mesh(box_map)
    a, b, c = 10, 20, 20
    assert k == 1
    assert len(t) == 2 * 2 * (a * b + b * c + c * a)  # two triangles per exposed face
    assert len(v) == (a + 1) * (b + 1) * (c + 1) - (a - 1) * (b - 1) * (c - 1)
    assert v.min(axis=0) == pytest.approx([1, -1, 0], abs=1e-5)
    assert v.max(axis=0) == pytest.approx([2, 1, 2], abs=1e-5)
    # divergence theorem: a closed mesh with outward normals encloses +volume
    assert _signed_volume(v, t) == pytest.approx(1 * 2 * 2, rel=1e-4)
    # every edge shared by exactly two triangles: closed, no holes
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert set(counts.tolist()) == {2}


def test_surface_mesh_two_touching_cells_share_no_inner_face() -> None:
    state = np.zeros((3, 3, 3), np.uint8)
    state[0, 0, 0] = state[1, 0, 0] = OCCUPIED
    m = OccupancyMap.from_array(state, resolution=RES)
    _, t, _ = viz.surface_mesh(m)
    assert len(t) == 2 * 10  # 12 faces of two cubes minus the 2 they share


def test_surface_mesh_coarsens_to_the_cap(box_map: OccupancyMap) -> None:
    full = len(viz.surface_mesh(box_map)[1]) // 2
    v, t, k = viz.surface_mesh(box_map, max_faces=full // 5)
    assert k > 1
    assert len(t) // 2 <= full // 5
    assert _signed_volume(v, t) >= 1 * 2 * 2 - 1e-6  # coarse cells cover the block


def test_surface_mesh_of_an_empty_map() -> None:
    m = OccupancyMap.from_boxes([], resolution=RES, bounds=(0, 1, 0, 1, 0, 1))
    v, t, k = viz.surface_mesh(m)
    assert v.shape == (0, 3) and t.shape == (0, 3)


def test_top_view_png(box_map: OccupancyMap, tmp_path) -> None:
    paths = {"around": [[-1, 0, 1], [1.5, -1.6, 1], [3, 0, 1]], "failed": np.zeros((0, 3))}
    out = viz.plot_top_view(box_map, paths, [-1, 0, 1], [3, 0, 1], tmp_path / "sub" / "top.png",
                            title="box", colors={"around": "#ff00ff"})
    assert out == tmp_path / "sub" / "top.png"
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
    rgb = img[..., :3]
    # the path's magenta and the colour map's yellow (top of the block, the highest column)
    magenta = (rgb[..., 0] > 0.9) & (rgb[..., 1] < 0.1) & (rgb[..., 2] > 0.9)
    assert magenta.sum() > 50
    yellow = (rgb[..., 0] > 0.9) & (rgb[..., 1] > 0.85) & (rgb[..., 2] < 0.3)
    assert yellow.sum() > 1000


def test_top_view_into_axes(box_map: OccupancyMap) -> None:
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    got = viz.plot_top_view(box_map, {"a": [[-1, 0, 1], [3, 0, 1]], "b": [[-1, 0, 1], [3, 1, 1]]},
                            [-1, 0, 1], [3, 0, 1], ax)
    assert got is ax
    labels = ax.get_legend_handles_labels()[1]
    assert labels[0].startswith("a (4.00 m)") and labels[1].startswith("b (")
    assert "start" in labels and "goal" in labels
    # view: the block and the points plus the margin, inside the bounds
    assert ax.get_xlim() == pytest.approx((-1.5, 3.5))
    assert ax.get_ylim() == pytest.approx((-1.5, 1.5))


def test_top_view_rejects_bad_paths(box_map: OccupancyMap, tmp_path) -> None:
    with pytest.raises(InputError):
        viz.plot_top_view(box_map, {"flat": [[0, 0], [1, 1]]}, None, None, tmp_path / "x.png")
    with pytest.raises(InputError):
        viz.plot_top_view(box_map, {}, [0, np.nan, 1], None, tmp_path / "x.png")
    with pytest.raises(InputError):
        viz.plot_top_view(object(), {}, None, None, tmp_path / "x.png")


def test_3d_html_is_self_contained(box_map: OccupancyMap, tmp_path) -> None:
    out = viz.plot_3d_html(box_map, {"around": [[-1, 0, 1], [1.5, -1.6, 1], [3, 0, 1]]},
                           [-1, 0, 1], [3, 0, 1], tmp_path / "v.html", title="box view")
    html = out.read_text()
    assert "<html>" in html
    assert not re.search(r'<script[^>]+src="https?://', html)  # plotly.js embedded, no CDN
    assert "plotly.js v" in html or "Plotly" in html
    for name in ('"around"', '"start"', '"goal"', '"mesh3d"', "box view"):
        assert name in html


def test_3d_html_of_a_large_map_stays_small(tmp_path) -> None:
    # the study's extent at 0.068 m (588 x 294 x 74 = 12.8 M cells) with walls and a floor
    state = np.zeros((588, 294, 74), np.uint8)
    state[:, :, 0] = OCCUPIED
    state[100:103, :, :44] = OCCUPIED
    state[:, 50:53, :44] = OCCUPIED
    state[300:400, 100:200, 10:12] = OCCUPIED
    m = OccupancyMap.from_array(state, resolution=0.068, origin=(-294 * 0.068, -147 * 0.068, 0))
    out = viz.plot_3d_html(m, {"p": [[-19, -9, 1], [19, 9, 4]]}, None, None, tmp_path / "big.html")
    assert out.stat().st_size < 10e6
    png = viz.plot_top_view(m, {"p": [[-19, -9, 1], [19, 9, 4]]}, None, None,
                            tmp_path / "big.png")
    assert png.stat().st_size > 0


def test_missing_plot_extra_is_one_clear_error(box_map: OccupancyMap, tmp_path,
                                               monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "plotly.graph_objects", None)  # import now fails
    with pytest.raises(OctopilotError, match=r"install octopilot\[plot\]"):
        viz.plot_3d_html(box_map, {}, None, None, tmp_path / "v.html")
    with pytest.raises(OctopilotError, match=r"install octopilot\[plot\]"):
        viz.require_plotting("html")
    assert not (tmp_path / "v.html").exists()


def test_planner_colors_are_distinct() -> None:
    cols = viz.planner_colors([f"p{i}" for i in range(10)])
    assert len(set(cols.values())) == 10
