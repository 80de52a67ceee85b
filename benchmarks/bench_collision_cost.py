"""Collision cost of 60 candidates x 32 time steps x all body points.

Target: the cost evaluation (signed distances + eq. 24-25 over the body-point paths) in 20 ms
or less on this machine. Printed separately: the planning (task paths + joint paths by IK),
the body-point forward kinematics along the joint paths, and the rigid-hand approximation
end to end, and the learner's cost against the scene (``SceneCollisionCost``: table, the
object's point cloud, boxes, and each approach's clearance). Peer: PyBullet's own
closest-point queries (a small sphere probe per body point
and time step, what one would do without SDFs), timed on a subsample and scaled.

Run: ``python benchmarks/bench_collision_cost.py``.
"""

from __future__ import annotations

import math
import os
import statistics
import time

import pybullet as p
import torch

from hgrasp_torch.geometry import quat_multiply
from hgrasp_torch.kinematics import (
    BoxSDF,
    PointCloudSDF,
    RobotModel,
    TrajectoryCollisionCost,
    UnionSDF,
    chomp_obstacle_cost,
    plan_grasp_motion,
    solve_joint_path,
    table_sdf,
)
from hgrasp_torch.kinematics.collision import SceneCollisionCost

TARGET_MS = 20.0
N_CAND, T = 60, 32
EPS = 0.03
DT = torch.float64


def _timeit(fn, repeat: int = 15) -> tuple[float, float, object]:
    out = fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts) * 1e3, statistics.median(ts) * 1e3, out


def _candidates() -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    yaw = math.pi / 2 + 0.4 * (torch.rand(N_CAND, generator=g, dtype=DT) - 0.5)
    qz = torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], -1)
    q = quat_multiply(qz, torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=DT).expand(N_CAND, 4))
    xy = torch.tensor([0.6, 0.0], dtype=DT) + 0.1 * (
        torch.rand(N_CAND, 2, generator=g, dtype=DT) - 0.5
    )
    grasp = torch.cat([xy, 0.08 + 0.04 * torch.rand(N_CAND, 1, generator=g, dtype=DT)], -1)
    via = grasp + torch.tensor([0.0, 0.0, 0.06], dtype=DT)
    return torch.cat([grasp, via, q], -1)


def _cylinder_cloud(center, radius: float, height: float, n: int):
    g = torch.Generator().manual_seed(1)
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=DT)
    z = torch.rand(n, generator=g, dtype=DT) * height
    pts = torch.stack([radius * torch.cos(phi), radius * torch.sin(phi), z], -1)
    nrm = torch.stack([torch.cos(phi), torch.sin(phi), 0 * z], -1)
    return pts + torch.tensor(center, dtype=DT), nrm


def _bullet_peer(points: torch.Tensor, boxes: BoxSDF, n_sample: int = 400) -> float:
    """ms per full evaluation, scaled from ``n_sample`` sphere-probe queries against boxes."""
    cid = p.connect(p.DIRECT)
    try:
        for c, h, q in zip(boxes.centers, boxes.half_extents, boxes.quaternions, strict=True):
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=h.tolist(), physicsClientId=cid)
            w, x, y, z = q.tolist()
            p.createMultiBody(
                0, shape, basePosition=c.tolist(), baseOrientation=[x, y, z, w], physicsClientId=cid
            )
        sph = p.createCollisionShape(p.GEOM_SPHERE, radius=1e-3, physicsClientId=cid)
        probe = p.createMultiBody(0, sph, basePosition=[5, 5, 5], physicsClientId=cid)
        flat = points.reshape(-1, 3)
        idx = torch.randperm(flat.shape[0], generator=torch.Generator().manual_seed(2))[:n_sample]
        t0 = time.perf_counter()
        for x in flat[idx].tolist():
            p.resetBasePositionAndOrientation(probe, x, [0, 0, 0, 1], physicsClientId=cid)
            for body in range(boxes.centers.shape[0]):
                p.getClosestPoints(probe, body, EPS, physicsClientId=cid)
        per_query = (time.perf_counter() - t0) / n_sample
    finally:
        p.disconnect(cid)
    return per_query * flat.shape[0] * 1e3


