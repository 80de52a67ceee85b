"""Graspable objects: primitives, URDF and mesh files, the training and transfer sets.

An :class:`ObjectSpec` says what to load (a primitive, a URDF or a mesh), its mass and
friction, and optionally a static three-post pedestal under it. The six training objects
(paper Fig. 3) are designed so that each is grasped by its own grasp type only, at the one
physics setting of :class:`~hgrasp_torch.sim.config.PhysicsConfig`:

========  ==========================================  =====================================
name      object                                       why only its own type holds it
========  ==========================================  =====================================
P1, P2    standing cylinders r 1.25 cm, h 4 / 5 cm,   too short for the side wrap (the palm
          40 / 50 g, mu 1.0                            would hit the table); power's palm
                                                       presses them without wrapping
M1, M2    standing cylinders r 1.5 cm, h 12 / 15 cm,  heavy and slippery: a pinch cannot
          700 / 800 g, mu 0.5                          hold them; too thin for the power
                                                       wrap, which tips them over
W1, W2    spheres r 3.5 / 3.75 cm, 650 g, mu 0.8, on  the power wrap cages them below the
          a static three-post pedestal (posts r 4 mm,  equator; a pinch or a side wrap holds
          4 cm tall, on a 2.2 cm ring)                 only by friction and lets them slip
========  ==========================================  =====================================

Friction values are the object's; Bullet multiplies them with the hand's and the table's
(both 1.0), so an object's friction acts against hand and table alike.

The ten transfer objects (paper Table 1) are different shapes and sizes: boxes, cylinders,
spheres, a flat box and two ``pybullet_data`` meshes (duck, mug).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import AssetError, ConfigError

__all__ = [
    "ObjectSpec",
    "PedestalSpec",
    "TRAINING_OBJECTS",
    "TRANSFER_OBJECTS",
    "ALL_OBJECTS",
    "training_objects",
    "get_object",
]

_SHAPES = ("box", "cylinder", "sphere", "capsule", "urdf", "mesh")


@dataclass(frozen=True)
class PedestalSpec:
    """A static three-post pedestal an object rests on (posts on a ring around its centre).

    Attributes:
        post_radius: radius of each post (m).
        post_height: height of each post (m).
        ring_radius: distance of the posts' axes from the object's centre (m).
    """

    post_radius: float = 0.004
    post_height: float = 0.04
    ring_radius: float = 0.022


@dataclass(frozen=True)
class ObjectSpec:
    """What to load as the object of a trial.

    Attributes:
        name: unique name.
        shape: ``box``, ``cylinder``, ``sphere``, ``capsule``, ``urdf`` or ``mesh``.
        size: primitive dimensions: box ``(hx, hy, hz)`` half extents; cylinder and capsule
            ``(radius, height)`` (capsule height between the hemisphere centres); sphere
            ``(radius,)``; empty for files.
        mass: kg (a URDF's own masses are kept when ``None``).
        friction: lateral friction (``None`` keeps a URDF's own).
        spinning_friction: spinning friction.
        path: URDF or mesh file for ``urdf`` / ``mesh`` shapes.
        scale: uniform scale of a file's geometry.
        pedestal: a static pedestal under the object, or ``None``.
        lying: a cylinder or capsule lies on its side (axis along the object's x) instead of
            standing.
        grasp_type: the type the object is designed for (training objects), else ``None``.
        color: RGBA used in GUI and camera images.
    """

    name: str
    shape: str
    size: tuple[float, ...] = ()
    mass: float | None = 0.1
    friction: float | None = 1.0
    spinning_friction: float = 0.005
    path: Path | None = None
    scale: float = 1.0
    pedestal: PedestalSpec | None = None
    lying: bool = False
    grasp_type: GraspType | None = None
    color: tuple[float, float, float, float] = (0.85, 0.45, 0.2, 1.0)

    def __post_init__(self) -> None:
        if self.shape not in _SHAPES:
            raise ConfigError(
                f"object {self.name!r}: shape must be one of {_SHAPES}, got {self.shape!r}"
            )
        need = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}
        if self.shape in need:
            if len(self.size) != need[self.shape] or not all(
                math.isfinite(s) and s > 0 for s in self.size
            ):
                raise ConfigError(
                    f"object {self.name!r}: a {self.shape} needs {need[self.shape]} positive "
                    f"sizes, got {self.size!r}"
                )
        else:
            if self.path is None:
                raise ConfigError(f"object {self.name!r}: shape {self.shape!r} needs a path")
            if not Path(self.path).is_file():
                raise AssetError(
                    f"object {self.name!r}: {self.shape} file {self.path} does not exist; give "
                    f"an existing file"
                )
        if self.mass is not None and not (math.isfinite(self.mass) and self.mass > 0):
            raise ConfigError(f"object {self.name!r}: mass must be > 0, got {self.mass}")
        if self.friction is not None and not (math.isfinite(self.friction) and self.friction >= 0):
            raise ConfigError(f"object {self.name!r}: friction must be >= 0, got {self.friction}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"object {self.name!r}: scale must be > 0, got {self.scale}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        name: str | None = None,
        *,
        scale: float = 1.0,
        mass: float | None = None,
        friction: float | None = None,
        **kwargs: Any,
    ) -> ObjectSpec:
        """An object loaded from a URDF file (its own masses and friction unless given).

        Raises:
            AssetError: the file does not exist.
        """
        p = Path(path).expanduser()
        if not p.is_file():
            raise AssetError(f"object URDF {p} does not exist; give an existing .urdf file")
        return cls(name or p.stem, "urdf", (), mass, friction, path=p.resolve(), scale=scale,
                   **kwargs)

    @classmethod
    def from_mesh(
        cls,
        path: str | Path,
        mass: float,
        name: str | None = None,
        *,
        scale: float = 1.0,
        friction: float = 1.0,
        **kwargs: Any,
    ) -> ObjectSpec:
        """An object whose visual and collision shape is a mesh file (``.obj``; PyBullet uses
        its convex hull for collisions of a moving body).

        Raises:
            AssetError: the file does not exist.
        """
        p = Path(path).expanduser()
        if not p.is_file():
            raise AssetError(f"object mesh {p} does not exist; give an existing .obj file")
        return cls(name or p.stem, "mesh", (), mass, friction, path=p.resolve(), scale=scale,
                   **kwargs)

    def with_(self, **changes: Any) -> ObjectSpec:
        """A copy with some fields changed."""
        return replace(self, **changes)

    # ------------------------------------------------------------------ geometry
    @property
    def is_primitive(self) -> bool:
        return self.shape in ("box", "cylinder", "sphere", "capsule")

    def local_half_extents(self) -> np.ndarray:
        """``3`` half extents of the object's axis-aligned box in its own frame (primitives)."""
        s = self.size
        if self.shape == "box":
            he = np.array(s)
        elif self.shape == "sphere":
            he = np.full(3, s[0])
        elif self.shape == "cylinder":
            he = np.array([s[0], s[0], s[1] / 2])
        elif self.shape == "capsule":
            he = np.array([s[0], s[0], s[1] / 2 + s[0]])
        else:
            raise ConfigError(f"object {self.name!r}: half extents are known for primitives only")
        if self.lying:
            he = he[[2, 1, 0]]
        return he

    def signed_distance(self, points_local: np.ndarray) -> np.ndarray:
        """Signed distance of points (object frame) to the primitive (negative inside).

        Args:
            points_local: ``n x 3`` points in the object's frame (centre of the primitive).

        Returns:
            ``n`` signed distances (m).
        """
        p = np.asarray(points_local, dtype=np.float64).reshape(-1, 3)
        if self.lying:  # rotate the lying axis (x) back onto z
            p = p[:, [2, 1, 0]]
        s = self.size
        if self.shape == "sphere":
            return np.linalg.norm(p, axis=1) - s[0]
        if self.shape == "box":
            q = np.abs(p) - np.array(s)
            return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        if self.shape == "cylinder":
            r, h = s
            d = np.stack([np.linalg.norm(p[:, :2], axis=1) - r, np.abs(p[:, 2]) - h / 2], 1)
            return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)
        if self.shape == "capsule":
            r, h = s
            z = np.clip(p[:, 2], -h / 2, h / 2)
            seg = np.stack([np.zeros_like(z), np.zeros_like(z), z], 1)
            return np.linalg.norm(p - seg, axis=1) - r
        raise ConfigError(f"object {self.name!r}: distances are known for primitives only")

    def surface_distance(self, points_local: np.ndarray) -> np.ndarray:
        """Unsigned distance of points (object frame) to the primitive's surface: ``n``."""
        return np.abs(self.signed_distance(points_local))


def _pb_data(rel: str) -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / rel


_PED = PedestalSpec()
_P, _M, _W = GraspType.PRECISION, GraspType.MEDIUM_WRAP, GraspType.POWER

#: The six training objects, two per grasp type (paper Fig. 3); see the module docstring.
TRAINING_OBJECTS: tuple[ObjectSpec, ...] = (
    ObjectSpec("P1", "cylinder", (0.0125, 0.04), 0.04, 1.0, grasp_type=_P,
               color=(0.9, 0.3, 0.3, 1)),
    ObjectSpec("P2", "cylinder", (0.0125, 0.05), 0.05, 1.0, grasp_type=_P,
               color=(0.9, 0.5, 0.3, 1)),
    ObjectSpec("M1", "cylinder", (0.015, 0.12), 0.7, 0.5, grasp_type=_M, color=(0.3, 0.6, 0.9, 1)),
    ObjectSpec("M2", "cylinder", (0.015, 0.15), 0.8, 0.5, grasp_type=_M, color=(0.3, 0.4, 0.9, 1)),
    ObjectSpec("W1", "sphere", (0.035,), 0.65, 0.8, pedestal=_PED, grasp_type=_W,
               color=(0.3, 0.8, 0.4, 1)),
    ObjectSpec("W2", "sphere", (0.0375,), 0.65, 0.8, pedestal=_PED, grasp_type=_W,
               color=(0.2, 0.7, 0.5, 1)),
)


def _transfer() -> tuple[ObjectSpec, ...]:
    gray = (0.6, 0.6, 0.65, 1.0)
    objs = [
        ObjectSpec("T_box_small", "box", (0.012, 0.012, 0.022), 0.045, 1.0, color=gray),
        ObjectSpec("T_cyl_thin", "cylinder", (0.011, 0.045), 0.04, 1.0, color=gray),
        ObjectSpec("T_cyl_short_wide", "cylinder", (0.014, 0.035), 0.05, 1.0, color=gray),
        ObjectSpec("T_rod", "cylinder", (0.014, 0.13), 0.7, 0.5, color=gray),
        ObjectSpec("T_rod_thick", "cylinder", (0.017, 0.14), 0.8, 0.5, color=gray),
        ObjectSpec("T_ball_small", "sphere", (0.033,), 0.6, 0.8, pedestal=_PED, color=gray),
        ObjectSpec("T_ball_large", "sphere", (0.04,), 0.7, 0.8, pedestal=_PED, color=gray),
        ObjectSpec("T_box_flat", "box", (0.03, 0.02, 0.015), 0.15, 0.8, color=gray),
    ]
    for name, rel, kw in (
        ("T_duck", "duck_vhacd.urdf", {"mass": 0.1, "friction": 1.0}),
        ("T_mug", "objects/mug.urdf", {"mass": 0.3, "friction": 1.0, "scale": 0.8}),
    ):
        path = _pb_data(rel)
        if path.is_file():
            objs.append(ObjectSpec.from_urdf(path, name, color=gray, **kw))
    return tuple(objs)


#: Ten unseen objects for transfer (paper Table 1).
TRANSFER_OBJECTS: tuple[ObjectSpec, ...] = _transfer()

ALL_OBJECTS: dict[str, ObjectSpec] = {o.name: o for o in TRAINING_OBJECTS + TRANSFER_OBJECTS}


def training_objects(grasp_type: GraspType | int | str | None = None) -> tuple[ObjectSpec, ...]:
    """The training objects, all or those designed for one grasp type."""
    if grasp_type is None:
        return TRAINING_OBJECTS
    g = GraspType.parse(grasp_type)
    return tuple(o for o in TRAINING_OBJECTS if o.grasp_type is g)


def get_object(name: str) -> ObjectSpec:
    """Looks an object up by name in the built-in sets.

    Raises:
        ConfigError: unknown name.
    """
    try:
        return ALL_OBJECTS[name]
    except KeyError:
        raise ConfigError(f"unknown object {name!r}; known: {sorted(ALL_OBJECTS)}") from None


_ = field  # keep dataclasses.field importable for subclasses
