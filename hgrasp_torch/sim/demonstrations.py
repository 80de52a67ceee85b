"""Scripted demonstrations: the operator of the paper, replaced by geometric rules.

For each grasp type the scripted operator gives ``n`` (12 in the paper) demonstrations on
the type's training objects (alternating between them), each on a fresh random placement:
theta comes from the object's true geometry by the recipe's approach rule plus natural
variation (Gaussian jitter of the grasp/via position and of the yaw, as the recipe's
``approach.jitter`` says), and is executed so the result (and its contacts) is recorded.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hgrasp_torch.environment import GraspType, Observation, RolloutResult
from hgrasp_torch.exceptions import ConfigError, PointCloudError
from hgrasp_torch.sim.objects import training_objects

__all__ = ["Demonstration", "scripted_demonstrations"]


class Demonstration(NamedTuple):
    """One demonstration.

    Attributes:
        object_name: the object.
        observation: what the camera saw before the grasp.
        theta: ``10`` the demonstrated theta (world frame).
        grasp_type: the grasp type.
        result: the executed rollout.
    """

    object_name: str
    observation: Observation
    theta: np.ndarray
    grasp_type: GraspType
    result: RolloutResult


_RESET_TRIES = 10


def scripted_demonstrations(
    sim, grasp_type: GraspType | int | str, n: int = 12, seed: int = 0,
    objects: list[str] | None = None, jitter_scale: float = 1.0,
) -> list[Demonstration]:
    """``n`` scripted demonstrations of one grasp type.

    Args:
        sim: a :class:`~hgrasp_torch.sim.GraspSimulator`.
        grasp_type: the grasp type.
        n: number of demonstrations.
        seed: seed of placements and variation.
        objects: object names (default: the type's training objects).
        jitter_scale: scales the natural variation (0: the exact rule).

    Returns:
        ``n`` demonstrations, successful or not (filter on ``result.success``).

    Raises:
        PointCloudError: ten scenes in a row in which the camera does not see the object
            (a scene it cannot see is otherwise drawn again, with the next seed).
    """
    g = GraspType.parse(grasp_type)
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n}")
    names = objects or [o.name for o in training_objects(g)]
    if not names:
        raise ConfigError(f"no training objects for grasp type {g.label}")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        name = names[i % len(names)]
        for attempt in range(_RESET_TRIES):  # a scene the camera cannot see is drawn again
            try:
                obs = sim.reset(name, seed=int(rng.integers(2**31)))
                break
            except PointCloudError:
                if attempt == _RESET_TRIES - 1:
                    raise
        theta = sim.scripted_theta(g, rng, jitter_scale)
        res = sim.execute(theta, g)
        out.append(Demonstration(name, obs, theta, g, res))
    return out
