"""Learner and run-driver mechanics on a deterministic toy environment.

What is checked here is bookkeeping, not learning: failed phases become failed trials,
checkpoints restore the learner exactly, the same seed repeats the same trials, and a
stopped run resumed through the store continues the uninterrupted sequence. The toy
environment's "physics" is a closed form (tests/learning/toy_env.py); the evidence that
learning works is the simulator test in test_end_to_end.py.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pathlib
import sys

import numpy as np
import pytest
import torch

from hgrasp_torch.learning.config import load_config
from hgrasp_torch.learning.learner import HierarchicalLearner, normalise_theta_quaternion
from hgrasp_torch.learning.run import RunOptions, run_learning
from hgrasp_torch.learning.store import RunStore

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from toy_env import ToyEnvironment, toy_demonstrations  # noqa: E402

if not hasattr(pytest.importorskip("hgrasp_torch.acquisition"), "make_acquisition"):
    pytest.skip("hgrasp_torch.acquisition.make_acquisition has not landed", allow_module_level=True)

CFG = load_config(None, ["perception.num_candidates=3", "trials=6", "record.rerun=false",
                         "demos.per_type=4", "policy.window=10"])


@pytest.fixture(scope="module")
def demos():
    return toy_demonstrations(ToyEnvironment(), per_type=4, seed=1)


def _strip(rec):
    d = dataclasses.asdict(rec)
    d.pop("timings")
    return d


def _same(a, b) -> bool:
    da, db = _strip(a), _strip(b)
    for k in da:
        x, y = da[k], db[k]
        if isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif isinstance(x, tuple) and x and isinstance(x[0], float):
            if not np.allclose(np.array(x), np.array(y), equal_nan=True, rtol=0, atol=0):
                return False
        elif x != y:
            return False
    return True


def test_quaternion_normalisation_and_hemisphere():
    th = torch.zeros(3, 10, dtype=torch.float64)
    th[0, 6:] = torch.tensor([2.0, 0, 0, 0])
    th[1, 6:] = torch.tensor([-1.0, -1.0, 0, 0])
    out = normalise_theta_quaternion(th, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))
    assert torch.allclose(out[:, 6:].norm(dim=1), torch.ones(3, dtype=torch.float64))
    ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    assert out[1, 6] > 0 and torch.equal(out[2, 6:], ident)


def test_failed_phases_are_failed_trials_and_change_nothing(demos):
    env = ToyEnvironment(fail_on={"reset": {1}, "execute": {1}})
    learner, _ = HierarchicalLearner.from_demonstrations(env, CFG, demos)
    n_train = {g: m.gp.n_train for g, m in learner.models.items()}
    r0 = learner.run_trial(0).record
    assert r0.failed_phase == "" and r0.grasp_type >= 0
    after0 = {g: m.gp.n_train for g, m in learner.models.items()}
    assert sum(after0.values()) == sum(n_train.values()) + 1
    r1 = learner.run_trial(1).record   # reset raises
    assert (r1.failed_phase, r1.outcome, r1.ret, r1.grasp_type) == ("observe", "error", 0.0, -1)
    assert "injected reset failure" in r1.reason
    r2 = learner.run_trial(2).record   # execute raises (its second call)
    assert r2.failed_phase == "execution" and r2.outcome == "error" and r2.theta is not None
    assert {g: m.gp.n_train for g, m in learner.models.items()} == after0
    r3 = learner.run_trial(3).record
    assert r3.failed_phase == "" and r3.outcome in ("success", "slipped")
    for r in (r0, r1, r2, r3):
        assert set(r.timings) >= {"observe", "perception", "selection", "execution", "physics",
                                  "update", "total"}


MODEL_CFG = dataclasses.replace(CFG, policy=dataclasses.replace(CFG.policy, model_samples=3))


@pytest.mark.parametrize("cfg", [CFG, MODEL_CFG], ids=["window", "model_draws"])
def test_checkpoint_restores_the_learner_exactly(demos, cfg):
    env_a = ToyEnvironment()
    a, _ = HierarchicalLearner.from_demonstrations(env_a, cfg, demos)
    a.checkpoint()
    recs_a = []
    for i in range(6):  # as the run driver does: every trial continues from its checkpoint
        recs_a.append(a.run_trial(i).record)
        state_i = a.checkpoint()
        if i == 2:
            state = copy.deepcopy(state_i)  # as written to disk at that commit
    b = HierarchicalLearner.from_state_dict(ToyEnvironment(), cfg, state)
    recs_b = []
    for i in range(3, 6):
        recs_b.append(b.run_trial(i).record)
        b.checkpoint()
    for x, y in zip(recs_a[3:], recs_b, strict=True):
        assert _same(x, y), (x, y)


def test_model_draws_refit_the_mean_and_keep_the_windows_covariance(demos):
    from hgrasp_torch.policies import model_batch

    lrn, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), MODEL_CFG, demos)
    for g, m in lrn.models.items():
        batch = m.window.batch()
        upd = lrn._search.update(m.policy, batch.contexts, batch.thetas, batch.returns)
        out = lrn._model_mean_update(m, batch, upd, 6, seed=40 + g)
        # independently: the policy's draws at the window's contexts, scored by the GP
        ref = batch.thetas[-1, 6:10]

        def gp_mean(th, s, gp=m.gp):
            return gp.posterior(torch.cat([th, s], 1).unsqueeze(0)).mean.reshape(-1)

        draws = model_batch(m.policy, batch.contexts, 6, gp_mean,
                            torch.Generator().manual_seed(40 + g),
                            transform=lambda th, ref=ref: normalise_theta_quaternion(th, ref))
        assert draws.returns.shape[0] == 6 * len(m.window)
        fit = lrn._search.update(m.policy, draws.contexts, draws.thetas, draws.returns,
                                 mass=float(len(m.window)))
        np.testing.assert_allclose(out.policy.mean_weights.numpy(),
                                   fit.policy.mean_weights.numpy(), rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(out.policy.covariance.numpy(),
                                      upd.policy.covariance.numpy())
        assert not np.allclose(out.policy.mean_weights.numpy(),
                               upd.policy.mean_weights.numpy())
        assert out.converged and "model draws" in out.message


def test_same_seed_same_trials_other_seed_other_trials(demos):
    runs = []
    for seed in (0, 0, 1):
        cfg = dataclasses.replace(CFG, seed=seed)
        lrn, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), cfg, demos)
        recs = []
        for i in range(3):
            recs.append(lrn.run_trial(i).record)
            lrn.checkpoint()
        runs.append(recs)
    assert all(_same(x, y) for x, y in zip(runs[0], runs[1], strict=True))
    assert any(x.theta != y.theta or x.object != y.object for x, y in zip(runs[0], runs[2],
                                                                            strict=True))


@pytest.mark.parametrize("every", [1, 3])
def test_stopped_run_resumes_to_the_uninterrupted_sequence(tmp_path, demos, every):
    """Checkpoints every ``every`` trials: a run stopped after 4 resumes from the newest
    one on the grid (replaying the trials after it) and gives the uninterrupted rows."""
    cfg = dataclasses.replace(CFG, record=dataclasses.replace(CFG.record,
                                                              checkpoint_every=every))
    opts = dict(progress=False, env_factory=lambda cfg: ToyEnvironment(),
                demo_factory=lambda env, cfg: demos)
    full = run_learning(tmp_path / "full", config=cfg, options=RunOptions(**opts))
    assert full.trials == 6
    part = run_learning(tmp_path / "part", config=cfg, options=RunOptions(stop_after=4, **opts))
    assert part.trials == 4
    with RunStore.open(tmp_path / "part") as st:
        # the grid's newest (and the one before it), plus the final state off the grid
        assert st.checkpoint_trials() == [2, 3]
    again = run_learning(tmp_path / "part", resume=True, options=RunOptions(**opts))
    assert again.trials == 6 and again.trials_this_process == 2
    with RunStore.open(tmp_path / "full") as s1, RunStore.open(tmp_path / "part") as s2:
        r1, r2 = s1.trials(), s2.trials()
    assert [r.trial for r in r2] == list(range(6))
    assert all(_same(x, y) for x, y in zip(r1, r2, strict=True))
    # the resumed run may raise its target
    more = run_learning(tmp_path / "part", resume=True, options=RunOptions(trials=7, **opts))
    assert more.trials == 7


def test_a_replay_that_does_not_reproduce_its_row_stops_the_resume(tmp_path, demos):
    """Resuming replays the committed trials after the last grid checkpoint and checks
    them against their rows: a row that the replay does not reproduce is an error, not a
    silently different run."""
    import sqlite3

    from hgrasp_torch.exceptions import RunStoreError

    cfg = dataclasses.replace(CFG, record=dataclasses.replace(CFG.record, checkpoint_every=3))
    opts = dict(progress=False, env_factory=lambda cfg: ToyEnvironment(),
                demo_factory=lambda env, cfg: demos)
    run_learning(tmp_path / "run", config=cfg, options=RunOptions(stop_after=5, **opts))
    with sqlite3.connect(tmp_path / "run" / "trials.db") as db:  # trial 4: replayed
        db.execute("UPDATE trials SET R = R + 1 WHERE trial = 4")
    with pytest.raises(RunStoreError, match="replaying trial 4"):
        run_learning(tmp_path / "run", resume=True, options=RunOptions(**opts))


def test_own_type_given_scores_only_the_objects_own_type(demos):
    cfg = load_config(None, ["perception.num_candidates=3", "trials=6", "record.rerun=false",
                             "demos.per_type=4", "policy.window=10",
                             "diagnostic.own_type_given=true"])
    env = ToyEnvironment()
    learner, _ = HierarchicalLearner.from_demonstrations(env, cfg, demos)
    for i in range(8):
        rec = learner.run_trial(i).record
        assert rec.own_grasp_type >= 0
        assert rec.candidate_types and set(rec.candidate_types) == {rec.own_grasp_type}
        assert rec.grasp_type == rec.own_grasp_type
        assert {c.grasp_type for c in rec.candidates} == {rec.own_grasp_type}
    # without the mode both types compete
    free, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    assert any(len(set(free.run_trial(i).record.candidate_types)) > 1 for i in range(4))


def test_every_candidate_is_stored_with_its_prediction(demos):
    learner, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    rec = learner.run_trial(0).record
    assert len(rec.candidates) == rec.num_candidates == len(rec.acq_values)
    chosen = [c for c in rec.candidates if c.acq_value == rec.acq_value]
    assert chosen and chosen[0].mean == pytest.approx(rec.pred_mean)
    for c in rec.candidates:
        assert math.isfinite(c.mean) and c.std >= 0 and len(c.mu_theta) == 10
        # the acquisition is UCB on the moment-matched spread
        beta = CFG.acquisition.beta
        assert c.acq_value == pytest.approx(c.mean + beta * c.std, rel=1e-6, abs=1e-9)
        assert c.std == pytest.approx(math.sqrt(c.var_model + c.var_policy), rel=1e-6, abs=1e-9)
        assert 0 <= c.var_expectation <= c.var_model + c.var_policy + 1e-12


def test_perceived_examples_start_the_learner(demos):
    # with the examples, the learner starts from them: one GP row per demonstration, and
    # a policy whose window holds the perceived contexts
    cfg_a = dataclasses.replace(CFG, demos=dataclasses.replace(CFG.demos, candidates=4))
    aug, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), cfg_a, demos)
    for g, m in aug.models.items():
        assert m.gp.n_train == sum(int(d.grasp_type) == g for d in demos)
        assert len(m.window) == CFG.policy.window  # filled by the extra examples


def test_cloud_descriptors_end_every_context_the_policies_and_gps_see(demos):
    from hgrasp_torch.exceptions import ConfigError
    from hgrasp_torch.learning.learner import gp_input_bounds
    from hgrasp_torch.perception.descriptors import cloud_descriptors

    base = ["perception.num_candidates=3", "trials=6", "record.rerun=false",
            "demos.per_type=4", "policy.window=10"]
    cfg = load_config(None, [*base, "perception.descriptors=[height, width]"])
    cfg0 = load_config(None, [*base, "perception.descriptors=[]"])
    plain, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), cfg0, demos)
    learner, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), cfg, demos)
    for g, m in learner.models.items():
        base = plain.models[g]
        assert m.policy.context_dim == base.policy.context_dim + 2
        assert m.gp.dim == base.gp.dim + 2
    env = ToyEnvironment()
    obs = env.reset(None, seed=5)
    cands = learner._candidates(obs, seed=3)
    ref = plain._candidates(obs, seed=3)
    desc = cloud_descriptors(obs.points, ["height", "width"])
    # the contact features are unchanged and the object's descriptors follow on every row
    assert np.array_equal(cands.contexts_local[:, :-2], ref.contexts_local)
    assert np.allclose(cands.contexts_local[:, -2:], desc, rtol=0, atol=0)
    rec = learner.run_trial(0).record
    assert len(rec.context) == len(plain.run_trial(0).record.context) + 2
    # the return model scales the descriptors as lengths
    b = gp_input_bounds(cfg, 10 + 12 + 2)
    assert torch.equal(b[1, -2:], torch.full((2,), cfg.gp.descriptor_scale,
                                              dtype=torch.float64))
    assert torch.equal(b[1, :-2], gp_input_bounds(cfg0, 22)[1])
    with pytest.raises(ConfigError, match="descriptors"):
        load_config(None, ["perception.descriptors=[volume]"])


def _with_collision(**kw):
    return dataclasses.replace(CFG, collision=dataclasses.replace(CFG.collision, **kw))


def _fake_cost(thetas_world, grasp_types, obs):
    """A cost and a clearance that are closed forms of the theta (the oracle)."""
    th = np.asarray(thetas_world, dtype=float)
    return 0.1 * np.abs(th[:, 0]) + 0.01 * np.asarray(grasp_types), th[:, 2] - 0.05


def test_the_collision_cost_is_subtracted_in_selection_and_stored(demos):
    # every sample runs (no redraws), so the three learners execute the same thetas
    off, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(enabled=False, reject_samples=False), demos,
        collision_cost=_fake_cost)
    on, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(enabled=True, weight=3.0, reject_samples=False),
        demos, collision_cost=_fake_cost)
    a, b = off.run_trial(0).record, on.run_trial(0).record
    assert len(a.candidates) == len(b.candidates) > 1
    for ca, cb in zip(a.candidates, b.candidates, strict=True):
        assert ca.cost == cb.cost and math.isfinite(ca.cost)  # recorded either way
        assert ca.clearance == cb.clearance
        assert cb.acq_value == pytest.approx(ca.acq_value - 3.0 * ca.cost, abs=1e-12)
    chosen = max(range(len(b.candidates)), key=lambda k: b.candidates[k].acq_value)
    assert b.collision_cost == b.candidates[chosen].cost
    # the executed theta's clearance is the factory's, from the theta that was run
    assert a.clearance == pytest.approx(a.theta[2] - 0.05, abs=1e-12)
    nothing, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(record=False, reject_samples=False), demos,
        collision_cost=_fake_cost)
    c = nothing.run_trial(0).record
    assert math.isnan(c.collision_cost) and math.isnan(c.clearance)
    assert all(math.isnan(x.cost) for x in c.candidates)
    assert _same(dataclasses.replace(c, candidates=()),
                 dataclasses.replace(a, candidates=(), collision_cost=float("nan"),
                                     clearance=float("nan")))


def test_rejected_samples_are_drawn_again_until_one_clears(demos):
    def counting(blocked: int):
        calls = {"single": 0}

        def cost(thetas_world, grasp_types, obs):
            c, _ = _fake_cost(thetas_world, grasp_types, obs)
            clear = np.ones(len(c))
            if len(c) == 1:  # the executed draw's check
                calls["single"] += 1
                clear[:] = -1.0 if calls["single"] <= blocked else 1.0
            return c, clear
        return cost, calls

    plain, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos,
                                                       collision_cost=counting(0)[0])
    first = plain.run_trial(0).record
    cost, calls = counting(2)
    lrn, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(reject_samples=True, max_draws=8), demos,
        collision_cost=cost)
    third = lrn.run_trial(0).record
    assert calls["single"] == 3 and third.clearance == 1.0
    assert third.grasp_type == first.grasp_type and third.theta != first.theta
    # nothing clears: the last of max_draws is executed, and says so
    cost, calls = counting(100)
    lrn, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(reject_samples=True, max_draws=3), demos,
        collision_cost=cost)
    last = lrn.run_trial(0).record
    assert calls["single"] == 3 and last.clearance == -1.0 and last.theta != first.theta
    # one draw is the plain learner's
    cost, calls = counting(100)
    lrn, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), _with_collision(reject_samples=True, max_draws=1), demos,
        collision_cost=cost)
    assert lrn.run_trial(0).record.theta == first.theta


def _same_as_ucb() -> type:
    """A user's acquisition written against BoTorch's interface: mean + beta * std of the
    model's posterior, which is what the built-in UCB computes (the oracle)."""
    from botorch.acquisition.analytic import AnalyticAcquisitionFunction
    from botorch.utils.transforms import t_batch_mode_transform

    class MyUCB(AnalyticAcquisitionFunction):
        def __init__(self, model, beta: float = 1.0):
            super().__init__(model=model)
            self.beta = beta

        @t_batch_mode_transform(expected_q=1)
        def forward(self, X):
            post = self.model.posterior(X)
            mean = post.mean.squeeze(-1).squeeze(-1)
            return mean + self.beta * post.variance.clamp_min(0).sqrt().squeeze(-1).squeeze(-1)

    return MyUCB


