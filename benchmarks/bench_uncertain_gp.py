"""Analytic moment matching (eq. 14-19) against BoTorch's Monte Carlo input-perturbation route.

Setting (the paper's sizes): one fitted ReturnGP with n = 400 training points, d = 22
(theta: 10 uncertain dimensions, s: 12 exact ones), 60 candidates sharing one policy
covariance Sigma_z = blockdiag(Sigma_theta, 0).

Peer: BoTorch's Monte Carlo route on the *same* GP: a ``SingleTaskGP`` carrying the ReturnGP's
normalised training data, kernel, mean and likelihood, with an ``InputPerturbation`` input
transform holding ``S`` draws from N(0, Sigma_z) (normalised units); ``posterior(X)`` for the
60 candidates returns ``60 x S`` posteriors, and E[R] = mean of the means,
Var[R] = mean of the variances + variance of the means (latent return, as the analytic
layer). Times: S = 1,000 (the target's peer).

Accuracy: both against a large-sample Monte Carlo reference (plain torch on the GP's
posterior formulas, ``--ref-samples`` draws per candidate) whose own standard error is
printed; errors of the mean are given in units of the predictive std (and of the output
std), errors of the std relative to the std.

Fairness: one torch thread for both sides (``torch.set_num_threads(1)``), median of
``--repeats`` runs measured in the same process; the analytic time is a cold call (the
shared n x n factors recomputed) and, separately, a warm call (factors cached, as in a
learning run that scores several candidate sets with one policy covariance), plus the
general path with one covariance per candidate.
Target: >= 20x faster than 1,000-sample MC at <= 1% relative error. Exits 0.

Run: ``python benchmarks/bench_uncertain_gp.py [--quick]``.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time

import torch
from botorch.models import SingleTaskGP
from botorch.models.transforms.input import InputPerturbation

from hgrasp_torch.models import ReturnGP, UncertainInputModel, theta_block_covariance

D64 = torch.float64


def make_problem(n: int, d_theta: int, d_s: int, c: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    d = d_theta + d_s
    z = torch.rand(n, d, generator=g, dtype=D64)
    w = torch.randn(d, generator=g, dtype=D64)
    r = (torch.sin(3.0 * z @ w / math.sqrt(d)) + (z[:, :3] - 0.5).square().sum(-1)
         + 0.05 * torch.randn(n, generator=g, dtype=D64))
    gp = ReturnGP(z, r, ard=True)
    rep = gp.fit()
    a = torch.randn(d_theta, d_theta, generator=g, dtype=D64)
    sigma_theta = 0.01 * (a @ a.T) / d_theta + 0.002 * torch.eye(d_theta, dtype=D64)
    cov = theta_block_covariance(sigma_theta, d)
    mu = torch.rand(c, d, generator=g, dtype=D64) * 0.8 + 0.1
    return gp, rep, cov, mu


def botorch_perturbation_model(gp: ReturnGP, cov: torch.Tensor, samples: int, seed: int):
    """SingleTaskGP with the ReturnGP's data and hyperparameters + InputPerturbation(S)."""
    g = torch.Generator().manual_seed(seed)
    cov_n = cov / (gp.x_scale.unsqueeze(-1) * gp.x_scale.unsqueeze(-2))
    evals, evecs = torch.linalg.eigh(cov_n)
    root = evecs * evals.clamp_min(0).sqrt()
    pert = torch.randn(samples, cov.shape[0], generator=g, dtype=D64) @ root.T
    model = SingleTaskGP(
        gp.train_inputs[0].clone(), gp.train_targets.clone().unsqueeze(-1),
        likelihood=copy.deepcopy(gp.likelihood), covar_module=copy.deepcopy(gp.covar_module),
        mean_module=copy.deepcopy(gp.mean_module),
        input_transform=InputPerturbation(perturbation_set=pert),
    )
    model.eval()
    return model


def mc_botorch(model: SingleTaskGP, gp: ReturnGP, mu: torch.Tensor, samples: int):
    with torch.no_grad():
        post = model.posterior(gp.transform_inputs(mu).unsqueeze(-2))
        m = post.mean.reshape(mu.shape[0], samples)
        v = post.variance.reshape(mu.shape[0], samples)
    mean = m.mean(-1)
    var = v.mean(-1) + m.var(-1)
    return gp.y_mean + gp.y_std * mean, gp.y_std.square() * var


def mc_reference(gp: ReturnGP, cov: torch.Tensor, mu: torch.Tensor, samples: int, seed: int):
    """Plain-torch Monte Carlo with the textbook posterior formulas (chunked)."""
    g = torch.Generator().manual_seed(seed)
    stats = gp.gp_stats()
    xt = stats.train_w * stats.a + stats.center  # raw training inputs
    ainv = stats.kinv
    evals, evecs = torch.linalg.eigh(cov)
    root = evecs * evals.clamp_min(0).sqrt()
    sf2, a, beta = stats.outputscale, stats.a, stats.beta
    means, mses, vars_, vses = [], [], [], []
    for i in range(mu.shape[0]):
        ms, vs = [], []
        for lo in range(0, samples, 5000):
            k = min(5000, samples - lo)
            z = mu[i] + torch.randn(k, mu.shape[1], generator=g, dtype=D64) @ root.T
            dist = torch.cdist(z / a, xt / a).square()
            ks = sf2 * torch.exp(-0.5 * dist)
            ms.append(stats.constant + ks @ beta)
            vs.append(sf2 - ((ks @ ainv) * ks).sum(-1))
        m, v = torch.cat(ms), torch.cat(vs)
        mm = m.mean()
        means.append(mm)
        mses.append(m.std() / math.sqrt(samples))
        vars_.append(v.mean() + m.var())
        vses.append((v + (m - mm).square()).std() / math.sqrt(samples))
    ys = stats.y_std
    return (stats.y_mean + ys * torch.stack(means), ys * torch.stack(mses),
            ys.square() * torch.stack(vars_), ys.square() * torch.stack(vses))


