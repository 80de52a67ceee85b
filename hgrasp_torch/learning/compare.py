"""Comparisons over seeds: runs grouped into configurations, their curves' mean and
spread, and Welch t-tests between configurations that differ in one setting.

The paper's Fig. 4 claims are of this kind: REPS against RWR under UCB and under
epsilon-greedy, UCB against epsilon-greedy under REPS and under RWR, each significant or
not at the 5 % level. Which configurations to compare is read from the runs themselves:
two configurations whose stored settings differ in exactly one key (``policy.method``,
``acquisition.name``, ...) are a pair, so the paper's four pairs come out of its four
configurations, and any other one-setting comparison a sweep makes comes out the same way.
Everything here is computed from the run stores.
"""

from __future__ import annotations

import csv
import math
import os
import pathlib
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hgrasp_torch.exceptions import RunStoreError
from hgrasp_torch.learning.config import (
    LearnConfig,
    config_differences,
    config_from_store,
)
from hgrasp_torch.learning.diagnostics import SeedRow, seed_table
from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.learning.store import RunStore

__all__ = [
    "RunGroup",
    "WelchTest",
    "expand_runs",
    "group_runs",
    "welch_t_test",
    "paired_t_test",
    "compare_groups",
    "format_tests",
    "write_tests_csv",
    "block_curves",
    "write_block_curves_csv",
    "METRICS",
]

#: The per-seed figures a t-test compares (keys of :class:`SeedRow`).
METRICS = {"last_100": "success in the last 100 trials", "overall": "success over all trials"}

_SEED_SUFFIX = re.compile(r"(^|_)s\d+$")


@dataclass(frozen=True)
class RunGroup:
    """The runs of one configuration (one per seed).

    Attributes:
        label: the configuration's name in tables and legends.
        runs: run label -> its committed trials.
        config: the configuration of its first run (the runs differ in their seed).
        seeds: run label -> its seed (empty when not known).
    """

    label: str
    runs: Mapping[str, Sequence[TrialRecord]]
    config: LearnConfig
    seeds: Mapping[str, int] = field(default_factory=dict)

    def rows(self) -> tuple[SeedRow, ...]:
        return seed_table(self.runs)


