"""Moment matching (eq. 14-19) against Monte Carlo, the certain-input limit, gradients, batches."""

from __future__ import annotations

import pytest
import torch

from hgrasp_torch.exceptions import InputError, NonFiniteError, NotPSDError, ShapeError
from hgrasp_torch.models import theta_block_covariance
from hgrasp_torch.models.moment_matching import moment_terms, shared_factors

D64 = torch.float64

# (n, d, ard, lengthscale (normalised units), kind of Sigma_z)
CONFIGS = [
    (40, 3, False, 0.25, "singular"),
    (25, 4, True, [0.3, 0.8, 1.5, 0.5], "full"),
    (60, 2, True, [0.15, 0.6], "per_candidate"),
]


def _sigma(kind: str, c: int, d: int, g: torch.Generator) -> torch.Tensor:
    if kind == "singular":  # eq. 14: only the theta block (first d - 1 dims) is uncertain
        a = torch.randn(d - 1, d - 1, generator=g, dtype=D64) * 0.12
        return theta_block_covariance(a @ a.T, d)
    if kind == "full":
        a = torch.randn(d, d, generator=g, dtype=D64) * 0.15
        return a @ a.T
    a = torch.randn(c, d, d, generator=g, dtype=D64) * torch.linspace(0.02, 0.3, c,
                                                                       dtype=D64).view(c, 1, 1)
    return a @ a.mT


@pytest.mark.parametrize("n,d,ard,ls,kind", CONFIGS)
def test_moments_match_monte_carlo(gp_factory, mc, n, d, ard, ls, kind):
    gp = gp_factory(n, d, ard=ard, lengthscale=ls, seed=n)
    g = torch.Generator().manual_seed(7)
    c = 5
    mean = torch.rand(c, d, generator=g, dtype=D64) * 1.5 - 0.25
    cov = _sigma(kind, c, d, g)
    pred = gp.predict_uncertain(mean, cov)
    mu, mu_se, var, var_se = mc(gp, mean, cov, n_samples=100_000)
    # 5 standard errors: a false alarm over the 30 comparisons has probability ~1e-5.
    assert torch.all((pred.mean - mu).abs() <= 5 * mu_se + 1e-10), (pred.mean, mu, mu_se)
    assert torch.all((pred.variance - var).abs() <= 5 * var_se + 1e-10), (pred.variance, var)
    # the uncertainty matters in these configurations (the test is not vacuous)
    m0, v0 = gp.predict_uncertain(mean, torch.zeros(d, d, dtype=D64))
    assert ((v0 - pred.variance).abs() > 10 * var_se).any()


