"""The Rerun trial logger: what it writes, read back with Rerun's own reader.

These check the logging mechanics on hand-made artifacts; the end-to-end test in
tests/learning/test_end_to_end.py checks the recording of a real simulated run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hgrasp_torch.environment import (
    ContactSet,
    GraspType,
    Observation,
    Outcome,
    RolloutResult,
    RolloutTrace,
)
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.records import TrialRecord
from hgrasp_torch.viz.readback import read_recording
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, _viridis, _xyzw, open_run_recording


def _artifacts(i: int, rng: np.random.Generator, *, with_result: bool = True) -> TrialArtifacts:
    T, L = 40, 5
    trace = RolloutTrace(
        times=np.linspace(0.0, 1.8, T), link_names=tuple(f"link {k}" for k in range(L)),
        positions=rng.normal(size=(T, L, 3)), quaternions=np.tile([1.0, 0, 0, 0], (T, L, 1)),
        object_positions=rng.normal(size=(T, 3)),
        object_quaternions=np.tile([0.0, 0, 0, 1.0], (T, 1)))
    contacts = ContactSet(rng.normal(size=(3, 3)), rng.normal(size=(3, 3)),
                          ("thumb", "index", "palm"), np.ones(3))
    result = RolloutResult(Outcome.SUCCESS if i % 2 else Outcome.SLIPPED, float(i), 0.1 * i,
                           bool(i % 2), contacts, 0.1, "", {"physics": 1.0}, trace)
    rec = TrialRecord(trial=i, object="P1", grasp_type=i % 3, ret=float(i), quality=0.1 * i,
                      success=bool(i % 2), outcome=result.outcome.value)
    types = np.array([0, 0, 1, 1, 2, 2])
    return TrialArtifacts(
        record=rec, observation=Observation(rng.normal(size=(50, 3))), fingers=("thumb", "index"),
        candidate_contexts=rng.normal(size=(6, 12)), candidate_types=types,
        acq_values=np.linspace(0, 1, 6), chosen=2, plan_path=rng.normal(size=(8, 3)),
        body_points=rng.normal(size=(3, 4, 3)), result=result if with_result else None,
        success_rate=0.5, gp_error=0.25)


def test_recording_holds_the_expected_entities(tmp_path):
    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-1")
    logger = RerunTrialLogger(rec, trace_stride=4)
    logger.log_setup()
    rng = np.random.default_rng(0)
    for i in range(3):
        logger(_artifacts(i, rng))
    logger(_artifacts(3, rng, with_result=False))
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    expected = {
        "/world/table", "/world/object/cloud", "/world/candidates/precision",
        "/world/candidates/power", "/world/candidates/medium_wrap", "/world/chosen",
        "/world/chosen/normals", "/world/plan/path", "/world/plan/body_points",
        "/world/robot/link_0", "/world/robot/link_0/shape", "/world/object/body",
        "/world/object/body/contacts", "/world/object/body/contacts/normals",
        "/trial/outcome", "/trial/summary", "/world/outcome", "/metrics/R",
        "/metrics/Q", "/metrics/success_rate", "/metrics/gp_error",
    }
    assert expected <= set(c.entity_paths)
    assert "/world/table" in c.static and "/world/robot/link_0/shape" in c.static
    # one R per trial, on the trial timeline, with the logged values
    assert [(t, v[0]) for t, v in c.values("/metrics/R", "Scalars:scalars")] == [
        (0, 0.0), (1, 1.0), (2, 2.0), (3, 3.0)]
    # link transforms: 10 samples per rollout (stride 4 of 40) for the 3 rollouts
    assert c.rows["/world/robot/link_0"] == 30
    assert {"trial", "sim_time"} <= c.timelines["/world/robot/link_0"]
    # sim_time slots fit the rollouts and do not overlap: trial 2's samples start at
    # 2 * 2.5 s, and each rollout of 1.8 s ends before the next slot
    slot = int(logger.slot * 1e9)
    times = [t for t, _ in c.values("/world/robot/link_0", "Transform3D:translation",
                                    index="sim_time")]
    assert min(times) == 0 and max(times) < 3 * slot and sorted(times) == times
    assert any(abs(t - 2 * slot) < 1 for t in times)
    assert all(t % slot <= 1.8e9 + 1 for t in times)
    texts = [v[0] for _, v in c.values("/trial/outcome", "TextLog:text")]
    assert texts[1].startswith("trial 1: P1 power -> success")
    # the summary of each trial and a label of its outcome in the scene
    docs = [v[0] for _, v in c.values("/trial/summary", "TextDocument:text")]
    assert len(docs) == 4 and docs[1].startswith("## trial 1: P1")
    assert "grasp type chosen: **power**" in docs[1] and "outcome: **success**" in docs[1]
    labels = [v[0] for _, v in c.values("/world/outcome", "Points3D:labels")]
    assert labels[1] == "P1 · power · success"


def test_contacts_move_with_the_object(tmp_path):
    """Contacts are logged in the object's frame at the rollout's first sample: put back
    by that pose they are where the rollout read them (world frame)."""
    from scipy.spatial.transform import Rotation

    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-2")
    logger = RerunTrialLogger(rec, trace_stride=4)
    art = _artifacts(1, np.random.default_rng(3))
    q = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_quat()  # x, y, z, w
    tr = art.result.trace
    object_q = np.tile([q[3], q[0], q[1], q[2]], (len(tr.times), 1))  # w, x, y, z
    trace = dataclasses.replace(tr, object_quaternions=object_q)
    art = dataclasses.replace(art, result=dataclasses.replace(art.result, trace=trace))
    logger(art)
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    (local,) = [np.asarray(v) for _, v in c.values("/world/object/body/contacts",
                                                   "Points3D:positions")]
    back = Rotation.from_quat(q).apply(local) + np.asarray(trace.object_positions)[0]
    np.testing.assert_allclose(back, art.result.contacts.points, atol=1e-5)
    assert "/world/contacts" not in c.entity_paths or not c.values(
        "/world/contacts", "Points3D:positions")


def test_recording_opens_with_the_review_layout(tmp_path):
    """The blueprint travels in the recording file (a store of its own kind), read back
    with the project's reader."""
    from hgrasp_torch.viz.readback import read_blueprint

    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-bp")
    RerunTrialLogger(rec).log_setup()
    rec.flush()
    rec.disconnect()
    bp = read_blueprint(path)
    assert bp.timeline == "trial"
    kinds = {v.name: v.kind for v in bp.views}
    assert kinds == {"scene": "3D", "trial": "TextDocument", "camera": "2D", "depth": "2D",
                     "success per grasp type": "TimeSeries", "success per object": "TimeSeries",
                     "R, Q and GP error": "TimeSeries", "trials": "TextLog"}
    assert bp.view("scene").origin == "world"
    assert bp.view("camera").origin == "camera/rgb" and bp.view("depth").origin == "camera/depth"
    assert bp.view("trial").origin == "trial/summary"
    # the plan (and the body points under it) hidden in the 3D view, not left out
    assert bp.view("scene").hidden == ("/world/plan",)
    # success curves on their own 0-1 axis, apart from the returns
    for name, group in (("success per grasp type", "by_type"),
                        ("success per object", "by_object")):
        view = bp.view(name)
        assert view.y_range == (0.0, 1.05)
        assert set(view.contents) == {"+ $origin/success_rate", f"+ $origin/{group}/**"}
    assert set(bp.view("R, Q and GP error").contents) == {"+ $origin/R", "+ $origin/Q",
                                                          "+ $origin/gp_error"}


