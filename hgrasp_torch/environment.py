"""The environment interface between the learner and whatever executes grasps.

The learner (``hgrasp_torch.learning``) talks only to an :class:`Environment`. The PyBullet
simulator (``hgrasp_torch.sim``) is one implementation; a real robot with a human judging
success is another, and must fit without touching the learner.

Conventions (the whole package follows them):

- World frame: z up, the table top at z = 0 unless a scene says otherwise. Metres, radians.
- Quaternions are (w, x, y, z) and normalised wherever they are produced.
- ``theta = [x_grasp (3), x_via (3), q_grasp (4)]`` (paper eq. 26): the grasp position of the
  hand's tool frame (the palm frame named in the robot description), the via point the tool
  frame passes on its way there, and the tool frame's orientation at the grasp; expressed in
  the **world frame** when handed to :meth:`Environment.execute`. Learners may express theta
  in a candidate-local frame and convert before execution.
- Finger names: ``thumb``, ``index``, ``middle``, ``ring``, ``little``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "THETA_DIM",
    "FINGERS",
    "GraspType",
    "Outcome",
    "Observation",
    "CameraImage",
    "ContactSet",
    "RolloutTrace",
    "RolloutResult",
    "Environment",
    "DemonstrationLike",
]

#: Length of theta = [x_grasp, x_via, q_grasp] (eq. 26).
THETA_DIM = 10

#: Canonical finger names, thumb first.
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")


class GraspType(enum.IntEnum):
    """The grasp types of the paper (after Feix's taxonomy); the value is the GP/policy index."""

    PRECISION = 0
    POWER = 1
    MEDIUM_WRAP = 2

    @classmethod
    def parse(cls, value: GraspType | int | str) -> GraspType:
        """Accepts a member, its integer value, or its name in any case (``"medium_wrap"``)."""
        if isinstance(value, GraspType):
            return value
        if isinstance(value, str):
            key = value.strip().upper().replace("-", "_").replace(" ", "_")
            if key in cls.__members__:
                return cls[key]
            raise ValueError(
                f"unknown grasp type {value!r}; expected one of "
                f"{[m.name.lower() for m in cls]}"
            )
        return cls(int(value))

    @property
    def label(self) -> str:
        """Lower-case name, e.g. ``"medium_wrap"``."""
        return self.name.lower()


class Outcome(str, enum.Enum):
    """How a rollout ended. Only ``SUCCESS`` counts as a successful grasp."""

    SUCCESS = "success"  # lifted, held and shaken without losing the object
    SLIPPED = "slipped"  # contact made, object lost (or sank) during lift, hold or shake
    NO_CONTACT = "no_contact"  # the hand closed without holding the object
    COLLISION = "collision"  # the approach hit the object, table or an obstacle
    UNREACHABLE = "unreachable"  # the trajectory could not be solved by IK
    PHYSICS_BLOWUP = "physics_blowup"  # non-finite or exploding physics state
    ERROR = "error"  # any other failure; ``RolloutResult.reason`` says what


class CameraImage(NamedTuple):
    """The camera's images of one observation (what the point cloud was computed from).

    Attributes:
        rgb: ``H x W x 3`` uint8 colour image.
        depth: ``H x W`` linear depth (m; the far plane where nothing was hit).
        mask: ``H x W`` bool, the object's pixels.
        window: ``(row0, row1, col0, col1)`` the pixels that were rendered (the object's
            bounding box when the camera renders only that; else the whole image).
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    window: tuple[int, int, int, int]


@dataclass(frozen=True)
class Observation:
    """What the robot sees before a trial.

    Attributes:
        points: ``n x 3`` float64 object point cloud in the world frame (partial view).
        normals: ``n x 3`` float64 unit normals pointing out of the object, or ``None``.
        camera_position: ``3`` camera origin in the world frame (to orient normals).
        object_name: name of the object in the scene (for bookkeeping; the learner must not
            use it to choose grasps).
        object_pose: ``7`` true object pose ``[x, y, z, qw, qx, qy, qz]`` if known (logging
            and evaluation only), else ``None``.
        obstacles: axis-aligned/oriented boxes known to the planner, each a ``10`` vector
            ``[cx, cy, cz, hx, hy, hz, qw, qx, qy, qz]`` (centre, half extents, orientation);
            shape ``k x 10``.
        own_grasp_type: the grasp type the object was designed for, when the environment
            knows one (the training objects), else ``None``. For reports and the
            ``diagnostic.own_type_given`` mode only: a learner must not use it to choose.
        image: the camera's images, when the environment renders them (for review: the
            learner uses the point cloud), else ``None``.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    camera_position: np.ndarray | None = None
    object_name: str = ""
    object_pose: np.ndarray | None = None
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 10)))
    own_grasp_type: GraspType | None = None
    image: CameraImage | None = None


