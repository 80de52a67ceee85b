"""theta -> task-space grasp path -> joint path.

``theta = [x_grasp (3), x_via (3), q_grasp (4)]`` (paper eq. 26) of the robot's tool frame in
the world frame. :func:`plan_grasp_motion` turns a batch of thetas into task-space paths
start -> via -> grasp; :func:`solve_joint_path` solves them into arm joint paths (hand held
at a fixed posture, e.g. the pre-shape); :func:`plan_joint_move` moves the arm in joint space
(e.g. from home to the start of a grasp path).

Geometry of the grasp path (batched over ``B`` candidates):

- start ``P0 = x_via + start_offset`` (default 0.12 m straight above the via point),
  via ``P1 = x_via``, grasp ``P2 = x_grasp``;
- two cubic Hermite segments P0 -> P1 -> P2 whose tangents are the chords, except at the via
  point, where the tangent is the approach direction ``x_grasp - x_via`` (``via_tangent=
  "approach"``: the last segment is the straight line via -> grasp, the first backs off
  slightly and arrives moving along the approach direction) or the Catmull-Rom average of
  the two chord directions (``"catmull_rom"``);
- a path parameter s in [0, 1] split between the segments by chord length, timed by the
  min-jerk profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` over tau = t / duration, so the
  hand starts and stops at rest;
- orientation: slerp from ``start_quaternion`` (default ``q_grasp``) to ``q_grasp``, done by the
  time the via point is reached (``orientation_until="via"``) or spread over the whole path
  (``"grasp"``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.environment import THETA_DIM
from hgrasp_torch.exceptions import ConfigError, NonFiniteError, ShapeError
from hgrasp_torch.geometry import (
    pose_to_matrix,
    quat_normalize,
    quat_slerp,
    rotation_error,
)
from hgrasp_torch.kinematics.dls_numpy import dls_np, rotation_error_np
from hgrasp_torch.kinematics.ik import IKOptions, dls, use_numpy
from hgrasp_torch.kinematics.model import RobotModel

__all__ = [
    "TaskPath",
    "JointPath",
    "min_jerk",
    "split_theta",
    "plan_grasp_motion",
    "solve_joint_path",
    "plan_joint_move",
    "joint_velocities",
    "interpolate_joint_path",
    "planned_tool_path",
    "body_points_along",
]


class TaskPath(NamedTuple):
    """A batch of tool-frame paths.

    Attributes:
        times: ``T`` normalised times in [0, 1].
        times_s: ``T`` times in seconds.
        positions: ``B x T x 3`` tool-frame positions (world).
        quaternions: ``B x T x 4`` tool-frame orientations (w, x, y, z).
        via_times: ``B`` normalised time at which each path passes its via point.
    """

    times: Tensor
    times_s: Tensor
    positions: Tensor
    quaternions: Tensor
    via_times: Tensor


class JointPath(NamedTuple):
    """A batch of arm joint paths.

    Attributes:
        q: ``B x T x J_arm`` arm joint angles.
        times: ``T`` normalised times in [0, 1].
        times_s: ``T`` times in seconds.
        success: ``B`` every point within tolerance and no joint step above the limit.
        max_position_error: ``B`` largest tool position error along the path (m); zero for a
            pure joint-space move.
        max_rotation_error: ``B`` largest tool rotation error along the path (rad).
        max_joint_step: ``B`` largest change of any joint between consecutive points (rad).
    """

    q: Tensor
    times: Tensor
    times_s: Tensor
    success: Tensor
    max_position_error: Tensor
    max_rotation_error: Tensor
    max_joint_step: Tensor


def min_jerk(tau: Tensor) -> Tensor:
    """Min-jerk profile ``10 tau^3 - 15 tau^4 + 6 tau^5`` on ``tau`` clamped to [0, 1]."""
    tau = tau.clamp(0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau * tau)


def split_theta(theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``... x 10`` theta -> ``(x_grasp ... x 3, x_via ... x 3, q_grasp ... x 4 normalised)``.

    Raises:
        ShapeError: the last dimension is not 10.
        NonFiniteError: theta holds NaN/inf, or q_grasp is (near) zero.
    """
    if not isinstance(theta, Tensor):
        theta = torch.as_tensor(theta, dtype=torch.float64)
    if theta.dim() == 0 or theta.shape[-1] != THETA_DIM:
        raise ShapeError(
            f"theta: expected ... x {THETA_DIM} ([x_grasp, x_via, q_grasp(w,x,y,z)]), got "
            f"{tuple(theta.shape)}"
        )
    if not torch.isfinite(theta).all():
        raise NonFiniteError("theta holds NaN or infinite values; expected finite numbers")
    qn = theta[..., 6:].norm(dim=-1)
    if (qn < 1e-6).any():
        raise NonFiniteError("theta's q_grasp is (near) zero; expected a (w, x, y, z) quaternion")
    return theta[..., :3], theta[..., 3:6], quat_normalize(theta[..., 6:])


