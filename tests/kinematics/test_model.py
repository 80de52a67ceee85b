"""RobotModel: FK against PyBullet's own link frames, Jacobians, IK, input errors."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch

from hgrasp_torch.exceptions import KinematicsError, NonFiniteError, ShapeError, UnreachableError
from hgrasp_torch.kinematics import RobotModel
from hgrasp_torch.kinematics.rotations import quat_angle, quat_to_matrix

from .conftest import random_q


def _bullet_frames(model: RobotModel, cid: int, body: int, q: torch.Tensor) -> dict:
    """link -> (position 3, quaternion wxyz 4) of PyBullet's URDF link frames at q."""
    for j, v in zip(model.pybullet_joint_indices(body, cid), q.tolist(), strict=True):
        p.resetJointState(body, j, v, physicsClientId=cid)
    out = {}
    for name, idx in model.pybullet_link_indices(body, cid).items():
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
    body = arm_model.load_in_pybullet(bullet)
    qs = random_q(arm_model, 12, seed=1)
    max_pos, max_rot, max_bp = _compare_fk(arm_model, bullet, body, qs)
    assert max_pos < 1e-5 and max_rot < 1e-5 and max_bp < 1e-5
    # the base quirk: PyBullet reports the COM pose, our helper predicts it
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=bullet)
    exp_pos, exp_orn = arm_model.pybullet_base_com_pose()
    assert np.allclose(pos, exp_pos, atol=1e-9) and np.allclose(orn, exp_orn, atol=1e-9)
    assert np.allclose(_root_frame(bullet, body, arm_model)[0], arm_model.base_position, atol=1e-9)


def test_free_hand_fk_matches_pybullet_with_a_moved_base(free_model, bullet):
    body = free_model.load_in_pybullet(bullet)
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
    got = free_model.base_pose_from_pybullet(com, orn)
    assert torch.allclose(got[:3], base[0, :3], atol=1e-9)
    assert float(quat_angle(got[3:], base[0, 3:])) < 1e-6  # PyBullet reports float32
    back_pos, back_orn = free_model.pybullet_base_com_pose(got)
    assert np.allclose(back_pos, com, atol=1e-9) and np.allclose(np.abs(np.dot(back_orn, orn)), 1)
    max_pos, max_rot, _ = _compare_fk(free_model, bullet, body, qs, base=base)
    assert max_pos < 1e-5 and max_rot < 1e-5


def test_joint_order_and_limits_match_pybullet(arm_model, bullet):
    body = arm_model.load_in_pybullet(bullet)
    idx = arm_model.pybullet_joint_indices(body, bullet)
    for k, (name, j) in enumerate(zip(arm_model.joint_names, idx, strict=True)):
        info = p.getJointInfo(body, j, physicsClientId=bullet)
        assert info[1].decode() == name
        assert info[8] == pytest.approx(arm_model.lower[k].item())
        assert info[9] == pytest.approx(arm_model.upper[k].item())
        assert info[10] == pytest.approx(arm_model.effort[k].item())
    assert arm_model.joint_names[:7] == arm_model.arm_joint_names
    assert list(idx) == sorted(idx)  # canonical order is PyBullet's order for this URDF


def test_fk_batches_over_leading_dims_and_is_differentiable(arm_model):
    qs = random_q(arm_model, 6, seed=3).reshape(2, 3, -1)
    pos, quat = arm_model.tool_pose(qs)
    assert pos.shape == (2, 3, 3) and quat.shape == (2, 3, 4)
    flat_pos, _ = arm_model.tool_pose(qs.reshape(6, -1))
    assert torch.allclose(pos.reshape(6, 3), flat_pos, atol=1e-12)
    assert arm_model.body_points(qs).shape == (2, 3, len(arm_model.body_point_links), 3)

    q = qs[0, :2].clone().requires_grad_(True)

    def f(x):
        return arm_model.body_points(x)[..., ::7, :]

    assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-6)


def test_arm_jacobian_matches_finite_differences(arm_model):
    q = random_q(arm_model, 4, seed=4)[:, :7]
    rt = arm_model.tool_in_root()
    t, jac = arm_model.arm_tool_kinematics(q, rt)
    h = 1e-6
    for j in range(7):
        dq = torch.zeros_like(q)
        dq[:, j] = h
        tp, _ = arm_model.arm_tool_kinematics(q + dq, rt)
        tm, _ = arm_model.arm_tool_kinematics(q - dq, rt)
        dv = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * h)
        dr = (tp[:, :3, :3] - tm[:, :3, :3]) / (2 * h) @ t[:, :3, :3].transpose(1, 2)
        dw = torch.stack([dr[:, 2, 1], dr[:, 0, 2], dr[:, 1, 0]], -1)
        assert torch.allclose(jac[:, :3, j], dv, atol=1e-7)
        assert torch.allclose(jac[:, 3:, j], dw, atol=1e-7)
    # the lean chain agrees with pytorch-kinematics' FK of the full model
    pos, _ = arm_model.tool_pose(arm_model.full_q(q))
    assert torch.allclose(t[:, :3, 3], pos, atol=1e-12)


def test_ik_reaches_targets_generated_by_fk(arm_model):
    qa = random_q(arm_model, 24, seed=5, margin=0.05)[:, :7]
    pos, quat = arm_model.tool_pose(arm_model.full_q(qa))
    res = arm_model.ik(pos, quat, generator=torch.Generator().manual_seed(0))
    assert bool(res.success.all())
    # check with the independent full-chain FK, not the solver's own chain
    got_pos, got_quat = arm_model.tool_pose(arm_model.full_q(res.q))
    assert float((got_pos - pos).norm(dim=-1).max()) < 1e-3
    assert float(quat_angle(got_quat, quat).max()) < 1e-2
    assert bool(((res.q >= arm_model.lower[:7]) & (res.q <= arm_model.upper[:7])).all())
    ep, er = arm_model.tool_errors(res.q, pos, quat)
    assert torch.allclose(ep, res.position_error, atol=1e-12)
    assert torch.allclose(er, res.rotation_error, atol=1e-9)


