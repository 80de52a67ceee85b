r"""A sparse (inducing-point) predictive for the moment matching of a large return GP.

With ``n`` training points the exact moment matching of eq. 14-19 costs ``O(n^2)`` per
grasp type and decision (``SEGPStats.kinv`` is ``n x n``). Above twice
``ReturnGPConfig.inducing_points`` (``m``) points, :meth:`hgrasp_torch.models.ReturnGP.gp_stats`
hands moment matching the variational sparse predictive of Titsias (2009) instead, on
``m`` inducing inputs ``Z`` chosen among the training inputs, under the exact model's
hyperparameters:

.. math:: m(z) = m_0 + k_Z(z)^\top \beta_Z,\qquad
          v(z) = \sigma_f^2 - k_Z(z)^\top (K_{ZZ}^{-1} - \Sigma) k_Z(z),

.. math:: \Sigma = (K_{ZZ} + \sigma_n^{-2} K_{ZX} K_{XZ})^{-1},\qquad
          \beta_Z = \sigma_n^{-2}\,\Sigma K_{ZX} (y - m_0).

This has the exact predictive's form with ``Z`` for the training inputs, ``beta_Z`` for
``beta`` and ``K_ZZ^-1 - Sigma`` for ``(K + sigma_n^2 I)^-1``, so the SE moment matching
(:mod:`hgrasp_torch.models.moment_matching`) runs on it unchanged, in ``O(m^2)``; with
``Z = X`` it is the exact predictive.

Numerically: ``L = chol(K_ZZ)``, ``A = L^-1 K_ZX / sigma_n``, ``B = I + A A^T``; then
``Sigma = L^-T B^-1 L^-1``, ``beta_Z = L^-T B^-1 (A (y - m_0) / sigma_n)`` and
``K_ZZ^-1 - Sigma = L^-T (I - B^-1) L^-1``. ``A A^T`` and ``A (y - m_0)`` are sums over the
data, so a new training point changes ``B`` by a rank-one term and ``B^-1`` and
``K_ZZ^-1 - Sigma`` follow by Sherman-Morrison in ``O(m^2)`` (:meth:`SparseFactors.extend`;
``B`` has eigenvalues of at least 1, so the updates stay accurate); the inducing inputs and
the factors are computed afresh only when the hyperparameters change (the refits).

The inducing inputs are the first ``m`` pivots of a greedy (pivoted) Cholesky
factorisation of the kernel matrix: each step takes the training input with the largest
variance left unexplained by those already taken, so the inducing set covers the data and
skips near-duplicates (Fine & Scheinberg 2001; Foster et al. 2009).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SparseFactors", "greedy_inducing", "se_kernel"]


def se_kernel(a: Tensor, b: Tensor, outputscale: Tensor) -> Tensor:
    """``sigma_f^2 exp(-|a_i - b_j|^2 / 2)`` of whitened inputs ``a: p x d``, ``b: q x d``."""
    d2 = (a.square().sum(-1)[:, None] + b.square().sum(-1)[None, :] - 2.0 * a @ b.T)
    return outputscale * torch.exp(-0.5 * d2.clamp_min(0.0))


def greedy_inducing(w: Tensor, outputscale: Tensor, m: int, tol: float = 1e-10) -> Tensor:
    """Indices of ``m`` inducing inputs among the whitened inputs ``w: n x d``: the pivots
    of a greedy Cholesky factorisation of the SE kernel matrix (largest remaining variance
    first, the lower index on ties); fewer once the remaining variance is below ``tol``
    times the prior variance (the rest are duplicates of chosen ones).

    The same pivots as ``linear_operator.functions.pivoted_cholesky`` on GPyTorch's lazy
    kernel matrix (the tests compare them), which takes about 5x as long at 2,000 points:
    this computes one kernel row per pivot and nothing else."""
    n = w.shape[0]
    m = min(int(m), n)
    resid = torch.full((n,), float(outputscale), dtype=w.dtype)
    rows = torch.empty(m, n, dtype=w.dtype)
    picked: list[int] = []
    for k in range(m):
        i = int(torch.argmax(resid))
        if float(resid[i]) <= tol * float(outputscale):
            break
        picked.append(i)
        row = se_kernel(w[i : i + 1], w, outputscale)[0]
        if k:
            row = row - rows[:k, i] @ rows[:k]
        row = row / torch.sqrt(resid[i])
        rows[k] = row
        resid = resid - row.square()
        resid[i] = 0.0
    return torch.tensor(picked, dtype=torch.long)


@dataclass
class SparseFactors:
    """The sparse predictive's factors for one set of hyperparameters and inducing inputs.

    Attributes:
        key: the hyperparameters and normalisation these were computed under.
        z_w: ``m x d`` whitened inducing inputs; z_index: their rows in the training data.
        l_inv: ``L^-1``, ``L = chol(K_ZZ)`` (with the jitter the factorisation needed on the
            diagonal, from ``1e-8 sigma_f^2`` up).
        b_inv: ``B^-1 = (I + A A^T)^-1``; a_r: ``A (y - m_0) / sigma_n``.
        kinv: ``K_ZZ^-1 - Sigma = L^-T (I - B^-1) L^-1``.
        n: training points summed so far (the first ``n`` rows).
        outputscale, noise: ``sigma_f^2`` and ``sigma_n^2`` (standardised units).
    """

    key: Tensor
    z_w: Tensor
    z_index: Tensor
    l_inv: Tensor
    b_inv: Tensor
    a_r: Tensor
    kinv: Tensor
    n: int
    outputscale: Tensor
    noise: Tensor

    @classmethod
    def build(cls, key: Tensor, w: Tensor, r: Tensor, outputscale: Tensor, noise: Tensor,
              m: int) -> SparseFactors:
        """Chooses ``m`` inducing inputs among the whitened training inputs ``w: n x d`` and
        sums the residuals ``r = y - m_0`` (standardised) over all of them: ``O(n m^2)``."""
        idx = greedy_inducing(w, outputscale, m)
        z_w = w[idx]
        kzz = se_kernel(z_w, z_w, outputscale)
        jitter = 1e-8 * float(outputscale)
        eye = torch.eye(len(idx), dtype=w.dtype)
        while True:
            chol, info = torch.linalg.cholesky_ex(kzz + jitter * eye)
            if int(info) == 0:
                break
            jitter *= 10.0
        l_inv = torch.linalg.solve_triangular(chol, eye, upper=False)
        a = l_inv @ se_kernel(z_w, w, outputscale) / torch.sqrt(noise)  # m x n
        b_inv = torch.cholesky_inverse(torch.linalg.cholesky(eye + a @ a.T))
        kinv = l_inv.T @ (eye - b_inv) @ l_inv
        return cls(key=key.clone(), z_w=z_w, z_index=idx, l_inv=l_inv, b_inv=b_inv,
                   a_r=a @ r / torch.sqrt(noise), kinv=0.5 * (kinv + kinv.T), n=int(w.shape[0]),
                   outputscale=outputscale.clone(), noise=noise.clone())

    def extend(self, w: Tensor, r: Tensor) -> None:
        """Adds the training rows ``n:`` of ``w`` (whitened) and ``r`` (residuals): each a
        rank-one update of ``B^-1`` and ``K_ZZ^-1 - Sigma`` (Sherman-Morrison), ``O(m^2)``
        a row."""
        if w.shape[0] <= self.n:
            return
        a_new = self.l_inv @ se_kernel(self.z_w, w[self.n :], self.outputscale)
        a_new = a_new / torch.sqrt(self.noise)  # m x k
        self.a_r = self.a_r + a_new @ r[self.n :] / torch.sqrt(self.noise)
        for j in range(a_new.shape[1]):
            a = a_new[:, j]
            u = self.b_inv @ a
            denom = 1.0 + a @ u
            self.b_inv = self.b_inv - torch.outer(u, u) / denom
            v = self.l_inv.T @ u
            self.kinv = self.kinv + torch.outer(v, v) / denom
        self.n = int(w.shape[0])

    def predictive(self) -> tuple[Tensor, Tensor]:
        """``(beta_Z, K_ZZ^-1 - Sigma)`` of the data summed so far (see the module
        docstring): ``O(m^2)``."""
        return self.l_inv.T @ (self.b_inv @ self.a_r), self.kinv
