"""The upper level as a grasp type's GP grows: one decision and one refit at 400-2,000 points.

A long run keeps every trial in its grasp type's GP (2,000 trials over three types is ~670
points a type; one type tried 2,000 times is 2,000). This measures, for the exact
``ReturnGP`` at n = 400, 1,000 and 2,000 points (d = 23: theta 10 + s 13, the default
context with the cloud height; a smooth synthetic return with noise):

- one new point (``condition_on``, what the learner does after each trial) between two
  scheduled hyperparameter refits (beyond ``full_refit_until`` the refit comes once the
  data has grown by 10 %; in between the kernel factors are extended in O(n^2)), median
  over ``--refits``; and the scheduled warm refit itself;
- the error of that schedule: the model just before a scheduled refit (10 % of its points
  added under stale hyperparameters) against the same data refitted, on 50 inputs;
- one decision: moment matching (eq. 14-19, with the variance split as the learner asks for
  it) of 5 candidates under one policy covariance, right after a refit (the n x n factors
  recomputed, as in a learning run), median over the same refits;
- the same decision through BoTorch's ``SingleTaskGP`` posterior at the 5 policy means (no
  input uncertainty: the cheapest thing a BoTorch user would call), as the peer of the
  decision's cost, on the same data.

Reported as milliseconds and as ratios against the exact GP at 400 points, measured in the
same run. One thread (``torch.set_num_threads(1)``, BLAS limited by threadpoolctl).

Run: ``python benchmarks/bench_gp_scale.py [--refits K] [--sizes 400 1000 2000]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from bench_gp_refit import data as refit_data  # the script's folder is on sys.path

from hgrasp_torch.models import ReturnGP

D64 = torch.float64
D_THETA, D_S = 10, 13


def data(n: int, seed: int = 0):
    """The refit benchmark's synthetic returns (``bench_gp_refit.data``) at d = 23."""
    return refit_data(n, D_THETA + D_S, seed)


def policy_cov() -> torch.Tensor:
    d = D_THETA + D_S
    cov = torch.zeros(d, d, dtype=D64)
    a = torch.randn(D_THETA, D_THETA, generator=torch.Generator().manual_seed(1), dtype=D64)
    cov[:D_THETA, :D_THETA] = 1e-3 * (a @ a.T / D_THETA + torch.eye(D_THETA, dtype=D64))
    return cov


def bench(n: int, refits: int) -> dict[str, float]:
    grow = int(0.1 * n) - 1  # the most points between two scheduled refits
    z, r = data(n + grow)
    cand = torch.rand(5, D_THETA + D_S, generator=torch.Generator().manual_seed(2), dtype=D64)
    cov = policy_cov()
    gp = ReturnGP(z[:n], r[:n], full_refit_until=min(n - 1, 500))
    t0 = time.perf_counter()
    gp.fit()
    cold = time.perf_counter() - t0
    gp.gp_stats()
    refit, decide = [], []
    for k in range(refits):
        i = n + k
        t0 = time.perf_counter()
        gp.condition_on(z[i:i + 1], r[i:i + 1])
        refit.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        parts = gp.predict_uncertain_parts(cand, cov)
        decide.append(time.perf_counter() - t0)
        assert torch.isfinite(parts.mean).all()
    assert len(gp.fit_history) == 1, "a refit ran between the scheduled ones"
    for i in range(n + refits, n + grow):  # to just before the next scheduled refit
        gp.condition_on(z[i:i + 1], r[i:i + 1])
        gp.gp_stats()
    assert len(gp.fit_history) == 1
    # the reference: the same data with its hyperparameters refitted (warm) now
    ref = ReturnGP.from_checkpoint(gp.checkpoint())
    t0 = time.perf_counter()
    ref.fit("warm")
    warm = time.perf_counter() - t0
    test = torch.rand(50, D_THETA + D_S, generator=torch.Generator().manual_seed(3), dtype=D64)
    a, b = gp.predict_uncertain(test, cov), ref.predict_uncertain(test, cov)
    err_mean = float(((a.mean - b.mean).abs() / b.variance.sqrt()).max())
    err_std = float(((a.variance.sqrt() - b.variance.sqrt()).abs() / b.variance.sqrt()).max())
    peer = bench_botorch(gp, cand, refits)
    return {"cold": cold, "refit": statistics.median(refit), "decide": statistics.median(decide),
            "peer": peer, "warm": warm, "err_mean": err_mean, "err_std": err_std,
            "grow": grow}


def bench_botorch(gp: ReturnGP, cand: torch.Tensor, repeats: int) -> float:
    """BoTorch's exact posterior at the candidates' means, on the same (normalised) data,
    kernel and likelihood, with its caches cleared before each call as a refit clears them."""
    from botorch.models import SingleTaskGP

    x = gp.train_inputs[0]
    y = gp.train_targets
    model = SingleTaskGP(x, y.unsqueeze(-1))
    model.covar_module = gp.covar_module
    model.likelihood = gp.likelihood
    model.mean_module = gp.mean_module
    model.eval()
    xs = (cand - gp.x_offset) / gp.x_scale
    times = []
    for _ in range(repeats):
        model.prediction_strategy = None  # the cached n x n solve, as after a refit
        t0 = time.perf_counter()
        with torch.no_grad():
            post = model.posterior(xs.unsqueeze(-2))
            _ = post.mean, post.variance
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refits", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[400, 1000, 2000])
    args = ap.parse_args()
    torch.set_num_threads(1)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        res = {n: bench(n, args.refits) for n in args.sizes}
    base = res[args.sizes[0]]
    print(f"exact ReturnGP, d = {D_THETA + D_S}, one thread; median of {args.refits} new "
          f"points; ratios against n = {args.sizes[0]}")
    print(f"{'n':>6} {'cold fit s':>10} {'new point ms':>12} {'decision ms':>11} {'x':>5} "
          f"{'BoTorch posterior ms':>20} {'warm refit s':>12} {'stale: mean err':>15} "
          f"{'std err':>8}")
    for n, o in res.items():
        print(f"{n:>6} {o['cold']:10.2f} {1e3 * o['refit']:12.1f} {1e3 * o['decide']:11.1f} "
              f"{o['decide'] / base['decide']:5.1f} {1e3 * o['peer']:20.1f} {o['warm']:12.2f} "
              f"{o['err_mean']:15.4f} {o['err_std']:8.4f}")
    print("new point: condition_on of one point between scheduled refits (factors extended); "
          "decision: moment matching of 5 candidates after it; warm refit: the scheduled "
          "hyperparameter refit at n + 10 %; stale: the largest difference, over 50 inputs, "
          "between the model just before that refit and the refitted one (mean in units of "
          "the refitted std; std relative)")


if __name__ == "__main__":
    main()
