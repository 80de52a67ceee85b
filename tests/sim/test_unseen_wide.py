"""The wider unseen object set ``unseen_wide`` (hgrasp_torch.sim.objects.UNSEEN_WIDE_OBJECTS):
its names and variety, its resolution as a set name, and per object that it loads, rests
stably where it is placed, is seen by the camera, and is held by its stated grasp type."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hgrasp_torch.environment import GraspType, Outcome
from hgrasp_torch.geometry import quat_to_matrix_array
from hgrasp_torch.sim.objects import (
    ALL_OBJECTS,
    TRAINING_OBJECTS,
    TRANSFER_OBJECTS,
    UNSEEN_WIDE_OBJECTS,
    UNSEEN_WIDE_TYPES,
    get_object,
)

NAMES = [o.name for o in UNSEEN_WIDE_OBJECTS]

#: Settling time after placement for the stability check (s; the simulator's 1/480 s steps).
SETTLE_S = 1.0
#: Largest base displacement (m) and tilt (degrees) over the settling time. The balls sink
#: about 2 mm into their seat between the pedestal's posts; the meshes rock below a degree.
MAX_MOVE = 0.003
MAX_TILT_DEG = 3.0
#: Fewest points of an object's observed cloud (the fewest seen, about 70, are the domino's
#: seen edge-on).
MIN_POINTS = 50


def test_names_are_unique_and_new() -> None:
    assert len(UNSEEN_WIDE_OBJECTS) == 16
    assert len(set(NAMES)) == len(NAMES)
    assert all(n.startswith("U_") for n in NAMES)
    others = {o.name for o in TRAINING_OBJECTS + TRANSFER_OBJECTS}
    assert not set(NAMES) & others
    assert set(UNSEEN_WIDE_TYPES) == set(NAMES)
    for o in UNSEEN_WIDE_OBJECTS:
        assert o.grasp_type is None  # an unseen object tells no learner its type
        assert get_object(o.name) is o and ALL_OBJECTS[o.name] is o


def test_the_set_spans_shapes_sizes_masses_frictions_and_types() -> None:
    shapes = {o.shape for o in UNSEEN_WIDE_OBJECTS}
    assert {"box", "cylinder", "sphere", "mesh", "urdf"} <= shapes
    boxes = [o for o in UNSEEN_WIDE_OBJECTS if o.shape == "box"]
    standing = [o for o in boxes if o.size[2] == max(o.size)]
    lying = [o for o in boxes if o.size[2] < max(o.size)]
    assert standing and lying
    assert any(o.shape == "cylinder" and o.lying for o in UNSEEN_WIDE_OBJECTS)
    masses = [o.mass for o in UNSEEN_WIDE_OBJECTS]
    frictions = [o.friction for o in UNSEEN_WIDE_OBJECTS]
    assert min(masses) <= 0.03 and max(masses) >= 0.8
    assert min(frictions) <= 0.5 and max(frictions) >= 1.0
    for g in GraspType:
        assert sum(t is g for t in UNSEEN_WIDE_TYPES.values()) >= 4, g
    # balls rest on the pedestal, and only balls
    for o in UNSEEN_WIDE_OBJECTS:
        assert (o.pedestal is not None) == (o.shape == "sphere"), o.name
    for o in UNSEEN_WIDE_OBJECTS:
        if o.path is not None:
            assert o.path.is_file(), o.name


def test_resolve_objects_knows_the_set_name() -> None:
    from hgrasp_torch.exceptions import ConfigError
    from hgrasp_torch.learning.config import config_from_dict
    from hgrasp_torch.learning.evaluation import object_set_label
    from hgrasp_torch.learning.run import resolve_objects

    assert resolve_objects("unseen_wide") == list(UNSEEN_WIDE_OBJECTS)
    assert [o.name for o in resolve_objects("unseen")] == [o.name for o in TRANSFER_OBJECTS]
    assert [o.name for o in resolve_objects(["U_can", "U_jar"])] == ["U_can", "U_jar"]
    with pytest.raises(ConfigError, match="unseen_wide"):
        resolve_objects("unseen_widest")
    cfg = config_from_dict({"eval": {"objects": "unseen_wide"}, "env": {"objects": "unseen_wide"}})
    assert cfg.eval.objects == "unseen_wide" and cfg.env.objects == "unseen_wide"
    assert object_set_label("unseen_wide") == "unseen_wide"


def test_cli_help_names_the_set(capsys) -> None:
    from hgrasp_torch.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--help"])
    assert "unseen_wide" in capsys.readouterr().out


# ---------------------------------------------------------------------------- physics


@pytest.fixture(scope="module")
def wide_sim():
    pytest.importorskip("pybullet")
    import torch

    from hgrasp_torch.sim import GraspSimulator

    torch.set_num_threads(1)
    s = GraspSimulator(objects=list(UNSEEN_WIDE_OBJECTS), seed=0)
    yield s
    s.close()


def _up_in_object(q_xyzw) -> np.ndarray:
    """The world's up direction in the object's frame, from a PyBullet quaternion."""
    x, y, z, w = q_xyzw
    return quat_to_matrix_array((w, x, y, z))[2]


@pytest.mark.parametrize("name", NAMES)
def test_object_loads_rests_stably_and_is_seen(wide_sim, name) -> None:
    import pybullet as p

    sim = wide_sim
    spec = get_object(name)
    c = sim.scene.client
    dt = sim.config.physics.time_step
    for seed in (11, 12):
        obs = sim.reset(name, seed=seed)
        body = sim.scene.obj.body
        assert obs.object_name == name
        # placed as asked: upright with a yaw, or lying (its own z axis horizontal)
        placed = quat_to_matrix_array(sim.scene.obj.quaternion)
        if spec.lying:
            assert abs(placed[2, 2]) < 1e-6
        else:
            assert placed[2, 2] == pytest.approx(1.0)
        pos0, q0 = p.getBasePositionAndOrientation(body, physicsClientId=c)
        for _ in range(int(round(SETTLE_S / dt))):
            p.stepSimulation(physicsClientId=c)
        pos1, q1 = p.getBasePositionAndOrientation(body, physicsClientId=c)
        move = float(np.linalg.norm(np.subtract(pos1, pos0)))
        cos_t = float(np.clip(_up_in_object(q0) @ _up_in_object(q1), -1, 1))
        tilt = math.degrees(math.acos(cos_t))
        assert move < MAX_MOVE, (name, seed, move)
        assert tilt < MAX_TILT_DEG, (name, seed, tilt)
        # relative to its placement as well (the few settling steps of reset included)
        up_placed = placed[2]
        assert math.degrees(math.acos(min(1.0, float(up_placed @ _up_in_object(q1))))) \
            < MAX_TILT_DEG, name
        # on its support: the table top (z = 0), or between the pedestal's posts
        lo, hi = (np.asarray(v) for v in p.getAABB(body, -1, physicsClientId=c))
        for li in range(p.getNumJoints(body, physicsClientId=c)):
            a, b = p.getAABB(body, li, physicsClientId=c)
            lo, hi = np.minimum(lo, a), np.maximum(hi, b)
        if spec.pedestal is None:
            assert -0.003 < lo[2] < 0.004, (name, lo[2])
        else:
            assert 0.0 < lo[2] < spec.pedestal.post_height, (name, lo[2])
        # the camera sees it: enough points, all on the object (its box, a few mm of margin)
        pts = np.asarray(obs.points)
        assert len(pts) >= MIN_POINTS, (name, len(pts))
        assert np.all(pts >= lo - 0.005) and np.all(pts <= hi + 0.005), name


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_stated_type_holds_the_object(wide_sim, name) -> None:
    """The scripted operator's grasp of the stated type (its rule and natural variation, as
    experiments/exclusivity_matrix.py draws it) lifts the object on at least one of three
    placements; a lying object is not reported as knocked over for lying."""
    g = UNSEEN_WIDE_TYPES[name]
    rng = np.random.default_rng([0, int(g), sum(map(ord, name))])
    outcomes = []
    for _ in range(3):
        wide_sim.reset(name, seed=int(rng.integers(2**31)))
        res = wide_sim.execute(wide_sim.scripted_theta(g, rng), g)
        outcomes.append(res.outcome)
        assert "knocked" not in res.reason or "tilted 1.5" not in res.reason, res.reason
    assert Outcome.SUCCESS in outcomes, (name, g.label, [o.value for o in outcomes])
