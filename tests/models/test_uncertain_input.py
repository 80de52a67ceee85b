"""BoTorch-facing uncertain-input models: shapes, joint covariances, BoTorch acquisitions."""

from __future__ import annotations

import math

import pytest
import torch
from botorch.acquisition import (
    ExpectedImprovement,
    LogExpectedImprovement,
    ProbabilityOfImprovement,
    UpperConfidenceBound,
)
from torch.distributions import Normal

from hgrasp_torch.exceptions import InputError, NotPSDError, ShapeError
from hgrasp_torch.models import (
    GraspTypeReturnModel,
    UncertainInputModel,
    theta_block_covariance,
)

D64 = torch.float64


def _cov(d: int, scale: float = 0.1, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(d - 1, d - 1, generator=g, dtype=D64) * scale
    return theta_block_covariance(a @ a.T, d)


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_posterior_matches_predict_uncertain(gp_factory, batch):
    gp = gp_factory(30, 3, ard=True, lengthscale=[0.3, 0.5, 0.8])
    cov = _cov(3)
    model = UncertainInputModel(gp, cov)
    x = torch.rand(*batch, 1, 3, dtype=D64)
    post = model.posterior(x)
    assert post.mean.shape == (*batch, 1, 1)
    ref = gp.predict_uncertain(x.squeeze(-2), cov)
    assert torch.allclose(post.mean.reshape(batch), ref.mean, atol=1e-12)
    assert torch.allclose(post.variance.reshape(batch), ref.variance, rtol=1e-9, atol=1e-12)
    noisy = model.posterior(x, observation_noise=True).variance.reshape(batch)
    assert torch.allclose(noisy, gp.predict_uncertain(x.squeeze(-2), cov, noisy=True).variance,
                          rtol=1e-9)


def test_float32_inputs_and_model_dtype_is_kept(gp_factory):
    gp = gp_factory(20, 3, ard=False, lengthscale=0.5)
    model = UncertainInputModel(gp, _cov(3))
    ucb = UpperConfidenceBound(model, beta=4.0)
    x = torch.rand(5, 1, 3, dtype=torch.float32)
    v32 = ucb(x)
    assert v32.dtype == torch.float32
    # BoTorch casts the acquisition (and its model) to X's dtype; the GP stays float64
    assert gp.train_Z_raw.dtype == D64 and gp.gp_stats().kinv.dtype == D64
    v64 = UpperConfidenceBound(model, beta=4.0)(x.double())
    assert torch.allclose(v32.double(), v64, atol=1e-5)


def test_joint_covariance_against_monte_carlo(gp_factory, certain):
    """Off-diagonals: covariance of the returns of two candidates with independent thetas."""
    gp = gp_factory(8, 2, ard=False, lengthscale=0.6, noise=1e-3)
    cov = torch.tensor([[0.02, 0.005], [0.005, 0.01]], dtype=D64)
    model = UncertainInputModel(gp, cov)
    x = torch.tensor([[[0.2, 0.3], [0.35, 0.4], [0.9, 0.1]]], dtype=D64)  # 1 x 3 x 2
    post = model.posterior(x)
    joint = post.distribution.covariance_matrix[0]
    # Monte Carlo oracle: E[k_post(z_a, z_b)] + Cov(m(z_a), m(z_b)) with GPyTorch's kernel
    g = torch.Generator().manual_seed(9)
    n = 100_000
    root = torch.linalg.cholesky(cov)
    za = x[0, 0] + torch.randn(n, 2, generator=g, dtype=D64) @ root.T
    zb = x[0, 1] + torch.randn(n, 2, generator=g, dtype=D64) @ root.T
    with torch.no_grad():
        xt = gp.train_inputs[0]
        a = gp.covar_module(xt).to_dense() + gp.likelihood.noise * torch.eye(8, dtype=D64)
        ainv = torch.linalg.inv(a)
        na, nb = gp.transform_inputs(za), gp.transform_inputs(zb)
        kab = (gp.covar_module(na, nb, diag=True))
        ka, kb = gp.covar_module(na, xt).to_dense(), gp.covar_module(nb, xt).to_dense()
        kpost = (kab - ((ka @ ainv) * kb).sum(-1)) * gp.y_std**2
    # Cov(m(z_a), m(z_b)) = 0 exactly for independent inputs; check the MC estimate agrees
    ma, _ = certain(gp, za)
    mb, _ = certain(gp, zb)
    prod = (ma - ma.mean()) * (mb - mb.mean())
    assert abs(float(prod.mean())) <= 5 * float(prod.std()) / math.sqrt(n)
    est, se = kpost.mean(), kpost.std() / math.sqrt(n)
    assert abs(float(joint[0, 1]) - float(est)) <= 5 * float(se) + 1e-10
    assert float(joint[0, 1].abs()) > 10 * float(se)  # the covariance is not negligible
    assert torch.allclose(joint, joint.T)
    assert torch.linalg.eigvalsh(joint).min() > -1e-12
    # diagonal = marginal moment-matched variances
    marg = gp.predict_uncertain(x[0], cov)
    assert torch.allclose(torch.diagonal(joint), marg.variance, rtol=1e-9)
    # per-candidate covariance path gives the same joint
    per = UncertainInputModel(gp, cov.expand(1, 3, 2, 2).clone()).posterior(x)
    assert torch.allclose(per.distribution.covariance_matrix, post.distribution.covariance_matrix,
                          atol=1e-10)


def test_botorch_analytic_acquisitions_consume_it(gp_factory):
    gp = gp_factory(30, 3, ard=False, lengthscale=0.4)
    cov = _cov(3, 0.2)
    model = UncertainInputModel(gp, cov)
    x = torch.rand(6, 1, 3, dtype=D64)
    pred = gp.predict_uncertain(x.squeeze(-2), cov)
    m, s = pred.mean, pred.variance.sqrt()
    best = float(m.max()) - 0.05
    u = (m - best) / s
    nrm = Normal(0.0, 1.0)
    ei = s * (torch.exp(nrm.log_prob(u)) + u * nrm.cdf(u))
    assert torch.allclose(UpperConfidenceBound(model, beta=2.25)(x), m + 1.5 * s, atol=1e-10)
    assert torch.allclose(ExpectedImprovement(model, best_f=best)(x), ei, atol=1e-10)
    assert torch.allclose(LogExpectedImprovement(model, best_f=best)(x), ei.log(), atol=1e-8)
    assert torch.allclose(ProbabilityOfImprovement(model, best_f=best)(x), nrm.cdf(u),
                          atol=1e-10)


def test_gradient_flows_to_input_means(gp_factory):
    gp = gp_factory(15, 3, ard=True, lengthscale=[0.3, 0.6, 0.9])
    model = UncertainInputModel(gp, _cov(3))
    x = torch.rand(2, 2, 3, dtype=D64, requires_grad=True)

    def f(xx):
        p = model.posterior(xx)
        return p.mean, p.distribution.covariance_matrix

    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6)


