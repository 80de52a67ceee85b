"""The run driver and its store under faults, on the deterministic toy environment.

What a user must be able to rely on: a run stopped at any moment of its setup resumes to
the uninterrupted run's trials (or says why it cannot); bad inputs are refused before
anything is written; a full disk, a read-only file system or a damaged database is a
RunStoreError that keeps the committed trials, and a damaged run can be salvaged into one
that resumes to the uninterrupted trials. The toy environment's "physics" is a closed form
(tests/learning/toy_env.py): what is checked is bookkeeping. Real faults are used where the
machine allows them (a small tmpfs, mounted and remounted read-only; skipped without the
right to mount), simulated ``OSError`` otherwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import os
import pathlib
import shutil
import sqlite3
import sys

import pytest
import torch

from hgrasp_torch.exceptions import AssetError, JudgeError, RunStoreError
from hgrasp_torch.learning.config import load_config
from hgrasp_torch.learning.learner import HierarchicalLearner
from hgrasp_torch.learning.run import (
    RunOptions,
    refinement_config,
    run_learning,
    save_demonstrations,
    trial_rounds,
)
from hgrasp_torch.learning.store import RunStore, salvage_run

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from toy_env import (  # noqa: E402
    ToyEnvironment,
    judged_toy_environment,
    toy_demonstrations,
    toy_environment,
)

CFG = load_config(None, ["perception.num_candidates=3", "trials=6", "record.rerun=false",
                         "demos.per_type=4", "policy.window=10", "record.checkpoint_every=2"])


class _Stop(BaseException):
    """Stands for the process ending there (Ctrl-C or a kill): nothing after it runs."""


@pytest.fixture(scope="module")
def demos():
    return toy_demonstrations(ToyEnvironment(), per_type=4, seed=1)


@pytest.fixture(scope="module")
def other_demos():
    return toy_demonstrations(ToyEnvironment(), per_type=4, seed=2)


def _opts(demos=None, **kw) -> dict:
    out = dict(progress=False, env_factory=lambda cfg: ToyEnvironment())
    if demos is not None:
        out["demo_factory"] = lambda env, cfg: demos
    out.update(kw)
    return out


def _rows(run: pathlib.Path) -> list[tuple]:
    with RunStore.open(run) as st:
        return [st.stored_row(i) for i in range(st.num_committed())]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, demos):
    """The uninterrupted run from ``demos`` (given as a file, as ``--demos-from`` does)."""
    root = tmp_path_factory.mktemp("reference")
    save_demonstrations(root / "demos.pt", demos)
    run_learning(root / "run", config=CFG, options=RunOptions(**_opts(
        demos_from=root / "demos.pt")))
    return root / "demos.pt", _rows(root / "run")


# ------------------------------------------------------------------ stopped during setup

def test_a_run_stopped_after_saving_its_demonstrations_resumes_from_them(
        tmp_path, demos, other_demos, reference, monkeypatch):
    """Stopped between saving RUN/demonstrations.pt and writing init.pt, a run resumes
    from the demonstrations it saved, not from a new generation (here a factory that
    gives other demonstrations, as the CLI's generation differs from --demos-from)."""
    source, ref = reference
    real = HierarchicalLearner.from_demonstrations
    monkeypatch.setattr(HierarchicalLearner, "from_demonstrations",
                        classmethod(lambda cls, *a, **k: (_ for _ in ()).throw(_Stop())))
    with pytest.raises(_Stop):
        run_learning(tmp_path / "run", config=CFG,
                     options=RunOptions(**_opts(demos_from=source)))
    assert (tmp_path / "run" / "demonstrations.pt").is_file()
    assert not (tmp_path / "run" / "checkpoints" / "init.pt").exists()
    monkeypatch.setattr(HierarchicalLearner, "from_demonstrations", real)
    run_learning(tmp_path / "run", resume=True, options=RunOptions(**_opts(other_demos)))
    assert _rows(tmp_path / "run") == ref


def test_a_run_stopped_before_saving_them_reloads_its_source_or_says_why_not(
        tmp_path, other_demos, reference, monkeypatch):
    """Stopped before RUN/demonstrations.pt exists, a --demos-from run reloads the file it
    was started from (checked against the digest recorded at the start); when that file
    has changed or is gone, the resume is refused with the reason, never a silent new run."""
    source, ref = reference
    real = RunStore.write_file

    def stop_at_demos(self, name, data):
        if name == "demonstrations.pt":
            raise _Stop
        return real(self, name, data)

    def stopped_run(path, src):
        with monkeypatch.context() as m:
            m.setattr(RunStore, "write_file", stop_at_demos)
            with pytest.raises(_Stop):
                run_learning(path, config=CFG, options=RunOptions(**_opts(demos_from=src)))
        assert not (path / "demonstrations.pt").exists()

    stopped_run(tmp_path / "a", source)
    run_learning(tmp_path / "a", resume=True, options=RunOptions(**_opts(other_demos)))
    assert _rows(tmp_path / "a") == ref

    copy = tmp_path / "copy.pt"
    shutil.copy(source, copy)
    stopped_run(tmp_path / "b", copy)
    save_demonstrations(copy, other_demos)  # the source changes under the stopped run
    with pytest.raises(RunStoreError, match="have changed since"):
        run_learning(tmp_path / "b", resume=True, options=RunOptions(**_opts(other_demos)))
    copy.unlink()
    with pytest.raises(RunStoreError, match="which are gone"):
        run_learning(tmp_path / "b", resume=True, options=RunOptions(**_opts(other_demos)))
    with RunStore.open(tmp_path / "b") as st:
        assert st.num_committed() == 0


def test_a_generated_run_stopped_in_setup_regenerates_the_same_demonstrations(tmp_path, demos,
                                                                               monkeypatch):
    """Without --demos-from the demonstrations are generated from the seed: a run stopped
    before saving them generates the same ones again and gives the uninterrupted trials."""
    run_learning(tmp_path / "ref", config=CFG, options=RunOptions(**_opts(demos)))
    real = RunStore.write_file

    def stop_at_demos(self, name, data):
        if name == "demonstrations.pt":
            raise _Stop
        return real(self, name, data)

    with monkeypatch.context() as m:
        m.setattr(RunStore, "write_file", stop_at_demos)
        with pytest.raises(_Stop):
            run_learning(tmp_path / "run", config=CFG, options=RunOptions(**_opts(demos)))
    run_learning(tmp_path / "run", resume=True, options=RunOptions(**_opts(demos)))
    assert _rows(tmp_path / "run") == _rows(tmp_path / "ref")


# ------------------------------------------------------------------ inputs checked first

@pytest.mark.parametrize("content", ["garbage", "dict", "ints", "bad_theta", "missing"])
def test_bad_demonstrations_are_refused_before_anything_is_written(tmp_path, demos, content):
    path = tmp_path / "demos.pt"
    if content == "garbage":
        path.write_bytes(os.urandom(2000))
    elif content == "dict":
        torch.save({"a": 1}, path)
    elif content == "ints":
        torch.save([1, 2, 3], path)
    elif content == "bad_theta":
        torch.save([dataclasses.replace(demos[0], theta=demos[0].theta[:7])], path)
    with pytest.raises(RunStoreError, match="demonstrations"):
        run_learning(tmp_path / "run", config=CFG, options=RunOptions(**_opts(
            demos_from=path)))
    assert not (tmp_path / "run").exists()


def _garbage_assets(d: pathlib.Path) -> dict[str, pathlib.Path]:
    d.mkdir(parents=True, exist_ok=True)
    (d / "random.urdf").write_bytes(os.urandom(500))
    (d / "random.obj").write_bytes(os.urandom(500))
    (d / "words.obj").write_text("this is not\na mesh at all\n")
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    (d / "bad_index.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 9\n")
    (d / "no_mesh.urdf").write_text(
        '<robot name="x"><link name="b"><collision><geometry>'
        '<mesh filename="gone.obj"/></geometry></collision></link></robot>')
    (d / "no_link.urdf").write_text('<robot name="x"></robot>')
    return {p.name: p for p in d.iterdir()}


@pytest.mark.parametrize("name", ["random.urdf", "random.obj", "words.obj", "flat.obj",
                                  "bad_index.obj", "no_mesh.urdf", "no_link.urdf"])
def test_a_bad_object_asset_is_an_asset_error_before_anything_is_written(tmp_path, name):
    """The default environment factory reads env.objects first: a garbage or incomplete
    asset is an AssetError, and no run directory is left behind."""
    path = _garbage_assets(tmp_path / "assets")[name]
    cfg = dataclasses.replace(CFG, env=dataclasses.replace(CFG.env, objects=[str(path)]))
    with pytest.raises(AssetError):
        run_learning(tmp_path / "run", config=cfg, options=RunOptions(progress=False))
    assert not (tmp_path / "run").exists()


def test_a_valid_mesh_and_urdf_pass_the_asset_checks(tmp_path):
    """The checks refuse only what cannot be a solid: a tetrahedron passes as an OBJ and
    as the mesh of a URDF, as do the pybullet_data objects the unseen sets use."""
    from hgrasp_torch.sim.objects import ObjectSpec

    (tmp_path / "tet.obj").write_text("v 0 0 0\nv 0.03 0 0\nv 0 0.03 0\nv 0 0 0.03\n"
                                      "f 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n")
    (tmp_path / "tet.urdf").write_text(
        '<robot name="t"><link name="b"><collision><geometry><mesh filename="tet.obj"/>'
        '</geometry></collision></link></robot>')
    ObjectSpec.from_mesh(tmp_path / "tet.obj", mass=0.1)
    ObjectSpec.from_urdf(tmp_path / "tet.urdf")
    import pybullet_data

    for rel in ("duck_vhacd.urdf", "lego/lego.urdf", "domino/domino.urdf"):
        ObjectSpec.from_urdf(pathlib.Path(pybullet_data.getDataPath()) / rel)


# ------------------------------------------------------------------ faults of the machine

def test_a_full_disk_stops_the_run_with_a_store_error_and_keeps_its_trials(
        small_disk, demos, reference):
    source, ref = reference
    run = small_disk.path / "run"
    run_learning(run, config=CFG, options=RunOptions(**_opts(demos_from=source,
                                                            stop_after=3)))
    filler = small_disk.fill()
    with pytest.raises(RunStoreError, match="No space left|full") as info:
        run_learning(run, resume=True, options=RunOptions(**_opts()))
    assert "committed trials are kept" in str(info.value)
    with RunStore.open(run) as st:  # the three trials, unharmed
        assert st.num_committed() == 3
    assert _rows(run) == ref[:3]
    assert not [p for p in (run / "checkpoints").iterdir() if ".tmp" in p.name]
    filler.unlink()
    run_learning(run, resume=True, options=RunOptions(**_opts()))
    assert _rows(run) == ref


def test_a_read_only_run_is_a_store_error_on_resume_and_still_reads(small_disk, demos,
                                                                     reference):
    source, ref = reference
    run = small_disk.path / "run"
    run_learning(run, config=CFG, options=RunOptions(**_opts(demos_from=source,
                                                            stop_after=3)))
    small_disk.read_only()
    with pytest.raises(RunStoreError, match="cannot be written"):
        run_learning(run, resume=True, options=RunOptions(**_opts()))
    assert _rows(run) == ref[:3]


def test_a_simulated_write_fault_in_a_checkpoint_is_a_store_error(tmp_path, demos, reference,
                                                                  monkeypatch):
    """Where no file system can be filled, an OSError from the write itself (ENOSPC, as a
    full disk raises it) takes the same path: a RunStoreError, no partial file, the
    committed trials intact and the run resumable to the uninterrupted trials."""
    source, ref = reference
    run_learning(tmp_path / "run", config=CFG, options=RunOptions(**_opts(
        demos_from=source, stop_after=3)))
    real = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(RunStoreError, match="checkpoint ckpt_000003.pt could not be written"):
        run_learning(tmp_path / "run", resume=True, options=RunOptions(**_opts()))
    monkeypatch.setattr(os, "fsync", real)
    assert not [p for p in (tmp_path / "run" / "checkpoints").iterdir() if ".tmp" in p.name]
    assert _rows(tmp_path / "run") == ref[:3]
    run_learning(tmp_path / "run", resume=True, options=RunOptions(**_opts()))
    assert _rows(tmp_path / "run") == ref


# ------------------------------------------------------------------ a damaged database

def _damage(db: pathlib.Path, start: float = 0.6, nbytes: int = 8192) -> None:
    size = db.stat().st_size
    with open(db, "r+b") as f:
        f.seek(int(size * start))
        f.write(os.urandom(nbytes))


def test_a_damaged_store_is_refused_and_salvaged_into_a_run_that_resumes(tmp_path, demos):
    cfg = dataclasses.replace(CFG, trials=24)
    run_learning(tmp_path / "ref", config=cfg, options=RunOptions(**_opts(demos)))
    ref = _rows(tmp_path / "ref")
    shutil.copytree(tmp_path / "ref", tmp_path / "bad")
    _damage(tmp_path / "bad" / "trials.db")
    conn = sqlite3.connect(tmp_path / "bad" / "trials.db")
    with contextlib.suppress(sqlite3.DatabaseError):
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] != "ok"
    conn.close()
    for write in (False, True):  # read (report) and resume alike
        with pytest.raises(RunStoreError, match="is damaged.*hgrasp salvage"):
            RunStore.open(tmp_path / "bad", write=write)
    report = salvage_run(tmp_path / "bad", tmp_path / "saved")
    k = report.trials
    assert 0 <= k < len(ref) and any("unreadable" in n for n in report.notes)
    conn = sqlite3.connect(tmp_path / "saved" / "trials.db")
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()
    assert _rows(tmp_path / "saved") == ref[:k]
    run_learning(tmp_path / "saved", resume=True, options=RunOptions(**_opts(demos)))
    assert _rows(tmp_path / "saved") == ref


