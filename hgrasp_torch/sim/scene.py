"""The PyBullet scene: table, robot, one object (optionally on a pedestal) and obstacles.

The world is built once per :class:`Scene` (the robot's URDF loads in about 0.2 s); a trial
removes the previous object and obstacles, restores the robot, and places new ones. Objects
and obstacles never collide with the links the robot description filters (forearm, wrist).

A soft object (:attr:`ObjectSpec.is_soft`) needs PyBullet's deformable world
(``resetSimulation(RESET_USE_DEFORMABLE_WORLD)``); the scene builds that world only while
its object is soft, and the ordinary rigid world for every other object
(:meth:`Scene.use_world` rebuilds it when the kind changes), so rigid trials are the same
whatever soft trials ran before them. A soft body has no base pose: its position,
orientation and bounds come from its nodes (:meth:`Scene.object_nodes`,
:meth:`Scene.object_pose`, :meth:`Scene.object_bounds`). It is placed in its rest shape
just above the table and settled there (:data:`SOFT_SETTLE`) before anything observes it;
the world then steps at the body's own time step (:attr:`Scene.time_step`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from hgrasp_torch.exceptions import AssetError, PhysicsBlowUpError, SimulationError
from hgrasp_torch.geometry import matrix_to_quat_array, quat_to_matrix_array
from hgrasp_torch.sim.bullet_robot import (
    load_in_pybullet,
    pybullet_base_com_pose,
    pybullet_joint_indices,
    pybullet_link_indices,
)
from hgrasp_torch.sim.config import PhysicsConfig, SceneConfig
from hgrasp_torch.sim.grasps import ObjectGeometry
from hgrasp_torch.sim.objects import ObjectSpec, scaled_vtk

__all__ = ["Scene", "PlacedObject", "SOFT_SETTLE", "kabsch_rotation", "soft_body_blowup",
           "SOFT_WORKSPACE", "SOFT_MAX_STRETCH", "SOFT_SUNK_DEPTH", "SOFT_SUNK_NODES"]

#: Seconds a soft body settles on the table after it is placed in its rest shape (it sags
#: under its weight; after this its nodes move less than 1 mm/s).
SOFT_SETTLE = 0.3

#: A soft-body node farther than this (m) from the body's settled centre: a blow-up.
SOFT_WORKSPACE = 1.5

#: A soft body whose node spread exceeds this many times its settled spread: a blow-up.
SOFT_MAX_STRETCH = 4.0

#: A soft-body node deeper than this (m) below the table top has gone into the table.
SOFT_SUNK_DEPTH = 0.01

#: More than this share of a soft body's nodes into the table: it went through (a blow-up).
SOFT_SUNK_NODES = 0.2


def soft_body_blowup(nodes: np.ndarray, rest: np.ndarray) -> str | None:
    """Why a soft body's nodes (``n x 3``) show a blow-up against its settled ones
    (``rest``), or ``None``: non-finite nodes, a node farther than :data:`SOFT_WORKSPACE`
    from the settled centre, a spread beyond :data:`SOFT_MAX_STRETCH` times the settled
    one, or more than :data:`SOFT_SUNK_NODES` of the nodes deeper than
    :data:`SOFT_SUNK_DEPTH` below the table top (through the table)."""
    bad = ~np.isfinite(nodes).all(axis=1)
    if bad.any():
        return f"non-finite soft-body nodes ({int(bad.sum())} of {len(nodes)})"
    far = float(np.linalg.norm(nodes - rest.mean(0), axis=1).max())
    if far > SOFT_WORKSPACE:
        return f"soft body exploded: a node {far:.2f} m from where it settled"
    spread, spread0 = float(np.ptp(nodes, axis=0).max()), float(np.ptp(rest, axis=0).max())
    if spread > SOFT_MAX_STRETCH * spread0:
        return (f"soft body exploded: stretched to {spread * 100:.0f} cm ({spread0 * 100:.0f} "
                f"cm at rest)")
    sunk = float(np.mean(nodes[:, 2] < -SOFT_SUNK_DEPTH))
    if sunk > SOFT_SUNK_NODES:
        return (f"soft body went through the table: {sunk * 100:.0f}% of its nodes more than "
                f"{SOFT_SUNK_DEPTH * 100:.0f} cm below its top")
    return None


@dataclass(frozen=True)
class PlacedObject:
    """An object in the scene.

    Attributes:
        spec: what was loaded.
        body: PyBullet body id.
        pedestal: body id of its pedestal, or -1.
        position: ``3`` initial base position (world).
        quaternion: ``4`` initial orientation (w, x, y, z).
        geometry: what the scripted operator knows (bounding-box centre, top, half width, yaw).
        center_offset: ``3`` bounding-box centre minus base position at placement (world).
        friction: the object's lateral friction in the simulation.
        size_scale: a characteristic radius (m) for torque scaling in the quality metric.
        rest_nodes: a soft body's ``n x 3`` node positions (world) after it settled, the
            reference of its pose (:meth:`Scene.object_pose`); ``None`` for rigid objects.
    """

    spec: ObjectSpec
    body: int
    pedestal: int
    position: np.ndarray
    quaternion: np.ndarray
    geometry: ObjectGeometry
    center_offset: np.ndarray
    friction: float
    size_scale: float
    rest_nodes: np.ndarray | None = None

    @property
    def soft(self) -> bool:
        """A soft body (its state comes from its nodes)."""
        return self.rest_nodes is not None


def kabsch_rotation(reference: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The ``3 x 3`` rotation that best maps ``reference`` points (``n x 3``, centred on
    their mean) onto ``current`` ones (least squares, Kabsch; a proper rotation)."""
    a = reference - reference.mean(0)
    b = current - current.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _box_cuts_segments(center: np.ndarray, half: np.ndarray, yaw: float, start: np.ndarray,
                       ends: np.ndarray) -> bool:
    """Whether a box (``center``, half extents ``half``, turned by ``yaw`` about z) meets any
    segment from ``start`` to a row of ``ends`` (slab test in the box's frame)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    rot_t = np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])  # world -> box
    a = rot_t @ (start - center)
    b = (ends - center) @ rot_t.T
    d = b - a  # k x 3
    t0, t1 = np.zeros(len(d)), np.ones(len(d))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / d[:, k]
            lo, hi = (-half[k] - a[k]) * inv, (half[k] - a[k]) * inv
            near, far = np.minimum(lo, hi), np.maximum(lo, hi)
            parallel = d[:, k] == 0
            inside = abs(a[k]) <= half[k]
            near = np.where(parallel, np.where(inside, -np.inf, np.inf), near)
            far = np.where(parallel, np.where(inside, np.inf, -np.inf), far)
            t0, t1 = np.maximum(t0, near), np.minimum(t1, far)
    return bool(np.any(t0 <= t1))


def _xyzw(q_wxyz: Sequence[float]) -> list[float]:
    return [float(q_wxyz[1]), float(q_wxyz[2]), float(q_wxyz[3]), float(q_wxyz[0])]


class Scene:
    """A PyBullet world with a table (top at z = 0), the robot and one object.

    Args:
        model: the robot's :class:`~hgrasp_torch.kinematics.RobotModel` (it loads the combined
            URDF).
        physics: the physics setting.
        scene: object and obstacle placement.
        gui: open PyBullet's GUI instead of DIRECT.
        deformable: build the deformable world from the start (for a soft object;
            :meth:`place_object` switches the world to the object's kind in any case).

    Raises:
        SimulationError: PyBullet could not connect.
        AssetError: the robot's URDF could not be loaded.
    """

    def __init__(
        self, model, physics: PhysicsConfig, scene: SceneConfig, gui: bool = False,
        deformable: bool = False,
    ) -> None:
        self.model = model
        self.physics = physics
        self.config = scene
        self.deformable = bool(deformable)
        #: the physics step (s) now: ``physics.time_step``, or a soft body's own
        #: (:attr:`SoftBodySpec.time_step`) while one is in the scene
        self.time_step = physics.time_step
        mode = p.GUI if gui else p.DIRECT
        self.client = p.connect(mode)
        if self.client < 0:
            raise SimulationError("could not connect to PyBullet; is another GUI open?")
        c = self.client
        try:
            self._build_world()
        except p.error as exc:
            p.disconnect(c)
            raise AssetError(f"could not load the robot's URDF {model.urdf_path}: {exc}") from exc
        self.obj: PlacedObject | None = None
        self.obstacles: list[int] = []
        self.obstacle_boxes: np.ndarray = np.zeros((0, 10))

    # ------------------------------------------------------------------ building
    def _build_world(self) -> None:
        c, ph, sc = self.client, self.physics, self.config
        # the soft-body parameters this world's elastic forces carry: PyBullet adds each soft
        # body to the world's first force of its kind, with that force's parameters
        self._world_soft = None
        self.time_step = ph.time_step
        if self.deformable:
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=c)
        else:
            p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -ph.gravity, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=ph.time_step, numSolverIterations=ph.solver_iterations,
            enableConeFriction=int(ph.cone_friction), deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        he = sc.table_half_extents
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=[0.75, 0.7, 0.6, 1],
                                  physicsClientId=c)
        self.table = p.createMultiBody(0, col, vis, [sc.table_center_xy[0], sc.table_center_xy[1],
                                                     -he[2]], physicsClientId=c)
        p.changeDynamics(self.table, -1, lateralFriction=ph.table_friction,
                         spinningFriction=ph.spinning_friction, physicsClientId=c)
        self.robot = load_in_pybullet(self.model, c)
        self.joint_indices = list(pybullet_joint_indices(self.model, self.robot, c))
        self.link_index = dict(pybullet_link_indices(self.model, self.robot, c))
        self.index_link = {v: k for k, v in self.link_index.items()}
        n_links = p.getNumJoints(self.robot, physicsClientId=c)
        for i in range(-1, n_links):
            p.changeDynamics(self.robot, i, lateralFriction=ph.hand_friction,
                             spinningFriction=ph.spinning_friction, physicsClientId=c)
        self.filtered_links = [self.link_index[n] for n in
                               self.model.description.collision_filtered_links
                               if n in self.link_index]
        for li in self.filtered_links:
            p.setCollisionFilterPair(self.robot, self.table, li, -1, 0, physicsClientId=c)
        self.n_arm = self.model.n_arm
        self.arm_links = {self.link_index[n] for n in self.link_index
                          if n.startswith("lbr_")} | ({-1} if self.n_arm else set())
        # a free hand (no arm, base not fixed): its root is carried by a JOINT_FIXED
        # constraint to the world, moved with changeConstraint (set_base / move_base)
        self.base_constraint = -1
        if not self.model.description.fixed_base:
            pos, orn = pybullet_base_com_pose(self.model)
            self.base_constraint = p.createConstraint(
                self.robot, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                childFrameOrientation=orn, physicsClientId=c)
            p.changeConstraint(self.base_constraint, pos, orn, maxForce=ph.base_force,
                               physicsClientId=c)
        self._clean_state = p.saveState(physicsClientId=c)

    def use_world(self, deformable: bool, rebuild: bool = False) -> None:
        """Makes the world deformable (for a soft object) or rigid (for any other), building
        it again when it is the other kind (or ``rebuild``): the object and obstacles are
        removed and the robot is at its clean state, as after :meth:`clear`.

        Raises:
            AssetError: the robot's URDF could not be loaded again.
        """
        if bool(deformable) == self.deformable and not rebuild:
            return
        self.obj, self.obstacles = None, []
        self.obstacle_boxes = np.zeros((0, 10))
        self.deformable = bool(deformable)
        try:
            self._build_world()
        except p.error as exc:
            raise AssetError(f"could not load the robot's URDF {self.model.urdf_path}: "
                             f"{exc}") from exc

    def _filter(self, body: int) -> None:
        for li in self.filtered_links:
            p.setCollisionFilterPair(self.robot, body, li, -1, 0, physicsClientId=self.client)

    # ------------------------------------------------------------------ trial setup
    def clear(self) -> None:
        """Removes the object, its pedestal and the obstacles; restores the clean robot state
        (joint states, motors at home, a free base's constraint target)."""
        c = self.client
        if self.obj is not None:
            p.removeBody(self.obj.body, physicsClientId=c)
            if self.obj.pedestal >= 0:
                p.removeBody(self.obj.pedestal, physicsClientId=c)
        for b in self.obstacles:
            p.removeBody(b, physicsClientId=c)
        self.obj, self.obstacles = None, []
        self.obstacle_boxes = np.zeros((0, 10))
        p.restoreState(self._clean_state, physicsClientId=c)
        # restoreState leaves motor commands and constraint targets as the last rollout set
        # them: without these a rollout depended on which rollout ran before it
        self.release_motors(self.model.home.detach().cpu().numpy())
        if self.base_constraint >= 0:
            self.move_base(*pybullet_base_com_pose(self.model))

    def set_robot(self, q: np.ndarray) -> None:
        """Teleports all actuated joints (``J``, model order) with zero velocity."""
        c = self.client
        for j, v in zip(self.joint_indices, q, strict=True):
            p.resetJointState(self.robot, j, float(v), 0.0, physicsClientId=c)

    def release_motors(self, q: np.ndarray) -> None:
        """Puts every joint motor in one canonical state: hold ``q`` (position control at
        the arm's force and gains), whatever targets, forces and gains a rollout's grasp
        type left (``restoreState`` and ``resetJointState`` keep them; a trial re-run in a
        fresh process, by a resumed run, differed from the uninterrupted run's)."""
        n = len(self.joint_indices)
        ph = self.physics
        p.setJointMotorControlArray(self.robot, list(self.joint_indices), p.POSITION_CONTROL,
                                    targetPositions=[float(v) for v in q],
                                    targetVelocities=[0.0] * n,
                                    forces=[ph.arm_force] * n,
                                    positionGains=[ph.arm_position_gain] * n,
                                    velocityGains=[ph.arm_velocity_gain] * n,
                                    physicsClientId=self.client)

    def move_base(self, com_position: Sequence[float], com_orientation_xyzw: Sequence[float]
                  ) -> None:
        """A free hand: the base constraint's target (PyBullet's base COM pose)."""
        if self.base_constraint < 0:
            raise SimulationError("move_base: this robot's base is fixed (it has no free base)")
        p.changeConstraint(self.base_constraint, list(com_position), list(com_orientation_xyzw),
                           maxForce=self.physics.base_force, physicsClientId=self.client)

    def set_base(self, com_position: Sequence[float], com_orientation_xyzw: Sequence[float]
                 ) -> None:
        """A free hand: teleports the base (COM pose) at rest and holds it there."""
        c = self.client
        p.resetBasePositionAndOrientation(self.robot, list(com_position),
                                          list(com_orientation_xyzw), physicsClientId=c)
        p.resetBaseVelocity(self.robot, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self.move_base(com_position, com_orientation_xyzw)

    def place_object(self, spec: ObjectSpec, xy: Sequence[float], yaw: float) -> PlacedObject:
        """Loads ``spec`` resting on the table (or its pedestal) at ``xy`` with ``yaw``.

        A soft body is placed in its rest shape just above the table, in the deformable
        world (built first if the world is rigid), and settled for :data:`SOFT_SETTLE`
        seconds; its geometry is read from its settled nodes.

        Raises:
            AssetError: a URDF or mesh file could not be loaded.
        """
        # a soft body whose parameters differ from those of the soft bodies this world has
        # held needs a fresh world (PyBullet would give it the first body's elasticity)
        stale = spec.is_soft and self._world_soft not in (None, spec.soft)
        if spec.is_soft != self.deformable or stale:
            if self.obj is not None or self.obstacles:
                self.clear()
            self.use_world(spec.is_soft, rebuild=stale)
        if spec.is_soft:
            return self._place_soft(spec, xy, yaw)
        c = self.client
        base_q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        if spec.lying:
            # lay the primitive's z axis along the object's x axis: rotate 90 deg about y
            ly = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])
            base_q = _qmul(base_q, ly)
        pedestal = -1
        support = 0.0
        if spec.pedestal is not None:
            pedestal, support = self._pedestal(spec, xy)
        body = self._load_body(spec, base_q)
        # rest the object: its lowest point on the support
        aabb_min, aabb_max = p.getAABB(body, -1, physicsClientId=c)
        pos0, _ = p.getBasePositionAndOrientation(body, physicsClientId=c)
        if spec.pedestal is not None and spec.shape == "sphere":
            r = spec.size[0]
            rr = spec.pedestal.ring_radius
            z_center = support + math.sqrt(max(r * r - rr * rr, 0.0))
            z = z_center  # primitive frame is its centre
        else:
            z = pos0[2] - aabb_min[2] + support + 1e-4
        pos = np.array([xy[0], xy[1], z], dtype=np.float64)
        p.resetBasePositionAndOrientation(body, pos.tolist(), _xyzw(base_q), physicsClientId=c)
        self._filter(body)
        aabb_min, aabb_max = (np.array(v) for v in p.getAABB(body, -1, physicsClientId=c))
        if spec.shape == "urdf":  # multi-link URDFs: union of all links
            for li in range(p.getNumJoints(body, physicsClientId=c)):
                lo, hi = p.getAABB(body, li, physicsClientId=c)
                aabb_min, aabb_max = np.minimum(aabb_min, lo), np.maximum(aabb_max, hi)
        center = 0.5 * (aabb_min + aabb_max)
        if spec.is_primitive:
            center = pos.copy()
        half = 0.5 * (aabb_max - aabb_min)
        if spec.is_primitive and spec.shape != "box":
            half_width = float(spec.local_half_extents()[:2].min())
        elif spec.shape == "box":
            half_width = float(min(spec.size[0], spec.size[1]))
        else:
            half_width = float(min(half[0], half[1]))
        geometry = ObjectGeometry(center=center, top=float(aabb_max[2]), half_width=half_width,
                                  yaw=float(yaw), is_box=spec.shape == "box")
        dyn = p.getDynamicsInfo(body, -1, physicsClientId=c)
        self.obj = PlacedObject(
            spec=spec, body=body, pedestal=pedestal, position=pos, quaternion=base_q,
            geometry=geometry, center_offset=center - pos, friction=float(dyn[1]),
            size_scale=float(max(half.max(), 0.01)),
        )
        return self.obj

    def _place_soft(self, spec: ObjectSpec, xy: Sequence[float], yaw: float) -> PlacedObject:
        c = self.client
        assert spec.soft is not None and spec.mass is not None and spec.friction is not None
        base_q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        mesh = scaled_vtk(spec.path, tuple(spec.size))
        z = spec.size[2] + spec.soft.collision_margin + 1e-3
        try:
            body = p.loadSoftBody(str(mesh), basePosition=[float(xy[0]), float(xy[1]), z],
                                  baseOrientation=_xyzw(base_q), scale=1.0,
                                  mass=float(spec.mass), frictionCoeff=float(spec.friction),
                                  physicsClientId=c, **spec.soft.load_kwargs())
        except p.error as exc:
            raise AssetError(f"object {spec.name!r}: PyBullet could not load the soft body "
                             f"{spec.path} ({exc})") from exc
        if body < 0:
            raise AssetError(f"object {spec.name!r}: PyBullet could not load {spec.path}")
        self._world_soft = spec.soft
        self.time_step = float(spec.soft.time_step)
        p.setPhysicsEngineParameter(fixedTimeStep=self.time_step, physicsClientId=c)
        p.changeVisualShape(body, -1, rgbaColor=list(spec.color), physicsClientId=c)
        self._filter(body)
        for _ in range(max(1, int(round(SOFT_SETTLE / self.time_step)))):
            p.stepSimulation(physicsClientId=c)
        nodes = self._nodes(body)
        # against the box it was placed in (the mesh fills it, centred on its position)
        placed = np.array([float(xy[0]), float(xy[1]), z])
        half = np.asarray(spec.size, dtype=np.float64)
        why = soft_body_blowup(nodes, np.stack([placed - half, placed + half]))
        if why is not None:
            raise PhysicsBlowUpError(f"object {spec.name!r}: {why} while it settled on the "
                                     "table (its soft-body parameters are unstable)")
        lo, hi = nodes.min(0), nodes.max(0)
        center = nodes.mean(0)
        geometry = ObjectGeometry(center=center.copy(), top=float(hi[2]),
                                  half_width=float(min(spec.size[0], spec.size[1])),
                                  yaw=float(yaw), is_box=False)
        self.obj = PlacedObject(
            spec=spec, body=body, pedestal=-1, position=center.copy(), quaternion=base_q,
            geometry=geometry, center_offset=np.zeros(3), friction=float(spec.friction),
            size_scale=float(max(0.5 * (hi - lo).max(), 0.01)), rest_nodes=nodes,
        )
        return self.obj

    def _nodes(self, body: int) -> np.ndarray:
        _, verts = p.getMeshData(body, -1, flags=p.MESH_DATA_SIMULATION_MESH,
                                 physicsClientId=self.client)
        return np.asarray(verts, dtype=np.float64).reshape(-1, 3)

    def _load_body(self, spec: ObjectSpec, q_wxyz: np.ndarray) -> int:
        c = self.client
        orn = _xyzw(q_wxyz)
        try:
            if spec.shape == "urdf":
                body = p.loadURDF(str(spec.path), [0, 0, 1.0], orn, globalScaling=spec.scale,
                                  physicsClientId=c)
            else:
                if spec.shape == "box":
                    kw = {"halfExtents": list(spec.size)}
                    geom = p.GEOM_BOX
                elif spec.shape == "sphere":
                    kw, geom = {"radius": spec.size[0]}, p.GEOM_SPHERE
                elif spec.shape == "cylinder":
                    kw, geom = {"radius": spec.size[0], "height": spec.size[1]}, p.GEOM_CYLINDER
                elif spec.shape == "capsule":
                    kw, geom = {"radius": spec.size[0], "height": spec.size[1]}, p.GEOM_CAPSULE
                else:  # mesh
                    kw = {"fileName": str(spec.path), "meshScale": [spec.scale] * 3}
                    geom = p.GEOM_MESH
                col = p.createCollisionShape(geom, physicsClientId=c, **kw)
                vkw = dict(kw)
                if geom == p.GEOM_CYLINDER or geom == p.GEOM_CAPSULE:
                    vkw = {"radius": spec.size[0], "length": spec.size[1]}
                vis = p.createVisualShape(geom, rgbaColor=list(spec.color), physicsClientId=c,
                                          **vkw)
                body = p.createMultiBody(spec.mass or 0.1, col, vis, [0, 0, 1.0], orn,
                                         physicsClientId=c)
        except p.error as exc:
            raise AssetError(f"object {spec.name!r}: PyBullet could not load it ({exc})") from exc
        if body < 0:
            raise AssetError(f"object {spec.name!r}: PyBullet could not load {spec.path}")
        dyn = {"spinningFriction": spec.spinning_friction,
               "rollingFriction": spec.rolling_friction}
        if spec.friction is not None:
            dyn["lateralFriction"] = spec.friction
        if spec.mass is not None and spec.shape == "urdf":
            dyn["mass"] = spec.mass
        for li in range(-1, p.getNumJoints(body, physicsClientId=c)):
            p.changeDynamics(body, li, physicsClientId=c, **dyn)
        return body

    def _pedestal(self, spec: ObjectSpec, xy: Sequence[float]) -> tuple[int, float]:
        c, ped = self.client, spec.pedestal
        assert ped is not None
        n = 3
        ang = [2 * math.pi * k / n for k in range(n)]
        col = p.createCollisionShapeArray(
            [p.GEOM_CYLINDER] * n, radii=[ped.post_radius] * n, lengths=[ped.post_height] * n,
            collisionFramePositions=[[ped.ring_radius * math.cos(a), ped.ring_radius * math.sin(a),
                                      0.0] for a in ang],
            physicsClientId=c,
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_CYLINDER] * n, radii=[ped.post_radius] * n, lengths=[ped.post_height] * n,
            visualFramePositions=[[ped.ring_radius * math.cos(a), ped.ring_radius * math.sin(a),
                                   0.0] for a in ang],
            rgbaColors=[[0.4, 0.4, 0.4, 1]] * n, physicsClientId=c,
        )
        body = p.createMultiBody(0, col, vis, [xy[0], xy[1], ped.post_height / 2],
                                 physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self.physics.table_friction,
                         physicsClientId=c)
        self._filter(body)
        return body, ped.post_height

    def place_obstacles(self, rng: np.random.Generator, n: int,
                        keep_visible_from: np.ndarray | None = None) -> np.ndarray:
        """Places ``n`` static boxes around the object at random azimuths.

        Args:
            rng: the draws of azimuth and distance.
            n: number of boxes.
            keep_visible_from: a viewpoint (the camera) the boxes must not hide the object
                from: a draw whose box cuts a line of sight from it to the object's
                bounding box (27 points: corners, edge and face centres, centre) is drawn
                again, up to 64 times (then the last draw stands). Draws that hide nothing
                are the same as without it.

        Returns:
            ``n x 10`` boxes ``[cx, cy, cz, hx, hy, hz, qw, qx, qy, qz]``.
        """
        c, sc = self.client, self.config
        if self.obj is None or n == 0:
            return self.obstacle_boxes
        he = np.asarray(sc.obstacle_half_extents, dtype=np.float64)
        targets = None
        if keep_visible_from is not None:
            lo, hi = self.object_bounds()
            grid = np.array([[a, b, d] for a in (0.0, 0.5, 1.0) for b in (0.0, 0.5, 1.0)
                             for d in (0.0, 0.5, 1.0)])
            targets = lo + grid * (hi - lo)  # 27: corners, edge and face centres, centre
            eye = np.asarray(keep_visible_from, dtype=np.float64).reshape(3)
        boxes = []
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he.tolist(), physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=he.tolist(),
                                  rgbaColor=[0.5, 0.5, 0.55, 1], physicsClientId=c)
        for _ in range(n):
            for _attempt in range(64):
                az = rng.uniform(-math.pi, math.pi)
                d = rng.uniform(*sc.obstacle_distance)
                cxy = self.obj.position[:2] + d * np.array([math.cos(az), math.sin(az)])
                yaw = az  # long side tangent to the circle around the object
                center = np.array([cxy[0], cxy[1], he[2]])
                if targets is None or not _box_cuts_segments(center, he, yaw, eye, targets):
                    break
            q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
            b = p.createMultiBody(0, col, vis, center.tolist(), _xyzw(q), physicsClientId=c)
            self._filter(b)
            self.obstacles.append(b)
            boxes.append(np.concatenate([center, he, q]))
        self.obstacle_boxes = np.asarray(boxes).reshape(-1, 10)
        return self.obstacle_boxes

    # ------------------------------------------------------------------ queries
    def object_pose(self) -> np.ndarray:
        """``7`` current object pose ``[x, y, z, qw, qx, qy, qz]``; a soft body's is the
        mean of its nodes and the placement's orientation turned by the rotation that best
        maps its settled nodes onto the current ones (:func:`kabsch_rotation`)."""
        assert self.obj is not None
        if self.obj.soft:
            nodes = self.object_nodes()
            r = kabsch_rotation(self.obj.rest_nodes, nodes)
            q = matrix_to_quat_array(r @ quat_to_matrix_array(self.obj.quaternion))
            return np.concatenate([nodes.mean(0), q])
        pos, q = p.getBasePositionAndOrientation(self.obj.body, physicsClientId=self.client)
        return np.array([*pos, q[3], q[0], q[1], q[2]])

    def object_nodes(self) -> np.ndarray:
        """A soft body's ``n x 3`` node positions now (world frame).

        Raises:
            SimulationError: the object is rigid (it has no nodes).
        """
        assert self.obj is not None
        if not self.obj.soft:
            raise SimulationError(f"object {self.obj.spec.name!r} is rigid: it has no nodes")
        return self._nodes(self.obj.body)

    def object_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's axis-aligned bounds now, ``(lo, hi)`` (a soft body's: its nodes')."""
        assert self.obj is not None
        if self.obj.soft:
            nodes = self.object_nodes()
            return nodes.min(0), nodes.max(0)
        lo, hi = p.getAABB(self.obj.body, physicsClientId=self.client)
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    def close(self) -> None:
        """Disconnects from PyBullet (idempotent)."""
        if self.client is not None and self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])
