"""Tests of the contextual Gaussian policy against scipy, torch.distributions and Monte Carlo."""

import json

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal
from torch.distributions import MultivariateNormal, kl_divergence

from hgrasp_torch.exceptions import InputError, NonFiniteError, NotPSDError, ShapeError
from hgrasp_torch.policies import (
    ContextualGaussianPolicy,
    SquaredExponentialFeatures,
    fit_mean_weights,
    floor_covariance,
)


def _random_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.1 * np.eye(d))


def _random_policy(seed, ds=2, dt=3, m=5):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(40, ds))
    phi = SquaredExponentialFeatures.from_data(s, m, generator=torch.Generator().manual_seed(seed))
    w = rng.normal(size=(phi.dim, dt))
    return ContextualGaussianPolicy(ds, dt, phi, w, _random_spd(rng, dt)), s, rng


def test_mean_is_features_times_weights():
    pi, s, _ = _random_policy(0)
    expect = pi.features(s).numpy() @ pi.mean_weights.numpy()
    np.testing.assert_allclose(pi.mean(s).numpy(), expect, rtol=1e-13)


def test_log_prob_matches_scipy():
    pi, s, rng = _random_policy(1)
    th = rng.normal(size=(40, 3))
    mu, cov = pi.mean(s).numpy(), pi.covariance.numpy()
    expect = [multivariate_normal(mu[i], cov).logpdf(th[i]) for i in range(40)]
    np.testing.assert_allclose(pi.log_prob(s, th).numpy(), expect, rtol=1e-11)


def test_samples_have_the_policy_mean_and_covariance():
    pi, _, _ = _random_policy(2)
    n = 40_000
    s = np.tile(np.array([[0.3, -0.2]]), (n, 1))
    x = pi.sample(s, generator=torch.Generator().manual_seed(0)).numpy()
    mu = pi.mean(s[:1]).numpy()[0]
    cov = pi.covariance.numpy()
    se = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(x.mean(0) - mu) < 5 * se)
    # entry-wise standard error of a sample covariance: sqrt((S_ii S_jj + S_ij^2) / n)
    se_cov = np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov**2) / n)
    assert np.all(np.abs(np.cov(x.T) - cov) < 5 * se_cov)


