"""The run store: one directory per run, a SQLite trial database and checkpoints.

Layout of a run directory ``RUN/``::

    RUN/config.yaml            the run's configuration (what `hgrasp learn` ran)
    RUN/trials.db              SQLite: tables meta, trials, candidates (every candidate a
                               trial scored: context, policy mean, prediction, acquisition
                               value), demonstrations
    RUN/checkpoints/init.pt    learner state after initialisation from demonstrations
    RUN/checkpoints/ckpt_000041.pt   learner state after trial 41 (policies, GPs, contact
                               database, RNG-free: every trial re-derives its generators)
    RUN/contact_db.npz         the contact database at the end of the run (export)
    RUN/run.rrd, run.1.rrd     Rerun recording segments (one per process that ran the run)
    RUN/.lock                  advisory lock held by the process writing the run

Commit protocol (what makes ``kill -9`` at any instant safe):

1. the learner finishes trial ``i`` and its updates;
2. after every ``record.checkpoint_every``-th trial, the checkpoint ``ckpt_{i}.pt`` is
   written to a temporary file, flushed, fsynced and renamed over its final name
   (``os.replace`` is atomic): a checkpoint file is either absent or complete;
3. the trial row ``i`` and its candidate rows are inserted in one SQLite transaction:
   **this is the commit point**;
4. after a checkpoint, checkpoints older than ``i - 1`` are deleted.

On resume, ``n`` = the number of committed rows (which must be ``0 .. n-1``); the state is
the newest checkpoint ``ckpt_{c}.pt`` with ``c < n`` on the checkpoint grid (or
``init.pt``), which step 4 never deletes before a newer one is committed; a checkpoint
newer than the last row (crash between steps 2 and 3) is stale and removed. The committed
trials ``c + 1 .. n - 1`` are replayed (same generators, same rows: checked, not committed
again) and trial ``n`` is run. A process that ends cleanly also writes the state after its
last trial off the grid, for ``hgrasp eval`` (resume does not start from it).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import io
import json
import math
import os
import pathlib
import re
import sqlite3
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch

from hgrasp_torch.exceptions import RunStoreError
from hgrasp_torch.learning.records import PHASES, CandidateRecord, TrialRecord

__all__ = ["RunStore", "read_trials", "SCHEMA_VERSION", "SalvageReport", "salvage_run"]

#: 2 added the ``candidates`` table; version-1 stores are read (with no candidates) and
#: resumed (the table is created).
SCHEMA_VERSION = 2

_CKPT_RE = re.compile(r"^ckpt_(\d{6,})\.pt$")


def _json_list(x: Any) -> str | None:
    if x is None:
        return None
    return json.dumps(np.asarray(x, dtype=float).tolist())


_COLUMNS: tuple[tuple[str, str], ...] = (
    ("trial", "INTEGER PRIMARY KEY"),
    ("object", "TEXT"),
    ("pose", "TEXT"),
    ("g", "INTEGER"),
    ("g_label", "TEXT"),
    ("s", "TEXT"),
    ("s_world", "TEXT"),
    ("theta", "TEXT"),
    ("theta_local", "TEXT"),
    ("R", "REAL"),
    ("Q", "REAL"),
    ("force_closure", "INTEGER"),
    ("success", "INTEGER"),
    ("outcome", "TEXT"),
    ("reason", "TEXT"),
    ("failed_phase", "TEXT"),
    ("num_candidates", "INTEGER"),
    ("acq_value", "REAL"),
    ("acq_values", "TEXT"),
    ("candidate_g", "TEXT"),
    ("pred_mean", "REAL"),
    ("pred_std", "REAL"),
    ("lift_height", "REAL"),
    *((f"t_{p}", "REAL") for p in PHASES),
    ("t_total", "REAL"),
    ("env_timings", "TEXT"),
    ("committed_at", "TEXT"),
    ("own_g", "INTEGER"),
    ("policy_cov", "TEXT"),
    ("coll_cost", "REAL"),
    ("clearance", "REAL"),
)

#: Columns added to stores after their first schema: a store opened for writing gains them.
_ADDED_COLUMNS = {"trials": (("own_g", "INTEGER"), ("policy_cov", "TEXT"),
                             ("coll_cost", "REAL"), ("clearance", "REAL")),
                  "candidates": (("cost", "REAL"), ("clearance", "REAL"))}


_CANDIDATE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("trial", "INTEGER"),
    ("idx", "INTEGER"),
    ("g", "INTEGER"),
    ("s", "TEXT"),
    ("s_world", "TEXT"),
    ("mu_theta", "TEXT"),
    ("mean", "REAL"),
    ("std", "REAL"),
    ("var_model", "REAL"),
    ("var_policy", "REAL"),
    ("var_expectation", "REAL"),
    ("acq_value", "REAL"),
    ("cost", "REAL"),
    ("clearance", "REAL"),
)

_CANDIDATES_DDL = (
    "CREATE TABLE IF NOT EXISTS candidates ("
    + ", ".join(f"{n} {t}" for n, t in _CANDIDATE_COLUMNS)
    + ", PRIMARY KEY (trial, idx))"
)


_INSERT_TRIAL = (f"INSERT INTO trials ({', '.join(n for n, _ in _COLUMNS)}) "
                 f"VALUES ({', '.join('?' for _ in _COLUMNS)})")
_INSERT_CANDIDATE = (f"INSERT INTO candidates ({', '.join(n for n, _ in _CANDIDATE_COLUMNS)}) "
                     f"VALUES ({', '.join('?' for _ in _CANDIDATE_COLUMNS)})")


def _candidate_rows(r: TrialRecord) -> list[tuple[Any, ...]]:
    return [
        (int(r.trial), i, int(c.grasp_type), _json_list(c.context), _json_list(c.context_world),
         _json_list(c.mu_theta), _nan_to_none(c.mean), _nan_to_none(c.std),
         _nan_to_none(c.var_model), _nan_to_none(c.var_policy),
         _nan_to_none(c.var_expectation), _nan_to_none(c.acq_value), _nan_to_none(c.cost),
         _nan_to_none(c.clearance))
        for i, c in enumerate(r.candidates)
    ]


def _row_to_candidate(row: sqlite3.Row) -> CandidateRecord:
    def num(key: str) -> float:
        v = row[key] if key in row.keys() else None
        return float("nan") if v is None else float(v)

    return CandidateRecord(
        grasp_type=int(row["g"]), context=_tuple(row["s"]) or (),
        context_world=_tuple(row["s_world"]) or (), mu_theta=_tuple(row["mu_theta"]) or (),
        mean=num("mean"), std=num("std"), var_model=num("var_model"),
        var_policy=num("var_policy"), var_expectation=num("var_expectation"),
        acq_value=num("acq_value"), cost=num("cost"), clearance=num("clearance"))


def _g_label(g: int) -> str:
    from hgrasp_torch.environment import GraspType

    try:
        return GraspType(g).label
    except ValueError:
        return ""


def _nan_to_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _record_to_row(r: TrialRecord) -> tuple[Any, ...]:
    t = dict(r.timings)
    return (
        int(r.trial),
        r.object,
        _json_list(r.pose),
        int(r.grasp_type),
        _g_label(r.grasp_type),
        _json_list(r.context),
        _json_list(r.context_world),
        _json_list(r.theta),
        _json_list(r.theta_local),
        float(r.ret),
        float(r.quality),
        int(bool(r.force_closure)),
        int(bool(r.success)),
        r.outcome,
        r.reason,
        r.failed_phase,
        int(r.num_candidates),
        _nan_to_none(r.acq_value),
        json.dumps([_nan_to_none(float(v)) for v in r.acq_values]),
        json.dumps([int(v) for v in r.candidate_types]),
        _nan_to_none(r.pred_mean),
        _nan_to_none(r.pred_std),
        float(r.lift_height),
        *(float(t.get(p, 0.0)) for p in PHASES),
        float(t.get("total", sum(t.get(p, 0.0) for p in PHASES if p != "physics"))),
        json.dumps({k: float(v) for k, v in r.env_timings.items()}),
        _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        int(r.own_grasp_type),
        json.dumps({str(int(g)): [float(v) for v in c] for g, c in r.policy_covariances.items()})
        if r.policy_covariances else None,
        _nan_to_none(r.collision_cost),
        _nan_to_none(r.clearance),
    )


def _tuple(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    return tuple(float(v) for v in json.loads(text))


def _row_to_record(row: sqlite3.Row) -> TrialRecord:
    timings = {p: float(row[f"t_{p}"]) for p in PHASES}
    timings["total"] = float(row["t_total"])
    nan = float("nan")
    return TrialRecord(
        trial=int(row["trial"]),
        object=row["object"],
        pose=_tuple(row["pose"]),
        grasp_type=int(row["g"]),
        context=_tuple(row["s"]),
        context_world=_tuple(row["s_world"]),
        theta=_tuple(row["theta"]),
        theta_local=_tuple(row["theta_local"]),
        ret=float(row["R"]),
        quality=float(row["Q"]),
        force_closure=bool(row["force_closure"]),
        success=bool(row["success"]),
        outcome=row["outcome"],
        reason=row["reason"],
        failed_phase=row["failed_phase"],
        num_candidates=int(row["num_candidates"]),
        acq_value=nan if row["acq_value"] is None else float(row["acq_value"]),
        acq_values=tuple(nan if v is None else float(v) for v in json.loads(row["acq_values"])),
        candidate_types=tuple(int(v) for v in json.loads(row["candidate_g"])),
        pred_mean=nan if row["pred_mean"] is None else float(row["pred_mean"]),
        pred_std=nan if row["pred_std"] is None else float(row["pred_std"]),
        lift_height=float(row["lift_height"]),
        timings=timings,
        env_timings={k: float(v) for k, v in json.loads(row["env_timings"]).items()},
        own_grasp_type=(int(row["own_g"]) if "own_g" in row.keys() and row["own_g"] is not None
                        else -1),
        policy_covariances=({int(g): tuple(float(x) for x in v)
                             for g, v in json.loads(row["policy_cov"]).items()}
                            if "policy_cov" in row.keys() and row["policy_cov"] else {}),
        collision_cost=_optional_float(row, "coll_cost"),
        clearance=_optional_float(row, "clearance"),
    )


def _optional_float(row: sqlite3.Row, key: str) -> float:
    """A REAL column that older stores lack or that holds NULL, as a float (NaN)."""
    v = row[key] if key in row.keys() else None
    return float("nan") if v is None else float(v)


class RunStore:
    """A run directory: trial database, checkpoints, recording segments.

    Use :meth:`create` for a new run and :meth:`open` to read or resume one. A store opened
    for writing holds an advisory lock on ``RUN/.lock`` (released when the process dies,
    even by ``kill -9``), so two learners cannot write one run.

    Example::

        store = RunStore.create("runs/a", config_yaml="seed: 0\\n")
        store.commit_trial(TrialRecord(trial=0, object="P1"), {"policies": ...})
        RunStore.open("runs/a").num_committed()   # 1
    """

    def __init__(self, root: pathlib.Path, conn: sqlite3.Connection, lock: io.TextIOBase | None):
        self.root = root
        self._conn = conn
        self._lock = lock

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, root: str | os.PathLike[str], config_yaml: str, *,
               meta: Mapping[str, str] | None = None) -> RunStore:
        """Creates a new run directory.

        Raises:
            RunStoreError: the directory already holds a run, or cannot be created.
        """
        root = pathlib.Path(root)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunStoreError(
                f"cannot create run directory {str(root)!r}: {exc.strerror}") from None
        # the lock comes before the check: of two processes creating the same run, the
        # second finds the first's database (or its lock), never an empty directory
        lock = cls._acquire_lock(root)
        if (root / "trials.db").exists():
            _release(lock)
            raise RunStoreError(
                f"run directory {str(root)!r} already holds a run; resume it with "
                f"`hgrasp learn --resume {root}` or choose another --out"
            )
        try:
            (root / "checkpoints").mkdir(exist_ok=True)
            return cls._initialise(root, lock, config_yaml, meta)
        except BaseException as exc:
            _release(lock)
            if isinstance(exc, OSError | sqlite3.Error):
                raise RunStoreError(
                    f"cannot create the run in {str(root)!r}: {_why(exc)}") from None
            raise

    @classmethod
    def _initialise(cls, root: pathlib.Path, lock: io.TextIOBase, config_yaml: str,
                    meta: Mapping[str, str] | None) -> RunStore:
        atomic_write_bytes(root / "config.yaml", config_yaml.encode())
        conn = cls._connect(root / "trials.db")
        with conn:
            conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            cols = ", ".join(f"{n} {t}" for n, t in _COLUMNS)
            conn.execute(f"CREATE TABLE IF NOT EXISTS trials ({cols})")
            conn.execute(_CANDIDATES_DDL)
            conn.execute(
                "CREATE TABLE IF NOT EXISTS demonstrations (idx INTEGER PRIMARY KEY, "
                "object TEXT, g INTEGER, g_label TEXT, theta TEXT, R REAL, Q REAL, "
                "success INTEGER, outcome TEXT, reason TEXT)"
            )
            base = {
                "schema_version": str(SCHEMA_VERSION),
                "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "config": config_yaml,
            }
            base.update(meta or {})
            conn.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", base.items())
        return cls(root, conn, lock)

    @classmethod
    def open(cls, root: str | os.PathLike[str], *, write: bool = False) -> RunStore:
        """Opens an existing run (``write=True`` to resume it: takes the lock).

        Raises:
            RunStoreError: not a run directory, an unreadable database, a newer schema,
                non-contiguous trial indices, or another process holding the run.
        """
        root = pathlib.Path(root)
        db = root / "trials.db"
        if not root.is_dir():
            raise RunStoreError(f"run directory {str(root)!r} does not exist")
        if not db.is_file():
            raise RunStoreError(
                f"{str(root)!r} is not a run directory (no trials.db); start one with "
                f"`hgrasp learn --out {root}`"
            )
        lock = cls._acquire_lock(root) if write else None
        try:
            conn = cls._connect(db)
            try:
                _check_integrity(conn, root)
                version = conn.execute(
                    "SELECT value FROM meta WHERE key='schema_version'").fetchone()
            except sqlite3.DatabaseError as exc:
                raise RunStoreError(
                    f"{str(db)!r} is not a readable run database: {exc}") from None
            if version is None or int(version[0]) > SCHEMA_VERSION:
                raise RunStoreError(
                    f"{str(db)!r} has schema version {version and version[0]}; this hgrasp "
                    f"reads version {SCHEMA_VERSION} or older"
                )
            if write:  # an older store continues with the tables and columns added since
                try:
                    with conn:
                        conn.execute(_CANDIDATES_DDL)
                        for table, added in _ADDED_COLUMNS.items():
                            have = {r[1] for r in conn.execute(f"PRAGMA table_info({table})")}
                            for name, kind in added:
                                if name not in have:
                                    conn.execute(
                                        f"ALTER TABLE {table} ADD COLUMN {name} {kind}")
                except sqlite3.DatabaseError as exc:
                    raise RunStoreError(f"{str(db)!r} cannot be written: {exc}") from None
        except BaseException:
            if lock is not None:
                _release(lock)
            raise
        store = cls(root, conn, lock)
        store.check_contiguous()
        return store

    @staticmethod
    def _connect(db: pathlib.Path) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(str(db), timeout=30.0)
        except sqlite3.Error as exc:
            raise RunStoreError(f"cannot open {str(db)!r}: {exc}") from None
        conn.row_factory = sqlite3.Row
        try:
            conn.execute("PRAGMA synchronous=FULL")
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise RunStoreError(f"{str(db)!r} is not a readable run database: {exc}") from None
        return conn

    @staticmethod
    def _acquire_lock(root: pathlib.Path) -> io.TextIOBase:
        try:
            f = open(root / ".lock", "a+")  # noqa: SIM115 - held for the store's lifetime
        except OSError as exc:
            raise RunStoreError(
                f"run {str(root)!r} cannot be written: its lock file RUN/.lock cannot be "
                f"opened ({_why(exc)})") from None
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise RunStoreError(
                f"run {str(root)!r} is being written by another process (RUN/.lock is held)"
            ) from None
        return f

    def close(self) -> None:
        """Closes the database and releases the lock."""
        with contextlib.suppress(sqlite3.Error):
            self._conn.close()
        if self._lock is not None:
            _release(self._lock)
            self._lock = None

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ meta
    @property
    def config_yaml(self) -> str:
        """The configuration the run was created with (YAML text)."""
        return self.get_meta("config") or ""

    def get_meta(self, key: str) -> str | None:
        row = self._conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else row[0]

    def set_meta(self, key: str, value: str) -> None:
        with self._writing(f"meta {key!r}"), self._conn:
            self._conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    @contextlib.contextmanager
    def _writing(self, what: str) -> Iterator[None]:
        """Turns an operating-system or SQLite fault while writing ``what`` (a full disk, a
        read-only file system) into a RunStoreError that says the committed trials stay."""
        try:
            yield
        except (OSError, sqlite3.Error) as exc:
            raise RunStoreError(
                f"run {str(self.root)!r}: {what} could not be written ({_why(exc)}); the "
                f"committed trials are kept, and `hgrasp learn --resume {self.root}` "
                "continues once this is fixed") from None

    # ------------------------------------------------------------------ trials
    def num_committed(self) -> int:
        """Number of committed trials (they are ``0 .. n-1``)."""
        return int(self._conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0])

    def check_contiguous(self) -> None:
        """Raises RunStoreError unless the committed trial indices are exactly 0 .. n-1."""
        n, lo, hi = self._conn.execute(
            "SELECT COUNT(*), MIN(trial), MAX(trial) FROM trials").fetchone()
        if n and (lo != 0 or hi != n - 1):
            raise RunStoreError(
                f"run {str(self.root)!r}: trial indices are not contiguous ({n} rows from "
                f"{lo} to {hi}); the database was edited by hand"
            )

    def commit_trial(self, record: TrialRecord, checkpoint: Mapping[str, Any] | None) -> None:
        """Writes the checkpoint of trial ``record.trial``, then commits the row.

        Args:
            record: the trial; its index must be the next one (``num_committed()``).
            checkpoint: learner state after the trial (``torch.save``-able), or ``None``
                to commit without one (a run that checkpoints every few trials replays the
                ones in between on resume: :meth:`resume_state`). Writing one removes the
                checkpoints of trials before the previous one (never ``init.pt``).

        Raises:
            RunStoreError: the index is not the next one.
        """
        expected = self.num_committed()
        if record.trial != expected:
            raise RunStoreError(
                f"trial {record.trial} cannot be committed: the next trial of "
                f"{str(self.root)!r} is {expected}"
            )
        if checkpoint is not None:
            self.save_checkpoint(record.trial, checkpoint)
        # columns by name: a store that gained columns since its schema has them in
        # another order; a failed transaction is rolled back, trials 0 .. i-1 stay
        with self._writing(f"trial {record.trial}"), self._conn:
            self._conn.execute(_INSERT_TRIAL, _record_to_row(record))
            if record.candidates:
                self._conn.executemany(_INSERT_CANDIDATE, _candidate_rows(record))
        if checkpoint is not None:
            self.prune_checkpoints(keep_from=record.trial - 1)

    def trials(self, candidates: bool = True) -> list[TrialRecord]:
        """All committed trials in index order (with their candidates unless told not to)."""
        rows = self._conn.execute("SELECT * FROM trials ORDER BY trial").fetchall()
        records = [_row_to_record(r) for r in rows]
        if not candidates:
            return records
        per = self._candidates_by_trial()
        return [replace(r, candidates=per.get(r.trial, ())) if r.trial in per else r
                for r in records]

    def iter_trials(self) -> Iterator[TrialRecord]:
        per = self._candidates_by_trial()
        for r in self._conn.execute("SELECT * FROM trials ORDER BY trial"):
            rec = _row_to_record(r)
            yield replace(rec, candidates=per[rec.trial]) if rec.trial in per else rec

    def _candidates_by_trial(self) -> dict[int, tuple[CandidateRecord, ...]]:
        try:
            rows = self._conn.execute(
                "SELECT * FROM candidates ORDER BY trial, idx").fetchall()
        except sqlite3.OperationalError:  # a version-1 store: no such table
            return {}
        out: dict[int, list[CandidateRecord]] = {}
        for row in rows:
            out.setdefault(int(row["trial"]), []).append(_row_to_candidate(row))
        return {k: tuple(v) for k, v in out.items()}

    def add_demonstrations(self, demos: Sequence[Mapping[str, Any]]) -> None:
        """Stores the demonstrations (idempotent: replaces what is there)."""
        with self._writing("the demonstrations"), self._conn:
            self._conn.execute("DELETE FROM demonstrations")
            self._conn.executemany(
                "INSERT INTO demonstrations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (i, d["object"], int(d["g"]), _g_label(int(d["g"])), _json_list(d["theta"]),
                     float(d["ret"]), float(d["quality"]), int(bool(d["success"])),
                     d["outcome"], d.get("reason", ""))
                    for i, d in enumerate(demos)
                ],
            )

    def demonstrations(self) -> list[dict[str, Any]]:
        rows = self._conn.execute("SELECT * FROM demonstrations ORDER BY idx").fetchall()
        return [
            {"object": r["object"], "g": r["g"], "theta": _tuple(r["theta"]), "ret": r["R"],
             "quality": r["Q"], "success": bool(r["success"]), "outcome": r["outcome"],
             "reason": r["reason"]}
            for r in rows
        ]

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_dir(self) -> pathlib.Path:
        return self.root / "checkpoints"

    def checkpoint_path(self, trial: int | None) -> pathlib.Path:
        """``init.pt`` for ``None`` (after initialisation), else ``ckpt_{trial:06d}.pt``."""
        if trial is None or trial < 0:
            return self.checkpoint_dir / "init.pt"
        return self.checkpoint_dir / f"ckpt_{trial:06d}.pt"

    def save_checkpoint(self, trial: int | None, state: Mapping[str, Any]) -> None:
        """Writes ``state`` atomically (temporary file, fsync, ``os.replace``)."""
        buf = io.BytesIO()
        torch.save(dict(state), buf)
        path = self.checkpoint_path(trial)
        with self._writing(f"checkpoint {path.name}"):
            self.checkpoint_dir.mkdir(exist_ok=True)
            atomic_write_bytes(path, buf.getvalue())

    def write_file(self, name: str, data: bytes) -> pathlib.Path:
        """Writes ``RUN/name`` atomically (a full disk is a RunStoreError)."""
        path = self.root / name
        with self._writing(name):
            atomic_write_bytes(path, data)
        return path

    def load_checkpoint(self, trial: int | None) -> dict[str, Any]:
        """Reads the checkpoint after ``trial`` (``None``: the initial one).

        Raises:
            RunStoreError: the checkpoint is missing or unreadable.
        """
        path = self.checkpoint_path(trial)
        if not path.is_file():
            raise RunStoreError(
                f"run {str(self.root)!r} has no checkpoint {path.name}; it cannot be resumed"
            )
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a store error
            raise RunStoreError(f"checkpoint {str(path)!r} is unreadable: {exc}") from None

    def final_state(self) -> tuple[int | None, dict[str, Any]]:
        """The learner's state after the last committed trial: ``(trial, state)``.

        A finished run writes that checkpoint; a run written without one (stopped between
        checkpoints) gives its newest checkpoint, and a run with no trial its initial one
        (``trial`` ``None``).

        Raises:
            RunStoreError: no checkpoint at all, or an unreadable one.
        """
        n = self.num_committed()
        if n == 0:
            return None, self.load_checkpoint(None)
        try:
            return n - 1, self.load_checkpoint(n - 1)
        except RunStoreError:
            trials = self.checkpoint_trials()
            if not trials:
                raise
            return trials[-1], self.load_checkpoint(trials[-1])

    def checkpoint_trials(self) -> list[int]:
        """Trial indices that have a checkpoint file, ascending."""
        if not self.checkpoint_dir.is_dir():
            return []
        out = []
        for p in self.checkpoint_dir.iterdir():
            m = _CKPT_RE.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def prune_checkpoints(self, keep_from: int) -> None:
        """Deletes trial checkpoints older than ``keep_from`` (never ``init.pt``)."""
        for t in self.checkpoint_trials():
            if t < keep_from:
                with contextlib.suppress(FileNotFoundError):
                    self.checkpoint_path(t).unlink()
        for p in self.checkpoint_dir.glob("*.tmp*"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def resume_state(self, every: int = 1) -> tuple[int, int, dict[str, Any]]:
        """``(n, c, state)``: ``n`` committed trials, and the newest checkpoint a run that
        checkpoints after every ``every``-th trial resumes from: ``state`` after trial
        ``c`` (the largest ``c < n`` with ``(c + 1) % every == 0`` that has a file), or the
        initial one (``c = -1``). The trials ``c + 1 .. n - 1`` are to be replayed.

        Removes stale checkpoints (written for a trial that was never committed).
        """
        if int(every) != every or every < 1:
            raise RunStoreError(f"checkpoint interval must be an integer >= 1, got {every}")
        self.check_contiguous()
        n = self.num_committed()
        c = -1
        for t in self.checkpoint_trials():
            if t >= n:
                self.checkpoint_path(t).unlink()
            elif (t + 1) % every == 0:
                c = max(c, t)
        return n, c, self.load_checkpoint(c if c >= 0 else None)

    def row_of(self, record: TrialRecord) -> tuple[Any, ...]:
        """What :meth:`commit_trial` would store for ``record``, without the times (the
        part a deterministic replay of the trial must reproduce exactly)."""
        names = [n for n, _ in _COLUMNS]
        row = _record_to_row(record)
        return tuple(v for n, v in zip(names, row, strict=True)
                     if not n.startswith("t_")
                     and n not in ("env_timings", "committed_at", "own_g", "policy_cov",
                                   "coll_cost", "clearance"))

    def stored_row(self, trial: int) -> tuple[Any, ...]:
        """:meth:`row_of` the committed trial ``trial``."""
        row = self._conn.execute("SELECT * FROM trials WHERE trial = ?", (int(trial),)).fetchone()
        if row is None:
            raise RunStoreError(f"run {str(self.root)!r} has no trial {trial}")
        return self.row_of(_row_to_record(row))

    # ------------------------------------------------------------------ recording segments
    def next_recording_path(self) -> pathlib.Path:
        """``run.rrd`` for the first process, then ``run.1.rrd``, ``run.2.rrd``, ..."""
        if not (self.root / "run.rrd").exists():
            return self.root / "run.rrd"
        k = 1
        while (self.root / f"run.{k}.rrd").exists():
            k += 1
        return self.root / f"run.{k}.rrd"

    def recording_paths(self) -> list[pathlib.Path]:
        """The run's recording segments in the order they were written."""
        return _recording_paths(self.root)


