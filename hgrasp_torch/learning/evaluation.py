"""Evaluation of a learned policy on an object set, without learning (paper Table 1).

:func:`evaluate_run` loads the state after the last committed trial of a run (policies,
GPs, contact database), builds the simulator with the evaluation objects (the unseen set by
default, or user URDF / mesh paths), and for every object runs ``poses`` trials at
different positions and yaws. Nothing is updated; the selection is greedy (the expected
return of eq. 16, no exploration bonus) and theta is the policy's mean, so the table
measures what was learned rather than exploration luck.

Pose ``k`` of object ``j`` uses the scene seed derived from ``(seed, j, k)``: the same seed
gives the same poses for every run evaluated, so two runs are compared on equal scenes.
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import yaml

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import RunStoreError
from hgrasp_torch.learning.config import config_from_dict
from hgrasp_torch.learning.learner import HierarchicalLearner
from hgrasp_torch.learning.store import RunStore, TrialRecord

__all__ = ["EvalRow", "EvalResult", "evaluate_run", "evaluate_learner"]


@dataclass(frozen=True)
class EvalRow:
    """Results on one object.

    Attributes:
        object: object name.
        trials: poses tried.
        successes: successful grasps.
        grasp_types: the grasp type chosen at each pose (labels).
        outcomes: the outcome label of each pose.
    """

    object: str
    trials: int
    successes: int
    grasp_types: tuple[str, ...]
    outcomes: tuple[str, ...]

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else math.nan


@dataclass(frozen=True)
class EvalResult:
    """A Table-1-like evaluation.

    Attributes:
        run_dir: the evaluated run.
        rows: one per object.
        records: every evaluation trial.
    """

    run_dir: pathlib.Path
    rows: tuple[EvalRow, ...]
    records: tuple[TrialRecord, ...]

    @property
    def success_rate(self) -> float:
        n = sum(r.trials for r in self.rows)
        return sum(r.successes for r in self.rows) / n if n else math.nan

    def format(self, paper_overall: float | None = 90.0) -> str:
        width = max([len("object")] + [len(r.object) for r in self.rows])
        lines = [f"evaluation of {self.run_dir} (no learning; greedy selection, mean theta)",
                 f"{'object':<{width}}  success  rate    grasp types chosen"]
        for r in self.rows:
            types = ", ".join(f"{t} {r.grasp_types.count(t)}" for t in sorted(set(r.grasp_types)))
            lines.append(f"{r.object:<{width}}  {r.successes:>3}/{r.trials:<3}  "
                         f"{100 * r.success_rate:5.1f}%  {types}")
        total = sum(r.trials for r in self.rows)
        succ = sum(r.successes for r in self.rows)
        paper = f"   (paper, real robot, unseen objects: {paper_overall:.0f}%)" \
            if paper_overall is not None else ""
        lines.append(f"{'overall':<{width}}  {succ:>3}/{total:<3}  "
                     f"{100 * self.success_rate:5.1f}%{paper}")
        return "\n".join(lines)


def evaluate_learner(learner: HierarchicalLearner, object_names: Sequence[str], poses: int,
                     seed: int) -> tuple[tuple[EvalRow, ...], tuple[TrialRecord, ...]]:
    """Runs ``poses`` greedy, non-learning trials per object with ``learner``."""
    rows = []
    records = []
    k_trial = 0
    for j, name in enumerate(object_names):
        outs = []
        for k in range(poses):
            env_seed = int(np.random.SeedSequence([int(seed), j, k]).generate_state(1)[0] >> 1)
            out = learner.run_trial(k_trial, learn=False, greedy=True, object_name=name,
                                    env_seed=env_seed)
            outs.append(out.record)
            k_trial += 1
        records.extend(outs)
        rows.append(EvalRow(
            object=outs[0].object or name if outs else name, trials=len(outs),
            successes=sum(o.success for o in outs),
            grasp_types=tuple(GraspType(o.grasp_type).label if o.grasp_type >= 0 else "none"
                              for o in outs),
            outcomes=tuple(o.outcome for o in outs)))
    return tuple(rows), tuple(records)


def evaluate_run(run: str | os.PathLike[str], *, objects: str | Sequence[str] | None = None,
                 poses: int | None = None, seed: int = 12345) -> EvalResult:
    """Evaluates the latest state of ``run`` on an object set.

    Args:
        run: a run directory with at least its initial checkpoint.
        objects: ``"unseen"`` / ``"training"`` or a list of URDF / mesh paths (default: the
            run's ``eval.objects``).
        poses: poses per object (default: the run's ``eval.poses``).
        seed: seed of the evaluation scenes.

    Raises:
        RunStoreError: not a run, or no checkpoint to evaluate.
        AssetError: an object file cannot be loaded.
    """
    from hgrasp_torch.learning.run import limit_threads, make_environment

    run = pathlib.Path(run)
    with RunStore.open(run) as store:
        config = config_from_dict(yaml.safe_load(store.config_yaml) or {})
        n = store.num_committed()
        try:
            state = store.load_checkpoint(n - 1 if n > 0 else None)
        except RunStoreError:
            if n == 0:
                raise
            # a run written without per-trial checkpoints: fall back to the newest one
            trials = store.checkpoint_trials()
            if not trials:
                raise
            state = store.load_checkpoint(trials[-1])
    objs = config.eval.objects if objects is None else objects
    if isinstance(objs, list):
        objs = tuple(objs)
    k = config.eval.poses if poses is None else poses
    cfg = replace(config, env=replace(config.env, objects=objs, obstacles=False),
                  record=replace(config.record, trace=False))
    limit_threads(cfg.threads)
    env = make_environment(cfg, seed=seed, objects=objs)
    try:
        learner = HierarchicalLearner.from_state_dict(env, cfg, state)
        names = list(getattr(env, "object_names", None) or sorted(getattr(env, "objects", {})))
        if not names:
            raise RunStoreError("the evaluation environment lists no objects (object_names)")
        rows, records = evaluate_learner(learner, names, k, seed)
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            close()
    return EvalResult(run, rows, records)
