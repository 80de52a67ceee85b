r"""Acquisitions by name: ``make_acquisition("ucb" | "ei" | ... , model, **kwargs)``.

Short names: ``ucb`` (:class:`~hgrasp_torch.acquisition.UCB`, the paper's
``mean + beta * std``), ``epsilon_greedy`` (:class:`~hgrasp_torch.acquisition.EpsilonGreedy`),
``ei``, ``logei``, ``pi``, ``logpi``, ``mean`` (BoTorch's ``ExpectedImprovement``,
``LogExpectedImprovement``, ``ProbabilityOfImprovement``, ``LogProbabilityOfImprovement``,
``PosteriorMean``) and ``botorch_ucb`` (BoTorch's ``UpperConfidenceBound``, ``sqrt(beta)``
convention). Any other acquisition class exported by ``botorch.acquisition`` (analytic or
Monte Carlo, e.g. ``"qLogExpectedImprovement"``) is accepted by its class name.

``best_f`` is filled in, when the class takes it and it is not given, from the training
data: the largest observed return of the model's GP(s) (``best_f="observed"``), or the
largest posterior mean at the training inputs (``best_f="posterior_mean"``, less sensitive
to noisy or binary returns). Keyword arguments the class does not accept raise
:class:`~hgrasp_torch.exceptions.ConfigError` instead of being dropped. ``cost=`` (and
``cost_weight=``) wraps the result in
:class:`~hgrasp_torch.acquisition.CostPenalizedAcquisition` (eq. 23).
"""

from __future__ import annotations

import inspect
from typing import Any

import botorch.acquisition as bo_acq
import botorch.acquisition.analytic as bo_analytic
import botorch.acquisition.logei as bo_logei
import botorch.acquisition.monte_carlo as bo_mc
import torch
from botorch.acquisition.acquisition import AcquisitionFunction
from botorch.models.model import Model
from torch import Tensor

from hgrasp_torch.acquisition.analytic import UCB, EpsilonGreedy
from hgrasp_torch.acquisition.cost import CostPenalizedAcquisition
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.models import GraspTypeReturnModel, ReturnGP, UncertainInputModel

__all__ = ["make_acquisition", "available_acquisitions", "default_best_f"]

_SHORT: dict[str, type[AcquisitionFunction]] = {
    "ucb": UCB,
    "epsilon_greedy": EpsilonGreedy,
    "ei": bo_analytic.ExpectedImprovement,
    "logei": bo_analytic.LogExpectedImprovement,
    "pi": bo_analytic.ProbabilityOfImprovement,
    "logpi": bo_analytic.LogProbabilityOfImprovement,
    "mean": bo_analytic.PosteriorMean,
    "botorch_ucb": bo_analytic.UpperConfidenceBound,
}


def _botorch_classes() -> dict[str, type[AcquisitionFunction]]:
    """Concrete acquisition classes of ``botorch.acquisition`` and its analytic/MC modules."""
    out = {}
    sources = [(bo_acq, list(getattr(bo_acq, "__all__", [])))] + [
        (mod, dir(mod)) for mod in (bo_analytic, bo_mc, bo_logei)]
    for mod, names in sources:
        for name in names:
            try:
                obj = getattr(mod, name)
            except (AttributeError, ImportError):
                continue
            if (inspect.isclass(obj) and issubclass(obj, AcquisitionFunction)
                    and not inspect.isabstract(obj) and not name.startswith("_")):
                out[name] = obj
    return out


def available_acquisitions() -> tuple[str, ...]:
    """Every name :func:`make_acquisition` accepts (short names first)."""
    return tuple(_SHORT) + tuple(sorted(set(_botorch_classes()) - set(_SHORT)))


def _gps(model: Model) -> list[ReturnGP]:
    if isinstance(model, ReturnGP):
        return [model]
    if isinstance(model, UncertainInputModel):
        return [model.gp]
    if isinstance(model, GraspTypeReturnModel):
        return [m.gp for m in model.models.values()]
    return []


