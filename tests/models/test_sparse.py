"""The sparse (inducing-point) predictive behind moment matching of a large ReturnGP.

Oracles: the exact GP's textbook posterior (``conftest.certain_posterior``) where the
inducing inputs are all training inputs (the variational predictive is then exact), a dense
implementation of Titsias' predictive with ``torch.linalg.solve`` otherwise, and Monte Carlo
over the input distribution for the moment matching on top of it.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.models import ReturnGP
from hgrasp_torch.models.return_gp import ReturnGPCheckpoint, ReturnGPConfig
from hgrasp_torch.models.sparse import SparseFactors, greedy_inducing, se_kernel

D64 = torch.float64


def _whitened(gp: ReturnGP) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    ls = gp.covar_module.base_kernel.lengthscale.reshape(-1).detach().expand(gp.dim)
    w = gp.train_inputs[0].detach() / ls
    c = gp.normalised_constant().detach().reshape(())
    return (w, gp.train_targets.detach() - c, gp.covar_module.outputscale.detach().reshape(()),
            gp.likelihood.noise.detach().reshape(()))


def _dense_vfe(w, r, z_index, outputscale, noise, wq):
    """Titsias' predictive mean and latent variance at whitened ``wq``, written out."""
    z = w[z_index]
    kzz = se_kernel(z, z, outputscale) + 1e-8 * outputscale * torch.eye(len(z), dtype=D64)
    kzx = se_kernel(z, w, outputscale)
    sigma = torch.linalg.inv(kzz + kzx @ kzx.T / noise)
    kqz = se_kernel(wq, z, outputscale)
    mean = kqz @ (sigma @ kzx @ r) / noise
    var = outputscale - ((kqz @ (torch.linalg.inv(kzz) - sigma)) * kqz).sum(-1)
    return mean, var


def _assert_dense_vfe(beta, kinv, z_w, z_index, w, r, sf2, s2, seed, atol):
    """``(beta, kinv)`` on the inducing inputs ``z_w`` give the dense predictive at 30
    random whitened inputs."""
    wq = torch.randn(30, w.shape[1], generator=torch.Generator().manual_seed(seed), dtype=D64)
    k = se_kernel(wq, z_w, sf2)
    m_ref, v_ref = _dense_vfe(w, r, z_index, sf2, s2, wq)
    assert torch.allclose(k @ beta, m_ref, atol=atol)
    assert torch.allclose(sf2 - ((k @ kinv) * k).sum(-1), v_ref, atol=atol)


def test_all_training_inputs_as_inducing_give_the_exact_posterior(gp_factory, certain):
    gp = gp_factory(60, 3, ard=True, lengthscale=[0.4, 0.7, 0.5])
    w, r, sf2, s2 = _whitened(gp)
    f = SparseFactors.build(torch.zeros(1), w, r, sf2, s2, m=60)
    assert sorted(f.z_index.tolist()) == list(range(60))
    beta, kinv = f.predictive()
    zq = torch.rand(25, 3, generator=torch.Generator().manual_seed(4), dtype=D64)
    wq = gp.transform_inputs(zq) / gp.covar_module.base_kernel.lengthscale.detach()
    k = se_kernel(wq, f.z_w, sf2)
    c = gp.normalised_constant().detach()
    mean = (c + k @ beta) * gp.y_std + gp.y_mean
    var = (sf2 - ((k @ kinv) * k).sum(-1)) * gp.y_std ** 2
    m_ref, v_ref = certain(gp, zq)
    assert torch.allclose(mean, m_ref, atol=1e-6)
    assert torch.allclose(var, v_ref, atol=1e-6, rtol=1e-4)


def test_fewer_inducing_inputs_match_the_dense_variational_predictive(gp_factory):
    gp = gp_factory(120, 4, ard=False, lengthscale=0.6, noise=5e-2)
    w, r, sf2, s2 = _whitened(gp)
    f = SparseFactors.build(torch.zeros(1), w, r, sf2, s2, m=30)
    assert len(f.z_index) == 30
    _assert_dense_vfe(*f.predictive(), f.z_w, f.z_index, w, r, sf2, s2, seed=5, atol=1e-7)


def test_extending_by_rank_one_updates_equals_the_dense_predictive(gp_factory):
    """Points added after the build (Sherman-Morrison on B^-1) give the predictive of all
    of them on the same inducing inputs."""
    gp = gp_factory(150, 4, ard=False, lengthscale=0.5, noise=2e-2)
    w, r, sf2, s2 = _whitened(gp)
    f = SparseFactors.build(torch.zeros(1), w[:90], r[:90], sf2, s2, m=25)
    f.extend(w[:120], r[:120])  # 30 rows at once
    for n in range(121, 151):  # then one at a time
        f.extend(w[:n], r[:n])
    assert f.n == 150
    _assert_dense_vfe(*f.predictive(), f.z_w, f.z_index, w, r, sf2, s2, seed=6, atol=1e-8)