def test_a_recording_without_a_layout_is_reported(tmp_path):
    from hgrasp_torch.viz.readback import read_blueprint

    path = tmp_path / "bare.rrd"
    rec = open_run_recording(str(path), "rec-bare")
    rec.log("world/x", __import__("rerun").Points3D([[0.0, 0, 0]]))
    rec.flush()
    rec.disconnect()
    with pytest.raises(ValueError, match="no blueprint"):
        read_blueprint(path)


def test_trials_sit_on_their_object_type_and_outcome_timelines(tmp_path):
    """Stepping on ``object P1`` (``type power``, ``outcome slipped``) visits that
    selection's trials only, the rollout's link poses included."""
    from hgrasp_torch.viz.rerun_logger import selection_timelines

    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-sel")
    logger = RerunTrialLogger(rec, trace_stride=4)
    logger.log_setup()
    rng = np.random.default_rng(1)
    arts = [_artifacts(i, rng) for i in range(6)]
    arts[4] = dataclasses.replace(arts[4], record=dataclasses.replace(arts[4].record,
                                                                      object="W2"))
    for a in arts:
        logger(a)
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    assert selection_timelines("P1", 1, "slipped") == ["object P1", "type power",
                                                        "outcome slipped"]
    assert selection_timelines("P1", -1, "no_candidate") == ["object P1",
                                                              "outcome no_candidate"]
    for name, want in (("object P1", [0, 1, 2, 3, 5]), ("object W2", [4]),
                       ("type precision", [0, 3]), ("type power", [1, 4]),
                       ("type medium_wrap", [2, 5]), ("outcome slipped", [0, 2, 4]),
                       ("outcome success", [1, 3, 5])):
        assert [t for t, _ in c.values("/metrics/R", "Scalars:scalars", index=name)] == want
        links = sorted({t for t, _ in c.values("/world/robot/link_0", "Transform3D:translation",
                                               index=name)})
        assert links == want, name
    # nothing logged after a trial carries that trial's selection timelines
    assert "object P1" not in c.timelines["/world/table"]


