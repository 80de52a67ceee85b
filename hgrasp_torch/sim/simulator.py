"""``GraspSimulator``: the PyBullet :class:`~hgrasp_torch.environment.Environment`.

Example::

    sim = GraspSimulator(seed=0)                  # iiwa + Shadow Hand, training objects
    obs = sim.reset("P1")                         # place P1, observe its point cloud
    theta = sim.scripted_theta(GraspType.PRECISION)
    res = sim.execute(theta, GraspType.PRECISION)
    res.outcome, res.ret, res.timings

Return (eq. 27): ``R = c1 * Q + c2 * delta_FC`` from the hand-object contacts read at the end
of the closing, where Q is the L1 (Ferrari-Canny) epsilon with the simulated friction and the
object's size as torque scale. With ``RewardConfig.require_success`` (the default) R is 0 for
any trial that did not lift, hold and shake the object (``Outcome.SUCCESS``); Q and
``force_closure`` are still reported for every trial that reached closure.

A soft object (``"deformable"``, :attr:`~hgrasp_torch.sim.objects.ObjectSpec.is_soft`) goes
through the same reset, camera and rollout; its scene is PyBullet's deformable world at the
body's own time step, every rigid object's the rigid world (see
:mod:`hgrasp_torch.sim.scene`). For the paper's binary returns of a person's judgement
(Sec. 4.3) wrap the simulator in :class:`~hgrasp_torch.sim.judges.JudgedEnvironment`.

Randomness: one seed. ``reset(seed=s)`` draws the object's position and yaw and the
obstacles from ``numpy.random.default_rng(s)``; ``execute`` seeds the IK restarts from the
same stream, and every ``execute`` restores the world as ``reset`` left it, so a rollout is a
function of (reset seed, theta, grasp type) and repeats exactly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from hgrasp_torch.environment import CameraImage, GraspType, Observation, RolloutResult
from hgrasp_torch.exceptions import ConfigError, PointCloudError
from hgrasp_torch.kinematics import RobotDescription, RobotModel
from hgrasp_torch.sim.camera import DepthCamera
from hgrasp_torch.sim.config import SceneConfig, SimConfig
from hgrasp_torch.sim.grasps import GraspRecipe, load_recipes, scripted_theta
from hgrasp_torch.sim.objects import TRAINING_OBJECTS, ObjectSpec, get_object
from hgrasp_torch.sim.rollout import RolloutEngine
from hgrasp_torch.sim.scene import Scene

__all__ = ["GraspSimulator", "draw_placement"]


def draw_placement(rng: np.random.Generator, scene: SceneConfig) -> tuple[np.ndarray, float]:
    """The object's table position and yaw that ``reset`` draws first from its scene
    generator: uniform within ``scene.position_jitter`` of ``scene.object_xy`` and within
    ``+-scene.yaw_range``. ``reset(name, seed)`` places the object where this gives for
    ``np.random.default_rng(seed)``."""
    xy = np.asarray(scene.object_xy) + rng.uniform(-scene.position_jitter,
                                                    scene.position_jitter, 2)
    return xy, float(rng.uniform(-scene.yaw_range, scene.yaw_range))


class GraspSimulator:
    """Simulated grasping with a robot from ``robots/`` (default: iiwa + Shadow Hand).

    Args:
        robot: a :class:`RobotDescription`, a :class:`RobotModel`, or a description name/path.
        objects: the object set ``reset()`` draws from (default the six training objects);
            names of built-in objects or :class:`ObjectSpec`.
        config: physics, camera, scene, rollout and reward settings.
        seed: seed of the stream used when ``reset`` is called without one.
        gui: open PyBullet's GUI.

    Raises:
        AssetError: a robot, URDF or mesh file is missing.
        ConfigError: an invalid configuration or grasp file.
    """

    def __init__(
        self,
        robot: RobotDescription | RobotModel | str = "iiwa_shadow",
        objects: Sequence[ObjectSpec | str] | None = None,
        config: SimConfig | None = None,
        seed: int = 0,
        gui: bool = False,
    ) -> None:
        self.config = config or SimConfig()
        if isinstance(robot, RobotModel):
            self.model = robot
        else:
            self.model = RobotModel(robot)
        desc = self.model.description
        limits = {n: (float(lo), float(hi)) for n, lo, hi in zip(
            self.model.joint_names, self.model.lower.tolist(), self.model.upper.tolist(),
            strict=True)}
        self.recipes: dict[GraspType, GraspRecipe] = load_recipes(
            desc.grasps(), self.model.hand_joint_names, limits, str(desc.grasps_file))
        if not self.recipes:
            raise ConfigError(f"robot {desc.name!r} has no grasp recipes ({desc.grasps_file})")
        objs = list(objects) if objects is not None else list(TRAINING_OBJECTS)
        self.objects: dict[str, ObjectSpec] = {}
        for o in objs:
            spec = get_object(o) if isinstance(o, str) else o
            if not isinstance(spec, ObjectSpec):
                raise ConfigError(f"objects must be names or ObjectSpec, got {type(o).__name__}")
            self.objects[spec.name] = spec
        if not self.objects:
            raise ConfigError("the object set is empty")
        # the deformable world from the start when every object is soft (placing an object
        # of the other kind rebuilds the world: Scene.use_world)
        soft = all(o.is_soft for o in self.objects.values())
        self.scene = Scene(self.model, self.config.physics, self.config.scene, gui=gui,
                           deformable=soft)
        self.camera = DepthCamera(self.config.camera)
        self.engine = RolloutEngine(self.scene, self.recipes, self.config.physics,
                                    self.config.rollout, self.config.reward)
        self._rng = np.random.default_rng(seed)
        self._trial_rng: np.random.Generator | None = None
        self._placed: tuple[str | None, int] | None = None  # (object, seed) of the last reset
        self._executed = False
        self._obs: Observation | None = None
        self._ik_seed = 0
        self.last_reset_seconds = 0.0

    # ------------------------------------------------------------------ Environment
    @property
    def grasp_types(self) -> Sequence[GraspType]:
        return tuple(sorted(self.recipes))

    def reset(self, object_name: str | None = None, seed: int | None = None) -> Observation:
        """Places an object (named, or drawn from the set) at a random pose and observes it.

        Raises:
            ConfigError: unknown object name.
            PointCloudError: the object is out of the camera's view.
        """
        t0 = time.perf_counter()
        if seed is None:
            seed = int(self._rng.integers(2**63))
        self._place(object_name, int(seed))
        self._obs = None
        self._obs = self.observe()
        self.last_reset_seconds = time.perf_counter() - t0
        return self._obs

    def _place(self, object_name: str | None, seed: int) -> None:
        """The scene of ``reset(object_name, seed)``, nothing rendered: the object placed
        and settled on its support, the robot at home; the same world whatever ran before
        (:meth:`Scene.clear` puts the motors in one canonical state)."""
        rng = np.random.default_rng(seed)
        if object_name is None:
            names = sorted(self.objects)
            object_name = names[int(rng.integers(len(names)))]
        if object_name not in self.objects:
            try:
                self.objects[object_name] = get_object(object_name)
            except ConfigError:
                raise ConfigError(f"unknown object {object_name!r}; this simulator has "
                                  f"{sorted(self.objects)}") from None
        spec = self.objects[object_name]
        sc = self.config.scene
        self.scene.clear()
        self.scene.set_robot(self.model.home.detach().cpu().numpy())
        xy, yaw = draw_placement(rng, sc)
        self.scene.place_object(spec, xy, yaw)
        # boxes never hide the object from the camera (the scene would have nothing to see)
        self.scene.place_obstacles(rng, sc.num_obstacles, keep_visible_from=self.camera.position)

        self._ik_seed = int(rng.integers(2**31))
        self._trial_rng = rng
        import pybullet as p

        for _ in range(4):  # let the object settle on its support (a few ms)
            p.stepSimulation(physicsClientId=self.scene.client)
        self._placed = (object_name, seed)
        self._executed = False

    def observe(self) -> Observation:
        """Renders the camera (once per reset; cached) and returns the observation."""
        if self.scene.obj is None:
            raise PointCloudError("nothing to observe: call reset() first")
        if self._obs is not None:
            return self._obs
        t0 = time.perf_counter()
        hidden = () if self.camera.config.render_robot else (self.scene.robot,)
        bounds = self.scene.object_bounds() if self.scene.obj.soft else None
        cap = self.camera.capture(self.scene.client, self.scene.obj.body, self._trial_rng,
                                  hidden=hidden, bounds=bounds)
        self.last_camera_seconds = time.perf_counter() - t0
        return Observation(
            points=cap.points, normals=cap.normals, camera_position=cap.camera_position,
            object_name=self.scene.obj.spec.name, object_pose=self.scene.object_pose(),
            obstacles=self.scene.obstacle_boxes.copy(),
            own_grasp_type=self.scene.obj.spec.grasp_type,
            image=CameraImage(cap.rgb, cap.depth, cap.mask, cap.window),
        )

    def execute(
        self, theta: np.ndarray, grasp_type: GraspType | int | str, record_trace: bool = False
    ) -> RolloutResult:
        """Executes theta (world frame, ``10``) with a grasp type; never raises for a trial.

        A later execute after the same reset first rebuilds the scene as ``reset`` made it,
        so several executes after one reset are independent and repeatable, and a rollout
        does not depend on the rollouts before it.
        """
        if self._placed is None:
            self.reset()
        if self._executed:
            # a later execute after one reset: rebuild the scene as reset made it (restoring
            # the saved state is not enough: a rollout leaves motor and solver state behind)
            self._place(*self._placed)
        self._executed = True
        gen = torch.Generator().manual_seed(self._ik_seed)
        try:
            g = GraspType.parse(grasp_type)
        except (ValueError, TypeError) as exc:
            from hgrasp_torch.environment import Outcome

            return RolloutResult(outcome=Outcome.ERROR, ret=0.0, reason=f"bad grasp type: {exc}")
        res = self.engine.execute(theta, g, gen, record_trace=record_trace)
        t = dict(res.timings)
        t["camera"] = getattr(self, "last_camera_seconds", 0.0)
        return RolloutResult(**{**res.__dict__, "timings": t})

    # ------------------------------------------------------------------ helpers
    @property
    def last_track(self):
        """The last rollout's :class:`~hgrasp_torch.sim.rollout.ObjectTrack` (the object and
        the tool frame at every check from the lift on), or ``None`` when it ended before
        the lift."""
        return self.engine.last_track

    def scripted_theta(
        self, grasp_type: GraspType | int | str, rng: np.random.Generator | None = None,
        jitter_scale: float = 1.0,
    ) -> np.ndarray:
        """The scripted operator's theta for the current object (true geometry), with natural
        variation drawn from ``rng`` when given."""
        if self.scene.obj is None:
            raise PointCloudError("no object: call reset() first")
        g = GraspType.parse(grasp_type)
        tool = self.model.description.tool
        return scripted_theta(self.recipes[g], self.scene.obj.geometry, tool.position,
                              tool.quaternion, rng, jitter_scale)

    def close(self) -> None:
        """Disconnects PyBullet."""
        self.scene.close()

    def __enter__(self) -> GraspSimulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


_ = math