def test_salvage_of_a_whole_store_copies_every_trial_and_its_candidates(tmp_path, demos):
    run_learning(tmp_path / "ref", config=CFG, options=RunOptions(**_opts(demos)))
    report = salvage_run(tmp_path / "ref", tmp_path / "copy")
    assert report.trials == CFG.trials
    assert _rows(tmp_path / "copy") == _rows(tmp_path / "ref")
    tables = []
    for run in ("ref", "copy"):
        conn = sqlite3.connect(tmp_path / run / "trials.db")
        tables.append([conn.execute(f"SELECT * FROM {t} ORDER BY 1, 2").fetchall()
                       for t in ("candidates", "demonstrations")])
        conn.close()
    assert tables[0] == tables[1] and len(tables[0][0]) > CFG.trials
    with RunStore.open(tmp_path / "copy") as b:
        assert b.get_meta("salvaged_trials") == str(CFG.trials)
    with pytest.raises(RunStoreError, match="already holds a run"):
        salvage_run(tmp_path / "ref", tmp_path / "copy")


def test_two_creators_of_one_run_directory_cannot_both_start(tmp_path):
    """The lock is taken before the check for an existing run: a second creator finds the
    first's lock (or its database), never an empty directory it may also fill."""
    first = RunStore.create(tmp_path / "run", "seed: 0\n")
    with pytest.raises(RunStoreError, match="another process|already holds"):
        RunStore.create(tmp_path / "run", "seed: 0\n")
    first.close()
    with pytest.raises(RunStoreError, match="already holds a run"):
        RunStore.create(tmp_path / "run", "seed: 0\n")



