"""Quaternion helpers against closed forms and scipy."""

from __future__ import annotations

import math

import torch
from scipy.spatial.transform import Rotation

from hgrasp_torch.kinematics.rotations import (
    matrix_to_quat,
    quat_angle,
    quat_multiply,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    rotation_error,
)

DT = torch.float64


def _rand_quat(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=DT), dim=-1)


def test_matrix_round_trip_and_scipy():
    q = _rand_quat(500, 0)
    m = quat_to_matrix(q)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    assert torch.allclose(m, torch.as_tensor(ref), atol=1e-12)
    q2 = matrix_to_quat(m)
    assert float(quat_angle(q, q2).max()) < 1e-7
    assert bool((q2[:, 0] >= 0).all())


def test_multiply_rotate_and_angle():
    a, b = _rand_quat(100, 1), _rand_quat(100, 2)
    v = torch.randn(100, 3, dtype=DT)
    ab = quat_multiply(a, b)
    assert torch.allclose(quat_rotate(ab, v), quat_rotate(a, quat_rotate(b, v)), atol=1e-12)
    assert torch.allclose(quat_to_matrix(ab), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)
    ang = quat_angle(a, b)
    ref = (
        Rotation.from_quat(a[:, [1, 2, 3, 0]].numpy()).inv()
        * Rotation.from_quat(b[:, [1, 2, 3, 0]].numpy())
    ).magnitude()
    assert torch.allclose(ang, torch.as_tensor(ref), atol=1e-9)


def test_slerp_closed_form_about_one_axis():
    s = torch.linspace(0, 1, 11, dtype=DT)
    a = torch.tensor([1.0, 0, 0, 0], dtype=DT).expand(11, 4)
    th = 2.0
    b = torch.tensor([math.cos(th / 2), 0, 0, math.sin(th / 2)], dtype=DT).expand(11, 4)
    out = quat_slerp(a, b, s)
    ref = torch.stack([torch.cos(s * th / 2), 0 * s, 0 * s, torch.sin(s * th / 2)], -1)
    assert torch.allclose(out, ref, atol=1e-12)
    # the shorter arc is taken for antipodal representatives
    assert torch.allclose(quat_slerp(a, -b, s), ref, atol=1e-12)


def test_rotation_error_is_the_rotation_vector():
    q = _rand_quat(200, 3)
    r0 = quat_to_matrix(_rand_quat(200, 4))
    rv = torch.as_tensor(Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_rotvec())
    keep = rv.norm(dim=-1) < 3.0  # away from pi, where the vector is ambiguous
    r1 = quat_to_matrix(q) @ r0
    omega, ang = rotation_error(r1, r0)
    assert torch.allclose(omega[keep], rv[keep], atol=1e-9)
    assert torch.allclose(ang, rv.norm(dim=-1), atol=1e-9)
