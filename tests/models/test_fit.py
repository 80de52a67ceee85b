"""Fitting a ReturnGP: the objective and its gradient against GPyTorch, hyperparameter
recovery, warm refits, jitter escalation and failed fits that keep what they had."""

from __future__ import annotations

import math

import pytest
import torch
from gpytorch.mlls import ExactMarginalLogLikelihood

from hgrasp_torch.models import ReturnGP
from hgrasp_torch.models.fit import (
    CholeskyFailure,
    NegativeMLL,
    cholesky_with_jitter,
    closed_form_spec,
)

D64 = torch.float64


def _data(n: int, d: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, d, generator=g, dtype=D64)
    r = torch.sin(4 * z[:, 0]) + z[:, 1:].sum(-1) + 0.05 * torch.randn(n, generator=g, dtype=D64)
    return z, r


@pytest.mark.parametrize("ard,priors,mean,custom", [
    (False, True, "constant", False), (True, False, "zero", False),
    (True, True, "constant", False), (False, True, "zero", False),
    (True, True, "constant", True)])
def test_objective_equals_gpytorch_mll(ard, priors, mean, custom):
    z, r = _data(30, 3)
    gp = ReturnGP(z, r, ard=ard, priors=priors, mean=mean)
    if custom:  # a prior the closed form does not know: the autograd path
        from gpytorch.priors import NormalPrior

        gp.covar_module.base_kernel.register_prior(
            "lengthscale_prior", NormalPrior(0.5, 0.2), lambda m: m.lengthscale,
            lambda m, v: m._set_lengthscale(v))
    assert (closed_form_spec(gp) is None) == custom
    with torch.no_grad():
        gp.covar_module.base_kernel.lengthscale = torch.full_like(
            gp.covar_module.base_kernel.lengthscale, 0.37)
        gp.likelihood.noise = torch.tensor([0.03], dtype=D64)
    gp.train()
    mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
    ref = -mll(gp(gp.train_inputs[0]), gp.train_targets)
    ours = NegativeMLL(gp)()
    assert torch.allclose(ours, ref, rtol=1e-10, atol=1e-10)
    # the analytic gradient used by the optimiser equals autograd through GPyTorch
    params = gp.raw_parameters()
    grads = torch.autograd.grad(ref, params, allow_unused=True)
    ref_grad = torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                          for g, p in zip(grads, params, strict=True)])
    val, grad = NegativeMLL(gp).value_and_grad()
    assert math.isclose(val, float(ref), rel_tol=1e-10)
    assert torch.allclose(torch.as_tensor(grad), ref_grad, rtol=1e-7, atol=1e-9)


def test_fit_recovers_known_lengthscale_and_noise():
    # Draw one function from a GP prior with known raw-space hyperparameters.
    g = torch.Generator().manual_seed(11)
    n, ls, sf2, noise = 300, 0.3, 1.5, 0.01
    z = torch.rand(n, 2, generator=g, dtype=D64)
    k = sf2 * torch.exp(-0.5 * torch.cdist(z, z).square() / ls**2)
    f = torch.linalg.cholesky(k + 1e-8 * torch.eye(n, dtype=D64)) @ torch.randn(
        n, generator=g, dtype=D64)
    r = f + math.sqrt(noise) * torch.randn(n, generator=g, dtype=D64)
    gp = ReturnGP(z, r, ard=True, priors=False)
    rep = gp.fit()
    assert rep.success and rep.mode == "cold"
    hp = gp.hyperparameters
    assert torch.all((hp.lengthscale / ls - 1).abs() < 0.25), hp.lengthscale
    assert abs(hp.noise / noise - 1) < 0.35, hp.noise
    # the fitted optimum is a stationary point of the objective
    _, grad = NegativeMLL(gp).value_and_grad()
    assert max(abs(x) for x in grad) < 1e-3


def test_warm_refit_close_to_cold_and_cheaper():
    z, r = _data(120, 4, seed=2)
    gp = ReturnGP(z[:-1], r[:-1], ard=True)
    cold0 = gp.fit()
    assert cold0.success
    warm = gp.condition_on(z[-1:], r[-1:])
    assert warm.success and warm.mode == "warm" and warm.n_train == 120
    cold = ReturnGP(z, r, ard=True).fit()
    # warm ends at (nearly) the same optimum as a cold fit with restarts, for far fewer
    # loss evaluations
    assert warm.loss <= cold.loss + 1e-3
    assert warm.n_evaluations * 4 < cold.n_evaluations
    assert len(gp.fit_history) == 2


