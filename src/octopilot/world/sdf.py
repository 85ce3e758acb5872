"""Reading SDF 1.4-1.9 worlds and models into world-frame collision shapes.

Only ``<collision>`` geometry counts. Poses compose world <- model <- nested model <- link <-
collision. An ``<include>``'s ``<pose>`` and ``<name>`` replace those of the included model (as
Gazebo does: a model file's own ``<pose>`` only applies when the include gives none).
``<pose relative_to=...>`` (SDF 1.7+) is resolved against the frames of the enclosing scope:
links, nested models and includes, ``<frame>`` elements (through their ``attached_to``),
joints, ``__model__`` and, at world level, ``world``; ``A::B`` reaches into nested models.
``<include><placement_frame>`` (SDF 1.8) is honoured, and so are the model poses of a saved
world's ``<state>`` (Gazebo moves the models there when it loads the world).

``<polyline>`` geometry becomes a closed prism mesh (:mod:`octopilot.world.polyline`),
``<heightmap>`` a :class:`~octopilot.world.geometry.Heightmap` built and placed as Gazebo
classic's physics builds it (:mod:`octopilot.world.heightmap`).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import WorldError
from .geometry import (
    Box,
    Capsule,
    Cylinder,
    Ellipsoid,
    Heightmap,
    Mesh,
    Plane,
    Shape,
    Sphere,
    pose_matrix,
    quat_matrix,
    rpy_matrix,
)
from .heightmap import ODE_THICKNESS, read_heightmap_image, terrain_heights
from .meshes import load_mesh, mesh_parts
from .models import ModelResolver
from .polyline import extrude_loops, prepare_loops

__all__ = ["World", "read_world"]

_MAX_DEPTH = 32
_UNSUPPORTED = ("image", "mesh_shape")
_KNOWN = ("box", "sphere", "cylinder", "capsule", "ellipsoid", "plane", "mesh", "polyline",
          "heightmap", "empty")


@dataclass(frozen=True, eq=False)
class World:
    """The collision content of a world file.

    Attributes
    ----------
    path : the file read.
    name : the ``<world name>`` (or the model's name for a bare model file).
    shapes : world-frame collision shapes.
    models : names of the top-level models that contributed shapes.
    notices : what was skipped and why (models without collision, unsupported geometry).
    """

    path: Path
    name: str
    shapes: tuple[Shape, ...]
    models: tuple[str, ...]
    notices: tuple[str, ...]


# -- small parsers ---------------------------------------------------------------------------

def _floats(elem: ET.Element | None, n: int, what: str, default: Iterable[float]) -> np.ndarray:
    if elem is None or elem.text is None or not elem.text.strip():
        return np.asarray(list(default), dtype=np.float64)
    parts = elem.text.split()
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise WorldError(f"{what}: expected {n} numbers, got {elem.text.strip()!r}") from exc
    if len(vals) != n:
        raise WorldError(f"{what}: expected {n} numbers, got {len(vals)}: {elem.text.strip()!r}")
    if not np.all(np.isfinite(vals)):
        raise WorldError(f"{what}: numbers must be finite, got {elem.text.strip()!r}")
    return vals


def _positive(vals: np.ndarray, what: str) -> np.ndarray:
    if np.any(vals <= 0):
        raise WorldError(f"{what} must be > 0, got {' '.join(f'{v:g}' for v in vals)}")
    return vals


def _pose(elem: ET.Element | None, what: str) -> tuple[np.ndarray, str | None]:
    """``(transform, relative_to)`` of a ``<pose>`` element (identity when absent)."""
    if elem is None:
        return np.eye(4), None
    rel = elem.get("relative_to") or elem.get("frame") or None
    text = (elem.text or "").split()
    if not text:
        return np.eye(4), rel
    fmt = elem.get("rotation_format", "euler_rpy")
    n = 7 if fmt == "quat_xyzw" else 6
    vals = _floats(elem, n, f"{what} <pose>", ())
    if fmt == "quat_xyzw":
        try:
            rot = quat_matrix(*vals[3:7])
        except ValueError as exc:
            raise WorldError(f"{what} <pose>: zero quaternion") from exc
    else:
        ang = vals[3:6]
        if elem.get("degrees", "false").strip().lower() in ("true", "1"):
            ang = np.deg2rad(ang)
        rot = rpy_matrix(*ang)
    return pose_matrix(vals[:3], rot), rel


def _parse_file(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise WorldError(f"{path}: malformed XML: {exc}") from exc
    except OSError as exc:
        raise WorldError(f"cannot read {path}: {exc.strerror or exc}") from exc


# -- scopes and frames -----------------------------------------------------------------------

@dataclass
class _Child:
    """A named frame in a scope: link, nested model, include, frame or joint."""

    kind: str
    elem: ET.Element
    pose: np.ndarray
    relative_to: str | None
    default_to: str  # where an unset relative_to points ("" = the scope's own frame)
    model: _ModelSource | None = None  # for models and includes
    placement: str | None = None


@dataclass
class _ModelSource:
    elem: ET.Element  # the <model>
    base_dir: Path  # for relative URIs inside it
    name: str
    file: Path


class _Reader:
    def __init__(self, resolver: ModelResolver) -> None:
        self.resolver = resolver
        self.shapes: list[Shape] = []
        self.notices: list[str] = []
        self.no_collision: list[str] = []
        self.lights: list[str] = []
        self.renamed: list[str] = []
        self._files: dict[Path, ET.Element] = {}

    # files ------------------------------------------------------------------------------
    def _root(self, path: Path) -> ET.Element:
        key = path.resolve()
        if key not in self._files:
            self._files[key] = _parse_file(path)
        return self._files[key]

    def _include(self, inc: ET.Element, base_dir: Path, where: str) -> _ModelSource | None:
        uri = (inc.findtext("uri") or "").strip()
        if not uri:
            raise WorldError(f"{where or 'world'}: <include> without <uri>")
        target = self.resolver.resolve(uri, base_dir=base_dir,
                                       referrer=f"included in {where or 'the world'}")
        if target.is_dir():
            target = self.resolver.model_sdf(target)
        elif not target.is_file():
            raise WorldError(f"{where or 'world'}: included file not found: {target} ({uri})")
        root = self._root(target)
        model = root.find("model") if root.tag == "sdf" else (root if root.tag == "model" else None)
        if model is None:
            other = next(iter(root), None)
            if other is not None and other.tag in ("light", "actor"):
                self.lights.append(other.get("name", uri))
                return None
            raise WorldError(f"{target}: no <model> in the included file ({uri})")
        name_el = inc.find("name")
        name = (name_el.text or "").strip() if name_el is not None else ""
        return _ModelSource(elem=model, base_dir=target.parent,
                            name=name or model.get("name", uri), file=target)

    # scopes -----------------------------------------------------------------------------
    def _children(self, scope: ET.Element, base_dir: Path, where: str) -> dict[str, _Child]:
        out: dict[str, _Child] = {}
        for el in scope:
            tag = el.tag
            if tag == "include":
                src = self._include(el, base_dir, where)
                if src is None:
                    continue
                pose_el = el.find("pose")
                if pose_el is None:  # the model file's own pose applies
                    pose_el = src.elem.find("pose")
                pose, rel = _pose(pose_el, f"{where}::{src.name}")
                pf = el.find("placement_frame")
                placement = (pf.text or "").strip() if pf is not None else None
                if not placement:
                    placement = src.elem.get("placement_frame") or None
                src.name = self._unique(out, src.name, where)
                out[src.name] = _Child("model", el, pose, rel, "", src, placement)
            elif tag == "model":
                name = self._unique(out, el.get("name", ""), where)
                pose, rel = _pose(el.find("pose"), f"{where}::{name}")
                src = _ModelSource(elem=el, base_dir=base_dir, name=name, file=Path(where))
                out[name] = _Child("model", el, pose, rel, "", src,
                                   el.get("placement_frame") or None)
            elif tag in ("link", "frame", "joint"):
                name = self._unique(out, el.get("name", ""), where)
                pose, rel = _pose(el.find("pose"), f"{where}::{name}")
                default = ""
                if tag == "frame":
                    default = el.get("attached_to", "") or ""
                elif tag == "joint":
                    child = el.find("child")
                    default = (child.text or "").strip() if child is not None else ""
                out[name] = _Child(tag, el, pose, rel, default)
        return out

    def _unique(self, taken: dict[str, _Child], name: str, where: str) -> str:
        """``name``, or ``name_1``, ``name_2``... when the scope already has it.

        Real worlds repeat names (PX4's warehouse has two pairs of pallets with one name
        each); the SDF author meant both objects, and a map that dropped one would be unsafe.
        """
        if name not in taken:
            return name
        n = 1
        while f"{name}_{n}" in taken:
            n += 1
        self.renamed.append(f"{where + '::' if where else ''}{name} -> {name}_{n}")
        return f"{name}_{n}"

    def _frame(self, children: dict[str, _Child], name: str, where: str,
               root_names: tuple[str, ...], stack: tuple[str, ...] = ()) -> np.ndarray:
        """Transform scope frame <- frame ``name``."""
        if name in ("",) + root_names:
            return np.eye(4)
        if name in stack:
            chain = " -> ".join(stack + (name,))
            raise WorldError(f"{where}: pose relative_to cycle through {chain}")
        head, sep, rest = name.partition("::")
        child = children.get(head)
        if child is None:
            raise WorldError(f"{where}: unknown frame {name!r} in relative_to / attached_to")
        target = child.relative_to if child.relative_to is not None else child.default_to
        parent = self._frame(children, target, where, root_names, stack + (name,))
        t = parent @ child.pose
        if child.kind == "model" and child.placement:
            t = t @ np.linalg.inv(self._model_frame(child, child.placement, where))
        if sep:
            if child.model is None:
                raise WorldError(f"{where}: {head!r} is not a model, cannot resolve {name!r}")
            t = t @ self._model_frame(child, rest, where)
        return t

    def _model_frame(self, child: _Child, name: str, where: str) -> np.ndarray:
        assert child.model is not None
        src = child.model
        inner = self._children(src.elem, src.base_dir, f"{where}::{src.name}")
        return self._frame(inner, name, f"{where}::{src.name}", ("__model__",))

    # walking ----------------------------------------------------------------------------
    def scope(self, elem: ET.Element, t_world: np.ndarray, base_dir: Path, where: str,
              root_names: tuple[str, ...], depth: int) -> int:
        """Collect the shapes of a world or model scope; returns how many were added."""
        if depth > _MAX_DEPTH:
            raise WorldError(f"{where}: models nested more than {_MAX_DEPTH} deep "
                             "(an include cycle?)")
        children = self._children(elem, base_dir, where)
        if elem.tag == "world":
            self._world_extras(elem, children)
        added = 0
        for name, child in children.items():
            if child.kind == "link":
                t_link = t_world @ self._frame(children, name, where, root_names)
                for coll in child.elem.findall("collision"):
                    cname = coll.get("name", "collision")
                    cwhere = f"{where}::{name}::{cname}"
                    pose, rel = _pose(coll.find("pose"), cwhere)
                    if rel is None or rel == name:
                        t_coll = t_link @ pose
                    else:
                        t_coll = t_world @ self._frame(children, rel, where, root_names) @ pose
                    added += self._geometry(coll.find("geometry"), t_coll, cwhere, base_dir)
            elif child.kind == "model":
                assert child.model is not None
                src = child.model
                t_model = t_world @ self._frame(children, name, where, root_names)
                sub = f"{where}::{src.name}" if where else src.name
                n = self.scope(src.elem, t_model, src.base_dir, sub, ("__model__",), depth + 1)
                if n == 0 and depth == 0:
                    self.no_collision.append(src.name)
                added += n
        return added

    def _world_extras(self, world: ET.Element, children: dict[str, _Child]) -> None:
        """Apply a saved world's ``<state>`` model poses (as Gazebo does when it loads one);
        report what is not converted (``<population>``, ``<actor>``)."""
        for state in world.findall("state"):
            for ms in state.findall("model"):
                child = children.get(ms.get("name", ""))
                pose_el = ms.find("pose")
                if child is None or child.kind != "model" or pose_el is None:
                    continue
                child.pose, _ = _pose(pose_el, f"<state> of {ms.get('name')}")
                child.relative_to = None  # state poses are in the world frame
                child.placement = None
                if ms.find("link") is not None:
                    self.notices.append(f"<state> link poses of {ms.get('name')!r} ignored "
                                        "(the model's own link poses are used)")
        for pop in world.findall("population"):
            names = ", ".join(m.get("name", "?") for m in pop.iter("model")) or "?"
            self.notices.append(f"<population> {pop.get('name', '')!r} not supported: "
                                f"model {names} skipped")
        for actor in world.findall("actor"):
            self.notices.append(f"<actor> {actor.get('name', '')!r} skipped (animated)")

    def _geometry(self, geom: ET.Element | None, t: np.ndarray, where: str,
                  base_dir: Path) -> int:
        if geom is None or len(geom) == 0:
            self.notices.append(f"{where}: collision without geometry, skipped")
            return 0
        kind_el = next((g for g in geom if g.tag in _KNOWN), None)
        if kind_el is None:
            tags = ", ".join(g.tag for g in geom)
            what = "unsupported" if any(g.tag in _UNSUPPORTED for g in geom) else "unknown"
            self.notices.append(f"{where}: {what} geometry {tags}, skipped")
            return 0
        kind = kind_el.tag
        if kind == "empty":
            return 0
        if kind == "box":
            size = _positive(_floats(kind_el.find("size"), 3, f"{where} box size", (1, 1, 1)),
                             f"{where}: box size")
            shape: Shape = Box(pose=t, source=where, size=size)
        elif kind == "sphere":
            r = _positive(_floats(kind_el.find("radius"), 1, f"{where} sphere radius", (1,)),
                          f"{where}: sphere radius")
            shape = Sphere(pose=t, source=where, radius=float(r[0]))
        elif kind in ("cylinder", "capsule"):
            r = _positive(_floats(kind_el.find("radius"), 1, f"{where} {kind} radius", (1,)),
                          f"{where}: {kind} radius")
            ln = _floats(kind_el.find("length"), 1, f"{where} {kind} length", (1,))
            if kind == "cylinder":
                _positive(ln, f"{where}: cylinder length")
                shape = Cylinder(pose=t, source=where, radius=float(r[0]), length=float(ln[0]))
            else:
                if ln[0] < 0:
                    raise WorldError(f"{where}: capsule length must be >= 0, got {ln[0]:g}")
                shape = Capsule(pose=t, source=where, radius=float(r[0]), length=float(ln[0]))
        elif kind == "ellipsoid":
            radii = _positive(_floats(kind_el.find("radii"), 3, f"{where} ellipsoid radii",
                                      (1, 1, 1)), f"{where}: ellipsoid radii")
            shape = Ellipsoid(pose=t, source=where, radii=radii)
        elif kind == "plane":
            normal = _floats(kind_el.find("normal"), 3, f"{where} plane normal", (0, 0, 1))
            size = _positive(_floats(kind_el.find("size"), 2, f"{where} plane size", (1, 1)),
                             f"{where}: plane size")
            nn = np.linalg.norm(normal)
            if nn == 0:
                raise WorldError(f"{where}: plane normal must not be zero")
            shape = Plane(pose=t @ pose_matrix((0, 0, 0), _frame_with_z(normal / nn)),
                          source=where, size=size)
        elif kind == "polyline":
            shape = self._polyline(geom.findall("polyline"), t, where)
        elif kind == "heightmap":
            shape = self._heightmap(kind_el, t, where, base_dir)
        else:  # mesh
            shape = self._mesh(kind_el, t, where, base_dir)
        self.shapes.append(shape)
        return 1

    def _polyline(self, elems: list[ET.Element], t: np.ndarray, where: str) -> Mesh:
        """The prism of all ``<polyline>`` loops, extruded by the first one's ``<height>``."""
        loops = []
        heights = []
        for n, el in enumerate(elems, 1):
            pts = [_floats(p, 2, f"{where} polyline {n} point", (0, 0))
                   for p in el.findall("point")]
            loops.append(np.array(pts, dtype=np.float64).reshape(-1, 2))
            heights.append(float(_floats(el.find("height"), 1, f"{where} polyline {n} height",
                                         (1.0,))[0]))
        height = heights[0]
        if height <= 0:
            raise WorldError(f"{where}: polyline height must be > 0, got {height:g}")
        if any(h != height for h in heights[1:]):
            self.notices.append(f"{where}: polyline heights differ; all extruded by the first's "
                                f"{height:g} m, as Gazebo does")
        local_v, faces = extrude_loops(prepare_loops(loops, where), height)
        v = local_v @ t[:3, :3].T + t[:3, 3]
        part, watertight = mesh_parts(faces, len(v))
        return Mesh(pose=t, source=where, vertices=np.ascontiguousarray(v), faces=faces,
                    part=part, watertight=watertight)

    def _heightmap(self, el: ET.Element, t: np.ndarray, where: str, base_dir: Path) -> Heightmap:
        """The terrain where Gazebo classic's ODE puts its collision: on the world origin."""
        uri = (el.findtext("uri") or "").strip()
        if not uri or uri == "__default__":
            raise WorldError(f"{where}: heightmap without <uri>")
        size = _floats(el.find("size"), 3, f"{where} heightmap size", (1, 1, 1))
        if size[0] <= 0 or size[1] <= 0:
            raise WorldError(f"{where}: heightmap size x and y must be > 0, got "
                             f"{' '.join(f'{v:g}' for v in size)}")
        if size[2] < 0:
            raise WorldError(f"{where}: heightmap size z must be >= 0, got {size[2]:g} "
                             "(Gazebo's inverted terrain for a negative z is not supported)")
        pos = _floats(el.find("pos"), 3, f"{where} heightmap pos", (0, 0, 0))
        path = self.resolver.resolve(uri, base_dir=base_dir, referrer=where)
        img = read_heightmap_image(path, referrer=f"{where}, {uri}")
        ignored = []
        if not np.allclose(t, np.eye(4), rtol=0.0, atol=1e-12):
            ignored.append("its model/link/collision pose (gazebo-classic#2167)")
        if pos[0] != 0 or pos[1] != 0:
            ignored.append(f"<pos> x y {pos[0]:g} {pos[1]:g}, which moves only the visual "
                           "(gazebo-classic#2996)")
        if ignored:
            self.notices.append(f"{where}: heightmap collision kept centred on the world origin "
                                f"as Gazebo classic's physics keeps it, ignoring "
                                f"{' and '.join(ignored)}")
        if img.colour:
            self.notices.append(f"{where}: heightmap {path.name} is in colour; heights from its "
                                "blue channel, which Gazebo classic reads on x86")
        if img.palette:
            self.notices.append(f"{where}: heightmap {path.name} has a palette; heights from "
                                "its palette indices, as Gazebo reads them")
        if el.find("sampling") is not None:
            self.notices.append(f"{where}: heightmap <sampling> ignored (Gazebo classic samples "
                                "each pixel twice)")
        heights = terrain_heights(img, float(size[2])) + pos[2]
        return Heightmap(pose=pose_matrix((0.0, 0.0, pos[2])), source=where, heights=heights,
                         size=size[:2].copy(), base=float(pos[2]) - ODE_THICKNESS)

    def _mesh(self, el: ET.Element, t: np.ndarray, where: str, base_dir: Path) -> Mesh:
        uri = (el.findtext("uri") or "").strip()
        if not uri:
            raise WorldError(f"{where}: mesh without <uri>")
        path = self.resolver.resolve(uri, base_dir=base_dir, referrer=where)
        scale = _floats(el.find("scale"), 3, f"{where} mesh scale", (1, 1, 1))
        if np.any(scale <= 0):
            raise WorldError(f"{where}: mesh scale must be > 0, got "
                             f"{' '.join(f'{v:g}' for v in scale)}")
        sub = el.find("submesh")
        sub_name, center = None, False
        if sub is not None:
            n_el = sub.find("name")
            sub_name = (n_el.text or "").strip() if n_el is not None else None
            c_el = sub.find("center")
            center = c_el is not None and (c_el.text or "").strip().lower() in ("true", "1")
        data = load_mesh(path, submesh=sub_name or None, center=center,
                         referrer=f"{where}, {uri}")
        v = (data.vertices * scale) @ t[:3, :3].T + t[:3, 3]
        return Mesh(pose=t, source=where, vertices=np.ascontiguousarray(v), faces=data.faces,
                    part=data.part, watertight=data.watertight)


def _frame_with_z(n: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is the unit vector ``n`` (identity for +z)."""
    if np.allclose(n, (0, 0, 1)):
        return np.eye(3)
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return np.stack([x, y, n], axis=1)


def read_world(path: str | os.PathLike[str], *, model_paths: Iterable[str | os.PathLike[str]] = (),
               env: Mapping[str, str] | None = None) -> World:
    """Read the collision geometry of an SDF world (or a single model file).

    Parameters
    ----------
    path : ``.world`` or ``.sdf`` file.
    model_paths : folders searched first for ``model://`` URIs (then ``GAZEBO_MODEL_PATH``,
        ``SDF_PATH``).
    env : environment for those variables (default ``os.environ``).

    Raises
    ------
    WorldError
        Malformed XML, bad sizes or scales, missing or unreadable meshes, no collision geometry.
    ModelNotFoundError
        A ``model://`` name in none of the searched folders.
    """
    p = Path(path)
    if not p.is_file():
        raise WorldError(f"world file not found: {p}")
    reader = _Reader(ModelResolver(model_paths, env=env))
    root = reader._root(p)
    if root.tag != "sdf":
        raise WorldError(f"{p}: not an SDF file (root element <{root.tag}>, expected <sdf>)")
    world = root.find("world")
    models: list[str] = []
    if world is not None:
        name = world.get("name", p.stem)
        reader.scope(world, np.eye(4), p.parent, "", ("world",), 0)
        models = sorted({s.source.split("::")[0] for s in reader.shapes})
    else:
        model = root.find("model")
        if model is None:
            raise WorldError(f"{p}: no <world> or <model> in the file")
        name = model.get("name", p.stem)
        t, _rel = _pose(model.find("pose"), name)
        reader.scope(model, t, p.parent, name, ("__model__",), 1)
        models = [name] if reader.shapes else []
    notices = list(reader.notices)
    if reader.no_collision:
        notices.insert(0, f"{len(reader.no_collision)} model(s) without collision geometry "
                          f"skipped: {', '.join(reader.no_collision)}")
    if reader.renamed:
        renamed = sorted(set(reader.renamed))
        notices.append(f"duplicate names kept apart by renaming: {', '.join(renamed)}")
    if not reader.shapes:
        raise WorldError(f"{p}: the world has no collision geometry"
                         + (f" ({'; '.join(notices)})" if notices else ""))
    return World(path=p, name=name, shapes=tuple(reader.shapes), models=tuple(models),
                 notices=tuple(notices))
