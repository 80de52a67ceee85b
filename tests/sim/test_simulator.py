"""GraspSimulator: the Environment contract, bad input, outcome labels, repeatability.

Real PyBullet throughout (no mocked physics)."""

from __future__ import annotations

import numpy as np
import pytest

from hgrasp_torch.environment import Environment, GraspType, Observation, Outcome
from hgrasp_torch.exceptions import AssetError, ConfigError
from hgrasp_torch.sim import (
    GraspSimulator,
    ObjectSpec,
    PhysicsConfig,
    SceneConfig,
    SimConfig,
)


def test_implements_the_environment_protocol(sim) -> None:
    assert isinstance(sim, Environment)
    assert set(sim.grasp_types) == set(GraspType)
    obs = sim.reset("P1", seed=0)
    assert isinstance(obs, Observation)
    assert obs.object_name == "P1" and obs.object_pose.shape == (7,)
    assert obs.obstacles.shape == (0, 10)
    assert sim.observe() is obs


def test_reset_places_the_object_with_jitter_and_yaw(sim) -> None:
    poses = np.array([sim.reset("M1", seed=s).object_pose for s in range(4)])
    nominal = np.array(sim.config.scene.object_xy)
    assert np.all(np.abs(poses[:, :2] - nominal) <= sim.config.scene.position_jitter + 1e-9)
    assert np.ptp(poses[:, 0]) > 1e-4 and np.ptp(poses[:, 3]) > 1e-4
    # standing on the table: the 12 cm cylinder's centre at 6 cm
    np.testing.assert_allclose(poses[:, 2], 0.06, atol=2e-3)


def test_nan_and_malformed_theta_are_failed_trials(sim) -> None:
    sim.reset("P1", seed=0)
    bad = np.full(10, np.nan)
    r = sim.execute(bad, GraspType.PRECISION)
    assert r.outcome is Outcome.ERROR and "NaN" in r.reason and r.ret == 0.0
    r = sim.execute(np.zeros(7), GraspType.PRECISION)
    assert r.outcome is Outcome.ERROR and "10" in r.reason
    th = sim.scripted_theta(GraspType.PRECISION)
    th[6:] = 0.0
    r = sim.execute(th, GraspType.PRECISION)
    assert r.outcome is Outcome.ERROR and "quaternion" in r.reason
    r = sim.execute(th, "no-such-type")
    assert r.outcome is Outcome.ERROR


def test_unreachable_theta_runs_no_physics(sim) -> None:
    sim.reset("P1", seed=0)
    th = sim.scripted_theta(GraspType.PRECISION)
    th[:3] += [2.0, 0.0, 0.0]  # 2.6 m from the base
    th[3:6] += [2.0, 0.0, 0.0]
    r = sim.execute(th, GraspType.PRECISION)
    assert r.outcome is Outcome.UNREACHABLE, r.reason
    assert r.reason and r.timings["physics"] == 0.0 and r.ret == 0.0


def test_grasp_pose_inside_the_object_is_a_collision(sim) -> None:
    sim.reset("W1", seed=0)
    th = sim.scripted_theta(GraspType.POWER)
    th[2] -= 0.05  # palm 5 cm into the sphere: it is knocked off its pedestal
    th[5] -= 0.05
    r = sim.execute(th, GraspType.POWER)
    assert r.outcome is Outcome.COLLISION, (r.outcome, r.reason)
    assert r.ret == 0.0


def test_closing_in_the_air_is_no_contact(sim) -> None:
    sim.reset("P1", seed=0)
    th = sim.scripted_theta(GraspType.PRECISION)
    th[2] += 0.12
    th[5] += 0.12
    r = sim.execute(th, GraspType.PRECISION)
    assert r.outcome is Outcome.NO_CONTACT and r.contacts is None


def test_rollout_is_repeatable_for_a_seed(sim) -> None:
    out = []
    for _ in range(2):
        sim.reset("W2", seed=11)
        th = sim.scripted_theta(GraspType.POWER, np.random.default_rng(5))
        out.append(sim.execute(th, GraspType.POWER))
    # a second execute after the same reset repeats too
    out.append(sim.execute(th, GraspType.POWER))
    a = out[0]
    for b in out[1:]:
        assert b.outcome == a.outcome
        assert b.lift_height == a.lift_height
        assert b.quality == a.quality and b.ret == a.ret
        np.testing.assert_array_equal(b.joint_path, a.joint_path)
        np.testing.assert_array_equal(b.contacts.points, a.contacts.points)