def test_sampling_is_reproducible_with_a_generator():
    pi, s, _ = _random_policy(3)
    a = pi.sample(s, torch.Generator().manual_seed(5))
    b = pi.sample(s, torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_kl_matches_torch_distributions_and_is_zero_to_itself():
    p, s, rng = _random_policy(4)
    q = p.with_parameters(rng.normal(size=(p.features.dim, 3)), _random_spd(rng, 3, 2.0))
    kl = p.kl(q, s)
    mp, mq = p.mean(s), q.mean(s)
    expect = torch.stack([
        kl_divergence(MultivariateNormal(mp[i], p.covariance),
                      MultivariateNormal(mq[i], q.covariance))
        for i in range(s.shape[0])])
    torch.testing.assert_close(kl, expect, rtol=1e-10, atol=1e-12)
    assert p.expected_kl(q, s) == pytest.approx(float(expect.mean()), rel=1e-12)
    assert p.expected_kl(p, s) == pytest.approx(0.0, abs=1e-12)


def test_kl_agrees_with_monte_carlo():
    p, _, rng = _random_policy(5)
    q = p.with_parameters(p.mean_weights + 0.3 * torch.from_numpy(rng.normal(size=(6, 3))),
                          _random_spd(rng, 3, 1.5))
    n = 50_000
    s = np.tile(np.array([[0.1, 0.4]]), (n, 1))
    th = p.sample(s, torch.Generator().manual_seed(1))
    diff = (p.log_prob(s, th) - q.log_prob(s, th)).numpy()
    assert abs(diff.mean() - p.expected_kl(q, s[:1])) < 5 * diff.std() / np.sqrt(n)


def test_entropy_matches_torch():
    pi, _, _ = _random_policy(6)
    expect = MultivariateNormal(torch.zeros(3, dtype=torch.float64), pi.covariance).entropy()
    assert pi.entropy() == pytest.approx(float(expect), rel=1e-12)


def test_demonstrations_bias_only_give_the_weighted_sample_moments():
    rng = np.random.default_rng(7)
    s = np.zeros((30, 1))
    th = rng.normal(size=(30, 4)) @ rng.normal(size=(4, 4)) + 2.0
    wts = rng.uniform(0.1, 3.0, size=30)
    phi = SquaredExponentialFeatures.from_data(s, 0)
    pi = ContextualGaussianPolicy.from_demonstrations(s, th, phi, weights=wts, ridge=0.0,
                                                      min_variance=0.0)
    np.testing.assert_allclose(pi.mean(s[:1]).numpy()[0], np.average(th, axis=0, weights=wts),
                               rtol=1e-12)
    # numpy's aweights use the same normaliser sum w - sum w^2 / sum w
    np.testing.assert_allclose(pi.covariance.numpy(), np.cov(th.T, aweights=wts), rtol=1e-10)


def test_demonstrations_with_se_features_are_a_ridge_regression():
    rng = np.random.default_rng(8)
    s = rng.uniform(-1, 1, size=(50, 2))
    th = np.stack([np.sin(2 * s[:, 0]), s[:, 1] ** 2], axis=1) + 0.05 * rng.normal(size=(50, 2))
    phi = SquaredExponentialFeatures.from_data(s, 10, generator=torch.Generator().manual_seed(0))
    pi = ContextualGaussianPolicy.from_demonstrations(s, th, phi, ridge=1e-3, min_variance=0.0)
    f = phi(s).numpy()
    w = np.linalg.solve(f.T @ f + 1e-3 * np.eye(f.shape[1]), f.T @ th)
    np.testing.assert_allclose(pi.mean_weights.numpy(), w, rtol=1e-8, atol=1e-10)
    e = th - f @ w
    np.testing.assert_allclose(pi.covariance.numpy(), e.T @ e / 49.0, rtol=1e-8)


def test_twelve_demonstrations_give_a_usable_exploration_covariance():
    # 12 demonstrations, 30-D contexts (eq. 9), 12 centres + bias: residuals are ~0
    rng = np.random.default_rng(9)
    s = rng.normal(size=(12, 30))
    th = rng.normal(size=(12, 10))
    phi = SquaredExponentialFeatures.from_data(s, 12)
    floor = np.array([1e-4] * 6 + [1e-3] * 4)
    pi = ContextualGaussianPolicy.from_demonstrations(s, th, phi, min_variance=floor)
    cov = pi.covariance.numpy()
    assert np.linalg.eigvalsh(cov - np.diag(floor)).min() > -1e-12
    assert np.all(np.isfinite(pi.log_prob(s, th).numpy()))
    draws = pi.sample(np.repeat(s[:1], 20_000, axis=0), torch.Generator().manual_seed(0))
    assert np.all(draws.numpy().std(0) > 0.9 * np.sqrt(floor))


def test_floor_covariance_is_the_minimal_loewner_floor():
    rng = np.random.default_rng(10)
    floor = rng.uniform(0.1, 1.0, size=4)
    for _ in range(20):
        a = rng.normal(size=(4, 2))
        cov = a @ a.T  # rank 2
        out = floor_covariance(torch.from_numpy(cov), torch.from_numpy(floor)).numpy()
        assert np.linalg.eigvalsh(out - np.diag(floor)).min() > -1e-10
        assert np.linalg.eigvalsh(out - cov).min() > -1e-10  # only ever raised
    wide = np.diag(floor) * 3.0 + 0.1 * np.ones((4, 4))
    out = floor_covariance(torch.from_numpy(wide), torch.from_numpy(floor)).numpy()
    np.testing.assert_allclose(out, wide, rtol=1e-12)
    with pytest.raises(InputError, match="all zero"):
        floor_covariance(torch.eye(2, dtype=torch.float64), torch.tensor([0.0, 1.0]))


def test_refresh_preserves_the_mean_function():
    pi, s, rng = _random_policy(11, ds=2, m=6)
    contexts = rng.normal(size=(100, 2))
    old = pi.features
    extra = SquaredExponentialFeatures.from_data(contexts, 8,
                                                 generator=torch.Generator().manual_seed(2))
    superset = SquaredExponentialFeatures(
        torch.cat([old.centres, extra.centres]), old.bandwidths, True)
    moved = pi.with_features(superset, contexts, ridge=0.0)
    np.testing.assert_allclose(moved.mean(contexts).numpy(), pi.mean(contexts).numpy(),
                               rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(moved.covariance, pi.covariance, rtol=0, atol=0)
    # with fresh centres the fit is least squares: far better than reusing w unchanged
    fresh = old.refreshed(contexts, 20, generator=torch.Generator().manual_seed(3))
    refit = pi.with_features(fresh, contexts)
    err_refit = (refit.mean(contexts) - pi.mean(contexts)).abs().max()
    naive = ContextualGaussianPolicy(2, 3, fresh, torch.zeros(21, 3, dtype=torch.float64)
                                     .index_copy(0, torch.arange(7), pi.mean_weights),
                                     pi.covariance)
    err_naive = (naive.mean(contexts) - pi.mean(contexts)).abs().max()
    assert float(err_refit) < 0.1 * float(err_naive)


def test_policies_are_immutable_and_hand_out_copies():
    pi, s, _ = _random_policy(12)
    w0, c0 = pi.mean_weights, pi.covariance
    pi.mean_weights.zero_()
    pi.covariance.zero_()
    other = pi.with_parameters(covariance=2.0 * c0)
    torch.testing.assert_close(pi.mean_weights, w0, rtol=0, atol=0)
    torch.testing.assert_close(pi.covariance, c0, rtol=0, atol=0)
    torch.testing.assert_close(other.covariance, 2.0 * c0)
    arr = w0.numpy().copy()
    pol = ContextualGaussianPolicy(2, 3, pi.features, arr, c0)
    arr[:] = 99.0
    torch.testing.assert_close(pol.mean_weights, w0, rtol=0, atol=0)


def test_json_round_trip_is_exact():
    pi, s, rng = _random_policy(13)
    back = ContextualGaussianPolicy.from_dict(json.loads(json.dumps(pi.to_dict())))
    th = rng.normal(size=(40, 3))
    torch.testing.assert_close(back.log_prob(s, th), pi.log_prob(s, th), rtol=0, atol=0)
    torch.testing.assert_close(back.covariance, pi.covariance, rtol=0, atol=0)


def test_numpy_and_torch_inputs_agree():
    pi, s, rng = _random_policy(14)
    th = rng.normal(size=(40, 3))
    torch.testing.assert_close(pi.log_prob(s, th), pi.log_prob(torch.from_numpy(s),
                                                              torch.from_numpy(th)))
    torch.testing.assert_close(pi.mean(s.astype(np.float32)), pi.mean(s.astype(np.float32)
                                                                      .astype(np.float64)))


def test_bad_inputs_raise_typed_errors():
    pi, s, _ = _random_policy(15)
    phi = pi.features
    with pytest.raises(NotPSDError, match="positive definite"):
        ContextualGaussianPolicy(2, 2, phi, covariance=np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(NotPSDError, match="symmetric"):
        ContextualGaussianPolicy(2, 2, phi, covariance=np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ShapeError, match="F x dtheta"):
        ContextualGaussianPolicy(2, 3, phi, mean_weights=np.zeros((3, 3)))
    with pytest.raises(ShapeError, match="contexts of length 2"):
        ContextualGaussianPolicy(4, 3, phi)
    with pytest.raises(InputError, match="theta_dim"):
        ContextualGaussianPolicy(2, 0, phi)
    with pytest.raises(InputError, match="features must provide"):
        ContextualGaussianPolicy(2, 3, object())  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="size 2 along axis 1"):
        pi.mean(np.zeros((3, 5)))
    with pytest.raises(ShapeError):
        pi.log_prob(s, np.zeros((39, 3)))
    with pytest.raises(NonFiniteError):
        pi.log_prob(s, np.full((40, 3), np.inf))
    with pytest.raises(ShapeError):
        ContextualGaussianPolicy.from_demonstrations(s, np.zeros((39, 3)), phi)
    with pytest.raises(InputError, match="positive sum"):
        ContextualGaussianPolicy.from_demonstrations(s, np.zeros((40, 3)), phi,
                                                     weights=np.zeros(40))
    with pytest.raises(InputError):
        ContextualGaussianPolicy.from_dict({"type": "something else"})
    with pytest.raises(ShapeError):
        pi.kl(ContextualGaussianPolicy(2, 2, phi), s)


def _ridge(f, y, d, lam, prior=None, pw=0.0):
    a = f.T @ (f * d[:, None]) + (lam + (pw if prior is not None else 0.0)) * np.eye(f.shape[1])
    b = f.T @ (y * d[:, None]) + (pw * prior if prior is not None else 0.0)
    return np.linalg.solve(a, b)


def test_trend_features_are_fitted_trend_first_then_corrections_on_the_residual():
    rng = np.random.default_rng(11)
    s = rng.normal(size=(40, 3))
    th = np.stack([np.sin(s[:, 0]) + s[:, 2], s[:, 1] * s[:, 2]], axis=1)
    d = rng.uniform(0.2, 2.0, size=40)
    prior = rng.normal(size=(1 + 1 + 6, 2))
    phi = SquaredExponentialFeatures.from_data(s, 6, linear_dims=[2],
                                               generator=torch.Generator().manual_seed(0))
    f = phi(s).numpy()
    w = fit_mean_weights(phi, phi(s), torch.as_tensor(th), torch.as_tensor(d), 1e-3,
                         torch.as_tensor(prior), 0.5).numpy()
    wt = _ridge(f[:, :2], th, d, 1e-3, prior[:2], 0.5)
    ws = _ridge(f[:, 2:], th - f[:, :2] @ wt, d, 1e-3, prior[2:], 0.5)
    np.testing.assert_allclose(w, np.vstack([wt, ws]), rtol=1e-9, atol=1e-12)
    # features without a trend are one joint fit, as before
    plain = SquaredExponentialFeatures.from_data(s, 6, generator=torch.Generator().manual_seed(0))
    fp = plain(s).numpy()
    wp = fit_mean_weights(plain, plain(s), torch.as_tensor(th), torch.as_tensor(d), 1e-3).numpy()
    np.testing.assert_allclose(wp, _ridge(fp, th, d, 1e-3), rtol=1e-9, atol=1e-12)


def test_a_trend_carries_a_linear_rule_to_contexts_far_from_the_demonstrations():
    # two objects of heights 4 and 5 cm, grasped at a height that follows the rule
    # z = 0.067 + 0.5 h; the other context dimension is pose noise
    rng = np.random.default_rng(5)
    h = np.repeat([0.04, 0.05], 6) + 1e-4 * rng.normal(size=12)
    s = np.c_[0.01 * rng.normal(size=12), h]
    z = (0.067 + 0.5 * h)[:, None]
    new = np.array([[0.0, 0.02], [0.0, 0.09]])  # a flat and a tall object
    truth = 0.067 + 0.5 * new[:, 1]
    gen = torch.Generator().manual_seed(0)
    trend = SquaredExponentialFeatures.from_data(s, 12, linear_dims=[1], generator=gen)
    pi = ContextualGaussianPolicy.from_demonstrations(s, z, trend, min_variance=1e-8)
    np.testing.assert_allclose(pi.mean(new).numpy()[:, 0], truth, atol=1e-4)
    # without it the mean falls back towards the bias away from the centres
    plain = SquaredExponentialFeatures.from_data(s, 12, generator=torch.Generator().manual_seed(0))
    off = ContextualGaussianPolicy.from_demonstrations(s, z, plain, min_variance=1e-8)
    assert np.abs(off.mean(new).numpy()[:, 0] - truth).max() > 5e-3