def timed(fn, repeats: int):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times), min(times)


def errors(mean, var, ref_mean, ref_var, y_std):
    std, ref_std = var.sqrt(), ref_var.sqrt()
    return (float(((mean - ref_mean).abs() / ref_std).max()),
            float(((mean - ref_mean).abs() / y_std).max()),
            float(((std - ref_std).abs() / ref_std).max()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller reference, fewer repeats")
    parser.add_argument("--ref-samples", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    ref_samples = args.ref_samples or (20_000 if args.quick else 60_000)
    repeats = args.repeats or (3 if args.quick else 5)
    n, d_theta, d_s, c, s_mc = 400, 10, 12, 60, 1000

    gp, rep, cov, mu = make_problem(n, d_theta, d_s, c)
    print(f"GP: n = {n}, d = {d_theta + d_s} (theta {d_theta} uncertain, s {d_s} exact), "
          f"{c} candidates; fit {rep.mode}, loss {rep.loss:.4f}")

    def analytic_cold():
        gp._clear_cache()
        return gp.predict_uncertain(mu, cov)

    model = UncertainInputModel(gp, cov)
    x = mu.unsqueeze(-2)
    model.posterior(x)  # fill the shared-factor cache

    def analytic_warm():
        p = model.posterior(x)
        return p.mean.reshape(-1), p.variance.reshape(-1)

    pred, t_cold, t_cold_min = timed(analytic_cold, repeats)
    # per-candidate covariances (60 distinct ones: the general, slower path)
    scales = torch.linspace(0.5, 1.5, c, dtype=D64).view(c, 1, 1)
    covs = cov * scales
    _, t_per, _ = timed(lambda: gp.predict_uncertain(mu, covs), repeats)
    _, t_warm, _ = timed(analytic_warm, repeats)
    bt = botorch_perturbation_model(gp, cov, s_mc, seed=1)
    (mc_m, mc_v), t_mc, t_mc_min = timed(lambda: mc_botorch(bt, gp, mu, s_mc), repeats)

    t0 = time.perf_counter()
    ref_m, ref_mse, ref_v, ref_vse = mc_reference(gp, cov, mu, ref_samples, seed=2)
    t_ref = time.perf_counter() - t0
    ys = float(gp.y_std)
    a_err = errors(pred.mean, pred.variance, ref_m, ref_v, ys)
    m_err = errors(mc_m, mc_v, ref_m, ref_v, ys)
    ref_rel_se_mean = float((ref_mse / ref_v.sqrt()).max())
    ref_rel_se_std = float((0.5 * ref_vse / ref_v).max())
    # the 1,000-sample MC against the (exact) analytic answer
    am_err = errors(mc_m, mc_v, pred.mean, pred.variance, ys)

    print(f"\nreference: {ref_samples} draws per candidate ({t_ref:.1f} s); its standard error:"
          f" mean {ref_rel_se_mean:.2%} of std, std {ref_rel_se_std:.2%} (max over candidates)")
    print("max error over 60 candidates       | mean/std | mean/y_std | std rel.")
    print(f"  analytic vs reference             | {a_err[0]:7.3%} | {a_err[1]:9.3%} |"
          f" {a_err[2]:7.3%}")
    print(f"  BoTorch MC (1,000) vs reference   | {m_err[0]:7.3%} | {m_err[1]:9.3%} |"
          f" {m_err[2]:7.3%}")
    print(f"  BoTorch MC (1,000) vs analytic    | {am_err[0]:7.3%} | {am_err[1]:9.3%} |"
          f" {am_err[2]:7.3%}")
    print("\ntime (median of", repeats, "runs, one thread)")
    print(f"  analytic, cold (n x n factors)    {1e3 * t_cold:9.2f} ms"
          f"  (min {1e3 * t_cold_min:.2f})")
    print(f"  analytic, cached factors          {1e3 * t_warm:9.2f} ms")
    print(f"  analytic, 60 distinct covariances {1e3 * t_per:9.2f} ms")
    print(f"  BoTorch InputPerturbation, 1,000  {1e3 * t_mc:9.2f} ms"
          f"  (min {1e3 * t_mc_min:.2f})")
    print(f"ratio BoTorch MC / analytic cold:   {t_mc / t_cold:8.1f}x  (target >= 20x)")
    print(f"ratio BoTorch MC / analytic cached: {t_mc / t_warm:8.1f}x")
    print(f"ratio BoTorch MC / analytic with per-candidate covariances: {t_mc / t_per:8.1f}x")
    ok_speed = t_mc / t_cold >= 20
    ok_acc = max(a_err[0], a_err[2]) <= 0.01 + 5 * max(ref_rel_se_mean, ref_rel_se_std)
    print(f"\nanalytic at least 20x faster than BoTorch MC: {'yes' if ok_speed else 'NO'}; "
          f"analytic within 1% of the reference (+5 reference SE): {'yes' if ok_acc else 'NO'}")


if __name__ == "__main__":
    main()