def test_a_users_acquisition_class_or_factory_plugs_in(demos):
    my_ucb = _same_as_ucb()
    built_in, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    as_class, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos,
                                                          acquisition=my_ucb)
    as_factory, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), CFG, demos,
        acquisition=lambda model, cfg, gen: my_ucb(model, beta=cfg.acquisition.beta))
    for t in range(3):  # the configured beta reaches the class: the same trials as UCB
        a = built_in.run_trial(t).record
        for other in (as_class, as_factory):
            b = other.run_trial(t).record
            assert b.theta == a.theta and b.grasp_type == a.grasp_type
            assert b.acq_values == pytest.approx(a.acq_values, rel=1e-9, abs=1e-12)
    # a different objective changes the scores: the expected return alone
    mean_only, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), CFG, demos, acquisition=lambda model, cfg, gen: my_ucb(model, 0.0))
    rec = mean_only.run_trial(0).record
    assert [c.acq_value for c in rec.candidates] == pytest.approx(
        [c.mean for c in rec.candidates], rel=1e-9, abs=1e-12)
    bad, _ = HierarchicalLearner.from_demonstrations(
        ToyEnvironment(), CFG, demos, acquisition=lambda model, cfg, gen: 3.0)
    r = bad.run_trial(0).record
    assert r.failed_phase == "selection" and "AcquisitionFunction" in r.reason


