"""Contact database: patch contents, object frame, merging, cap, exact save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import InputError, PointCloudError, RunStoreError
from hgrasp_torch.geometry import pose_rotation_translation
from hgrasp_torch.perception.database import ContactDatabase


def _surface_point(pts, direction):
    d = torch.tensor(direction, dtype=torch.float64)
    c = pts - pts.mean(0)
    return pts[(torch.nn.functional.normalize(c, dim=1) @ (d / d.norm())).argmax()]


def _pose(psi: float, t) -> torch.Tensor:
    return torch.tensor([*t, math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)], dtype=torch.float64)


def test_patch_holds_the_points_near_each_finger(shapes):
    pts, nrm = shapes.blob(1500)
    thumb, index = _surface_point(pts, [1, 0, 0.3]), _surface_point(pts, [-1, 0.2, 0.3])
    db = ContactDatabase(radius=0.01)
    res = db.add(GraspType.PRECISION, pts, {"index": index[None], "thumb": thumb[None]})
    assert not res.merged and res.index == 0
    (patch,) = db[GraspType.PRECISION]
    assert patch.fingers == ("thumb", "index") and patch.frame == "world"
    # oracle: every object point within the radius of a contact, labelled by the nearer one
    dt, di = (pts - thumb).norm(dim=1), (pts - index).norm(dim=1)
    expect = (torch.minimum(dt, di) <= 0.01).sum()
    assert patch.points.shape[0] == int(expect)
    assert bool(((patch.finger_points("thumb") - thumb).norm(dim=1) <= 0.01).all())
    assert torch.allclose(patch.center("index"), index)
    # PCA normals point away from the object: agree with the analytic ones
    i_t = (pts - thumb).norm(dim=1).argmin()
    assert float(patch.normal("thumb") @ nrm[i_t]) > 0.95


def test_object_frame_storage_is_pose_invariant(shapes):
    pts, nrm = shapes.blob(1200)
    thumb, index = _surface_point(pts, [1, 0.1, 0.2]), _surface_point(pts, [-1, 0, 0.2])
    contacts = {"thumb": thumb[None], "index": index[None]}
    db = ContactDatabase(radius=0.01)
    db.add(GraspType.POWER, pts, contacts, object_pose=_pose(0.0, (0, 0, 0)),
           object_normals=nrm)
    pose = _pose(1.1, (0.4, -0.3, 0.0))
    r, t = pose_rotation_translation(pose)
    moved = {k: v @ r.T + t for k, v in contacts.items()}
    p2 = db.make_patch(GraspType.POWER, pts @ r.T + t, moved, object_pose=pose,
                       object_normals=nrm @ r.T)
    (p1,) = db[GraspType.POWER]
    assert p2.frame == "object"
    assert torch.allclose(p1.points, p2.points, atol=1e-12)
    assert torch.allclose(p1.centers, p2.centers, atol=1e-12)
    assert torch.allclose(p1.normals, p2.normals, atol=1e-12)
    # and it is a near duplicate: adding it merges
    res = db.add(GraspType.POWER, pts @ r.T + t, moved, object_pose=pose)
    assert res.merged and db[GraspType.POWER][0].count == 2 and len(db) == 1


def test_near_duplicates_merge_after_alignment_and_distinct_grasps_do_not(shapes):
    pts, _ = shapes.blob(1200)
    thumb, index = _surface_point(pts, [1, 0, 0.2]), _surface_point(pts, [-1, 0, 0.2])
    db = ContactDatabase(radius=0.01, merge_tolerance=0.004)
    db.add(GraspType.PRECISION, pts, {"thumb": thumb[None], "index": index[None]})
    # the same grasp seen in the world frame after a yaw of the whole scene: merged
    c, s = math.cos(0.8), math.sin(0.8)
    r = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=torch.float64)
    res = db.add(GraspType.PRECISION, pts @ r.T, {"thumb": (thumb @ r.T)[None],
                                                   "index": (index @ r.T)[None]})
    assert res.merged
    # a different grasp (fingers much closer together): kept apart
    other = _surface_point(pts, [0.3, 1, 0.2])
    res = db.add(GraspType.PRECISION, pts, {"thumb": thumb[None], "index": other[None]})
    assert not res.merged and len(db[GraspType.PRECISION]) == 2
    # another grasp type never merges with these
    assert not db.add(GraspType.POWER, pts, {"thumb": thumb[None], "index": index[None]}).merged


def test_cap_evicts_the_least_supported_oldest(shapes):
    pts, _ = shapes.blob(1200)
    db = ContactDatabase(radius=0.008, merge_tolerance=1e-4, max_patches_per_type=3)
    dirs = [[1, 0, 0.2], [-1, 0, 0.2], [0, 1, 0.2], [0, -1, 0.2], [0.7, 0.7, 0.2]]
    for d in dirs[:3]:
        db.add(GraspType.PRECISION, pts, {"thumb": _surface_point(pts, d)[None]})
    # support the second one twice
    db.add(GraspType.PRECISION, pts, {"thumb": _surface_point(pts, dirs[1])[None]})
    res = db.add(GraspType.PRECISION, pts, {"thumb": _surface_point(pts, dirs[3])[None]})
    assert res.evicted and len(db[GraspType.PRECISION]) == 3
    centres = torch.stack([p.center("thumb") for p in db[GraspType.PRECISION]])
    first = _surface_point(pts, dirs[0])
    assert float((centres - first).norm(dim=1).min()) > 1e-9  # the oldest, count 1, went
    assert db[GraspType.PRECISION][0].count == 2


def test_save_load_round_trips_exactly(tmp_path, shapes):
    pts, nrm = shapes.blob(1000)
    db = ContactDatabase(radius=0.01, max_points_per_patch=80)
    for g, d in [(GraspType.PRECISION, [1, 0, 0]), (GraspType.MEDIUM_WRAP, [0, 1, 0])]:
        db.add(g, pts, {"thumb": _surface_point(pts, d)[None],
                        "middle": _surface_point(pts, [-d[0], -d[1], 0.1])[None]},
               object_pose=_pose(0.3, (0.1, 0, 0)))
    db.add(GraspType.PRECISION, pts, {"index": _surface_point(pts, [0, 0, 1])[None]},
           object_normals=nrm)
    path = tmp_path / "contacts.npz"
    db.save(path)
    back = ContactDatabase.load(path)
    assert back.radius == db.radius and back.max_points_per_patch == 80
    assert back.grasp_types == db.grasp_types and len(back) == len(db) == 3
    for a, b in zip(db, back, strict=True):
        assert a.fingers == b.fingers and a.frame == b.frame and a.count == b.count
        assert a.grasp_type == b.grasp_type and a.serial == b.serial
        for name in ("points", "labels", "centers", "normals"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        assert a.points.shape[0] <= 80
    # loading gives a database that keeps growing the same way
    assert back.add(GraspType.PRECISION, pts, {"index": _surface_point(pts, [0, 0, 1])[None]},
                    object_normals=nrm).merged
    np.savez(tmp_path / "junk.npz", a=np.zeros(3))
    with pytest.raises(RunStoreError):
        ContactDatabase.load(tmp_path / "junk.npz")
    with pytest.raises(RunStoreError):
        ContactDatabase.load(tmp_path / "missing.npz")


def test_bad_inputs_raise_typed_errors(shapes):
    pts, _ = shapes.blob(500)
    db = ContactDatabase(radius=0.005)
    with pytest.raises(InputError, match="unknown finger"):
        db.add(GraspType.PRECISION, pts, {"pinky": pts[:1]})
    with pytest.raises(InputError, match="at least one finger"):
        db.add(GraspType.PRECISION, pts, {"palm": pts[:1]})
    with pytest.raises(PointCloudError, match="within radius"):
        db.add(GraspType.PRECISION, pts, {"thumb": torch.tensor([[1.0, 1.0, 1.0]])})
    with pytest.raises(PointCloudError):
        db.add(GraspType.PRECISION, torch.zeros(0, 3), {"thumb": pts[:1]})
    with pytest.raises(InputError):
        ContactDatabase(radius=-1.0)
    with pytest.raises(InputError):
        db.add(GraspType.PRECISION, pts, {"thumb": pts[:1]}, object_pose=torch.zeros(7))