def test_a_rollout_does_not_depend_on_the_rollouts_before_it(sim) -> None:
    """A fresh world and one that has run other grasp types' rollouts reach the same state
    after a reset and the same rollout result: a resumed run (a fresh process) re-runs a
    trial exactly as the uninterrupted run did."""
    import pybullet as p

    from hgrasp_torch.sim import GraspSimulator

    def after_reset(s):
        s.reset("W1", seed=21)
        c, sc = s.scene.client, s.scene
        q = [p.getJointState(sc.robot, j, physicsClientId=c)[:2] for j in sc.joint_indices]
        return np.array(q), np.array(p.getBasePositionAndOrientation(sc.obj.body,
                                                                     physicsClientId=c)[0])

    fresh = GraspSimulator(seed=0)
    try:
        q0, x0 = after_reset(fresh)
        th = fresh.scripted_theta(GraspType.POWER, np.random.default_rng(4))
        r0 = fresh.execute(th, GraspType.POWER)
    finally:
        fresh.close()
    for name, g in (("P1", GraspType.PRECISION), ("M1", GraspType.MEDIUM_WRAP)):
        sim.reset(name, seed=3)
        sim.execute(sim.scripted_theta(g, np.random.default_rng(1)), g)
    q1, x1 = after_reset(sim)
    np.testing.assert_array_equal(q1, q0)
    np.testing.assert_array_equal(x1, x0)
    r1 = sim.execute(th, GraspType.POWER)
    assert r1.outcome == r0.outcome and r1.quality == r0.quality
    assert r1.lift_height == r0.lift_height


def test_successful_grasp_result_is_complete(sim) -> None:
    sim.reset("M1", seed=2)
    r = sim.execute(sim.scripted_theta(GraspType.MEDIUM_WRAP), GraspType.MEDIUM_WRAP,
                    record_trace=True)
    assert r.outcome is Outcome.SUCCESS, r.reason
    assert r.lift_height > 0.12 and r.force_closure and r.quality > 0
    cfg = sim.config.reward
    assert r.ret == pytest.approx(cfg.c1 * r.quality + cfg.c2)
    fingers = set(r.contacts.fingers)
    assert {"thumb", "index", "palm"} <= fingers
    k = len(r.contacts.fingers)
    assert r.contacts.points.shape == (k, 3) and r.contacts.forces.shape == (k,)
    np.testing.assert_allclose(np.linalg.norm(r.contacts.normals, axis=1), 1.0, atol=1e-6)
    for key in ("plan", "physics", "quality", "camera", "total"):
        assert key in r.timings
    tr = r.trace
    assert tr is not None and tr.positions.shape == (len(tr.times), len(tr.link_names), 3)
    assert tr.object_positions[-1, 2] - tr.object_positions[0, 2] > 0.1
    assert r.joint_path.shape[1] == sim.model.n_arm


def test_blowup_is_detected_and_reported() -> None:
    # an absurdly low speed limit makes any motion of the object count as a blow-up: the
    # detection path (label, reason, world restored) is exercised by real physics
    cfg = SimConfig(physics=PhysicsConfig(blowup_speed=1e-3))
    with GraspSimulator(config=cfg, objects=["W1"]) as s:
        s.reset("W1", seed=0)
        r = s.execute(s.scripted_theta(GraspType.POWER), GraspType.POWER)
        assert r.outcome is Outcome.PHYSICS_BLOWUP and "speed" in r.reason
        assert r.ret == 0.0 and not r.force_closure
        # the world is usable afterwards
        assert s.reset("W1", seed=1).points.shape[0] > 50


def test_obstacles_are_placed_and_reported() -> None:
    cfg = SimConfig(scene=SceneConfig(num_obstacles=2))
    with GraspSimulator(config=cfg, objects=["M1"]) as s:
        obs = s.reset("M1", seed=4)
        assert obs.obstacles.shape == (2, 10)
        d = np.linalg.norm(obs.obstacles[:, :2] - obs.object_pose[:2], axis=1)
        lo, hi = cfg.scene.obstacle_distance
        assert np.all((d >= lo - 1e-9) & (d <= hi + 1e-9))
        np.testing.assert_allclose(np.linalg.norm(obs.obstacles[:, 6:], axis=1), 1.0)


def test_bad_construction_raises_typed_errors(tmp_path) -> None:
    with pytest.raises(AssetError):
        GraspSimulator(robot=str(tmp_path / "missing.yaml"))
    with pytest.raises(AssetError):
        GraspSimulator(objects=[ObjectSpec.from_urdf(tmp_path / "missing.urdf")])
    with pytest.raises(ConfigError):
        GraspSimulator(objects=["no-such-object"])
    with pytest.raises(ConfigError):
        PhysicsConfig(time_step=0.0)


def test_user_urdf_object_loads(tmp_path) -> None:
    import pybullet_data

    spec = ObjectSpec.from_urdf(f"{pybullet_data.getDataPath()}/duck_vhacd.urdf", "duck")
    with GraspSimulator(objects=[spec]) as s:
        obs = s.reset("duck", seed=0)
        assert obs.points.shape[0] > 30
        assert s.scene.obj.geometry.top > 0.02


