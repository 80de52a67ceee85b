"""Per-trial random streams derived from ``(seed, trial)``.

Every trial draws its randomness from generators seeded by
``numpy.random.SeedSequence([seed, trial, stream])``, never from a generator that lives
across trials. So the same seed gives the same sequence of trials, and a resumed run
continues that sequence exactly (the learner state comes from the checkpoint; the trial's
generators are rebuilt from its index).

Streams (one integer seed each): ``env`` (object choice and pose, PyBullet), ``perception``
(Algorithm 1's random subsets), ``selection`` (epsilon-greedy draws), ``policy`` (theta
samples), ``update`` (feature-centre refreshes and anything else the update draws).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["TrialSeeds", "trial_seeds", "torch_generator", "STREAMS", "INIT_TRIAL"]

STREAMS: tuple[str, ...] = ("env", "perception", "selection", "policy", "update")

#: Pseudo trial index of the initialisation (demonstrations).
INIT_TRIAL = 2**31 - 1


class TrialSeeds(NamedTuple):
    """31-bit seeds of one trial's streams."""

    env: int
    perception: int
    selection: int
    policy: int
    update: int


def trial_seeds(seed: int, trial: int) -> TrialSeeds:
    """The seeds of trial ``trial`` of a run seeded ``seed`` (deterministic, independent)."""
    out = []
    for k in range(len(STREAMS)):
        ss = np.random.SeedSequence([int(seed), int(trial), k])
        out.append(int(ss.generate_state(1, dtype=np.uint32)[0] >> 1))
    return TrialSeeds(*out)


def torch_generator(seed: int) -> torch.Generator:
    """A CPU torch generator seeded with ``seed``."""
    return torch.Generator().manual_seed(int(seed))
