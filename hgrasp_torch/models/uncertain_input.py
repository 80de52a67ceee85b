r"""BoTorch models whose posterior is the moment-matched return under uncertain inputs.

:class:`UncertainInputModel` wraps one :class:`~hgrasp_torch.models.ReturnGP` and a policy
covariance: ``posterior(X)`` treats each row of ``X`` as the *mean* ``mu_z`` of the GP input
``z ~ N(mu_z, Sigma_z)`` and answers with a ``GPyTorchPosterior`` holding the exact first two
moments of the return (see :mod:`hgrasp_torch.models.moment_matching`). Every BoTorch
analytic acquisition (UCB, EI, LogEI, PI, ...) therefore works unchanged, and MC
acquisitions sample from the moment-matched Gaussian.

Joint (q > 1) posteriors: the ``q`` candidates of one batch are assumed to be executed with
*independent* draws of theta, so the off-diagonal entries are the exact covariances
``E[k(z_a, z_b)] - q_a^T (K + s2 I)^-1 q_b`` (the posterior means at independent inputs are
independent); the diagonal holds the moment-matched variances. The joint distribution of
the returns is not Gaussian; the posterior is the Gaussian with those exact two moments.

:class:`GraspTypeReturnModel` scores candidates of all grasp types together: column 0 of
``X`` is the grasp-type index ``g`` and the remaining ``d`` columns are ``mu_z``; each row is
routed to grasp type ``g``'s model. Different grasp types have independent GPs, so their
cross-covariances are zero. The argmax of an acquisition over such rows is eq. 7.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from botorch.acquisition.objective import PosteriorTransform
from botorch.models.model import Model
from botorch.posteriors.gpytorch import GPyTorchPosterior
from gpytorch.distributions import MultivariateNormal
from torch import Tensor

from hgrasp_torch.exceptions import InputError, ShapeError
from hgrasp_torch.models._checks import (
    as_float_tensor,
    check_covariance,
    check_finite,
    check_last_dim,
)
from hgrasp_torch.models.moment_matching import (
    SharedFactors,
    cross_covariance,
    moment_terms,
    shared_factors,
)
from hgrasp_torch.models.return_gp import ReturnGP

__all__ = ["UncertainInputModel", "GraspTypeReturnModel", "theta_block_covariance"]

_DTYPE = torch.float64
CovarianceLike = Tensor | Callable[[Tensor], Tensor]


def theta_block_covariance(sigma_theta: Tensor, d: int, start: int = 0) -> Tensor:
    """Embeds a policy covariance into the GP input space, ``blockdiag(0, Sigma_theta, 0)``.

    This is Sigma_z of eq. 14 (the context s is known exactly).

    Args:
        sigma_theta: ``... x k x k`` covariance of theta.
        d: GP input dimension (``k`` + context dimension).
        start: index of theta's first column in ``z`` (0 for ``z = [theta, s]``).

    Returns:
        ``... x d x d`` covariance, zero outside the theta block.

    Raises:
        ShapeError: ``sigma_theta`` is not square or does not fit into ``d`` at ``start``.
    """
    s = as_float_tensor(sigma_theta, "sigma_theta")
    if s.ndim < 2 or s.shape[-1] != s.shape[-2]:
        raise ShapeError(f"sigma_theta must be ... x k x k; got {tuple(s.shape)}.")
    k = s.shape[-1]
    if start < 0 or start + k > d:
        raise ShapeError(
            f"a {k} x {k} theta block at column {start} does not fit a {d}-dim input; "
            "check d (theta dim + context dim) and start."
        )
    out = s.new_zeros(*s.shape[:-2], d, d)
    out[..., start:start + k, start:start + k] = s
    return out


class UncertainInputModel(Model):
    r"""Moment-matched posterior of a :class:`ReturnGP` under ``z ~ N(X, Sigma_z)``.

    Args:
        gp: the fitted return model of one grasp type. It is referenced, not copied, and is
            *not* registered as a submodule: acquisitions call ``.to(X)`` on their model,
            and the GP's statistics must stay float64 whatever dtype ``X`` has.
        input_covariance: ``d x d`` covariance shared by all inputs (one grasp type's policy
            covariance ``blockdiag(Sigma_theta, 0)``: the fast path); or a tensor
            ``... x d x d`` that broadcasts against ``X``'s ``batch_shape x q``; or a callable
            mapping ``X: batch_shape x q x d`` to ``batch_shape x q x d x d``.
        observation_noise: default for ``posterior``'s flag: add the noise variance
            (variance of one observed return instead of the latent return).
        variance: what the posterior's variance is: ``"return"`` (default), the
            moment-matched variance of the latent return ``E_z[v(z)] + Var_z[m(z)]``
            (eq. 17); or ``"expectation"``, ``Var_f[E_z f(z)]``, the model's uncertainty
            about the candidate's expected return, without the spread of the return over
            the policy's draws of theta (which data cannot remove). Off-diagonal
            covariances are the same either way.

    Example:
        >>> sigma = theta_block_covariance(policy_cov, d=22)
        >>> model = UncertainInputModel(gp, sigma)
        >>> ucb = hgrasp_torch.acquisition.UCB(model, beta=2.0)
        >>> values = ucb(mu_z.unsqueeze(-2))  # mu_z: N x d -> N
    """

    _is_ensemble = False
    _is_fully_bayesian = False

    def __init__(
        self,
        gp: ReturnGP,
        input_covariance: CovarianceLike,
        observation_noise: bool = False,
        variance: str = "return",
    ) -> None:
        super().__init__()
        if variance not in ("return", "expectation"):
            raise InputError(
                f"variance must be 'return' or 'expectation'; got {variance!r}.")
        self.variance = variance
        if not isinstance(gp, ReturnGP):
            raise InputError(
                f"gp must be a hgrasp_torch.models.ReturnGP; got {type(gp).__name__}."
            )
        object.__setattr__(self, "_gp", gp)
        d = gp.dim
        if callable(input_covariance) and not isinstance(input_covariance, Tensor):
            self._cov_fn: Callable[[Tensor], Tensor] | None = input_covariance
            self._cov: Tensor | None = None
        else:
            cov = as_float_tensor(input_covariance, "input_covariance")
            self._cov = check_covariance(cov.detach().to(_DTYPE), d, "input_covariance")
            self._cov_fn = None
        self.observation_noise = bool(observation_noise)
        self._factors: tuple[object, SharedFactors] | None = None

    def _shared_factors(self, stats: object, cov_w: Tensor) -> SharedFactors | None:
        """The ``n x n`` factors of the shared covariance, cached while the GP is unchanged."""
        if self._cov is None or self._cov.ndim != 2 or (
                torch.is_grad_enabled() and cov_w.requires_grad):
            return None
        if self._factors is None or self._factors[0] is not stats:
            self._factors = (stats, shared_factors(stats, cov_w))
        return self._factors[1]

    @property
    def gp(self) -> ReturnGP:
        return self._gp

    @property
    def dim(self) -> int:
        return self._gp.dim

    @property
    def num_outputs(self) -> int:
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size([])

    @property
    def input_covariance(self) -> Tensor | Callable[[Tensor], Tensor]:
        """The shared/per-input covariance tensor, or the callable."""
        return self._cov if self._cov is not None else self._cov_fn

    def _covariance_for(self, X: Tensor) -> Tensor:
        """Raw covariance for ``X: batch x q x d``: ``d x d`` (shared) or ``batch x q x d x d``."""
        d = self.dim
        if self._cov_fn is not None:
            cov = as_float_tensor(self._cov_fn(X), "input_covariance(X)")
            if cov.shape != X.shape[:-1] + (d, d):
                raise ShapeError(
                    f"input_covariance(X) must return {tuple(X.shape[:-1]) + (d, d)} for X of "
                    f"shape {tuple(X.shape)}; got {tuple(cov.shape)}."
                )
            return check_covariance(cov, d, "input_covariance(X)")
        cov = self._cov
        if cov.ndim == 2:
            return cov
        try:
            return cov.expand(*X.shape[:-1], d, d)
        except RuntimeError as exc:
            raise ShapeError(
                f"input_covariance of shape {tuple(cov.shape)} does not broadcast to X's "
                f"batch_shape x q = {tuple(X.shape[:-1])}; pass d x d or "
                f"{tuple(X.shape[:-1])} x d x d."
            ) from exc

    def _validate_X(self, X: Tensor, d: int) -> Tensor:
        x = as_float_tensor(X, "X")
        check_last_dim(x, d, "X", min_ndim=2)
        check_finite(x, "X")
        return x

    def moments(
        self, X: Tensor, observation_noise: bool | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Moment-matched mean and covariance of the returns at input means ``X``.

        Args:
            X: ``batch_shape x q x d`` input means (raw units).
            observation_noise: add the noise variance on the diagonal (None: the default
                given at construction).

        Returns:
            ``(mean, covariance, variance)``: ``batch_shape x q``, ``batch_shape x q x q``,
            ``batch_shape x q`` (float64, raw units).
        """
        x = self._validate_X(X, self.dim)
        noise = self.observation_noise if observation_noise is None else bool(observation_noise)
        stats = self._gp.gp_stats()
        d = self.dim
        batch, q = x.shape[:-2], x.shape[-2]
        cov = self._covariance_for(x)
        flat = x.reshape(-1, d)
        cov_flat = cov if cov.ndim == 2 else cov.reshape(-1, d, d)
        mean_w, cov_w = stats.whiten(flat, cov_flat)
        factors = self._shared_factors(stats, cov_w) if cov_w.ndim == 2 else None
        terms = moment_terms(stats, mean_w, cov_w, factors)
        if self.variance == "expectation":
            var = terms.variance_of_expectation
        else:
            var = terms.expected_variance + terms.variance_of_mean
        if noise:
            var = var + stats.noise
        nb = flat.shape[0] // q
        if q == 1:
            covm = var.reshape(nb, 1, 1)
        else:
            cw = cov_w if cov_w.ndim == 2 else cov_w.reshape(nb, q, d, d)
            cross = cross_covariance(stats, mean_w.reshape(nb, q, d), cw,
                                     terms.q.reshape(nb, q, -1))
            cross = 0.5 * (cross + cross.transpose(-2, -1))
            eye = torch.eye(q, dtype=cross.dtype, device=cross.device)
            covm = cross * (1.0 - eye) + torch.diag_embed(var.reshape(nb, q))
        ys2 = stats.y_std.square()
        mean = stats.y_mean + stats.y_std * terms.mean
        return (mean.reshape(*batch, q), (ys2 * covm).reshape(*batch, q, q),
                (ys2 * var).reshape(*batch, q))

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: PosteriorTransform | None = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        """Moment-matched posterior at input means ``X: batch_shape x q x d``.

        Returns:
            ``GPyTorchPosterior`` of a ``MultivariateNormal`` with mean ``batch_shape x q``
            (so ``posterior.mean`` is ``batch_shape x q x 1``), in ``X``'s dtype.
        """
        if output_indices not in (None, [0]):
            raise InputError(f"the model has one output; got output_indices={output_indices}.")
        if isinstance(observation_noise, Tensor):
            raise InputError(
                "observation_noise must be a bool for the uncertain-input model (the GP's "
                "homoscedastic noise is used); got a tensor."
            )
        noise = self.observation_noise or bool(observation_noise)
        return _to_posterior(*self.moments(X, noise)[:2], X.dtype, posterior_transform)