def _unit(v: Tensor, fallback: Tensor) -> Tensor:
    n = v.norm(dim=-1, keepdim=True)
    return torch.where(n > 1e-9, v / n.clamp_min(1e-12), fallback)


def _hermite(p0: Tensor, p1: Tensor, m0: Tensor, m1: Tensor, u: Tensor) -> Tensor:
    u = u.unsqueeze(-1)
    u2, u3 = u * u, u * u * u
    return (
        (2 * u3 - 3 * u2 + 1) * p0
        + (u3 - 2 * u2 + u) * m0
        + (-2 * u3 + 3 * u2) * p1
        + (u3 - u2) * m1
    )


def plan_grasp_motion(
    theta: Tensor,
    num_points: int = 120,
    duration: float = 1.0,
    *,
    start_height: float = 0.12,
    start_offset: Tensor | None = None,
    start_quaternion: Tensor | None = None,
    via_tangent: str = "approach",
    orientation_until: str = "via",
) -> TaskPath:
    """Task-space paths start -> via -> grasp for a batch of thetas (see the module docstring).

    Args:
        theta: ``B x 10`` (or ``10``) thetas ``[x_grasp, x_via, q_grasp]`` in the world frame.
        num_points: ``T`` samples, including both ends (>= 2).
        duration: seconds from start to grasp.
        start_height: the start lies this far above the via point (when ``start_offset`` is
            not given).
        start_offset: ``3`` or ``B x 3`` start minus via point (overrides start_height).
        start_quaternion: ``4`` or ``B x 4`` orientation at the start (default q_grasp).
        via_tangent: ``"approach"`` or ``"catmull_rom"``.
        orientation_until: ``"via"`` or ``"grasp"``: where the slerp ends.

    Returns:
        :class:`TaskPath` with ``B x T`` samples (``B = 1`` for a single theta).
    """
    theta = torch.as_tensor(theta)
    if not theta.is_floating_point():
        theta = theta.to(torch.float64)
    if theta.dim() == 1:
        theta = theta.unsqueeze(0)
    if theta.dim() != 2:
        raise ShapeError(f"theta: expected B x {THETA_DIM}, got {tuple(theta.shape)}")
    if num_points < 2 or not duration > 0:
        raise ConfigError(
            f"num_points must be >= 2 and duration > 0, got {num_points} and {duration}"
        )
    if via_tangent not in ("approach", "catmull_rom"):
        raise ConfigError(f"via_tangent: expected 'approach' or 'catmull_rom', got {via_tangent!r}")
    if orientation_until not in ("via", "grasp"):
        raise ConfigError(
            f"orientation_until: expected 'via' or 'grasp', got {orientation_until!r}"
        )
    xg, xv, qg = split_theta(theta)
    dt, dev = theta.dtype, theta.device
    b = theta.shape[0]
    if start_offset is None:
        off = torch.tensor([0.0, 0.0, float(start_height)], dtype=dt, device=dev).expand(b, 3)
    else:
        off = torch.as_tensor(start_offset, dtype=dt, device=dev)
        if off.shape[-1] != 3:
            raise ShapeError(f"start_offset: expected 3 or B x 3, got {tuple(off.shape)}")
        off = off.expand(b, 3)
    p0, p1, p2 = xv + off, xv, xg
    if start_quaternion is None:
        q0 = qg
    else:
        q0 = torch.as_tensor(start_quaternion, dtype=dt, device=dev)
        if q0.shape[-1] != 4:
            raise ShapeError(f"start_quaternion: expected 4 or B x 4, got {tuple(q0.shape)}")
        q0 = quat_normalize(q0.expand(b, 4))

    c1, c2 = p1 - p0, p2 - p1
    l1, l2 = c1.norm(dim=-1), c2.norm(dim=-1)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=dt, device=dev).expand(b, 3)
    d1 = _unit(c1, down)
    d2 = _unit(c2, d1)
    tv = d2 if via_tangent == "approach" else _unit(d1 + d2, d2)
    total = (l1 + l2).clamp_min(1e-12)
    sv = torch.where(l1 + l2 > 1e-12, l1 / total, torch.ones_like(l1))  # B

    times = torch.linspace(0.0, 1.0, num_points, dtype=dt, device=dev)
    s = min_jerk(times).unsqueeze(0).expand(b, -1)  # B x T
    svb = sv.unsqueeze(-1)
    u1 = (s / svb.clamp_min(1e-12)).clamp(0, 1)
    u2 = ((s - svb) / (1 - svb).clamp_min(1e-12)).clamp(0, 1)
    seg1 = _hermite(p0[:, None], p1[:, None], c1[:, None], (tv * l1[:, None])[:, None], u1)
    seg2 = _hermite(p1[:, None], p2[:, None], (tv * l2[:, None])[:, None], c2[:, None], u2)
    pos = torch.where((s <= svb).unsqueeze(-1), seg1, seg2)
    ur = u1 if orientation_until == "via" else s
    quat = quat_slerp(
        q0[:, None].expand(b, num_points, 4), qg[:, None].expand(b, num_points, 4), ur
    )
    # the time at which s = sv (invert min-jerk numerically on the grid: nearest sample)
    via_idx = (s - svb).abs().argmin(-1)
    return TaskPath(times, times * duration, pos, quat_normalize(quat), times[via_idx])