# ------------------------------------------------------------------ parallel trials

@pytest.mark.parametrize(("start", "stop", "q", "every"),
                         [(0, 23, 3, 4), (8, 30, 4, 10), (0, 7, 1, 3), (10, 12, 5, 10)])
def test_rounds_cover_the_trials_and_never_cross_the_checkpoint_grid(start, stop, q, every):
    rounds = trial_rounds(start, stop, q, every)
    assert [t for r in rounds for t in r] == list(range(start, stop))
    for r in rounds:
        assert 1 <= len(r) <= q
        assert r[0] // every == r[-1] // every  # one checkpoint interval
    # a resume from any checkpoint makes the same rounds from there on
    for c in range(start, stop):
        if c % every == 0:
            assert trial_rounds(c, stop, q, every) == [r for r in rounds if r[0] >= c]


PARALLEL = dataclasses.replace(CFG, trials=8, parallel=dataclasses.replace(
    CFG.parallel, trials=3), record=dataclasses.replace(CFG.record, checkpoint_every=4))


@pytest.fixture(scope="module")
def parallel_reference(tmp_path_factory, demos):
    root = tmp_path_factory.mktemp("parallel")
    run_learning(root / "run", config=PARALLEL, options=RunOptions(**_opts(
        demos, env_factory=toy_environment)))
    return root / "run"


