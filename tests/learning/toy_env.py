"""A small deterministic environment implementing the Environment protocol.

For unit tests of the learner's and the store's *mechanics* only (failure handling,
checkpoint/resume exactness, seeding): its "physics" is a closed-form score, so nothing
learned on it is evidence that learning works (that is what the simulator tests are for).

Two objects: a short cylinder that only the precision grasp holds and a tall one that only
the power grasp holds. A grasp succeeds when x_grasp is near the object-specific target and
the grasp type matches; contacts are put on the object's surface on both sides of the grasp
point (thumb on one side, index on the other).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgrasp_torch.environment import (
    ContactSet,
    GraspType,
    Observation,
    Outcome,
    RolloutResult,
)

OBJECTS = {"short": (0.025, 0.05, GraspType.PRECISION), "tall": (0.03, 0.12, GraspType.POWER)}


@dataclass
class _Scene:
    name: str
    centre: np.ndarray
    yaw: float
    radius: float
    height: float
    kind: GraspType


class ToyEnvironment:
    """See the module docstring. ``fail_on`` makes chosen calls raise (failure tests)."""

    def __init__(self, seed: int = 0, fail_on: dict[str, set[int]] | None = None) -> None:
        self.seed = seed
        self.fail_on = fail_on or {}
        self.calls = {"reset": 0, "execute": 0}
        self.scene: _Scene | None = None

    @property
    def grasp_types(self):
        return (GraspType.PRECISION, GraspType.POWER)

    @property
    def object_names(self):
        return tuple(OBJECTS)

    def _maybe_fail(self, what: str) -> None:
        k = self.calls[what]
        self.calls[what] += 1
        if k in self.fail_on.get(what, set()):
            raise RuntimeError(f"injected {what} failure #{k}")

    def reset(self, object_name=None, seed=None) -> Observation:
        self._maybe_fail("reset")
        rng = np.random.default_rng(seed)
        name = object_name or ("short", "tall")[int(rng.integers(2))]
        r, h, kind = OBJECTS[name]
        centre = np.array([0.6 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0])
        self.scene = _Scene(name, centre, float(rng.uniform(0, 2 * np.pi)), r, h, kind)
        return self.observe()

    def observe(self) -> Observation:
        sc = self.scene
        k = np.arange(400)
        ang = 2 * np.pi * ((k * 0.618034) % 1.0)
        z = sc.height * ((k * 0.7548777) % 1.0)
        pts = np.stack([sc.centre[0] + sc.radius * np.cos(ang),
                        sc.centre[1] + sc.radius * np.sin(ang), z], 1)
        nrm = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
        q = np.array([np.cos(sc.yaw / 2), 0, 0, np.sin(sc.yaw / 2)])
        return Observation(points=pts, normals=nrm, camera_position=np.array([0.0, 0.0, 1.0]),
                           object_name=sc.name, object_pose=np.concatenate([sc.centre, q]),
                           own_grasp_type=sc.kind)

    def target(self) -> np.ndarray:
        sc = self.scene
        return sc.centre + np.array([0.0, 0.0, 0.6 * sc.height])

    def contacts_at(self, x: np.ndarray) -> ContactSet:
        sc = self.scene
        d = np.array([np.cos(sc.yaw), np.sin(sc.yaw), 0.0])
        z = np.clip(x[2], 0.005, sc.height - 0.005)
        base = np.array([sc.centre[0], sc.centre[1], z])
        pts = np.stack([base - sc.radius * d, base + sc.radius * d])
        return ContactSet(pts, np.stack([d, -d]), ("thumb", "index"), np.ones(2))

    def execute(self, theta, grasp_type) -> RolloutResult:
        self._maybe_fail("execute")
        theta = np.asarray(theta, dtype=float)
        err = float(np.linalg.norm(theta[:3] - self.target()))
        quality = float(np.exp(-0.5 * (err / 0.015) ** 2))
        match = GraspType(grasp_type) is self.scene.kind
        ret = quality * (1.0 if match else 0.2)
        ok = ret > 0.5
        return RolloutResult(
            outcome=Outcome.SUCCESS if ok else Outcome.SLIPPED, ret=ret, quality=quality,
            force_closure=ok, contacts=self.contacts_at(theta[:3]), lift_height=0.15 if ok else 0.0,
            reason="" if ok else "toy: too far or wrong type", timings={"physics": 0.001})


@dataclass(frozen=True)
class ToyDemo:
    object_name: str
    observation: Observation
    theta: np.ndarray
    grasp_type: GraspType
    result: RolloutResult


def toy_demonstrations(env: ToyEnvironment, per_type: int = 6, seed: int = 0) -> list[ToyDemo]:
    """Scripted demos: each type on its own object, theta near the target, palm-down."""
    rng = np.random.default_rng(seed)
    out = []
    for name, (_, _, kind) in OBJECTS.items():
        for _ in range(per_type):
            obs = env.reset(name, seed=int(rng.integers(2**31)))
            x = env.target() + rng.normal(scale=0.004, size=3)
            theta = np.concatenate([x, x + np.array([0, 0, 0.1]), [0.0, 1.0, 0.0, 0.0]])
            out.append(ToyDemo(name, obs, theta, kind, env.execute(theta, kind)))
    env.calls = {"reset": 0, "execute": 0}
    return out


def toy_environment(config: object = None) -> ToyEnvironment:
    """A run's environment factory (``config -> Environment``), importable by a simulator
    worker process."""
    return ToyEnvironment()


class ToyJudge:
    """A yes / no judge of toy rollouts: yes when the toy return is above 0.5."""

    def judge(self, env, result, theta, grasp_type):
        from hgrasp_torch.sim.judges import Judgement

        yes = result.ret > 0.5
        return Judgement(yes, 2.0 if yes else 0.0, f"toy judge: {'yes' if yes else 'no'}")


def judged_toy_environment(config: object = None):
    from hgrasp_torch.sim.judges import JudgedEnvironment

    return JudgedEnvironment(ToyEnvironment(), ToyJudge())