def _recording_paths(root: pathlib.Path) -> list[pathlib.Path]:
    out = []
    if (root / "run.rrd").exists():
        out.append(root / "run.rrd")
    k = 1
    while (root / f"run.{k}.rrd").exists():
        out.append(root / f"run.{k}.rrd")
        k += 1
    return out


def _readable_trials(conn: sqlite3.Connection
                     ) -> tuple[list[sqlite3.Row], list[list[sqlite3.Row]], str]:
    """The longest prefix of trials ``0 .. k-1`` whose trial and candidate rows all read
    back, with their candidate rows, and why it ends there ("" when every trial read)."""
    rows: list[sqlite3.Row] = []
    cands: list[list[sqlite3.Row]] = []
    try:
        while True:
            row = conn.execute("SELECT * FROM trials WHERE trial=?", (len(rows),)).fetchone()
            if row is None:
                return rows, cands, ""
            try:
                c = conn.execute("SELECT * FROM candidates WHERE trial=? ORDER BY idx",
                                 (len(rows),)).fetchall()
            except sqlite3.OperationalError as exc:
                if "no such table" not in str(exc):  # a version-1 store has none
                    raise
                c = []
            rows.append(row)
            cands.append(c)
    except sqlite3.DatabaseError as exc:
        return rows, cands, f"trial {len(rows)} and later unreadable ({exc})"


