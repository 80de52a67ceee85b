"""Frozen configuration of the simulated grasping world: physics, scene, camera, rollout, reward.

ONE physics setting serves every grasp type (:class:`PhysicsConfig`'s defaults): a 1/480 s
step, 100 solver iterations (30 while the open hand moves through free space, the same
schedule for every type), cone friction, hand/table friction 1.0, spinning friction 0.005,
no self-collision. The recipes in ``robots/grasps/shadow_hand.yaml`` were designed and
measured at this setting (``experiments/exclusivity_matrix.py``); changing it changes what
grasps work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hgrasp_torch.exceptions import ConfigError

__all__ = ["PhysicsConfig", "CameraConfig", "SceneConfig", "RolloutConfig", "RewardConfig"]


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class PhysicsConfig:
    """The physics setting (one for all grasp types).

    Attributes:
        time_step: simulation step (s). 1/480 s: at 1/240 s pinches and wraps fail.
        solver_iterations: PyBullet ``numSolverIterations`` whenever the hand may touch
            something: the closing, lift, hold, shake and settle-back, and the last
            ``RolloutConfig.approach_contact_window`` seconds of the approach.
        free_space_solver_iterations: ``numSolverIterations`` while the arm carries the open
            hand through free space (the settle at the start pose and the approach up to its
            last ``approach_contact_window``), the same schedule for every grasp type. The
            31 joint motors, not contacts, are what the solver's iterations cost there:
            0.65 ms a step at 100 iterations, 0.26 ms at 20, 0.20 ms with the motors off.
        cone_friction: exact friction cones (``enableConeFriction``).
        hand_friction: lateral friction of every robot link (Bullet multiplies it with the
            object's, so an object's friction acts against hand and table alike).
        table_friction: lateral friction of the table and pedestals.
        spinning_friction: spinning friction of robot, table and objects.
        gravity: m/s^2 (negative z).
        arm_force: force limit of the arm's position motors (N m).
        base_force: force limit (N) of the JOINT_FIXED constraint that carries a free hand's
            root (robots without an arm, e.g. ``robots/shadow_hand_free.yaml``; 800 N moves the
            free hand cleanly, without sag).
        arm_position_gain: arm motors' position gain.
        arm_velocity_gain: arm motors' velocity gain (with velocity feed-forward).
        wrist_force: force limit of the wrist joints (N m).
        finger_position_gain: position gain of the finger motors.
        finger_velocity_gain: velocity gain of the finger motors.
        blowup_speed: an object or palm faster than this (m/s) counts as a physics blow-up.
    """

    time_step: float = 1.0 / 480.0
    solver_iterations: int = 100
    free_space_solver_iterations: int = 30
    cone_friction: bool = True
    hand_friction: float = 1.0
    table_friction: float = 1.0
    spinning_friction: float = 0.005
    gravity: float = 9.81
    arm_force: float = 300.0
    base_force: float = 800.0
    arm_position_gain: float = 0.3
    arm_velocity_gain: float = 1.0
    wrist_force: float = 30.0
    finger_position_gain: float = 0.3
    finger_velocity_gain: float = 1.0
    blowup_speed: float = 20.0

    def __post_init__(self) -> None:
        _positive("time_step", self.time_step)
        for n in ("solver_iterations", "free_space_solver_iterations"):
            v = getattr(self, n)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{n} must be an int >= 1, got {v!r}")
        if self.free_space_solver_iterations > self.solver_iterations:
            raise ConfigError(
                f"free_space_solver_iterations ({self.free_space_solver_iterations}) must not "
                f"exceed solver_iterations ({self.solver_iterations})"
            )
        for n in ("hand_friction", "table_friction", "spinning_friction", "gravity"):
            _non_negative(n, getattr(self, n))
        for n in ("arm_force", "base_force", "arm_position_gain", "wrist_force",
                  "finger_position_gain", "blowup_speed"):
            _positive(n, getattr(self, n))


@dataclass(frozen=True)
class CameraConfig:
    """A fixed depth camera (like the paper's Kinect).

    Attributes:
        width, height: image size (pixels).
        fov: vertical field of view (degrees).
        position: ``3`` camera origin in the world.
        target: ``3`` point the camera looks at.
        up: ``3`` up vector.
        near, far: clipping planes (m).
        depth_noise: standard deviation of Gaussian noise on the depth of each pixel (m).
        render_robot: draw the robot in the camera image, so that it can occlude the
            object. Off by default: the camera observes with the robot at home, out of the
            object's line of sight in the default scene (a test checks that the object's
            pixels are the same either way), and the robot's meshes are most of a render's
            cost (about 16 of 18 ms with TinyRenderer).
        crop_to_object: render only the pixels of the object's bounding box (as the
            camera sees it, two pixels of margin), through an off-axis projection onto the
            same pixel grid: the object's points are those of the whole image (tested), and
            a render costs about 1 ms instead of 13 (TinyRenderer's cost is per pixel).
    """

    width: int = 320
    height: int = 240
    fov: float = 45.0
    position: tuple[float, float, float] = (1.05, 0.45, 0.45)
    target: tuple[float, float, float] = (0.6, 0.0, 0.05)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    near: float = 0.1
    far: float = 3.0
    depth_noise: float = 0.0
    render_robot: bool = False
    crop_to_object: bool = True

    def __post_init__(self) -> None:
        for name in ("render_robot", "crop_to_object"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"camera {name} must be true or false, got "
                                  f"{getattr(self, name)!r}")
        if not (isinstance(self.width, int) and isinstance(self.height, int)
                and self.width >= 8 and self.height >= 8):
            raise ConfigError(
                f"camera width/height must be ints >= 8, got {self.width}x{self.height}"
            )
        if not 1.0 <= self.fov <= 170.0:
            raise ConfigError(f"camera fov must be in [1, 170] degrees, got {self.fov}")
        if not 0 < self.near < self.far:
            raise ConfigError(f"camera needs 0 < near < far, got near={self.near}, far={self.far}")
        _non_negative("depth_noise", self.depth_noise)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` in pixels (square pixels)."""
        fy = 0.5 * self.height / math.tan(math.radians(self.fov) / 2)
        return fy, fy, (self.width - 1) / 2, (self.height - 1) / 2


@dataclass(frozen=True)
class SceneConfig:
    """Where objects and obstacles go.

    Attributes:
        object_xy: ``2`` nominal object position on the table (m).
        position_jitter: objects are placed uniformly within +-this of the nominal spot (m).
        yaw_range: object yaw is uniform in +-this (rad).
        num_obstacles: boxes placed near the object at random (0: none).
        obstacle_distance: ``(min, max)`` distance of an obstacle's centre from the object (m).
        obstacle_half_extents: ``3`` half extents of each obstacle box (m).
        table_half_extents: ``3`` half extents of the table box (top at z = 0).
        table_center_xy: ``2`` table centre.
    """

    object_xy: tuple[float, float] = (0.6, 0.0)
    position_jitter: float = 0.01
    yaw_range: float = math.pi
    num_obstacles: int = 0
    obstacle_distance: tuple[float, float] = (0.09, 0.14)
    obstacle_half_extents: tuple[float, float, float] = (0.02, 0.05, 0.06)
    table_half_extents: tuple[float, float, float] = (0.7, 0.7, 0.05)
    table_center_xy: tuple[float, float] = (0.45, 0.0)

    def __post_init__(self) -> None:
        _non_negative("position_jitter", self.position_jitter)
        _non_negative("yaw_range", self.yaw_range)
        if not isinstance(self.num_obstacles, int) or self.num_obstacles < 0:
            raise ConfigError(f"num_obstacles must be an int >= 0, got {self.num_obstacles!r}")
        lo, hi = self.obstacle_distance
        if not 0 < lo <= hi:
            raise ConfigError(
                f"obstacle_distance must be 0 < min <= max, got {self.obstacle_distance}"
            )


@dataclass(frozen=True)
class RolloutConfig:
    """Phase timings and success rules of one grasp rollout.

    Attributes:
        settle: seconds the pre-shaped robot rests at the start pose.
        approach_duration: seconds from the start (above the via point) to the grasp pose.
        approach_contact_window: the last seconds of the approach, where the hand nears the
            object, run at ``PhysicsConfig.solver_iterations``; the approach before it at
            ``free_space_solver_iterations``. ``>= approach_duration``: the whole approach at
            full iterations.
        start_height: the start lies this far above the via point (m).
        path_rate: task-path samples per second solved by IK (interpolated in between).
        lift_height: how far the hand lifts the object (m).
        lift_duration: seconds of the lift.
        hold_duration: seconds of holding still after the lift.
        shake_duration: seconds of shaking (0: none). The shake is a sinusoid of
            ``shake_frequency`` under a ``sin^2`` window of this length, so it starts and
            ends at rest at the lift's end pose (no velocity step, no position step).
        shake_amplitudes: ``(joint 6, joint 7)`` shake amplitudes of the last two arm joints (rad).
        shake_frequency: Hz.
        settle_back_duration: seconds held still after the shake, so an object the shake
            loosened falls away before the success check (a free object falls the
            ``slip_margin`` of 3 cm in 0.08 s).
        success_fraction: success needs the object risen by this fraction of ``lift_height``
            after the shake, and still touching the hand. From the lift on, a trial ends as
            ``SLIPPED`` as soon as the object lags the hand by more than ``slip_margin``
            (``(1 - success_fraction) * lift_height``): it can no longer be held at the
            success height.
        check_interval: seconds between outcome checks (early termination).
        knock_distance: object displaced more than this (m) before closure: a collision.
        knock_tilt: object tilted more than this (rad) before closure: a collision.
    """

    settle: float = 0.02
    approach_duration: float = 0.5
    approach_contact_window: float = 0.1
    start_height: float = 0.10
    path_rate: float = 60.0
    lift_height: float = 0.15
    lift_duration: float = 0.4
    hold_duration: float = 0.0
    shake_duration: float = 0.25
    shake_amplitudes: tuple[float, float] = (0.05, 0.15)
    shake_frequency: float = 2.0
    settle_back_duration: float = 0.08
    success_fraction: float = 0.8
    check_interval: float = 0.05
    knock_distance: float = 0.03
    knock_tilt: float = 0.5

    def __post_init__(self) -> None:
        for n in ("approach_duration", "path_rate", "lift_height", "lift_duration",
                  "check_interval", "knock_distance", "knock_tilt"):
            _positive(n, getattr(self, n))
        for n in ("settle", "start_height", "hold_duration", "shake_duration", "shake_frequency",
                  "settle_back_duration", "approach_contact_window"):
            _non_negative(n, getattr(self, n))
        if not 0 < self.success_fraction <= 1:
            raise ConfigError(f"success_fraction must be in (0, 1], got {self.success_fraction}")
        if self.success_fraction == 1:
            raise ConfigError("success_fraction must be < 1: it leaves the slip margin "
                              "(1 - success_fraction) * lift_height")

    @property
    def slip_margin(self) -> float:
        """How far (m) the object may lag the hand from the lift on before the trial ends as
        ``SLIPPED``: the most it may lag and still be at the success height."""
        return (1.0 - self.success_fraction) * self.lift_height


@dataclass(frozen=True)
class RewardConfig:
    """The return R = c1 Q + c2 delta_FC (paper eq. 27).

    Attributes:
        c1: weight of the L1 epsilon quality Q.
        c2: weight of the force-closure indicator.
        require_success: if True (default) R is 0 unless the object was lifted, held and
            shaken (``Outcome.SUCCESS``); Q and delta_FC are always computed at closure and
            reported in the result.
        num_cone_edges: friction-cone edges of the quality metric.
        friction: friction coefficient of the metric; ``None``: the simulated hand-object
            friction (hand friction x object friction).
    """

    c1: float = 10.0
    c2: float = 1.0
    require_success: bool = True
    num_cone_edges: int = 8
    friction: float | None = None

    def __post_init__(self) -> None:
        _non_negative("c1", self.c1)
        _non_negative("c2", self.c2)
        if self.num_cone_edges < 3:
            raise ConfigError(f"num_cone_edges must be >= 3, got {self.num_cone_edges}")
        if self.friction is not None:
            _non_negative("friction", self.friction)


# Grouping for GraspSimulator's constructor.
@dataclass(frozen=True)
class SimConfig:
    """All of the above together."""

    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)


__all__.append("SimConfig")
