r"""Exact moment matching of an SE-kernel GP under Gaussian input uncertainty (eq. 14-19).

The problem
-----------
A GP return model ``R(z) ~ GP(m0, k)`` with the squared-exponential kernel

.. math:: k(z, z') = \sigma_f^2 \exp(-\tfrac12 (z - z')^\top \Lambda^{-1} (z - z')),
          \quad \Lambda = \mathrm{diag}(l_1^2, \dots, l_d^2)

has posterior mean :math:`m(z) = m_0 + k(z)^\top \beta` with
:math:`\beta = (K + \sigma_n^2 I)^{-1}(y - m_0)` and posterior variance
:math:`v(z) = \sigma_f^2 - k(z)^\top (K + \sigma_n^2 I)^{-1} k(z)`.
The lower-level policy draws :math:`\theta \sim \mathcal N(\mu_\theta(s), \Sigma_\theta)`, so the
GP input is random, :math:`z \sim \mathcal N(\mu, \Sigma)` with
:math:`\Sigma = \mathrm{blockdiag}(\Sigma_\theta, 0)` (eq. 14; singular) or any full PSD matrix.
We want the first two moments of :math:`f(z)` where both the GP and :math:`z` are random
(Girard et al. 2003; Deisenroth, *Efficient RL using GPs*, 2010, sec. 2.3 / PILCO appendix).

What is implemented (the corrected eq. 16-19)
---------------------------------------------
With :math:`u_j = z_j - \mu` and :math:`K_\sigma^{-1} = (K + \sigma_n^2 I)^{-1}`:

* mean (eq. 16, printed correctly): :math:`\mu_R = m_0 + q^\top\beta`,
  :math:`q_j = \sigma_f^2\,|\Sigma\Lambda^{-1} + I|^{-1/2}
  \exp(-\tfrac12 u_j^\top(\Lambda + \Sigma)^{-1}u_j)` (eq. 18 without the missing
  :math:`\sigma_f^2`).
* variance of the **latent** return (eq. 17, corrected):

  .. math:: \sigma_R^2 = \underbrace{\sigma_f^2 - \mathrm{tr}(K_\sigma^{-1} Q)}_{E_z[v(z)]}
            + \underbrace{\beta^\top Q \beta - (q^\top\beta)^2}_{\mathrm{Var}_z[m(z)]}
            = \sigma_f^2 + \sum_{ij} (\beta\beta^\top - K_\sigma^{-1})_{ij} Q_{ij}
              - (q^\top\beta)^2,

  :math:`Q_{ij} = E_z[k(z, z_i) k(z, z_j)]`. The printed eq. 17 is this result once
  :math:`k_g` there is read as the vector :math:`k(\mu)` at the input mean (its
  :math:`-k^\top K^{-1} k` and :math:`\mathrm{Tr}[K^{-1} k k^\top]` cancel; Girard writes it as
  "certain-input variance at the mean + correction") and :math:`k(z^*, z^*)` as
  :math:`\sigma_f^2` without the noise term of eq. 12. What is misprinted is around it:
  :math:`\sigma_R` is called a variance but is used as a standard deviation in eq. 10,
  eq. 18 drops the factor :math:`\sigma_f^2`, and eq. 19 drops :math:`\sigma_f^4`, writes
  :math:`2\Lambda` where :math:`(2\Lambda)^{-1}` is meant and :math:`\Lambda_2` for
  :math:`\Lambda/2`. Correctly,

  .. math:: Q_{ij} = \sigma_f^4\,|2\Sigma\Lambda^{-1} + I|^{-1/2}
            \exp(-\tfrac14 (z_i - z_j)^\top\Lambda^{-1}(z_i - z_j))
            \exp(-\tfrac12 (z_d - \mu)^\top(\Lambda/2 + \Sigma)^{-1}(z_d - \mu)),
            \quad z_d = (z_i + z_j)/2 .

Why latent: UCB (eq. 10) wants the spread of the *expected* return of a (location, type)
choice, i.e. the epistemic uncertainty of the model plus the spread induced by the policy's
exploration noise, not the rollout-to-rollout observation noise (which no amount of data
removes). ``noisy=True`` adds :math:`\sigma_n^2` to give the variance of one observed
return :math:`R^*`.

The fast form used here
-----------------------
Whitening by the lengthscales (:math:`w = \Lambda^{-1/2} z`, :math:`S = \Lambda^{-1/2}\Sigma
\Lambda^{-1/2}`) and a little algebra give a factorisation in which every factor lies in
:math:`(0, 1]` (no overflow, whatever the lengthscales):

.. math:: Q_{ij} = \sigma_f^4 |I + 2S|^{-1/2}\; e_i\, e_j\, G_{ij},\quad
          e_i = \exp(-\tfrac12 u_i^\top (I + 2S)^{-1} u_i),\quad
          G_{ij} = \exp(-\tfrac12 (w_i - w_j)^\top T (w_i - w_j)),\quad
          T = \tfrac12 (I - (I + 2S)^{-1}).

``G`` depends on :math:`\Sigma` only, not on :math:`\mu`. The policy covariance of one grasp
type does not depend on the context, so all candidates of that type share ``G`` and the two
trace terms become two ``n x n`` quadratic forms per candidate,
:math:`(e\circ\beta)^\top G (e\circ\beta)` and :math:`e^\top(K_\sigma^{-1}\circ G)e`:
``O(n^2 d + c n d + c n^2)`` for ``c`` candidates instead of ``O(c n^2 d)``. Per-candidate
covariances are supported too (``G`` per candidate, computed in chunks and, when no gradient
is needed, on the uncertain dimensions only).

Cross-covariances for joint (q > 1) posteriors
----------------------------------------------
Two candidates executed in one batch draw independent :math:`\theta`'s, so
:math:`\mathrm{Cov}(m(z_a), m(z_b)) = 0` and the exact covariance of their returns is
:math:`E[k(z_a, z_b)] - q_a^\top K_\sigma^{-1} q_b` with
:math:`E[k(z_a, z_b)] = \sigma_f^2 |I + S_a + S_b|^{-1/2}\exp(-\tfrac12 \delta^\top
(I + S_a + S_b)^{-1}\delta)`, :math:`\delta = w_a - w_b` (whitened means).

All maths runs in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "UncertainPrediction",
    "UncertainMoments",
    "SEGPStats",
    "MomentTerms",
    "SharedFactors",
    "shared_factors",
    "moment_terms",
    "cross_covariance",
    "moment_match",
    "moment_parts",
]

#: Largest number of ``n x n`` elements held at once for per-candidate covariances (small
#: chunks keep the per-candidate ``G`` matrices in cache).
_CHUNK_ELEMENTS = 1_000_000


class UncertainPrediction(NamedTuple):
    """Moment-matched prediction of the return under uncertain inputs.

    Attributes:
        mean: ``batch`` expected return :math:`E[R^*]` (raw return units).
        variance: ``batch`` variance of the latent return (or of a noisy observation when
            requested), raw return units squared.
    """

    mean: Tensor
    variance: Tensor


class UncertainMoments(NamedTuple):
    """The moment-matched prediction with its variance split into its parts.

    Attributes:
        mean: ``batch`` expected return :math:`E[R^*]` (raw return units).
        expected_variance: ``batch`` ``E_z[v(z)]``, the GP's variance averaged over the
            input distribution (raw units squared).
        variance_of_mean: ``batch`` ``Var_z[m(z)]``, the spread of the GP mean over it.
        variance_of_expectation: ``batch`` ``Var_f[E_z f(z)]``, the uncertainty of the
            expected return itself (see :func:`moment_terms`).
    """

    mean: Tensor
    expected_variance: Tensor
    variance_of_mean: Tensor
    variance_of_expectation: Tensor

    @property
    def variance(self) -> Tensor:
        """The moment-matched variance of the latent return (eq. 17)."""
        return self.expected_variance + self.variance_of_mean


@dataclass(frozen=True)
class SEGPStats:
    """What moment matching needs from a fitted SE GP, detached, in float64.

    Coordinates: raw input ``z`` maps to whitened ``w = (z - center) / a`` where
    ``a = input_scale * lengthscale`` (the lengthscale in normalised units times the
    normalisation scale). Outputs are standardised: ``R = y_mean + y_std * f``.

    Attributes:
        train_w: ``n x d`` whitened training inputs.
        center: ``d`` raw-space centre of the whitening.
        a: ``d`` raw-space length of one whitened unit per dimension.
        beta: ``n`` ``(K + s2 I)^-1 (y - m0)`` in standardised units.
        kinv: ``n x n`` ``(K + s2 I)^-1`` (with the jitter the fit needed).
        outputscale: scalar kernel variance ``sigma_f^2`` (standardised units).
        constant: scalar prior mean ``m0`` (standardised units).
        noise: scalar noise variance (standardised units).
        y_mean: scalar output offset; y_std: scalar output scale.
    """

    train_w: Tensor
    center: Tensor
    a: Tensor
    beta: Tensor
    kinv: Tensor
    outputscale: Tensor
    constant: Tensor
    noise: Tensor
    y_mean: Tensor
    y_std: Tensor

    @property
    def dim(self) -> int:
        return int(self.train_w.shape[-1])

    def whiten(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        """Maps raw input moments to whitened ones.

        Args:
            mean: ``... x d`` input means (raw units).
            cov: ``... x d x d`` input covariances (raw units).

        Returns:
            ``(mean_w, cov_w)`` of the same shapes, float64.
        """
        a = self.a
        mean_w = (mean.to(torch.float64) - self.center) / a
        cov_w = cov.to(torch.float64) / (a.unsqueeze(-1) * a.unsqueeze(-2))
        return mean_w, cov_w


class MomentTerms(NamedTuple):
    """Moment-matching terms in standardised output units.

    Attributes:
        mean: ``c`` ``m0 + q^T beta``.
        expected_variance: ``c`` ``E_z[v(z)]`` (clamped at 0).
        variance_of_mean: ``c`` ``Var_z[m(z)]`` (clamped at 0).
        q: ``c x n`` the vector ``q`` of eq. 18 for each candidate.
        variance_of_expectation: ``c`` ``Var_f[E_z f(z)]`` (clamped at 0): the model's
            uncertainty about the *expected* return of the candidate, without the spread
            that the policy's exploration noise induces (see :func:`moment_terms`).
    """

    mean: Tensor
    expected_variance: Tensor
    variance_of_mean: Tensor
    q: Tensor
    variance_of_expectation: Tensor


def _inv_logdet(b: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse and log-determinant of SPD ``... x d x d`` matrices with eigenvalues >= 1."""
    chol = torch.linalg.cholesky(b)
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return torch.cholesky_inverse(chol), logdet


