"""What one trial produced beyond its database row: the inputs of review and logging.

The learner hands a :class:`TrialArtifacts` to every observer after a trial is committed
(the Rerun logger of :mod:`hgrasp_torch.viz` is one). Kept free of heavy imports so that
observers and their tests need nothing but numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgrasp_torch.environment import Observation, RolloutResult
from hgrasp_torch.learning.records import TrialRecord

__all__ = ["TrialArtifacts"]


@dataclass(frozen=True)
class TrialArtifacts:
    """Everything about one trial that review needs.

    Attributes:
        record: the committed row.
        observation: what the robot saw (``None`` if observing failed).
        fingers: finger names whose (centre, normal) pairs make a context, in order.
        candidate_contexts: ``N x 6F`` candidate contexts in the world frame, all grasp
            types, in scoring order (``[x_f1, n_f1, x_f2, n_f2, ...]``).
        candidate_types: ``N`` grasp type value of each candidate.
        acq_values: ``N`` acquisition value of each candidate (NaN when not scored).
        chosen: index of the chosen candidate, -1 when none was chosen.
        plan_path: ``T x 3`` planned tool-frame positions (start, via, grasp), world frame,
            or ``None``.
        body_points: ``T x B x 3`` body points along the planned path, or ``None``.
        result: the rollout result, ``None`` when the trial failed before execution.
        success_rate: running success rate over the committed trials so far.
        gp_error: running mean ``|pred_mean - R|`` over the committed trials so far.
        type_success_rate: the running success rate of the chosen grasp type's trials,
            this one included (NaN when no type was chosen).
        object_success_rate: the running success rate of this object's trials, this one
            included.

    The running rates are over the last ``run.METRIC_WINDOW`` trials that count (all of
    them until there are that many).
    """

    record: TrialRecord
    observation: Observation | None
    fingers: tuple[str, ...]
    candidate_contexts: np.ndarray
    candidate_types: np.ndarray
    acq_values: np.ndarray
    chosen: int = -1
    plan_path: np.ndarray | None = None
    body_points: np.ndarray | None = None
    result: RolloutResult | None = None
    success_rate: float = float("nan")
    gp_error: float = float("nan")
    type_success_rate: float = float("nan")
    object_success_rate: float = float("nan")
