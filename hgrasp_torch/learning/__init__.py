"""hgrasp_torch.learning: configuration, the hierarchical learner and its runs.

What a notebook needs is importable from here (loaded on first use, so that
``hgrasp_torch.learning.config`` alone stays light)::

    from hgrasp_torch.learning import load_config, run_learning, RunOptions, read_trials
    from hgrasp_torch.learning import HierarchicalLearner, make_environment

See the README's architecture section for the modules.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "LearnConfig": "config",
    "load_config": "config",
    "config_from_dict": "config",
    "dump_config": "config",
    "HierarchicalLearner": "learner",
    "CandidateScores": "learner",
    "AcquisitionFactory": "learner",
    "CollisionCostFactory": "learner",
    "RunOptions": "run",
    "RunSummary": "run",
    "run_learning": "run",
    "make_environment": "run",
    "make_demonstrations": "run",
    "RunStore": "store",
    "TrialRecord": "store",
    "read_trials": "store",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
