"""Algorithm 1 on a moved object: finds the demonstrated contact regions."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
import torch

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import InputError, PointCloudError
from hgrasp_torch.perception.candidates import (
    context_dim,
    find_candidates_by_type,
    find_grasp_candidates,
)
from hgrasp_torch.perception.database import ContactDatabase
from hgrasp_torch.perception.frames import CandidateFrame
from hgrasp_torch.perception.icp_fit import transform_points

CENTRE = torch.tensor([0.0, 0.0, 0.03], dtype=torch.float64)
PSI, SHIFT = 0.9, torch.tensor([0.30, -0.20, 0.0], dtype=torch.float64)


def _yaw(psi: float) -> torch.Tensor:
    c, s = math.cos(psi), math.sin(psi)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _sample(shapes, n: int, seed: int):
    """An independent random sampling of the object surface (points, outward normals)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
    p = (v * shapes.blob_radius(v)[:, None]).requires_grad_(True)
    f = p.norm(dim=1) - shapes.blob_radius(p / p.norm(dim=1, keepdim=True))
    (grad,) = torch.autograd.grad(f.sum(), p)
    return p.detach() + CENTRE, torch.nn.functional.normalize(grad, dim=1)


def _demo(shapes):
    """Database from a demonstrated pinch on the object at the origin (object frame = world)."""
    pts, nrm = shapes.blob(2500)
    def at(d):
        d = torch.nn.functional.normalize(torch.tensor(d, dtype=torch.float64), dim=0)
        return pts[(torch.nn.functional.normalize(pts - CENTRE, dim=1) @ d).argmax()]
    contacts = {"thumb": at([1.0, 0.2, 0.3])[None], "index": at([-0.2, -1.0, 0.5])[None]}
    db = ContactDatabase(radius=0.01)
    pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)
    db.add(GraspType.PRECISION, pts, contacts, object_pose=pose, object_normals=nrm)
    return db


def _expected(db, rot, shift):
    """Oracle: the demonstrated regions' centres / normals moved with the object."""
    (patch,) = db[GraspType.PRECISION]
    ctx = []
    for f in ("thumb", "index"):
        c = patch.finger_points(f).mean(0) @ rot.T + shift
        ctx += [c, patch.normal(f) @ rot.T]
    return torch.cat(ctx)


def _check_best(cands, expected, pos_tol=2.5e-3, deg_tol=10.0):
    i = int(cands.residuals.argmin())
    s = cands.contexts[i].reshape(2, 2, 3)
    e = expected.reshape(2, 2, 3)
    pos_err = (s[:, 0] - e[:, 0]).norm(dim=1).max()
    ang = torch.rad2deg(torch.acos((s[:, 1] * e[:, 1]).sum(1).clamp(-1, 1))).max()
    assert pos_err < pos_tol, (pos_err, cands.residuals)
    assert ang < deg_tol, ang
    return i


def test_finds_demonstrated_regions_on_a_moved_object(shapes):
    db = _demo(shapes)
    rot = _yaw(PSI)
    pts, nrm = _sample(shapes, 2200, seed=1)
    pts, nrm = (pts - CENTRE) @ rot.T + CENTRE + SHIFT, nrm @ rot.T
    shift = SHIFT + CENTRE - rot @ CENTRE  # object pose: x -> rot x + shift
    g = torch.Generator().manual_seed(0)
    cands = find_grasp_candidates(pts, db, 24, generator=g, normals=nrm, yaw_hypotheses=8)
    assert len(cands) + cands.num_dropped == 24
    assert cands.contexts.shape == (len(cands), context_dim(("thumb", "index"))) == (
        len(cands), 12)
    assert cands.region_masks.shape == (len(cands), 2, pts.shape[0])
    i = _check_best(cands, _expected(db, rot, shift))
    # the transform of the best candidate is the object's motion (patch frame = object frame)
    r_err = torch.rad2deg(torch.acos(((cands.rotation[i].T @ rot).trace() - 1).clamp(-2, 2) / 2))
    assert r_err < 3.0
    assert (cands.translation[i] - shift).norm() < 2e-3
    # the regions are where the contexts say, and every kept candidate has both regions
    assert bool((cands.region_masks.sum(2) > 0).all())
    thumb_pts = cands.region(i, "thumb", pts)
    assert torch.allclose(thumb_pts.mean(0), cands.centers[i, 0])
    # in the candidate frame, the context matches the demonstration's (planar invariance)
    demo_ctx = _expected(db, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    f_demo = CandidateFrame.from_context(demo_ctx)
    f_cand = CandidateFrame.from_context(cands.contexts[i])
    loc_err = f_cand.context_to_local(cands.contexts[i]) - f_demo.context_to_local(demo_ctx)
    assert loc_err.reshape(2, 2, 3)[:, 0].norm(dim=1).max() < 3e-3


def test_results_do_not_depend_on_point_order(shapes):
    db = _demo(shapes)
    pts, nrm = _sample(shapes, 1500, seed=2)
    perm = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(5))
    a = find_grasp_candidates(pts, db, 10, generator=torch.Generator().manual_seed(3),
                              normals=nrm, yaw_hypotheses=4)
    b = find_grasp_candidates(pts[perm], db, 10, generator=torch.Generator().manual_seed(3),
                              normals=nrm[perm], yaw_hypotheses=4)
    assert len(a) == len(b)
    assert torch.allclose(a.contexts, b.contexts, atol=1e-9)
    assert torch.allclose(a.residuals, b.residuals, atol=1e-9)
    assert torch.equal(a.region_masks[:, :, perm], b.region_masks)
    assert torch.equal(perm[b.seeds], a.seeds)


