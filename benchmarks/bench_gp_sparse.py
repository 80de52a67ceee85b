"""The sparse predictive (``ReturnGPConfig.inducing_points``) against the exact ReturnGP.

For each data set: the exact ``ReturnGP`` is fitted once; a copy with ``inducing_points = m``
takes the same hyperparameters. Measured on both, in the same run, one thread:

- one decision after a new point: ``condition_on`` of one point (no refit: between the
  scheduled ones) and the moment matching of 5 candidates under the policy covariance
  (``predict_uncertain_parts``, as the learner asks for it), median over ``--repeats``
  points; the sparse model's first decision (choosing the inducing inputs, the factors of
  all data) is reported apart as its rebuild, which happens at each scheduled refit;
- the error of the sparse model's moment-matched prediction on 60 inputs: the largest and
  the median difference of the mean in units of the exact predictive standard deviation,
  and of the standard deviation relative to the exact one.

Data sets: synthetic (``bench_gp_refit.data``: uniform in the 23-dimensional unit cube, no
structure, the hardest case for inducing inputs), n = ``--sizes``; and with ``--runs RUN...``
each grasp type's final GP data of those runs pooled (their last checkpoints), the inputs a
learner meets, with that type's policy covariance.

Only the ``m`` below ``n / 2`` are measured: the model decides on the sparse predictive
past ``2 m`` points only.

Run: ``python benchmarks/bench_gp_sparse.py [--sizes 1000 2000] [--inducing 200 400]
[--runs runs/fig4/default_s0 ...]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import statistics
import time

import torch
from bench_gp_refit import data as refit_data  # the script's folder is on sys.path

from hgrasp_torch.models import ReturnGP

D64 = torch.float64


def synthetic(n: int, repeats: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                              torch.Tensor, torch.Tensor]:
    z, r = refit_data(n + repeats, 23, 0)
    cov = torch.zeros(23, 23, dtype=D64)
    a = torch.randn(10, 10, generator=torch.Generator().manual_seed(1), dtype=D64)
    cov[:10, :10] = 1e-3 * (a @ a.T / 10 + torch.eye(10, dtype=D64))
    test = torch.rand(60, 23, generator=torch.Generator().manual_seed(3), dtype=D64)
    return z, r, cov, test, test[:5]


def pooled(runs: list[str], g: int, repeats: int):
    from hgrasp_torch.models.return_gp import ReturnGPCheckpoint
    from hgrasp_torch.policies import ContextualGaussianPolicy

    zs, rs, cov, cfg = [], [], None, None
    for run in runs:
        last = max((pathlib.Path(run) / "checkpoints").glob("ckpt_*.pt"))
        entry = torch.load(last, weights_only=False)["types"][g]
        gck = ReturnGPCheckpoint.from_dict(entry["gp"])
        zs.append(gck.train_Z)
        rs.append(gck.train_R)
        cfg = gck.config
        pc = ContextualGaussianPolicy.from_dict(entry["policy"]).covariance
        cov = torch.zeros(gck.train_Z.shape[1], gck.train_Z.shape[1], dtype=D64)
        cov[: pc.shape[0], : pc.shape[0]] = pc
    z, r = torch.cat(zs), torch.cat(rs)
    perm = torch.randperm(len(r), generator=torch.Generator().manual_seed(0))
    z, r = z[perm], r[perm]  # the last `repeats` rows are the new points
    test = z[torch.randperm(len(r) - repeats, generator=torch.Generator().manual_seed(1))[:60]]
    return z, r, cov, test, test[:5], cfg


def bench(z, r, cov, test, cand, inducing, repeats, cfg=None) -> list[dict[str, float]]:
    n = len(r) - repeats
    base = ReturnGP(z[:n], r[:n], config=cfg) if cfg is not None else ReturnGP(z[:n], r[:n])
    cfg = dataclasses.replace(base.config, full_refit_until=1, refit_growth=10.0)
    exact = ReturnGP(z[:n], r[:n], config=cfg)
    t0 = time.perf_counter()
    exact.fit()
    t_fit = time.perf_counter() - t0
    state = exact.state_dict()

    def decisions(model: ReturnGP) -> tuple[float, float]:
        t0 = time.perf_counter()
        model.predict_uncertain_parts(cand, cov)  # factors (and inducing inputs) built
        first = time.perf_counter() - t0
        times = []
        for i in range(n, n + repeats):
            t0 = time.perf_counter()
            model.condition_on(z[i : i + 1], r[i : i + 1])
            model.predict_uncertain_parts(cand, cov)
            times.append(time.perf_counter() - t0)
        assert len(model.fit_history) <= 1, "a refit ran between the scheduled ones"
        return first, statistics.median(times)

    ref_first, ref_dec = decisions(exact)
    ref = exact.predict_uncertain(test, cov)
    rows = [{"m": 0, "fit": t_fit, "first": ref_first, "decision": ref_dec}]
    for m in inducing:
        if n <= 2 * m:  # the model stays exact there (ReturnGPConfig.inducing_points)
            continue
        sp = ReturnGP(z[:n], r[:n], config=dataclasses.replace(cfg, inducing_points=m))
        sp.load_state_dict(state)
        sp._fitted = True
        first, dec = decisions(sp)
        got = sp.predict_uncertain(test, cov)
        std = ref.variance.sqrt()
        e_m = (got.mean - ref.mean).abs() / std
        e_s = (got.variance.sqrt() - std).abs() / std
        rows.append({"m": m, "first": first, "decision": dec,
                     "mean_max": float(e_m.max()), "mean_med": float(e_m.median()),
                     "std_max": float(e_s.max()), "std_med": float(e_s.median())})
    return rows


def show(name: str, n: int, rows: list[dict[str, float]]) -> None:
    ex = rows[0]
    print(f"{name}, n = {n}: exact fit {ex['fit']:.1f} s; exact decision after a new point "
          f"{1e3 * ex['decision']:.1f} ms")
    for o in rows[1:]:
        print(f"   m = {o['m']:4d}: decision {1e3 * o['decision']:7.1f} ms "
              f"({ex['decision'] / o['decision']:5.1f}x faster), rebuild {1e3 * o['first']:6.0f} "
              f"ms; mean error max {o['mean_max']:.3f} / median {o['mean_med']:.3f} std, "
              f"std error max {o['std_max']:.3f} / median {o['std_med']:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 2000])
    ap.add_argument("--inducing", type=int, nargs="+", default=[200, 400])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--runs", nargs="*", default=[])
    args = ap.parse_args()
    torch.set_num_threads(1)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        for n in args.sizes:
            z, r, cov, test, cand = synthetic(n, args.repeats)
            show("synthetic (uniform, d = 23)", n, bench(z, r, cov, test, cand, args.inducing,
                                                        args.repeats))
        if args.runs:
            for g in (0, 1, 2):
                z, r, cov, test, cand, cfg = pooled(args.runs, g, args.repeats)
                show(f"grasp type {g}, {len(args.runs)} runs pooled", len(r) - args.repeats,
                     bench(z, r, cov, test, cand, args.inducing, args.repeats, cfg))


if __name__ == "__main__":
    main()
