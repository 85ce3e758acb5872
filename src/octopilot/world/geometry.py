"""Rigid poses and the collision shapes of a world, all in the world frame.

A pose is a ``(4, 4)`` homogeneous transform. SDF writes a pose as ``x y z roll pitch yaw``
with the rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed axes X, then Y, then Z; SDFormat
specification, "pose" element); chains compose left to right, world first.

Every shape keeps the model / link / collision names it came from so notices and errors can
point at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "rpy_matrix",
    "quat_matrix",
    "pose_matrix",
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


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix of SDF roll-pitch-yaw: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Examples
    --------
    >>> np.round(rpy_matrix(0, 0, np.pi / 2) @ [1, 0, 0], 12).tolist()
    [0.0, 1.0, 0.0]
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation matrix of a quaternion given as ``x y z w`` (SDF 1.9 ``quat_xyzw``)."""
    q = np.array([x, y, z, w], dtype=np.float64)
    n = np.linalg.norm(q)
    if n == 0:
        raise ValueError("zero quaternion")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(xyz: object = (0.0, 0.0, 0.0), rotation: np.ndarray | None = None) -> np.ndarray:
    """A ``(4, 4)`` transform from a translation and a ``(3, 3)`` rotation."""
    t = np.eye(4)
    t[:3, 3] = np.asarray(xyz, dtype=np.float64)
    if rotation is not None:
        t[:3, :3] = rotation
    return t


@dataclass(frozen=True, eq=False)
class Shape:
    """A collision shape placed in the world.

    Attributes
    ----------
    pose : (4, 4) float, world <- shape frame.
    source : str, ``model::link::collision`` it came from.
    """

    pose: np.ndarray
    source: str

    kind = "shape"

    @property
    def center(self) -> np.ndarray:
        return self.pose[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        return self.pose[:3, :3]

    def local_half_extents(self) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def aabb(self) -> np.ndarray:
        """World axis-aligned bounding box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``."""
        ext = np.abs(self.rotation) @ self.local_half_extents()
        return np.stack([self.center - ext, self.center + ext])


@dataclass(frozen=True, eq=False)
class Box(Shape):
    """``size`` (3,) full edge lengths along the shape's x, y, z."""

    size: np.ndarray = field(default_factory=lambda: np.ones(3))
    kind = "box"

    def local_half_extents(self) -> np.ndarray:
        return np.asarray(self.size, float) / 2.0


@dataclass(frozen=True, eq=False)
class Sphere(Shape):
    radius: float = 1.0
    kind = "sphere"

    def local_half_extents(self) -> np.ndarray:
        return np.full(3, self.radius)

    def aabb(self) -> np.ndarray:
        return np.stack([self.center - self.radius, self.center + self.radius])


@dataclass(frozen=True, eq=False)
class Cylinder(Shape):
    """Axis along the shape's z; ``length`` is the full height."""

    radius: float = 1.0
    length: float = 1.0
    kind = "cylinder"

    def local_half_extents(self) -> np.ndarray:
        return np.array([self.radius, self.radius, self.length / 2.0])

    def aabb(self) -> np.ndarray:
        # exact: disc extent r * sqrt(1 - a_i^2) plus the half axis |a_i| h
        a = self.rotation[:, 2]
        ext = self.radius * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0)) + np.abs(a) * self.length / 2
        return np.stack([self.center - ext, self.center + ext])


@dataclass(frozen=True, eq=False)
class Capsule(Shape):
    """Cylinder of ``length`` capped by hemispheres of ``radius`` (axis along z)."""

    radius: float = 1.0
    length: float = 1.0
    kind = "capsule"

    def local_half_extents(self) -> np.ndarray:
        return np.array([self.radius, self.radius, self.length / 2.0 + self.radius])

    def aabb(self) -> np.ndarray:
        ext = np.abs(self.rotation[:, 2]) * self.length / 2.0 + self.radius
        return np.stack([self.center - ext, self.center + ext])


@dataclass(frozen=True, eq=False)
class Ellipsoid(Shape):
    radii: np.ndarray = field(default_factory=lambda: np.ones(3))
    kind = "ellipsoid"

    def local_half_extents(self) -> np.ndarray:
        return np.asarray(self.radii, float)

    def aabb(self) -> np.ndarray:
        # exact: support along world axis i is ||diag(radii) R[i, :]||
        ext = np.sqrt(((self.rotation * np.asarray(self.radii)[None, :]) ** 2).sum(axis=1))
        return np.stack([self.center - ext, self.center + ext])


@dataclass(frozen=True, eq=False)
class Plane(Shape):
    """An SDF plane: its frame's z is the normal, ``size`` (2,) its extent in x and y."""

    size: np.ndarray = field(default_factory=lambda: np.array([100.0, 100.0]))
    kind = "plane"

    def local_half_extents(self) -> np.ndarray:
        return np.array([self.size[0] / 2.0, self.size[1] / 2.0, 0.0])

    def slab(self, thickness: float) -> Box:
        """The floor slab under the plane: a box ``thickness`` deep whose top face is the plane."""
        below = self.pose @ pose_matrix((0.0, 0.0, -thickness / 2.0))
        return Box(pose=below, source=self.source,
                   size=np.array([self.size[0], self.size[1], thickness]))


@dataclass(frozen=True, eq=False)
class Mesh(Shape):
    """A triangle mesh; ``vertices`` are already in the world frame (``pose`` is kept for notes).

    Attributes
    ----------
    vertices : (n, 3) float64, world frame.
    faces : (m, 3) int64.
    part : (m,) int64, connected part of each face.
    watertight : (p,) bool, whether each part is a closed, consistently oriented surface.
    """

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    part: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    watertight: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    kind = "mesh"

    def aabb(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


@dataclass(frozen=True, eq=False)
class Heightmap(Shape):
    """A terrain: solid from ``base`` up to a surface given at the vertices of a square grid.

    The grid spans ``[-size[0]/2, size[0]/2] x [-size[1]/2, size[1]/2]`` in the world (Gazebo
    classic's physics keeps a heightmap's collision on the world origin: see
    :mod:`octopilot.world.heightmap`), row 0 at ``y = +size[1]/2`` and column 0 at
    ``x = -size[0]/2`` (the image's top-left corner). Each grid square is two triangles split
    along its diagonal from the (+x, +y) vertex to the (-x, -y) one, as ODE's heightfield.

    Attributes
    ----------
    heights : (n, n) float64, world z of the surface at the vertices.
    size : (2,) float64, extent along x and y.
    base : float, world z of the solid's bottom.
    """

    heights: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    size: np.ndarray = field(default_factory=lambda: np.ones(2))
    base: float = -1.0
    kind = "heightmap"

    def aabb(self) -> np.ndarray:
        hx, hy = np.asarray(self.size, float) / 2.0
        return np.array([[-hx, -hy, self.base], [hx, hy, float(self.heights.max())]])

    def surface_aabb(self) -> np.ndarray:
        """Box from the lowest to the highest point of the surface (what the bounds cover)."""
        box = self.aabb()
        box[0, 2] = float(self.heights.min())
        return box
