"""Evaluation of a learned policy on an object set, without learning (paper Table 1).

:func:`evaluate_run` loads the state after the last committed trial of a run (policies,
GPs, contact database), builds the simulator with the evaluation objects (the unseen set by
default, or user URDF / mesh paths), and for every object runs ``poses`` trials at
different positions and yaws. Nothing is updated; the selection is greedy (the expected
return of eq. 16, no exploration bonus) and theta is the policy's mean, so the table
measures what was learned rather than exploration luck.

Pose ``k`` of object ``j`` uses the scene seed derived from ``(seed, j, k)``: the same seed
gives the same poses for every run evaluated, so two runs are compared on equal scenes.

What goes wrong, per object (:class:`EvalRow`, printed by :meth:`EvalResult.format`):

- outcomes: how many trials ended in each :class:`~hgrasp_torch.environment.Outcome`
  (``success``, ``slipped``, ``no_contact``, ``collision``, ``unreachable``, ...);
- grasp types: the type chosen at each pose, and the types *offered*: in how many trials
  Algorithm 1 found at least one candidate of a type, and its mean number of candidates
  per trial;
- candidate quality: the trials in which Algorithm 1 found no candidate at all (the
  learner ends them in its ``perception`` phase); the trials in which it found only
  candidates with a finger off the observed surface (every candidate has a finger whose
  contact position, the position half of the finger's ``[x, n]`` pair in the world-frame
  context, lies more than :data:`OFF_CLOUD_DISTANCE`, 5 mm, from the nearest point of the
  observed cloud); and for the chosen candidate the fingers' distances to the cloud: the
  mean, and how many trials have the farthest finger more than 5 mm off;
- the lower level's reach: how far the chosen candidate's context lies from the contexts
  the chosen type was trained on (the nearest context in its return model's data, in
  units of the policy's feature bandwidths), and the policy's largest squared-exponential
  feature there (1 at a feature centre; near 0 the policy's mean is its bias alone, the
  same theta whatever the object). :func:`policy_context_fit` computes both.

Optional outputs of :func:`evaluate_run` (and ``hgrasp eval``):

- a contact sheet (``contact_sheet=``, ``--sheet`` / ``--contact-sheet PATH``): one picture
  per trial of the scene as the rollout left it, rows = objects, columns = poses, captioned
  with the object, the chosen grasp type and the outcome (green: success, red: not);
  default ``RUN/eval_<set>_contact_sheet.png``;
- a Rerun recording (``record=``, ``--rerun``) of every evaluation trial, logged as the
  learning run logs its trials (:class:`~hgrasp_torch.viz.rerun_logger.RerunTrialLogger`);
  default ``RUN/eval_<set>.rrd``;
- the result as JSON (:meth:`EvalResult.to_dict`, ``--json PATH``).

``<set>`` is the object set's name (``unseen``, ``unseen_wide``, ``training``), a single
object file's stem, or ``custom`` for several files.
"""

from __future__ import annotations

import math
import os
import pathlib
import re
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from hgrasp_torch.environment import THETA_DIM, GraspType, Outcome
from hgrasp_torch.exceptions import InputError, RunStoreError
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.config import config_from_store
from hgrasp_torch.learning.learner import HierarchicalLearner
from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.learning.store import RunStore

__all__ = ["EvalRow", "EvalResult", "evaluate_run", "evaluate_learner", "object_set_label",
           "finger_cloud_distances", "policy_context_fit", "output_path", "writable_folder",
           "OFF_CLOUD_DISTANCE"]

#: A chosen candidate whose farthest finger contact lies more than this (m) from the nearest
#: observed cloud point is counted as "finger off the cloud".
OFF_CLOUD_DISTANCE = 0.005

#: Longest object name :meth:`EvalResult.format` prints (longer ones are cut), so that its
#: tables stay within 100 columns whatever the outcomes.
_NAME_WIDTH = 20

Observer = Callable[[TrialArtifacts], None]


def finger_cloud_distances(context_world: Sequence[float], cloud: np.ndarray) -> np.ndarray:
    """Distance (m) of each finger's contact position to the nearest point of ``cloud``.

    Args:
        context_world: ``6F`` world-frame context ``[x_f1, n_f1, x_f2, n_f2, ...]``.
        cloud: ``n x 3`` observed points (world frame).

    Returns:
        ``F`` distances.

    Raises:
        InputError: a context whose length is not a positive multiple of 6, or an empty or
            malformed cloud.
    """
    ctx = np.asarray(context_world, dtype=np.float64).reshape(-1)
    if ctx.size == 0 or ctx.size % 6:
        raise InputError(f"context: expected 6 numbers per finger, got {ctx.size}")
    pts = np.asarray(cloud, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"cloud: expected n x 3 points with n >= 1, got shape {pts.shape}")
    from scipy.spatial import cKDTree

    fingers = ctx.reshape(-1, 6)[:, :3]
    dist, _ = cKDTree(pts).query(fingers)
    return np.asarray(dist, dtype=np.float64).reshape(-1)