def test_callable_covariance(gp_factory):
    gp = gp_factory(20, 3, ard=False, lengthscale=0.5)
    base = _cov(3)

    def cov_fn(x):
        scale = 1.0 + x[..., :1].unsqueeze(-1)  # depends on the input mean
        return base * scale

    model = UncertainInputModel(gp, cov_fn)
    x = torch.rand(4, 1, 3, dtype=D64)
    post = model.posterior(x)
    ref = gp.predict_uncertain(x.squeeze(-2), cov_fn(x).squeeze(-3))
    assert torch.allclose(post.variance.reshape(-1), ref.variance, rtol=1e-9)
    bad = UncertainInputModel(gp, lambda x: torch.eye(3, dtype=D64))
    with pytest.raises(ShapeError, match="must return"):
        bad.posterior(x)


def test_grasp_type_model_routes_rows(gp_factory):
    gps = {g: gp_factory(20 + 5 * g, 3, ard=False, lengthscale=0.3 + 0.2 * g, seed=g)
           for g in range(3)}
    covs = {g: _cov(3, 0.05 + 0.05 * g, seed=g) for g in range(3)}
    union = GraspTypeReturnModel({g: UncertainInputModel(gps[g], covs[g]) for g in range(3)})
    mu = torch.rand(9, 3, dtype=D64)
    types = torch.tensor([2, 0, 1, 1, 0, 2, 2, 0, 1])
    x = torch.cat([types.unsqueeze(-1).double(), mu], -1)
    post = union.posterior(x.unsqueeze(-2))
    for i in range(9):
        g = int(types[i])
        ref = gps[g].predict_uncertain(mu[i:i + 1], covs[g])
        assert torch.allclose(post.mean[i, 0, 0], ref.mean[0], atol=1e-12)
        assert torch.allclose(post.variance[i, 0, 0], ref.variance[0], rtol=1e-9)
    # q > 1: independent GPs across types, the per-type cross-covariances within a type
    joint = union.posterior(x.view(3, 3, 4)).distribution.covariance_matrix
    for b in range(3):
        for i in range(3):
            for j in range(3):
                gi, gj = int(types[3 * b + i]), int(types[3 * b + j])
                if i != j and gi != gj:
                    assert joint[b, i, j] == 0
                elif i != j:
                    m = UncertainInputModel(gps[gi], covs[gi])
                    ref = m.posterior(x.view(3, 3, 4)[b:b + 1, [i, j], 1:])
                    assert torch.allclose(joint[b, i, j],
                                          ref.distribution.covariance_matrix[0, 0, 1], atol=1e-12)
    ucb = UpperConfidenceBound(union, beta=1.0)(x.unsqueeze(-2))
    assert ucb.shape == (9,)


