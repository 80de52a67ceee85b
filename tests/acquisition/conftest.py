"""Helpers for the acquisition tests: small fitted uncertain-input models."""

from __future__ import annotations

import pytest
import torch

from hgrasp_torch.models import ReturnGP, UncertainInputModel, theta_block_covariance


def small_model(seed: int = 0, n: int = 25, d: int = 3) -> UncertainInputModel:
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, d, generator=g, dtype=torch.float64)
    r = torch.sin(5 * z[:, 0]) * z[:, -1] + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    gp = ReturnGP(z, r)
    with torch.no_grad():
        gp.covar_module.base_kernel.lengthscale = torch.full_like(
            gp.covar_module.base_kernel.lengthscale, 0.3 + 0.1 * seed)
        gp.likelihood.noise = torch.tensor([1e-2], dtype=torch.float64)
    gp._clear_cache()
    a = torch.randn(d - 1, d - 1, generator=g, dtype=torch.float64) * 0.1
    return UncertainInputModel(gp, theta_block_covariance(a @ a.T, d))


@pytest.fixture
def model_factory():
    return small_model