def policy_context_fit(features: Any, train_contexts: Any, context: Sequence[float]
                       ) -> tuple[float, float]:
    """How well a grasp type's lower level knows a context.

    Args:
        features: the type's policy features (squared-exponential: ``centres`` ``M x ds``
            and ``bandwidths`` ``ds``).
        train_contexts: ``n x ds`` contexts the type was trained on (its return model's
            data after theta).
        context: ``ds`` the context (candidate frame, as the policy sees it).

    Returns:
        ``(distance, activation)``: the distance to the nearest training context in units
        of the feature bandwidths (``sqrt(sum(((s - s_j) / h)^2))``), and the largest
        feature ``exp(-0.5 sum(((s - c_i) / h)^2))`` over the centres; NaN where the
        features have no bandwidths or centres.
    """
    h = getattr(features, "bandwidths", None)
    s = np.asarray(context, dtype=np.float64).reshape(-1)
    if h is None:
        return math.nan, math.nan
    h = np.asarray(h, dtype=np.float64).reshape(-1)
    if h.shape != s.shape:
        raise InputError(f"policy_context_fit: context has {s.size} entries, the features "
                         f"{h.size} bandwidths")
    train = np.asarray(train_contexts, dtype=np.float64).reshape(-1, s.size)
    dist = float(np.sqrt((((train - s) / h) ** 2).sum(1)).min()) if len(train) else math.nan
    centres = np.asarray(getattr(features, "centres", np.zeros((0, s.size))),
                         dtype=np.float64).reshape(-1, s.size)
    act = float(np.exp(-0.5 * (((centres - s) / h) ** 2).sum(1)).max()) if len(centres) \
        else math.nan
    return dist, act


def _type_label(g: int) -> str:
    try:
        return GraspType(int(g)).label
    except ValueError:
        return str(int(g))


