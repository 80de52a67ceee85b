"""A :class:`~hgrasp_torch.kinematics.RobotModel` in PyBullet: loading it, and mapping its
joints, links and base pose to PyBullet's.

The model's canonical joint order is PyBullet's for the combined URDF; these functions look
the indices up by name. PyBullet reports and sets a base by its centre of mass, not its
URDF frame (for the iiwa offset (-0.1, 0, 0.07), the Shadow forearm's (0, 0, 0.09)), and
its quaternions are (x, y, z, w): :func:`pybullet_base_com_pose` and
:func:`base_pose_from_pybullet` convert.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pybullet as p
import torch
from torch import Tensor

from hgrasp_torch.exceptions import KinematicsError, ShapeError
from hgrasp_torch.geometry import matrix_to_quat, pose_to_matrix
from hgrasp_torch.kinematics.model import RobotModel

__all__ = [
    "base_pose_from_pybullet",
    "load_in_pybullet",
    "pybullet_base_com_pose",
    "pybullet_joint_indices",
    "pybullet_link_indices",
]


def pybullet_base_com_pose(
    model: RobotModel, base_pose: Tensor | None = None
) -> tuple[list[float], list[float]]:
    """The root's centre-of-mass pose PyBullet uses for the base (xyz, xyzw quaternion).

    ``resetBasePositionAndOrientation``, ``getBasePositionAndOrientation`` and base
    constraints use the base's inertial frame, not its URDF frame. This returns the pose to
    give PyBullet so that the URDF frame lands on ``base_pose`` (``7``: ``[x, y, z, qw,
    qx, qy, qz]``, e.g. from :meth:`RobotModel.base_pose_for_tool`), or on the description's
    base.
    """
    if base_pose is None:
        base = model.base_transform
    else:
        bp = model.checked_tensor("base_pose", base_pose, 7)
        if bp.dim() != 1:
            raise ShapeError(f"base_pose: expected 7 values, got {tuple(bp.shape)}")
        base = pose_to_matrix(bp[:3], bp[3:])
    w = base @ model.root_inertial_transform()
    q = matrix_to_quat(w[:3, :3])
    return w[:3, 3].tolist(), [q[1].item(), q[2].item(), q[3].item(), q[0].item()]


def base_pose_from_pybullet(
    model: RobotModel, com_position: Sequence[float], com_orientation_xyzw: Sequence[float]
) -> Tensor:
    """Inverse of :func:`pybullet_base_com_pose`: PyBullet's base COM pose -> ``7`` root
    URDF-frame pose ``[x, y, z, qw, qx, qy, qz]`` (what :meth:`RobotModel.fk` takes as
    base_pose)."""
    x, y, z, w = (float(v) for v in com_orientation_xyzw)
    com = pose_to_matrix(
        torch.tensor([float(v) for v in com_position], dtype=model.dtype, device=model.device),
        torch.tensor([w, x, y, z], dtype=model.dtype, device=model.device),
    )
    t = com @ torch.linalg.inv(model.root_inertial_transform())
    return torch.cat([t[:3, 3], matrix_to_quat(t[:3, :3])])


def load_in_pybullet(model: RobotModel, client_id: int = 0, flags: int | None = None,
                     **kwargs: Any) -> int:
    """Loads the model's combined URDF into a PyBullet client at the description's base pose.

    Args:
        model: the robot.
        client_id: PyBullet physics client id.
        flags: ``loadURDF`` flags (default ``URDF_USE_INERTIA_FROM_FILE``).
        **kwargs: passed to ``loadURDF`` (for example ``useFixedBase``; default: the
            description's ``base.fixed``).

    Returns:
        The body id. Its base's URDF frame is at the description's base pose (PyBullet's
        base position is the centre of mass; see :func:`pybullet_base_com_pose`).
    """
    if flags is None:
        flags = p.URDF_USE_INERTIA_FROM_FILE
    kwargs.setdefault("useFixedBase", model.description.fixed_base)
    q = model.base_quaternion.tolist()
    body = p.loadURDF(
        str(model.urdf_path),
        basePosition=model.base_position.tolist(),
        baseOrientation=[q[1], q[2], q[3], q[0]],
        flags=flags,
        physicsClientId=client_id,
        **kwargs,
    )
    pos, orn = pybullet_base_com_pose(model)
    p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=client_id)
    return body


def pybullet_joint_indices(model: RobotModel, body_id: int, client_id: int = 0
                           ) -> tuple[int, ...]:
    """PyBullet joint index of each joint in ``model.joint_names`` (canonical order).

    Raises:
        KinematicsError: the body lacks one of the joints (a different URDF was loaded).
    """
    by_name = {}
    for i in range(p.getNumJoints(body_id, physicsClientId=client_id)):
        info = p.getJointInfo(body_id, i, physicsClientId=client_id)
        by_name[info[1].decode()] = i
    missing = [n for n in model.joint_names if n not in by_name]
    if missing:
        raise KinematicsError(
            f"PyBullet body {body_id} lacks joints {missing}; load {model.urdf_path} "
            f"(hgrasp_torch.sim.bullet_robot.load_in_pybullet)"
        )
    return tuple(by_name[n] for n in model.joint_names)


def pybullet_link_indices(model: RobotModel, body_id: int, client_id: int = 0
                          ) -> dict[str, int]:
    """Link name -> PyBullet link index (the root link is -1)."""
    out = {p.getBodyInfo(body_id, physicsClientId=client_id)[0].decode(): -1}
    for i in range(p.getNumJoints(body_id, physicsClientId=client_id)):
        out[p.getJointInfo(body_id, i, physicsClientId=client_id)[12].decode()] = i
    return out
