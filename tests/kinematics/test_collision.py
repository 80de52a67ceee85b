"""CHOMP obstacle cost (eq. 24-25): closed forms, gradients, monotonicity, batch vs loop,
and the trajectory-based cost of candidate thetas."""

from __future__ import annotations

import math

import pytest
import torch

from hgrasp_torch.exceptions import ConfigError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import quat_multiply
from hgrasp_torch.kinematics.collision import (
    TrajectoryCollisionCost,
    chomp_local_cost,
    chomp_obstacle_cost,
    make_cost_hook,
)
from hgrasp_torch.kinematics.sdf import BoxSDF, UnionSDF, table_sdf

DT = torch.float64
EPS = 0.03


def _line(start, end, n: int) -> torch.Tensor:
    """``1 x n x 1 x 3``: one body point moving at constant speed from start to end."""
    s = torch.linspace(0, 1, n, dtype=DT)[:, None]
    a, b = torch.tensor(start, dtype=DT), torch.tensor(end, dtype=DT)
    return (a + s * (b - a))[None, :, None, :]


def test_local_cost_branches_are_continuous_and_grow_with_depth():
    d = torch.tensor([-0.05, -1e-9, 0.0, 1e-9, 0.01, EPS - 1e-9, EPS, 0.1], dtype=DT)
    c = chomp_local_cost(d, EPS)
    assert torch.allclose(c[:2], -d[:2] + EPS / 2)
    assert torch.allclose(c[2:7], (d[2:7] - EPS) ** 2 / (2 * EPS))
    assert c[-1] == 0
    assert abs(float(c[1] - c[3])) < 1e-8 and abs(float(c[5] - c[6])) < 1e-8
    dd = torch.linspace(-0.1, 0.1, 2001, dtype=DT)
    cc = chomp_local_cost(dd, EPS)
    assert bool((cc[1:] <= cc[:-1]).all())  # non-increasing in d = non-decreasing in depth


def test_zero_far_from_obstacles():
    g = torch.Generator().manual_seed(0)
    pts = 0.2 + torch.rand(4, 16, 9, 3, generator=g, dtype=DT)  # z >= 0.2 > eps
    assert torch.equal(chomp_obstacle_cost(pts, table_sdf(), EPS), torch.zeros(4, dtype=DT))


@pytest.mark.parametrize("lateral", [0.0, 0.07])
def test_constant_speed_through_a_plane_matches_the_closed_form(lateral):
    a, b = 0.05, 0.02  # from 5 cm above the table to 2 cm inside it
    pts = _line([0.0, 0.0, a], [lateral, 0.0, -b], 4001)
    cost = chomp_obstacle_cost(pts, table_sdf(), EPS)
    # 1/2 int c(d) ||v|| dt with d = z, dz = v_z dt:  (||v|| / |v_z|) * 1/2 int_{-b}^{a} c(z) dz
    integral = EPS**2 / 6 + EPS * b / 2 + b**2 / 2
    scale = math.hypot(lateral, a + b) / (a + b)
    assert float(cost) == pytest.approx(0.5 * scale * integral, rel=1e-6)


def test_monotone_in_penetration_depth_with_closed_form():
    costs = []
    for depth in (0.0, 0.005, 0.01, 0.02, 0.04):
        pts = _line([0.0, 0.0, -depth], [0.2, 0.0, -depth], 33)
        costs.append(float(chomp_obstacle_cost(pts, table_sdf(), EPS)))
        assert costs[-1] == pytest.approx(0.5 * (depth + EPS / 2) * 0.2, rel=1e-9)
    assert all(b > a for a, b in zip(costs, costs[1:], strict=False))


def test_gradient_check_float64():
    g = torch.Generator().manual_seed(1)
    box = BoxSDF([[0.1, 0.0, 0.05]], [[0.04, 0.04, 0.05]])
    sdf = UnionSDF(table_sdf(), box)
    pts = torch.rand(2, 6, 3, 3, generator=g, dtype=DT) * torch.tensor([0.2, 0.1, 0.08], dtype=DT)
    pts = pts - torch.tensor([0.0, 0.05, 0.01], dtype=DT)
    pts.requires_grad_(True)
    radii = torch.tensor([0.0, 0.01, 0.005], dtype=DT)
    assert float(chomp_obstacle_cost(pts.detach(), sdf, EPS, radii=radii).sum()) > 0
    assert torch.autograd.gradcheck(
        lambda x: chomp_obstacle_cost(x, sdf, EPS, radii=radii), (pts,), eps=1e-7, atol=1e-6
    )


