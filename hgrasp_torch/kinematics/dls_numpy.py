"""NumPy float64 kernels of the arm's IK inner loop (the fast path of small batches).

The grasp path of one learning trial solves batches of 1 to ~55 problems with 7 joints; there
torch spends its time on per-operation dispatch, not arithmetic (cProfile: ~1.5 ms per DLS
iteration, of which a few microseconds are flops). These kernels are the same math as
:meth:`RobotModel.arm_kinematics <hgrasp_torch.kinematics.model.RobotModel.arm_kinematics>`,
:func:`~hgrasp_torch.geometry.rotation_error` and
:func:`~hgrasp_torch.kinematics.ik.dls` in NumPy float64,
without autograd: the same formulas in the same order (results agree to rounding), the same
damping switch, step limit, joint clamping and early stop.

:func:`~hgrasp_torch.kinematics.ik.solve_ik` chooses them (``backend="auto"``) for a CPU
float64 model when nothing needs gradients; the torch implementations remain the path for
other dtypes and devices and for differentiable use, and the tests cross-check the two.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["ArmChainNP", "rotation_error_np", "dls_np"]

#: Weighted pose error (m) below which a problem switches to the small damping (both backends).
DAMPING_SWITCH = 0.01


_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])
_DIAG6 = np.arange(6)


class ArmChainNP:
    """The lean serial arm chain of :meth:`RobotModel._build_arm_chain` as NumPy arrays.

    Args:
        ac: the torch dict of ``RobotModel._build_arm_chain`` (float64, any device).
    """

    def __init__(self, ac: dict[str, Any]) -> None:
        def a(key: str) -> np.ndarray:
            return ac[key].detach().cpu().numpy().astype(np.float64)

        pre_r, pre_p = a("pre_r"), a("pre_p")  # J x 3 x 3, J x 3
        nj = pre_r.shape[0]
        # joint k's homogeneous transform [pre_r (I + s K + (1 - c) K^2), pre_p; 0, 1]
        # (Rodrigues, pre_r folded in) is a0[k] + sin(q_k) a1[k] - cos(q_k) a2[k]
        self.a0 = np.zeros((nj, 4, 4))
        self.a0[:, :3, :3] = pre_r + pre_r @ a("k2")
        self.a0[:, :3, 3] = pre_p
        self.a0[:, 3, 3] = 1.0
        self.a1 = np.zeros((nj, 4, 4))
        self.a1[:, :3, :3] = pre_r @ a("k")
        self.a2 = np.zeros((nj, 4, 4))
        self.a2[:, :3, :3] = pre_r @ a("k2")
        self.axes_col = a("axes_col")  # J x 3 x 1
        self.post = a("post")
        self.base = np.eye(4)
        self.base[:3, :3] = a("base_r")
        self.base[:3, 3] = a("base_p")
        self.order = ac["order"].cpu().numpy()
        self.inverse_order = ac["inverse_order"].cpu().numpy()
        self.identity_order = bool(ac["identity_order"])
        self.n = nj

    def tool_post(self, root_tool: np.ndarray) -> np.ndarray:
        """Last joint -> tool transform(s) ``(N x) 4 x 4`` for a ``(N x) 4 x 4`` root_tool."""
        return self.post @ root_tool

    def kin(self, q: np.ndarray, tool: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tool FK + geometric Jacobian: ``N x J`` -> (R ``N x 3 x 3``, p ``N x 3``,
        J ``N x 6 x J``); ``tool``: last joint -> tool, ``4 x 4`` or ``N x 4 x 4``."""
        qo = q if self.identity_order else q[:, self.order]
        a = self.a0 + np.sin(qo)[..., None, None] * self.a1 - np.cos(qo)[..., None, None] * self.a2
        frames = np.empty(a.shape)
        t = self.base
        for k in range(self.n):
            t = t @ a[:, k]
            frames[:, k] = t
        tt = t @ tool
        pt = tt[:, :3, 3]
        z = (frames[:, :, :3, :3] @ self.axes_col)[..., 0]  # N x J x 3 joint axes (world)
        d = pt[:, None] - frames[:, :, :3, 3]  # joint origins -> tool
        jv = z[..., _I1] * d[..., _I2] - z[..., _I2] * d[..., _I1]  # z x d
        jac = np.concatenate([jv, z], -1).transpose(0, 2, 1)  # N x 6 x J
        if not self.identity_order:
            jac = jac[:, :, self.inverse_order]
        return tt[:, :3, :3], pt, jac


