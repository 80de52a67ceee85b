"""Simulators in worker processes (or Ray actors), each behind the ``Environment`` protocol.

Parallel trials (``hgrasp learn --parallel q``) run ``q`` rollouts at once: the learner
keeps its models in the main process and sends each worker a scene to set up and a theta to
execute. A :class:`RemoteEnvironment` is that worker seen from the main process: it has the
methods of :class:`~hgrasp_torch.environment.Environment` (``reset``, ``observe``,
``execute``, ``grasp_types``), blocking as a local simulator's do, and ``submit`` for the
non-blocking form the rounds of parallel trials use::

    envs = start_workers(functools.partial(make_environment, config), 2)
    futures = [env.submit("reset", None, seed=s) for env, s in zip(envs, seeds)]
    observations = [f.result() for f in futures]

Each worker builds its own simulator with the factory it is given (it must be picklable: a
module-level function or a :func:`functools.partial` of one), so a worker's PyBullet client
never crosses a process boundary. A worker that dies (a segfault in the physics, a kill)
raises :class:`WorkerCrashedError` from the call that was waiting for it; the next call
starts a fresh worker from the same factory, so one crashed rollout is one failed trial.

``backend="ray"`` hosts the simulators as Ray actors (one CPU each) instead, on the local
Ray instance or on the cluster ``ray.init`` connects to.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import threading
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from hgrasp_torch.environment import Environment, GraspType
from hgrasp_torch.exceptions import ConfigError, SimulationError

__all__ = ["RemoteEnvironment", "WorkerCrashedError", "start_workers", "WORKER_BACKENDS"]

#: Hosts of the simulators of parallel trials.
WORKER_BACKENDS = ("process", "ray")

#: Methods a worker serves (the Environment protocol plus what review and the learner's
#: collision cost ask of a simulator).
_METHODS = frozenset({"reset", "observe", "execute", "render", "getattr"})


class WorkerCrashedError(SimulationError):
    """A simulator worker died while it held a call (its process exited or was killed)."""


class _Host:
    """The simulator a worker owns; :meth:`call` runs one method on it."""

    def __init__(self, factory: Callable[[], Environment]) -> None:
        self.env = factory()

    def call(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        if method == "getattr":
            return getattr(self.env, args[0])
        # Ray hands NumPy arguments over as read-only views of its object store; the
        # simulator may write into what it is given, as it may in a local call
        args = tuple(_writable(a) for a in args)
        kwargs = {k: _writable(v) for k, v in kwargs.items()}
        return getattr(self.env, method)(*args, **kwargs)

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            with contextlib.suppress(Exception):
                close()


def _writable(x: Any) -> Any:
    import numpy as np

    return x.copy() if isinstance(x, np.ndarray) and not x.flags.writeable else x


def _serve(conn: Any, factory: Callable[[], Environment]) -> None:
    """A worker process: builds the simulator, then answers calls until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the main process, which
    # then closes the workers; a worker must not die in the middle of a rollout first
    try:
        host = _Host(factory)
    except BaseException as exc:  # noqa: BLE001 - reported to the main process
        conn.send(("err", _portable(exc)))
        return
    conn.send(("ok", None))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg is None:
                return
            method, args, kwargs = msg
            try:
                conn.send(("ok", host.call(method, args, kwargs)))
            except BaseException as exc:  # noqa: BLE001 - the caller's trial fails, not us
                conn.send(("err", _portable(exc)))
    finally:
        host.close()


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it pickles, else a :class:`SimulationError` with its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        tb = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        return SimulationError(f"in a simulator worker: {tb}")


class _Future:
    """The pending answer of one call to a worker."""

    def __init__(self, get: Callable[[], Any]) -> None:
        self._get = get
        self._done = False
        self._value: Any = None
        self._error: BaseException | None = None

    def result(self) -> Any:
        if not self._done:
            try:
                self._value = self._get()
            except BaseException as exc:  # noqa: BLE001 - re-raised to every caller
                self._error = exc
            self._done = True
        if self._error is not None:
            raise self._error
        return self._value


