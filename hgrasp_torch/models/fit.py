r"""Fitting a :class:`~hgrasp_torch.models.return_gp.ReturnGP`'s hyperparameters.

The model (:mod:`.return_gp`) holds the GP, its normalisation and its predictions; this
module finds its hyperparameters, as BoTorch keeps ``fit`` apart from its models.
:meth:`ReturnGP.fit <hgrasp_torch.models.return_gp.ReturnGP.fit>` calls
:func:`fit_hyperparameters`.

Objective
    :class:`NegativeMLL`: the negative log marginal likelihood per datum (plus the log
    priors), the same number GPyTorch's ``ExactMarginalLogLikelihood`` computes, written
    out with one Cholesky factor so that an evaluation costs about a millisecond at
    ``n = 400``. Its gradient with respect to the raw (unconstrained) GPyTorch parameters
    is analytic in the kernel matrix; for the model the class builds, the constraint
    transforms and priors are in closed form too (:func:`closed_form_spec`).

Optimisation
    :func:`optimize`: SciPy's L-BFGS-B from one start, keeping the best point it
    evaluated. :func:`fit_hyperparameters`: a warm fit starts from the current
    hyperparameters (``warm_maxiter`` iterations); it is accepted unless it failed or its
    loss is worse than the loss at the default initialisation by more than
    ``poor_fit_tol``, in which case a cold fit from the default start and ``restarts``
    random ones runs. Cholesky failures escalate a diagonal jitter
    (:func:`cholesky_with_jitter`, ``1e-8`` .. ``1e-2`` of the mean diagonal); non-finite
    losses are rejected by the line search; any failure that survives all of that restores
    the previous hyperparameters and is recorded in the returned :class:`FitReport`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.means import ConstantMean, ZeroMean
from gpytorch.priors import GammaPrior, LogNormalPrior
from scipy.optimize import minimize
from torch import Tensor

if TYPE_CHECKING:
    from hgrasp_torch.models.return_gp import ReturnGP

__all__ = [
    "JITTERS",
    "ClosedForm",
    "CholeskyFailure",
    "FitReport",
    "NegativeMLL",
    "OptResult",
    "cholesky_with_jitter",
    "closed_form_spec",
    "fit_hyperparameters",
    "optimize",
    "single_torch_thread",
]

_DTYPE = torch.float64
#: diagonal jitters tried, relative to the mean diagonal of the matrix
JITTERS = (0.0, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
_LOG2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class FitReport:
    """What one :meth:`ReturnGP.fit` did.

    Attributes:
        success: True if new hyperparameters were accepted; False if the previous ones were
            kept (``message`` says why).
        mode: ``"warm"``, ``"cold"``, ``"warm+cold"`` (warm was poor or failed) or ``"kept"``.
        n_iterations: L-BFGS iterations, summed over all starts.
        n_evaluations: loss-and-gradient evaluations, summed over all starts.
        loss: final negative log marginal likelihood (+ log prior) per datum, standardised.
        n_train: number of training points.
        message: the optimiser's or the failure's explanation.
        jitter: diagonal jitter the final kernel matrix needed (0 when none).
    """

    success: bool
    mode: str
    n_iterations: int
    n_evaluations: int
    loss: float
    n_train: int
    message: str = ""
    jitter: float = 0.0


class CholeskyFailure(RuntimeError):
    """The kernel matrix stayed indefinite after every jitter level."""


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """Runs the block with one torch intra-op thread, then restores the previous count.

    SciPy's L-BFGS-B step runs between torch calls; with several OpenMP threads, torch's
    idle threads spin and starve it (measured 10x slower fits on 2 cores). The GP matrices
    (n <= a few thousand) gain little from threads anyway.
    """
    old = torch.get_num_threads()
    if old > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if old > 1:
            torch.set_num_threads(old)


def cholesky_with_jitter(a: Tensor) -> tuple[Tensor, float]:
    """Cholesky factor with jitter escalation (:data:`JITTERS`) and the jitter it needed.

    Raises:
        CholeskyFailure: still not positive definite at the largest jitter.
    """
    scale = float(torch.diagonal(a).detach().mean().abs()) or 1.0
    eye = torch.eye(a.shape[0], dtype=a.dtype)
    for rel in JITTERS:
        jit = rel * scale
        chol, info = torch.linalg.cholesky_ex(a + jit * eye if jit else a)
        if int(info) == 0 and bool(torch.isfinite(torch.diagonal(chol)).all()):
            return chol, jit
    raise CholeskyFailure(
        f"kernel matrix not positive definite even with jitter {JITTERS[-1]:g} x mean diag"
    )


class NegativeMLL:
    """The fit's objective on one model: negative log marginal likelihood plus log priors,
    per datum, in standardised units, at the model's current parameters.

    Attributes:
        gp: the model.
        jitter: the diagonal jitter the last evaluation's kernel matrix needed.
    """

    def __init__(self, gp: ReturnGP) -> None:
        self.gp = gp
        self.jitter = 0.0

    def __call__(self) -> Tensor:
        """The objective, differentiable in the parameters.

        Equal to ``-ExactMarginalLogLikelihood(likelihood, model)(model(X), y)`` of GPyTorch.
        """
        gp = self.gp
        y = gp.train_targets
        n = y.shape[0]
        a = gp.noisy_kernel_matrix()
        chol, self.jitter = cholesky_with_jitter(a)
        r = (y - gp.normalised_constant()).unsqueeze(-1)
        alpha = torch.cholesky_solve(r, chol)
        loglik = (-0.5 * (r * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                  - 0.5 * n * _LOG2PI)
        for _, module, prior, closure, _ in gp.named_priors():
            loglik = loglik + prior.log_prob(closure(module)).sum()
        return -loglik / n

    def value_and_grad(self) -> tuple[float, np.ndarray]:
        """The objective and its gradient w.r.t. the raw parameter vector
        (:meth:`ReturnGP.raw_parameters` order).

        The kernel-matrix part of the gradient is analytic,
        ``d(-loglik)/dA = (A^-1 - alpha alpha^T) / 2`` contracted with ``dA/dtheta`` for the
        lengthscale(s), outputscale, noise and constant; autograd handles only the cheap
        constraint transforms and priors. About 4x cheaper than back-propagating through
        the Cholesky factorisation. For the model the class builds, the constraint
        transforms and priors are in closed form as well (:func:`closed_form_spec`;
        measured 2.7 against 3.9 ms an evaluation at 20-40 points, on a loaded machine).
        """
        gp = self.gp
        params = gp.raw_parameters()
        for p in params:
            p.grad = None
        kern = gp.covar_module.base_kernel
        fast = closed_form_spec(gp)  # read at every call: the model may have changed
        with torch.set_grad_enabled(fast is None):
            ls_t = kern.lengthscale.reshape(-1)
            sf2_t = gp.covar_module.outputscale.reshape(())
            noise_t = gp.likelihood.noise.reshape(())
            c_t = gp.normalised_constant()
        y = gp.train_targets
        n = y.shape[0]
        with torch.no_grad():
            x = gp.train_inputs[0]
            xc = x - x.mean(0, keepdim=True)
            ls, sf2, noise = ls_t.detach(), sf2_t.detach(), noise_t.detach()
            xs = xc / ls
            sq = xs.square().sum(-1)
            dist = (sq.unsqueeze(-1) + sq.unsqueeze(-2) - 2.0 * xs @ xs.transpose(-2, -1))
            dist.clamp_min_(0.0).fill_diagonal_(0.0)
            kse = torch.exp(-0.5 * dist).mul_(sf2)
            a = kse.clone()
            a.diagonal().add_(noise)
            chol, self.jitter = cholesky_with_jitter(a)
            r = (y - c_t.detach()).unsqueeze(-1)
            kinv = torch.cholesky_inverse(chol)
            alpha = kinv @ r
            data_loss = (0.5 * (r * alpha).sum() + torch.log(torch.diagonal(chol)).sum()
                         + 0.5 * n * _LOG2PI)
            w = kinv.sub_(alpha @ alpha.transpose(-2, -1))  # A^-1 - alpha alpha^T
            g_noise = 0.5 * torch.diagonal(w).sum()
            pmat = w.mul_(kse)
            g_sf2 = 0.5 * pmat.sum() / sf2
            srow = pmat.sum(1)
            tk = 2.0 * (srow @ xc.square()) - 2.0 * (xc * (pmat @ xc)).sum(0)  # d
            g_ls = 0.5 * tk / ls.pow(3) if ls.numel() > 1 else (0.5 * tk / ls.pow(3)).sum(
                ).reshape(1)
            g_c = -alpha.sum()
        if fast is not None:
            # the constraint transforms and the priors in closed form too: no autograd
            return _closed_form_finish(gp, fast, float(data_loss), n,
                                       (g_ls, g_sf2, g_noise), g_c)
        surrogate = ((ls_t * g_ls).sum() + sf2_t * g_sf2 + noise_t * g_noise) / n
        if isinstance(gp.mean_module, ConstantMean):
            surrogate = surrogate + c_t * g_c / n
        logprior = torch.zeros((), dtype=_DTYPE)
        for _, module, prior, closure, _ in gp.named_priors():
            logprior = logprior + prior.log_prob(closure(module)).sum()
        (surrogate - logprior / n).backward()
        val = float(data_loss) / n - float(logprior.detach()) / n
        grad = torch.cat([
            (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
            for p in params]).cpu().numpy()
        for p in params:
            p.grad = None
        return val, grad

    def at(self, vec: np.ndarray) -> float:
        """The objective at the raw parameter vector ``vec`` (inf where it cannot be
        evaluated); the model's parameters are left as they were."""
        gp = self.gp
        saved = gp.raw_vector()
        try:
            gp.set_raw_vector(vec)
            with torch.no_grad():
                val = float(self())
        except CholeskyFailure:
            val = math.inf
        finally:
            gp.set_raw_vector(saved)
        return val if math.isfinite(val) else math.inf


