"""Batched, differentiable kinematics of a robot description on pytorch-kinematics.

:class:`RobotModel` loads the combined URDF of a :class:`RobotDescription` into one
pytorch-kinematics chain and exposes

- forward kinematics of any links and of the description's body points (batched over any
  leading dimensions, differentiable),
- the tool frame's pose (the frame theta refers to),
- batched damped-least-squares inverse kinematics of the arm (:meth:`RobotModel.ik`) with
  the hand held at a fixed posture,
- the mapping from its canonical joint order to PyBullet's joint indices.

Canonical joint order: the arm joints in the description's order, then the hand's actuated
joints in the order they appear in the hand URDF (which is PyBullet's order for that URDF).
``q`` tensors always use this order; ``J = J_arm + J_hand``.

World frame: z up, the table top at z = 0. The root link's URDF frame sits at the
description's base pose. PyBullet reports and sets a base by its centre of mass (for the iiwa
offset (-0.1, 0, 0.07) from the URDF frame): :meth:`RobotModel.load_in_pybullet` and
:meth:`RobotModel.pybullet_base_com_pose` handle that.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytorch_kinematics as pk
import torch
from torch import Tensor

from hgrasp_torch.exceptions import (
    ConfigError,
    KinematicsError,
    NonFiniteError,
    ShapeError,
    UnreachableError,
)
from hgrasp_torch.kinematics.dls_numpy import (
    DAMPING_SWITCH,
    ArmChainNP,
    dls_np,
    rotation_error_np,
)
from hgrasp_torch.kinematics.robot import DEFAULT_ROBOT, RobotDescription
from hgrasp_torch.kinematics.rotations import (
    matrix_to_quat,
    pose_to_matrix,
    quat_normalize,
    rotation_error,
)

__all__ = ["IKResult", "RobotModel"]

#: Weighted pose error (m) below which a problem switches to the small damping (one constant
#: for both backends).
_DAMPING_SWITCH = DAMPING_SWITCH

#: IK / joint-path backends: "auto" (NumPy where it applies, else torch), "torch", "numpy"
BACKENDS = ("auto", "torch", "numpy")

#: hand postures whose root -> tool transform :meth:`RobotModel.tool_in_root` keeps
_TOOL_CACHE_SIZE = 32


class IKResult(NamedTuple):
    """Result of a batched IK solve.

    Attributes:
        q: ``B x J_arm`` arm joint angles (the best restart per target; within limits).
        position_error: ``B`` tool-frame position error (m).
        rotation_error: ``B`` tool-frame rotation error (rad).
        success: ``B`` bool, both errors within tolerance.
    """

    q: Tensor
    position_error: Tensor
    rotation_error: Tensor
    success: Tensor


def _check_finite(name: str, x: Tensor) -> None:
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[:3].tolist()
        raise NonFiniteError(
            f"{name} holds NaN or infinite values (first at indices {bad}); expected finite "
            f"numbers; check the caller's inputs"
        )


def urdf_origin_matrix(el: ET.Element | None, dtype: torch.dtype = torch.float64) -> Tensor:
    """``4 x 4`` transform of a URDF ``<origin xyz rpy>`` (fixed-axis roll, pitch, yaw)."""
    xyz = [0.0, 0.0, 0.0]
    rpy = [0.0, 0.0, 0.0]
    if el is not None:
        xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    m = torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, xyz[0]],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, xyz[1]],
            [-sp, cp * sr, cp * cr, xyz[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=dtype,
    )
    return m


class RobotModel:
    """Kinematics of one robot description (arm + hand, or a free hand).

    Args:
        description: a :class:`RobotDescription`, or a name/path for
            :meth:`RobotDescription.load`.
        dtype: floating dtype of every tensor the model returns (float64 by default).
        device: torch device.

    Attributes:
        description: the robot description.
        urdf_path: the combined URDF both PyBullet and pytorch-kinematics load.
        chain: the pytorch-kinematics chain.
        joint_names: ``J`` actuated joints, arm first, then hand.
        arm_joint_names: ``J_arm`` (empty for a free hand).
        hand_joint_names: ``J_hand``.
        hand_link_names: the links of the hand's URDF.
        finger_joint_names: finger -> its actuated joints from the palm to the tip.
        link_names: every link (frame) of the chain.
        lower, upper: ``J`` joint limits (rad) from the URDFs.
        effort, velocity: ``J`` effort (N m) and velocity (rad/s) limits from the URDFs.
        home: ``J`` home configuration (arm home + hand rest).
        rest: ``J`` rest configuration (arm rest + hand rest).
        body_point_links: ``B`` link of each body point.
        body_point_offsets: ``B x 3`` body point offsets in their links' frames.
        body_point_radii: ``B`` radius of each body point (m).

    Example::

        model = RobotModel("iiwa_shadow")
        q = model.home.expand(16, -1)
        pos, quat = model.tool_pose(q)                 # 16 x 3, 16 x 4
        res = model.ik(pos, quat)                      # IKResult, res.q: 16 x 7
    """

    def __init__(
        self,
        description: RobotDescription | str | os.PathLike[str] = DEFAULT_ROBOT,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        if not isinstance(description, RobotDescription):
            description = RobotDescription.load(description)
        self.description = description
        self.dtype = dtype
        self.device = torch.device(device)
        self.urdf_path: Path = description.urdf_path()
        text = self.urdf_path.read_text()
        try:
            chain = pk.build_chain_from_urdf(text.encode())
        except Exception as exc:  # pk raises assorted errors for malformed files
            raise ConfigError(
                f"pytorch-kinematics could not build a chain from {self.urdf_path} ({exc})"
            ) from exc
        self.chain = chain.to(dtype=dtype, device=self.device)
        tk = dict(dtype=dtype, device=self.device)
        self._exact_offsets(ET.fromstring(text))

        pk_names = list(self.chain.get_joint_parameter_names())
        arm = list(description.arm_joint_names)
        root = ET.fromstring(text)
        self._xml_joints = {j.get("name"): j for j in root.findall("joint")}
        hand_xml = ET.parse(description.hand.urdf_file).getroot()
        hand = [
            j.get("name", "")
            for j in hand_xml.findall("joint")
            if j.get("type") != "fixed" and j.get("name") in pk_names
        ]
        #: links that come from the hand's URDF (move with the hand, not the arm)
        self.hand_link_names: frozenset[str] = frozenset(
            lk.get("name", "") for lk in hand_xml.findall("link")
        )
        names = arm + hand
        if sorted(names) != sorted(pk_names):
            raise ConfigError(
                f"{description.source}: the chain's actuated joints {sorted(pk_names)} do not "
                f"match arm.joints + the hand's joints {sorted(names)}; list every arm joint"
            )
        self.joint_names: tuple[str, ...] = tuple(names)
        self.arm_joint_names: tuple[str, ...] = tuple(arm)
        self.hand_joint_names: tuple[str, ...] = tuple(hand)
        self.n_arm = len(arm)
        self.n_hand = len(hand)
        self.n_joints = len(names)
        # canonical q -> pk th: th[..., i] = q[..., perm[i]]
        self._pk_perm = torch.tensor([names.index(n) for n in pk_names], device=self.device)

        lo, hi = self.chain.get_joint_limits()
        eff_lo, eff_hi = self.chain.get_joint_effort_limits()
        vel_lo, vel_hi = self.chain.get_joint_velocity_limits()
        inv = [pk_names.index(n) for n in names]
        self.lower = torch.tensor([lo[i] for i in inv], **tk)
        self.upper = torch.tensor([hi[i] for i in inv], **tk)
        self.effort = torch.tensor([eff_hi[i] for i in inv], **tk)
        self.velocity = torch.tensor([vel_hi[i] for i in inv], **tk)

        hand_rest = torch.zeros(self.n_hand, **tk)
        for jn, v in description.hand.rest.items():
            if jn in hand:
                hand_rest[hand.index(jn)] = v
        hand_rest = torch.clamp(hand_rest, self.lower[self.n_arm :], self.upper[self.n_arm :])
        if description.arm is not None:
            arm_home = torch.tensor(description.arm.home, **tk)
            arm_rest = torch.tensor(description.arm.rest, **tk)
            for label, v in (("home", arm_home), ("rest", arm_rest)):
                bad = (v < self.lower[: self.n_arm] - 1e-9) | (v > self.upper[: self.n_arm] + 1e-9)
                if bad.any():
                    raise ConfigError(
                        f"{description.source}: arm.{label} {v.tolist()} violates the joint "
                        f"limits of {[arm[i] for i in bad.nonzero().flatten().tolist()]}; "
                        f"expected values within {self.lower[: self.n_arm].tolist()} .. "
                        f"{self.upper[: self.n_arm].tolist()}"
                    )
        else:
            arm_home = arm_rest = torch.zeros(0, **tk)
        self.hand_rest = hand_rest
        self.home = torch.cat([arm_home, hand_rest])
        self.rest = torch.cat([arm_rest, hand_rest])

        self.link_names: tuple[str, ...] = tuple(self.chain.get_frame_names(exclude_fixed=False))
        self._frame_index = {n: i for n, i in self.chain.frame_to_idx.items()}

        self.base_position = torch.tensor(description.base_position, **tk)
        self.base_quaternion = torch.tensor(description.base_quaternion, **tk)
        self._base = pose_to_matrix(self.base_position, self.base_quaternion)

        tool = description.tool
        self._tool_link = tool.link
        self._tool_offset = pose_to_matrix(
            torch.tensor(tool.position, **tk), torch.tensor(tool.quaternion, **tk)
        )

        bl, bo, br = [], [], []
        for lk, pts in description.body_points.items():
            for p in pts:
                bl.append(lk)
                bo.append(p[:3])
                br.append(p[3])
        self.body_point_links: tuple[str, ...] = tuple(bl)
        self.body_point_offsets = torch.tensor(bo, **tk).reshape(-1, 3)
        self.body_point_radii = torch.tensor(br, **tk).reshape(-1)
        self._bp_links_unique = tuple(dict.fromkeys(bl))
        self._bp_link_slot = torch.tensor(
            [self._bp_links_unique.index(lk) for lk in bl], dtype=torch.long, device=self.device
        )

        self._arm_chain = self._build_arm_chain() if self.n_arm else None

        # finger -> the actuated joints between the hand's root and the finger's tip
        by_child = {j.find("child").get("link"): j for j in self._xml_joints.values()}  # type: ignore[union-attr]
        fj: dict[str, tuple[str, ...]] = {}
        palm = {description.tool.link}  # the palm the tool frame is fixed to
        for name, spec in description.fingers.items():
            joints, link = [], spec.tip
            while link in by_child and link not in palm and link != description.hand.root_link:
                j = by_child[link]
                if j.get("name") in self.hand_joint_names:
                    joints.append(j.get("name", ""))
                link = j.find("parent").get("link")  # type: ignore[union-attr]
            fj[name] = tuple(reversed(joints))
        #: finger name -> its joints (knuckle to tip), e.g. ``index: (rh_FFJ4, ..., rh_FFJ1)``
        self.finger_joint_names: dict[str, tuple[str, ...]] = fj

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # rebuilt from its description in the receiving process (worker pools, Ray)
        return (RobotModel, (self.description, self.dtype, str(self.device)))

    # ------------------------------------------------------------------------ helpers
    def _exact_offsets(self, root: ET.Element) -> None:
        """Re-derives the chain's joint origins from the URDF text in the model's dtype.

        pytorch-kinematics 0.10 parses every ``<origin rpy>`` in float32 (``urdf.py``), which
        caps FK at about 2e-7 m / 1e-7 rad even in float64. Its chain keeps the per-frame
        static transforms in ``_static_offsets``; when that attribute exists and no link
        carries a non-identity offset, they are recomputed here from the XML in full precision.
        Otherwise the chain is left as pytorch-kinematics built it.
        """
        offs = getattr(self.chain, "_static_offsets", None)
        link_offsets = getattr(self.chain, "link_offsets", None)
        if offs is None or link_offsets is None:
            return
        eye = torch.eye(4, dtype=offs.dtype, device=offs.device)
        for o in link_offsets:
            if o is not None and not torch.allclose(o.reshape(4, 4).to(eye), eye):
                return
        by_child = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
        new = offs.clone()
        for idx, name in self.chain.idx_to_frame.items():
            j = by_child.get(name)
            if j is None:
                continue  # the root frame: identity
            new[idx] = urdf_origin_matrix(j.find("origin"), self.dtype).to(self.device)
        if (new - offs).abs().max() > 1e-5:  # not the same chain: leave pk's own
            return
        self.chain._static_offsets = new

    def _frame(self, link: str) -> int:
        if link not in self._frame_index:
            raise KinematicsError(
                f"link {link!r} is not in robot {self.description.name!r}; known links: "
                f"{list(self.link_names)}"
            )
        return self._frame_index[link]

    def _as_tensor(self, name: str, x: Any, last: int | None = None) -> Tensor:
        t = torch.as_tensor(x, dtype=self.dtype, device=self.device)
        if last is not None and (t.dim() == 0 or t.shape[-1] != last):
            raise ShapeError(
                f"{name}: expected shape ... x {last}, got {tuple(t.shape)}"
                + (f" (joint order: {list(self.joint_names)})" if last == self.n_joints else "")
            )
        _check_finite(name, t)
        return t

    def _base_matrix(self, base_pose: Tensor | None, batch: torch.Size) -> Tensor:
        if base_pose is None:
            return self._base
        bp = self._as_tensor("base_pose", base_pose, 7)
        return pose_to_matrix(bp[..., :3], bp[..., 3:])

    def full_q(self, q_arm: Tensor | None = None, q_hand: Tensor | None = None) -> Tensor:
        """Assembles canonical ``... x J`` joint vectors from arm and hand parts.

        Args:
            q_arm: ``... x J_arm`` (default: the arm's home pose).
            q_hand: ``... x J_hand`` or ``J_hand`` (default: the hand's rest posture).

        Returns:
            ``... x J`` with the two parts broadcast against each other.
        """
        qa = (
            self.home[: self.n_arm]
            if q_arm is None
            else self._as_tensor("q_arm", q_arm, self.n_arm)
        )
        qh = self.hand_rest if q_hand is None else self._as_tensor("q_hand", q_hand, self.n_hand)
        shape = torch.broadcast_shapes(qa.shape[:-1], qh.shape[:-1])
        return torch.cat([qa.expand(*shape, self.n_arm), qh.expand(*shape, self.n_hand)], -1)

    # ------------------------------------------------------------------------ FK
    def link_transforms(
        self, q: Tensor, links: Sequence[str], base_pose: Tensor | None = None
    ) -> Tensor:
        """World transforms of links.

        Args:
            q: ``... x J`` joint angles (canonical order).
            links: ``L`` link names.
            base_pose: optional ``... x 7`` root pose ``[x, y, z, qw, qx, qy, qz]`` (for a free
                hand); default the description's base pose.

        Returns:
            ``... x L x 4 x 4`` homogeneous transforms, differentiable in q (and base_pose).
        """
        q = self._as_tensor("q", q, self.n_joints)
        batch = q.shape[:-1]
        idx = torch.tensor([self._frame(lk) for lk in links], device=self.device)
        th = q.reshape(-1, self.n_joints)[:, self._pk_perm]
        # differentiable: pytorch-kinematics attaches its analytical Jacobian as the backward
        all_t = self.chain.forward_kinematics_tensor(th)  # F x N x 4 x 4
        t = all_t[idx].transpose(0, 1).reshape(*batch, len(links), 4, 4)
        base = self._base_matrix(base_pose, batch)
        if base.dim() > 2:
            base = base.unsqueeze(-3)
        return base @ t

    def fk(
        self, q: Tensor, links: Sequence[str] | None = None, base_pose: Tensor | None = None
    ) -> dict[str, tuple[Tensor, Tensor]]:
        """Forward kinematics of links.

        Args:
            q: ``... x J`` joint angles (canonical order).
            links: link names (default: every link).
            base_pose: optional ``... x 7`` root pose (free hand); default the description's.

        Returns:
            link -> ``(position ... x 3, quaternion ... x 4)`` in the world frame.
        """
        links = list(self.link_names if links is None else links)
        t = self.link_transforms(q, links, base_pose)
        pos = t[..., :3, 3]
        quat = matrix_to_quat(t[..., :3, :3])
        return {lk: (pos[..., i, :], quat[..., i, :]) for i, lk in enumerate(links)}

    def tool_transform(self, q: Tensor, base_pose: Tensor | None = None) -> Tensor:
        """``... x J`` -> ``... x 4 x 4`` world transform of the tool frame."""
        t = self.link_transforms(q, [self._tool_link], base_pose)[..., 0, :, :]
        return t @ self._tool_offset

    def tool_pose(self, q: Tensor, base_pose: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Tool-frame pose: ``... x J`` -> ``(position ... x 3, quaternion ... x 4)``."""
        t = self.tool_transform(q, base_pose)
        return t[..., :3, 3], matrix_to_quat(t[..., :3, :3])

    def body_points(self, q: Tensor, base_pose: Tensor | None = None) -> Tensor:
        """World positions of the description's body points: ``... x J`` -> ``... x B x 3``."""
        t = self.link_transforms(q, self._bp_links_unique, base_pose)  # ... x U x 4 x 4
        t = t[..., self._bp_link_slot, :, :]  # ... x B x 4 x 4
        return (t[..., :3, :3] @ self.body_point_offsets.unsqueeze(-1)).squeeze(-1) + t[..., :3, 3]

    def tool_in_root(self, q_hand: Tensor | None = None) -> Tensor:
        """Transform from the hand's root link (flange side) to the tool frame.

        Args:
            q_hand: ``... x J_hand`` or None (the hand's rest posture).

        Returns:
            ``... x 4 x 4`` transform ``root_T_tool`` at that hand posture.
        """
        # cached per single posture without gradients (a full-chain FK, ~1.6 ms; the IK of
        # every grasp path needs it twice at the same pre-shape)
        qh = None if q_hand is None else torch.as_tensor(q_hand)
        key = None
        if qh is None or (qh.dim() == 1 and not (qh.requires_grad and torch.is_grad_enabled())):
            key = () if qh is None else tuple(qh.tolist())
            cache = self.__dict__.setdefault("_tool_in_root_cache", {})
            if key in cache:
                return cache[key].clone()
        root = self.description.hand.root_link
        q = self.full_q(torch.zeros(self.n_arm, dtype=self.dtype, device=self.device), q_hand)
        t = self.link_transforms(q, [root, self._tool_link])
        root_t, tool_t = t[..., 0, :, :], t[..., 1, :, :]
        out = torch.linalg.inv(root_t) @ tool_t @ self._tool_offset
        if key is not None:
            if len(cache) >= _TOOL_CACHE_SIZE:
                cache.pop(next(iter(cache)))
            cache[key] = out.detach().clone()
        return out

    def base_pose_for_tool(
        self, position: Tensor, quaternion: Tensor, q_hand: Tensor | None = None
    ) -> Tensor:
        """Root pose that puts the tool frame at a target (exact; the free hand's "IK").

        Args:
            position: ``... x 3`` tool-frame target positions.
            quaternion: ``... x 4`` tool-frame target orientations (w, x, y, z).
            q_hand: ``J_hand`` or ``... x J_hand`` posture (default rest).

        Returns:
            ``... x 7`` root poses ``[x, y, z, qw, qx, qy, qz]``.
        """
        pos = self._as_tensor("position", position, 3)
        quat = quat_normalize(self._as_tensor("quaternion", quaternion, 4))
        world_tool = pose_to_matrix(pos, quat)
        root_tool = self.tool_in_root(q_hand)
        if self.n_arm:
            # root is the arm's base; the flange moves with the arm: not a free base
            raise KinematicsError(
                f"robot {self.description.name!r} has an arm; base_pose_for_tool is for free "
                f"hands; use ik() for the arm joints"
            )
        w = world_tool @ torch.linalg.inv(root_tool)
        return torch.cat([w[..., :3, 3], matrix_to_quat(w[..., :3, :3])], -1)

    # ------------------------------------------------------------------------ PyBullet
    def _root_com(self) -> Tensor:
        """``4 x 4`` root URDF frame -> root centre-of-mass (inertial) frame."""
        if "_root_com_t" not in self.__dict__:
            root = ET.parse(self.urdf_path).getroot()
            link = root.find(f"link[@name='{self.description.root_link}']")
            org = None if link is None else link.find("inertial/origin")
            self._root_com_t = urdf_origin_matrix(org, self.dtype).to(self.device)
        return self._root_com_t

    def pybullet_base_com_pose(
        self, base_pose: Tensor | None = None
    ) -> tuple[list[float], list[float]]:
        """The root's centre-of-mass pose PyBullet uses for the base (xyz, xyzw quaternion).

        ``resetBasePositionAndOrientation``, ``getBasePositionAndOrientation`` and base
        constraints use the base's inertial frame, not its URDF frame (the iiwa's is
        offset (-0.1, 0, 0.07), the Shadow forearm's (0, 0, 0.09)). This returns the pose to
        give PyBullet so that the URDF frame lands on ``base_pose`` (``7``: ``[x, y, z, qw,
        qx, qy, qz]``, e.g. from :meth:`base_pose_for_tool`), or on the description's base.
        """
        if base_pose is None:
            base = self._base
        else:
            bp = self._as_tensor("base_pose", base_pose, 7)
            if bp.dim() != 1:
                raise ShapeError(f"base_pose: expected 7 values, got {tuple(bp.shape)}")
            base = pose_to_matrix(bp[:3], bp[3:])
        w = base @ self._root_com()
        q = matrix_to_quat(w[:3, :3])
        return w[:3, 3].tolist(), [q[1].item(), q[2].item(), q[3].item(), q[0].item()]

    def base_pose_from_pybullet(
        self, com_position: Sequence[float], com_orientation_xyzw: Sequence[float]
    ) -> Tensor:
        """Inverse of :meth:`pybullet_base_com_pose`: PyBullet's base COM pose -> ``7`` root
        URDF-frame pose ``[x, y, z, qw, qx, qy, qz]`` (what :meth:`fk` takes as base_pose)."""
        x, y, z, w = (float(v) for v in com_orientation_xyzw)
        com = pose_to_matrix(
            torch.tensor([float(v) for v in com_position], dtype=self.dtype, device=self.device),
            torch.tensor([w, x, y, z], dtype=self.dtype, device=self.device),
        )
        t = com @ torch.linalg.inv(self._root_com())
        return torch.cat([t[:3, 3], matrix_to_quat(t[:3, :3])])

    def load_in_pybullet(self, client_id: int = 0, flags: int | None = None, **kwargs: Any) -> int:
        """Loads the combined URDF into a PyBullet client at the description's base pose.

        Args:
            client_id: PyBullet physics client id.
            flags: ``loadURDF`` flags (default ``URDF_USE_INERTIA_FROM_FILE``).
            **kwargs: passed to ``loadURDF`` (for example ``useFixedBase``; default: the
                description's ``base.fixed``).

        Returns:
            The body id. Its base's URDF frame is at the description's base pose (PyBullet's
            base position is the centre of mass; see :meth:`pybullet_base_com_pose`).
        """
        import pybullet as p

        if flags is None:
            flags = p.URDF_USE_INERTIA_FROM_FILE
        kwargs.setdefault("useFixedBase", self.description.fixed_base)
        q = self.base_quaternion.tolist()
        body = p.loadURDF(
            str(self.urdf_path),
            basePosition=self.base_position.tolist(),
            baseOrientation=[q[1], q[2], q[3], q[0]],
            flags=flags,
            physicsClientId=client_id,
            **kwargs,
        )
        pos, orn = self.pybullet_base_com_pose()
        p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=client_id)
        return body

    def pybullet_joint_indices(self, body_id: int, client_id: int = 0) -> tuple[int, ...]:
        """PyBullet joint index of each joint in :attr:`joint_names` (canonical order).

        Raises:
            KinematicsError: the body lacks one of the joints (a different URDF was loaded).
        """
        import pybullet as p

        by_name = {}
        for i in range(p.getNumJoints(body_id, physicsClientId=client_id)):
            info = p.getJointInfo(body_id, i, physicsClientId=client_id)
            by_name[info[1].decode()] = i
        missing = [n for n in self.joint_names if n not in by_name]
        if missing:
            raise KinematicsError(
                f"PyBullet body {body_id} lacks joints {missing}; load {self.urdf_path} "
                f"(RobotModel.load_in_pybullet)"
            )
        return tuple(by_name[n] for n in self.joint_names)

    def pybullet_link_indices(self, body_id: int, client_id: int = 0) -> dict[str, int]:
        """Link name -> PyBullet link index (the root link is -1)."""
        import pybullet as p

        out = {p.getBodyInfo(body_id, physicsClientId=client_id)[0].decode(): -1}
        for i in range(p.getNumJoints(body_id, physicsClientId=client_id)):
            out[p.getJointInfo(body_id, i, physicsClientId=client_id)[12].decode()] = i
        return out

    # ------------------------------------------------------------------------ arm chain (IK)
    def _build_arm_chain(self) -> dict[str, Any]:
        """Static data of the serial chain root -> flange -> hand root (for fast IK)."""
        desc = self.description
        if desc.arm is None or desc.mount is None:
            raise ConfigError(f"{desc.source}: an arm needs 'arm' and 'mount' keys")
        by_child = {j.find("child").get("link"): j for j in self._xml_joints.values()}  # type: ignore[union-attr]
        seq = []
        link = desc.hand.root_link
        while link != desc.arm.base_link:
            j = by_child.get(link)
            if j is None:
                raise ConfigError(
                    f"{desc.source}: no joint chain from {desc.arm.base_link!r} to {link!r}"
                )
            seq.append(j)
            link = j.find("parent").get("link")  # type: ignore[union-attr]
        seq.reverse()
        # Collapse into: pre-transform per actuated joint, axis, and a final fixed transform.
        pre: list[Tensor] = []
        axes: list[Tensor] = []
        order: list[int] = []
        acc = torch.eye(4, dtype=self.dtype)
        for j in seq:
            acc = acc @ urdf_origin_matrix(j.find("origin"), self.dtype)
            if j.get("type") == "fixed":
                continue
            if j.get("type") not in ("revolute", "continuous"):
                raise ConfigError(f"{desc.source}: arm joint {j.get('name')} must be revolute")
            ax_el = j.find("axis")
            ax = [
                float(v)
                for v in (ax_el.get("xyz", "1 0 0") if ax_el is not None else "1 0 0").split()
            ]
            a = torch.tensor(ax, dtype=self.dtype)
            pre.append(acc)
            axes.append(a / a.norm())
            order.append(self.arm_joint_names.index(j.get("name", "")))
            acc = torch.eye(4, dtype=self.dtype)
        if sorted(order) != list(range(self.n_arm)):
            raise ConfigError(
                f"{desc.source}: arm.joints {list(self.arm_joint_names)} are not exactly the "
                f"joints between {desc.arm.base_link!r} and the hand"
            )
        pre_t = torch.stack(pre).to(self.device)  # J_arm x 4 x 4
        ax = torch.stack(axes).to(self.device)  # J_arm x 3
        kx, ky, kz = ax.unbind(-1)
        zero = torch.zeros_like(kx)
        k = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(-1, 3, 3)
        order_t = torch.tensor(order, device=self.device)
        inv = torch.empty_like(order_t)
        inv[order_t] = torch.arange(self.n_arm, device=self.device)
        return {
            "pre_r": pre_t[:, :3, :3],
            "pre_p": pre_t[:, :3, 3],
            "axes_col": ax.unsqueeze(-1),
            "k": k,
            "k2": k @ k,
            "eye": torch.eye(3, dtype=self.dtype, device=self.device),
            "post": acc.to(self.device),  # last actuated joint -> hand root
            "base_r": self._base[:3, :3],
            "base_p": self._base[:3, 3],
            "order": order_t,
            "inverse_order": inv,
            "identity_order": order == list(range(self.n_arm)),
        }

    def _arm_kin(self, q_arm: Tensor, m_r: Tensor, m_p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Lean arm FK + Jacobian: ``N x J_arm`` -> (R ``N x 3 x 3``, p ``N x 3``, J ``N x 6 x J``).

        ``m_r``, ``m_p``: rotation and translation of last-joint -> tool (post @ root_tool).
        """
        ac = self._arm_chain
        qo = q_arm if ac["identity_order"] else q_arm[:, ac["order"]]
        c = torch.cos(qo)[..., None, None]
        s = torch.sin(qo)[..., None, None]
        ar = ac["pre_r"] @ (ac["eye"] + s * ac["k"] + (1 - c) * ac["k2"])  # N x J x 3 x 3
        n = q_arm.shape[0]
        r = ac["base_r"].expand(n, 3, 3)
        p = ac["base_p"].expand(n, 3)
        rs, ps = [], []
        pre_p = ac["pre_p"]
        for k in range(self.n_arm):
            p = p + r @ pre_p[k]
            r = r @ ar[:, k]
            rs.append(r)
            ps.append(p)
        z = (torch.stack(rs, 1) @ ac["axes_col"]).squeeze(-1)  # N x J x 3
        o = torch.stack(ps, 1)  # N x J x 3
        pt = p + (r @ m_p.unsqueeze(-1)).squeeze(-1) if m_p.dim() == 2 else p + r @ m_p
        rt = r @ m_r
        jv = torch.cross(z, pt.unsqueeze(1) - o, dim=-1)
        jac = torch.cat([jv, z], -1).transpose(1, 2)  # N x 6 x J (chain order)
        if not ac["identity_order"]:
            jac = jac[:, :, ac["inverse_order"]]
        return rt, pt, jac

    def _arm_frames(self, q_arm: Tensor) -> tuple[Tensor, Tensor]:
        """World frames of the arm's joints: ``N x J_arm`` -> R ``N x (J+1) x 3 x 3``, p
        ``N x (J+1) x 3``; index 0 is the base, index k + 1 the frame after chain joint k."""
        ac = self._arm_chain
        qo = q_arm if ac["identity_order"] else q_arm[:, ac["order"]]
        c = torch.cos(qo)[..., None, None]
        s = torch.sin(qo)[..., None, None]
        ar = ac["pre_r"] @ (ac["eye"] + s * ac["k"] + (1 - c) * ac["k2"])
        n = q_arm.shape[0]
        r = ac["base_r"].expand(n, 3, 3)
        p = ac["base_p"].expand(n, 3)
        rs, ps = [r], [p]
        for k in range(self.n_arm):
            p = p + r @ ac["pre_p"][k]
            r = r @ ar[:, k]
            rs.append(r)
            ps.append(p)
        return torch.stack(rs, 1), torch.stack(ps, 1)

    def _fixed_hand_points(self, q_hand: Tensor | None) -> tuple[Tensor, Tensor]:
        """Body points in the frame of the arm joint that carries them, hand held at q_hand.

        Returns ``(frame_index B, offsets B x 3)`` for :meth:`_arm_frames` (cached per q_hand).
        """
        qh = self.hand_rest if q_hand is None else self._as_tensor("q_hand", q_hand, self.n_hand)
        if qh.dim() != 1:
            raise ShapeError(
                f"q_hand: expected a single posture of {self.n_hand}, got {tuple(qh.shape)}"
            )
        key = tuple(qh.tolist())
        cache = self.__dict__.setdefault("_fixed_hand_cache", {})
        if key in cache:
            return cache[key]
        ac = self._arm_chain
        # the arm joint (chain index) that carries each body point's link; 0 = base
        by_child = {j.find("child").get("link"): j for j in self._xml_joints.values()}  # type: ignore[union-attr]
        chain_names = [self.arm_joint_names[i] for i in ac["order"].tolist()]
        carrier = {}
        for lk in self._bp_links_unique:
            cur, idx = lk, 0
            while cur in by_child:
                j = by_child[cur]
                if j.get("name") in chain_names:
                    idx = chain_names.index(j.get("name")) + 1
                    break
                cur = j.find("parent").get("link")  # type: ignore[union-attr]
            carrier[lk] = idx
        q_ref = self.full_q(torch.zeros(self.n_arm, dtype=self.dtype, device=self.device), qh)
        pts = self.body_points(q_ref)  # B x 3 world
        fr_r, fr_p = self._arm_frames(q_ref[: self.n_arm].unsqueeze(0))
        fidx = torch.tensor([carrier[lk] for lk in self.body_point_links], device=self.device)
        r, p = fr_r[0, fidx], fr_p[0, fidx]  # B x 3 x 3, B x 3
        local = ((pts - p).unsqueeze(-2) @ r).squeeze(-2)  # R^T (x - p)
        cache[key] = (fidx, local)
        return fidx, local

    def arm_body_points(self, q_arm: Tensor, q_hand: Tensor | None = None) -> Tensor:
        """Body points with the hand held at one posture: ``... x J_arm`` -> ``... x B x 3``.

        Equal to ``body_points(full_q(q_arm, q_hand))`` but much cheaper (the lean arm chain;
        hand points ride rigidly on the flange). Used along planned approach paths.
        """
        if self._arm_chain is None:
            raise KinematicsError(f"robot {self.description.name!r} has no arm joints")
        qa = self._as_tensor("q_arm", q_arm, self.n_arm)
        shape = qa.shape[:-1]
        fidx, local = self._fixed_hand_points(q_hand)
        r, p = self._arm_frames(qa.reshape(-1, self.n_arm))
        out = torch.einsum("nbij,bj->nbi", r[:, fidx], local) + p[:, fidx]
        return out.reshape(*shape, len(fidx), 3)

    def _tool_post(self, root_tool: Tensor) -> tuple[Tensor, Tensor]:
        m = self._arm_chain["post"] @ root_tool
        return m[..., :3, :3], m[..., :3, 3]

    def arm_tool_kinematics(self, q_arm: Tensor, root_tool: Tensor) -> tuple[Tensor, Tensor]:
        """Tool pose and geometric Jacobian of the arm (hand fixed): the IK's inner loop.

        Args:
            q_arm: ``N x J_arm``.
            root_tool: ``4 x 4`` hand-root -> tool transform (:meth:`tool_in_root`).

        Returns:
            ``(T, J)``: ``N x 4 x 4`` world tool transforms and ``N x 6 x J_arm`` Jacobians
            (rows: linear velocity, angular velocity; world frame).
        """
        if self._arm_chain is None:
            raise KinematicsError(f"robot {self.description.name!r} has no arm joints")
        m_r, m_p = self._tool_post(root_tool)
        r, p, jac = self._arm_kin(q_arm, m_r, m_p)
        top = torch.cat([r, p.unsqueeze(-1)], -1)
        bottom = torch.zeros_like(top[:, :1, :])
        bottom[:, 0, 3] = 1
        return torch.cat([top, bottom], 1), jac

    def _dls(
        self,
        q: Tensor,
        target: Tensor,
        root_tool: Tensor,
        q_null: Tensor,
        iterations: int,
        damping: Sequence[float],
        rotation_weight: float,
        null_gain: float,
        max_step: float,
        tol: tuple[float, float] | None = None,
        groups: int = 1,
    ) -> Tensor:
        """Damped-least-squares iterations on ``N`` problems; returns ``N x J_arm``.

        ``target``: ``N x 4 x 4``. With ``tol`` (checked every 5 iterations), a problem whose
        group has a member within tolerance (``groups`` consecutive blocks of ``N / groups``
        rows: the restarts of one target) is frozen and dropped from the batch, so that the
        remaining (hard or unreachable) targets do not keep the whole batch iterating.
        """
        if self._arm_chain is None:
            raise KinematicsError(f"robot {self.description.name!r} has no arm joints")
        lo, hi = self.lower[: self.n_arm], self.upper[: self.n_arm]
        eye6 = torch.eye(6, dtype=self.dtype, device=self.device)
        lam0, lam1 = float(damping[0]) ** 2, float(damping[-1]) ** 2
        w = torch.tensor(
            [1.0, 1.0, 1.0, rotation_weight, rotation_weight, rotation_weight],
            dtype=self.dtype,
            device=self.device,
        )
        m_r, m_p = self._tool_post(root_tool)
        t_r, t_p = target[:, :3, :3], target[:, :3, 3]
        n_switch = int(round(0.6 * iterations)) if len(damping) > 1 else iterations
        n_rows = q.shape[0]
        per_group = n_rows // groups
        out = q  # rows frozen by the early stop are written here
        rows: Tensor | None = None  # active rows (None: all)
        for it in range(iterations):
            r, p, jac = self._arm_kin(q, m_r, m_p)
            ep = t_p - p
            er, ang = rotation_error(t_r, r)
            if tol is not None and it % 5 == 0:
                ok = (ep.norm(dim=-1) < tol[0]) & (ang < tol[1])
                idx = torch.arange(n_rows, device=q.device) if rows is None else rows
                target_id = idx % per_group
                done = torch.zeros(per_group, dtype=torch.bool, device=q.device)
                done[target_id[ok]] = True
                keep = ~done[target_id]
                if not bool(keep.all()):
                    if rows is None:
                        out = q.clone()
                    out[idx] = q
                    if not bool(keep.any()):
                        return out
                    rows = idx[keep]
                    q, q_null, t_r, t_p = q[keep], q_null[keep], t_r[keep], t_p[keep]
                    if m_r.dim() == 3:
                        m_r, m_p = m_r[keep], m_p[keep]
                    r, p, jac, ep, er = r[keep], p[keep], jac[keep], ep[keep], er[keep]
            e = torch.cat([ep, er], -1) * w
            if it < n_switch and lam0 != lam1:
                # per problem: the large damping while the weighted error exceeds 1 cm, then
                # the small one (fast final convergence); all small after the switch iteration
                lam2 = torch.where(e.norm(dim=-1) > _DAMPING_SWITCH, lam0, lam1)
            else:
                lam2 = torch.full_like(e[:, 0], lam1)
            jw = jac * w[:, None]
            jwt = jw.transpose(1, 2)
            a = jw @ jwt + lam2[:, None, None] * eye6
            if null_gain > 0:
                z = null_gain * (q_null - q)
                rhs = torch.stack([e, (jw @ z.unsqueeze(-1)).squeeze(-1)], -1)  # N x 6 x 2
                sol = jwt @ torch.linalg.solve(a, rhs)  # N x J x 2
                dq = sol[..., 0] + z - sol[..., 1]
            else:
                dq = (jwt @ torch.linalg.solve(a, e.unsqueeze(-1))).squeeze(-1)
            mx = dq.abs().amax(-1, keepdim=True)
            dq = dq * torch.clamp(max_step / mx.clamp_min(1e-12), max=1.0)
            q = torch.minimum(torch.maximum(q + dq, lo), hi)
        if rows is None:
            return q
        out[rows] = q
        return out

    def _np_arm(self) -> ArmChainNP:
        """The arm chain as NumPy arrays (built once; the fast path's kinematics)."""
        if "_arm_np" not in self.__dict__:
            if self._arm_chain is None:
                raise KinematicsError(f"robot {self.description.name!r} has no arm joints")
            self._arm_np = ArmChainNP(self._arm_chain)
        return self._arm_np

    def _use_numpy(self, backend: str, *tensors: Tensor) -> bool:
        """Whether an IK solve runs on the NumPy kernels (:mod:`.dls_numpy`).

        ``"auto"``: yes for a float64 CPU model unless one of ``tensors`` needs gradients (the
        torch path keeps the autograd graph); ``"numpy"`` insists (float64 CPU models only);
        ``"torch"``: never.
        """
        if backend not in BACKENDS:
            raise ConfigError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if backend == "torch":
            return False
        fits = self.dtype == torch.float64 and self.device.type == "cpu"
        if backend == "numpy":
            if not fits:
                raise ConfigError(
                    f"backend='numpy' needs a float64 CPU model, this one is {self.dtype} on "
                    f"{self.device}; use backend='torch' or 'auto'"
                )
            return True
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
        return fits and not grad

    def tool_errors(
        self, q_arm: Tensor, target_pos: Tensor, target_quat: Tensor, q_hand: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Tool-frame position (m) and rotation (rad) errors: ``N x J_arm`` -> ``N``, ``N``."""
        t, _ = self.arm_tool_kinematics(q_arm, self.tool_in_root(q_hand))
        tgt = pose_to_matrix(target_pos, target_quat)
        _, ang = rotation_error(tgt[..., :3, :3], t[:, :3, :3])
        return (tgt[..., :3, 3] - t[:, :3, 3]).norm(dim=-1), ang

    def ik(
        self,
        target_pos: Tensor,
        target_quat: Tensor,
        q_init: Tensor | None = None,
        q_hand: Tensor | None = None,
        *,
        q_rest: Tensor | None = None,
        iterations: int = 120,
        restarts: int = 6,
        restart_noise: float = 0.5,
        position_tolerance: float = 1e-3,
        rotation_tolerance: float = 1e-2,
        rotation_weight: float = 0.5,
        damping: Sequence[float] = (0.05, 0.005),
        null_space_gain: float = 0.02,
        max_step: float = 0.3,
        generator: torch.Generator | None = None,
        backend: str = "auto",
    ) -> IKResult:
        """Batched damped-least-squares IK of the arm for tool-frame targets.

        The hand is held at ``q_hand``. Each target is solved from ``restarts`` seeds in one
        batch: the first is ``q_init`` (default the rest pose), half of the others perturb it
        uniformly by ``+-restart_noise`` times each joint's range, the rest are uniform within
        the limits. Every iteration takes a damped least-squares step on the weighted pose error
        ``[e_pos, rotation_weight * e_rot]`` (lambda ``damping[0]`` while a problem's weighted
        error exceeds 1 cm during the first 60% of the iterations, else ``damping[-1]``), adds a
        null-space pull towards ``q_rest`` (default ``q_init`` if given, else the rest pose),
        limits the largest joint change to ``max_step`` and clamps into the joint limits.
        Iterations stop early once every target has a restart within 1% of both tolerances.
        Among the restarts that meet both tolerances the one closest to the seed is returned;
        otherwise the one with the smallest weighted error, flagged ``success=False``
        (unreachable targets are reported, not hidden).

        Args:
            target_pos: ``B x 3`` tool-frame positions (world, m).
            target_quat: ``B x 4`` tool-frame orientations (w, x, y, z).
            q_init: ``B x J_arm`` or ``J_arm`` seeds (default the arm's rest pose).
            q_hand: ``J_hand`` or ``B x J_hand`` hand posture held during IK (default rest).
            q_rest: ``B x J_arm`` or ``J_arm`` null-space target.
            iterations: iterations per solve.
            restarts: seeds per target (>= 1).
            restart_noise: perturbation of the seed, as a fraction of each joint's range.
            position_tolerance: success threshold on the position error (m).
            rotation_tolerance: success threshold on the rotation error (rad).
            rotation_weight: metres per radian in the pose error.
            damping: lambda schedule.
            null_space_gain: gain of the null-space pull per iteration.
            max_step: largest joint change per iteration (rad).
            generator: torch random generator for the restarts (reproducibility).
            backend: ``"auto"`` (the NumPy float64 kernels of :mod:`.dls_numpy` for a float64
                CPU model when no input needs gradients, else torch), ``"torch"`` or
                ``"numpy"``. Both draw the same restarts from ``generator`` and agree to
                rounding; NumPy is 3-4x faster on the learner's small batches
                (``benchmarks/bench_kinematics.py``).

        Returns:
            :class:`IKResult` with ``q: B x J_arm``.

        Raises:
            ShapeError, NonFiniteError: malformed targets or seeds.
            KinematicsError: the robot has no arm (use :meth:`base_pose_for_tool`).
        """
        if self.n_arm == 0:
            raise KinematicsError(
                f"robot {self.description.name!r} has no arm joints; a free hand's root pose "
                f"follows from base_pose_for_tool()"
            )
        pos = self._as_tensor("target_pos", target_pos, 3)
        quat = self._as_tensor("target_quat", target_quat, 4)
        if pos.dim() != 2 or quat.dim() != 2 or pos.shape[0] != quat.shape[0]:
            raise ShapeError(
                f"target_pos and target_quat: expected B x 3 and B x 4, got {tuple(pos.shape)} "
                f"and {tuple(quat.shape)}"
            )
        if restarts < 1 or iterations < 1:
            raise ConfigError(f"restarts and iterations must be >= 1, got {restarts}, {iterations}")
        b = pos.shape[0]
        na = self.n_arm
        lo, hi = self.lower[:na], self.upper[:na]
        seed = self._seed("q_init", q_init, b, self.rest[:na])
        qr = self._seed("q_rest", q_rest, b, seed if q_init is not None else self.rest[:na])
        root_tool = self.tool_in_root(q_hand)
        if root_tool.dim() == 3:
            if root_tool.shape[0] != b:
                raise ShapeError(
                    f"q_hand: expected {self.n_hand} or {b} x {self.n_hand} (one posture per "
                    f"target), got {tuple(torch.as_tensor(q_hand).shape)}"
                )
            root_tool = root_tool.repeat(restarts, 1, 1)
        target = pose_to_matrix(pos, quat_normalize(quat))

        seeds = [seed]
        rng = hi - lo
        n_pert = restarts // 2  # seeds 1..n_pert perturb q_init, the rest are uniform
        for k in range(1, restarts):
            u = torch.rand(b, na, generator=generator, dtype=self.dtype).to(self.device)
            if k <= n_pert:
                s = seed + (2 * u - 1) * restart_noise * rng
            else:
                s = lo + u * rng
            seeds.append(torch.minimum(torch.maximum(s, lo), hi))
        q0 = torch.cat(seeds, 0)  # (R*B) x J
        tol = (position_tolerance * 0.01, rotation_tolerance * 0.01)
        if self._use_numpy(backend, pos, quat, seed, qr, root_tool):
            return self._ik_numpy(
                q0,
                target,
                root_tool,
                qr,
                seed,
                restarts,
                iterations,
                damping,
                rotation_weight,
                null_space_gain,
                max_step,
                tol,
                position_tolerance,
                rotation_tolerance,
            )
        q = self._dls(
            q0,
            target.repeat(restarts, 1, 1),
            root_tool,
            qr.repeat(restarts, 1),
            iterations,
            damping,
            rotation_weight,
            null_space_gain,
            max_step,
            tol=tol,
            groups=restarts,
        )
        t, _ = self.arm_tool_kinematics(q, root_tool)
        ep = (target.repeat(restarts, 1, 1)[:, :3, 3] - t[:, :3, 3]).norm(dim=-1)
        _, er = rotation_error(target.repeat(restarts, 1, 1)[:, :3, :3], t[:, :3, :3])
        ep, er, q = ep.reshape(restarts, b), er.reshape(restarts, b), q.reshape(restarts, b, na)
        ok = (ep < position_tolerance) & (er < rotation_tolerance)
        dist = (q - seed.unsqueeze(0)).norm(dim=-1)
        score = torch.where(ok, dist, 1e6 + ep + rotation_weight * er)
        best = score.argmin(0)
        ar = torch.arange(b, device=self.device)
        return IKResult(q[best, ar], ep[best, ar], er[best, ar], ok[best, ar])

    def _ik_numpy(
        self,
        q0: Tensor,
        target: Tensor,
        root_tool: Tensor,
        q_rest: Tensor,
        seed: Tensor,
        restarts: int,
        iterations: int,
        damping: Sequence[float],
        rotation_weight: float,
        null_space_gain: float,
        max_step: float,
        tol: tuple[float, float],
        position_tolerance: float,
        rotation_tolerance: float,
    ) -> IKResult:
        """The end of :meth:`ik` on the NumPy kernels (the same iterations and selection)."""
        na = self.n_arm
        b = target.shape[0]
        ch = self._np_arm()
        rt = root_tool.detach().numpy()
        tool = ch.tool_post(rt)
        tgt = np.tile(target.detach().numpy(), (restarts, 1, 1))
        t_r, t_p = tgt[:, :3, :3], tgt[:, :3, 3]
        lo = self.lower[:na].numpy()
        hi = self.upper[:na].numpy()
        q = dls_np(
            ch,
            q0.detach().numpy(),
            t_r,
            t_p,
            tool,
            np.tile(q_rest.detach().numpy(), (restarts, 1)),
            lo,
            hi,
            iterations,
            damping,
            rotation_weight,
            null_space_gain,
            max_step,
            tol=tol,
            groups=restarts,
        )
        r, p, _ = ch.kin(q, tool)
        d = t_p - p
        ep = np.sqrt(np.einsum("ni,ni->n", d, d))
        _, er = rotation_error_np(t_r, r)
        ep, er, q = ep.reshape(restarts, b), er.reshape(restarts, b), q.reshape(restarts, b, na)
        ok = (ep < position_tolerance) & (er < rotation_tolerance)
        dq = q - seed.detach().numpy()[None]
        dist = np.sqrt(np.einsum("rbj,rbj->rb", dq, dq))
        score = np.where(ok, dist, 1e6 + ep + rotation_weight * er)
        best = score.argmin(0)
        ar = np.arange(b)
        return IKResult(
            torch.from_numpy(q[best, ar]),
            torch.from_numpy(ep[best, ar]),
            torch.from_numpy(er[best, ar]),
            torch.from_numpy(ok[best, ar]),
        )

    def ik_strict(
        self, target_pos: Tensor, target_quat: Tensor, *args: Any, **kwargs: Any
    ) -> IKResult:
        """:meth:`ik`, raising :class:`UnreachableError` if any target is not reached."""
        res = self.ik(target_pos, target_quat, *args, **kwargs)
        if not bool(res.success.all()):
            bad = (~res.success).nonzero().flatten().tolist()
            raise UnreachableError(
                f"IK did not reach targets {bad[:10]} (of {res.success.numel()}): position "
                f"errors {res.position_error[bad[:5]].tolist()} m, rotation errors "
                f"{res.rotation_error[bad[:5]].tolist()} rad; move the targets into the "
                f"workspace, or raise restarts/iterations"
            )
        return res

    def _seed(self, name: str, x: Tensor | None, b: int, default: Tensor) -> Tensor:
        na = self.n_arm
        if x is None:
            return default.expand(b, na).clone() if default.dim() == 1 else default.clone()
        t = self._as_tensor(name, x, na)
        if t.dim() == 1:
            t = t.expand(b, na)
        if t.shape != (b, na):
            raise ShapeError(f"{name}: expected {na} or {b} x {na}, got {tuple(t.shape)}")
        return torch.minimum(torch.maximum(t, self.lower[:na]), self.upper[:na]).clone()