def test_arm_only_motor_commands_change_nothing(sim, monkeypatch) -> None:
    """While the hand's targets are unchanged a rollout commands the arm alone (the hand's
    motor targets persist): the rollout is bit for bit the one that commands every joint
    at every step (the reference, forced by forgetting what the hand was commanded)."""
    from hgrasp_torch.environment import GraspType

    def rollout():
        sim.reset("W1", seed=2)
        r = sim.execute(sim.scripted_theta(GraspType.POWER), GraspType.POWER, record_trace=True)
        return r.outcome, r.ret, r.trace.positions.copy()

    import hgrasp_torch.sim.rollout as rollout_module

    engine = sim.engine
    pb = rollout_module.p
    real, sizes = pb.setJointMotorControlArray, []

    def counting(body, joints, *args, **kwargs):
        sizes.append(len(joints))
        return real(body, joints, *args, **kwargs)

    monkeypatch.setattr(pb, "setJointMotorControlArray", counting)
    lean = rollout()
    monkeypatch.setattr(pb, "setJointMotorControlArray", real)
    assert sizes.count(engine.n_arm) > 0.5 * len(sizes)  # mostly the arm alone
    original = engine._command

    def every_joint(*args):
        engine._hand_commanded = None
        original(*args)

    monkeypatch.setattr(engine, "_command", every_joint)
    full = rollout()
    assert lean[0] == full[0] and lean[1] == full[1]
    np.testing.assert_array_equal(lean[2], full[2])


def test_obstacles_never_hide_the_object_from_the_camera() -> None:
    """Obstacles are drawn again where they would cut the camera's view of the object
    (P1 and P2 are small enough to vanish behind one): every scene shows the object with
    obstacles as it does with them left out of the render."""
    cfg = SimConfig(scene=SceneConfig(num_obstacles=2))
    with GraspSimulator(config=cfg, objects=["P1", "P2"]) as s:
        for seed in (1012, 1018, 1025, 1030, 1031, 1042, 1043, 7, 8, 9):  # 7 were hidden
            name = "P1" if seed % 2 == 0 else "P2"
            obs = s.reset(name, seed=seed)
            assert obs.obstacles.shape == (2, 10)
            robot = () if s.camera.config.render_robot else (s.scene.robot,)
            seen = s.camera.capture(s.scene.client, s.scene.obj.body, hidden=robot).mask.sum()
            free = s.camera.capture(s.scene.client, s.scene.obj.body,
                                    hidden=(*robot, *s.scene.obstacles)).mask.sum()
            assert seen >= 0.95 * free > 0, (name, seed, seen, free)


def test_box_segment_test_matches_sampling() -> None:
    from hgrasp_torch.sim.scene import _box_cuts_segments

    rng = np.random.default_rng(3)
    half = np.array([0.02, 0.05, 0.06])
    hits = 0
    for _ in range(400):
        center, yaw = rng.uniform(-0.05, 0.05, 3), rng.uniform(-np.pi, np.pi)
        start, end = rng.uniform(-0.15, 0.15, 3), rng.uniform(-0.15, 0.15, (1, 3))
        t = np.linspace(0, 1, 4001)[:, None]
        pts = start + t * (end - start)
        c, s_ = np.cos(yaw), np.sin(yaw)
        local = (pts - center) @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
        sampled = bool(np.any(np.all(np.abs(local) <= half, axis=1)))
        got = _box_cuts_segments(center, half, yaw, start, end)
        hits += got
        if got != sampled:  # only a grazing segment may escape the sampling
            assert got and not sampled
    assert 50 < hits < 350


def test_demonstrations_draw_again_a_scene_the_camera_cannot_see(sim, monkeypatch) -> None:
    """A reset whose cloud is unusable (here every second one fails, as a fully hidden
    object would) is drawn again with the next seed; ten in a row raise."""
    from hgrasp_torch.exceptions import PointCloudError
    from hgrasp_torch.sim import scripted_demonstrations

    real, calls = sim.reset, []

    def flaky(name, seed=None):
        calls.append(seed)
        if len(calls) % 2 == 1:
            raise PointCloudError("the object (body 2) covers 0 pixels")
        return real(name, seed=seed)

    monkeypatch.setattr(sim, "reset", flaky)
    demos = scripted_demonstrations(sim, GraspType.PRECISION, n=2, seed=5)
    assert len(demos) == 2 and len(calls) == 4 and len(set(calls)) == 4  # new seeds
    assert all(d.observation.points.shape[0] > 10 for d in demos)

    def never(name, seed=None):
        raise PointCloudError("covers 0 pixels")

    monkeypatch.setattr(sim, "reset", never)
    with pytest.raises(PointCloudError):
        scripted_demonstrations(sim, GraspType.PRECISION, n=1, seed=5)