def test_greedy_inducing_takes_the_largest_unexplained_variance_and_no_duplicate():
    g = torch.Generator().manual_seed(7)
    w = torch.randn(40, 2, generator=g, dtype=D64)
    w = torch.cat([w, w[:10]])  # ten exact duplicates
    sf2 = torch.tensor(1.3, dtype=D64)
    idx = greedy_inducing(w, sf2, 45)
    assert idx[0] == 0  # all prior variances tie: the lower index
    assert len(idx) == 40 and len(set(idx.tolist())) == 40  # duplicates add nothing
    assert not set(idx.tolist()) & set(range(40, 50))
    # each pick is the point of largest Nystrom residual given the earlier picks (oracle:
    # the residual variance k(x, x) - k_xS K_SS^-1 k_Sx computed directly)
    for k in range(1, 8):
        s = idx[:k]
        kss = se_kernel(w[s], w[s], sf2)
        kxs = se_kernel(w, w[s], sf2)
        resid = sf2 - ((kxs @ torch.linalg.inv(kss)) * kxs).sum(-1)
        assert int(idx[k]) == int(torch.argmax(resid))
    # and they are linear_operator's pivoted Cholesky pivots on GPyTorch's kernel matrix
    from gpytorch.kernels import RBFKernel
    from linear_operator.functions import pivoted_cholesky

    kern = RBFKernel().to(D64)
    kern.lengthscale = 1.0
    with torch.no_grad():
        _, piv = pivoted_cholesky(kern(w[:40]) * sf2, 25, return_pivots=True)
    assert torch.equal(piv[:25], greedy_inducing(w[:40], sf2, 25))


def test_moment_matching_on_the_sparse_predictive_matches_monte_carlo(gp_factory):
    """A ReturnGP above its ``inducing_points`` moment-matches the sparse predictive:
    against Monte Carlo of that predictive over the input distribution."""
    gp = gp_factory(80, 3, ard=False, lengthscale=0.5, noise=2e-2)
    sp = ReturnGP(gp.train_Z, gp.train_R,
                  config=dataclasses.replace(gp.config, inducing_points=20))
    sp.load_state_dict(gp.state_dict())
    st = sp.gp_stats()
    assert st.train_w.shape == (20, 3) and st.kinv.shape == (20, 20)
    mean = torch.tensor([[0.3, 0.4, 0.6], [0.9, -0.1, 0.2]], dtype=D64)
    cov = torch.diag(torch.tensor([0.02, 0.01, 0.0], dtype=D64))
    pred = sp.predict_uncertain(mean, cov)
    g = torch.Generator().manual_seed(8)
    n = 200_000
    root = cov.sqrt()
    for i in range(2):
        z = mean[i] + torch.randn(n, 3, generator=g, dtype=D64) @ root
        wq = (z - st.center) / st.a
        k = se_kernel(wq, st.train_w, st.outputscale)
        m = st.constant + k @ st.beta
        v = st.outputscale - ((k @ st.kinv) * k).sum(-1)
        mc_mean = float(m.mean()) * float(st.y_std) + float(st.y_mean)
        mc_var = float(v.mean() + m.var()) * float(st.y_std) ** 2
        se = float(m.std()) * float(st.y_std) / math.sqrt(n)
        assert abs(float(pred.mean[i]) - mc_mean) < 5 * se + 1e-9
        assert abs(float(pred.variance[i]) - mc_var) < 0.01 * mc_var


def test_new_points_extend_the_sparse_factors_until_a_refit(gp_factory):
    gp = gp_factory(90, 3, ard=False, lengthscale=0.5, noise=2e-2)
    z, r = gp.train_Z, gp.train_R
    cfg = dataclasses.replace(gp.config, inducing_points=25, full_refit_until=10,
                              refit_growth=0.5)
    sp = ReturnGP(z[:70], r[:70], config=cfg)
    sp.load_state_dict(ReturnGP(z[:70], r[:70], config=cfg).state_dict())
    sp.fit()
    sp.gp_stats()
    first = sp._sparse
    for i in range(70, 90):
        sp.condition_on(z[i : i + 1], r[i : i + 1])  # under the refit schedule: no refit
    assert len(sp.fit_history) == 1
    st = sp.gp_stats()
    assert sp._sparse is first and first.n == 90  # extended, not rebuilt
    w, res, sf2, s2 = _whitened(sp)
    _assert_dense_vfe(st.beta, st.kinv, first.z_w, first.z_index, w, res, sf2, s2, seed=9,
                      atol=1e-8)


def test_the_sparse_predictive_starts_past_twice_the_inducing_points(gp_factory):
    gp = gp_factory(30, 2, ard=False, lengthscale=0.5)
    for m, rows in ((12, 12), (15, 30), (40, 30)):  # 30 > 24: sparse; 30 <= 30: exact
        sp = ReturnGP(gp.train_Z, gp.train_R,
                      config=dataclasses.replace(gp.config, inducing_points=m))
        sp.load_state_dict(gp.state_dict())
        assert sp.gp_stats().train_w.shape[0] == rows, m


def test_inducing_points_is_validated_and_kept_in_checkpoints(gp_factory):
    with pytest.raises(ConfigError, match="inducing_points"):
        ReturnGPConfig(inducing_points=1)
    gp = gp_factory(30, 2, ard=False, lengthscale=0.5)
    sp = ReturnGP(gp.train_Z, gp.train_R, config=dataclasses.replace(gp.config,
                                                                     inducing_points=12))
    back = ReturnGP.from_checkpoint(sp.checkpoint())
    assert back.config.inducing_points == 12
    d = sp.checkpoint().as_dict()
    del d["config"]["inducing_points"]  # a checkpoint from before the option: exact
    assert ReturnGPCheckpoint.from_dict(d).config.inducing_points is None