def _to_posterior(
    mean: Tensor, cov: Tensor, dtype: torch.dtype, posterior_transform: PosteriorTransform | None
) -> GPyTorchPosterior:
    mvn = MultivariateNormal(mean.to(dtype), cov.to(dtype))
    post = GPyTorchPosterior(distribution=mvn)
    if posterior_transform is not None:
        return posterior_transform(post)
    return post


class GraspTypeReturnModel(Model):
    r"""One BoTorch model over the candidates of all grasp types (the union for eq. 7).

    Rows of ``X`` are ``[g, mu_z]``: column 0 holds the grasp-type index (an integer-valued
    float, e.g. ``GraspType.POWER.value``), columns ``1..d`` the input mean of that grasp
    type's GP. Each row is answered by ``models[g]``; rows of different grasp types are
    independent (separate GPs), rows of the same type within one q-batch get the
    cross-covariances of :class:`UncertainInputModel`.

    Args:
        models: grasp-type index -> :class:`UncertainInputModel`; all must share ``d``.

    Example:
        >>> union = GraspTypeReturnModel({0: UncertainInputModel(gp0, s0),
        ...                               1: UncertainInputModel(gp1, s1)})
        >>> X = torch.cat([g.unsqueeze(-1).double(), mu_z], -1)  # N x (1 + d)
        >>> sel = hgrasp_torch.acquisition.select(UCB(union, beta=2.0), X)
    """

    _is_ensemble = False
    _is_fully_bayesian = False

    def __init__(self, models: Mapping[int, UncertainInputModel]) -> None:
        super().__init__()
        if not isinstance(models, Mapping) or len(models) == 0:
            raise InputError(
                "models must be a non-empty mapping grasp-type index -> UncertainInputModel."
            )
        dims = set()
        parsed: dict[int, UncertainInputModel] = {}
        for key, m in models.items():
            if not isinstance(m, UncertainInputModel):
                raise InputError(
                    f"models[{key!r}] must be an UncertainInputModel; got {type(m).__name__}."
                )
            parsed[int(key)] = m
            dims.add(m.dim)
        if len(dims) != 1:
            raise ShapeError(
                f"all grasp types must share the GP input dimension d; got {sorted(dims)}. "
                "Pad theta or s so that every type uses the same z layout."
            )
        self._models = dict(sorted(parsed.items()))
        self._d = dims.pop()

    @property
    def models(self) -> Mapping[int, UncertainInputModel]:
        return dict(self._models)

    @property
    def grasp_types(self) -> tuple[int, ...]:
        return tuple(self._models)

    @property
    def dim(self) -> int:
        """Width of a row of ``X``: ``1 + d``."""
        return 1 + self._d

    @property
    def num_outputs(self) -> int:
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size([])

    def _types(self, x: Tensor) -> Tensor:
        g = x[..., 0]
        gi = torch.round(g)
        known = torch.tensor(self.grasp_types, dtype=gi.dtype, device=gi.device)
        bad = ((g - gi).abs() > 1e-6) | ~torch.isin(gi, known)
        if bool(bad.any()):
            vals = sorted({float(v) for v in g[bad].reshape(-1)[:5].tolist()})
            raise InputError(
                f"column 0 of X must hold a grasp-type index in {list(self.grasp_types)}; got "
                f"{vals}. Rows are [g, mu_z...]."
            )
        return gi.long()

    def moments(
        self, X: Tensor, observation_noise: bool | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Mean ``batch x q``, covariance ``batch x q x q``, variance ``batch x q`` at ``X``."""
        x = as_float_tensor(X, "X")
        check_last_dim(x, self.dim, "X", min_ndim=2)
        check_finite(x, "X")
        g = self._types(x)
        batch, q = x.shape[:-2], x.shape[-2]
        flat = x.reshape(-1, self.dim)
        gf = g.reshape(-1)
        mean = flat.new_zeros(flat.shape[0], dtype=_DTYPE)
        var = flat.new_zeros(flat.shape[0], dtype=_DTYPE)
        for key, model in self._models.items():
            idx = (gf == key).nonzero().squeeze(-1)
            if idx.numel() == 0:
                continue
            m, _, v = model.moments(flat[idx, 1:].unsqueeze(-2), observation_noise)
            mean = mean.index_put((idx,), m.reshape(-1))
            var = var.index_put((idx,), v.reshape(-1))
        nb = flat.shape[0] // q
        if q == 1:
            cov = var.reshape(nb, 1, 1)
        else:
            xb = x.reshape(nb, q, self.dim)
            gb = g.reshape(nb, q)
            cov = torch.diag_embed(var.reshape(nb, q))
            eye = torch.eye(q, dtype=_DTYPE, device=x.device)
            for key, model in self._models.items():
                mask = (gb == key).to(_DTYPE)
                if not bool(mask.sum(-1).gt(1).any()):
                    continue
                _, c, _ = model.moments(xb[..., 1:], observation_noise)
                pair = mask.unsqueeze(-1) * mask.unsqueeze(-2) * (1.0 - eye)
                cov = cov + pair * c
        return mean.reshape(*batch, q), cov.reshape(*batch, q, q), var.reshape(*batch, q)

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: PosteriorTransform | None = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        """Moment-matched posterior at rows ``X: batch_shape x q x (1 + d)`` = ``[g, mu_z]``."""
        if output_indices not in (None, [0]):
            raise InputError(f"the model has one output; got output_indices={output_indices}.")
        if isinstance(observation_noise, Tensor):
            raise InputError("observation_noise must be a bool; got a tensor.")
        mean, cov, _ = self.moments(X, bool(observation_noise) or None)
        return _to_posterior(mean, cov, X.dtype, posterior_transform)