@dataclass
class OptResult:
    """The best point one :func:`optimize` run evaluated."""

    x: np.ndarray
    loss: float
    nit: int
    nfev: int
    ok: bool
    message: str
    jitter: float = 0.0


def optimize(objective: NegativeMLL, x0: np.ndarray, maxiter: int, ftol: float = 2.2e-9
             ) -> OptResult:
    """L-BFGS-B from the raw parameter vector ``x0``; the model is left at the best point
    evaluated (failed evaluations count as a loss of 1e10 with a zero gradient)."""
    gp = objective.gp
    params = gp.raw_parameters()
    best = {"loss": math.inf, "x": x0.copy(), "jitter": 0.0}

    def fun(vec: np.ndarray) -> tuple[float, np.ndarray]:
        gp.set_raw_vector(vec)
        try:
            val, grad = objective.value_and_grad()
        except CholeskyFailure:
            return 1e10, np.zeros_like(vec)
        if not (math.isfinite(val) and np.all(np.isfinite(grad))):
            return 1e10, np.zeros_like(vec)
        if val < best["loss"]:
            best["loss"], best["x"], best["jitter"] = val, vec.copy(), objective.jitter
        return val, grad

    try:
        with single_torch_thread():
            res = minimize(fun, x0, jac=True, method="L-BFGS-B",
                           options={"maxiter": int(maxiter), "gtol": 1e-6, "ftol": ftol})
        nit, nfev, msg = int(res.nit), int(res.nfev), str(res.message)
    except (RuntimeError, ValueError, FloatingPointError) as exc:
        nit, nfev, msg = 0, 0, f"optimiser raised {type(exc).__name__}: {exc}"
    finally:
        for p in params:
            p.grad = None
    ok = math.isfinite(best["loss"]) and best["loss"] < 1e9
    gp.set_raw_vector(best["x"])
    return OptResult(best["x"], best["loss"], nit, nfev, ok, msg, best["jitter"])


