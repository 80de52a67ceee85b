"""Warm ReturnGP refit after one new point against cold fits of BoTorch and scikit-learn.

Setting: n = 400 points, d = 22 (the paper's theta 10 + s 12), a smooth synthetic return
with noise. Our model: ``ReturnGP`` (isotropic SE kernel, as eq. 12, and ARD) fitted cold
on the first 400 points, then ``condition_on`` one new point at a time (warm refit from the
previous hyperparameters); the figure is the median over ``--refits`` consecutive refits.

Peers, each a cold fit on the same 401 points in the same run:
- BoTorch: ``SingleTaskGP`` (its defaults: Normalize-like inputs in [0, 1] via
  ``Normalize``, ``Standardize`` outputs, RBF with dimension-scaled priors) +
  ``fit_gpytorch_mll``;
- scikit-learn: ``GaussianProcessRegressor`` with ``ConstantKernel * RBF + WhiteKernel``
  (isotropic, ``normalize_y=True``, no restarts).
Also printed: our own cold fit (default start + 3 restarts), and the loss (negative log
marginal likelihood + priors per datum) of the warm refit next to a cold refit of the same
data, to show that the warm fit lands on the same optimum.

Fairness: every fit runs with one thread (``torch.set_num_threads(1)`` and
``threadpoolctl.threadpool_limits(1)`` for NumPy/SciPy BLAS); all on the same data in the
same process. Target: warm refit <= 100 ms. Prints the ratios; exits 0.

Run: ``python benchmarks/bench_gp_refit.py [--refits K]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings

import torch

from hgrasp_torch.models import ReturnGP

D64 = torch.float64


def data(n: int, d: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, d, generator=g, dtype=D64)
    w = torch.randn(d, generator=g, dtype=D64)
    r = (torch.sin(3.0 * z @ w / math.sqrt(d)) + (z[:, :3] - 0.5).square().sum(-1)
         + 0.05 * torch.randn(n, generator=g, dtype=D64))
    return z, r


def bench_ours(z, r, n0: int, refits: int, ard: bool):
    gp = ReturnGP(z[:n0], r[:n0], ard=ard)
    t0 = time.perf_counter()
    cold0 = gp.fit()
    t_cold = time.perf_counter() - t0
    times, evals = [], []
    for k in range(refits):
        i = n0 + k
        t0 = time.perf_counter()
        rep = gp.condition_on(z[i:i + 1], r[i:i + 1])
        times.append(time.perf_counter() - t0)
        evals.append(rep.n_evaluations)
    # a cold fit of the final data set, for the loss comparison
    check = ReturnGP(z[:n0 + refits], r[:n0 + refits], ard=ard)
    cold = check.fit()
    return {
        "cold0": t_cold, "cold0_evals": cold0.n_evaluations,
        "warm_median": statistics.median(times), "warm_max": max(times),
        "warm_evals": statistics.median(evals), "warm_loss": rep.loss, "cold_loss": cold.loss,
        "mode": rep.mode,
    }


def bench_botorch(z, r, repeats: int):
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms import Normalize, Standardize
    from gpytorch.mlls import ExactMarginalLogLikelihood

    times, evals = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model = SingleTaskGP(z, r.unsqueeze(-1), input_transform=Normalize(z.shape[-1]),
                             outcome_transform=Standardize(1))
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        count = [0]
        forward = mll.forward

        def counted(*args, count=count, forward=forward, **kwargs):
            count[0] += 1  # GPyTorch's Module.__call__ skips nn.Module hooks
            return forward(*args, **kwargs)

        mll.forward = counted
        fit_gpytorch_mll(mll)
        times.append(time.perf_counter() - t0)
        evals.append(count[0])
    return statistics.median(times), statistics.median(evals)


def bench_sklearn(z, r, repeats: int):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    x, y = z.numpy(), r.numpy()
    times = []
    for _ in range(repeats):
        kernel = ConstantKernel(1.0) * RBF(1.0) + WhiteKernel(1e-2)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=0,
                                     random_state=0).fit(x, y)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--refits", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each peer's fit")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - scikit-learn brings it
        threadpool_limits = None
    n0, d = 400, 22
    z, r = data(n0 + args.refits, d)
    ctx = threadpool_limits(1) if threadpool_limits else None
    if ctx is not None:
        ctx.__enter__()
    try:
        ours = {ard: bench_ours(z, r, n0, args.refits, ard) for ard in (False, True)}
        t_bt, bt_evals = bench_botorch(z[:n0 + 1], r[:n0 + 1], args.repeats)
        t_sk = bench_sklearn(z[:n0 + 1], r[:n0 + 1], args.repeats)
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)
    print(f"n = {n0} (+1 per refit), d = {d}, one thread everywhere")
    for ard, o in ours.items():
        name = "ReturnGP ARD" if ard else "ReturnGP iso"
        print(f"{name}: cold fit {o['cold0']:.2f} s ({o['cold0_evals']} evaluations, 4 starts);"
              f" warm refit median {1e3 * o['warm_median']:.1f} ms, max "
              f"{1e3 * o['warm_max']:.1f} ms over {args.refits} refits, median "
              f"{o['warm_evals']:.0f} evaluations, last mode {o['mode']}")
        print(f"    loss per datum after the last warm refit {o['warm_loss']:.5f}; cold refit "
              f"of the same data {o['cold_loss']:.5f} (difference "
              f"{o['warm_loss'] - o['cold_loss']:+.2e})")
    print(f"BoTorch SingleTaskGP + fit_gpytorch_mll, cold: {1e3 * t_bt:.0f} ms "
          f"({bt_evals:.0f} MLL evaluations, {1e3 * t_bt / max(bt_evals, 1):.1f} ms each)")
    print(f"scikit-learn GaussianProcessRegressor (C*RBF+White), cold: {1e3 * t_sk:.0f} ms")
    for ard, o in ours.items():
        w = o["warm_median"]
        tag = "ARD" if ard else "iso"
        print(f"ratio BoTorch cold / warm ({tag}): {t_bt / w:6.1f}x;  scikit-learn cold / warm "
              f"({tag}): {t_sk / w:6.1f}x;  warm <= 100 ms: "
              f"{'yes' if w <= 0.1 else 'NO'}")


if __name__ == "__main__":
    main()
