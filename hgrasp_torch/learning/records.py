"""What a run keeps of each trial: :class:`TrialRecord` and its :class:`CandidateRecord` s.

Plain frozen dataclasses, independent of how they are stored
(:mod:`hgrasp_torch.learning.store` writes them to SQLite and reads them back exactly).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

__all__ = ["PHASES", "CandidateRecord", "TrialRecord"]

#: Phases timed in every trial (seconds). ``physics`` is the part of ``execution`` the
#: environment reports as physics stepping.
PHASES: tuple[str, ...] = ("observe", "perception", "selection", "execution", "physics", "update")

@dataclass(frozen=True)
class CandidateRecord:
    """One candidate a trial's selection scored (a row of ``candidates``).

    Attributes:
        grasp_type: the candidate's grasp type value.
        context: ``ds`` context in the candidate's frame (what policy and GP see).
        context_world: ``ds`` the same in the world frame.
        mu_theta: ``10`` the policy's mean theta for it, candidate frame.
        mean: the GP's expected return under the policy (eq. 16).
        std: the standard deviation the acquisition used (``acquisition.variance``).
        var_model: ``E_z[v(z)]``, the GP's variance averaged over the policy's theta.
        var_policy: ``Var_z[m(z)]``, the spread of the GP mean over the policy's theta.
        var_expectation: ``Var_f[E_z f(z)]``, the uncertainty of the expected return.
        acq_value: its acquisition value.
        cost: the collision cost c_obs of its mean approach (eq. 24; NaN: not computed).
        clearance: that approach's smallest distance from the table and boxes (m;
            negative: it would enter them; NaN: not computed).
    """

    grasp_type: int
    context: tuple[float, ...]
    context_world: tuple[float, ...]
    mu_theta: tuple[float, ...]
    mean: float = float("nan")
    std: float = float("nan")
    var_model: float = float("nan")
    var_policy: float = float("nan")
    var_expectation: float = float("nan")
    acq_value: float = float("nan")
    cost: float = float("nan")
    clearance: float = float("nan")


@dataclass(frozen=True)
class TrialRecord:
    """One committed trial (a row of ``trials``).

    Attributes:
        trial: index 0, 1, 2, ...
        object: object name of the scene.
        pose: ``7`` true object pose ``[x, y, z, qw, qx, qy, qz]`` or ``None``.
        grasp_type: chosen grasp type value, -1 when the trial failed before selection.
        context: ``ds`` chosen context in the candidate frame (``None`` if none).
        context_world: ``ds`` the same context in the world frame.
        theta: ``10`` executed theta, world frame.
        theta_local: ``10`` theta in the candidate frame (what the policy produced).
        ret: the return R (0 for trials that failed before execution).
        quality: grasp quality Q.
        force_closure: whether the closure was force closure.
        success: only ``Outcome.SUCCESS`` counts.
        outcome: outcome label (``Outcome`` value, or ``"error"``).
        reason: why the trial failed ("" on success).
        failed_phase: the learner phase that raised ("" when none did).
        num_candidates: candidates scored in selection (all grasp types).
        acq_value: acquisition value of the chosen candidate.
        acq_values: acquisition value of every candidate, in scoring order.
        candidate_types: grasp type of every candidate, aligned with ``acq_values``.
        pred_mean: GP prediction E[R] of the chosen candidate before the trial.
        pred_std: its standard deviation.
        lift_height: how far the object rose (m).
        timings: seconds per phase (keys from :data:`PHASES`, plus ``total``).
        env_timings: the environment's own per-phase timings.
        candidates: every candidate the selection scored, in scoring order (empty for
            trials that failed before selection, and in stores written before schema 2).
        own_grasp_type: the grasp type the object was designed for, as the environment
            reported it (-1: none, or a store written before schema 2).
        policy_covariances: grasp type value -> its policy's ``10 x 10`` covariance at the
            selection (row-major, 100 values), which the candidates' predictions used
            (empty before schema 2).
        collision_cost: the chosen candidate's collision cost c_obs (eq. 24), which the
            selection subtracted when the cost is enabled (NaN: not computed).
        clearance: the executed theta's planned approach: its smallest distance from the
            table and boxes (m; negative: the plan enters them; NaN: not computed).
    """

    trial: int
    object: str = ""
    pose: tuple[float, ...] | None = None
    grasp_type: int = -1
    context: tuple[float, ...] | None = None
    context_world: tuple[float, ...] | None = None
    theta: tuple[float, ...] | None = None
    theta_local: tuple[float, ...] | None = None
    ret: float = 0.0
    quality: float = 0.0
    force_closure: bool = False
    success: bool = False
    outcome: str = "error"
    reason: str = ""
    failed_phase: str = ""
    num_candidates: int = 0
    acq_value: float = float("nan")
    acq_values: tuple[float, ...] = ()
    candidate_types: tuple[int, ...] = ()
    pred_mean: float = float("nan")
    pred_std: float = float("nan")
    lift_height: float = 0.0
    timings: Mapping[str, float] = field(default_factory=dict)
    env_timings: Mapping[str, float] = field(default_factory=dict)
    candidates: tuple[CandidateRecord, ...] = ()
    own_grasp_type: int = -1
    policy_covariances: Mapping[int, tuple[float, ...]] = field(default_factory=dict)
    collision_cost: float = float("nan")
    clearance: float = float("nan")
