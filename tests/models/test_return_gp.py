"""ReturnGP: renormalisation, exact conditioning, checkpoints, posteriors, input errors,
growing data sets (its fit: test_fit.py)."""

from __future__ import annotations

import io

import pytest
import torch
from botorch.acquisition import UpperConfidenceBound

from hgrasp_torch.exceptions import ConfigError, InputError, NonFiniteError, ShapeError
from hgrasp_torch.models import ReturnGP, ReturnGPCheckpoint

D64 = torch.float64


def _data(n: int, d: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, d, generator=g, dtype=D64)
    r = torch.sin(4 * z[:, 0]) + z[:, 1:].sum(-1) + 0.05 * torch.randn(n, generator=g, dtype=D64)
    return z, r


def test_renormalisation_keeps_the_raw_model():
    z, r = _data(40, 3, seed=3)
    gp = ReturnGP(z, r, ard=True)
    gp.fit()
    x = torch.rand(6, 1, 3, dtype=D64)
    before = gp.posterior(x)
    # new data far outside the old range changes every normalisation statistic
    z2 = torch.cat([z, torch.tensor([[3.0, -2.0, 5.0]], dtype=D64)])
    r2 = torch.cat([r, torch.tensor([10.0], dtype=D64)])
    old_scale = gp.x_scale.clone()
    gp._renormalise(gp._normalisation_for(z2, r2))
    assert not torch.allclose(gp.x_scale, old_scale)
    gp._install_data(z, r)  # same data, new statistics
    after = gp.posterior(x)
    assert torch.allclose(before.mean, after.mean, rtol=1e-6, atol=1e-8)
    assert torch.allclose(before.variance, after.variance, rtol=1e-6, atol=1e-10)


def test_condition_on_without_refit_is_exact_conditioning():
    z, r = _data(30, 2, seed=4)
    gp = ReturnGP(z[:-3], r[:-3])
    gp.fit()
    vec = gp.raw_vector()
    gp.condition_on(z[-3:], r[-3:], refit=False)
    assert gp.n_train == 30
    assert (gp.raw_vector() == vec).all()
    p = gp.posterior(z[-3:].unsqueeze(-2))
    # at an observed input the latent variance is at most the noise
    assert torch.all(p.variance.reshape(-1) <= gp.hyperparameters.noise * 1.0001)
    fantasy = gp.condition_on_observations(z[:1], r[:1].unsqueeze(-1))
    assert fantasy.n_train == 31 and gp.n_train == 30


def test_checkpoint_round_trip_weights_only():
    z, r = _data(25, 3, seed=6)
    gp = ReturnGP(z, r, ard=True, input_bounds=torch.tensor([[0.0] * 3, [1.0] * 3]))
    gp.fit()
    buf = io.BytesIO()
    torch.save(gp.checkpoint().as_dict(), buf)
    buf.seek(0)
    data = torch.load(buf, weights_only=True)
    gp2 = ReturnGP.from_checkpoint(data)
    assert isinstance(gp.checkpoint(), ReturnGPCheckpoint)
    x = torch.rand(5, 1, 3, dtype=D64)
    assert torch.allclose(gp.posterior(x).mean, gp2.posterior(x).mean, atol=1e-12)
    assert torch.allclose(gp.posterior(x).variance, gp2.posterior(x).variance, atol=1e-12)
    assert gp2.fitted and gp2.config == gp.config
    # the restored model keeps learning
    assert gp2.condition_on(z[:1] * 0.5, r[:1]).success


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_posterior_shapes_and_dtypes(dtype, batch):
    z, r = _data(15, 2, seed=7)
    gp = ReturnGP(z, r)
    x = torch.rand(*batch, 4, 2, dtype=dtype)
    p = gp.posterior(x)
    assert p.mean.shape == (*batch, 4, 1) and p.mean.dtype == dtype
    ref = gp.posterior(x.double())
    assert torch.allclose(p.mean.double(), ref.mean, atol=1e-5)
    assert gp.num_outputs == 1
    # a BoTorch acquisition casts its model to X's dtype: the GP stays float64
    ucb = UpperConfidenceBound(gp, beta=1.0)(x.reshape(-1, 1, 2))
    assert ucb.dtype == dtype
    gp.float()
    assert gp.train_Z_raw.dtype == D64 and gp.covar_module.outputscale.dtype == D64
    assert gp.train_inputs[0].dtype == D64


