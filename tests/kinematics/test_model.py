"""RobotModel: batched, differentiable FK, the arm's Jacobian, input errors, pickling.

FK against PyBullet's own link frames is tests/sim/test_bullet_robot.py; IK is test_ik.py.
"""

from __future__ import annotations

import pytest
import torch

from hgrasp_torch.exceptions import KinematicsError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import quat_angle

from .conftest import random_q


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
