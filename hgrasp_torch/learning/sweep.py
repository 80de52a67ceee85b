"""Sweeps: configurations x seeds as independent learning runs, locally or on Ray.

Each run of a sweep is one ``hgrasp learn`` in a process of its own, writing its own run
store to ``OUT/<config>_s<seed>`` (the configuration file's stem and the seed). A sweep is
idempotent: a run that has reached its trials is skipped, one that was interrupted is
resumed, one that never started is started, so an interrupted sweep is continued by giving
the same command again. One run's failure (a crash, a bad asset, a physics fault that ends
the process) is reported with the tail of its log and does not stop the others.

Backends:

* ``local``: a pool of ``workers`` processes on this machine.
* ``ray``: one Ray task (one CPU) per run, on a local Ray instance started for the sweep,
  or on a running cluster given by its address (``ray start --head`` on one machine,
  ``ray start --address HEAD`` on the others). On a cluster every node must have this
  package installed and ``OUT`` must be storage that every node sees at the same path:
  the runs are written where their task runs.

A child process is told to end when the process that started it ends (``PR_SET_PDEATHSIG``
on Linux), so a killed sweep leaves no run behind that holds its store's lock.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import pathlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from hgrasp_torch.exceptions import ConfigError, RunStoreError
from hgrasp_torch.learning.config import (
    LearnConfig,
    config_differences,
    config_from_store,
    load_config,
)

__all__ = ["SweepRun", "RunOutcome", "SweepResult", "plan_sweep", "check_backend", "run_sweep",
           "BACKENDS"]

BACKENDS = ("local", "ray")

#: Lines of a failed run's log shown in its progress line.
TAIL_LINES = 3


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep.

    Attributes:
        name: ``<config stem>_s<seed>``, the run directory's name.
        config_file: the YAML configuration.
        seed: the run's seed.
        run_dir: ``OUT/<name>``.
        config: the configuration the run has (its file, the overrides and the seed).
        action: ``"start"``, ``"resume"`` or ``"skip"`` (the run has its trials).
        argv: the ``hgrasp`` arguments that start or resume it (empty for ``"skip"``).
        trials_done: trials the run's store held when the sweep was planned.
        target: the trials it is to reach.
    """

    name: str
    config_file: pathlib.Path
    seed: int
    run_dir: pathlib.Path
    config: LearnConfig
    action: str
    argv: tuple[str, ...]
    trials_done: int
    target: int


@dataclass(frozen=True)
class RunOutcome:
    """What became of one run: ``status`` is ``"finished"``, ``"skipped"`` or ``"failed"``."""

    run: SweepRun
    status: str
    returncode: int
    seconds: float
    message: str
    log: pathlib.Path | None


@dataclass(frozen=True)
class SweepResult:
    """The outcomes of a sweep, in the order of its plan."""

    outcomes: tuple[RunOutcome, ...]
    seconds: float

    @property
    def failed(self) -> tuple[RunOutcome, ...]:
        return tuple(o for o in self.outcomes if o.status == "failed")

    @property
    def run_dirs(self) -> tuple[pathlib.Path, ...]:
        """The directories of the runs that hold their trials (finished now or before)."""
        return tuple(o.run.run_dir for o in self.outcomes if o.status != "failed")

    def format(self) -> str:
        n = len(self.outcomes)
        done = sum(o.status == "finished" for o in self.outcomes)
        skipped = sum(o.status == "skipped" for o in self.outcomes)
        text = (f"sweep: {done} of {n} runs finished, {skipped} had finished before, "
                f"{len(self.failed)} failed ({_duration(self.seconds)})")
        for o in self.failed:
            text += f"\n  failed: {o.run.name}: {o.message}"
        return text


def _run_name(config_file: pathlib.Path, seed: int) -> str:
    return f"{config_file.stem}_s{seed}"


