"""A learning run end to end: store, environment, demonstrations, trials, summary.

:func:`run_learning` is what ``hgrasp learn`` does. A new run creates ``RUN/`` (see
:mod:`hgrasp_torch.learning.store`), builds the environment from ``config.env``, asks it for
scripted demonstrations (``config.demos.per_type`` per grasp type), initialises the learner
from them, checkpoints that state as ``init.pt``, then runs trials ``0 .. trials-1``,
committing each (a checkpoint after every ``record.checkpoint_every``-th, then the row).
``resume=True`` reopens ``RUN/``, rebuilds the learner from the newest checkpoint on that
grid, replays the committed trials after it (checked against their rows) and continues
with the next index.

Observers (e.g. the Rerun logger of :mod:`hgrasp_torch.viz`) are called before each commit
with the trial's :class:`~hgrasp_torch.learning.artifacts.TrialArtifacts`; an observer that
raises is reported once and dropped, never stopping the run.
"""

from __future__ import annotations

import collections
import contextlib
import io
import math
import os
import pathlib
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from hgrasp_torch.environment import Environment, GraspType
from hgrasp_torch.exceptions import ConfigError, RunStoreError
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.config import (
    LearnConfig,
    config_from_dict,
    config_from_store,
    dump_config,
    stored_mapping,
)
from hgrasp_torch.learning.learner import HierarchicalLearner
from hgrasp_torch.learning.records import PHASES, TrialRecord
from hgrasp_torch.learning.seeding import INIT_TRIAL, trial_seeds
from hgrasp_torch.learning.store import RunStore

__all__ = [
    "save_demonstrations",
    "load_demonstrations",
    "demonstrations_file",
    "resolve_objects",
    "RunOptions",
    "RunSummary",
    "PhaseBreakdown",
    "run_learning",
    "make_environment",
    "make_demonstrations",
    "phase_breakdown",
    "limit_threads",
    "METRIC_WINDOW",
]

Observer = Callable[[TrialArtifacts], None]

#: Moving window (trials) of the running success rate and GP error handed to observers.
METRIC_WINDOW = 20


def resolve_objects(objects: str | Sequence[str]) -> list[Any] | None:
    """Object specs for ``env.objects``: ``"training"`` (None: the simulator's default
    six), ``"unseen"`` (the ten transfer objects), ``"unseen_wide"`` (the wider unseen set,
    :data:`~hgrasp_torch.sim.objects.UNSEEN_WIDE_OBJECTS`), or a list of built-in names and
    URDF / mesh (``.obj``) paths.

    Raises:
        ConfigError: an unknown set name or built-in object name.
        AssetError: a path that does not exist.
    """
    from hgrasp_torch.exceptions import AssetError
    from hgrasp_torch.sim import TRANSFER_OBJECTS, ObjectSpec, get_object
    from hgrasp_torch.sim.objects import UNSEEN_WIDE_OBJECTS

    if isinstance(objects, str):
        if objects == "training":
            return None
        if objects == "unseen":
            return list(TRANSFER_OBJECTS)
        if objects == "unseen_wide":
            return list(UNSEEN_WIDE_OBJECTS)
        objects = (objects,)
    out: list[Any] = []
    for item in objects:
        path = pathlib.Path(item).expanduser()
        suffix = path.suffix.lower()
        if suffix == ".urdf":
            out.append(ObjectSpec.from_urdf(path))
        elif suffix in (".obj", ".stl", ".dae"):
            if not path.is_file():
                raise AssetError(f"object mesh {str(path)!r} does not exist")
            out.append(ObjectSpec.from_mesh(path, mass=USER_MESH_MASS))
        elif suffix:
            raise ConfigError(f"env.objects: {item!r} is neither a URDF nor a mesh (.obj) file")
        else:
            try:
                out.append(get_object(item))
            except ConfigError:
                raise ConfigError(f"env.objects: {item!r} is not 'training', 'unseen', "
                                  "'unseen_wide', a built-in object name or a URDF / mesh "
                                  "path") from None
    return out


#: Mass (kg) given to objects loaded from a bare mesh file (URDFs carry their own).
USER_MESH_MASS = 0.1


