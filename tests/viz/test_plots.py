"""Learning curves: moving averages against a plain loop, report files."""

from __future__ import annotations

import math

import numpy as np

from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.viz.plots import learning_curves, moving_average, write_report


def _loop_average(x, w):
    out = []
    for i in range(len(x)):
        win = [v for v in x[max(0, i - w + 1): i + 1] if math.isfinite(v)]
        out.append(sum(win) / len(win) if win else math.nan)
    return np.array(out)


def test_moving_average_matches_a_loop():
    rng = np.random.default_rng(1)
    for w in (1, 3, 20):
        x = rng.normal(size=57)
        x[rng.random(57) < 0.2] = np.nan
        np.testing.assert_allclose(moving_average(x, w), _loop_average(list(x), w),
                                   equal_nan=True)
    assert np.isnan(moving_average(np.array([np.nan, np.nan]), 5)).all()


def test_learning_curves_and_report(tmp_path):
    recs = [TrialRecord(trial=i, success=i >= 10, ret=float(i >= 10),
                        pred_mean=math.nan if i == 0 else 0.5) for i in range(20)]
    c = learning_curves(recs, window=5)
    assert c.success_rate[4] == 0.0 and c.success_rate[-1] == 1.0
    assert math.isnan(c.gp_error[0]) and c.gp_error[-1] == 0.5
    files = write_report({"a": recs}, tmp_path / "r", window=5)
    assert files.success_png.read_bytes()[:4] == b"\x89PNG"
    assert files.csv.read_text().count("\n") == 21


def test_block_success_counts_each_block():
    from hgrasp_torch.viz.plots import block_success

    recs = [TrialRecord(trial=i, success=(i % 4 == 0)) for i in range(10)]
    np.testing.assert_allclose(block_success(recs, block=4), [0.25, 0.25, 0.5])
    # blocks a shorter run has not reached are NaN
    out = block_success(recs[:5], block=4, trials=12)
    assert out[0] == 0.25 and out[1] == 1.0 and math.isnan(out[2])


def test_block_gp_error_skips_trials_without_a_prediction():
    from hgrasp_torch.viz.plots import block_gp_error

    recs = [TrialRecord(trial=i, success=True, ret=1.0,
                        pred_mean=math.nan if i < 3 else 1.0 - 0.1 * i) for i in range(8)]
    out = block_gp_error(recs, block=4)
    np.testing.assert_allclose(out, [0.3, np.mean([0.4, 0.5, 0.6, 0.7])])
    assert math.isnan(block_gp_error(recs[:2], block=4)[0])


def test_seed_bands_png(tmp_path):
    import matplotlib.image as mpimg

    from hgrasp_torch.learning.compare import RunGroup, block_curves
    from hgrasp_torch.learning.config import LearnConfig
    from hgrasp_torch.viz.plots import FIG10_PAPER, write_seed_band

    runs = {f"s{k}": [TrialRecord(trial=i, success=bool((i + k) % 3), ret=1.0,
                                  pred_mean=0.5 + 0.01 * k) for i in range(60)]
            for k in range(3)}
    groups = [RunGroup("cfg", runs, LearnConfig()),
              RunGroup("short", {"s0": runs["s0"][:30]}, LearnConfig())]
    curves = [block_curves(g, block=10) for g in groups]
    for which in ("success", "gp_error"):
        path = write_seed_band(curves, tmp_path / f"{which}.png", which)
        img = mpimg.imread(path)
        assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0.01
    # the paper's markers are drawn where their trials are: the same figures (so the same
    # legend) at another trial give another picture
    fig10 = write_seed_band(curves, tmp_path / "fig10.png", "success", FIG10_PAPER)
    moved = ((15.0, FIG10_PAPER[0][1]), FIG10_PAPER[1])
    other = write_seed_band(curves, tmp_path / "moved.png", "success", moved)
    assert not np.array_equal(mpimg.imread(fig10), mpimg.imread(other))
