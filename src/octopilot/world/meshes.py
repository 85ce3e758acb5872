"""Reading collision meshes (COLLADA, STL, OBJ) through trimesh.

trimesh reads a COLLADA file's node transforms but leaves its ``<unit meter=...>`` and
``<up_axis>`` as metadata, so they are applied here, as Gazebo's COLLADA loader does: the unit
scales the vertices, and a ``Y_UP`` file is turned so its Y becomes Z (``X_UP``: X becomes Z).
Vertices are merged so a mesh's connected parts and their closedness can be found.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import WorldError

__all__ = ["MeshData", "load_mesh", "mesh_parts"]

# COLLADA 1.4 spec, <up_axis>: Y_UP has right +X, up +Y, in +Z; X_UP has right -Y, up +X,
# in +Z; Z_UP has right +X, up +Z, in -Y. Mapping right, up and in onto Z_UP's gives
# Y_UP: (x, y, z) -> (x, -z, y), a quarter turn about X; X_UP: (x, y, z) -> (-y, -z, x).
_UP_AXIS = {
    "Z_UP": np.eye(3),
    "Y_UP": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "X_UP": np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]),
}


@dataclass(frozen=True, eq=False)
class MeshData:
    """Triangles of one mesh file in its own frame (metres, Z up), vertices merged.

    Attributes
    ----------
    vertices : (n, 3) float64.
    faces : (m, 3) int64.
    part : (m,) int64, connected part of each face.
    watertight : (p,) bool per part.
    """

    vertices: np.ndarray
    faces: np.ndarray
    part: np.ndarray
    watertight: np.ndarray


_CACHE: dict[tuple[str, float, str | None, bool], MeshData] = {}


def _collada_asset(path: Path) -> tuple[float, str]:
    """``(metres per unit, up axis)`` from a COLLADA file's ``<asset>``."""
    unit, up = 1.0, "Y_UP"  # the COLLADA defaults
    try:
        for _, elem in ET.iterparse(path, events=("end",)):
            tag = elem.tag.rsplit("}", 1)[-1]
            if tag == "unit":
                unit = float(elem.get("meter", "1"))
            elif tag == "up_axis":
                up = (elem.text or "Y_UP").strip().upper()
            elif tag == "asset":
                break
    except (ET.ParseError, ValueError) as exc:
        raise WorldError(f"mesh {path} cannot be read: {exc}") from exc
    if not np.isfinite(unit) or unit <= 0:
        raise WorldError(f"mesh {path}: unit meter must be > 0, got {unit:g}")
    if up not in _UP_AXIS:
        raise WorldError(f"mesh {path}: unknown up_axis {up!r}")
    return unit, up


