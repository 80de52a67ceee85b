"""An offline check of the upper level: the GPs refitted on a stored run, no physics.

A learning run's store holds every trial's executed ``z = [theta, s]`` (candidate frame),
its return, the grasp type chosen and, since schema 2, every candidate the selection
scored (its context and the policy's mean theta). :func:`check_upper_level` replays the
run's data through return models built with *other* modelling choices (``gp.mean``,
``gp.ard``, ``gp.input_scale`` and its scales (``gp.descriptor_scale`` for a run with
``perception.descriptors``), ``acquisition.variance``,
``acquisition.beta``) and asks, trial by trial, what they would have predicted from the
trials before:

- the predictive log density of each trial's return at its executed ``z`` (with the noise
  variance: the density of one observed return), the mean absolute error and how often the
  return fell within one and two predicted standard deviations;
- on trials with stored candidates, which (location, type) the acquisition would have
  chosen, and whether that type is the object's own (the type that succeeds on it).

The models start from the run's initial GP data (``RUN/checkpoints/init.pt``) and are
conditioned on the trials in blocks of ``block`` (one warm refit a block and type), as the
learner conditions after each trial. Candidates are scored with the policy covariances the
trial's selection used (stores from before they were kept: each type's initial one). The
policies and the trials do not change: a modelling choice is judged on the data the run collected,
which is what makes the check fast and paired, and also its limit (the data were chosen by
the run's own models).

Example::

    from hgrasp_torch.learning.offline import check_upper_level
    base = check_upper_level("runs/a")
    zero = check_upper_level("runs/a", ["gp.mean=zero"])
    print(base.format(), zero.format(), sep="\\n")
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hgrasp_torch.exceptions import ConfigError, RunStoreError
from hgrasp_torch.learning.diagnostics import own_type_of
from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.learning.store import RunStore

__all__ = ["UpperLevelScore", "check_upper_level", "CHECKED_KEYS"]

#: The configuration keys the check lets you change (the rest is the run's own).
CHECKED_KEYS: tuple[str, ...] = ("gp.mean", "gp.ard", "gp.input_scale", "gp.position_scale",
                                 "gp.direction_scale", "gp.descriptor_scale",
                                 "gp.inducing_points", "acquisition.variance",
                                 "acquisition.beta")

_LOG2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class UpperLevelScore:
    """What :func:`check_upper_level` measured.

    Attributes:
        label: the run and the overrides.
        scored: trials whose return was predicted (executed trials after ``start``).
        log_density: mean predictive log density of the observed returns.
        mean_abs_error: mean ``|E[R] - R|`` at the executed inputs.
        within_1sd, within_2sd: share of returns within one / two predictive standard
            deviations (observation noise included).
        selections: trials with stored candidates of at least two grasp types.
        own_type_rate: share of those where the acquisition's choice has the object's own
            grasp type (NaN without such trials).
        run_own_type_rate: the same share for the run's actual choices on those trials.
    """

    label: str
    scored: int
    log_density: float
    mean_abs_error: float
    within_1sd: float
    within_2sd: float
    selections: int
    own_type_rate: float
    run_own_type_rate: float

    def format(self) -> str:
        return (f"{self.label}: {self.scored} returns: log density {self.log_density:+.3f}, "
                f"|error| {self.mean_abs_error:.3f}, within 1 / 2 sd "
                f"{100 * self.within_1sd:.0f} / {100 * self.within_2sd:.0f} %; "
                f"{self.selections} selections: own type {100 * self.own_type_rate:.1f} % "
                f"(the run chose it in {100 * self.run_own_type_rate:.1f} %)")


def _z_of(record: TrialRecord) -> torch.Tensor | None:
    if record.theta_local is None or record.context is None or record.grasp_type < 0:
        return None
    return torch.tensor([*record.theta_local, *record.context], dtype=torch.float64)


def check_upper_level(run: str | pathlib.Path, overrides: Sequence[str] = (), *,
                      start: int = 0, block: int = 10) -> UpperLevelScore:
    """Scores the return models of ``run`` rebuilt with ``overrides`` on its stored trials.

    Args:
        run: a run directory.
        overrides: ``key=value`` for the keys in :data:`CHECKED_KEYS`.
        start: trials before this index only condition the models (not scored).
        block: trials per refit.

    Raises:
        ConfigError: an override of another key, or an invalid value.
        RunStoreError: not a run, or a run without its initial checkpoint.
    """
    from hgrasp_torch.learning.config import apply_overrides, config_from_dict, stored_mapping
    from hgrasp_torch.learning.learner import gp_input_bounds, normalise_theta_quaternion
    from hgrasp_torch.models import ReturnGP, ReturnGPCheckpoint, theta_block_covariance
    from hgrasp_torch.policies import ContextualGaussianPolicy

    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if key not in CHECKED_KEYS:
            raise ConfigError(f"the offline check changes only {list(CHECKED_KEYS)}; got {o!r}")
    if block < 1:
        raise ConfigError(f"block must be >= 1, got {block}")
    with RunStore.open(run) as store:
        records = store.trials()
        base = stored_mapping(store.config_yaml)
        try:
            init = store.load_checkpoint(None)
        except RunStoreError as exc:
            raise RunStoreError(f"{exc} (the offline check starts from init.pt)") from None
    cfg = config_from_dict(apply_overrides(base, list(overrides)))
    gps: dict[int, ReturnGP] = {}
    covs: dict[int, torch.Tensor] = {}
    ref_q: dict[int, torch.Tensor] = {}
    for g, entry in init["types"].items():
        ck = ReturnGPCheckpoint.from_dict(entry["gp"])
        gp = ReturnGP(ck.train_Z, ck.train_R, ard=cfg.gp.ard, mean=cfg.gp.mean,
                      input_bounds=gp_input_bounds(cfg, ck.train_Z.shape[1]),
                      inducing_points=cfg.gp.inducing_points or None,
                      seed=int(ck.config.seed))
        gp.fit()
        gps[int(g)] = gp
        covs[int(g)] = ContextualGaussianPolicy.from_dict(entry["policy"]).covariance
        ref_q[int(g)] = ck.train_Z[0, 6:10]
    d = next(iter(gps.values())).dim
    beta = cfg.acquisition.beta
    spread = cfg.acquisition.variance

    logd, err, in1, in2 = [], [], [], []
    own_hits = run_hits = n_sel = 0
    pending: dict[int, list[tuple[torch.Tensor, float]]] = {}
    executed = [r for r in records if _z_of(r) is not None and r.failed_phase in ("", "update")]
    for i, r in enumerate(executed):
        g = int(r.grasp_type)
        if r.trial >= start and g in gps:
            z = _z_of(r).reshape(1, -1)
            with torch.no_grad():
                post = gps[g].posterior(z.unsqueeze(0), observation_noise=True)
            m = float(post.mean.reshape(-1)[0])
            v = max(float(post.variance.reshape(-1)[0]), 1e-12)
            logd.append(-0.5 * (_LOG2PI + math.log(v) + (r.ret - m) ** 2 / v))
            err.append(abs(m - r.ret))
            in1.append(abs(r.ret - m) <= math.sqrt(v))
            in2.append(abs(r.ret - m) <= 2 * math.sqrt(v))
            types = {c.grasp_type for c in r.candidates}
            own = own_type_of(r)
            if len(types) > 1 and own >= 0:
                best, best_g = -math.inf, -1
                for gg in sorted(types):
                    if gg not in gps:
                        continue
                    rows = [c for c in r.candidates if c.grasp_type == gg]
                    th = normalise_theta_quaternion(
                        torch.tensor([c.mu_theta for c in rows], dtype=torch.float64),
                        ref_q[gg])
                    mu = torch.cat([th, torch.tensor([c.context for c in rows],
                                                     dtype=torch.float64)], 1)
                    cov = covs[gg]
                    if gg in r.policy_covariances:  # the policy as it was at the trial
                        cov = torch.tensor(r.policy_covariances[gg], dtype=torch.float64
                                           ).reshape(cov.shape)
                    with torch.no_grad():
                        pred = gps[gg].predict_uncertain_parts(
                            mu, theta_block_covariance(cov, d))
                    var = pred.variance_of_expectation if spread == "expectation" \
                        else pred.variance
                    u = pred.mean + beta * var.clamp_min(0.0).sqrt()
                    if float(u.max()) > best:
                        best, best_g = float(u.max()), gg
                n_sel += 1
                own_hits += int(best_g == own)
                run_hits += int(g == own)
        pending.setdefault(g, []).append((_z_of(r), float(r.ret)))
        last = i == len(executed) - 1
        if last or (executed[i + 1].trial // block) != (r.trial // block):
            for gg, rows in pending.items():
                if gg in gps and rows:
                    gps[gg].condition_on(torch.stack([z for z, _ in rows]),
                                         torch.tensor([y for _, y in rows],
                                                      dtype=torch.float64))
            pending = {}
    label = f"{pathlib.Path(run).name}" + (f" [{', '.join(overrides)}]" if overrides else "")
    mean = (lambda x: float(np.mean(x)) if len(x) else math.nan)  # noqa: E731
    return UpperLevelScore(label, len(logd), mean(logd), mean(err), mean(in1), mean(in2),
                           n_sel, own_hits / n_sel if n_sel else math.nan,
                           run_hits / n_sel if n_sel else math.nan)
