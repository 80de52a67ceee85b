r"""Upper-level objectives of the paper: UCB (eq. 10) and epsilon-greedy.

Both are BoTorch ``AnalyticAcquisitionFunction`` subclasses over a single-output model (for
the grasping learner: :class:`~hgrasp_torch.models.UncertainInputModel` or
:class:`~hgrasp_torch.models.GraspTypeReturnModel`, whose posterior is the moment-matched
return); ``forward(X)`` takes ``batch_shape x 1 x d`` and returns ``batch_shape``.
"""

from __future__ import annotations

import torch
from botorch.acquisition.analytic import AnalyticAcquisitionFunction
from botorch.acquisition.objective import PosteriorTransform
from botorch.models.model import Model
from botorch.utils.transforms import average_over_ensemble_models, t_batch_mode_transform
from torch import Tensor

from hgrasp_torch.exceptions import ConfigError

__all__ = ["UCB", "EpsilonGreedy"]


class UCB(AnalyticAcquisitionFunction):
    r"""Upper confidence bound in the paper's form (eq. 10):

    .. math:: U(s, g) = E[R^* \mid \pi^g_l, s] + \beta\, \sigma_R(\pi^g_l, s),

    where :math:`\sigma_R` is the posterior **standard deviation** of the (moment-matched)
    return. The paper calls :math:`\sigma_R` "the variance" but adds it to a mean, so a
    standard deviation is what makes the units agree. Convention: ``beta`` multiplies the
    standard deviation directly, so ``UCB(model, beta=b)`` equals BoTorch's
    ``UpperConfidenceBound(model, beta=b**2)`` (which multiplies by ``sqrt(beta)``).

    Args:
        model: a fitted single-output model.
        beta: non-negative exploration weight (scalar, or a ``batch_shape`` tensor), stored
            as a buffer.
        posterior_transform: optional BoTorch posterior transform.
        maximize: if False, returns ``-mean + beta * std`` (a lower bound for minimisation).

    Example:
        >>> ucb = UCB(UncertainInputModel(gp, sigma_z), beta=2.0)
        >>> values = ucb(mu_z.unsqueeze(-2))  # N x 1 x d -> N
    """

    def __init__(
        self,
        model: Model,
        beta: float | Tensor = 2.0,
        posterior_transform: PosteriorTransform | None = None,
        maximize: bool = True,
    ) -> None:
        super().__init__(model=model, posterior_transform=posterior_transform)
        b = torch.as_tensor(beta, dtype=torch.float64)
        if not bool(torch.isfinite(b).all()) or bool((b < 0).any()):
            raise ConfigError(
                f"beta must be finite and >= 0 (it weights the standard deviation); got {beta}."
            )
        self.register_buffer("beta", b)
        self.maximize = maximize

    @t_batch_mode_transform(expected_q=1)
    @average_over_ensemble_models
    def forward(self, X: Tensor) -> Tensor:
        """``X: batch_shape x 1 x d`` -> ``batch_shape`` values ``mean + beta * std``."""
        mean, sigma = self._mean_and_sigma(X)
        out = (mean if self.maximize else -mean) + self.beta.to(mean) * sigma
        return out.squeeze(-1)


class EpsilonGreedy(AnalyticAcquisitionFunction):
    r"""Epsilon-greedy selection (the paper's baseline, ``epsilon = 0.05``).

    As an acquisition, ``forward(X)`` is the posterior mean (the exploitation value). The
    randomisation is a *selection rule*: :func:`hgrasp_torch.acquisition.select` asks
    :meth:`choose` for each pick, which with probability ``epsilon`` returns a uniformly
    random available candidate, else the argmax of the values. Randomness comes only from
    ``generator`` (seed it for reproducible runs).

    Args:
        model: a fitted single-output model.
        epsilon: exploration probability in ``[0, 1]`` (buffer).
        generator: a ``torch.Generator`` (CPU) for the exploration draws; a fresh unseeded
            one if None.
        posterior_transform: optional BoTorch posterior transform.
        maximize: if False, exploit the smallest mean.
    """

    def __init__(
        self,
        model: Model,
        epsilon: float = 0.05,
        generator: torch.Generator | None = None,
        posterior_transform: PosteriorTransform | None = None,
        maximize: bool = True,
    ) -> None:
        super().__init__(model=model, posterior_transform=posterior_transform)
        if not (0.0 <= float(epsilon) <= 1.0):
            raise ConfigError(f"epsilon must lie in [0, 1]; got {epsilon}.")
        self.register_buffer("epsilon", torch.as_tensor(float(epsilon), dtype=torch.float64))
        self.generator = generator if generator is not None else torch.Generator()
        self.maximize = maximize

    @t_batch_mode_transform(expected_q=1)
    @average_over_ensemble_models
    def forward(self, X: Tensor) -> Tensor:
        """``X: batch_shape x 1 x d`` -> ``batch_shape`` posterior means (negated if minimising)."""
        mean, _ = self._mean_and_sigma(X, compute_sigma=False)
        return (mean if self.maximize else -mean).squeeze(-1)

    def choose(self, values: Tensor, available: Tensor) -> tuple[int, bool]:
        """One epsilon-greedy pick.

        Args:
            values: ``N`` acquisition values of all candidates.
            available: ``N`` bool mask of candidates that may still be picked.

        Returns:
            ``(index, explored)``: the chosen candidate, and whether it was a random draw.
        """
        idx = available.nonzero().squeeze(-1)
        if float(torch.rand((), generator=self.generator, dtype=torch.float64)) < float(
                self.epsilon):
            k = int(torch.randint(idx.numel(), (), generator=self.generator))
            return int(idx[k]), True
        masked = torch.where(available, values, torch.full_like(values, -torch.inf))
        return int(torch.argmax(masked)), False
