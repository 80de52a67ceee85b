"""Checkpoints of the learner: what a checkpoint rebuilds, and the memory it frees
(on the toy environment of tests/learning/toy_env.py)."""

from __future__ import annotations

import pathlib
import sys

import pytest

from hgrasp_torch.learning import checkpoints
from hgrasp_torch.learning.config import load_config
from hgrasp_torch.learning.learner import HierarchicalLearner

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from toy_env import ToyEnvironment, toy_demonstrations  # noqa: E402

CFG = load_config(None, ["perception.num_candidates=3", "trials=6", "record.rerun=false",
                         "demos.per_type=4", "policy.window=10"])


@pytest.fixture(scope="module")
def demos():
    return toy_demonstrations(ToyEnvironment(), per_type=4, seed=1)


def test_checkpoint_frees_the_models_it_replaces(demos, monkeypatch):
    """A replaced GP is a reference cycle: it stays in memory until a full garbage
    collection, which checkpoint() runs once the replaced models' estimated size passes
    GARBAGE_BUDGET (without it, a 2,000-trial run grew by about 1 MB a trial)."""
    import gc
    import weakref

    gc.collect()
    gc.disable()  # only the collections checkpoint() runs
    try:
        for budget, freed in ((10**12, False), (0, True)):
            monkeypatch.setattr(checkpoints, "GARBAGE_BUDGET", budget)
            learner, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
            rec = learner.run_trial(0).record
            old = weakref.ref(learner.models[rec.grasp_type].gp)
            learner.checkpoint()
            assert learner.models[rec.grasp_type].gp is not old()
            assert (old() is None) == freed
    finally:
        gc.enable()


def test_a_checkpoint_rebuilds_only_what_a_trial_changed(demos):
    learner, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    learner.checkpoint()
    before, db = dict(learner.models), learner.database
    rec = learner.run_trial(0).record
    assert rec.failed_phase == ""
    state = learner.checkpoint()
    assert state["version"] == checkpoints.STATE_VERSION
    for g, m in learner.models.items():
        assert (m is before[g]) == (g != rec.grasp_type)
    if not rec.success:
        assert learner.database is db
    # and the rebuilt learner is the one a resumed run rebuilds from the state
    again = HierarchicalLearner.from_state_dict(ToyEnvironment(), CFG, state)
    a, b = learner.run_trial(1).record, again.run_trial(1).record
    assert (a.theta, a.ret, a.grasp_type) == (b.theta, b.ret, b.grasp_type)