def test_batch_equals_loop_and_reductions():
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(5, 12, 7, 3, generator=g, dtype=DT) * 0.1 - 0.02
    sdf = UnionSDF(table_sdf(), BoxSDF([[0.05, 0.05, 0.0]], [[0.02, 0.02, 0.02]]))
    batch = chomp_obstacle_cost(pts, sdf, EPS)
    loop = torch.stack([chomp_obstacle_cost(pts[i : i + 1], sdf, EPS)[0] for i in range(5)])
    assert torch.allclose(batch, loop, atol=1e-15)
    total = chomp_obstacle_cost(pts, sdf, EPS, reduction="sum")
    assert torch.allclose(total, 7 * batch)
    # a radius is the same as moving the obstacle surface outwards by it
    r = torch.full((7,), 0.01, dtype=DT)
    shifted = chomp_obstacle_cost(pts, lambda x: sdf(x) - 0.01, EPS)
    assert torch.allclose(chomp_obstacle_cost(pts, sdf, EPS, radii=r), shifted)


def test_bad_inputs():
    with pytest.raises(ShapeError, match="batch x T x B x 3"):
        chomp_obstacle_cost(torch.zeros(3, 4, 3, dtype=DT), table_sdf(), EPS)
    with pytest.raises(ShapeError, match="T >= 2"):
        chomp_obstacle_cost(torch.zeros(1, 1, 2, 3, dtype=DT), table_sdf(), EPS)
    with pytest.raises(NonFiniteError):
        chomp_obstacle_cost(torch.full((1, 2, 1, 3), float("nan"), dtype=DT), table_sdf(), EPS)
    with pytest.raises(ConfigError):
        chomp_obstacle_cost(torch.zeros(1, 2, 1, 3, dtype=DT), table_sdf(), 0.0)
    with pytest.raises(ShapeError, match="signed_distance returned"):
        chomp_obstacle_cost(torch.zeros(1, 2, 1, 3, dtype=DT), lambda x: x.sum(), EPS)


def _thetas(n: int, seed: int) -> torch.Tensor:
    yaw = math.pi / 2
    qz = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], dtype=DT)
    q = quat_multiply(qz, torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=DT))
    g = torch.Generator().manual_seed(seed)
    xy = torch.tensor([0.6, 0.0], dtype=DT) + 0.06 * (torch.rand(n, 2, generator=g, dtype=DT) - 0.5)
    grasp = torch.cat([xy, torch.full((n, 1), 0.10, dtype=DT)], -1)
    return torch.cat([grasp, grasp + torch.tensor([0.0, 0.0, 0.06], dtype=DT), q.expand(n, 4)], -1)


def test_trajectory_cost_hand_points_agree_between_full_and_rigid(arm_model):
    th = _thetas(3, 3)
    full = TrajectoryCollisionCost(arm_model, table_sdf(), EPS, num_points=24, body="full")
    rigid = TrajectoryCollisionCost(arm_model, table_sdf(), EPS, num_points=24, body="hand")
    a, b = full.body_point_paths(th), rigid.body_point_paths(th)
    assert bool(a.reachable.all())
    hand = [i for i, lk in enumerate(a.links) if lk in arm_model.hand_link_names]
    assert len(hand) == b.points.shape[2] and len(hand) < a.points.shape[2]
    assert torch.allclose(a.points[:, :, hand], b.points, atol=1e-6)
    # the joint path's body points are the model's FK of that path
    fk = arm_model.body_points(arm_model.full_q(a.joint_path.q))
    assert torch.allclose(a.points, fk, atol=1e-12)


def test_trajectory_cost_sees_an_obstacle_on_the_approach(arm_model):
    th = _thetas(2, 4)
    far_box = BoxSDF([[0.0, -0.8, 0.1]], [[0.05, 0.05, 0.1]])
    # a box right where the first candidate's hand descends
    hit_box = BoxSDF([th[0, :3].tolist()], [[0.03, 0.03, 0.03]])
    cost = TrajectoryCollisionCost(arm_model, far_box, EPS, num_points=24)
    c_far = cost(th)
    assert torch.equal(c_far, torch.zeros(2, dtype=DT))
    c_hit = cost(th, signed_distance=hit_box)
    # the palm's points end 3 cm inside the box: a mean over all 44 points of about 1e-4
    assert float(c_hit[0]) > 2e-5
    paths = cost.body_point_paths(th)
    d = hit_box(paths.points[0]) - paths.radii
    assert bool((d < 0).any())  # some body points do penetrate
    # batch equals loop through the planner too
    single = torch.stack([cost(th[i], signed_distance=hit_box) for i in range(2)]).reshape(2)
    assert torch.allclose(c_hit, single, atol=1e-9)


