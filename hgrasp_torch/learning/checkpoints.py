"""The learner's state per grasp type, and its checkpoints.

A checkpoint is plain data (:meth:`HierarchicalLearner.state_dict
<hgrasp_torch.learning.learner.HierarchicalLearner.state_dict>`)::

    {"version": 1,
     "types": {g: {"policy": ..., "gp": ..., "window": ..., ["gp_restart_gen": ...]}},
     "database": {"format": "arrays", "arrays": ...}}

:class:`CheckpointCache` keeps the last checkpoint's entries of what no trial has changed
since, so that a checkpoint serialises and rebuilds only what a trial changed, and frees the
models it replaces.
"""

from __future__ import annotations

import copy
import functools
import gc
from collections.abc import Callable, Mapping, MutableMapping
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from hgrasp_torch.models import ReturnGP
    from hgrasp_torch.perception import ContactDatabase
    from hgrasp_torch.policies import ContextualGaussianPolicy, RolloutWindow
    from hgrasp_torch.policies.search import PolicyUpdate

__all__ = [
    "GARBAGE_BUDGET",
    "STATE_VERSION",
    "CheckpointCache",
    "TypeModel",
    "database_from_state",
    "database_state",
    "release_free_memory",
    "restore",
    "type_from_state",
    "type_state",
]

#: The ``version`` of a learner's state.
STATE_VERSION = 1

#: Bytes of n x n float64 matrices a replaced grasp type's GP holds (kernel factor, its
#: inverse, the moment-matching factors of its policy covariance): an estimate per n^2.
GP_FACTOR_BYTES = 5 * 8

#: Estimated bytes of replaced models after which :meth:`CheckpointCache.checkpoint` runs a
#: full garbage collection.
GARBAGE_BUDGET = 64 * 2**20


class TypeModel:
    """Mutable learner state of one grasp type: its policy, GP and rollout window."""

    def __init__(self, policy: ContextualGaussianPolicy, gp: ReturnGP,
                 window: RolloutWindow) -> None:
        self.policy = policy
        self.gp = gp
        self.window = window
        self.last_update: PolicyUpdate | None = None


def type_state(m: TypeModel) -> dict[str, Any]:
    """One grasp type's checkpoint entry."""
    entry = {
        "policy": m.policy.to_dict(),
        "gp": m.gp.checkpoint().as_dict(),
        "window": m.window.to_dict(),
    }
    gen = getattr(m.gp, "restart_generator", None)  # restarts of cold refits
    if isinstance(gen, torch.Generator):
        entry["gp_restart_gen"] = gen.get_state()
    return entry


def type_from_state(entry: Mapping[str, Any]) -> TypeModel:
    """The grasp type of :func:`type_state`, rebuilt exactly (no refit)."""
    from hgrasp_torch.models import ReturnGP
    from hgrasp_torch.policies import ContextualGaussianPolicy, RolloutWindow

    gp = ReturnGP.from_checkpoint(entry["gp"])
    if "gp_restart_gen" in entry and isinstance(getattr(gp, "restart_generator", None),
                                                torch.Generator):
        gp.restart_generator.set_state(entry["gp_restart_gen"])
    return TypeModel(ContextualGaussianPolicy.from_dict(entry["policy"]), gp,
                     RolloutWindow.from_dict(entry["window"]))


def database_state(db: ContactDatabase) -> dict[str, Any]:
    """The contact database as its named arrays (:meth:`ContactDatabase.to_arrays`), an
    exact round trip without the cost of writing and parsing a zip file."""
    return {"format": "arrays", "arrays": db.to_arrays()}


def database_from_state(state: Mapping[str, Any]) -> ContactDatabase:
    """The database of :func:`database_state`."""
    from hgrasp_torch.perception import ContactDatabase

    return ContactDatabase.from_arrays(state["arrays"], "the checkpoint's database")


class CheckpointCache:
    """The last checkpoint's entries of what no trial has changed since.

    The learner calls :meth:`type_changed` before an update changes a grasp type and
    :meth:`database_changed` before the database grows; :meth:`state_dict` reuses the other
    entries as they are, and :meth:`checkpoint` rebuilds only the changed objects.
    """

    def __init__(self) -> None:
        # the database's state while no trial has changed it since the last checkpoint:
        # checkpoint() serialises and rebuilds the database only after it changed
        self.database: dict[str, Any] | None = None
        # likewise each grasp type's state (policy, GP, window) while no update changed it
        self.types: dict[int, dict[str, Any]] = {}
        self.garbage = 0  # bytes of replaced GP factors not yet collected (estimate)

    def type_changed(self, g: int) -> None:
        self.types.pop(int(g), None)

    def database_changed(self) -> None:
        self.database = None

    def state_dict(self, models: Mapping[int, TypeModel], database: ContactDatabase
                   ) -> dict[str, Any]:
        """The learner's state; the cached entries are shared, not copied."""
        types = {int(g): self.types.get(int(g)) or type_state(m) for g, m in models.items()}
        db = self.database if self.database is not None else database_state(database)
        return {"version": STATE_VERSION, "types": types, "database": db}

    def checkpoint(self, models: MutableMapping[int, TypeModel], database: ContactDatabase
                   ) -> tuple[dict[str, Any], ContactDatabase]:
        """:meth:`state_dict` and the database to continue with: the grasp types that
        changed are replaced in ``models`` by ones rebuilt from the state, and the database,
        if it changed, is rebuilt too (else ``database`` itself is returned)."""
        state = self.state_dict(models, database)
        for g, entry in state["types"].items():
            if g not in self.types:
                n = int(models[g].gp.n_train)
                models[g] = type_from_state(copy.deepcopy(entry))
                self.types[g] = entry
                self.garbage += GP_FACTOR_BYTES * n * n
        if self.database is None:
            database = database_from_state(state["database"])
            self.database = state["database"]
        if self.garbage > GARBAGE_BUDGET:
            # a replaced GPyTorch model is a cycle of modules that reference counting does
            # not free, holding its n x n factors; left to the cyclic collector's rare full
            # passes they piled up by about 1 MB a trial at 700 points a type. A full pass
            # costs about 0.2 s, so it runs once that much could be waiting
            gc.collect()
            self.garbage = 0
        release_free_memory()
        return state, database


def restore(state: Mapping[str, Any]) -> tuple[dict[int, TypeModel], ContactDatabase]:
    """The grasp types and the database of a learner's state, rebuilt exactly."""
    models = {int(g): type_from_state(entry) for g, entry in state["types"].items()}
    return models, database_from_state(state["database"])


def release_free_memory() -> None:
    """Hands the allocator's free memory back to the system (glibc's ``malloc_trim``).

    The n x n matrices of moment matching grow by a row every trial, so the freed ones
    rarely fit the next: without a trim the heap keeps them and the process's resident
    size grew with every hundred trials of a long run (measured at 700 points a type:
    about 930 MiB without, 750-800 MiB with a trim after each checkpoint). A no-op where
    the C library has no ``malloc_trim``.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