def test_score_candidates_is_a_selection_without_a_trial(demos):
    env = ToyEnvironment()
    lrn, _ = HierarchicalLearner.from_demonstrations(env, CFG, demos)
    twin, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    obs = env.reset(seed=11)
    scores = lrn.score_candidates(obs, seed=5)
    n = len(scores.grasp_types)
    assert n > 1 and scores.values.shape == scores.means.shape == (n,)
    assert scores.chosen == int(np.argmax(scores.values))
    beta = CFG.acquisition.beta
    np.testing.assert_allclose(scores.values, scores.means + beta * scores.stds, rtol=1e-9)
    again = lrn.score_candidates(obs, seed=5)
    np.testing.assert_array_equal(again.values, scores.values)
    greedy = lrn.score_candidates(obs, seed=5, greedy=True)
    np.testing.assert_allclose(greedy.values, scores.means, rtol=1e-9)
    # nothing was learned or drawn: the first trial is the untouched twin's
    assert _same(lrn.run_trial(0).record, twin.run_trial(0).record)


def test_a_run_with_a_users_acquisition_notes_it_and_asks_for_it_on_resume(tmp_path, demos):
    from hgrasp_torch.exceptions import ConfigError

    my_ucb = _same_as_ucb()
    opts = dict(progress=False, env_factory=lambda cfg: ToyEnvironment(),
                demo_factory=lambda env, cfg: demos)
    run_learning(tmp_path / "ucb", config=CFG, options=RunOptions(**opts))
    run_learning(tmp_path / "mine", config=CFG,
                 options=RunOptions(acquisition=my_ucb, stop_after=4, **opts))
    with RunStore.open(tmp_path / "mine") as st:
        assert st.get_meta("acquisition").endswith("MyUCB")
    with pytest.raises(ConfigError, match="MyUCB"):
        run_learning(tmp_path / "mine", resume=True, options=RunOptions(**opts))
    done = run_learning(tmp_path / "mine", resume=True,
                        options=RunOptions(acquisition=my_ucb, **opts))
    assert done.trials == 6
    with RunStore.open(tmp_path / "ucb") as a, RunStore.open(tmp_path / "mine") as b:
        assert all(_same(x, y) for x, y in zip(a.trials(), b.trials(), strict=True))


