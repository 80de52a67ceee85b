"""The NumPy IK kernels (``backend="numpy"``/``"auto"``) against the torch implementation.

Every kernel is cross-checked against its torch twin; the joint paths of both backends are
checked against an independent oracle: the full-chain pytorch-kinematics FK of the returned
joints (``tool_pose``; not the lean arm chain both backends iterate on), on real grasp paths
built exactly as ``RolloutEngine.plan`` builds them and on random reachable targets.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hgrasp_torch.geometry import quat_angle, quat_to_matrix, rotation_error
from hgrasp_torch.kinematics import RobotModel, plan_grasp_motion, solve_joint_path
from hgrasp_torch.kinematics.dls_numpy import dls_np, rotation_error_np
from hgrasp_torch.kinematics.ik import IKOptions, dls

from .conftest import random_q

DT = torch.float64


def _random_rotations(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_matrix(torch.randn(n, 4, generator=g, dtype=DT))


def test_arm_kinematics_kernel_matches_torch(arm_model):
    q = random_q(arm_model, 9, seed=11)[:, :7]
    qh = random_q(arm_model, 3, seed=12)[:, 7:]
    ch = arm_model.arm_chain_numpy()
    for root_tool in (arm_model.tool_in_root(), arm_model.tool_in_root(qh[0])):
        m_r, m_p = arm_model.tool_post(root_tool)
        r, p, jac = arm_model.arm_kinematics(q, m_r, m_p)
        r2, p2, jac2 = ch.kin(q.numpy(), ch.tool_post(root_tool.numpy()))
        np.testing.assert_allclose(r2, r.numpy(), atol=1e-13)
        np.testing.assert_allclose(p2, p.numpy(), atol=1e-13)
        np.testing.assert_allclose(jac2, jac.numpy(), atol=1e-13)
    # one hand posture per row
    rt = arm_model.tool_in_root(qh.repeat(3, 1))  # 9 x 4 x 4
    m_r, m_p = arm_model.tool_post(rt)
    r, p, jac = arm_model.arm_kinematics(q, m_r, m_p)
    r2, p2, jac2 = ch.kin(q.numpy(), ch.tool_post(rt.numpy()))
    np.testing.assert_allclose(p2, p.numpy(), atol=1e-13)
    np.testing.assert_allclose(jac2, jac.numpy(), atol=1e-13)


def test_rotation_error_kernel_matches_torch():
    a = _random_rotations(64, 1)
    b = _random_rotations(64, 2)
    # near-identical and near-opposite (angle ~ pi) pairs as well as generic ones
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=DT) / torch.tensor([0.3, -0.5, 0.8]).norm()
    for ang in (1e-10, 1e-6, 3.0, np.pi - 1e-7):
        h = torch.cat([torch.tensor([np.cos(ang / 2)], dtype=DT), np.sin(ang / 2) * axis])
        a = torch.cat([a, b[:1]])
        b = torch.cat([b, (quat_to_matrix(h) @ b[:1])])
    om, ang = rotation_error(b, a)
    om2, ang2 = rotation_error_np(b.numpy(), a.numpy())
    np.testing.assert_allclose(ang2, ang.numpy(), atol=1e-12)
    np.testing.assert_allclose(om2, om.numpy(), atol=1e-9)


@pytest.mark.parametrize("null_gain", [0.0, 0.5])
def test_dls_kernel_matches_torch_with_early_stop_and_groups(arm_model, null_gain):
    # 4 targets x 3 restarts; one target unreachable so the early stop drops rows unevenly
    n_t, groups = 4, 3
    qs = random_q(arm_model, n_t, seed=5, margin=0.1)[:, :7]
    rt = arm_model.tool_in_root()
    t, _ = arm_model.arm_tool_kinematics(qs, rt)
    t[3, :3, 3] = torch.tensor([1.7, 0.0, 0.3], dtype=DT)
    target = t.repeat(groups, 1, 1)
    q0 = random_q(arm_model, n_t * groups, seed=6)[:, :7]
    damping = (0.05, 0.005)
    options = IKOptions(iterations=60, damping=damping, rotation_weight=0.5,
                        null_space_gain=null_gain, max_step=0.3)
    q_t = dls(arm_model, q0, target, rt, q0, options, tol=(1e-5, 1e-4), groups=groups)
    ch = arm_model.arm_chain_numpy()
    tg = target.numpy()
    lo, hi = arm_model.lower[:7].numpy(), arm_model.upper[:7].numpy()
    q_n = dls_np(
        ch,
        q0.numpy(),
        tg[:, :3, :3],
        tg[:, :3, 3],
        ch.tool_post(rt.numpy()),
        q0.numpy(),
        lo,
        hi,
        60,
        damping,
        0.5,
        null_gain,
        0.3,
        tol=(1e-5, 1e-4),
        groups=groups,
    )
    # 60 iterations from random seeds, some against the joint limits: rounding differences
    # (the kernels agree to 1e-13) grow to ~1e-8 rad; a wrong step would be >> 1e-3
    np.testing.assert_allclose(q_n, q_t.numpy(), atol=1e-6, rtol=0)
    assert not np.array_equal(q_n, q0.numpy())  # it did iterate


def test_ik_backends_agree_and_reach_their_targets(arm_model):
    q = random_q(arm_model, 12, seed=21, margin=0.05)
    qh = q[0, 7:]
    pos, quat = arm_model.tool_pose(arm_model.full_q(q[:, :7], qh))
    res = {
        b: arm_model.ik(pos, quat, q_hand=qh, generator=torch.Generator().manual_seed(3),
                        options=IKOptions(backend=b))
        for b in ("numpy", "torch")
    }
    assert torch.equal(res["numpy"].success, res["torch"].success)
    assert bool(res["numpy"].success.sum() >= 10)
    torch.testing.assert_close(res["numpy"].q, res["torch"].q, atol=1e-7, rtol=0)
    for r in res.values():  # the oracle: full-chain FK at the returned joints
        got_p, got_q = arm_model.tool_pose(arm_model.full_q(r.q, qh))
        ok = r.success
        assert float((got_p - pos).norm(dim=-1)[ok].max()) < 1e-3
        assert float(quat_angle(got_q, quat)[ok].max()) < 1e-2
        torch.testing.assert_close((got_p - pos).norm(dim=-1), r.position_error, atol=1e-9, rtol=0)


def _learner_paths():
    """(task path, hand pre-shape) exactly as RolloutEngine.plan passes them on."""
    import hgrasp_torch.sim.rollout as rollout
    from hgrasp_torch.sim import GraspSimulator

    captured = []
    solve = rollout.solve_joint_path

    def spy(model, path, **kwargs):
        captured.append((path, kwargs["q_hand"]))
        return solve(model, path, **kwargs)

    rng = np.random.default_rng(7)
    rollout.solve_joint_path = spy
    try:
        with GraspSimulator(seed=0) as sim:
            for i, name in enumerate(("P1", "M1", "W1", "P2")):
                sim.reset(name, seed=i)
                for g, recipe in sim.recipes.items():
                    try:
                        sim.engine.plan(
                            sim.scripted_theta(g, rng, jitter_scale=2.0),
                            recipe,
                            torch.Generator().manual_seed(i),
                        )
                    except Exception:  # noqa: BLE001 - a failed path is a case too
                        pass
    finally:
        rollout.solve_joint_path = solve
    return captured


def _random_reachable_paths(model: RobotModel, cases, n: int, seed: int):
    """Grasp paths to random targets near the learner's: the grasp pose is the FK of a solved
    learner grasp configuration moved by up to +-0.25 rad per joint (reachable by
    construction), approached from 6 cm above, with that case's hand posture."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(n):
        pth, qh = cases[k % len(cases)]
        jp = solve_joint_path(model, pth, q_hand=qh, generator=torch.Generator().manual_seed(k))
        q = jp.q[0, -1] + 0.5 * (torch.rand(7, generator=g, dtype=DT) - 0.5)
        q = torch.minimum(torch.maximum(q, model.lower[:7]), model.upper[:7])
        pos, quat = model.tool_pose(model.full_q(q, torch.as_tensor(qh, dtype=DT)))
        th = torch.cat([pos, pos + torch.tensor([0.0, 0.0, 0.06], dtype=DT), quat])
        out.append((plan_grasp_motion(th, 55), qh))
    return out


