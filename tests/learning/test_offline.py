"""The offline check of the upper level on a hand-made run store with a known answer.

Two objects, each with its own grasp type: the own type returns 2, the other 0, and the
contexts of the two objects are far apart. A return model that learns from the trials must
then prefer each object's own type, and when the stored returns say the opposite (the
negative control), the other type.
"""

from __future__ import annotations

import math

import pytest
import torch

from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.learning.offline import check_upper_level
from hgrasp_torch.learning.records import CandidateRecord, TrialRecord
from hgrasp_torch.learning.store import RunStore
from hgrasp_torch.models import ReturnGP
from hgrasp_torch.policies import (
    ContextualGaussianPolicy,
    RolloutWindow,
    SquaredExponentialFeatures,
)

D64 = torch.float64
OWN = {"A": 0, "B": 1}


def _context(obj: str, g: torch.Generator) -> torch.Tensor:
    base = torch.zeros(12, dtype=D64)
    base[2] = 0.03 if obj == "A" else 0.09  # contact heights tell the objects apart
    base[8] = base[2]
    return base + 0.002 * torch.randn(12, generator=g, dtype=D64)


def _theta(g: torch.Generator) -> torch.Tensor:
    t = torch.tensor([0, 0, 0.1, 0, 0, 0.16, 0, 1, 0, 0], dtype=D64)
    return t + 0.003 * torch.randn(10, generator=g, dtype=D64)


def _make_run(root, swap: bool = False, trials: int = 60):
    g = torch.Generator().manual_seed(0)

    def ret(obj: str, gt: int) -> float:
        good = (gt == OWN[obj]) != swap
        return 2.0 if good else 0.0

    types = {}
    for gt, obj in ((0, "A"), (1, "B")):  # "demonstrations": each type on its object
        s = torch.stack([_context(obj, g) for _ in range(6)])
        th = torch.stack([_theta(g) for _ in range(6)])
        r = torch.tensor([ret(obj, gt)] * 6, dtype=D64)
        gp = ReturnGP(torch.cat([th, s], 1), r)
        gp.fit()
        phi = SquaredExponentialFeatures.from_data(s, 3, generator=g)
        pol = ContextualGaussianPolicy.from_demonstrations(s, th, phi, min_variance=1e-5)
        win = RolloutWindow(12, 10, maxlen=20)
        types[gt] = {"policy": pol.to_dict(), "gp": gp.checkpoint().as_dict(),
                     "window": win.to_dict()}
    store = RunStore.create(root, "seed: 0\n")
    store.save_checkpoint(None, {"version": 1, "types": types, "database": {}})
    for i in range(trials):
        obj = "A" if i % 2 == 0 else "B"
        chosen = (i // 2) % 2  # the run's own choices: right in half the trials
        cands = tuple(
            CandidateRecord(grasp_type=gt, context=tuple(_context(obj, g).tolist()),
                            context_world=(0.0,) * 12, mu_theta=tuple(_theta(g).tolist()))
            for gt in (0, 1) for _ in range(3))
        c = cands[3 * chosen]
        store.commit_trial(TrialRecord(
            trial=i, object=obj, grasp_type=chosen, context=c.context,
            theta_local=tuple(_theta(g).tolist()), ret=ret(obj, chosen),
            success=ret(obj, chosen) > 0, outcome="success", candidates=cands,
            own_grasp_type=OWN[obj]), None)
    store.close()


@pytest.mark.parametrize("mean", ["zero", "constant"])
def test_the_check_finds_each_objects_own_type(tmp_path, mean):
    _make_run(tmp_path / "run")
    score = check_upper_level(tmp_path / "run", [f"gp.mean={mean}"], start=20)
    assert score.scored == 40 and score.selections == 40
    assert score.run_own_type_rate == pytest.approx(0.5)  # what the stored choices were
    assert score.own_type_rate >= 0.9
    assert math.isfinite(score.log_density) and score.mean_abs_error < 0.5


def test_the_check_on_the_sparse_predictive_finds_the_own_types_too(tmp_path):
    """With 8 inducing inputs the GPs (6 + up to 30 points each) decide on the sparse
    predictive from 17 points on; the two objects' clusters are what it must keep apart."""
    _make_run(tmp_path / "run")
    score = check_upper_level(tmp_path / "run", ["gp.inducing_points=8"], start=20)
    assert score.scored == 40 and score.own_type_rate >= 0.9


def test_negative_control_reversed_returns_reverse_the_choice(tmp_path):
    _make_run(tmp_path / "run", swap=True)
    score = check_upper_level(tmp_path / "run", ["gp.mean=zero"], start=20)
    assert score.own_type_rate <= 0.1


def test_only_modelling_keys_may_change(tmp_path):
    _make_run(tmp_path / "run", trials=4)
    with pytest.raises(ConfigError, match="changes only"):
        check_upper_level(tmp_path / "run", ["policy.method=rwr"])
    with pytest.raises(ConfigError):
        check_upper_level(tmp_path / "run", ["acquisition.variance=latent"])
