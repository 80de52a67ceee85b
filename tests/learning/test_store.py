"""Run store mechanics: rows round trip, the commit protocol, resume state, locking."""

from __future__ import annotations

import dataclasses
import math
import sqlite3

import pytest

from hgrasp_torch.exceptions import RunStoreError
from hgrasp_torch.learning.records import PHASES, TrialRecord
from hgrasp_torch.learning.store import RunStore, read_trials


def _record(i: int, success: bool = True) -> TrialRecord:
    return TrialRecord(
        trial=i, object=f"obj{i % 3}", pose=(0.6, 0.01 * i, 0.02, 1.0, 0.0, 0.0, 0.0),
        grasp_type=i % 3, context=tuple(0.1 * k + i for k in range(12)),
        context_world=tuple(float(k) for k in range(12)),
        theta=tuple(0.5 + 1e-17 * k + 1 / 3 for k in range(10)),
        theta_local=tuple(-0.1 * k for k in range(10)),
        ret=1.0 / 7 + i, quality=0.123456789012345, force_closure=success, success=success,
        outcome="success" if success else "slipped", reason="" if success else "dropped",
        num_candidates=30, acq_value=0.75, acq_values=(0.1, float("nan"), 0.75),
        candidate_types=(0, 1, 2), pred_mean=0.5, pred_std=0.1, lift_height=0.15,
        timings={p: 0.01 * (k + 1) for k, p in enumerate(PHASES)} | {"total": 0.5},
        env_timings={"physics": 0.04, "plan": 0.01},
    )


