"""One grasp rollout in PyBullet: plan, approach, close, read contacts, lift, hold, shake.

Phases (durations from :class:`~hgrasp_torch.sim.config.RolloutConfig` and the recipe):

1. **plan** -- :func:`~hgrasp_torch.kinematics.plan_grasp_motion` turns theta into a
   task-space path start (above the via point) -> via -> grasp; a straight lift of
   ``lift_height`` is appended and the whole path is solved ahead into one arm joint path by
   :func:`~hgrasp_torch.kinematics.solve_joint_path` (hand held at the pre-shape). An
   unsolvable path ends the trial as ``UNREACHABLE`` before any physics.
2. **approach** -- the robot is placed at the path's start with the pre-shape and tracks the
   path with position motors (force limits, velocity feed-forward, targets interpolated
   between path samples). A free hand (no arm: ``robots/shadow_hand_free.yaml``) has no
   IK: its root poses follow exactly from the tool path
   (:meth:`~hgrasp_torch.kinematics.RobotModel.base_pose_for_tool`) and a JOINT_FIXED
   constraint (``PhysicsConfig.base_force``) carries the root along them; its shake turns
   the base about the tool origin (world x and z axes) on the same windowed profile. The
   object being displaced or tipped, or an arm/palm link touching
   the table, or any link touching an obstacle, ends it as ``COLLISION``.
3. **close** -- the recipe's stages ramp the finger targets (the arm holds the grasp pose);
   the fingers stop where contact and their force limits balance. Contacts are read and
   labelled by finger; no contact ends it as ``NO_CONTACT``. The quality (L1 epsilon, force
   closure) is computed from these contacts.
4. **lift, hold, shake, settle back** -- the arm follows the lift, holds, shakes (a windowed
   sinusoid that starts and ends at rest) and holds still again; from the lift on the trial
   ends early as ``SLIPPED`` as soon as the object lags the hand by more than
   ``RolloutConfig.slip_margin`` (3 cm: it can no longer be at the success height), checked
   every ``check_interval``. Success: the object is risen by
   ``success_fraction * lift_height`` after the settle-back and still touches the hand.
   ``timings`` reports physics wall time and simulated time per phase
   (``physics.<phase>``, ``simulated.<phase>``).

Non-finite or exploding states end the trial as ``PHYSICS_BLOWUP``; any other exception
as ``ERROR``. Nothing raises to the caller.

A soft object (:attr:`~hgrasp_torch.sim.objects.ObjectSpec.is_soft`) goes through the same
phases and rules; its position is the mean of its nodes, its tilt the angle that the
best-fitting rotation of its settled nodes onto the current ones
(:func:`~hgrasp_torch.sim.scene.kabsch_rotation`) turns the vertical by, its speed the
fastest node's between two checks, and "still touches the hand" a hand-object contact
point. Its blow-ups are read from the nodes at every check: a node faster than
``PhysicsConfig.blowup_speed``, or what
:func:`~hgrasp_torch.sim.scene.soft_body_blowup` finds (non-finite nodes, a node far outside
the workspace, a body stretched to several times its size, or one through the table).
The tilt of a soft body bends with it and is not a knock: before closure only its
displacement counts (``RolloutConfig.knock_distance``).

Each check from the lift on also records the object's and the tool frame's positions
(:class:`ObjectTrack`, :attr:`RolloutEngine.last_track`): what a judge watching the
rollout sees (:mod:`hgrasp_torch.sim.judges`).

Per-step Python overhead is kept low: one ``setJointMotorControlArray`` call every
``CONTROL_EVERY`` physics steps (the arm's joints alone while the hand's targets are the ones
it holds), outcome checks every ``check_interval`` seconds, no per-step contact queries.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pybullet as p
import torch

from hgrasp_torch.environment import (
    THETA_DIM,
    ContactSet,
    GraspType,
    Outcome,
    RolloutResult,
    RolloutTrace,
)
from hgrasp_torch.exceptions import HGraspError
from hgrasp_torch.geometry import matrix_to_quat_array, quat_to_matrix_array
from hgrasp_torch.kinematics import TaskPath, plan_grasp_motion, solve_joint_path
from hgrasp_torch.sim.bullet_robot import pybullet_base_com_pose
from hgrasp_torch.sim.config import PhysicsConfig, RewardConfig, RolloutConfig
from hgrasp_torch.sim.grasps import GraspRecipe
from hgrasp_torch.sim.quality import grasp_quality
from hgrasp_torch.sim.scene import Scene, kabsch_rotation, soft_body_blowup

__all__ = ["RolloutEngine", "PlannedPath", "ObjectTrack", "finger_of_link", "shake_profile"]

#: Physics steps between motor-target updates.
CONTROL_EVERY = 1

#: IK attempts (each with fresh restarts from the trial's generator) before UNREACHABLE.
PLAN_ATTEMPTS = 3


def shake_profile(t: float, duration: float, frequency: float) -> tuple[float, float]:
    """The shake's unit-amplitude joint offset and its rate at time ``t`` of ``duration``:
    ``sin(2 pi f t) * sin(pi t / duration)^2``, a sinusoid under a ``sin^2`` window. It
    starts and ends at rest at the lift's end pose: no velocity step when the shake begins
    and no position step when it ends (the unwindowed sinusoid's steps, 1.9 rad/s and
    0.09 rad on joint 7, flung pinched objects loose).

    Returns:
        ``(u, du/dt)``; ``|u| <= 1``.
    """
    w, wn = 2 * math.pi * frequency, math.pi / duration
    env, denv = math.sin(wn * t) ** 2, 2 * wn * math.sin(wn * t) * math.cos(wn * t)
    sn, cs = math.sin(w * t), math.cos(w * t)
    return sn * env, w * cs * env + sn * denv


class _Stop(Exception):
    """Internal: a phase decided the outcome."""

    def __init__(self, outcome: Outcome, reason: str) -> None:
        super().__init__(reason)
        self.outcome, self.reason = outcome, reason


@dataclass(frozen=True)
class ObjectTrack:
    """The object and the hand from the lift on, at every outcome check of one rollout.

    Attributes:
        times: ``T`` simulated seconds since the rollout began.
        phases: ``T`` phase names (``lift``, ``hold``, ``shake``, ``settle_back``).
        object_positions: ``T x 3`` the object's position (a soft body's: its nodes' mean).
        tool_positions: ``T x 3`` the tool frame's (palm's) position.
        lift_start: ``(object z, tool z)`` when the lift began (the grasp pose).
    """

    times: np.ndarray
    phases: tuple[str, ...]
    object_positions: np.ndarray
    tool_positions: np.ndarray
    lift_start: tuple[float, float]

    def relative(self) -> np.ndarray:
        """``T x 3`` the object's position relative to the tool frame's."""
        return self.object_positions - self.tool_positions


@dataclass(frozen=True)
class PlannedPath:
    """A solved joint path for one rollout.

    Attributes:
        q: ``T x J_arm`` arm joint path (approach then lift); for a free hand (no arm)
            ``T x 7`` base COM poses ``[x, y, z, qx, qy, qz, qw]`` (PyBullet's order).
        n_approach: number of samples of the approach part (the last is the grasp pose).
        dt: seconds between samples.
    """

    q: np.ndarray
    n_approach: int
    dt: float


def finger_of_link(description, link: str) -> str:
    """The finger name of a hand link (``palm`` for palm links, ``hand``/``arm`` otherwise)."""
    for name, f in description.fingers.items():
        if link in f.links or link == f.tip:
            return name
    if link in description.palm_links:
        return "palm"
    return "arm" if link.startswith("lbr_") else "hand"


class RolloutEngine:
    """Executes theta with a grasp type in a :class:`Scene`.

    Args:
        scene: the scene (object already placed).
        recipes: grasp type -> recipe.
        physics: the physics setting (gains, forces).
        rollout: phase timings and rules.
        reward: the return's constants.
    """

    def __init__(
        self,
        scene: Scene,
        recipes: dict[GraspType, GraspRecipe],
        physics: PhysicsConfig,
        rollout: RolloutConfig,
        reward: RewardConfig,
    ) -> None:
        self.scene = scene
        self.model = scene.model
        self.recipes = recipes
        self.physics = physics
        self.cfg = rollout
        self.reward = reward
        d = self.model.description
        self.finger_by_link = {li: finger_of_link(d, name) for name, li in scene.link_index.items()}
        self.n_arm = self.model.n_arm
        self.n_hand = self.model.n_hand
        j = scene.joint_indices
        self.arm_j, self.hand_j = j[: self.n_arm], j[self.n_arm:]
        names = list(self.model.hand_joint_names)
        self.hand_names = names
        self.palm_link = scene.link_index[d.tool.link]
        self.table_forbidden = scene.arm_links | {scene.link_index[n] for n in d.palm_links
                                                  if n in scene.link_index}
        #: the last rollout's :class:`ObjectTrack` (``None`` before the lift or any rollout)
        self.last_track: ObjectTrack | None = None

    # ================================================================== planning
    def plan(
        self, theta: np.ndarray, recipe: GraspRecipe, generator: torch.Generator
    ) -> PlannedPath:
        """Solves the approach + lift joint path.

        Raises:
            HGraspError: IK failed (the caller reports ``UNREACHABLE``).
        """
        cfg = self.cfg
        n_app = max(2, int(round(cfg.approach_duration * cfg.path_rate)) + 1)
        th = torch.as_tensor(theta, dtype=self.model.dtype)
        tp = plan_grasp_motion(th, num_points=n_app, duration=cfg.approach_duration,
                               start_height=cfg.start_height)
        n_lift = max(2, int(round(cfg.lift_duration * cfg.path_rate)))
        tau = torch.arange(1, n_lift + 1, dtype=th.dtype) / n_lift
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        grasp = tp.positions[:, -1:, :]
        lift = grasp + s[None, :, None] * torch.tensor([0.0, 0.0, cfg.lift_height], dtype=th.dtype)
        pos = torch.cat([tp.positions, lift], 1)
        quat = torch.cat([tp.quaternions, tp.quaternions[:, -1:, :].expand(1, n_lift, 4)], 1)
        dt = cfg.approach_duration / (n_app - 1)
        t_total = pos.shape[1]
        times_s = torch.arange(t_total, dtype=th.dtype) * dt
        path = TaskPath(times=times_s / times_s[-1], times_s=times_s, positions=pos,
                        quaternions=quat, via_times=tp.via_times)
        q_hand = torch.as_tensor(recipe.preshape, dtype=self.model.dtype)
        if self.n_arm == 0:
            # a free hand: the root poses that put the tool on the path (exact, no IK), as
            # PyBullet base COM poses [x, y, z, qx, qy, qz, qw] for the base constraint
            with torch.no_grad():
                roots = self.model.base_pose_for_tool(pos[0], quat[0], q_hand)
            com = np.array([sum(pybullet_base_com_pose(self.model, r), []) for r in roots])
            return PlannedPath(q=com, n_approach=n_app, dt=dt)
        jp = solve_joint_path(self.model, path, q_hand=q_hand, generator=generator)
        if not bool(jp.success[0]):
            raise _Stop(
                Outcome.UNREACHABLE,
                f"IK could not follow the path: max position error "
                f"{float(jp.max_position_error[0]) * 1e3:.1f} mm, rotation error "
                f"{float(jp.max_rotation_error[0]):.3f} rad, largest joint step "
                f"{float(jp.max_joint_step[0]):.3f} rad",
            )
        return PlannedPath(q=jp.q[0].detach().cpu().numpy().astype(np.float64), n_approach=n_app,
                           dt=dt)

    def _plan_with_retries(
        self, theta: np.ndarray, recipe: GraspRecipe, generator: torch.Generator
    ) -> PlannedPath:
        """Plans; when the IK's random restarts miss a reachable first pose (it happens for
        some generator states), retries with ``PLAN_ATTEMPTS - 1`` further restart streams
        drawn from the same generator (deterministic for a seed)."""
        last: _Stop | None = None
        for _ in range(PLAN_ATTEMPTS):
            try:
                return self.plan(theta, recipe, generator)
            except _Stop as stop:
                last = stop
        assert last is not None
        raise _Stop(last.outcome, f"{last.reason} (after {PLAN_ATTEMPTS} IK attempts)")

    # ================================================================== execution
    def execute(
        self,
        theta: np.ndarray,
        grasp_type: GraspType,
        generator: torch.Generator,
        record_trace: bool = False,
    ) -> RolloutResult:
        """Runs one rollout; never raises (see the module docstring for the outcomes)."""
        t_start = time.perf_counter()
        timings = {"plan": 0.0, "physics": 0.0, "quality": 0.0}
        self._phys = 0.0
        self._trace: list | None = [] if record_trace else None
        self._sim_t = 0.0
        self._phase = "settle"
        self._phase_wall: dict[str, float] = {}
        self._phase_sim: dict[str, float] = {}
        self._soft_prev: tuple[float, np.ndarray] | None = None
        self._track: list[tuple[float, str, np.ndarray, np.ndarray]] = []
        self._track_start: tuple[float, float] | None = None
        self.last_track = None
        joint_path = None
        contacts: ContactSet | None = None
        quality, fc, lift = 0.0, False, 0.0
        try:
            g = GraspType.parse(grasp_type)
            if g not in self.recipes:
                raise _Stop(Outcome.ERROR, f"no recipe for grasp type {g.label}; known: "
                                           f"{[k.label for k in self.recipes]}")
            recipe = self.recipes[g]
            theta = self._check_theta(theta)
            t0 = time.perf_counter()
            try:
                plan = self._plan_with_retries(theta, recipe, generator)
            except _Stop:
                raise
            except HGraspError as exc:
                raise _Stop(Outcome.UNREACHABLE, f"IK failed: {exc}") from None
            finally:
                timings["plan"] = time.perf_counter() - t0
            joint_path = plan.q if self.n_arm else None
            contacts, quality, fc, lift = self._physics(plan, recipe, timings)
            outcome, reason = Outcome.SUCCESS, ""
        except _Stop as stop:
            outcome, reason = stop.outcome, stop.reason
            contacts = getattr(self, "_contacts", contacts)
            quality, fc = getattr(self, "_q", (quality, fc))
            lift = getattr(self, "_lift", lift)
        except p.error as exc:
            outcome, reason = Outcome.ERROR, f"PyBullet error: {exc}"
        except Exception as exc:  # noqa: BLE001 - the contract: never raise for a trial
            outcome, reason = Outcome.ERROR, f"{type(exc).__name__}: {exc}"
        finally:
            # the world outside a rollout (reset's settling, other callers) steps at the
            # configured full solver iterations, whatever phase a trial ended in
            try:
                self._iterations(self.physics.solver_iterations)
            except p.error:
                pass
            for k in ("_contacts", "_q", "_lift"):
                if hasattr(self, k):
                    delattr(self, k)
        if outcome is Outcome.PHYSICS_BLOWUP:
            quality, fc = 0.0, False
        ret = self.reward.c1 * quality + self.reward.c2 * float(fc)
        if self.reward.require_success and outcome is not Outcome.SUCCESS:
            ret = 0.0
        timings["physics"] = self._phys
        timings["simulated"] = self._sim_t  # simulated seconds (not wall time)
        for ph, w in self._phase_wall.items():  # physics wall / simulated seconds per phase
            timings[f"physics.{ph}"] = w
            timings[f"simulated.{ph}"] = self._phase_sim[ph]
        timings["total"] = time.perf_counter() - t_start
        trace = self._build_trace() if record_trace else None
        if self._track and self._track_start is not None:
            self.last_track = ObjectTrack(
                times=np.array([t[0] for t in self._track]),
                phases=tuple(t[1] for t in self._track),
                object_positions=np.stack([t[2] for t in self._track]),
                tool_positions=np.stack([t[3] for t in self._track]),
                lift_start=self._track_start)
        return RolloutResult(
            outcome=outcome, ret=float(ret), quality=float(quality), force_closure=bool(fc),
            contacts=contacts, lift_height=float(lift), reason=reason, timings=dict(timings),
            trace=trace, joint_path=joint_path,
        )

    @staticmethod
    def _check_theta(theta: np.ndarray) -> np.ndarray:
        try:
            th = np.asarray(theta, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise _Stop(Outcome.ERROR, f"theta is not numeric: {exc}") from None
        if th.shape != (THETA_DIM,):
            raise _Stop(Outcome.ERROR, f"theta must have {THETA_DIM} entries [x_grasp, x_via, "
                                       f"q_grasp], got shape {np.shape(theta)}")
        if not np.all(np.isfinite(th)):
            raise _Stop(Outcome.ERROR, f"theta holds NaN or infinite values: {th.tolist()}")
        qn = np.linalg.norm(th[6:])
        if qn < 1e-6:
            raise _Stop(Outcome.ERROR,
                        "theta's quaternion q_grasp is zero; give a unit (w, x, y, z)")
        th[6:] /= qn
        return th

    # ------------------------------------------------------------------ physics helpers
    def _step(self, n: int) -> None:
        c = self.scene.client
        t0 = time.perf_counter()
        for _ in range(n):
            p.stepSimulation(physicsClientId=c)
        w = time.perf_counter() - t0
        self._phys += w
        self._sim_t += n * self.scene.time_step
        ph = self._phase
        self._phase_wall[ph] = self._phase_wall.get(ph, 0.0) + w
        self._phase_sim[ph] = self._phase_sim.get(ph, 0.0) + n * self.scene.time_step
        if self._trace is not None:
            self._record()

    def _command(self, q_arm: np.ndarray, v_arm: np.ndarray, q_hand: np.ndarray) -> None:
        if self.n_arm == 0:  # a free hand: q_arm is the base COM pose, carried by its constraint
            qn = q_arm[3:] / np.linalg.norm(q_arm[3:])
            self.scene.move_base(q_arm[:3].tolist(), qn.tolist())
            q_arm, v_arm = q_arm[:0], v_arm[:0]
        hand = q_hand.tolist()
        if hand == self._hand_commanded and self.n_arm:
            # the hand's targets are those it already holds (motor targets persist):
            # command the arm alone, a third of the call's cost
            forces, kp, kd = self._arm_motor
            p.setJointMotorControlArray(
                self.scene.robot, self.arm_j, p.POSITION_CONTROL,
                targetPositions=q_arm.tolist(), targetVelocities=v_arm.tolist(),
                forces=forces, positionGains=kp, velocityGains=kd,
                physicsClientId=self.scene.client,
            )
            return
        p.setJointMotorControlArray(
            self.scene.robot, self._all_j, p.POSITION_CONTROL,
            targetPositions=q_arm.tolist() + hand,
            targetVelocities=v_arm.tolist() + self._zero_hand,
            forces=self._forces, positionGains=self._kp, velocityGains=self._kd,
            physicsClientId=self.scene.client,
        )
        self._hand_commanded = hand

    def _shake_free_base(self, q_end: np.ndarray, qh: np.ndarray, n_shake: int,
                         check_steps: int, check) -> None:
        """A free hand's shake: the base rotates about the tool frame's origin, by
        ``shake_amplitudes[0]`` about the world x axis and ``[1]`` about the world z axis
        (the arm's shake turns joints 6 and 7), on the same windowed profile."""
        cfg, dt = self.cfg, self.scene.time_step
        pal = p.getLinkState(self.scene.robot, self.palm_link, physicsClientId=self.scene.client)
        tool = self.model.description.tool
        r_palm = quat_to_matrix_array([pal[5][3], pal[5][0], pal[5][1], pal[5][2]])
        centre = np.asarray(pal[4]) + r_palm @ np.asarray(tool.position, dtype=np.float64)
        c0 = q_end[:3]
        r0 = quat_to_matrix_array([q_end[6], q_end[3], q_end[4], q_end[5]])
        ax, az = cfg.shake_amplitudes
        k = 0
        for s in range(0, n_shake, CONTROL_EVERY):
            u, _ = shake_profile((s + CONTROL_EVERY) * dt, n_shake * dt, cfg.shake_frequency)
            a, b = ax * u, az * u
            ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
            rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
            rz = np.array([[cb, -sb, 0], [sb, cb, 0], [0, 0, 1]])
            rr = rz @ rx
            w, x, y, z = matrix_to_quat_array(rr @ r0)
            pose = np.concatenate([centre + rr @ (c0 - centre), [x, y, z, w]])
            self._command(pose, np.zeros(7), qh)
            self._step(min(CONTROL_EVERY, n_shake - s))
            k += CONTROL_EVERY
            if k >= check_steps:
                k = 0
                check()

    def _iterations(self, n: int) -> None:
        p.setPhysicsEngineParameter(numSolverIterations=int(n), physicsClientId=self.scene.client)

    def _soft_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """A soft body's centre, velocity and tilt from its nodes; its blow-ups (see the
        module docstring) raise ``PHYSICS_BLOWUP``."""
        sc = self.scene
        nodes = sc.object_nodes()
        rest = sc.obj.rest_nodes
        why = soft_body_blowup(nodes, rest)
        if why is not None:
            raise _Stop(Outcome.PHYSICS_BLOWUP, f"{why}, in the {self._phase.replace('_', ' ')}")
        pos = nodes.mean(0)
        lin = np.zeros(3)
        if self._soft_prev is not None and self._sim_t > self._soft_prev[0]:
            t_prev, n_prev = self._soft_prev
            dt = self._sim_t - t_prev
            speed = float(np.linalg.norm(nodes - n_prev, axis=1).max()) / dt
            if speed > self.physics.blowup_speed:
                raise _Stop(Outcome.PHYSICS_BLOWUP, f"soft body exploded: a node moved at "
                                                    f"{speed:.1f} m/s, in the "
                                                    f"{self._phase.replace('_', ' ')}")
            lin = (pos - n_prev.mean(0)) / dt
        self._soft_prev = (self._sim_t, nodes)
        r = kabsch_rotation(rest, nodes)
        return pos, lin, math.acos(max(-1.0, min(1.0, float(r[2, 2]))))

    def _object_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        if self.scene.obj.soft:
            return self._soft_state()
        c, b = self.scene.client, self.scene.obj.body
        pos, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
        lin, _ = p.getBaseVelocity(b, physicsClientId=c)
        pos, lin = np.asarray(pos), np.asarray(lin)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(lin)) and np.all(np.isfinite(q))):
            raise _Stop(Outcome.PHYSICS_BLOWUP, "non-finite object state")
        speed = float(np.linalg.norm(lin))
        if speed > self.physics.blowup_speed or abs(pos[2]) > 10:
            raise _Stop(Outcome.PHYSICS_BLOWUP, f"object exploded: speed {speed:.1f} m/s at "
                                                f"{np.round(pos, 2).tolist()}")
        # tilt: angle between the world's up direction seen in the object's frame now and
        # at placement (for an upright object, whose placement is a pure yaw, this is the
        # angle between the object's z axis and the world's; a lying one is not tilted by
        # lying, nor by turning about the vertical)
        x, y, z, w = q
        up = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
        up0 = quat_to_matrix_array(self.scene.obj.quaternion)[2]  # at placement, (w, x, y, z)
        cos_tilt = float(up0[0] * up[0] + up0[1] * up[1] + up0[2] * up[2])
        return pos, lin, math.acos(max(-1.0, min(1.0, cos_tilt)))

    def _palm_z(self) -> float:
        return float(self._palm_position()[2])

    def _palm_position(self) -> np.ndarray:
        s = p.getLinkState(self.scene.robot, self.palm_link, physicsClientId=self.scene.client)
        pos = np.asarray(s[4], dtype=np.float64)
        if not math.isfinite(pos[2]) or abs(pos[2]) > 10:
            raise _Stop(Outcome.PHYSICS_BLOWUP, "non-finite or exploded robot state")
        return pos

    def _collision_check(self) -> None:
        sc = self.scene
        c = sc.client
        for cp in p.getContactPoints(sc.robot, sc.table, physicsClientId=c):
            if cp[3] in self.table_forbidden:
                raise _Stop(Outcome.COLLISION, f"{sc.index_link.get(cp[3], cp[3])} hit the table "
                                               f"during the approach")
        for ob in sc.obstacles:
            cps = p.getContactPoints(sc.robot, ob, physicsClientId=c)
            if cps:
                raise _Stop(Outcome.COLLISION, f"{sc.index_link.get(cps[0][3], cps[0][3])} hit an "
                                               f"obstacle")
        if sc.obj.pedestal >= 0:
            for cp in p.getContactPoints(sc.robot, sc.obj.pedestal, physicsClientId=c):
                if cp[3] in self.table_forbidden:
                    raise _Stop(Outcome.COLLISION, "the hand hit the pedestal")

    def _physics(self, plan: PlannedPath, recipe: GraspRecipe, timings: dict) -> tuple:
        sc, cfg, ph = self.scene, self.cfg, self.physics
        dt = sc.time_step  # PhysicsConfig.time_step, or a soft body's own
        self._all_j = self.arm_j + self.hand_j
        self._zero_hand = [0.0] * self.n_hand
        self._hand_commanded: list[float] | None = None  # the hand targets last commanded
        arm_force = [ph.arm_force] * self.n_arm
        self._forces = arm_force + recipe.efforts.tolist()
        wrist = [i for i, n in enumerate(self.hand_names) if n in recipe.wrist]
        for i in wrist:
            self._forces[self.n_arm + i] = max(self._forces[self.n_arm + i], ph.wrist_force)
        self._kp = [ph.arm_position_gain] * self.n_arm + [ph.finger_position_gain] * self.n_hand
        self._kd = [ph.arm_velocity_gain] * self.n_arm + [ph.finger_velocity_gain] * self.n_hand
        na = self.n_arm
        self._arm_motor = (self._forces[:na], self._kp[:na], self._kd[:na])  # arm-only commands
        q = plan.q
        qh = recipe.preshape.copy()
        if self.n_arm:
            sc.set_robot(np.concatenate([q[0], qh]))
        else:
            sc.set_robot(qh)
            sc.set_base(q[0][:3].tolist(), q[0][3:].tolist())
        obj0, _, _ = self._object_state()
        check_steps = max(CONTROL_EVERY, int(round(cfg.check_interval / dt)))
        sub = max(1, int(round(plan.dt / dt)))

        # settle at the start (free space: fewer solver iterations, see PhysicsConfig)
        self._iterations(ph.free_space_solver_iterations)
        self._command(q[0], np.zeros(q.shape[1]), qh)
        self._step(max(1, int(round(cfg.settle / dt))))

        def follow(i0: int, i1: int, qhand: np.ndarray, check) -> None:
            k = 0
            for i in range(i0, i1):
                v = (q[i + 1] - q[i]) / plan.dt
                for s in range(0, sub, CONTROL_EVERY):
                    a = min(1.0, (s + CONTROL_EVERY) / sub)
                    self._command(q[i] + a * (q[i + 1] - q[i]), v, qhand)
                    n = min(CONTROL_EVERY, sub - s)
                    self._step(n)
                    k += n
                    if k >= check_steps:
                        k = 0
                        check()

        def approach_check() -> None:
            pos, _, tilt = self._object_state()
            d = float(np.linalg.norm(pos - obj0))
            # a soft body's fitted rotation bends with it where the hand presses: not a tilt
            tilted = tilt > cfg.knock_tilt and not sc.obj.soft
            if d > cfg.knock_distance or tilted:
                raise _Stop(Outcome.COLLISION, f"the object was knocked before closure "
                                               f"(moved {d * 100:.1f} cm, tilted {tilt:.2f} rad)")
            self._collision_check()

        na = plan.n_approach
        self._phase = "approach"
        # the approach's last approach_contact_window seconds at full iterations
        i_near = max(0, min(na - 1, na - 1 - int(round(cfg.approach_contact_window / plan.dt))))
        follow(0, i_near, qh, approach_check)
        self._iterations(ph.solver_iterations)
        follow(i_near, na - 1, qh, approach_check)
        approach_check()

        # close
        qg = q[na - 1]
        zero = np.zeros(q.shape[1])
        targets = recipe.stage_targets()
        for i_st, (st, q_to) in enumerate(zip(recipe.stages, targets, strict=True)):
            self._phase = f"close{i_st + 1}"
            q_from = qh
            nr = max(1, int(round(st.duration * st.ramp / dt)))
            nt = max(nr, int(round(st.duration / dt)))
            for s in range(0, nr, CONTROL_EVERY * 2):
                a = min(1.0, (s + CONTROL_EVERY * 2) / nr)
                self._command(qg, zero, q_from + a * (q_to - q_from))
                self._step(min(CONTROL_EVERY * 2, nr - s))
            qh = q_to
            self._command(qg, zero, qh)
            if nt > nr:
                self._step(nt - nr)
            self._object_state()
        t0 = time.perf_counter()
        contacts = self._read_contacts()
        self._contacts = contacts
        if contacts is None:
            timings["quality"] = time.perf_counter() - t0
            raise _Stop(Outcome.NO_CONTACT, "the hand closed without touching the object")
        qual = self._quality(contacts)
        self._q = (qual.epsilon, qual.force_closure)
        timings["quality"] = time.perf_counter() - t0

        # lift
        z0 = float(obj0[2])
        palm0 = self._palm_z()
        self._track_start = (float(self._object_state()[0][2]), palm0)

        def lift_check() -> None:
            pos, _, _ = self._object_state()
            palm = self._palm_position()
            self._track.append((self._sim_t, self._phase, pos.copy(), palm))
            hand_rise = float(palm[2]) - palm0
            self._lift = float(pos[2] - z0)
            if hand_rise - self._lift > cfg.slip_margin:
                raise _Stop(Outcome.SLIPPED,
                            f"the object slipped during the {self._phase.replace('_', ' ')} (risen "
                            f"{self._lift * 100:.1f} cm, hand {hand_rise * 100:.1f} cm)")

        self._phase = "lift"
        follow(na - 1, len(q) - 1, qh, lift_check)
        lift_check()
        # hold
        q_end = q[-1]
        self._command(q_end, zero, qh)
        self._phase = "hold"
        n_hold = int(round(cfg.hold_duration / dt))
        for s in range(0, n_hold, check_steps):
            self._step(min(check_steps, n_hold - s))
            lift_check()
        # shake: sinusoids on the last two arm joints, velocity feed-forward
        n_shake = int(round(cfg.shake_duration / dt))
        shaken = n_shake > 0 and (self.n_arm == 0 or self.n_arm >= 2)
        if n_shake > 0 and self.n_arm == 0:
            self._phase = "shake"
            self._shake_free_base(q_end, qh, n_shake, check_steps, lift_check)
        elif n_shake > 0 and self.n_arm >= 2:
            self._phase = "shake"
            amp = np.zeros(self.n_arm)
            amp[-2], amp[-1] = cfg.shake_amplitudes
            k = 0
            big_t = n_shake * dt
            for s in range(0, n_shake, CONTROL_EVERY):
                t = (s + CONTROL_EVERY) * dt
                u, du = shake_profile(t, big_t, cfg.shake_frequency)
                self._command(q_end + amp * u, amp * du, qh)
                self._step(min(CONTROL_EVERY, n_shake - s))
                k += CONTROL_EVERY
                if k >= check_steps:
                    k = 0
                    lift_check()
        if shaken:
            # settle back to the centre: an object flung loose by the shake falls meanwhile
            self._phase = "settle_back"
            self._command(q_end, zero, qh)
            n_back = int(round(cfg.settle_back_duration / dt))
            for s in range(0, n_back, check_steps):
                self._step(min(check_steps, n_back - s))
                lift_check()
        lift_check()
        # still held: within 5 mm of the hand (exact contact flickers between steps)
        if sc.obj.soft:  # PyBullet gives no closest points to a soft body: its contacts
            touching = len(p.getContactPoints(sc.robot, sc.obj.body,
                                              physicsClientId=sc.client)) > 0
        else:
            touching = len(p.getClosestPoints(sc.robot, sc.obj.body, 0.005,
                                              physicsClientId=sc.client)) > 0
        need = cfg.success_fraction * cfg.lift_height
        if self._lift < need or not touching:
            raise _Stop(Outcome.SLIPPED, f"the object is risen {self._lift * 100:.1f} cm after "
                                         f"the shake (needs {need * 100:.1f} cm)"
                                         + ("" if touching else " and no longer touches the hand"))
        return contacts, qual.epsilon, qual.force_closure, self._lift

    # ------------------------------------------------------------------ contacts and quality
    def _read_contacts(self) -> ContactSet | None:
        sc = self.scene
        cps = p.getContactPoints(sc.robot, sc.obj.body, physicsClientId=sc.client)
        if not cps:
            return None
        pts = np.array([cp[6] for cp in cps], dtype=np.float64)  # on the object (B)
        nrm = -np.array([cp[7] for cp in cps], dtype=np.float64)  # B->A flipped: into object
        forces = np.array([cp[9] for cp in cps], dtype=np.float64)
        fingers = tuple(self.finger_by_link.get(cp[3], "hand") for cp in cps)
        self._contact_links = [cp[3] for cp in cps]
        return ContactSet(points=pts, normals=nrm, fingers=fingers, forces=forces)

    def _quality(self, contacts: ContactSet):
        """L1 epsilon of the contacts, merged per link (force-weighted mean point and normal)."""
        sc = self.scene
        links = np.asarray(self._contact_links)
        pts, nrms = [], []
        for li in np.unique(links):
            m = links == li
            w = contacts.forces[m]
            w = w / w.sum() if w.sum() > 1e-12 else np.full(m.sum(), 1.0 / m.sum())
            pts.append((contacts.points[m] * w[:, None]).sum(0))
            n = (contacts.normals[m] * w[:, None]).sum(0)
            nn = np.linalg.norm(n)
            nrms.append(n / nn if nn > 1e-9 else contacts.normals[m][0])
        mu = self.reward.friction
        if mu is None:
            mu = self.physics.hand_friction * sc.obj.friction
        pos, _, _ = self._object_state()
        center = pos + (sc.obj.center_offset if not sc.obj.spec.is_primitive else 0.0)
        return grasp_quality(np.asarray(pts), np.asarray(nrms), float(mu), center,
                             sc.obj.size_scale, self.reward.num_cone_edges)

    # ------------------------------------------------------------------ trace
    def _record(self) -> None:
        if self._trace is None:
            return
        if self._trace and self._sim_t - self._trace[-1][0] < 1.0 / 30.0 - 1e-9:
            return
        sc, c = self.scene, self.scene.client
        idx = [i for i in sorted(sc.index_link) if i >= 0]
        states = p.getLinkStates(sc.robot, idx, physicsClientId=c)
        pos = np.array([s[4] for s in states])
        quat = np.array([[s[5][3], s[5][0], s[5][1], s[5][2]] for s in states])
        if sc.obj.soft:
            pose = sc.object_pose()
            self._trace.append((self._sim_t, pos, quat, pose[:3], pose[3:]))
            return
        op, oq = p.getBasePositionAndOrientation(sc.obj.body, physicsClientId=c)
        self._trace.append((self._sim_t, pos, quat, np.array(op),
                            np.array([oq[3], oq[0], oq[1], oq[2]])))

    def _build_trace(self) -> RolloutTrace | None:
        tr = self._trace
        if not tr:
            return None
        sc = self.scene
        names = tuple(sc.index_link[i] for i in sorted(sc.index_link) if i >= 0)
        return RolloutTrace(
            times=np.array([t[0] for t in tr]), link_names=names,
            positions=np.stack([t[1] for t in tr]), quaternions=np.stack([t[2] for t in tr]),
            object_positions=np.stack([t[3] for t in tr]),
            object_quaternions=np.stack([t[4] for t in tr]),
        )

