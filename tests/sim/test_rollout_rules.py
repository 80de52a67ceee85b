"""The rollout's phase schedule and outcome rules: early SLIPPED termination at the slip
margin, the windowed shake, the free-space solver iterations, per-phase timings.

Real PyBullet throughout (no mocked physics)."""

from __future__ import annotations

import math
import re

import numpy as np
import pybullet as p
import pytest

from hgrasp_torch.environment import GraspType, Outcome
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.sim import GraspSimulator, PhysicsConfig, SimConfig
from hgrasp_torch.sim.config import RolloutConfig
from hgrasp_torch.sim.rollout import shake_profile

PHASES = ("settle", "approach", "close1", "lift", "shake", "settle_back")


def test_slip_margin_is_what_the_success_rule_leaves() -> None:
    cfg = RolloutConfig()
    assert cfg.slip_margin == pytest.approx((1 - cfg.success_fraction) * cfg.lift_height)
    assert cfg.slip_margin == pytest.approx(0.03)
    assert RolloutConfig(lift_height=0.1, success_fraction=0.5).slip_margin == pytest.approx(0.05)
    with pytest.raises(ConfigError):
        RolloutConfig(success_fraction=1.0)  # no margin: every lag would end the trial
    with pytest.raises(ConfigError):
        RolloutConfig(settle_back_duration=-0.1)
    with pytest.raises(ConfigError):
        RolloutConfig(approach_contact_window=float("nan"))


def test_free_space_iterations_are_validated() -> None:
    with pytest.raises(ConfigError):
        PhysicsConfig(solver_iterations=50, free_space_solver_iterations=60)
    with pytest.raises(ConfigError):
        PhysicsConfig(free_space_solver_iterations=0)
    assert PhysicsConfig(solver_iterations=50, free_space_solver_iterations=50)


def test_shake_profile_starts_and_ends_at_rest() -> None:
    for f, T in ((2.0, 0.25), (2.0, 0.3), (3.0, 1 / 3)):
        for t in (0.0, T):
            u, du = shake_profile(t, T, f)
            assert abs(u) < 1e-12 and abs(du) < 1e-9, (f, T, t, u, du)
        ts = np.linspace(0, T, 2001)
        u = np.array([shake_profile(t, T, f)[0] for t in ts])
        du = np.array([shake_profile(t, T, f)[1] for t in ts])
        assert np.abs(u).max() <= 1.0 and np.abs(u).max() > 0.5  # it does move
        np.testing.assert_allclose(np.gradient(u, ts)[5:-5], du[5:-5], atol=2e-2 * np.abs(du).max())


def _slipping_trial(sim):
    """A pinch of the heavy, slippery M2 (it slips in 17-19 of 20): the first seed that slips."""
    for seed in range(10):
        sim.reset("M2", seed=seed)
        r = sim.execute(sim.scripted_theta(GraspType.PRECISION), GraspType.PRECISION,
                        record_trace=True)
        if r.outcome is Outcome.SLIPPED:
            return r
    pytest.fail("no pinch of M2 slipped in 10 seeds")


def test_slip_ends_the_trial_within_one_check_of_the_margin(sim) -> None:
    cfg = sim.config.rollout
    r = _slipping_trial(sim)
    tm = r.timings
    before = [k for k in tm if k.startswith("simulated.")
              and (k[10:] in ("settle", "approach") or k[10:].startswith("close"))]
    t_lift = sum(tm[k] for k in before)
    tr = r.trace
    palm = tr.link_names.index(sim.model.description.tool.link)
    k0 = int(np.searchsorted(tr.times, t_lift - 1e-9))
    assert k0 < len(tr.times) - 1, "the trace must cover the lift"
    lag = ((tr.positions[k0:, palm, 2] - tr.positions[k0, palm, 2])
           - (tr.object_positions[k0:, 2] - tr.object_positions[k0, 2]))
    t = tr.times[k0:]
    # the trace samples at 30 Hz and the rule is checked every check_interval: the lag
    # first seen within 5 mm of the margin
    over = np.nonzero(lag > cfg.slip_margin - 0.005)[0]
    assert over.size, f"the object never lagged the hand by the margin (max {lag.max():.3f} m)"
    t_first = t[over[0]]
    # it stopped at an outcome check right after the lag passed the margin (a 5 cm rule, or
    # none until the end of the schedule, would run on beyond this)
    assert tm["simulated"] - t_first <= cfg.check_interval + 2 / 30 + 1e-6, (
        tm["simulated"], t_first, r.reason)
    risen, hand = (float(x) for x in re.findall(r"risen (-?[\d.]+) cm, hand (-?[\d.]+) cm",
                                                 r.reason)[0])
    assert hand - risen > 100 * cfg.slip_margin, r.reason
    assert "slipped" in r.reason and r.ret == 0.0


def test_success_has_every_phase_and_full_iterations_are_restored(sim) -> None:
    sim.reset("W1", seed=0)
    th = sim.scripted_theta(GraspType.POWER)
    r = sim.execute(th, GraspType.POWER)
    assert r.outcome is Outcome.SUCCESS, r.reason
    cfg, ph = sim.config.rollout, sim.config.physics
    tm = r.timings
    for name in PHASES:
        assert tm[f"simulated.{name}"] > 0 and tm[f"physics.{name}"] > 0, name
    assert sum(tm[k] for k in tm if k.startswith("simulated.")) == pytest.approx(tm["simulated"])
    assert sum(tm[k] for k in tm if k.startswith("physics.")) == pytest.approx(tm["physics"])
    assert tm["simulated.lift"] == pytest.approx(cfg.lift_duration, abs=0.02)
    assert tm["simulated.shake"] == pytest.approx(cfg.shake_duration, abs=ph.time_step)
    assert tm["simulated.settle_back"] == pytest.approx(cfg.settle_back_duration, abs=ph.time_step)
    it = p.getPhysicsEngineParameters(physicsClientId=sim.scene.client)["numSolverIterations"]
    assert it == ph.solver_iterations
    # also after a trial that ends in the approach (free-space iterations in force there)
    th2 = th.copy()
    th2[2] -= 0.05
    th2[5] -= 0.05
    r2 = sim.execute(th2, GraspType.POWER)
    assert r2.outcome is Outcome.COLLISION
    it = p.getPhysicsEngineParameters(physicsClientId=sim.scene.client)["numSolverIterations"]
    assert it == ph.solver_iterations
    assert math.isfinite(r2.timings["simulated.approach"])


def test_slip_stops_at_the_margin_with_fine_checks() -> None:
    # checks every 2 steps: the trial must stop with the lag just past the 3 cm margin (the
    # hand rises at most 0.7 m/s in the lift: 3 mm in 2 checks), not at 5 cm or at the end
    cfg = SimConfig(rollout=RolloutConfig(check_interval=1 / 240))
    with GraspSimulator(config=cfg, objects=["M2"]) as s:
        r = _slipping_trial(s)
    risen, hand = (float(x) for x in re.findall(r"risen (-?[\d.]+) cm, hand (-?[\d.]+) cm",
                                                 r.reason)[0])
    margin = 100 * cfg.rollout.slip_margin
    assert margin < hand - risen <= margin + 0.6, r.reason