def test_bad_training_data_and_options():
    with pytest.raises(ShapeError, match="n x d"):
        ReturnGP(torch.rand(5, dtype=D64), torch.rand(5, dtype=D64))
    with pytest.raises(ShapeError, match="train_R must have shape"):
        ReturnGP(torch.rand(5, 2, dtype=D64), torch.rand(4, dtype=D64))
    with pytest.raises(NonFiniteError):
        ReturnGP(torch.tensor([[0.0, float("nan")]], dtype=D64), torch.ones(1, dtype=D64))
    with pytest.raises(InputError, match="dtype"):
        ReturnGP(torch.ones(3, 2, dtype=torch.int32), torch.ones(3, dtype=D64))
    with pytest.raises(ConfigError, match="unknown ReturnGP option"):
        ReturnGP(torch.rand(3, 2, dtype=D64), torch.rand(3, dtype=D64), warm_iters=3)
    with pytest.raises(ConfigError, match="mean"):
        ReturnGP(torch.rand(3, 2, dtype=D64), torch.rand(3, dtype=D64), mean="linear")
    with pytest.raises(ShapeError, match="input_bounds"):
        ReturnGP(torch.rand(3, 2, dtype=D64), torch.rand(3, dtype=D64),
                 input_bounds=torch.zeros(2, 3))
    gp = ReturnGP(torch.rand(3, 2, dtype=D64), torch.rand(3, dtype=D64))
    with pytest.raises(ShapeError, match="2"):
        gp.condition_on(torch.rand(1, 3, dtype=D64), torch.rand(1, dtype=D64))
    with pytest.raises(ShapeError):
        gp.posterior(torch.rand(4, 3, dtype=D64))
    with pytest.raises(ConfigError):
        gp.fit("hot")


def test_posterior_recovers_from_linear_operator_not_psd(monkeypatch):
    from linear_operator.utils.errors import NotPSDError as LONotPSD

    z, r = _data(10, 2, seed=8)
    gp = ReturnGP(z, r)
    x = torch.rand(3, 1, 2, dtype=D64)
    expected = gp.posterior(x).mean
    original = ReturnGP._predict
    calls = []

    def flaky(self, xn, noise):
        calls.append(1)
        if len(calls) == 1:
            raise LONotPSD("simulated failure of GPyTorch's Cholesky")
        return original(self, xn, noise)

    monkeypatch.setattr(ReturnGP, "_predict", flaky)
    p = gp.posterior(x)
    assert len(calls) == 2
    assert torch.allclose(p.mean, expected, atol=1e-6)


def test_zero_mean_is_zero_in_raw_units_and_constant_mean_is_the_data_mean():
    # returns around 3 on a small patch of inputs; far away the two priors disagree
    g = torch.Generator().manual_seed(4)
    z = torch.rand(25, 2, generator=g, dtype=D64) * 0.2
    r = 3.0 + 0.3 * torch.sin(10 * z[:, 0])
    far = torch.full((1, 1, 2), 5.0, dtype=D64)
    const = ReturnGP(z, r, mean="constant")
    const.fit()
    zero = ReturnGP(z, r, mean="zero")
    zero.fit()
    assert abs(float(const.posterior(far).mean) - float(r.mean())) < 0.5
    assert abs(float(zero.posterior(far).mean)) < 1e-6
    # near the data both fit it
    near = z[:5].unsqueeze(-2)
    for gp in (const, zero):
        assert torch.allclose(gp.posterior(near).mean.reshape(-1), r[:5], atol=0.1)
    # the zero mean survives a refit after new data (its returns are scaled, not shifted)
    zero.condition_on(torch.rand(3, 2, generator=g, dtype=D64) * 0.2,
                      torch.tensor([2.0, 3.5, 3.1], dtype=D64))
    assert abs(float(zero.posterior(far).mean)) < 1e-6
    assert float(zero.y_mean) == 0.0


