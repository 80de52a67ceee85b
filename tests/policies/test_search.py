"""Tests of episodic contextual REPS and RWR.

Oracles: finite differences of the dual, the KL bound and the dual's optimality conditions on
many random problems, an independent plain-episodic REPS (root finding on eta), numpy's
weighted covariance, the closed-form weights of RWR, affine invariance, and a contextual
problem with a known non-linear optimum theta*(s) and a closed-form expected return.
"""

import math

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from scipy.optimize import brentq

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.policies import (
    REPS,
    RWR,
    ContextualGaussianPolicy,
    PolicyUpdate,
    SquaredExponentialFeatures,
    model_batch,
    reps_dual,
    sample_kl,
)


def _independent_kl(p):
    p = np.asarray(p, dtype=np.float64)
    p = p / p.sum()
    nz = p[p > 0]
    return float(np.sum(nz * np.log(len(p) * nz)))


def _problem(seed, n=None, ds=None, dt=None):
    rng = np.random.default_rng(seed)
    n = n or int(rng.integers(10, 300))
    ds = ds or int(rng.integers(1, 6))
    dt = dt or int(rng.integers(1, 6))
    s = rng.normal(size=(n, ds))
    phi = SquaredExponentialFeatures.from_data(
        s, int(rng.integers(0, 15)), generator=torch.Generator().manual_seed(seed))
    pi = ContextualGaussianPolicy(ds, dt, phi, rng.normal(size=(phi.dim, dt)), np.eye(dt))
    th = pi.sample(s, torch.Generator().manual_seed(seed)).numpy()
    kind = seed % 4
    if kind == 0:
        ret = -np.sum((th - np.sin(s[:, :1])) ** 2, axis=1)
    elif kind == 1:
        ret = rng.standard_cauchy(n)  # heavy tails
    elif kind == 2:
        ret = (rng.uniform(size=n) < 0.3).astype(float)  # binary, as from a human judge
    else:
        ret = rng.normal(size=n) * 10.0 ** rng.uniform(-8, 8) + 10.0 ** rng.uniform(-8, 8)
    return pi, s, th, ret


# ------------------------------------------------------------------------------ the dual
@pytest.mark.parametrize("seed", range(12))
def test_dual_gradient_matches_central_differences(seed):
    rng = np.random.default_rng(seed)
    n, f = int(rng.integers(5, 200)), int(rng.integers(1, 12))
    ret = rng.normal(size=n) * rng.uniform(0.1, 3)
    phi = rng.normal(size=(n, f))
    x = np.concatenate([[10.0 ** rng.uniform(-1.5, 1)], 0.3 * rng.normal(size=f)])
    val, grad = reps_dual(x, ret, phi, 0.3)
    assert np.isfinite(val)
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    fd = np.empty_like(x)
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h[k]
        up, down = reps_dual(x + e, ret, phi, 0.3)[0], reps_dual(x - e, ret, phi, 0.3)[0]
        fd[k] = (up - down) / (2 * h[k])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)


def test_dual_eta_gradient_is_epsilon_minus_the_sample_kl():
    rng = np.random.default_rng(0)
    ret, phi = rng.normal(size=50), rng.normal(size=(50, 3))
    x = np.array([0.4, 0.1, -0.2, 0.3])
    _, grad = reps_dual(x, ret, phi, 0.3)
    p = np.exp((ret - phi @ x[1:]) / 0.4)
    assert grad[0] == pytest.approx(0.3 - _independent_kl(p), rel=1e-10)


def test_dual_is_finite_at_the_eta_bound_and_for_huge_spreads():
    ret = np.array([0.0, -1.0, -1e6, -3.0])
    for eta in (1e-8, 1e-3, 1e8):
        val, grad = reps_dual(np.array([eta]), ret, np.zeros((4, 0)), 0.3)
        assert np.isfinite(val) and np.all(np.isfinite(grad))


