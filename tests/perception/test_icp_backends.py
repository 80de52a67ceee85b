"""The compiled (Numba) ICP kernels against the torch core, an SVD oracle and Algorithm 1.

The two backends run the same algorithm on the same index, one in float32 lock step, the
other in float64 one pair at a time: their iterates agree to rounding, so these tests
compare them pair by pair (the torch core in float64 too, where that makes them closer).
"""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest
import torch

from hgrasp_torch.environment import GraspType
from hgrasp_torch.exceptions import InputError
from hgrasp_torch.perception import ContactDatabase
from hgrasp_torch.perception.candidates import find_candidates_by_type
from hgrasp_torch.perception.icp import icp
from hgrasp_torch.perception.icp_index import build_target_index

icp_mod = importlib.import_module("hgrasp_torch.perception.icp")
kern = importlib.import_module("hgrasp_torch.perception._icp_numba")


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    tr = (a.transpose(-1, -2) @ b).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1, 1)))


def _patch_pairs(shapes, seed: int, b: int = 300, k: int = 16):
    """Small patches of the bumpy object (``k`` points each, as Algorithm 1 screens), moved
    off their place by up to 30 degrees and 8 mm, against the whole object."""
    pts, nrm = shapes.blob(1500)
    g = torch.Generator().manual_seed(seed)
    centre = torch.randint(1500, (b,), generator=g)
    d = torch.cdist(pts[centre], pts)
    idx = d.topk(3 * k, largest=False).indices[:, torch.randperm(3 * k, generator=g)[:k]]
    src = pts[idx]  # b x k x 3
    r = torch.stack([shapes.random_rotation(g, math.radians(30)) for _ in range(b)])
    mid = src.mean(1, keepdim=True)
    src = (src - mid) @ r.transpose(1, 2) + mid
    src = src + 0.008 * (torch.rand(b, 1, 3, generator=g, dtype=torch.float64) - 0.5)
    return src, pts, nrm


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_backends_agree_pair_by_pair(shapes, method):
    src, pts, nrm = _patch_pairs(shapes, seed=3)
    index = build_target_index(pts[None].float(), target_normals=nrm[None].float())
    ids = torch.zeros(src.shape[0], dtype=torch.long)
    kw = dict(max_iterations=15, max_correspondence_distance=0.006, target_ids=ids,
              method=method, coarse_points=None)
    a = icp(src, index, backend="torch", dtype=torch.float64, **kw)
    b = icp(src, index, backend="numba", **kw)
    ang = _angle_deg(a.rotation, b.rotation)
    shift = (a.translation - b.translation).norm(dim=1)
    same = (ang < 1e-4) & (shift < 1e-7)
    # the same iterates (a pair whose matches tie to rounding may take another path)
    assert float(same.float().mean()) > 0.97
    assert float((a.iterations == b.iterations).float().mean()) > 0.97
    assert torch.allclose(a.rmse[same], b.rmse[same], rtol=1e-6, atol=1e-8)  # 10 nm
    assert torch.equal(a.converged[same], b.converged[same])
    # where they differ, neither is worse by much (the same local minima, other rounding)
    assert float((a.rmse - b.rmse).abs().max()) < 1e-3


