"""The eq. 23 cost hook: callables and tabulated per-candidate costs."""

from __future__ import annotations

import pytest
import torch
from botorch.acquisition import qSimpleRegret
from botorch.sampling import SobolQMCNormalSampler

from hgrasp_torch.acquisition import UCB, CostPenalizedAcquisition, TabulatedCost, select
from hgrasp_torch.exceptions import ConfigError, InputError, ShapeError


def test_callable_cost_subtracts(model_factory):
    model = model_factory()
    x = torch.rand(5, 1, 3, dtype=torch.float64)

    def cost(X):
        return X[..., 0] ** 2

    pen = CostPenalizedAcquisition(UCB(model, beta=1.0), cost, weight=2.0)
    expected = UCB(model, beta=1.0)(x) - 2.0 * x[:, 0, 0] ** 2
    assert torch.allclose(pen(x), expected, atol=1e-12)
    # q > 1 sums over the q-batch
    base = qSimpleRegret(model, sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0))
    pen_q = CostPenalizedAcquisition(base, cost)
    xq = torch.rand(4, 3, 3, dtype=torch.float64)
    assert torch.allclose(pen_q(xq), base(xq) - (xq[..., 0] ** 2).sum(-1), atol=1e-12)


def test_tabulated_cost_changes_the_choice(model_factory):
    model = model_factory()
    cand = torch.rand(8, 3, dtype=torch.float64)
    ucb = UCB(model, beta=1.0)
    plain = select(ucb, cand)
    costs = torch.zeros(8, dtype=torch.float64)
    costs[plain.indices[0]] = 1e3  # make the unpenalised winner prohibitively costly
    table = TabulatedCost(cand, costs)
    pen = select(CostPenalizedAcquisition(ucb, table), cand)
    assert int(pen.indices[0]) != int(plain.indices[0])
    assert torch.allclose(pen.all_values, plain.all_values - costs, atol=1e-12)
    with pytest.raises(InputError, match="not one of its candidates"):
        table(torch.rand(2, 1, 3, dtype=torch.float64) + 5)


def test_bad_costs(model_factory):
    model = model_factory()
    ucb = UCB(model)
    with pytest.raises(ConfigError):
        CostPenalizedAcquisition(ucb, cost=3.0)
    with pytest.raises(ConfigError):
        CostPenalizedAcquisition(ucb, cost=lambda X: X[..., 0], weight=-1.0)
    with pytest.raises(ConfigError):
        CostPenalizedAcquisition("ucb", cost=lambda X: X[..., 0])
    bad = CostPenalizedAcquisition(ucb, cost=lambda X: X.sum(-1).sum(-1))
    with pytest.raises(ShapeError, match="batch_shape x q"):
        bad(torch.rand(4, 1, 3, dtype=torch.float64))
    with pytest.raises(ShapeError):
        TabulatedCost(torch.rand(3, 2), torch.rand(4))