def fit_hyperparameters(gp: ReturnGP, mode: str) -> FitReport:
    """One warm (``"warm"``, falling back to cold when it fails or is poor) or cold
    (``"cold"``) fit of ``gp``'s hyperparameters; never raises on failure.

    The model is left at the best hyperparameters found, or at its previous ones when no
    start succeeded (``FitReport.success`` False, mode ``"kept"``).
    """
    cfg = gp.config
    objective = NegativeMLL(gp)
    previous = gp.raw_vector()
    was_training = gp.training
    gp.train()
    nit = nfev = 0
    try:
        results: list[OptResult] = []
        used = mode
        if mode == "warm":
            warm = optimize(objective, previous, cfg.warm_maxiter, cfg.warm_ftol)
            nit, nfev = warm.nit, warm.nfev
            results.append(warm)
            ref = objective.at(gp.default_start())
            nfev += 1
            if not warm.ok or warm.loss > ref + cfg.poor_fit_tol:
                used = "warm+cold"
        if used != "warm":
            starts = [gp.default_start(refresh=True)] + [
                gp.random_start() for _ in range(cfg.restarts)]
            for x0 in starts:
                res = optimize(objective, x0, cfg.cold_maxiter)
                nit += res.nit
                nfev += res.nfev
                results.append(res)
        good = [r for r in results if r.ok]
        if not good:
            raise RuntimeError("; ".join(r.message for r in results) or "no start succeeded")
        best = min(good, key=lambda r: r.loss)
        gp.set_raw_vector(best.x)
        report = FitReport(True, used, nit, nfev, float(best.loss), gp.n_train,
                           best.message, best.jitter)
    except Exception as exc:  # a bad fit must never stop a learning run
        gp.set_raw_vector(previous)
        report = FitReport(False, "kept", nit, nfev, objective.at(previous), gp.n_train,
                           f"fit failed, previous hyperparameters kept: "
                           f"{type(exc).__name__}: {exc}")
    finally:
        gp.train(was_training)
    return report