@pytest.mark.parametrize("case", ["duplicates", "constant", "single", "tiny_range"])
def test_fit_survives_pathological_data(case):
    d = 3
    if case == "duplicates":
        z = torch.full((20, d), 0.3, dtype=D64)
        r = torch.linspace(0, 1, 20, dtype=D64)
    elif case == "constant":
        z = torch.rand(20, d, dtype=D64)
        r = torch.zeros(20, dtype=D64)
    elif case == "single":
        z = torch.rand(1, d, dtype=D64)
        r = torch.ones(1, dtype=D64)
    else:
        z = 1e3 + 1e-13 * torch.rand(15, d, dtype=D64)
        r = torch.rand(15, dtype=D64)
    gp = ReturnGP(z, r)
    rep = gp.fit()
    assert isinstance(rep.success, bool)
    rep2 = gp.condition_on(z[:1] + 0.01, r[:1])
    assert rep2 is not None
    p = gp.posterior(torch.rand(4, 1, d, dtype=D64) + z[:1])
    assert torch.isfinite(p.mean).all() and torch.isfinite(p.variance).all()
    pu = gp.predict_uncertain(torch.rand(4, d, dtype=D64), 0.01 * torch.eye(d, dtype=D64))
    assert torch.isfinite(pu.mean).all() and (pu.variance >= 0).all()


def test_failed_fit_keeps_previous_hyperparameters(monkeypatch):
    z, r = _data(20, 2, seed=5)
    gp = ReturnGP(z, r)
    gp.fit()
    before = gp.raw_vector().copy()

    def broken(self):
        raise FloatingPointError("boom")

    monkeypatch.setattr(NegativeMLL, "value_and_grad", broken)
    rep = gp.fit("cold")
    assert not rep.success and rep.mode == "kept" and "previous hyperparameters kept" in rep.message
    assert (gp.raw_vector() == before).all()

    def nan_loss(self):
        return float("nan"), before * float("nan")

    monkeypatch.setattr(NegativeMLL, "value_and_grad", nan_loss)
    rep = gp.fit("warm")
    assert not rep.success
    assert (gp.raw_vector() == before).all()


def test_jitter_escalation_recovers_indefinite_matrices():
    a = torch.ones(6, 6, dtype=D64) - 1e-10 * torch.eye(6, dtype=D64)  # slightly indefinite
    with pytest.raises(RuntimeError):
        torch.linalg.cholesky(a)
    chol, jitter = cholesky_with_jitter(a)
    assert jitter > 0 and torch.isfinite(chol).all()
    assert torch.allclose(chol @ chol.T, a + jitter * torch.eye(6, dtype=D64), atol=1e-12)
    with pytest.raises(CholeskyFailure):
        cholesky_with_jitter(-torch.eye(3, dtype=D64))
    # a fit on duplicated inputs with a vanishing noise floor reports the jitter it needed
    z = torch.full((12, 2), 0.5, dtype=D64)
    r = torch.linspace(0, 1, 12, dtype=D64)
    rep = ReturnGP(z, r, noise_floor=1e-14, priors=False).fit()
    assert rep.success and rep.jitter >= 0.0


def test_objective_of_a_copy_is_the_copy_s_and_follows_a_new_prior():
    """The closed-form gradient reads the model it is called on: a deep copy (as BoTorch's
    fantasies make) with other hyperparameters gets its own value and gradient, and a prior
    registered after a first evaluation is honoured (both against GPyTorch autograd)."""
    import copy

    from gpytorch.priors import NormalPrior

    z, r = _data(25, 2)
    gp = ReturnGP(z, r)
    gp.train()
    NegativeMLL(gp).value_and_grad()  # evaluated once before copying
    twin = copy.deepcopy(gp)
    with torch.no_grad():
        twin.covar_module.base_kernel.lengthscale = torch.full_like(
            twin.covar_module.base_kernel.lengthscale, 0.21)
    twin.covar_module.base_kernel.register_prior(
        "lengthscale_prior", NormalPrior(0.5, 0.2), lambda m: m.lengthscale,
        lambda m, v: m._set_lengthscale(v))
    for model in (gp, twin):
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        ref = -mll(model(model.train_inputs[0]), model.train_targets)
        params = model.raw_parameters()
        grads = torch.autograd.grad(ref, params, allow_unused=True)
        ref_grad = torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                              for g, p in zip(grads, params, strict=True)])
        val, grad = NegativeMLL(model).value_and_grad()
        assert math.isclose(val, float(ref), rel_tol=1e-10)
        assert torch.allclose(torch.as_tensor(grad), ref_grad, rtol=1e-7, atol=1e-9)