def _check_against_fk(model, path, q_hand, jp):
    qh = model.hand_rest if q_hand is None else torch.as_tensor(q_hand, dtype=DT)
    pos, quat = model.tool_pose(model.full_q(jp.q[0], qh))
    ep = (pos - path.positions[0]).norm(dim=-1)
    er = quat_angle(quat, path.quaternions[0])
    # the reported errors are the oracle's (to rounding), so the success flag means it
    assert abs(float(ep.max()) - float(jp.max_position_error[0])) < 1e-9
    assert abs(float(er.max()) - float(jp.max_rotation_error[0])) < 1e-7
    if bool(jp.success[0]):
        assert float(ep.max()) < 1e-3 and float(er.max()) < 1e-2
        assert float(jp.max_joint_step[0]) <= 0.2


def test_joint_paths_of_both_backends_agree_on_real_and_random_paths(arm_model):
    cases = _learner_paths()
    assert len(cases) >= 12
    assert all(pth.positions.shape[:2] == (1, 55) for pth, _ in cases)
    cases += _random_reachable_paths(arm_model, cases, 10, seed=8)
    n_ok = 0
    for i, (pth, qh) in enumerate(cases):
        jp = {
            b: solve_joint_path(
                arm_model, pth, q_hand=qh, generator=torch.Generator().manual_seed(i), backend=b
            )
            for b in ("numpy", "torch")
        }
        fast, ref = jp["numpy"], jp["torch"]
        assert bool(fast.success[0]) == bool(ref.success[0]), i
        for b in jp.values():
            _check_against_fk(arm_model, pth, qh, b)
        if bool(ref.success[0]):
            # the same branch and the same solution to rounding (measured <= 3e-9 rad; a
            # branch change is ~0.1-1 rad). Failed paths may differ: when no restart of the
            # first point succeeds, the one with the least error wins, and rounding can pick
            # another restart with an equally failing error.
            torch.testing.assert_close(fast.q, ref.q, atol=1e-6, rtol=0)
            # quality not worse than the torch path's, to rounding
            assert float(fast.max_position_error[0]) <= float(ref.max_position_error[0]) + 1e-8
            assert float(fast.max_rotation_error[0]) <= float(ref.max_rotation_error[0]) + 1e-7
            assert float(fast.max_joint_step[0]) <= float(ref.max_joint_step[0]) + 1e-6
            n_ok += 1
    assert n_ok >= len(cases) // 2, n_ok  # mostly solvable: the comparison is not vacuous


def test_tool_in_root_cache_is_per_posture_and_not_aliased(arm_model):
    q = random_q(arm_model, 2, seed=41)
    a0 = arm_model.tool_in_root(q[0, 7:])
    b0 = arm_model.tool_in_root(q[1, 7:])
    assert not torch.allclose(a0, b0)  # the wrist moves the tool: postures are told apart
    a0.zero_()  # a caller mutating its copy does not touch the cache
    a1 = arm_model.tool_in_root(q[0, 7:])
    root = arm_model.description.hand.root_link
    t = arm_model.link_transforms(
        arm_model.full_q(torch.zeros(7, dtype=DT), q[0, 7:]), [root, arm_model._tool_link]
    )
    ref = torch.linalg.inv(t[0]) @ t[1] @ arm_model._tool_offset
    torch.testing.assert_close(a1, ref, atol=1e-12, rtol=0)
    qh = q[0, 7:].clone().requires_grad_(True)
    out = arm_model.tool_in_root(qh)
    assert out.requires_grad  # with gradients: computed, not taken from the cache