def test_rows_round_trip_exactly(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    recs = [_record(i, success=i % 2 == 0) for i in range(5)]
    for r in recs:
        store.commit_trial(r, {"trial": r.trial})
    back = store.trials()
    store.close()
    assert len(back) == 5
    for a, b in zip(recs, back, strict=True):
        for name in ("trial", "object", "pose", "grasp_type", "context", "context_world", "theta",
                     "theta_local", "ret", "quality", "force_closure", "success", "outcome",
                     "reason", "num_candidates", "acq_value", "candidate_types", "pred_mean",
                     "pred_std", "lift_height"):
            assert getattr(a, name) == getattr(b, name), name
        assert math.isnan(b.acq_values[1]) and b.acq_values[2] == 0.75
        assert dict(b.timings) == dict(a.timings) and dict(b.env_timings) == dict(a.env_timings)
    assert [r.trial for r in read_trials(tmp_path / "run")] == [0, 1, 2, 3, 4]


def test_commit_protocol_keeps_two_checkpoints_and_resumes(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    store.save_checkpoint(None, {"state": "init"})
    for i in range(4):
        store.commit_trial(_record(i), {"state": i})
        assert store.checkpoint_trials() == list(range(max(0, i - 1), i + 1))
    # a crash after writing checkpoint 4 but before its row: checkpoint 4 is stale
    store.save_checkpoint(4, {"state": "stale"})
    store.close()
    with RunStore.open(tmp_path / "run", write=True) as again:
        n, c, state = again.resume_state()
        assert (n, c, state) == (4, 3, {"state": 3})
        assert 4 not in again.checkpoint_trials()
        with pytest.raises(RunStoreError, match="next trial"):
            again.commit_trial(_record(7), None)


def test_resume_of_an_empty_run_uses_init(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    store.save_checkpoint(None, {"state": "init"})
    store.close()
    with RunStore.open(tmp_path / "run", write=True) as again:
        assert again.resume_state() == (0, -1, {"state": "init"})


def test_lock_excludes_a_second_writer(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    with pytest.raises(RunStoreError, match="another process"):
        RunStore.open(tmp_path / "run", write=True)
    RunStore.open(tmp_path / "run").close()  # readers are fine
    store.close()
    RunStore.open(tmp_path / "run", write=True).close()


def test_bad_directories(tmp_path):
    with pytest.raises(RunStoreError, match="does not exist"):
        RunStore.open(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunStoreError, match="not a run directory"):
        RunStore.open(tmp_path / "empty")
    RunStore.create(tmp_path / "run", "seed: 0\n").close()
    with pytest.raises(RunStoreError, match="already holds a run"):
        RunStore.create(tmp_path / "run", "seed: 0\n")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "trials.db").write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(RunStoreError):
        RunStore.open(tmp_path / "junk")


def test_non_contiguous_rows_are_refused(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    for i in range(3):
        store.commit_trial(_record(i), None)
    store.close()
    conn = sqlite3.connect(tmp_path / "run" / "trials.db")
    conn.execute("DELETE FROM trials WHERE trial = 1")
    conn.commit()
    conn.close()
    with pytest.raises(RunStoreError, match="not contiguous"):
        RunStore.open(tmp_path / "run")


def test_missing_checkpoint_is_a_store_error(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    with pytest.raises(RunStoreError, match="no checkpoint"):
        store.resume_state()
    store.close()


def test_recording_segments(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    p0 = store.next_recording_path()
    p0.write_bytes(b"x")
    p1 = store.next_recording_path()
    p1.write_bytes(b"x")
    assert (p0.name, p1.name) == ("run.rrd", "run.1.rrd")
    assert store.recording_paths() == [p0, p1]
    store.close()


def test_resume_state_on_a_checkpoint_grid(tmp_path):
    """Every third trial checkpointed: resume starts from the newest grid checkpoint before
    the last row (not from an off-grid one, as a process's final state is), and rows
    compare without their times."""
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    store.save_checkpoint(None, {"state": "init"})
    for i in range(8):
        store.commit_trial(_record(i), {"state": i} if (i + 1) % 3 == 0 else None)
    store.save_checkpoint(7, {"state": "final"})  # off the grid
    assert store.checkpoint_trials() == [5, 7]  # writing 5 removed 2
    assert store.resume_state(3) == (8, 5, {"state": 5})
    assert store.resume_state(1) == (8, 7, {"state": "final"})
    rec = _record(3)
    assert store.row_of(rec) == store.stored_row(3)
    timed = dataclasses.replace(rec, timings={**rec.timings, "total": 99.0})
    assert store.row_of(timed) == store.stored_row(3)
    assert store.row_of(dataclasses.replace(rec, ret=rec.ret + 1e-12)) != store.stored_row(3)
    with pytest.raises(RunStoreError):
        store.resume_state(0)
    store.close()


def _with_candidates(rec: TrialRecord) -> TrialRecord:
    from hgrasp_torch.learning.records import CandidateRecord

    cands = tuple(
        CandidateRecord(grasp_type=k % 3, context=tuple(0.01 * k + j for j in range(12)),
                        context_world=tuple(float(j) for j in range(12)),
                        mu_theta=tuple(1 / 3 + k + 1e-16 * j for j in range(10)),
                        mean=0.5 + k, std=0.1 * k, var_model=0.2, var_policy=1 / 7,
                        var_expectation=float("nan") if k == 2 else 0.05,
                        acq_value=0.7 + k, cost=float("nan") if k == 1 else 1e-5 * k / 3,
                        clearance=-0.002 + 0.01 * k / 7)
        for k in range(4))
    cov = {g: tuple(0.1 * g + 1e-3 * k + 1 / 3 for k in range(100)) for g in range(3)}
    return dataclasses.replace(rec, candidates=cands, own_grasp_type=rec.trial % 3,
                               policy_covariances=cov, collision_cost=2e-5 / 3,
                               clearance=-1 / 700)


def test_candidates_and_own_type_round_trip_exactly(tmp_path):
    store = RunStore.create(tmp_path / "run", "seed: 0\n")
    recs = [_with_candidates(_record(i)) for i in range(3)] + [_record(3)]
    for r in recs:
        store.commit_trial(r, None)
    back = store.trials()
    store.close()
    for a, b in zip(recs, back, strict=True):
        assert b.own_grasp_type == a.own_grasp_type
        assert dict(b.policy_covariances) == dict(a.policy_covariances)
        assert len(b.candidates) == len(a.candidates)
        for ca, cb in zip(a.candidates, b.candidates, strict=True):
            for f in dataclasses.fields(ca):
                x, y = getattr(ca, f.name), getattr(cb, f.name)
                assert (math.isnan(x) and math.isnan(y)) if isinstance(x, float) and \
                    math.isnan(x) else x == y, f.name
    assert back[3].candidates == () and back[3].own_grasp_type == -1
    assert [len(r.candidates) for r in read_trials(tmp_path / "run")] == [4, 4, 4, 0]
    # trial and candidates commit in one transaction: a candidate row that cannot be
    # written (here a conflicting row planted by hand) leaves no trial row behind
    con = sqlite3.connect(tmp_path / "run" / "trials.db")
    con.execute("INSERT INTO candidates (trial, idx, g) VALUES (4, 1, 0)")
    con.commit()
    con.close()
    with RunStore.open(tmp_path / "run", write=True) as again:
        with pytest.raises(RunStoreError, match="trial 4 could not be written.*UNIQUE"):
            again.commit_trial(_with_candidates(_record(4)), None)
        assert again.num_committed() == 4


def test_a_store_without_the_collision_columns_is_read_and_resumed(tmp_path):
    """Stores written before the collision cost was recorded: their trials read with NaN
    costs; resuming adds the columns, and the new trials keep theirs."""
    from hgrasp_torch.learning.store import _CANDIDATE_COLUMNS, _COLUMNS

    root = tmp_path / "old"
    store = RunStore.create(root, "seed: 0\n")
    store.commit_trial(_with_candidates(_record(0)), None)
    store.close()
    con = sqlite3.connect(root / "trials.db")
    for table, cols, gone in (("trials", _COLUMNS, ("coll_cost", "clearance")),
                              ("candidates", _CANDIDATE_COLUMNS, ("cost", "clearance"))):
        keep = [n for n, _ in cols if n not in gone]
        con.execute(f"CREATE TABLE t1 AS SELECT {', '.join(keep)} FROM {table}")
        con.execute(f"DROP TABLE {table}")
        con.execute(f"ALTER TABLE t1 RENAME TO {table}")
    con.commit()
    con.close()
    old = read_trials(root)[0]
    assert math.isnan(old.collision_cost) and math.isnan(old.clearance)
    assert all(math.isnan(c.cost) and math.isnan(c.clearance) for c in old.candidates)
    new = _with_candidates(_record(1))
    with RunStore.open(root, write=True) as again:
        again.commit_trial(new, None)
    got = read_trials(root)[1]
    assert got.collision_cost == new.collision_cost and got.clearance == new.clearance
    assert [c.clearance for c in got.candidates] == [c.clearance for c in new.candidates]


def test_a_version_1_store_is_read_and_resumed(tmp_path):
    from hgrasp_torch.learning.store import _COLUMNS

    root = tmp_path / "old"
    store = RunStore.create(root, "seed: 0\n")
    store.commit_trial(_record(0), None)
    store.close()
    # rebuild it as schema 1 wrote it: no candidates table, none of the columns added since
    con = sqlite3.connect(root / "trials.db")
    old_cols = [n for n, _ in _COLUMNS
                if n not in ("own_g", "policy_cov", "coll_cost", "clearance")]
    con.execute("DROP TABLE candidates")
    con.execute(f"CREATE TABLE t1 AS SELECT {', '.join(old_cols)} FROM trials")
    con.execute("DROP TABLE trials")
    con.execute("ALTER TABLE t1 RENAME TO trials")
    con.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    con.commit()
    con.close()
    recs = read_trials(root)
    assert len(recs) == 1 and recs[0].candidates == () and recs[0].own_grasp_type == -1
    with RunStore.open(root, write=True) as again:  # resuming adds what schema 2 needs
        again.commit_trial(_with_candidates(_record(1)), None)
    recs = read_trials(root)
    assert [len(r.candidates) for r in recs] == [0, 4]
    assert recs[1].own_grasp_type == 1 and len(recs[1].policy_covariances) == 3
    assert recs[0].policy_covariances == {}