def expand_runs(paths: Sequence[str | os.PathLike[str]]) -> list[pathlib.Path]:
    """Run directories from ``paths``: a run directory as it is, any other directory as
    the runs directly inside it (a sweep's folder), sorted by name.

    Raises:
        RunStoreError: a path that does not exist, or a directory with no run in it.
    """
    out: list[pathlib.Path] = []
    for p in map(pathlib.Path, paths):
        if (p / "trials.db").is_file():
            out.append(p)
        elif p.is_dir():
            inner = sorted((d for d in p.iterdir() if (d / "trials.db").is_file()),
                           key=lambda d: _natural_key(d.name))
            if not inner:
                raise RunStoreError(f"{str(p)!r} is neither a run nor a folder of runs")
            out.extend(inner)
        else:
            raise RunStoreError(f"run {str(p)!r} does not exist")
    seen: set[pathlib.Path] = set()
    unique = []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def _natural_key(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def configuration_of(run: pathlib.Path) -> str:
    """The configuration a run belongs to: its directory's name without the ``_s<seed>``
    that ``hgrasp sweep`` appends; a run named ``s<seed>`` alone is of its folder's."""
    return _SEED_SUFFIX.sub("", run.name) or run.absolute().parent.name


def group_runs(runs: Sequence[pathlib.Path]) -> list[RunGroup]:
    """Reads the runs and groups them into configurations.

    Runs of one configuration are those of the same name but for the seed suffix in the
    same folder (a sweep's ``OUT/<config>_s<seed>``, or a folder of ``s<seed>`` runs); a
    group is labelled by that name, with its folder's name in front where two folders
    have groups of one name.

    Raises:
        RunStoreError: a run that cannot be read or has no committed trials.
    """
    keyed: dict[tuple[pathlib.Path, str], list[pathlib.Path]] = {}
    for run in runs:
        keyed.setdefault((run.absolute().parent, configuration_of(run)), []).append(run)
    names = [k[1] for k in keyed]
    run_names = [run.name for run in runs]
    groups = []
    for (parent, name), members in keyed.items():
        label = name if names.count(name) == 1 else f"{parent.name}/{name}"
        records: dict[str, Sequence[TrialRecord]] = {}
        seeds: dict[str, int] = {}
        config = None
        for run in members:
            with RunStore.open(run) as store:
                recs = store.trials()
                own = config_from_store(store.config_yaml)
            config = config or own
            if not recs:
                raise RunStoreError(f"run {str(run)!r} has no committed trials yet")
            key = run.name if run_names.count(run.name) == 1 else str(run)
            records[key], seeds[key] = recs, own.seed
        assert config is not None
        groups.append(RunGroup(label, records, config, seeds))
    return groups


# ------------------------------------------------------------------------- t-tests

@dataclass(frozen=True)
class WelchTest:
    """A two-sided Welch t-test of one per-seed figure between two configurations.

    Attributes:
        a, b: the groups' labels.
        differs: the one setting they differ in: ``(key, value in a, value in b)``.
        metric: a key of :data:`METRICS`.
        x, y: the per-seed figures (rates in [0, 1]).
        t, df, p: the statistic, the Welch-Satterthwaite degrees of freedom and the
            two-sided p-value (NaN where undefined: fewer than two seeds in a group, or no
            spread in either).
        paired_n, paired_t, paired_p: the paired t-test over the seeds both groups ran
            (runs of one seed share demonstrations and scenes, so the seed-by-seed
            difference removes what the seeds have in common); NaN with fewer than two
            common seeds or no spread in the differences.
    """

    a: str
    b: str
    differs: tuple[str, Any, Any]
    metric: str
    x: tuple[float, ...]
    y: tuple[float, ...]
    t: float
    df: float
    p: float
    paired_n: int = 0
    paired_t: float = math.nan
    paired_p: float = math.nan

    def significant(self, level: float = 0.05) -> bool:
        return math.isfinite(self.p) and self.p < level


def _finite(v: Sequence[float]) -> np.ndarray:
    return np.asarray([x for x in v if math.isfinite(x)], dtype=float)


def welch_t_test(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float]:
    """Welch's unequal-variance t-test of two samples (SciPy's ``ttest_ind``):
    ``(t, df, two-sided p)``, NaN with fewer than two finite values in a sample or no
    spread in either."""
    from scipy import stats

    a, b = _finite(x), _finite(y)
    if len(a) < 2 or len(b) < 2 or a.var(ddof=1) + b.var(ddof=1) == 0.0:
        return math.nan, math.nan, math.nan
    r = stats.ttest_ind(a, b, equal_var=False)
    return float(r.statistic), float(r.df), float(r.pvalue)


def paired_t_test(x: Sequence[float], y: Sequence[float]) -> tuple[float, float]:
    """The two-sided paired t-test of ``x`` against ``y`` (SciPy's ``ttest_rel``) over the
    pairs where both are finite: ``(t, p)``, NaN with fewer than two pairs or no spread
    in the differences."""
    from scipy import stats

    pairs = [(a, b) for a, b in zip(x, y, strict=True) if math.isfinite(a) and math.isfinite(b)]
    d = np.asarray([a - b for a, b in pairs], dtype=float)
    if len(d) < 2 or d.std(ddof=1) == 0.0:
        return math.nan, math.nan
    r = stats.ttest_rel([a for a, _ in pairs], [b for _, b in pairs])
    return float(r.statistic), float(r.pvalue)


def compare_groups(groups: Sequence[RunGroup], metrics: Sequence[str] = tuple(METRICS)
                   ) -> list[WelchTest]:
    """Welch t-tests between every two groups whose configurations differ in exactly one
    setting that changes trials (seed, name, trial count, recording settings and
    :func:`~hgrasp_torch.learning.config.inert_settings` aside), for each metric."""
    tests = []
    for i, ga in enumerate(groups):
        for gb in groups[i + 1:]:
            diff = config_differences(ga.config, gb.config,
                                      ignore=("name", "seed", "trials", "record", "threads"),
                                      effective=True)
            if len(diff) != 1:
                continue
            ((key, (va, vb)),) = diff.items()
            rows_a, rows_b = ga.rows(), gb.rows()
            seed_a = {ga.seeds[r.run]: r for r in rows_a if r.run in ga.seeds}
            seed_b = {gb.seeds[r.run]: r for r in rows_b if r.run in gb.seeds}
            common = sorted(set(seed_a) & set(seed_b))
            for m in metrics:
                x = tuple(getattr(r, m) for r in rows_a)
                y = tuple(getattr(r, m) for r in rows_b)
                pt, pp = paired_t_test([getattr(seed_a[s], m) for s in common],
                                       [getattr(seed_b[s], m) for s in common])
                tests.append(WelchTest(ga.label, gb.label, (key, va, vb), m, x, y,
                                       *welch_t_test(x, y), len(common), pt, pp))
    return tests


def _mean(v: Sequence[float]) -> float:
    f = _finite(v)
    return float(f.mean()) if len(f) else math.nan


def _sd(v: Sequence[float]) -> float:
    f = _finite(v)
    return float(f.std(ddof=1)) if len(f) > 1 else math.nan


def format_tests(tests: Sequence[WelchTest], level: float = 0.05) -> str:
    """The t-tests as a table (means and standard deviations over seeds, in percent)."""
    if not tests:
        return ("t-tests: no two configurations differ in exactly one setting (nothing to "
                "compare)")
    lines = [f"Welch t-tests between configurations that differ in one setting "
             f"(two-sided, {100 * level:g} % level):",
             f"  {'A':22s} {'B':22s} {'setting':22s} {'figure':9s} {'A mean+-sd':>13s} "
             f"{'B mean+-sd':>13s} {'t':>7s} {'df':>6s} {'p':>7s}  (Welch; then paired "
             f"over the common seeds)"]
    for t in tests:
        fig = "last 100" if t.metric == "last_100" else t.metric
        verdict = "significant" if t.significant(level) else "not significant"
        if not math.isfinite(t.p):
            verdict = "undefined"
        lines.append(
            f"  {t.a:22s} {t.b:22s} {t.differs[0]:22s} {fig:9s} "
            f"{100 * _mean(t.x):5.1f}+-{100 * _sd(t.x):5.1f} "
            f"{100 * _mean(t.y):5.1f}+-{100 * _sd(t.y):5.1f} {t.t:7.2f} {t.df:6.1f} "
            f"{t.p:7.4f}  {verdict} (n = {len(t.x)}, {len(t.y)}); paired: "
            + (f"t {t.paired_t:.2f}, p {t.paired_p:.4f} ({t.paired_n} seeds)"
               if math.isfinite(t.paired_p) else f"undefined ({t.paired_n} seeds)"))
    return "\n".join(lines)


def write_tests_csv(tests: Sequence[WelchTest], path: pathlib.Path) -> pathlib.Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["a", "b", "setting", "value_a", "value_b", "metric", "n_a", "n_b",
                    "mean_a", "sd_a", "mean_b", "sd_b", "t", "df", "p", "paired_n",
                    "paired_t", "paired_p"])
        for t in tests:
            w.writerow([t.a, t.b, t.differs[0], t.differs[1], t.differs[2], t.metric,
                        len(t.x), len(t.y), _g(_mean(t.x)), _g(_sd(t.x)), _g(_mean(t.y)),
                        _g(_sd(t.y)), _g(t.t), _g(t.df), _g(t.p),
                        t.paired_n, _g(t.paired_t), _g(t.paired_p)])
    return path


