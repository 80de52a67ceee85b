r"""Selection over a discrete candidate set (eq. 7): ``select(acqf, candidates, q)``.

For the grasping learner the candidates are the rows ``[g, mu_z]`` of every (location,
grasp type) pair and the model is a :class:`~hgrasp_torch.models.GraspTypeReturnModel`, so
the argmax is taken over all (s, g) together.

How candidates are picked:

* every acquisition is evaluated once on all ``N`` candidates (``N x 1 x d``, in chunks of
  ``max_batch_size``) through its BoTorch ``forward``; the values are returned for logging;
* ``q = 1``: the argmax (ties go to the lowest index), which is what BoTorch's
  ``optimize_acqf_discrete`` returns;
* ``q > 1`` with an acquisition that accounts for pending points (BoTorch's MC
  acquisitions, possibly inside :class:`CostPenalizedAcquisition`): BoTorch's
  ``optimize_acqf_discrete`` sequential greedy conditioning with ``unique=True``; the
  joint posterior of the uncertain-input models carries the exact cross-covariances;
* ``q > 1`` with an analytic acquisition (which ignores pending points): the ``q`` best
  distinct candidates;
* an :class:`EpsilonGreedy` acquisition (bare or penalised) applies its rule at each pick:
  with probability epsilon a uniformly random not-yet-picked candidate, else the best
  remaining value.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from botorch.acquisition.acquisition import AcquisitionFunction
from botorch.acquisition.analytic import AnalyticAcquisitionFunction
from botorch.optim.optimize import optimize_acqf_discrete
from torch import Tensor

from hgrasp_torch.acquisition.analytic import EpsilonGreedy
from hgrasp_torch.acquisition.cost import CostPenalizedAcquisition
from hgrasp_torch.exceptions import ConfigError, InputError, ShapeError
from hgrasp_torch.models._checks import as_float_tensor, check_finite

__all__ = ["Selection", "select", "evaluate_candidates"]


class Selection(NamedTuple):
    """The result of :func:`select`.

    Attributes:
        indices: ``q`` long indices into the candidate set, in pick order, distinct.
        candidates: ``q x d`` the picked rows.
        values: ``q`` acquisition value of each pick (for sequential greedy: the value
            conditioned on the earlier picks).
        all_values: ``N`` acquisition value of every candidate (unconditioned).
        explored: ``q`` bool, True where an epsilon-greedy rule picked at random.
    """

    indices: Tensor
    candidates: Tensor
    values: Tensor
    all_values: Tensor
    explored: Tensor


def _rule(acqf: AcquisitionFunction) -> EpsilonGreedy | None:
    while isinstance(acqf, CostPenalizedAcquisition):
        acqf = acqf.base_acquisition
    return acqf if isinstance(acqf, EpsilonGreedy) else None


def _pending_aware(acqf: AcquisitionFunction) -> bool:
    while isinstance(acqf, CostPenalizedAcquisition):
        acqf = acqf.base_acquisition
    return not isinstance(acqf, AnalyticAcquisitionFunction)


def evaluate_candidates(
    acqf: AcquisitionFunction, candidates: Tensor, max_batch_size: int = 2048
) -> Tensor:
    """Acquisition values of each candidate on its own (``N x d`` -> ``N``), without grad."""
    out = []
    with torch.no_grad():
        for chunk in torch.split(candidates.unsqueeze(-2), max_batch_size):
            out.append(acqf(chunk).reshape(-1))
    return torch.cat(out)


def select(
    acqf: AcquisitionFunction,
    candidates: Tensor,
    q: int = 1,
    max_batch_size: int = 2048,
) -> Selection:
    """Picks ``q`` distinct candidates maximising ``acqf`` (eq. 7 for ``q = 1``).

    Args:
        acqf: any BoTorch acquisition function (UCB, EpsilonGreedy, EI, a penalised one...).
        candidates: ``N x d`` candidate rows (for the learner: ``[g, mu_z]``).
        q: number of distinct picks, ``1 <= q <= N``.
        max_batch_size: candidates evaluated per forward call.

    Returns:
        A :class:`Selection`.

    Raises:
        ShapeError, NonFiniteError, InputError: malformed candidates or q.
        ConfigError: ``acqf`` is not an AcquisitionFunction.
    """
    if not isinstance(acqf, AcquisitionFunction):
        raise ConfigError(
            f"acqf must be a BoTorch AcquisitionFunction; got {type(acqf).__name__}. Build one "
            "with hgrasp_torch.acquisition.make_acquisition."
        )
    c = as_float_tensor(candidates, "candidates")
    if c.ndim != 2 or c.shape[0] < 1:
        raise ShapeError(
            f"candidates must have shape N x d with N >= 1; got {tuple(c.shape)}."
        )
    check_finite(c, "candidates")
    n = c.shape[0]
    if isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= n:
        raise InputError(f"q must be an integer in [1, {n}] (the number of candidates); got {q}.")
    if max_batch_size < 1:
        raise InputError(f"max_batch_size must be >= 1; got {max_batch_size}.")
    values = evaluate_candidates(acqf, c, max_batch_size)
    explored = torch.zeros(q, dtype=torch.bool)
    rule = _rule(acqf)
    if rule is not None:
        available = torch.ones(n, dtype=torch.bool)
        picks = []
        for k in range(q):
            idx, was_random = rule.choose(values, available)
            available[idx] = False
            picks.append(idx)
            explored[k] = was_random
        indices = torch.tensor(picks, dtype=torch.long)
        picked_values = values[indices]
    elif q == 1:
        indices = torch.argmax(values).reshape(1)
        picked_values = values[indices]
    elif _pending_aware(acqf):
        rows, picked_values = optimize_acqf_discrete(
            acqf, q=q, choices=c, max_batch_size=max_batch_size, unique=True)
        indices = _rows_to_indices(rows, c)
        picked_values = picked_values.reshape(-1)
    else:
        indices = torch.topk(values, q).indices  # analytic: ignores pending points
        picked_values = values[indices]
    return Selection(indices, c[indices], picked_values, values, explored)


def _rows_to_indices(rows: Tensor, candidates: Tensor) -> Tensor:
    used: set[int] = set()
    out = []
    for row in rows:
        match = (candidates == row).all(-1).nonzero().squeeze(-1).tolist()
        free = [m for m in match if m not in used]
        if not free:  # pragma: no cover - optimize_acqf_discrete returns rows of choices
            raise InputError("optimize_acqf_discrete returned a row that is not a candidate.")
        used.add(free[0])
        out.append(free[0])
    return torch.tensor(out, dtype=torch.long)
