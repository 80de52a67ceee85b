"""Shared fixtures for the kinematics tests: models and PyBullet clients (module scope)."""

from __future__ import annotations

import pybullet as p
import pytest
import torch

from hgrasp_torch.kinematics import RobotModel


@pytest.fixture(scope="session")
def arm_model() -> RobotModel:
    return RobotModel("iiwa_shadow")


@pytest.fixture(scope="session")
def free_model() -> RobotModel:
    return RobotModel("shadow_hand_free")


@pytest.fixture()
def bullet():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def random_q(model: RobotModel, n: int, seed: int, margin: float = 0.0) -> torch.Tensor:
    """``n x J`` configurations uniform within the joint limits (shrunk by ``margin``)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, model.n_joints, generator=g, dtype=model.dtype)
    lo = model.lower + margin * (model.upper - model.lower)
    hi = model.upper - margin * (model.upper - model.lower)
    return lo + u * (hi - lo)
