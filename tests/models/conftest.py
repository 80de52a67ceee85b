"""Shared helpers for the models tests: random GPs and an independent certain-input oracle."""

from __future__ import annotations

import math

import pytest
import torch

from hgrasp_torch.models import ReturnGP


def make_gp(n: int, d: int, *, ard: bool, lengthscale: float | list[float], seed: int = 0,
            outputscale: float = 1.0, noise: float = 1e-2, constant: float = 0.2,
            mean: str = "constant") -> ReturnGP:
    """A ReturnGP on random data with hyperparameters set by hand (normalised units)."""
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, d, generator=g, dtype=torch.float64) * 2.0 - 0.5
    r = torch.sin(3.0 * z[:, 0]) + 0.5 * z[:, -1] ** 2 + 0.1 * torch.randn(
        n, generator=g, dtype=torch.float64)
    gp = ReturnGP(z, r, ard=ard, mean=mean)
    with torch.no_grad():
        kern = gp.covar_module.base_kernel
        ls = torch.as_tensor(lengthscale, dtype=torch.float64)
        kern.lengthscale = ls.expand_as(kern.lengthscale).clone()
        gp.covar_module.outputscale = torch.tensor(outputscale, dtype=torch.float64)
        gp.likelihood.noise = torch.tensor([noise], dtype=torch.float64)
        if mean == "constant":
            gp.mean_module.constant = torch.tensor(constant, dtype=torch.float64)
    gp._clear_cache()
    return gp


def certain_posterior(gp: ReturnGP, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Latent posterior mean and variance at raw inputs ``z: N x d`` (raw units).

    Textbook formulas on GPyTorch's kernel module and ``torch.linalg.solve``; shares no code
    with the moment-matching layer.
    """
    with torch.no_grad():
        xt = gp.train_inputs[0]
        y = gp.train_targets
        k = gp.covar_module(xt).to_dense()
        a = k + gp.likelihood.noise * torch.eye(xt.shape[0], dtype=torch.float64)
        c = gp.mean_module.constant if hasattr(gp.mean_module, "constant") else torch.tensor(0.0)
        alpha = torch.linalg.solve(a, y - c)
        ainv = torch.linalg.inv(a)
        means, vars_ = [], []
        for chunk in torch.split(z, 20000):
            xn = gp.transform_inputs(chunk)
            ks = gp.covar_module(xn, xt).to_dense()
            means.append(c + ks @ alpha)
            vars_.append(gp.covar_module.outputscale - ((ks @ ainv) * ks).sum(-1))
        ys = gp.y_std
        return (torch.cat(means) * ys + gp.y_mean, torch.cat(vars_).clamp_min(0) * ys ** 2)


def mc_moments(gp: ReturnGP, mean: torch.Tensor, cov: torch.Tensor, n_samples: int,
               seed: int = 1) -> tuple[torch.Tensor, ...]:
    """Monte Carlo mean/variance of the latent return for each row of ``mean`` (``c x d``).

    Returns ``(mean, mean_se, var, var_se)``, each ``c``.
    """
    g = torch.Generator().manual_seed(seed)
    c, d = mean.shape
    cov = cov.expand(c, d, d)
    evals, evecs = torch.linalg.eigh(cov)
    root = evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)  # c x d x d, root root^T = cov
    eps = torch.randn(n_samples, c, d, generator=g, dtype=torch.float64)
    z = mean + torch.einsum("cij,ncj->nci", root, eps)
    m, v = certain_posterior(gp, z.reshape(-1, d))
    m, v = m.reshape(n_samples, c), v.reshape(n_samples, c)
    mu = m.mean(0)
    mu_se = m.std(0) / math.sqrt(n_samples)
    var = v.mean(0) + m.var(0)
    var_se = (v + (m - mu).square()).std(0) / math.sqrt(n_samples)
    return mu, mu_se, var, var_se


@pytest.fixture
def gp_factory():
    return make_gp


@pytest.fixture
def certain():
    return certain_posterior


@pytest.fixture
def mc():
    return mc_moments
