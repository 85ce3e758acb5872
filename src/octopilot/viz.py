"""Pictures of maps and paths: a top view PNG (matplotlib) and an interactive 3D HTML (plotly).

Both work on an :class:`~octopilot.occupancy.OccupancyMap` of any size with whole-array numpy
reductions (no Python loop over cells), so a 12.6 M-cell map renders in about a second.
matplotlib and plotly are the optional extra ``plot`` (``pip install octopilot[plot]``); they are
imported only when a function here is called.

The top view colours every ``(x, y)`` column by the height of its highest occupied cell (the
"height colour" of a 2.5D map), paler where the column has room under its top (doors,
windows, tables); columns that hold only unknown cells are grey. The 3D view draws
the exposed faces of occupied voxels as one mesh, on a coarser grid when the map is large so that
the HTML stays small (``max_faces``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._validate import as_point, as_points
from .errors import InputError, OctopilotError
from .planners.base import path_length

__all__ = ["plot_top_view", "plot_3d_html", "planner_colors", "column_heights", "column_fill",
           "surface_mesh", "require_plotting", "PlotDependencyError"]

_OCCUPIED = 1  # octopilot.occupancy.OCCUPIED
_UNKNOWN = 2  # octopilot.occupancy.UNKNOWN

# Tableau 10: distinct on screen and in print, and matplotlib's and plotly's default look.
_PALETTE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
    "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
)


class PlotDependencyError(OctopilotError, ImportError):
    """matplotlib or plotly (the ``plot`` extra) is not installed.

    Also an :class:`ImportError`, so callers that treat drawing as optional can catch it as one.
    """


def _require(module: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise PlotDependencyError(
            f"drawing needs {module.split('.')[0]}: install octopilot[plot] "
            f"(pip install 'octopilot[plot]')"
        ) from exc


def require_plotting(kind: str = "png") -> None:
    """Raise :class:`PlotDependencyError` now if drawing ``kind`` (png or html) would fail later."""
    _require("matplotlib.figure" if kind == "png" else "plotly.graph_objects")


def planner_colors(labels: Sequence[str]) -> dict[str, str]:
    """One distinct hex colour per label, in the given order (cycles after 10).

    Examples
    --------
    >>> planner_colors(["astar", "rrt_star"])
    {'astar': '#1f77b4', 'rrt_star': '#ff7f0e'}
    """
    return {lab: _PALETTE[i % len(_PALETTE)] for i, lab in enumerate(labels)}


def _map_arrays(occupancy: Any) -> tuple[np.ndarray, float, np.ndarray]:
    try:
        state = np.asarray(occupancy.state)
        res = float(occupancy.resolution)
        origin = np.asarray(occupancy.origin, dtype=np.float64).reshape(3)
    except AttributeError as exc:
        raise InputError(
            f"expected an OccupancyMap, got {type(occupancy).__name__}"
        ) from exc
    if state.ndim != 3:
        raise InputError(f"map state must be 3-D, got shape {state.shape}")
    return state, res, origin


def _clean_paths(paths: Mapping[str, object] | None) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for label, p in (paths or {}).items():
        arr = np.asarray(p, dtype=np.float64)
        if arr.size == 0:
            continue  # a failed run has no path; its label still gets its colour
        out[str(label)] = as_points(arr, f"path {label!r}")
    return out


def _columns(occupancy: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    state, res, origin = _map_arrays(occupancy)
    nz = state.shape[2]
    occ = state == _OCCUPIED
    has = occ.any(axis=2)
    # argmax of the z-reversed column finds the highest occupied index in one pass
    top_idx = nz - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    top = np.where(has, origin[2] + (top_idx + 1) * res, np.nan)
    unknown_only = ~has & (state == _UNKNOWN).any(axis=2)
    fill = np.where(has, occ.sum(axis=2, dtype=np.int32) / (top_idx + 1.0), 0.0)
    return top, unknown_only, fill


def column_heights(occupancy: Any) -> tuple[np.ndarray, np.ndarray]:
    """Top of the highest occupied cell of every ``(x, y)`` column, and which columns are unknown.

    Returns
    -------
    top : (nx, ny) float64
        World z of the upper face of the highest occupied cell, NaN where the column has none.
    unknown_only : (nx, ny) bool
        Columns with no occupied cell but at least one unknown cell.
    """
    top, unknown_only, _ = _columns(occupancy)
    return top, unknown_only


def column_fill(occupancy: Any) -> np.ndarray:
    """Fraction of each column's cells, from the grid's floor to its top, that are occupied.

    1 for a solid wall, less where there is a way under the top (a door under a lintel, a
    window, a table): the top view draws such columns paler. 0 where nothing is occupied.
    """
    return _columns(occupancy)[2]


def _view_limits(occupancy: Any, pts: list[np.ndarray], margin: float) -> np.ndarray:
    """x/y limits: what is occupied plus the drawn points, inside the map's bounds."""
    state, res, origin = _map_arrays(occupancy)
    bounds = np.asarray(occupancy.bounds, dtype=np.float64)
    lo, hi = [], []
    occ_cols = (state != 0).any(axis=2)
    if occ_cols.any():
        ix = np.flatnonzero(occ_cols.any(axis=1))
        iy = np.flatnonzero(occ_cols.any(axis=0))
        lo.append(origin[:2] + np.array([ix[0], iy[0]]) * res)
        hi.append(origin[:2] + np.array([ix[-1] + 1, iy[-1] + 1]) * res)
    for p in pts:
        if len(p):
            lo.append(p[:, :2].min(axis=0))
            hi.append(p[:, :2].max(axis=0))
    if not lo:
        return bounds[:, :2].T.copy()
    lo_a = np.min(lo, axis=0) - margin
    hi_a = np.max(hi, axis=0) + margin
    lo_a = np.maximum(lo_a, bounds[0, :2])
    hi_a = np.minimum(hi_a, bounds[1, :2])
    return np.stack([lo_a, hi_a], axis=1)  # [[xmin, xmax], [ymin, ymax]]


