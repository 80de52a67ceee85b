"""End to end on the real simulator (PyBullet, iiwa + Shadow Hand, the six training objects).

One short learning run (``BASE``) is made once per session through the ``hgrasp`` CLI; the
tests read it:

- learning: the learned state beats the demonstrations-only state on the same held-out
  scenes (greedy evaluation, no learning, identical scene seeds for both);
- kill -9 / resume: a second run with the same seed, configuration and demonstrations
  is killed twice with SIGKILL while it learns and resumed each time; its committed rows
  are never lost or duplicated, indices stay contiguous, and it ends with exactly the
  trials of the uninterrupted base run (same seed -> same sequence of trials);
- the Rerun recording holds the expected entities, read back with Rerun's own reader, and
  its logged returns equal the database's.

Sizes are small (tens of trials) to keep the suite within a few minutes on two cores.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("hgrasp_torch.sim")

from hgrasp_torch.cli import main as hgrasp  # noqa: E402
from hgrasp_torch.learning.config import config_from_dict  # noqa: E402
from hgrasp_torch.learning.store import RunStore, read_trials  # noqa: E402

pytestmark = pytest.mark.slow

#: the base run's size and settings (shared by every test here)
BASE_TRIALS = 30
SETTINGS = ["demos.per_type=2", "seed=0"]
#: the killed run's length: past the first checkpoint on the grid (record.checkpoint_every=10)
KILL_TRIALS = 12


def _rows(run) -> list[tuple]:
    conn = sqlite3.connect(f"file:{run}/trials.db?mode=ro", uri=True)
    try:
        rows = conn.execute("SELECT * FROM trials ORDER BY trial").fetchall()
    finally:
        conn.close()
    return rows


def _without_times(row: tuple, names: list[str]) -> tuple:
    return tuple(v for v, n in zip(row, names, strict=True)
                 if not (n.startswith("t_") or n in ("env_timings", "committed_at")))


def _columns(run) -> list[str]:
    conn = sqlite3.connect(f"file:{run}/trials.db?mode=ro", uri=True)
    try:
        return [r[1] for r in conn.execute("PRAGMA table_info(trials)")]
    finally:
        conn.close()


@pytest.fixture(scope="session")
def base_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("e2e") / "base"
    argv = ["learn", "--out", str(run), "--trials", str(BASE_TRIALS), "--no-progress"]
    for s in SETTINGS:
        argv += ["--set", s]
    assert hgrasp(argv) == 0
    return run


def test_base_run_is_complete(base_run):
    with RunStore.open(base_run) as store:
        recs = store.trials()
        demos = store.demonstrations()
    assert [r.trial for r in recs] == list(range(BASE_TRIALS))
    assert len(demos) == 6
    for r in recs:
        assert r.outcome in {"success", "slipped", "no_contact", "collision", "unreachable",
                             "physics_blowup", "error"}
        assert set(r.timings) >= {"observe", "perception", "selection", "execution", "physics",
                                  "update", "total"}
        if r.failed_phase == "":
            assert r.grasp_type in (0, 1, 2) and len(r.theta) == 10
            assert abs(np.linalg.norm(r.theta[6:]) - 1.0) < 1e-9
            assert r.num_candidates == len(r.acq_values) >= 1
    assert (base_run / "contact_db.npz").is_file()


def test_learning_beats_the_demonstration_start(base_run):
    """Greedy evaluation of the state after the demonstrations (init.pt) and after the run
    (last checkpoint) on the same held-out scenes (scene seeds unused by the run): every
    training object at 3 poses for each of two evaluation seeds (36 scenes), no learning,
    the expected-return-greedy selection and the policy mean (so exploration luck does not
    enter).

    Statistic: the paired returns (eq. 27's quality, 0 on failure) on the 36 scenes; the
    learned state's must be higher, one-sided paired t-test p < 0.01, and it must grasp at
    least as many scenes. The run starts from two demonstrations per type so that there is
    something to learn: with four, the demonstrations alone already grasp 17 of 18 scenes
    per seed and successes cannot separate the states. From two (seeds 987 and 555):
    successes 13 -> 18 and 12 -> 15 of 18, mean return 1.37 -> 2.36 and 1.32 -> 2.28
    (paired t p = 0.011 and 0.043 per seed)."""
    import yaml
    from scipy import stats

    from hgrasp_torch.learning.evaluation import evaluate_learner
    from hgrasp_torch.learning.learner import HierarchicalLearner
    from hgrasp_torch.learning.run import make_environment

    with RunStore.open(base_run) as store:
        cfg = config_from_dict(yaml.safe_load(store.config_yaml))
        init_state = store.load_checkpoint(None)
        last_state = store.load_checkpoint(store.num_committed() - 1)
    cfg = dataclasses.replace(cfg, record=dataclasses.replace(cfg.record, rerun=False))
    env = make_environment(cfg)
    try:
        names = sorted(env.objects)
        ok, ret = {}, {}
        for label, state in (("demos only", init_state), ("learned", last_state)):
            recs = []
            for seed in (987, 555):
                learner = HierarchicalLearner.from_state_dict(env, cfg, state)
                recs += evaluate_learner(learner, names, poses=3, seed=seed)[1]
            ok[label] = np.array([r.success for r in recs])
            ret[label] = np.array([r.ret for r in recs])
    finally:
        env.close()
    a, b = ret["demos only"], ret["learned"]
    t, p = stats.ttest_rel(b, a, alternative="greater")
    print(f"held-out scenes: successes demos only {ok['demos only'].sum()}/{len(a)}, learned "
          f"{ok['learned'].sum()}/{len(b)}; mean return {a.mean():.2f} -> {b.mean():.2f} "
          f"(paired t = {t:.2f}, p = {p:.4f})")
    assert p < 0.01, (a, b)
    assert ok["learned"].sum() >= ok["demos only"].sum(), ok


def _learn_cmd(run, demos_from) -> list[str]:
    cmd = [sys.executable, "-m", "hgrasp_torch.cli", "learn", "--out", str(run),
           "--trials", str(KILL_TRIALS), "--demos-from", str(demos_from), "--no-progress"]
    for s in SETTINGS:
        cmd += ["--set", s]
    return cmd


def _wait_for_rows(run, n: int, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (run / "trials.db").exists():
            try:
                if len(_rows(run)) >= n:
                    return
            except sqlite3.Error:
                pass
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before {n} rows")
        time.sleep(0.1)
    raise AssertionError(f"no {n} committed rows within {timeout} s")


def test_kill9_and_resume_lose_and_duplicate_nothing(base_run, tmp_path):
    run = tmp_path / "killed"
    env = dict(os.environ, RERUN_ANALYTICS="off")
    names = None
    seen: dict[int, tuple] = {}
    # two kills at different instants: just after a commit, and in the middle of a rollout;
    # each resume replays the committed trials after the last grid checkpoint (here: from
    # the initial state), the last one passes the first grid checkpoint (trial 9)
    for k, (after_rows, delay) in enumerate(((1, 0.2), (5, 0.9))):
        cmd = _learn_cmd(run, base_run) if k == 0 else [
            sys.executable, "-m", "hgrasp_torch.cli", "learn", "--resume", str(run),
            "--no-progress"]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, start_new_session=True)
        try:
            _wait_for_rows(run, after_rows, proc)
            time.sleep(delay)
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        names = names or _columns(run)
        rows = _rows(run)
        assert [r[0] for r in rows] == list(range(len(rows)))  # contiguous, no duplicates
        for r in rows:  # committed rows never change
            if r[0] in seen:
                assert r == seen[r[0]]
            seen[r[0]] = r
        assert len(rows) < KILL_TRIALS, "the run finished before it was killed"
    done = subprocess.run([sys.executable, "-m", "hgrasp_torch.cli", "learn", "--resume",
                           str(run), "--no-progress"], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = _rows(run)
    assert [r[0] for r in rows] == list(range(KILL_TRIALS))
    for r in rows:
        if r[0] in seen:
            assert r == seen[r[0]]
    # same seed, same configuration, same demonstrations -> the uninterrupted base run's
    # first trials, exactly (objects, poses, grasp types, theta, R, acquisition values)
    base = _rows(base_run)[:KILL_TRIALS]
    assert [_without_times(r, names) for r in rows] == [_without_times(r, names) for r in base]
    # three recording segments, one per process; together they hold every trial
    with RunStore.open(run) as store:
        segments = store.recording_paths()
    assert [p.name for p in segments] == ["run.rrd", "run.1.rrd", "run.2.rrd"]
    # the two segments cut by the kills were repaired by the processes that resumed
    from hgrasp_torch.viz.session import segment_is_whole

    assert all(segment_is_whole(p) for p in segments)
    assert (run / "run.rrd.cut").is_file() and (run / "run.1.rrd.cut").is_file()
    from hgrasp_torch.viz.readback import read_recording

    logged = {t for t, _ in read_recording(segments).values("/metrics/R", "Scalars:scalars")}
    assert logged == set(range(KILL_TRIALS))


def test_recording_holds_the_trials(base_run):
    from hgrasp_torch.viz.readback import read_recording

    with RunStore.open(base_run) as store:
        recs = store.trials()
        segments = store.recording_paths()
    assert [p.name for p in segments] == ["run.rrd"]
    rec = read_recording(segments)
    for ent in ("/world/table", "/world/object/cloud", "/world/chosen", "/world/plan/path",
                "/trial/outcome", "/metrics/R", "/metrics/Q", "/metrics/success_rate",
                "/metrics/gp_error", "/world/object/body"):
        assert ent in rec.rows, ent
    assert any(e.startswith("/world/candidates/") for e in rec.rows)
    links = [e for e in rec.rows if e.startswith("/world/robot/") and not e.endswith("/shape")]
    assert len(links) >= 20  # arm and hand links animated on sim_time
    assert "sim_time" in rec.timelines[links[0]]
    logged = rec.values("/metrics/R", "Scalars:scalars")
    assert [t for t, _ in logged] == [r.trial for r in recs]
    assert np.allclose([v[0] for _, v in logged], [r.ret for r in recs])
    texts = [v[0] for _, v in rec.values("/trial/outcome", "TextLog:text")]
    assert all(t.startswith(f"trial {r.trial}: {r.object}") for t, r in zip(texts, recs,
                                                                           strict=True))
    if any(r.outcome in ("success", "slipped") for r in recs):  # held: contacts in its frame
        assert rec.values("/world/object/body/contacts", "Points3D:positions")
    # the summary panel of each trial says what the store says
    docs = [v[0] for _, v in rec.values("/trial/summary", "TextDocument:text")]
    assert len(docs) == len(recs)
    for doc, r in zip(docs, recs, strict=True):
        assert doc.startswith(f"## trial {r.trial}: {r.object}")
        assert (r.outcome if not r.success else "success") in doc
    # each object's and grasp type's success curve: the running rate of its own trials in
    # the store (the last 20 of them, all until there are 20)
    from hgrasp_torch.learning.run import METRIC_WINDOW
    from hgrasp_torch.viz.rerun_logger import _safe, _type_label, selection_timelines

    for key, path in ((lambda r: r.object, lambda r: f"/metrics/by_object/{_safe(r.object)}"),
                      (lambda r: r.grasp_type,
                       lambda r: f"/metrics/by_type/{_safe(_type_label(r.grasp_type))}")):
        for r0 in {key(r): r for r in recs if r.grasp_type >= 0}.values():
            own = [r for r in recs if key(r) == key(r0)]
            want = [(r.trial, np.mean([q.success for q in own[: k + 1]][-METRIC_WINDOW:]))
                    for k, r in enumerate(own)]
            got = [(t, v[0]) for t, v in rec.values(path(r0), "Scalars:scalars")]
            assert [t for t, _ in got] == [t for t, _ in want], path(r0)
            assert np.allclose([v for _, v in got], [v for _, v in want])
    # every trial sits on its object's, type's and outcome's timeline, and only there
    for r in recs:
        names = selection_timelines(r.object, r.grasp_type, r.outcome)
        for name in names:
            on = [t for t, _ in rec.values("/trial/summary", "TextDocument:text", index=name)]
            assert on == [q.trial for q in recs
                          if name in selection_timelines(q.object, q.grasp_type, q.outcome)]


def test_report_and_review_of_the_base_run(base_run, capsys, tmp_path):
    assert hgrasp(["report", str(base_run), "--out", str(tmp_path / "rep"), "--window", "8"]) == 0
    assert (tmp_path / "rep" / "success_rate.png").stat().st_size > 1000
    assert hgrasp(["review", str(base_run), "--print-only"]) == 0
    assert capsys.readouterr().out.strip().endswith("run.rrd")
    # the trials of one object with one outcome, as the store has them
    recs = read_trials(base_run)
    obj, outcome = recs[-1].object, recs[-1].outcome
    want = [r.trial for r in recs if r.object == obj and r.outcome == outcome]
    assert hgrasp(["review", str(base_run), "--object", obj, "--outcome", outcome,
                   "--print-only"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first == (f"{len(want)} trials with object {obj}, outcome {outcome}: "
                     + ", ".join(map(str, want)))
    assert hgrasp(["review", str(base_run), "--object", "no such object"]) == 2
    assert "no committed trial" in capsys.readouterr().err


def test_eval_of_the_base_run_on_a_user_object(base_run, capsys):
    import pybullet_data

    duck = os.path.join(pybullet_data.getDataPath(), "duck_vhacd.urdf")
    assert hgrasp(["eval", str(base_run), "--object", duck, "--poses", "1"]) == 0
    out = capsys.readouterr().out
    assert "duck_vhacd" in out and "overall" in out and "90%" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("duck_vhacd"))
    assert "/1" in line


def _one_line_error(res: subprocess.CompletedProcess, needle: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("hgrasp ")]
    assert lines and needle in lines[-1], res.stderr[-2000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgrasp_torch.cli", *args],
                          env=dict(os.environ, RERUN_ANALYTICS="off"), capture_output=True,
                          text=True, timeout=timeout)


def test_a_kill_during_setup_resumes_to_the_uninterrupted_trials(base_run, tmp_path):
    """SIGKILL while the learner initialises (RUN/demonstrations.pt written, init.pt not
    yet): the resume starts from those demonstrations. They are a subset of the base run's
    (three per type), so a resume that generated its own (four per type, from the seed)
    would give other trials than the uninterrupted run from the same file."""
    import torch

    demos = torch.load(base_run / "demonstrations.pt", weights_only=False)
    seen: dict = {}
    subset = [d for d in demos if seen.setdefault(d.grasp_type, 0) < 3
              and not seen.__setitem__(d.grasp_type, seen[d.grasp_type] + 1)]
    torch.save(subset, tmp_path / "subset.pt")
    trials = ["--trials", "3"]
    common = ["--demos-from", str(tmp_path / "subset.pt"), "--no-progress", "--no-rerun",
              *trials, *(x for s in SETTINGS for x in ("--set", s))]
    ref = _cli("learn", "--out", str(tmp_path / "ref"), *common)
    assert ref.returncode == 0, ref.stderr[-2000:]
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "hgrasp_torch.cli", "learn", "--out",
                             str(run), *common], env=dict(os.environ, RERUN_ANALYTICS="off"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not (run / "demonstrations.pt").exists():
            assert proc.poll() is None and time.monotonic() - t0 < 300
            time.sleep(0.01)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    if (run / "checkpoints" / "init.pt").exists():
        pytest.skip("the kill came after the initial checkpoint (a slow poll)")
    done = _cli("learn", "--resume", str(run), "--no-progress", "--no-rerun")
    assert done.returncode == 0, done.stderr[-2000:]
    names = _columns(run)
    assert [_without_times(r, names) for r in _rows(run)] == \
        [_without_times(r, names) for r in _rows(tmp_path / "ref")]


def test_a_full_disk_and_a_read_only_run_end_in_one_line(base_run, small_disk, tmp_path):
    """The base run copied to a small file system: resuming it there with the disk full,
    and then with the file system read-only, ends with one line and status 2 (no
    traceback, no Rerun error hiding the cause); its trials stay readable throughout, and
    `report` reads the read-only run into another folder."""
    run = small_disk.path / "run"
    shutil.copytree(base_run, run)
    before = _rows(run)
    filler = small_disk.fill()
    full = _cli("learn", "--resume", str(run), "--trials", str(BASE_TRIALS + 2), "--no-progress")
    _one_line_error(full, "could not be written")
    assert "disk is full" in full.stderr or "No space left" in full.stderr
    assert _rows(run) == before
    filler.unlink()
    small_disk.read_only()
    _one_line_error(_cli("learn", "--resume", str(run), "--trials", str(BASE_TRIALS + 2)),
                    "cannot be written")
    _one_line_error(_cli("report", str(run)), "Read-only file system")
    rep = _cli("report", str(run), "--out", str(tmp_path / "rep"))
    assert rep.returncode == 0 and (tmp_path / "rep" / "success_rate.png").is_file(), rep.stderr
    assert _rows(run) == before


def test_eval_refuses_a_bad_asset_before_any_trial(base_run, tmp_path):
    (tmp_path / "junk.urdf").write_bytes(os.urandom(400))
    (tmp_path / "junk.obj").write_text("not a mesh\n")
    (tmp_path / "nomesh.urdf").write_text(
        '<robot name="x"><link name="b"><visual><geometry><mesh filename="gone.obj"/>'
        '</geometry></visual></link></robot>')
    for name, needle in (("junk.urdf", "not readable XML"), ("junk.obj", "vertices"),
                         ("nomesh.urdf", "does not exist")):
        res = _cli("eval", str(base_run), "--object", str(tmp_path / name), "--poses", "1",
                   timeout=120)
        _one_line_error(res, needle)
        assert res.stdout == ""


def test_a_refinement_on_the_soft_bag_with_the_simulated_judge(base_run, tmp_path):
    """`hgrasp learn --init-from RUN --objects deformable --evaluator sim`: the base run's
    final policies on the soft bag, each rollout judged yes / no; the trials and the
    judge's answers are in the new run's store (returns 0 or the configured constant), the
    base run's trials are untouched, and a resume of the finished run changes nothing."""
    before = _rows(base_run)
    run = tmp_path / "bag"
    argv = ["learn", "--init-from", str(base_run), "--objects", "deformable", "--evaluator",
            "sim", "--trials", "3", "--out", str(run), "--no-progress", "--no-rerun",
            "--set", "evaluator.success_return=3.0"]
    assert hgrasp(argv) == 0
    assert _rows(base_run) == before
    with RunStore.open(run) as st:
        recs = st.trials()
        cfg = yaml.safe_load(st.config_yaml)
    assert len(recs) == 3 and cfg["evaluator"] == {"judge": "sim", "success_return": 3.0}
    assert {r.object for r in recs} == {"deformable"}
    for r in recs:
        assert r.ret in (0.0, 3.0) and r.success == (r.ret == 3.0)
        assert "judge: yes" in r.reason or "judge: no" in r.reason
    rows = _rows(run)
    assert hgrasp(["learn", "--resume", str(run), "--no-progress"]) == 0
    assert _rows(run) == rows
