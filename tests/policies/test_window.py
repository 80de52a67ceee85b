"""Tests of the rollout window (sample reuse) against a plain list-based model."""

import json

import numpy as np
import pytest
import torch

from hgrasp_torch.exceptions import InputError, NonFiniteError, ShapeError
from hgrasp_torch.policies import (
    DEFAULT_WINDOW,
    REPS,
    ContextualGaussianPolicy,
    RolloutWindow,
    SquaredExponentialFeatures,
)


def test_keeps_the_last_k_rollouts_in_order():
    rng = np.random.default_rng(0)
    window = RolloutWindow(2, 3, maxlen=5)
    model = []
    for i in range(12):
        s, th, r = rng.normal(size=2), rng.normal(size=3), float(i)
        window.append(s, th, r)
        model = (model + [(s, th, r)])[-5:]
        assert len(window) == len(model)
    batch = window.batch()
    np.testing.assert_array_equal(batch.contexts.numpy(), np.stack([m[0] for m in model]))
    np.testing.assert_array_equal(batch.thetas.numpy(), np.stack([m[1] for m in model]))
    np.testing.assert_array_equal(batch.returns.numpy(), [m[2] for m in model])
    assert batch.returns.dtype == torch.float64


def test_extend_equals_repeated_append_and_unbounded_keeps_all():
    rng = np.random.default_rng(1)
    s, th, r = rng.normal(size=(30, 2)), rng.normal(size=(30, 3)), rng.normal(size=30)
    a, b = RolloutWindow(2, 3, maxlen=10), RolloutWindow(2, 3, maxlen=10)
    a.extend(s, th, r)
    for i in range(30):
        b.append(s[i], th[i], r[i])
    for x, y in zip(a.batch(), b.batch(), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    everything = RolloutWindow(2, 3, maxlen=None)
    everything.extend(s, th, r)
    assert len(everything) == 30 and everything.maxlen is None
    assert RolloutWindow(2, 3).maxlen == DEFAULT_WINDOW


def test_the_window_copies_its_inputs_and_outputs():
    s, th = np.zeros(2), np.ones(3)
    window = RolloutWindow(2, 3)
    window.append(s, th, 1.0)
    s[:] = 5.0
    th[:] = 5.0
    window.batch().contexts.fill_(9.0)
    batch = window.batch()
    np.testing.assert_array_equal(batch.contexts.numpy(), [[0.0, 0.0]])
    np.testing.assert_array_equal(batch.thetas.numpy(), [[1.0, 1.0, 1.0]])


def test_json_round_trip():
    rng = np.random.default_rng(2)
    window = RolloutWindow(2, 3, maxlen=7)
    window.extend(rng.normal(size=(9, 2)), rng.normal(size=(9, 3)), rng.normal(size=9))
    back = RolloutWindow.from_dict(json.loads(json.dumps(window.to_dict())))
    assert back.maxlen == 7 and len(back) == 7
    for x, y in zip(back.batch(), window.batch(), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    empty = RolloutWindow.from_dict(RolloutWindow(1, 1).to_dict())
    assert len(empty) == 0


def test_reps_learns_from_a_window_with_one_new_rollout_per_update():
    # the learner's regime: one rollout per update, the update sees the last K rollouts
    g = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    target = np.array([0.5, -0.3])
    s0 = np.zeros((1, 1))
    pi = ContextualGaussianPolicy(1, 2, SquaredExponentialFeatures.from_data(s0, 0),
                                  covariance=0.25 * np.eye(2))
    window = RolloutWindow(1, 2, maxlen=30)
    reps = REPS(epsilon=0.3, min_variance=1e-6)
    start = float(np.sum((pi.mean(s0).numpy()[0] - target) ** 2))
    for _ in range(150):
        th = pi.sample(s0, g).numpy()[0]
        window.append(s0[0], th, -float(np.sum((th - target) ** 2)) + 0.01 * rng.normal())
        if len(window) >= 2:
            out = reps.update(pi, *window.batch())
            assert out.converged, out.message
            pi = out.policy
    end = float(np.sum((pi.mean(s0).numpy()[0] - target) ** 2))
    assert start > 0.3 and end < 0.02


def test_bad_inputs_raise_typed_errors():
    window = RolloutWindow(2, 3)
    with pytest.raises(ShapeError, match="length 2"):
        window.append(np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(ShapeError, match="length 3"):
        window.append(np.zeros(2), np.zeros((1, 3)), 0.0)
    with pytest.raises(NonFiniteError):
        window.append(np.zeros(2), np.zeros(3), float("nan"))
    with pytest.raises(ShapeError):
        window.extend(np.zeros((4, 2)), np.zeros((3, 3)), np.zeros(4))
    with pytest.raises(ShapeError, match="empty"):
        window.batch()
    with pytest.raises(InputError, match="maxlen"):
        RolloutWindow(2, 3, maxlen=1)
    with pytest.raises(InputError, match="context_dim"):
        RolloutWindow(0, 3)
    with pytest.raises(InputError):
        RolloutWindow.from_dict({"type": "list"})
