"""Signed distance functions against closed forms and PyBullet's closest-point queries."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest
import torch

from hgrasp_torch.exceptions import ConfigError, PointCloudError, ShapeError
from hgrasp_torch.kinematics.sdf import BoxSDF, HalfSpaceSDF, PointCloudSDF, UnionSDF, table_sdf

DT = torch.float64
PROBE = 1e-3  # radius of the sphere probing PyBullet's distances


def _bullet_distance(cid: int, body: int, pts: np.ndarray) -> np.ndarray:
    """Signed distance from each point to ``body`` by a small sphere probe (minus its radius)."""
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=PROBE, physicsClientId=cid)
    probe = p.createMultiBody(0, shape, basePosition=[5, 5, 5], physicsClientId=cid)
    out = np.empty(len(pts))
    for i, x in enumerate(pts):
        p.resetBasePositionAndOrientation(probe, x.tolist(), [0, 0, 0, 1], physicsClientId=cid)
        cps = p.getClosestPoints(probe, body, 1.0, physicsClientId=cid)
        out[i] = min(c[8] for c in cps) + PROBE if cps else np.inf
    p.removeBody(probe, physicsClientId=cid)
    return out


def _box_body(cid: int, center, half, quat_wxyz) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
    w, x, y, z = quat_wxyz
    return p.createMultiBody(
        0, shape, basePosition=list(center), baseOrientation=[x, y, z, w], physicsClientId=cid
    )


def _random_quat(g: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.randn(4, generator=g, dtype=DT), dim=0)


def test_half_space_closed_form():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 4, 3, generator=g, dtype=DT)
    n = torch.tensor([1.0, 2.0, 2.0], dtype=DT)
    sdf = HalfSpaceSDF([0.0, 0.0, 0.5], n)
    assert torch.allclose(sdf(x), ((x - torch.tensor([0, 0, 0.5], dtype=DT)) @ n) / 3.0)
    assert torch.allclose(table_sdf(0.1)(x), x[..., 2] - 0.1)


def test_box_sdf_matches_pybullet(bullet):
    g = torch.Generator().manual_seed(1)
    center, half, quat = [0.6, 0.1, 0.05], [0.03, 0.05, 0.04], _random_quat(g)
    body = _box_body(bullet, center, half, quat.tolist())
    sdf = BoxSDF([center], [half], quat[None])
    x = torch.tensor(center, dtype=DT) + 0.12 * (2 * torch.rand(150, 3, generator=g, dtype=DT) - 1)
    ours = sdf(x).numpy()
    ref = _bullet_distance(bullet, body, x.numpy())
    out = ours > 2 * PROBE
    assert out.sum() > 100
    # Bullet's GJK stops early for separated shapes: its distances run up to about 0.7 mm
    # long at 5-10 cm (measured, also for an axis-aligned box); penetration depths are exact
    assert np.abs(ours[out] - ref[out]).max() < 1e-3
    assert np.median(np.abs(ours[out] - ref[out])) < 5e-4
    inside = ours < -2 * PROBE
    assert inside.sum() >= 3
    assert np.all(ref[inside] < 0) and np.abs(ours[inside] - ref[inside]).max() < 1e-6


def test_box_union_and_gradients():
    g = torch.Generator().manual_seed(2)
    boxes = BoxSDF(
        torch.rand(3, 3, generator=g, dtype=DT),
        0.05 + 0.05 * torch.rand(3, 3, generator=g, dtype=DT),
        torch.stack([_random_quat(g) for _ in range(3)]),
    )
    x = torch.rand(7, 5, 3, generator=g, dtype=DT) * 1.2 - 0.1
    per = boxes.per_box(x)
    assert per.shape == (7, 5, 3)
    assert torch.allclose(boxes(x), per.amin(-1))
    union = UnionSDF(table_sdf(), boxes)
    assert torch.allclose(union(x), torch.minimum(x[..., 2], per.amin(-1)))
    # from the Observation.obstacles layout
    rows = torch.cat([boxes.centers, boxes.half_extents, boxes.quaternions], -1)
    assert torch.allclose(BoxSDF.from_obstacles(rows)(x), boxes(x))
    xg = x.reshape(-1, 3)[:8].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(boxes, (xg,), eps=1e-7, atol=1e-6)


def _box_cloud(center, half, n_per_face: int):
    """Points and outward normals sampled on an axis-aligned box's faces (a full view)."""
    pts, nrm = [], []
    g = torch.Generator().manual_seed(3)
    for axis in range(3):
        for sgn in (-1.0, 1.0):
            u = (2 * torch.rand(n_per_face, 3, generator=g, dtype=DT) - 1) * torch.tensor(
                half, dtype=DT
            )
            u[:, axis] = sgn * half[axis]
            n = torch.zeros(n_per_face, 3, dtype=DT)
            n[:, axis] = sgn
            pts.append(u + torch.tensor(center, dtype=DT))
            nrm.append(n)
    return torch.cat(pts), torch.cat(nrm)


