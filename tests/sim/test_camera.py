"""The camera cloud lies on the object's surface and only on its camera-facing side."""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.exceptions import PointCloudError
from hgrasp_torch.geometry import quat_to_matrix_array


def _local(obs, spec_pose):
    r = quat_to_matrix_array(spec_pose[3:])
    return (obs.points - spec_pose[:3]) @ r


@pytest.mark.parametrize("name", ["P1", "M2", "W1", "T_box_small", "T_box_flat", "T_rod"])
def test_cloud_on_surface_and_facing_camera(sim, name: str) -> None:
    obs = sim.reset(name, seed=3)
    spec = sim.scene.obj.spec
    assert obs.points.shape[0] >= 50 and obs.points.shape[1] == 3
    assert obs.normals is not None and obs.normals.shape == obs.points.shape
    np.testing.assert_allclose(np.linalg.norm(obs.normals, axis=1), 1.0, atol=1e-9)
    d = spec.surface_distance(_local(obs, obs.object_pose))
    # the renderer draws tessellated visual meshes of spheres and cylinders and quantises
    # depth: a few mm at 0.6-0.8 m
    assert np.median(d) < 0.002 and np.percentile(d, 95) < 0.005 and d.max() < 0.012
    cam = obs.camera_position
    # normals point out of the object, towards the camera
    assert np.mean(np.sum(obs.normals * (cam - obs.points), axis=1) > 0) == 1.0
    # only the camera-facing side: the ray from each point to the camera never re-enters
    # the object (points on the far side would have the object in between)
    r = quat_to_matrix_array(obs.object_pose[3:])
    ray = (cam - obs.points) / np.linalg.norm(cam - obs.points, axis=1, keepdims=True)
    outside = np.ones(len(obs.points), dtype=bool)
    for t in (0.02, 0.04, 0.08):  # a far-side point's ray runs through the object
        q = (obs.points + t * ray - obs.object_pose[:3]) @ r
        outside &= spec.signed_distance(q) > -0.003  # tessellation tolerance
    assert outside.mean() > 0.97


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


def test_object_box_gives_the_points_of_the_whole_image(sim) -> None:
    """capture back-projects only the object's box: the same points and normals as the
    whole image's back-projection and normals (the previous computation, as the oracle)."""
    import dataclasses

    from hgrasp_torch.sim.camera import DepthCamera

    cam = DepthCamera(dataclasses.replace(sim.camera.config, crop_to_object=False))
    for name, seed in (("P1", 0), ("W2", 5), ("M1", 9)):
        sim.reset(name, seed=seed)
        cl, body = sim.scene.client, sim.scene.obj.body
        cap = cam.capture(cl, body, hidden=(sim.scene.robot,))
        depth, seg, _ = cam._render(cl, (sim.scene.robot,))
        pts = cam._unproject(depth)
        nrm = cam._normals(pts, seg == body)
        valid = (seg == body) & np.all(np.isfinite(nrm), axis=-1)
        np.testing.assert_array_equal(cap.mask, seg == body)
        np.testing.assert_allclose(cap.points, pts[valid], rtol=0, atol=1e-12)
        np.testing.assert_allclose(cap.normals, nrm[valid], rtol=0, atol=1e-12)


def test_the_robot_at_home_does_not_occlude_the_object(sim) -> None:
    """The camera leaves the robot out by default (CameraConfig.render_robot): in the default
    scene the robot, which is in view, covers none of the object's pixels, and hiding it for
    the render restores its colours."""
    import pybullet as p

    cl, robot = sim.scene.client, sim.scene.robot
    colours = [v[7] for v in p.getVisualShapeData(robot, physicsClientId=cl)]
    for name in sorted(sim.objects)[:6]:
        for seed in range(3):
            sim.reset(name, seed=seed)
            body = sim.scene.obj.body
            _, seg_with, _ = sim.camera._render(cl)
            _, seg_without, _ = sim.camera._render(cl, (robot,))
            assert (seg_with == robot).sum() > 100  # the robot is in the image
            assert not (seg_without == robot).any()
            np.testing.assert_array_equal(seg_with == body, seg_without == body)
    assert [v[7] for v in p.getVisualShapeData(robot, physicsClientId=cl)] == colours


def test_rendering_the_object_window_gives_the_whole_image_points(sim) -> None:
    """The default camera renders only the object's window (an off-axis projection onto the
    same pixels): the object's pixels are exactly the whole image's, its points agree to
    the depth buffer's float32 precision, and a box behind the camera has no window."""
    import dataclasses

    import pybullet as p

    from hgrasp_torch.sim.camera import DepthCamera

    assert sim.camera.config.crop_to_object
    whole = DepthCamera(dataclasses.replace(sim.camera.config, crop_to_object=False))
    for name in sorted(sim.objects)[:6]:
        for seed in range(2):
            sim.reset(name, seed=seed)
            cl, body, robot = sim.scene.client, sim.scene.obj.body, sim.scene.robot
            win = sim.camera.object_window(cl, body)
            assert win is not None and (win[1] - win[0]) * (win[3] - win[2]) < 0.1 * 320 * 240
            a = sim.camera.capture(cl, body, hidden=(robot,))
            b = whole.capture(cl, body, hidden=(robot,))
            np.testing.assert_array_equal(a.mask, b.mask)
            np.testing.assert_allclose(a.points, b.points, rtol=0, atol=2e-6)
            np.testing.assert_allclose(a.normals, b.normals, rtol=0, atol=5e-3)
            # the colour image of the window is the whole image's there, black elsewhere
            y0, y1, x0, x1 = a.window
            assert a.rgb.shape == (240, 320, 3) and a.rgb.dtype == np.uint8
            inside = np.zeros(a.mask.shape, bool)
            inside[y0:y1, x0:x1] = True
            assert not a.rgb[~inside].any()
            diff = np.abs(a.rgb[a.mask].astype(int) - b.rgb[b.mask].astype(int))
            assert diff.mean() < 2.0 and b.window == (0, 240, 0, 320)
            # the object's pixels have its colour (shaded): the mean's direction is the spec's
            colour = np.asarray(sim.scene.obj.spec.color[:3], float)
            mean = a.rgb[a.mask].mean(0)
            assert mean @ colour / (np.linalg.norm(mean) * np.linalg.norm(colour)) > 0.95
    cam_pos = np.asarray(sim.camera.config.position)
    behind = cam_pos + (cam_pos - np.asarray(sim.camera.config.target))
    p.resetBasePositionAndOrientation(body, behind.tolist(), [0, 0, 0, 1],
                                      physicsClientId=cl)
    assert sim.camera.object_window(cl, body) is None
