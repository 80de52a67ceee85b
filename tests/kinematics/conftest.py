"""Shared helpers of the kinematics tests (the models and PyBullet clients are fixtures of
tests/conftest.py, shared with the simulator's tests)."""

from __future__ import annotations

import torch

from hgrasp_torch.kinematics import RobotModel


def random_q(model: RobotModel, n: int, seed: int, margin: float = 0.0) -> torch.Tensor:
    """``n x J`` configurations uniform within the joint limits (shrunk by ``margin``)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, model.n_joints, generator=g, dtype=model.dtype)
    lo = model.lower + margin * (model.upper - model.lower)
    hi = model.upper - margin * (model.upper - model.lower)
    return lo + u * (hi - lo)