@dataclass(frozen=True)
class EvalRow:
    """Results on one object.

    Attributes:
        object: object name.
        trials: poses tried.
        successes: successful grasps.
        grasp_types: the grasp type chosen at each pose (labels; ``"none"`` when no
            candidate was chosen).
        outcomes: the outcome label of each pose.
        offered: grasp type label -> trials in which Algorithm 1 offered at least one
            candidate of that type (from the records' ``candidate_types``, which a trial
            that failed in its selection phase does not hold).
        mean_candidates: grasp type label -> candidates of that type per trial, averaged
            over all the object's trials.
        no_candidates: trials in which Algorithm 1 found no candidate of any type (the
            learner's ``perception`` phase failed).
        finger_distances: per pose, the distance (m) of each finger's contact position of
            the chosen candidate to the nearest observed cloud point (``()`` when no
            candidate was chosen or no cloud was observed).
        best_candidate_distances: per pose, over all of Algorithm 1's candidates, the
            smallest distance (m) of a candidate's farthest finger to the observed cloud
            (NaN when there was no candidate, no cloud, or no candidates were given).
        context_distances: per pose, the chosen candidate's context's distance to the
            chosen type's nearest training context, in feature bandwidths
            (:func:`policy_context_fit`; NaN when none was chosen or not computed).
        feature_activations: per pose, the chosen type's largest policy feature at that
            context (NaN likewise).
    """

    object: str
    trials: int
    successes: int
    grasp_types: tuple[str, ...]
    outcomes: tuple[str, ...]
    offered: Mapping[str, int] = field(default_factory=dict)
    mean_candidates: Mapping[str, float] = field(default_factory=dict)
    no_candidates: int = 0
    finger_distances: tuple[tuple[float, ...], ...] = ()
    best_candidate_distances: tuple[float, ...] = ()
    context_distances: tuple[float, ...] = ()
    feature_activations: tuple[float, ...] = ()

    @classmethod
    def from_records(cls, name: str, records: Sequence[TrialRecord],
                     clouds: Sequence[np.ndarray | None] | None = None,
                     grasp_types: Sequence[GraspType | int] | None = None,
                     candidate_contexts: Sequence[np.ndarray | None] | None = None,
                     context_fit: Sequence[tuple[float, float]] | None = None
                     ) -> EvalRow:
        """The row of one object's evaluation trials.

        Args:
            name: the object's name (used when the records hold none).
            records: the object's trials, one per pose.
            clouds: per record, the observed cloud (``n x 3``) or ``None``; without them no
                finger distance is computed.
            grasp_types: the types listed in ``offered`` and ``mean_candidates`` even when
                never offered (default: every :class:`GraspType`).
            candidate_contexts: per record, the world-frame contexts of all of Algorithm 1's
                candidates (``c x 6F``, ``c`` may be 0) or ``None``; with ``clouds``, they
                give ``best_candidate_distances``.
            context_fit: per record, :func:`policy_context_fit` of the chosen candidate
                (NaNs when none was chosen).

        Raises:
            InputError: ``clouds``, ``candidate_contexts`` or ``context_fit`` not aligned
                with ``records``.
        """
        for what, seq in (("clouds", clouds), ("candidate_contexts", candidate_contexts),
                          ("context_fit", context_fit)):
            if seq is not None and len(seq) != len(records):
                raise InputError(f"{what}: expected one per record ({len(records)}), got "
                                 f"{len(seq)}")
        types = [int(g) for g in (grasp_types if grasp_types is not None else GraspType)]
        per_trial: list[list[int]] = []
        for r in records:
            cand = [int(g) for g in r.candidate_types]
            per_trial.append(cand)
            for g in cand:
                if g not in types:
                    types.append(g)
        n = len(records)
        offered = {_type_label(g): sum(g in c for c in per_trial) for g in types}
        mean_c = {_type_label(g): (sum(c.count(g) for c in per_trial) / n if n else math.nan)
                  for g in types}
        dists: list[tuple[float, ...]] = []
        for k, r in enumerate(records):
            cloud = clouds[k] if clouds is not None else None
            if r.context_world is None or cloud is None or len(cloud) == 0:
                dists.append(())
                continue
            dists.append(tuple(float(v) for v in finger_cloud_distances(r.context_world, cloud)))
        best: list[float] = []
        for k in range(n if candidate_contexts is not None else 0):
            cloud = clouds[k] if clouds is not None else None
            ctx = candidate_contexts[k]
            ctx = None if ctx is None else np.asarray(ctx, dtype=np.float64)
            if ctx is None or ctx.size == 0 or cloud is None or len(cloud) == 0:
                best.append(math.nan)
                continue
            if ctx.ndim != 2:
                raise InputError(f"candidate_contexts[{k}]: expected c x 6F, got shape "
                                 f"{ctx.shape}")
            d = finger_cloud_distances(ctx.reshape(-1), cloud).reshape(len(ctx), -1)
            best.append(float(d.max(axis=1).min()))
        return cls(
            object=(records[0].object or name) if records else name, trials=n,
            successes=sum(bool(r.success) for r in records),
            grasp_types=tuple(_type_label(r.grasp_type) if r.grasp_type >= 0 else "none"
                              for r in records),
            outcomes=tuple(r.outcome for r in records), offered=offered,
            mean_candidates=mean_c,
            no_candidates=sum(r.failed_phase == "perception" for r in records),
            finger_distances=tuple(dists), best_candidate_distances=tuple(best),
            context_distances=tuple(float(d) for d, _ in (context_fit or ())),
            feature_activations=tuple(float(a) for _, a in (context_fit or ())))

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else math.nan

    @property
    def outcome_counts(self) -> dict[str, int]:
        """Outcome label -> trials, every :class:`Outcome` label (zeros included) in the
        enum's order, then any other label seen."""
        out = {o.value: 0 for o in Outcome}
        for o in self.outcomes:
            out[o] = out.get(o, 0) + 1
        return out

    @property
    def chosen_counts(self) -> dict[str, int]:
        """Grasp type label -> poses at which it was chosen (sorted by label)."""
        return {t: self.grasp_types.count(t) for t in sorted(set(self.grasp_types))}

    @property
    def measured(self) -> int:
        """Trials with finger distances (a chosen candidate and an observed cloud)."""
        return sum(bool(d) for d in self.finger_distances)

    @property
    def mean_finger_distance(self) -> float:
        """Mean finger-to-cloud distance (m) over every finger of every measured trial."""
        vals = [v for d in self.finger_distances for v in d]
        return float(np.mean(vals)) if vals else math.nan

    @property
    def off_cloud(self) -> int:
        """Measured trials whose farthest finger is more than :data:`OFF_CLOUD_DISTANCE`
        off the observed cloud."""
        return sum(bool(d) and max(d) > OFF_CLOUD_DISTANCE for d in self.finger_distances)

    @property
    def candidates_measured(self) -> int:
        """Trials with candidates and an observed cloud (finite
        ``best_candidate_distances``)."""
        return sum(math.isfinite(d) for d in self.best_candidate_distances)

    @property
    def all_off_cloud(self) -> int:
        """Trials in which every candidate has a finger more than
        :data:`OFF_CLOUD_DISTANCE` off the observed cloud."""
        return sum(math.isfinite(d) and d > OFF_CLOUD_DISTANCE
                   for d in self.best_candidate_distances)

    @property
    def median_context_distance(self) -> float:
        """Median of the finite :attr:`context_distances` (NaN when none)."""
        v = [d for d in self.context_distances if math.isfinite(d)]
        return float(np.median(v)) if v else math.nan

    @property
    def median_feature_activation(self) -> float:
        """Median of the finite :attr:`feature_activations` (NaN when none)."""
        v = [a for a in self.feature_activations if math.isfinite(a)]
        return float(np.median(v)) if v else math.nan

    def to_dict(self) -> dict[str, Any]:
        """The row as JSON-compatible data (:meth:`from_dict` reads it back)."""
        return {
            "object": self.object, "trials": self.trials, "successes": self.successes,
            "success_rate": _finite_or_none(self.success_rate),
            "grasp_types": list(self.grasp_types), "outcomes": list(self.outcomes),
            "outcome_counts": self.outcome_counts, "chosen_counts": self.chosen_counts,
            "offered": dict(self.offered),
            "mean_candidates": {k: _finite_or_none(v) for k, v in self.mean_candidates.items()},
            "no_candidates": self.no_candidates,
            "finger_distances": [list(d) for d in self.finger_distances],
            "mean_finger_distance": _finite_or_none(self.mean_finger_distance),
            "off_cloud": self.off_cloud, "off_cloud_distance": OFF_CLOUD_DISTANCE,
            "best_candidate_distances": [_finite_or_none(v)
                                         for v in self.best_candidate_distances],
            "candidates_measured": self.candidates_measured,
            "all_off_cloud": self.all_off_cloud,
            "context_distances": [_finite_or_none(v) for v in self.context_distances],
            "feature_activations": [_finite_or_none(v) for v in self.feature_activations],
            "median_context_distance": _finite_or_none(self.median_context_distance),
            "median_feature_activation": _finite_or_none(self.median_feature_activation),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalRow:
        """A row from :meth:`to_dict`'s data (derived entries are recomputed, not read).

        Raises:
            InputError: a missing or malformed entry.
        """
        try:
            return cls(
                object=str(d["object"]), trials=int(d["trials"]),
                successes=int(d["successes"]),
                grasp_types=tuple(str(t) for t in d["grasp_types"]),
                outcomes=tuple(str(o) for o in d["outcomes"]),
                offered={str(k): int(v) for k, v in d.get("offered", {}).items()},
                mean_candidates={str(k): math.nan if v is None else float(v)
                                 for k, v in d.get("mean_candidates", {}).items()},
                no_candidates=int(d.get("no_candidates", 0)),
                finger_distances=tuple(tuple(float(v) for v in x)
                                       for x in d.get("finger_distances", ())),
                best_candidate_distances=tuple(
                    math.nan if v is None else float(v)
                    for v in d.get("best_candidate_distances", ())),
                context_distances=tuple(math.nan if v is None else float(v)
                                        for v in d.get("context_distances", ())),
                feature_activations=tuple(math.nan if v is None else float(v)
                                          for v in d.get("feature_activations", ())))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"not an evaluation row: {type(exc).__name__}: {exc}") from None


