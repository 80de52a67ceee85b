r"""The hierarchical learner: Algorithm 2 of the paper, wired from the package's parts.

One :class:`HierarchicalLearner` owns, per grasp type ``g``: a lower-level policy
``pi_l^g(theta | s)`` (:class:`~hgrasp_torch.policies.ContextualGaussianPolicy`), a return
model ``GP_g(z)`` over ``z = [theta, s]`` (:class:`~hgrasp_torch.models.ReturnGP`) and the
window of its last ``K`` rollouts; and one contact database over all types
(:class:`~hgrasp_torch.perception.ContactDatabase`). It talks to the world only through the
:class:`~hgrasp_torch.environment.Environment` protocol.

Frames
    Policies and GPs live in a frame built by
    :func:`~hgrasp_torch.perception.frames.make_frames` (a
    :class:`~hgrasp_torch.perception.frames.CandidateFrame`), z up at table height: by
    default (``perception.frame = "object"``) with the world's axes and its origin under the
    centroid of the observed cloud, the same for every candidate of an observation; or under
    the candidate's contact centroid, with the world's axes (``"translation"``) or turned to
    thumb -> index (``"yaw"``). ``s`` and ``theta`` are converted to that frame before they
    reach a policy or a GP, and ``theta`` back to the world frame before execution, so what
    is learned generalises over object position (and yaw, with ``"yaw"``). The run store
    keeps both.

Initialisation from demonstrations
    Each demonstration's context is computed from its finger contacts on its cloud, as
    perception computes a candidate's. With ``demos.candidates > 0`` Algorithm 1 also runs on
    every demonstration's own cloud, and each candidate of the demonstrated type becomes one
    more example of it (the demonstrated world-frame theta in that candidate's frame): the
    policy is fitted to, and the window starts with, contexts as perception produces them,
    and the GP takes one row per demonstration at such a context.

One trial (:meth:`HierarchicalLearner.run_trial`)
    1. observe: ``env.reset(seed=...)`` places an object and returns its point cloud;
    2. perception: Algorithm 1 for all grasp types at once (``find_candidates_by_type``)
       -> contexts;
    3. selection: for every candidate ``(s, g)``, ``mu_z = [mu^g(s_local), s_local]`` and
       ``Sigma_z = blockdiag(Sigma^g, 0)`` (eq. 14); the acquisition (UCB, epsilon-greedy
       or any BoTorch analytic one, optionally minus the collision cost, eq. 23) is
       evaluated on all candidates through the uncertain-input model and the best one is
       chosen with BoTorch's discrete optimiser;
    4. execution: ``theta ~ pi^g(. | s_local)``, quaternion normalised, converted to the
       world frame and executed with grasp type ``g``;
    5. update: append ``(s_local, theta_local, R)`` to the type's window, condition
       ``GP_g`` on ``z`` (warm hyperparameter refit), REPS (or RWR) update of ``pi^g`` on
       the window, and on success add the contact patches to the database.

    Every phase is timed; an exception in any phase makes the trial a failed trial with
    ``failed_phase`` and ``reason`` set (the learner's state stays as it was before that
    phase). ``R`` of a failed rollout is whatever the environment returned; trials that
    never executed have ``R = 0`` and do not update anything.

Randomness
    Each trial's generators come from ``(seed, trial)`` (:mod:`hgrasp_torch.learning.seeding`),
    so the same seed gives the same sequence of trials and a run resumed from a checkpoint
    continues it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import torch

from hgrasp_torch.environment import (
    THETA_DIM,
    DemonstrationLike,
    Environment,
    GraspType,
    Observation,
    Outcome,
    RolloutResult,
)
from hgrasp_torch.exceptions import ConfigError, HGraspError, InputError, JudgeError
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.checkpoints import CheckpointCache, TypeModel, restore
from hgrasp_torch.learning.config import LearnConfig
from hgrasp_torch.learning.records import PHASES, CandidateRecord, TrialRecord
from hgrasp_torch.learning.seeding import INIT_TRIAL, torch_generator, trial_seeds
from hgrasp_torch.perception.contexts import (
    Example,
    context_from_patch,
    finger_contacts,
    local_contexts,
    perceive_demonstrations,
    visible_contacts,
)
from hgrasp_torch.perception.frames import CandidateFrame, make_frames

if TYPE_CHECKING:
    from botorch.acquisition import AcquisitionFunction
    from botorch.models.model import Model
    from numpy.typing import ArrayLike

    from hgrasp_torch.kinematics import RobotModel
    from hgrasp_torch.kinematics.collision import SceneCost
    from hgrasp_torch.models import ReturnGP
    from hgrasp_torch.perception import ContactDatabase
    from hgrasp_torch.perception.candidates import GraspCandidates
    from hgrasp_torch.policies import REPS, RWR, PolicyUpdate, RolloutBatch

__all__ = [
    "HierarchicalLearner",
    "TrialOutcome",
    "InitReport",
    "CandidateSet",
    "normalise_theta_quaternion",
    "CollisionCostFactory",
    "AcquisitionFactory",
    "CandidateScores",
    "gp_input_bounds",
]

#: ``(thetas_world N x 10, grasp_types N, observation) -> N`` collision costs (eq. 24), or a
#: :class:`~hgrasp_torch.kinematics.collision.SceneCost` of costs and clearances.
CollisionCostFactory = Callable[
    [np.ndarray, np.ndarray, Observation],
    "np.ndarray | tuple[np.ndarray, np.ndarray] | SceneCost"]

#: ``(model, config, generator) -> AcquisitionFunction``: the upper level's objective for
#: one selection, built on that trial's return model (a BoTorch ``Model`` over
#: ``X = [grasp type, mu_theta, s]``, ``batch x 1 x d``, whose posterior is the
#: moment-matched return of eq. 14-19); ``generator`` is the trial's own, for randomised
#: rules. An ``AcquisitionFunction`` subclass, or a name as in ``acquisition.name``, also
#: serves: the learner builds it with the configured ``beta`` or ``best_f`` when it takes them.
AcquisitionFactory = Callable[["Model", LearnConfig, torch.Generator], "AcquisitionFunction"]
AcquisitionSpec = str | type | AcquisitionFactory

_Q = slice(6, 10)  # quaternion part of theta (eq. 26)


def normalise_theta_quaternion(theta: torch.Tensor, reference: torch.Tensor | None = None
                               ) -> torch.Tensor:
    """Normalises the quaternion part ``theta[..., 6:10]`` (w, x, y, z).

    Args:
        theta: ``... x 10``.
        reference: optional ``4`` quaternion; each result is put on its hemisphere (q and
            -q are the same rotation; a consistent sign keeps policies and GPs smooth).

    Returns:
        A copy of ``theta`` with a unit quaternion (identity where the norm is ~0).
    """
    out = theta.clone()
    q = out[..., _Q]
    n = q.norm(dim=-1, keepdim=True)
    ident = torch.zeros_like(q)
    ident[..., 0] = 1.0
    q = torch.where(n > 1e-12, q / n.clamp_min(1e-12), ident)
    if reference is not None:
        sign = torch.where((q * reference).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        q = q * sign
    out[..., _Q] = q
    return out


class CandidateSet(NamedTuple):
    """The candidates of one trial, all grasp types, in scoring order.

    Attributes:
        grasp_types: ``N`` grasp type values.
        contexts_world: ``N x ds`` contexts in the world frame.
        contexts_local: ``N x ds`` contexts in each candidate's own frame.
        frames: the ``N`` candidate frames (one batched perception.frames.CandidateFrame).
        residuals: ``N`` ICP residuals of the candidates.
    """

    grasp_types: np.ndarray
    contexts_world: np.ndarray
    contexts_local: np.ndarray
    frames: CandidateFrame | None
    residuals: np.ndarray


class CandidateScores(NamedTuple):
    """Every candidate of one observation as the upper level scores it (no execution).

    Attributes:
        grasp_types: ``N`` grasp type values.
        contexts: ``N x ds`` contexts in each candidate's frame (what policies and GPs see).
        contexts_world: ``N x ds`` the same in the world frame.
        mu_theta: ``N x 10`` each candidate's policy mean, candidate frame.
        means: ``N`` expected returns under the policies (eq. 16).
        stds: ``N`` the standard deviations the acquisition saw.
        values: ``N`` acquisition values (minus ``weight * cost`` when the cost is enabled).
        costs: ``N`` collision costs of the mean approaches (NaN: not computed).
        clearances: ``N`` their clearances from the table and boxes (m; NaN: not computed).
        chosen: index of the candidate the selection picks.
    """

    grasp_types: np.ndarray
    contexts: np.ndarray
    contexts_world: np.ndarray
    mu_theta: np.ndarray
    means: np.ndarray
    stds: np.ndarray
    values: np.ndarray
    costs: np.ndarray
    clearances: np.ndarray
    chosen: int


class TrialOutcome(NamedTuple):
    """What :meth:`HierarchicalLearner.run_trial` returns."""

    record: TrialRecord
    artifacts: TrialArtifacts


class InitReport(NamedTuple):
    """What initialisation from demonstrations did.

    Attributes:
        demos_per_type: demonstrations given, per grasp type value.
        used_per_type: demonstrations that initialised the policy, per type.
        successes_per_type: successful demonstrations, per type.
        patches_added: contact-database entries added from the demonstrations.
    """

    demos_per_type: Mapping[int, int]
    used_per_type: Mapping[int, int]
    successes_per_type: Mapping[int, int]
    patches_added: int


@dataclass(frozen=True)
class _Selection:
    index: int
    values: np.ndarray
    pred_mean: float
    pred_std: float
    mu_theta_local: torch.Tensor
    #: per candidate: E[R], the std the acquisition saw, and the variance's parts
    #: ``[E_z v(z), Var_z m(z), Var_f E_z f(z)]`` (``N x 3``); the policy means (``N x 10``)
    means: np.ndarray
    stds: np.ndarray
    variance_parts: np.ndarray
    mu_theta_all: np.ndarray
    #: per candidate: the collision cost c_obs of its mean approach and its clearance from
    #: the table and boxes (m); NaN where not computed
    costs: np.ndarray
    clearances: np.ndarray


class HierarchicalLearner:
    """Algorithm 2 over an :class:`~hgrasp_torch.environment.Environment`.

    Build it with :meth:`from_demonstrations` (a new run) or :meth:`from_state_dict`
    (a checkpoint); then call :meth:`run_trial` with consecutive trial indices.

    Args:
        env: the robot (simulated or real).
        config: the run's configuration.
        models: per grasp type value, its policy, GP and window.
        database: the contact database (all grasp types).
        collision_cost: optional ``(thetas_world N x 10, types N, observation) -> N`` cost,
            used when ``config.collision.enabled`` (eq. 23); the default is built from the
            robot's kinematics (:func:`hgrasp_torch.kinematics` collision-cost factory).
        acquisition: the upper level's objective instead of ``config.acquisition.name``: an
            :data:`AcquisitionFactory`, a BoTorch ``AcquisitionFunction`` subclass (a user's
            own) or a name. Greedy trials (evaluation) still use the expected return.

    Example::

        learner, report = HierarchicalLearner.from_demonstrations(env, cfg, demos)
        outcome = learner.run_trial(0)
        outcome.record.success, outcome.record.timings["physics"]
    """

    def __init__(self, env: Environment, config: LearnConfig, models: Mapping[int, TypeModel],
                 database: ContactDatabase, *, collision_cost: CollisionCostFactory | None = None,
                 acquisition: AcquisitionSpec | None = None) -> None:
        self.env = env
        self.acquisition = acquisition
        self.config = config
        self.models: dict[int, TypeModel] = dict(models)
        self.database = database
        self.fingers = tuple(config.perception.fingers)
        self._collision_cost = collision_cost
        self._search = _make_policy_search(config)
        # type -> its GP conditioned on the pending selections of a round (run_round)
        self._fantasies: dict[int, ReturnGP] = {}
        #: compute the planned path and body points of each trial for observers (review)
        self.review_geometry = bool(config.record.rerun)
        #: ask the environment for link traces (robot animation in review), when it can
        self.record_trace = bool(config.record.rerun and config.record.trace)
        # the last checkpoint's state of what no trial has changed since
        self._checkpoints = CheckpointCache()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_demonstrations(
        cls,
        env: Environment,
        config: LearnConfig,
        demonstrations: Sequence[DemonstrationLike],
        *,
        collision_cost: CollisionCostFactory | None = None,
        acquisition: AcquisitionSpec | None = None,
    ) -> tuple[HierarchicalLearner, InitReport]:
        """Initialises policies (weighted ML), GPs and the contact database from demos.

        Each demonstration has ``observation``, ``theta`` (world frame), ``grasp_type`` and
        ``result`` (a :class:`RolloutResult` with finger-labelled contacts), like
        ``hgrasp_torch.sim.Demonstration``. Its context is computed from its finger contacts
        on its cloud, as perception computes a candidate's.

        Raises:
            ConfigError: a grasp type of the environment has fewer than two usable
                demonstrations.
        """
        from hgrasp_torch.models import ReturnGP
        from hgrasp_torch.perception import ContactDatabase
        from hgrasp_torch.policies import (
            ContextualGaussianPolicy,
            RolloutWindow,
            SquaredExponentialFeatures,
        )

        fingers = tuple(config.perception.fingers)
        seeds = trial_seeds(config.seed, INIT_TRIAL)
        database = ContactDatabase(radius=config.perception.patch_radius,
                                   max_patches_per_type=config.perception.max_patches_per_type)
        per: dict[int, list[Example]] = {}
        counts: dict[int, int] = {}
        successes: dict[int, int] = {}
        added = 0
        per_index: dict[int, dict[int, Example]] = {}
        for k, demo in enumerate(demonstrations):
            g = int(GraspType.parse(demo.grasp_type))
            counts[g] = counts.get(g, 0) + 1
            res: RolloutResult = demo.result
            obs: Observation = demo.observation
            if res.success:
                successes[g] = successes.get(g, 0) + 1
            contacts = visible_contacts(obs, finger_contacts(res), database.radius,
                                        config.perception.contact_snap)
            if any(f not in contacts for f in fingers):
                continue
            try:  # the demo's context, computed as perception computes a candidate's
                patch = database.make_patch(GraspType(g), obs.points, contacts,
                                            object_normals=obs.normals,
                                            camera_position=obs.camera_position)
            except HGraspError:
                continue
            s_world = context_from_patch(patch, fingers)
            if not np.all(np.isfinite(s_world)):
                continue
            frame = make_frames(torch.as_tensor(s_world).reshape(1, -1), fingers,
                                config.perception.frame, obs.points)
            s_local = _t(local_contexts(frame, torch.as_tensor(s_world).reshape(1, -1),
                                        obs.points, config.perception.descriptors))
            th_local = _t(frame.theta_to_local(
                torch.as_tensor(np.asarray(demo.theta, dtype=float)).reshape(1, -1)))
            per.setdefault(g, []).append((s_local, th_local, float(res.ret), res.success))
            per_index.setdefault(g, {})[k] = per[g][-1]
            if res.success:
                try:
                    database.add(GraspType(g), obs.points, contacts,
                                 object_pose=obs.object_pose, object_normals=obs.normals,
                                 camera_position=obs.camera_position)
                    added += 1
                except HGraspError:
                    pass
        models: dict[int, TypeModel] = {}
        used: dict[int, int] = {}
        pc = config.policy
        perceived = (perceive_demonstrations(
            demonstrations, database, config.demos.candidates, fingers=fingers,
            frame=config.perception.frame, descriptors=config.perception.descriptors,
            screen_keep=config.perception.screen_keep, seed=seeds.perception)
            if config.demos.candidates > 0 else {})
        for g in (int(t) for t in env.grasp_types):
            rows = per.get(g, [])
            ok = [r for r in rows if r[3]] if config.demos.successful_only else rows
            if len(ok) < 2:
                raise ConfigError(
                    f"demos: grasp type {GraspType(g).label} has {len(ok)} usable "
                    f"demonstration(s) (successful, with contacts on {list(fingers)}); at "
                    "least 2 are needed to initialise its policy"
                )
            seen = perceived.get(g, {})
            # the GP: one row per demonstration (its rollouts are independent), at the first
            # context perception found for it (the contacts' context when it found none)
            gp_rows = [seen[k][0] if seen.get(k) else per_index[g][k]
                       for k in sorted(set(per_index.get(g, {}))
                                       | {k for k, v in seen.items() if v})]
            # policy and window: every perceived example (interleaved across demonstrations)
            extra = _interleave(list(seen.values()))
            ok = ok + ([r for r in extra if r[3]] if config.demos.successful_only else extra)
            rows = rows + extra
            s_all = torch.stack([r[0] for r in rows])
            th_all = torch.stack([r[1] for r in rows])
            ref = th_all[0, _Q]
            th_all = normalise_theta_quaternion(th_all, ref)
            r_all = torch.tensor([r[2] for r in rows], dtype=torch.float64)
            s_ok = torch.stack([r[0] for r in ok])
            th_ok = normalise_theta_quaternion(torch.stack([r[1] for r in ok]), ref)
            nd = len(config.perception.descriptors) if pc.trend == "descriptors" else 0
            features = SquaredExponentialFeatures.from_data(
                s_ok, num_centres=min(pc.num_features, len(ok)), bandwidth="median",
                bandwidth_scale=pc.feature_bandwidth,
                generator=torch_generator(seeds.update + g),
                linear_dims=range(s_ok.shape[1] - nd, s_ok.shape[1]))
            floor = torch.tensor([pc.init_std**2] * 6 + [pc.init_std_rotation**2] * 4,
                                 dtype=torch.float64)
            policy = ContextualGaussianPolicy.from_demonstrations(
                s_ok, th_ok, features, ridge=pc.ridge, min_variance=floor)
            z = torch.cat([normalise_theta_quaternion(torch.stack([r[1] for r in gp_rows]), ref),
                           torch.stack([r[0] for r in gp_rows])], dim=1)
            gp = ReturnGP(z, torch.tensor([r[2] for r in gp_rows], dtype=torch.float64),
                          ard=config.gp.ard, mean=config.gp.mean,
                          input_bounds=gp_input_bounds(config, z.shape[1]),
                          inducing_points=config.gp.inducing_points or None,
                          seed=int(seeds.update % 2**31) + g)
            gp.fit()
            window = RolloutWindow(s_ok.shape[1], THETA_DIM, maxlen=pc.window)
            window.extend(s_all, th_all, r_all)
            models[g] = TypeModel(policy, gp, window)
            used[g] = len(ok)
        learner = cls(env, config, models, database, collision_cost=collision_cost,
                      acquisition=acquisition)
        return learner, InitReport(counts, used, successes, added)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything the learner needs to continue: policies, GPs, windows, database.

        The database entry, and each grasp type's entry, is the last :meth:`checkpoint`'s
        own object while no trial has changed it: treat the result as read-only.
        """
        return self._checkpoints.state_dict(self.models, self.database)

    def checkpoint(self) -> dict[str, Any]:
        """:meth:`state_dict`, after which the learner continues *from that state*.

        The live objects are replaced by ones rebuilt from the returned state, so a run
        that continues in this process and one resumed from this checkpoint in another
        process compute bit for bit the same (a freshly rebuilt GP or policy can differ from
        the live one in the last bits of cached factorisations and in state a checkpoint
        does not hold, such as an escalated jitter, and physics amplifies any difference).
        Only what a trial changed is rebuilt: the grasp type its update refitted, and the
        database after a success grew it. The others were only read (predictions), which
        leaves nothing behind but caches that are recomputed bit for bit the same. The run
        driver calls this after every ``record.checkpoint_every``-th trial.
        """
        state, self.database = self._checkpoints.checkpoint(self.models, self.database)
        return state

    @classmethod
    def from_state_dict(cls, env: Environment, config: LearnConfig, state: Mapping[str, Any],
                        *, collision_cost: CollisionCostFactory | None = None,
                        acquisition: AcquisitionSpec | None = None) -> HierarchicalLearner:
        """Rebuilds a learner exactly from :meth:`state_dict` (no refit)."""
        models, database = restore(state)
        return cls(env, config, models, database, collision_cost=collision_cost,
                   acquisition=acquisition)

    # ------------------------------------------------------------------ scoring
    def score_candidates(self, observation: Observation, *, seed: int = 0,
                         greedy: bool = False) -> CandidateScores:
        """Finds one observation's candidates (Algorithm 1) and scores them as a trial's
        selection would, without executing anything or changing the learner.

        Args:
            observation: what the robot sees (e.g. ``env.reset(...)``).
            seed: seeds the candidate search and randomised acquisitions (a trial uses
                ``trial_seeds(config.seed, trial)``).
            greedy: score by the expected return alone (as evaluation does).

        Raises:
            HGraspError: no candidate was found, or the cloud is unusable.
        """
        seeds = trial_seeds(int(seed), 0)
        cands = self._candidates(observation, seeds.perception)
        if len(cands.grasp_types) == 0:
            raise _NoCandidates("Algorithm 1 found no grasp candidate for any grasp type")
        sel = self._select(cands, observation, seeds.selection, greedy=greedy)
        return CandidateScores(
            cands.grasp_types.copy(), np.asarray(cands.contexts_local, float).copy(),
            np.asarray(cands.contexts_world, float).copy(), sel.mu_theta_all, sel.means,
            sel.stds, sel.values, sel.costs, sel.clearances, int(sel.index))

    # ------------------------------------------------------------------ one trial
    def run_trial(self, trial: int, *, learn: bool = True, greedy: bool = False,
                  object_name: str | None = None, env_seed: int | None = None) -> TrialOutcome:
        """Runs trial ``trial`` (Algorithm 2, one iteration) and returns its record.

        Args:
            trial: the trial index (its generators derive from ``(config.seed, trial)``).
            learn: update GPs, policies and the database (False: evaluation).
            greedy: exploit only: acquisition = expected return, theta = the policy mean.
            object_name: place this object instead of drawing one.
            env_seed: seed of the scene instead of the trial's own.

        Returns:
            The committed-to-be :class:`TrialRecord` and the trial's artifacts. Nothing is
            written anywhere: the caller commits.
        """
        steps = self._trial_steps(trial, learn=learn, greedy=greedy, object_name=object_name,
                                  env_seed=env_seed)
        request = next(steps)
        while True:
            try:
                answer = getattr(self.env, request.method)(*request.args, **request.kwargs)
            except Exception as exc:  # noqa: BLE001 - the trial records it
                answer = exc
            try:
                request = steps.send(answer)
            except StopIteration as stop:
                return stop.value

    def run_round(self, trials: Sequence[int], envs: Sequence[Environment], *,
                  learn: bool = True) -> list[TrialOutcome]:
        """Runs trials ``trials`` at once, trial ``trials[k]`` on simulator ``envs[k]``.

        The scenes are set up and the rollouts executed in parallel (``envs`` are
        :class:`~hgrasp_torch.sim.workers.RemoteEnvironment` workers, whose ``submit`` does
        not wait); the selections run one after the other in the order of ``trials``, each
        with the GPs conditioned on the selections before it in this round at their
        predicted mean (a Kriging believer: a pending rollout counts as returning what the
        model expects, so the next selection does not pick the same uncertain candidate
        again for its bonus). Once every rollout is back the fantasies are dropped and the
        trials update the learner in order, as ``run_trial`` would. One trial's scene is
        the one ``run_trial`` of that index sets up.

        Returns:
            One outcome a trial, in the order of ``trials``; nothing is written.
        """
        if len(envs) < len(trials):
            raise ConfigError(f"a round of {len(trials)} trials needs as many simulators, "
                              f"got {len(envs)}")
        gens = [self._trial_steps(t, learn=learn) for t in trials]
        requests = [next(gen) for gen in gens]
        outcomes: list[TrialOutcome | None] = [None] * len(gens)
        self._fantasies = {}
        try:
            # the scenes, all at once
            answers = _gather([_submit(env, req)
                               for env, req in zip(envs, requests, strict=False)])
            # perception and selection in order, each seeing the ones before as fantasies
            for k, gen in enumerate(gens):
                try:
                    requests[k] = gen.send(answers[k])
                except StopIteration as stop:  # failed before execution
                    outcomes[k] = stop.value
                    requests[k] = None
                    continue
                if requests[k].fantasy is not None:
                    self._add_fantasy(*requests[k].fantasy)
            live = [k for k, r in enumerate(requests) if r is not None]
            answers = _gather([_submit(envs[k], requests[k]) for k in live])
        finally:
            self._fantasies = {}
        for k, answer in zip(live, answers, strict=True):
            try:
                gens[k].send(answer)
                raise RuntimeError("a trial asked for more than a reset and a rollout")
            except StopIteration as stop:
                outcomes[k] = stop.value
        return [o for o in outcomes if o is not None]

    def _add_fantasy(self, g: int, mu_theta: torch.Tensor, s: torch.Tensor,
                     value: float) -> None:
        """Conditions type ``g``'s GP (for this round's later selections) on ``value`` at
        ``z = [mu_theta, s]``, with no refit."""
        gp = self._gp(g)
        z = torch.cat([torch.as_tensor(mu_theta, dtype=torch.float64).reshape(-1),
                       torch.as_tensor(s, dtype=torch.float64).reshape(-1)]).reshape(1, -1)
        self._fantasies[g] = gp.condition_on_observations(
            z, torch.tensor([[float(value)]], dtype=torch.float64))

    def _gp(self, g: int) -> ReturnGP:
        """Type ``g``'s GP as the selection sees it: with this round's fantasies, if any."""
        return self._fantasies.get(g, self.models[g].gp)

    def _trial_steps(self, trial: int, *, learn: bool = True, greedy: bool = False,
                     object_name: str | None = None, env_seed: int | None = None
                     ) -> Generator[_Request, object, TrialOutcome]:
        """One trial as a generator: it yields what it asks of the simulator (the scene's
        reset, then the rollout) and is sent the answer (or the exception it raised); it
        returns the trial's outcome. :meth:`run_trial` drives it with ``self.env``,
        :meth:`run_round` drives several with their own simulators."""
        seeds = trial_seeds(self.config.seed, trial)
        times = dict.fromkeys(PHASES, 0.0)
        t_start = time.perf_counter()
        fields: dict[str, Any] = {"trial": int(trial)}
        obs: Observation | None = None
        cands: CandidateSet | None = None
        sel: _Selection | None = None
        result: RolloutResult | None = None
        plan_path: np.ndarray | None = None
        body_points: np.ndarray | None = None

        def finish(phase: str = "", exc: BaseException | None = None,
                   outcome: str | None = None) -> TrialOutcome:
            if exc is not None:
                fields["failed_phase"] = phase
                fields["reason"] = f"{phase}: {type(exc).__name__}: {_one_line(exc)}"
                fields.setdefault("outcome", outcome or Outcome.ERROR.value)
                if result is None:
                    fields["outcome"] = outcome or Outcome.ERROR.value
            times["total"] = time.perf_counter() - t_start
            fields["timings"] = dict(times)
            record = TrialRecord(**fields)
            art = TrialArtifacts(
                record=record, observation=obs, fingers=self.fingers,
                candidate_contexts=(cands.contexts_world if cands is not None
                                    else np.zeros((0, 6 * len(self.fingers)))),
                candidate_types=cands.grasp_types if cands is not None else np.zeros(0, int),
                acq_values=sel.values if sel is not None else np.full(
                    0 if cands is None else len(cands.grasp_types), np.nan),
                chosen=sel.index if sel is not None else -1,
                plan_path=plan_path, body_points=body_points, result=result)
            return TrialOutcome(record, art)

        # 1. observe
        t0 = time.perf_counter()
        try:
            obs = yield _Request("reset", (object_name,),
                                 {"seed": seeds.env if env_seed is None else env_seed})
            if isinstance(obs, BaseException):
                raise obs
            fields["object"] = obs.object_name
            if obs.own_grasp_type is not None:
                fields["own_grasp_type"] = int(obs.own_grasp_type)
            if obs.object_pose is not None:
                fields["pose"] = tuple(float(v) for v in np.asarray(obs.object_pose).reshape(-1))
        except Exception as exc:  # noqa: BLE001 - one failed trial, not a crashed run
            times["observe"] = time.perf_counter() - t0
            return finish("observe", exc)
        times["observe"] = time.perf_counter() - t0

        # 2. perception
        t0 = time.perf_counter()
        try:
            cands = self._candidates(obs, seeds.perception)
            fields["num_candidates"] = len(cands.grasp_types)
            if len(cands.grasp_types) == 0:
                raise _NoCandidates("Algorithm 1 found no grasp candidate for any grasp type")
        except Exception as exc:  # noqa: BLE001
            times["perception"] = time.perf_counter() - t0
            return finish("perception", exc)
        times["perception"] = time.perf_counter() - t0

        # 3. selection
        t0 = time.perf_counter()
        try:
            sel = self._select(cands, obs, seeds.selection, greedy=greedy)
            i = sel.index
            g = int(cands.grasp_types[i])
            fields.update(
                grasp_type=g, acq_value=float(sel.values[i]),
                acq_values=tuple(float(v) for v in sel.values),
                candidate_types=tuple(int(v) for v in cands.grasp_types),
                pred_mean=sel.pred_mean, pred_std=sel.pred_std,
                context=tuple(float(v) for v in cands.contexts_local[i]),
                context_world=tuple(float(v) for v in cands.contexts_world[i]),
                candidates=_candidate_records(cands, sel),
                collision_cost=float(sel.costs[i]),
                policy_covariances={
                    int(t): tuple(float(v) for v in m.policy.covariance.reshape(-1))
                    for t, m in self.models.items()})
        except Exception as exc:  # noqa: BLE001
            times["selection"] = time.perf_counter() - t0
            return finish("selection", exc)
        times["selection"] = time.perf_counter() - t0

        # 4. execution
        t0 = time.perf_counter()
        model = self.models[g]
        frame = make_frames(torch.as_tensor(cands.contexts_world[i:i + 1]), self.fingers,
                            self.config.perception.frame, obs.points)
        s_local = torch.as_tensor(cands.contexts_local[i], dtype=torch.float64)
        try:
            theta_local, theta_world, clearance = self._draw_theta(
                model, g, s_local, frame, obs, seeds.policy, greedy, sel)
            fields["theta_local"] = tuple(float(v) for v in theta_local)
            fields["theta"] = tuple(float(v) for v in theta_world)
            fields["clearance"] = clearance
            trace = ({"record_trace": True}
                     if self.record_trace and _accepts_record_trace(self.env) else {})
            result = yield _Request("execute", (theta_world, GraspType(g)), trace,
                                    (g, sel.mu_theta_local, s_local, sel.pred_mean))
            if isinstance(result, BaseException):
                raise result
        except JudgeError:
            raise  # nobody left to say yes or no: the run stops, it does not fail trials
        except Exception as exc:  # noqa: BLE001
            times["execution"] = time.perf_counter() - t0
            return finish("execution", exc)
        times["execution"] = time.perf_counter() - t0
        times["physics"] = float(result.timings.get("physics", 0.0)) if result.timings else 0.0
        if self.review_geometry:  # for observers only; outside the timed phases
            from hgrasp_torch.kinematics.trajectory import body_points_along, planned_tool_path

            try:
                plan_path = planned_tool_path(theta_world)
                model = _robot_model(self.env)
                body_points = (None if model is None
                               else body_points_along(model, result.joint_path))
            except Exception:  # noqa: BLE001 - review geometry is optional
                plan_path, body_points = None, None
        fields.update(
            ret=float(result.ret), quality=float(result.quality),
            force_closure=bool(result.force_closure), success=bool(result.success),
            outcome=result.outcome.value, reason=result.reason or "",
            lift_height=float(result.lift_height),
            env_timings={k: float(v) for k, v in (result.timings or {}).items()})

        # 5. update
        if learn:
            t0 = time.perf_counter()
            try:
                self._update(g, s_local, theta_local, result, obs, seeds.update)
            except Exception as exc:  # noqa: BLE001 - the rollout stays a committed trial
                times["update"] = time.perf_counter() - t0
                fields["failed_phase"] = "update"
                note = f"update: {type(exc).__name__}: {_one_line(exc)}"
                fields["reason"] = f"{fields['reason']}; {note}" if fields["reason"] else note
                return finish()
            times["update"] = time.perf_counter() - t0
        return finish()

    # ------------------------------------------------------------------ phases
    def _candidates(self, obs: Observation, seed: int) -> CandidateSet:
        from hgrasp_torch.perception import find_candidates_by_type

        cloud = torch.as_tensor(np.asarray(obs.points, dtype=float))
        normals = None if obs.normals is None else torch.as_tensor(
            np.asarray(obs.normals, dtype=float))
        ds = 6 * len(self.fingers)
        types, ctx_w, resid = [], [], []
        errors = []
        searched = [g for g in self.models
                    if not (self.config.diagnostic.own_type_given
                            and obs.own_grasp_type is not None
                            and int(obs.own_grasp_type) in self.models
                            and g != int(obs.own_grasp_type))]
        found_all: dict[GraspType, GraspCandidates] = {}
        # all grasp types in one search (one batched ICP per stage); when it keeps no
        # candidate, once more as a recovery search (find_candidates_by_type's recover)
        for recover in (False, True):
            try:
                found_all = find_candidates_by_type(
                    cloud, self.database, self.config.perception.num_candidates,
                    [GraspType(g) for g in searched], fingers=self.fingers,
                    generator=torch_generator(seed), normals=normals,
                    camera_position=obs.camera_position,
                    screen_keep=self.config.perception.screen_keep, recover=recover)
            except HGraspError as exc:  # e.g. a cloud too small to search
                errors.append(_one_line(exc))
                break
            if any(len(f.contexts) for f in found_all.values()):
                break
        for g in searched:
            if GraspType(g) not in found_all:
                continue
            found = found_all[GraspType(g)]
            contexts = np.asarray(_np(found.contexts), dtype=float).reshape(-1, ds)
            res = np.asarray(_np(found.residuals), dtype=float).reshape(-1)
            keep = np.all(np.isfinite(contexts), axis=1)
            types.extend([g] * int(keep.sum()))
            ctx_w.append(contexts[keep])
            resid.append(res[keep])
        if not types and errors:
            raise _NoCandidates("; ".join(errors))
        ctx_w_arr = np.concatenate(ctx_w).reshape(-1, ds) if ctx_w else np.zeros((0, ds))
        if len(ctx_w_arr):
            frames = make_frames(torch.as_tensor(ctx_w_arr), self.fingers,
                                 self.config.perception.frame, obs.points)
            ctx_l = _np(local_contexts(frames, torch.as_tensor(ctx_w_arr), obs.points,
                                       self.config.perception.descriptors))
        else:
            frames = None
            ctx_l = np.zeros((0, ds + len(self.config.perception.descriptors)))
        return CandidateSet(np.asarray(types, dtype=int), ctx_w_arr, np.asarray(ctx_l, float),
                            frames, np.concatenate(resid) if resid else np.zeros(0))

    def _select(self, cands: CandidateSet, obs: Observation, seed: int, *,
                greedy: bool) -> _Selection:
        from hgrasp_torch.acquisition import CostPenalizedAcquisition, TabulatedCost, select
        from hgrasp_torch.models import (
            GraspTypeReturnModel,
            UncertainInputModel,
            theta_block_covariance,
        )

        s_local = torch.as_tensor(cands.contexts_local, dtype=torch.float64)
        n, ds = s_local.shape
        mu_theta = torch.zeros(n, THETA_DIM, dtype=torch.float64)
        for g, m in self.models.items():
            mask = torch.as_tensor(cands.grasp_types == g)
            if bool(mask.any()):
                mu = m.policy.mean(s_local[mask])
                mu_theta[mask] = normalise_theta_quaternion(mu)
        mu_z = torch.cat([mu_theta, s_local], dim=1)
        d = mu_z.shape[1]
        spread = self.config.acquisition.variance
        model = GraspTypeReturnModel({
            g: UncertainInputModel(self._gp(g),
                                   theta_block_covariance(m.policy.covariance, d),
                                   variance=spread)
            for g, m in self.models.items()})
        X = torch.cat([torch.as_tensor(cands.grasp_types, dtype=torch.float64).reshape(-1, 1),
                       mu_z], dim=1)
        spec = "mean" if greedy else (self.acquisition if self.acquisition is not None
                                      else self.config.acquisition.name)
        acqf = _build_acquisition(spec, model, self.config, torch_generator(seed))
        cc = self.config.collision
        costs = clearances = np.full(n, np.nan)
        if cc.enabled:
            costs, clearances = self._collision_costs(cands, mu_theta, obs)
            acqf = CostPenalizedAcquisition(acqf, TabulatedCost(X, torch.as_tensor(costs)),
                                            weight=cc.weight)
        elif cc.record:
            try:  # for the run store only: a failure here costs the trial nothing
                costs, clearances = self._collision_costs(cands, mu_theta, obs)
            except Exception:  # noqa: BLE001
                pass
        chosen = select(acqf, X, q=1)
        values = chosen.all_values.detach().reshape(-1).numpy().astype(float)
        idx = int(torch.as_tensor(chosen.indices).reshape(-1)[0])
        means = np.full(n, np.nan)
        parts = np.full((n, 3), np.nan)
        with torch.no_grad():  # every candidate's prediction, for the run store
            for g, m in self.models.items():
                mask = cands.grasp_types == g
                if not mask.any():
                    continue
                pred = self._gp(g).predict_uncertain_parts(
                    mu_z[torch.as_tensor(mask)], theta_block_covariance(m.policy.covariance, d))
                means[mask] = _np(pred.mean)
                parts[mask] = np.stack([_np(pred.expected_variance), _np(pred.variance_of_mean),
                                        _np(pred.variance_of_expectation)], axis=1)
        var = parts[:, 2] if spread == "expectation" else parts[:, 0] + parts[:, 1]
        stds = np.sqrt(np.clip(var, 0.0, None))
        return _Selection(idx, values, float(means[idx]), float(stds[idx]), mu_theta[idx],
                          means, stds, parts, _np(mu_theta), costs, clearances)

    def _collision_costs(self, cands: CandidateSet, mu_theta_local: torch.Tensor,
                         obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """Each candidate's collision cost and clearance (NaN: the factory gives none)."""
        thetas_world = normalise_theta_quaternion(
            torch.as_tensor(_np(cands.frames.theta_to_world(mu_theta_local)))).numpy()
        return self._scene_cost(thetas_world, cands.grasp_types, obs)

    def _scene_cost(self, thetas_world: np.ndarray, grasp_types: np.ndarray,
                    obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        if self._collision_cost is None:
            self._collision_cost = _default_collision_cost(self.env, self.config)
        out = self._collision_cost(thetas_world, grasp_types, obs)
        n = len(grasp_types)
        if isinstance(out, tuple) and len(out) == 2:
            costs, clear = (np.asarray(_np(v), dtype=float).reshape(-1) for v in out)
        else:
            costs, clear = np.asarray(_np(out), dtype=float).reshape(-1), np.full(n, np.nan)
        if costs.shape != (n,) or clear.shape != (n,) or not np.all(np.isfinite(costs)):
            raise InputError(f"the collision cost returned {costs.shape} values (finite: "
                             f"{bool(np.all(np.isfinite(costs)))}); expected {n} finite costs")
        return costs, clear

    def _draw_theta(self, model: TypeModel, g: int, s_local: torch.Tensor,
                    frame: CandidateFrame, obs: Observation, seed: int,
                    greedy: bool, sel: _Selection) -> tuple[torch.Tensor, np.ndarray, float]:
        """The trial's theta (candidate frame and world) and its approach's clearance.

        With ``collision.reject_samples`` a draw whose planned approach would enter the table
        or a box is drawn again from the same generator, up to ``collision.max_draws``.
        """
        cc = self.config.collision
        ref = model.window.batch().thetas[-1, _Q] if len(model.window) else None
        gen = torch_generator(seed)
        draws = 1 if greedy or not cc.reject_samples else cc.max_draws
        for k in range(draws):
            if greedy:
                th = sel.mu_theta_local.reshape(1, -1)
            else:
                th = model.policy.sample(s_local.reshape(1, -1), generator=gen)
            theta_local = normalise_theta_quaternion(th[0], ref)
            theta_world = _np(frame.theta_to_world(theta_local.reshape(1, -1))).reshape(-1)
            theta_world = normalise_theta_quaternion(torch.as_tensor(theta_world)).numpy()
            clearance = float("nan")
            if cc.reject_samples or cc.record:
                try:
                    clearance = float(self._scene_cost(
                        theta_world.reshape(1, -1), np.array([g]), obs)[1][0])
                except Exception:  # noqa: BLE001 - unchecked: the draw is executed as it is
                    pass
            if not (clearance < 0 and k + 1 < draws):
                break
        return theta_local, theta_world, clearance

    def _model_mean_update(self, m: TypeModel, batch: RolloutBatch, upd: PolicyUpdate,
                           k: int, seed: int) -> PolicyUpdate:
        """The window's update with its mean refitted on the return GP's draws.

        ``k`` draws per window context from the current policy, scored by the GP's posterior
        mean, weighted by the same search (weights summing to the window's size) give the
        mean; the covariance stays the window's, so exploration shrinks as in the paper's
        update (draws from the policy itself would keep its spread).
        """
        from hgrasp_torch.policies import model_batch

        def gp_mean(thetas: torch.Tensor, contexts: torch.Tensor) -> torch.Tensor:
            z = torch.cat([thetas, contexts], dim=1)
            return m.gp.posterior(z.unsqueeze(0)).mean.reshape(-1)

        ref = batch.thetas[-1, _Q]
        draws = model_batch(m.policy, batch.contexts, k, gp_mean, torch_generator(seed),
                            transform=lambda th: normalise_theta_quaternion(th, ref))
        mu = self._search.update(m.policy, draws.contexts, draws.thetas, draws.returns,
                                 mass=float(batch.returns.shape[0]))
        if not mu.converged:
            return upd._replace(message=f"{upd.message}; model draws: {mu.message}")
        policy = upd.policy.with_parameters(mu.policy.mean_weights, upd.policy.covariance)
        return upd._replace(
            policy=policy, gaussian_kl=policy.expected_kl(m.policy, batch.contexts),
            message=(f"{upd.message}; mean from {k} model draws per rollout "
                     f"(ESS {mu.effective_sample_size:.0f})"))

    def _update(self, g: int, s_local: torch.Tensor, theta_local: torch.Tensor,
                result: RolloutResult, obs: Observation, seed: int) -> None:
        m = self.models[g]
        self._checkpoints.type_changed(g)
        r = float(result.ret)
        z = torch.cat([theta_local, s_local]).reshape(1, -1)
        m.gp.condition_on(z, torch.tensor([r], dtype=torch.float64))
        m.window.append(s_local, theta_local, r)
        if len(m.window) >= 2:
            batch = m.window.batch()
            upd = self._search.update(m.policy, batch.contexts, batch.thetas, batch.returns)
            k = self.config.policy.model_samples
            if k > 0 and upd.converged:
                upd = self._model_mean_update(m, batch, upd, k, seed)
            m.last_update = upd
            if upd.converged:
                m.policy = upd.policy
        if result.success:
            contacts = visible_contacts(obs, finger_contacts(result), self.database.radius,
                                        self.config.perception.contact_snap)
            if all(f in contacts for f in self.fingers):
                self._checkpoints.database_changed()
                try:
                    self.database.add(GraspType(g), obs.points, contacts,
                                      object_pose=obs.object_pose, object_normals=obs.normals,
                                      camera_position=obs.camera_position)
                except HGraspError:  # e.g. contacts off the observed (partial) cloud
                    pass


def _candidate_records(cands: CandidateSet, sel: _Selection) -> tuple[CandidateRecord, ...]:
    """What the run store keeps of every scored candidate."""
    def tup(x: np.ndarray) -> tuple[float, ...]:
        return tuple(float(v) for v in np.asarray(x, dtype=float).reshape(-1))

    return tuple(
        CandidateRecord(
            grasp_type=int(cands.grasp_types[k]), context=tup(cands.contexts_local[k]),
            context_world=tup(cands.contexts_world[k]), mu_theta=tup(sel.mu_theta_all[k]),
            mean=float(sel.means[k]), std=float(sel.stds[k]),
            var_model=float(sel.variance_parts[k, 0]),
            var_policy=float(sel.variance_parts[k, 1]),
            var_expectation=float(sel.variance_parts[k, 2]), acq_value=float(sel.values[k]),
            cost=float(sel.costs[k]), clearance=float(sel.clearances[k]))
        for k in range(len(cands.grasp_types)))


class _Request(NamedTuple):
    """What a trial asks of its simulator: ``method(*args, **kwargs)``; for the rollout
    also ``(grasp type, mu_theta, s, predicted mean)`` of its selection (a round's
    fantasy)."""

    method: str
    args: tuple[object, ...]
    kwargs: dict[str, object]
    fantasy: tuple[int, torch.Tensor, torch.Tensor, float] | None = None


class _Future(Protocol):
    """A simulator's answer to come (``concurrent.futures.Future``, a Ray object, ...)."""

    def result(self) -> object: ...


class _Done:
    """An answer already computed (a simulator without ``submit``)."""

    def __init__(self, value: object) -> None:
        self.value = value

    def result(self) -> object:
        return self.value


def _submit(env: Environment, request: _Request) -> _Future:
    """Starts ``request`` on ``env``: without waiting where the simulator can (``submit``),
    else at once."""
    submit = getattr(env, "submit", None)
    if callable(submit):
        try:
            return submit(request.method, *request.args, **request.kwargs)
        except Exception as exc:  # noqa: BLE001 - the trial records it
            return _Done(exc)
    try:
        return _Done(getattr(env, request.method)(*request.args, **request.kwargs))
    except Exception as exc:  # noqa: BLE001
        return _Done(exc)


def _gather(futures: Sequence[_Future]) -> list[object]:
    """Each future's value, or the exception it raised."""
    out = []
    for f in futures:
        try:
            out.append(f.result())
        except Exception as exc:  # noqa: BLE001
            out.append(exc)
    return out


class _NoCandidates(HGraspError):
    """No grasp candidate was found (a failed trial, never raised out of run_trial)."""


def _build_acquisition(name: AcquisitionSpec, model: Model, config: LearnConfig,
                       generator: torch.Generator) -> AcquisitionFunction:
    """The configured acquisition with the arguments its class takes.

    ``ucb``: ``beta`` (on the standard deviation, eq. 10); ``epsilon_greedy``: ``epsilon`` and
    the trial's generator; any other name or class (EI, LogEI, PI, a BoTorch class, a user's
    ``AcquisitionFunction`` subclass): ``best_f`` = the largest observed return when the
    class takes it, else ``beta``, else its defaults. A factory is called as
    ``factory(model, config, generator)``.
    """
    from botorch.acquisition import AcquisitionFunction

    from hgrasp_torch.acquisition import make_acquisition

    ac = config.acquisition
    if isinstance(name, type) and issubclass(name, AcquisitionFunction):
        last: Exception | None = None
        for kwargs in ({"best_f": "observed"}, {"beta": ac.beta}, {}):
            try:
                return make_acquisition(name, model, **kwargs)
            except ConfigError as exc:
                last = exc
        raise last  # type: ignore[misc]
    if not isinstance(name, str):
        if not callable(name):
            raise ConfigError(f"acquisition: expected a name, an AcquisitionFunction subclass "
                              f"or a factory (model, config, generator), got {name!r}")
        acqf = name(model, config, generator)
        if not isinstance(acqf, AcquisitionFunction):
            raise ConfigError(f"the acquisition factory returned {type(acqf).__name__}, not a "
                              f"BoTorch AcquisitionFunction")
        return acqf
    key = name.strip().lower()
    if key == "ucb":
        return make_acquisition("ucb", model, beta=ac.beta)
    if key == "epsilon_greedy":
        return make_acquisition("epsilon_greedy", model, epsilon=ac.epsilon, generator=generator)
    for kwargs in ({"best_f": "observed"}, {"beta": ac.beta}, {}):
        try:
            return make_acquisition(name, model, **kwargs)
        except ConfigError as exc:
            last = exc
    raise last


def _make_policy_search(config: LearnConfig) -> REPS | RWR:
    from hgrasp_torch.policies import REPS, RWR

    pc = config.policy
    floor = pc.min_std**2
    if pc.method == "reps":
        return REPS(epsilon=pc.kl_bound, ridge=pc.ridge, covariance_blend=pc.covariance_blend,
                    min_variance=floor, prior_weight=pc.prior_weight)
    return RWR(beta=pc.rwr_temperature, ridge=pc.ridge, covariance_blend=pc.covariance_blend,
               min_variance=floor, prior_weight=pc.prior_weight)


def _default_collision_cost(env: Environment, config: LearnConfig) -> CollisionCostFactory:
    """Eq. 24-25 of each candidate's planned approach against the scene
    (:class:`~hgrasp_torch.kinematics.collision.SceneCollisionCost`): the table, the observed
    cloud and ``Observation.obstacles``, the hand at each grasp type's pre-shape.

    The robot model is the environment's (``env.robot_model``) when it exposes one, else
    the configured description; the pre-shapes come from the environment's grasp recipes
    (``env.recipes``) when it has them, else the hand's rest posture; the approach's start
    height from its rollout settings (``env.config.rollout.start_height``) when it has
    them. Candidates whose joint path cannot be solved (``body="full"``) cost
    ``UNREACHABLE_COST`` (finite, so that a scene where nothing is reachable still selects).
    """
    from hgrasp_torch.kinematics import DEFAULT_ROBOT, RobotModel
    from hgrasp_torch.kinematics.collision import SceneCollisionCost

    cc = config.collision
    model = _robot_model(env)
    if model is None:
        model = RobotModel(config.env.robot or DEFAULT_ROBOT)
    rollout = getattr(getattr(env, "config", None), "rollout", None)
    start = float(getattr(rollout, "start_height", 0.12))
    fn = SceneCollisionCost(model, cc.margin, against=tuple(cc.against),
                            table_height=cc.table_height,
                            body="full" if cc.body == "full" else "hand",
                            start_height=start, reduction=cc.reduction,
                            unreachable_cost=UNREACHABLE_COST)
    recipes = getattr(env, "recipes", None) or {}
    shapes = {int(g): torch.as_tensor(np.asarray(r.preshape, dtype=float), dtype=model.dtype)
              for g, r in recipes.items()}

    def cost(thetas_world: np.ndarray, grasp_types: np.ndarray,
             obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        types = np.asarray(grasp_types, dtype=int).reshape(-1)
        q_hand = None
        if shapes:
            q_hand = torch.stack([shapes.get(int(g), model.hand_rest) for g in types])
        normals = obs.normals
        cloud = obs.points if normals is not None else None
        with torch.no_grad():
            out = fn(torch.as_tensor(thetas_world, dtype=torch.float64), q_hand=q_hand,
                     cloud=None if cloud is None else torch.as_tensor(cloud),
                     normals=None if normals is None else torch.as_tensor(normals),
                     boxes=torch.as_tensor(np.asarray(obs.obstacles, dtype=float)))
        return out.cost.numpy(), out.clearance.numpy()

    return cost


#: Collision cost of a candidate whose approach cannot be planned (returns are O(1)).
UNREACHABLE_COST = 10.0


def _robot_model(env: Environment) -> RobotModel | None:
    """The environment's kinematic model (``robot_model`` or ``model``), if it has one."""
    from hgrasp_torch.kinematics import RobotModel

    for name in ("robot_model", "model"):
        m = getattr(env, name, None)
        if isinstance(m, RobotModel):
            return m
    return None


def _accepts_record_trace(env: Environment) -> bool:
    import inspect

    try:
        return "record_trace" in inspect.signature(env.execute).parameters
    except (TypeError, ValueError):
        return False


def gp_input_bounds(config: LearnConfig, d: int) -> torch.Tensor | None:
    """Fixed normalisation bounds of the GP input ``z = [theta, s]`` (``2 x d``), or None.

    With ``gp.input_scale = "physical"`` each dimension's width is its physical scale:
    ``gp.position_scale`` for the grasp and via positions of theta, each finger's contact
    centre in s, ``gp.descriptor_scale`` for the cloud descriptors that end s
    (``perception.descriptors``), ``gp.direction_scale`` for the quaternion of theta and
    each finger's normal (eq. 9, 26). The lower bound is 0: the SE kernel depends on
    differences only.
    """
    if config.gp.input_scale != "physical":
        return None
    pos, dirs = config.gp.position_scale, config.gp.direction_scale
    extra = len(config.perception.descriptors)
    widths = [pos] * 6 + [dirs] * 4  # theta = [x_grasp, x_via, q_grasp]
    while len(widths) < d - extra:  # s = [x_center^f, n_center^f] per finger
        widths += [pos] * 3 + [dirs] * 3
    widths = widths[:max(d - extra, 0)] + [config.gp.descriptor_scale] * extra
    w = torch.tensor(widths[:d], dtype=torch.float64)
    return torch.stack([torch.zeros(d, dtype=torch.float64), w])


def _interleave(lists: Sequence[Sequence[Example]]) -> list[Example]:
    """The first item of every list, then the second, ...: any suffix of the result (what
    a bounded window keeps) draws from all the lists."""
    rounds = max((len(x) for x in lists), default=0)
    return [x[i] for i in range(rounds) for x in lists if i < len(x)]


def _t(x: ArrayLike | torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(np.asarray(_np(x), dtype=float), dtype=torch.float64).reshape(-1)


def _np(x: ArrayLike | torch.Tensor) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:500] or type(exc).__name__

