"""Our episodic REPS and RWR against MushroomRL 1.10.2's REPS and RWR (non-contextual case).

Problems (10-D, maximise, start N(0, I)): an ill-conditioned quadratic
``R = -(theta - theta*)^T A (theta - theta*)`` with ``A = diag(logspace(0, 2, 10))``,
``theta* = 1``; and the 10-D Rosenbrock function, ``R = -sum 100 (x_{i+1} - x_i^2)^2 +
(1 - x_i)^2``.

Fairness:
- Same samples: at every iteration each algorithm draws ``theta = mu + L z`` from its own
  current distribution with the *same* standard normals ``z`` (one numpy stream per seed,
  shared by all algorithms: common random numbers), same ``n`` per update, same iterations.
- MushroomRL's ``REPS``/``RWR`` are built with a ``GaussianCholeskyDistribution`` (full
  covariance, like ours) and updated through their ``_update(Jep, theta)`` (what
  ``BlackBoxOptimization.fit`` calls once it has extracted the returns; its ``Core`` loop
  and a one-step MDP would only add overhead to its timings). ``_update`` subtracts
  ``max(Jep)`` from the caller's array in place, so it is handed a copy.
- Same KL bound for both REPS (0.3, the paper's). Ours runs with the paper's covariance
  blend (half old, half new) and also with ``covariance_blend=1`` (plain weighted ML, as
  MushroomRL does).
- MushroomRL's RWR weights are ``exp(beta (J - max J))``, not scale-free: its ``beta`` is
  picked per problem from a grid as the best final return (the most favourable choice for
  the peer); ours uses Osa's fixed ``exp(10 (R - R_max) / (R_max - R_min))``.

With ``covariance_blend=1`` our REPS and MushroomRL's compute the same update (KL-bounded
weights, weighted ML of a full-covariance Gaussian), so their returns should agree to
several digits: an independent check of both.

Timing: one update at n = 200 samples, d = 10 (median and minimum over repetitions, in the
same run), and ours also with 30-D contexts and 12 SE features (the paper's setting).
Targets: our REPS reaches MushroomRL's final return or better; one update at 200 samples
takes 20 ms or less. Prints figures and ratios; exits 0.

Run: ``python benchmarks/bench_policy_search.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable

# one BLAS thread for numpy (MushroomRL) as for torch (ours): the machines are shared
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hgrasp_torch.policies import (  # noqa: E402
    REPS,
    RWR,
    ContextualGaussianPolicy,
    EpisodicPolicySearch,
    SquaredExponentialFeatures,
)

DIM = 10


def quadratic(theta: np.ndarray) -> np.ndarray:
    a = np.logspace(0, 2, DIM)
    d = theta - 1.0
    return -np.sum(a * d * d, axis=-1)


def rosenbrock(theta: np.ndarray) -> np.ndarray:
    x = theta
    return -np.sum(100.0 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (1.0 - x[..., :-1]) ** 2,
                   axis=-1)


PROBLEMS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "quadratic": quadratic,
    "rosenbrock": rosenbrock,
}


# ------------------------------------------------------------------------- runners
class Ours:
    def __init__(self, algorithm: EpisodicPolicySearch) -> None:
        self.algorithm = algorithm
        self.s = np.zeros((1, 1))
        feats = SquaredExponentialFeatures.from_data(self.s, 0)  # constant context: bias
        self.policy = ContextualGaussianPolicy(1, DIM, feats, covariance=np.eye(DIM))
        self.failures = 0

    def mean_and_chol(self) -> tuple[np.ndarray, np.ndarray]:
        return self.policy.mean(self.s).numpy()[0], self.policy.scale_tril.numpy()

    def update(self, theta: np.ndarray, ret: np.ndarray) -> None:
        s = np.zeros((theta.shape[0], 1))
        out = self.algorithm.update(self.policy, s, theta, ret)
        self.failures += int(not out.converged)
        self.policy = out.policy


class Mushroom:
    def __init__(self, kind: str, param: float) -> None:
        from mushroom_rl.algorithms.policy_search import REPS as MREPS
        from mushroom_rl.algorithms.policy_search import RWR as MRWR
        from mushroom_rl.core import MDPInfo
        from mushroom_rl.distributions import GaussianCholeskyDistribution
        from mushroom_rl.utils.spaces import Box

        info = MDPInfo(Box(-np.ones(1), np.ones(1)), Box(-np.ones(DIM), np.ones(DIM)), 1.0, 1)
        self.dist = GaussianCholeskyDistribution(np.zeros(DIM), np.eye(DIM))
        cls = MREPS if kind == "reps" else MRWR
        self.agent = cls(info, self.dist, None, param)
        self.failures = 0

    def mean_and_chol(self) -> tuple[np.ndarray, np.ndarray]:
        return self.dist._mu.copy(), self.dist._chol_sigma.copy()

    def update(self, theta: np.ndarray, ret: np.ndarray) -> None:
        try:
            with np.errstate(all="ignore"):
                self.agent._update(ret.copy(), theta)  # it mutates Jep in place
        except np.linalg.LinAlgError:  # covariance lost positive definiteness
            self.failures += 1
            return
        if not (np.all(np.isfinite(self.dist._mu))
                and np.all(np.isfinite(self.dist._chol_sigma))):
            self.failures += 1  # one sample took all the weight: Z = 0, NaN covariance


def run(make: Callable[[], Ours | Mushroom], f: Callable[[np.ndarray], np.ndarray],
        seed: int, n: int, iterations: int) -> tuple[float, float, int]:
    """Returns (f(final mean), mean sampled return of the last batch, failures)."""
    rng = np.random.default_rng(seed)
    algo = make()
    ret = np.zeros(n)
    for _ in range(iterations):
        mu, chol = algo.mean_and_chol()
        z = rng.standard_normal((n, DIM))
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(chol))):
            break  # a peer that produced NaN stays failed (reported as nan)
        theta = mu + z @ chol.T
        ret = f(theta)
        algo.update(theta, ret)
    mu, _ = algo.mean_and_chol()
    with np.errstate(all="ignore"):
        return float(f(mu)), float(ret.mean()), algo.failures


def timing(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds and iterations")
    args = parser.parse_args()
    torch.set_num_threads(1)
    seeds = range(3) if args.quick else range(5)
    iterations = 30 if args.quick else 60
    n = 100
    print(f"MushroomRL vs hgrasp_torch, d = {DIM}, n = {n} samples per update, "
          f"{iterations} updates, seeds {list(seeds)}\n")

    betas = (0.001, 0.01, 0.1, 1.0, 10.0)
    results: dict[str, dict[str, list[tuple[float, float, int]]]] = {}
    for pname, f in PROBLEMS.items():
        cfg: dict[str, Callable[[], Ours | Mushroom]] = {
            "ours REPS (eps 0.3, blend 0.5)": lambda: Ours(REPS(epsilon=0.3)),
            "ours REPS (eps 0.3, blend 1.0)": lambda: Ours(REPS(epsilon=0.3,
                                                                covariance_blend=1.0)),
            "mushroom REPS (eps 0.3)": lambda: Mushroom("reps", 0.3),
            "ours RWR (beta 10, blend 0.5)": lambda: Ours(RWR()),
        }
        for b in betas:
            cfg[f"mushroom RWR (beta {b:g})"] = (lambda b=b: Mushroom("rwr", b))
        results[pname] = {name: [run(make, f, s, n, iterations) for s in seeds]
                          for name, make in cfg.items()}

    for pname, table in results.items():
        print(f"== {pname}: final return f(mean), mean over seeds (higher is better)")
        print(f"   {'algorithm':34s} {'f(mean)':>12s} {'min..max':>25s} {'last batch':>12s}"
              f" {'failures':>8s}")
        for name, rows in table.items():
            fm = [r[0] for r in rows]
            print(f"   {name:34s} {np.mean(fm):12.4g} {min(fm):12.4g}..{max(fm):<12.4g}"
                  f" {np.mean([r[1] for r in rows]):12.4g} {sum(r[2] for r in rows):8d}")
        mrwr = {k: np.mean([r[0] for r in v]) for k, v in table.items()
                if k.startswith("mushroom RWR")}
        best = max(mrwr, key=lambda k: -np.inf if np.isnan(mrwr[k]) else mrwr[k])
        print(f"   best MushroomRL RWR beta on this problem: {best}")
        ours = np.mean([r[0] for r in table["ours REPS (eps 0.3, blend 0.5)"]])
        ours1 = np.mean([r[0] for r in table["ours REPS (eps 0.3, blend 1.0)"]])
        peer = np.mean([r[0] for r in table["mushroom REPS (eps 0.3)"]])
        ok = ours >= peer
        print(f"   REPS final return: ours {ours:.4g} (blend 1.0: {ours1:.4g}) vs MushroomRL "
              f"{peer:.4g}; ratio of regrets peer/ours {(-peer) / max(-ours, 1e-300):.3g}x -> "
              f"ours >= MushroomRL: {'yes' if ok else 'NO'}\n")

    # --------------------------------------------------------------- time per update
    rng = np.random.default_rng(0)
    theta = rng.standard_normal((200, DIM))
    ret = quadratic(theta)
    repeats = 30 if args.quick else 100
    ours_reps = Ours(REPS(epsilon=0.3))
    ours_rwr = Ours(RWR())
    peer_reps = Mushroom("reps", 0.3)
    peer_rwr = Mushroom("rwr", 0.1)
    s_ctx = rng.normal(size=(200, 30))
    feats = SquaredExponentialFeatures.from_data(s_ctx, 12,
                                                 generator=torch.Generator().manual_seed(0))
    pi_ctx = ContextualGaussianPolicy(30, DIM, feats)
    th_ctx = pi_ctx.sample(s_ctx, torch.Generator().manual_seed(1)).numpy()
    ret_ctx = quadratic(th_ctx)
    reps = REPS(epsilon=0.3)
    base = ours_reps.policy
    s0 = np.zeros((200, 1))
    times = {
        "ours REPS": timing(lambda: reps.update(base, s0, theta, ret), repeats),
        "mushroom REPS": timing(lambda: peer_reps.agent._update(ret.copy(), theta), repeats),
        "ours RWR": timing(lambda: RWR().update(ours_rwr.policy, s0, theta, ret), repeats),
        "mushroom RWR": timing(lambda: peer_rwr.agent._update(ret.copy(), theta), repeats),
        "ours REPS, 30-D context, 12 SE features": timing(
            lambda: reps.update(pi_ctx, s_ctx, th_ctx, ret_ctx), repeats),
    }
    print(f"== time per update, n = 200, d = {DIM} ({repeats} repeats, torch and BLAS 1 "
          "thread)")
    for name, (med, best) in times.items():
        print(f"   {name:42s} median {med:7.2f} ms   min {best:7.2f} ms")
    for ours_name, peer_name in (("ours REPS", "mushroom REPS"), ("ours RWR", "mushroom RWR")):
        print(f"   {ours_name} / {peer_name}: median ratio "
              f"{times[ours_name][0] / times[peer_name][0]:.2f}x, min ratio "
              f"{times[ours_name][1] / times[peer_name][1]:.2f}x")
    for name in ("ours REPS", "ours REPS, 30-D context, 12 SE features"):
        med = times[name][0]
        print(f"   {name} at n = 200: {med:.2f} ms median; within 20 ms: "
              f"{'yes' if med <= 20.0 else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