@dataclass(frozen=True)
class EvalResult:
    """A Table-1-like evaluation.

    Attributes:
        run_dir: the evaluated run.
        rows: one per object.
        records: every evaluation trial (empty when read back with :meth:`from_dict`).
        object_set: the label of the object set (``unseen``, ``unseen_wide``, ``training``,
            a file's stem, ``custom``), as in the default output names.
        contact_sheet: the contact sheet written, if any.
        recording: the Rerun recording written, if any.
    """

    run_dir: pathlib.Path
    rows: tuple[EvalRow, ...]
    records: tuple[TrialRecord, ...]
    object_set: str = ""
    contact_sheet: pathlib.Path | None = None
    recording: pathlib.Path | None = None

    @property
    def success_rate(self) -> float:
        n = sum(r.trials for r in self.rows)
        return sum(r.successes for r in self.rows) / n if n else math.nan

    def format(self, paper_overall: float | None = 90.0) -> str:
        """Three tables, at most 100 columns wide: outcomes, grasp types (chosen and
        offered) and candidate quality, one line per object."""
        names = [_cut(r.object) for r in self.rows]
        width = max([len("overall")] + [len(n) for n in names])
        on = f" on {self.object_set}" if self.object_set else ""
        lines = [f"evaluation of {self.run_dir}{on} (no learning; greedy selection, "
                 f"mean theta)", ""]

        # outcomes
        order = [o.value for o in Outcome if o is not Outcome.SUCCESS]
        seen = {o for r in self.rows for o in r.outcomes}
        shown = [o for o in order if o in seen]
        shown += sorted(seen - set(order) - {Outcome.SUCCESS.value})
        widths = [max(len(o), 3) for o in shown]
        lines.append(f"{'object':<{width}}  {'success':>7}  {'rate':>6} "
                     + "".join(f" {o:>{w}}" for o, w in zip(shown, widths, strict=True)))
        for name, r in zip(names, self.rows, strict=True):
            counts = r.outcome_counts
            lines.append(f"{name:<{width}}  {f'{r.successes}/{r.trials}':>7}  "
                         f"{_pct(r.success_rate)} "
                         + "".join(f" {counts.get(o, 0):>{w}}"
                                   for o, w in zip(shown, widths, strict=True)))
        total = sum(r.trials for r in self.rows)
        succ = sum(r.successes for r in self.rows)
        paper = f"   (paper, real robot, unseen objects: {paper_overall:.0f}%)" \
            if paper_overall is not None else ""
        lines.append(f"{'overall':<{width}}  {f'{succ}/{total}':>7}  "
                     f"{_pct(self.success_rate)}{paper}")

        # grasp types: chosen, offered
        types: list[str] = []
        for r in self.rows:
            for t in (*r.offered, *r.grasp_types):
                if t != "none" and t not in types:
                    types.append(t)
        if types:
            col = 20
            lines += ["", "grasp types per object: chosen (poses), offered (trials with a "
                          "candidate of the type),", "mean candidates of the type per trial",
                      f"{'':<{width}}  " + "".join(f"{t:<{col}}" for t in types).rstrip(),
                      f"{'object':<{width}}  "
                      + "".join(f"{'chosen offered mean':<{col}}" for _ in types).rstrip()]
            for name, r in zip(names, self.rows, strict=True):
                cells = []
                for t in types:
                    mean = r.mean_candidates.get(t, math.nan)
                    m = f"{mean:4.1f}" if math.isfinite(mean) else "   -"
                    off = f"{r.offered.get(t, 0)}/{r.trials}"
                    cells.append(f"{r.grasp_types.count(t):>6} {off:>7} {m:>4}".ljust(col))
                lines.append(f"{name:<{width}}  " + "".join(cells).rstrip())

        # candidate quality
        mm = OFF_CLOUD_DISTANCE * 1000
        lines += ["", "candidates: trials where Algorithm 1 found none, or only candidates with "
                      f"a finger more than {mm:g} mm", "off the observed cloud (all off cloud); "
                      "the chosen candidate's fingers against the cloud (mean", "distance to "
                      f"its nearest point; trials with a finger more than {mm:g} mm off)",
                  f"{'object':<{width}}  {'no candidate':>12}  {'all off cloud':>13}  "
                  f"{'mean distance':>13}  {'chosen off cloud':>16}"]
        for name, r in zip(names, self.rows, strict=True):
            d = r.mean_finger_distance
            dist = f"{1000 * d:.1f} mm" if math.isfinite(d) else "-"
            off = f"{r.off_cloud}/{r.measured}" if r.measured else "-"
            every = f"{r.all_off_cloud}/{r.candidates_measured}" if r.candidates_measured \
                else "-"
            lines.append(f"{name:<{width}}  {f'{r.no_candidates}/{r.trials}':>12}  "
                         f"{every:>13}  {dist:>13}  {off:>16}")

        # the lower level's reach
        if any(r.context_distances for r in self.rows):
            lines += ["", "the chosen candidate's context against the chosen type's training "
                          "contexts: distance to", "the nearest (in the policy's feature "
                          "bandwidths) and the policy's largest feature there", "(1 at a "
                          "centre; near 0 its mean is its bias alone), medians over the poses",
                      f"{'object':<{width}}  {'distance':>8}  {'largest feature':>15}"]
            for name, r in zip(names, self.rows, strict=True):
                d, a = r.median_context_distance, r.median_feature_activation
                lines.append(f"{name:<{width}}  {d:8.2f}  {a:15.3f}" if math.isfinite(d)
                             else f"{name:<{width}}  {'-':>8}  {'-':>15}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-compatible data: the rows, the overall success, the outputs
        written, and one summary per trial (``json.dumps`` writes it; NaN is ``null``)."""
        trials = []
        for rec in self.records:
            trials.append({
                "trial": rec.trial, "object": rec.object,
                "pose": None if rec.pose is None else list(rec.pose),
                "grasp_type": _type_label(rec.grasp_type) if rec.grasp_type >= 0 else "none",
                "outcome": rec.outcome, "success": bool(rec.success), "reason": rec.reason,
                "failed_phase": rec.failed_phase, "ret": _finite_or_none(rec.ret),
                "quality": _finite_or_none(rec.quality), "num_candidates": rec.num_candidates,
                "candidate_types": [_type_label(g) for g in rec.candidate_types],
                "pred_mean": _finite_or_none(rec.pred_mean),
                "context_world": None if rec.context_world is None else list(rec.context_world),
            })
        return {
            "run_dir": str(self.run_dir), "object_set": self.object_set,
            "success_rate": _finite_or_none(self.success_rate),
            "trials": sum(r.trials for r in self.rows),
            "successes": sum(r.successes for r in self.rows),
            "rows": [r.to_dict() for r in self.rows],
            "contact_sheet": None if self.contact_sheet is None else str(self.contact_sheet),
            "recording": None if self.recording is None else str(self.recording),
            "trial_records": trials,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalResult:
        """A result from :meth:`to_dict`'s data (rows and outputs; ``records`` stays empty).

        Raises:
            InputError: a missing or malformed entry.
        """
        try:
            rows = tuple(EvalRow.from_dict(r) for r in d["rows"])
            sheet, rec = d.get("contact_sheet"), d.get("recording")
            return cls(pathlib.Path(d["run_dir"]), rows, (), str(d.get("object_set", "")),
                       None if sheet is None else pathlib.Path(sheet),
                       None if rec is None else pathlib.Path(rec))
        except (KeyError, TypeError) as exc:
            raise InputError(f"not an evaluation result: {type(exc).__name__}: {exc}") from None


def _pct(x: float) -> str:
    return f"{100 * x:5.1f}%" if math.isfinite(x) else "    - "


def _cut(name: str) -> str:
    return name if len(name) <= _NAME_WIDTH else name[: _NAME_WIDTH - 1] + "~"


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def object_set_label(objects: str | Sequence[str]) -> str:
    """The name of an object set in output file names: the set's name (``unseen``,
    ``unseen_wide``, ``training``, a built-in object), a single file's stem, or
    ``custom``."""
    if isinstance(objects, str):
        items: Sequence[str] = (objects,)
    else:
        items = tuple(objects)
    if len(items) != 1:
        return "custom"
    item = str(items[0])
    label = pathlib.Path(item).stem if pathlib.Path(item).suffix else item
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("._") or "custom"


def evaluate_learner(learner: HierarchicalLearner, object_names: Sequence[str], poses: int,
                     seed: int, *, observers: Sequence[Observer] = ()
                     ) -> tuple[tuple[EvalRow, ...], tuple[TrialRecord, ...]]:
    """Runs ``poses`` greedy, non-learning trials per object with ``learner``.

    Args:
        learner: the learned state (not changed).
        object_names: the objects, one row each.
        poses: trials per object.
        seed: seed of the scenes (pose ``k`` of object ``j`` from ``(seed, j, k)``).
        observers: called with each trial's artifacts right after the trial, before the
            next one resets the scene (with the running success rate and mean absolute GP
            error over the evaluation trials so far). An observer that raises is dropped
            with a warning; the evaluation goes on.

    Returns:
        One row per object and every trial's record.
    """
    rows = []
    records: list[TrialRecord] = []
    live = list(observers)
    errors: list[float] = []
    k_trial = 0
    types = [int(g) for g in sorted(learner.models)]
    for j, name in enumerate(object_names):
        outs: list[TrialRecord] = []
        clouds: list[np.ndarray | None] = []
        cand_ctx: list[np.ndarray | None] = []
        fits: list[tuple[float, float]] = []
        for k in range(poses):
            env_seed = int(np.random.SeedSequence([int(seed), j, k]).generate_state(1)[0] >> 1)
            out = learner.run_trial(k_trial, learn=False, greedy=True, object_name=name,
                                    env_seed=env_seed)
            rec = out.record
            outs.append(rec)
            obs = out.artifacts.observation
            clouds.append(None if obs is None else np.asarray(obs.points, dtype=np.float64))
            cand_ctx.append(np.asarray(out.artifacts.candidate_contexts, dtype=np.float64))
            fits.append(_context_fit(learner, rec))
            if math.isfinite(rec.pred_mean):
                errors.append(abs(rec.pred_mean - rec.ret))
            if live:
                done = [*records, *outs]
                art = replace(out.artifacts,
                              success_rate=sum(r.success for r in done) / len(done),
                              gp_error=float(np.mean(errors)) if errors else math.nan)
                for ob in list(live):
                    try:
                        ob(art)
                    except Exception as exc:  # noqa: BLE001 - review must not stop the table
                        warnings.warn(f"observer {ob!r} failed on evaluation trial {k_trial} "
                                      f"and is dropped: {type(exc).__name__}: {exc}",
                                      stacklevel=1)
                        live.remove(ob)
            k_trial += 1
        records.extend(outs)
        rows.append(EvalRow.from_records(name, outs, clouds, types, cand_ctx, fits))
    return tuple(rows), tuple(records)


def _context_fit(learner: HierarchicalLearner, rec: TrialRecord) -> tuple[float, float]:
    """:func:`policy_context_fit` of a trial's chosen candidate under its type's policy and
    return-model data (NaNs when no candidate was chosen)."""
    model = learner.models.get(int(rec.grasp_type)) if rec.grasp_type >= 0 else None
    if model is None or rec.context is None:
        return math.nan, math.nan
    train = model.gp.train_Z_raw[:, THETA_DIM:].detach().cpu().numpy()
    return policy_context_fit(model.policy.features, train, rec.context)


class _SheetCapture:
    """An evaluation observer that renders the simulator's scene after each trial."""

    def __init__(self, env: Any, tile_size: tuple[int, int]) -> None:
        self.env = env
        self.tile_size = tile_size
        self.shots: list[tuple[TrialRecord, np.ndarray | None]] = []

    def __call__(self, art: TrialArtifacts) -> None:
        image = None
        if art.observation is not None:  # the scene exists (observe did not fail)
            from hgrasp_torch.exceptions import HGraspError
            from hgrasp_torch.sim.render import render_grasp

            try:
                image = render_grasp(self.env, *self.tile_size)
            except HGraspError as exc:
                warnings.warn(f"no picture of evaluation trial {art.record.trial}: {exc}",
                              stacklevel=1)
        self.shots.append((art.record, image))

    def write(self, path: pathlib.Path, names: Sequence[str], poses: int, title: str
              ) -> pathlib.Path:
        from hgrasp_torch.viz.contact_sheet import SheetTile, write_contact_sheet

        tiles = []
        for j, name in enumerate(names):
            row = []
            for k, (rec, image) in enumerate(self.shots[j * poses:(j + 1) * poses]):
                g = _type_label(rec.grasp_type) if rec.grasp_type >= 0 else "no grasp"
                what = rec.outcome
                if rec.failed_phase and rec.failed_phase != "execution":
                    what = f"{rec.outcome} ({rec.failed_phase})"
                row.append(SheetTile(image, f"{rec.object or name}  pose {k + 1}\n{g}: {what}",
                                     bool(rec.success)))
            tiles.append(row)
        return write_contact_sheet(tiles, path, title=title, tile_size=self.tile_size).path