def test_a_round_selects_with_the_pending_trials_as_fantasies(demos):
    """``run_round``: its first trial is ``run_trial``'s (nothing pending before it); a
    fantasy conditions a copy of the GP (its mean at the point moves to the believed value
    and its spread there shrinks, the learner's own GP untouched); after the round only the
    real results are in the GPs, one per trial."""
    ref, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    alone = ref.run_trial(0).record
    lrn, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    n_train = {g: m.gp.n_train for g, m in lrn.models.items()}
    g = next(iter(lrn.models))
    gp = lrn.models[g].gp
    z = gp.train_Z_raw[:1].clone()
    z[0, :3] += 0.05  # away from the data: a wide posterior
    with torch.no_grad():
        before = gp.posterior(z)
        m, v = float(before.mean), float(before.variance)
        lrn._add_fantasy(g, z[0, :10], z[0, 10:], m + 1.0)
        after = lrn._gp(g).posterior(z)
    # one noisy observation y at z: v' = v s2 / (v + s2), m' = m + v / (v + s2) (y - m),
    # so m' - m = (1 - v' / v) (y - m) whatever the noise s2
    assert float(after.variance) < v
    assert float(after.mean) - m == pytest.approx(1.0 - float(after.variance) / v, rel=1e-6)
    assert gp.n_train == n_train[g] and lrn._gp(g) is not gp
    lrn._fantasies = {}
    outs = lrn.run_round([0, 1, 2], [ToyEnvironment() for _ in range(3)])
    assert [o.record.trial for o in outs] == [0, 1, 2]
    assert _same(outs[0].record, alone)
    assert lrn._fantasies == {}
    assert sum(m.gp.n_train for m in lrn.models.values()) == sum(n_train.values()) + 3


