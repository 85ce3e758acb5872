"""Gazebo worlds to occupancy maps: SDF reading, model lookup, meshes, voxelisation.

>>> from octopilot.world import world_to_map, read_world  # doctest: +SKIP
"""

from __future__ import annotations

from .convert import Conversion, convert_world, scene_bounds, world_to_map
from .geometry import Box, Capsule, Cylinder, Ellipsoid, Mesh, Plane, Shape, Sphere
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
]
