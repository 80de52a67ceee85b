"""The `hgrasp` command: clean one-line failures, report and review on a stored run."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest

from hgrasp_torch.cli import main
from hgrasp_torch.learning.records import PHASES, TrialRecord
from hgrasp_torch.learning.store import RunStore


def _one_error_line(capsys, argv) -> str:
    code = main(argv)
    out = capsys.readouterr()
    assert code == 2, (code, out)
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["learn", "--set", "policy.method=ppo"], "policy.method"),
        (["learn", "--set", "policy.kl_bound=-2"], "policy.kl_bound"),
        (["learn", "--set", "acquisition.name=Bogus"], "acquisition.name"),
        (["learn", "--set", "nonsense.key=1"], "nonsense"),
        (["learn", "--set", "trials"], "key.path=value"),
        (["learn", "--trials", "-3"], "--trials"),
        (["learn", "--config", "/nonexistent/config.yaml"], "does not exist"),
        (["learn", "--resume", "/nonexistent/run"], "does not exist"),
        (["learn", "--resume", "/nonexistent/run", "--seed", "3"], "--resume"),
        (["report", "/nonexistent/run"], "does not exist"),
        (["eval", "/nonexistent/run"], "does not exist"),
        (["review", "/nonexistent/run"], "does not exist"),
        (["sweep", "/nonexistent/c.yaml", "--seeds", "0", "--out", "/tmp/x"], "does not exist"),
        (["sweep", "--seeds", "0", "--out", "/tmp/x", "--workers", "0", "c.yaml"],
         "--workers"),
    ],
)
def test_bad_input_gives_one_line(capsys, argv, needle):
    line = _one_error_line(capsys, argv)
    assert line.startswith(f"hgrasp {argv[0]}: error:") and needle in line


def test_bad_yaml_file_and_missing_object(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy:\n  method: [reps\n")
    assert "not valid YAML" in _one_error_line(capsys, ["learn", "--config", str(bad)])
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("policy:\n  window: 1\n")
    assert "policy.window" in _one_error_line(capsys, ["learn", "--config", str(wrong)])
    run = _fake_run(tmp_path / "run", 3)
    line = _one_error_line(capsys, ["eval", str(run), "--object", str(tmp_path / "no.urdf")])
    assert "no such file" in line


def test_console_script_exit_status_and_no_traceback(tmp_path):
    env = dict(os.environ, RERUN_ANALYTICS="off")
    proc = subprocess.run(
        [sys.executable, "-m", "hgrasp_torch.cli", "learn", "--set", "policy.method=ppo",
         "--out", str(tmp_path / "r")], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()  # nothing is created for a bad configuration


def _fake_run(root, n: int):
    """A run directory with ``n`` synthetic rows (store mechanics only, no learning)."""
    store = RunStore.create(root, "seed: 0\n")
    for i in range(n):
        store.commit_trial(TrialRecord(
            trial=i, object="o", grasp_type=i % 3, ret=float(i % 2), success=bool(i % 2),
            outcome="success" if i % 2 else "slipped", pred_mean=0.5,
            timings=dict.fromkeys(PHASES, 0.1) | {"total": 1.0}), None)
    store.close()
    return root


def test_report_writes_png_and_csv(capsys, tmp_path):
    a = _fake_run(tmp_path / "cfg_s0", 30)
    b = _fake_run(tmp_path / "cfg_s1", 10)
    out = tmp_path / "rep"
    assert main(["report", str(a), str(b), "--out", str(out), "--window", "5"]) == 0
    text = capsys.readouterr().out
    assert "cfg_s0: 30 trials" in text and "cfg_s1: 10 trials" in text
    for name in ("success_rate.png", "gp_error.png", "curves.csv"):
        assert (out / name).stat().st_size > 0
    rows = list(csv.DictReader(open(out / "curves.csv")))
    assert len(rows) == 40
    # alternating success -> the 5-trial moving average after trial 4 is 2/5 or 3/5
    rates = [float(r["success_rate"]) for r in rows if r["run"] == "cfg_s0"][4:]
    assert set(round(x, 6) for x in rates) <= {0.4, 0.6}
    assert all(abs(float(r["abs_error"]) - 0.5) < 1e-12 for r in rows)
    # several runs: the seed table and the curve over seeds, plus the selection tables
    assert "mean of 2" in text
    for name in ("success_over_seeds.png", "selection.csv", "own_type.csv",
                 "own_type_by_object.csv"):
        assert (out / name).stat().st_size > 0


def test_report_groups_runs_by_configuration(capsys, tmp_path):
    # folders of seed runs: one configuration per folder
    runs = [_fake_run(tmp_path / cfg / f"s{k}", 20) for cfg in ("before", "after") for k in (0, 1)]
    assert main(["report", *map(str, runs), "--out", str(tmp_path / "rep")]) == 0
    text = capsys.readouterr().out
    assert "before:" in text and "after:" in text and text.count("mean of 2") == 2
    # links gathered into one folder under one name form one group, whatever they point to
    (tmp_path / "picked").mkdir()
    links = []
    for k, run in enumerate(runs[1:3]):
        links.append(tmp_path / "picked" / f"mixed_s{k}")
        links[-1].symlink_to(run, target_is_directory=True)
    assert main(["report", str(tmp_path / "picked"), "--out", str(tmp_path / "rep2")]) == 0
    text = capsys.readouterr().out
    assert "before:" not in text and text.count("mean of 2") == 1
    # a sweep's folder: <config>_s<seed>, several configurations side by side
    for cfg in ("a", "b"):
        for k in (0, 1, 2):
            _fake_run(tmp_path / "sweep" / f"{cfg}_s{k}", 10)
    assert main(["report", str(tmp_path / "sweep")]) == 0
    text = capsys.readouterr().out
    assert "a:" in text and "b:" in text and text.count("mean of 3") == 2
    assert (tmp_path / "sweep" / "report" / "curves_over_seeds.csv").is_file()


def test_report_of_one_run_prints_its_diagnostics(capsys, tmp_path):
    a = _fake_run(tmp_path / "a", 12)
    assert main(["report", str(a), "--block", "5"]) == 0
    text = capsys.readouterr().out
    assert "chosen grasp type against the object's own type, per 5 trials" in text
    assert "calibration" in text
    assert main(["report", str(a), "--block", "0"]) == 2


def test_check_gp_refuses_other_keys_and_needs_the_initial_checkpoint(capsys, tmp_path):
    a = _fake_run(tmp_path / "a", 3)
    assert main(["check-gp", str(a), "--set", "policy.method=rwr"]) == 2
    assert "changes only" in capsys.readouterr().err
    assert main(["check-gp", str(a)]) == 2  # the fake run has no init.pt
    assert "init.pt" in capsys.readouterr().err


def test_report_of_an_empty_run_fails_cleanly(capsys, tmp_path):
    run = _fake_run(tmp_path / "e", 0)
    assert "no committed trials" in _one_error_line(capsys, ["report", str(run)])


def test_review_without_recording_and_print_only(capsys, tmp_path, monkeypatch):
    run = _fake_run(tmp_path / "r", 2)
    assert "no Rerun recording" in _one_error_line(capsys, ["review", str(run)])
    (run / "run.rrd").write_bytes(b"")
    assert main(["review", str(run), "--print-only"]) == 0
    assert capsys.readouterr().out.strip() == str(run / "run.rrd")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code = main(["review", str(run)])
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert code == 1 and cap.out == "" and len(err) == 1
    assert "cannot start the Rerun viewer" in err[0] and str(run / "run.rrd") in err[0]


@pytest.mark.parametrize(("script", "code", "stream", "needle"), [
    ("echo 'no display server' >&2; exit 3", 1, "err", "exited with status 3 (no display"),
    ("sleep 20", 0, "out", "opened"),
])
def test_review_says_whether_the_viewer_it_started_is_running(capsys, tmp_path, monkeypatch,
                                                              script, code, stream, needle):
    """A viewer that exits at once (it could not open a window) is reported as a failure
    with its own message on stderr, not as opened; one that stays up is opened."""
    run = _fake_run(tmp_path / "r", 2)
    (run / "run.rrd").write_bytes(b"")
    bindir = tmp_path / "bin"
    bindir.mkdir()
    exe = bindir / "rerun"
    exe.write_text(f"#!/bin/sh\n{script}\n")
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bindir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr("hgrasp_torch.cli.REVIEW_START_WAIT", 1.0)
    assert main(["review", str(run)]) == code
    cap = capsys.readouterr()
    text = getattr(cap, stream)
    assert needle in text and str(run / "run.rrd") in text
    assert (cap.out if stream == "err" else cap.err) == ""


@pytest.mark.parametrize(("flags", "timeline"), [
    (["--object", "M1"], "object M1"),
    (["--type", "medium_wrap"], "type medium_wrap"),
    (["--outcome", "slipped"], "outcome slipped"),
    (["--object", "M1", "--outcome", "slipped"], "trial"),
    (["--trial", "3", "--object", "M1"], "trial"),
    ([], "trial"),
])
def test_review_steps_on_the_timeline_of_its_selection(flags, timeline):
    """One filter: the viewer goes to that selection's timeline, the one the recording
    writes for its trials (so its arrows step to the next trial of the object)."""
    from hgrasp_torch.cli import _review_timeline, build_parser
    from hgrasp_torch.viz.rerun_logger import selection_timelines

    args = build_parser().parse_args(["review", "RUN", *flags])
    assert _review_timeline(args) == timeline
    if timeline != "trial":
        assert timeline in selection_timelines("M1", 2, "slipped")


def test_salvage_of_a_healthy_run_and_of_a_missing_one(capsys, tmp_path):
    run = _fake_run(tmp_path / "r", 5)
    assert main(["salvage", str(run), "--out", str(tmp_path / "copy")]) == 0
    assert "salvaged 5 trials" in capsys.readouterr().out
    with RunStore.open(tmp_path / "copy") as store:
        assert store.num_committed() == 5
    assert "not a run directory" in _one_error_line(
        capsys, ["salvage", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")])


def test_report_pools_the_collision_readings_of_a_configurations_seeds(capsys, tmp_path):
    """Runs whose store holds the executed approach's clearance: the report counts, over
    the seeds of a configuration, the trials planned into the table and how many collided."""
    for k in (0, 1):
        store = RunStore.create(tmp_path / f"coll_s{k}", "seed: 0\n")
        for i in range(10):  # trials 0-2 planned 1 mm into the table; trials 0 and 1 collided
            out = "collision" if i < 2 else ("success" if i % 2 else "slipped")
            store.commit_trial(TrialRecord(
                trial=i, object="M1", grasp_type=2, outcome=out, success=out == "success",
                clearance=-0.001 if i < 3 else 0.01, collision_cost=0.0,
                timings=dict.fromkeys(PHASES, 0.1) | {"total": 1.0}), None)
        store.close()
    assert main(["report", str(tmp_path / "coll_s0"), str(tmp_path / "coll_s1"),
                 "--out", str(tmp_path / "rep")]) == 0
    text = capsys.readouterr().out
    assert "2 runs pooled" in text
    line = next(t for t in text.splitlines() if "clearance < 0" in t)
    assert "6 trials" in line and "4 collided" in line and "( 66.7 %)" in line
