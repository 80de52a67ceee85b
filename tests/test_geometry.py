"""Quaternion and pose maths (hgrasp_torch.geometry) against closed forms, SciPy and
PyBullet (xyzw quaternions converted where they come in), and the NumPy single-pose
conversions against the torch ones."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
import torch
from scipy.spatial.transform import Rotation

from hgrasp_torch.exceptions import InputError, ShapeError
from hgrasp_torch.geometry import (
    matrix_to_quat,
    matrix_to_quat_array,
    pose_rotation_translation,
    pose_to_matrix,
    quat_angle,
    quat_multiply,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    quat_to_matrix_array,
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


def _matrix(q):
    """Rotation matrix of a unit (w, x, y, z) quaternion, written out independently."""
    w, x, y, z = q
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


def test_product_composes_rotations_b_first_then_a():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(32, 4, generator=g, dtype=torch.float64)
    b = torch.randn(32, 4, generator=g, dtype=torch.float64)
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    ab = quat_multiply(a, b)
    torch.testing.assert_close(ab.norm(dim=-1), torch.ones(32, dtype=torch.float64))
    for i in range(32):
        torch.testing.assert_close(_matrix(ab[i]), _matrix(a[i]) @ _matrix(b[i]))


def test_identity_and_broadcasting():
    q = torch.randn(5, 1, 4, dtype=torch.float64)
    one = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(quat_multiply(one, q), q)
    torch.testing.assert_close(quat_multiply(q, one), q)
    assert quat_multiply(q, torch.randn(3, 4, dtype=torch.float64)).shape == (5, 3, 4)


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat_array(quat_to_matrix_array(q)), q, atol=1e-12)


def test_quaternion_to_matrix_against_pybullet():
    q = _rand_quat(200, 5)
    m = quat_to_matrix(q)
    for i in range(len(q)):
        w, x, y, z = q[i].tolist()
        ref = np.asarray(p.getMatrixFromQuaternion([x, y, z, w]), dtype=np.float64).reshape(3, 3)
        np.testing.assert_allclose(m[i].numpy(), ref, atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix_array(q[i].numpy()), ref, atol=1e-12)


def _old_quat_to_matrix(q):
    """The simulator's former NumPy conversion, written out: the reference to rounding."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_the_numpy_conversions_are_the_torch_ones_and_scipys():
    rng = np.random.default_rng(7)
    qs = rng.normal(size=(2000, 4))
    qs[:500] /= np.linalg.norm(qs[:500], axis=1, keepdims=True)  # unit, and not
    batched = quat_to_matrix(torch.as_tensor(qs)).numpy()
    for i, q in enumerate(qs):
        m = quat_to_matrix_array(q)
        # what the simulator computed before to rounding (a few ulp: torch's CPU kernels
        # may fuse multiply-adds where NumPy rounds each product; 238 of these 2,000
        # differ in the last bits on some CPUs), and bit for bit the batched torch result
        np.testing.assert_allclose(m, _old_quat_to_matrix(q), rtol=0, atol=8 * np.finfo(float).eps)
        assert np.array_equal(m, batched[i])
        assert np.array_equal(quat_to_matrix_array(q.tolist()), m)
    ref = Rotation.from_quat(qs[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(batched, ref, atol=1e-12)
    # matrix -> quaternion: every branch of the NumPy conversion (trace > 0, and each
    # diagonal element the largest), against SciPy up to the sign and the torch one
    special = [Rotation.from_rotvec(math.pi * 0.99 * np.eye(3)[k]).as_matrix() for k in range(3)]
    for m in [*ref[:300], *special]:
        q = matrix_to_quat_array(m)
        want = Rotation.from_matrix(m).as_quat()[[3, 0, 1, 2]]
        want = want if want[0] >= 0 else -want
        np.testing.assert_allclose(q, want, atol=1e-12)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
        np.testing.assert_allclose(matrix_to_quat(torch.as_tensor(m)).numpy(), q, atol=1e-12)


def test_pose_to_matrix_and_pose_rotation_translation_against_scipy():
    q = _rand_quat(50, 6)
    t = torch.randn(50, 3, dtype=DT)
    m = pose_to_matrix(t, q)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    assert m.shape == (50, 4, 4)
    np.testing.assert_allclose(m[:, :3, :3].numpy(), ref, atol=1e-12)
    assert torch.equal(m[:, :3, 3], t)
    assert torch.equal(m[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=DT).expand(50, 4))
    for i in range(5):
        # a 7-vector [x, y, z, qw, qx, qy, qz] (any quaternion scale) or a 4 x 4 matrix
        r, tr = pose_rotation_translation(torch.cat([t[i], q[i]]))
        assert torch.equal(r, m[i, :3, :3]) and torch.equal(tr, t[i])
        r, _ = pose_rotation_translation(torch.cat([t[i], 3.0 * q[i]]))
        assert torch.allclose(r, m[i, :3, :3], atol=1e-15)
        r2, t2 = pose_rotation_translation(m[i])
        assert torch.equal(r2, m[i, :3, :3]) and torch.equal(t2, t[i])
    with pytest.raises(ShapeError, match="7-vector"):
        pose_rotation_translation(torch.zeros(6, dtype=DT))
    with pytest.raises(InputError, match="non-zero quaternion"):
        pose_rotation_translation(torch.zeros(7, dtype=DT))