def _max_step(q: Tensor) -> Tensor:
    if q.shape[-2] < 2:
        return torch.zeros(q.shape[:-2], dtype=q.dtype, device=q.device)
    return (q[..., 1:, :] - q[..., :-1, :]).abs().amax(dim=(-1, -2))


def solve_joint_path(
    model: RobotModel,
    task_path: TaskPath,
    q_seed: Tensor | None = None,
    q_hand: Tensor | None = None,
    *,
    restarts: int = 6,
    seed_iterations: int = 120,
    stride: int = 4,
    iterations_per_step: int = 2,
    polish_iterations: int = 3,
    damping: float = 0.005,
    rotation_weight: float = 0.5,
    null_space_gain: float = 0.5,
    position_tolerance: float = 1e-3,
    rotation_tolerance: float = 1e-2,
    max_joint_step: float = 0.2,
    generator: torch.Generator | None = None,
    backend: str = "auto",
) -> JointPath:
    """Solves task-space paths into arm joint paths, vectorised over the batch.

    The first point of every path is solved by :meth:`RobotModel.ik` (restarts) from
    ``q_seed``; then every ``stride``-th time step (and the last) is seeded at the previous
    key step's solution and refined by ``iterations_per_step`` damped-least-squares iterations
    with a null-space pull to that previous solution (the step is small, so few iterations
    suffice and the solution stays on one IK branch; vectorised over the batch). The points
    between key steps start from joint-space interpolation of their neighbours, and a final
    batched pass of ``polish_iterations`` over all points (null-space pull to their start)
    removes the residual error. Branch jumps show up as a large
    ``max_joint_step`` and fail the path.

    Args:
        model: the robot model (with an arm).
        task_path: ``B x T`` tool-frame path (:func:`plan_grasp_motion`).
        q_seed: ``J_arm`` or ``B x J_arm`` seed of the first point (default the rest pose).
        q_hand: ``J_hand`` hand posture held along the paths, or ``B x J_hand`` one per path
            (default the hand's rest).
        restarts: IK restarts for the first point.
        seed_iterations: IK iterations for the first point.
        stride: solve every ``stride``-th point sequentially (1: every point).
        iterations_per_step: DLS iterations per key step.
        polish_iterations: batched DLS iterations over all points at the end.
        damping: lambda of the tracking iterations.
        rotation_weight: metres per radian in the pose error.
        null_space_gain: gain of the pull towards the previous step's solution.
        position_tolerance: success threshold on every point's position error (m).
        rotation_tolerance: success threshold on every point's rotation error (rad).
        max_joint_step: success threshold on the largest joint change between samples (rad).
        generator: random generator for the first point's restarts.
        backend: ``"auto"``, ``"torch"`` or ``"numpy"`` (see :meth:`RobotModel.ik`): the
            NumPy float64 kernels for a float64 CPU model when nothing needs gradients.

    Returns:
        :class:`JointPath` with ``q: B x T x J_arm``.
    """
    pos, quat = task_path.positions, task_path.quaternions
    if pos.dim() != 3 or pos.shape[-1] != 3 or quat.shape != pos.shape[:-1] + (4,):
        raise ShapeError(
            f"task_path: expected positions B x T x 3 and quaternions B x T x 4, got "
            f"{tuple(pos.shape)} and {tuple(quat.shape)}"
        )
    if stride < 1 or iterations_per_step < 1 or polish_iterations < 0:
        raise ConfigError(
            f"stride and iterations_per_step must be >= 1 and polish_iterations >= 0, got "
            f"{stride}, {iterations_per_step}, {polish_iterations}"
        )
    pos = pos.to(model.dtype)
    quat = quat.to(model.dtype)
    b, t_n, _ = pos.shape
    first = model.ik(
        pos[:, 0],
        quat[:, 0],
        q_init=q_seed,
        q_hand=q_hand,
        options=IKOptions(
            restarts=restarts,
            iterations=seed_iterations,
            position_tolerance=position_tolerance,
            rotation_tolerance=rotation_tolerance,
            rotation_weight=rotation_weight,
            backend=backend,
        ),
        generator=generator,
    )
    root_tool = model.tool_in_root(q_hand)  # 4 x 4, or B x 4 x 4 for one posture per path
    if root_tool.dim() == 3 and root_tool.shape[0] != b:
        raise ShapeError(
            f"q_hand: expected J_hand or {b} x J_hand (one posture per path), got "
            f"{tuple(torch.as_tensor(q_hand).shape)}"
        )
    targets = pose_to_matrix(pos, quat)  # B x T x 4 x 4
    keys = list(range(0, t_n, stride))
    if keys[-1] != t_n - 1:
        keys.append(t_n - 1)
    if use_numpy(model, backend, pos, quat, root_tool, first.q):
        qp, ep, er = _track_numpy(
            model,
            first.q,
            targets,
            root_tool,
            keys,
            iterations_per_step,
            polish_iterations,
            damping,
            rotation_weight,
            null_space_gain,
        )
        return _joint_path(
            task_path,
            first.success,
            qp,
            ep,
            er,
            position_tolerance,
            rotation_tolerance,
            max_joint_step,
        )
    root_tool_all = root_tool.repeat_interleave(t_n, 0) if root_tool.dim() == 3 else root_tool
    track = IKOptions(iterations=iterations_per_step, damping=(damping,),
                      rotation_weight=rotation_weight, null_space_gain=null_space_gain,
                      max_step=0.3)
    qk = [first.q]
    q = first.q
    for k in keys[1:]:
        q = dls(model, q, targets[:, k], root_tool, q, track)
        qk.append(q)
    qkey = torch.stack(qk, 1)  # B x K x J
    if len(keys) == t_n:
        qp = qkey
    else:
        # joint-space linear interpolation between the key solutions, then a batched polish
        kt = torch.tensor(keys, dtype=pos.dtype, device=pos.device)
        ti = torch.arange(t_n, dtype=pos.dtype, device=pos.device)
        hi = torch.searchsorted(kt, ti).clamp(1, len(keys) - 1)
        lo = hi - 1
        w = ((ti - kt[lo]) / (kt[hi] - kt[lo]))[None, :, None]
        qp = qkey[:, lo] + w * (qkey[:, hi] - qkey[:, lo])
    flat_t = targets.reshape(b * t_n, 4, 4)
    if polish_iterations > 0:
        polish = dataclasses.replace(track, iterations=polish_iterations)
        qf = dls(model, qp.reshape(b * t_n, -1), flat_t, root_tool_all,
                 qp.reshape(b * t_n, -1), polish)
        qp = qf.reshape(b, t_n, -1)
    tt, _ = model.arm_tool_kinematics(qp.reshape(b * t_n, -1), root_tool_all)
    ep = (flat_t[:, :3, 3] - tt[:, :3, 3]).norm(dim=-1).reshape(b, t_n)
    _, er = rotation_error(flat_t[:, :3, :3], tt[:, :3, :3])
    er = er.reshape(b, t_n)
    return _joint_path(
        task_path,
        first.success,
        qp,
        ep,
        er,
        position_tolerance,
        rotation_tolerance,
        max_joint_step,
    )