def main() -> None:
    torch.set_num_threads(1)
    model = RobotModel("iiwa_shadow")
    theta = _candidates()
    boxes = BoxSDF(
        [[0.6, 0.13, 0.06], [0.48, -0.05, 0.05], [0.72, -0.08, 0.04]],
        [[0.03, 0.03, 0.06], [0.02, 0.04, 0.05], [0.04, 0.02, 0.04]],
    )
    scene = UnionSDF(table_sdf(), boxes)
    cloud_pts, cloud_n = _cylinder_cloud([0.6, 0.0, 0.0], 0.02, 0.12, 500)
    scene_cloud = UnionSDF(scene, PointCloudSDF(cloud_pts, cloud_n, far=EPS))

    print(
        f"collision cost: {N_CAND} candidates x {T} time steps x "
        f"{len(model.body_point_links)} body points, float64, one torch thread"
    )
    load = os.getloadavg()[0]
    print(
        f"  (load average {load:.1f} on {os.cpu_count()} cores: timings scale with it; the "
        f"PyBullet peer below is measured in the same run)"
    )

    t_task, m_task, path = _timeit(lambda: plan_grasp_motion(theta, T), 20)
    t_solve, m_solve, jp = _timeit(lambda: solve_joint_path(model, path), 3)
    print(
        f"  planning   task paths {t_task:7.2f} ms   joint paths (IK) {t_solve:8.1f} ms "
        f"(median {m_solve:.1f}); solved {int(jp.success.sum())}/{N_CAND}, "
        f"max error {float(jp.max_position_error.max()):.1e} m"
    )
    t_fk, m_fk, pts = _timeit(lambda: model.arm_body_points(jp.q), 10)
    t_fk_pk, _, _ = _timeit(lambda: model.body_points(model.full_q(jp.q)), 3)
    print(
        f"  body points along the paths: {t_fk:6.2f} ms (median {m_fk:.2f}); "
        f"full-chain pytorch-kinematics FK: {t_fk_pk:.1f} ms"
    )
    radii = model.body_point_radii
    t_cost, m_cost, c = _timeit(lambda: chomp_obstacle_cost(pts, scene, EPS, radii=radii), 20)
    t_cost_pc, m_cost_pc, _ = _timeit(
        lambda: chomp_obstacle_cost(pts, scene_cloud, EPS, radii=radii), 10
    )
    t_cost32, m_cost32, _ = _timeit(
        lambda: chomp_obstacle_cost(pts.float(), scene, EPS, radii=radii.float()), 20
    )
    print(
        f"  cost (table + 3 boxes)          {t_cost:6.2f} ms (median {m_cost:.2f}) "
        f"-> budget {TARGET_MS:.0f} ms: {'within' if t_cost <= TARGET_MS else 'over'} "
        f"({TARGET_MS / t_cost:.1f}x under)"
    )
    print(f"  cost (+ 500-point object cloud) {t_cost_pc:6.2f} ms (median {m_cost_pc:.2f})")
    print(f"  cost in float32                 {t_cost32:6.2f} ms (median {m_cost32:.2f})")
    print(
        f"  costs: min {float(c.min()):.2e} max {float(c.max()):.2e}, "
        f"{int((c > 0).sum())} of {N_CAND} candidates > 0"
    )
    rigid = TrajectoryCollisionCost(model, scene, EPS, num_points=T, body="hand")
    t_rigid, m_rigid, _ = _timeit(lambda: rigid(theta), 10)
    print(
        f"  rigid-hand approximation end to end (plan + points + cost): {t_rigid:6.2f} ms "
        f"(median {m_rigid:.2f})"
    )
    scene_cost = SceneCollisionCost(model, 0.005, num_points=T, start_height=0.10)
    box_rows = torch.cat([boxes.centers, boxes.half_extents, boxes.quaternions], -1)
    t_scene, m_scene, sc = _timeit(
        lambda: scene_cost(theta, cloud=cloud_pts, normals=cloud_n, boxes=box_rows), 15)
    print(
        f"  the learner's scene cost end to end (plan, rigid hand at its pre-shape, table + "
        f"500-point cloud + 3 boxes, clearance): {t_scene:6.2f} ms (median {m_scene:.2f}) "
        f"-> {TARGET_MS / t_scene:.1f}x under {TARGET_MS:.0f} ms; "
        f"{int((sc.clearance < 0).sum())} of {N_CAND} approaches enter the table or a box"
    )
    full = TrajectoryCollisionCost(model, scene, EPS, num_points=T)
    t_full, m_full, _ = _timeit(lambda: full(theta), 3)
    print(
        f"  full pipeline end to end (IK paths + points + cost):     {t_full:6.1f} ms "
        f"(median {m_full:.1f})"
    )
    peer = _bullet_peer(pts, boxes)
    print(
        f"  peer: PyBullet getClosestPoints per body point and step (boxes only, no table): "
        f"{peer:.0f} ms -> ours {peer / t_cost:.0f}x faster"
    )


if __name__ == "__main__":
    main()
