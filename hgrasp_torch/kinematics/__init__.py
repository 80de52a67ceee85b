"""Robot descriptions, kinematics, trajectories and the collision cost.

- :mod:`~hgrasp_torch.kinematics.robot`: ``robots/*.yaml`` descriptions and the combined URDF.
- :mod:`~hgrasp_torch.kinematics.model`: :class:`RobotModel` (batched FK, body points, IK).
- :mod:`~hgrasp_torch.kinematics.trajectory`: theta -> task path -> joint path.
- :mod:`~hgrasp_torch.kinematics.rotations`: quaternion (w, x, y, z) helpers.

Nothing here imports ``sim``, ``learning`` or ``viz``.
"""

from hgrasp_torch.kinematics.model import IKResult, RobotModel
from hgrasp_torch.kinematics.robot import DEFAULT_ROBOT, RobotDescription
from hgrasp_torch.kinematics.trajectory import (
    JointPath,
    TaskPath,
    plan_grasp_motion,
    plan_joint_move,
    solve_joint_path,
    split_theta,
)

__all__ = [
    "DEFAULT_ROBOT",
    "IKResult",
    "JointPath",
    "RobotDescription",
    "RobotModel",
    "TaskPath",
    "plan_grasp_motion",
    "plan_joint_move",
    "solve_joint_path",
    "split_theta",
]
