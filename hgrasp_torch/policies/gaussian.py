r"""The contextual Gaussian lower-level policy of the paper (Section 3.4).

.. math::

    \pi(\theta \mid s) = \mathcal N\left(\phi(s)^\top w,\ \Sigma_\theta\right)

with ``phi`` the context features (eq. 22, :mod:`hgrasp_torch.policies.features`), ``w`` an
``F x dtheta`` weight matrix and a context-independent covariance ``Sigma_theta``.

Quaternions: the policy is a plain Gaussian over all of ``theta``; the quaternion part of
``theta = [x_grasp, x_via, q_grasp]`` (eq. 26) is **not** normalised here. Whoever samples
for execution (the learner) normalises ``q_grasp`` after :meth:`ContextualGaussianPolicy.sample`;
the policy update sees the sampled, un-normalised or normalised theta as the learner stored it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, NotPSDError, ShapeError
from hgrasp_torch.policies._validation import as_float64, check_positive, variance_vector
from hgrasp_torch.policies.features import ContextFeatures, features_from_dict

__all__ = [
    "ContextualGaussianPolicy",
    "fit_mean_weights",
    "floor_covariance",
    "weighted_ridge_regression",
]

_LOG_2PI = math.log(2.0 * math.pi)


def _cholesky(cov: Tensor, name: str = "covariance") -> Tensor:
    chol, info = torch.linalg.cholesky_ex(cov)
    if int(info) != 0:
        eig = torch.linalg.eigvalsh(cov)
        raise NotPSDError(
            f"{name} must be symmetric positive definite; its smallest eigenvalue is "
            f"{float(eig[0]):.3e}. Add a floor (min_variance) or a small multiple of the "
            "identity."
        )
    return chol


def floor_covariance(cov: Tensor, min_variance: Tensor) -> Tensor:
    """The smallest change of ``cov`` that makes ``cov >= diag(min_variance)`` (Loewner order).

    With ``D = diag(min_variance)``, the eigenvalues of ``D^-1/2 cov D^-1/2`` are clipped from
    below at 1: directions already wider than the floor are untouched, narrower ones are
    raised to it. A rank-deficient ``cov`` (e.g. 12 demonstrations fitted by 13 features)
    becomes positive definite.

    Args:
        cov: ``d x d`` symmetric positive semi-definite.
        min_variance: ``d`` floor; all zero (no floor) or all > 0.

    Returns:
        ``d x d`` symmetric.
    """
    if bool((min_variance == 0).all()):
        return cov
    if bool((min_variance <= 0).any()):
        raise InputError(
            "min_variance must be all zero (no floor) or all > 0; got "
            f"{min_variance.tolist()}. Use a tiny positive value for dimensions that need none."
        )
    r = min_variance.sqrt()
    scaled = cov / r.unsqueeze(0) / r.unsqueeze(1)
    scaled = 0.5 * (scaled + scaled.T)
    lam, vec = torch.linalg.eigh(scaled)
    scaled = (vec * lam.clamp_min(1.0)) @ vec.T
    out = scaled * r.unsqueeze(0) * r.unsqueeze(1)
    return 0.5 * (out + out.T)


def weighted_ridge_regression(
    phi: Tensor, targets: Tensor, weights: Tensor, ridge: float,
    prior: Tensor | None = None, prior_weight: float = 0.0,
) -> Tensor:
    """``argmin_W sum_i d_i ||y_i - phi_i^T W||^2 + ridge ||W||_F^2
    + prior_weight ||W - W_prior||_F^2``.

    Args:
        phi: ``n x F`` features.
        targets: ``n x dtheta``.
        weights: ``n`` non-negative sample weights ``d`` (Osa's code scales them to mean 1, which
            sets the ridge's strength relative to the data).
        ridge: ``>= 0``.
        prior: ``F x dtheta`` weights the fit is pulled towards (e.g. the previous policy's),
            or None.
        prior_weight: ``>= 0`` strength of that pull (ignored without ``prior``).

    Returns:
        ``F x dtheta`` weights ``W``.
    """
    wphi = phi * weights.unsqueeze(1)
    a = phi.T @ wphi
    lam = ridge + (prior_weight if prior is not None else 0.0)
    a = 0.5 * (a + a.T) + lam * torch.eye(phi.shape[1], dtype=phi.dtype)
    b = wphi.T @ targets
    if prior is not None and prior_weight > 0:
        b = b + prior_weight * prior
    chol, info = torch.linalg.cholesky_ex(a)
    if int(info) == 0:
        return torch.cholesky_solve(b, chol)
    # singular normal equations (ridge 0 with collinear features): minimum-norm solution
    return torch.linalg.lstsq(a, b, driver="gelsd").solution


def fit_mean_weights(
    features: ContextFeatures, phi: Tensor, targets: Tensor, weights: Tensor, ridge: float,
    prior: Tensor | None = None, prior_weight: float = 0.0,
) -> Tensor:
    """The mean weights ``w`` of a policy on ``features``, by :func:`weighted_ridge_regression`.

    Features with a trend (``features.trend_dim = T > 0``, see
    :mod:`hgrasp_torch.policies.features`) are fitted in two stages: the first ``T``
    columns on ``targets``, then the remaining columns on the residual ``targets - phi_T
    w_T``, each with its part of ``prior``. Squared-exponential features centred on the
    data can separate contexts as well as a trend can, and a joint fit would share the
    trend out among them: far from the centres the mean would then lose it. Features
    without a trend are fitted jointly.

    Args:
        features: the features ``phi`` was computed with.
        phi, targets, weights, ridge, prior, prior_weight: as for
            :func:`weighted_ridge_regression`.

    Returns:
        ``F x dtheta`` weights.
    """
    t = int(getattr(features, "trend_dim", 0))
    if t <= 0 or t >= phi.shape[1]:
        return weighted_ridge_regression(phi, targets, weights, ridge, prior, prior_weight)
    pt, ps = (None, None) if prior is None else (prior[:t], prior[t:])
    wt = weighted_ridge_regression(phi[:, :t], targets, weights, ridge, pt, prior_weight)
    ws = weighted_ridge_regression(phi[:, t:], targets - phi[:, :t] @ wt, weights, ridge, ps,
                                   prior_weight)
    return torch.cat([wt, ws])


class ContextualGaussianPolicy:
    r"""``pi(theta | s) = N(phi(s)^T w, Sigma_theta)`` (paper Section 3.4).

    Immutable: every update returns a new policy (see :meth:`with_parameters`), so a learner
    can keep the old one for the KL of an update or a rollback.

    Example:
        >>> from hgrasp_torch.policies import SquaredExponentialFeatures
        >>> s = torch.rand(12, 2, dtype=torch.float64)
        >>> theta = torch.randn(12, 3, dtype=torch.float64)
        >>> phi = SquaredExponentialFeatures.from_data(s, num_centres=5)
        >>> pi = ContextualGaussianPolicy.from_demonstrations(s, theta, phi)
        >>> pi.sample(s).shape
        torch.Size([12, 3])

    Args:
        context_dim: ``ds``.
        theta_dim: ``dtheta``.
        features: context features with ``features.context_dim == ds``.
        mean_weights: ``F x dtheta`` ``w`` (default zeros).
        covariance: ``dtheta x dtheta`` ``Sigma_theta`` (default identity); must be
            positive definite.

    The quaternion part of theta is normalised by whoever samples (the learner), not here.
    """

    def __init__(
        self,
        context_dim: int,
        theta_dim: int,
        features: ContextFeatures,
        mean_weights: Tensor | Any | None = None,
        covariance: Tensor | Any | None = None,
    ) -> None:
        for name, v in (("context_dim", context_dim), ("theta_dim", theta_dim)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be an int >= 1; got {v!r}.")
        if not isinstance(features, ContextFeatures):
            raise InputError(
                f"features must provide context_dim, dim, __call__ and to_dict (e.g. "
                f"SquaredExponentialFeatures); got {type(features).__name__}."
            )
        if features.context_dim != context_dim:
            raise ShapeError(
                f"features expect contexts of length {features.context_dim} but "
                f"context_dim={context_dim}; build the features from n x {context_dim} "
                "contexts."
            )
        f = features.dim
        if mean_weights is None:
            w = torch.zeros(f, theta_dim, dtype=torch.float64)
        else:
            w = as_float64(mean_weights, "mean_weights", ndim=2, shape=(f, theta_dim),
                           hint=f"w is F x dtheta = {f} x {theta_dim} for these features.")
        if covariance is None:
            cov = torch.eye(theta_dim, dtype=torch.float64)
        else:
            cov = as_float64(covariance, "covariance", ndim=2, shape=(theta_dim, theta_dim),
                             hint=f"Sigma_theta is dtheta x dtheta = {theta_dim} x {theta_dim}.")
            asym = float((cov - cov.T).abs().max())
            if asym > 1e-8 * max(1.0, float(cov.abs().max())):
                raise NotPSDError(f"covariance must be symmetric; |S - S^T| max is {asym:.3e}.")
            cov = 0.5 * (cov + cov.T)
        self._ds = context_dim
        self._dt = theta_dim
        self._features = features
        self._w = w
        self._cov = cov
        self._chol = _cholesky(cov)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_demonstrations(
        cls,
        contexts: Tensor | Any,
        thetas: Tensor | Any,
        features: ContextFeatures,
        weights: Tensor | Any | None = None,
        ridge: float = 1e-3,
        min_variance: float | Tensor | Any = 1e-4,
    ) -> ContextualGaussianPolicy:
        """Weighted maximum likelihood on demonstrated ``(s, theta)`` pairs.

        ``w`` is the ridge regression of the demonstrations on ``phi(s)`` (weights scaled to
        mean 1, as in Osa's code; in two stages for features with a trend,
        :func:`fit_mean_weights`); ``Sigma`` is the weighted residual covariance
        ``sum_i d_i e_i e_i^T / (sum d - sum d^2 / sum d)`` raised to the floor
        ``diag(min_variance)`` by :func:`floor_covariance`. With 12 demonstrations and a
        dozen features the residuals are nearly zero, so the floor *is* the exploration
        covariance: choose it as the initial exploration noise (the default 1e-4 is a 1 cm
        standard deviation on positions in metres, Osa's fallback covariance 1e-4 I).

        Args:
            contexts: ``n x ds`` demonstrated contexts.
            thetas: ``n x dtheta`` demonstrated parameters.
            features: context features (``context_dim == ds``).
            weights: ``n`` non-negative weights (default all 1).
            ridge: ridge on ``w`` (>= 0).
            min_variance: scalar or ``dtheta`` covariance floor (all 0 or all > 0).

        Returns:
            The fitted policy.
        """
        s = as_float64(contexts, "contexts", ndim=2,
                       hint="Contexts are n x ds; reshape a single context with reshape(1, -1).")
        n, ds = s.shape
        th = as_float64(thetas, "thetas", ndim=2, shape=(n, None),
                        hint=f"thetas are n x dtheta with the same n ({n}) as contexts.")
        dt = th.shape[1]
        if weights is None:
            d = torch.ones(n, dtype=torch.float64)
        else:
            d = as_float64(weights, "weights", ndim=1, shape=(n,),
                           hint=f"weights are one non-negative number per demonstration ({n}).")
            if bool((d < 0).any()) or float(d.sum()) <= 0:
                raise InputError("weights must be >= 0 with a positive sum; got "
                                 f"min {float(d.min()):.3e}, sum {float(d.sum()):.3e}.")
            d = d * (n / d.sum())
        ridge = check_positive(ridge, "ridge", strict=False)
        floor = variance_vector(min_variance, "min_variance", dt)
        if not isinstance(features, ContextFeatures) or features.context_dim != ds:
            got = getattr(features, "context_dim", type(features).__name__)
            raise ShapeError(f"features must take contexts of length {ds}; got {got}.")
        phi = features(s)
        w = fit_mean_weights(features, phi, th, d, ridge)
        resid = th - phi @ w
        z = float(d.sum() - d.square().sum() / d.sum())
        if z > 1e-12 * n:
            cov = (resid * d.unsqueeze(1)).T @ resid / z
        else:
            cov = torch.zeros(dt, dt, dtype=torch.float64)
        cov = floor_covariance(0.5 * (cov + cov.T), floor)
        if bool((floor == 0).all()):
            _cholesky(cov, "the demonstrations' covariance (set min_variance > 0)")
        return cls(ds, dt, features, w, cov)

    def with_parameters(
        self,
        mean_weights: Tensor | Any | None = None,
        covariance: Tensor | Any | None = None,
    ) -> ContextualGaussianPolicy:
        """A new policy with the same features and the given (or the current) parameters."""
        return ContextualGaussianPolicy(
            self._ds, self._dt, self._features,
            self._w if mean_weights is None else mean_weights,
            self._cov if covariance is None else covariance)

    def with_features(
        self,
        features: ContextFeatures,
        contexts: Tensor | Any,
        ridge: float = 1e-8,
    ) -> ContextualGaussianPolicy:
        """Moves the policy onto new features, keeping its mean function on ``contexts``.

        ``w_new = argmin ||phi_new(S) w - phi_old(S) w_old||^2 + ridge ||w||^2`` over the given
        contexts ``S`` (use the recent contexts of this grasp type); the covariance is kept.
        The mean is preserved exactly where the old mean function lies in the span of the new
        features on ``S`` (e.g. new centres that include the old ones), and in the least-
        squares sense otherwise.

        Args:
            features: the new features (same ``context_dim``).
            contexts: ``n x ds`` contexts on which the mean is matched.
            ridge: ridge of the refit (>= 0).

        Returns:
            The policy on the new features.
        """
        if not isinstance(features, ContextFeatures) or features.context_dim != self._ds:
            got = getattr(features, "context_dim", type(features).__name__)
            raise ShapeError(f"new features must take contexts of length {self._ds}; "
                             f"got {got}.")
        s = self._contexts(contexts)
        target = self.mean(s)
        w = fit_mean_weights(features, features(s), target,
                             torch.ones(s.shape[0], dtype=torch.float64),
                             check_positive(ridge, "ridge", strict=False))
        return ContextualGaussianPolicy(self._ds, self._dt, features, w, self._cov)

    # ------------------------------------------------------------------ properties
    @property
    def context_dim(self) -> int:
        """``ds``."""
        return self._ds

    @property
    def theta_dim(self) -> int:
        """``dtheta``."""
        return self._dt

    @property
    def features(self) -> ContextFeatures:
        """The context features ``phi``."""
        return self._features

    @property
    def mean_weights(self) -> Tensor:
        """``F x dtheta`` ``w`` (a copy)."""
        return self._w.clone()

    @property
    def covariance(self) -> Tensor:
        """``dtheta x dtheta`` ``Sigma_theta`` (a copy)."""
        return self._cov.clone()

    @property
    def scale_tril(self) -> Tensor:
        """``dtheta x dtheta`` lower Cholesky factor of ``Sigma_theta`` (a copy)."""
        return self._chol.clone()

    # ------------------------------------------------------------------ evaluation
    def _contexts(self, contexts: Tensor | Any) -> Tensor:
        return as_float64(contexts, "contexts", ndim=2, shape=(None, self._ds),
                          hint=f"Contexts are n x {self._ds}; reshape a single context with "
                               "reshape(1, -1).")

    def _thetas(self, thetas: Tensor | Any, n: int) -> Tensor:
        return as_float64(thetas, "thetas", ndim=2, shape=(n, self._dt),
                          hint=f"thetas are n x {self._dt}, one row per context.")

    def mean(self, contexts: Tensor | Any) -> Tensor:
        """``phi(s)^T w`` for each context.

        Args:
            contexts: ``n x ds``.

        Returns:
            ``n x dtheta``.
        """
        return self._features(self._contexts(contexts)) @ self._w

    def sample(
        self, contexts: Tensor | Any, generator: torch.Generator | None = None
    ) -> Tensor:
        """One ``theta ~ pi(.|s)`` per context (quaternions are not normalised here).

        Args:
            contexts: ``n x ds``.
            generator: torch generator (CPU) for reproducible draws.

        Returns:
            ``n x dtheta``.
        """
        mu = self.mean(contexts)
        eps = torch.randn(mu.shape, generator=generator, dtype=torch.float64)
        return mu + eps @ self._chol.T

    def log_prob(self, contexts: Tensor | Any, thetas: Tensor | Any) -> Tensor:
        """``log pi(theta_i | s_i)``.

        Args:
            contexts: ``n x ds``.
            thetas: ``n x dtheta``.

        Returns:
            ``n``.
        """
        mu = self.mean(contexts)
        th = self._thetas(thetas, mu.shape[0])
        z = torch.linalg.solve_triangular(self._chol, (th - mu).T, upper=False)
        logdet = 2.0 * torch.log(torch.diagonal(self._chol)).sum()
        return -0.5 * (z.square().sum(dim=0) + logdet + self._dt * _LOG_2PI)

    def entropy(self) -> float:
        """Differential entropy of ``pi(.|s)`` (the same for every context)."""
        logdet = 2.0 * float(torch.log(torch.diagonal(self._chol)).sum())
        return 0.5 * (self._dt * (1.0 + _LOG_2PI) + logdet)

    def kl(self, other: ContextualGaussianPolicy, contexts: Tensor | Any) -> Tensor:
        r"""``KL(self(.|s_i) || other(.|s_i))`` per context (closed form for Gaussians).

        ``0.5 [tr(S1^-1 S0) + (m1 - m0)^T S1^-1 (m1 - m0) - d + log |S1| / |S0|]``.

        Args:
            other: a policy with the same ``ds`` and ``dtheta``.
            contexts: ``n x ds``.

        Returns:
            ``n`` non-negative values.
        """
        if not isinstance(other, ContextualGaussianPolicy) or (
                other.context_dim, other.theta_dim) != (self._ds, self._dt):
            raise ShapeError(
                f"KL needs a ContextualGaussianPolicy with context_dim={self._ds} and "
                f"theta_dim={self._dt}; got {other!r}.")
        s = self._contexts(contexts)
        dm = other.mean(s) - self.mean(s)  # n x d
        l1 = other._chol
        m = torch.linalg.solve_triangular(l1, self._chol, upper=False)
        trace = float(m.square().sum())
        maha = torch.linalg.solve_triangular(l1, dm.T, upper=False).square().sum(dim=0)
        logdet = 2.0 * float(torch.log(torch.diagonal(l1)).sum()
                             - torch.log(torch.diagonal(self._chol)).sum())
        return (0.5 * (trace + maha - self._dt + logdet)).clamp_min(0.0)

    def expected_kl(self, other: ContextualGaussianPolicy, contexts: Tensor | Any) -> float:
        """Mean over ``contexts`` of ``KL(self(.|s) || other(.|s))`` (the left side of eq. 21
        with ``mu_s`` the empirical context distribution).

        Args:
            other: a policy with the same ``ds`` and ``dtheta``.
            contexts: ``n x ds``.

        Returns:
            The mean KL (nats).
        """
        return float(self.kl(other, contexts).mean())

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable checkpoint (float64 survives a JSON round trip exactly)."""
        return {
            "type": "contextual_gaussian",
            "context_dim": self._ds,
            "theta_dim": self._dt,
            "features": self._features.to_dict(),
            "mean_weights": self._w.tolist(),
            "covariance": self._cov.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ContextualGaussianPolicy:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(data, Mapping) or data.get("type") != "contextual_gaussian":
            raise InputError("expected the output of ContextualGaussianPolicy.to_dict() "
                             f"(type 'contextual_gaussian'); got {type(data).__name__}"
                             f" of type {getattr(data, 'get', lambda k: None)('type')!r}.")
        try:
            features = features_from_dict(data["features"])
            f = features.dim
            dt = int(data["theta_dim"])
            w = torch.tensor(data["mean_weights"], dtype=torch.float64).reshape(f, dt)
            return cls(int(data["context_dim"]), dt, features, w, data["covariance"])
        except (KeyError, TypeError, RuntimeError) as err:
            raise InputError(f"incomplete policy checkpoint ({err!r}); expected the output "
                             "of ContextualGaussianPolicy.to_dict().") from err

    def __repr__(self) -> str:
        return (f"ContextualGaussianPolicy(context_dim={self._ds}, theta_dim={self._dt}, "
                f"features={self._features!r})")
