"""What a run's trials say about its selection and its predictions, read from the run store.

Every function here takes the committed :class:`~hgrasp_torch.learning.store.TrialRecord`
list of one run (``RunStore.trials()``) and computes, without any model or physics:

- :func:`selection_by_block`: per block of trials, how often the upper level chose the
  object's own grasp type (the one the object was designed for), and each type's share;
- :func:`type_by_object`: for every (object, chosen type) pair, tries and successes;
- :func:`own_type_success`: per grasp type and block, its success on its own objects (the
  lower level's part of the success rate);
- :func:`calibration`: whether the GP's predictions before each trial were right: predicted
  against observed return per bin of prediction, and how often the return fell within one
  and two predicted standard deviations;
- :func:`seed_table`: the headline figures of several runs (trials 1-50, the last 100,
  overall, own type chosen), with their mean, spread and minimum.

``hgrasp report`` prints these and writes them as CSV. The own grasp type of a trial's
object is the one the environment reported (``TrialRecord.own_grasp_type``); stores written
before it was recorded fall back to the simulator's object table by name.
"""

from __future__ import annotations

import csv
import math
import pathlib
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hgrasp_torch.environment import GraspType
from hgrasp_torch.learning.records import TrialRecord

__all__ = [
    "own_type_of",
    "SelectionBlock",
    "selection_by_block",
    "TypeObjectCell",
    "type_by_object",
    "OwnTypeBlock",
    "own_type_success",
    "own_type_success_by_object",
    "CollisionRow",
    "collision_readback",
    "format_collision_rows",
    "CalibrationBin",
    "Calibration",
    "calibration",
    "format_diagnostics",
    "write_diagnostics_csv",
    "SeedRow",
    "seed_table",
    "format_seed_table",
    "has_short_run",
    "SHORT_RUN",
]


def own_type_of(record: TrialRecord) -> int:
    """The grasp type value the trial's object was designed for, or -1 if it has none."""
    if record.own_grasp_type >= 0:
        return int(record.own_grasp_type)
    from hgrasp_torch.sim.objects import ALL_OBJECTS

    spec = ALL_OBJECTS.get(record.object)
    return -1 if spec is None or spec.grasp_type is None else int(spec.grasp_type)


def _label(g: int) -> str:
    try:
        return GraspType(g).label
    except ValueError:
        return "none"


@dataclass(frozen=True)
class SelectionBlock:
    """The upper level's choices in trials ``start .. stop - 1`` (0-based).

    Attributes:
        start, stop: the block's trial range.
        trials: trials in the block whose object has an own grasp type and that reached
            selection.
        own_chosen: of those, trials where the chosen type was the object's own.
        chosen: chosen grasp type label -> count (all trials of the block that selected).
        success: successes in the block (all trials).
        total: all trials of the block.
    """

    start: int
    stop: int
    trials: int
    own_chosen: int
    chosen: Mapping[str, int]
    success: int
    total: int

    @property
    def own_rate(self) -> float:
        return self.own_chosen / self.trials if self.trials else math.nan

    @property
    def success_rate(self) -> float:
        return self.success / self.total if self.total else math.nan


def _blocks(records: Sequence[TrialRecord], block: int) -> list[tuple[int, int, list]]:
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    n = max((r.trial for r in records), default=-1) + 1
    out = []
    for lo in range(0, n, block):
        out.append((lo, min(lo + block, n), [r for r in records if lo <= r.trial < lo + block]))
    return out


def selection_by_block(records: Sequence[TrialRecord], block: int = 50
                       ) -> tuple[SelectionBlock, ...]:
    """Chosen grasp type against the object's own type, per block of ``block`` trials."""
    out = []
    for lo, hi, rs in _blocks(records, block):
        chosen: dict[str, int] = {}
        n_own = own = 0
        for r in rs:
            if r.grasp_type < 0:
                continue
            chosen[_label(r.grasp_type)] = chosen.get(_label(r.grasp_type), 0) + 1
            g_own = own_type_of(r)
            if g_own >= 0:
                n_own += 1
                own += int(r.grasp_type == g_own)
        out.append(SelectionBlock(lo, hi, n_own, own, dict(sorted(chosen.items())),
                                  sum(int(r.success) for r in rs), len(rs)))
    return tuple(out)


