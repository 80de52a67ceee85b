"""The candidate-local frame in which contexts ``s`` and motion parameters ``theta`` live.

A policy that sees world coordinates would have to relearn a grasp for every object
position and yaw. The learner therefore expresses ``s`` (eq. 9) and ``theta`` (eq. 26) in a
frame attached to each grasp candidate:

* origin: ``(x, y)`` of the centroid of the configured fingers' contact centres, and
  ``z = ground_z`` (the table top, 0 by default) — so heights above the table are kept;
* z axis: world up ``(0, 0, 1)``;
* x axis: the horizontal projection of ``centre(fingers[1]) - centre(fingers[0])`` (with
  the paper's fingers, index minus thumb); when that is shorter than ``1e-6`` (one finger
  configured, or the fingers stacked vertically) the horizontal projection of
  ``normal(fingers[0])`` (the thumb's normal), and world x if that is degenerate too;
* y axis: ``z x x``.

The frame is a translation plus a yaw ``psi`` about world z, so a rigid planar motion of
the object (translation in any direction, rotation about the vertical) moves the frame
with it and leaves local contexts unchanged. Positions map as
``p_local = R^T (p_world - o)``, directions (normals) as ``n_local = R^T n_world`` and
quaternions (w, x, y, z) as ``q_local = q_frame^-1 * q_world`` with
``q_frame = (cos psi/2, 0, 0, sin psi/2)``; the ``*_to_world`` methods are their exact
inverses. Everything is batched: a frame holds ``N`` poses and maps ``N x ...`` arrays
(a single unbatched vector is accepted with ``N = 1``).

Layouts: ``s = [x_f, n_f for each finger f]`` (``6F``), ``theta = [x_grasp (3), x_via (3),
q_grasp (4, w x y z)]`` (``10``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.environment import FINGERS, THETA_DIM
from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import quat_multiply as quaternion_multiply

__all__ = ["CandidateFrame", "make_frames", "quaternion_multiply"]

_EPS = 1e-6


@dataclass(frozen=True, eq=False)
class CandidateFrame:
    """``N`` candidate-local frames (translation + yaw), see the module docstring.

    Attributes:
        origin: ``N x 3`` frame origins in the world.
        yaw: ``N`` rotation of the frame's x axis about world z (radians).
        fingers: the fingers of the contexts this frame maps.
    """

    origin: Tensor
    yaw: Tensor
    fingers: tuple[str, ...]

    @property
    def rotation(self) -> Tensor:
        """``N x 3 x 3`` frame axes as columns, in world coordinates."""
        c, s = self.yaw.cos(), self.yaw.sin()
        z, o = torch.zeros_like(c), torch.ones_like(c)
        return torch.stack(
            [torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)],
            -2,
        )

    @property
    def quaternion(self) -> Tensor:
        """``N x 4`` (w, x, y, z) of the frame's rotation."""
        h = 0.5 * self.yaw
        z = torch.zeros_like(h)
        return torch.stack([h.cos(), z, z, h.sin()], -1)

    def __len__(self) -> int:
        return int(self.origin.shape[0])

    @classmethod
    def from_context(
        cls, s_world: Any, fingers: Sequence[str] = ("thumb", "index"), ground_z: float = 0.0
    ) -> CandidateFrame:
        """Frames of ``N`` contexts.

        Args:
            s_world: ``N x 6F`` (or ``6F``) contexts in the world frame.
            fingers: the ``F`` fingers of the contexts, in their order.
            ground_z: the table height.

        Returns:
            :class:`CandidateFrame` with ``N`` frames, same dtype and device as ``s_world``.
        """
        fingers = tuple(fingers)
        if not fingers or any(f not in FINGERS for f in fingers):
            raise InputError(f"fingers: expected names from {FINGERS}, got {fingers}")
        s = _batch(s_world, 6 * len(fingers), "s_world")
        c = s.reshape(s.shape[0], len(fingers), 6)
        centres, normals = c[..., :3], c[..., 3:]
        xy = centres[..., :2].mean(1)
        origin = torch.cat([xy, torch.full_like(xy[:, :1], float(ground_z))], 1)
        if len(fingers) >= 2:
            d = centres[:, 1, :2] - centres[:, 0, :2]
        else:
            d = torch.zeros_like(xy)
        alt = normals[:, 0, :2]
        use_d = d.norm(dim=1) > _EPS
        use_alt = ~use_d & (alt.norm(dim=1) > _EPS)
        world_x = torch.zeros_like(d)
        world_x[:, 0] = 1.0
        dx = torch.where(use_d[:, None], d, torch.where(use_alt[:, None], alt, world_x))
        yaw = torch.atan2(dx[:, 1], dx[:, 0])
        return cls(origin=origin, yaw=yaw, fingers=fingers)

    # ---------------------------------------------------------------- contexts
    def context_to_local(self, s: Any) -> Tensor:
        """``N x 6F`` world contexts -> local (positions moved, normals rotated)."""
        return self._map_context(s, to_local=True)

    def context_to_world(self, s: Any) -> Tensor:
        """``N x 6F`` local contexts -> world; the inverse of :meth:`context_to_local`."""
        return self._map_context(s, to_local=False)

    def _map_context(self, s: Any, to_local: bool) -> Tensor:
        f = len(self.fingers)
        x = _batch(s, 6 * f, "s", like=self.origin)
        n = self._check_n(x)
        c = x.reshape(n, f, 2, 3)
        pos = self._points(c[:, :, 0], to_local)
        nrm = self._dirs(c[:, :, 1], to_local)
        return torch.stack([pos, nrm], 2).reshape(n, 6 * f)

    # ---------------------------------------------------------------- theta
    def theta_to_local(self, theta: Any) -> Tensor:
        """``N x 10`` world theta -> local (positions moved, quaternion rotated)."""
        return self._map_theta(theta, to_local=True)

    def theta_to_world(self, theta: Any) -> Tensor:
        """``N x 10`` local theta -> world; the inverse of :meth:`theta_to_local`."""
        return self._map_theta(theta, to_local=False)

    def _map_theta(self, theta: Any, to_local: bool) -> Tensor:
        x = _batch(theta, THETA_DIM, "theta", like=self.origin)
        n = self._check_n(x)
        pos = self._points(x[:, :6].reshape(n, 2, 3), to_local).reshape(n, 6)
        q = x[:, 6:]
        qf = self.quaternion.to(x.dtype).expand(n, 4)
        if to_local:
            qf = qf * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=x.dtype, device=x.device)
        q2 = quaternion_multiply(qf, q)
        q2 = q2 / q2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return torch.cat([pos, q2], 1)

    # ---------------------------------------------------------------- helpers
    def _check_n(self, x: Tensor) -> int:
        n = len(self)
        if x.shape[0] != n and n != 1:
            raise ShapeError(
                f"CandidateFrame holds {n} frames but got {x.shape[0]} rows; pass one row per "
                f"frame (or use a single frame)"
            )
        return x.shape[0]

    def _points(self, p: Tensor, to_local: bool) -> Tensor:
        """``N x k x 3`` positions."""
        r = self.rotation.to(p.dtype).expand(p.shape[0], 3, 3)
        o = self.origin.to(p.dtype).expand(p.shape[0], 3)[:, None, :]
        if to_local:
            return (p - o) @ r
        return p @ r.transpose(1, 2) + o

    def _dirs(self, v: Tensor, to_local: bool) -> Tensor:
        r = self.rotation.to(v.dtype).expand(v.shape[0], 3, 3)
        return v @ r if to_local else v @ r.transpose(1, 2)


