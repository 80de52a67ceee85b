"""The grasp-type exclusivity matrix on a small sample (the full 20-per-cell matrix:
``experiments/exclusivity_matrix.py``).

Demonstrations of type g must succeed on the type's own training objects (>= 4 of 6 here)
and mostly fail on the other types' objects (<= 1 of 4 here). The own-type bound is looser
than the clean matrix's 90% (measured: 18-20 of 20 on every own cell, foreign cells at most 5 of
20, see the report of experiments/exclusivity_matrix.py) so that a sample of 6 at a true 90%
fails it with probability 0.016 only; a type at the 30% of a broken recipe, object or physics
setting passes it with probability 0.07, and a type that holds foreign objects at 50% passes
the second bound with probability 0.31.
"""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType
from hgrasp_torch.sim import scripted_demonstrations, training_objects


@pytest.mark.slow
@pytest.mark.parametrize("grasp_type", list(GraspType))
def test_exclusivity_small_sample(sim, grasp_type: GraspType) -> None:
    own = scripted_demonstrations(sim, grasp_type, n=6, seed=int(grasp_type) + 100)
    assert len(own) == 6
    assert {d.object_name for d in own} == {o.name for o in training_objects(grasp_type)}
    n_own = sum(d.result.success for d in own)
    assert n_own >= 4, [(d.object_name, d.result.outcome, d.result.reason) for d in own]
    for d in own:
        assert d.theta.shape == (10,) and d.grasp_type is grasp_type
        assert d.observation.object_name == d.object_name
        if d.result.success:  # R = c1 Q + c2 delta_FC (a two-finger pinch may lack FC)
            cfg = sim.config.reward
            assert d.result.ret == pytest.approx(
                cfg.c1 * d.result.quality + cfg.c2 * d.result.force_closure)
    others = [o.name for g in GraspType if g is not grasp_type for o in training_objects(g)]
    foreign = scripted_demonstrations(sim, grasp_type, n=4, seed=int(grasp_type) + 200,
                                      objects=others)
    n_foreign = sum(d.result.success for d in foreign)
    assert n_foreign <= 1, [(d.object_name, d.result.outcome) for d in foreign]
    assert all(d.result.ret == 0.0 for d in foreign if not d.result.success)
    assert np.isfinite([d.result.quality for d in foreign]).all()
