"""Configuration of a learning run: a frozen dataclass tree, loaded from YAML, validated.

A run is described by one :class:`LearnConfig`. It is read from a YAML file whose nesting
mirrors the dataclass tree (``policy.method``, ``acquisition.beta``, ...), then command-line
overrides of the form ``key.path=value`` are applied (values are parsed as YAML scalars,
so ``trials=40``, ``collision.enabled=true``, ``env.objects=[a.urdf, b.urdf]`` work).
Everything is validated on load: an unknown key, a value of the wrong type or a value out
of range raises :class:`~hgrasp_torch.exceptions.ConfigError` naming the key, what was
expected and what came.

Example::

    cfg = load_config("experiments/fig4_reps_ucb.yaml", ["trials=40", "seed=3"])
    cfg.policy.method        # "reps"
    dump_config(cfg)         # YAML text that load_config() reads back to an equal config

The tree (defaults are the paper's where it gives them, Section 4.1; where the paper is
silent or a choice departs from it, EXPERIMENTS.md has the measurement behind the default):

- ``seed``, ``trials`` (400), ``name``
- ``policy``: lower-level policy search (``method``: reps | rwr, ``kl_bound`` 0.3,
  ``window`` K of last rollouts per grasp type, RWR temperature, ridge, blending, features)
- ``acquisition``: upper-level objective (``name``: ucb | epsilon_greedy | ei | logei | pi |
  any BoTorch analytic class name; ``beta`` for UCB; ``epsilon`` 0.05 for epsilon-greedy)
- ``collision``: CHOMP collision cost against the table, the observed object and boxes
  (eq. 23-25): ``enabled``, ``weight``, ``margin``, ``against``, ``record``, ``reject_samples``
- ``perception``: Algorithm 1 (``num_candidates`` per grasp type, ``fingers``)
- ``gp``: return model options (``ard``, ``mean``, ``input_scale``)
- ``env``: simulator (``objects``: training | unseen | unseen_wide | list of URDF/mesh paths;
  ``obstacles``; ``robot``; ``gui``; ``time_step``)
- ``demos``: demonstrations per grasp type (12)
- ``record``: Rerun recording and traces
- ``eval``: evaluation of a learned policy (object set, poses per object)
- ``diagnostic``: modes that tell the learner more than it may know (``own_type_given``)
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from hgrasp_torch.exceptions import ConfigError

__all__ = [
    "PolicyConfig",
    "AcquisitionConfig",
    "CollisionConfig",
    "PerceptionConfig",
    "GPConfig",
    "EnvConfig",
    "DemoConfig",
    "RecordConfig",
    "EvalConfig",
    "DiagnosticConfig",
    "ParallelConfig",
    "EvaluatorConfig",
    "LearnConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "apply_overrides",
    "config_differences",
    "inert_settings",
    "ACQUISITION_ALIASES",
]

#: Short acquisition names accepted besides BoTorch analytic class names.
ACQUISITION_ALIASES: tuple[str, ...] = ("ucb", "epsilon_greedy", "ei", "logei", "pi")


def _range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False) -> dict[str, Any]:
    return {"range": (lo, hi, lo_open, hi_open)}


def _choices(*values: str) -> dict[str, Any]:
    return {"choices": values}


@dataclass(frozen=True)
class PolicyConfig:
    """Lower-level policy search (Section 3.4).

    Attributes:
        method: ``"reps"`` (episodic contextual REPS, KL-bounded) or ``"rwr"``.
        kl_bound: REPS KL bound epsilon (0.3 in Osa's code).
        window: K, the number of most recent rollouts of a grasp type each update sees.
        rwr_temperature: RWR weight scale: ``exp(t (R - R_max) / (R_max - R_min))``.
        ridge: ridge of the weighted maximum-likelihood mean update.
        covariance_blend: share of the old covariance kept in each update (0.5 in Osa's
            code).
        num_features: M, the number of squared-exponential feature centres (eq. 22);
            capped by the number of demonstrations.
        feature_bandwidth: bandwidth scale of the SE features relative to the contexts'
            spread per dimension.
        init_std: floor on the standard deviation of the demonstration-initialised policy
            on the six position dimensions of theta (m): its initial exploration noise
            (12 demonstrations nearly determine the mean, so the floor *is* the noise).
        init_std_rotation: the same for the four quaternion components (unitless; 0.02 is
            about 2.3 degrees).
        min_std: floor on the standard deviation kept by every policy update (all theta
            dimensions), so that exploration never collapses to zero.
        prior_weight: weight of the previous policy in each update's mean fit: the weighted
            ML regression is pulled towards the old mean weights with this ridge (sample
            weights have mean 1), so the mean function changes where the window's rollouts
            are and keeps what it knew elsewhere. 0: each update refits the mean from the
            window alone (Osa's code). The default 5 is EXPERIMENTS.md's measured choice.
        trend: ``"descriptors"`` (default): the mean also has a linear trend in the
            context's shape descriptors (``perception.descriptors``, e.g. the object's
            height; no trend when there are none), fitted before the squared-exponential
            corrections, so that for an object unlike the training ones the policy follows
            the trend (a grasp height that moves with the object's top) instead of falling
            back to one theta for every object. ``"none"``: eq. 22's squared-exponential
            features and a bias alone. EXPERIMENTS.md (Table 1) has the paired measurement.
        model_samples: draws per window rollout with which each update refits the policy's
            mean on the grasp type's return GP (model-based REPS / RWR): ``model_samples x
            window`` draws from the current policy at the window's contexts, scored by the
            GP's posterior mean at ``[theta, s]`` and weighted by the same search, with
            weights summing to the window's size (``prior_weight`` keeps its strength). The
            GP holds every rollout of the type, so the mean follows a smooth estimate of how
            the return changes with theta, where the window's successes and failures are a
            few noisy outcomes. The covariance is the window's update, as in the paper (the
            draws come from the policy itself and would keep its spread). 0: the window
            alone (the paper's update), the default: on the training objects 10 draws did
            worse (EXPERIMENTS.md, "Tried and not kept").
    """

    method: str = field(default="reps", metadata=_choices("reps", "rwr"))
    kl_bound: float = field(default=0.3, metadata=_range(0.0, None, lo_open=True))
    window: int = field(default=40, metadata=_range(2, None))
    rwr_temperature: float = field(default=10.0, metadata=_range(0.0, None, lo_open=True))
    ridge: float = field(default=1e-3, metadata=_range(0.0, None))
    covariance_blend: float = field(default=0.5, metadata=_range(0.0, 1.0))
    num_features: int = field(default=12, metadata=_range(1, None))
    feature_bandwidth: float = field(default=1.0, metadata=_range(0.0, None, lo_open=True))
    init_std: float = field(default=0.01, metadata=_range(0.0, None, lo_open=True))
    init_std_rotation: float = field(default=0.02, metadata=_range(0.0, None, lo_open=True))
    min_std: float = field(default=0.001, metadata=_range(0.0, None))
    prior_weight: float = field(default=5.0, metadata=_range(0.0, None))
    trend: str = field(default="descriptors", metadata=_choices("none", "descriptors"))
    model_samples: int = field(default=0, metadata=_range(0, None))


@dataclass(frozen=True)
class AcquisitionConfig:
    """Upper-level objective (eq. 10, 23).

    Attributes:
        name: ``ucb`` | ``epsilon_greedy`` | ``ei`` | ``logei`` | ``pi`` | the name of any
            BoTorch analytic acquisition class (e.g. ``ProbabilityOfImprovement``).
        beta: UCB exploration weight (U = mean + beta * std). The paper gives no value;
            0.5 chose the object's own grasp type more often than 1 (EXPERIMENTS.md).
        epsilon: exploration probability of epsilon-greedy (0.05 in the paper).
        variance: the spread the acquisition sees (``std`` of UCB): ``"return"``, the
            moment-matched variance of the return under the policy's theta (eq. 17), or
            ``"expectation"``, the GP's uncertainty about the candidate's expected return
            (see :class:`hgrasp_torch.models.UncertainInputModel`).
    """

    name: str = "ucb"
    beta: float = field(default=0.5, metadata=_range(0.0, None))
    epsilon: float = field(default=0.05, metadata=_range(0.0, 1.0))
    variance: str = field(default="return", metadata=_choices("return", "expectation"))


@dataclass(frozen=True)
class CollisionConfig:
    """The CHOMP collision cost of eq. 23-25 against the scene, and the approach's clearance.

    Every candidate's approach (the mean theta of its grasp type's policy, planned as the
    rollout plans it, the hand at the type's pre-shape) is scored against the table, the
    observed object (its point cloud) and any known boxes
    (:class:`~hgrasp_torch.kinematics.collision.SceneCollisionCost`). The run store keeps
    each candidate's cost and its clearance from the table and boxes (``record``), whether
    or not the selection uses them.

    Attributes:
        enabled: subtract ``weight * c_obs`` from the acquisition (eq. 23).
        weight: multiplier of c_obs in ``U_col = U - weight * c_obs``. Eq. 24 integrates the
            local cost along each body point's path, in m^2 summed over body points: a
            medium wrap whose little-finger metacarpal grazes the table costs about 7e-5
            at the default margin, one that clears it by 5 mm or more 0. The default weight
            makes such a graze cost about 0.7, a third of the type's typical return.
        margin: epsilon of eq. 25 (m): body points nearer than this start to cost.
        against: what counts as an obstacle: ``table``, ``object`` (the observed cloud),
            ``boxes`` (``Observation.obstacles``).
        table_height: the table top's height in the world frame (m).
        body: ``"hand"`` (the hand's body points carried rigidly along the task path: no
            IK; exact while the arm tracks the path), ``"full"`` (the arm's too, along the
            solved joint path: ~5 ms a candidate), ``"auto"`` (``hand``).
        reduction: eq. 24's integral over the body points: their ``"sum"`` or ``"mean"``.
        record: compute and store every candidate's cost and clearance even when the
            selection does not use them (a few milliseconds a trial; what a run without
            the cost is compared on).
        reject_samples: redraw the lower-level policy's sampled theta (up to
            ``max_draws`` draws in all) while its planned approach would enter the table
            or a box (clearance < 0); the last draw is executed if none clears. Beyond the
            paper, which executes every sample (``false``); on by default because a lower
            level that drives the hand into the table on purpose is not one to run on a
            robot, and because it learns as well or better (EXPERIMENTS.md).
        max_draws: draws per trial when ``reject_samples`` is on.
    """

    enabled: bool = False
    weight: float = field(default=1.0e4, metadata=_range(0.0, None))
    margin: float = field(default=0.005, metadata=_range(0.0, None, lo_open=True))
    against: tuple[str, ...] = ("table", "object", "boxes")
    table_height: float = 0.0
    body: str = field(default="auto", metadata=_choices("auto", "full", "hand"))
    reduction: str = field(default="sum", metadata=_choices("mean", "sum"))
    record: bool = True
    reject_samples: bool = True
    max_draws: int = field(default=8, metadata=_range(1, None))


@dataclass(frozen=True)
class PerceptionConfig:
    """Grasp-location search (Algorithm 1).

    Attributes:
        num_candidates: N, candidates searched per grasp type each trial.
        fingers: fingers whose contact centre and normal make the context s (eq. 9).
        frame: ``"object"`` (default: world axes, origin under the observed cloud's
            centroid), ``"translation"`` (world axes, origin under the candidate's contact
            centroid) or ``"yaw"`` (also rotated to thumb -> index); see
            :func:`hgrasp_torch.perception.frames.make_frames`.
        patch_radius: object points within this distance of a finger's contacts form its
            contact patch in the database (m).
        contact_snap: a contact the camera did not see (no observed point within
            ``patch_radius``) is moved to its nearest observed point if that is within this
            distance (m), else dropped (0: drop every unseen contact).
        max_patches_per_type: cap on the contact database's patches per grasp type (the
            least supported go first); the search's cost grows with it.
        screen_keep: Algorithm 1 screens every (patch, yaw) hypothesis with a short ICP on a
            16-point subsample and fits only each subset's ``screen_keep`` best; 0 fits
            every hypothesis (slower: see the README).
        descriptors: shape descriptors of the observed cloud appended to every context s
            after the fingers' contact features (names from
            :data:`hgrasp_torch.perception.descriptors.DESCRIPTORS`: ``height``, ``width``).
            The contact features say where the fingers touch, not what they touch; see
            :mod:`hgrasp_torch.perception.descriptors`. Default ``("height",)``, the
            cloud's top above the table (EXPERIMENTS.md); empty: s is eq. 9's alone.
    """

    num_candidates: int = field(default=5, metadata=_range(1, None))
    fingers: tuple[str, ...] = ("thumb", "index")
    frame: str = field(default="object", metadata=_choices("translation", "yaw", "object"))
    patch_radius: float = field(default=0.012, metadata=_range(0.0, None, lo_open=True))
    contact_snap: float = field(default=0.04, metadata=_range(0.0, None))
    max_patches_per_type: int = field(default=32, metadata=_range(1, None))
    screen_keep: int = field(default=3, metadata=_range(0, None))
    descriptors: tuple[str, ...] = ("height",)


@dataclass(frozen=True)
class GPConfig:
    """Return model per grasp type (eq. 11-13).

    Attributes:
        ard: one lengthscale per input dimension instead of the paper's single bandwidth.
        mean: prior mean: ``"constant"`` (learned, on standardised returns) or ``"zero"``
            (zero in raw return units, as eq. 13: away from its data a grasp type is
            predicted to fail).
        input_scale: how ``z = [theta, s]`` is scaled before the kernel: ``"data"``, to the
            unit cube of the training data (recomputed on every refit: a dimension that
            varies little, such as a quaternion component under small exploration noise,
            is stretched as much as one that separates objects); or ``"physical"``, by fixed
            scales: ``position_scale`` metres for every position (grasp and via point,
            contact centres) and ``direction_scale`` for every unit-vector component
            (quaternion, contact normals), so a lengthscale of 1 means that much change.
        position_scale: metres per unit of a position coordinate (``"physical"``).
        direction_scale: unit-vector change per unit of a quaternion or normal component
            (``"physical"``).
        descriptor_scale: metres per unit of a cloud descriptor at the end of s
            (``perception.descriptors``, ``"physical"``). Coarser than ``position_scale``:
            objects of one grasp type differ in size by a few centimetres (EXPERIMENTS.md).
        inducing_points: above twice this many points in a grasp type's GP, its decisions
            use the sparse predictive on this many inducing inputs (``ReturnGPConfig``); 0:
            always the exact GP.
    """

    ard: bool = False
    mean: str = field(default="zero", metadata=_choices("constant", "zero"))
    input_scale: str = field(default="physical", metadata=_choices("data", "physical"))
    position_scale: float = field(default=0.01, metadata=_range(0.0, None, lo_open=True))
    direction_scale: float = field(default=0.1, metadata=_range(0.0, None, lo_open=True))
    descriptor_scale: float = field(default=0.02, metadata=_range(0.0, None, lo_open=True))
    inducing_points: int = field(default=0, metadata=_range(0, None))


@dataclass(frozen=True)
class EnvConfig:
    """The simulated environment.

    Attributes:
        objects: ``"training"`` (the six objects of Fig. 3), ``"unseen"`` (the ten of
            Table 1), ``"unseen_wide"`` (the wider unseen set), or a list of URDF / mesh
            paths.
        obstacles: place obstacles near the object (the Fig. 5 experiment).
        num_obstacles: how many boxes when ``obstacles`` is on.
        robot: robot description name or path (empty: the simulator's default).
        gui: open PyBullet's GUI instead of DIRECT mode.
        time_step: physics step (s); 0 uses the simulator's default.
    """

    objects: str | tuple[str, ...] = "training"
    obstacles: bool = False
    num_obstacles: int = field(default=2, metadata=_range(1, None))
    robot: str = ""
    gui: bool = False
    time_step: float = field(default=0.0, metadata=_range(0.0, None))


@dataclass(frozen=True)
class DemoConfig:
    """Demonstrations that initialise policies, GPs and the contact database.

    Attributes:
        per_type: demonstrations per grasp type (12 in the paper).
        successful_only: use only demonstrations that succeeded for the policies.
        candidates: Algorithm 1 candidates searched on each demonstration's own cloud with
            the demonstrations' contact database. Each candidate of the demonstrated type is
            one more example of that demonstration: the same world-frame theta, expressed in
            the candidate's frame, with the candidate's context and the demonstration's
            return. The policies, GPs and windows then start from the contexts that
            perception produces in trials, not only from the contexts of the contacts the
            demonstration made (which Algorithm 1 does not reproduce: on a sphere a patch
            fits anywhere). 0: only the contacts' contexts. Default 10 (EXPERIMENTS.md).
    """

    per_type: int = field(default=12, metadata=_range(2, None))
    successful_only: bool = True
    candidates: int = field(default=10, metadata=_range(0, None))


@dataclass(frozen=True)
class RecordConfig:
    """What a run records besides the trial database.

    Attributes:
        rerun: write the Rerun recording ``RUN/run.rrd``.
        trace: ask the environment for link traces (robot animation in Rerun).
        trace_stride: keep every n-th trace sample in the recording (the simulator samples
            its trace at 30 Hz).
        segment_trials: trials per Rerun recording segment (``RUN/run.K.rrd``); a process
            closes its segment and starts the next after this many (Rerun's file sink keeps
            an index of every chunk in memory until the file is closed, about 0.2 MB a
            trial). Review only: the trials do not depend on it.
        checkpoint_every: the learner continues from a checkpoint (its state written to
            ``RUN/checkpoints`` and the live objects rebuilt from it) after every n-th
            trial; a resumed run replays the committed trials since its last checkpoint
            (checked against their rows). 1: every trial (resuming replays nothing; costs
            ~40 ms a trial). Part of the arithmetic (a rebuilt GP can differ from a live one
            in the last bits), so part of the configuration.
    """

    rerun: bool = True
    trace: bool = True
    trace_stride: int = field(default=1, metadata=_range(1, None))
    segment_trials: int = field(default=500, metadata=_range(1, None))
    checkpoint_every: int = field(default=10, metadata=_range(1, None))


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of a learned policy (Table 1).

    Attributes:
        objects: object set or paths, as :attr:`EnvConfig.objects`.
        poses: poses (position, yaw) per object.
    """

    objects: str | tuple[str, ...] = "unseen"
    poses: int = field(default=5, metadata=_range(1, None))


@dataclass(frozen=True)
class DiagnosticConfig:
    """Diagnostic modes that change what the learner is told (all off in real runs).

    Attributes:
        own_type_given: the upper level is told the object's own grasp type (the one the
            environment says the object was designed for) and chooses only among that
            type's candidates. This measures the lower level apart from the grasp-type
            selection; it is not learning the selection. Objects without an own type are
            handled as usual.
    """

    own_type_given: bool = False


@dataclass(frozen=True)
class EvaluatorConfig:
    """Who says what a rollout returned.

    Attributes:
        judge: ``physics``: the simulator's return (eq. 27: the grasp's quality and force
            closure; the success test of the rollout). ``sim``: a simulated person's yes / no
            (:class:`~hgrasp_torch.sim.judges.SimulatedJudge`: lifted, held firmly, not
            sliding in the hand). ``human``: a person's yes / no on the terminal for each
            grasp, shown as a picture (:class:`~hgrasp_torch.sim.judges.InteractiveJudge`;
            a run without a terminal stops at its start). With a judge the return is
            ``success_return`` on yes and 0 on no, as in the paper's refinement on the
            deformable object (Sec. 4.3).
        success_return: the return of a grasp judged successful.
    """

    judge: str = field(default="physics", metadata=_choices("physics", "sim", "human"))
    success_return: float = field(default=1.0, metadata=_range(0.0, None, lo_open=True))


@dataclass(frozen=True)
class ParallelConfig:
    """Trials run in rounds of several rollouts at once, each on its own simulator.

    Attributes:
        trials: rollouts a round (``q``). 1 runs Algorithm 2 as the paper does, one trial
            after another. With ``q > 1`` each round selects ``q`` (location, type) pairs,
            each selection with the GPs conditioned on the round's earlier ones at their
            predicted mean (a Kriging believer), runs the ``q`` rollouts in parallel and
            then updates the learner with each result in order. Rounds never cross the
            checkpoint grid (``record.checkpoint_every``), so a resumed run makes the same
            rounds. The trials differ from a ``q = 1`` run's from the first round on.
        backend: where the simulators run: ``process`` (local worker processes) or ``ray``
            (Ray actors, on the local Ray instance or the cluster ``ray.init`` finds). Both
            make the same trials.
    """

    trials: int = field(default=1, metadata=_range(1, None))
    backend: str = field(default="process", metadata=_choices("process", "ray"))


@dataclass(frozen=True)
class LearnConfig:
    """The whole configuration of a learning run.

    Attributes:
        name: a label for reports.
        seed: the one seed of the run (torch, numpy, PyBullet; each trial derives its own
            generators from ``(seed, trial)``).
        trials: number of learning trials.
        threads: torch intra-op threads, and BLAS and OpenMP threads, in the learner's
            process (1 is fastest on its small kernels; multi-threaded OpenBLAS made a GP
            refit 2.5x slower).
    """

    name: str = "run"
    seed: int = field(default=0, metadata=_range(0, 2**63 - 1))
    trials: int = field(default=400, metadata=_range(0, None))
    threads: int = field(default=1, metadata=_range(1, None))
    policy: PolicyConfig = PolicyConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    collision: CollisionConfig = CollisionConfig()
    perception: PerceptionConfig = PerceptionConfig()
    gp: GPConfig = GPConfig()
    env: EnvConfig = EnvConfig()
    demos: DemoConfig = DemoConfig()
    record: RecordConfig = RecordConfig()
    eval: EvalConfig = EvalConfig()
    diagnostic: DiagnosticConfig = DiagnosticConfig()
    parallel: ParallelConfig = ParallelConfig()
    evaluator: EvaluatorConfig = EvaluatorConfig()


# ----------------------------------------------------------------------------- validation


def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "null"
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        return f"a list of {_type_name(typing.get_args(tp)[0])}"
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Checks ``value`` against the annotation ``tp``; returns it in canonical form."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        # Try the scalar options before the sequence ones so "training" stays a string.
        for option in typing.get_args(tp):
            try:
                return _coerce(key, value, option)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(
            f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})"
        )
    if origin is tuple:
        (inner, *_rest) = typing.get_args(tp)
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise ConfigError(
                f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})"
            )
        return tuple(_coerce(f"{key}[{i}]", v, inner) for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            out = float(value)
            if not math.isfinite(out):
                raise ConfigError(f"{key}: expected a finite number, got {value!r}")
            return out
    elif tp is str:
        if isinstance(value, str):
            return value
    elif dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return _from_mapping(tp, value, prefix=key + ".")
    else:  # pragma: no cover - only the types above are used in the tree
        raise ConfigError(f"{key}: unsupported annotation {tp!r}")
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def _check_metadata(key: str, value: Any, metadata: Mapping[str, Any]) -> None:
    if "choices" in metadata and value not in metadata["choices"]:
        raise ConfigError(
            f"{key}: expected one of {list(metadata['choices'])}, got {value!r}"
        )
    if "range" in metadata:
        lo, hi, lo_open, hi_open = metadata["range"]
        bad = (
            (lo is not None and (value < lo or (lo_open and value == lo)))
            or (hi is not None and (value > hi or (hi_open and value == hi)))
        )
        if bad:
            left = "(" if lo_open else "["
            right = ")" if hi_open else "]"
            lo_s = "-inf" if lo is None else f"{lo:g}"
            hi_s = "inf" if hi is None else f"{hi:g}"
            raise ConfigError(
                f"{key}: expected a value in {left}{lo_s}, {hi_s}{right}, got {value!r}")


def _from_mapping(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {type(data).__name__}"
        )
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(
            f"unknown configuration key {prefix}{unknown[0]!s}; expected one of "
            f"{sorted(prefix + k for k in fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        key = prefix + name
        coerced = _coerce(key, value, hints[name])
        _check_metadata(key, coerced, fields[name].metadata)
        kwargs[name] = coerced
    return cls(**kwargs)


def _check_acquisition(cfg: LearnConfig) -> None:
    name = cfg.acquisition.name
    if name.lower() in ACQUISITION_ALIASES:
        return
    try:
        import botorch.acquisition.analytic as analytic
        from botorch.acquisition.analytic import AnalyticAcquisitionFunction
    except ImportError:  # pragma: no cover - botorch is a hard dependency
        return
    obj = getattr(analytic, name, None)
    if not (isinstance(obj, type) and issubclass(obj, AnalyticAcquisitionFunction)):
        raise ConfigError(
            f"acquisition.name: expected one of {list(ACQUISITION_ALIASES)} or a BoTorch "
            f"analytic acquisition class name (e.g. ExpectedImprovement), got {name!r}"
        )


def _check_fingers(cfg: LearnConfig) -> None:
    from hgrasp_torch.environment import FINGERS

    fingers = cfg.perception.fingers
    if len(fingers) < 1:
        raise ConfigError("perception.fingers: expected at least one finger name, got []")
    for f in fingers:
        if f not in FINGERS:
            raise ConfigError(f"perception.fingers: expected names from {list(FINGERS)}, got {f!r}")
    if len(set(fingers)) != len(fingers):
        raise ConfigError(f"perception.fingers: finger names must be distinct, got {list(fingers)}")


def _check_descriptors(cfg: LearnConfig) -> None:
    from hgrasp_torch.perception.descriptors import DESCRIPTORS

    names = cfg.perception.descriptors
    for n in names:
        if n not in DESCRIPTORS:
            raise ConfigError(f"perception.descriptors: expected names from "
                              f"{sorted(DESCRIPTORS)}, got {n!r}")
    if len(set(names)) != len(names):
        raise ConfigError(f"perception.descriptors: names must be distinct, got {list(names)}")


def _check_collision(cfg: LearnConfig) -> None:
    from hgrasp_torch.kinematics.collision import SCENE_OBSTACLES

    names = cfg.collision.against
    if not names or any(n not in SCENE_OBSTACLES for n in names):
        raise ConfigError(f"collision.against: expected one or more of {list(SCENE_OBSTACLES)}, "
                          f"got {list(names)}")


def config_from_dict(data: Mapping[str, Any] | None) -> LearnConfig:
    """Builds and validates a :class:`LearnConfig` from a nested mapping.

    Raises:
        ConfigError: an unknown key, a wrong type or an out-of-range value (the message
            names the key).
    """
    cfg = _from_mapping(LearnConfig, data or {})
    _check_acquisition(cfg)
    _check_fingers(cfg)
    _check_descriptors(cfg)
    _check_collision(cfg)
    return cfg


#: Keys whose default changed after runs were stored without them: a stored configuration
#: that lacks one ran with the value given here, not with today's default.
_STORED_BEFORE: dict[tuple[str, str], Any] = {("policy", "trend"): "none"}


def stored_mapping(yaml_text: str | None) -> dict[str, Any]:
    """A run store's configuration YAML as a mapping, with every key added since it was
    written (:data:`_STORED_BEFORE`) set to what the run that wrote it did."""
    data = yaml.safe_load(yaml_text or "") or {}
    if not isinstance(data, dict):
        raise ConfigError(f"a stored configuration must be a mapping, got {type(data).__name__}")
    for (section, key), value in _STORED_BEFORE.items():
        part = data.setdefault(section, {})
        if isinstance(part, dict):
            part.setdefault(key, value)
    return data


def config_from_store(yaml_text: str | None) -> LearnConfig:
    """The configuration of a stored run (:func:`stored_mapping`, validated)."""
    return config_from_dict(stored_mapping(yaml_text))


def config_to_dict(cfg: LearnConfig) -> dict[str, Any]:
    """The nested plain-Python form of ``cfg`` (tuples become lists), YAML-ready."""

    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, tuple):
            return [conv(v) for v in x]
        return x

    return conv(cfg)


def dump_config(cfg: LearnConfig) -> str:
    """YAML text of ``cfg`` that :func:`load_config` reads back to an equal config."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def inert_settings(cfg: LearnConfig) -> frozenset[str]:
    """The keys that change no trial of a run with this configuration.

    ``collision.record`` only adds readings to the store; with the cost off
    (``collision.enabled: false``), its weight, margin and integral's reduction do nothing,
    and unless samples are also checked against the table (``collision.reject_samples``:
    the clearance) neither do its obstacles, table and body; ``collision.max_draws`` counts
    only with ``reject_samples``. ``parallel.backend`` says only where the rollouts run, and
    ``evaluator.success_return`` counts only with a judge.
    """
    c = cfg.collision
    out = {"collision.record", "parallel.backend"}
    if cfg.evaluator.judge == "physics":
        out.add("evaluator.success_return")
    if not c.enabled:
        out |= {"collision.weight", "collision.reduction", "collision.margin"}
        if not c.reject_samples:
            out |= {"collision.against", "collision.table_height", "collision.body"}
    if not c.reject_samples:
        out.add("collision.max_draws")
    return frozenset(out)


def config_differences(a: LearnConfig, b: LearnConfig,
                       ignore: Sequence[str] = ("name", "seed", "trials"), *,
                       effective: bool = False) -> dict[str, tuple[Any, Any]]:
    """The keys in which two configurations differ: ``{"policy.method": ("reps", "rwr")}``.

    Keys are dotted paths of the YAML form; those in ``ignore`` (a key or a section's
    prefix, e.g. ``"record"``) are left out, and with ``effective`` also those inert in
    either configuration (:func:`inert_settings`: a run without the collision cost does
    not care for its weight), so that runs made before a default changed still compare.
    """

    def flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            key = prefix + k
            if isinstance(v, Mapping):
                out.update(flat(v, key + "."))
            else:
                out[key] = v
        return out

    fa, fb = flat(config_to_dict(a)), flat(config_to_dict(b))
    skip = tuple(ignore)
    inert = (inert_settings(a) | inert_settings(b)) if effective else frozenset()
    return {k: (fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb))
            if fa.get(k) != fb.get(k) and k not in inert
            and not any(k == i or k.startswith(i + ".") for i in skip)}


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key.path=value (e.g. policy.method=rwr)")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r}: expected key.path=value (e.g. policy.method=rwr)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {text!r}: value is not valid YAML ({exc.problem})") from None
    return key.split("."), value


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Applies ``key.path=value`` overrides to a nested mapping (a copy is returned)."""
    out: dict[str, Any] = _deepcopy(data)
    for text in overrides:
        parts, value = _parse_override(text)
        node = out
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = {}
                node[part] = child
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return out


def _deepcopy(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deepcopy(v) if isinstance(v, Mapping) else v for k, v in data.items()}


def load_config(
    path: str | pathlib.Path | None = None, overrides: Sequence[str] = ()
) -> LearnConfig:
    """Reads a YAML configuration (or the defaults when ``path`` is None) and overrides.

    Args:
        path: YAML file whose nesting mirrors :class:`LearnConfig`; ``None``: defaults.
        overrides: ``key.path=value`` strings applied after the file.

    Raises:
        ConfigError: unreadable file, invalid YAML, unknown keys, wrong types or ranges.
    """
    data: Any = {}
    if path is not None:
        p = pathlib.Path(path)
        if not p.is_file():
            raise ConfigError(f"configuration file {str(p)!r} does not exist or is not a file")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"configuration file {str(p)!r} is not valid YAML{where}") from None
        except OSError as exc:
            raise ConfigError(
                f"configuration file {str(p)!r} cannot be read: {exc.strerror}") from None
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"configuration file {str(p)!r}: expected a mapping at the top level, got "
                f"{type(data).__name__}"
            )
    return config_from_dict(apply_overrides(data, overrides))
