"""Quaternion and pose maths, the one home for the whole package.

Quaternions are (w, x, y, z), as everywhere in hgrasp_torch (PyBullet's and SciPy's are
(x, y, z, w): convert where they come in). The torch functions broadcast over leading
dimensions and are differentiable; ``kinematics``, ``perception`` and ``sim`` all build on
this module, so none has to import another for its rotations. For single poses held as
NumPy arrays (the simulator's), :func:`quat_to_matrix_array` is :func:`quat_to_matrix`
(bit for bit) and :func:`matrix_to_quat_array` is a NumPy conversion of its own.

Poses: :func:`pose_to_matrix` takes a position and a quaternion (batched) to ``4 x 4``
transforms; :func:`pose_rotation_translation` splits one pose given as a 7-vector or a
``4 x 4`` matrix into its rotation and translation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, ShapeError

__all__ = [
    "quat_normalize",
    "quat_conjugate",
    "quat_multiply",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_rotate",
    "quat_slerp",
    "quat_angle",
    "rotation_error",
    "pose_to_matrix",
    "pose_rotation_translation",
    "quat_to_matrix_array",
    "matrix_to_quat_array",
]


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of ``... x 4`` quaternions (rotation b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """``... x 4`` -> unit quaternions with non-negative w (the same rotation)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(eps)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_conjugate(q: Tensor) -> Tensor:
    """``... x 4`` -> the conjugate (the inverse rotation for unit quaternions)."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """``... x 4`` (w, x, y, z) -> ``... x 3 x 3`` rotation matrices (q is normalised first)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: Tensor) -> Tensor:
    """``... x 3 x 3`` rotation matrices -> ``... x 4`` unit quaternions with w >= 0.

    Uses the numerically stable branch (largest of w, x, y, z) per element.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    t = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        dim=-1,
    )
    r = torch.sqrt(t.clamp_min(1e-12))  # 2|w|, 2|x|, 2|y|, 2|z| candidates
    c0 = torch.stack([r[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1) / (2 * r[..., :1])
    c1 = torch.stack([m21 - m12, r[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1) / (2 * r[..., 1:2])
    c2 = torch.stack([m02 - m20, m10 + m01, r[..., 2] ** 2, m21 + m12], dim=-1) / (2 * r[..., 2:3])
    c3 = torch.stack([m10 - m01, m20 + m02, m21 + m12, r[..., 3] ** 2], dim=-1) / (2 * r[..., 3:4])
    cands = torch.stack([c0, c1, c2, c3], dim=-2)  # ... x 4 x 4
    best = t.argmax(dim=-1, keepdim=True)
    q = torch.gather(cands, -2, best.unsqueeze(-1).expand(best.shape + (4,))).squeeze(-2)
    return quat_normalize(q)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotates ``... x 3`` vectors by ``... x 4`` unit quaternions."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Geodesic angle (rad, in [0, pi]) between ``... x 4`` unit quaternions; ``...``."""
    # atan2 of the relative rotation's vector and scalar parts: accurate near 0, unlike acos,
    # and insensitive to small normalisation errors (e.g. float32 quaternions from PyBullet)
    d = quat_multiply(quat_conjugate(a), b)
    return 2 * torch.atan2(d[..., 1:].norm(dim=-1), d[..., 0].abs())


def quat_slerp(a: Tensor, b: Tensor, s: Tensor) -> Tensor:
    """Spherical linear interpolation along the shorter arc.

    Args:
        a: ``... x 4`` start quaternions.
        b: ``... x 4`` end quaternions.
        s: ``...`` interpolation parameters in [0, 1] (broadcast against a, b without the
            last dimension).

    Returns:
        ``... x 4`` unit quaternions.
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    dot = dot.abs().clamp(max=1.0)
    s = s.unsqueeze(-1)
    omega = torch.acos(dot)
    sin_o = torch.sin(omega)
    small = sin_o < 1e-6
    safe = torch.where(small, torch.ones_like(sin_o), sin_o)
    wa = torch.where(small, 1 - s, torch.sin((1 - s) * omega) / safe)
    wb = torch.where(small, s, torch.sin(s * omega) / safe)
    out = wa * a + wb * b
    return out / out.norm(dim=-1, keepdim=True)


def rotation_error(r_target: Tensor, r_current: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation vector taking ``r_current`` to ``r_target`` in the world frame.

    Args:
        r_target: ``... x 3 x 3``.
        r_current: ``... x 3 x 3``.

    Returns:
        ``(omega, angle)``: ``... x 3`` rotation vectors (axis * angle, world frame) with
        ``exp(omega) r_current = r_target``, and ``...`` angles in [0, pi].
    """
    re = r_target @ r_current.transpose(-1, -2)
    v = 0.5 * torch.stack(
        [
            re[..., 2, 1] - re[..., 1, 2],
            re[..., 0, 2] - re[..., 2, 0],
            re[..., 1, 0] - re[..., 0, 1],
        ],
        dim=-1,
    )
    s = v.norm(dim=-1)
    c = 0.5 * (re[..., 0, 0] + re[..., 1, 1] + re[..., 2, 2] - 1)
    angle = torch.atan2(s, c)
    scale = torch.where(s > 1e-9, angle / s.clamp_min(1e-12), torch.ones_like(s))
    return v * scale.unsqueeze(-1), angle


def pose_to_matrix(position: Tensor, quaternion: Tensor) -> Tensor:
    """``... x 3`` positions and ``... x 4`` quaternions -> ``... x 4 x 4`` transforms."""
    r = quat_to_matrix(quaternion)
    top = torch.cat([r, position.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def pose_rotation_translation(pose: Any, dtype: torch.dtype = torch.float64
                              ) -> tuple[Tensor, Tensor]:
    """Rotation and translation of one pose.

    Args:
        pose: ``7`` vector ``[x, y, z, qw, qx, qy, qz]`` (quaternion normalised here) or a
            ``4 x 4`` homogeneous matrix (object frame -> world).

    Returns:
        ``(R, t)``: ``3 x 3`` and ``3`` with ``world = R @ local + t``.

    Raises:
        ShapeError: neither a 7-vector nor a 4 x 4 matrix.
        InputError: non-finite values or a zero quaternion.
    """
    p = torch.as_tensor(pose, dtype=dtype)
    if p.shape == (4, 4):
        return p[:3, :3].clone(), p[:3, 3].clone()
    if p.shape != (7,):
        raise ShapeError(
            f"object_pose: expected a 7-vector [x, y, z, qw, qx, qy, qz] or a 4 x 4 matrix, "
            f"got shape {tuple(p.shape)}"
        )
    if not bool(torch.isfinite(p).all()) or float(p[3:].norm()) < 1e-12:
        raise InputError(f"object_pose: expected finite values and a non-zero quaternion, got {p}")
    return quat_to_matrix(p[3:]), p[:3].clone()


# ---------------------------------------------------------------------- NumPy, one pose
def quat_to_matrix_array(q: Sequence[float]) -> np.ndarray:
    """(w, x, y, z) -> ``3 x 3`` float64 rotation matrix (normalised first):
    :func:`quat_to_matrix` for one quaternion given as a sequence or NumPy array."""
    return quat_to_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()


def matrix_to_quat_array(r: np.ndarray) -> np.ndarray:
    """``3 x 3`` rotation matrix -> normalised (w, x, y, z) with w >= 0, in NumPy.

    Shepperd's method with the trace branch first (the batched :func:`matrix_to_quat`
    picks the largest component for every matrix; the two agree to rounding, ~1e-16).
    """
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