def test_noisy_adds_noise(gp_factory):
    gp = gp_factory(30, 3, ard=False, lengthscale=0.4)
    mean = torch.rand(4, 3, dtype=D64)
    cov = torch.eye(3, dtype=D64) * 0.01
    lat = gp.predict_uncertain(mean, cov)
    noisy = gp.predict_uncertain(mean, cov, noisy=True)
    assert torch.allclose(noisy.mean, lat.mean)
    expected = lat.variance + gp.hyperparameters.noise
    assert torch.allclose(noisy.variance, expected, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("ard", [False, True])
def test_zero_covariance_is_ordinary_posterior(gp_factory, certain, ard):
    gp = gp_factory(50, 4, ard=ard, lengthscale=[0.3, 0.5, 0.7, 0.9] if ard else 0.5)
    x = torch.rand(7, 4, dtype=D64)
    pred = gp.predict_uncertain(x, torch.zeros(4, 4, dtype=D64))
    post = gp.posterior(x.unsqueeze(-2))
    assert torch.allclose(pred.mean, post.mean.reshape(-1), rtol=1e-9, atol=1e-9)
    assert torch.allclose(pred.variance, post.variance.reshape(-1), rtol=1e-6, atol=1e-10)
    m, v = certain(gp, x)
    assert torch.allclose(pred.mean, m, atol=1e-9)
    noisy = gp.posterior(x.unsqueeze(-2), observation_noise=True).variance.reshape(-1)
    assert torch.allclose(gp.predict_uncertain(x, torch.zeros(4, 4, dtype=D64),
                                               noisy=True).variance, noisy, rtol=1e-6)
    # continuity: a tiny covariance changes the answer by a tiny amount
    tiny = gp.predict_uncertain(x, 1e-10 * torch.eye(4, dtype=D64))
    assert torch.allclose(tiny.mean, pred.mean, atol=1e-6)
    assert torch.allclose(tiny.variance, pred.variance, atol=1e-6)


def test_gradcheck_full_covariance(gp_factory):
    gp = gp_factory(8, 3, ard=True, lengthscale=[0.4, 0.7, 1.1])
    g = torch.Generator().manual_seed(3)
    mean = (torch.rand(4, 3, generator=g, dtype=D64)).requires_grad_(True)
    a = torch.randn(3, 3, generator=g, dtype=D64) * 0.3
    cov = (a @ a.T + 0.05 * torch.eye(3, dtype=D64)).requires_grad_(True)

    def f(m, s):
        p = gp.predict_uncertain(m, 0.5 * (s + s.T))
        return p.mean, p.variance

    assert torch.autograd.gradcheck(f, (mean, cov), eps=1e-6, atol=1e-6)
    # per-candidate covariances
    covs = (a @ a.T + torch.linspace(0.01, 0.2, 4, dtype=D64).view(4, 1, 1)
            * torch.eye(3, dtype=D64)).requires_grad_(True)

    def h(m, s):
        p = gp.predict_uncertain(m, 0.5 * (s + s.mT))
        return p.mean, p.variance

    assert torch.autograd.gradcheck(h, (mean, covs), eps=1e-6, atol=1e-6)


def test_gradcheck_singular_theta_block(gp_factory):
    gp = gp_factory(10, 4, ard=False, lengthscale=0.6)
    g = torch.Generator().manual_seed(4)
    mean = torch.rand(3, 4, generator=g, dtype=D64).requires_grad_(True)
    a = torch.randn(2, 2, generator=g, dtype=D64) * 0.2
    block = (a @ a.T + 0.01 * torch.eye(2, dtype=D64)).requires_grad_(True)

    def f(m, b):
        p = gp.predict_uncertain(m, theta_block_covariance(0.5 * (b + b.T), 4))
        return p.mean, p.variance

    assert torch.autograd.gradcheck(f, (mean, block), eps=1e-6, atol=1e-6)


def test_batch_against_loop(gp_factory):
    gp = gp_factory(30, 3, ard=True, lengthscale=[0.3, 0.6, 0.9])
    g = torch.Generator().manual_seed(5)
    mean = torch.rand(2, 3, 3, generator=g, dtype=D64)  # batch shape 2 x 3
    a = torch.randn(2, 3, 3, 3, generator=g, dtype=D64) * 0.2
    covs = a @ a.mT
    batched = gp.predict_uncertain(mean, covs)
    assert batched.mean.shape == (2, 3) and batched.variance.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            one = gp.predict_uncertain(mean[i, j].unsqueeze(0), covs[i, j])
            assert torch.allclose(batched.mean[i, j], one.mean[0], atol=1e-12)
            assert torch.allclose(batched.variance[i, j], one.variance[0], atol=1e-12)
    # shared covariance equals the same covariance given per candidate
    shared = gp.predict_uncertain(mean, covs[0, 0])
    expanded = gp.predict_uncertain(mean, covs[0, 0].expand(2, 3, 3, 3).clone())
    assert torch.allclose(shared.mean, expanded.mean, atol=1e-12)
    assert torch.allclose(shared.variance, expanded.variance, atol=1e-10)


def test_shared_factors_reuse_is_exact(gp_factory):
    gp = gp_factory(20, 3, ard=False, lengthscale=0.5)
    stats = gp.gp_stats()
    mean_w, cov_w = stats.whiten(torch.rand(4, 3, dtype=D64), 0.02 * torch.eye(3, dtype=D64))
    a = moment_terms(stats, mean_w, cov_w)
    b = moment_terms(stats, mean_w, cov_w, shared_factors(stats, cov_w))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_inputs_no_nan(gp_factory, dtype):
    gp = gp_factory(20, 3, ard=True, lengthscale=[1e-3, 0.5, 50.0])
    hp = gp.hyperparameters
    far = torch.full((2, 3), 1e6, dtype=dtype)
    cases = [
        (far, torch.zeros(3, 3, dtype=dtype)),
        (torch.rand(2, 3, dtype=dtype), 1e8 * torch.eye(3, dtype=dtype)),
        (torch.rand(2, 3, dtype=dtype), 1e-30 * torch.eye(3, dtype=dtype)),
    ]
    for mean, cov in cases:
        p = gp.predict_uncertain(mean, cov)
        assert p.mean.dtype == dtype
        assert torch.isfinite(p.mean).all() and torch.isfinite(p.variance).all()
        assert (p.variance >= 0).all()
    # far from the data the prior is recovered
    p = gp.predict_uncertain(far.double(), torch.zeros(3, 3, dtype=D64))
    assert torch.allclose(p.mean, torch.full((2,), hp.mean_constant, dtype=D64), atol=1e-9)
    assert torch.allclose(p.variance, torch.full((2,), hp.outputscale, dtype=D64), rtol=1e-9)


def test_bad_inputs_raise_typed_errors(gp_factory):
    gp = gp_factory(10, 3, ard=False, lengthscale=0.5)
    ok_m, ok_c = torch.rand(2, 3, dtype=D64), 0.01 * torch.eye(3, dtype=D64)
    with pytest.raises(ShapeError, match="mean must have shape"):
        gp.predict_uncertain(torch.rand(2, 4, dtype=D64), ok_c)
    with pytest.raises(ShapeError, match="3 x 3"):
        gp.predict_uncertain(ok_m, torch.eye(4, dtype=D64))
    with pytest.raises(ShapeError, match="broadcast"):
        gp.predict_uncertain(ok_m, ok_c.expand(5, 3, 3))
    with pytest.raises(NonFiniteError, match="finite"):
        gp.predict_uncertain(torch.tensor([[0.1, float("nan"), 0.2]], dtype=D64), ok_c)
    with pytest.raises(NonFiniteError):
        gp.predict_uncertain(ok_m, torch.full((3, 3), float("inf"), dtype=D64))
    with pytest.raises(InputError, match="float32 or float64"):
        gp.predict_uncertain(torch.ones(2, 3, dtype=torch.int64), ok_c)
    asym = ok_c.clone()
    asym[0, 1] = 0.005
    with pytest.raises(NotPSDError, match="symmetric"):
        gp.predict_uncertain(ok_m, asym)
    neg = torch.diag(torch.tensor([0.01, -0.02, 0.01], dtype=D64))
    with pytest.raises(NotPSDError, match="positive semi-definite"):
        gp.predict_uncertain(ok_m, neg)
    # NotPSDError and the others are InputErrors (and ValueErrors) for callers
    assert issubclass(NotPSDError, ValueError)


def _mc_variance_of_expectation(gp, mean, cov, n_pairs, seed=3):
    """Monte Carlo ``Var_f[E_z f(z)] = E_{z, z'}[k_post(z, z')]`` over independent pairs
    ``z, z' ~ N(mean_c, cov)``, with the posterior covariance from textbook formulas (no
    code shared with the moment-matching layer). Returns ``(estimate, s.e.)``, each ``c``."""
    import math

    g = torch.Generator().manual_seed(seed)
    c, d = mean.shape
    evals, evecs = torch.linalg.eigh(cov)
    root = evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)
    with torch.no_grad():
        xt = gp.train_inputs[0]
        a = gp.covar_module(xt).to_dense() + gp.likelihood.noise * torch.eye(
            xt.shape[0], dtype=D64)
        ainv = torch.linalg.inv(a)
        out, se = [], []
        for k in range(c):
            z1 = mean[k] + torch.randn(n_pairs, d, generator=g, dtype=D64) @ root.T
            z2 = mean[k] + torch.randn(n_pairs, d, generator=g, dtype=D64) @ root.T
            x1, x2 = gp.transform_inputs(z1), gp.transform_inputs(z2)
            k12 = gp.covar_module(x1, x2, diag=True)
            k1, k2 = gp.covar_module(x1, xt).to_dense(), gp.covar_module(x2, xt).to_dense()
            kp = (k12 - ((k1 @ ainv) * k2).sum(-1)) * gp.y_std ** 2
            out.append(kp.mean())
            se.append(kp.std() / math.sqrt(n_pairs))
    return torch.stack(out), torch.stack(se)


