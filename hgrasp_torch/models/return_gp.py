r"""The return model of one grasp type: an exact SE-kernel GP over z = [theta, s] (eq. 11-13).

:class:`ReturnGP` is a GPyTorch ``ExactGP`` and a BoTorch ``GPyTorchModel``: ``posterior(X)``
answers in raw units, so every BoTorch acquisition can use it directly, and
:meth:`ReturnGP.predict_uncertain` gives the moment-matched return under Gaussian input
uncertainty (eq. 14-19, see :mod:`hgrasp_torch.models.moment_matching`).

Kernel and likelihood
    ``ScaleKernel(RBFKernel)`` (eq. 12), one lengthscale (the paper's) or one per dimension
    (``ard=True``); a learned constant prior mean on standardised returns, or a zero prior
    mean in raw return units (``mean="zero"``); Gaussian noise with a floor. With
    ``priors=True`` (default) weak priors make the fit a MAP estimate that survives tiny and
    degenerate data sets (lengthscale ``LogNormal(sqrt(2) + log(d) / 2, sqrt(3))`` as in
    BoTorch's default, outputscale ``Gamma(2, 0.15)``, noise ``LogNormal(-4, 1)``);
    ``priors=False`` is the paper's plain maximum likelihood.

Normalisation, and why warm starts stay valid
    The GP works on normalised data: inputs are mapped to the unit cube of the training
    data (or of fixed ``input_bounds`` when given; a constant column gets scale 1) and
    returns are standardised (a constant return vector gets scale 1; with ``mean="zero"``
    they are divided by their spread but not shifted, so that zero stays zero). The
    statistics are
    recomputed from the data on every :meth:`ReturnGP.condition_on`, and the hyperparameters
    are *mapped* so that the model in raw units is unchanged by the renormalisation:
    lengthscale ``l' = l * scale_old / scale_new`` per dimension (for the isotropic kernel
    the geometric mean of the per-dimension ratios, exact when all ratios agree),
    outputscale and noise ``* (y_std_old / y_std_new)^2``, constant mean
    ``(c y_std_old + y_mean_old - y_mean_new) / y_std_new``. The previous optimum therefore
    stays (nearly) an optimum after one new point and a few L-BFGS iterations suffice.
    With fixed ``input_bounds`` only the output statistics move.

Fitting
    :meth:`ReturnGP.fit` minimises the negative log marginal likelihood per datum (plus
    priors) with SciPy's L-BFGS-B on the raw (unconstrained) GPyTorch parameters, warm from
    the current hyperparameters or cold from several starts; the engine is
    :mod:`hgrasp_torch.models.fit`. A bad fit never raises: it keeps the previous
    hyperparameters and says so in the returned :class:`~hgrasp_torch.models.fit.FitReport`
    (and :attr:`ReturnGP.fit_history`).

Growing data sets
    Up to ``full_refit_until`` points (500 by default: every run of a few hundred trials)
    each :meth:`ReturnGP.condition_on` refits the hyperparameters. Beyond it they are
    refitted when the data has grown by ``refit_growth`` (10 %) since the last fit; the
    points in between condition the GP exactly under the hyperparameters it has, and the
    factors moment matching needs (the Cholesky factor and inverse of the kernel matrix)
    are extended by the new rows in O(n^2) instead of refactorised in O(n^3). At 2,000
    points a new point then costs milliseconds instead of seconds, with predictions that
    differ from a model refitted every time by a small fraction of their standard deviation
    (``benchmarks/bench_gp_scale.py`` measures both).

Checkpoints
    :meth:`ReturnGP.checkpoint` returns a :class:`ReturnGPCheckpoint` (configuration,
    training data, state dict); its :meth:`~ReturnGPCheckpoint.as_dict` holds only tensors
    and plain Python values, so ``torch.load(..., weights_only=True)`` reads it back.

Example:
    >>> gp = ReturnGP(train_Z, train_R, ard=False)
    >>> report = gp.fit()
    >>> report = gp.condition_on(z_new.unsqueeze(0), r_new.view(1))  # warm refit
    >>> pred = gp.predict_uncertain(mu_z, sigma_z)  # pred.mean, pred.variance: n each
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from botorch.acquisition.objective import PosteriorTransform
from botorch.models.gpytorch import GPyTorchModel
from botorch.models.utils.assorted import gpt_posterior_settings
from botorch.posteriors.gpytorch import GPyTorchPosterior
from botorch.posteriors.posterior import Posterior
from gpytorch import settings as gpytorch_settings
from gpytorch.constraints import GreaterThan
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.likelihoods import GaussianLikelihood
from gpytorch.means import ConstantMean, ZeroMean
from gpytorch.models import ExactGP
from gpytorch.priors import GammaPrior, LogNormalPrior
from linear_operator.utils.errors import NotPSDError as LinearOperatorNotPSDError
from torch import Tensor

from hgrasp_torch.exceptions import ConfigError, InputError, ShapeError
from hgrasp_torch.models._checks import (
    as_float_tensor,
    check_covariance,
    check_finite,
    check_last_dim,
)
from hgrasp_torch.models.fit import (
    FitReport,
    cholesky_with_jitter,
    fit_hyperparameters,
    single_torch_thread,
)
from hgrasp_torch.models.moment_matching import (
    SEGPStats,
    UncertainMoments,
    UncertainPrediction,
    moment_match,
    moment_parts,
)
from hgrasp_torch.models.sparse import SparseFactors

__all__ = [
    "ReturnGP",
    "ReturnGPConfig",
    "ReturnGPCheckpoint",
    "GPHyperparameters",
]

_DTYPE = torch.float64
@dataclass(frozen=True)
class ReturnGPConfig:
    """Options of a :class:`ReturnGP` (see its docstring for their meaning).

    Attributes:
        ard: one lengthscale per input dimension instead of one shared (eq. 12).
        mean: ``"constant"``: a learned constant prior mean (returns standardised by their
            mean and spread); ``"zero"``: the prior mean is zero in raw return units (the
            returns are only scaled), so away from its data the model predicts a return of
            0, a failed grasp, as the paper's zero-mean GP (eq. 13) does.
        priors: weak MAP priors on lengthscale, outputscale and noise (False: plain ML).
        input_bounds: ``2 x d`` fixed normalisation bounds as nested lists, or None
            (normalise by the training data's range, recomputed on every refit).
        noise_floor: lower bound of the noise variance in standardised units.
        warm_maxiter: L-BFGS iterations of a warm refit.
        warm_ftol: relative loss reduction below which a warm refit stops (L-BFGS-B ftol).
        cold_maxiter: L-BFGS iterations of each cold restart.
        restarts: random restarts of a cold fit in addition to the default start.
        poor_fit_tol: a warm fit whose loss (per datum) exceeds the default start's loss by
            more than this triggers a cold fit.
        seed: seed of the restart generator.
        full_refit_until: up to this many training points every :meth:`ReturnGP.condition_on`
            refits the hyperparameters.
        refit_growth: beyond ``full_refit_until``, the hyperparameters are refitted once the
            data has grown by this fraction since the last fit; the points in between
            condition the GP under the hyperparameters it has (exact conditioning, factors
            extended in O(n^2)).
        inducing_points: above twice this many training points, moment matching
            (``gp_stats``) uses the sparse variational predictive on this many inducing
            inputs chosen among the training inputs (:mod:`hgrasp_torch.models.sparse`),
            ``O(m^2)`` a decision instead of ``O(n^2)``; ``None``: always exact. Below
            ``2 m`` the exact decision costs less than the sparse one's rebuilds at the
            refits (``benchmarks/RESULTS.md``). The hyperparameters and BoTorch's
            ``posterior`` stay the exact GP's.
    """

    ard: bool = False
    mean: Literal["constant", "zero"] = "constant"
    priors: bool = True
    input_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    noise_floor: float = 1e-6
    warm_maxiter: int = 40
    warm_ftol: float = 1e-5
    cold_maxiter: int = 300
    restarts: int = 3
    poor_fit_tol: float = 0.05
    seed: int = 0
    full_refit_until: int = 500
    refit_growth: float = 0.1
    inducing_points: int | None = None

    def __post_init__(self) -> None:
        if self.mean not in ("constant", "zero"):
            raise ConfigError(
                f"mean must be 'constant' or 'zero'; got {self.mean!r}."
            )
        for name in ("warm_maxiter", "cold_maxiter"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1; got {getattr(self, name)}.")
        if int(self.full_refit_until) < 1:
            raise ConfigError(f"full_refit_until must be >= 1; got {self.full_refit_until}.")
        if not (self.refit_growth > 0 and math.isfinite(self.refit_growth)):
            raise ConfigError(f"refit_growth must be a finite number > 0; got "
                              f"{self.refit_growth}.")
        if self.inducing_points is not None and int(self.inducing_points) < 2:
            raise ConfigError(f"inducing_points must be None or >= 2; got "
                              f"{self.inducing_points}.")
        if self.restarts < 0:
            raise ConfigError(f"restarts must be >= 0; got {self.restarts}.")
        if not (self.noise_floor > 0 and math.isfinite(self.noise_floor)):
            raise ConfigError(
                f"noise_floor must be a positive finite float; got {self.noise_floor}."
            )


@dataclass(frozen=True)
class GPHyperparameters:
    """Hyperparameters in raw (un-normalised) units.

    Attributes:
        lengthscale: ``d`` lengthscale per input dimension, raw input units.
        outputscale: kernel variance sigma_f^2, raw return units squared.
        noise: noise variance sigma_n^2, raw return units squared.
        mean_constant: prior mean, raw return units.
    """

    lengthscale: Tensor
    outputscale: float
    noise: float
    mean_constant: float


@dataclass(frozen=True)
class ReturnGPCheckpoint:
    """Everything needed to rebuild a :class:`ReturnGP` exactly.

    Attributes:
        config: the model's options.
        train_Z: ``n x d`` raw training inputs; train_R: ``n`` raw returns.
        state_dict: the module's state (hyperparameters and normalisation statistics).
        fitted: whether the model has been fitted at least once.
        n_at_fit: training points at the last hyperparameter fit (None: all of them, as
            in checkpoints written when every new point refitted).
    """

    config: ReturnGPConfig
    train_Z: Tensor
    train_R: Tensor
    state_dict: Mapping[str, Tensor]
    fitted: bool = False
    n_at_fit: int | None = None

    def as_dict(self) -> dict[str, Any]:
        """Plain tensors and Python values only (safe for ``torch.load(weights_only=True)``)."""
        return {
            "config": asdict(self.config),
            "train_Z": self.train_Z,
            "train_R": self.train_R,
            "state_dict": dict(self.state_dict),
            "fitted": self.fitted,
            "n_at_fit": self.n_at_fit,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ReturnGPCheckpoint:
        """Inverse of :meth:`as_dict`."""
        cfg = dict(data["config"])
        if cfg.get("input_bounds") is not None:
            cfg["input_bounds"] = tuple(tuple(float(v) for v in row) for row in cfg["input_bounds"])
        return cls(
            config=ReturnGPConfig(**cfg),
            train_Z=data["train_Z"],
            train_R=data["train_R"],
            state_dict=data["state_dict"],
            fitted=bool(data.get("fitted", False)),
            n_at_fit=None if data.get("n_at_fit") is None else int(data["n_at_fit"]),
        )


@dataclass
class _Normalisation:
    offset: Tensor  # d
    scale: Tensor  # d
    y_mean: Tensor  # ()
    y_std: Tensor  # ()
    extra: dict = field(default_factory=dict)


#: Largest return magnitude a ReturnGP accepts: its predictive variances are in squared
#: return units, and float64 overflows above about 1.8e308.
MAX_ABS_RETURN = 1e150


class _Factors(NamedTuple):
    """Cholesky factor and inverse of the noisy kernel matrix, for one hyperparameter
    vector ``vec``; ``extended``: grown by rows since it was computed in full."""

    vec: Tensor
    chol: Tensor
    kinv: Tensor
    jitter: float
    extended: bool = False


def _check_train_data(train_Z: object, train_R: object) -> tuple[Tensor, Tensor]:
    z = as_float_tensor(train_Z, "train_Z")
    r = as_float_tensor(train_R, "train_R")
    if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 1:
        raise ShapeError(
            f"train_Z must have shape n x d with n >= 1 and d >= 1; got {tuple(z.shape)}. "
            "Stack the inputs z = [theta, s] row-wise."
        )
    if r.ndim == 2 and r.shape[-1] == 1:
        r = r.squeeze(-1)
    if r.ndim != 1 or r.shape[0] != z.shape[0]:
        raise ShapeError(
            f"train_R must have shape n (or n x 1) with n = {z.shape[0]} matching train_Z; "
            f"got {tuple(r.shape)}."
        )
    check_finite(z, "train_Z")
    check_finite(r, "train_R")
    big = float(r.abs().max()) if r.numel() else 0.0
    if big > MAX_ABS_RETURN:
        raise InputError(
            f"train_R holds a return of magnitude {big:.3g}; the model's variances are squares "
            f"of returns and must stay finite in float64, so returns must be at most "
            f"{MAX_ABS_RETURN:.0e} in magnitude. Rescale them (e.g. divide by their maximum).")
    return z.detach().to(_DTYPE).clone(), r.detach().to(_DTYPE).clone()


class ReturnGP(ExactGP, GPyTorchModel):
    r"""Exact GP return model ``R ~ GP(m0, k_SE)`` of one grasp type (eq. 11-13).

    ``posterior(X)`` for ``X: batch_shape x q x d`` (raw units) returns a
    ``GPyTorchPosterior`` over the latent return in raw units (``observation_noise=True``
    adds the noise). See the module docstring for normalisation, fitting and robustness.

    Args:
        train_Z: ``n x d`` training inputs ``z = [theta, s]`` (raw units).
        train_R: ``n`` (or ``n x 1``) observed returns.
        ard: one lengthscale per dimension (default: one shared, as in eq. 12).
        mean: ``"constant"`` or ``"zero"`` prior mean.
        priors: weak MAP priors (default) or plain maximum likelihood.
        input_bounds: ``2 x d`` fixed normalisation bounds (lower row, upper row), or None to
            normalise by the training data's range.
        config: a full :class:`ReturnGPConfig`; overrides the keyword options above.
        **options: further :class:`ReturnGPConfig` fields (``warm_maxiter``, ``restarts``,
            ``noise_floor``, ``poor_fit_tol``, ``seed``, ``cold_maxiter``).

    Raises:
        ShapeError, NonFiniteError, InputError: bad training data.
        ConfigError: unknown or invalid options.
    """

    _num_outputs = 1

    def __init__(
        self,
        train_Z: Tensor,
        train_R: Tensor,
        ard: bool = False,
        *,
        mean: Literal["constant", "zero"] = "constant",
        priors: bool = True,
        input_bounds: Tensor | None = None,
        config: ReturnGPConfig | None = None,
        **options: Any,
    ) -> None:
        z, r = _check_train_data(train_Z, train_R)
        d = z.shape[1]
        if config is None:
            bounds = None
            if input_bounds is not None:
                b = as_float_tensor(input_bounds, "input_bounds").to(_DTYPE)
                if b.shape != (2, d):
                    raise ShapeError(
                        f"input_bounds must have shape 2 x {d} (lower row, upper row); got "
                        f"{tuple(b.shape)}."
                    )
                check_finite(b, "input_bounds")
                if bool((b[1] <= b[0]).any()):
                    raise InputError(
                        "input_bounds must have upper > lower in every dimension; got "
                        f"widths {(b[1] - b[0]).tolist()}."
                    )
                bounds = (tuple(b[0].tolist()), tuple(b[1].tolist()))
            known = set(ReturnGPConfig.__dataclass_fields__)
            unknown = set(options) - known
            if unknown:
                raise ConfigError(
                    f"unknown ReturnGP option(s) {sorted(unknown)}; expected some of "
                    f"{sorted(known - {'ard', 'mean', 'priors', 'input_bounds'})}."
                )
            config = ReturnGPConfig(ard=bool(ard), mean=mean, priors=bool(priors),
                                    input_bounds=bounds, **options)
        elif options:
            raise ConfigError(
                "pass either config= or keyword options, not both; got config and "
                f"{sorted(options)}."
            )
        if config.input_bounds is not None and len(config.input_bounds[0]) != d:
            raise ShapeError(
                f"config.input_bounds has {len(config.input_bounds[0])} columns; train_Z has "
                f"d = {d}."
            )
        self.config = config
        norm = self._normalisation_for(z, r)
        likelihood = GaussianLikelihood(
            noise_prior=LogNormalPrior(-4.0, 1.0) if config.priors else None,
            noise_constraint=GreaterThan(config.noise_floor),
        )
        super().__init__((z - norm.offset) / norm.scale, (r - norm.y_mean) / norm.y_std,
                         likelihood)
        self.mean_module = ConstantMean() if config.mean == "constant" else ZeroMean()
        ls_prior = (LogNormalPrior(math.sqrt(2.0) + 0.5 * math.log(d), math.sqrt(3.0))
                    if config.priors else None)
        self.covar_module = ScaleKernel(
            RBFKernel(ard_num_dims=d if config.ard else None, lengthscale_prior=ls_prior,
                      lengthscale_constraint=GreaterThan(1e-4)),
            outputscale_prior=GammaPrior(2.0, 0.15) if config.priors else None,
            outputscale_constraint=GreaterThan(1e-6),
        )
        self.register_buffer("train_Z_raw", z)
        self.register_buffer("train_R_raw", r)
        self.register_buffer("x_offset", norm.offset)
        self.register_buffer("x_scale", norm.scale)
        self.register_buffer("y_mean", norm.y_mean)
        self.register_buffer("y_std", norm.y_std)
        self.fit_history: list[FitReport] = []
        self._fitted = False
        self._stats_key: Tensor | None = None
        self._stats_cache: SEGPStats | None = None
        self._factors: _Factors | None = None
        self._sparse: SparseFactors | None = None
        self._n_at_fit = int(z.shape[0])
        self._ls0: float | None = None
        self._restart_gen = torch.Generator().manual_seed(int(config.seed))
        self.to(_DTYPE)
        self.set_raw_vector(self.default_start())

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> ReturnGP:
        """Honours device moves and casts to float64, ignores casts to any other float dtype.

        BoTorch acquisitions call ``self.to(X)`` on their model; a float32 ``X`` would
        otherwise round the GP's data and hyperparameters to float32 for good.
        """

        def keep_dtype(t: Tensor) -> Tensor:
            out = fn(t)
            if t.is_floating_point() and out.dtype not in (t.dtype, _DTYPE):
                return t.to(device=out.device, dtype=_DTYPE)
            return out

        return super()._apply(keep_dtype, *args, **kwargs)

    # ------------------------------------------------------------------ basic properties
    @property
    def dim(self) -> int:
        """Input dimension d."""
        return int(self.train_Z_raw.shape[-1])

    @property
    def n_train(self) -> int:
        return int(self.train_Z_raw.shape[0])

    @property
    def train_Z(self) -> Tensor:
        """``n x d`` raw training inputs (a copy)."""
        return self.train_Z_raw.clone()

    @property
    def train_R(self) -> Tensor:
        """``n`` raw training returns (a copy)."""
        return self.train_R_raw.clone()

    @property
    def fitted(self) -> bool:
        return self._fitted

    @property
    def last_fit(self) -> FitReport | None:
        return self.fit_history[-1] if self.fit_history else None

    @property
    def hyperparameters(self) -> GPHyperparameters:
        """Current hyperparameters in raw units."""
        with torch.no_grad():
            ls = self.covar_module.base_kernel.lengthscale.reshape(-1).to(_DTYPE)
            ls = ls.expand(self.dim) * self.x_scale
            ys2 = float(self.y_std.square())
            c = float(self.normalised_constant()) * float(self.y_std) + float(self.y_mean)
            return GPHyperparameters(
                lengthscale=ls.clone(),
                outputscale=float(self.covar_module.outputscale) * ys2,
                noise=float(self.likelihood.noise.reshape(-1)[0]) * ys2,
                mean_constant=c,
            )

    def forward(self, x: Tensor) -> MultivariateNormal:
        """Prior over latent f at normalised inputs ``x: batch x n x d`` (used by GPyTorch)."""
        return MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def transform_inputs(self, X: Tensor, input_transform: Any = None) -> Tensor:
        """Maps raw inputs ``... x d`` to the GP's normalised input space."""
        return (X - self.x_offset) / self.x_scale

    # ------------------------------------------------------------------ normalisation
    def _normalisation_for(self, z: Tensor, r: Tensor) -> _Normalisation:
        cfg = self.config
        if cfg.input_bounds is not None:
            lo = torch.tensor(cfg.input_bounds[0], dtype=_DTYPE)
            scale = torch.tensor(cfg.input_bounds[1], dtype=_DTYPE) - lo
        else:
            lo = z.min(0).values
            rng = z.max(0).values - lo
            tiny = 1e-12 * lo.abs().clamp_min(1.0)
            scale = torch.where(rng > tiny, rng, torch.ones_like(rng))
        # a zero prior mean is zero in raw return units: the returns are scaled, not shifted
        y_mean = r.mean() if cfg.mean == "constant" else torch.zeros((), dtype=_DTYPE)
        y_std = r.std(unbiased=False) if r.numel() > 1 else torch.zeros((), dtype=_DTYPE)
        if not bool(y_std > 1e-9 * max(1.0, float(y_mean.abs()))):
            y_std = torch.ones((), dtype=_DTYPE)
        return _Normalisation(lo, scale, y_mean, y_std)

    def normalised_constant(self) -> Tensor:
        """The prior mean in standardised units (0 for the zero mean)."""
        if isinstance(self.mean_module, ConstantMean):
            return self.mean_module.constant.reshape(())
        return torch.zeros((), dtype=_DTYPE)

    def _renormalise(self, norm: _Normalisation) -> None:
        """Installs new normalisation statistics and maps hyperparameters (raw model kept)."""
        with torch.no_grad():
            ratio = self.x_scale / norm.scale  # old / new
            kern = self.covar_module.base_kernel
            ls = kern.lengthscale.detach().clone()
            if self.config.ard:
                ls = ls * ratio.reshape(ls.shape)
            else:
                ls = ls * torch.exp(torch.log(ratio).mean())
            s2 = float((self.y_std / norm.y_std).square())
            os_ = self.covar_module.outputscale.detach() * s2
            noise = self.likelihood.noise.detach() * s2
            c_new = ((self.normalised_constant() * self.y_std + self.y_mean - norm.y_mean)
                     / norm.y_std)
            kern.lengthscale = ls.clamp_min(1.0001e-4)
            self.covar_module.outputscale = os_.clamp_min(1.0001e-6)
            self.likelihood.noise = noise.clamp_min(self.config.noise_floor * 1.0001)
            if isinstance(self.mean_module, ConstantMean):
                self.mean_module.constant = c_new.reshape(self.mean_module.constant.shape)
            self.x_offset.copy_(norm.offset)
            self.x_scale.copy_(norm.scale)
            self.y_mean.copy_(norm.y_mean)
            self.y_std.copy_(norm.y_std)

    # ------------------------------------------------------------------ parameter vector
    def raw_parameters(self) -> list[torch.nn.Parameter]:
        """The raw (unconstrained) GPyTorch parameters a fit optimises, in name order."""
        return [p for _, p in sorted(self.named_parameters(), key=lambda kv: kv[0])]

    def raw_vector(self) -> np.ndarray:
        """:meth:`raw_parameters` as one vector."""
        return torch.cat([p.detach().reshape(-1) for p in self.raw_parameters()]).cpu().numpy()

    def set_raw_vector(self, vec: np.ndarray | Tensor) -> None:
        """Sets :meth:`raw_parameters` from one vector (and drops the cached factors)."""
        v = torch.as_tensor(vec, dtype=_DTYPE)
        i = 0
        with torch.no_grad():
            for p in self.raw_parameters():
                k = p.numel()
                p.copy_(v[i:i + k].reshape(p.shape).to(p))
                i += k
        self._clear_cache()

    def _set_natural(self, lengthscale: Tensor, outputscale: float, noise: float,
                     constant: float) -> None:
        with torch.no_grad():
            kern = self.covar_module.base_kernel
            kern.lengthscale = lengthscale.reshape(kern.lengthscale.shape).clamp_min(1.0001e-4)
            self.covar_module.outputscale = torch.tensor(max(outputscale, 1.0001e-6), dtype=_DTYPE)
            self.likelihood.noise = torch.tensor(
                [max(noise, self.config.noise_floor * 1.0001)], dtype=_DTYPE)
            if isinstance(self.mean_module, ConstantMean):
                self.mean_module.constant = torch.tensor(constant, dtype=_DTYPE).reshape(
                    self.mean_module.constant.shape)

    def _median_lengthscale(self) -> float:
        x = self.train_inputs[0]
        n = x.shape[0]
        if n < 2:
            return 0.5 * math.sqrt(self.dim)
        if n > 300:
            x = x[torch.linspace(0, n - 1, 300).long()]
        dist = torch.cdist(x, x)
        vals = dist[torch.triu(torch.ones_like(dist, dtype=torch.bool), diagonal=1)]
        vals = vals[vals > 0]
        if vals.numel() == 0:
            return 0.5 * math.sqrt(self.dim)
        return float(vals.median().clamp(0.05, 10.0 * math.sqrt(self.dim)))

    def default_start(self, refresh: bool = False) -> np.ndarray:
        """A fit's default start as a raw vector: median-heuristic lengthscale, unit
        outputscale, noise 1e-2 (the median cached between cold fits, ``refresh`` recomputes
        it: a warm refit's sanity check must stay cheap)."""
        saved = self.raw_vector()
        if refresh or self._ls0 is None:
            self._ls0 = self._median_lengthscale()
        ls = torch.full((self.dim if self.config.ard else 1,), self._ls0, dtype=_DTYPE)
        self._set_natural(ls, 1.0, 1e-2, 0.0)
        out = self.raw_vector()
        self.set_raw_vector(saved)
        return out

    def random_start(self) -> np.ndarray:
        """A cold fit's random start as a raw vector, drawn from :attr:`restart_generator`."""
        g = self._restart_gen
        saved = self.raw_vector()
        k = self.dim if self.config.ard else 1
        ls = self._median_lengthscale() * torch.exp(
            torch.rand(k, generator=g, dtype=_DTYPE) * 3.0 - 1.5)
        noise = 10.0 ** float(torch.rand((), generator=g, dtype=_DTYPE) * 3.5 - 4.0)
        os_ = 10.0 ** float(torch.rand((), generator=g, dtype=_DTYPE) - 0.5)
        self._set_natural(ls, os_, noise, 0.0)
        out = self.raw_vector()
        self.set_raw_vector(saved)
        return out

    @property
    def restart_generator(self) -> torch.Generator:
        """The generator of cold fits' random starts (its state is part of a checkpoint of
        the learner)."""
        return self._restart_gen

    # ------------------------------------------------------------------ kernel matrix
    def noisy_kernel_matrix(self) -> Tensor:
        """``n x n`` noisy kernel matrix ``K + s2 I`` in normalised units (differentiable)."""
        x = self.train_inputs[0]
        ls = self.covar_module.base_kernel.lengthscale.reshape(1, -1)
        xs = (x - x.mean(0, keepdim=True)) / ls
        sq = xs.square().sum(-1)
        dist = (sq.unsqueeze(-1) + sq.unsqueeze(-2) - 2.0 * xs @ xs.transpose(-2, -1))
        n = x.shape[0]
        eye = torch.eye(n, dtype=x.dtype)
        dist = dist.clamp_min(0.0) * (1.0 - eye)
        k = self.covar_module.outputscale * torch.exp(-0.5 * dist)
        return k + self.likelihood.noise.reshape(()) * eye

    # ------------------------------------------------------------------ fitting
    def fit(self, mode: Literal["auto", "warm", "cold"] = "auto") -> FitReport:
        """Maximises the marginal likelihood (MAP with priors); never raises on failure.

        Args:
            mode: ``"warm"`` starts from the current hyperparameters (falling back to a cold
                fit if the warm one fails or is poor), ``"cold"`` runs the default start plus
                ``restarts`` random ones, ``"auto"`` is cold for the first fit, else warm.

        Returns:
            A :class:`FitReport` (also appended to :attr:`fit_history`).
        """
        if mode not in ("auto", "warm", "cold"):
            raise ConfigError(f"mode must be 'auto', 'warm' or 'cold'; got {mode!r}.")
        if mode == "auto":
            mode = "warm" if self._fitted else "cold"
        self._n_at_fit = self.n_train
        with single_torch_thread():
            report = fit_hyperparameters(self, mode)
        if report.success:
            self._fitted = True
        self._clear_cache()
        self.fit_history.append(report)
        return report

    def condition_on(self, Z: Tensor, R: Tensor, refit: bool = True) -> FitReport | None:
        """Adds observations and (by default) refits warm from the current hyperparameters.

        Args:
            Z: ``m x d`` (or ``d``) new inputs, raw units.
            R: ``m`` (or scalar) new returns.
            refit: False keeps hyperparameters *and* normalisation (exact conditioning).

        Returns:
            The :class:`FitReport` of the refit, or None when ``refit=False``.
        """
        z = as_float_tensor(Z, "Z")
        r = as_float_tensor(R, "R")
        if z.ndim == 1:
            z = z.unsqueeze(0)
        r = r.reshape(-1) if r.ndim <= 1 or (r.ndim == 2 and r.shape[-1] == 1) else r
        check_last_dim(z, self.dim, "Z", min_ndim=2)
        z, r = _check_train_data(z, r)
        zz = torch.cat([self.train_Z_raw, z])
        rr = torch.cat([self.train_R_raw, r])
        if refit and not self.refit_due(len(zz)):
            # between scheduled refits: exact conditioning, factors extended
            self._install_data(zz, rr, appended=True)
            return None
        if refit:
            self._renormalise(self._normalisation_for(zz, rr))
        self._install_data(zz, rr)
        if not refit:
            return None
        return self.fit("warm" if self._fitted else "cold")

    def refit_due(self, n: int) -> bool:
        """Whether :meth:`condition_on` refits the hyperparameters when the data reaches
        ``n`` points: always up to ``full_refit_until``, then once it has grown by
        ``refit_growth`` since the last fit."""
        cfg = self.config
        return (not self._fitted or n <= cfg.full_refit_until
                or n >= (1.0 + cfg.refit_growth) * self._n_at_fit)

    def _install_data(self, z: Tensor, r: Tensor, appended: bool = False) -> None:
        """Sets the training data; ``appended``: rows were only added at the end, with
        hyperparameters and normalisation unchanged, so the kernel factors can be extended."""
        self.train_Z_raw = z
        self.train_R_raw = r
        self.set_train_data(((z - self.x_offset) / self.x_scale,),
                            (r - self.y_mean) / self.y_std, strict=False)
        factors = self._factors if appended else None
        self._clear_cache()
        self._factors = factors

    def _clear_cache(self) -> None:
        self.prediction_strategy = None
        self._stats_key = None
        self._stats_cache = None
        self._factors = None

    # ------------------------------------------------------------------ prediction
    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: PosteriorTransform | None = None,
        **kwargs: Any,
    ) -> Posterior:
        """Posterior of the return at certain inputs, raw units.

        Args:
            X: ``batch_shape x q x d`` inputs (raw units).
            output_indices: must be None or ``[0]`` (single output).
            observation_noise: add the (homoscedastic) noise variance.
            posterior_transform: optional BoTorch posterior transform.

        Returns:
            ``GPyTorchPosterior`` with mean ``batch_shape x q x 1``.
        """
        if output_indices not in (None, [0]):
            raise InputError(f"ReturnGP has one output; got output_indices={output_indices}.")
        x = as_float_tensor(X, "X")
        check_last_dim(x, self.dim, "X", min_ndim=2)
        check_finite(x, "X")
        if isinstance(observation_noise, Tensor):
            raise InputError(
                "ReturnGP has a homoscedastic noise model: pass observation_noise=True/False, "
                "not a tensor of noise levels."
            )
        self.eval()
        xn = self.transform_inputs(x.to(_DTYPE))
        try:
            mvn = self._predict(xn, bool(observation_noise))
        except LinearOperatorNotPSDError:
            # GPyTorch's own jitter ladder failed: retry with a larger one.
            self._clear_cache()
            with gpytorch_settings.cholesky_jitter(double_value=1e-6), \
                    gpytorch_settings.cholesky_max_tries(8):
                mvn = self._predict(xn, bool(observation_noise))
        ys = self.y_std
        mean = mvn.mean * ys + self.y_mean
        cov = mvn.lazy_covariance_matrix * ys.square()
        if x.dtype != _DTYPE:
            mvn = MultivariateNormal(mean.to(x.dtype), cov.to_dense().to(x.dtype))
        else:
            mvn = MultivariateNormal(mean, cov)
        post = GPyTorchPosterior(distribution=mvn)
        if posterior_transform is not None:
            return posterior_transform(post)
        return post

    def _predict(self, xn: Tensor, observation_noise: bool) -> MultivariateNormal:
        with gpt_posterior_settings():
            mvn = self(xn)
            if observation_noise:
                mvn = self.likelihood(mvn, xn)
        return mvn

    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> ReturnGP:
        """BoTorch fantasy conditioning: a copy with the data added, no refit (raw units).

        Args:
            X: ``m x d`` inputs; Y: ``m x 1`` or ``m`` returns (non-batched only).
        """
        if X.ndim > 2 or (Y.ndim > 2):
            raise ShapeError(
                "ReturnGP.condition_on_observations supports non-batched X (m x d) and Y "
                f"(m x 1); got X {tuple(X.shape)}, Y {tuple(Y.shape)}."
            )
        new = copy.deepcopy(self)
        new.condition_on(X, Y.reshape(-1), refit=False)
        return new

    def gp_stats(self) -> SEGPStats:
        """Detached float64 statistics for moment matching (cached per hyperparameters/data)."""
        key = torch.cat([torch.as_tensor(self.raw_vector(), dtype=_DTYPE),
                         torch.tensor([float(self.n_train)], dtype=_DTYPE)])
        if self._stats_cache is not None and self._stats_key is not None and torch.equal(
                key, self._stats_key):
            return self._stats_cache
        m_ind = self.config.inducing_points
        if m_ind is not None and self.n_train > 2 * int(m_ind):
            stats = self._sparse_stats(key[:-1], int(m_ind))
            self._stats_key, self._stats_cache = key, stats
            return stats
        with torch.no_grad():
            factors = self._extended_factors(key[:-1])
            if factors is None:
                a_mat = self.noisy_kernel_matrix().to(_DTYPE)
                chol, jit = cholesky_with_jitter(a_mat)
                factors = _Factors(key[:-1].clone(), chol, torch.cholesky_inverse(chol), jit)
            self._factors = factors
            chol, kinv, jit = factors.chol, factors.kinv, factors.jitter
            c = self.normalised_constant().to(_DTYPE)
            beta = kinv @ (self.train_targets - c) if factors.extended else torch.cholesky_solve(
                (self.train_targets - c).unsqueeze(-1), chol).squeeze(-1)
            stats = self._stats_on(self.train_Z_raw, beta, kinv, c,
                                   self.likelihood.noise.detach().reshape(()) + jit)
        self._stats_key, self._stats_cache = key, stats
        return stats

    def _sparse_stats(self, vec: Tensor, m: int) -> SEGPStats:
        """The moment-matching statistics of the sparse predictive on ``m`` inducing
        inputs (:mod:`hgrasp_torch.models.sparse`): its data sums are extended by the
        points added since, under the same hyperparameters and normalisation, else
        rebuilt (inducing inputs chosen again)."""
        with torch.no_grad():
            ls = self.covar_module.base_kernel.lengthscale.reshape(-1).to(_DTYPE).expand(
                self.dim)
            c = self.normalised_constant().to(_DTYPE).detach().reshape(())
            outputscale = self.covar_module.outputscale.detach().to(_DTYPE).reshape(())
            noise = self.likelihood.noise.detach().to(_DTYPE).reshape(())
            w = self.train_inputs[0].to(_DTYPE) / ls  # whitened (normalised units)
            resid = self.train_targets.to(_DTYPE) - c
            key = torch.cat([vec, self.x_offset.reshape(-1), self.x_scale.reshape(-1),
                             self.y_mean.reshape(-1), self.y_std.reshape(-1), c.reshape(-1),
                             torch.tensor([float(m)], dtype=_DTYPE)])
            f = self._sparse
            if (f is None or f.key.shape != key.shape or not torch.equal(f.key, key)
                    or f.n > w.shape[0]):
                f = SparseFactors.build(key, w, resid, outputscale, noise, m)
            else:
                f.extend(w, resid)
            self._sparse = f
            return self._stats_on(self.train_Z_raw[f.z_index], *f.predictive(), c, noise)

    def _stats_on(self, z_raw: Tensor, beta: Tensor, kinv: Tensor, c: Tensor,
                  noise: Tensor) -> SEGPStats:
        """Moment-matching statistics of a predictive ``c + k(z, Z) beta``, variance
        ``sigma_f^2 - k(z, Z) kinv k(Z, z)``, on the raw inputs ``Z = z_raw`` (the training
        inputs, or the sparse predictive's inducing inputs), whitened by the lengthscales."""
        ls = self.covar_module.base_kernel.lengthscale.detach().reshape(-1).to(_DTYPE)
        a = self.x_scale * ls.expand(self.dim)
        center = self.train_Z_raw.mean(0)
        return SEGPStats(
            train_w=(z_raw - center) / a, center=center, a=a, beta=beta, kinv=kinv,
            outputscale=self.covar_module.outputscale.detach().to(_DTYPE).reshape(()),
            constant=c.detach().reshape(()), noise=noise.to(_DTYPE),
            y_mean=self.y_mean.detach().clone(), y_std=self.y_std.detach().clone(),
        )

    def _extended_factors(self, vec: Tensor) -> _Factors | None:
        """The factors of the previous (smaller) training set extended by the rows appended
        since, when the hyperparameters are the same; None when they must be recomputed.

        With ``K = [[A, b], [b^T, c]]`` (noise and the factor's jitter on the diagonal):
        ``L = [[L_A, 0], [(L_A^-1 b)^T, chol(S)]]`` and ``K^-1 = [[A^-1 + u S^-1 u^T,
        -u S^-1], [-S^-1 u^T, S^-1]]`` with ``u = A^-1 b``, ``S = c - b^T u``.
        """
        f = self._factors
        n = self.n_train
        if f is None or not torch.equal(f.vec, vec) or f.chol.shape[0] >= n:
            return None
        m0 = f.chol.shape[0]
        x = self.train_inputs[0].to(_DTYPE)
        ls = self.covar_module.base_kernel.lengthscale.reshape(1, -1).to(_DTYPE)
        xs = (x - x.mean(0, keepdim=True)) / ls
        os2 = self.covar_module.outputscale.detach().to(_DTYPE).reshape(())
        noise = self.likelihood.noise.detach().to(_DTYPE).reshape(())
        old, new = xs[:m0], xs[m0:]
        b = os2 * torch.exp(-0.5 * torch.cdist(old, new).square())
        c = os2 * torch.exp(-0.5 * torch.cdist(new, new).square())
        c = c + (noise + f.jitter) * torch.eye(n - m0, dtype=_DTYPE)
        l21 = torch.linalg.solve_triangular(f.chol, b, upper=False).transpose(-2, -1)
        s_mat = c - l21 @ l21.transpose(-2, -1)
        l22, info = torch.linalg.cholesky_ex(s_mat)
        if int(info) != 0 or not bool(torch.isfinite(l22).all()):
            return None  # lost positive definiteness in the update: refactorise
        u = f.kinv @ b
        s_inv = torch.cholesky_inverse(l22)
        us = u @ s_inv
        kinv = torch.empty(n, n, dtype=_DTYPE)
        kinv[:m0, :m0] = f.kinv + us @ u.transpose(-2, -1)
        kinv[:m0, m0:] = -us
        kinv[m0:, :m0] = -us.transpose(-2, -1)
        kinv[m0:, m0:] = s_inv
        chol = torch.zeros(n, n, dtype=_DTYPE)
        chol[:m0, :m0] = f.chol
        chol[m0:, :m0] = l21
        chol[m0:, m0:] = l22
        return _Factors(f.vec, chol, kinv, f.jitter, extended=True)

    def predict_uncertain(
        self, mean: Tensor, cov: Tensor, noisy: bool = False
    ) -> UncertainPrediction:
        """Moment-matched return under ``z ~ N(mean, cov)`` (eq. 14-19).

        Args:
            mean: ``n x d`` input means (raw units); any leading batch shape is allowed.
            cov: ``d x d`` covariance shared by all inputs (the common case: one grasp
                type's policy covariance embedded as ``blockdiag(Sigma_theta, 0)``), or
                ``n x d x d`` (broadcastable to ``mean``'s batch shape). Singular is fine.
            noisy: False (default) gives the variance of the latent return, True adds the
                observation noise (variance of one observed return).

        Returns:
            :class:`UncertainPrediction` with ``mean`` and ``variance`` of shape ``n`` (the
            batch shape of ``mean``), in ``mean``'s dtype; differentiable in both inputs.

        Raises:
            ShapeError, NonFiniteError, InputError: malformed inputs.
            NotPSDError: ``cov`` is not symmetric positive semi-definite.
        """
        m, m2, s2 = self._uncertain_inputs(mean, cov)
        pred = moment_match(self.gp_stats(), m2, s2, noisy=noisy)
        batch = m.shape[:-1]
        return UncertainPrediction(pred.mean.reshape(batch).to(m.dtype),
                                   pred.variance.reshape(batch).to(m.dtype))

    def predict_uncertain_parts(self, mean: Tensor, cov: Tensor) -> UncertainMoments:
        """:meth:`predict_uncertain` (latent return) with the variance split into
        ``E_z[v(z)]``, ``Var_z[m(z)]`` and ``Var_f[E_z f(z)]`` (:class:`UncertainMoments`).

        Args:
            mean: ``n x d`` input means (raw units); cov: ``d x d`` or ``n x d x d``.

        Returns:
            :class:`UncertainMoments` of shape ``n`` each, in ``mean``'s dtype.
        """
        m, m2, s2 = self._uncertain_inputs(mean, cov)
        parts = moment_parts(self.gp_stats(), m2, s2)
        return UncertainMoments(*(t.reshape(m.shape[:-1]).to(m.dtype) for t in parts))

    def _uncertain_inputs(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Validated ``(mean, mean as c x d, cov as d x d or c x d x d)`` for moment matching.

        Raises:
            ShapeError, NonFiniteError, InputError, NotPSDError: as :meth:`predict_uncertain`.
        """
        m = as_float_tensor(mean, "mean")
        s = as_float_tensor(cov, "cov")
        d = self.dim
        check_last_dim(m, d, "mean", min_ndim=1)
        check_finite(m, "mean")
        s = check_covariance(s, d, "cov")
        batch = m.shape[:-1]
        if s.ndim == 2:
            return m, m.reshape(-1, d), s
        try:
            return m, m.reshape(-1, d), s.expand(*batch, d, d).reshape(-1, d, d)
        except RuntimeError as exc:
            raise ShapeError(
                f"cov of shape {tuple(s.shape)} does not broadcast to the batch shape "
                f"{tuple(batch)} of mean; pass d x d or {tuple(batch)} x d x d."
            ) from exc

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> ReturnGPCheckpoint:
        """A :class:`ReturnGPCheckpoint` from which :meth:`from_checkpoint` rebuilds this model."""
        return ReturnGPCheckpoint(
            config=self.config,
            train_Z=self.train_Z_raw.detach().clone(),
            train_R=self.train_R_raw.detach().clone(),
            state_dict={k: v.detach().clone() for k, v in self.state_dict().items()},
            fitted=self._fitted,
            n_at_fit=self._n_at_fit,
        )

    @classmethod
    def from_checkpoint(cls, ckpt: ReturnGPCheckpoint | Mapping[str, Any]) -> ReturnGP:
        """Rebuilds a model exactly (no refit) from :meth:`checkpoint` or its ``as_dict()``."""
        if not isinstance(ckpt, ReturnGPCheckpoint):
            ckpt = ReturnGPCheckpoint.from_dict(ckpt)
        gp = cls(ckpt.train_Z, ckpt.train_R, config=ckpt.config)
        gp.load_state_dict(dict(ckpt.state_dict))
        gp._install_data(gp.train_Z_raw.clone(), gp.train_R_raw.clone())
        gp._fitted = ckpt.fitted
        gp._n_at_fit = gp.n_train if ckpt.n_at_fit is None else int(ckpt.n_at_fit)
        return gp
