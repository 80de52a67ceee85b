"""IK of the arm: targets reached (checked by the full-chain FK, not the solver's own
chain), unreachable targets flagged, held hand postures, the backend choice, the options."""

from __future__ import annotations

import pytest
import torch

from hgrasp_torch.exceptions import ConfigError, UnreachableError
from hgrasp_torch.geometry import quat_angle
from hgrasp_torch.kinematics import IKOptions, RobotModel
from hgrasp_torch.kinematics.ik import solve_ik, use_numpy

from .conftest import random_q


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
    res = arm_model.ik(pos, quat, options=IKOptions(restarts=3, iterations=60))
    assert not bool(res.success.any())
    assert bool((res.position_error > 0.5).all())
    with pytest.raises(UnreachableError, match="did not reach"):
        arm_model.ik_strict(pos, quat, options=IKOptions(restarts=2, iterations=30))


def test_ik_with_a_held_hand_posture(arm_model):
    q_hand = arm_model.hand_rest.clone()
    q_hand[arm_model.hand_joint_names.index("rh_WRJ2")] = 0.1
    qa = random_q(arm_model, 4, seed=6, margin=0.1)[:, :7]
    pos, quat = arm_model.tool_pose(arm_model.full_q(qa, q_hand))
    res = arm_model.ik(pos, quat, q_hand=q_hand, generator=torch.Generator().manual_seed(1))
    got, _ = arm_model.tool_pose(arm_model.full_q(res.q, q_hand))
    assert bool(res.success.all()) and float((got - pos).norm(dim=-1).max()) < 1e-3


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


def test_auto_backend_choice_and_errors(arm_model):
    q = arm_model.rest[:7].expand(2, 7)
    assert use_numpy(arm_model, "auto", q)
    assert not use_numpy(arm_model, "torch", q)
    g = q.clone().requires_grad_(True)
    assert not use_numpy(arm_model, "auto", g)  # gradients: torch keeps the graph
    with torch.no_grad():
        assert use_numpy(arm_model, "auto", g)
    with pytest.raises(ConfigError):
        use_numpy(arm_model, "jax", q)
    m32 = RobotModel("iiwa_shadow", dtype=torch.float32)
    assert not use_numpy(m32, "auto", q.float())
    with pytest.raises(ConfigError):
        use_numpy(m32, "numpy", q.float())
    # the float32 model still solves (torch path)
    pos, quat = m32.tool_pose(m32.full_q(m32.rest[:7].unsqueeze(0)))
    res = m32.ik(pos, quat, generator=torch.Generator().manual_seed(0))
    assert bool(res.success.all()) and res.q.dtype == torch.float32


def test_the_default_options_are_the_solvers_defaults():
    assert IKOptions() == IKOptions(
        iterations=120, restarts=6, restart_noise=0.5, position_tolerance=1e-3,
        rotation_tolerance=1e-2, rotation_weight=0.5, damping=(0.05, 0.005),
        null_space_gain=0.02, max_step=0.3, backend="auto")


def test_the_model_method_is_the_solver(arm_model):
    qa = random_q(arm_model, 5, seed=31, margin=0.05)[:, :7]
    pos, quat = arm_model.tool_pose(arm_model.full_q(qa))
    a = arm_model.ik(pos, quat, generator=torch.Generator().manual_seed(2))
    b = solve_ik(arm_model, pos, quat, generator=torch.Generator().manual_seed(2),
                 options=IKOptions())
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
