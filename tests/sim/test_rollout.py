"""Tests of rollouts with the soft object (hgrasp_torch.sim.rollout): a scripted pinch lifts
the bag around its centre and loses it from its top (paper Sec. 4.3), and a blow-up is a
failed trial with its reason."""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType, Outcome
from hgrasp_torch.sim import GraspSimulator, SceneConfig, SimConfig, get_object
from hgrasp_torch.sim.judges import SimulatedJudge
from hgrasp_torch.sim.objects import SoftBodySpec

_P = GraspType.PRECISION

#: The scripted pinch's height (m) relative to its rule (3 mm above the centre): at the
#: top, the fingertips close on the top skin; around the centre, they squeeze the bag.
TOP, CENTRE = 0.0, -0.02


@pytest.fixture(scope="module")
def bag():
    # the bag lying along x (the pinch closes across its 8 cm width)
    s = GraspSimulator(objects=["deformable"], seed=0,
                       config=SimConfig(scene=SceneConfig(yaw_range=0.0)))
    yield s
    s.close()


def _pinch(sim: GraspSimulator, dz: float, seed: int = 1):
    sim.reset("deformable", seed=seed)
    theta = sim.scripted_theta(_P)
    theta[[2, 5]] += dz  # grasp and via point
    return sim.execute(theta, _P)


def test_a_pinch_around_the_centre_lifts_the_bag_and_one_at_the_top_loses_it(bag) -> None:
    centre = _pinch(bag, CENTRE)
    assert centre.outcome is Outcome.SUCCESS, centre.reason
    assert centre.lift_height > 0.12
    assert {"thumb", "index"} <= set(centre.contacts.fingers)
    # a person watching says yes: lifted, held through the shake
    assert SimulatedJudge().judge(bag, centre, None, _P).success
    track = bag.last_track
    assert track.phases[-1] == "settle_back" and len(track.times) > 10

    top = _pinch(bag, TOP)
    assert top.outcome is Outcome.SLIPPED, top.reason
    assert top.lift_height < 0.02 and "slipped during the lift" in top.reason
    assert not SimulatedJudge().judge(bag, top, None, _P).success


def test_a_blow_up_in_the_rollout_is_a_failed_trial_with_its_reason() -> None:
    # a step ten times too coarse: the bag settles and is seen, then explodes in the rollout
    wild = get_object("deformable").with_(name="coarse", soft=SoftBodySpec(time_step=0.01))
    with GraspSimulator(objects=[wild], seed=0,
                        config=SimConfig(scene=SceneConfig(yaw_range=0.0))) as s:
        s.reset("coarse", seed=1)
        theta = s.scripted_theta(_P)
        theta[[2, 5]] += CENTRE
        res = s.execute(theta, _P)
    assert res.outcome is Outcome.PHYSICS_BLOWUP
    assert "soft body" in res.reason and res.ret == 0.0
    assert res.quality == 0.0 and not res.force_closure
    assert np.isfinite(res.timings["physics"])
