"""`hgrasp sweep` with real rollouts: a sweep of two configurations x two seeds of a few
trials through the local and the Ray backend gives the same runs; a sweep killed halfway
continues to the same runs when given again; a run that fails does not stop the others;
a folder holding another configuration's run is refused before anything starts."""

from __future__ import annotations

import os
import pathlib
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from hgrasp_torch.cli import main as hgrasp
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.learning.store import RunStore
from hgrasp_torch.learning.sweep import plan_sweep

pytest.importorskip("pybullet")

SMALL = ["demos.per_type=2", "demos.candidates=2", "record.rerun=false"]
TRIALS = 2
SEEDS = ["0", "1"]
ENV = dict(os.environ, RERUN_ANALYTICS="off")


def _sets(values=SMALL) -> list[str]:
    return [a for v in values for a in ("--set", v)]


@pytest.fixture(scope="module")
def configs(tmp_path_factory) -> list[pathlib.Path]:
    root = tmp_path_factory.mktemp("configs")
    (root / "reps.yaml").write_text("name: REPS\npolicy:\n  method: reps\n")
    (root / "rwr.yaml").write_text("name: RWR\npolicy:\n  method: rwr\n")
    return [root / "reps.yaml", root / "rwr.yaml"]


def _rows(run: pathlib.Path) -> list[tuple]:
    with RunStore.open(run) as st:
        return [st.stored_row(i) for i in range(st.num_committed())]


def _sweep_cmd(configs, out, *extra) -> list[str]:
    return [sys.executable, "-m", "hgrasp_torch.cli", "sweep", *map(str, configs),
            "--seeds", *SEEDS, "--out", str(out), "--trials", str(TRIALS), *_sets(), *extra]


@pytest.fixture(scope="module")
def local_sweep(configs, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    assert hgrasp(["sweep", *map(str, configs), "--seeds", *SEEDS, "--out", str(out),
                   "--trials", str(TRIALS), "--workers", "2", *_sets()]) == 0
    return out


def test_local_sweep_runs_every_pair_and_skips_them_after(local_sweep, configs, capsys):
    names = [f"{c.stem}_s{s}" for s in SEEDS for c in configs]
    for name in names:
        assert len(_rows(local_sweep / name)) == TRIALS
        assert (local_sweep / "logs" / f"{name}.log").is_file()
    # each run is its configuration with its seed
    with RunStore.open(local_sweep / "rwr_s1") as st:
        assert "method: rwr" in st.config_yaml and "seed: 1" in st.config_yaml
    assert (local_sweep / "report" / "t_tests.csv").is_file()
    # the same seed gives the two configurations the same demonstrations (a paired
    # comparison); other seeds other ones
    from hgrasp_torch.learning.run import load_demonstrations

    def demos(name):
        return [(d.object_name, int(d.grasp_type), d.theta.tolist())
                for d in load_demonstrations(local_sweep / name)]

    assert demos("reps_s0") == demos("rwr_s0") != demos("reps_s1")
    capsys.readouterr()
    # given again: nothing to do
    assert hgrasp(["sweep", *map(str, configs), "--seeds", *SEEDS, "--out", str(local_sweep),
                   "--trials", str(TRIALS), "--no-report", *_sets()]) == 0
    out = capsys.readouterr().out
    assert out.count("had finished before") == len(names) + 1  # a line each, the summary


def test_ray_backend_on_a_running_cluster_gives_the_same_runs(local_sweep, configs, tmp_path):
    pytest.importorskip("ray")
    ray_bin = shutil.which("ray") or str(pathlib.Path(sys.executable).parent / "ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # a cluster authenticates its clients by a shared token (Ray's default since 2.61): the
    # head and the sweep are given the same one
    env = dict(ENV, RAY_AUTH_TOKEN=secrets.token_hex(32))
    start = subprocess.run([ray_bin, "start", "--head", "--node-ip-address", "127.0.0.1",
                            "--port", str(port), "--num-cpus", "2", "--include-dashboard",
                            "false", "--disable-usage-stats"], env=env, capture_output=True,
                           text=True, timeout=180)
    assert start.returncode == 0, start.stderr[-2000:]
    try:
        out = tmp_path / "ray"
        done = subprocess.run(_sweep_cmd(configs, out, "--backend", "ray", "--address",
                                         f"127.0.0.1:{port}", "--no-report"),
                              env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    finally:
        subprocess.run([ray_bin, "stop", "--force"], env=env, capture_output=True, timeout=120)
    for name in (f"{c.stem}_s{s}" for s in SEEDS for c in configs):
        assert _rows(out / name) == _rows(local_sweep / name), name


def test_a_killed_sweep_continues_to_the_same_runs(local_sweep, configs, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_sweep_cmd(configs, out, "--workers", "1", "--no-report"),
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        for line in proc.stdout:  # the first run finished: kill the sweep in the second
            if line.startswith("[1/4]"):
                break
        else:
            raise AssertionError(f"the sweep ended (exit {proc.wait()}) before its first run")
        time.sleep(4.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the run the sweep had started ends with it (its lock is free: the resume below takes it)
    again = subprocess.run(_sweep_cmd(configs, out, "--workers", "2", "--no-report"),
                           env=ENV, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, (again.stdout + again.stderr)[-3000:]
    assert again.stdout.count("had finished before") == 2  # the first run's line, the summary
    for name in (f"{c.stem}_s{s}" for s in SEEDS for c in configs):
        assert _rows(out / name) == _rows(local_sweep / name), name


def test_a_failing_run_does_not_stop_the_others(configs, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"env:\n  objects: [{tmp_path / 'no_such_object.urdf'}]\n")
    out = tmp_path / "sweep"
    code = hgrasp(["sweep", str(bad), str(configs[0]), "--seeds", "0", "--out", str(out),
                   "--trials", "1", "--no-report", *_sets()])
    text = capsys.readouterr().out
    assert code == 1
    assert "bad_s0: FAILED (exit 2: hgrasp learn: error:" in text, text
    assert "1 of 2 runs finished" in text and "1 failed" in text
    assert len(_rows(out / "reps_s0")) == 1
    assert "no_such_object" in (out / "logs" / "bad_s0.log").read_text()


def test_a_sweep_refuses_a_folder_with_another_configurations_run(local_sweep, configs,
                                                                   tmp_path):
    # the folder's reps_s0 was run with SMALL; without those settings it is another experiment
    with pytest.raises(ConfigError, match="another configuration.*demos.per_type"):
        plan_sweep([configs[0]], [0], local_sweep, trials=TRIALS)
    plan = plan_sweep([configs[0]], [0, 1], local_sweep, trials=TRIALS + 3, overrides=SMALL)
    assert [(r.action, r.trials_done, r.target) for r in plan] == [("resume", 2, 5)] * 2
    assert plan[0].argv == ("learn", "--resume", str(local_sweep / "reps_s0"),
                            "--trials", "5")
    with pytest.raises(ConfigError, match="same name"):
        plan_sweep([configs[0], configs[0]], [0], tmp_path)
    with pytest.raises(ConfigError, match="each seed once"):
        plan_sweep(configs, [0, 0], tmp_path)
