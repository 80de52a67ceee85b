"""PyBullet scene, camera, object sets, rollout, grasp quality and scripted demonstrations.

- :class:`GraspSimulator` implements :class:`hgrasp_torch.environment.Environment`.
- :func:`grasp_quality` is the force-closure test and L1 epsilon quality (eq. 27).
- :data:`TRAINING_OBJECTS` / :data:`TRANSFER_OBJECTS`; :class:`ObjectSpec` for your own.
- :func:`scripted_demonstrations` gives the operator's demonstrations.
"""

from hgrasp_torch.sim.camera import CameraCapture, DepthCamera
from hgrasp_torch.sim.config import (
    CameraConfig,
    PhysicsConfig,
    RewardConfig,
    RolloutConfig,
    SceneConfig,
    SimConfig,
)
from hgrasp_torch.sim.demonstrations import Demonstration, scripted_demonstrations
from hgrasp_torch.sim.grasps import GraspRecipe, ObjectGeometry, load_recipes, scripted_theta
from hgrasp_torch.sim.objects import (
    TRAINING_OBJECTS,
    TRANSFER_OBJECTS,
    ObjectSpec,
    PedestalSpec,
    get_object,
    training_objects,
)
from hgrasp_torch.sim.quality import GraspQuality, grasp_quality
from hgrasp_torch.sim.simulator import GraspSimulator

__all__ = [
    "CameraCapture",
    "CameraConfig",
    "Demonstration",
    "DepthCamera",
    "GraspQuality",
    "GraspRecipe",
    "GraspSimulator",
    "ObjectGeometry",
    "ObjectSpec",
    "PedestalSpec",
    "PhysicsConfig",
    "RewardConfig",
    "RolloutConfig",
    "SceneConfig",
    "SimConfig",
    "TRAINING_OBJECTS",
    "TRANSFER_OBJECTS",
    "get_object",
    "grasp_quality",
    "load_recipes",
    "scripted_demonstrations",
    "scripted_theta",
    "training_objects",
]