def _cylinder_cloud(center, radius, height, n: int):
    g = torch.Generator().manual_seed(4)
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=DT)
    z = (torch.rand(n, generator=g, dtype=DT) - 0.5) * height
    side = torch.stack([radius * torch.cos(phi), radius * torch.sin(phi), z], -1)
    side_n = torch.stack([torch.cos(phi), torch.sin(phi), 0 * z], -1)
    m = n // 3
    r = radius * torch.sqrt(torch.rand(m, generator=g, dtype=DT))
    a = 2 * math.pi * torch.rand(m, generator=g, dtype=DT)
    caps, caps_n = [], []
    for sgn in (-1.0, 1.0):
        caps.append(
            torch.stack(
                [r * torch.cos(a), r * torch.sin(a), torch.full_like(r, sgn * height / 2)], -1
            )
        )
        caps_n.append(torch.tensor([0.0, 0.0, sgn], dtype=DT).expand(m, 3))
    pts = torch.cat([side, *caps]) + torch.tensor(center, dtype=DT)
    return pts, torch.cat([side_n, *caps_n])


@pytest.mark.parametrize("shape", ["box", "cylinder"])
@pytest.mark.parametrize("k", [1, 8])
def test_point_cloud_sign_agrees_with_pybullet(bullet, shape, k):
    center = [0.6, 0.0, 0.06]
    if shape == "box":
        half = [0.03, 0.02, 0.05]
        body = _box_body(bullet, center, half, [1.0, 0.0, 0.0, 0.0])
        pts, nrm = _box_cloud(center, half, 400)
    else:
        col = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=0.03, height=0.1, physicsClientId=bullet
        )
        body = p.createMultiBody(0, col, basePosition=center, physicsClientId=bullet)
        pts, nrm = _cylinder_cloud(center, 0.03, 0.1, 2400)
    sdf = PointCloudSDF(pts, nrm, k=k)
    g = torch.Generator().manual_seed(5)
    x = torch.tensor(center, dtype=DT) + 0.08 * (2 * torch.rand(300, 3, generator=g, dtype=DT) - 1)
    ours = sdf(x).numpy()
    ref = _bullet_distance(bullet, body, x.numpy())
    clear = np.abs(ref) > 5e-3  # away from the surface, where sampling decides
    assert clear.sum() > 200 and (ref[clear] < 0).sum() >= 5
    agree = np.sign(ours[clear]) == np.sign(ref[clear])
    assert agree.mean() >= 0.99
    if k == 1:  # the nearest-point distance is within the sampling error (+ Bullet's 1 mm)
        outside = ref > 5e-3
        assert np.abs(np.abs(ours[outside]) - ref[outside]).max() < 6e-3


def test_point_cloud_far_shortcut_is_a_lower_bound_with_the_right_sign():
    pts, nrm = _box_cloud([0.0, 0.0, 0.0], [0.05, 0.05, 0.05], 200)
    exact = PointCloudSDF(pts, nrm)
    fast = PointCloudSDF(pts, nrm, far=0.02)
    g = torch.Generator().manual_seed(6)
    x = 0.3 * (2 * torch.rand(400, 3, generator=g, dtype=DT) - 1)
    a, b = exact(x), fast(x)
    near = fast.box_distance(x) <= 0.02
    assert torch.equal(a[near], b[near])
    assert bool((b[~near] <= a[~near] + 1e-12).all() and (b[~near] > 0.02).all())


def test_point_cloud_bad_inputs():
    with pytest.raises(PointCloudError, match="empty"):
        PointCloudSDF(torch.zeros(0, 3), torch.zeros(0, 3))
    with pytest.raises(ShapeError):
        PointCloudSDF(torch.zeros(5, 3), torch.zeros(4, 3))
    with pytest.raises(PointCloudError, match="NaN"):
        PointCloudSDF(torch.full((5, 3), float("nan")), torch.ones(5, 3))
    with pytest.raises(ConfigError):
        PointCloudSDF(torch.zeros(5, 3), torch.ones(5, 3), k=6)
    with pytest.raises(ConfigError):
        BoxSDF([[0.0, 0.0, 0.0]], [[0.1, -0.1, 0.1]])
    with pytest.raises(ShapeError):
        table_sdf()(torch.zeros(4, 2))


@pytest.mark.parametrize("k", [1, 6])
def test_point_cloud_kdtree_equals_dense_search_and_is_differentiable(k):
    pts, nrm = _cylinder_cloud([0.0, 0.0, 0.0], 0.03, 0.1, 600)
    g = torch.Generator().manual_seed(7)
    x = 0.1 * (2 * torch.rand(500, 3, generator=g, dtype=DT) - 1)
    tree = PointCloudSDF(pts, nrm, k=k)
    dense = PointCloudSDF(pts, nrm, k=k, use_kdtree=False, chunk=77)
    assert torch.allclose(tree(x), dense(x), atol=1e-12)
    xg = x[:6].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(tree, (xg,), eps=1e-7, atol=1e-5)