def test_unreachable_candidates_get_the_unreachable_cost(arm_model):
    th = _thetas(2, 5)
    th[1, :3] = torch.tensor([1.7, 0.0, 0.1], dtype=DT)
    th[1, 3:6] = th[1, :3] + torch.tensor([0.0, 0.0, 0.06], dtype=DT)
    cost = TrajectoryCollisionCost(
        arm_model,
        table_sdf(),
        EPS,
        num_points=16,
        unreachable_cost=7.0,
        solve_kwargs={"restarts": 2, "seed_iterations": 40},
    )
    c = cost(th)
    assert float(c[1]) == 7.0 and float(c[0]) < 7.0


def test_cost_hook_maps_candidates_to_costs(arm_model):
    th = _thetas(6, 6).reshape(2, 3, 10)
    cost = TrajectoryCollisionCost(arm_model, table_sdf(), EPS, num_points=12, body="hand")
    x = torch.randn(2, 3, 5, dtype=torch.float32)  # candidate features, whatever the learner uses
    lookup = {i: th.reshape(6, 10)[i] for i in range(6)}

    def theta_of(xx: torch.Tensor) -> torch.Tensor:
        return torch.stack([lookup[i] for i in range(6)]).reshape(2, 3, 10)

    hook = make_cost_hook(theta_of, cost, weight=2.0)
    out = hook(x)
    assert out.shape == (2, 3) and out.dtype == torch.float32
    assert torch.allclose(out.double(), 2.0 * cost(th), atol=1e-6)
    with pytest.raises(ShapeError):
        make_cost_hook(lambda xx: torch.zeros(2, 3, 9), cost)(x)


def test_free_hand_cost_uses_the_rigid_hand(free_model):
    th = _thetas(2, 7)
    cost = TrajectoryCollisionCost(free_model, table_sdf(), EPS, num_points=16)
    assert cost.body == "hand"
    paths = cost.body_point_paths(th)
    # oracle: the tool path moved by base_pose_for_tool, then the model's own FK of the hand
    from hgrasp_torch.kinematics import plan_grasp_motion

    tp = plan_grasp_motion(th, 16)
    base = free_model.base_pose_for_tool(tp.positions, tp.quaternions)
    fk = free_model.body_points(free_model.hand_rest.expand(2, 16, -1), base_pose=base)
    assert torch.allclose(paths.points, fk, atol=1e-12)
    low = th.clone()
    low[:, 2] = -0.01  # the palm ends 1 cm inside the table
    assert bool((cost(low) > cost(th)).all())
    with pytest.raises(ConfigError, match="no arm"):
        TrajectoryCollisionCost(free_model, table_sdf(), EPS, body="full")
    with pytest.raises(ConfigError):
        TrajectoryCollisionCost(free_model, table_sdf(), 0.0)


@pytest.mark.parametrize("body", ["full", "hand"])
def test_one_posture_per_candidate_equals_separate_costs(arm_model, body):
    th = _thetas(4, 8)
    qa = arm_model.hand_rest.clone()
    qb = arm_model.hand_rest.clone()
    qb[arm_model.hand_joint_names.index("rh_WRJ1")] = -0.4
    qb[arm_model.hand_joint_names.index("rh_FFJ3")] = 0.8
    sdf = UnionSDF(table_sdf(), BoxSDF([th[0, :3].tolist()], [[0.03, 0.03, 0.03]]))
    mixed = torch.stack([qa, qb, qb, qa])
    cost = TrajectoryCollisionCost(arm_model, sdf, EPS, num_points=16, body=body)
    got = cost(th, q_hand=mixed)
    for i in range(4):
        one = TrajectoryCollisionCost(
            arm_model, sdf, EPS, num_points=16, body=body, q_hand=mixed[i]
        )
        assert torch.allclose(got[i], one(th[i : i + 1])[0], atol=1e-9)
    assert not torch.allclose(cost(th, q_hand=qb), cost(th, q_hand=qa))
    with pytest.raises(ShapeError, match="one posture per theta"):
        cost(th, q_hand=mixed[:3])


def _sphere_cloud(center, radius: float, n: int = 800) -> tuple[torch.Tensor, torch.Tensor]:
    """Points and outward normals of a sphere (a Fibonacci lattice)."""
    k = torch.arange(n, dtype=DT) + 0.5
    phi = torch.acos(1 - 2 * k / n)
    th = math.pi * (1 + 5**0.5) * k
    nrm = torch.stack([torch.cos(th) * torch.sin(phi), torch.sin(th) * torch.sin(phi),
                       torch.cos(phi)], -1)
    return torch.tensor(center, dtype=DT) + radius * nrm, nrm


def _scene_cost(model, **kw):
    from hgrasp_torch.kinematics.collision import SceneCollisionCost

    return SceneCollisionCost(model, 0.005, start_height=0.1, **kw)