def test_compiled_kabsch_matches_an_svd_oracle(kabsch):
    """Polar Newton with Horn's quaternion fallback against SVD Kabsch, on noisy, thin,
    planar, collinear and mirrored point sets (the torch core's test set)."""
    sn = kabsch.s.numpy()
    b = sn.shape[0]
    want = kabsch.oracle(kabsch.s).numpy()
    work = [np.empty((3, 3)), np.empty(9), np.empty(9), np.empty(9), np.empty((4, 4)),
            np.empty((4, 4))]
    got = []
    for i in range(b):
        kern._kabsch_rotation(sn[i].copy(), *work)
        got.append(work[0].copy())
    got = np.stack(got)
    assert np.allclose(np.swapaxes(got, 1, 2) @ got, np.eye(3), atol=1e-10)
    assert np.allclose(np.linalg.det(got), 1.0, atol=1e-10)
    obj = lambda r: (r * np.swapaxes(sn, 1, 2)).sum((1, 2))  # noqa: E731
    assert np.allclose(obj(got), obj(want), rtol=1e-10, atol=1e-12)
    unique = kabsch.unique.numpy()  # collinear rows are free about the axis
    assert np.allclose(got[unique], want[unique], atol=1e-9)
    clean = ((kabsch.noise == 0) & ~kabsch.reflected & kabsch.unique).numpy()
    assert np.allclose(got[clean], kabsch.rotation.numpy()[clean], atol=1e-9)
    # Horn's method alone (the fallback) is an exact maximiser too, on every row
    horn = []
    for i in range(b):
        kern._horn(sn[i].copy(), float(np.linalg.norm(sn[i])), work[0], work[4], work[5])
        horn.append(work[0].copy())
    assert np.allclose(obj(np.stack(horn)), obj(want), rtol=1e-10, atol=1e-12)


