"""Batched damped-least-squares inverse kinematics of a :class:`RobotModel`'s arm.

The hand is held at a fixed posture; the arm's lean serial chain
(:meth:`RobotModel.arm_kinematics`) gives the tool pose and its Jacobian at every
iteration. :func:`solve_ik` solves a batch of tool-frame targets from several restarts
each; :func:`dls` is its iteration loop, which
:func:`~hgrasp_torch.kinematics.trajectory.solve_joint_path` also uses to track a path.
Both run on torch, or on the NumPy float64 kernels of :mod:`.dls_numpy`
(:func:`use_numpy` decides). The solver's settings are one :class:`IKOptions`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.exceptions import ConfigError, KinematicsError, ShapeError, UnreachableError
from hgrasp_torch.geometry import pose_to_matrix, quat_normalize, rotation_error
from hgrasp_torch.kinematics.dls_numpy import DAMPING_SWITCH, dls_np, rotation_error_np

if TYPE_CHECKING:
    from hgrasp_torch.kinematics.model import RobotModel

__all__ = ["BACKENDS", "IKOptions", "IKResult", "dls", "ik_strict", "solve_ik", "use_numpy"]

#: IK / joint-path backends: "auto" (NumPy where it applies, else torch), "torch", "numpy"
BACKENDS = ("auto", "torch", "numpy")


class IKResult(NamedTuple):
    """Result of a batched IK solve.

    Attributes:
        q: ``B x J_arm`` arm joint angles (the best restart per target; within limits).
        position_error: ``B`` tool-frame position error (m).
        rotation_error: ``B`` tool-frame rotation error (rad).
        success: ``B`` bool, both errors within tolerance.
    """

    q: Tensor
    position_error: Tensor
    rotation_error: Tensor
    success: Tensor


@dataclass(frozen=True)
class IKOptions:
    """Settings of the damped-least-squares solver (see :func:`solve_ik`).

    Attributes:
        iterations: iterations per solve.
        restarts: seeds per target (>= 1).
        restart_noise: perturbation of the seed, as a fraction of each joint's range.
        position_tolerance: success threshold on the position error (m).
        rotation_tolerance: success threshold on the rotation error (rad).
        rotation_weight: metres per radian in the pose error.
        damping: lambda schedule (one value: constant).
        null_space_gain: gain of the null-space pull per iteration.
        max_step: largest joint change per iteration (rad).
        backend: ``"auto"`` (the NumPy float64 kernels of :mod:`.dls_numpy` for a float64
            CPU model when no input needs gradients, else torch), ``"torch"`` or
            ``"numpy"``. Both draw the same restarts from the generator and agree to
            rounding; NumPy is 3-4x faster on the learner's small batches
            (``benchmarks/bench_kinematics.py``).
    """

    iterations: int = 120
    restarts: int = 6
    restart_noise: float = 0.5
    position_tolerance: float = 1e-3
    rotation_tolerance: float = 1e-2
    rotation_weight: float = 0.5
    damping: Sequence[float] = (0.05, 0.005)
    null_space_gain: float = 0.02
    max_step: float = 0.3
    backend: str = "auto"


def use_numpy(model: RobotModel, backend: str, *tensors: Tensor) -> bool:
    """Whether an IK solve runs on the NumPy kernels (:mod:`.dls_numpy`).

    ``"auto"``: yes for a float64 CPU model unless one of ``tensors`` needs gradients (the
    torch path keeps the autograd graph); ``"numpy"`` insists (float64 CPU models only);
    ``"torch"``: never.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return False
    fits = model.dtype == torch.float64 and model.device.type == "cpu"
    if backend == "numpy":
        if not fits:
            raise ConfigError(
                f"backend='numpy' needs a float64 CPU model, this one is {model.dtype} on "
                f"{model.device}; use backend='torch' or 'auto'"
            )
        return True
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    return fits and not grad