def _quad_shared(x: Tensor, mu: Tensor, w: Tensor) -> Tensor:
    """``(x_j - mu_c)^T W (x_j - mu_c)``: ``x: n x d``, ``mu: c x d``, ``W: d x d`` -> ``c x n``."""
    xw = x @ w
    xwx = (xw * x).sum(-1)
    muw = mu @ w
    return (xwx.unsqueeze(0) - 2.0 * muw @ x.transpose(-2, -1)
            + (muw * mu).sum(-1, keepdim=True)).clamp_min(0.0)


class SharedFactors(NamedTuple):
    """Candidate-independent factors for one shared whitened covariance ``S`` (``d x d``).

    Attributes:
        w1, logdet1: ``(I + S)^-1`` and ``log|I + S|``.
        w2, logdet2: ``(I + 2S)^-1`` and ``log|I + 2S|``.
        g: ``n x n`` matrix ``G`` (see the module docstring).
        kg: ``n x n`` ``(K + s2 I)^-1 o G``.
    """

    w1: Tensor
    logdet1: Tensor
    w2: Tensor
    logdet2: Tensor
    g: Tensor
    kg: Tensor


def shared_factors(stats: SEGPStats, cov_w: Tensor) -> SharedFactors:
    """Precomputes the ``n x n`` factors shared by all candidates of covariance ``cov_w: d x d``."""
    x = stats.train_w
    eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device)
    w1, logdet1 = _inv_logdet(eye + cov_w)
    w2, logdet2 = _inv_logdet(eye + 2.0 * cov_w)
    t = 0.5 * (eye - w2)
    xt = x @ t
    xtx = (xt * x).sum(-1)
    dist = xtx.unsqueeze(-1) + xtx.unsqueeze(-2) - 2.0 * xt @ x.transpose(-2, -1)
    g = torch.exp(-0.5 * dist.clamp_min(0.0))
    return SharedFactors(w1, logdet1, w2, logdet2, g, stats.kinv * g)


