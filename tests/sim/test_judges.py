"""Tests of the judges of grasps and the judged environment (hgrasp_torch.sim.judges)."""

from __future__ import annotations

import io
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from hgrasp_torch.environment import Environment, GraspType, Observation, Outcome, RolloutResult
from hgrasp_torch.exceptions import ConfigError, JudgeError
from hgrasp_torch.sim.judges import (
    InteractiveJudge,
    JudgedEnvironment,
    JudgedRolloutResult,
    Judgement,
    SimulatedJudge,
)
from hgrasp_torch.sim.rollout import ObjectTrack

_P = GraspType.PRECISION


def _track(rel_z: list[float], obj_z: list[float], phases: list[str]) -> ObjectTrack:
    """A track whose tool frame sits ``rel_z`` above the object (x, y fixed)."""
    obj = np.array([[0.6, 0.0, z] for z in obj_z])
    tool = obj + np.array([[0.0, 0.0, r] for r in rel_z])
    return ObjectTrack(times=np.arange(len(obj_z)) * 0.05, phases=tuple(phases),
                       object_positions=obj, tool_positions=tool, lift_start=(0.02, 0.12))


def _result(outcome: Outcome = Outcome.SUCCESS, lift: float = 0.15) -> RolloutResult:
    return RolloutResult(outcome=outcome, ret=3.0, lift_height=lift, reason="")


# ---------------------------------------------------------------------- SimulatedJudge rule
_PH = ["lift"] * 4 + ["shake"] * 4 + ["settle_back"]


def test_simulated_judge_says_yes_to_a_firm_lift_and_gives_its_constant() -> None:
    z = [0.05, 0.1, 0.15, 0.17] + [0.17] * 5
    env = SimpleNamespace(last_track=_track([0.1] * 9, z, _PH))
    j = SimulatedJudge(success_return=2.5).judge(env, _result(), np.zeros(10), _P)
    assert j.success and j.ret == 2.5 and j.note.startswith("yes")


def test_simulated_judge_says_no_when_the_object_slides_in_the_hand_during_the_shake() -> None:
    # the physics would call it a success (still 12 cm up, touching); it slid 3 cm
    z = [0.05, 0.1, 0.15, 0.17, 0.16, 0.15, 0.14, 0.14, 0.14]
    rel = [0.1, 0.1, 0.1, 0.1, 0.11, 0.12, 0.13, 0.13, 0.13]
    env = SimpleNamespace(last_track=_track(rel, z, _PH))
    j = SimulatedJudge().judge(env, _result(), np.zeros(10), _P)
    assert not j.success and j.ret == 0.0 and "slid 3.0 cm" in j.note
    # a looser judge lets the same rollout pass: the threshold is what decides
    assert SimulatedJudge(max_slide=0.04).judge(env, _result(), np.zeros(10), _P).success


def test_simulated_judge_says_no_when_the_object_stays_low_or_was_lost_in_the_lift() -> None:
    low = SimpleNamespace(last_track=_track([0.1] * 9, [0.03] * 4 + [0.05] * 5, _PH))
    j = SimulatedJudge().judge(low, _result(), np.zeros(10), _P)
    assert not j.success and "ends 3.0 cm up" in j.note
    lost = SimpleNamespace(last_track=_track([0.1, 0.15], [0.03, 0.03], ["lift", "lift"]))
    j = SimulatedJudge().judge(lost, _result(Outcome.SLIPPED), np.zeros(10), _P)
    assert not j.success and "during the lift" in j.note


@pytest.mark.parametrize("outcome", [Outcome.NO_CONTACT, Outcome.COLLISION, Outcome.UNREACHABLE,
                                     Outcome.PHYSICS_BLOWUP, Outcome.ERROR])
def test_simulated_judge_says_no_when_nothing_was_lifted(outcome) -> None:
    env = SimpleNamespace(last_track=None)
    j = SimulatedJudge().judge(env, _result(outcome), np.zeros(10), _P)
    assert not j.success and j.ret == 0.0 and outcome.value in j.note


def test_simulated_judge_without_a_track_falls_back_on_the_physics() -> None:
    env = object()  # records no track
    assert SimulatedJudge().judge(env, _result(lift=0.14), np.zeros(10), _P).success
    assert not SimulatedJudge().judge(env, _result(lift=0.05), np.zeros(10), _P).success
    assert not SimulatedJudge().judge(env, _result(Outcome.SLIPPED), np.zeros(10), _P).success


def test_judges_refuse_bad_settings() -> None:
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ConfigError):
            SimulatedJudge(success_return=bad)
    with pytest.raises(ConfigError):
        SimulatedJudge(min_rise=0.0)
    with pytest.raises(ConfigError):
        JudgedEnvironment(SimpleNamespace(), judge=object())