def rotation_error_np(r_target: np.ndarray, r_current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~hgrasp_torch.geometry.rotation_error` for ``N x 3 x 3`` arrays."""
    re = r_target @ r_current.transpose(0, 2, 1)
    v = 0.5 * (re[:, _I2, _I1] - re[:, _I1, _I2])  # (re21 - re12, re02 - re20, re10 - re01) / 2
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    c = 0.5 * (np.einsum("nii->n", re) - 1)
    angle = np.arctan2(s, c)
    scale = np.where(s > 1e-9, angle / np.maximum(s, 1e-12), 1.0)
    return v * scale[:, None], angle


def _norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ni,ni->n", x, x))


def dls_np(
    chain: ArmChainNP,
    q: np.ndarray,
    t_r: np.ndarray,
    t_p: np.ndarray,
    tool: np.ndarray,
    q_null: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    iterations: int,
    damping: Sequence[float],
    rotation_weight: float,
    null_gain: float,
    max_step: float,
    tol: tuple[float, float] | None = None,
    groups: int = 1,
) -> np.ndarray:
    """:func:`~hgrasp_torch.kinematics.ik.dls` on NumPy arrays; returns ``N x J`` (``q`` is
    not modified).

    ``t_r``, ``t_p``: ``N x 3 x 3`` and ``N x 3`` targets; ``tool``: the last joint -> tool
    transform, shared (``4 x 4``) or one per row (``N x 4 x 4``). The null-space step
    ``z + J^T A^-1 (e - J z)`` is the torch path's ``J^T A^-1 e + z - J^T A^-1 J z`` with one
    right-hand side.
    """
    lam0, lam1 = float(damping[0]) ** 2, float(damping[-1]) ** 2
    n_switch = int(round(0.6 * iterations)) if len(damping) > 1 else iterations
    n_rows = q.shape[0]
    per_group = n_rows // groups
    out = q  # rows frozen by the early stop are written here
    rows: np.ndarray | None = None  # active rows (None: all)
    per_row_tool = tool.ndim == 3
    for it in range(iterations):
        r, p, jac = chain.kin(q, tool)
        ep = t_p - p
        er, ang = rotation_error_np(t_r, r)
        if tol is not None and it % 5 == 0:
            ok = (_norm(ep) < tol[0]) & (ang < tol[1])
            if ok.any():
                idx = np.arange(n_rows) if rows is None else rows
                target_id = idx % per_group
                done = np.zeros(per_group, dtype=bool)
                done[target_id[ok]] = True
                keep = ~done[target_id]
                if rows is None:
                    out = q.copy()
                out[idx] = q
                if not keep.any():
                    return out
                rows = idx[keep]
                q, q_null, t_r, t_p = q[keep], q_null[keep], t_r[keep], t_p[keep]
                if per_row_tool:
                    tool = tool[keep]
                jac, ep, er = jac[keep], ep[keep], er[keep]
        # the weighted error and Jacobian: rows 3..5 (rotation) times rotation_weight
        e = np.concatenate([ep, rotation_weight * er], -1)
        jac[:, 3:] *= rotation_weight
        a = jac @ jac.transpose(0, 2, 1)
        if it < n_switch and lam0 != lam1:
            # per problem: the large damping while the weighted error exceeds 1 cm, then the
            # small one (fast final convergence); all small after the switch iteration
            a[:, _DIAG6, _DIAG6] += np.where(_norm(e) > DAMPING_SWITCH, lam0, lam1)[:, None]
        else:
            a[:, _DIAG6, _DIAG6] += lam1
        if null_gain > 0:
            z = null_gain * (q_null - q)
            rhs = e - (jac @ z[..., None])[..., 0]
        else:
            z = 0.0
            rhs = e
        dq = z + (np.linalg.solve(a, rhs[..., None]).transpose(0, 2, 1) @ jac)[:, 0]
        mx = np.abs(dq).max(-1, keepdims=True)
        dq *= np.minimum(max_step / np.maximum(mx, 1e-12), 1.0)
        q = np.minimum(np.maximum(q + dq, lo), hi)
    if rows is None:
        return q
    out[rows] = q
    return out
