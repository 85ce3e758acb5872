"""World file -> :class:`~octopilot.occupancy.OccupancyMap` (and ``.bt`` / ``.npz`` file).

Every cell a collision solid overlaps is occupied, every other cell inside the bounds is free
(as ``binvox2bt --mark-free`` would make it), nothing outside the bounds is written.

Bounds default to the extent of the scene plus ``margin``. Ground-like shapes do not stretch
that extent: planes, and thin boxes whose footprint covers the whole rest of the scene (such
as PX4's 200 m ``asphalt_plane``); they are still voxelised where they meet the bounds. A
heightmap counts with its footprint and the height range of its surface: the solid Gazebo
keeps under the surface (1 m below ``pos.z``) is voxelised where it meets the bounds, so the
bottom layer under the terrain is solid rather than a free gap beneath the ground.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._validate import as_bounds
from ..errors import InputError, WorldError
from ..occupancy import FREE, OCCUPIED, OccupancyMap
from .geometry import Box, Heightmap, Mesh, Plane, Shape
from .sdf import World, read_world
from .voxelize import voxelize_shape

__all__ = ["Conversion", "scene_bounds", "world_to_map", "convert_world"]


@dataclass(frozen=True, eq=False)
class Conversion:
    """The result of voxelising a world.

    Attributes
    ----------
    map : the occupancy map (FREE / OCCUPIED cells over ``map.bounds``).
    world : what was read.
    models : number of top-level models whose shapes were voxelised.
    shapes : number of shapes voxelised.
    occupied : number of occupied cells.
    seconds : wall time of reading plus voxelising (not writing).
    notices : what was skipped or approximated, one line each.
    """

    map: OccupancyMap
    world: World
    models: int
    shapes: int
    occupied: int
    seconds: float
    notices: tuple[str, ...]

    def summary(self, output: str | os.PathLike[str] | None = None,
                total_seconds: float | None = None) -> str:
        """One line: models, shapes, occupied cells, grid, time."""
        m = self.map
        shape = "x".join(str(s) for s in m.shape)
        secs = self.seconds if total_seconds is None else total_seconds
        dest = f" -> {output}" if output is not None else ""
        return (f"{self.world.path.name}: {self.models} models, {self.shapes} shapes, "
                f"{self.occupied} occupied cells of {int(np.prod(m.shape))} "
                f"({shape} at {m.resolution:g} m), {secs:.2f} s{dest}")


def _ground_like(shapes: list[Shape]) -> list[bool]:
    """Which shapes are ground: planes, or thin boxes covering everything else's footprint."""
    flags = [isinstance(s, Plane) for s in shapes]
    boxes = [i for i, s in enumerate(shapes) if isinstance(s, Box) and not flags[i]]
    if sum(not f for f in flags) < 2:
        return flags
    for i in boxes:
        lo, hi = shapes[i].aabb()
        thick = hi[2] - lo[2]
        if thick * 10 > min(hi[0] - lo[0], hi[1] - lo[1]):
            continue
        others = [_extent(s) for j, s in enumerate(shapes) if j != i and not flags[j]]
        if not others:
            continue
        olo = np.min([a[0] for a in others], axis=0)
        ohi = np.max([a[1] for a in others], axis=0)
        if np.all(lo[:2] <= olo[:2]) and np.all(hi[:2] >= ohi[:2]):
            flags[i] = True
    return flags


MAX_CELLS = 400_000_000
"""Largest grid converted (a byte per cell, about three copies while writing a ``.bt``)."""