# ---------------------------------------------------------------------- closed forms
def _softplus_greater_than(constraint: Any) -> float | None:
    """The lower bound of a GPyTorch ``GreaterThan`` that is ``softplus(raw) + bound``."""
    t = getattr(constraint, "_transform", None)
    if type(constraint) is not GreaterThan or not isinstance(t, torch.nn.Softplus):
        return None
    if t.beta != 1 or not constraint.enforced:
        return None
    return float(constraint.lower_bound)


_LogDensity = Callable[[Tensor], tuple[float, Tensor]]


def _log_density_and_slope(prior: Any) -> _LogDensity | None:
    """``x -> (sum log p(x), d log p / dx)`` of a log-normal or gamma prior; else None."""
    if type(prior) is LogNormalPrior:
        # torch.distributions.Normal's own arithmetic: log(scale) and scale**2 in the
        # parameters' dtype (float32 for GPyTorch's priors), so the value is the same
        mu = float(prior.loc)
        var = float(prior.scale**2)
        const = -float(prior.scale.log()) - math.log(math.sqrt(2 * math.pi))

        def lognormal(x: Tensor) -> tuple[float, Tensor]:
            lx = torch.log(x)
            dev = lx - mu
            return (float((const - dev.square() / (2 * var) - lx).sum()),
                    (-1.0 - dev / var) / x)

        return lognormal
    if type(prior) is GammaPrior:
        a, b = float(prior.concentration), float(prior.rate)
        const = a * math.log(b) - math.lgamma(a)

        def gamma(x: Tensor) -> tuple[float, Tensor]:
            return float((const + (a - 1) * torch.log(x) - b * x).sum()), (a - 1) / x - b

        return gamma
    return None