@dataclass(frozen=True)
class ContactSet:
    """Hand-object contacts read at closure.

    Attributes:
        points: ``k x 3`` contact positions on the object, world frame.
        normals: ``k x 3`` unit contact normals pointing into the object.
        fingers: length-``k`` finger name of each contact (``"palm"`` for the palm).
        forces: ``k`` normal force magnitudes reported by the simulator (not physical units
            in PyBullet; informative only).
    """

    points: np.ndarray
    normals: np.ndarray
    fingers: tuple[str, ...]
    forces: np.ndarray

    def by_finger(self) -> Mapping[str, np.ndarray]:
        """Contact points grouped by finger name, each ``k_f x 3``."""
        out: dict[str, list[np.ndarray]] = {}
        for p, f in zip(self.points, self.fingers, strict=True):
            out.setdefault(f, []).append(p)
        return {f: np.asarray(ps).reshape(-1, 3) for f, ps in out.items()}


@dataclass(frozen=True)
class RolloutTrace:
    """Poses of the robot's links (and the object) over simulated time, for review.

    Attributes:
        times: ``T`` simulated seconds.
        link_names: ``L`` link names.
        positions: ``T x L x 3`` world positions.
        quaternions: ``T x L x 4`` world orientations (w, x, y, z).
        object_positions: ``T x 3``; object_quaternions: ``T x 4``.
    """

    times: np.ndarray
    link_names: tuple[str, ...]
    positions: np.ndarray
    quaternions: np.ndarray
    object_positions: np.ndarray
    object_quaternions: np.ndarray


@dataclass(frozen=True)
class RolloutResult:
    """The typed result of one grasp execution. Environments never raise for a bad grasp.

    Attributes:
        outcome: how it ended.
        ret: the return R (eq. 27, ``c1 * quality + c2 * force_closure`` for rigid objects in
            simulation; a human's binary judgement on a real robot).
        quality: the L1 (Ferrari-Canny) epsilon quality Q at closure (0 if not in force
            closure or unknown).
        force_closure: whether the closure contacts were in force closure.
        contacts: contacts at closure, or ``None`` when there were none or they are unknown.
        lift_height: how far the object rose (m) at the end of the rollout.
        reason: a human-readable explanation for any outcome other than success.
        timings: seconds spent per phase (e.g. ``plan``, ``physics``, ``quality``).
        trace: link poses over simulated time when requested, else ``None``.
        joint_path: ``T x J`` planned joint path (arm + hand) when available, else ``None``.
    """

    outcome: Outcome
    ret: float
    quality: float = 0.0
    force_closure: bool = False
    contacts: ContactSet | None = None
    lift_height: float = 0.0
    reason: str = ""
    timings: Mapping[str, float] = field(default_factory=dict)
    trace: RolloutTrace | None = None
    joint_path: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.SUCCESS


@runtime_checkable
class Environment(Protocol):
    """What the learner needs from a robot, simulated or real."""

    @property
    def grasp_types(self) -> Sequence[GraspType]:
        """The grasp types this robot can execute."""
        ...

    def reset(self, object_name: str | None = None, seed: int | None = None) -> Observation:
        """Place an object (named, or drawn from the environment's set) and observe it."""
        ...

    def observe(self) -> Observation:
        """Observe the current scene without changing it."""
        ...

    def execute(self, theta: np.ndarray, grasp_type: GraspType) -> RolloutResult:
        """Execute ``theta`` (world frame, ``10``) with ``grasp_type``; never raises for a
        failed grasp: the outcome says what happened."""
        ...


class DemonstrationLike(Protocol):
    """What the learner reads of one demonstration (``hgrasp_torch.sim.Demonstration`` is
    one): what the camera saw, the demonstrated theta (world frame), its grasp type and the
    executed rollout with its finger-labelled contacts."""

    @property
    def observation(self) -> Observation: ...

    @property
    def theta(self) -> np.ndarray: ...

    @property
    def grasp_type(self) -> GraspType | int | str: ...

    @property
    def result(self) -> RolloutResult: ...
