"""Acquisitions by name."""

from __future__ import annotations

import pytest
import torch
from botorch.acquisition import (
    ExpectedImprovement,
    LogExpectedImprovement,
    ProbabilityOfImprovement,
    qUpperConfidenceBound,
)
from botorch.acquisition.analytic import LogProbabilityOfImprovement

from hgrasp_torch.acquisition import (
    UCB,
    CostPenalizedAcquisition,
    EpsilonGreedy,
    available_acquisitions,
    default_best_f,
    make_acquisition,
)
from hgrasp_torch.exceptions import ConfigError


def test_short_names(model_factory):
    model = model_factory()
    best = float(model.gp.train_R.max())
    assert isinstance(make_acquisition("ucb", model, beta=1.5), UCB)
    assert float(make_acquisition("UCB", model, beta=1.5).beta) == 1.5
    assert isinstance(make_acquisition("epsilon_greedy", model, epsilon=0.1), EpsilonGreedy)
    for name, cls in [("ei", ExpectedImprovement), ("logei", LogExpectedImprovement),
                      ("pi", ProbabilityOfImprovement), ("logpi", LogProbabilityOfImprovement)]:
        acqf = make_acquisition(name, model)
        assert isinstance(acqf, cls)
        assert float(acqf.best_f) == pytest.approx(best)  # defaulted from the training data
    explicit = make_acquisition("ei", model, best_f=0.123)
    assert float(explicit.best_f) == pytest.approx(0.123)
    pm = make_acquisition("logei", model, best_f="posterior_mean")
    assert float(pm.best_f) == pytest.approx(float(default_best_f(model, "posterior_mean")))


def test_botorch_class_names(model_factory):
    model = model_factory()
    acqf = make_acquisition("qUpperConfidenceBound", model, beta=0.2)
    assert isinstance(acqf, qUpperConfidenceBound)
    assert isinstance(make_acquisition("LogProbabilityOfImprovement", model),
                      LogProbabilityOfImprovement)
    x = torch.rand(3, 1, 3, dtype=torch.float64)
    assert make_acquisition("PosteriorMean", model)(x).shape == (3,)
    assert "UpperConfidenceBound" in available_acquisitions()


def test_cost_kwarg_wraps(model_factory):
    model = model_factory()
    acqf = make_acquisition("ucb", model, beta=1.0, cost=lambda X: X[..., 0], cost_weight=0.5)
    assert isinstance(acqf, CostPenalizedAcquisition)
    assert float(acqf.weight) == 0.5


def test_unknown_name_and_kwargs(model_factory):
    model = model_factory()
    with pytest.raises(ConfigError, match="choose one of") as info:
        make_acquisition("thompson_magic", model)
    assert "ucb" in str(info.value) and "logei" in str(info.value)
    with pytest.raises(ConfigError, match="does not accept"):
        make_acquisition("ucb", model, betta=2.0)
    with pytest.raises(ConfigError):
        make_acquisition(3, model)
    with pytest.raises(ConfigError, match="best_f"):
        default_best_f(model, "median")
