"""Lower-level grasp policies and episodic contextual policy search (paper Section 3.4).

- :class:`SquaredExponentialFeatures`: context features of eq. 22 (M centres drawn from the
  data, a bandwidth per context dimension, a bias), refreshable as data grows.
- :class:`ContextualGaussianPolicy`: ``pi(theta | s) = N(phi(s)^T w, Sigma_theta)``.
- :class:`REPS` (eq. 20-21) and :class:`RWR`, both :class:`EpisodicPolicySearch`, whose
  ``update(policy, contexts, thetas, returns)`` returns a :class:`PolicyUpdate`.
- :class:`RolloutWindow`: the last K rollouts of one grasp type, fed to each update.
- :func:`model_batch`: draws scored by a return model, for a model-based update.

Paper-faithful defaults (Osa's code): KL bound 0.3, ridge 1e-3, eta >= 1e-8, covariance
blended half old, half new; see :mod:`hgrasp_torch.policies.search`.
"""

from hgrasp_torch.policies.features import (
    ContextFeatures,
    SquaredExponentialFeatures,
    bandwidth_heuristic,
    features_from_dict,
)
from hgrasp_torch.policies.gaussian import (
    ContextualGaussianPolicy,
    fit_mean_weights,
    floor_covariance,
    weighted_ridge_regression,
)
from hgrasp_torch.policies.search import (
    REPS,
    RWR,
    EpisodicPolicySearch,
    PolicyUpdate,
    SampleWeights,
    model_batch,
    normalise_returns,
    reps_dual,
    sample_kl,
)
from hgrasp_torch.policies.window import DEFAULT_WINDOW, RolloutBatch, RolloutWindow

__all__ = [
    "ContextFeatures",
    "SquaredExponentialFeatures",
    "bandwidth_heuristic",
    "features_from_dict",
    "ContextualGaussianPolicy",
    "fit_mean_weights",
    "floor_covariance",
    "weighted_ridge_regression",
    "EpisodicPolicySearch",
    "REPS",
    "RWR",
    "PolicyUpdate",
    "SampleWeights",
    "model_batch",
    "normalise_returns",
    "reps_dual",
    "sample_kl",
    "RolloutWindow",
    "RolloutBatch",
    "DEFAULT_WINDOW",
]
