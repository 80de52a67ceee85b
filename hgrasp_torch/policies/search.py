r"""Episodic contextual policy search: REPS (paper eq. 20-21) and reward-weighted regression.

Both follow MushroomRL's split: an algorithm only computes one weight per rollout; the common
base class :class:`EpisodicPolicySearch` validates the inputs, normalises the returns,
and does the weighted maximum-likelihood update of the contextual Gaussian policy
(ridge regression of ``w``, weighted residual covariance blended with the old one).

Paper-faithful defaults (Osa's MATLAB code, ``TakaOsa/HPSDE``: ``ContextualREPS.m``,
``ContextualRWR.m``):

====================  ============  ======================================================
setting               default       meaning
====================  ============  ======================================================
``epsilon``           0.3           KL bound of eq. 21 (REPS)
``ridge``             1e-3          ridge on ``w``, with sample weights scaled to mean 1
``min_eta``           1e-8          lower bound of the REPS temperature (normalised units)
``covariance_blend``  0.5           ``Sigma_new = 0.5 Sigma_old + 0.5 Sigma_ML``
``beta``              10            RWR: ``d_i = exp(10 (R_i - R_max) / (R_max - R_min))``
====================  ============  ======================================================

Differences from Osa's code, on purpose: the weighted covariance is
``sum_i d_i e_i e_i^T / Z`` (his code multiplies the residuals by ``d`` before the outer
product, i.e. weights them by ``d^2``); the value function's constant feature is dropped
from the dual (it cannot change the weights) and the rest are whitened; by default ``V`` uses
at most ``(n - 1) // 4`` principal directions of its features (``REPS(value_rank=None)`` for
all), so that small windows can still update; the dual is solved as Newton on ``v`` inside
Brent's method on ``log eta`` instead of a joint bounded quasi-Newton solve; returns are
normalised first, so ``eta``'s lower bound and starting point do not depend on the returns'
units.

Returns are normalised as ``r = (R - R_max) / (R_max - R_min)`` (computed after an exact
power-of-two rescaling, so returns from 1e-8 to 1e300 neither overflow nor lose digits to
the scaling). REPS's and RWR's weights are invariant to ``R -> a R + b`` for ``a > 0``
in exact arithmetic; the reported ``eta`` is in the units of the returns.

Which KL is reported: :attr:`PolicyUpdate.kl` is the KL the REPS dual bounds, between the
weighted sample distribution and the sampling distribution,
``KL(p || u) = sum_i p_i log(n p_i)`` with ``p`` the normalised weights and ``u`` uniform
over the rollouts. :attr:`PolicyUpdate.gaussian_kl` is the realised
``mean_s KL(pi_new(.|s) || pi_old(.|s))`` over the update's contexts after the weighted ML
fit and the covariance blend; it is reported, not bounded.

Sample reuse: the update is fed a window of the last ``K`` rollouts of one grasp type
(:class:`hgrasp_torch.policies.RolloutWindow`), not only those drawn from the current policy,
as in Osa's code; no importance weights are applied.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from scipy.optimize import brentq
from torch import Tensor

from hgrasp_torch.exceptions import InputError, NonFiniteError, NotPSDError
from hgrasp_torch.policies._validation import (
    as_float64,
    check_fraction,
    check_positive,
    variance_vector,
)
from hgrasp_torch.policies.features import ContextFeatures
from hgrasp_torch.policies.gaussian import (
    ContextualGaussianPolicy,
    fit_mean_weights,
    floor_covariance,
)
from hgrasp_torch.policies.window import RolloutBatch

__all__ = [
    "model_batch",
    "PolicyUpdate",
    "SampleWeights",
    "EpisodicPolicySearch",
    "REPS",
    "RWR",
    "reps_dual",
    "normalise_returns",
    "sample_kl",
]


class PolicyUpdate(NamedTuple):
    """The typed result of one policy-search update.

    Attributes:
        policy: the new policy (the old one, unchanged, when ``converged`` is False).
        kl: ``KL(p || u) = sum_i p_i log(n p_i)`` of the sample weights (what REPS bounds by
            epsilon); for a failed update, that of the last iterate.
        eta: the temperature in the units of the returns (weights ``exp((R - V(s)) / eta)``);
            RWR reports ``(R_max - R_min) / beta``; ``inf`` when all returns were equal.
        converged: whether the weights were computed successfully and the policy updated.
        effective_sample_size: ``1 / sum_i p_i^2`` (between 1 and n).
        weights: ``n`` normalised sample weights ``p`` (sum 1).
        message: what happened, in words (the optimiser's message on failure).
        gaussian_kl: ``mean_s KL(pi_new(.|s) || pi_old(.|s))`` over the update's contexts.
    """

    policy: ContextualGaussianPolicy
    kl: float
    eta: float
    converged: bool
    effective_sample_size: float
    weights: Tensor
    message: str
    gaussian_kl: float


class SampleWeights(NamedTuple):
    """What an algorithm returns to the base class.

    Attributes:
        log_weights: ``n`` unnormalised log weights.
        eta: temperature in normalised-return units.
        converged: whether the weights are usable.
        message: what happened.
    """

    log_weights: np.ndarray
    eta: float
    converged: bool
    message: str


def normalise_returns(returns: np.ndarray) -> tuple[np.ndarray, float]:
    """``r = (R - R_max) / (R_max - R_min)`` in ``[-1, 0]`` and the spread ``R_max - R_min``.

    The returns are first multiplied by an exact power of two so that ``max |R|`` lies in
    ``[0.5, 1)``; nothing overflows however large they are.

    Args:
        returns: ``n`` finite returns (not modified).

    Returns:
        ``(r, spread)``; ``r`` is all zeros and ``spread`` 0 when all returns are equal.
    """
    big = float(np.max(np.abs(returns)))
    if big == 0.0:
        return np.zeros_like(returns, dtype=np.float64), 0.0
    exponent = math.frexp(big)[1]
    scaled = np.ldexp(np.asarray(returns, dtype=np.float64), -exponent)
    top = float(scaled.max())
    spread = top - float(scaled.min())
    if spread == 0.0:
        return np.zeros_like(scaled), 0.0
    return (scaled - top) / spread, math.ldexp(spread, exponent)


def _softmax(log_w: np.ndarray) -> np.ndarray:
    e = np.exp(log_w - np.max(log_w))
    return e / e.sum()


def sample_kl(p: np.ndarray) -> float:
    """``KL(p || uniform) = sum_i p_i log(n p_i)`` for normalised weights ``p`` (``n``)."""
    n = p.shape[0]
    nz = p[p > 0]
    return float(max(0.0, np.sum(nz * np.log(n * nz))))


def reps_dual(
    params: np.ndarray, returns: np.ndarray, features: np.ndarray, epsilon: float
) -> tuple[float, np.ndarray]:
    r"""The episodic contextual REPS dual and its analytic gradient.

    With ``delta_i = R_i - phi_V(s_i)^T v`` and ``m = max_i delta_i`` (log-sum-exp),

    .. math::

        g(\eta, v) = \eta\epsilon + \eta \log \tfrac1n \sum_i e^{(\delta_i - m)/\eta} + m
                     + \bar\phi_V^\top v,

        \partial_\eta g = \epsilon + \log \tfrac1n \sum_i e^{(\delta_i - m)/\eta}
                          - \sum_i p_i (\delta_i - m) / \eta,
        \qquad \nabla_v g = \bar\phi_V - \sum_i p_i \phi_V(s_i),

    with ``p = softmax(delta / eta)`` and ``bar phi_V`` the mean feature vector. At the
    optimum ``partial_eta g = epsilon - KL(p || u)``, so the KL bound binds (eq. 21), and
    ``nabla_v g = 0`` matches the features' means under ``p`` and under the data.

    Args:
        params: ``1 + F`` vector ``[eta, v]`` with ``eta > 0``.
        returns: ``n`` returns.
        features: ``n x F`` value-function features ``phi_V(s_i)``.
        epsilon: the KL bound.

    Returns:
        ``(g, grad)`` with ``grad`` of shape ``1 + F``.
    """
    eta = float(params[0])
    v = params[1:]
    n = returns.shape[0]
    delta = returns - features @ v
    m = float(delta.max())
    shifted = delta - m
    e = np.exp(shifted / eta)
    z = float(e.sum())
    logmean = math.log(z / n)
    fbar = features.mean(axis=0)
    p = e / z
    value = eta * epsilon + eta * logmean + m + float(fbar @ v)
    grad = np.empty(params.shape[0], dtype=np.float64)
    grad[0] = epsilon + logmean - float(p @ shifted) / eta
    grad[1:] = fbar - p @ features
    return value, grad


class EpisodicPolicySearch(abc.ABC):
    """Common machinery of episodic (contextual) policy search on a Gaussian policy.

    Subclasses implement :meth:`sample_weights`; :meth:`update` does the rest: validation,
    return normalisation, weights -> weighted ML (ridge ``w``, blended covariance, optional
    covariance floor) -> :class:`PolicyUpdate`.

    Args:
        ridge: ridge on ``w`` with sample weights scaled to mean 1 (Osa: 1e-3).
        covariance_blend: weight of the new ML covariance, ``Sigma = (1 - b) Sigma_old +
            b Sigma_ML``; 1 is plain weighted ML (MushroomRL), Osa uses 0.5.
        min_variance: scalar or ``dtheta`` floor on the updated covariance (Loewner order,
            see :func:`floor_covariance`); 0 (default) is no floor, as in the paper.
        max_policy_kl: optional bound on the *realised* ``mean_s KL(pi_new || pi_old)``:
            when the weighted ML update exceeds it, the step from the old to the new
            ``(w, Sigma)`` is shortened by bisection until it holds. ``None`` (default, the
            paper's algorithm) reports that KL without bounding it. The sample-based REPS
            bound does not bound it: with few rollouts per feature the ridge fit of ``w``
            can move the mean far more than the weights do.
        prior_weight: ridge towards the *old* policy's mean weights in the weighted ML fit
            (``+ prior_weight ||w - w_old||^2``, sample weights with mean 1). The window of
            rollouts covers only the contexts seen lately; without this pull (0, the
            paper's algorithm) the mean function elsewhere is whatever the refit on the
            window extrapolates, so what the policy knew about other contexts (its
            demonstrations) is lost once they leave the window.
    """

    def __init__(
        self,
        *,
        ridge: float = 1e-3,
        covariance_blend: float = 0.5,
        min_variance: float | Tensor | Any = 0.0,
        max_policy_kl: float | None = None,
        prior_weight: float = 0.0,
    ) -> None:
        self.prior_weight = check_positive(prior_weight, "prior_weight", strict=False)
        self.max_policy_kl = (None if max_policy_kl is None
                              else check_positive(max_policy_kl, "max_policy_kl"))
        self.ridge = check_positive(ridge, "ridge", strict=False)
        self.covariance_blend = check_fraction(covariance_blend, "covariance_blend")
        if isinstance(min_variance, (int, float)) and not isinstance(min_variance, bool):
            check_positive(min_variance, "min_variance", strict=False)
            self._min_variance: Any = float(min_variance)
        else:
            mv = as_float64(min_variance, "min_variance", ndim=1)
            if bool((mv < 0).any()) or (bool((mv == 0).any()) and bool((mv > 0).any())):
                raise InputError(
                    f"min_variance must be all zero (no floor) or all > 0; got {mv.tolist()}."
                    " Use a tiny positive value for dimensions that need no floor.")
            self._min_variance = mv

    # ------------------------------------------------------------------ interface
    @abc.abstractmethod
    def sample_weights(
        self, policy: ContextualGaussianPolicy, contexts: Tensor, normalised_returns: np.ndarray
    ) -> SampleWeights:
        """Log weights of the rollouts.

        Args:
            policy: the current policy.
            contexts: ``n x ds`` validated float64 contexts.
            normalised_returns: ``n`` returns ``(R - R_max) / (R_max - R_min)`` in ``[-1, 0]``.

        Returns:
            The weights with their temperature in normalised units.
        """

    def update(
        self,
        policy: ContextualGaussianPolicy,
        contexts: Tensor | Any,
        thetas: Tensor | Any,
        returns: Tensor | Any,
        mass: float | None = None,
    ) -> PolicyUpdate:
        """One policy update from ``n`` rollouts ``(s_i, theta_i, R_i)``.

        Args:
            policy: the current policy (not modified).
            contexts: ``n x ds`` contexts (torch or numpy; ``ds = 1`` zeros for plain
                episodic search).
            thetas: ``n x dtheta`` executed parameters.
            returns: ``n`` returns.
            mass: how many rollouts the ``n`` samples stand for in the mean's fit (default
                ``n``): the sample weights sum to ``mass`` against ``ridge`` and
                ``prior_weight``. Samples drawn from a return model (:func:`model_batch`)
                pass the number of real rollouts behind the model, so that many of them
                do not outweigh the pull to the old policy.

        Returns:
            A :class:`PolicyUpdate`; on a failed weight computation the old policy with
            ``converged=False``.

        Raises:
            InputError, ShapeError, NonFiniteError: bad inputs (nothing is modified).
        """
        if not isinstance(policy, ContextualGaussianPolicy):
            raise InputError(f"policy must be a ContextualGaussianPolicy; got "
                             f"{type(policy).__name__}.")
        s = as_float64(contexts, "contexts", ndim=2, shape=(None, policy.context_dim),
                       hint=f"Contexts are n x {policy.context_dim}; for plain episodic "
                            "search pass torch.zeros(n, 1) with a 1-D-context policy.")
        n = s.shape[0]
        th = as_float64(thetas, "thetas", ndim=2, shape=(n, policy.theta_dim),
                        hint=f"thetas are n x {policy.theta_dim}, one row per context.")
        ret = as_float64(returns, "returns", ndim=1, shape=(n,),
                         hint="returns are a length-n vector; use .reshape(-1) on n x 1.")
        if n < 2:
            raise InputError(f"an update needs at least 2 rollouts; got {n}.")
        if mass is not None and not (math.isfinite(mass) and mass > 0):
            raise InputError(f"mass must be a positive number of rollouts; got {mass!r}.")
        r, spread = normalise_returns(ret.numpy())
        if spread == 0.0:
            sw = SampleWeights(np.zeros(n), math.inf, True,
                               "all returns are equal: uniform weights")
        else:
            sw = self.sample_weights(policy, s, r)
        p = _softmax(sw.log_weights)
        kl = sample_kl(p)
        ess = float(1.0 / np.sum(p * p))
        eta = sw.eta * spread if math.isfinite(sw.eta) else math.inf
        weights = torch.from_numpy(p.copy())
        if not sw.converged:
            return PolicyUpdate(policy, kl, eta, False, ess, weights,
                                sw.message + "; the old policy is kept", 0.0)
        new, note = self._weighted_ml(policy, s, th, weights, mass)
        if new is None:
            return PolicyUpdate(policy, kl, eta, False, ess, weights,
                                f"{sw.message}; {note}; the old policy is kept", 0.0)
        message = sw.message if not note else f"{sw.message}; {note}"
        gkl = new.expected_kl(policy, s)
        if self.max_policy_kl is not None and gkl > self.max_policy_kl:
            new, alpha = self._limit_policy_kl(policy, new, s)
            message += (f"; realised Gaussian KL {gkl:.3g} > max_policy_kl: step shortened "
                        f"to {alpha:.3g} of the weighted ML update")
            gkl = new.expected_kl(policy, s)
        return PolicyUpdate(new, kl, eta, True, ess, weights, message, gkl)

    def _limit_policy_kl(
        self, old: ContextualGaussianPolicy, new: ContextualGaussianPolicy, s: Tensor
    ) -> tuple[ContextualGaussianPolicy, float]:
        """The largest step ``alpha`` (bisection) along ``(1 - a) old + a new`` in ``(w,
        Sigma)`` whose ``mean_s KL(. || old) <= max_policy_kl``; the covariance stays PD as
        a convex combination of PD matrices."""
        bound = float(self.max_policy_kl)  # type: ignore[arg-type]
        w0, w1 = old.mean_weights, new.mean_weights
        c0, c1 = old.covariance, new.covariance
        d = old.theta_dim
        l0 = old.scale_tril
        dm = old.features(s) @ (w1 - w0)  # n x d: the mean moves by alpha * dm
        maha = float(torch.linalg.solve_triangular(l0, dm.T, upper=False).square().sum(0)
                     .mean())
        tr1 = float(torch.cholesky_solve(c1, l0).diagonal().sum())  # tr(S0^-1 S1)
        logdet0 = 2.0 * float(torch.log(torch.diagonal(l0)).sum())

        def kl(a: float) -> float:
            ca = (1 - a) * c0 + a * c1
            logdet = 2.0 * float(torch.log(torch.diagonal(torch.linalg.cholesky(ca))).sum())
            return 0.5 * ((1 - a) * d + a * tr1 + a * a * maha - d + logdet0 - logdet)

        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if kl(mid) <= bound * (1.0 - 1e-9):
                lo = mid
            else:
                hi = mid
        if lo == 0.0:
            return old, 0.0
        return old.with_parameters((1 - lo) * w0 + lo * w1, (1 - lo) * c0 + lo * c1), lo

    # ------------------------------------------------------------------ weighted ML
    def _weighted_ml(
        self, policy: ContextualGaussianPolicy, s: Tensor, th: Tensor, p: Tensor,
        mass: float | None = None,
    ) -> tuple[ContextualGaussianPolicy | None, str]:
        n = s.shape[0]
        d = p * n  # mean 1, as in Osa's code (sets the ridge's scale)
        phi = policy.features(s)
        dm = d if mass is None else p * float(mass)
        w = fit_mean_weights(policy.features, phi, th, dm, self.ridge,
                             prior=policy.mean_weights, prior_weight=self.prior_weight)
        old = policy.covariance
        z = float(n - d.square().sum() / n)  # sum d - sum d^2 / sum d
        note = ""
        if z > 1e-9 * n:
            e = th - phi @ w
            ml = (e * d.unsqueeze(1)).T @ e / z
            b = self.covariance_blend
            cov = (1.0 - b) * old + b * ml if b < 1.0 else ml
        else:
            cov = old
            note = "one rollout carries all the weight: covariance kept"
        floor = variance_vector(self._min_variance, "min_variance", policy.theta_dim)
        cov = floor_covariance(0.5 * (cov + cov.T), floor)
        jitter = 0.0
        scale = float(torch.diagonal(cov).mean())
        for k in range(8):
            try:
                new = policy.with_parameters(w, cov + jitter * torch.eye(policy.theta_dim,
                                                                         dtype=torch.float64))
                if jitter:
                    note = (note + "; " if note else "") + (
                        f"covariance was singular: added {jitter:.1e} I")
                return new, note
            except NotPSDError:
                jitter = scale * 1e-12 * 10.0 ** (2 * k) if scale > 0 else 1e-300 * 10.0 ** k
        return None, "the weighted ML covariance is not positive definite"


#: Convergence tolerance on the v-gradient of the dual (whitened value features).
_V_TOL = 1e-10


def _v_tolerance(c: np.ndarray) -> float:
    """The v-gradient tolerance for log weights ``c = r / eta``: the gradient cannot be
    resolved below about ``eps_mach * max |c|`` (large at eta near its lower bound)."""
    return max(_V_TOL, 64.0 * float(np.finfo(np.float64).eps) * float(np.max(np.abs(c))))


class _InnerFailure(Exception):
    """Internal: the Newton solve on v failed (turned into converged=False)."""


def model_batch(
    policy: ContextualGaussianPolicy,
    contexts: Tensor | Any,
    per_context: int,
    predict: Callable[[Tensor, Tensor], Tensor],
    generator: torch.Generator | None = None,
    transform: Callable[[Tensor], Tensor] | None = None,
) -> RolloutBatch:
    r"""Rollouts of a return model instead of the world, for one policy update.

    At each of the ``n`` contexts, ``per_context`` parameters are drawn from the policy and
    their returns are the model's prediction ``predict(thetas, contexts)``: the update then
    weighs many draws on a smooth estimate of the return instead of a few rollouts' noisy
    outcomes (model-based contextual REPS, Kupcsik et al. 2013, with a model of the return
    itself). The model only moves the policy where it has data to say so; a Gaussian
    process with a zero prior mean predicts nothing better than failure away from its data.

    Args:
        policy: the policy to draw from.
        contexts: ``n x ds`` contexts (e.g. a rollout window's).
        per_context: draws per context (>= 1).
        predict: ``(m x dtheta thetas, m x ds contexts) -> m`` predicted returns.
        generator: torch generator for the draws (reproducible).
        transform: applied to the ``m x dtheta`` draws before they are scored (e.g. a
            quaternion normalisation), so the batch holds what a rollout would execute.

    Returns:
        A :class:`~hgrasp_torch.policies.RolloutBatch` of ``m = n * per_context`` rows,
        each context's draws together.

    Raises:
        InputError: ``per_context < 1`` or bad contexts; NonFiniteError: the model
        predicted a non-finite return.
    """
    if isinstance(per_context, bool) or not isinstance(per_context, int) or per_context < 1:
        raise InputError(f"per_context must be an integer >= 1; got {per_context!r}.")
    s = as_float64(contexts, "contexts", ndim=2, shape=(None, policy.context_dim))
    s = s.repeat_interleave(per_context, dim=0)
    th = policy.sample(s, generator=generator)
    if transform is not None:
        th = transform(th)
    with torch.no_grad():
        r = torch.as_tensor(predict(th, s), dtype=torch.float64).reshape(-1)
    if r.shape[0] != s.shape[0]:
        raise InputError(f"predict returned {r.shape[0]} returns for {s.shape[0]} draws.")
    if not bool(torch.isfinite(r).all()):
        raise NonFiniteError("the return model predicted a non-finite return.")
    return RolloutBatch(s, th, r)


class REPS(EpisodicPolicySearch):
    r"""Episodic contextual relative entropy policy search (paper eq. 20-21).

    Maximises the expected return subject to ``E_s KL(pi || q) <= epsilon`` and the context
    marginal being kept, in the sample-based form: weights ``p_i ∝ exp((R_i - V(s_i)) /
    eta)`` with ``V(s) = phi_V(s)^T v`` linear in value features, ``(eta, v)`` minimising
    :func:`reps_dual`. The dual is solved as a nested convex problem: for fixed ``eta``,
    ``v`` minimises a log-sum-exp (damped Newton with the analytic Hessian on whitened value
    features, warm-started); by the envelope theorem the remaining 1-D function of ``eta``
    has derivative ``epsilon - KL(p*(eta) || u)``, increasing in ``eta``, whose root is found
    by Brent's method on ``log eta`` (bracketed, success flag checked), landing on the side
    where ``KL <= epsilon``; if the bound is inactive down to ``min_eta``, ``eta = min_eta``.
    The KKT conditions of :func:`reps_dual` (analytic gradient) are checked at the result.
    Any failure (Newton or Brent not converged, KKT residual above 1e-6) keeps the old policy
    with ``converged=False`` and says why. (A joint L-BFGS-B solve over ``(eta, v)`` takes
    hundreds of iterations on collinear SE features and stalls in ``v`` near ``min_eta``.)

    Few rollouts: the optimum matches the value features' means under ``p`` and under the
    data; with ``n <= rank(phi_V) + 1`` rollouts only uniform weights do (REPS could only
    refit the samples), and with a few more the bound cannot bind and the weights collapse
    onto ``rank + 1`` rollouts. A window that starts with 12 demonstrations and 13 features
    is in that regime, so by default (``value_rank="auto"``) ``V`` uses at most
    ``(n - 1) // 4`` leading principal directions of the centred value features; all of
    them once ``n > 4 rank``. ``value_rank=None`` gives the paper's unrestricted ``V``.

    With a constant context (``ds = 1``, all zeros) every value feature is constant, ``V``
    drops out, and this is plain episodic REPS.

    Example:
        >>> from hgrasp_torch.policies import SquaredExponentialFeatures
        >>> g = torch.Generator().manual_seed(0)
        >>> contexts = torch.rand(100, 2, dtype=torch.float64, generator=g)
        >>> phi = SquaredExponentialFeatures.from_data(contexts, 10, generator=g)
        >>> policy = ContextualGaussianPolicy(2, 3, phi)
        >>> thetas = policy.sample(contexts, generator=g)
        >>> returns = -(thetas - contexts.sum(1, keepdim=True)).square().sum(1)
        >>> result = REPS(epsilon=0.3).update(policy, contexts, thetas, returns)
        >>> result.converged, abs(result.kl - 0.3) < 1e-6
        (True, True)

    Args:
        epsilon: KL bound (Osa: 0.3).
        value_features: features ``phi_V`` of the value function (default: the policy's
            features; a constant column is implied in any case).
        value_rank: how many leading principal directions of the centred value features
            ``V`` may use: ``"auto"`` (default) at most ``(n - 1) // 4`` (four rollouts per
            value parameter), ``None`` all (Osa's code), or an int cap.
        min_eta: lower bound on ``eta`` for normalised returns in ``[-1, 0]`` (Osa: 1e-8).
        max_iterations: iteration limit of the Newton solve on v and of Brent's method.
        ridge, covariance_blend, min_variance, max_policy_kl, prior_weight: see
            :class:`EpisodicPolicySearch`.
    """

    def __init__(
        self,
        epsilon: float = 0.3,
        *,
        value_features: ContextFeatures | None = None,
        value_rank: int | Literal["auto"] | None = "auto",
        min_eta: float = 1e-8,
        max_iterations: int = 500,
        ridge: float = 1e-3,
        covariance_blend: float = 0.5,
        min_variance: float | Tensor | Any = 0.0,
        max_policy_kl: float | None = None,
        prior_weight: float = 0.0,
    ) -> None:
        super().__init__(ridge=ridge, covariance_blend=covariance_blend,
                         min_variance=min_variance, max_policy_kl=max_policy_kl,
                         prior_weight=prior_weight)
        self.epsilon = check_positive(epsilon, "epsilon")
        self.min_eta = check_positive(min_eta, "min_eta")
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or \
                max_iterations < 1:
            raise InputError(f"max_iterations must be an int >= 1; got {max_iterations!r}.")
        self.max_iterations = max_iterations
        if value_features is not None and not isinstance(value_features, ContextFeatures):
            raise InputError("value_features must provide context_dim, dim, __call__ and "
                             f"to_dict; got {type(value_features).__name__}.")
        self.value_features = value_features
        if not (value_rank is None or value_rank == "auto" or (
                isinstance(value_rank, int) and not isinstance(value_rank, bool)
                and value_rank >= 0)):
            raise InputError(f"value_rank must be 'auto', None or an int >= 0; got "
                             f"{value_rank!r}.")
        self.value_rank = value_rank

    def _value_design(self, policy: ContextualGaussianPolicy, s: Tensor) -> np.ndarray:
        feats = self.value_features if self.value_features is not None else policy.features
        if feats.context_dim != policy.context_dim:
            raise InputError(f"value_features take contexts of length {feats.context_dim} "
                             f"but the policy's are {policy.context_dim}.")
        phi = feats(s).numpy()
        centred = phi - phi.mean(axis=0)
        # Whiten: V(s) only matters through the span of the centred features, so solve the
        # dual on an orthonormal basis of it (constant and collinear columns dropped). The
        # Hessian of the inner problem, Cov_p(phi), is then close to I at moderate eta.
        n = s.shape[0]
        u, sv, _ = np.linalg.svd(centred, full_matrices=False)
        rank = int(np.sum(sv > 1e-8 * max(1.0, float(sv[0]) if sv.size else 1.0)))
        if self.value_rank == "auto":
            rank = min(rank, (n - 1) // 4)
        elif self.value_rank is not None:
            rank = min(rank, int(self.value_rank))
        return u[:, :rank] * math.sqrt(n)  # leading principal directions first

    def _solve_v(
        self, c: np.ndarray, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool, int]:
        """Newton's method on ``L(u) = log mean exp(c - x u)`` (convex, analytic Hessian).

        Returns ``(u, p, converged, iterations)`` with ``p = softmax(c - x u)``.
        """
        n, f = x.shape
        if f == 0:
            return u, _softmax(c), True, 0

        def value(uu: np.ndarray) -> tuple[float, np.ndarray]:
            a = c - x @ uu
            m = float(a.max())
            e = np.exp(a - m)
            z = float(e.sum())
            return m + math.log(z / n), e / z

        tol = _v_tolerance(c)
        val, p = value(u)
        lam = 1e-9  # Levenberg-Marquardt damping: the Hessian is singular when p collapses
        eye = np.eye(f)
        for it in range(self.max_iterations):
            xp = x.T @ p
            if float(np.max(np.abs(xp))) <= tol:
                return u, p, True, it
            hess = (x.T * p) @ x - np.outer(xp, xp)
            while True:
                step = np.linalg.solve(hess + lam * eye, xp)  # -H^-1 grad with grad = -x^T p
                slope = -float(xp @ step)
                u_new = u + step
                val_new, p_new = value(u_new)
                # below the float resolution of L the decrease cannot be checked: accept
                if val_new <= val + 1e-4 * slope or slope > -1e-13 * max(1.0, abs(val)):
                    lam = max(lam * 0.1, 1e-12)
                    break
                lam *= 10.0
                if lam > 1e12:
                    return u, p, False, it + 1
            u, val, p = u_new, val_new, p_new
        xp = x.T @ p
        return u, p, bool(np.max(np.abs(xp)) <= tol), self.max_iterations

    def sample_weights(
        self, policy: ContextualGaussianPolicy, contexts: Tensor, normalised_returns: np.ndarray
    ) -> SampleWeights:
        """REPS weights ``(r_i - V(s_i)) / eta`` from the solved dual (see the class doc)."""
        r = normalised_returns
        x = self._value_design(policy, contexts)
        f = x.shape[1]
        eps = self.epsilon
        # the last evaluated point (warm start of the next) and counters
        state: dict[str, Any] = {"u": np.zeros(f), "eta": 1.0, "evals": 0, "newton": 0}

        def excess_kl(t: float) -> float:
            """KL(p*(eta) || u) - epsilon at eta = exp(t), v re-optimised (decreasing in t)."""
            eta = math.exp(t)
            u0 = state["u"] * (state["eta"] / eta)  # u* grows like 1 / eta
            u, p, ok, its = self._solve_v(r / eta, x, u0)
            state["evals"] += 1
            state["newton"] += its
            if not ok:
                raise _InnerFailure
            state.update(u=u, eta=eta)
            return sample_kl(p) - eps

        def fail(why: str) -> SampleWeights:
            eta = state["eta"]
            return SampleWeights(r / eta - x @ state["u"], eta, False,
                                 f"REPS dual not solved: {why}")

        t_min = math.log(self.min_eta)
        try:
            t_lo = t_hi = max(t_min, 0.0)  # eta = 1 for returns normalised to [-1, 0]
            f_here = excess_kl(t_lo)
            if f_here > 0:  # too greedy at eta = 1: raise eta until the bound holds
                while f_here > 0:
                    t_lo, t_hi = t_hi, t_hi + 2.0
                    if t_hi > 200.0:
                        return fail("no eta up to e^200 meets the KL bound")
                    f_here = excess_kl(t_hi)
            else:  # lower eta until the bound binds, or stop at min_eta
                while f_here <= 0 and t_lo > t_min:
                    t_hi, t_lo = t_lo, max(t_min, t_lo - 2.0)
                    f_here = excess_kl(t_lo)
                if f_here <= 0:
                    return self._finish(r, x, state, "the KL bound is inactive: eta at min_eta")
            root, info = brentq(excess_kl, t_lo, t_hi, xtol=1e-12, rtol=1e-12,
                                maxiter=self.max_iterations, full_output=True, disp=False)
            if not info.converged:
                return fail(f"Brent's method on eta: {info.flag}")
            step = 1e-10 * (1.0 + abs(root))
            t = root
            while excess_kl(t) > 0:  # land on the feasible side of the root
                t = min(root + step, t_hi)
                step *= 4.0
        except _InnerFailure:
            return fail(f"Newton's method on v did not converge in {self.max_iterations} "
                        "iterations")
        return self._finish(r, x, state, "dual solved")

    def _finish(
        self, r: np.ndarray, x: np.ndarray, state: dict[str, Any], what: str
    ) -> SampleWeights:
        """Checks the KKT conditions of :func:`reps_dual` at the solution."""
        eta, u = state["eta"], state["u"]
        v = eta * u
        _, g = reps_dual(np.concatenate([[eta], v]), r, x, self.epsilon)
        at_bound = eta <= self.min_eta * (1.0 + 1e-9)
        g_eta = max(0.0, -g[0]) if at_bound else g[0]  # at the bound only g_eta < 0 violates
        g_v = float(np.max(np.abs(g[1:]))) if g.size > 1 else 0.0
        log_w = r / eta - x @ u
        tol_v = max(1e-6, 4.0 * _v_tolerance(r / eta))
        if abs(g_eta) > 1e-6 or g_v > tol_v:
            return SampleWeights(log_w, eta, False,
                                 f"REPS dual not solved: KKT residuals d/deta {g_eta:.2e}, "
                                 f"d/dv {g_v:.2e}")
        return SampleWeights(log_w, eta, True,
                             f"{what} ({state['evals']} eta evaluations, "
                             f"{state['newton']} Newton steps on v)")

    def __repr__(self) -> str:
        return (f"REPS(epsilon={self.epsilon}, ridge={self.ridge}, "
                f"covariance_blend={self.covariance_blend}, min_eta={self.min_eta})")


class RWR(EpisodicPolicySearch):
    r"""Reward-weighted regression with the scale-free weights of Osa's ``ContextualRWR.m``.

    ``d_i = exp(beta (R_i - R_max) / (R_max - R_min))`` (beta = 10 by default). There is no KL
    bound: the reported :attr:`PolicyUpdate.kl` may exceed any epsilon.

    Args:
        beta: sharpness of the weights (> 0); the equivalent temperature is
            ``eta = (R_max - R_min) / beta`` in return units.
        ridge, covariance_blend, min_variance, max_policy_kl, prior_weight: see
            :class:`EpisodicPolicySearch`.
    """

    def __init__(
        self,
        beta: float = 10.0,
        *,
        ridge: float = 1e-3,
        covariance_blend: float = 0.5,
        min_variance: float | Tensor | Any = 0.0,
        max_policy_kl: float | None = None,
        prior_weight: float = 0.0,
    ) -> None:
        super().__init__(ridge=ridge, covariance_blend=covariance_blend,
                         min_variance=min_variance, max_policy_kl=max_policy_kl,
                         prior_weight=prior_weight)
        self.beta = check_positive(beta, "beta")

    def sample_weights(
        self, policy: ContextualGaussianPolicy, contexts: Tensor, normalised_returns: np.ndarray
    ) -> SampleWeights:
        """``beta * r_i`` with ``r`` the normalised returns."""
        return SampleWeights(self.beta * normalised_returns, 1.0 / self.beta, True,
                             f"RWR weights with beta={self.beta:g}")

    def __repr__(self) -> str:
        return (f"RWR(beta={self.beta}, ridge={self.ridge}, "
                f"covariance_blend={self.covariance_blend})")
