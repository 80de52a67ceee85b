"""Comparisons over seeds, from run stores built here: which configurations are compared,
the per-seed figures (counted by hand from the trials), the curves' mean and spread, and the
Welch t-test against SciPy's own and against its false-positive rate under the null."""

from __future__ import annotations

import csv
import math
import pathlib

import numpy as np
import pytest
from scipy import stats

from hgrasp_torch.cli import main as hgrasp
from hgrasp_torch.exceptions import RunStoreError
from hgrasp_torch.learning.compare import (
    block_curves,
    compare_groups,
    expand_runs,
    group_runs,
    welch_t_test,
)
from hgrasp_torch.learning.config import config_differences, dump_config, load_config
from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.learning.store import RunStore

# the paper's four configurations (Fig. 4)
CONFIGS = {
    "reps_ucb": ["policy.method=reps", "acquisition.name=ucb"],
    "rwr_ucb": ["policy.method=rwr", "acquisition.name=ucb"],
    "reps_eps": ["policy.method=reps", "acquisition.name=epsilon_greedy"],
    "rwr_eps": ["policy.method=rwr", "acquisition.name=epsilon_greedy"],
}
TRIALS = 150
SEEDS = 3


def _success_pattern(config: str, seed: int) -> np.ndarray:
    """Seed- and configuration-dependent 0/1 outcomes (a fixed random draw)."""
    p = {"reps_ucb": 0.9, "rwr_ucb": 0.6, "reps_eps": 0.85, "rwr_eps": 0.5}[config]
    rng = np.random.default_rng(100 * seed + len(config))
    return rng.random(TRIALS) < p


def _make_run(root: pathlib.Path, config: str, seed: int) -> np.ndarray:
    cfg = load_config(None, [*CONFIGS[config], f"seed={seed}", f"trials={TRIALS}"])
    ok = _success_pattern(config, seed)
    with RunStore.create(root / f"{config}_s{seed}", dump_config(cfg)) as store:
        for i, s in enumerate(ok):
            store.commit_trial(TrialRecord(trial=i, object="P1", grasp_type=0,
                                           success=bool(s), ret=float(s),
                                           pred_mean=0.5 if i else math.nan,
                                           outcome="success" if s else "slipped"), None)
    return ok


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    outcomes = {(c, s): _make_run(root, c, s) for c in CONFIGS for s in range(SEEDS)}
    (root / "logs").mkdir()  # a sweep folder holds more than runs
    return root, outcomes


def test_config_differences_names_the_changed_keys():
    a = load_config(None, ["policy.method=rwr", "seed=3"])
    b = load_config(None, ["seed=4"])
    assert config_differences(a, b) == {"policy.method": ("rwr", "reps")}
    assert config_differences(a, b, ignore=()) == {"policy.method": ("rwr", "reps"),
                                                   "seed": (3, 4)}
    assert config_differences(a, a) == {}
    c = load_config(None, ["record.rerun=false", "gp.ard=true"])
    assert config_differences(c, b, ignore=("record", "seed")) == {"gp.ard": (True, False)}


def test_effective_differences_leave_out_settings_that_change_no_trial():
    """A run without the collision cost, made when its weight and margin had other
    defaults, compares with a run with the cost on that one setting; settings that act
    (both runs use the cost, or the samples are checked) still count."""
    old = load_config(None, ["collision.weight=1.0", "collision.margin=0.02",
                             "collision.reduction=mean", "collision.record=false",
                             "collision.reject_samples=false"])
    coll = load_config(None, ["collision.enabled=true", "collision.reject_samples=false"])
    assert len(config_differences(coll, old)) == 5
    assert config_differences(coll, old, effective=True) == {"collision.enabled": (True, False)}
    heavier = load_config(None, ["collision.enabled=true", "collision.weight=1.0",
                                 "collision.reject_samples=false"])
    assert config_differences(coll, heavier, effective=True) == {
        "collision.weight": (10000.0, 1.0)}
    # checking samples uses the clearance (the table and the body), not the cost's margin
    checked = load_config(None, ["collision.reject_samples=true", "collision.margin=0.01"])
    assert config_differences(checked, old, effective=True) == {
        "collision.reject_samples": (True, False)}
    full = load_config(None, ["collision.reject_samples=true", "collision.body=full"])
    assert config_differences(checked, full, effective=True) == {
        "collision.body": ("auto", "full")}


def test_a_folder_expands_to_its_runs_in_seed_order(sweep_dir, tmp_path):
    root, _ = sweep_dir
    runs = expand_runs([root])
    assert [r.name for r in runs] == [f"{c}_s{s}" for c in sorted(CONFIGS)
                                      for s in range(SEEDS)]
    assert expand_runs([root / "reps_ucb_s1", root / "reps_ucb_s1"]) == [root / "reps_ucb_s1"]
    with pytest.raises(RunStoreError, match="neither a run nor a folder"):
        expand_runs([root / "logs"])
    with pytest.raises(RunStoreError, match="does not exist"):
        expand_runs([tmp_path / "missing"])