@dataclass(frozen=True)
class TypeObjectCell:
    """Tries and successes of one grasp type on one object."""

    object: str
    grasp_type: str
    own: bool
    tries: int
    successes: int


def type_by_object(records: Sequence[TrialRecord], start: int = 0, stop: int | None = None
                   ) -> tuple[TypeObjectCell, ...]:
    """Every (object, chosen grasp type) pair of trials ``start .. stop - 1``, sorted."""
    cells: dict[tuple[str, int], list[int]] = {}
    own: dict[str, int] = {}
    for r in records:
        if r.trial < start or (stop is not None and r.trial >= stop) or r.grasp_type < 0:
            continue
        c = cells.setdefault((r.object, r.grasp_type), [0, 0])
        c[0] += 1
        c[1] += int(r.success)
        own[r.object] = own_type_of(r)
    return tuple(TypeObjectCell(o, _label(g), own.get(o, -1) == g, t, s)
                 for (o, g), (t, s) in sorted(cells.items()))


@dataclass(frozen=True)
class GroupSuccess:
    """Successes and outcomes of the trials of one object or one chosen grasp type."""

    name: str
    trials: int
    successes: int
    outcomes: Mapping[str, int]

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else math.nan


def success_by(records: Sequence[TrialRecord], key: str) -> tuple[GroupSuccess, ...]:
    """Per object (``key="object"``) or per chosen grasp type (``"grasp_type"``; ``none``
    for trials that chose none): trials, successes and the outcomes, sorted by name."""
    if key not in ("object", "grasp_type"):
        raise ValueError(f"key must be 'object' or 'grasp_type', got {key!r}")
    groups: dict[str, list[TrialRecord]] = {}
    for r in records:
        name = r.object if key == "object" else (_label(r.grasp_type) if r.grasp_type >= 0
                                                  else "none")
        groups.setdefault(name, []).append(r)
    out = []
    for name in sorted(groups):
        recs = groups[name]
        outcomes: dict[str, int] = {}
        for r in recs:
            outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        out.append(GroupSuccess(name, len(recs), sum(bool(r.success) for r in recs),
                                dict(sorted(outcomes.items(), key=lambda kv: -kv[1]))))
    return tuple(out)


@dataclass(frozen=True)
class CollisionRow:
    """Trials of one collision reading: how many, how many collided, how many succeeded."""

    reading: str
    trials: int
    collisions: int
    successes: int

    @property
    def collision_rate(self) -> float:
        return self.collisions / self.trials if self.trials else math.nan


def collision_readback(records: Sequence[TrialRecord], start: int = 0,
                       stop: int | None = None) -> tuple[CollisionRow, ...]:
    """What the collision cost said against what happened, trials ``start .. stop - 1``.

    Rows: the chosen candidate's cost (``collision_cost``) zero or positive, and the
    executed theta's planned clearance from the table and boxes below 0, 0-5 mm and from
    5 mm. Trials without the readings (stores from before they were recorded, trials that
    failed before execution) are left out; no rows when none has them.
    """
    hi = math.inf if stop is None else stop
    sub = [r for r in records if start <= r.trial < hi]

    def row(name: str, keep: Sequence[TrialRecord]) -> CollisionRow:
        return CollisionRow(name, len(keep), sum(r.outcome == "collision" for r in keep),
                            sum(bool(r.success) for r in keep))

    cost = [r for r in sub if math.isfinite(r.collision_cost)]
    clear = [r for r in sub if not math.isnan(r.clearance)]
    out = []
    if cost:
        out += [row("chosen cost = 0", [r for r in cost if r.collision_cost == 0]),
                row("chosen cost > 0", [r for r in cost if r.collision_cost > 0])]
    if clear:
        out += [row("clearance < 0", [r for r in clear if r.clearance < 0]),
                row("clearance 0-5 mm", [r for r in clear if 0 <= r.clearance < 0.005]),
                row("clearance >= 5 mm", [r for r in clear if r.clearance >= 0.005])]
    return tuple(out)