def test_a_cloud_on_which_the_search_keeps_nothing_gets_the_recovery_search(demos):
    """A 2.4 cm box seen with its top and one face, as the simulator's camera saw it: the
    search as written slides every fit off the box; the learner's second, recovering
    search finds candidates on it (tests/perception/data)."""
    import pathlib

    from hgrasp_torch.environment import Observation
    from hgrasp_torch.exceptions import HGraspError
    from hgrasp_torch.perception.database import ContactDatabase

    data = np.load(pathlib.Path(__file__).parents[1] / "perception" / "data"
                   / "box_two_faces.npz")
    db = ContactDatabase.from_arrays({k[3:]: data[k] for k in data.files if k.startswith("db_")})
    lrn, _ = HierarchicalLearner.from_demonstrations(ToyEnvironment(), CFG, demos)
    lrn.database = db
    obs = Observation(points=data["cloud_points"], normals=data["cloud_normals"],
                      camera_position=data["camera_position"])
    scores = lrn.score_candidates(obs, seed=5)
    assert len(scores.grasp_types) >= 3 and set(scores.grasp_types.tolist()) == {0}
    centres = scores.contexts_world.reshape(len(scores.grasp_types), -1, 6)[..., :3]
    gap = np.linalg.norm(centres.reshape(-1, 1, 3) - data["cloud_points"][None], axis=-1)
    assert gap.min(1).max() < 4e-3
    # and without the recovery the same cloud has no candidate at all
    from hgrasp_torch.perception import find_candidates_by_type

    plain = find_candidates_by_type(obs.points, db, CFG.perception.num_candidates,
                                    normals=obs.normals, camera_position=obs.camera_position,
                                    generator=torch.Generator().manual_seed(0))
    assert all(len(c.contexts) == 0 for c in plain.values())
    with pytest.raises(HGraspError):
        lrn.score_candidates(Observation(points=data["cloud_points"][:5]), seed=5)
