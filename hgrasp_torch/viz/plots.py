"""Learning curves of runs: success rate and GP estimation error over trials (Fig. 4b, 4c).

Both curves are trailing moving averages over ``window`` trials (fewer at the start):

- success rate: mean of ``success`` (1 for ``Outcome.SUCCESS``, else 0);
- GP estimation error: mean of ``|pred_mean - R|``, where ``pred_mean`` is the return the
  chosen grasp type's GP predicted for the chosen candidate *before* the trial (moment
  matched over the policy, eq. 16) and ``R`` the realised return. Trials without a
  prediction (they failed before selection) are skipped.

Example::

    from hgrasp_torch.learning.store import read_trials
    curves = learning_curves(read_trials("runs/a"), window=20)
    write_report({"REPS+UCB": read_trials("runs/a")}, "runs/a/report")
"""

from __future__ import annotations

import csv
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from hgrasp_torch.learning.records import TrialRecord

__all__ = [
    "LearningCurves",
    "ReportFiles",
    "moving_average",
    "learning_curves",
    "write_report",
    "plot_curves",
    "block_success",
    "block_gp_error",
    "write_seed_band",
    "FIG4_PAPER",
    "FIG10_PAPER",
]


class LearningCurves(NamedTuple):
    """Per-trial series of one run (all length ``n``).

    Attributes:
        trials: ``n`` trial indices.
        success: ``n`` 0/1 success.
        ret: ``n`` realised returns R.
        pred_mean: ``n`` GP predictions before the trial (NaN where none).
        abs_error: ``n`` ``|pred_mean - R|`` (NaN where no prediction).
        success_rate: ``n`` moving-window success rate.
        gp_error: ``n`` moving-window mean absolute GP error (NaN until one exists).
    """

    trials: np.ndarray
    success: np.ndarray
    ret: np.ndarray
    pred_mean: np.ndarray
    abs_error: np.ndarray
    success_rate: np.ndarray
    gp_error: np.ndarray