def test_compiled_plane_solve_matches_numpy():
    g = np.random.default_rng(4)
    for _ in range(50):
        j = g.normal(size=(6, 30))
        a = j @ j.T
        b = g.normal(size=6)
        d = np.empty(6)
        assert kern._solve6(a.copy(), b.copy(), d)
        assert np.allclose(d, np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
    assert not kern._solve6(-np.eye(6), np.ones(6), d)  # not positive definite: LU fallback


def test_kernel_constants_equal_the_torch_cores():
    index_mod = importlib.import_module("hgrasp_torch.perception.icp_index")
    fit_mod = importlib.import_module("hgrasp_torch.perception.icp_fit")
    homes = {"_G": (index_mod, "_G"), "_G0": (index_mod, "_G0"),
             "_ACCEL_COS": (icp_mod, "_ACCEL_COS"), "_SETTLE": (icp_mod, "_SETTLE"),
             "_REFINE_STEPS": (index_mod, "REFINE_STEPS"),
             "_MARGIN_EPS": (icp_mod, "_MARGIN_EPS"), "_POLAR_DET": (fit_mod, "_POLAR_DET"),
             "_POLAR_MAX_IT": (fit_mod, "_POLAR_MAX_IT"), "_POLAR_TOL": (fit_mod, "_POLAR_TOL")}
    for name, (mod, torch_name) in homes.items():
        assert getattr(kern, name) == getattr(mod, torch_name), name
    assert kern._NN_STEPS == 4 * index_mod.REFINE_STEPS  # as nearest_neighbors
    # the per-pair index's graph has the full index's neighbour counts
    backend_mod = importlib.import_module("hgrasp_torch.perception.icp_backend")
    assert (backend_mod._K, backend_mod._K_NEAR) == (index_mod._K_GRAPH, index_mod._K_NEAR)


def _two_type_db(shapes):
    """Pinches of two grasp types between random surface points of the bumpy object."""
    pts, nrm = shapes.blob(2500)
    db = ContactDatabase(radius=0.01, merge_tolerance=0.0)
    pose = torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    for k in range(16):
        c = pts[torch.randint(2500, (2,), generator=g)]
        db.add(GraspType.PRECISION if k % 2 else GraspType.POWER, pts,
               {"thumb": c[:1], "index": c[1:]}, object_pose=pose, object_normals=nrm)
    return pts, nrm, db


def test_algorithm_1_candidates_agree_across_backends(shapes):
    pts, nrm, db = _two_type_db(shapes)
    g = torch.Generator().manual_seed(2)
    keep = torch.randperm(2500, generator=g)[:900]  # a sparser sampling than the patches'
    cloud = pts[keep] @ shapes.yaw_matrix(0.4).T + torch.tensor([0.01, -0.02, 0.0],
                                                                dtype=torch.float64)
    normals = nrm[keep] @ shapes.yaw_matrix(0.4).T
    kw = dict(normals=normals, yaw_hypotheses=4)
    types = [GraspType.POWER, GraspType.PRECISION]
    a = find_candidates_by_type(cloud, db, 12, types,
                                generator=torch.Generator().manual_seed(1), backend="torch", **kw)
    b = find_candidates_by_type(cloud, db, 12, types,
                                generator=torch.Generator().manual_seed(1), backend="numba", **kw)
    for g in types:
        ca, cb = a[g], b[g]
        assert len(ca) > 0
        same = ca.patch_index == cb.patch_index
        assert float(same.float().mean()) >= 0.9  # near-ties may pick another patch
        assert torch.equal(ca.region_masks[same], cb.region_masks[same])
        assert torch.allclose(ca.contexts[same], cb.contexts[same], atol=1e-12)
        assert torch.allclose(ca.residuals[same], cb.residuals[same], rtol=1e-3, atol=1e-7)
        # a different pick is one of nearly equal score
        assert float((ca.residuals - cb.residuals).abs().max()) < 5e-4


def test_backend_is_validated(shapes):
    src = torch.randn(2, 20, 3, dtype=torch.float64)
    with pytest.raises(InputError, match="backend"):
        icp(src, src, backend="cuda")
    pts, nrm, db = _two_type_db(shapes)
    with pytest.raises(InputError, match="backend"):
        find_candidates_by_type(pts, db, 4, backend="fortran")


def test_auto_falls_back_to_the_torch_core_when_the_kernels_cannot_load(monkeypatch):
    src = torch.randn(2, 30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    backend_mod = importlib.import_module("hgrasp_torch.perception.icp_backend")
    monkeypatch.setattr(backend_mod, "_NUMBA", [ImportError("no module named numba")])
    monkeypatch.setattr(backend_mod, "_WARNED", [])
    with pytest.warns(RuntimeWarning, match="torch core"):
        auto = icp(src, src, max_correspondence_distance=0.5)
    want = icp(src, src, max_correspondence_distance=0.5, backend="torch")
    assert torch.equal(auto.rotation, want.rotation)  # the torch core ran
    with pytest.raises(InputError, match="needs numba"):
        icp(src, src, backend="numba")


def test_compiled_region_masks_equal_the_torch_ones():
    """The finger-region kernel (box pruning, then the nearest usable moved point) against
    the torch GEMM version, on random candidates with unusable and unlabelled points."""
    cand = importlib.import_module("hgrasp_torch.perception.candidates")
    g = torch.Generator().manual_seed(7)
    pc = 0.03 * torch.randn(700, 3, generator=g, dtype=torch.float64)
    mc = 0.01 * torch.randn(9, 120, 3, generator=g, dtype=torch.float64)
    mc = mc + 0.04 * torch.randn(9, 1, 3, generator=g, dtype=torch.float64)
    labels = torch.randint(-1, 3, (9, 120), generator=g)
    usable = (labels >= 0) & (torch.rand(9, 120, generator=g) > 0.1)
    want = torch.zeros(9, 3, 700, dtype=torch.bool)
    cand._region_masks(pc, mc, usable, labels, 0.01, want)
    got = torch.zeros_like(want)
    kern.region_masks_kernel(pc.numpy(), mc.contiguous().numpy(), usable.numpy(),
                             labels.numpy(), 0.01**2, got.numpy())
    assert 100 < int(want.sum()) < 3000  # regions neither empty nor everything
    assert torch.equal(got, want)


def test_warm_up_compiles_what_a_search_needs():
    """In a fresh process, after ``warm_up()`` a default search (as the learner calls it)
    compiles nothing more: the warm-up took the same signatures."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import importlib, math, torch
        from hgrasp_torch.environment import GraspType
        from hgrasp_torch.perception import ContactDatabase, find_candidates_by_type, warm_up
        kern = importlib.import_module("hgrasp_torch.perception._icp_numba")
        assert warm_up()
        names = ("icp_kernel", "plane_score_kernel", "region_masks_kernel")
        before = {k: len(getattr(kern, k).signatures) for k in names}
        assert all(before.values()), before
        g = torch.Generator().manual_seed(0)
        v = torch.nn.functional.normalize(torch.randn(900, 3, generator=g,
                                                      dtype=torch.float64), dim=1)
        pts = v * (0.03 + 0.005 * v[:, :1])
        db = ContactDatabase(radius=0.01)
        for k in range(6):
            c = pts[torch.randint(900, (2,), generator=g)]
            db.add(list(GraspType)[k % 3], pts, {"thumb": c[:1], "index": c[1:]},
                   object_normals=v)
        find_candidates_by_type(pts.numpy(), db, 5, normals=v.numpy(), generator=g,
                                camera_position=[0.0, 0.0, 1.0])
        after = {k: len(getattr(kern, k).signatures) for k in names}
        assert after == before, (before, after)
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]


@pytest.mark.parametrize("case", ["blob", "planar", "duplicates", "few", "ragged"])
def test_pair_index_graph_is_the_exact_knn_graph(shapes, case):
    """The per-pair index's graph (a uniform grid searched in rings) against brute force,
    and its spacing and bisector terms against the full index's, on clouds that stress a
    grid: flat (one empty axis), repeated points, fewer points than neighbours, padding."""
    from hgrasp_torch.perception.icp_backend import pair_index

    g = torch.Generator().manual_seed(5)
    pts, _ = shapes.blob(300)
    tgt = torch.stack([pts, pts.flip(0) * 1.3])  # 2 x 300 x 3
    lens = torch.tensor([300, 300])
    if case == "planar":
        tgt[..., 2] = 0.0
    elif case == "duplicates":
        tgt[:, 150:] = tgt[:, :150]
    elif case == "few":
        tgt, lens = tgt[:, :12], torch.tensor([12, 12])
    elif case == "ragged":
        lens = torch.tensor([300, 37])
        tgt[1, 37:] = 0.0
    tgt = tgt + 1e-3 * torch.randn(tgt.shape, generator=g, dtype=tgt.dtype) * (case != "duplicates")
    pi = pair_index(tgt, lens)
    full = build_target_index(tgt, lens)
    a = pi.arrays
    m = tgt.shape[1]
    k = a["nbr"].shape[1] - 1
    assert k == min(16, m - 1)
    for t in range(2):
        n = int(lens[t])
        x = tgt[t, :n] - tgt[t, :n].mean(0)
        d = (x[:, None] - x[None]).square().sum(-1)
        d.fill_diagonal_(float("inf"))
        kk = min(k, n - 1)
        kth = d.sort(1).values[:, kk - 1]  # the k-th nearest distance of each point
        got = torch.from_numpy(a["nbr"][t * m : t * m + n]) - t * m
        assert bool((got[:, 0] == torch.arange(n)).all())  # self first
        gd = d.gather(1, got[:, 1 : 1 + kk])
        # the k found are k nearest ones (ties may pick either), sorted, distinct
        assert bool((gd <= kth[:, None] * (1 + 1e-12)).all())
        assert bool((gd[:, 1:] >= gd[:, :-1]).all())
        assert all(len(set(r.tolist())) == kk for r in got[:, 1 : 1 + kk])
        assert bool((got[:, 1 + kk :] == torch.arange(n)[:, None]).all())  # padded with self
    assert torch.allclose(pi.spacing, full.spacing.double(), rtol=1e-9)
    assert torch.allclose(pi.centroid, full.centroid.double(), atol=1e-15)
    # ICP through both indexes: the same minima on this target's own points
    src = tgt[:, : int(lens.min())] + 2e-3
    r_pi = icp(src, tgt, target_lengths=lens, max_correspondence_distance=0.02,
               backend="numba")
    r_full = icp(src, full, max_correspondence_distance=0.02, backend="numba")
    assert torch.allclose(r_pi.rmse, r_full.rmse, atol=1e-9)