def test_partial_view_with_estimated_normals(shapes):
    db = _demo(shapes)
    rot = _yaw(-0.6)
    shift_t = torch.tensor([-0.1, 0.25, 0.0], dtype=torch.float64)
    pts, nrm = _sample(shapes, 3000, seed=4)
    pts, nrm = (pts - CENTRE) @ rot.T + CENTRE + shift_t, nrm @ rot.T
    cam = CENTRE + shift_t + rot @ torch.tensor([0.25, -0.25, 0.3], dtype=torch.float64)
    visible = ((cam - pts) * nrm).sum(1) > 0  # only the camera-facing side
    assert 0.3 < float(visible.float().mean()) < 0.7
    cands = find_grasp_candidates(pts[visible], db, 24, generator=torch.Generator().manual_seed(1),
                                  camera_position=cam, yaw_hypotheses=8)
    shift = shift_t + CENTRE - rot @ CENTRE
    _check_best(cands, _expected(db, rot, shift))


def test_degenerate_regions_are_dropped_and_missing_patches_give_empty(shapes):
    db = _demo(shapes)
    # a flat 3 x 3 cm square: the two finger patches (about 4 cm apart) never both land on it
    g = torch.Generator().manual_seed(6)
    sq = torch.cat([torch.rand(900, 2, generator=g, dtype=torch.float64) * 0.03,
                    torch.zeros(900, 1, dtype=torch.float64)], 1)
    out = find_grasp_candidates(sq, db, 8, generator=g, camera_position=[0, 0, 1.0],
                                yaw_hypotheses=2)
    assert len(out) + out.num_dropped == 8
    assert bool((out.region_masks.sum(2) > 0).all())
    empty = find_grasp_candidates(sq, db, 8, grasp_type=GraspType.POWER, generator=g)
    assert len(empty) == 0 and empty.contexts.shape == (0, 12)
    few = find_grasp_candidates(sq, db, 8, fingers=("thumb", "little"), generator=g)
    assert len(few) == 0


def test_bad_inputs_raise_typed_errors(shapes):
    db = _demo(shapes)
    with pytest.raises(PointCloudError, match="at least 10"):
        find_grasp_candidates(torch.rand(5, 3), db, 4)
    bad = torch.rand(50, 3)
    bad[3] = float("nan")
    with pytest.raises(PointCloudError, match="finite"):
        find_grasp_candidates(bad, db, 4)
    with pytest.raises(InputError, match="fingers"):
        find_grasp_candidates(torch.rand(50, 3), db, 4, fingers=("thumb", "toe"))
    with pytest.raises(InputError, match="num_candidates"):
        find_grasp_candidates(torch.rand(50, 3), db, 0)


def _many(shapes, directions):
    """Database of pinches on the object at the origin: one patch per (thumb, index) pair."""
    pts, nrm = shapes.blob(2500)
    db = ContactDatabase(radius=0.01, merge_tolerance=0.0)  # similar pinches stay apart
    pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)

    def at(d):
        d = torch.nn.functional.normalize(torch.tensor(d, dtype=torch.float64), dim=0)
        return pts[(torch.nn.functional.normalize(pts - CENTRE, dim=1) @ d).argmax()]

    for g, (a, b) in directions:
        db.add(g, pts, {"thumb": at(a)[None], "index": at(b)[None]}, object_pose=pose,
               object_normals=nrm)
    return db


def _expected_of(patch, rot, shift):
    ctx = []
    for f in ("thumb", "index"):
        ctx += [patch.finger_points(f).mean(0) @ rot.T + shift, patch.normal(f) @ rot.T]
    return torch.cat(ctx)