def _joint_path(
    task_path: TaskPath,
    first_ok: Tensor,
    qp: Tensor,
    ep: Tensor,
    er: Tensor,
    position_tolerance: float,
    rotation_tolerance: float,
    max_joint_step: float,
) -> JointPath:
    """The :class:`JointPath` of solved joints ``B x T x J`` and their ``B x T`` errors."""
    mps, mrs = ep.amax(-1), er.amax(-1)
    mjs = _max_step(qp)
    ok = (
        first_ok & (mps < position_tolerance) & (mrs < rotation_tolerance) & (mjs <= max_joint_step)
    )
    return JointPath(qp, task_path.times, task_path.times_s, ok, mps, mrs, mjs)


def _track_numpy(
    model: RobotModel,
    q_first: Tensor,
    targets: Tensor,
    root_tool: Tensor,
    keys: list[int],
    iterations_per_step: int,
    polish_iterations: int,
    damping: float,
    rotation_weight: float,
    null_space_gain: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """The key steps, interpolation, polish and final errors of :func:`solve_joint_path` on
    the NumPy kernels (:mod:`.dls_numpy`): the same iterations as the torch path.

    Returns ``(q B x T x J, position errors B x T, rotation errors B x T)``.
    """
    ch = model.arm_chain_numpy()
    na = model.n_arm
    b, t_n = targets.shape[:2]
    lo = model.lower[:na].numpy()
    hi = model.upper[:na].numpy()
    tg = targets.detach().numpy()
    t_r, t_p = tg[..., :3, :3], tg[..., :3, 3]  # B x T x 3 x 3, B x T x 3
    tool = ch.tool_post(root_tool.detach().numpy())  # shared, or one per path
    q = q_first.detach().numpy()
    qkey = np.empty((b, len(keys), na))
    qkey[:, 0] = q
    for i, k in enumerate(keys[1:], 1):
        q = dls_np(
            ch,
            q,
            t_r[:, k],
            t_p[:, k],
            tool,
            q,
            lo,
            hi,
            iterations_per_step,
            (damping,),
            rotation_weight,
            null_space_gain,
            max_step=0.3,
        )
        qkey[:, i] = q
    if len(keys) == t_n:
        qp = qkey
    else:
        kt = np.asarray(keys, dtype=np.float64)
        ti = np.arange(t_n, dtype=np.float64)
        hi_k = np.clip(np.searchsorted(kt, ti), 1, len(keys) - 1)
        lo_k = hi_k - 1
        w = ((ti - kt[lo_k]) / (kt[hi_k] - kt[lo_k]))[None, :, None]
        qp = qkey[:, lo_k] + w * (qkey[:, hi_k] - qkey[:, lo_k])
    flat = qp.reshape(b * t_n, na)
    fr, fp = t_r.reshape(b * t_n, 3, 3), t_p.reshape(b * t_n, 3)
    if tool.ndim == 3:  # one hand posture per path: per row
        tool = np.repeat(tool, t_n, 0)
    if polish_iterations > 0:
        flat = dls_np(
            ch,
            flat,
            fr,
            fp,
            tool,
            flat,
            lo,
            hi,
            polish_iterations,
            (damping,),
            rotation_weight,
            null_space_gain,
            max_step=0.3,
        )
    r, p, _ = ch.kin(flat, tool)
    d = fp - p
    ep = np.sqrt(np.einsum("ni,ni->n", d, d)).reshape(b, t_n)
    _, er = rotation_error_np(fr, r)
    return (
        torch.from_numpy(flat.reshape(b, t_n, na)),
        torch.from_numpy(ep),
        torch.from_numpy(er.reshape(b, t_n)),
    )


def plan_joint_move(
    model: RobotModel,
    q_from: Tensor,
    q_to: Tensor,
    num_points: int = 60,
    duration: float = 2.0,
    *,
    lift: float | None = None,
    q_hand: Tensor | None = None,
    max_joint_step: float = 0.2,
    generator: torch.Generator | None = None,
) -> JointPath:
    """Joint-space move of the arm with a min-jerk profile, optionally staying high.

    Without ``lift`` the arm interpolates ``q_from -> q_to`` linearly in joint space, timed by
    min-jerk. With ``lift`` it first solves a waypoint whose tool frame lies ``lift`` metres
    above the higher of the two end poses' tool positions (midway in x, y; orientation halfway
    by slerp), seeded at the mean of the two configurations, and moves
    ``q_from -> waypoint -> q_to`` as two min-jerk segments (the arm pauses at the waypoint).
    If the waypoint is unreachable the move falls back to the direct one and ``success`` says
    so.

    Args:
        model: the robot model.
        q_from: ``J_arm`` or ``B x J_arm``.
        q_to: ``J_arm`` or ``B x J_arm``.
        num_points: ``T`` samples (>= 2).
        duration: seconds.
        lift: optional clearance above the end poses (m).
        q_hand: hand posture (for the waypoint's IK).
        max_joint_step: success threshold on the largest joint change between samples.
        generator: random generator for the waypoint's IK restarts.

    Returns:
        :class:`JointPath` with ``q: B x T x J_arm`` (position errors are zero: no task-space
        target except the waypoint, whose error is reported).
    """
    qa = model.checked_tensor("q_from", q_from, model.n_arm)
    qb = model.checked_tensor("q_to", q_to, model.n_arm)
    shape = torch.broadcast_shapes(qa.shape, qb.shape)
    qa, qb = qa.expand(shape).reshape(-1, model.n_arm), qb.expand(shape).reshape(-1, model.n_arm)
    if num_points < 2 or not duration > 0:
        raise ConfigError(f"num_points must be >= 2 and duration > 0, got {num_points}, {duration}")
    b = qa.shape[0]
    times = torch.linspace(0.0, 1.0, num_points, dtype=model.dtype, device=model.device)
    zeros = torch.zeros(b, dtype=model.dtype, device=model.device)
    ok = torch.ones(b, dtype=torch.bool, device=model.device)
    perr = rerr = zeros
    if lift is None:
        s = min_jerk(times)[None, :, None]
        q = qa[:, None] + s * (qb - qa)[:, None]
    else:
        pa, oa = model.tool_pose(model.full_q(qa, q_hand))
        pb, ob = model.tool_pose(model.full_q(qb, q_hand))
        mid = 0.5 * (pa + pb)
        mid[:, 2] = torch.maximum(pa[:, 2], pb[:, 2]) + float(lift)
        om = quat_slerp(oa, ob, torch.full((b,), 0.5, dtype=model.dtype, device=model.device))
        wp = model.ik(mid, om, q_init=0.5 * (qa + qb), q_hand=q_hand, generator=generator)
        n1 = num_points // 2 + 1
        t1 = torch.linspace(0.0, 1.0, n1, dtype=model.dtype, device=model.device)
        t2 = torch.linspace(0.0, 1.0, num_points - n1 + 1, dtype=model.dtype, device=model.device)
        s1, s2 = min_jerk(t1)[None, :, None], min_jerk(t2)[None, :, None]
        via = torch.where(wp.success[:, None], wp.q, 0.5 * (qa + qb))
        seg1 = qa[:, None] + s1 * (via - qa)[:, None]
        seg2 = via[:, None] + s2 * (qb - via)[:, None]
        q = torch.cat([seg1, seg2[:, 1:]], 1)
        ok = ok & wp.success
        perr, rerr = wp.position_error, wp.rotation_error
    mjs = _max_step(q)
    ok = ok & (mjs <= max_joint_step)
    return JointPath(q, times, times * duration, ok, perr, rerr, mjs)


def joint_velocities(path: JointPath) -> Tensor:
    """Finite-difference joint velocities (rad/s) of a joint path: ``B x T x J_arm``.

    Central differences inside, one-sided at the ends, on the path's times in seconds.
    """
    q, t = path.q, path.times_s.to(path.q)
    if q.shape[-2] < 2:
        return torch.zeros_like(q)
    return torch.gradient(q, spacing=(t,), dim=-2)[0]


def interpolate_joint_path(path: JointPath, times_s: Tensor) -> tuple[Tensor, Tensor]:
    """Joint targets and velocities at arbitrary times (e.g. every physics step).

    Cubic Hermite interpolation through the samples with the finite-difference velocities of
    :func:`joint_velocities` as tangents: positions are C1, pass through every sample, and the
    velocities are continuous (what a position controller's ``targetVelocity`` wants). Times
    outside the path are clamped to its ends (velocity 0 there).

    Args:
        path: :class:`JointPath` with ``q: B x T x J``.
        times_s: ``S`` query times in seconds.

    Returns:
        ``(q, qd)``: ``B x S x J`` positions and velocities.
    """
    q, t = path.q, path.times_s.to(path.q)
    ts = torch.as_tensor(times_s, dtype=q.dtype, device=q.device).reshape(-1)
    if q.shape[-2] < 2:
        return q[:, :1].expand(-1, ts.numel(), -1), torch.zeros(
            q.shape[0], ts.numel(), q.shape[-1], dtype=q.dtype, device=q.device
        )
    v = joint_velocities(path)
    inside = (ts >= t[0]) & (ts <= t[-1])
    tc = ts.clamp(t[0], t[-1])
    k = (torch.searchsorted(t, tc, right=True) - 1).clamp(0, t.numel() - 2)
    h = t[k + 1] - t[k]  # S
    u = ((tc - t[k]) / h)[None, :, None]
    hh = h[None, :, None]
    q0, q1, v0, v1 = q[:, k], q[:, k + 1], v[:, k], v[:, k + 1]
    u2, u3 = u * u, u * u * u
    qi = (
        (2 * u3 - 3 * u2 + 1) * q0
        + (u3 - 2 * u2 + u) * hh * v0
        + (-2 * u3 + 3 * u2) * q1
        + (u3 - u2) * hh * v1
    )
    vi = (
        (6 * u2 - 6 * u) * q0
        + (3 * u2 - 4 * u + 1) * hh * v0
        + (-6 * u2 + 6 * u) * q1
        + (3 * u2 - 2 * u) * hh * v1
    ) / hh
    vi = torch.where(inside[None, :, None], vi, torch.zeros_like(vi))
    return qi, vi


def planned_tool_path(theta_world: np.ndarray, num_points: int = 24) -> np.ndarray:
    """The planned tool path of one world-frame theta (start -> via -> grasp,
    :func:`plan_grasp_motion`'s defaults) for review: ``T x 3``, world frame."""
    path = plan_grasp_motion(torch.as_tensor(theta_world, dtype=torch.float64),
                             num_points=num_points)
    return path.positions[0].detach().numpy()


def body_points_along(model: RobotModel, joint_path: np.ndarray | None, samples: int = 6
                      ) -> np.ndarray | None:
    """Body points (``S x B x 3``) at ``samples`` evenly spaced steps of a joint path
    (``T x J``: arm and hand, or the arm alone with the hand at rest), for review; None for
    no path."""
    if joint_path is None or len(joint_path) == 0:
        return None
    q = torch.as_tensor(np.asarray(joint_path, dtype=float), dtype=torch.float64)
    idx = torch.linspace(0, len(q) - 1, min(samples, len(q))).round().long()
    with torch.no_grad():
        if q.shape[-1] == getattr(model, "n_arm", -1):  # arm joints only, hand at rest
            pts = model.arm_body_points(q[idx])
        else:
            pts = model.body_points(q[idx])
    return pts.detach().numpy()