def test_success_curves_per_type_and_object(tmp_path):
    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-curves")
    logger = RerunTrialLogger(rec)
    logger.log_setup()
    rng = np.random.default_rng(2)
    for i in range(3):
        logger(dataclasses.replace(_artifacts(i, rng), type_success_rate=0.1 * i,
                                   object_success_rate=0.2 * i))
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    assert [(t, v[0]) for t, v in c.values("/metrics/by_object/P1", "Scalars:scalars")] == [
        (0, 0.0), (1, 0.2), (2, 0.4)]
    assert [(t, round(v[0], 6)) for t, v in c.values("/metrics/by_type/power",
                                                     "Scalars:scalars")] == [(1, 0.1)]
    assert "/metrics/by_type/medium_wrap" in c.static  # its colour and name, set at setup


def test_chosen_and_candidate_colours():
    vals = np.array([0.0, 0.5, 1.0, np.nan])
    col = _viridis(vals)
    assert col.shape == (4, 3) and col.dtype == np.uint8
    assert tuple(col[0]) == (68, 1, 84) and tuple(col[2]) == (253, 231, 37)
    # rerun wants (x, y, z, w); ours are (w, x, y, z)
    np.testing.assert_allclose(_xyzw(np.array([[2.0, 0, 0, 0]])), [[0, 0, 0, 1.0]])


@pytest.mark.parametrize("g", list(GraspType))
def test_every_grasp_type_has_a_colour(g):
    from hgrasp_torch.viz.rerun_logger import TYPE_COLORS

    assert int(g) in TYPE_COLORS


# ---------------------------------------------------------------------------------- robot


def _trace(names, positions, quaternions, times) -> RolloutTrace:
    t = len(times)
    return RolloutTrace(times=np.asarray(times, float), link_names=tuple(names),
                        positions=np.asarray(positions, float),
                        quaternions=np.asarray(quaternions, float),
                        object_positions=np.zeros((t, 3)),
                        object_quaternions=np.tile([1.0, 0, 0, 0], (t, 1)))


def _with_trace(art: TrialArtifacts, trace: RolloutTrace) -> TrialArtifacts:
    import dataclasses

    return dataclasses.replace(art, result=dataclasses.replace(art.result, trace=trace))


def _static_value(c, entity: str, column: str) -> np.ndarray:
    """The one static row of ``column`` on ``entity``."""
    [value] = [v for rb in c.chunks[entity] if column in rb.schema.names
               for v in rb.column(column).to_pylist()]
    return np.asarray(value, float)


def _entity_columns(c, entity: str) -> set[str]:
    return {n for rb in c.chunks.get(entity, []) for n in rb.schema.names}