def limit_threads(n: int) -> None:
    """Caps torch's intra-op threads and the BLAS and OpenMP pools of this process at ``n``.

    The learner's linear algebra is small (kernel matrices of tens to hundreds, 3 x 3 and
    6 x 6 solves), where extra threads only synchronise: with OpenBLAS's default of one
    thread a core, a warm GP refit took 48 ms against 19 ms with one thread (L-BFGS-B's
    BLAS calls). Libraries loaded after this call keep their own defaults, so NumPy's and
    SciPy's BLAS are loaded first.
    """
    import scipy.linalg  # noqa: F401 - load SciPy's own OpenBLAS before limiting it
    import scipy.optimize  # noqa: F401
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(int(n))
    threadpool_limits(limits=int(n))


def make_environment(config: LearnConfig, *, seed: int | None = None,
                     objects: str | Sequence[str] | None = None,
                     scene: Any = None) -> Environment:
    """The PyBullet simulator configured by ``config.env`` (objects overridable; ``scene``, a
    :class:`~hgrasp_torch.sim.SceneConfig`, replaces the placement ``config.env`` gives)."""
    from hgrasp_torch.sim import GraspSimulator, PhysicsConfig, SceneConfig, SimConfig

    ec = config.env
    physics = PhysicsConfig() if ec.time_step <= 0 else PhysicsConfig(time_step=ec.time_step)
    if scene is None:
        scene = SceneConfig(num_obstacles=ec.num_obstacles if ec.obstacles else 0)
    kwargs: dict[str, Any] = {
        "objects": resolve_objects(ec.objects if objects is None else objects),
        "config": SimConfig(physics=physics, scene=scene),
        "seed": config.seed if seed is None else seed,
        "gui": ec.gui,
    }
    if ec.robot:
        kwargs["robot"] = ec.robot
    judge = make_judge(config)  # before the simulator: no terminal for a person fails fast
    env = GraspSimulator(**kwargs)
    if judge is None:
        return env
    from hgrasp_torch.sim.judges import JudgedEnvironment

    return JudgedEnvironment(env, judge)


def make_judge(config: LearnConfig) -> Any:
    """The judge of ``config.evaluator`` (``None`` for the simulator's own return).

    Raises:
        JudgeError: ``human`` with no terminal to ask on.
    """
    from hgrasp_torch.sim.judges import InteractiveJudge, SimulatedJudge

    ev = config.evaluator
    if ev.judge == "sim":
        return SimulatedJudge(ev.success_return)
    if ev.judge == "human":
        return InteractiveJudge(ev.success_return)
    return None


def save_demonstrations(path: pathlib.Path, demos: Sequence[Any]) -> None:
    """Writes demonstrations (``torch.save``, atomically) for reuse by other runs."""
    from hgrasp_torch.learning.store import atomic_write_bytes

    atomic_write_bytes(pathlib.Path(path), _demonstration_bytes(demos))