def _scenes(run: pathlib.Path) -> list[tuple]:
    with RunStore.open(run) as st:
        return [(r.object, r.pose) for r in st.trials()]


def test_a_parallel_run_makes_the_scenes_of_a_serial_one(tmp_path, demos, parallel_reference):
    """Rounds of 3 trials in worker processes: the trials' scenes are the serial run's,
    the first trial (nothing pending) is the serial run's first trial, and the run is its
    own afterwards (selections before the round's updates)."""
    serial = dataclasses.replace(PARALLEL, parallel=dataclasses.replace(PARALLEL.parallel,
                                                                         trials=1))
    run_learning(tmp_path / "serial", config=serial, options=RunOptions(**_opts(demos)))
    rows, par = _rows(tmp_path / "serial"), _rows(parallel_reference)
    assert len(par) == len(rows) == 8
    assert _scenes(parallel_reference) == _scenes(tmp_path / "serial")
    assert par[0] == rows[0]
    assert par != rows


@pytest.mark.parametrize("stop_at", [5, 7])
def test_a_parallel_run_stopped_in_a_round_resumes_to_its_uninterrupted_trials(
        tmp_path, demos, parallel_reference, stop_at):
    """Stopped before trial ``stop_at`` is committed (in the middle of the round 4-6, or
    before the last round): the resume replays the round from the checkpoint of trial 3,
    commits what was not committed and continues; every trial equals the uninterrupted
    run's."""
    def stop(art):
        if art.record.trial == stop_at:
            raise _Stop

    with pytest.raises(_Stop):
        run_learning(tmp_path / "run", config=PARALLEL, observers=[stop],
                     options=RunOptions(**_opts(demos, env_factory=toy_environment)))
    assert len(_rows(tmp_path / "run")) == stop_at
    run_learning(tmp_path / "run", resume=True,
                 options=RunOptions(**_opts(demos, env_factory=toy_environment)))
    assert _rows(tmp_path / "run") == _rows(parallel_reference)