def moment_terms(
    stats: SEGPStats, mean_w: Tensor, cov_w: Tensor, factors: SharedFactors | None = None
) -> MomentTerms:
    """Moment-matching terms for ``c`` candidates in whitened coordinates.

    The moment-matched variance of the return is ``expected_variance + variance_of_mean``:
    the spread of ``f(z)`` when both the GP and the input are random. Its first term holds
    the model's uncertainty at the inputs the policy may draw, its second the spread of the
    posterior mean over those draws, which no amount of data removes. The uncertainty of the
    candidate's *expected* return, ``Var_f[E_z f(z)] = variance_of_expectation``, is at most
    their sum (Jensen) and goes to 0 as the data around the input distribution grows.

    Args:
        stats: the fitted GP's statistics.
        mean_w: ``c x d`` whitened input means.
        cov_w: ``d x d`` whitened covariance shared by all candidates, or ``c x d x d``.
        factors: :func:`shared_factors` of ``cov_w`` (shared case only) to reuse across calls.

    Returns:
        :class:`MomentTerms` with ``c``-vectors (and ``q: c x n``), standardised units.
    """
    x, beta, kinv = stats.train_w, stats.beta, stats.kinv
    sf2 = stats.outputscale
    d = x.shape[-1]
    eye = torch.eye(d, dtype=x.dtype, device=x.device)
    shared = cov_w.ndim == 2
    if shared:
        f = factors if factors is not None else shared_factors(stats, cov_w)
        w1, logdet1, w2, logdet2 = f.w1, f.logdet1, f.w2, f.logdet2
        quad1 = _quad_shared(x, mean_w, w1)
        quad2 = _quad_shared(x, mean_w, w2)
    else:
        w1, logdet1 = _inv_logdet(eye + cov_w)
        w2, logdet2 = _inv_logdet(eye + 2.0 * cov_w)
        t = 0.5 * (eye - w2)
        u = x.unsqueeze(0) - mean_w.unsqueeze(-2)  # c x n x d
        quad1 = ((u @ w1) * u).sum(-1).clamp_min(0.0)
        quad2 = ((u @ w2) * u).sum(-1).clamp_min(0.0)
        del u
    q = sf2 * torch.exp(-0.5 * logdet1).unsqueeze(-1) * torch.exp(-0.5 * quad1)  # c x n
    e = torch.exp(-0.5 * quad2)  # c x n
    qbeta = q @ beta
    c2 = sf2 * sf2 * torch.exp(-0.5 * logdet2)  # () or c
    wb = e * beta
    if shared:
        quad_m = ((wb @ f.g) * wb).sum(-1)
        quad_k = ((e @ f.kg) * e).sum(-1)
    else:
        quad_m, quad_k = _per_candidate_quads(x, t, cov_w, e, wb, kinv)
    var_mean = (c2 * quad_m - qbeta.square()).clamp_min(0.0)
    exp_var = (sf2 - c2 * quad_k).clamp_min(0.0)
    # Var_f[E_z f] = E_{z,z'}[k(z, z')] - q^T (K + s2 I)^-1 q with z, z' independent draws:
    # E[k(z, z')] = sf2 |I + 2S|^-1/2 (the cross covariance of two draws at the same mean)
    var_exp = (c2 / sf2 - ((q @ kinv) * q).sum(-1)).clamp_min(0.0)
    return MomentTerms(stats.constant + qbeta, exp_var, var_mean, q, var_exp)


