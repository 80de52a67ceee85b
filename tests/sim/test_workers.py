"""Simulators in worker processes: the same observations and rollouts as a local simulator,
rollouts that overlap in time, typed errors, and a crashed worker replaced."""

from __future__ import annotations

import functools
import os
import signal

import numpy as np
import pytest

from hgrasp_torch.environment import Environment, GraspType
from hgrasp_torch.exceptions import AssetError, ConfigError
from hgrasp_torch.sim import GraspSimulator
from hgrasp_torch.sim.workers import WorkerCrashedError, start_workers

# a worker imports its factory: the package's own classes, not this test module's functions
_simulator = functools.partial(GraspSimulator, seed=0)


@pytest.fixture(scope="module")
def workers():
    envs = start_workers(_simulator, 2)
    yield envs
    for e in envs:
        e.close()


def test_a_worker_reproduces_the_local_simulator(sim, workers) -> None:
    """Oracle: the local simulator, which is deterministic in the scene seed."""
    remote = workers[0]
    assert isinstance(remote, Environment)
    assert list(remote.grasp_types) == list(sim.grasp_types)
    obs_r = remote.reset("W2", seed=11)
    obs_l = sim.reset("W2", seed=11)
    np.testing.assert_array_equal(obs_r.points, obs_l.points)
    np.testing.assert_array_equal(obs_r.object_pose, obs_l.object_pose)
    th = sim.scripted_theta(GraspType.POWER, np.random.default_rng(5))
    r_l = sim.execute(th, GraspType.POWER)
    r_r = remote.execute(th, GraspType.POWER)
    assert r_r.outcome == r_l.outcome and r_r.ret == r_l.ret
    assert r_r.lift_height == r_l.lift_height
    np.testing.assert_array_equal(r_r.joint_path, r_l.joint_path)
    np.testing.assert_array_equal(remote.observe().points, sim.observe().points)


def test_submitted_rollouts_run_in_their_own_processes(sim, workers) -> None:
    """Two workers are two processes (neither this one); calls submitted to both before
    either is waited for each come back with the local simulator's answer. How much the
    rollouts overlap in time is measured in benchmarks/bench_parallel.py."""
    pids = {w.pid for w in workers}
    assert len(pids) == 2 and os.getpid() not in pids and None not in pids
    sim.reset("M1", seed=4)
    th = sim.scripted_theta(GraspType.MEDIUM_WRAP, np.random.default_rng(2))
    expected = sim.execute(th, GraspType.MEDIUM_WRAP)
    resets = [w.submit("reset", "M1", seed=4) for w in workers]
    for f in resets:
        f.result()
    futures = [w.submit("execute", th, GraspType.MEDIUM_WRAP) for w in workers]
    for f in futures:
        r = f.result()
        assert (r.outcome, r.ret, r.lift_height) == (
            expected.outcome, expected.ret, expected.lift_height)


def test_a_simulator_error_reaches_the_caller_and_the_worker_stays(workers) -> None:
    w = workers[1]
    with pytest.raises(ConfigError, match="unknown object"):
        w.reset("no-such-object", seed=1)
    assert w.reset("P1", seed=2).object_name == "P1"
    with pytest.raises(ConfigError, match="serves"):
        w.submit("close")


def test_a_factory_that_fails_is_its_own_error() -> None:
    with pytest.raises(AssetError):
        start_workers(functools.partial(GraspSimulator, robot="nope"), 1)
    with pytest.raises(ConfigError):
        start_workers(_simulator, 0)
    with pytest.raises(ConfigError, match="backend"):
        start_workers(_simulator, 1, backend="threads")


def test_a_killed_worker_fails_its_call_and_is_restarted(sim) -> None:
    sim.reset("P2", seed=3)
    th = sim.scripted_theta(GraspType.PRECISION, np.random.default_rng(0))
    (env,) = start_workers(_simulator, 1)
    try:
        env.reset("P2", seed=3)
        pid = env.pid
        fut = env.submit("execute", th, GraspType.PRECISION)
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(WorkerCrashedError, match="died"):
            fut.result()
        obs = env.reset("P2", seed=3)  # a fresh worker from the same factory
        assert obs.object_name == "P2" and env.pid != pid
    finally:
        env.close()


def test_a_ray_actor_reproduces_the_local_simulator_and_its_errors(sim) -> None:
    """The same as a worker process, hosted by a Ray actor on a local Ray instance."""
    ray = pytest.importorskip("ray")
    started = ray.is_initialized()
    (env,) = start_workers(_simulator, 1, backend="ray")
    try:
        obs_r = env.reset("W2", seed=11)
        obs_l = sim.reset("W2", seed=11)
        np.testing.assert_array_equal(obs_r.points, obs_l.points)
        th = sim.scripted_theta(GraspType.POWER, np.random.default_rng(5))
        r_l = sim.execute(th, GraspType.POWER)
        r_r = env.execute(th, GraspType.POWER)
        assert (r_r.outcome, r_r.ret, r_r.reason) == (r_l.outcome, r_l.ret, r_l.reason)
        with pytest.raises(ConfigError, match="unknown object") as err:
            env.reset("no-such-object", seed=1)
        assert type(err.value) is ConfigError
    finally:
        env.close()
        if not started:
            ray.shutdown()