def test_ik_flags_unreachable_targets(arm_model):
    pos = torch.tensor([[3.0, 0.0, 0.5], [0.0, 0.0, -2.0]], dtype=torch.float64)
    quat = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, dtype=torch.float64)
    res = arm_model.ik(pos, quat, restarts=3, iterations=60)
    assert not bool(res.success.any())
    assert bool((res.position_error > 0.5).all())
    with pytest.raises(UnreachableError, match="did not reach"):
        arm_model.ik_strict(pos, quat, restarts=2, iterations=30)


def test_ik_with_a_held_hand_posture(arm_model):
    q_hand = arm_model.hand_rest.clone()
    q_hand[arm_model.hand_joint_names.index("rh_WRJ2")] = 0.1
    qa = random_q(arm_model, 4, seed=6, margin=0.1)[:, :7]
    pos, quat = arm_model.tool_pose(arm_model.full_q(qa, q_hand))
    res = arm_model.ik(pos, quat, q_hand=q_hand, generator=torch.Generator().manual_seed(1))
    got, _ = arm_model.tool_pose(arm_model.full_q(res.q, q_hand))
    assert bool(res.success.all()) and float((got - pos).norm(dim=-1).max()) < 1e-3


def test_bad_inputs_raise_typed_errors(arm_model, free_model):
    with pytest.raises(ShapeError, match="expected shape ... x 31"):
        arm_model.fk(torch.zeros(3, 30, dtype=torch.float64))
    with pytest.raises(NonFiniteError):
        arm_model.tool_pose(torch.full((31,), float("nan"), dtype=torch.float64))
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(NonFiniteError):
        arm_model.ik(torch.tensor([[float("nan"), 0.0, 0.0]], dtype=torch.float64), q)
    with pytest.raises(ShapeError):
        arm_model.ik(torch.zeros(2, 3, dtype=torch.float64), q)
    with pytest.raises(KinematicsError, match="unknown|not in robot"):
        arm_model.fk(arm_model.home, links=["rh_nowhere"])
    with pytest.raises(KinematicsError, match="no arm"):
        free_model.ik(torch.zeros(1, 3, dtype=torch.float64), q)


def test_free_hand_base_pose_for_tool_is_exact(free_model):
    qh = random_q(free_model, 5, seed=7)
    g = torch.Generator().manual_seed(3)
    pos = torch.rand(5, 3, generator=g, dtype=torch.float64)
    quat = torch.nn.functional.normalize(
        torch.randn(5, 4, generator=g, dtype=torch.float64), dim=-1
    )
    base = free_model.base_pose_for_tool(pos, quat, qh)
    got_pos, got_quat = free_model.tool_pose(qh, base_pose=base)
    assert torch.allclose(got_pos, pos, atol=1e-10)
    assert float(quat_angle(got_quat, quat).max()) < 1e-6


def test_ik_with_one_hand_posture_per_target(arm_model):
    qh = random_q(arm_model, 5, seed=8, margin=0.1)[:, 7:]
    qa = random_q(arm_model, 5, seed=9, margin=0.1)[:, :7]
    pos, quat = arm_model.tool_pose(arm_model.full_q(qa, qh))
    res = arm_model.ik(pos, quat, q_hand=qh, generator=torch.Generator().manual_seed(4))
    got, got_q = arm_model.tool_pose(arm_model.full_q(res.q, qh))
    assert bool(res.success.all()) and float((got - pos).norm(dim=-1).max()) < 1e-3
    # each target was solved with its own posture: swapping postures breaks the fit
    wrong, _ = arm_model.tool_pose(arm_model.full_q(res.q, qh.roll(1, 0)))
    assert float((wrong - pos).norm(dim=-1).min()) > 1e-3


def test_model_and_description_pickle_for_worker_processes(arm_model):
    import pickle

    clone = pickle.loads(pickle.dumps(arm_model))
    assert clone.joint_names == arm_model.joint_names
    q = random_q(arm_model, 3, seed=10)
    assert torch.allclose(clone.tool_pose(q)[0], arm_model.tool_pose(q)[0], atol=0)
    d = pickle.loads(pickle.dumps(arm_model.description))
    assert d == arm_model.description and hash(d) == hash(arm_model.description)


def test_finger_joints_move_only_their_finger(arm_model):
    fj = arm_model.finger_joint_names
    assert fj["index"] == ("rh_FFJ4", "rh_FFJ3", "rh_FFJ2", "rh_FFJ1")
    assert fj["little"][0] == "rh_LFJ5" and len(fj["thumb"]) == 5
    assert set(arm_model.hand_joint_names) - set(sum(fj.values(), ())) == {"rh_WRJ1", "rh_WRJ2"}
    tips = {f: s.tip for f, s in arm_model.description.fingers.items()}
    q0 = arm_model.home.clone()
    base = arm_model.fk(q0, links=list(tips.values()))
    for finger, joints in fj.items():
        q = q0.clone()
        for jn in joints:
            q[arm_model.joint_names.index(jn)] += 0.2
        moved = arm_model.fk(q, links=list(tips.values()))
        for other, tip in tips.items():
            dist = float((moved[tip][0] - base[tip][0]).norm())
            assert (dist > 1e-3) if other == finger else (dist < 1e-12)
