"""Synthetic object clouds shared by the perception tests (exposed as the ``shapes`` fixture)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from torch import Tensor


def blob_directions(n: int) -> Tensor:
    """``n x 3`` near-uniform unit directions (Fibonacci sphere), float64."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    return torch.stack([phi.sin() * theta.cos(), phi.sin() * theta.sin(), phi.cos()], 1)


def blob_radius(v: Tensor) -> Tensor:
    """Radius of an asymmetric bumpy object (about 2-3 cm) in unit direction ``v``.

    Egg-shaped along x and bumped so that no rotation maps a region onto another one.
    """
    x, y, z = v.unbind(-1)
    return 0.025 * (1 + 0.2 * torch.sin(2.0 * x + 0.5) * torch.cos(1.5 * y) + 0.12 * z**3
                    + 0.15 * x + 0.1 * torch.sin(3.0 * y + 1.0) * x)


def blob(n: int = 2000, base_z: float = 0.03) -> tuple[Tensor, Tensor]:
    """Surface points and outward normals of the bumpy object, centred at (0, 0, base_z).

    Normals are numerical (gradient of |p| - r(p/|p|)).
    """
    v = blob_directions(n)
    p = v * blob_radius(v)[:, None]
    p.requires_grad_(True)
    f = p.norm(dim=1) - blob_radius(p / p.norm(dim=1, keepdim=True))
    (g,) = torch.autograd.grad(f.sum(), p)
    nrm = torch.nn.functional.normalize(g, dim=1)
    pts = p.detach() + torch.tensor([0.0, 0.0, base_z], dtype=torch.float64)
    return pts, nrm


def yaw_matrix(psi: float) -> Tensor:
    c, s = math.cos(psi), math.sin(psi)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def random_rotation(generator: torch.Generator, max_angle: float | None = None) -> Tensor:
    """A random rotation (uniform, or about a random axis by at most ``max_angle``)."""
    if max_angle is None:
        q = torch.randn(4, generator=generator, dtype=torch.float64)
        q = q / q.norm()
        w, x, y, z = q.tolist()
        return torch.tensor(
            [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
             [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
             [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]],
            dtype=torch.float64)
    ax = torch.randn(3, generator=generator, dtype=torch.float64)
    ax = ax / ax.norm()
    ang = float(torch.rand(1, generator=generator)) * max_angle
    k = torch.tensor([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]],
                     dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(ang) * k + (1 - math.cos(ang)) * k @ k


def oracle_kabsch(s: Tensor) -> Tensor:
    """Kabsch by SVD (independent of the module): argmax_R trace(R S), det R = +1."""
    u, _, vh = torch.linalg.svd(s)
    d = torch.sign(torch.linalg.det(vh.transpose(1, 2) @ u.transpose(1, 2)))
    e = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], 1))
    return vh.transpose(1, 2) @ e @ u.transpose(1, 2)


def random_rotations(g: torch.Generator, b: int) -> Tensor:
    """``b`` uniformly random rotations, float64."""
    q = torch.nn.functional.normalize(torch.randn(b, 4, generator=g, dtype=torch.float64), dim=1)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], 1).reshape(b, 3, 3)


def icp_pairs(b: int, seed: int, max_angle: float = 25.0, n_src: int = 220
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Targets: the whole bumpy object (300 points, a different sampling each pair, centred);
    sources: random subsets of them, moved by a known rigid transform.

    Returns source (b x n x 3), target (b x 300 x 3), true R, t with R @ src + t = target.
    """
    g = torch.Generator().manual_seed(seed)
    tgts, srcs, rs, ts = [], [], [], []
    for _ in range(b):
        v = torch.randn(300, 3, generator=g, dtype=torch.float64)
        v = v / v.norm(dim=1, keepdim=True)
        near = v * blob_radius(v)[:, None]
        near = near - near.mean(0)
        r = random_rotation(g, math.radians(max_angle))
        t = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 0.01
        sub = near[torch.randperm(300, generator=g)[:n_src]]
        srcs.append((sub - t) @ r)  # R^T (y - t): so R x + t = y
        tgts.append(near)
        rs.append(r)
        ts.append(t)
    return torch.stack(srcs), torch.stack(tgts), torch.stack(rs), torch.stack(ts)


def kabsch_cases() -> SimpleNamespace:
    """400 cross-covariances ``S`` of 16-point sets for the Kabsch tests, with the truth.

    Rows 0-99 blobs, 100-199 thin patches (det ratio ~1e-3), 200-249 exactly planar,
    250-279 collinear (``unique`` is False: R is free about the axis), 280-339 mirror images
    (the best orthogonal map is improper); every second row has noise 0.05.
    """
    g = torch.Generator().manual_seed(11)
    b, n = 400, 16
    x = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    scale = torch.ones(b, 3, dtype=torch.float64)
    scale[100:200, 2] = 0.01
    scale[200:250, 2] = 0.0
    scale[250:280, 1:] = 0.0
    x = x * scale[:, None, :]
    rot = random_rotations(g, b)
    refl = torch.ones(b, dtype=torch.float64)
    refl[280:340] = -1.0
    m = rot * refl[:, None, None]
    noise = torch.zeros(b, dtype=torch.float64)
    noise[::2] = 0.05
    p = x @ m.transpose(1, 2) + noise[:, None, None] * torch.randn(
        b, n, 3, generator=g, dtype=torch.float64)
    xc, pc = x - x.mean(1, keepdim=True), p - p.mean(1, keepdim=True)
    unique = torch.ones(b, dtype=torch.bool)
    unique[250:280] = False
    return SimpleNamespace(s=xc.transpose(1, 2) @ pc, rotation=rot, reflected=refl < 0,
                           noise=noise, unique=unique, oracle=oracle_kabsch)


@pytest.fixture
def kabsch() -> SimpleNamespace:
    """:func:`kabsch_cases` (with the SVD oracle as ``oracle``)."""
    return kabsch_cases()


@pytest.fixture
def shapes() -> SimpleNamespace:
    """The helpers above: ``blob``, ``blob_directions``, ``yaw_matrix``, ``random_rotation``,
    ``pairs`` (:func:`icp_pairs`)."""
    return SimpleNamespace(
        blob=blob, blob_radius=blob_radius, blob_directions=blob_directions, yaw_matrix=yaw_matrix,
        random_rotation=random_rotation, pairs=icp_pairs,
    )


@pytest.fixture(autouse=True)
def _one_thread():
    """Perception tests run many small tensor ops: on a shared 2-core machine two intra-op
    threads made them about 5x slower (OpenMP synchronisation), so use one and restore."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