def format_collision_rows(rows: Sequence[CollisionRow], indent: str = "") -> list[str]:
    """One text line per :func:`collision_readback` row (``-`` for a rate of no trials)."""
    out = []
    for c in rows:
        rate = f"{100 * c.collision_rate:5.1f} %" if c.trials else "    - "
        out.append(f"{indent}{c.reading:18s} {c.trials:5d} trials, {c.collisions:4d} collided "
                   f"({rate}), {c.successes:5d} succeeded")
    return out


@dataclass(frozen=True)
class OwnTypeBlock:
    """One grasp type on its own objects in trials ``start .. stop - 1``."""

    grasp_type: str
    start: int
    stop: int
    tries: int
    successes: int
    object: str = ""  # one object's trials (own_type_success_by_object); "" pools them

    @property
    def rate(self) -> float:
        return self.successes / self.tries if self.tries else math.nan


def _own_type_blocks(records: Sequence[TrialRecord], block: int, by_object: bool
                     ) -> tuple[OwnTypeBlock, ...]:
    """Per block, success of the trials that chose the object's own type, grouped by that
    type (``by_object=False``) or by object (each with its own type)."""
    own = {id(r): own_type_of(r) for r in records}
    groups = sorted({(r.object if by_object else "", own[id(r)]) for r in records
                     if own[id(r)] >= 0})
    out = []
    for lo, hi, rs in _blocks(records, block):
        for name, g in groups:
            mine = [r for r in rs if own[id(r)] == g and r.grasp_type == g
                    and (not by_object or r.object == name)]
            out.append(OwnTypeBlock(_label(g), lo, hi, len(mine),
                                    sum(int(r.success) for r in mine), object=name))
    return tuple(out)


def own_type_success(records: Sequence[TrialRecord], block: int = 50
                     ) -> tuple[OwnTypeBlock, ...]:
    """Per grasp type and block, success of trials that chose the object's own type."""
    return _own_type_blocks(records, block, by_object=False)


def own_type_success_by_object(records: Sequence[TrialRecord], block: int = 100
                               ) -> tuple[OwnTypeBlock, ...]:
    """Per object and block, success of the trials that chose the object's own type.

    :func:`own_type_success` pools a type's objects; this keeps them apart, so a policy
    that improves on one of its objects while it gets worse on the other shows as such.
    ``OwnTypeBlock.object`` names the object (objects without an own type are left out).
    """
    return _own_type_blocks(records, block, by_object=True)


@dataclass(frozen=True)
class CalibrationBin:
    """Trials whose predicted return fell in ``[lo, hi)``."""

    lo: float
    hi: float
    count: int
    mean_predicted: float
    mean_observed: float
    success_rate: float


@dataclass(frozen=True)
class Calibration:
    """How well the GP's predictions before each trial matched the returns that came.

    Attributes:
        bins: predicted against observed return per bin of the prediction.
        count: trials with a finite prediction.
        mean_abs_error: mean ``|pred_mean - R|`` (Fig. 4(c)'s error).
        within_1sd, within_2sd: share of returns within one / two predicted standard
            deviations of the prediction (a calibrated Gaussian gives 0.68 / 0.95; the
            returns are not Gaussian, 0 or a success's 1-5, so read them as a rough check).
        mean_z: mean ``(R - pred_mean) / pred_std``: above 0 the model under-predicts.
    """

    bins: tuple[CalibrationBin, ...]
    count: int
    mean_abs_error: float
    within_1sd: float
    within_2sd: float
    mean_z: float


