"""Upper-level objectives over discrete (location, grasp type) candidates (eq. 7, 10, 23).

- :class:`UCB` — ``mean + beta * std`` (eq. 10, beta multiplies the standard deviation).
- :class:`EpsilonGreedy` — posterior mean with an epsilon-greedy selection rule.
- :class:`CostPenalizedAcquisition`, :class:`TabulatedCost` — ``U - c_add`` (eq. 23).
- :func:`make_acquisition` — any of these or any BoTorch acquisition by name.
- :func:`select` -> :class:`Selection` — the argmax (or ``q`` distinct picks) over a
  candidate set.
"""

from hgrasp_torch.acquisition.analytic import UCB, EpsilonGreedy
from hgrasp_torch.acquisition.cost import CostPenalizedAcquisition, TabulatedCost
from hgrasp_torch.acquisition.factory import (
    available_acquisitions,
    default_best_f,
    make_acquisition,
)
from hgrasp_torch.acquisition.selection import Selection, evaluate_candidates, select

__all__ = [
    "UCB",
    "EpsilonGreedy",
    "CostPenalizedAcquisition",
    "TabulatedCost",
    "make_acquisition",
    "available_acquisitions",
    "default_best_f",
    "Selection",
    "select",
    "evaluate_candidates",
]