def _grid(bounds: np.ndarray, res: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """First key and shape of the map grid over ``bounds``; refuses grids too big to hold."""
    # the map's own rule for snapping bounds to cells, so both agree on the grid
    okey, shape = OccupancyMap.grid_for(bounds, res)
    cells = float(np.prod(np.asarray(shape, dtype=float)))
    if cells > MAX_CELLS:
        ext = bounds[1] - bounds[0]
        raise InputError(
            f"a {ext[0]:g} x {ext[1]:g} x {ext[2]:g} m grid at {res:g} m has {cells:.3g} cells "
            f"(limit {MAX_CELLS:.3g}): use a coarser --resolution or smaller --bounds")
    return np.asarray(okey, dtype=np.int64), tuple(int(n) for n in shape)  # type: ignore


def _extent(shape: Shape) -> np.ndarray:
    """What a shape adds to the default bounds: its box, a terrain's surface only."""
    return shape.surface_aabb() if isinstance(shape, Heightmap) else shape.aabb()


def scene_bounds(shapes: Iterable[Shape], *, margin: float = 0.5) -> np.ndarray:
    """Extent of the non-ground shapes plus ``margin``: ``(2, 3)``.

    A :class:`~octopilot.world.geometry.Heightmap` counts from the lowest to the highest point
    of its surface, not down to the bottom of its solid.
    """
    shapes = list(shapes)
    ground = _ground_like(shapes)
    solid = [s for s, g in zip(shapes, ground, strict=True) if not g]
    if not solid:
        solid = [s for s in shapes if not isinstance(s, Plane)]
    if not solid:
        raise WorldError("the world has only ground planes: give --bounds to convert them")
    boxes = np.array([_extent(s) for s in solid])
    lo = boxes[:, 0].min(axis=0) - margin
    hi = boxes[:, 1].max(axis=0) + margin
    # ground shapes still count in z, so a floor slab stays inside the bounds
    for s, g in zip(shapes, ground, strict=True):
        if g and (not isinstance(s, Plane)):
            a = s.aabb()
            lo[2] = min(lo[2], a[0, 2])
            hi[2] = max(hi[2], a[1, 2])
    return np.stack([lo, hi])


def world_to_map(world: World | str | os.PathLike[str], *, resolution: float = 0.05,
                 bounds: object = None, margin: float = 0.5, ground: bool = False,
                 surface_only: bool = False,
                 model_paths: Iterable[str | os.PathLike[str]] = (),
                 env: Mapping[str, str] | None = None,
                 progress: bool = False) -> Conversion:
    """Voxelise a world's collision geometry into an occupancy map.

    Parameters
    ----------
    world : a :class:`World` or the path of a ``.world`` / ``.sdf`` file.
    resolution : metres per cell (the OctoMap resolution).
    bounds : 6 numbers ``xmin, xmax, ymin, ymax, zmin, zmax`` or ``(2, 3)``; default: the
        scene's extent plus ``margin``.
    ground : turn planes into a floor slab one cell thick under the plane.
    surface_only : hollow shells instead of filled solids (what binvox produces).
    model_paths, env : where ``model://`` URIs are looked up (see :func:`read_world`).
    progress : show a progress bar (tqdm, on stderr).

    Examples
    --------
    >>> import pathlib, tempfile
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "one.world"
    >>> _ = f.write_text('''<sdf version="1.6"><world name="w"><model name="m"><link name="l">
    ...   <collision name="c"><geometry><box><size>1 1 1</size></box></geometry></collision>
    ... </link></model></world></sdf>''')
    >>> c = world_to_map(f, resolution=0.25, margin=0.25)
    >>> c.occupied, c.map.shape
    (64, (6, 6, 6))
    """
    t0 = time.perf_counter()
    try:
        res = float(resolution)
    except (TypeError, ValueError) as exc:
        raise InputError(f"resolution must be a number, got {resolution!r}") from exc
    if not np.isfinite(res) or res <= 0:
        raise InputError(f"resolution must be > 0, got {res:g}")
    if not np.isfinite(margin) or margin < 0:
        raise InputError(f"margin must be >= 0, got {margin:g}")
    if not isinstance(world, World):
        world = read_world(world, model_paths=model_paths, env=env)
    notices = list(world.notices)
    shapes: list[Shape] = []
    planes = 0
    for s in world.shapes:
        if isinstance(s, Plane):
            if ground:
                shapes.append(s.slab(res))
            else:
                planes += 1
        else:
            shapes.append(s)
    if planes:
        notices.append(f"{planes} plane(s) skipped (use --ground for a floor slab)")
    if not shapes:
        raise WorldError(f"{world.path}: the world has no collision geometry besides "
                         "ground planes (use --ground to keep them as a floor)")
    b = scene_bounds(shapes, margin=margin) if bounds is None else as_bounds(bounds)
    okey, shape = _grid(b, res)
    occ = np.zeros(shape, dtype=np.uint8)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(shapes), unit="shape", desc="voxelising", leave=False)
    open_meshes = []
    try:
        for s in shapes:
            voxelize_shape(occ, okey, res, s, surface_only=surface_only)
            if isinstance(s, Mesh) and not surface_only and not np.all(s.watertight):
                open_meshes.append(s.source)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    if open_meshes:
        notices.append(f"{len(open_meshes)} mesh(es) not watertight, voxelised as surfaces "
                       f"where open: {', '.join(sorted(set(open_meshes)))}")
    # the voxeliser writes 1 where occupied and leaves 0 elsewhere: already the map's codes
    assert OCCUPIED == 1 and FREE == 0
    occupied = int(np.count_nonzero(occ))
    m = OccupancyMap(occ, resolution=res, origin_key=okey, bounds=b)
    models = len({s.source.split("::")[0] for s in shapes})
    return Conversion(map=m, world=world, models=models, shapes=len(shapes), occupied=occupied,
                      seconds=time.perf_counter() - t0, notices=tuple(notices))


def convert_world(world: str | os.PathLike[str], output: str | os.PathLike[str], **options
                  ) -> Conversion:
    """:func:`world_to_map`, then write the map to ``output`` (``.bt`` or ``.npz``)."""
    out = Path(output)
    if out.suffix.lower() not in (".bt", ".npz"):
        raise InputError(f"output must end in .bt or .npz, got {out.name!r}")
    if not out.parent.is_dir():
        raise InputError(f"output folder does not exist: {out.parent}")
    if out.is_dir():
        raise InputError(f"output {out} is a folder, not a file")
    conv = world_to_map(world, **options)
    try:
        conv.map.save(out)
    except OSError as exc:  # read-only folder, full disk: one line, not a traceback
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from exc
    return conv