def _g(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.6g}"


# ------------------------------------------------------------------------- curves

@dataclass(frozen=True)
class BlockCurves:
    """A group's success rate and GP error per block of trials over its seeds.

    ``block`` trials a block (the last may be shorter). Every array has one entry per
    block (NaN where no seed reached it); ``seeds`` counts
    the runs with trials in the block. ``success_*`` are rates in [0, 1]; ``gp_error_*``
    the mean ``|E[R] - R|`` of the block's trials with a prediction.
    """

    label: str
    block: int
    start: np.ndarray
    stop: np.ndarray
    seeds: np.ndarray
    success_mean: np.ndarray
    success_sd: np.ndarray
    success_min: np.ndarray
    success_max: np.ndarray
    gp_error_mean: np.ndarray
    gp_error_sd: np.ndarray


def block_curves(group: RunGroup, block: int = 20) -> BlockCurves:
    """Fig. 4(b) and 4(c) of one configuration: per block of ``block`` trials, the mean,
    standard deviation (over seeds, ddof 0) and range of the success rate, and the mean
    and standard deviation of the GP's absolute error."""
    n = max(max((r.trial for r in recs), default=-1) + 1 for recs in group.runs.values())
    from hgrasp_torch.viz.plots import block_gp_error, block_success

    succ = np.stack([block_success(recs, block, n) for recs in group.runs.values()])
    err = np.stack([block_gp_error(recs, block, n) for recs in group.runs.values()])
    k = succ.shape[1]
    start = np.arange(k) * block
    with warnings.catch_warnings():  # blocks no seed reached are all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return BlockCurves(
            group.label, block, start, np.minimum(start + block, n), np.isfinite(succ).sum(0),
            np.nanmean(succ, 0), np.nanstd(succ, 0), np.nanmin(succ, 0), np.nanmax(succ, 0),
            np.nanmean(err, 0), np.nanstd(err, 0))


def write_block_curves_csv(curves: Sequence[BlockCurves], path: pathlib.Path) -> pathlib.Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["configuration", "first_trial", "last_trial", "seeds", "success_mean",
                    "success_sd", "success_min", "success_max", "gp_error_mean",
                    "gp_error_sd"])
        for c in curves:
            for i in range(len(c.start)):
                w.writerow([c.label, int(c.start[i]) + 1, int(c.stop[i]), int(c.seeds[i]),
                            _g(c.success_mean[i]), _g(c.success_sd[i]), _g(c.success_min[i]),
                            _g(c.success_max[i]), _g(c.gp_error_mean[i]),
                            _g(c.gp_error_sd[i])])
    return path