def _readable(conn: sqlite3.Connection) -> dict[str, str]:
    """What of a damaged database can still be read, table by table, in words."""
    out: dict[str, str] = {}
    try:
        n = int(conn.execute("SELECT MAX(trial) FROM trials").fetchone()[0] or -1) + 1
    except sqlite3.DatabaseError:
        n = None
    k = len(_readable_trials(conn)[0])
    out["trials"] = (f"trials 0..{k - 1} readable with their candidates" if k
                     else "no trial readable")
    if n is not None and n > k:
        out["trials"] += f" (of {n})"
    for table in ("meta", "demonstrations"):
        try:
            c = len(conn.execute(f"SELECT * FROM {table}").fetchall())
            out[table] = f"{table} readable ({c} rows)"
        except sqlite3.DatabaseError as exc:
            out[table] = f"{table} unreadable ({exc})"
    return out


def _check_integrity(conn: sqlite3.Connection, root: pathlib.Path) -> None:
    """Raises RunStoreError, saying what is still readable, unless SQLite's integrity check
    passes (a store with damaged pages must not be read as if whole, nor appended to)."""
    try:
        problems = [r[0] for r in conn.execute("PRAGMA integrity_check(5)").fetchall()]
    except sqlite3.DatabaseError as exc:
        problems = [str(exc)]
    if problems == ["ok"]:
        return
    parts = "; ".join(_readable(conn).values())
    first = " ".join(problems[0].split())
    first = first if len(first) <= 100 else first[:100] + " ..."
    raise RunStoreError(
        f"run database {str(root / 'trials.db')!r} is damaged (SQLite: {first}); "
        f"{parts}. `hgrasp salvage {root} --out NEW` copies the readable trials into a new "
        "run that can be resumed")