def plot_top_view(
    occupancy: Any,
    paths: Mapping[str, object] | None,
    start: object | None,
    goal: object | None,
    path_or_ax: str | Path | Any,
    *,
    title: str | None = None,
    colors: Mapping[str, str] | None = None,
    margin: float = 0.5,
    dpi: int = 150,
) -> Any:
    """Draw the map from above, coloured by column height, with paths, start and goal.

    Parameters
    ----------
    occupancy : OccupancyMap
    paths : mapping of label -> (n, 3) float
        Paths to draw, each in its own colour; empty paths (failed runs) are skipped.
    start, goal : (3,) float or None
        Marked with a green circle and a red star.
    path_or_ax : str, Path or matplotlib Axes
        A file name (PNG written there) or an Axes to draw into.
    title : str, optional
    colors : mapping of label -> colour, optional
        Fixed colours (e.g. one per planner across a whole report); default :func:`planner_colors`.
    margin : float
        Metres of map shown around what is occupied and the drawn points.
    dpi : int
        Resolution of the PNG.

    Returns
    -------
    Path or Axes
        The PNG's path, or the Axes drawn into.

    Examples
    --------
    >>> import tempfile
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([(1, 2, -1, 1, 0, 2)], resolution=0.1,
    ...                             bounds=(0, 3, -2, 2, 0, 3))
    >>> with tempfile.TemporaryDirectory() as d:
    ...     out = plot_top_view(m, {"line": [[0.5, 0, 1], [2.5, 0, 1]]}, [0.5, 0, 1],
    ...                         [2.5, 0, 1], Path(d) / "top.png")
    ...     print(out.name, out.stat().st_size > 0)
    top.png True
    """
    mfig = _require("matplotlib.figure")
    cleaned = _clean_paths(paths)
    s = as_point(start, "start") if start is not None else None
    g = as_point(goal, "goal") if goal is not None else None
    labels = list(cleaned)
    cmap_colors = dict(colors or {})
    auto = planner_colors([lab for lab in labels if lab not in cmap_colors])
    for lab in labels:
        cmap_colors.setdefault(lab, auto.get(lab, _PALETTE[0]))

    state, res, origin = _map_arrays(occupancy)
    top, unknown_only, fill = _columns(occupancy)
    nx, ny = state.shape[:2]
    extent = (origin[0], origin[0] + nx * res, origin[1], origin[1] + ny * res)
    pts = list(cleaned.values()) + [q.reshape(1, 3) for q in (s, g) if q is not None]
    lim = _view_limits(occupancy, pts, margin)

    if isinstance(path_or_ax, str | Path):
        aspect = (lim[0, 1] - lim[0, 0]) / max(lim[1, 1] - lim[1, 0], 1e-9)
        fig = mfig.Figure(figsize=(float(np.clip(6.5 * aspect + 2.0, 5.0, 16.0)), 6.5),
                          layout="constrained")
        ax = fig.add_subplot()
        out: Path | None = Path(path_or_ax)
    else:
        ax = path_or_ax
        fig = ax.figure
        out = None

    ax.set_facecolor("white")
    if unknown_only.any():
        grey = np.where(unknown_only, 1.0, np.nan).T
        ax.imshow(grey, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=4,
                  interpolation="nearest", aspect="equal")
    if np.isfinite(top).any():
        zmin = float(np.nanmin(top)) - res
        zmax = float(np.nanmax(top))
        # a column with room under its top (door, window, table) is paler than a solid one
        alpha = np.where(np.isfinite(top), 0.35 + 0.65 * fill, 0.0).T
        im = ax.imshow(top.T, origin="lower", extent=extent, cmap="viridis",
                       vmin=min(zmin, float(origin[2])), vmax=max(zmax, zmin + res),
                       interpolation="nearest", aspect="equal", alpha=alpha)
        cb = fig.colorbar(im, ax=ax, label="top of occupied column, z (m)", shrink=0.85)
        cb.solids.set_alpha(1.0)
    n_paths = len(cleaned)
    for i, (lab, p) in enumerate(cleaned.items()):
        length = path_length(p)
        # earlier paths wider, so a path drawn over an identical one still shows both colours
        lw = 1.6 + 2.4 * (n_paths - 1 - i) / max(n_paths - 1, 1)
        ax.plot(p[:, 0], p[:, 1], "-", color=cmap_colors[lab], lw=lw,
                label=f"{lab} ({length:.2f} m)")
        ax.plot(p[1:-1, 0], p[1:-1, 1], ".", color=cmap_colors[lab], ms=4)
    if s is not None:
        ax.plot(s[0], s[1], "o", color="#00c000", mec="black", ms=9, label="start", zorder=5)
    if g is not None:
        ax.plot(g[0], g[1], "*", color="#ff2020", mec="black", ms=14, label="goal", zorder=5)
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    handles, labels_ = ax.get_legend_handles_labels()
    if handles and out is None:
        ax.legend(loc="best", fontsize="small", framealpha=0.85)
    if out is None:
        return ax
    if handles:  # below the map, where it hides no wall, path or goal
        fig.legend(handles, labels_, loc="outside lower center", fontsize="small",
                   ncol=min(len(handles), 4), frameon=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def _block_any(occ: np.ndarray, k: int) -> np.ndarray:
    """Coarsen a boolean grid by ``k`` per axis: a coarse cell is set if any fine cell is."""
    if k == 1:
        return occ
    pad = [(0, (-n) % k) for n in occ.shape]
    o = np.pad(occ, pad)
    a, b, c = (n // k for n in o.shape)
    return np.asarray(o.reshape(a, k, b, k, c, k).any(axis=(1, 3, 5)))


# For each face direction: the axis, the side (0 low, 1 high) and the four corner offsets, in
# counter-clockwise order seen from outside, so the mesh's normals point out of the voxels.
_FACES = (
    (0, 1, ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1))),
    (0, 0, ((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0))),
    (1, 1, ((0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0))),
    (1, 0, ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1))),
    (2, 1, ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1))),
    (2, 0, ((0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0))),
)