#: torch.nn.Softplus(beta=1, threshold=20): identity above its threshold
_SOFTPLUS_THRESHOLD = 20.0


class ClosedForm(NamedTuple):
    """What :meth:`NegativeMLL.value_and_grad` needs to finish without autograd."""

    bounds: tuple[float, float, float]  # lengthscale, outputscale, noise lower bounds
    priors: tuple[Any, Any, Any]  # their log densities and slopes (or None)
    constant: bool  # a constant mean (its raw parameter last)


def closed_form_spec(gp: ReturnGP) -> ClosedForm | None:
    """What :meth:`NegativeMLL.value_and_grad` needs to finish without autograd, for the
    model the class builds (softplus ``GreaterThan`` constraints; log-normal or gamma priors
    on lengthscale, outputscale and noise, or none); ``None`` for any other structure (a
    user's own prior or constraint), which keeps the autograd path."""
    kern = gp.covar_module.base_kernel
    noise_covar = gp.likelihood.noise_covar
    names = [n for n, _ in sorted(gp.named_parameters(), key=lambda kv: kv[0])]
    constant = isinstance(gp.mean_module, ConstantMean)
    expected = ["covar_module.base_kernel.raw_lengthscale", "covar_module.raw_outputscale",
                "likelihood.noise_covar.raw_noise"] + (["mean_module.raw_constant"] if constant
                                                       else [])
    if names != expected or not isinstance(gp.mean_module, ConstantMean | ZeroMean):
        return None
    constraints = (kern.raw_lengthscale_constraint, gp.covar_module.raw_outputscale_constraint,
                   noise_covar.raw_noise_constraint)
    bounds = [_softplus_greater_than(c) for c in constraints]
    if any(b is None for b in bounds) or any(
            float(c._transform.threshold) != _SOFTPLUS_THRESHOLD for c in constraints):
        return None
    slots = {"covar_module.base_kernel.lengthscale_prior": 0,
             "covar_module.outputscale_prior": 1, "likelihood.noise_covar.noise_prior": 2}
    priors: list[Any] = [None, None, None]
    for name, _, prior, _, _ in gp.named_priors():
        fn = _log_density_and_slope(prior)
        if name not in slots or fn is None or priors[slots[name]] is not None:
            return None
        priors[slots[name]] = fn
    return ClosedForm(tuple(bounds), tuple(priors), constant)  # type: ignore[arg-type]


def _closed_form_finish(gp: ReturnGP, spec: ClosedForm, data_loss: float, n: int,
                        g_natural: tuple[Tensor, Tensor, Tensor], g_c: Tensor
                        ) -> tuple[float, np.ndarray]:
    """Value and raw-parameter gradient from the data term's natural-parameter gradients:
    the priors' terms and the softplus chain rule, at ``gp``'s current parameters."""
    raws = (gp.covar_module.base_kernel.raw_lengthscale.detach().reshape(-1),
            gp.covar_module.raw_outputscale.detach().reshape(-1),
            gp.likelihood.noise_covar.raw_noise.detach().reshape(-1))
    grads, logprior = [], 0.0
    for raw, bound, prior, g in zip(raws, spec.bounds, spec.priors, g_natural, strict=True):
        above = raw > _SOFTPLUS_THRESHOLD
        soft = torch.where(above, raw, torch.nn.functional.softplus(raw))
        slope = torch.where(above, torch.ones_like(raw), torch.sigmoid(raw))
        d_nat = g.reshape(-1) / n
        if prior is not None:
            lp, dlp = prior(soft + bound)
            logprior += lp
            d_nat = d_nat - dlp / n
        grads.append(d_nat * slope)
    if spec.constant:
        grads.append(g_c.reshape(-1) / n)
    return data_loss / n - logprior / n, torch.cat(grads).cpu().numpy()