def _per_candidate_quads(
    x: Tensor, t: Tensor, cov_w: Tensor, e: Tensor, wb: Tensor, kinv: Tensor
) -> tuple[Tensor, Tensor]:
    """The two ``n x n`` quadratic forms when each candidate has its own ``T: c x d x d``."""
    n = x.shape[0]
    c = t.shape[0]
    if not (torch.is_grad_enabled() and (cov_w.requires_grad or x.requires_grad)):
        # T vanishes outside the dimensions that carry uncertainty in some candidate.
        support = torch.diagonal(cov_w, dim1=-2, dim2=-1).gt(0).any(0)
        if bool(support.any()) and not bool(support.all()):
            idx = support.nonzero().squeeze(-1)
            x = x.index_select(-1, idx)
            t = t.index_select(-2, idx).index_select(-1, idx)
    step = max(1, _CHUNK_ELEMENTS // max(1, n * n))
    inplace = not (torch.is_grad_enabled() and (cov_w.requires_grad or e.requires_grad))
    xT = x.transpose(-2, -1)
    out_m, out_k = [], []
    for lo in range(0, c, step):
        tc = t[lo:lo + step]
        xt = x.unsqueeze(0) @ tc  # k x n x d'
        xtx = (xt * x).sum(-1)  # k x n
        base = xtx.unsqueeze(-1) + xtx.unsqueeze(-2)
        if inplace:  # small chunks, in place: this path is bound by memory traffic
            g = torch.baddbmm(base, xt, xT.expand(xt.shape[0], -1, -1), alpha=-2.0)
            g.clamp_min_(0.0).mul_(-0.5).exp_()
        else:
            g = torch.exp(-0.5 * (base - 2.0 * xt @ xT).clamp_min(0.0))  # k x n x n
        wbc, ec = wb[lo:lo + step], e[lo:lo + step]
        out_m.append(((wbc.unsqueeze(-2) @ g).squeeze(-2) * wbc).sum(-1))
        gk = g.mul_(kinv) if inplace else g * kinv
        out_k.append(((ec.unsqueeze(-2) @ gk).squeeze(-2) * ec).sum(-1))
    return torch.cat(out_m), torch.cat(out_k)


def cross_covariance(
    stats: SEGPStats, mean_w: Tensor, cov_w: Tensor, q: Tensor
) -> Tensor:
    """Exact covariance between the returns of distinct candidates with independent inputs.

    Args:
        stats: the fitted GP's statistics.
        mean_w: ``b x k x d`` whitened input means (``k`` candidates per batch).
        cov_w: ``d x d`` shared whitened covariance or ``b x k x d x d``.
        q: ``b x k x n`` the ``q`` vectors of :func:`moment_terms`.

    Returns:
        ``b x k x k`` covariance in standardised units; its diagonal is *not* the variance
        (replace it by ``expected_variance + variance_of_mean``).
    """
    sf2 = stats.outputscale
    d = mean_w.shape[-1]
    eye = torch.eye(d, dtype=mean_w.dtype, device=mean_w.device)
    delta = mean_w.unsqueeze(-2) - mean_w.unsqueeze(-3)  # b x k x k x d
    if cov_w.ndim == 2:
        w, logdet = _inv_logdet(eye + 2.0 * cov_w)
        quad = ((delta @ w) * delta).sum(-1)
    else:
        b = eye + cov_w.unsqueeze(-3) + cov_w.unsqueeze(-4)  # b x k x k x d x d
        w, logdet = _inv_logdet(b)
        quad = ((delta.unsqueeze(-2) @ w).squeeze(-2) * delta).sum(-1)
    ek = sf2 * torch.exp(-0.5 * logdet - 0.5 * quad.clamp_min(0.0))
    return ek - (q @ stats.kinv) @ q.transpose(-2, -1)


def moment_match(
    stats: SEGPStats, mean: Tensor, cov: Tensor, noisy: bool = False
) -> UncertainPrediction:
    """Moment-matched mean and variance of the return for raw-space input moments.

    Args:
        stats: the fitted GP's statistics.
        mean: ``c x d`` input means (raw units, validated by the caller).
        cov: ``d x d`` covariance shared by all candidates or ``c x d x d`` (raw units,
            symmetric PSD, validated by the caller).
        noisy: add the observation-noise variance (variance of one observed return).

    Returns:
        :class:`UncertainPrediction` with ``c``-vectors in raw return units (float64).
    """
    mean_w, cov_w = stats.whiten(mean, cov)
    terms = moment_terms(stats, mean_w, cov_w)
    var = terms.expected_variance + terms.variance_of_mean
    if noisy:
        var = var + stats.noise
    return UncertainPrediction(stats.y_mean + stats.y_std * terms.mean,
                               stats.y_std.square() * var)


def moment_parts(stats: SEGPStats, mean: Tensor, cov: Tensor) -> UncertainMoments:
    """As :func:`moment_match` (latent return), with the variance's parts kept apart."""
    mean_w, cov_w = stats.whiten(mean, cov)
    terms = moment_terms(stats, mean_w, cov_w)
    ys2 = stats.y_std.square()
    return UncertainMoments(stats.y_mean + stats.y_std * terms.mean,
                            ys2 * terms.expected_variance, ys2 * terms.variance_of_mean,
                            ys2 * terms.variance_of_expectation)
