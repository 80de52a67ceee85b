"""The Rerun trial logger: what it writes, read back with Rerun's own reader.

These check the logging mechanics on hand-made artifacts; the end-to-end test in
tests/learning/test_end_to_end.py checks the recording of a real simulated run.
"""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.environment import (
    ContactSet,
    GraspType,
    Observation,
    Outcome,
    RolloutResult,
    RolloutTrace,
)
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.store import TrialRecord
from hgrasp_torch.viz.readback import read_recording
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, _viridis, _xyzw, open_run_recording


def _artifacts(i: int, rng: np.random.Generator, *, with_result: bool = True) -> TrialArtifacts:
    T, L = 40, 5
    trace = RolloutTrace(
        times=np.linspace(0.0, 4.0, T), link_names=tuple(f"link {k}" for k in range(L)),
        positions=rng.normal(size=(T, L, 3)), quaternions=np.tile([1.0, 0, 0, 0], (T, L, 1)),
        object_positions=rng.normal(size=(T, 3)),
        object_quaternions=np.tile([0.0, 0, 0, 1.0], (T, 1)))
    contacts = ContactSet(rng.normal(size=(3, 3)), rng.normal(size=(3, 3)),
                          ("thumb", "index", "palm"), np.ones(3))
    result = RolloutResult(Outcome.SUCCESS if i % 2 else Outcome.SLIPPED, float(i), 0.1 * i,
                           bool(i % 2), contacts, 0.1, "", {"physics": 1.0}, trace)
    rec = TrialRecord(trial=i, object="P1", grasp_type=i % 3, ret=float(i), quality=0.1 * i,
                      success=bool(i % 2), outcome=result.outcome.value)
    types = np.array([0, 0, 1, 1, 2, 2])
    return TrialArtifacts(
        record=rec, observation=Observation(rng.normal(size=(50, 3))), fingers=("thumb", "index"),
        candidate_contexts=rng.normal(size=(6, 12)), candidate_types=types,
        acq_values=np.linspace(0, 1, 6), chosen=2, plan_path=rng.normal(size=(8, 3)),
        body_points=rng.normal(size=(3, 4, 3)), result=result if with_result else None,
        success_rate=0.5, gp_error=0.25)


def test_recording_holds_the_expected_entities(tmp_path):
    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-1")
    logger = RerunTrialLogger(rec, trace_stride=4)
    logger.log_setup()
    rng = np.random.default_rng(0)
    for i in range(3):
        logger(_artifacts(i, rng))
    logger(_artifacts(3, rng, with_result=False))
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    expected = {
        "/world/table", "/world/object/cloud", "/world/candidates/precision",
        "/world/candidates/power", "/world/candidates/medium_wrap", "/world/chosen",
        "/world/chosen/normals", "/world/plan/path", "/world/plan/body_points",
        "/world/robot/link_0", "/world/robot/link_0/shape", "/world/object/body",
        "/world/contacts", "/world/contacts/normals", "/trial/outcome", "/metrics/R",
        "/metrics/Q", "/metrics/success_rate", "/metrics/gp_error",
    }
    assert expected <= set(c.entity_paths)
    assert "/world/table" in c.static and "/world/robot/link_0/shape" in c.static
    # one R per trial, on the trial timeline, with the logged values
    assert [(t, v[0]) for t, v in c.values("/metrics/R", "Scalars:scalars")] == [
        (0, 0.0), (1, 1.0), (2, 2.0), (3, 3.0)]
    # link transforms: 10 samples per rollout (stride 4 of 40) for the 3 rollouts
    assert c.rows["/world/robot/link_0"] == 30
    assert {"trial", "sim_time"} <= c.timelines["/world/robot/link_0"]
    # sim_time slots do not overlap: trial 2's samples start at 2 * 20 s
    times = [t for t, _ in c.values("/world/robot/link_0", "Transform3D:translation",
                                    index="sim_time")]
    assert min(times) == 0 and max(times) < 60e9 and sorted(times) == times
    assert any(abs(t - 40e9) < 1 for t in times)
    texts = [v[0] for _, v in c.values("/trial/outcome", "TextLog:text")]
    assert texts[1].startswith("trial 1: P1 power -> success")


def test_chosen_and_candidate_colours():
    vals = np.array([0.0, 0.5, 1.0, np.nan])
    col = _viridis(vals)
    assert col.shape == (4, 3) and col.dtype == np.uint8
    assert tuple(col[0]) == (68, 1, 84) and tuple(col[2]) == (253, 231, 37)
    # rerun wants (x, y, z, w); ours are (w, x, y, z)
    np.testing.assert_allclose(_xyzw(np.array([[2.0, 0, 0, 0]])), [[0, 0, 0, 1.0]])


@pytest.mark.parametrize("g", list(GraspType))
def test_every_grasp_type_has_a_colour(g):
    from hgrasp_torch.viz.rerun_logger import TYPE_COLORS

    assert int(g) in TYPE_COLORS