class _ProcessWorker:
    """One worker process and the pipe to it."""

    def __init__(self, factory: Callable[[], Environment], name: str) -> None:
        self.factory = factory
        self.name = name
        self._proc: Any = None
        self._conn: Any = None
        self._busy = threading.Lock()

    def start(self) -> None:
        ctx = mp.get_context("spawn")  # no fork of a process holding torch and BLAS threads
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, self.factory), name=self.name,
                           daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        status, value = self._receive()
        if status != "ok":
            self.stop()
            raise value

    def _receive(self) -> tuple[str, Any]:
        try:
            return self._conn.recv()
        except (EOFError, OSError, ConnectionError):
            code = self._proc.exitcode if self._proc is not None else None
            if self._proc is not None:
                self._proc.join(timeout=1.0)
                code = self._proc.exitcode
            self._proc, self._conn = None, None
            raise WorkerCrashedError(f"simulator worker {self.name} died "
                                     f"(exit code {code})") from None

    def submit(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> _Future:
        self._busy.acquire()
        try:
            if self._proc is None or not self._proc.is_alive():
                self._proc, self._conn = None, None
                self.start()
            self._conn.send((method, args, kwargs))
        except BaseException:
            self._busy.release()
            raise

        def get() -> Any:
            try:
                status, value = self._receive()
            finally:
                self._busy.release()
            if status != "ok":
                raise value
            return value

        return _Future(get)

    def stop(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn, self._proc = None, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.send(None)
            with contextlib.suppress(Exception):
                conn.close()
        if proc is not None:
            proc.join(timeout=10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5.0)

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid


class _RayWorker:
    """One Ray actor hosting a simulator."""

    def __init__(self, factory: Callable[[], Environment], name: str) -> None:
        import ray

        self.factory = factory
        self.name = name
        self._ray = ray
        self._actor: Any = None

    def start(self) -> None:
        actor_cls = self._ray.remote(num_cpus=1, max_restarts=0)(_Host)
        self._actor = actor_cls.remote(self.factory)

    def submit(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> _Future:
        if self._actor is None:
            self.start()
        ref = self._actor.call.remote(method, args, kwargs)

        def get() -> Any:
            from ray.exceptions import ActorDiedError, RayTaskError

            try:
                return self._ray.get(ref)
            except ActorDiedError as exc:
                self._actor = None
                raise WorkerCrashedError(f"simulator actor {self.name} died: {exc}") from None
            except RayTaskError as exc:
                cause = getattr(exc, "cause", None)  # what the simulator raised, as raised
                if isinstance(cause, BaseException):
                    raise cause from None
                raise exc.as_instanceof_cause() from None

        return _Future(get)

    def stop(self) -> None:
        if self._actor is not None:
            with contextlib.suppress(Exception):
                self._ray.get(self._actor.close.remote(), timeout=10)
            with contextlib.suppress(Exception):
                self._ray.kill(self._actor)
        self._actor = None

    @property
    def pid(self) -> int | None:
        return None


class RemoteEnvironment:
    """A simulator in a worker, with the :class:`~hgrasp_torch.environment.Environment`
    methods. Build them with :func:`start_workers`.

    Attributes other than the protocol's (``objects``, ``object_names``, ...) are fetched
    from the worker's simulator once and cached; they must pickle.
    """

    def __init__(self, worker: _ProcessWorker | _RayWorker) -> None:
        self._worker = worker
        self._cache: dict[str, Any] = {}

    # the Environment protocol ------------------------------------------------------
    @property
    def grasp_types(self) -> Sequence[GraspType]:
        return self._attr("grasp_types")

    def reset(self, object_name: str | None = None, seed: int | None = None) -> Any:
        return self.submit("reset", object_name, seed=seed).result()

    def observe(self) -> Any:
        return self.submit("observe").result()

    def execute(self, theta: Any, grasp_type: GraspType, **kwargs: Any) -> Any:
        return self.submit("execute", theta, grasp_type, **kwargs).result()

    # non-blocking ------------------------------------------------------------------
    def submit(self, method: str, *args: Any, **kwargs: Any) -> _Future:
        """Starts ``method(*args, **kwargs)`` on the worker's simulator; the returned
        object's ``result()`` waits for it (and raises what the simulator raised, or
        :class:`WorkerCrashedError`)."""
        if method not in _METHODS:
            raise ConfigError(f"a simulator worker serves {sorted(_METHODS)}, not {method!r}")
        return self._worker.submit(method, args, kwargs)

    def _attr(self, name: str) -> Any:
        if name not in self._cache:
            self._cache[name] = self.submit("getattr", name).result()
        return self._cache[name]

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self._attr(name)
        except AttributeError:
            raise
        except WorkerCrashedError:
            raise
        except Exception as exc:  # noqa: BLE001 - an attribute that does not pickle
            raise AttributeError(f"{name} of the simulator in worker {self._worker.name} "
                                 f"cannot be read from here: {exc}") from None

    @property
    def pid(self) -> int | None:
        """The worker's process id (``None`` for a Ray actor or a stopped worker)."""
        return self._worker.pid

    def close(self) -> None:
        """Stops the worker (a later call starts a new one)."""
        self._worker.stop()

    def __enter__(self) -> RemoteEnvironment:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RemoteEnvironment({self._worker.name})"


def start_workers(factory: Callable[[], Environment], n: int, *, backend: str = "process"
                  ) -> list[RemoteEnvironment]:
    """Starts ``n`` simulator workers, each building its simulator with ``factory()``.

    Args:
        factory: builds one simulator; picklable (a module-level function or a
            :func:`functools.partial` of one).
        n: workers (>= 1).
        backend: ``"process"`` (local processes) or ``"ray"`` (Ray actors; ``ray.init`` is
            called if Ray is not running).

    Raises:
        ConfigError: ``n < 1`` or an unknown backend.
        Exception: what the factory raised in a worker (a missing URDF, a bad config).
    """
    if int(n) < 1:
        raise ConfigError(f"simulator workers: expected at least 1, got {n}")
    if backend not in WORKER_BACKENDS:
        raise ConfigError(f"simulator workers: backend must be one of {WORKER_BACKENDS}, "
                          f"got {backend!r}")
    workers: list[_ProcessWorker | _RayWorker] = []
    try:
        for k in range(int(n)):
            name = f"sim-{k}"
            if backend == "ray":
                import ray

                if not ray.is_initialized():
                    ray.init(include_dashboard=False, log_to_driver=False,
                             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
                w: _ProcessWorker | _RayWorker = _RayWorker(factory, name)
            else:
                w = _ProcessWorker(factory, name)
            w.start()
            workers.append(w)
        if backend == "ray":  # an actor's factory runs lazily: surface its errors here
            for w in workers:
                w.submit("getattr", ("grasp_types",), {}).result()
    except BaseException:
        for w in workers:
            w.stop()
        raise
    return [RemoteEnvironment(w) for w in workers]