def make_frames(contexts_world: Tensor, fingers: Sequence[str], mode: str,
                points: Any = None) -> CandidateFrame:
    """Candidate frames of ``N x 6F`` world contexts, as the learner's policies and GPs use.

    ``mode="yaw"``: :meth:`CandidateFrame.from_context` (translation + yaw from thumb ->
    index).
    ``mode="translation"``: the same origin with the world's axes (yaw 0): policies and GPs
    generalise over object position but keep world orientations. World axes, because the
    arm reaches only a narrow range of approach azimuths, and on rotationally symmetric
    objects (spheres, cylinders) the thumb -> index direction of a candidate is arbitrary
    (measured: candidate yaws spread over +-2 rad on the W and M objects while the
    demonstrations' were consistent), so rotating theta by it turns most approaches
    unreachable.
    ``mode="object"``: world axes, origin under the horizontal centroid of the observed
    cloud ``points`` (``n x 3``) at table height, the same for every candidate of an
    observation. Then theta is the grasp relative to the object, whichever candidate it
    was chosen for, and s says where on the object the candidate lies. Algorithm 1 places a
    patch wherever it fits (on a sphere, anywhere), so in the translation frame the same
    physical grasp has a different theta for every candidate: measured on the training
    objects, a policy fitted to the demonstrations misses the scripted grasp at the
    candidates the learner chose by 2.2-3.0 cm for power in the translation frame, by
    0.3-0.4 cm in this one.

    Raises:
        InputError: ``mode="object"`` without a usable cloud ``points``.
    """
    frames = CandidateFrame.from_context(contexts_world, fingers)
    if mode == "translation":
        frames = CandidateFrame(origin=frames.origin, yaw=torch.zeros_like(frames.yaw),
                                fingers=frames.fingers)
    elif mode == "object":
        if points is None:
            raise InputError("the object frame needs the observed cloud (points)")
        pts = torch.as_tensor(np.asarray(points, dtype=float), dtype=frames.origin.dtype)
        if pts.ndim != 2 or pts.shape[-1] != 3 or len(pts) == 0:
            raise InputError(f"points: expected an n x 3 cloud with n >= 1, got "
                             f"{tuple(pts.shape)}")
        xy = pts[:, :2].mean(0)
        origin = torch.cat([xy, torch.zeros(1, dtype=pts.dtype)]).expand_as(frames.origin)
        frames = CandidateFrame(origin=origin.clone(), yaw=torch.zeros_like(frames.yaw),
                                fingers=frames.fingers)
    return frames


def _batch(x: Any, width: int, name: str, like: Tensor | None = None) -> Tensor:
    t = torch.as_tensor(x)
    if like is not None:
        t = t.to(device=like.device, dtype=like.dtype if not t.is_floating_point() else t.dtype)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if t.dim() == 1:
        t = t[None]
    if t.dim() != 2 or t.shape[1] != width:
        raise ShapeError(f"{name}: expected N x {width} (or {width}), got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise NonFiniteError(f"{name}: expected finite values, got NaN or inf")
    return t