def _release(lock: io.TextIOBase) -> None:
    with contextlib.suppress(OSError):
        fcntl.flock(lock.fileno(), fcntl.LOCK_UN)
        lock.close()


def _why(exc: BaseException) -> str:
    """An operating-system or SQLite error in a few words (``No space left on device``)."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror + (f": {exc.filename}" if exc.filename else "")
    return str(exc) or type(exc).__name__


def atomic_write_bytes(path: pathlib.Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` by a temporary file and a rename: a reader sees the old
    file or the new one, never a part."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):  # a full disk keeps no half-written file
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def read_trials(run: str | os.PathLike[str]) -> list[TrialRecord]:
    """The committed trials of a run directory, read-only (for reports and notebooks)."""
    with RunStore.open(run) as store:
        return store.trials()


# Keep the field list of TrialRecord and the column list in step (checked by the tests).
TRIAL_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TrialRecord))


@dataclass(frozen=True)
class SalvageReport:
    """What :func:`salvage_run` recovered.

    Attributes:
        source: the damaged run.
        target: the new run.
        trials: trials copied (they are ``0 .. trials-1`` of the source, unchanged).
        notes: what could not be copied, in words.
    """

    source: pathlib.Path
    target: pathlib.Path
    trials: int
    notes: tuple[str, ...] = ()

    def format(self) -> str:
        lines = [f"salvaged {self.trials} trials of {self.source} into {self.target}"]
        lines += [f"  {n}" for n in self.notes]
        lines.append(f"continue it with `hgrasp learn --resume {self.target}`")
        return "\n".join(lines)


def salvage_run(source: str | os.PathLike[str], target: str | os.PathLike[str]
                ) -> SalvageReport:
    """Copies what is readable of a (damaged) run into a new run directory.

    The trials ``0 .. k-1`` are copied for the largest ``k`` whose trial rows and candidate
    rows all read back; the configuration, meta data, demonstrations, the checkpoints of
    those trials (and ``init.pt``), the demonstrations file and the recording segments come
    along. The new run resumes like any other: from its newest checkpoint on the grid,
    replaying (and checking) the copied trials after it.

    Raises:
        RunStoreError: the source has no readable configuration, or the target exists.
    """
    import shutil

    src, dst = pathlib.Path(source), pathlib.Path(target)
    db = src / "trials.db"
    if not db.is_file():
        raise RunStoreError(f"{str(src)!r} is not a run directory (no trials.db)")
    notes: list[str] = []
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    conn.row_factory = sqlite3.Row
    try:
        meta: dict[str, str] = {}
        try:
            meta = {r[0]: r[1] for r in conn.execute("SELECT key, value FROM meta")}
        except sqlite3.DatabaseError as exc:
            notes.append(f"meta table unreadable ({exc}); the configuration comes from "
                         "config.yaml")
        config_yaml = meta.get("config")
        if not config_yaml:
            try:
                config_yaml = (src / "config.yaml").read_text()
            except OSError:
                raise RunStoreError(f"run {str(src)!r}: neither its meta table nor its "
                                    "config.yaml can be read; nothing to salvage") from None
        names = [n for n, _ in _COLUMNS]
        cand_names = [n for n, _ in _CANDIDATE_COLUMNS]
        trials, cands, why = _readable_trials(conn)
        if why:
            notes.append(why)
        try:
            demos = conn.execute("SELECT * FROM demonstrations ORDER BY idx").fetchall()
        except sqlite3.DatabaseError as exc:
            demos = []
            notes.append(f"demonstrations table unreadable ({exc}); "
                         "RUN/demonstrations.pt is copied")
    finally:
        conn.close()
    keep = {k: v for k, v in meta.items()
            if k not in ("schema_version", "created_at", "config", "status")}
    keep.update(salvaged_from=str(src.resolve()), salvaged_trials=str(len(trials)))
    store = RunStore.create(dst, config_yaml, meta=keep)
    try:
        with store._writing("the salvaged trials"), store._conn as c:
            for row, cs in zip(trials, cands, strict=True):
                have = [n for n in names if n in row.keys()]
                c.execute(f"INSERT INTO trials ({', '.join(have)}) VALUES "
                          f"({', '.join('?' for _ in have)})", [row[n] for n in have])
                if cs:
                    got = [n for n in cand_names if n in cs[0].keys()]
                    c.executemany(f"INSERT INTO candidates ({', '.join(got)}) VALUES "
                                  f"({', '.join('?' for _ in got)})",
                                  [[r[n] for n in got] for r in cs])
            if demos:
                cols = demos[0].keys()
                c.executemany(f"INSERT INTO demonstrations ({', '.join(cols)}) VALUES "
                              f"({', '.join('?' for _ in cols)})", [tuple(r) for r in demos])
        k = len(trials)
        copied = 0
        for p in sorted((src / "checkpoints").glob("*.pt")):
            m = _CKPT_RE.match(p.name)
            if p.name == "init.pt" or (m and int(m.group(1)) < k):
                with store._writing(f"checkpoint {p.name}"):
                    shutil.copy2(p, store.checkpoint_dir / p.name)
                copied += p.name != "init.pt"
        if not (store.checkpoint_dir / "init.pt").is_file():
            notes.append("no initial checkpoint: the new run cannot be resumed")
        notes.append(f"{copied} trial checkpoints copied (a resume replays the trials after "
                     "the newest)")
        for name in ("demonstrations.pt", "contact_db.npz"):
            if (src / name).is_file():
                with store._writing(name):
                    shutil.copy2(src / name, dst / name)
        for seg in _recording_paths(src):
            with store._writing(seg.name):
                shutil.copy2(seg, dst / seg.name)
    finally:
        store.close()
    return SalvageReport(src, dst, len(trials), tuple(notes))