# ------------------------------------------------------------------ refinement from a run

def _refine_opts(source, **kw) -> dict:
    return dict(progress=False, env_factory=judged_toy_environment, init_from=source, **kw)


@pytest.fixture(scope="module")
def refined(tmp_path_factory, reference):
    """A 4-trial refinement of the reference run with a yes / no judge."""
    root = tmp_path_factory.mktemp("refined")
    source = pathlib.Path(reference[0]).parent / "run"
    cfg = refinement_config(source, ["trials=4"])
    run_learning(root / "run", config=cfg, options=RunOptions(**_refine_opts(source)))
    return source, cfg, root / "run"


def test_a_refinement_starts_from_the_other_runs_final_state_and_leaves_it_alone(
        refined, reference):
    """Oracle: a learner rebuilt from the source run's last checkpoint, run on the judged
    environment, makes the refinement's first trial; the source's trials are unchanged;
    every return is the judge's (2 on yes, 0 on no) and its answer is in the reason."""
    source, cfg, run = refined
    assert _rows(source) == reference[1]
    with RunStore.open(source) as st:
        trial, state = st.final_state()
    assert trial == CFG.trials - 1
    lrn = HierarchicalLearner.from_state_dict(judged_toy_environment(), cfg, state)
    first = lrn.run_trial(0).record
    with RunStore.open(run) as st:
        recs = st.trials()
        assert st.get_meta("init_from") == str(source.resolve())
    assert len(recs) == 4 and cfg.name == "run-refined"
    with RunStore.open(run) as st:
        assert st.row_of(first) == st.stored_row(0)
    for r in recs:
        assert r.ret in (0.0, 2.0) and r.success == (r.ret == 2.0)
        assert "toy judge: " in r.reason


@pytest.mark.parametrize("where", ["in setup", "after a trial"])
def test_a_stopped_refinement_resumes_to_its_uninterrupted_trials(tmp_path, refined,
                                                                  monkeypatch, where):
    source, cfg, run = refined
    if where == "in setup":  # stopped before its initial checkpoint was written
        orig = RunStore.save_checkpoint

        def stop(self, trial, state):
            if trial is None:
                raise _Stop
            return orig(self, trial, state)

        monkeypatch.setattr(RunStore, "save_checkpoint", stop)
        with pytest.raises(_Stop):
            run_learning(tmp_path / "r", config=cfg, options=RunOptions(**_refine_opts(source)))
        monkeypatch.undo()
    else:
        def stop_at_2(art):
            if art.record.trial == 2:
                raise _Stop

        with pytest.raises(_Stop):
            run_learning(tmp_path / "r", config=cfg, observers=[stop_at_2],
                         options=RunOptions(**_refine_opts(source)))
        assert len(_rows(tmp_path / "r")) == 2
    run_learning(tmp_path / "r", resume=True, options=RunOptions(
        progress=False, env_factory=judged_toy_environment))
    assert _rows(tmp_path / "r") == _rows(run)


def test_a_persons_judge_with_no_terminal_stops_the_run_before_anything_is_written(tmp_path):
    cfg = load_config(None, ["evaluator.judge=human", "trials=2"])
    with pytest.raises(JudgeError, match="terminal"):
        run_learning(tmp_path / "run", config=cfg, options=RunOptions(progress=False))
    assert not (tmp_path / "run").exists()
