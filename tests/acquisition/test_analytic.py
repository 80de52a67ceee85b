"""UCB (eq. 10) and epsilon-greedy: closed forms on known posteriors, frequencies."""

from __future__ import annotations

import math

import pytest
import torch
from botorch.acquisition import UpperConfidenceBound
from botorch.utils.testing import MockModel, MockPosterior

from hgrasp_torch.acquisition import UCB, EpsilonGreedy, select
from hgrasp_torch.exceptions import ConfigError


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [(1,), (3,), (2, 4)])
def test_ucb_closed_form(dtype, batch):
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(*batch, 1, 1, generator=g).to(dtype)
    var = torch.rand(*batch, 1, 1, generator=g).to(dtype) + 0.01
    model = MockModel(MockPosterior(mean=mean, variance=var))
    x = torch.zeros(*batch, 1, 2, dtype=dtype)
    for beta in (0.0, 0.5, 2.0):
        val = UCB(model, beta=beta)(x)
        expected = (mean + beta * var.sqrt()).reshape(batch)
        assert val.shape == batch and val.dtype == dtype
        assert torch.allclose(val, expected, atol=1e-6)
        # the paper's beta on the std equals BoTorch's UCB with beta**2
        assert torch.allclose(val, UpperConfidenceBound(model, beta=beta**2)(x), atol=1e-6)
    low = UCB(model, beta=1.0, maximize=False)(x)
    assert torch.allclose(low, (-mean + var.sqrt()).reshape(batch), atol=1e-6)


def test_ucb_extremes_and_buffers():
    mean = torch.tensor([[[0.0]], [[1e8]], [[-1e8]]], dtype=torch.float64)
    var = torch.tensor([[[0.0]], [[1e12]], [[1e-30]]], dtype=torch.float64)
    model = MockModel(MockPosterior(mean=mean, variance=var))
    val = UCB(model, beta=3.0)(torch.zeros(3, 1, 1, dtype=torch.float64))
    assert torch.isfinite(val).all()
    assert val[1] == pytest.approx(1e8 + 3e6)
    ucb = UCB(model, beta=2.0)
    assert "beta" in dict(ucb.named_buffers())
    with pytest.raises(ConfigError, match="beta"):
        UCB(model, beta=-1.0)
    with pytest.raises(ConfigError, match="beta"):
        UCB(model, beta=float("nan"))


def test_epsilon_greedy_forward_is_mean():
    mean = torch.tensor([[[0.3]], [[0.9]]], dtype=torch.float64)
    model = MockModel(MockPosterior(mean=mean, variance=torch.ones_like(mean)))
    eg = EpsilonGreedy(model, epsilon=0.05)
    assert torch.allclose(eg(torch.zeros(2, 1, 1, dtype=torch.float64)), mean.reshape(2))
    with pytest.raises(ConfigError):
        EpsilonGreedy(model, epsilon=1.5)


def _binomial_ok(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 5 * math.sqrt(n * p * (1 - p)) + 1


def test_epsilon_greedy_frequencies():
    values = torch.tensor([0.1, 0.5, 0.2, 0.9, 0.3], dtype=torch.float64)
    model = MockModel(MockPosterior(mean=torch.zeros(1, 1, 1), variance=torch.ones(1, 1, 1)))
    eps, n_draws = 0.3, 40_000
    eg = EpsilonGreedy(model, epsilon=eps, generator=torch.Generator().manual_seed(1))
    avail = torch.ones(5, dtype=torch.bool)
    counts = torch.zeros(5)
    explored = 0
    for _ in range(n_draws):
        i, e = eg.choose(values, avail)
        counts[i] += 1
        explored += e
    assert _binomial_ok(explored, n_draws, eps)
    for i in range(5):
        p = (1 - eps) * (i == 3) + eps / 5
        assert _binomial_ok(int(counts[i]), n_draws, p), (i, counts)
    # only available candidates are ever chosen, the greedy one among them
    avail[3] = False
    picks = {eg.choose(values, avail)[0] for _ in range(500)}
    assert 3 not in picks and 1 in picks


def test_epsilon_greedy_through_select(model_factory):
    model = model_factory()
    cand = torch.rand(6, 3, dtype=torch.float64)
    means = model.posterior(cand.unsqueeze(-2)).mean.reshape(-1)
    best = int(means.argmax())
    eg = EpsilonGreedy(model, epsilon=0.5, generator=torch.Generator().manual_seed(2))
    n, hits = 600, 0
    for _ in range(n):
        s = select(eg, cand)
        hits += int(s.indices[0]) == best
        assert bool(s.explored[0]) or int(s.indices[0]) == best
    assert _binomial_ok(hits, n, 0.5 + 0.5 / 6)
    # reproducible from the seed
    a = [int(select(EpsilonGreedy(model, 0.5, torch.Generator().manual_seed(3)), cand,
                    q=3).indices.sum()) for _ in range(3)]
    assert len(set(a)) == 1
    many = select(eg, cand, q=6)
    assert sorted(many.indices.tolist()) == list(range(6))
