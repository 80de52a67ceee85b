"""The rigid fits of ICP: Kabsch's point-to-point fit, one linearised point-to-plane step,
and the rotation maths of their updates (rotation vectors both ways).

:func:`kabsch_rotation` takes the orthogonal polar factor by a scaled Newton iteration
where the cross-covariance is clearly non-singular, and an SVD elsewhere.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "kabsch_fit",
    "kabsch_rotation",
    "log_so3",
    "point_to_plane_step",
    "rodrigues",
    "transform_points",
]


def transform_points(points: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """Applies ``R x + t`` to batched points.

    Args:
        points: ``B x n x 3``.
        rotation: ``B x 3 x 3``.
        translation: ``B x 3``.

    Returns:
        ``B x n x 3``.
    """
    # (R X^T)^T: the same products as X R^T, but one GEMM per pair of shape 3 x 3 by 3 x n
    # is about 2x faster than n x 3 by 3 x 3 on a CPU; the copy restores the row-major
    # layout that the callers' reductions over the coordinates are fast on
    out = (rotation @ points.transpose(-1, -2)).transpose(-1, -2).contiguous()
    return out.add_(translation[..., None, :])


def kabsch_fit(x: Tensor, p: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted rigid fit ``R x + t ~ p``. ``x, p``: ``b x n x 3``; ``w``: ``b x n``."""
    ws = w.sum(1).clamp_min(1e-12)
    xw = x * w[..., None]
    mx = xw.sum(1) / ws[:, None]
    mp = (p * w[..., None]).sum(1) / ws[:, None]
    s = xw.transpose(1, 2) @ p - ws[:, None, None] * mx[:, :, None] * mp[:, None, :]
    r = kabsch_rotation(s.to(torch.float64)).to(x.dtype)
    t = mp - (r @ mx[..., None])[..., 0]
    return r, t


_POLAR_DET = 1e-6  # det(S) / |S|_F^3 at or below this: SVD (reflections, near rank 2)
_POLAR_MAX_IT = 20  # scaled Newton needs about 5-9 iterations at det ratios above 1e-6
_POLAR_TOL = 1e-8  # Frobenius change of the iterate that ends the iterations (the last
# iterate's error is about its square: quadratic convergence)
# cofactors of a 3 x 3 matrix stored as 9 rows (row-major): cof = X[_A] * X[_B] - X[_C] * X[_D]
_COF = torch.tensor([[4, 5, 3, 7, 8, 6, 1, 2, 0], [8, 6, 7, 2, 0, 1, 5, 3, 4],
                     [5, 3, 4, 8, 6, 7, 2, 0, 1], [7, 8, 6, 1, 2, 0, 4, 5, 3]]).reshape(-1)


def kabsch_rotation(s: Tensor) -> Tensor:
    """The rotation ``R`` maximising ``trace(R S)`` for cross-covariances ``S = sum x p^T``,
    ``b x 3 x 3`` (float64): ``R = V diag(1, 1, d) U^T`` with ``S = U Sigma V^T`` and
    ``d = sign det(V U^T)`` (Kabsch).

    Where ``det S`` is clearly positive, ``R`` is the orthogonal polar factor of ``S^T``,
    computed by Newton's iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling
    ``g = |det X|^(-1/3)`` and the closed-form 3 x 3 inverse (cofactors); the batch is
    stored as 9 rows of ``b`` entries, so each step is a few vectorised elementwise ops
    instead of one LAPACK SVD per matrix. Rows with ``det S <= 1e-6 |S|_F^3`` (a
    reflection is the best orthogonal fit, or the points are nearly planar or collinear,
    where the sign of ``det`` is not resolved) and rows the iteration has not settled on
    take the SVD as before.
    """
    b = s.shape[0]
    x = s.transpose(1, 2).reshape(b, 9)
    x = (x / torch.linalg.vector_norm(x, dim=1, keepdim=True).clamp_min(1e-300)).T  # 9 x b
    cof_idx = _COF.to(x.device)
    cof = x.index_select(0, cof_idx).view(4, 9, b)
    cof = cof[0] * cof[1] - cof[2] * cof[3]
    det = (x[:3] * cof[:3]).sum(0)  # along the first row: the cofactor expansion
    polar = det > _POLAR_DET
    out = torch.empty(b, 3, 3, dtype=s.dtype, device=s.device)
    rows = polar.nonzero().squeeze(1)
    if rows.numel():
        xp = x
        if rows.numel() < b:
            xp, cof, det = x[:, rows], cof[:, rows], det[rows]
        for _ in range(_POLAR_MAX_IT):
            g = det.pow(-1.0 / 3.0)
            nxt = torch.addcmul(xp * (0.5 * g), cof, (0.5 / (g * det)))
            change = (nxt - xp).square_().sum(0)
            xp = nxt
            if float(change.max()) <= _POLAR_TOL**2:
                break
            cof = xp.index_select(0, cof_idx).view(4, 9, -1)
            cof = cof[0] * cof[1] - cof[2] * cof[3]
            det = (xp[:3] * cof[:3]).sum(0)
        ok = change <= _POLAR_TOL**2
        out[rows[ok]] = xp[:, ok].T.reshape(-1, 3, 3)
        polar[rows[~ok]] = False
    rest = (~polar).nonzero().squeeze(1)
    if rest.numel():
        out[rest] = _kabsch_svd(s[rest])
    return out