def test_scene_cost_is_zero_far_from_the_table_and_the_object(arm_model):
    th = _thetas(3, 6)
    th[:, 2] += 0.15  # grasp 25 cm above the table, via 31 cm
    th[:, 5] += 0.15
    cloud, normals = _sphere_cloud([0.6, 0.45, 0.05], 0.04)  # 45 cm to the side
    out = _scene_cost(arm_model)(th, cloud=cloud, normals=normals)
    assert torch.equal(out.cost, torch.zeros(3, dtype=DT))
    assert bool((out.clearance > 0.1).all())


def test_scene_cost_sees_an_approach_through_the_table(arm_model):
    fn = _scene_cost(arm_model, against=("table",))
    th = _thetas(1, 7).repeat(4, 1)
    drops = torch.tensor([0.0, 0.05, 0.09, 0.11], dtype=DT)
    th[:, 2] -= drops  # the grasp pose lowered towards and then into the table
    th[:, 5] -= drops
    out = fn(th)
    # the table is a half-space in z: lowering a whole approach by delta lowers its
    # clearance by exactly delta
    assert torch.allclose(out.clearance[0] - out.clearance, drops, atol=1e-12)
    assert float(out.clearance[0]) > 0.005 and float(out.cost[0]) == 0.0
    assert float(out.clearance[-1]) < 0 < float(out.cost[-1])
    assert bool((out.cost[1:] >= out.cost[:-1]).all())  # deeper costs more


def test_scene_table_cost_ignores_fingers_but_not_the_palm(arm_model):
    """The rollout lets fingertips brush the table; the palm and the arm must not touch it."""
    fn = _scene_cost(arm_model, against=("table",))
    paths = fn._paths.body_point_paths(_thetas(1, 8))
    final = paths.points[0, -1]  # B x 3 at the grasp pose
    finger = fn._finger
    assert bool(finger.any()) and not bool(finger.all())
    lowest_finger = float((final[finger, 2] - paths.radii[finger]).min())
    lowest_other = float((final[~finger, 2] - paths.radii[~finger]).min())
    assert lowest_finger < lowest_other  # the palm points down: fingertips lead
    th = _thetas(1, 8)
    # lower the approach until the fingertips (not the palm) are 1 mm in the table
    drop = lowest_finger + 0.001
    assert lowest_other - drop > 0.005  # the palm then still clears the table (7 mm)
    th[:, 2] -= drop
    th[:, 5] -= drop
    out = fn(th)
    assert float(out.clearance[0]) == pytest.approx(lowest_other - drop, abs=1e-9)
    assert float(out.cost[0]) == 0.0  # beyond the margin: the fingers' 1 mm costs nothing


def test_scene_cost_sees_the_object_on_the_way_but_not_at_the_grasp(arm_model):
    fn = _scene_cost(arm_model, against=("object",))
    th = _thetas(1, 9)
    via = th[0, 3:6]
    grasp = th[0, :3]
    # a ball on the way down to the via point (3 cm above it) and one at the grasp point
    on_the_way, n1 = _sphere_cloud((via + th.new_tensor([0.0, 0.0, 0.04])).tolist(), 0.02)
    at_grasp, n2 = _sphere_cloud((grasp - th.new_tensor([0.0, 0.0, 0.03])).tolist(), 0.03)
    c_way = fn(th, cloud=on_the_way, normals=n1)
    c_grasp = fn(th, cloud=at_grasp, normals=n2)
    assert float(c_way.cost[0]) > 1e-4
    # the palm and the fingers reach the object after the via point: no cost there
    assert float(c_grasp.cost[0]) == 0.0
    # only the table and boxes count for the clearance: no table here, no boxes
    assert math.isinf(float(c_way.clearance[0]))
    with pytest.raises(Exception, match="normals"):
        fn(th, cloud=on_the_way)


def test_scene_cost_counts_boxes_in_cost_and_clearance(arm_model):
    fn = _scene_cost(arm_model)
    th = _thetas(2, 10)
    th[:, 2] += 0.1
    th[:, 5] += 0.1
    box = torch.tensor([[*th[0, :3].tolist(), 0.02, 0.02, 0.02, 1.0, 0.0, 0.0, 0.0]], dtype=DT)
    with_box = fn(th, boxes=box)
    without = fn(th)
    assert float(with_box.cost[0]) > 0 and float(with_box.clearance[0]) < 0
    assert float(without.cost[0]) == 0 and float(without.clearance[0]) > 0
    # the second candidate is 2-6 cm away in x, y: far from the box's own body points
    assert float(with_box.clearance[1]) <= float(without.clearance[1])
