"""Point-cloud utilities: validation, PCA normals, voxel grid, outlier filters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hgrasp_torch.exceptions import InputError, PointCloudError, ShapeError
from hgrasp_torch.perception.cloud import (
    as_cloud,
    estimate_normals,
    knn,
    orient_normals,
    pad_clouds,
    remove_radius_outliers,
    remove_statistical_outliers,
    voxel_downsample,
)


def test_validation_raises_typed_errors_with_guidance():
    with pytest.raises(ShapeError, match="n x 3"):
        as_cloud(torch.zeros(5, 2))
    with pytest.raises(PointCloudError, match="empty"):
        as_cloud(torch.zeros(0, 3))
    with pytest.raises(PointCloudError, match="at least 10"):
        as_cloud(torch.zeros(4, 3), min_points=10)
    bad = torch.zeros(6, 3)
    bad[2, 1] = float("inf")
    with pytest.raises(PointCloudError, match="1 of 6"):
        as_cloud(bad)
    with pytest.raises(InputError):
        as_cloud(object())
    out = as_cloud(np.arange(9).reshape(3, 3))
    assert out.dtype == torch.float64 and out.shape == (3, 3)


def test_pad_clouds_round_trip():
    a, b = torch.rand(5, 3), torch.rand(2, 3)
    padded, lens = pad_clouds([a, b])
    assert padded.shape == (2, 5, 3) and lens.tolist() == [5, 2]
    assert torch.equal(padded[1, :2], b) and bool((padded[1, 2:] == 0).all())
    with pytest.raises(ShapeError, match="lengths"):
        pad_clouds(padded, lengths=[5, 6])


def test_knn_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(3000, 3, generator=g, dtype=torch.float64)
    q = torch.rand(50, 3, generator=g, dtype=torch.float64)
    d2, idx = knn(q, p, 4)
    full = ((q[:, None] - p[None]) ** 2).sum(-1)
    ref_d, ref_i = full.topk(4, largest=False)
    assert torch.equal(idx, ref_i) and torch.allclose(d2, ref_d)


def test_normals_of_a_sphere_are_radial_and_outward(shapes):
    v = shapes.blob_directions(800)
    pts = 0.03 * v + torch.tensor([0.2, -0.1, 0.05], dtype=torch.float64)
    n = estimate_normals(pts, k=12)
    assert bool(((n * v).sum(1) > 0.99).all())
    # towards a camera on the +x side: points facing it keep outward normals
    cam = torch.tensor([1.0, -0.1, 0.05], dtype=torch.float64)
    n_cam = estimate_normals(pts, k=12, camera_position=cam)
    facing = ((cam - pts) * n_cam).sum(1)
    assert bool((facing >= 0).all())
    inward = orient_normals(pts, n, outward=False)
    assert torch.allclose(inward, -n)


def test_normals_of_a_plane_and_point_order_invariance():
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(400, 2, generator=g, dtype=torch.float64)
    pts = torch.cat([xy, torch.zeros(400, 1, dtype=torch.float64)], 1)
    n = estimate_normals(pts, camera_position=[0.5, 0.5, 1.0])
    assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(400, 3),
                          atol=1e-9)
    perm = torch.randperm(400, generator=g)
    assert torch.allclose(estimate_normals(pts[perm], camera_position=[0.5, 0.5, 1.0]), n[perm])


def test_voxel_downsample_means_and_order():
    pts = torch.tensor([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.51, 0.0, 0.0],
                        [0.55, 0.04, 0.0]], dtype=torch.float64)
    out = voxel_downsample(pts, 0.1)
    assert out.shape == (2, 3)
    assert torch.allclose(out[0], torch.tensor([0.02, 0.01, 0.01], dtype=torch.float64))
    assert torch.allclose(out[1], torch.tensor([0.53, 0.02, 0.0], dtype=torch.float64))
    g = torch.Generator().manual_seed(2)
    cloud = torch.rand(1000, 3, generator=g, dtype=torch.float64)
    a = voxel_downsample(cloud, 0.1)
    b = voxel_downsample(cloud[torch.randperm(1000, generator=g)], 0.1)
    assert torch.allclose(a, b)
    with_n = voxel_downsample(cloud, 0.1, extra=torch.ones(1000, 2, dtype=torch.float64))
    assert with_n.shape == (a.shape[0], 5) and torch.allclose(with_n[:, 3:], torch.ones(1, 2,
                                                                       dtype=torch.float64))
    with pytest.raises(InputError, match="voxel_size"):
        voxel_downsample(cloud, 0.0)


def test_outlier_filters_drop_planted_outliers():
    g = torch.Generator().manual_seed(3)
    inl = torch.rand(500, 3, generator=g, dtype=torch.float64) * 0.1
    out = torch.tensor([[1.0, 1.0, 1.0], [-1.0, 0.5, 0.0], [0.5, -1.0, 2.0]], dtype=torch.float64)
    cloud = torch.cat([inl, out])
    stat = remove_statistical_outliers(cloud, k=8, std_ratio=2.0)
    assert not bool(stat.mask[500:].any()) and stat.mask[:500].float().mean() > 0.95
    rad = remove_radius_outliers(cloud, radius=0.03, min_neighbors=3)
    assert not bool(rad.mask[500:].any()) and bool(rad.mask[:500].float().mean() > 0.95)
    assert torch.equal(rad.points, cloud[rad.mask])