def dls(
    model: RobotModel,
    q: Tensor,
    target: Tensor,
    root_tool: Tensor,
    q_null: Tensor,
    options: IKOptions,
    tol: tuple[float, float] | None = None,
    groups: int = 1,
) -> Tensor:
    """Damped-least-squares iterations on ``N`` problems; returns ``N x J_arm``.

    ``target``: ``N x 4 x 4``; ``q_null``: the null-space target; ``options``: its
    ``iterations``, ``damping``, ``rotation_weight``, ``null_space_gain`` and ``max_step``.
    With ``tol`` (checked every 5 iterations), a problem whose group has a member within
    tolerance (``groups`` consecutive blocks of ``N / groups`` rows: the restarts of one
    target) is frozen and dropped from the batch, so that the remaining (hard or
    unreachable) targets do not keep the whole batch iterating.
    """
    if model.n_arm == 0:
        raise KinematicsError(f"robot {model.description.name!r} has no arm joints")
    iterations, damping = options.iterations, options.damping
    rotation_weight, null_gain = options.rotation_weight, options.null_space_gain
    max_step = options.max_step
    lo, hi = model.lower[: model.n_arm], model.upper[: model.n_arm]
    eye6 = torch.eye(6, dtype=model.dtype, device=model.device)
    lam0, lam1 = float(damping[0]) ** 2, float(damping[-1]) ** 2
    w = torch.tensor(
        [1.0, 1.0, 1.0, rotation_weight, rotation_weight, rotation_weight],
        dtype=model.dtype,
        device=model.device,
    )
    m_r, m_p = model.tool_post(root_tool)
    t_r, t_p = target[:, :3, :3], target[:, :3, 3]
    n_switch = int(round(0.6 * iterations)) if len(damping) > 1 else iterations
    n_rows = q.shape[0]
    per_group = n_rows // groups
    out = q  # rows frozen by the early stop are written here
    rows: Tensor | None = None  # active rows (None: all)
    for it in range(iterations):
        r, p, jac = model.arm_kinematics(q, m_r, m_p)
        ep = t_p - p
        er, ang = rotation_error(t_r, r)
        if tol is not None and it % 5 == 0:
            ok = (ep.norm(dim=-1) < tol[0]) & (ang < tol[1])
            idx = torch.arange(n_rows, device=q.device) if rows is None else rows
            target_id = idx % per_group
            done = torch.zeros(per_group, dtype=torch.bool, device=q.device)
            done[target_id[ok]] = True
            keep = ~done[target_id]
            if not bool(keep.all()):
                if rows is None:
                    out = q.clone()
                out[idx] = q
                if not bool(keep.any()):
                    return out
                rows = idx[keep]
                q, q_null, t_r, t_p = q[keep], q_null[keep], t_r[keep], t_p[keep]
                if m_r.dim() == 3:
                    m_r, m_p = m_r[keep], m_p[keep]
                r, p, jac, ep, er = r[keep], p[keep], jac[keep], ep[keep], er[keep]
        e = torch.cat([ep, er], -1) * w
        if it < n_switch and lam0 != lam1:
            # per problem: the large damping while the weighted error exceeds 1 cm, then
            # the small one (fast final convergence); all small after the switch iteration
            lam2 = torch.where(e.norm(dim=-1) > DAMPING_SWITCH, lam0, lam1)
        else:
            lam2 = torch.full_like(e[:, 0], lam1)
        jw = jac * w[:, None]
        jwt = jw.transpose(1, 2)
        a = jw @ jwt + lam2[:, None, None] * eye6
        if null_gain > 0:
            z = null_gain * (q_null - q)
            rhs = torch.stack([e, (jw @ z.unsqueeze(-1)).squeeze(-1)], -1)  # N x 6 x 2
            sol = jwt @ torch.linalg.solve(a, rhs)  # N x J x 2
            dq = sol[..., 0] + z - sol[..., 1]
        else:
            dq = (jwt @ torch.linalg.solve(a, e.unsqueeze(-1))).squeeze(-1)
        mx = dq.abs().amax(-1, keepdim=True)
        dq = dq * torch.clamp(max_step / mx.clamp_min(1e-12), max=1.0)
        q = torch.minimum(torch.maximum(q + dq, lo), hi)
    if rows is None:
        return q
    out[rows] = q
    return out


