"""Recording segments of a run: a segment cut short by its process's end is repaired.

The oracle is Rerun's own reader and verifier: a segment truncated as ``kill -9`` leaves
it is refused by both; after :func:`repair_cut_segment` both accept it, it holds a prefix
of the trials logged, and the cut original is kept beside it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from hgrasp_torch.viz.readback import read_recording
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, open_run_recording
from hgrasp_torch.viz.session import repair_cut_segment, segment_is_whole

from .test_rerun_logger import _artifacts

pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")


def _segment(path, n: int) -> list[int]:
    rec = open_run_recording(str(path), "rec-cut")
    logger = RerunTrialLogger(rec, trace_stride=4)
    logger.log_setup()
    rng = np.random.default_rng(0)
    for i in range(n):
        logger(_artifacts(i, rng))
        rec.flush()
    rec.disconnect()
    return list(range(n))


def test_a_whole_segment_is_left_alone(tmp_path):
    path = tmp_path / "run.rrd"
    _segment(path, 3)
    before = path.read_bytes()
    assert segment_is_whole(path)
    assert repair_cut_segment(path) is None
    assert path.read_bytes() == before and not (tmp_path / "run.rrd.cut").exists()


def test_a_cut_segment_is_rewritten_from_its_readable_chunks(tmp_path):
    path = tmp_path / "run.rrd"
    trials = _segment(path, 12)
    whole = path.read_bytes()
    os.truncate(path, int(len(whole) * 0.7))  # the footer and a torn chunk are gone
    assert not segment_is_whole(path)
    with pytest.raises(Exception):  # noqa: B017 - Rerun's reader raises RuntimeError
        read_recording(path)
    cut = repair_cut_segment(path)
    assert cut == tmp_path / "run.rrd.cut" and cut.stat().st_size == int(len(whole) * 0.7)
    assert segment_is_whole(path)
    logged = [t for t, _ in read_recording(path).values("/metrics/R", "Scalars:scalars")]
    assert logged == trials[:len(logged)] and 0 < len(logged) < len(trials)


def test_a_run_logger_starts_a_new_whole_segment_every_segment_trials(tmp_path):
    """Every ``segment_trials`` trials the logger closes its segment (footer written: Rerun
    verifies it) and starts the next with the static scene; together the segments hold
    every trial once, in order."""
    from hgrasp_torch.learning.config import load_config
    from hgrasp_torch.learning.store import RunStore
    from hgrasp_torch.viz.session import SegmentedRunLogger

    cfg = load_config(None, ["record.segment_trials=4", "record.trace=false"])
    store = RunStore.create(tmp_path / "run", "seed: 0\n", meta={"recording_id": "seg"})
    logger = SegmentedRunLogger(store, cfg, None)
    rng = np.random.default_rng(1)
    for i in range(10):
        logger(_artifacts(i, rng))
    logger.close()
    paths = store.recording_paths()
    store.close()
    assert [p.name for p in paths] == ["run.rrd", "run.1.rrd", "run.2.rrd"]
    assert all(segment_is_whole(p) for p in paths)
    per = [[t for t, _ in read_recording(p).values("/metrics/R", "Scalars:scalars")]
           for p in paths]
    assert per == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert all("/world/table" in read_recording(p).static for p in paths)