def _det3(x: Tensor) -> Tensor:
    """Determinants of ``b x 3 x 3`` matrices (triple product of the columns)."""
    return (x[:, :, 0] * torch.linalg.cross(x[:, :, 1], x[:, :, 2], dim=1)).sum(1)


def _kabsch_svd(s: Tensor) -> Tensor:
    """:func:`kabsch_rotation` by SVD, for every row."""
    u, _, vh = torch.linalg.svd(s)
    v = vh.transpose(1, 2)
    det = _det3(v @ u.transpose(1, 2))  # +-1
    v = torch.cat([v[..., :2], v[..., 2:] * torch.where(det < 0, -1.0, 1.0)[:, None, None]], -1)
    return v @ u.transpose(1, 2)


def log_so3(r: Tensor) -> Tensor:
    """Rotation vectors of rotation matrices ``b x 3 x 3`` (angles below pi)."""
    cos = ((r.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    ang = torch.acos(cos)
    v = torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    scale = torch.where(ang > 1e-6, ang / (2 * torch.sin(ang).clamp_min(1e-12)), 0.5)
    return v * scale[:, None]


def rodrigues(w: Tensor) -> Tensor:
    """Rotation matrices of rotation vectors ``b x 3``: ``cos I + sin K + (1 - cos) a a^T``
    (``K`` the cross-product matrix of the unit axis ``a``; ``K^2 = a a^T - I``)."""
    ang = w.norm(dim=1, keepdim=True)
    axis = w / ang.clamp_min(1e-12)
    x, y, z = axis.unbind(1)
    o = torch.zeros_like(x)
    s, c = ang.sin()[..., None], ang.cos()[..., None]
    k = torch.stack([o, -z, y, z, o, -x, -y, x, o], 1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return (axis[:, :, None] * axis[:, None, :]).mul_(1 - c).add_(k.mul_(s)).add_(eye * c)


def point_to_plane_step(
    y: Tensor, p: Tensor, nq: Tensor, w: Tensor, r: Tensor, t: Tensor
) -> tuple[Tensor, Tensor]:
    """One linearised point-to-plane update of ``(r, t)`` given moved points ``y``, matches
    ``p`` with normals ``nq`` (all ``b x n x 3``) and weights ``w``.

    Works on ``b x 3 x n`` (coordinate-major) copies, so the cross products and residuals
    are contiguous row operations and the normal equations one batched GEMM."""
    res = ((y - p) * nq).sum(-1) * w  # b x n
    y = y.transpose(1, 2).contiguous()
    nt = nq.transpose(1, 2).contiguous()
    y0, y1, y2 = y.unbind(1)
    n0, n1, n2 = nt.unbind(1)
    jac = torch.stack([y1 * n2 - y2 * n1, y2 * n0 - y0 * n2, y0 * n1 - y1 * n0, n0, n1, n2], 1)
    jw = jac * w[:, None, :]  # b x 6 x n
    a = (jw @ jac.transpose(1, 2)).to(torch.float64)
    b = (jw @ res[..., None])[..., 0].to(torch.float64)
    lam = 1e-9 * a.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-18)
    a = a + lam[:, None, None] * torch.eye(6, dtype=torch.float64, device=y.device)
    d = -torch.linalg.solve(a, b).to(y.dtype)
    dr = rodrigues(d[:, :3])
    return dr @ r, (dr @ t[..., None])[..., 0] + d[:, 3:]