def _demonstration_bytes(demos: Sequence[Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(list(demos), buf)
    return buf.getvalue()


def load_demonstrations(run: str | os.PathLike[str]) -> list[Any]:
    """The demonstrations saved by run ``run`` (a run directory or the ``.pt`` file).

    Each must look like a :class:`~hgrasp_torch.sim.demonstrations.Demonstration`: an
    object name, an observation, a ``10``-vector theta, a grasp type and a rollout result.

    Raises:
        RunStoreError: no such file, unreadable, or not a list of demonstrations.
    """
    p = demonstrations_file(run)
    try:
        demos = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001
        raise RunStoreError(f"demonstrations {str(p)!r} are unreadable: {exc}") from None
    if not isinstance(demos, list | tuple) or not demos:
        raise RunStoreError(f"demonstrations {str(p)!r} hold {type(demos).__name__}, not a "
                            "non-empty list of demonstrations")
    for i, d in enumerate(demos):
        missing = [a for a in ("object_name", "observation", "theta", "grasp_type", "result")
                   if not hasattr(d, a)]
        if missing:
            raise RunStoreError(f"demonstrations {str(p)!r}: item {i} ({type(d).__name__}) "
                                f"has no {', '.join(missing)}")
        theta = np.asarray(d.theta, dtype=float)
        if theta.shape != (10,) or not np.isfinite(theta).all():
            raise RunStoreError(f"demonstrations {str(p)!r}: item {i} has theta of shape "
                                f"{theta.shape} (or non-finite values); expected 10 numbers")
        try:
            GraspType.parse(d.grasp_type)
        except Exception:  # noqa: BLE001
            raise RunStoreError(f"demonstrations {str(p)!r}: item {i} has an unknown grasp "
                                f"type {d.grasp_type!r}") from None
    return list(demos)


def demonstrations_file(run: str | os.PathLike[str]) -> pathlib.Path:
    """The demonstrations file of ``run`` (a run directory or the ``.pt`` file itself).

    Raises:
        RunStoreError: there is none.
    """
    p = pathlib.Path(run)
    if p.is_dir():
        p = p / "demonstrations.pt"
    if not p.is_file():
        raise RunStoreError(f"no saved demonstrations at {str(p)!r} (runs save theirs as "
                            "RUN/demonstrations.pt)")
    return p


def _sha256(path: pathlib.Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def make_demonstrations(env: Environment, config: LearnConfig) -> list[Any]:
    """``config.demos.per_type`` scripted demonstrations per grasp type of ``env``."""
    from hgrasp_torch.sim import scripted_demonstrations

    seeds = trial_seeds(config.seed, INIT_TRIAL)
    demos: list[Any] = []
    for g in env.grasp_types:
        demos.extend(scripted_demonstrations(env, GraspType(g), n=config.demos.per_type,
                                             seed=seeds.env + int(g)))
    return demos


@dataclass(frozen=True)
class PhaseBreakdown:
    """Time per phase over a set of trials.

    Attributes:
        totals: seconds per phase (:data:`~hgrasp_torch.learning.store.PHASES`, plus
            ``total``: the trials' wall time, and ``outside_physics`` = total - physics).
        trials: number of trials summed.
    """

    totals: Mapping[str, float]
    trials: int

    @property
    def overhead_share(self) -> float:
        """Share of trial wall time spent outside physics stepping."""
        total = self.totals.get("total", 0.0)
        return self.totals.get("outside_physics", 0.0) / total if total > 0 else math.nan

    def format(self) -> str:
        total = self.totals.get("total", 0.0) or math.nan
        n = max(self.trials, 1)
        lines = [f"time per phase over {self.trials} trials (seconds; per trial; share of wall):"]
        for p in (*PHASES, "outside_physics", "total"):
            t = self.totals.get(p, 0.0)
            label = {"execution": "execution (all)", "physics": "  of which physics",
                     "outside_physics": "outside physics"}.get(p, p)
            lines.append(f"  {label:<20} {t:9.2f}  {t / n:8.3f}  {100 * t / total:5.1f}%")
        return "\n".join(lines)


def phase_breakdown(records: Sequence[TrialRecord]) -> PhaseBreakdown:
    """Sums the per-phase times of ``records``."""
    totals = dict.fromkeys((*PHASES, "total"), 0.0)
    for r in records:
        for p in PHASES:
            totals[p] += float(r.timings.get(p, 0.0))
        totals["total"] += float(r.timings.get("total", 0.0))
    totals["outside_physics"] = totals["total"] - totals["physics"]
    return PhaseBreakdown(totals, len(records))


@dataclass(frozen=True)
class RunSummary:
    """What a (possibly resumed) run did.

    Attributes:
        run_dir: the run directory.
        name: the configuration's name.
        trials: committed trials in the run.
        trials_this_process: trials run by this call.
        success_rate: over all committed trials.
        first_window: success rate of the first ``window`` trials.
        last_window: success rate of the last ``window`` trials.
        window: that window.
        outcomes: count per outcome label over all trials.
        per_type: (trials, successes) per grasp type label.
        phases: time per phase over this call's trials.
        wall_time: seconds this call took (including setup and demonstrations).
    """

    run_dir: pathlib.Path
    name: str
    trials: int
    trials_this_process: int
    success_rate: float
    first_window: float
    last_window: float
    window: int
    outcomes: Mapping[str, int]
    per_type: Mapping[str, tuple[int, int]]
    phases: PhaseBreakdown
    wall_time: float

    def format(self) -> str:
        def pct(x: float) -> str:
            return "n/a" if not math.isfinite(x) else f"{100 * x:.1f}%"

        lines = [
            f"run {self.run_dir} ({self.name}): {self.trials} trials committed, "
            f"{self.trials_this_process} run now in {self.wall_time:.1f} s",
            f"success rate {pct(self.success_rate)} overall; first {self.window}: "
            f"{pct(self.first_window)}, last {self.window}: {pct(self.last_window)} "
            f"(paper: 67.5% -> 94.1% after 400 trials)",
            "outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items())),
            "successes per grasp type: " + ", ".join(
                f"{k} {s} of {n}" for k, (n, s) in self.per_type.items()),
            self.phases.format(),
        ]
        return "\n".join(lines)


def _describe(obj: Any) -> str:
    """``module.qualname`` of a class or function (a repr for anything else)."""
    name = getattr(obj, "__qualname__", None)
    module = getattr(obj, "__module__", None)
    return f"{module}.{name}" if name and module else repr(obj)


@dataclass(frozen=True)
class RunOptions:
    """How :func:`run_learning` runs (not part of the run's configuration).

    Attributes:
        progress: show a tqdm progress bar with the running success rate.
        trials: on resume, a new target number of trials (default: the run's own).
        env_factory: ``config -> Environment`` (default :func:`make_environment`).
        demo_factory: ``(env, config) -> demonstrations`` (default
            :func:`make_demonstrations`).
        observer_factory: ``(store, config, env) -> observers`` called once the store is
            open (the CLI builds its Rerun logger here).
        stop_after: stop after this many trials in this call (tests, benchmarks).
        demos_from: reuse the demonstrations saved by another run (its
            ``RUN/demonstrations.pt``) instead of generating them: runs that should start
            from the same demonstrations (a sweep, a comparison) share them this way.
        acquisition: the upper level's objective instead of the configuration's
            ``acquisition.name`` (see
            :data:`~hgrasp_torch.learning.learner.AcquisitionFactory`): a user's BoTorch
            ``AcquisitionFunction`` subclass or a factory. The run store notes its name
            (meta ``acquisition``), and resuming such a run asks for it again.
        init_from: start from the final state of another run (its policies, GPs and
            contact database; that run is only read) instead of demonstrations: a policy
            trained on rigid objects refined on another object, by another judge. The
            configuration must keep what that state depends on (grasp types, context,
            models); :func:`refinement_config` makes one from the other run's.
    """

    progress: bool = True
    trials: int | None = None
    env_factory: Callable[[LearnConfig], Environment] | None = None
    demo_factory: Callable[[Environment, LearnConfig], Sequence[Any]] | None = None
    observer_factory: Callable[[RunStore, LearnConfig, Environment],
                               Sequence[Observer]] | None = None
    stop_after: int | None = None
    demos_from: str | os.PathLike[str] | None = None
    init_from: str | os.PathLike[str] | None = None
    extra_meta: Mapping[str, str] = field(default_factory=dict)
    acquisition: Any = None


def run_learning(
    run_dir: str | os.PathLike[str],
    *,
    config: LearnConfig | None = None,
    resume: bool = False,
    options: RunOptions = RunOptions(),
    observers: Sequence[Observer] = (),
) -> RunSummary:
    """Runs (or resumes) a learning run in ``run_dir``.

    Args:
        run_dir: the run directory (created for a new run).
        config: the configuration of a new run (``None`` with ``resume=False``: defaults);
            ignored on resume (the run's own is used).
        resume: continue the run in ``run_dir``.
        options: see :class:`RunOptions`.
        observers: called with each committed trial's artifacts.

    Raises:
        RunStoreError: the directory cannot be created, opened or resumed.
        ConfigError: the configuration (or the run's stored one) is invalid.
    """
    t_wall = time.perf_counter()
    run_dir = pathlib.Path(run_dir)
    env: Environment | None = None
    workers: list[Any] = []  # the simulators of parallel trials (config.parallel)
    given_demos: list[Any] | None = None
    if resume:
        store = RunStore.open(run_dir, write=True)
        config = config_from_store(store.config_yaml)
        custom = store.get_meta("acquisition")
        if custom and options.acquisition is None:
            store.close()
            raise ConfigError(f"run {str(run_dir)!r} was made with the acquisition {custom}, "
                              "not a configured name: resume it with that object again "
                              "(RunOptions(acquisition=...))")
        target = options.trials if options.trials is not None else int(
            store.get_meta("target_trials") or config.trials)
        if options.trials is not None:
            store.set_meta("target_trials", str(target))
        limit_threads(config.threads)
    else:
        # every input is checked before anything is written: a bad demonstrations file or
        # object asset must not leave a half-made run behind
        config = config if config is not None else LearnConfig()
        meta = {"target_trials": str(config.trials),
                "recording_id": f"hgrasp-{run_dir.resolve().name}-{config.seed}-"
                                f"{time.time_ns()}",
                **options.extra_meta}
        if options.acquisition is not None:
            meta["acquisition"] = _describe(options.acquisition)
        if options.init_from is not None and options.demos_from is not None:
            raise ConfigError("a run starts from demonstrations (--demos-from) or from "
                              "another run's state (--init-from), not both")
        if options.init_from is not None:
            source, init_trial, init_state, digest = _source_state(options.init_from)
            meta.update(init_from=str(source), init_trial=str(init_trial), init_sha256=digest)
        if options.demos_from is not None:
            source = demonstrations_file(options.demos_from).resolve()
            given_demos = load_demonstrations(source)
            meta.update(demos_from=str(source), demos_sha256=_sha256(source))
        limit_threads(config.threads)
        env = (options.env_factory or make_environment)(config)
        try:
            store = RunStore.create(run_dir, dump_config(config), meta=meta)
        except BaseException:
            _close_env(env)
            raise
        target = config.trials
    from hgrasp_torch.perception import warm_up

    try:
        warm_up()  # compile the ICP kernels here, not in the first trial's perception
        if env is None:
            env = (options.env_factory or make_environment)(config)
        judge = getattr(env, "judge", None)
        if hasattr(judge, "image_dir"):  # a person's judge shows its pictures from the run
            judge.image_dir = store.root / "judge"
            judge.image_dir.mkdir(exist_ok=True)
        every = config.record.checkpoint_every
        q = config.parallel.trials
        pending: list[Any] = []  # trials of a replayed round that were never committed
        if resume and (store.num_committed() > 0 or store.checkpoint_path(None).is_file()):
            n_done, last_ckpt, state = store.resume_state(every)
            learner = HierarchicalLearner.from_state_dict(env, config, state,
                                                          acquisition=options.acquisition)
            if q > 1 and n_done > last_ckpt + 1:
                workers = _start_workers(config, options)
            pending = _replay(store, learner, last_ckpt + 1, n_done, target, every,
                              options.progress, workers)
        elif options.init_from is not None or (resume and store.get_meta("init_from")):
            # a refinement: the other run's final state is this run's initial checkpoint
            if options.init_from is None:
                init_state = _recorded_source_state(store)
            learner = HierarchicalLearner.from_state_dict(env, config, init_state,
                                                          acquisition=options.acquisition)
            store.save_checkpoint(None, learner.checkpoint())
            n_done = 0
        else:  # a new run, or one stopped before its initial checkpoint: initialise
            demos = given_demos if given_demos is not None else _setup_demonstrations(
                store, env, config, options, resume)
            store.write_file("demonstrations.pt", _demonstration_bytes(demos))
            store.add_demonstrations([
                {"object": d.object_name, "g": int(GraspType.parse(d.grasp_type)),
                 "theta": np.asarray(d.theta, float), "ret": d.result.ret,
                 "quality": d.result.quality, "success": d.result.success,
                 "outcome": d.result.outcome.value, "reason": d.result.reason}
                for d in demos])
            learner, report = HierarchicalLearner.from_demonstrations(
                env, config, demos, acquisition=options.acquisition)
            store.set_meta("init_report", repr(report))
            store.save_checkpoint(None, learner.checkpoint())
            n_done = 0
        all_obs = list(observers)
        if options.observer_factory is not None:
            all_obs.extend(options.observer_factory(store, config, env))
        records = store.trials()
        recent_s = collections.deque((r.success for r in records[-METRIC_WINDOW:]),
                                     maxlen=METRIC_WINDOW)
        recent_e = collections.deque(
            (abs(r.pred_mean - r.ret) for r in records[-METRIC_WINDOW:]
             if math.isfinite(r.pred_mean)), maxlen=METRIC_WINDOW)
        by_type: dict[int, collections.deque[bool]] = collections.defaultdict(
            lambda: collections.deque(maxlen=METRIC_WINDOW))
        by_object: dict[str, collections.deque[bool]] = collections.defaultdict(
            lambda: collections.deque(maxlen=METRIC_WINDOW))
        for r in records:
            if r.grasp_type >= 0:
                by_type[r.grasp_type].append(r.success)
            by_object[r.object].append(r.success)
        successes = sum(r.success for r in records)
        bar = _progress(options.progress, target, n_done)
        this: list[TrialRecord] = []
        if q > 1 and not workers and n_done < target:
            workers = _start_workers(config, options)
        i = n_done
        while i < target and (options.stop_after is None or len(this) < options.stop_after):
            for outcome in pending or _next_trials(learner, i, target, every, workers):
                pending = []
                # on the checkpoint grid, the learner continues from its rebuilt state
                checkpoint = learner.checkpoint() if (i + 1) % every == 0 else None
                rec = outcome.record
                this.append(rec)
                successes += rec.success
                recent_s.append(rec.success)
                if math.isfinite(rec.pred_mean):
                    recent_e.append(abs(rec.pred_mean - rec.ret))
                type_rate = math.nan
                if rec.grasp_type >= 0:
                    by_type[rec.grasp_type].append(rec.success)
                    type_rate = float(np.mean(by_type[rec.grasp_type]))
                by_object[rec.object].append(rec.success)
                art = replace(outcome.artifacts,
                              success_rate=float(np.mean(recent_s)) if recent_s else math.nan,
                              gp_error=float(np.mean(recent_e)) if recent_e else math.nan,
                              type_success_rate=type_rate,
                              object_success_rate=float(np.mean(by_object[rec.object])))
                # observers (the Rerun recording) see the trial before it is committed: a kill
                # in between re-runs it on resume (the same trial, logged again), where the
                # other order could leave a committed trial that no recording ever holds
                for ob in list(all_obs):
                    try:
                        ob(art)
                    except Exception as exc:  # noqa: BLE001 - review must not stop learning
                        warnings.warn(f"observer {ob!r} failed on trial {i} and is dropped: "
                                      f"{type(exc).__name__}: {exc}", stacklevel=1)
                        all_obs.remove(ob)
                store.commit_trial(rec, checkpoint)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"success {100 * successes / (i + 1):.0f}% "
                                        f"(last {len(recent_s)}: {100 * np.mean(recent_s):.0f}%)")
                i += 1
        if bar is not None:
            bar.close()
        if i > 0 and not store.checkpoint_path(i - 1).is_file():
            # the state after the last trial, off the checkpoint grid: for `hgrasp eval`
            # (a resume starts from the grid and replays, as an uninterrupted run computes)
            store.save_checkpoint(i - 1, learner.state_dict())
        _export_database(store, learner)
        all_records = store.trials()
        store.set_meta("status", "finished" if len(all_records) >= target else "partial")
    finally:
        for w in workers:
            _close_env(w)
        _close_env(env)
        store.close()
    return _summary(run_dir, config, all_records, this, time.perf_counter() - t_wall)


def _source_state(run: str | os.PathLike[str]
                  ) -> tuple[pathlib.Path, int | None, Any, str]:
    """``(run directory, trial, state, the checkpoint's SHA-256)``: the final state of the
    run a refinement starts from.

    Raises:
        RunStoreError: not a run, or no readable checkpoint.
    """
    source = pathlib.Path(run).resolve()
    with RunStore.open(source) as store:
        trial, state = store.final_state()
        digest = _sha256(store.checkpoint_path(trial))
    return source, trial, state, digest


def _recorded_source_state(store: RunStore) -> Any:
    """The state a refinement stopped before its initial checkpoint started from, checked
    against the digest recorded when it started.

    Raises:
        RunStoreError: that run's checkpoint is gone or has changed since.
    """
    source = pathlib.Path(store.get_meta("init_from") or "")
    raw = store.get_meta("init_trial")
    trial = None if raw in (None, "", "None") else int(raw)
    gone = RunStoreError(
        f"run {str(store.root)!r} started from the state of {str(source)!r} (trial {raw}), "
        "which is gone or has changed since, and stopped before it saved its own: it cannot "
        "be initialised as it was started (start a new run)")
    try:
        src = RunStore.open(source)
    except RunStoreError:
        raise gone from None
    with src:
        path = src.checkpoint_path(trial)
        if not path.is_file() or _sha256(path) != store.get_meta("init_sha256"):
            raise gone
        return src.load_checkpoint(trial)


def refinement_config(run: str | os.PathLike[str], overrides: Sequence[str] = ()
                      ) -> LearnConfig:
    """The configuration of a run that refines ``run``'s final policy: ``run``'s own (its
    grasp types, context and models, which its state depends on), a new name, no
    demonstrations' settings in play, then ``overrides`` (``KEY=VALUE``, as ``--set``:
    typically the objects, the judge and the trials).

    Raises:
        RunStoreError: ``run`` is not a run.
        ConfigError: an invalid override.
    """
    from hgrasp_torch.learning.config import apply_overrides

    with RunStore.open(pathlib.Path(run)) as store:
        base = stored_mapping(store.config_yaml)
    base["name"] = f"{base.get('name', 'run')}-refined"
    return config_from_dict(apply_overrides(base, list(overrides)))


def _close_env(env: Environment | None) -> None:
    close = getattr(env, "close", None)
    if callable(close):
        with contextlib.suppress(Exception):
            close()


def _setup_demonstrations(store: RunStore, env: Environment, config: LearnConfig,
                          options: RunOptions, resume: bool) -> list[Any]:
    """The demonstrations a run initialises from when it has no initial checkpoint yet.

    A new run generates them. A run stopped during its setup uses what its first process
    used: the ``RUN/demonstrations.pt`` it saved (atomically: complete or absent), else the
    ``--demos-from`` file it was started from (checked against the digest recorded then),
    else the same generation (deterministic in the seed).

    Raises:
        RunStoreError: the run was started from another run's demonstrations that are gone
            or have changed since: it cannot be initialised as it was.
    """
    saved = store.root / "demonstrations.pt"
    if resume and saved.is_file():
        return load_demonstrations(saved)
    source = store.get_meta("demos_from") if resume else None
    if source:
        path = pathlib.Path(source)
        if not path.is_file():
            raise RunStoreError(
                f"run {str(store.root)!r} was started from the demonstrations {source!r}, "
                "which are gone, and stopped before it saved its own: it cannot be "
                "initialised as it was started (start a new run)")
        if _sha256(path) != store.get_meta("demos_sha256"):
            raise RunStoreError(
                f"run {str(store.root)!r} was started from the demonstrations {source!r}, "
                "which have changed since (their SHA-256 differs), and stopped before it "
                "saved its own: it cannot be initialised as it was started (start a new run)")
        return load_demonstrations(path)
    return list((options.demo_factory or make_demonstrations)(env, config))


def _replay(store: RunStore, learner: HierarchicalLearner, start: int, stop: int,
            target: int, every: int, progress: bool, workers: Sequence[Any]) -> list[Any]:
    """Re-runs the committed trials ``start .. stop - 1`` after the checkpoint the learner
    was rebuilt from, as the run computed them, checking each against its row.

    A replay that crosses the checkpoint grid (a salvaged run whose later checkpoints were
    lost) rebuilds the learner there, as the run did, and writes the checkpoint it lacks.
    With parallel trials the rounds are replayed whole: the outcomes of a round's trials
    that were never committed are returned, to be committed next.

    Raises:
        RunStoreError: a replayed trial differs from its committed row (the run is not
            deterministic here: a different machine, library or code version).
    """
    if stop <= start:
        return []
    bar = _progress(progress, stop, start)
    if bar is not None:
        bar.set_description("replaying")
    leftover: list[Any] = []
    try:
        j = start
        while j < stop:
            for out in _next_trials(learner, j, target, every, workers):
                rec = out.record
                if j >= stop:
                    leftover.append(out)
                elif store.row_of(rec) != store.stored_row(j):
                    raise RunStoreError(
                        f"run {str(store.root)!r}: replaying trial {j} after the checkpoint "
                        f"of trial {start - 1} did not reproduce its committed row (a "
                        "different machine, library or code version?); it cannot be resumed "
                        "exactly")
                elif (j + 1) % every == 0:
                    store.save_checkpoint(j, learner.checkpoint())
                if bar is not None and j < stop:
                    bar.update(1)
                j += 1
    finally:
        if bar is not None:
            bar.close()
    return leftover


def trial_rounds(start: int, stop: int, q: int, every: int) -> list[range]:
    """The rounds of parallel trials that cover trials ``start .. stop - 1``.

    Rounds are ``q`` trials long, start on the checkpoint grid (every ``every`` trials) and
    never cross it, so a run resumed from a checkpoint makes the rounds it would have made;
    the last round of the run is cut at ``stop``. ``start`` must begin a round (a
    checkpoint boundary, or where the previous round ended).
    """
    out = []
    i = start
    while i < stop:
        grid = (i // every + 1) * every
        base = (i // every) * every
        end = min(base + ((i - base) // q + 1) * q, grid, stop)
        out.append(range(i, end))
        i = end
    return out


def _next_trials(learner: HierarchicalLearner, i: int, target: int, every: int,
                 workers: Sequence[Any]) -> list[Any]:
    """The outcomes of the trial (or, with simulator workers, the round) that starts at
    ``i``."""
    if not workers:
        return [learner.run_trial(i)]
    round_ = trial_rounds(i, min(target, i + len(workers)), len(workers), every)[0]
    return learner.run_round(list(round_), workers[:len(round_)])


def _start_workers(config: LearnConfig, options: RunOptions) -> list[Any]:
    """``config.parallel.trials`` simulators in workers, each built as the run's own."""
    import functools

    from hgrasp_torch.sim.workers import start_workers

    factory = functools.partial(worker_environment, config, options.env_factory)
    return start_workers(factory, config.parallel.trials, backend=config.parallel.backend)


def worker_environment(config: LearnConfig,
                       env_factory: Callable[[LearnConfig], Environment] | None = None
                       ) -> Environment:
    """A simulator worker's environment: the run's, with the run's thread limits."""
    limit_threads(config.threads)
    return (env_factory or make_environment)(config)


def _export_database(store: RunStore, learner: HierarchicalLearner) -> None:
    db = learner.database
    if hasattr(db, "save"):
        try:
            db.save(store.root / "contact_db.npz")
        except Exception as exc:  # noqa: BLE001 - the checkpoint holds it anyway
            warnings.warn(f"could not export the contact database: {exc}", stacklevel=1)


def _progress(enabled: bool, total: int, initial: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="trial", dynamic_ncols=True,
                file=sys.stderr, desc="learning")


def _summary(run_dir: pathlib.Path, config: LearnConfig, records: Sequence[TrialRecord],
             this: Sequence[TrialRecord], wall: float) -> RunSummary:
    w = min(METRIC_WINDOW, max(1, len(records)))
    succ = np.array([r.success for r in records], dtype=float)
    outcomes: dict[str, int] = {}
    per_type: dict[str, list[int]] = {}
    for r in records:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        label = GraspType(r.grasp_type).label if r.grasp_type >= 0 else "none"
        e = per_type.setdefault(label, [0, 0])
        e[0] += 1
        e[1] += int(r.success)
    return RunSummary(
        run_dir=run_dir, name=config.name, trials=len(records),
        trials_this_process=len(this),
        success_rate=float(succ.mean()) if len(succ) else math.nan,
        first_window=float(succ[:w].mean()) if len(succ) else math.nan,
        last_window=float(succ[-w:].mean()) if len(succ) else math.nan,
        window=w, outcomes=outcomes, per_type={k: (v[0], v[1]) for k, v in per_type.items()},
        phases=phase_breakdown(this), wall_time=wall)

