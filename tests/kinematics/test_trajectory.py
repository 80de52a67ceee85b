"""theta -> task path -> joint path: geometry, accuracy, smoothness, batch vs loop."""

from __future__ import annotations

import math

import pytest
import torch

from hgrasp_torch.exceptions import ConfigError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import quat_angle, quat_multiply
from hgrasp_torch.kinematics import (
    plan_grasp_motion,
    plan_joint_move,
    solve_joint_path,
)
from hgrasp_torch.kinematics.trajectory import body_points_along, min_jerk, planned_tool_path

from .conftest import random_q

DT = torch.float64


def _palm_down(yaw: float) -> torch.Tensor:
    qz = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], dtype=DT)
    return quat_multiply(qz, torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=DT))


def _thetas(n: int, seed: int = 0) -> torch.Tensor:
    """Reachable palm-down grasps around (0.6, 0, 0.1), fingers towards +y, via 6 cm above."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.tensor([0.6, 0.0], dtype=DT) + 0.08 * (torch.rand(n, 2, generator=g, dtype=DT) - 0.5)
    grasp = torch.cat([xy, torch.full((n, 1), 0.10, dtype=DT)], -1)
    via = grasp + torch.tensor([0.0, 0.0, 0.06], dtype=DT)
    return torch.cat([grasp, via, _palm_down(math.pi / 2).expand(n, 4)], -1)


def test_min_jerk_closed_form():
    t = torch.linspace(0, 1, 101, dtype=DT)
    s = min_jerk(t)
    assert s[0] == 0 and s[-1] == 1 and bool((s[1:] >= s[:-1]).all())
    # symmetric about the middle, zero slope at both ends
    assert torch.allclose(s + s.flip(0), torch.ones_like(s), atol=1e-12)
    assert float((s[1] - s[0]) / (t[1] - t[0])) < 1e-2


def test_task_path_geometry_side_approach():
    xg = torch.tensor([0.6, 0.0, 0.08], dtype=DT)
    xv = torch.tensor([0.5, 0.0, 0.08], dtype=DT)  # approach along +x
    q = torch.tensor([0.5, 0.5, 0.5, 0.5], dtype=DT)
    path = plan_grasp_motion(torch.cat([xg, xv, q]), num_points=201, duration=2.0)
    pos = path.positions[0]
    assert path.positions.shape == (1, 201, 3) and path.quaternions.shape == (1, 201, 4)
    assert torch.allclose(pos[0], xv + torch.tensor([0, 0, 0.12], dtype=DT), atol=1e-12)
    assert torch.allclose(pos[-1], xg, atol=1e-12)
    assert float(path.times_s[-1]) == pytest.approx(2.0)
    # passes through the via point (to within one sample spacing)
    step = (pos[1:] - pos[:-1]).norm(dim=-1).max()
    assert float((pos - xv).norm(dim=-1).min()) <= float(step)
    # after the via point the path is the straight segment via -> grasp
    after = pos[path.times >= path.via_times[0] + 1e-9]
    assert torch.allclose(after[:, 1:], xv[1:].expand(len(after), 2), atol=1e-12)
    assert bool((after[1:, 0] >= after[:-1, 0] - 1e-12).all())
    # never dips below the via/grasp height on the descent
    assert float(pos[:, 2].min()) >= 0.08 - 1e-12
    # starts and ends at rest (min-jerk)
    assert float((pos[1] - pos[0]).norm()) < 1e-3 * float(step) * 100
    assert float((pos[-1] - pos[-2]).norm()) < float(step)
    # constant orientation when the start orientation is q_grasp
    assert float(quat_angle(path.quaternions[0], q.expand(201, 4)).max()) < 1e-9


def test_task_path_orientation_slerp_reaches_q_grasp_at_via():
    th = _thetas(1)
    q_start = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=DT)
    path = plan_grasp_motion(th, num_points=101, start_quaternion=q_start)
    quat = path.quaternions[0]
    qg = th[0, 6:]
    assert float(quat_angle(quat[0], q_start)) < 1e-9
    at_via = path.times >= path.via_times[0]
    assert float(quat_angle(quat[at_via], qg.expand(int(at_via.sum()), 4)).max()) < 1e-2
    ang = quat_angle(quat, qg.expand(101, 4))
    assert bool((ang[1:] <= ang[:-1] + 1e-9).all())  # monotone towards q_grasp
    assert torch.allclose(quat.norm(dim=-1), torch.ones(101, dtype=DT), atol=1e-12)


def test_joint_path_follows_the_task_path(arm_model):
    th = _thetas(4, seed=1)
    path = plan_grasp_motion(th, num_points=120, duration=1.0)
    jp = solve_joint_path(arm_model, path, generator=torch.Generator().manual_seed(0))
    assert jp.q.shape == (4, 120, 7)
    assert bool(jp.success.all())
    # independent check: full-chain FK of the solution against the task path
    pos, quat = arm_model.tool_pose(arm_model.full_q(jp.q))
    assert float((pos - path.positions).norm(dim=-1).max()) < 1e-3
    assert float(quat_angle(quat, path.quaternions).max()) < 1e-2
    # smooth: no branch jumps; the largest joint step is small and matches the report
    steps = (jp.q[:, 1:] - jp.q[:, :-1]).abs().amax(dim=(-1, -2))
    assert torch.allclose(steps, jp.max_joint_step)
    assert float(steps.max()) < 0.05
    assert bool(((jp.q >= arm_model.lower[:7]) & (jp.q <= arm_model.upper[:7])).all())


def test_joint_path_batch_equals_loop(arm_model):
    th = _thetas(3, seed=2)
    path = plan_grasp_motion(th, num_points=40)
    seed = arm_model.rest[:7]
    batch = solve_joint_path(arm_model, path, q_seed=seed, restarts=1)
    for i in range(3):
        one = plan_grasp_motion(th[i : i + 1], num_points=40)
        single = solve_joint_path(arm_model, one, q_seed=seed, restarts=1)
        assert torch.allclose(batch.q[i], single.q[0], atol=1e-8)
        assert bool(batch.success[i] == single.success[0])


def test_unreachable_path_is_reported(arm_model):
    th = _thetas(2, seed=3)
    th[1, :3] = torch.tensor([1.6, 0.0, 0.1], dtype=DT)  # beyond the arm's reach
    th[1, 3:6] = th[1, :3] + torch.tensor([0.0, 0.0, 0.06], dtype=DT)
    jp = solve_joint_path(
        arm_model, plan_grasp_motion(th, num_points=24), restarts=2, seed_iterations=40
    )
    assert bool(jp.success[0]) and not bool(jp.success[1])
    assert float(jp.max_position_error[1]) > 0.1


def test_joint_move_with_and_without_lift(arm_model):
    th = _thetas(1, seed=4)
    path = plan_grasp_motion(th, num_points=30)
    jp = solve_joint_path(arm_model, path, generator=torch.Generator().manual_seed(0))
    q_start = jp.q[:, 0]
    home = arm_model.home[:7]
    direct = plan_joint_move(arm_model, home, q_start, num_points=50)
    assert torch.allclose(direct.q[:, 0], home.expand(1, 7)) and torch.allclose(
        direct.q[:, -1], q_start
    )
    assert bool(direct.success.all())
    high = plan_joint_move(
        arm_model,
        home,
        q_start,
        num_points=51,
        lift=0.1,
        generator=torch.Generator().manual_seed(0),
    )
    assert bool(high.success.all())
    z_direct = arm_model.tool_pose(arm_model.full_q(direct.q))[0][..., 2].max()
    z_high = arm_model.tool_pose(arm_model.full_q(high.q))[0][..., 2].max()
    z_ends = max(
        float(arm_model.tool_pose(arm_model.full_q(home))[0][2]),
        float(arm_model.tool_pose(arm_model.full_q(q_start))[0][0, 2]),
    )
    assert float(z_high) >= z_ends + 0.1 - 1e-3 and float(z_high) > float(z_direct)
    assert torch.allclose(high.q[:, -1], q_start)


def test_bad_theta_inputs():
    with pytest.raises(ShapeError, match="x 10"):
        plan_grasp_motion(torch.zeros(3, 9, dtype=DT))
    th = _thetas(1)
    th[0, 2] = float("nan")
    with pytest.raises(NonFiniteError):
        plan_grasp_motion(th)
    th = _thetas(1)
    th[0, 6:] = 0
    with pytest.raises(NonFiniteError, match="q_grasp"):
        plan_grasp_motion(th)
    with pytest.raises(ConfigError):
        plan_grasp_motion(_thetas(1), num_points=1)
    with pytest.raises(ConfigError):
        plan_grasp_motion(_thetas(1), via_tangent="spline")


def test_joint_paths_with_one_hand_posture_per_path(arm_model):
    th = _thetas(3, seed=5)
    qh = arm_model.hand_rest.expand(3, -1).clone()
    qh[:, arm_model.hand_joint_names.index("rh_WRJ1")] = torch.tensor([-0.6, -0.4, -0.5])
    path = plan_grasp_motion(th, num_points=24)
    jp = solve_joint_path(arm_model, path, q_hand=qh, generator=torch.Generator().manual_seed(0))
    assert bool(jp.success.all())
    pos, _ = arm_model.tool_pose(arm_model.full_q(jp.q, qh[:, None, :]))
    assert float((pos - path.positions).norm(dim=-1).max()) < 1e-3
    with pytest.raises(ShapeError, match="q_hand: expected"):
        solve_joint_path(arm_model, path, q_hand=qh[:2])


def _synthetic_path(q: torch.Tensor, times_s: torch.Tensor):
    from hgrasp_torch.kinematics import JointPath

    b = q.shape[0]
    z = torch.zeros(b, dtype=DT)
    return JointPath(q, times_s / times_s[-1], times_s, torch.ones(b, dtype=torch.bool), z, z, z)


def test_joint_velocities_and_interpolation_closed_forms():
    from hgrasp_torch.kinematics.trajectory import interpolate_joint_path, joint_velocities

    t = torch.linspace(0.0, 2.0, 41, dtype=DT)
    a = torch.tensor([0.3, -0.2, 0.1], dtype=DT)
    b = torch.tensor([0.05, 0.4, -0.7], dtype=DT)
    q = (a + b * t[:, None])[None]  # linear in time: velocity b everywhere
    path = _synthetic_path(q, t)
    assert torch.allclose(joint_velocities(path), b.expand(1, 41, 3), atol=1e-12)
    ts = torch.linspace(-0.1, 2.1, 157, dtype=DT)
    qi, vi = interpolate_joint_path(path, ts)
    inside = (ts >= 0) & (ts <= 2)
    tc = ts.clamp(0, 2)
    assert torch.allclose(qi[0], a + b * tc[:, None], atol=1e-12)
    assert torch.allclose(vi[0, inside], b.expand(int(inside.sum()), 3), atol=1e-12)
    assert bool((vi[0, ~inside] == 0).all())
    # through every sample, and close to a smooth (sine) motion between them
    qs = torch.sin(t)[None, :, None].expand(2, 41, 1)
    qi, vi = interpolate_joint_path(_synthetic_path(qs, t), t)
    assert torch.allclose(qi, qs, atol=1e-12)
    mid = 0.5 * (t[1:] + t[:-1])
    qm, vm = interpolate_joint_path(_synthetic_path(qs, t), mid)
    # O(h^3) inside (central-difference tangents); the end segments use one-sided ones
    assert float((qm[0, 1:-1, 0] - torch.sin(mid[1:-1])).abs().max()) < 1e-5
    assert float((qm[0, :, 0] - torch.sin(mid)).abs().max()) < 5e-4
    assert float((vm[0, 1:-1, 0] - torch.cos(mid[1:-1])).abs().max()) < 2e-3


def test_review_geometry_is_the_planned_path_and_the_sampled_body_points(arm_model):
    theta = _thetas(1, seed=4)[0]
    path = planned_tool_path(theta.numpy())
    ref = plan_grasp_motion(theta, num_points=24).positions[0]
    assert path.shape == (24, 3) and torch.equal(torch.as_tensor(path), ref)
    assert torch.allclose(torch.as_tensor(path[-1]), theta[:3], atol=1e-12)
    q = random_q(arm_model, 11, seed=2, margin=0.1)
    pts = body_points_along(arm_model, q.numpy(), samples=6)
    idx = torch.linspace(0, 10, 6).round().long()
    assert torch.equal(torch.as_tensor(pts), arm_model.body_points(q[idx]))
    arm = body_points_along(arm_model, q[:, :arm_model.n_arm].numpy(), samples=3)
    assert arm.shape == (3, *arm_model.body_points(q[:1]).shape[1:])
    assert body_points_along(arm_model, None) is None
    assert body_points_along(arm_model, q[:0].numpy()) is None
