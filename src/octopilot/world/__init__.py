"""Gazebo worlds to occupancy maps: SDF reading, model lookup, meshes, terrain, voxelisation.

:func:`read_world` turns a ``.world`` into world-frame collision shapes, :func:`world_to_map`
voxelises them onto the OctoMap key grid (solids filled), :func:`convert_world` also writes the
``.bt`` / ``.npz``. Shapes can be voxelised on their own:

>>> import numpy as np
>>> from octopilot.world import Box, voxelize_shape
>>> from octopilot.world.geometry import pose_matrix, rpy_matrix
>>> occ = np.zeros((8, 8, 8), np.uint8)  # cells of 0.25 m from the origin: key 32768 on
>>> wall = Box(pose=pose_matrix((1, 1, 1), rpy_matrix(0, 0, np.pi / 4)), source="wall",
...            size=np.array([1.5, 0.1, 2.0]))
>>> voxelize_shape(occ, np.full(3, 32768), 0.25, wall)
128
"""

from __future__ import annotations

from .convert import Conversion, convert_world, scene_bounds, world_to_map
from .geometry import Box, Capsule, Cylinder, Ellipsoid, Heightmap, Mesh, Plane, Shape, Sphere
from .models import ModelResolver
from .sdf import World, read_world
from .voxelize import TOL, voxelize_shape

__all__ = [
    "World",
    "read_world",
    "ModelResolver",
    "Conversion",
    "world_to_map",
    "convert_world",
    "scene_bounds",
    "voxelize_shape",
    "TOL",
    "Shape",
    "Box",
    "Sphere",
    "Cylinder",
    "Capsule",
    "Ellipsoid",
    "Plane",
    "Mesh",
    "Heightmap",
]
