"""The free-floating Shadow Hand (``robots/shadow_hand_free.yaml``): its root is carried by a
JOINT_FIXED constraint along the root poses that put the tool frame on the planned path.

Real PyBullet throughout (no mocked physics)."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch

from hgrasp_torch.environment import GraspType, Outcome
from hgrasp_torch.exceptions import SimulationError
from hgrasp_torch.geometry import quat_to_matrix_array
from hgrasp_torch.sim import GraspSimulator
from hgrasp_torch.sim.bullet_robot import pybullet_base_com_pose


@pytest.fixture(scope="module")
def free_sim():
    torch.set_num_threads(1)
    s = GraspSimulator(robot="shadow_hand_free", seed=0)
    yield s
    s.close()


def test_free_hand_loads_with_a_base_constraint(free_sim, sim) -> None:
    assert free_sim.model.n_arm == 0 and free_sim.scene.base_constraint >= 0
    assert sim.scene.base_constraint == -1  # the arm's base is fixed
    with pytest.raises(SimulationError):
        sim.scene.move_base([0, 0, 0], [0, 0, 0, 1])


@pytest.mark.parametrize(("grasp_type", "obj"), [(GraspType.POWER, "W1"),
                                                 (GraspType.PRECISION, "P2"),
                                                 (GraspType.MEDIUM_WRAP, "M1")])
def test_free_hand_grasps_its_own_objects(free_sim, grasp_type, obj) -> None:
    sim = free_sim
    sim.reset(obj, seed=0)
    th = sim.scripted_theta(grasp_type)
    r = sim.execute(th, grasp_type, record_trace=True)
    assert r.outcome is Outcome.SUCCESS, r.reason
    assert r.lift_height > 0.12 and r.joint_path is None  # no arm joints
    assert "thumb" in r.contacts.fingers
    # the tool frame went where theta put it: in the middle of the closing (the base holds
    # the grasp pose) the tool origin is within 5 mm of x_grasp across and 2 cm along z
    # (power's palm presses 4 mm into the sphere's top and rides up 1.7 cm)
    tr = r.trace
    tool = sim.model.description.tool
    palm = tr.link_names.index(tool.link)
    tm = r.timings
    closing = sum(v for key, v in tm.items() if key.startswith("simulated.close"))
    t_mid = tm["simulated.settle"] + tm["simulated.approach"] + closing / 2
    k = int(np.argmin(np.abs(tr.times - t_mid)))
    at = tr.positions[k, palm] + quat_to_matrix_array(tr.quaternions[k, palm]) @ np.asarray(
        tool.position)
    assert np.linalg.norm(at[:2] - th[:2]) < 0.005 and abs(at[2] - th[2]) < 0.02, (at, th[:3])
    c = sim.scene.client
    assert p.getPhysicsEngineParameters(physicsClientId=c)["numSolverIterations"] == 100


def test_free_hand_is_repeatable_and_reset_restores_the_base(free_sim) -> None:
    sim = free_sim
    sim.reset("W2", seed=3)
    th = sim.scripted_theta(GraspType.POWER, np.random.default_rng(1))
    a = sim.execute(th, GraspType.POWER)
    b = sim.execute(th, GraspType.POWER)
    assert a.outcome == b.outcome and a.lift_height == b.lift_height
    np.testing.assert_array_equal(a.contacts.points, b.contacts.points)
    sim.reset("W2", seed=4)
    pos, _ = p.getBasePositionAndOrientation(sim.scene.robot, physicsClientId=sim.scene.client)
    want, _ = pybullet_base_com_pose(sim.model)
    np.testing.assert_allclose(pos, want, atol=2e-3)