def plan_sweep(configs: Sequence[str | os.PathLike[str]], seeds: Sequence[int],
               out: str | os.PathLike[str], *, trials: int | None = None,
               overrides: Sequence[str] = ()) -> list[SweepRun]:
    """The runs of a sweep and what each needs, checked before anything is started.

    Args:
        configs: YAML configuration files (their stems name the runs and must differ).
        seeds: the seeds, each run once per configuration.
        out: the sweep's folder.
        trials: trials of every run (its configuration's ``trials`` otherwise); a finished
            run is continued to a larger number.
        overrides: ``key=value`` settings applied to every configuration, as ``hgrasp learn
            --set`` does.

    Raises:
        ConfigError: a configuration that does not load, two configurations of one stem,
            repeated seeds, a bad trial count, or a run directory that holds a run of
            another configuration (the sweep would mix two experiments under one name).
        RunStoreError: an existing run's store cannot be read.
    """
    if not configs:
        raise ConfigError("a sweep needs at least one configuration file")
    if not seeds:
        raise ConfigError("a sweep needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds: each seed once, got {list(seeds)}")
    if trials is not None and trials < 0:
        raise ConfigError(f"--trials: expected a number >= 0, got {trials}")
    files = [pathlib.Path(c) for c in configs]
    stems: dict[str, pathlib.Path] = {}
    for f in files:
        if f.stem in stems:
            raise ConfigError(f"configurations {str(stems[f.stem])!r} and {str(f)!r} have the "
                              f"same name {f.stem!r}: their runs would share directories")
        stems[f.stem] = f
    out = pathlib.Path(out)
    plan = []
    for seed in seeds:  # seed by seed: a sweep stopped early has every configuration alike
        for f in files:
            sets = [*overrides, f"seed={seed}"] + ([f"trials={trials}"] if trials is not None
                                                   else [])
            cfg = load_config(f, sets)
            plan.append(_plan_run(f, seed, out / _run_name(f, seed), cfg, overrides, trials))
    return plan


def _plan_run(config_file: pathlib.Path, seed: int, run_dir: pathlib.Path, cfg: LearnConfig,
              overrides: Sequence[str], trials: int | None) -> SweepRun:
    name = run_dir.name
    if not (run_dir / "trials.db").is_file():
        argv = ["learn", "--config", str(config_file), "--seed", str(seed), "--out",
                str(run_dir)]
        for o in overrides:
            argv += ["--set", o]
        if trials is not None:
            argv += ["--trials", str(trials)]
        return SweepRun(name, config_file, seed, run_dir, cfg, "start", tuple(argv), 0,
                        cfg.trials)
    from hgrasp_torch.learning.store import RunStore

    with RunStore.open(run_dir) as store:
        stored = config_from_store(store.config_yaml)
        done = store.num_committed()
        stored_target = int(store.get_meta("target_trials") or stored.trials)
    diff = config_differences(cfg, stored, ignore=("name", "trials"), effective=True)
    if diff:
        what = ", ".join(f"{k}: {a!r} here, {b!r} there" for k, (a, b) in diff.items())
        raise ConfigError(f"{run_dir} holds a run of another configuration ({what}); give "
                          "the sweep another --out or remove that run")
    target = trials if trials is not None else stored_target
    if done >= target:
        return SweepRun(name, config_file, seed, run_dir, replace(cfg, trials=target), "skip",
                        (), done, target)
    argv = ["learn", "--resume", str(run_dir)]
    if target != stored_target:
        argv += ["--trials", str(target)]
    return SweepRun(name, config_file, seed, run_dir, replace(cfg, trials=target), "resume",
                    tuple(argv), done, target)


# ------------------------------------------------------------------------- one run

def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def execute_run(argv: Sequence[str], log_path: str) -> tuple[int, float, str]:
    """Runs ``hgrasp ARGV`` in a new process, its output appended to ``log_path``.

    Returns the exit status, the seconds it took and the last lines of its output. This is
    the unit of work of both backends (a Ray task calls it on the node that runs it).
    """
    log = pathlib.Path(log_path)
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RERUN_ANALYTICS="off", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "hgrasp_torch.cli", *argv, "--no-progress"]
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ hgrasp {' '.join(argv)} --no-progress\n")
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env,
                              stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    seconds = time.perf_counter() - t0
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return proc.returncode, seconds, "\n".join(lines[-TAIL_LINES:])


def _describe_failure(code: int, tail: str) -> str:
    if code < 0:
        try:
            why = f"killed by {signal.Signals(-code).name}"
        except ValueError:
            why = f"killed by signal {-code}"
    else:
        why = f"exit {code}"
    last = tail.splitlines()[-1] if tail else "no output"
    return f"{why}: {last}"


def _finished_line(run: SweepRun) -> str:
    from hgrasp_torch.learning.diagnostics import seed_table
    from hgrasp_torch.learning.store import RunStore

    try:
        with RunStore.open(run.run_dir) as store:
            recs = store.trials(candidates=False)
    except (RunStoreError, OSError) as exc:
        return f"its store cannot be read back ({exc})"
    row = seed_table({run.name: recs})[0]
    text = f"{row.trials} trials, success {100 * row.overall:.1f} % overall"
    if row.trials >= 100:
        text += f", {100 * row.last_100:.1f} % in the last 100"
    return text


# ------------------------------------------------------------------------- the sweep