def calibration(records: Sequence[TrialRecord], start: int = 0, stop: int | None = None,
                edges: Sequence[float] = (-math.inf, 0.5, 1.0, 1.5, 2.0, 3.0, math.inf)
                ) -> Calibration:
    """Calibration of the chosen candidates' predictions in trials ``start .. stop - 1``."""
    rs = [r for r in records if r.trial >= start and (stop is None or r.trial < stop)
          and math.isfinite(r.pred_mean)]
    pred = np.array([r.pred_mean for r in rs], dtype=float)
    std = np.array([r.pred_std for r in rs], dtype=float)
    ret = np.array([r.ret for r in rs], dtype=float)
    succ = np.array([r.success for r in rs], dtype=float)
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (pred >= lo) & (pred < hi)
        if m.any():
            bins.append(CalibrationBin(float(lo), float(hi), int(m.sum()), float(pred[m].mean()),
                                       float(ret[m].mean()), float(succ[m].mean())))
    if not len(rs):
        return Calibration(tuple(bins), 0, math.nan, math.nan, math.nan, math.nan)
    ok = std > 0
    z = (ret[ok] - pred[ok]) / std[ok]
    return Calibration(
        tuple(bins), len(rs), float(np.abs(pred - ret).mean()),
        float((np.abs(z) <= 1).mean()) if ok.any() else math.nan,
        float((np.abs(z) <= 2).mean()) if ok.any() else math.nan,
        float(z.mean()) if ok.any() else math.nan)


def _own_type_rows(blocks: Sequence[OwnTypeBlock], head: Callable[[OwnTypeBlock], str]
                   ) -> list[str]:
    """One text row per group of :func:`_own_type_blocks` (its blocks in order)."""
    groups: dict[str, list[OwnTypeBlock]] = {}
    for o in blocks:
        groups.setdefault(head(o), []).append(o)
    return [f"  {h} " + "  ".join(f"{o.successes:3d}/{o.tries:<3d}" for o in cells)
            for h, cells in sorted(groups.items())]


def format_diagnostics(records: Sequence[TrialRecord], block: int = 50) -> str:
    """The tables of this module as text, for ``hgrasp report``."""
    lines = [f"chosen grasp type against the object's own type, per {block} trials:"]
    sel = selection_by_block(records, block)
    lines.append("  trials     success  own type  " + "  ".join(
        f"{g.label:>11s}" for g in GraspType))
    for b in sel:
        lines.append(f"  {b.start + 1:4d}-{b.stop:<4d} {100 * b.success_rate:6.1f} %  "
                     f"{100 * b.own_rate:6.1f} %  " + "  ".join(
                         f"{b.chosen.get(g.label, 0):11d}" for g in GraspType))
    lines.append(f"each grasp type on its own objects (successes / tries), per {block} trials:")
    own = own_type_success(records, block)
    lines += _own_type_rows(own, lambda o: f"{o.grasp_type:11s}")
    lines.append("each object with its own grasp type (successes / tries), "
                 f"per {2 * block} trials:")
    lines += _own_type_rows(own_type_success_by_object(records, 2 * block),
                            lambda o: f"{o.object:6s} {o.grasp_type:11s}")
    for key, title in (("object", "object"), ("grasp_type", "chosen grasp type")):
        lines.append(f"success per {title} (all trials):")
        for gs in success_by(records, key):
            outs = ", ".join(f"{k} {v}" for k, v in gs.outcomes.items())
            lines.append(f"  {gs.name:16s} {gs.successes:4d} / {gs.trials:<4d} "
                         f"{100 * gs.rate:5.1f} %   {outs}")
    lines.append("tries and successes per object and chosen grasp type (own type marked *):")
    for c in type_by_object(records):
        lines.append(f"  {c.object:16s} {c.grasp_type:11s}{'*' if c.own else ' '} "
                     f"{c.successes:4d} / {c.tries}")
    n = max((r.trial for r in records), default=-1) + 1
    coll = collision_readback(records)
    if coll:
        lines.append("the collision cost against the outcome (the chosen candidate's cost; the "
                     "executed approach's planned clearance from the table and boxes):")
        lines += format_collision_rows(coll, indent="  ")
    for lo, hi in ((0, min(50, n)), (max(0, n - 100), n)):
        cal = calibration(records, lo, hi)
        lines.append(
            f"calibration of the chosen candidate's prediction, trials {lo + 1}-{hi}: "
            f"|error| {cal.mean_abs_error:.2f}, within 1 sd {100 * cal.within_1sd:.0f} %, "
            f"within 2 sd {100 * cal.within_2sd:.0f} %, mean z {cal.mean_z:+.2f}")
        for b in cal.bins:
            lines.append(f"  predicted [{b.lo:5.1f}, {b.hi:5.1f}): {b.count:4d} trials, "
                         f"mean predicted {b.mean_predicted:5.2f}, observed "
                         f"{b.mean_observed:5.2f}, success {100 * b.success_rate:5.1f} %")
    return "\n".join(lines)