def _exposed_faces(occ: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Indices of occupied cells per face direction whose neighbour that way is empty."""
    p = np.pad(occ, 1)
    core = p[1:-1, 1:-1, 1:-1]
    out = []
    for d, (axis, side, _) in enumerate(_FACES):
        sl = [slice(1, -1)] * 3
        sl[axis] = slice(2, None) if side else slice(0, -2)
        exposed = core & ~p[tuple(sl)]
        out.append((d, np.argwhere(exposed)))
    return out


def surface_mesh(
    occupancy: Any, *, max_faces: int = 100_000
) -> tuple[np.ndarray, np.ndarray, int]:
    """Exposed faces of the occupied voxels as a triangle mesh, coarsened to ``max_faces``.

    Returns
    -------
    vertices : (v, 3) float32, world metres
    triangles : (t, 3) int32, vertex indices
    factor : int
        Cells of the map per mesh voxel along each axis (1 = full resolution).
    """
    state, res, origin = _map_arrays(occupancy)
    occ = state == _OCCUPIED
    if not occ.any():
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), 1
    k = 1
    while True:
        coarse = _block_any(occ, k)
        faces = _exposed_faces(coarse)
        n = sum(len(f) for _, f in faces)
        if n <= max_faces or min(coarse.shape) <= 2:
            break
        # faces scale with area, so ~sqrt of the excess is the next factor to try
        k = max(k + 1, int(np.ceil(k * np.sqrt(n / max_faces))))
    corners = []
    for d, idx in faces:
        offs = np.asarray(_FACES[d][2], dtype=np.int64)
        corners.append(idx[:, None, :] + offs[None, :, :])  # (f, 4, 3) corner lattice points
    quad = np.concatenate(corners, axis=0)
    shape = np.array(coarse.shape, dtype=np.int64) + 1
    keys = (quad[..., 0] * shape[1] + quad[..., 1]) * shape[2] + quad[..., 2]
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    inv = inv.reshape(-1, 4).astype(np.int32)
    lattice = np.stack(np.unravel_index(uniq, tuple(shape)), axis=1)
    vertices = (origin + lattice * (res * k)).astype(np.float32)
    tris = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]], axis=0)
    return vertices, tris, k


def plot_3d_html(
    occupancy: Any,
    paths: Mapping[str, object] | None,
    start: object | None,
    goal: object | None,
    out_html: str | Path,
    *,
    title: str | None = None,
    colors: Mapping[str, str] | None = None,
    max_faces: int = 100_000,
    include_plotlyjs: bool | str = True,
    overlay: Any = None,
) -> Path:
    """Write an interactive 3D view (plotly) of the occupied voxels and the paths.

    Parameters
    ----------
    occupancy : OccupancyMap
    paths : mapping of label -> (n, 3) float
    start, goal : (3,) float or None
    out_html : str or Path
    title : str, optional
    colors : mapping of label -> colour, optional
    max_faces : int
        Cap on voxel faces drawn; larger maps are shown on a coarser grid (keeps the file
        around 5 MB of geometry at most, plus plotly.js).
    include_plotlyjs : bool or str
        ``True`` embeds plotly.js (self-contained, works offline); ``"directory"`` writes it once
        as ``plotly.min.js`` beside the HTML (for reports with many views).
    overlay : OccupancyMap, optional
        A second map drawn translucent grey under the first (``explore``: the truth under the
        map the vehicle built).

    Returns
    -------
    Path
        ``out_html``.
    """
    go = _require("plotly.graph_objects")
    if int(max_faces) < 1:
        raise InputError(f"max_faces must be >= 1, got {max_faces!r}")
    cleaned = _clean_paths(paths)
    s = as_point(start, "start") if start is not None else None
    g = as_point(goal, "goal") if goal is not None else None
    cols = dict(colors or {})
    auto = planner_colors([lab for lab in cleaned if lab not in cols])
    for lab in cleaned:
        cols.setdefault(lab, auto.get(lab, _PALETTE[0]))

    _, res, _ = _map_arrays(occupancy)
    verts, tris, k = surface_mesh(occupancy, max_faces=int(max_faces))
    traces: list[Any] = []
    if overlay is not None:
        ov, ot, ok = surface_mesh(overlay, max_faces=int(max_faces))
        if len(ot):
            traces.append(go.Mesh3d(
                x=ov[:, 0], y=ov[:, 1], z=ov[:, 2], i=ot[:, 0], j=ot[:, 1], k=ot[:, 2],
                color="#9a9a9a", opacity=0.25, flatshading=True, showlegend=True,
                name=f"truth ({overlay.resolution * ok:.3g} m voxels)", hoverinfo="skip"))
    if len(tris):
        traces.append(go.Mesh3d(
            x=verts[:, 0], y=verts[:, 1], z=verts[:, 2],
            i=tris[:, 0], j=tris[:, 1], k=tris[:, 2],
            intensity=verts[:, 2], colorscale="Viridis", opacity=1.0,
            colorbar={"title": {"text": "z (m)"}, "len": 0.6},
            flatshading=True, name=f"occupied ({res * k:.3g} m voxels)", showlegend=True,
            lighting={"ambient": 0.55, "diffuse": 0.7, "specular": 0.05},
            hoverinfo="skip",
        ))
    for lab, p in cleaned.items():
        traces.append(go.Scatter3d(
            x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines+markers", name=lab,
            line={"color": cols[lab], "width": 6}, marker={"size": 2.5, "color": cols[lab]},
        ))
    for q, name, color, symbol in ((s, "start", "#00c000", "circle"),
                                   (g, "goal", "#ff2020", "diamond")):
        if q is not None:
            traces.append(go.Scatter3d(
                x=[q[0]], y=[q[1]], z=[q[2]], mode="markers", name=name,
                marker={"size": 7, "color": color, "symbol": symbol,
                        "line": {"color": "black", "width": 1}},
            ))
    fig = go.Figure(data=traces)
    fig.update_layout(
        title={"text": title or ""},
        scene={"aspectmode": "data", "xaxis_title": "x (m)", "yaxis_title": "y (m)",
               "zaxis_title": "z (m)"},
        legend={"itemsizing": "constant"},
        margin={"l": 0, "r": 0, "t": 40 if title else 10, "b": 0},
    )
    out = Path(out_html)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.write_html(out, include_plotlyjs=include_plotlyjs, full_html=True)
    return out
