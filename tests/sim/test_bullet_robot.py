"""A RobotModel in PyBullet: its FK against PyBullet's own link frames, joint and link
indices, and the base's centre-of-mass pose (PyBullet's quirk) both ways."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch

from hgrasp_torch.geometry import quat_angle, quat_to_matrix
from hgrasp_torch.kinematics import RobotModel
from hgrasp_torch.sim.bullet_robot import (
    base_pose_from_pybullet,
    load_in_pybullet,
    pybullet_base_com_pose,
    pybullet_joint_indices,
    pybullet_link_indices,
)


def random_q(model: RobotModel, n: int, seed: int) -> torch.Tensor:
    """``n x J`` configurations uniform within the joint limits."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, model.n_joints, generator=g, dtype=model.dtype)
    return model.lower + u * (model.upper - model.lower)


def _bullet_frames(model: RobotModel, cid: int, body: int, q: torch.Tensor) -> dict:
    """link -> (position 3, quaternion wxyz 4) of PyBullet's URDF link frames at q."""
    for j, v in zip(pybullet_joint_indices(model, body, cid), q.tolist(), strict=True):
        p.resetJointState(body, j, v, physicsClientId=cid)
    out = {}
    for name, idx in pybullet_link_indices(model, body, cid).items():
        if idx == -1:
            continue
        s = p.getLinkState(body, idx, computeForwardKinematics=True, physicsClientId=cid)
        x, y, z, w = s[5]
        out[name] = (np.array(s[4]), np.array([w, x, y, z]))
    return out


def _compare_fk(model: RobotModel, cid: int, body: int, qs: torch.Tensor, base=None):
    fk = model.fk(qs, base_pose=base)
    pts = model.body_points(qs, base_pose=base)
    max_pos = max_rot = max_bp = 0.0
    for i, q in enumerate(qs):
        frames = _bullet_frames(model, cid, body, q)
        assert len(frames) >= 30
        for name, (bp_pos, bp_quat) in frames.items():
            pos, quat = fk[name]
            max_pos = max(max_pos, float(np.linalg.norm(pos[i].numpy() - bp_pos)))
            ang = quat_angle(quat[i], torch.tensor(bp_quat, dtype=quat.dtype))
            max_rot = max(max_rot, float(ang))
        for k, (lk, off) in enumerate(
            zip(model.body_point_links, model.body_point_offsets, strict=True)
        ):
            bpos, bquat = frames[lk] if lk in frames else _root_frame(cid, body, model)
            r = quat_to_matrix(torch.tensor(bquat)).numpy()
            ref = bpos + r @ off.numpy()
            max_bp = max(max_bp, float(np.linalg.norm(pts[i, k].numpy() - ref)))
    return max_pos, max_rot, max_bp


def _root_frame(cid: int, body: int, model: RobotModel):
    """PyBullet's base URDF frame: the COM pose composed with the inverse inertial offset."""
    com_pos, com_orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    inertial = p.getDynamicsInfo(body, -1, physicsClientId=cid)[3:5]
    inv_pos, inv_orn = p.invertTransform(inertial[0], inertial[1])
    pos, orn = p.multiplyTransforms(com_pos, com_orn, inv_pos, inv_orn)
    x, y, z, w = orn
    return np.array(pos), np.array([w, x, y, z])


def test_fk_matches_pybullet_on_random_configurations(arm_model, bullet):
    body = load_in_pybullet(arm_model, bullet)
    qs = random_q(arm_model, 12, seed=1)
    max_pos, max_rot, max_bp = _compare_fk(arm_model, bullet, body, qs)
    assert max_pos < 1e-5 and max_rot < 1e-5 and max_bp < 1e-5
    # the base quirk: PyBullet reports the COM pose, our helper predicts it
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=bullet)
    exp_pos, exp_orn = pybullet_base_com_pose(arm_model)
    assert np.allclose(pos, exp_pos, atol=1e-9) and np.allclose(orn, exp_orn, atol=1e-9)
    assert np.allclose(_root_frame(bullet, body, arm_model)[0], arm_model.base_position, atol=1e-9)


def test_free_hand_fk_matches_pybullet_with_a_moved_base(free_model, bullet):
    body = load_in_pybullet(free_model, bullet)
    qs = random_q(free_model, 6, seed=2)
    max_pos, max_rot, max_bp = _compare_fk(free_model, bullet, body, qs)
    assert max_pos < 1e-5 and max_rot < 1e-5 and max_bp < 1e-5
    # move the base through PyBullet (by its COM, the quirk) and pass the URDF-frame pose to fk
    com = [0.3, -0.2, 0.4]
    orn = p.getQuaternionFromEuler([0.3, -0.5, 1.2])
    p.resetBasePositionAndOrientation(body, com, orn, physicsClientId=bullet)
    root_pos, root_quat = _root_frame(bullet, body, free_model)
    base = torch.tensor([*root_pos, *root_quat], dtype=torch.float64).expand(len(qs), 7)
    # the model's own conversions agree with PyBullet's inertial-frame bookkeeping
    got = base_pose_from_pybullet(free_model, com, orn)
    assert torch.allclose(got[:3], base[0, :3], atol=1e-9)
    assert float(quat_angle(got[3:], base[0, 3:])) < 1e-6  # PyBullet reports float32
    back_pos, back_orn = pybullet_base_com_pose(free_model, got)
    assert np.allclose(back_pos, com, atol=1e-9) and np.allclose(np.abs(np.dot(back_orn, orn)), 1)
    max_pos, max_rot, _ = _compare_fk(free_model, bullet, body, qs, base=base)
    assert max_pos < 1e-5 and max_rot < 1e-5


def test_joint_order_and_limits_match_pybullet(arm_model, bullet):
    body = load_in_pybullet(arm_model, bullet)
    idx = pybullet_joint_indices(arm_model, body, bullet)
    for k, (name, j) in enumerate(zip(arm_model.joint_names, idx, strict=True)):
        info = p.getJointInfo(body, j, physicsClientId=bullet)
        assert info[1].decode() == name
        assert info[8] == pytest.approx(arm_model.lower[k].item())
        assert info[9] == pytest.approx(arm_model.upper[k].item())
        assert info[10] == pytest.approx(arm_model.effort[k].item())
    assert arm_model.joint_names[:7] == arm_model.arm_joint_names
    assert list(idx) == sorted(idx)  # canonical order is PyBullet's order for this URDF
