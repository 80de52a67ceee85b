"""Tests of the PyBullet scene with a soft object (hgrasp_torch.sim.scene): the deformable
world only for a soft body, the body at rest on the table, its pose from its nodes."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import PhysicsBlowUpError
from hgrasp_torch.geometry import quat_to_matrix_array
from hgrasp_torch.sim import GraspSimulator, get_object
from hgrasp_torch.sim.objects import SoftBodySpec
from hgrasp_torch.sim.scene import kabsch_rotation


@pytest.fixture(scope="module")
def mixed():
    s = GraspSimulator(objects=["P1", "deformable"], seed=0)
    yield s
    s.close()


def test_kabsch_rotation_recovers_a_rotation() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    a = 0.7
    r = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    got = kabsch_rotation(pts, pts @ r.T + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(got, r, atol=1e-9)


def test_soft_body_rests_on_the_table_in_its_size_and_stays_put(mixed) -> None:
    obs = mixed.reset("deformable", seed=2)
    sc = mixed.scene
    assert sc.deformable and sc.obj.soft and sc.time_step == SoftBodySpec().time_step
    nodes = sc.object_nodes()
    assert nodes.shape == (131, 3) and np.isfinite(nodes).all()
    # about 12 x 8 cm in the body's frame (turned by its yaw), 3-5 cm tall after it sagged
    yaw = sc.obj.geometry.yaw
    local = (nodes - nodes.mean(0)) @ quat_to_matrix_array([math.cos(yaw / 2), 0, 0,
                                                      math.sin(yaw / 2)])
    ext = np.ptp(local, axis=0)
    assert 0.11 < ext[0] < 0.135 and 0.07 < ext[1] < 0.095 and 0.03 < ext[2] < 0.052
    assert nodes[:, 2].min() > -0.002  # on the table, not in it
    # settled: half a second later it has not moved (nor drifted)
    for _ in range(int(0.5 / sc.time_step)):
        p.stepSimulation(physicsClientId=sc.client)
    later = sc.object_nodes()
    assert np.abs(later - nodes).max() < 0.002
    assert np.linalg.norm(later.mean(0) - nodes.mean(0)) < 0.001
    # its pose is its nodes' mean; the camera saw its upper side, inside its bounds
    np.testing.assert_allclose(obs.object_pose[:3], nodes.mean(0), atol=1e-12)
    lo, hi = nodes.min(0) - 0.005, nodes.max(0) + 0.005
    assert len(obs.points) > 200 and np.all((obs.points >= lo) & (obs.points <= hi))
    assert obs.points[:, 2].max() > hi[2] - 0.015  # the top is in view
    assert obs.object_name == "deformable" and obs.own_grasp_type is None


def test_rigid_trials_after_a_soft_one_are_those_of_a_rigid_world(mixed) -> None:
    # the world is deformable only while the object is soft: a rigid trial after a soft one
    # is the trial of a simulator that never held one
    mixed.reset("deformable", seed=2)
    obs = mixed.reset("P1", seed=5)
    assert not mixed.scene.deformable and mixed.scene.time_step == 1 / 480
    res = mixed.execute(mixed.scripted_theta(GraspType.PRECISION), GraspType.PRECISION)
    with GraspSimulator(seed=0) as fresh:
        obs0 = fresh.reset("P1", seed=5)
        res0 = fresh.execute(fresh.scripted_theta(GraspType.PRECISION), GraspType.PRECISION)
    np.testing.assert_array_equal(obs.points, obs0.points)
    assert (res.outcome, res.ret, res.lift_height) == (res0.outcome, res0.ret, res0.lift_height)
    np.testing.assert_array_equal(res.contacts.points, res0.contacts.points)


def test_each_soft_body_gets_its_own_elasticity(mixed) -> None:
    # PyBullet puts every soft body of a world under the world's first elastic force (with
    # that force's parameters): a differently built body needs a fresh world
    soft = get_object("deformable").with_(
        name="soft_bag", soft=SoftBodySpec(neo_hookean_mu=100.0, neo_hookean_lambda=400.0))
    mixed.objects[soft.name] = soft
    mixed.reset("deformable", seed=2)
    h_default = np.ptp(mixed.scene.object_nodes()[:, 2])
    mixed.reset("soft_bag", seed=2)
    h_soft = np.ptp(mixed.scene.object_nodes()[:, 2])
    with GraspSimulator(objects=[soft], seed=0) as fresh:
        fresh.reset("soft_bag", seed=2)
        h_fresh = np.ptp(fresh.scene.object_nodes()[:, 2])
    assert h_soft == pytest.approx(h_fresh, abs=1e-9)
    assert h_soft < h_default - 0.002  # the softer bag sags more


def test_a_soft_body_that_blows_up_while_settling_fails_its_reset() -> None:
    wild = get_object("deformable").with_(
        name="wild", mass=0.001, soft=SoftBodySpec(neo_hookean_mu=1e6, neo_hookean_lambda=4e6,
                                                  time_step=0.01))
    with GraspSimulator(objects=[wild], seed=0) as s, \
            pytest.raises(PhysicsBlowUpError, match="while it settled"):
        s.reset("wild", seed=0)
