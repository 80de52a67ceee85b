"""Algorithm 1 over several processes: groups of grasp types searched side by side.

A learning trial waits for :func:`~hgrasp_torch.perception.find_candidates_by_type` while
every other core is idle (physics is not running then). :class:`CandidateSearchPool`
splits the grasp types into ``processes`` groups, balanced by their patch counts, searches
the first group in this process and each other group in a worker process of its own, at
the same time, and joins the results.

What a run computes does not depend on where a group ran: every group is searched by the
same function with the same arguments (the generator re-seeded from the same ``seed``,
so the ``N`` seed points are shared by all groups as they are by all types of one call),
and the split depends only on the database. A group whose worker is not ready yet (it is
still importing), has died, or failed to start is searched in this process instead, with
the same result. Only ``processes`` itself changes the split, and with it the bits
(``processes=1``: one joint search, :func:`find_candidates_by_type` as it is).

Workers are fresh interpreters (not forks: torch and PyBullet hold threads and handles;
not ``multiprocessing`` spawns, which re-run an unguarded calling script), hold a copy of
the database (sent again only after it changed), run single-threaded like the learner, and
exit when this process closes the pool, exits or dies (their socket closes).

Example:
    >>> pool = CandidateSearchPool(processes=2)                    # doctest: +SKIP
    >>> found = pool.find(cloud, db, 5, types, seed=7, normals=n)  # doctest: +SKIP
    >>> pool.close()                                               # doctest: +SKIP
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import subprocess
import sys
import warnings
import weakref
from collections.abc import Sequence
from typing import Any

import torch

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import ConfigError
from hgrasp_torch.perception.candidates import GraspCandidates, find_candidates_by_type
from hgrasp_torch.perception.database import ContactDatabase

__all__ = ["CandidateSearchPool", "split_grasp_types"]


def split_grasp_types(database: ContactDatabase, grasp_types: Sequence[GraspType | int | str],
                      groups: int) -> list[list[GraspType]]:
    """The grasp types in at most ``groups`` non-empty groups of similar cost.

    Greedy by patch count (largest first, ties by type): each type joins the group with
    the fewest patches so far. Types without patches go with the first group (they cost
    nothing). Within a group the types keep the order of ``grasp_types``.
    """
    if int(groups) != groups or groups < 1:
        raise ConfigError(f"groups: expected an integer >= 1, got {groups}")
    types = [GraspType.parse(t) for t in grasp_types]
    known = set(database.grasp_types)
    count = {t: len(database.patches(t)) if t in known else 0 for t in types}
    load = [0] * int(groups)
    member: dict[GraspType, int] = {}
    for t in sorted(types, key=lambda t: (-count[t], int(t))):
        if count[t] == 0:
            member[t] = 0
            continue
        k = min(range(len(load)), key=lambda i: (load[i], i))
        member[t] = k
        load[k] += count[t]
    out = [[t for t in types if member[t] == k] for k in range(int(groups))]
    return [g for g in out if g]


def _database_key(db: ContactDatabase) -> tuple[Any, ...]:
    """Changes whenever the search could see a different database (patches' identities,
    sizes and a checksum of their contents)."""
    return (id(db), db.radius, tuple(
        (p.grasp_type, p.serial, p.count, p.points.shape[0], float(p.points.sum()),
         float(p.normals.sum()), float(p.centers.sum()), int(p.labels.sum()))
        for p in db))


def _send_msg(conn: Any, msg: Any) -> None:
    """Plain pickles over the socket: ``Connection.send`` would use torch's reductions
    (tensors as shared-memory handles), which need a ``multiprocessing`` parent."""
    conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))


def _recv_msg(conn: Any) -> Any:
    return pickle.loads(conn.recv_bytes())


def _limit_threads() -> None:
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(limits=1)


def _worker(conn: Any) -> None:
    """A worker's loop: ``("db", arrays)`` installs a database, ``("find", args, kwargs)``
    answers ``("ok", result)`` or ``("raise", exception)``; a closed pipe ends it."""
    import scipy.linalg  # noqa: F401 - load SciPy's BLAS before limiting it

    _limit_threads()
    db: ContactDatabase | None = None
    _send_msg(conn, ("ready", None))
    while True:
        try:
            msg = _recv_msg(conn)
        except (EOFError, OSError):
            return
        if msg[0] == "close":
            return
        if msg[0] == "db":
            db = ContactDatabase.from_arrays(msg[1], "the pool's database")
            continue
        _, args, kwargs = msg
        try:
            result = _search(db, *args, **kwargs)
            reply = ("ok", result)
        except Exception as exc:  # noqa: BLE001 - re-raised in the caller's process
            reply = ("raise", exc)
        try:
            _send_msg(conn, reply)
        except (EOFError, OSError):
            return


def _search(database: ContactDatabase | None, cloud: Any, num_candidates: int,
            grasp_types: Sequence[GraspType], seed: int, **options: Any
            ) -> dict[GraspType, GraspCandidates]:
    if database is None:
        raise RuntimeError("the worker has no database")
    return find_candidates_by_type(cloud, database, num_candidates, grasp_types,
                                   generator=torch.Generator().manual_seed(int(seed)),
                                   **options)


class _Worker:
    """A worker process: ``python -m hgrasp_torch.perception.parallel FD`` on one end of a
    socket pair. Not ``multiprocessing``'s spawn, which re-imports the caller's main
    module in the child: a script without a ``__main__`` guard would run again there."""

    def __init__(self) -> None:
        self.conn, child = mp.Pipe(duplex=True)
        fd = child.fileno()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hgrasp_torch.perception.parallel", str(fd)],
            pass_fds=(fd,), stdin=subprocess.DEVNULL, close_fds=True)
        child.close()
        self.ready = False
        self.alive = True
        self.db_key: tuple[Any, ...] | None = None

    def poll_ready(self) -> bool:
        """Whether the worker has started (non-blocking)."""
        if self.alive and not self.ready:
            try:
                if self.conn.poll():
                    self.ready = _recv_msg(self.conn)[0] == "ready"
            except (EOFError, OSError):
                self.alive = False
        return self.alive and self.ready

    def close(self) -> None:
        if self.alive:
            try:
                _send_msg(self.conn, ("close",))
            except (EOFError, OSError):
                pass
        self.alive = False
        self.conn.close()
        try:
            self.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=2.0)


def _shutdown(workers: list[_Worker]) -> None:
    for w in workers:
        try:
            w.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


class CandidateSearchPool:
    """Grasp-candidate search split by grasp type over ``processes`` processes.

    Args:
        processes: groups of grasp types, hence processes (this one plus
            ``processes - 1`` workers, started at construction). ``1``: no worker, one
            joint search.

    Raises:
        ConfigError: ``processes < 1``.
    """

    def __init__(self, processes: int = 2) -> None:
        if int(processes) != processes or processes < 1:
            raise ConfigError(f"processes: expected an integer >= 1, got {processes}")
        self.processes = int(processes)
        self._workers: list[_Worker] = []
        if self.processes > 1:
            try:
                self._workers = [_Worker() for _ in range(self.processes - 1)]
            except Exception as exc:  # noqa: BLE001 - then every group runs here
                warnings.warn(f"candidate search workers could not start ({exc}); "
                              f"searching every group in this process", stacklevel=2)
        self._finalizer = weakref.finalize(self, _shutdown, self._workers)

    def find(self, cloud: Any, database: ContactDatabase, num_candidates: int,
             grasp_types: Sequence[GraspType | int | str], seed: int, **options: Any
             ) -> dict[GraspType, GraspCandidates]:
        """:func:`find_candidates_by_type` of ``grasp_types``, group by group in parallel.

        ``seed`` seeds each group's generator; ``options`` are the keyword arguments of
        :func:`find_candidates_by_type` (``fingers``, ``normals``, ...), passed to every
        group. Returns ``{grasp type: GraspCandidates}`` in the order of ``grasp_types``.

        Raises:
            What :func:`find_candidates_by_type` raises (from whichever process ran it).
        """
        types = [GraspType.parse(t) for t in grasp_types]
        groups = split_grasp_types(database, types, self.processes)
        if len(groups) <= 1:
            return _search(database, cloud, num_candidates, types, seed, **options)
        pending: list[tuple[_Worker, list[GraspType]]] = []
        local = [groups[0]]
        for w, group in zip(self._workers, groups[1:], strict=False):
            if w.poll_ready() and self._send(w, database, cloud, num_candidates, group,
                                             seed, options):
                pending.append((w, group))
            else:
                local.append(group)
        local.extend(groups[1 + len(self._workers):])
        found: dict[GraspType, GraspCandidates] = {}
        error: BaseException | None = None
        try:
            for group in local:
                found.update(_search(database, cloud, num_candidates, group, seed, **options))
        except Exception as exc:  # noqa: BLE001 - raised once every worker has answered
            error = exc
        for w, group in pending:  # every reply is read, so the pipes stay in step
            try:
                kind, value = _recv_msg(w.conn)
            except (EOFError, OSError):
                self._lost(w)
                kind, value = "lost", None
            if kind == "ok":
                found.update(value)
            elif kind == "raise":
                error = error or value
            elif error is None:  # the worker died: this process searches its group
                try:
                    found.update(_search(database, cloud, num_candidates, group, seed,
                                         **options))
                except Exception as exc:  # noqa: BLE001
                    error = exc
        if error is not None:
            raise error
        return {t: found[t] for t in types}

    def _send(self, w: _Worker, database: ContactDatabase, cloud: Any, num_candidates: int,
              group: list[GraspType], seed: int, options: dict[str, Any]) -> bool:
        try:
            key = _database_key(database)
            if key != w.db_key:
                _send_msg(w.conn, ("db", database.to_arrays()))
                w.db_key = key
            _send_msg(w.conn, ("find", (cloud, num_candidates, group, seed), options))
            return True
        except (EOFError, OSError):
            self._lost(w)
            return False

    def _lost(self, w: _Worker) -> None:
        if w.alive:
            warnings.warn("a candidate search worker died; its grasp types are searched in "
                          "this process from now on (same results)", stacklevel=3)
        w.alive = False

    @property
    def workers_alive(self) -> int:
        """Workers that are started and answering."""
        return sum(w.poll_ready() for w in self._workers)

    def close(self) -> None:
        """Stops the workers (idempotent); later searches run in this process."""
        self._finalizer()

    def __enter__(self) -> CandidateSearchPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":  # a worker: python -m hgrasp_torch.perception.parallel FD
    from multiprocessing.connection import Connection

    _worker(Connection(int(sys.argv[1])))
