"""Batched ICP: recovery of known transforms, batch = loop, ragged = singles, errors.

Every test runs on both backends (the torch core and the compiled kernels): the module's
``icp`` is rebound per backend by the autouse fixture below.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch

from hgrasp_torch.exceptions import InputError, PointCloudError, ShapeError
from hgrasp_torch.perception.icp import ICPResult
from hgrasp_torch.perception.icp import icp as _icp
from hgrasp_torch.perception.icp_fit import transform_points
from hgrasp_torch.perception.icp_index import build_target_index

icp = _icp  # rebound per backend by the fixture below


@pytest.fixture(autouse=True, params=["torch", "numba"])
def backend(request, monkeypatch):
    """Runs each test with ``icp`` on one backend."""
    monkeypatch.setitem(globals(), "icp", functools.partial(_icp, backend=request.param))
    return request.param


def _angle_deg(r_est: torch.Tensor, r_true: torch.Tensor) -> torch.Tensor:
    tr = (r_est.transpose(-1, -2) @ r_true).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1, 1)))


def _dense_reference(src, tgt, iters, tol, gate):
    """Straightforward dense ICP with the same stopping rule (an independent oracle)."""
    b = src.shape[0]
    r = torch.eye(3, dtype=src.dtype).repeat(b, 1, 1)
    t = torch.zeros(b, 3, dtype=src.dtype)
    g2 = gate**2

    def corr(r, t):
        y = src @ r.transpose(1, 2) + t[:, None]
        d, ix = torch.cdist(y, tgt).min(2)
        p = torch.gather(tgt, 1, ix[..., None].expand(-1, -1, 3))
        w = (d**2 <= g2).to(src.dtype)
        cnt = w.sum(1)
        return p, w, ((d**2 * w).sum(1) / cnt.clamp_min(1)).sqrt(), cnt / src.shape[1]

    p, w, rmse, fit = corr(r, t)
    done = torch.zeros(b, dtype=torch.bool)
    for _ in range(iters):
        ws = w.sum(1)
        mx = (src * w[..., None]).sum(1) / ws[:, None]
        mp = (p * w[..., None]).sum(1) / ws[:, None]
        s = ((src - mx[:, None]) * w[..., None]).transpose(1, 2) @ (p - mp[:, None])
        u, _, vh = torch.linalg.svd(s)
        v = vh.transpose(1, 2)
        d = torch.linalg.det(v @ u.transpose(1, 2))
        v = torch.cat([v[..., :2], v[..., 2:] * torch.where(d < 0, -1.0, 1.0)[:, None, None]], -1)
        rn = v @ u.transpose(1, 2)
        tn = mp - (rn @ mx[..., None])[..., 0]
        r = torch.where(done[:, None, None], r, rn)
        t = torch.where(done[:, None], t, tn)
        p2, w2, r2, f2 = corr(r, t)
        crit = ((r2 - rmse).abs() < tol) & ((f2 - fit).abs() < tol)
        p = torch.where(done[:, None, None], p, p2)
        w = torch.where(done[:, None], w, w2)
        rmse = torch.where(done, rmse, r2)
        fit = torch.where(done, fit, f2)
        done = done | crit
        if bool(done.all()):
            break
    return r, t, rmse, fit


def test_recovers_random_rigid_transforms(shapes):
    src, tgt, r_true, t_true = shapes.pairs(24, seed=0)
    res = icp(src, tgt, max_iterations=50, max_correspondence_distance=0.02)
    assert isinstance(res, ICPResult)
    assert res.rotation.shape == (24, 3, 3) and res.translation.shape == (24, 3)
    assert res.rmse.shape == (24,) and res.converged.dtype == torch.bool
    ang = _angle_deg(res.rotation, r_true)
    terr = (res.translation - t_true).norm(dim=1)
    # the source is a subset of the target: the true transform is the global optimum
    assert (ang < 1.0).float().mean() >= 0.9, ang
    assert (terr < 1e-3).float().mean() >= 0.9, terr
    exact = (ang < 0.05) & (terr < 1e-4)
    assert exact.float().mean() >= 0.8
    assert bool((res.rmse[exact] < 1e-4).all())
    assert bool(res.converged[exact].all())
    det = torch.linalg.det(res.rotation)
    assert torch.allclose(det, torch.ones_like(det), atol=1e-5)


def test_residuals_match_an_independent_dense_implementation(shapes):
    src, tgt, _, _ = shapes.pairs(16, seed=1, max_angle=15.0)
    ours = icp(src, tgt, max_iterations=30, tolerance=1e-7, max_correspondence_distance=0.01,
               acceleration=1.0)
    r_ref, t_ref, rmse_ref, _ = _dense_reference(src, tgt, 30, 1e-7, 0.01)
    # exact re-measure of ours at its final transform
    moved = transform_points(src, ours.rotation, ours.translation)
    d = torch.cdist(moved, tgt).min(2).values
    inl = d <= 0.01
    rmse_exact = ((d.square() * inl).sum(1) / inl.sum(1)).sqrt()
    assert torch.allclose(ours.rmse, rmse_exact, atol=2e-5)
    # plain ICP: ours ends at the same optimum as the dense reference on (nearly) every pair
    close = (ours.rmse - rmse_ref).abs() < 1e-4
    assert close.float().mean() >= 0.85
    # over-relaxed (default): no worse on average
    fast = icp(src, tgt, max_iterations=30, tolerance=1e-7, max_correspondence_distance=0.01)
    assert float(fast.rmse.mean()) <= float(rmse_ref.mean()) + 1e-5


def test_batch_equals_loop(shapes):
    src, tgt, _, _ = shapes.pairs(6, seed=2)
    batch = icp(src, tgt, max_correspondence_distance=0.02, dtype=torch.float64)
    for i in range(6):
        one = icp(src[i : i + 1], tgt[i : i + 1], max_correspondence_distance=0.02,
                  dtype=torch.float64)
        assert torch.allclose(one.rotation[0], batch.rotation[i], atol=1e-9)
        assert torch.allclose(one.translation[0], batch.translation[i], atol=1e-9)
        assert torch.allclose(one.rmse[0], batch.rmse[i], atol=1e-9)
        assert bool(one.converged[0] == batch.converged[i])
        assert int(one.iterations[0]) == int(batch.iterations[i])


def test_ragged_batches_equal_unpadded_singles(shapes):
    g = torch.Generator().manual_seed(3)
    src, tgt, _, _ = shapes.pairs(4, seed=3)
    n_src = [220, 150, 90, 200]
    n_tgt = [300, 260, 210, 180]
    srcs = [src[i, torch.randperm(220, generator=g)[: n_src[i]]] for i in range(4)]
    tgts = [tgt[i, : n_tgt[i]] for i in range(4)]
    # padded with garbage beyond the lengths: must be ignored
    sp = torch.full((4, 220, 3), 5.0, dtype=torch.float64)
    tp = torch.full((4, 300, 3), -5.0, dtype=torch.float64)
    for i in range(4):
        sp[i, : n_src[i]] = srcs[i]
        tp[i, : n_tgt[i]] = tgts[i]
    kw = dict(max_correspondence_distance=0.02, dtype=torch.float64)
    padded = icp(sp, tp, source_lengths=n_src, target_lengths=n_tgt, **kw)
    as_list = icp(srcs, tgts, **kw)
    for i in range(4):
        one = icp(srcs[i][None], tgts[i][None], **kw)
        for res in (padded, as_list):
            assert torch.allclose(res.rotation[i], one.rotation[0], atol=1e-8)
            assert torch.allclose(res.translation[i], one.translation[0], atol=1e-8)
            assert torch.allclose(res.rmse[i], one.rmse[0], atol=1e-8)
            assert torch.allclose(res.fitness[i], one.fitness[0], atol=1e-12)


def test_shared_targets_equal_repeated_targets(shapes):
    src, tgt, _, _ = shapes.pairs(3, seed=4)
    ids = torch.tensor([0, 1, 2, 0, 1, 2])
    s6 = torch.cat([src, src.flip(1)])
    shared = icp(s6, build_target_index(tgt), target_ids=ids, max_correspondence_distance=0.02,
                 dtype=torch.float64)
    repeated = icp(s6, build_target_index(tgt[ids]), max_correspondence_distance=0.02,
                   dtype=torch.float64)
    assert torch.allclose(shared.rotation, repeated.rotation, atol=1e-9)
    assert torch.allclose(shared.rmse, repeated.rmse, atol=1e-9)


def test_independent_targets_converge_as_a_shared_index_does(shapes, backend):
    """Raw targets of one pair each take the compiled backend's per-pair index (graph and a
    uniform grid, no lookup grids): other iterates, the same minima. Against the full index
    and the dense oracle, on 60 pairs of which a few start outside the basin."""
    src, tgt, r_true, _ = shapes.pairs(60, seed=12, max_angle=25.0)
    full = icp(src, build_target_index(tgt), max_correspondence_distance=0.02,
               dtype=torch.float64)
    raw = icp(src, tgt, max_correspondence_distance=0.02, dtype=torch.float64)
    ok_full = _angle_deg(full.rotation, r_true) < 0.05
    ok_raw = _angle_deg(raw.rotation, r_true) < 0.05
    assert float(ok_raw.float().mean()) >= 0.9
    assert int((ok_full ^ ok_raw).sum()) <= 3  # the same basins, but for near-ties
    both = ok_full & ok_raw
    assert torch.allclose(full.rmse[both], raw.rmse[both], atol=1e-7)
    assert bool(raw.converged[ok_raw].all())
    # the reported residuals are the exact ones at the returned transforms (converged pairs:
    # the stopping rule counts only on checked matches); the torch core's graph descent
    # may keep a match beside the nearest one (a few micrometres of residual)
    moved = transform_points(src, raw.rotation, raw.translation)
    d2 = (moved[:, :, None, :] - tgt[:, None, :, :]).square().sum(-1).min(2).values
    inl = d2 <= 0.02**2
    exact = ((d2 * inl).sum(1) / inl.sum(1)).sqrt()
    conv = raw.converged
    assert float(conv.float().mean()) >= 0.9
    tol = 1e-12 if backend == "numba" else 5e-5
    assert float((raw.rmse[conv] - exact[conv]).abs().max()) < tol


def test_result_does_not_depend_on_point_order(shapes):
    src, tgt, _, _ = shapes.pairs(4, seed=5)
    g = torch.Generator().manual_seed(0)
    a = icp(src, tgt, max_correspondence_distance=0.02, dtype=torch.float64)
    b = icp(src[:, torch.randperm(src.shape[1], generator=g)],
            tgt[:, torch.randperm(tgt.shape[1], generator=g)],
            max_correspondence_distance=0.02, dtype=torch.float64)
    assert torch.allclose(a.rotation, b.rotation, atol=1e-6)
    assert torch.allclose(a.rmse, b.rmse, atol=1e-6)


def test_gate_rejects_outliers(shapes):
    src, tgt, r_true, t_true = shapes.pairs(4, seed=6, max_angle=10.0)
    far = torch.full((4, 40, 3), 0.5, dtype=torch.float64)  # 40 outliers 0.5 m away
    res = icp(torch.cat([src, far], 1), tgt, max_correspondence_distance=0.01)
    assert torch.allclose(res.fitness, torch.full((4,), 220 / 260, dtype=torch.float64),
                          atol=1e-6)
    assert bool((_angle_deg(res.rotation, r_true) < 1.0).all())
    assert bool(((res.translation - t_true).norm(dim=1) < 1e-3).all())


def test_init_transform_is_used(shapes):
    src, tgt, r_true, t_true = shapes.pairs(2, seed=7, max_angle=5.0)
    # start exactly at the answer: nothing to do, zero residual after one fit
    res = icp(src, tgt, init_rotation=r_true, init_translation=t_true,
              max_correspondence_distance=0.01)
    assert bool((res.rmse < 1e-6).all())
    assert bool((_angle_deg(res.rotation, r_true) < 0.05).all())


def test_float32_inputs_give_float32_results(shapes):
    src, tgt, r_true, _ = shapes.pairs(3, seed=8)
    res = icp(src.float(), tgt.float(), max_correspondence_distance=0.02)
    assert res.rotation.dtype == torch.float32 and res.rmse.dtype == torch.float32
    assert (_angle_deg(res.rotation.double(), r_true) < 1.0).float().mean() >= 2 / 3


def test_bad_inputs_raise_typed_errors(shapes):
    src, tgt, _, _ = shapes.pairs(2, seed=9)
    with pytest.raises(ShapeError, match="B x n x 3"):
        icp(src[0], tgt)
    with pytest.raises(ShapeError, match="targets"):
        icp(src, tgt[:1])
    nan = src.clone()
    nan[0, 3, 1] = float("nan")
    with pytest.raises(PointCloudError, match="finite"):
        icp(nan, tgt)
    with pytest.raises(PointCloudError, match="at least 3"):
        icp(src[:, :2], tgt)
    with pytest.raises(PointCloudError, match="at least 3"):
        icp(src, tgt, target_lengths=[300, 2])
    with pytest.raises(PointCloudError):
        icp([torch.zeros(0, 3)], [tgt[0]])
    with pytest.raises(InputError, match="max_iterations"):
        icp(src, tgt, max_iterations=0)
    with pytest.raises(InputError, match="max_correspondence_distance"):
        icp(src, tgt, max_correspondence_distance=-1.0)
    with pytest.raises(InputError, match="target_ids"):
        icp(src, tgt, target_ids=[0, 5])
    with pytest.raises(PointCloudError, match="initial transform"):
        icp(src, tgt, init_translation=torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(PointCloudError, match="initial transform"):
        icp(src, tgt, init_rotation=torch.full((3, 3), float("inf")), coarse_points=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_gpu_and_matches_cpu(shapes, backend):
    if backend == "numba":
        pytest.skip("the numba backend is CPU only (the GPU runs the torch core)")
    src, tgt, _, _ = shapes.pairs(4, seed=10)
    cpu = icp(src, tgt, max_correspondence_distance=0.02, dtype=torch.float64)
    gpu = icp(src.cuda(), tgt.cuda(), max_correspondence_distance=0.02, dtype=torch.float64)
    assert gpu.rotation.device.type == "cuda"
    assert torch.allclose(gpu.rotation.cpu(), cpu.rotation, atol=1e-6)


def test_point_to_plane_recovers_transforms_between_different_samplings(shapes):
    g = torch.Generator().manual_seed(11)
    srcs, tgts, nrms, rs, ts = [], [], [], [], []
    for _ in range(6):
        # two independent samplings of the object: point-to-point has a noise floor,
        # point-to-plane does not
        def sample(n):
            v = torch.nn.functional.normalize(torch.randn(n, 3, generator=g,
                                                          dtype=torch.float64), dim=1)
            p = (v * shapes.blob_radius(v)[:, None]).requires_grad_(True)
            f = p.norm(dim=1) - shapes.blob_radius(p / p.norm(dim=1, keepdim=True))
            (gr,) = torch.autograd.grad(f.sum(), p)
            return p.detach(), torch.nn.functional.normalize(gr, dim=1)
        tp, tn = sample(600)
        sp, _ = sample(250)
        r = shapes.random_rotation(g, math.radians(10.0))
        t = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.006
        srcs.append((sp - t) @ r)
        tgts.append(tp)
        nrms.append(tn)
        rs.append(r)
        ts.append(t)
    src, tgt = torch.stack(srcs), torch.stack(tgts)
    index = build_target_index(tgt, target_normals=torch.stack(nrms))
    plane = icp(src, index, max_iterations=40, max_correspondence_distance=0.01,
                method="point_to_plane", dtype=torch.float64)
    point = icp(src, index, max_iterations=40, max_correspondence_distance=0.01,
                dtype=torch.float64)
    r_true, t_true = torch.stack(rs), torch.stack(ts)
    ang_plane = _angle_deg(plane.rotation, r_true)
    assert bool((ang_plane < 1.0).all()), ang_plane
    assert bool(((plane.translation - t_true).norm(dim=1) < 1e-3).all())
    # and it is closer to the truth than point-to-point on these clouds
    assert float(ang_plane.mean()) < float(_angle_deg(point.rotation, r_true).mean())
    with pytest.raises(InputError, match="normals"):
        icp(src, tgt, method="point_to_plane")


def test_coarse_to_fine_recovers_the_transforms_of_full_icp(shapes):
    # inside the basin of convergence both must land on the same optimum (1 mm, 1 degree)
    src, tgt, r_true, t_true = shapes.pairs(16, seed=11, max_angle=15.0)
    kw = dict(max_iterations=50, max_correspondence_distance=0.02)
    full = icp(src, tgt, coarse_points=0, **kw)
    c2f = icp(src, tgt, coarse_points=96, **kw)
    ang = _angle_deg(c2f.rotation, full.rotation)
    dt = (c2f.translation - full.translation).norm(dim=1)
    assert (ang < 1.0).float().mean() >= 15 / 16, ang
    assert (dt < 1e-3).float().mean() >= 15 / 16, dt
    assert (_angle_deg(c2f.rotation, r_true) < 1.0).float().mean() >= 15 / 16
    # the residual is that of all points at the final transform, not of the subsample
    moved = transform_points(src, c2f.rotation, c2f.translation)
    d = torch.cdist(moved, tgt).min(2).values
    inl = d <= 0.02
    assert torch.allclose(c2f.rmse, ((d.square() * inl).sum(1) / inl.sum(1)).sqrt(), atol=2e-5)
    assert torch.allclose(c2f.fitness, inl.double().mean(1), atol=1e-9)
    assert bool((c2f.iterations <= 50).all()) and bool((c2f.iterations >= 2).all())
    # the iteration cap counts both stages
    capped = icp(src, tgt, max_iterations=6, max_correspondence_distance=0.02, tolerance=0.0,
                 coarse_points=96)
    assert bool((capped.iterations == 6).all()) and not bool(capped.converged.any())


def test_coarse_to_fine_batch_equals_loop_and_ignores_point_order(shapes):
    src, tgt, _, _ = shapes.pairs(5, seed=12)
    lens = [220, 60, 200, 150, 220]  # one source below coarse_points: all points throughout
    kw = dict(max_correspondence_distance=0.02, dtype=torch.float64, coarse_points=96)
    batch = icp(src, tgt, source_lengths=lens, **kw)
    for i in range(5):
        one = icp(src[i : i + 1, : lens[i]], tgt[i : i + 1], **kw)
        assert torch.allclose(one.rotation[0], batch.rotation[i], atol=1e-9)
        assert torch.allclose(one.translation[0], batch.translation[i], atol=1e-9)
        assert torch.allclose(one.rmse[0], batch.rmse[i], atol=1e-9)
        assert int(one.iterations[0]) == int(batch.iterations[i])
    assert torch.equal(
        icp(src[1:2, :60], tgt[1:2], **kw).rotation,
        icp(src[1:2, :60], tgt[1:2], **{**kw, "coarse_points": 0}).rotation,
    )
    g = torch.Generator().manual_seed(1)
    perm = icp(src[:, torch.randperm(220, generator=g)], tgt, **kw)
    full = icp(src, tgt, **kw)
    assert torch.allclose(perm.rotation, full.rotation, atol=1e-6)
    assert torch.allclose(perm.rmse, full.rmse, atol=1e-6)


def test_coarse_points_is_validated(shapes):
    src, tgt, _, _ = shapes.pairs(2, seed=13)
    for bad in (-1, 2, 1.5):
        with pytest.raises(InputError, match="coarse_points"):
            icp(src, tgt, coarse_points=bad)
    with pytest.raises(InputError, match="tolerance"):
        icp(src, tgt, tolerance=-1.0, coarse_points=96)
    with pytest.raises(ShapeError, match="targets"):
        icp(src, tgt[:1], coarse_points=96)
