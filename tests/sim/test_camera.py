"""The camera cloud lies on the object's surface and only on its camera-facing side."""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.exceptions import PointCloudError
from hgrasp_torch.sim.grasps import quat_to_matrix


def _local(obs, spec_pose):
    r = quat_to_matrix(spec_pose[3:])
    return (obs.points - spec_pose[:3]) @ r


@pytest.mark.parametrize("name", ["P1", "M2", "W1", "T_box_small", "T_capsule_lying"])
def test_cloud_on_surface_and_facing_camera(sim, name: str) -> None:
    obs = sim.reset(name, seed=3)
    spec = sim.scene.obj.spec
    assert obs.points.shape[0] >= 50 and obs.points.shape[1] == 3
    assert obs.normals is not None and obs.normals.shape == obs.points.shape
    np.testing.assert_allclose(np.linalg.norm(obs.normals, axis=1), 1.0, atol=1e-9)
    d = spec.surface_distance(_local(obs, obs.object_pose))
    # TinyRenderer's depth is 24-bit over [near, far]: a few mm at 0.6 m
    assert np.percentile(d, 95) < 0.003 and d.max() < 0.01
    cam = obs.camera_position
    # normals point out of the object, towards the camera
    assert np.mean(np.sum(obs.normals * (cam - obs.points), axis=1) > 0) == 1.0
    # only the camera-facing side: the points sit on the camera's half of the object
    c = obs.object_pose[:3]
    toward = (cam - c) / np.linalg.norm(cam - c)
    assert np.mean((obs.points - c) @ toward > -0.004) > 0.97


def test_depth_noise_moves_points_off_the_surface() -> None:
    from hgrasp_torch.sim import CameraConfig, GraspSimulator, SimConfig

    cfg = SimConfig(camera=CameraConfig(depth_noise=0.004))
    with GraspSimulator(config=cfg, objects=["W1"]) as noisy:
        obs = noisy.reset("W1", seed=1)
        d = noisy.scene.obj.spec.surface_distance(_local(obs, obs.object_pose))
        assert np.median(d) > 0.0015  # without noise the median is well below 1 mm


def test_observe_needs_reset() -> None:
    from hgrasp_torch.sim import GraspSimulator

    with GraspSimulator(objects=["P1"]) as s, pytest.raises(PointCloudError):
        s.observe()
