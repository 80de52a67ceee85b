"""Selection over discrete candidates (eq. 7), q = 1 and q > 1, through BoTorch."""

from __future__ import annotations

import pytest
import torch
from botorch.acquisition import qUpperConfidenceBound
from botorch.optim import optimize_acqf_discrete
from botorch.sampling import SobolQMCNormalSampler

from hgrasp_torch.acquisition import UCB, make_acquisition, select
from hgrasp_torch.exceptions import ConfigError, InputError, NonFiniteError, ShapeError
from hgrasp_torch.models import GraspTypeReturnModel


def test_q1_matches_optimize_acqf_discrete(model_factory):
    model = model_factory()
    cand = torch.rand(40, 3, dtype=torch.float64)
    for name in ("ucb", "logei", "pi"):
        acqf = make_acquisition(name, model)
        sel = select(acqf, cand, max_batch_size=7)
        rows, val = optimize_acqf_discrete(acqf, q=1, choices=cand)
        assert torch.equal(sel.candidates, rows)
        assert torch.allclose(sel.values, val.reshape(-1))
        assert sel.all_values.shape == (40,)
        assert torch.allclose(sel.all_values, acqf(cand.unsqueeze(-2)))


def test_q_gt_1_analytic_takes_distinct_best(model_factory):
    model = model_factory()
    cand = torch.rand(12, 3, dtype=torch.float64)
    sel = select(UCB(model, beta=2.0), cand, q=4)
    assert len(set(sel.indices.tolist())) == 4
    assert torch.equal(sel.indices, torch.argsort(sel.all_values, descending=True)[:4])


def test_q_gt_1_mc_sequential_greedy(model_factory):
    model = model_factory()
    cand = torch.rand(10, 3, dtype=torch.float64)

    def make():
        return qUpperConfidenceBound(model, beta=0.5,
                                     sampler=SobolQMCNormalSampler(torch.Size([256]), seed=0))

    sel = select(make(), cand, q=3)
    rows, _ = optimize_acqf_discrete(make(), q=3, choices=cand, unique=True)
    assert torch.equal(sel.candidates, rows)
    assert len(set(sel.indices.tolist())) == 3
    assert torch.equal(cand[sel.indices], sel.candidates)


def test_union_of_grasp_types_is_eq7(model_factory):
    models = {g: model_factory(seed=g) for g in range(3)}
    union = GraspTypeReturnModel(models)
    mu = torch.rand(15, 3, dtype=torch.float64)
    types = torch.arange(15) % 3
    rows = torch.cat([types.unsqueeze(-1).double(), mu], -1)
    beta = 1.7
    sel = select(UCB(union, beta=beta), rows)
    # brute force over (s, g): E[R] + beta * std from each type's own GP
    brute = torch.empty(15, dtype=torch.float64)
    for i in range(15):
        m = models[int(types[i])]
        p = m.gp.predict_uncertain(mu[i:i + 1], m.input_covariance)
        brute[i] = p.mean[0] + beta * p.variance[0].sqrt()
    assert int(sel.indices[0]) == int(brute.argmax())
    assert torch.allclose(sel.all_values, brute, atol=1e-10)


def test_bad_selection_inputs(model_factory):
    acqf = UCB(model_factory())
    cand = torch.rand(5, 3, dtype=torch.float64)
    with pytest.raises(InputError, match="q must be"):
        select(acqf, cand, q=0)
    with pytest.raises(InputError, match=r"\[1, 5\]"):
        select(acqf, cand, q=6)
    with pytest.raises(ShapeError):
        select(acqf, cand[0])
    with pytest.raises(NonFiniteError):
        select(acqf, torch.full((2, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(ConfigError):
        select(lambda x: x, cand)