def test_the_paper_pairs_are_the_configurations_one_setting_apart(sweep_dir):
    root, outcomes = sweep_dir
    groups = group_runs(expand_runs([root]))
    assert sorted(g.label for g in groups) == sorted(CONFIGS)
    tests = compare_groups(groups, metrics=("overall", "last_100"))
    pairs = {(frozenset((t.a, t.b)), t.differs[0]) for t in tests}
    assert pairs == {
        (frozenset(("reps_ucb", "rwr_ucb")), "policy.method"),
        (frozenset(("reps_eps", "rwr_eps")), "policy.method"),
        (frozenset(("reps_ucb", "reps_eps")), "acquisition.name"),
        (frozenset(("rwr_ucb", "rwr_eps")), "acquisition.name"),
    }  # and not the two that differ in both
    assert len(tests) == 8
    for t in tests:
        for label, values in ((t.a, t.x), (t.b, t.y)):
            seeds = [outcomes[(label, s)] for s in range(SEEDS)]
            want = [ok.mean() if t.metric == "overall" else ok[TRIALS - 100:].mean()
                    for ok in seeds]
            np.testing.assert_allclose(values, want)
        np.testing.assert_allclose([t.t, t.df, t.p], _welch(t.x, t.y), rtol=1e-10)
        # the runs are in seed order in both groups: the paired test matches seed to seed
        paired = stats.ttest_rel(t.x, t.y)
        assert t.paired_n == SEEDS
        np.testing.assert_allclose([t.paired_t, t.paired_p],
                                   [paired.statistic, paired.pvalue], rtol=1e-10)


def _welch(x, y):
    """Welch's statistic and the Welch-Satterthwaite degrees of freedom in closed form."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    va, vb = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    t = (x.mean() - y.mean()) / np.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (len(x) - 1) + vb ** 2 / (len(y) - 1))
    return t, df, 2 * stats.t.sf(abs(t), df)


def test_welch_matches_its_closed_form_and_holds_its_level():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, 6), rng.normal(0.5, 3, 9)
    np.testing.assert_allclose(welch_t_test(x, y), _welch(x, y))
    # values that are not finite (a run too short for the figure) are left out
    np.testing.assert_allclose(welch_t_test([*x, math.nan], y), _welch(x, y))
    # under the null (equal means, unequal spreads and sizes) p < 0.05 about 5 % of the time
    p = np.array([welch_t_test(rng.normal(0, 1, 5), rng.normal(0, 3, 8))[2]
                  for _ in range(4000)])
    assert 0.04 < (p < 0.05).mean() < 0.06
    # undefined without two seeds or without spread
    assert all(math.isnan(v) for v in welch_t_test([1.0], [0.0, 1.0]))
    assert all(math.isnan(v) for v in welch_t_test([1.0, 1.0], [0.5, 0.5]))


def test_the_paired_test_pairs_by_seed_not_by_position():
    from hgrasp_torch.learning.compare import RunGroup
    from hgrasp_torch.learning.config import LearnConfig

    def recs(p):
        return [TrialRecord(trial=i, success=i < 100 * p) for i in range(100)]

    a = RunGroup("a", {"a_s0": recs(0.9), "a_s1": recs(0.5), "a_s2": recs(0.7)},
                 LearnConfig(), {"a_s0": 0, "a_s1": 1, "a_s2": 2})
    b = RunGroup("b", {"b_s2": recs(0.6), "b_s0": recs(0.85), "b_s1": recs(0.41),
                       "b_s7": recs(0.1)},
                 load_config(None, ["policy.method=rwr"]),
                 {"b_s2": 2, "b_s0": 0, "b_s1": 1, "b_s7": 7})
    (t,) = compare_groups([a, b], metrics=("overall",))
    assert t.paired_n == 3  # seed 7 has no partner
    ref = stats.ttest_rel([0.9, 0.5, 0.7], [0.85, 0.41, 0.6])
    np.testing.assert_allclose([t.paired_t, t.paired_p], [ref.statistic, ref.pvalue])


def test_block_curves_are_the_seeds_mean_and_spread(sweep_dir):
    root, outcomes = sweep_dir
    (group,) = [g for g in group_runs(expand_runs([root])) if g.label == "rwr_eps"]
    c = block_curves(group, block=40)
    per_seed = np.array([[outcomes[("rwr_eps", s)][i:i + 40].mean()
                          for i in range(0, TRIALS, 40)] for s in range(SEEDS)])
    np.testing.assert_allclose(c.success_mean, per_seed.mean(0))
    np.testing.assert_allclose(c.success_sd, per_seed.std(0))
    np.testing.assert_allclose(c.success_min, per_seed.min(0))
    assert list(c.start) == [0, 40, 80, 120] and list(c.stop) == [40, 80, 120, 150]
    # the GP error of the trials with a prediction (trial 0 has none): |0.5 - R| = 0.5
    np.testing.assert_allclose(c.gp_error_mean, 0.5)
    assert list(c.seeds) == [SEEDS] * 4


def test_report_of_a_sweep_folder(sweep_dir, tmp_path, capsys):
    root, _ = sweep_dir
    out = tmp_path / "report"
    assert hgrasp(["report", str(root), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Welch t-tests" in text and "policy.method" in text
    for name in ("success_over_seeds.png", "gp_error_over_seeds.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    with open(out / "t_tests.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    groups = {g.label: g for g in group_runs(expand_runs([root]))}
    for row in rows:  # the file's figures are the stores' figures
        want = np.mean([r.overall if row["metric"] == "overall" else r.last_100
                        for r in groups[row["a"]].rows()])
        assert float(row["mean_a"]) == pytest.approx(want, rel=1e-5)
    with open(out / "curves_over_seeds.csv") as f:
        curves = list(csv.DictReader(f))
    assert {r["configuration"] for r in curves} == set(CONFIGS)
    assert all(int(r["seeds"]) == SEEDS for r in curves)