def write_diagnostics_csv(runs: Mapping[str, Sequence[TrialRecord]], out: pathlib.Path,
                          block: int = 50
                          ) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path, pathlib.Path]:
    """``selection.csv`` (per run and block: success, own type chosen, each type's count),
    ``own_type.csv`` (per run, grasp type and block: successes and tries on its own
    objects), ``own_type_by_object.csv`` (the same per object, in blocks of ``2 * block``),
    ``success_by.csv`` (per run, per object and per chosen grasp type: trials, successes,
    outcomes) and ``collision.csv`` (per run, :func:`collision_readback`) in ``out``;
    returns the paths of ``selection.csv``, ``own_type.csv``, ``success_by.csv`` and
    ``own_type_by_object.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    sel_path, own_path = out / "selection.csv", out / "own_type.csv"
    by_path, by_object_path = out / "success_by.csv", out / "own_type_by_object.csv"
    with open(by_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "by", "name", "trials", "successes", "outcomes"])
        for run, recs in runs.items():
            for key in ("object", "grasp_type"):
                for gs in success_by(recs, key):
                    w.writerow([run, key, gs.name, gs.trials, gs.successes,
                                ";".join(f"{k}={v}" for k, v in gs.outcomes.items())])
    with open(out / "collision.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "reading", "trials", "collisions", "successes"])
        for run, recs in runs.items():
            for c in collision_readback(recs):
                w.writerow([run, c.reading, c.trials, c.collisions, c.successes])
    with open(sel_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "first_trial", "last_trial", "trials", "success_rate",
                    "own_type_rate", *(f"chosen_{g.label}" for g in GraspType)])
        for run, recs in runs.items():
            for b in selection_by_block(recs, block):
                w.writerow([run, b.start + 1, b.stop, b.total, f"{b.success_rate:.4f}",
                            f"{b.own_rate:.4f}", *(b.chosen.get(g.label, 0) for g in GraspType)])
    with open(own_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "grasp_type", "first_trial", "last_trial", "successes", "tries"])
        for run, recs in runs.items():
            for o in own_type_success(recs, block):
                w.writerow([run, o.grasp_type, o.start + 1, o.stop, o.successes, o.tries])
    with open(by_object_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "object", "grasp_type", "first_trial", "last_trial", "successes",
                    "tries"])
        for run, recs in runs.items():
            for o in own_type_success_by_object(recs, 2 * block):
                w.writerow([run, o.object, o.grasp_type, o.start + 1, o.stop, o.successes,
                            o.tries])
    return sel_path, own_path, by_path, by_object_path


@dataclass(frozen=True)
class SeedRow:
    """One run's headline figures (rates in [0, 1]; NaN where the run is too short)."""

    run: str
    trials: int
    first_50: float
    last_100: float
    overall: float
    own_type_last_100: float
    collisions_last_100: float = math.nan
    first_10: float = math.nan
    last_10: float = math.nan