@pytest.mark.parametrize("n,d,ard,ls,kind", CONFIGS[:2])
def test_variance_of_expectation_matches_monte_carlo(gp_factory, n, d, ard, ls, kind):
    gp = gp_factory(n, d, ard=ard, lengthscale=ls, seed=n)
    g = torch.Generator().manual_seed(5)
    mean = torch.rand(4, d, generator=g, dtype=D64) * 1.5 - 0.25
    cov = _sigma(kind, 4, d, g)
    parts = gp.predict_uncertain_parts(mean, cov)
    est, se = _mc_variance_of_expectation(gp, mean, cov, 60_000)
    assert torch.all((parts.variance_of_expectation - est).abs() <= 5 * se + 1e-10), (
        parts.variance_of_expectation, est, se)
    # the parts add up to the moment-matched variance, and Jensen orders the two spreads
    full = gp.predict_uncertain(mean, cov)
    assert torch.allclose(parts.variance, full.variance, rtol=1e-10, atol=1e-12)
    assert torch.allclose(parts.mean, full.mean, rtol=1e-10, atol=1e-12)
    assert torch.all(parts.variance_of_expectation <= parts.expected_variance + 1e-12)
    # not vacuous: the input spread makes the expectation's variance smaller than the
    # posterior variance at the mean
    at_mean = gp.predict_uncertain(mean, torch.zeros(d, d, dtype=D64)).variance
    assert torch.all(parts.variance_of_expectation < at_mean - 10 * se)


def test_variance_of_expectation_is_the_posterior_variance_without_input_spread(gp_factory,
                                                                              certain):
    gp = gp_factory(30, 3, ard=False, lengthscale=0.4)
    x = torch.rand(6, 3, dtype=D64)
    parts = gp.predict_uncertain_parts(x, torch.zeros(3, 3, dtype=D64))
    _, v = certain(gp, x)
    assert torch.allclose(parts.variance_of_expectation, v, rtol=1e-6, atol=1e-10)
    assert torch.allclose(parts.variance_of_mean, torch.zeros(6, dtype=D64), atol=1e-10)