def test_returns_beyond_float64_squares_are_refused_and_large_ones_still_predict():
    """Predictive variances are in squared return units: returns whose squares overflow
    float64 are a typed error, not a NaN posterior; just below the bound the model
    predicts finite values, and a rescaled copy of the data predicts the same (scaled)."""
    z = torch.rand(12, 2, dtype=D64, generator=torch.Generator().manual_seed(3))
    r = torch.sin(6 * z[:, 0]) + z[:, 1]
    with pytest.raises(InputError, match="magnitude"):
        ReturnGP(z, r * 1e160)
    big, unit = ReturnGP(z, r * 1e140), ReturnGP(z, r)
    x = torch.rand(5, 1, 2, dtype=D64)
    pb, pu = big.posterior(x), unit.posterior(x)
    assert torch.isfinite(pb.mean).all() and torch.isfinite(pb.variance).all()
    assert torch.allclose(pb.mean / 1e140, pu.mean, rtol=1e-4, atol=1e-6)
    assert torch.allclose(pb.variance / 1e280, pu.variance, rtol=1e-3, atol=1e-8)


def test_beyond_full_refit_until_points_condition_exactly_with_extended_factors():
    """Past ``full_refit_until`` the hyperparameters are refitted only when the data has
    grown by ``refit_growth``; the points in between condition the GP exactly. Oracle: the
    same model rebuilt from its checkpoint, whose factors are computed from scratch."""
    g = torch.Generator().manual_seed(5)
    z = torch.rand(40, 3, dtype=D64, generator=g)
    r = torch.sin(4 * z[:, 0]) + z[:, 1] ** 2 + 0.05 * torch.randn(40, dtype=D64, generator=g)
    gp = ReturnGP(z[:20], r[:20], full_refit_until=20, refit_growth=0.5)
    gp.fit()
    fits = []
    for i in range(20, 36):
        before = len(gp.fit_history)
        gp.condition_on(z[i:i + 1], r[i:i + 1])
        fits.append(len(gp.fit_history) > before)
        gp.predict_uncertain(z[:4], 1e-3 * torch.eye(3, dtype=D64))  # uses the factors
    # refits when n reaches 1.5 x the size of the last fit: 30 (from 20), then none to 36
    assert [20 + k + 1 for k, f in enumerate(fits) if f] == [30]
    live = gp.gp_stats()
    rebuilt = ReturnGP.from_checkpoint(gp.checkpoint())
    fresh = rebuilt.gp_stats()
    assert torch.allclose(live.kinv, fresh.kinv, rtol=1e-7, atol=1e-8)
    assert torch.allclose(live.beta, fresh.beta, rtol=1e-7, atol=1e-8)
    mean = torch.rand(6, 3, dtype=D64, generator=g)
    cov = 1e-3 * torch.eye(3, dtype=D64)
    a, b = gp.predict_uncertain(mean, cov), rebuilt.predict_uncertain(mean, cov)
    assert torch.allclose(a.mean, b.mean, atol=1e-9) and torch.allclose(a.variance, b.variance,
                                                                         atol=1e-9)
    # the schedule survives the checkpoint: both refit at the same size
    assert rebuilt.refit_due(45) and not rebuilt.refit_due(44)
    assert gp.refit_due(45) and not gp.refit_due(44)


def test_up_to_full_refit_until_every_point_refits():
    g = torch.Generator().manual_seed(6)
    z = torch.rand(30, 2, dtype=D64, generator=g)
    r = z.sum(-1)
    gp = ReturnGP(z[:10], r[:10])
    gp.fit()
    for i in range(10, 30):
        assert gp.condition_on(z[i:i + 1], r[i:i + 1]) is not None
    assert len(gp.fit_history) == 21
    with pytest.raises(ConfigError, match="refit_growth"):
        ReturnGP(z, r, refit_growth=0.0)