def solve_ik(
    model: RobotModel,
    target_pos: Tensor,
    target_quat: Tensor,
    q_init: Tensor | None = None,
    q_hand: Tensor | None = None,
    *,
    q_rest: Tensor | None = None,
    options: IKOptions | None = None,
    generator: torch.Generator | None = None,
) -> IKResult:
    """Batched damped-least-squares IK of the arm for tool-frame targets.

    The hand is held at ``q_hand``. Each target is solved from ``options.restarts`` seeds in
    one batch: the first is ``q_init`` (default the rest pose), half of the others perturb it
    uniformly by ``+-restart_noise`` times each joint's range, the rest are uniform within
    the limits. Every iteration takes a damped least-squares step on the weighted pose error
    ``[e_pos, rotation_weight * e_rot]`` (lambda ``damping[0]`` while a problem's weighted
    error exceeds 1 cm during the first 60% of the iterations, else ``damping[-1]``), adds a
    null-space pull towards ``q_rest`` (default ``q_init`` if given, else the rest pose),
    limits the largest joint change to ``max_step`` and clamps into the joint limits.
    Iterations stop early once every target has a restart within 1% of both tolerances.
    Among the restarts that meet both tolerances the one closest to the seed is returned;
    otherwise the one with the smallest weighted error, flagged ``success=False``
    (unreachable targets are reported, not hidden).

    Args:
        model: the robot (with an arm).
        target_pos: ``B x 3`` tool-frame positions (world, m).
        target_quat: ``B x 4`` tool-frame orientations (w, x, y, z).
        q_init: ``B x J_arm`` or ``J_arm`` seeds (default the arm's rest pose).
        q_hand: ``J_hand`` or ``B x J_hand`` hand posture held during IK (default rest).
        q_rest: ``B x J_arm`` or ``J_arm`` null-space target.
        options: the solver's settings (default :class:`IKOptions()`).
        generator: torch random generator for the restarts (reproducibility).

    Returns:
        :class:`IKResult` with ``q: B x J_arm``.

    Raises:
        ShapeError, NonFiniteError: malformed targets or seeds.
        KinematicsError: the robot has no arm (use :meth:`RobotModel.base_pose_for_tool`).
    """
    opt = IKOptions() if options is None else options
    restarts, iterations = opt.restarts, opt.iterations
    if model.n_arm == 0:
        raise KinematicsError(
            f"robot {model.description.name!r} has no arm joints; a free hand's root pose "
            f"follows from base_pose_for_tool()"
        )
    pos = model.checked_tensor("target_pos", target_pos, 3)
    quat = model.checked_tensor("target_quat", target_quat, 4)
    if pos.dim() != 2 or quat.dim() != 2 or pos.shape[0] != quat.shape[0]:
        raise ShapeError(
            f"target_pos and target_quat: expected B x 3 and B x 4, got {tuple(pos.shape)} "
            f"and {tuple(quat.shape)}"
        )
    if restarts < 1 or iterations < 1:
        raise ConfigError(f"restarts and iterations must be >= 1, got {restarts}, {iterations}")
    b = pos.shape[0]
    na = model.n_arm
    lo, hi = model.lower[:na], model.upper[:na]
    seed = _seed(model, "q_init", q_init, b, model.rest[:na])
    qr = _seed(model, "q_rest", q_rest, b, seed if q_init is not None else model.rest[:na])
    root_tool = model.tool_in_root(q_hand)
    if root_tool.dim() == 3:
        if root_tool.shape[0] != b:
            raise ShapeError(
                f"q_hand: expected {model.n_hand} or {b} x {model.n_hand} (one posture per "
                f"target), got {tuple(torch.as_tensor(q_hand).shape)}"
            )
        root_tool = root_tool.repeat(restarts, 1, 1)
    target = pose_to_matrix(pos, quat_normalize(quat))

    seeds = [seed]
    rng = hi - lo
    n_pert = restarts // 2  # seeds 1..n_pert perturb q_init, the rest are uniform
    for k in range(1, restarts):
        u = torch.rand(b, na, generator=generator, dtype=model.dtype).to(model.device)
        if k <= n_pert:
            s = seed + (2 * u - 1) * opt.restart_noise * rng
        else:
            s = lo + u * rng
        seeds.append(torch.minimum(torch.maximum(s, lo), hi))
    q0 = torch.cat(seeds, 0)  # (R*B) x J
    tol = (opt.position_tolerance * 0.01, opt.rotation_tolerance * 0.01)
    if use_numpy(model, opt.backend, pos, quat, seed, qr, root_tool):
        return _ik_numpy(model, q0, target, root_tool, qr, seed, opt, tol)
    q = dls(
        model,
        q0,
        target.repeat(restarts, 1, 1),
        root_tool,
        qr.repeat(restarts, 1),
        opt,
        tol=tol,
        groups=restarts,
    )
    t, _ = model.arm_tool_kinematics(q, root_tool)
    ep = (target.repeat(restarts, 1, 1)[:, :3, 3] - t[:, :3, 3]).norm(dim=-1)
    _, er = rotation_error(target.repeat(restarts, 1, 1)[:, :3, :3], t[:, :3, :3])
    ep, er, q = ep.reshape(restarts, b), er.reshape(restarts, b), q.reshape(restarts, b, na)
    ok = (ep < opt.position_tolerance) & (er < opt.rotation_tolerance)
    dist = (q - seed.unsqueeze(0)).norm(dim=-1)
    score = torch.where(ok, dist, 1e6 + ep + opt.rotation_weight * er)
    best = score.argmin(0)
    ar = torch.arange(b, device=model.device)
    return IKResult(q[best, ar], ep[best, ar], er[best, ar], ok[best, ar])