def check_backend(backend: str, workers: int | None, address: str | None) -> None:
    """Checks the options of :func:`run_sweep` (before a sweep is planned).

    Raises:
        ConfigError: an unknown backend, ``workers < 1``, or ``address`` without Ray.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers: expected a number >= 1, got {workers}")
    if address is not None and backend != "ray":
        raise ConfigError("--address is the address of a Ray cluster: give --backend ray")


def run_sweep(plan: Sequence[SweepRun], out: str | os.PathLike[str], *,
              backend: str = "local", workers: int | None = None,
              address: str | None = None,
              progress: Callable[[str], None] | None = print) -> SweepResult:
    """Runs the runs of ``plan`` that are not finished; returns every run's outcome.

    Args:
        plan: from :func:`plan_sweep`.
        out: the sweep's folder (each run's log goes to ``OUT/logs/<run>.log``).
        backend: ``"local"`` (a process pool here) or ``"ray"``.
        workers: runs at once (local: default the number of CPUs; Ray: default as many as
            the cluster schedules, one CPU each).
        address: Ray only: a running cluster's address (``"auto"``, ``"HOST:PORT"``);
            ``None`` starts a local instance of ``workers`` CPUs.
        progress: called with one line per run as it finishes (``None``: silent).

    Raises:
        ConfigError: an unknown backend, ``workers < 1``, ``address`` without Ray, or Ray
            not installed.
    """
    check_backend(backend, workers, address)
    say = progress or (lambda line: None)
    t0 = time.perf_counter()
    out = pathlib.Path(out)
    outcomes: dict[str, RunOutcome] = {}
    todo = []
    for run in plan:
        if run.action == "skip":
            outcomes[run.name] = RunOutcome(run, "skipped", 0, 0.0,
                                            f"had finished before ({run.trials_done} trials)",
                                            None)
            say(f"{run.name}: had finished before ({run.trials_done} trials), skipped")
        else:
            todo.append(run)
    if todo:
        out.mkdir(parents=True, exist_ok=True)
    count = [len(outcomes)]

    def finish(run: SweepRun, code: int, seconds: float, tail: str) -> None:
        count[0] += 1
        log = _log_of(out, run)
        if code == 0:
            msg = _finished_line(run)
            outcomes[run.name] = RunOutcome(run, "finished", 0, seconds, msg, log)
            verb = "started and finished" if run.action == "start" else "resumed and finished"
            say(f"[{count[0]}/{len(plan)}] {run.name}: {verb}, {msg} "
                f"({_duration(seconds)})")
        else:
            msg = _describe_failure(code, tail)
            outcomes[run.name] = RunOutcome(run, "failed", code, seconds, msg, log)
            say(f"[{count[0]}/{len(plan)}] {run.name}: FAILED ({msg}); its log: {log}")

    if todo and backend == "local":
        _run_local(todo, out, workers or os.cpu_count() or 1, finish)
    elif todo:
        _run_ray(todo, out, workers, address, finish)
    ordered = tuple(outcomes[r.name] for r in plan)
    return SweepResult(ordered, time.perf_counter() - t0)


def _log_of(out: pathlib.Path, run: SweepRun) -> pathlib.Path:
    return out / "logs" / f"{run.name}.log"


def _run_local(todo: Sequence[SweepRun], out: pathlib.Path, workers: int,
               finish: Callable[[SweepRun, int, float, str], None]) -> None:
    # threads suffice: each run is a process of its own, the thread only waits for it (and
    # stays alive while it runs, which the child's parent-death signal needs)
    with cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sweep") as pool:
        futures = {pool.submit(execute_run, r.argv, str(_log_of(out, r))): r for r in todo}
        try:
            for fut in cf.as_completed(futures):
                finish(futures[fut], *fut.result())
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_ray(todo: Sequence[SweepRun], out: pathlib.Path, workers: int | None,
             address: str | None, finish: Callable[[SweepRun, int, float, str], None]) -> None:
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'hgrasp-torch[distributed]'"
                          ) from None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False,
                                      configure_logging=False)
        if address is None:
            kwargs["num_cpus"] = workers or os.cpu_count() or 1
        else:
            kwargs["address"] = address
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ConfigError(f"cannot connect to the Ray cluster at {address!r}: {exc}"
                              ) from None
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(execute_run)
        limit = workers if workers is not None else len(todo)
        pending: dict[Any, SweepRun] = {}
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < limit:
                run = queue.pop(0)
                pending[task.remote(run.argv, str(_log_of(out, run)))] = run
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                run = pending.pop(ref)
                try:
                    code, seconds, tail = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died, the node was lost
                    code, seconds, tail = 1, 0.0, f"the Ray task failed: {type(exc).__name__}"
                finish(run, code, seconds, tail)
    finally:
        if started_here:
            ray.shutdown()


def _duration(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")

