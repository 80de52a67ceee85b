"""Shared fixtures of the simulation tests: one simulator per module (the URDF loads once)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def sim():
    from hgrasp_torch.sim import GraspSimulator

    torch.set_num_threads(1)
    s = GraspSimulator(seed=0)
    yield s
    s.close()
