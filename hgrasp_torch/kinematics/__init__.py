"""Robot descriptions, kinematics, trajectories and the collision cost.

- :mod:`~hgrasp_torch.kinematics.robot`: ``robots/*.yaml`` descriptions and the combined URDF.
- :mod:`~hgrasp_torch.kinematics.model`: :class:`RobotModel` (the URDF chain, batched FK,
  body points, the arm's lean chain).
- :mod:`~hgrasp_torch.kinematics.ik`: batched damped-least-squares IK of the arm
  (:class:`IKOptions`, :class:`IKResult`).
- :mod:`~hgrasp_torch.kinematics.trajectory`: theta -> task path -> joint path.
- :mod:`~hgrasp_torch.kinematics.sdf`: signed distance functions (table, boxes, point clouds).
- :mod:`~hgrasp_torch.kinematics.collision`: the CHOMP obstacle cost (eq. 24-25) and the
  acquisition's cost hook.

Quaternion and pose maths (w, x, y, z) is :mod:`hgrasp_torch.geometry`. Nothing here
imports ``sim``, ``learning`` or ``viz`` (PyBullet included: loading a model
into PyBullet is :mod:`hgrasp_torch.sim.bullet_robot`).
"""

from hgrasp_torch.kinematics.collision import (
    TrajectoryCollisionCost,
    chomp_obstacle_cost,
    make_cost_hook,
)
from hgrasp_torch.kinematics.ik import IKOptions, IKResult
from hgrasp_torch.kinematics.model import RobotModel
from hgrasp_torch.kinematics.robot import DEFAULT_ROBOT, RobotDescription
from hgrasp_torch.kinematics.sdf import (
    BoxSDF,
    HalfSpaceSDF,
    PointCloudSDF,
    UnionSDF,
    table_sdf,
)
from hgrasp_torch.kinematics.trajectory import (
    JointPath,
    TaskPath,
    interpolate_joint_path,
    joint_velocities,
    plan_grasp_motion,
    plan_joint_move,
    solve_joint_path,
    split_theta,
)

__all__ = [
    "BoxSDF",
    "DEFAULT_ROBOT",
    "HalfSpaceSDF",
    "PointCloudSDF",
    "TrajectoryCollisionCost",
    "UnionSDF",
    "chomp_obstacle_cost",
    "make_cost_hook",
    "table_sdf",
    "IKOptions",
    "IKResult",
    "JointPath",
    "RobotDescription",
    "RobotModel",
    "TaskPath",
    "interpolate_joint_path",
    "joint_velocities",
    "plan_grasp_motion",
    "plan_joint_move",
    "solve_joint_path",
    "split_theta",
]