def test_bad_inputs(gp_factory):
    gp = gp_factory(10, 3, ard=False, lengthscale=0.5)
    with pytest.raises(NotPSDError):
        UncertainInputModel(gp, -torch.eye(3, dtype=D64))
    with pytest.raises(ShapeError):
        UncertainInputModel(gp, torch.eye(2, dtype=D64))
    with pytest.raises(InputError, match="ReturnGP"):
        UncertainInputModel(object(), torch.eye(3, dtype=D64))
    model = UncertainInputModel(gp, _cov(3))
    with pytest.raises(ShapeError):
        model.posterior(torch.rand(4, 2, dtype=D64))
    with pytest.raises(ShapeError):
        model.posterior(torch.rand(4, dtype=D64))
    union = GraspTypeReturnModel({0: model})
    with pytest.raises(InputError, match="grasp-type index"):
        union.posterior(torch.tensor([[[1.0, 0.1, 0.2, 0.3]]], dtype=D64))
    with pytest.raises(InputError, match="grasp-type index"):
        union.posterior(torch.tensor([[[0.5, 0.1, 0.2, 0.3]]], dtype=D64))
    other = UncertainInputModel(gp_factory(10, 4, ard=False, lengthscale=0.5), _cov(4))
    with pytest.raises(ShapeError, match="share"):
        GraspTypeReturnModel({0: model, 1: other})
    with pytest.raises(ShapeError):
        theta_block_covariance(torch.eye(3, dtype=D64), 2)


def test_expectation_variance_is_what_the_posterior_reports(gp_factory):
    gp = gp_factory(30, 3, ard=True, lengthscale=[0.3, 0.5, 0.8])
    cov = _cov(3, scale=0.3)
    x = torch.rand(5, 1, 3, dtype=D64)
    parts = gp.predict_uncertain_parts(x.squeeze(-2), cov)
    ret = UncertainInputModel(gp, cov).posterior(x)
    exp = UncertainInputModel(gp, cov, variance="expectation").posterior(x)
    assert torch.allclose(ret.variance.reshape(-1), parts.variance, rtol=1e-9, atol=1e-12)
    assert torch.allclose(exp.variance.reshape(-1), parts.variance_of_expectation, rtol=1e-9,
                          atol=1e-12)
    assert torch.allclose(exp.mean, ret.mean)
    # UCB on the expectation's spread: a smaller bonus wherever the input spread matters
    u_ret = UpperConfidenceBound(UncertainInputModel(gp, cov), beta=1.0)(x)
    u_exp = UpperConfidenceBound(UncertainInputModel(gp, cov, variance="expectation"),
                                 beta=1.0)(x)
    assert torch.all(u_exp < u_ret)
    with pytest.raises(InputError, match="variance"):
        UncertainInputModel(gp, cov, variance="latent")