PINCHES = [
    ([1.0, 0.2, 0.3], [-0.2, -1.0, 0.5]), ([0.0, 1.0, 0.2], [0.3, -1.0, -0.2]),
    ([-1.0, 0.1, 0.0], [1.0, 0.3, 0.4]), ([0.5, 0.5, 1.0], [-0.5, -0.5, -0.4]),
    ([0.2, -1.0, 0.8], [-0.3, 1.0, -0.6]), ([-0.7, 0.7, 0.3], [0.7, -0.7, 0.1]),
]


def test_screened_search_matches_every_patch_where_it_belongs(shapes):
    """Screening keeps 3 of 6 x 8 hypotheses per subset; whatever patch wins a subset, a
    good fit must put that patch's regions where the object's motion moved them, and the
    screened residuals must be about as low as those of the exhaustive search."""
    db = _many(shapes, [(GraspType.PRECISION, d) for d in PINCHES])
    assert len(db[GraspType.PRECISION]) == len(PINCHES)
    rot = _yaw(PSI)
    pts, nrm = _sample(shapes, 2200, seed=1)
    pts, nrm = (pts - CENTRE) @ rot.T + CENTRE + SHIFT, nrm @ rot.T
    shift = SHIFT + CENTRE - rot @ CENTRE
    kw = dict(normals=nrm, yaw_hypotheses=8)
    scr = find_grasp_candidates(pts, db, 24, generator=torch.Generator().manual_seed(0), **kw)
    full = find_grasp_candidates(pts, db, 24, generator=torch.Generator().manual_seed(0),
                                 screen_keep=None, **kw)
    good = scr.residuals < 1e-3
    assert int(good.sum()) >= 4
    patches = db[GraspType.PRECISION]
    for i in good.nonzero().squeeze(1).tolist():
        e = _expected_of(patches[int(scr.patch_index[i])], rot, shift).reshape(2, 2, 3)
        s = scr.contexts[i].reshape(2, 2, 3)
        assert (s[:, 0] - e[:, 0]).norm(dim=1).max() < 2.5e-3, i
    # same seeds: subset by subset, screening loses little against trying everything
    assert len(scr) == len(full) and torch.equal(scr.seeds, full.seeds)
    assert float(scr.residuals.median()) <= 1.25 * float(full.residuals.median()) + 2e-4
    assert float(scr.residuals.min()) <= float(full.residuals.min()) + 2e-4


def test_all_types_in_one_call_equal_one_type_at_a_time(shapes):
    """The joint search shares seeds and batches; each type's result is its own search's."""
    db = _many(shapes, [(GraspType.PRECISION, d) for d in PINCHES[:3]]
               + [(GraspType.POWER, d) for d in PINCHES[3:]])
    pts, nrm = _sample(shapes, 1500, seed=3)
    kw = dict(normals=nrm, yaw_hypotheses=4)
    both = find_candidates_by_type(pts, db, 10, [GraspType.POWER, GraspType.PRECISION],
                                   generator=torch.Generator().manual_seed(4), **kw)
    assert list(both) == [GraspType.POWER, GraspType.PRECISION]
    for g in (GraspType.PRECISION, GraspType.POWER, GraspType.MEDIUM_WRAP):
        one = find_grasp_candidates(pts, db, 10, grasp_type=g,
                                    generator=torch.Generator().manual_seed(4), **kw)
        if g not in both:
            assert len(one) == 0  # no medium-wrap patches
            continue
        j = both[g]
        assert len(j) == len(one) and torch.equal(j.patch_index, one.patch_index)
        assert torch.allclose(j.contexts, one.contexts, atol=1e-5)
        assert torch.allclose(j.residuals, one.residuals, atol=1e-6)
    with pytest.raises(InputError, match="distinct"):
        find_candidates_by_type(pts, db, 4, [GraspType.POWER, "power"])


def test_region_masks_match_a_brute_force_oracle(shapes):
    """Each finger's region is the set of cloud points whose nearest moved patch point (of
    the configured fingers) is that finger's and lies within region_radius (oracle: cdist)."""
    db = _demo(shapes)
    (patch,) = db[GraspType.PRECISION]
    pts, nrm = _sample(shapes, 1800, seed=6)
    radius = 2.5e-3
    cands = find_grasp_candidates(pts, db, 12, generator=torch.Generator().manual_seed(2),
                                  normals=nrm, region_radius=radius)
    assert len(cands) > 0
    fingers = ("thumb", "index")
    lab = torch.tensor([fingers.index(f) for f in patch.fingers])[patch.labels]
    for i in range(len(cands)):
        moved = patch.points @ cands.rotation[i].T + cands.translation[i]
        d = torch.cdist(pts, moved)
        dmin, arg = d.min(1)
        for f in range(2):
            want = (dmin <= radius) & (lab[arg] == f)
            assert torch.equal(cands.region_masks[i, f], want), (i, f)