def mesh_parts(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Connected parts of a triangle set and whether each is closed.

    A part is closed ("watertight") when every edge is walked as often in one direction as in
    the other by its faces: a closed, consistently oriented surface, so inside and outside are
    defined. Parts that touch along edges (boxes stacked on shared vertices) stay closed, which
    a "two faces per edge" test would call open.

    Returns
    -------
    part : (m,) int64, part of each face.
    watertight : (p,) bool.
    """
    faces = np.asarray(faces, dtype=np.int64)
    m = len(faces)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_vertices, n_vertices))
    _, vlabel = connected_components(graph, directed=False)
    _, part = np.unique(vlabel[faces[:, 0]], return_inverse=True)
    p = int(part.max()) + 1
    fpart = np.repeat(part, 3)
    key = a * n_vertices + b
    rkey = b * n_vertices + a
    uniq, counts = np.unique(key, return_counts=True)
    forward = counts[np.searchsorted(uniq, key)]
    pos = np.minimum(np.searchsorted(uniq, rkey), len(uniq) - 1)
    backward = np.where(uniq[pos] == rkey, counts[pos], 0)
    bad = (forward != backward) | (a == b)
    ok = np.ones(p, bool)
    ok[np.unique(fpart[bad])] = False
    return part.astype(np.int64), ok


def load_mesh(path: Path, *, submesh: str | None = None, center: bool = False,
              referrer: str = "") -> MeshData:
    """Triangles of a mesh file, in metres with Z up.

    Parameters
    ----------
    path : ``.dae``, ``.stl`` or ``.obj`` (anything trimesh reads).
    submesh : only the COLLADA node or geometry of this name (SDF ``<submesh><name>``).
    center : move the submesh so its bounding-box centre is the origin (SDF ``<center>``).
    """
    path = Path(path)
    where = f" ({referrer})" if referrer else ""
    if not path.is_file():
        raise WorldError(f"mesh file not found: {path}{where}")
    stamp = path.stat().st_mtime
    key = (str(path.resolve()), stamp, submesh, center)
    if key in _CACHE:
        return _CACHE[key]
    import trimesh  # heavy, only when a mesh is read

    suffix = path.suffix.lower()
    if suffix == ".dae":
        pieces = _collada_pieces(path, submesh, where)
    else:
        pieces = _trimesh_pieces(path, submesh, where)
    if not pieces or sum(len(f) for _, f in pieces) == 0:
        raise WorldError(f"mesh {path} cannot be read: no triangles found{where}")
    offsets = np.cumsum([0] + [len(v) for v, _ in pieces])
    vertices = np.concatenate([v for v, _ in pieces])
    faces = np.concatenate([f + o for (_, f), o in zip(pieces, offsets[:-1], strict=True)])
    if suffix == ".dae":
        unit, up = _collada_asset(path)
        vertices = (vertices * unit) @ _UP_AXIS[up].T
    if not np.all(np.isfinite(vertices)):
        raise WorldError(f"mesh {path} has non-finite vertices{where}")
    if center:
        vertices = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2.0
    merged = trimesh.Trimesh(vertices, faces, process=True, validate=False)
    v = np.ascontiguousarray(merged.vertices, dtype=np.float64)
    f = np.ascontiguousarray(merged.faces, dtype=np.int64)
    if len(f) == 0:
        raise WorldError(f"mesh {path} has only degenerate triangles{where}")
    part, watertight = mesh_parts(f, len(v))
    data = MeshData(vertices=v, faces=f, part=part, watertight=watertight)
    _CACHE[key] = data
    return data


def _trimesh_pieces(path: Path, submesh: str | None, where: str
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Triangles of an STL / OBJ / other file trimesh reads, per geometry."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), force=None, process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise WorldError(f"mesh {path} cannot be read by trimesh: {type(exc).__name__}: "
                         f"{first}{where}") from exc
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    names: list[str] = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, gname = loaded.graph[node]
            geom = loaded.geometry[gname]
            names.append(str(node))
            if submesh is not None and submesh not in (node, gname):
                continue
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                continue
            v = trimesh.transform_points(np.asarray(geom.vertices, float), transform)
            pieces.append((v, np.asarray(geom.faces, np.int64)))
    elif isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        names.append("")
        if submesh is None:
            pieces.append((np.asarray(loaded.vertices, float),
                           np.asarray(loaded.faces, np.int64)))
    else:
        raise WorldError(f"mesh {path} cannot be read by trimesh: no triangles found{where}")
    if submesh is not None and not pieces:
        raise WorldError(f"mesh {path} has no submesh {submesh!r} (it has: "
                         f"{', '.join(sorted(set(n for n in names if n))) or 'no names'}){where}")
    return pieces


def _collada_pieces(path: Path, submesh: str | None, where: str
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Triangles of a COLLADA file with node transforms applied (file units, file up axis).

    pycollada is used directly (as trimesh does) because trimesh drops node names, which
    ``<submesh><name>`` refers to; a submesh matches a node's or a geometry's id or name.
    """
    import collada

    try:
        doc = collada.Collada(str(path), ignore=[collada.common.DaeUnsupportedError,
                                                 collada.common.DaeBrokenRefError])
    except Exception as exc:  # pycollada raises many types for broken files
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise WorldError(f"mesh {path} cannot be read: {type(exc).__name__}: {first}{where}"
                         ) from exc
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    names: set[str] = set()

    def visit(node, matrix: np.ndarray, labels: tuple[str, ...]) -> None:
        if isinstance(node, collada.scene.GeometryNode):
            geom = node.geometry
            tags = labels + tuple(x for x in (geom.id, geom.name) if x)
            names.update(tags)
            if submesh is not None and submesh not in tags:
                return
            for prim in geom.primitives:
                if isinstance(prim, collada.polylist.Polylist | collada.polygons.Polygons):
                    prim = prim.triangleset()
                if not isinstance(prim, collada.triangleset.TriangleSet) or prim.vertex is None:
                    continue
                idx = np.asarray(prim.vertex_index, dtype=np.int64).reshape(-1, 3)
                if len(idx) == 0:
                    continue
                v = np.asarray(prim.vertex, dtype=np.float64)
                v = v @ matrix[:3, :3].T + matrix[:3, 3]
                pieces.append((v, idx))
        elif isinstance(node, collada.scene.Node):
            own = labels + tuple(x for x in (node.id, getattr(node, "name", None)) if x)
            m = matrix @ np.asarray(node.matrix, dtype=np.float64)
            for child in node.children or ():
                visit(child, m, own)

    if doc.scene is None:
        raise WorldError(f"mesh {path} cannot be read: no <scene> in the COLLADA file{where}")
    for top in doc.scene.nodes:
        visit(top, np.eye(4), ())
    if submesh is not None and not pieces:
        raise WorldError(f"mesh {path} has no submesh {submesh!r} (it has: "
                         f"{', '.join(sorted(names)) or 'no names'}){where}")
    return pieces