def output_path(value: bool | str | os.PathLike[str], default: pathlib.Path, what: str
                 ) -> pathlib.Path | None:
    """The file to write for an output option (``False``: none, ``True``: ``default``),
    checked before any trial runs: its folder is created and must be writable."""
    if value is False or value is None:
        return None
    path = default if value is True else pathlib.Path(value)
    if path.is_dir():
        raise InputError(f"{what} {str(path)!r} is a directory; expected a file name")
    writable_folder(path.parent, f"{what} {str(path)!r}: its folder")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"{what} {str(path)!r} cannot be written (permission denied)")
    return path


def writable_folder(folder: pathlib.Path, what: str) -> None:
    """Creates ``folder`` and checks that it can be written, before any work is done.

    Raises:
        InputError: it cannot be created, or not written (a read-only file system, no
            permission).
    """
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what} {str(folder)!r} cannot be created ({exc.strerror})") from None
    if not os.access(folder, os.W_OK):
        raise InputError(f"{what} {str(folder)!r} cannot be written (a read-only file "
                         "system or no permission)")


def evaluate_run(run: str | os.PathLike[str], *, objects: str | Sequence[str] | None = None,
                 poses: int | None = None, seed: int = 12345,
                 contact_sheet: bool | str | os.PathLike[str] = False,
                 record: bool | str | os.PathLike[str] = False,
                 tile_size: tuple[int, int] = (320, 240)) -> EvalResult:
    """Evaluates the latest state of ``run`` on an object set.

    Args:
        run: a run directory with at least its initial checkpoint.
        objects: ``"unseen"`` / ``"unseen_wide"`` / ``"training"`` or a list of URDF / mesh
            paths (default: the run's ``eval.objects``).
        poses: poses per object (default: the run's ``eval.poses``).
        seed: seed of the evaluation scenes.
        contact_sheet: write a contact sheet of the trials: ``True`` for
            ``RUN/eval_<set>_contact_sheet.png``, or the PNG's path.
        record: write a Rerun recording of the trials: ``True`` for ``RUN/eval_<set>.rrd``,
            or the recording's path (an existing file is replaced). The trials are logged
            with the rollouts' link traces when the run's ``record.trace`` is on.
        tile_size: ``(width, height)`` of each contact-sheet picture (pixels).

    Raises:
        RunStoreError: not a run, or no checkpoint to evaluate.
        AssetError: an object file cannot be loaded.
        InputError: a tile size under 16 pixels, or an output that cannot be written.
    """
    from hgrasp_torch.learning.run import limit_threads, make_environment

    run = pathlib.Path(run)
    tw, th = (int(v) for v in tile_size)
    if tw < 16 or th < 16:
        raise InputError(f"tile_size: expected at least 16 x 16 pixels, got {tile_size}")
    with RunStore.open(run) as store:
        config = config_from_store(store.config_yaml)
        _, state = store.final_state()
        recording_id = store.get_meta("recording_id") or f"hgrasp-{run.resolve().name}"
    objs = config.eval.objects if objects is None else objects
    if isinstance(objs, list):
        objs = tuple(objs)
    label = object_set_label(objs)
    sheet_path = output_path(contact_sheet, run / f"eval_{label}_contact_sheet.png",
                              "contact sheet")
    rrd_path = output_path(record, run / f"eval_{label}.rrd", "recording")
    k = config.eval.poses if poses is None else poses
    recording = rrd_path is not None
    cfg = replace(config, env=replace(config.env, objects=objs, obstacles=False),
                  record=replace(config.record, rerun=recording,
                                 trace=recording and config.record.trace))
    limit_threads(cfg.threads)
    env = make_environment(cfg, seed=seed, objects=objs)
    closers: list[Callable[[], None]] = []
    try:
        learner = HierarchicalLearner.from_state_dict(env, cfg, state)
        names = list(getattr(env, "object_names", None) or sorted(getattr(env, "objects", {})))
        if not names:
            raise RunStoreError("the evaluation environment lists no objects (object_names)")
        observers: list[Observer] = []
        capture = _SheetCapture(env, (tw, th)) if sheet_path is not None else None
        if capture is not None:
            observers.append(capture)
        if rrd_path is not None:
            logger, close = _open_eval_logger(rrd_path, f"{recording_id}-eval-{label}-"
                                              f"{time.time_ns()}", cfg, env)
            closers.append(close)
            observers.append(logger)
        rows, records = evaluate_learner(learner, names, k, seed, observers=observers)
        if capture is not None and sheet_path is not None:
            succ = sum(r.successes for r in rows)
            total = sum(r.trials for r in rows)
            title = (f"{run.name}: {label}, {succ}/{total} successes (greedy selection, "
                     f"mean theta, eval seed {seed})")
            sheet_path = capture.write(sheet_path, [r.object for r in rows], k, title)
    finally:
        for close in closers:
            close()
        close_env = getattr(env, "close", None)
        if callable(close_env):
            close_env()
    return EvalResult(run, rows, records, label, sheet_path, rrd_path)


def _open_eval_logger(path: pathlib.Path, recording_id: str, config: Any, env: Any
                      ) -> tuple[Observer, Callable[[], None]]:
    """A :class:`~hgrasp_torch.viz.rerun_logger.RerunTrialLogger` writing ``path``, set up
    as the learning run's recording is (table, grasp-type legend, robot meshes)."""
    from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, open_run_recording
    from hgrasp_torch.viz.session import robot_of

    rec = open_run_recording(str(path), recording_id)
    logger = RerunTrialLogger(rec, trace_stride=config.record.trace_stride,
                              robot=robot_of(env, config))
    logger.log_setup(list(env.grasp_types))
    if config.record.trace:
        logger.log_robot()

    def close() -> None:
        rec.flush()
        rec.disconnect()

    return logger, close
