r"""The additional-cost hook of eq. 23: ``U_col(X) = U(X) - w * c_add(X)``.

The cost is generic: any callable mapping ``X: batch_shape x q x d`` to
``batch_shape x q`` (for instance the collision cost of eq. 24-25 of a candidate's
trajectory, supplied by ``hgrasp_torch.kinematics``), or a :class:`TabulatedCost` of
precomputed per-candidate costs for a fixed discrete candidate set.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from botorch.acquisition.acquisition import AcquisitionFunction
from botorch.utils.transforms import t_batch_mode_transform
from torch import Tensor

from hgrasp_torch.exceptions import ConfigError, InputError, ShapeError
from hgrasp_torch.models._checks import as_float_tensor, check_finite

__all__ = ["CostPenalizedAcquisition", "TabulatedCost"]


class TabulatedCost:
    """Precomputed costs of a fixed candidate set, looked up by exact row match.

    Args:
        candidates: ``N x d`` the candidate rows (as passed to ``select``).
        costs: ``N`` cost of each candidate.
        atol: rows of ``X`` within ``atol`` (max-norm) of a candidate match it.

    Calling it with ``X: batch_shape x q x d`` returns ``batch_shape x q``; a row that
    matches no candidate raises :class:`~hgrasp_torch.exceptions.InputError`.
    """

    def __init__(self, candidates: Tensor, costs: Tensor, atol: float = 0.0) -> None:
        c = as_float_tensor(candidates, "candidates")
        v = as_float_tensor(costs, "costs")
        if c.ndim != 2 or v.shape != (c.shape[0],):
            raise ShapeError(
                f"candidates must be N x d and costs N; got {tuple(c.shape)} and "
                f"{tuple(v.shape)}."
            )
        check_finite(c, "candidates")
        check_finite(v, "costs")
        self.candidates = c.detach()
        self.costs = v.detach()
        self.atol = float(atol)

    def __call__(self, X: Tensor) -> Tensor:
        c = self.candidates.to(X)
        dist = (X.unsqueeze(-2) - c).abs().amax(-1)  # batch x q x N
        hit = dist <= self.atol
        if not bool(hit.any(-1).all()):
            raise InputError(
                "TabulatedCost got a row that is not one of its candidates; evaluate it only "
                "on the candidate set it was built from (or raise atol)."
            )
        idx = hit.to(torch.int8).argmax(-1)
        return self.costs.to(X)[idx]


class CostPenalizedAcquisition(AcquisitionFunction):
    r"""``U(X) - weight * sum_q c_add(X)`` (eq. 23) around any BoTorch acquisition.

    Args:
        base: the acquisition to penalise (UCB, EpsilonGreedy, EI, an MC acquisition...).
        cost: callable ``X: batch_shape x q x d -> batch_shape x q`` or a
            :class:`TabulatedCost`.
        weight: non-negative multiplier of the cost (buffer).

    ``X_pending`` is delegated to ``base``, so sequential-greedy batch selection works when
    the base supports it; an epsilon-greedy base keeps its selection rule
    (``select`` explores with it and exploits ``mean - cost``).
    """

    def __init__(
        self,
        base: AcquisitionFunction,
        cost: Callable[[Tensor], Tensor],
        weight: float = 1.0,
    ) -> None:
        if not isinstance(base, AcquisitionFunction):
            raise ConfigError(
                f"base must be a BoTorch AcquisitionFunction; got {type(base).__name__}."
            )
        if not callable(cost):
            raise ConfigError(f"cost must be callable X -> batch x q; got {type(cost).__name__}.")
        if not float(weight) >= 0.0:
            raise ConfigError(f"weight must be >= 0; got {weight}.")
        super().__init__(model=base.model)
        self.base_acquisition = base
        self.cost = cost
        self.register_buffer("weight", torch.as_tensor(float(weight), dtype=torch.float64))

    @property
    def X_pending(self) -> Tensor | None:  # noqa: N802 - BoTorch's name
        return getattr(self.base_acquisition, "X_pending", None)

    @X_pending.setter
    def X_pending(self, value: Tensor | None) -> None:  # noqa: N802
        if "base_acquisition" in self.__dict__.get("_modules", {}):
            self.base_acquisition.X_pending = value

    def set_X_pending(self, X_pending: Tensor | None = None) -> None:  # noqa: N802
        self.base_acquisition.set_X_pending(X_pending)

    @t_batch_mode_transform()
    def forward(self, X: Tensor) -> Tensor:
        """``X: batch_shape x q x d`` -> ``batch_shape`` penalised values."""
        value = self.base_acquisition(X)
        c = self.cost(X)
        if not isinstance(c, Tensor) or c.shape != X.shape[:-1]:
            raise ShapeError(
                f"cost(X) must return a tensor of shape batch_shape x q = {tuple(X.shape[:-1])}"
                f"; got {tuple(c.shape) if isinstance(c, Tensor) else type(c).__name__}."
            )
        return value - self.weight.to(value) * c.to(value).sum(-1)
