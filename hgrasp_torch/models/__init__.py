"""Return models: one exact GP per grasp type and the uncertain-input predictive layer.

- :class:`ReturnGP` — exact SE-kernel GP over ``z = [theta, s]`` (eq. 11-13), a BoTorch model,
  with warm-started refits and checkpoints; :mod:`~hgrasp_torch.models.fit` fits its
  hyperparameters (:class:`FitReport`).
- :func:`moment_match` / :meth:`ReturnGP.predict_uncertain` — mean and variance of the return
  under ``z ~ N(mu_z, Sigma_z)`` by exact moment matching (eq. 14-19).
- :class:`UncertainInputModel` / :class:`GraspTypeReturnModel` — BoTorch models whose
  ``posterior(X)`` is that moment-matched Gaussian (one grasp type / all grasp types).
"""

from hgrasp_torch.models.fit import FitReport
from hgrasp_torch.models.moment_matching import (
    SEGPStats,
    UncertainMoments,
    UncertainPrediction,
    moment_match,
    moment_parts,
)
from hgrasp_torch.models.return_gp import (
    GPHyperparameters,
    ReturnGP,
    ReturnGPCheckpoint,
    ReturnGPConfig,
)
from hgrasp_torch.models.uncertain_input import (
    GraspTypeReturnModel,
    UncertainInputModel,
    theta_block_covariance,
)

__all__ = [
    "ReturnGP",
    "ReturnGPConfig",
    "ReturnGPCheckpoint",
    "FitReport",
    "GPHyperparameters",
    "UncertainPrediction",
    "UncertainMoments",
    "SEGPStats",
    "moment_match",
    "moment_parts",
    "UncertainInputModel",
    "GraspTypeReturnModel",
    "theta_block_covariance",
]