#: Runs shorter than this (a refinement of tens of trials) have no trials 1-50 and last 100:
#: they are summarised by their first and last 10 trials.
SHORT_RUN = 100


def has_short_run(trial_counts: Iterable[int]) -> bool:
    """Whether any of the runs of these lengths is shorter than :data:`SHORT_RUN`."""
    return any(n < SHORT_RUN for n in trial_counts)


def seed_table(runs: Mapping[str, Sequence[TrialRecord]]) -> tuple[SeedRow, ...]:
    """Per run: success in trials 1-50, in the last 100 (301-400 of a 400-trial run) and
    overall, how often the object's own grasp type was chosen in the last 100, the share of
    the last 100 that ended as ``collision``, and success in the first and the last 10
    trials (the figures of a short run, such as a 30-trial refinement)."""
    rows = []
    for name, recs in runs.items():
        n = max((r.trial for r in recs), default=-1) + 1

        def rate(lo: int, hi: int, key, recs=recs) -> float:  # noqa: ANN001
            sub = [r for r in recs if lo <= r.trial < hi]
            return float(np.mean([key(r) for r in sub])) if sub else math.nan

        last = [r for r in recs if r.trial >= n - 100 and own_type_of(r) >= 0
                and r.grasp_type >= 0]
        rows.append(SeedRow(
            name, n, rate(0, 50, lambda r: r.success) if n >= 50 else math.nan,
            rate(n - 100, n, lambda r: r.success) if n >= 100 else math.nan,
            rate(0, n, lambda r: r.success),
            float(np.mean([r.grasp_type == own_type_of(r) for r in last]))
            if last and n >= 100 else math.nan,
            rate(n - 100, n, lambda r: r.outcome == "collision") if n >= 100 else math.nan,
            rate(0, 10, lambda r: r.success) if n >= 10 else math.nan,
            rate(n - 10, n, lambda r: r.success) if n >= 10 else math.nan))
    return tuple(rows)


def format_seed_table(rows: Sequence[SeedRow]) -> str:
    """The seed table with the mean, standard deviation and minimum over runs (percent).

    When every run has at least :data:`SHORT_RUN` trials: trials 1-50, the last 100,
    overall, the own grasp type and the collisions in the last 100. When one is shorter (a
    refinement of tens of trials), where those windows do not exist: the first 10, the last
    10 and overall."""
    if has_short_run(r.trials for r in rows):
        head = f"  {'run':28s} {'trials':>6s} {'1-10':>7s} {'last 10':>8s} {'overall':>8s}"
        cells = [[r.first_10, r.last_10, r.overall] for r in rows]
        fmt = "{:6.1f}% {:7.1f}% {:7.1f}%"
    else:
        head = f"  {'run':28s} {'trials':>6s} {'1-50':>7s} {'last 100':>9s} {'overall':>8s} " \
               f"{'own type (last 100)':>20s} {'collision (last 100)':>21s}"
        cells = [[r.first_50, r.last_100, r.overall, r.own_type_last_100,
                  r.collisions_last_100] for r in rows]
        fmt = "{:6.1f}% {:8.1f}% {:7.1f}% {:19.1f}% {:20.1f}%"
    lines = [head]
    for r, c in zip(rows, cells, strict=True):
        lines.append(f"  {r.run:28s} {r.trials:6d} " + fmt.format(*(100 * v for v in c)))
    if len(rows) > 1:
        cols = np.array(cells, dtype=float) * 100
        for name, f in (("mean", np.nanmean), ("std", np.nanstd), ("min", np.nanmin)):
            with warnings.catch_warnings():  # a column of short runs is all NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                v = f(cols, axis=0)
            lines.append(f"  {name + f' of {len(rows)}':28s} {'':6s} " + fmt.format(*v))
    return "\n".join(lines)
