"""Batched, differentiable kinematics of a robot description on pytorch-kinematics.

:class:`RobotModel` loads the combined URDF of a :class:`RobotDescription` into one
pytorch-kinematics chain and exposes

- forward kinematics of any links and of the description's body points (batched over any
  leading dimensions, differentiable),
- the tool frame's pose (the frame theta refers to),
- the arm's lean serial chain (tool pose and Jacobian, body points along arm paths) that
  the inverse kinematics of :mod:`.ik` iterates on (:meth:`RobotModel.ik` solves with it).

Loading the model into PyBullet and mapping its joints and links to PyBullet's indices is
:mod:`hgrasp_torch.sim.bullet_robot`.

Canonical joint order: the arm joints in the description's order, then the hand's actuated
joints in the order they appear in the hand URDF (which is PyBullet's order for that URDF).
``q`` tensors always use this order; ``J = J_arm + J_hand``.

World frame: z up, the table top at z = 0. The root link's URDF frame sits at the
description's base pose. A simulator that places a base by its centre of mass (PyBullet;
for the iiwa offset (-0.1, 0, 0.07) from the URDF frame) finds that frame in
:meth:`RobotModel.root_inertial_transform`.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytorch_kinematics as pk
import torch
from torch import Tensor

from hgrasp_torch.exceptions import (
    ConfigError,
    KinematicsError,
    NonFiniteError,
    ShapeError,
)
from hgrasp_torch.geometry import (
    matrix_to_quat,
    pose_to_matrix,
    quat_normalize,
    rotation_error,
)
from hgrasp_torch.kinematics.dls_numpy import ArmChainNP
from hgrasp_torch.kinematics.ik import IKOptions, IKResult, ik_strict, solve_ik
from hgrasp_torch.kinematics.robot import DEFAULT_ROBOT, RobotDescription

__all__ = ["RobotModel", "urdf_origin_matrix"]

#: hand postures whose root -> tool transform :meth:`RobotModel.tool_in_root` keeps
_TOOL_CACHE_SIZE = 32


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

    def checked_tensor(self, name: str, x: Any, last: int | None = None) -> Tensor:
        """``x`` as a tensor of the model's dtype and device, checked finite and (with
        ``last``) of shape ``... x last``.

        Raises:
            ShapeError, NonFiniteError: it is not.
        """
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
        bp = self.checked_tensor("base_pose", base_pose, 7)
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
            else self.checked_tensor("q_arm", q_arm, self.n_arm)
        )
        qh = (self.hand_rest if q_hand is None
              else self.checked_tensor("q_hand", q_hand, self.n_hand))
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
        q = self.checked_tensor("q", q, self.n_joints)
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
        pos = self.checked_tensor("position", position, 3)
        quat = quat_normalize(self.checked_tensor("quaternion", quaternion, 4))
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

    # ------------------------------------------------------------------------ base
    @property
    def base_transform(self) -> Tensor:
        """``4 x 4`` world transform of the root's URDF frame (the description's base)."""
        return self._base

    # ------------------------------------------------------------------------ inertia
    def root_inertial_transform(self) -> Tensor:
        """``4 x 4`` root URDF frame -> root centre-of-mass (inertial) frame."""
        if "_root_com_t" not in self.__dict__:
            root = ET.parse(self.urdf_path).getroot()
            link = root.find(f"link[@name='{self.description.root_link}']")
            org = None if link is None else link.find("inertial/origin")
            self._root_com_t = urdf_origin_matrix(org, self.dtype).to(self.device)
        return self._root_com_t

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

    def arm_kinematics(self, q_arm: Tensor, m_r: Tensor, m_p: Tensor
                       ) -> tuple[Tensor, Tensor, Tensor]:
        """Lean arm FK + Jacobian: ``N x J_arm`` -> (R ``N x 3 x 3``, p ``N x 3``, J ``N x 6 x J``).

        ``m_r``, ``m_p``: rotation and translation of last-joint -> tool
        (:meth:`tool_post`).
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
        qh = (self.hand_rest if q_hand is None
              else self.checked_tensor("q_hand", q_hand, self.n_hand))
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
        qa = self.checked_tensor("q_arm", q_arm, self.n_arm)
        shape = qa.shape[:-1]
        fidx, local = self._fixed_hand_points(q_hand)
        r, p = self._arm_frames(qa.reshape(-1, self.n_arm))
        out = torch.einsum("nbij,bj->nbi", r[:, fidx], local) + p[:, fidx]
        return out.reshape(*shape, len(fidx), 3)

    def tool_post(self, root_tool: Tensor) -> tuple[Tensor, Tensor]:
        """Rotation and translation of the last arm joint -> tool, given the hand-root ->
        tool transform ``root_tool`` (:meth:`tool_in_root`): what :meth:`arm_kinematics`
        takes."""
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
        m_r, m_p = self.tool_post(root_tool)
        r, p, jac = self.arm_kinematics(q_arm, m_r, m_p)
        top = torch.cat([r, p.unsqueeze(-1)], -1)
        bottom = torch.zeros_like(top[:, :1, :])
        bottom[:, 0, 3] = 1
        return torch.cat([top, bottom], 1), jac

    def arm_chain_numpy(self) -> ArmChainNP:
        """The arm chain as NumPy arrays (built once; the fast path's kinematics)."""
        if "_arm_np" not in self.__dict__:
            if self._arm_chain is None:
                raise KinematicsError(f"robot {self.description.name!r} has no arm joints")
            self._arm_np = ArmChainNP(self._arm_chain)
        return self._arm_np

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
        options: IKOptions | None = None,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """Batched IK of the arm for tool-frame targets, the hand held at ``q_hand``:
        :func:`hgrasp_torch.kinematics.ik.solve_ik` on this model (``options``: the solver's
        :class:`~hgrasp_torch.kinematics.ik.IKOptions`)."""
        return solve_ik(self, target_pos, target_quat, q_init, q_hand, q_rest=q_rest,
                        options=options, generator=generator)

    def ik_strict(
        self,
        target_pos: Tensor,
        target_quat: Tensor,
        q_init: Tensor | None = None,
        q_hand: Tensor | None = None,
        *,
        q_rest: Tensor | None = None,
        options: IKOptions | None = None,
        generator: torch.Generator | None = None,
    ) -> IKResult:
        """:meth:`ik`, raising :class:`~hgrasp_torch.exceptions.UnreachableError` if any
        target is not reached."""
        return ik_strict(self, target_pos, target_quat, q_init, q_hand, q_rest=q_rest,
                         options=options, generator=generator)