def test_robot_meshes_are_logged_once_in_the_link_frames(toy_robot, tmp_path):
    """The toy robot's visuals: one static mesh per link under its link entity, logged once
    over three trials, with the files' vertices; a box for the unreadable one (one warning),
    nothing (no shape, no transforms) for the link without a visual; the root link (not in
    the trace) at its base pose; the link transforms at each sim_time sample equal the
    trace."""
    from hgrasp_torch.viz.rerun_logger import RobotMeshWarning
    from hgrasp_torch.viz.robot_meshes import load_robot_visuals

    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-robot")
    logger = RerunTrialLogger(rec, trace_stride=1, robot=toy_robot.urdf)
    logger.log_setup()
    rng = np.random.default_rng(1)
    names = toy_robot.links[1:]  # the root ("base") is not in a trace, as in PyBullet's
    T = 6
    traces = []
    with pytest.warns(RobotMeshWarning) as caught:
        for i in range(3):
            q = rng.normal(size=(T, len(names), 4))
            q /= np.linalg.norm(q, axis=-1, keepdims=True)
            tr = _trace(names, rng.normal(size=(T, len(names), 3)), q, np.arange(T) / 30.0)
            traces.append(tr)
            logger(_with_trace(_artifacts(i, rng), tr))
    rec.flush()
    rec.disconnect()
    assert len([w for w in caught if issubclass(w.category, RobotMeshWarning)]) == 1
    assert "broken" in str(caught[0].message)
    c = read_recording(path)
    vis = load_robot_visuals(toy_robot.urdf)
    expected_counts = {"arm": len(toy_robot.cube_v), "stl": len(toy_robot.tetra_v),
                       "dae": len(toy_robot.dae_positions)}
    for link in ("base", "arm", "stl", "dae", "combo"):
        shape = f"/world/robot/{link}/shape"
        assert shape in c.static and c.rows[shape] == 1, shape  # static, logged once
        cols = _entity_columns(c, shape)
        assert "Mesh3D:vertex_positions" in cols and "Mesh3D:triangle_indices" in cols
        assert not any(n.startswith("Transform3D:") for n in cols)  # drawn in the link frame
        verts = _static_value(c, shape, "Mesh3D:vertex_positions")
        if link in expected_counts:
            assert len(verts) == expected_counts[link], link
        np.testing.assert_allclose(verts, vis.links[link].vertices, atol=1e-7)
    assert "Boxes3D:half_sizes" in _entity_columns(c, "/world/robot/broken/shape")
    assert "/world/robot/tip/shape" not in c.rows
    # transforms: per sample of every trial, for every traced link that draws something
    # (not the tip, which has no visual) and for the root link
    assert "/world/robot/tip" not in c.rows
    for j, link in enumerate(names):
        if link == "tip":
            continue
        got = c.values(f"/world/robot/{link}", "Transform3D:translation", index="sim_time")
        assert len(got) == 3 * T
        want = np.concatenate([tr.positions[:, j] for tr in traces])
        np.testing.assert_allclose([v[0] for _, v in got], want, atol=1e-6)
        gq = c.values(f"/world/robot/{link}", "Transform3D:quaternion", index="sim_time")
        wq = np.concatenate([tr.quaternions[:, j] for tr in traces])[:, [1, 2, 3, 0]]
        np.testing.assert_allclose(np.abs(np.sum(np.asarray([v[0] for _, v in gq]) * wq, 1)),
                                   1.0, atol=1e-6)
    base = c.values("/world/robot/base", "Transform3D:translation", index="sim_time")
    assert len(base) == 3 * T and np.allclose([v[0] for _, v in base], 0.0)
    assert {"trial", "sim_time"} <= c.timelines["/world/robot/base"]


def test_an_unreadable_robot_falls_back_to_boxes(tmp_path):
    from hgrasp_torch.viz.rerun_logger import RobotMeshWarning

    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-bad")
    logger = RerunTrialLogger(rec, robot=tmp_path / "no_such_robot.urdf")
    rng = np.random.default_rng(2)
    with pytest.warns(RobotMeshWarning, match="box per link"):
        logger(_artifacts(0, rng))
        logger(_artifacts(1, rng))
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    assert "Boxes3D:half_sizes" in _entity_columns(c, "/world/robot/link_0/shape")
    assert c.rows["/world/robot/link_0/shape"] == 1