def _ik_numpy(
    model: RobotModel,
    q0: Tensor,
    target: Tensor,
    root_tool: Tensor,
    q_rest: Tensor,
    seed: Tensor,
    opt: IKOptions,
    tol: tuple[float, float],
) -> IKResult:
    """The end of :func:`solve_ik` on the NumPy kernels (the same iterations and selection)."""
    na = model.n_arm
    restarts = opt.restarts
    b = target.shape[0]
    ch = model.arm_chain_numpy()
    rt = root_tool.detach().numpy()
    tool = ch.tool_post(rt)
    tgt = np.tile(target.detach().numpy(), (restarts, 1, 1))
    t_r, t_p = tgt[:, :3, :3], tgt[:, :3, 3]
    lo = model.lower[:na].numpy()
    hi = model.upper[:na].numpy()
    q = dls_np(
        ch,
        q0.detach().numpy(),
        t_r,
        t_p,
        tool,
        np.tile(q_rest.detach().numpy(), (restarts, 1)),
        lo,
        hi,
        opt.iterations,
        opt.damping,
        opt.rotation_weight,
        opt.null_space_gain,
        opt.max_step,
        tol=tol,
        groups=restarts,
    )
    r, p, _ = ch.kin(q, tool)
    d = t_p - p
    ep = np.sqrt(np.einsum("ni,ni->n", d, d))
    _, er = rotation_error_np(t_r, r)
    ep, er, q = ep.reshape(restarts, b), er.reshape(restarts, b), q.reshape(restarts, b, na)
    ok = (ep < opt.position_tolerance) & (er < opt.rotation_tolerance)
    dq = q - seed.detach().numpy()[None]
    dist = np.sqrt(np.einsum("rbj,rbj->rb", dq, dq))
    score = np.where(ok, dist, 1e6 + ep + opt.rotation_weight * er)
    best = score.argmin(0)
    ar = np.arange(b)
    return IKResult(
        torch.from_numpy(q[best, ar]),
        torch.from_numpy(ep[best, ar]),
        torch.from_numpy(er[best, ar]),
        torch.from_numpy(ok[best, ar]),
    )


def ik_strict(
    model: RobotModel,
    target_pos: Tensor,
    target_quat: Tensor,
    q_init: Tensor | None = None,
    q_hand: Tensor | None = None,
    *,
    q_rest: Tensor | None = None,
    options: IKOptions | None = None,
    generator: torch.Generator | None = None,
) -> IKResult:
    """:func:`solve_ik`, raising :class:`UnreachableError` if any target is not reached."""
    res = solve_ik(model, target_pos, target_quat, q_init, q_hand, q_rest=q_rest,
                   options=options, generator=generator)
    if not bool(res.success.all()):
        bad = (~res.success).nonzero().flatten().tolist()
        raise UnreachableError(
            f"IK did not reach targets {bad[:10]} (of {res.success.numel()}): position "
            f"errors {res.position_error[bad[:5]].tolist()} m, rotation errors "
            f"{res.rotation_error[bad[:5]].tolist()} rad; move the targets into the "
            f"workspace, or raise restarts/iterations"
        )
    return res


def _seed(model: RobotModel, name: str, x: Tensor | None, b: int, default: Tensor) -> Tensor:
    na = model.n_arm
    if x is None:
        return default.expand(b, na).clone() if default.dim() == 1 else default.clone()
    t = model.checked_tensor(name, x, na)
    if t.dim() == 1:
        t = t.expand(b, na)
    if t.shape != (b, na):
        raise ShapeError(f"{name}: expected {na} or {b} x {na}, got {tuple(t.shape)}")
    return torch.minimum(torch.maximum(t, model.lower[:na]), model.upper[:na]).clone()