class ReportFiles(NamedTuple):
    """Paths written by :func:`write_report`."""

    success_png: pathlib.Path
    gp_error_png: pathlib.Path
    csv: pathlib.Path


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` finite values of ``x`` (``n`` -> ``n``).

    NaN entries are skipped; an entry with no finite value in its window is NaN.
    """
    x = np.asarray(x, dtype=float)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    finite = np.isfinite(x)
    vals = np.where(finite, x, 0.0)
    csum = np.concatenate([[0.0], np.cumsum(vals)])
    ccount = np.concatenate([[0], np.cumsum(finite)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(0, idx - window)
    s = csum[idx] - csum[lo]
    c = ccount[idx] - ccount[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def learning_curves(records: Sequence[TrialRecord], window: int = 20) -> LearningCurves:
    """Success-rate and GP-error curves of one run's trials."""
    trials = np.array([r.trial for r in records], dtype=int)
    success = np.array([1.0 if r.success else 0.0 for r in records])
    ret = np.array([r.ret for r in records], dtype=float)
    pred = np.array([r.pred_mean for r in records], dtype=float)
    abs_err = np.abs(pred - ret)
    return LearningCurves(
        trials=trials,
        success=success,
        ret=ret,
        pred_mean=pred,
        abs_error=abs_err,
        success_rate=moving_average(success, window),
        gp_error=moving_average(abs_err, window),
    )


def plot_curves(curves: Mapping[str, LearningCurves], which: str, ax=None,
                paper: float | None = None, window: int | None = None):
    """Draws ``which`` (``"success_rate"`` or ``"gp_error"``) of several runs on ``ax``.

    With ``window``, each curve starts at its ``window``-th trial, where the moving window
    is full: before it the rate of the first few trials (0 or 100 % after one) is noise.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6, 4))
    for label, c in curves.items():
        y = np.array(getattr(c, which), dtype=float)
        if window is not None:
            y[: max(0, min(window, len(y)) - 1)] = np.nan
        ax.plot(c.trials, 100 * y if which == "success_rate" else y,
                label=label if len(curves) <= 12 else None)
    ax.set_xlabel("trial")
    if which == "success_rate":
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 100)
        if paper is not None:
            ax.axhline(paper, color="grey", ls="--", lw=0.8, label=f"paper {paper:.1f}%")
    else:
        ax.set_ylabel("GP mean absolute error |E[R] - R|")
    ax.grid(alpha=0.3)
    if len(curves) <= 12:  # a sweep's dozens of runs: the curves over seeds are the legend
        ax.legend(fontsize=8)
    return ax


def write_report(
    runs: Mapping[str, Sequence[TrialRecord]],
    out_dir: str | os.PathLike[str],
    window: int = 20,
) -> ReportFiles:
    """Writes ``success_rate.png``, ``gp_error.png`` and ``curves.csv`` under ``out_dir``.

    Args:
        runs: label -> the run's committed trials.
        out_dir: created if missing.
        window: moving-average window (trials).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    curves = {label: learning_curves(recs, window) for label, recs in runs.items()}

    fig, ax = plt.subplots(figsize=(6, 4))
    plot_curves(curves, "success_rate", ax=ax, paper=94.1, window=window)
    ax.set_title(f"Grasp success rate (the last {window} trials)")
    fig.tight_layout()
    success_png = out / "success_rate.png"
    fig.savefig(success_png, dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    plot_curves(curves, "gp_error", ax=ax, window=window)
    ax.set_title(f"GP estimation error (the last {window} trials)")
    fig.tight_layout()
    gp_png = out / "gp_error.png"
    fig.savefig(gp_png, dpi=120)
    plt.close(fig)

    csv_path = out / "curves.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "trial", "success", "R", "pred_mean", "abs_error",
                    "success_rate", "gp_error"])
        for label, c in curves.items():
            for i in range(len(c.trials)):
                w.writerow([
                    label, int(c.trials[i]), int(c.success[i]), _fmt(c.ret[i]),
                    _fmt(c.pred_mean[i]), _fmt(c.abs_error[i]), _fmt(c.success_rate[i]),
                    _fmt(c.gp_error[i]),
                ])
    return ReportFiles(success_png, gp_png, csv_path)


def _fmt(x: float) -> str:
    return "" if not math.isfinite(float(x)) else f"{float(x):.6g}"


def _block_mean(records: Sequence[TrialRecord], value, block: int,  # noqa: ANN001
                trials: int | None) -> np.ndarray:
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    n = trials if trials is not None else max((r.trial for r in records), default=-1) + 1
    k = max(1, math.ceil(n / block))
    total, count = np.zeros(k), np.zeros(k)
    for r in records:
        v = value(r)
        if 0 <= r.trial < n and math.isfinite(v):
            total[r.trial // block] += v
            count[r.trial // block] += 1
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def block_success(records: Sequence[TrialRecord], block: int = 20,
                  trials: int | None = None) -> np.ndarray:
    """Success rate per consecutive block of ``block`` trials (``ceil(trials / block)``;
    NaN for blocks the run has not reached)."""
    return _block_mean(records, lambda r: float(r.success), block, trials)


def block_gp_error(records: Sequence[TrialRecord], block: int = 20,
                   trials: int | None = None) -> np.ndarray:
    """Mean ``|E[R] - R|`` per block of ``block`` trials over the trials that had a
    prediction (NaN for a block with none)."""
    return _block_mean(records, lambda r: abs(float(r.pred_mean) - float(r.ret)), block,
                       trials)


#: The paper's Fig. 4(b): 67.5 % success at the start, 94.1 % after 400 trials.
FIG4_PAPER: tuple[tuple[float, float], ...] = ((0.0, 67.5), (400.0, 94.1))
#: The paper's Fig. 10(b), the refinement on the bag: 40 % in trials 1-10, 80 % in 21-30
#: (drawn at the blocks' centres).
FIG10_PAPER: tuple[tuple[float, float], ...] = ((5.0, 40.0), (25.0, 80.0))


def write_seed_band(
    curves: Sequence[Any],
    path: str | os.PathLike[str],
    which: str = "success",
    paper: Sequence[tuple[float, float]] | None = FIG4_PAPER,
    paper_label: str = "paper",
) -> pathlib.Path:
    """Fig. 4(b) (``which="success"``) or 4(c) (``"gp_error"``) over seeds: per
    configuration, the mean per block of trials across its runs, a band of one standard
    deviation and (success) the seeds' minimum and maximum.

    Args:
        curves: one :class:`hgrasp_torch.learning.compare.BlockCurves` per configuration.
        path: PNG to write.
        which: ``"success"`` or ``"gp_error"``.
        paper: the paper's figures to draw as markers on the success plot, ``(trial,
            percent)`` pairs, or None. Default: Fig. 4(b), 67.5 % at the start and 94.1 %
            after 400 trials; :data:`FIG10_PAPER` is the refinement's 40 % in trials 1-10
            and 80 % in trials 21-30 (Fig. 10(b)).
        paper_label: the markers' legend entry, followed by their percentages.
    """
    if which not in ("success", "gp_error"):
        raise ValueError(f"which must be 'success' or 'gp_error', got {which!r}")
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    scale = 100.0 if which == "success" else 1.0
    block = curves[0].block if curves else 1
    for c in curves:
        x = (c.start + c.stop) / 2.0
        mean = getattr(c, f"{which}_mean") * scale
        sd = getattr(c, f"{which}_sd") * scale
        (line,) = ax.plot(x, mean, lw=2, label=f"{c.label} (mean of {int(c.seeds.max())} "
                                                f"seeds)")
        ax.fill_between(x, mean - sd, mean + sd, color=line.get_color(), alpha=0.2, lw=0)
        if which == "success":
            ax.plot(x, c.success_min * scale, color=line.get_color(), lw=0.8, ls=":")
            ax.plot(x, c.success_max * scale, color=line.get_color(), lw=0.8, ls=":")
    ax.set_xlabel("trial")
    if which == "success":
        if paper:
            ax.plot([t for t, _ in paper], [v for _, v in paper], "k*", ms=10,
                    label=f"{paper_label}: " + " -> ".join(f"{v:g}" for _, v in paper) + " %")
        ax.set_ylabel(f"success rate per {block} trials (%)")
        ax.set_ylim(0, 102)
        ax.set_title("Grasp success rate over seeds (band: 1 sd; dotted: min / max)")
        ax.legend(loc="best", fontsize=8)
    else:
        ax.set_ylabel(f"GP error |E[R] - R| per {block} trials")
        ax.set_ylim(bottom=0)
        ax.set_title("GP estimation error over seeds (band: 1 sd)")
        ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