def test_iiwa_shadow_links_at_their_fk_poses(tmp_path):
    """The default robot, animated through two samples built from forward kinematics (home
    and rest): each link's logged transform equals its FK pose, the root link sits at the
    base pose, every link with a URDF visual has one static mesh, and the meshes are in the
    link frames: each fingertip frame (a fixed frame at the end of the distal phalanx) lies
    on its distal mesh as placed by the logged transform, and the hand's forearm frame on
    the flange (link 7) mesh."""
    torch = pytest.importorskip("torch")
    from hgrasp_torch.kinematics import RobotModel

    torch.set_num_threads(1)
    model = RobotModel("iiwa_shadow")
    q = torch.stack([model.home, model.rest])
    fk = model.fk(q)
    root = model.description.arm.base_link
    names = [n for n in model.link_names if n != root]
    pos = np.stack([fk[n][0].numpy() for n in names], axis=1)  # 2 x L x 3
    quat = np.stack([fk[n][1].numpy() for n in names], axis=1)
    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-iiwa")
    logger = RerunTrialLogger(rec, trace_stride=1, robot=model)
    rng = np.random.default_rng(3)
    for i in range(2):
        logger(_with_trace(_artifacts(i, rng), _trace(names, pos, quat, [0.0, 0.5])))
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    vis = logger.robot_visuals()
    assert vis is not None and vis.failures == {}
    for link in vis.links:
        shape = f"/world/robot/{link}/shape"
        assert c.rows[shape] == 1 and shape in c.static

    def pose(link: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        t = c.values(f"/world/robot/{link}", "Transform3D:translation", index="sim_time")
        r = c.values(f"/world/robot/{link}", "Transform3D:quaternion", index="sim_time")
        assert len(t) == len(r) == 4  # 2 samples x 2 trials
        return np.asarray(t[k][1][0]), np.asarray(r[k][1][0])  # (x, y, z, w)

    def world(link: str, k: int) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        t, r = pose(link, k)
        v = _static_value(c, f"/world/robot/{link}/shape", "Mesh3D:vertex_positions")
        return Rotation.from_quat(r).apply(v) + t

    drawn = [j for j, n in enumerate(names) if n in vis.links]
    assert len(drawn) > 0.7 * len(names)
    for n in set(names) - {names[j] for j in drawn}:  # tip and sensor frames: no transform
        assert f"/world/robot/{n}" not in c.rows, n
    for k in range(2):
        for j in drawn:
            link = names[j]
            t, r = pose(link, k)
            np.testing.assert_allclose(t, pos[k, j], atol=1e-6)
            assert abs(abs(np.dot(r, quat[k, j][[1, 2, 3, 0]])) - 1.0) < 1e-6, link
        t, r = pose(root, k)
        np.testing.assert_allclose(t, model.description.base_position, atol=1e-9)
        for f in ("ff", "mf", "rf", "lf", "th"):
            tip = fk[f"rh_{f}tip"][0][k].numpy()
            d = np.linalg.norm(world(f"rh_{f}distal", k) - tip, axis=1).min()
            assert d < 0.006, (f, d)
        # the hand's root frame (the mount) on the centre of link 7's flange face: in the
        # frame the logged transform gives link 7, the top of its mesh, on its axis
        from scipy.spatial.transform import Rotation

        t, r = pose("lbr_iiwa_link_7", k)
        local = Rotation.from_quat(r).inv().apply(fk["rh_forearm"][0][k].numpy() - t)
        v = _static_value(c, "/world/robot/lbr_iiwa_link_7/shape", "Mesh3D:vertex_positions")
        centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        np.testing.assert_allclose(local[:2], centre[:2], atol=1e-3)
        assert abs(local[2] - v[:, 2].max()) < 1e-3


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # read while still open
def test_log_robot_logs_the_meshes_at_setup_once(toy_robot, tmp_path):
    """``log_robot`` (what a run's session calls at setup) logs every link's geometry before
    any trial, so the first trial logs no mesh; the free-root case skips the root."""
    import dataclasses

    from hgrasp_torch.viz.rerun_logger import RobotMeshWarning
    from hgrasp_torch.viz.robot_meshes import load_robot_visuals

    vis = load_robot_visuals(toy_robot.urdf)
    for fixed in (True, False):
        path = tmp_path / f"run-{fixed}.rrd"
        rec = open_run_recording(str(path), f"rec-setup-{fixed}")
        logger = RerunTrialLogger(rec, robot=dataclasses.replace(vis, root_fixed=fixed))
        logger.log_setup()
        with pytest.warns(RobotMeshWarning, match="broken"):
            logger.log_robot()  # flushed: on disk before any trial
        shapes = {e for e in read_recording(path).entity_paths if e.endswith("/shape")}
        assert shapes == {f"/world/robot/{n}/shape" for n in
                          ("base", "arm", "stl", "dae", "combo", "broken")
                          if fixed or n != "base"}
        names = toy_robot.links[1:]
        T = 3
        tr = _trace(names, np.zeros((T, len(names), 3)),
                    np.tile([1.0, 0, 0, 0], (T, len(names), 1)), np.arange(T) / 30.0)
        logger(_with_trace(_artifacts(0, np.random.default_rng(4)), tr))
        rec.flush()
        rec.disconnect()
        c = read_recording(path)
        assert all(c.rows[s] == 1 for s in shapes)
        assert ("/world/robot/base" in c.rows) == fixed


def test_pose_columns_are_what_transform3d_columns_builds() -> None:
    """The trace's per-link columns, built from the component batches directly, carry the
    same descriptors and Arrow data as ``rr.Transform3D.columns`` (the reference)."""
    import rerun as rr

    from hgrasp_torch.viz.rerun_logger import _pose_columns

    rng = np.random.default_rng(0)
    t, q = rng.normal(size=(7, 3)), rng.normal(size=(7, 4))
    ref = list(rr.Transform3D.columns(translation=t, quaternion=q))
    ours = _pose_columns(t, q)
    assert [str(c.component_descriptor()) for c in ours] == [
        str(c.component_descriptor()) for c in ref]
    for a, b in zip(ours, ref, strict=True):
        assert a.as_arrow_array().equals(b.as_arrow_array())


def test_camera_images_are_logged_around_the_object(tmp_path):
    """What the camera saw goes to camera/rgb and camera/depth: the object's pixels with a
    margin, cut to what was rendered, with the image's own values."""
    from hgrasp_torch.environment import CameraImage
    from hgrasp_torch.viz.rerun_logger import IMAGE_MARGIN

    rng = np.random.default_rng(7)
    mask = np.zeros((240, 320), bool)
    mask[100:120, 150:165] = True
    rgb = rng.integers(0, 256, size=(240, 320, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, size=(240, 320))
    window = (90, 130, 140, 180)
    art = _artifacts(1, rng)
    art = dataclasses.replace(art, observation=dataclasses.replace(
        art.observation, image=CameraImage(rgb, depth, mask, window)),
        record=dataclasses.replace(art.record, collision_cost=2e-5, clearance=-0.0012))
    path = tmp_path / "run.rrd"
    rec = open_run_recording(str(path), "rec-img")
    logger = RerunTrialLogger(rec)
    logger(art)
    logger(_artifacts(2, rng))  # no image: the views are cleared
    rec.flush()
    rec.disconnect()
    c = read_recording(path)
    (fmt,) = [v[0] for _, v in c.values("/camera/rgb", "Image:format")]
    y0, y1 = 90, min(130, 120 + IMAGE_MARGIN)  # the margin is cut by the window above
    x0, x1 = max(140, 150 - IMAGE_MARGIN), min(180, 165 + IMAGE_MARGIN)
    assert (fmt["height"], fmt["width"]) == (y1 - y0, x1 - x0)
    (buf,) = [v[0] for _, v in c.values("/camera/rgb", "Image:buffer")]
    np.testing.assert_array_equal(np.asarray(buf, np.uint8).reshape(y1 - y0, x1 - x0, 3),
                                  rgb[y0:y1, x0:x1])
    (dbuf,) = [v[0] for _, v in c.values("/camera/depth", "DepthImage:buffer")]
    got = np.frombuffer(np.asarray(dbuf, np.uint8).tobytes(), np.float32)
    np.testing.assert_allclose(got.reshape(y1 - y0, x1 - x0), depth[y0:y1, x0:x1], rtol=1e-6)
    assert "/camera" in c.entity_paths  # the clear of trial 2
    docs = [v[0] for _, v in c.values("/trial/summary", "TextDocument:text")]
    assert "collision cost of the chosen approach 2e-05" in docs[0]
    assert "clearance from the table and boxes -1.2 mm" in docs[0]
    assert "collision cost" not in docs[1]  # not recorded for that trial