# ------------------------------------------------------------------------- REPS: KL bound
def test_reps_respects_the_kl_bound_on_many_random_problems():
    binding = 0
    for seed in range(80):
        pi, s, th, ret = _problem(seed)
        eps = [0.05, 0.3, 1.0][seed % 3]
        out = REPS(epsilon=eps).update(pi, s, th, ret)
        assert isinstance(out, PolicyUpdate)
        assert out.converged, out.message
        p = out.weights.numpy()
        assert p.sum() == pytest.approx(1.0, abs=1e-12)
        # the reported KL is the sample-based KL(p || uniform) of the returned weights ...
        assert out.kl == pytest.approx(_independent_kl(p), rel=1e-9, abs=1e-12)
        # ... and it is bounded by epsilon
        assert out.kl <= eps * (1 + 1e-9) + 1e-12
        assert out.effective_sample_size == pytest.approx(1.0 / np.sum(p**2), rel=1e-12)
        assert 1.0 - 1e-9 <= out.effective_sample_size <= len(p) + 1e-9
        # where the bound is active it is met (dual optimal in eta), not merely respected
        if out.eta / (ret.max() - ret.min()) > 1e-6:
            binding += 1
            assert out.kl == pytest.approx(eps, rel=1e-3)
        # the optimum in v matches the value features' means (nabla_v g = 0) along the
        # leading (n - 1) // 4 principal directions V may use by default (all, once n is large)
        centred = pi.features(s).numpy() - pi.features(s).numpy().mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        k = min(int(np.sum(sv > 1e-8 * max(1.0, sv[0]))), (len(p) - 1) // 4)
        scale = sv[:k] / np.sqrt(len(p))  # std of each principal coordinate
        np.testing.assert_allclose((p @ centred) @ vt[:k].T / scale, 0.0, atol=1e-6)
        assert np.all(np.isfinite(out.policy.covariance.numpy()))
        assert out.gaussian_kl == pytest.approx(out.policy.expected_kl(pi, s), rel=1e-12)
    assert binding > 40


def test_unrestricted_value_function_matches_every_feature_mean():
    for seed in (5, 6, 23, 29):  # includes n = 20 rollouts with 10 features
        pi, s, th, ret = _problem(seed)
        eps = [0.05, 0.3, 1.0][seed % 3]
        out = REPS(epsilon=eps, value_rank=None).update(pi, s, th, ret)
        assert out.converged, out.message
        assert out.kl <= eps * (1 + 1e-9)
        phi_v = pi.features(s).numpy()
        np.testing.assert_allclose(out.weights.numpy() @ phi_v, phi_v.mean(axis=0), atol=2e-6)


def test_a_window_of_twelve_demonstrations_with_thirteen_features_still_updates():
    rng = np.random.default_rng(2)
    s = rng.normal(size=(12, 30))
    phi = SquaredExponentialFeatures.from_data(s, 12)
    pi = ContextualGaussianPolicy(30, 10, phi)
    th = pi.sample(s, torch.Generator().manual_seed(0)).numpy()
    ret = -np.sum(th**2, axis=1)
    out = REPS(epsilon=0.3).update(pi, s, th, ret)
    assert out.converged and out.kl == pytest.approx(0.3, rel=1e-3)
    # with the paper's unrestricted V the only feature-matching weights are uniform
    full = REPS(epsilon=0.3, value_rank=None).update(pi, s, th, ret)
    assert full.converged
    np.testing.assert_allclose(full.weights.numpy(), np.full(12, 1 / 12), atol=1e-6)


def test_constant_context_is_plain_episodic_reps():
    n, dt, eps = 150, 4, 0.3
    s = np.zeros((n, 1))
    phi = SquaredExponentialFeatures.from_data(s, 6)  # all features constant
    old_cov = np.diag([1.0, 0.5, 2.0, 0.3])
    pi = ContextualGaussianPolicy(1, dt, phi, covariance=old_cov)
    th = pi.sample(s, torch.Generator().manual_seed(0)).numpy()
    ret = -np.sum((th - 1.0) ** 2, axis=1)
    out = REPS(epsilon=eps).update(pi, s, th, ret)
    # independent plain episodic REPS: the eta with KL(softmax(R / eta) || u) = epsilon
    r = ret - ret.max()

    def kl_minus_eps(log_eta):
        return _independent_kl(np.exp(r / math.exp(log_eta))) - eps

    eta = math.exp(brentq(kl_minus_eps, -20, 20, xtol=1e-14))
    d = np.exp(r / eta)
    np.testing.assert_allclose(out.weights.numpy(), d / d.sum(), rtol=1e-5, atol=1e-12)
    assert out.eta == pytest.approx(eta, rel=1e-5)
    mean = np.average(th, axis=0, weights=d)
    np.testing.assert_allclose(out.policy.mean(s[:1]).numpy()[0], mean, rtol=1e-4, atol=1e-6)
    cov = 0.5 * old_cov + 0.5 * np.cov(th.T, aweights=d)
    np.testing.assert_allclose(out.policy.covariance.numpy(), cov, rtol=1e-4, atol=1e-7)


def test_full_blend_is_plain_weighted_ml_and_half_blend_averages():
    pi, s, th, ret = _problem(3, n=120, ds=1, dt=3)
    s = np.zeros_like(s)
    pi = ContextualGaussianPolicy(1, 3, SquaredExponentialFeatures.from_data(s, 0),
                                  covariance=np.eye(3))
    full = RWR(covariance_blend=1.0, ridge=0.0).update(pi, s, th, ret)
    half = RWR(covariance_blend=0.5, ridge=0.0).update(pi, s, th, ret)
    d = full.weights.numpy()
    np.testing.assert_allclose(full.policy.covariance.numpy(), np.cov(th.T, aweights=d),
                               rtol=1e-10)
    np.testing.assert_allclose(half.policy.covariance.numpy(),
                               0.5 * np.eye(3) + 0.5 * np.cov(th.T, aweights=d), rtol=1e-10)


def test_mean_update_is_the_weighted_ridge_regression():
    pi, s, th, ret = _problem(4, n=90, ds=2, dt=2)
    out = REPS(epsilon=0.3, ridge=1e-3).update(pi, s, th, ret)
    f = pi.features(s).numpy()
    d = out.weights.numpy() * len(ret)  # mean 1
    w = np.linalg.solve(f.T @ (d[:, None] * f) + 1e-3 * np.eye(f.shape[1]),
                        f.T @ (d[:, None] * th))
    np.testing.assert_allclose(out.policy.mean_weights.numpy(), w, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("algorithm", [REPS, RWR])
def test_prior_weight_is_a_ridge_towards_the_old_mean_weights(algorithm):
    pi, s, th, ret = _problem(5, n=60, ds=2, dt=2)
    lam = 7.5
    out = algorithm(ridge=1e-3, prior_weight=lam).update(pi, s, th, ret)
    f = pi.features(s).numpy()
    d = out.weights.numpy() * len(ret)
    w0 = pi.mean_weights.numpy()
    # the normal equations of sum d ||th - f w||^2 + ridge ||w||^2 + lam ||w - w0||^2
    w = np.linalg.solve(f.T @ (d[:, None] * f) + (1e-3 + lam) * np.eye(f.shape[1]),
                        f.T @ (d[:, None] * th) + lam * w0)
    np.testing.assert_allclose(out.policy.mean_weights.numpy(), w, rtol=1e-8, atol=1e-10)
    # the limits: no pull is the plain update, an overwhelming pull keeps the old mean
    plain = algorithm(ridge=1e-3).update(pi, s, th, ret)
    zero = algorithm(ridge=1e-3, prior_weight=0.0).update(pi, s, th, ret)
    np.testing.assert_array_equal(zero.policy.mean_weights.numpy(),
                                  plain.policy.mean_weights.numpy())
    stiff = algorithm(ridge=0.0, prior_weight=1e12).update(pi, s, th, ret)
    np.testing.assert_allclose(stiff.policy.mean_weights.numpy(), w0, atol=1e-6)


def test_prior_weight_keeps_the_mean_where_the_window_has_no_rollouts():
    # a policy that knows two context regions; the window holds rollouts of only one
    rng = np.random.default_rng(0)
    left, right = rng.normal(-3, 0.3, (40, 1)), rng.normal(3, 0.3, (40, 1))
    phi = SquaredExponentialFeatures.from_data(np.vstack([left, right]), 12,
                                               generator=torch.Generator().manual_seed(0))
    target = lambda x: np.where(x < 0, 1.0, -1.0)  # noqa: E731
    pi = ContextualGaussianPolicy.from_demonstrations(
        np.vstack([left, right]), target(np.vstack([left, right])), phi, ridge=1e-6,
        min_variance=0.01)
    th = pi.sample(left, torch.Generator().manual_seed(1)).numpy()
    ret = -np.abs(th - 1.0).ravel()
    far = np.full((1, 1), 3.0)
    before = float(pi.mean(far))
    plain = REPS(epsilon=0.3).update(pi, left, th, ret).policy
    kept = REPS(epsilon=0.3, prior_weight=5.0).update(pi, left, th, ret).policy
    assert abs(before + 1.0) < 0.05
    assert abs(float(kept.mean(far)) - before) < 0.05
    assert abs(float(plain.mean(far)) - before) > 0.3  # what the pull prevents


# ---------------------------------------------------------------------------- RWR
def test_rwr_weights_are_osas_closed_form_and_may_exceed_the_bound():
    rng = np.random.default_rng(5)
    n = 500
    s = np.zeros((n, 1))
    pi = ContextualGaussianPolicy(1, 2, SquaredExponentialFeatures.from_data(s, 0))
    th = rng.normal(size=(n, 2))
    ret = rng.uniform(size=n)
    for beta in (1.0, 10.0):
        out = RWR(beta=beta).update(pi, s, th, ret)
        d = np.exp(beta * (ret - ret.max()) / (ret.max() - ret.min()))
        np.testing.assert_allclose(out.weights.numpy(), d / d.sum(), rtol=1e-12)
        assert out.kl == pytest.approx(_independent_kl(d), rel=1e-10)
        assert out.eta == pytest.approx((ret.max() - ret.min()) / beta, rel=1e-12)
    # with beta = 10 on uniform returns the weights' KL is about 1.4 nats, far above 0.3
    assert out.kl > 1.0
    assert REPS(epsilon=0.3).update(pi, s, th, ret).kl <= 0.3 + 1e-9


# -------------------------------------------------------------- scale, shift, extremes
@pytest.mark.parametrize("algorithm", [REPS(epsilon=0.3), RWR()], ids=["REPS", "RWR"])
def test_weights_are_invariant_to_affine_scaling_of_returns(algorithm):
    pi, s, th, ret = _problem(8, n=100, ds=2, dt=3)
    ret = ret - ret.mean()
    ref = algorithm.update(pi, s, th, ret)
    for a in (1e-8, 1e-3, 7.0, 1e8):
        for b in (0.0, -3.0 * a, 50.0 * a):
            out = algorithm.update(pi, s, th, a * ret + b)
            np.testing.assert_allclose(out.weights.numpy(), ref.weights.numpy(),
                                       rtol=1e-6, atol=1e-12)
            assert out.eta == pytest.approx(a * ref.eta, rel=1e-5)
            torch.testing.assert_close(out.policy.mean_weights, ref.policy.mean_weights,
                                       rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("algorithm", [REPS(epsilon=0.3), RWR()], ids=["REPS", "RWR"])
def test_no_nan_or_overflow_for_returns_from_1e_minus_8_to_1e8(algorithm):
    rng = np.random.default_rng(9)
    pi, s, th, _ = _problem(9, n=200, ds=3, dt=4)
    cases = [
        10.0 ** rng.uniform(-8, 8, size=200),  # every magnitude at once
        -(10.0 ** rng.uniform(-8, 8, size=200)),
        1e-8 * rng.normal(size=200),
        1e8 * rng.normal(size=200),
        1e8 + rng.normal(size=200),  # large offset, unit spread
        np.where(rng.uniform(size=200) < 0.5, 1e300, -1e300),  # beyond float range differences
    ]
    for ret in cases:
        out = algorithm.update(pi, s, th, ret)
        assert out.converged, out.message
        assert np.all(np.isfinite(out.weights.numpy()))
        assert np.isfinite(out.kl) and out.eta > 0
        assert np.all(np.isfinite(out.policy.mean_weights.numpy()))
        assert np.all(np.isfinite(out.policy.covariance.numpy()))
        if isinstance(algorithm, REPS):
            assert out.kl <= 0.3 + 1e-9


def test_equal_returns_give_uniform_weights():
    pi, s, th, _ = _problem(10, n=40, ds=2, dt=2)
    out = REPS().update(pi, s, th, np.full(40, 3.5))
    assert out.converged and out.eta == math.inf and out.kl == 0.0
    np.testing.assert_allclose(out.weights.numpy(), np.full(40, 1 / 40), rtol=1e-14)


# -------------------------------------------------------------------------- failures
def test_failed_dual_keeps_the_old_policy():
    pi, s, th, ret = _problem(11, n=150, ds=3, dt=2)
    out = REPS(epsilon=0.3, max_iterations=1).update(pi, s, th, ret)
    assert not out.converged
    assert out.policy is pi
    assert "not solved" in out.message and "old policy is kept" in out.message
    assert out.gaussian_kl == 0.0
    ok = REPS(epsilon=0.3).update(pi, s, th, ret)
    assert ok.converged and ok.policy is not pi


# ----------------------------------------------------------------- inputs not mutated
@pytest.mark.parametrize("algorithm", [REPS(), RWR()], ids=["REPS", "RWR"])
@pytest.mark.parametrize("as_torch", [False, True])
def test_inputs_are_not_mutated(algorithm, as_torch):
    pi, s, th, ret = _problem(12, n=60, ds=2, dt=3)
    args = [s, th, ret]
    if as_torch:
        args = [torch.from_numpy(a.copy()) for a in args]
    copies = [a.clone() if as_torch else a.copy() for a in args]
    w0, c0 = pi.mean_weights, pi.covariance
    out = algorithm.update(pi, *args)
    for a, c in zip(args, copies, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    torch.testing.assert_close(pi.mean_weights, w0, rtol=0, atol=0)
    torch.testing.assert_close(pi.covariance, c0, rtol=0, atol=0)
    out.weights.zero_()  # the result owns its tensors
    np.testing.assert_array_equal(np.asarray(args[2]), np.asarray(copies[2]))


def test_numpy_and_torch_inputs_give_the_same_update():
    pi, s, th, ret = _problem(13, n=80, ds=2, dt=2)
    a = REPS().update(pi, s, th, ret)
    b = REPS().update(pi, torch.from_numpy(s), torch.from_numpy(th), torch.from_numpy(ret))
    torch.testing.assert_close(a.policy.covariance, b.policy.covariance, rtol=0, atol=0)


# ------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_typed_errors():
    pi, s, th, ret = _problem(14, n=30, ds=2, dt=3)
    reps = REPS()
    with pytest.raises(ShapeError, match="size 2 along axis 1"):
        reps.update(pi, s[:, :1], th, ret)
    with pytest.raises(ShapeError, match="thetas"):
        reps.update(pi, s, th[:-1], ret)
    with pytest.raises(ShapeError, match="reshape"):
        reps.update(pi, s, th, ret[:, None])
    with pytest.raises(InputError, match="at least 2"):
        reps.update(pi, s[:1], th[:1], ret[:1])
    with pytest.raises(NonFiniteError):
        reps.update(pi, s, th, np.where(np.arange(30) == 3, np.nan, ret))
    with pytest.raises(InputError, match="ContextualGaussianPolicy"):
        reps.update("policy", s, th, ret)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="epsilon"):
        REPS(epsilon=0.0)
    with pytest.raises(InputError, match="covariance_blend"):
        REPS(covariance_blend=1.5)
    with pytest.raises(InputError, match="beta"):
        RWR(beta=-1.0)
    with pytest.raises(InputError, match="max_iterations"):
        REPS(max_iterations=0)
    with pytest.raises(InputError, match="value_rank"):
        REPS(value_rank=-1)
    with pytest.raises(InputError, match="max_policy_kl"):
        RWR(max_policy_kl=0.0)
    other = SquaredExponentialFeatures.from_data(np.zeros((5, 4)), 2)
    with pytest.raises(InputError, match="value_features"):
        REPS(value_features=other).update(pi, s, th, ret)


# ------------------------------------------------------------ contextual learning curve
def _theta_star(s):
    return np.stack([np.sin(3.0 * s[:, 0]), 0.5 * np.cos(2.0 * s[:, 0])], axis=1)


def _expected_return(pi, grid):
    """E_s E_theta[-||theta - theta*(s)||^2] = -mean ||mu(s) - theta*(s)||^2 - tr(Sigma)."""
    err = pi.mean(grid).numpy() - _theta_star(grid)
    return float(-np.mean(np.sum(err**2, axis=1)) - np.trace(pi.covariance.numpy()))


def _nonlinear_start(seed):
    """A generator, a numpy rng, the context grid and a broad initial policy (12 SE
    features on [-1, 1]) for the problem of theta*(s)."""
    g = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(seed)
    grid = np.linspace(-1, 1, 101)[:, None]
    phi = SquaredExponentialFeatures.from_data(rng.uniform(-1, 1, size=(200, 1)), 12,
                                               generator=g)
    return g, rng, grid, ContextualGaussianPolicy(1, 2, phi, covariance=0.5 * np.eye(2))


@pytest.mark.parametrize("algorithm", [REPS(epsilon=0.3), RWR()], ids=["REPS", "RWR"])
def test_contextual_learning_converges_near_the_nonlinear_optimum(algorithm):
    g, rng, grid, pi = _nonlinear_start(0)
    curve = [_expected_return(pi, grid)]
    for _ in range(40):
        s = rng.uniform(-1, 1, size=(100, 1))
        th = pi.sample(s, g).numpy()
        ret = -np.sum((th - _theta_star(s)) ** 2, axis=1)
        out = algorithm.update(pi, s, th, ret)
        assert out.converged, out.message
        pi = out.policy
        curve.append(_expected_return(pi, grid))
    assert curve[0] < -1.0
    assert curve[10] > curve[0] + 0.5  # improves early ...
    assert curve[-1] > -0.03  # ... and ends near the optimum (0)
    err = np.abs(pi.mean(grid).numpy() - _theta_star(grid)).max(axis=1)
    assert np.median(err) < 0.05
    if isinstance(algorithm, REPS):
        # REPS keeps improving and fits theta*(s) everywhere but at the edges of the data;
        # RWR's greedy weights (ESS ~ 10%) let the edges drift once Sigma has collapsed
        assert curve[-1] > curve[10]
        assert err[5:-5].max() < 0.1


def test_sample_kl_helper():
    assert sample_kl(np.full(7, 1 / 7)) == pytest.approx(0.0, abs=1e-15)
    assert sample_kl(np.array([1.0, 0.0, 0.0, 0.0])) == pytest.approx(math.log(4))


def test_docstring_examples_run():
    import doctest

    import hgrasp_torch.policies.features as features
    import hgrasp_torch.policies.gaussian as gaussian
    import hgrasp_torch.policies.search as search
    import hgrasp_torch.policies.window as window

    for module in (features, gaussian, search, window):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0, module.__name__
        assert result.attempted > 0, module.__name__


@settings(max_examples=60, deadline=None)
@given(
    ret=hnp.arrays(np.float64, st.integers(2, 40),
                   elements=st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False)),
    eps=st.floats(0.01, 2.0),
)
def test_reps_is_robust_to_arbitrary_finite_returns(ret, eps):
    n = ret.shape[0]
    s = np.linspace(-1, 1, n)[:, None]
    phi = SquaredExponentialFeatures.from_data(s, 5, generator=torch.Generator().manual_seed(0))
    pi = ContextualGaussianPolicy(1, 2, phi)
    th = np.stack([np.cos(7 * s[:, 0]), np.sin(5 * s[:, 0])], axis=1)
    keep = ret.copy()
    out = REPS(epsilon=eps).update(pi, s, th, ret)
    np.testing.assert_array_equal(ret, keep)
    assert out.converged, out.message
    assert np.all(np.isfinite(out.weights.numpy()))
    assert out.kl <= eps * (1 + 1e-9) + 1e-12
    assert np.all(np.isfinite(out.policy.covariance.numpy()))


def test_non_contextual_reps_agrees_with_mushroom_rl_when_installed():
    # an independent implementation (MushroomRL 1.10.2's REPS: 1-D dual in eta, weighted ML
    # of a full-covariance Gaussian); ours with blend 1 and no ridge is the same update
    pytest.importorskip("mushroom_rl")
    from mushroom_rl.algorithms.policy_search import REPS as MushroomREPS
    from mushroom_rl.core import MDPInfo
    from mushroom_rl.distributions import GaussianCholeskyDistribution
    from mushroom_rl.utils.spaces import Box

    rng = np.random.default_rng(21)
    d, n = 4, 120
    theta = rng.normal(size=(n, d))
    ret = -np.sum((theta - 0.7) ** 2, axis=1)
    dist = GaussianCholeskyDistribution(np.zeros(d), np.eye(d))
    info = MDPInfo(Box(-np.ones(1), np.ones(1)), Box(-np.ones(d), np.ones(d)), 1.0, 1)
    MushroomREPS(info, dist, None, 0.3)._update(ret.copy(), theta)
    s = np.zeros((n, 1))
    pi = ContextualGaussianPolicy(1, d, SquaredExponentialFeatures.from_data(s, 0))
    out = REPS(epsilon=0.3, ridge=0.0, covariance_blend=1.0).update(pi, s, theta, ret)
    np.testing.assert_allclose(out.policy.mean(s[:1]).numpy()[0], dist._mu, rtol=1e-4,
                               atol=1e-5)
    np.testing.assert_allclose(out.policy.covariance.numpy(),
                               dist._chol_sigma @ dist._chol_sigma.T, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("algorithm", [REPS, RWR], ids=["REPS", "RWR"])
def test_max_policy_kl_bounds_the_realised_gaussian_kl(algorithm):
    shortened = 0
    for seed in range(16):
        pi, s, th, ret = _problem(seed)
        bound = 0.1
        free = algorithm(max_policy_kl=None).update(pi, s, th, ret)
        out = algorithm(max_policy_kl=bound).update(pi, s, th, ret)
        assert out.converged, out.message
        # the reported value is recomputed independently by the policy's closed-form KL
        assert out.gaussian_kl == pytest.approx(out.policy.expected_kl(pi, s), rel=1e-10)
        assert out.gaussian_kl <= bound * (1 + 1e-9)
        if free.gaussian_kl > bound:
            shortened += 1
            assert "step shortened" in out.message
            assert out.gaussian_kl == pytest.approx(bound, rel=1e-6)  # the largest step
        else:
            torch.testing.assert_close(out.policy.covariance, free.policy.covariance)
    assert shortened > 3


# ------------------------------------------------------------ model draws and their mass
@pytest.mark.parametrize("algorithm", [REPS, RWR])
def test_mass_sets_how_much_the_samples_weigh_against_the_ridge_and_the_pull(algorithm):
    pi, s, th, ret = _problem(6, n=80, ds=2, dt=2)
    lam, mass = 5.0, 12.0
    search = algorithm(ridge=1e-3, prior_weight=lam)
    out = search.update(pi, s, th, ret, mass=mass)
    f = pi.features(s).numpy()
    d = out.weights.numpy() * mass  # the weights sum to the mass, not to n
    w0 = pi.mean_weights.numpy()
    w = np.linalg.solve(f.T @ (d[:, None] * f) + (1e-3 + lam) * np.eye(f.shape[1]),
                        f.T @ (d[:, None] * th) + lam * w0)
    np.testing.assert_allclose(out.policy.mean_weights.numpy(), w, rtol=1e-8, atol=1e-10)
    # the mass changes the mean's fit only: the same weights, and the covariance is the
    # weighted residual covariance about that mean with weights of mean 1, blended half
    plain = search.update(pi, s, th, ret)
    np.testing.assert_array_equal(out.weights.numpy(), plain.weights.numpy())
    p = out.weights.numpy()
    e = th - f @ w
    ml = (p[:, None] * e).T @ e / (1.0 - np.sum(p**2))
    np.testing.assert_allclose(out.policy.covariance.numpy(),
                               0.5 * pi.covariance.numpy() + 0.5 * ml, rtol=1e-9)
    same = search.update(pi, s, th, ret, mass=float(len(ret)))
    np.testing.assert_allclose(same.policy.mean_weights.numpy(),
                               plain.policy.mean_weights.numpy(), rtol=1e-12, atol=1e-15)
    for bad in (0.0, -3.0, math.inf, math.nan):
        with pytest.raises(InputError, match="mass"):
            search.update(pi, s, th, ret, mass=bad)


def test_model_batch_scores_the_policys_draws_with_the_model():
    pi, s, _, _ = _problem(3, n=7, ds=2, dt=3)
    calls = []

    def predict(th, ctx):
        calls.append(th.shape[0])
        return -(th**2).sum(1) + ctx[:, 0]

    clip = lambda th: th.clamp(-0.5, 0.5)  # noqa: E731
    out = model_batch(pi, s, 4, predict, torch.Generator().manual_seed(11), transform=clip)
    s_rep = np.repeat(s, 4, axis=0)  # each context's draws together
    np.testing.assert_array_equal(out.contexts.numpy(), s_rep)
    draws = pi.sample(s_rep, torch.Generator().manual_seed(11)).clamp(-0.5, 0.5)
    np.testing.assert_array_equal(out.thetas.numpy(), draws.numpy())
    # the model scored what is returned (the transformed draws), all at once
    assert calls == [28]
    expected = -(out.thetas.numpy() ** 2).sum(1) + s_rep[:, 0]
    np.testing.assert_allclose(out.returns.numpy(), expected, rtol=1e-12)


def test_model_batch_draws_follow_the_policy():
    # Monte Carlo: the draws at one context have the policy's mean and covariance
    rng = np.random.default_rng(4)
    s = rng.normal(size=(1, 2))
    phi = SquaredExponentialFeatures.from_data(rng.normal(size=(30, 2)), 5,
                                               generator=torch.Generator().manual_seed(0))
    cov = np.array([[0.5, 0.2], [0.2, 0.3]])
    pi = ContextualGaussianPolicy(2, 2, phi, rng.normal(size=(phi.dim, 2)), cov)
    out = model_batch(pi, s, 20000, lambda th, c: th[:, 0], torch.Generator().manual_seed(2))
    th = out.thetas.numpy()
    mu = pi.mean(s).numpy()[0]
    np.testing.assert_allclose(th.mean(0), mu, atol=4 * np.sqrt(0.5 / 20000))
    np.testing.assert_allclose(np.cov(th.T), cov, atol=0.02)


def test_model_batch_rejects_bad_draw_counts_and_bad_predictions():
    pi, s, _, _ = _problem(2, n=5, ds=1, dt=2)
    ok = lambda th, c: th[:, 0]  # noqa: E731
    for bad in (0, -1, True, 2.5):
        with pytest.raises(InputError, match="per_context"):
            model_batch(pi, s, bad, ok)
    with pytest.raises(NonFiniteError):
        model_batch(pi, s, 2, lambda th, c: th[:, 0] * math.nan)
    with pytest.raises(InputError, match="returns for"):
        model_batch(pi, s, 2, lambda th, c: th[:3, 0])


@pytest.mark.parametrize("algorithm", [REPS(epsilon=0.3), RWR()], ids=["REPS", "RWR"])
def test_updates_on_an_exact_return_model_converge_near_the_nonlinear_optimum(algorithm):
    # the problem of theta*(s) above, with the expected return itself as the model: few
    # contexts a window, many draws each, weighing as many rollouts as contexts
    g, rng, grid, pi = _nonlinear_start(1)
    star = lambda c: torch.as_tensor(_theta_star(c.numpy()))  # noqa: E731
    model = lambda th, c: -((th - star(c)) ** 2).sum(1)  # noqa: E731
    start = _expected_return(pi, grid)
    for _ in range(40):
        s = rng.uniform(-1, 1, size=(20, 1))
        batch = model_batch(pi, s, 25, model, g)
        out = algorithm.update(pi, batch.contexts, batch.thetas, batch.returns, mass=20.0)
        assert out.converged, out.message
        pi = out.policy
    assert start < -1.0
    assert _expected_return(pi, grid) > -0.1
