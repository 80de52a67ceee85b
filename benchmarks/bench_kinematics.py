"""Kinematics: FK, IK and joint-path solving, against PyBullet measured in the same run.

- FK of 1,000 random configurations of arm + fingers (every link): ours (pytorch-kinematics,
  batched, float64) against PyBullet (reset joints + getLinkStates in a loop); accuracy too.
- IK of 60 reachable palm-down tool targets (FK of jittered configurations): ours (batched
  damped least squares, restarts) against PyBullet's ``calculateInverseKinematics`` (one call
  per target, hand joints damped so that it moves the arm; base centre-of-mass quirk
  handled), both checked by PyBullet's own link frames.
- One grasp path of 120 points (target: well under 100 ms) and 60 paths of 32 points, on
  the default backend ("auto": the NumPy kernels here) and on the torch one.
- The learner's case: the approach + lift paths ``RolloutEngine.plan`` builds (B = 1, 55
  points, ``solve_joint_path``'s defaults) for scripted thetas of every grasp type and
  training object: ms per plan on both backends, and PyBullet's IK per point along the same
  paths (the first point from the rest pose with 5 calls, then 1 call per point from the
  previous solution), all checked by the tool frame's FK.

Run: ``python benchmarks/bench_kinematics.py``.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
import pybullet as p
import torch

from hgrasp_torch.geometry import (
    matrix_to_quat,
    quat_angle,
    quat_multiply,
    quat_to_matrix,
)
from hgrasp_torch.kinematics import RobotModel, plan_grasp_motion, solve_joint_path
from hgrasp_torch.sim.bullet_robot import (
    load_in_pybullet,
    pybullet_joint_indices,
    pybullet_link_indices,
)

DT = torch.float64


def _best(fn, repeat: int):
    out = fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), statistics.median(ts), out


def _palm_down_targets(model: RobotModel, n: int):
    g = torch.Generator().manual_seed(0)
    yaw = math.pi / 2 + 0.6 * (torch.rand(n, generator=g, dtype=DT) - 0.5)
    qz = torch.stack([torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)], -1)
    quat = quat_multiply(qz, torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=DT).expand(n, 4))
    pos = torch.tensor([0.6, 0.0, 0.15], dtype=DT) + torch.tensor([0.15, 0.15, 0.1], dtype=DT) * (
        torch.rand(n, 3, generator=g, dtype=DT) - 0.5
    )
    res = model.ik(pos, quat, generator=g)  # make them reachable: FK of the solutions
    return model.tool_pose(model.full_q(res.q[res.success]))


def main() -> None:
    torch.set_num_threads(1)
    model = RobotModel("iiwa_shadow")
    cid = p.connect(p.DIRECT)
    body = load_in_pybullet(model, cid)
    jidx = pybullet_joint_indices(model, body, cid)
    lidx = pybullet_link_indices(model, body, cid)
    links = [lk for lk, i in lidx.items() if i >= 0]
    li = [lidx[lk] for lk in links]
    print("kinematics: iiwa + Shadow Hand (31 DOF, 40 links), float64, one torch thread")

    # ---------------------------------------------------------------- FK
    n = 1000
    g = torch.Generator().manual_seed(1)
    q = model.lower + torch.rand(n, model.n_joints, generator=g, dtype=DT) * (
        model.upper - model.lower
    )
    t_ours, _, t_out = _best(lambda: model.link_transforms(q, links), 5)

    def bullet_fk(qs):
        out = np.empty((len(qs), len(li), 3))
        for k, qq in enumerate(qs.tolist()):
            for j, v in zip(jidx, qq, strict=True):
                p.resetJointState(body, j, v, physicsClientId=cid)
            st = p.getLinkStates(body, li, computeForwardKinematics=True, physicsClientId=cid)
            out[k] = [s[4] for s in st]
        return out

    m = 200
    t_pb, _, pb = _best(lambda: bullet_fk(q[:m]), 1)
    t_pb *= n / m
    err = np.abs(t_out[:m, :, :3, 3].numpy() - pb).max()
    print(
        f"  FK {n} configs x {len(links)} links: ours {t_ours * 1e3:.1f} ms, PyBullet "
        f"{t_pb * 1e3:.0f} ms (scaled from {m}) -> {t_pb / t_ours:.0f}x; max |diff| {err:.1e} m "
        f"(PyBullet reports float32)"
    )

    # ---------------------------------------------------------------- IK
    pos, quat = _palm_down_targets(model, 60)
    k = pos.shape[0]
    gen = torch.Generator().manual_seed(2)
    t_ik, m_ik, res = _best(lambda: model.ik(pos, quat, generator=gen), 3)
    got_p, got_q = model.tool_pose(model.full_q(res.q))
    e_ours = (got_p - pos).norm(dim=-1)
    print(
        f"  IK {k} reachable palm-down targets: ours {t_ik * 1e3:.0f} ms batched (median "
        f"{m_ik * 1e3:.0f}), success {int(res.success.sum())}/{k}, max position error "
        f"{float(e_ours.max()):.1e} m, rotation {float(quat_angle(got_q, quat).max()):.1e} rad"
    )
    # PyBullet: target the palm link frame (the tool frame is an offset from it); hand joints
    # heavily damped and reset to rest after each call, so it effectively moves the arm only;
    # the solution is fed back as the next call's start (up to 5 calls, PyBullet's usual
    # refinement). With the base placed by load_in_pybullet (centre-of-mass pose set
    # explicitly) no target offset is needed: without that reset the tool lands 0.12 m off.
    palm_from_tool = torch.linalg.inv(model._tool_offset)
    tt = torch.eye(4, dtype=DT).repeat(k, 1, 1)
    tt[:, :3, :3] = quat_to_matrix(quat)
    tt[:, :3, 3] = pos
    palm = tt @ palm_from_tool
    palm_q = matrix_to_quat(palm[:, :3, :3])
    lower, upper = model.lower.tolist(), model.upper.tolist()
    rest = model.rest.tolist()
    ranges = [u - lo for lo, u in zip(lower, upper, strict=True)]
    damping = [0.01] * model.n_arm + [1e3] * model.n_hand
    palm_link = lidx[model.description.tool.link]

    def bullet_ik(calls: int):
        sols = []
        for i in range(k):
            for j, v in zip(jidx, rest, strict=True):
                p.resetJointState(body, j, v, physicsClientId=cid)
            w, x, y, z = palm_q[i].tolist()
            for _ in range(calls):
                sol = p.calculateInverseKinematics(
                    body,
                    palm_link,
                    palm[i, :3, 3].tolist(),
                    [x, y, z, w],
                    lowerLimits=lower,
                    upperLimits=upper,
                    jointRanges=ranges,
                    restPoses=rest,
                    jointDamping=damping,
                    maxNumIterations=200,
                    residualThreshold=1e-6,
                    physicsClientId=cid,
                )
                for j, v in zip(jidx, list(sol[: model.n_arm]) + rest[model.n_arm :], strict=True):
                    p.resetJointState(body, j, v, physicsClientId=cid)
            sols.append(sol[: model.n_arm])
        return torch.tensor(sols, dtype=DT)

    for calls in (1, 5):
        t_pbik, _, q_pb = _best(lambda c=calls: bullet_ik(c), 1)
        pb_p, pb_q = model.tool_pose(model.full_q(q_pb))
        e_pb = (pb_p - pos).norm(dim=-1)
        ok_pb = (e_pb < 1e-3) & (quat_angle(pb_q, quat) < 1e-2)
        print(
            f"  IK peer PyBullet calculateInverseKinematics x{calls}: {t_pbik * 1e3:.0f} ms, "
            f"within 1 mm / 0.01 rad {int(ok_pb.sum())}/{k}, median position error "
            f"{float(e_pb.median()):.1e} m"
        )

    # ---------------------------------------------------------------- paths
    theta = torch.cat([pos[:1], pos[:1] + torch.tensor([0.0, 0.0, 0.06], dtype=DT), quat[:1]], -1)
    path = plan_grasp_motion(theta, 120)
    seed = res.q[:1]
    for backend in ("auto", "torch"):
        t_path, m_path, jp = _best(
            lambda b=backend: solve_joint_path(model, path, q_seed=seed, backend=b), 10
        )
        t_cold, _, _ = _best(
            lambda b=backend: solve_joint_path(
                model, path, backend=b, generator=torch.Generator().manual_seed(3)
            ),
            5,
        )
        print(
            f"  joint path, 120 points [{backend}]: {t_path * 1e3:.1f} ms from a solved seed "
            f"(median {m_path * 1e3:.1f}), {t_cold * 1e3:.1f} ms from the rest pose (IK "
            f"restarts for the first point); within 100 ms: "
            f"{'yes' if max(t_path, t_cold) <= 0.1 else 'NO'}; max error "
            f"{float(jp.max_position_error[0]):.1e} m, max joint step "
            f"{float(jp.max_joint_step[0]):.3f} rad"
        )
    th60 = torch.cat([pos, pos + torch.tensor([0.0, 0.0, 0.06], dtype=DT), quat], -1)
    path60 = plan_grasp_motion(th60, 32)
    for backend in ("auto", "torch"):
        t60, _, jp60 = _best(
            lambda b=backend: solve_joint_path(
                model, path60, q_seed=res.q, backend=b, generator=torch.Generator().manual_seed(3)
            ),
            3,
        )
        print(
            f"  {k} joint paths x 32 points [{backend}]: {t60 * 1e3:.0f} ms, solved "
            f"{int(jp60.success.sum())}/{k} (the rest start 18 cm above the grasp, where some "
            f"of these orientations are beyond joint 6's limit: reported, not hidden)"
        )

    _learner_case(model, cid, body, jidx, lidx)
    p.disconnect(cid)


def _learner_paths():
    """(path, q_hand) pairs exactly as ``RolloutEngine.plan`` hands them to solve_joint_path:
    scripted thetas (with the operator's jitter) of every grasp type on every training
    object, captured by wrapping the rollout module's solve_joint_path."""
    import hgrasp_torch.sim.rollout as rollout
    from hgrasp_torch.sim import GraspSimulator
    from hgrasp_torch.sim.objects import TRAINING_OBJECTS

    captured = []
    solve = rollout.solve_joint_path

    def spy(model, path, **kwargs):
        captured.append((path, kwargs.get("q_hand")))
        return solve(model, path, **kwargs)

    rollout.solve_joint_path = spy
    rng = np.random.default_rng(0)
    try:
        with GraspSimulator(seed=0) as sim:
            for i, spec in enumerate(TRAINING_OBJECTS * 2):
                sim.reset(spec.name, seed=i)
                for g, recipe in sim.recipes.items():
                    try:
                        sim.engine.plan(
                            sim.scripted_theta(g, rng), recipe, torch.Generator().manual_seed(i)
                        )
                    except Exception:  # noqa: BLE001 - an unreachable path is still a case
                        pass
    finally:
        rollout.solve_joint_path = solve
    return captured


def _learner_case(model: RobotModel, cid: int, body: int, jidx, lidx) -> None:
    cases = _learner_paths()
    n_pts = cases[0][0].positions.shape[1]
    times: dict[str, list[float]] = {"auto": [], "torch": []}
    results: dict[str, list] = {"auto": [], "torch": []}
    for _ in range(3):  # interleaved rounds: both backends see the same machine load
        for backend in times:
            t0 = time.perf_counter()
            out = [
                solve_joint_path(
                    model,
                    pth,
                    q_hand=qh,
                    generator=torch.Generator().manual_seed(i),
                    backend=backend,
                )
                for i, (pth, qh) in enumerate(cases)
            ]
            times[backend].append((time.perf_counter() - t0) / len(cases))
            results[backend] = out
    fast, ref = min(times["auto"]), min(times["torch"])
    same = sum(
        bool(a.success[0]) == bool(b.success[0])
        for a, b in zip(results["auto"], results["torch"], strict=True)
    )
    dq = max(
        float((a.q - b.q).abs().max())
        for a, b in zip(results["auto"], results["torch"], strict=True)
    )
    ok = sum(bool(a.success[0]) for a in results["auto"])
    e_p = max(float(a.max_position_error[0]) for a in results["auto"])
    e_r = max(float(a.max_rotation_error[0]) for a in results["auto"])

    # peer: PyBullet IK per point along the same paths (palm link target, hand at the path's
    # posture and heavily damped), first point from the rest pose, then from the last solution
    palm_from_tool = torch.linalg.inv(model._tool_offset)
    lower, upper = model.lower.tolist(), model.upper.tolist()
    ranges = [u - lo for lo, u in zip(lower, upper, strict=True)]
    damping = [0.01] * model.n_arm + [1e3] * model.n_hand
    palm_link = lidx[model.description.tool.link]
    na = model.n_arm

    def bullet_path(pth, qh):
        tt = torch.eye(4, dtype=DT).repeat(n_pts, 1, 1)
        tt[:, :3, :3] = quat_to_matrix(pth.quaternions[0])
        tt[:, :3, 3] = pth.positions[0]
        palm = tt @ palm_from_tool
        palm_q = matrix_to_quat(palm[:, :3, :3]).tolist()
        palm_p = palm[:, :3, 3].tolist()
        hand = torch.as_tensor(qh, dtype=DT).tolist()
        rest = model.rest[:na].tolist() + hand
        q = list(rest)
        sols = []
        for i in range(n_pts):
            for _ in range(5 if i == 0 else 1):
                for j, v in zip(jidx, q, strict=True):
                    p.resetJointState(body, j, v, physicsClientId=cid)
                w, x, y, z = palm_q[i]
                sol = p.calculateInverseKinematics(
                    body,
                    palm_link,
                    palm_p[i],
                    [x, y, z, w],
                    lowerLimits=lower,
                    upperLimits=upper,
                    jointRanges=ranges,
                    restPoses=rest,
                    jointDamping=damping,
                    maxNumIterations=200,
                    residualThreshold=1e-6,
                    physicsClientId=cid,
                )
                q = list(sol[:na]) + hand
            sols.append(sol[:na])
        return torch.tensor(sols, dtype=DT)

    t0 = time.perf_counter()
    q_pb = [bullet_path(pth, qh) for pth, qh in cases]
    t_pb = (time.perf_counter() - t0) / len(cases)
    pb_ok, pb_ep = 0, []
    for (pth, qh), qq in zip(cases, q_pb, strict=True):
        pp, pq = model.tool_pose(model.full_q(qq, torch.as_tensor(qh, dtype=DT)))
        ep = (pp - pth.positions[0]).norm(dim=-1)
        er = quat_angle(pq, pth.quaternions[0])
        pb_ok += int(bool(((ep < 1e-3) & (er < 1e-2)).all()))
        pb_ep.append(float(ep.max()))
    print(
        f"  learner's plan ({len(cases)} approach + lift paths of {n_pts} points as "
        f"RolloutEngine.plan builds them, B = 1, defaults): ours {fast * 1e3:.1f} ms per plan "
        f"[auto], {ref * 1e3:.1f} ms [torch] -> {ref / fast:.1f}x (best of 3 interleaved "
        f"rounds; all rounds auto {', '.join(f'{t * 1e3:.1f}' for t in times['auto'])}, torch "
        f"{', '.join(f'{t * 1e3:.1f}' for t in times['torch'])}); solved {ok}/{len(cases)}, "
        f"success flags equal {same}/{len(cases)}, max |q_auto - q_torch| {dq:.1e} rad, max "
        f"errors {e_p:.1e} m / {e_r:.1e} rad"
    )
    print(
        f"  peer PyBullet calculateInverseKinematics per point along the same paths: "
        f"{t_pb * 1e3:.1f} ms per path -> ours {t_pb / fast:.1f}x faster; every point within "
        f"1 mm / 0.01 rad on {pb_ok}/{len(cases)} paths, median of the paths' largest "
        f"position errors {statistics.median(pb_ep):.1e} m"
    )


if __name__ == "__main__":
    main()