def default_best_f(model: Model, rule: str = "observed") -> Tensor:
    """The incumbent for improvement-based acquisitions, from the model's training data.

    Args:
        model: a ReturnGP, UncertainInputModel, GraspTypeReturnModel, or any model with
            ``train_targets``.
        rule: ``"observed"`` (largest observed return) or ``"posterior_mean"`` (largest
            latent posterior mean at the training inputs).

    Returns:
        A scalar float64 tensor.
    """
    if rule not in ("observed", "posterior_mean"):
        raise ConfigError(f"best_f rule must be 'observed' or 'posterior_mean'; got {rule!r}.")
    gps = _gps(model)
    if gps:
        if rule == "observed":
            return torch.stack([gp.train_R_raw.max() for gp in gps]).max()
        with torch.no_grad():
            return torch.stack([
                gp.posterior(gp.train_Z_raw.unsqueeze(-2)).mean.max() for gp in gps]).max()
    targets = getattr(model, "train_targets", None)
    if isinstance(targets, Tensor) and rule == "observed":
        return targets.max().to(torch.float64)
    raise ConfigError(
        f"cannot infer best_f from a {type(model).__name__}; pass best_f=<float> explicitly."
    )


def make_acquisition(name: str | type[AcquisitionFunction], model: Model,
                     **kwargs: Any) -> AcquisitionFunction:
    """Builds an acquisition function by name, or from a class of one's own.

    Args:
        name: a short name (``ucb``, ``epsilon_greedy``, ``ei``, ``logei``, ``pi``,
            ``logpi``, ``mean``, ``botorch_ucb``), a ``botorch.acquisition`` class name, or
            an :class:`~botorch.acquisition.AcquisitionFunction` subclass (a user's own),
            built as ``cls(model=model, **kwargs)`` with the same checks.
        model: the model (typically an UncertainInputModel or GraspTypeReturnModel).
        **kwargs: constructor arguments of the class (``beta``, ``epsilon``, ``generator``,
            ``best_f`` (a number, ``"observed"`` or ``"posterior_mean"``), ...), plus
            ``cost`` / ``cost_weight`` for the eq. 23 wrapper.

    Returns:
        The acquisition function.

    Raises:
        ConfigError: unknown name (the message lists the choices) or unsupported keyword.
    """
    if inspect.isclass(name) and issubclass(name, AcquisitionFunction):
        cls = name
    elif not isinstance(name, str):
        raise ConfigError(f"name must be a string or an AcquisitionFunction subclass; got "
                          f"{type(name).__name__}.")
    else:
        key = name.strip()
        classes = _botorch_classes()
        cls = _SHORT.get(key.lower()) or classes.get(key)
        if cls is None:
            lower = {k.lower(): v for k, v in classes.items()}
            cls = lower.get(key.lower())
        if cls is None:
            raise ConfigError(
                f"unknown acquisition {name!r}; choose one of {list(available_acquisitions())}."
            )
    cost = kwargs.pop("cost", None)
    cost_weight = kwargs.pop("cost_weight", 1.0)
    params = inspect.signature(cls.__init__).parameters
    accepts_var_kw = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    allowed = [p for p in params if p not in ("self", "model")]
    unknown = [k for k in kwargs if k not in params]
    if unknown and not accepts_var_kw:
        raise ConfigError(
            f"{cls.__name__} does not accept {unknown}; its arguments are {allowed}."
        )
    if "best_f" in params and (kwargs.get("best_f") is None
                               or isinstance(kwargs.get("best_f"), str)):
        kwargs["best_f"] = default_best_f(model, kwargs.get("best_f") or "observed")
    try:
        acqf = cls(model=model, **kwargs)
    except TypeError as exc:
        raise ConfigError(f"could not build {cls.__name__} with {sorted(kwargs)}: {exc}") from exc
    if cost is not None:
        acqf = CostPenalizedAcquisition(acqf, cost, weight=cost_weight)
    return acqf