# ---------------------------------------------------------------------- InteractiveJudge
def test_interactive_judge_reasks_on_other_input_and_takes_yes_and_no(tmp_path) -> None:
    out = io.StringIO()
    j = InteractiveJudge(3.0, input=io.StringIO("maybe\n\nYes\n n \n"), output=out,
                         image_dir=tmp_path, open_images=False)
    env = SimpleNamespace()  # nothing to render: no picture, still asked
    a = j.judge(env, _result(), np.zeros(10), _P)
    b = j.judge(env, _result(Outcome.SLIPPED, 0.0), np.zeros(10), GraspType.POWER)
    assert (a.success, a.ret) == (True, 3.0) and (b.success, b.ret) == (False, 0.0)
    text = out.getvalue()
    assert text.count("grasp successful? [y/n]") == 4  # two re-asks, then one each
    assert "please answer y or n (got 'maybe')" in text
    assert text.startswith("trial 0: object by precision; the physics says success; risen "
                           "15.0 cm; no picture\n")
    assert "trial 1: object by power; the physics says slipped; risen 0.0 cm" in text


def test_interactive_judge_raises_when_the_input_ends_before_an_answer(tmp_path) -> None:
    j = InteractiveJudge(input=io.StringIO("what?\n"), output=io.StringIO(),
                         image_dir=tmp_path, open_images=False)
    with pytest.raises(JudgeError, match="ended before"):
        j.judge(SimpleNamespace(), _result(), np.zeros(10), _P)


def test_interactive_judge_without_a_terminal_fails_when_created(monkeypatch) -> None:
    with pytest.raises(JudgeError, match="not one"):
        InteractiveJudge(input=io.StringIO("y\n"), require_tty=True)
    monkeypatch.setattr(sys, "stdin", io.StringIO("y\n"))  # a pipe: not a terminal
    with pytest.raises(JudgeError, match="terminal"):
        InteractiveJudge()
    closed = io.StringIO("y\n")
    closed.close()
    with pytest.raises(JudgeError, match="closed"):
        InteractiveJudge(input=closed)
    monkeypatch.setattr(sys, "stdin", closed)
    with pytest.raises(JudgeError, match="closed"):
        InteractiveJudge()


# ---------------------------------------------------------------------- with PyBullet
def test_judged_environment_replaces_return_and_success_and_keeps_the_physics(sim, tmp_path,
                                                                             monkeypatch):
    class Refuses:
        def judge(self, env, result, theta, grasp_type):
            assert env is sim and grasp_type is _P
            return Judgement(False, 0.0, "no (scripted)")

    env = JudgedEnvironment(sim, Refuses())
    assert isinstance(env, Environment) and env.grasp_types == sim.grasp_types
    obs = env.reset("P1", seed=3)
    assert isinstance(obs, Observation) and env.scene is sim.scene  # delegated
    theta = env.scripted_theta(_P)
    res = env.execute(theta, _P)
    assert isinstance(res, JudgedRolloutResult)
    assert res.outcome is Outcome.SUCCESS and res.physics_return > 0  # the physics held it
    assert res.success is False and res.ret == 0.0  # the judge's answer
    assert res.reason == "judge: no (scripted)"

    # the simulated judge agrees with the physics on this firm pinch; its constant is the return
    env = JudgedEnvironment(sim, SimulatedJudge(success_return=2.0))
    env.reset("P1", seed=3)
    res = env.execute(theta, _P)
    assert res.success and res.ret == 2.0 and res.outcome is Outcome.SUCCESS
    assert res.reason.startswith("judge: yes: up ")
    # what the learner writes into the trial record
    assert (float(res.ret), bool(res.success), res.outcome.value) == (2.0, True, "success")

    # a grasp that misses: physics and judge say no, the physics' reason stays first
    far = theta.copy()
    far[[0, 3]] += 0.08
    env.reset("P1", seed=3)
    res = env.execute(far, _P)
    assert not res.success and res.ret == 0.0 and res.outcome is not Outcome.SUCCESS
    assert res.reason.split("; judge: ")[0] and "; judge: no" in res.reason

    # the person's judge on the same scene: a picture, a summary, the answer
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = io.StringIO()
    person = InteractiveJudge(input=io.StringIO("x\ny\n"), output=out, image_dir=tmp_path,
                              image_size=(160, 120))  # xdg-open tried: no display, no error
    env = JudgedEnvironment(sim, person)
    env.reset("P1", seed=3)
    res = env.execute(theta, _P)
    assert res.success and res.ret == 1.0
    import matplotlib.image

    img = matplotlib.image.imread(person.last_image)
    assert img.shape[:2] == (120, 160) and img[..., :3].std() > 0.05  # a picture, not blank
    assert "trial 0: P1 by precision; the physics says success; risen" in out.getvalue()
    assert str(person.last_image) in out.getvalue()