def test_cached_sources_follow_the_database(shapes):
    """The padded patch arrays are reused between calls while the database holds the same
    patch objects, and rebuilt once it changes: every call equals a call from scratch."""
    import importlib

    cand = importlib.import_module("hgrasp_torch.perception.candidates")
    db = _many(shapes, [(GraspType.PRECISION, d) for d in PINCHES[:3]])
    pts, nrm = _sample(shapes, 1200, seed=4)

    def run(fresh: bool):
        if fresh:
            cand._SOURCE_CACHE.clear()
        return find_grasp_candidates(pts, db, 8, generator=torch.Generator().manual_seed(2),
                                     normals=nrm)

    def same(a, b):
        return (torch.equal(a.patch_index, b.patch_index) and torch.equal(a.contexts, b.contexts)
                and torch.equal(a.residuals, b.residuals))

    first = run(True)
    cached = cand._SOURCE_CACHE[0][2]
    assert same(run(False), first) and cand._SOURCE_CACHE[0][2] is cached  # reused
    # a new patch (a pinch elsewhere) changes the arrays and possibly the result
    full, _ = shapes.blob(2500)
    at = lambda d: full[(torch.nn.functional.normalize(full - CENTRE, dim=1)  # noqa: E731
                         @ torch.nn.functional.normalize(torch.tensor(d, dtype=torch.float64),
                                                         dim=0)).argmax()]
    nrm_full = shapes.blob(2500)[1]
    db.add(GraspType.PRECISION, full, {"thumb": at(PINCHES[4][0])[None],
                                       "index": at(PINCHES[4][1])[None]},
           object_pose=torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64),
           object_normals=nrm_full)
    after = run(False)
    assert cand._SOURCE_CACHE[0][2] is not cached
    assert cand._SOURCE_CACHE[0][2][2].shape[0] == 4  # four patches now
    assert same(after, run(True))


def _recorded_box():
    """A 2.4 cm box as the simulator's camera saw it (its top and one side face, 119
    points) and one precision patch of a learned contact database."""
    data = np.load(pathlib.Path(__file__).parent / "data" / "box_two_faces.npz")
    db = ContactDatabase.from_arrays({k[3:]: data[k] for k in data.files if k.startswith("db_")})
    return (torch.as_tensor(data["cloud_points"]), torch.as_tensor(data["cloud_normals"]),
            data["camera_position"], db)


def test_recovery_search_finds_candidates_where_point_to_plane_icp_slides_off():
    cloud, normals, camera, db = _recorded_box()
    kw = dict(normals=normals, camera_position=camera)
    plain = find_candidates_by_type(cloud, db, 5, ["precision"],
                                    generator=torch.Generator().manual_seed(7), **kw)
    # as written, Algorithm 1 keeps nothing on this cloud: every fit ends off the box
    assert len(plain[GraspType.PRECISION].contexts) == 0
    rec = find_candidates_by_type(cloud, db, 5, ["precision"], recover=True,
                                  generator=torch.Generator().manual_seed(7), **kw)
    c = rec[GraspType.PRECISION]
    assert len(c.contexts) >= 3
    # the recovered contacts are on the observed surface, their normals the cloud's
    centres = c.contexts.reshape(len(c.contexts), -1, 6)[..., :3].reshape(-1, 3)
    assert float(torch.cdist(centres, cloud).min(1).values.max()) < 4e-3
    patch = db.patches("precision")[0].points
    moved = transform_points(patch[None].expand(len(c.rotation), -1, -1).contiguous(),
                             c.rotation, c.translation)
    assert float(torch.cdist(moved, cloud[None]).min(-1).values.median()) < 3e-3


def test_recovery_never_scores_worse_than_the_search_as_written(shapes):
    db = _many(shapes, [(GraspType.PRECISION, d) for d in PINCHES[:3]]
               + [(GraspType.POWER, d) for d in PINCHES[3:]])
    cloud, normals = _sample(shapes, 1500, seed=3)
    for seed in range(3):
        a = find_candidates_by_type(cloud, db, 6, generator=torch.Generator().manual_seed(seed),
                                    normals=normals)
        b = find_candidates_by_type(cloud, db, 6, generator=torch.Generator().manual_seed(seed),
                                    normals=normals, recover=True)
        for g in a:
            # the same subsets (the same seeds); each kept one scores at least as well
            sa = dict(zip(a[g].seeds.tolist(), a[g].residuals.tolist(), strict=True))
            sb = dict(zip(b[g].seeds.tolist(), b[g].residuals.tolist(), strict=True))
            assert set(sa) <= set(sb)
            assert all(sb[k] <= sa[k] + 1e-12 for k in sa)
