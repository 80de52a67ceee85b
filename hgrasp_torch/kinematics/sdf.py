"""Signed distance functions for the collision cost: batched and differentiable.

Every SDF maps ``... x 3`` world points to ``...`` signed distances in metres: positive
outside the obstacle, zero on its surface, negative inside. They are ``torch.nn.Module``-free
callables so that any function with that signature can stand in for one.

- :class:`HalfSpaceSDF`: everything on one side of a plane (the table: ``table_sdf()``).
- :class:`BoxSDF`: one or more oriented boxes (exact Euclidean SDF, minimum over the boxes).
- :class:`UnionSDF`: the minimum of several SDFs (a union of obstacles).
- :class:`PointCloudSDF`: an object observed only as a point cloud with outward normals.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from hgrasp_torch.exceptions import ConfigError, NonFiniteError, PointCloudError, ShapeError
from hgrasp_torch.geometry import quat_normalize, quat_to_matrix

__all__ = [
    "SignedDistance",
    "HalfSpaceSDF",
    "BoxSDF",
    "UnionSDF",
    "PointCloudSDF",
    "table_sdf",
]

#: Anything mapping ``... x 3`` points to ``...`` signed distances.
SignedDistance = Callable[[Tensor], Tensor]


def _check_points(x: Tensor) -> None:
    if x.dim() == 0 or x.shape[-1] != 3:
        raise ShapeError(f"points: expected ... x 3, got {tuple(x.shape)}")


def _as(x: object, like: Tensor | None = None, dtype: torch.dtype = torch.float64) -> Tensor:
    # lists and arrays become float64 (torch.as_tensor would make Python floats float32)
    t = x if isinstance(x, Tensor) else torch.as_tensor(x, dtype=dtype)
    if not t.is_floating_point():
        t = t.to(dtype)
    if like is not None:
        t = t.to(dtype=like.dtype, device=like.device)
    return t


class HalfSpaceSDF:
    """The half-space ``{x : n . (x - p) <= 0}`` as an obstacle.

    ``d(x) = n . (x - p)`` with unit ``n`` pointing out of the obstacle (exact: the distance to
    the plane on both sides).

    Args:
        point: ``3`` a point on the plane.
        normal: ``3`` outward normal (normalised here).
    """

    def __init__(self, point: Sequence[float] | Tensor, normal: Sequence[float] | Tensor) -> None:
        self.point = _as(point)
        n = _as(normal)
        if self.point.shape != (3,) or n.shape != (3,):
            raise ShapeError(
                f"HalfSpaceSDF: expected point and normal of shape 3, got "
                f"{tuple(self.point.shape)} and {tuple(n.shape)}"
            )
        if not bool(torch.isfinite(n).all()) or float(n.norm()) < 1e-12:
            raise NonFiniteError(f"HalfSpaceSDF: normal must be finite and non-zero, got {n}")
        self.normal = n / n.norm()

    def __call__(self, x: Tensor) -> Tensor:
        _check_points(x)
        p, n = self.point.to(x), self.normal.to(x)
        return (x - p) @ n


def table_sdf(height: float = 0.0) -> HalfSpaceSDF:
    """The table top ``z = height`` with everything below it solid."""
    return HalfSpaceSDF([0.0, 0.0, float(height)], [0.0, 0.0, 1.0])


class BoxSDF:
    """Oriented boxes; the exact Euclidean SDF of their union (minimum over the boxes).

    For one box with centre ``c``, half extents ``h`` and rotation ``R``: with
    ``u = |R^T (x - c)| - h``, ``d = ||max(u, 0)|| + min(max_i u_i, 0)``.

    Args:
        centers: ``k x 3`` (or ``3``).
        half_extents: ``k x 3`` (or ``3``), positive.
        quaternions: ``k x 4`` (w, x, y, z) box orientations (default identity).
    """

    def __init__(
        self,
        centers: Tensor | Sequence,
        half_extents: Tensor | Sequence,
        quaternions: Tensor | Sequence | None = None,
    ) -> None:
        c = _as(centers)
        h = _as(half_extents, c)
        c = c.unsqueeze(0) if c.dim() == 1 else c
        h = h.unsqueeze(0) if h.dim() == 1 else h
        if c.dim() != 2 or c.shape[-1] != 3 or h.shape != c.shape:
            raise ShapeError(
                f"BoxSDF: expected centers and half_extents of shape k x 3, got "
                f"{tuple(c.shape)} and {tuple(h.shape)}"
            )
        if not bool(torch.isfinite(c).all() and torch.isfinite(h).all()):
            raise NonFiniteError("BoxSDF: centers and half extents must be finite")
        if bool((h <= 0).any()):
            raise ConfigError(f"BoxSDF: half extents must be positive, got {h.tolist()}")
        if quaternions is None:
            q = torch.zeros(c.shape[0], 4, dtype=c.dtype)
            q[:, 0] = 1
        else:
            q = _as(quaternions, c).reshape(-1, 4)
            if q.shape[0] != c.shape[0]:
                raise ShapeError(
                    f"BoxSDF: expected {c.shape[0]} x 4 quaternions, got {tuple(q.shape)}"
                )
        self.centers, self.half_extents = c, h
        self.quaternions = quat_normalize(q)
        self._rt = quat_to_matrix(self.quaternions).transpose(-1, -2)  # k x 3 x 3 (world->box)

    @classmethod
    def from_obstacles(cls, obstacles: Tensor | Sequence) -> BoxSDF:
        """From ``k x 10`` rows ``[cx, cy, cz, hx, hy, hz, qw, qx, qy, qz]``
        (:attr:`hgrasp_torch.environment.Observation.obstacles`)."""
        o = _as(obstacles)
        if o.dim() != 2 or o.shape[-1] != 10 or o.shape[0] == 0:
            raise ShapeError(f"obstacles: expected k x 10 with k >= 1, got {tuple(o.shape)}")
        return cls(o[:, :3], o[:, 3:6], o[:, 6:])

    def _planes(self, x: Tensor) -> Tensor:
        """``... x 3`` -> ``k x N`` box SDFs, computed box-major (contiguous rows: fast)."""
        _check_points(x)
        k = self.centers.shape[0]
        rt = self._rt.to(x)
        m = rt.reshape(3 * k, 3)  # rows: box axes in world coordinates
        off = torch.einsum("kij,kj->ki", rt, self.centers.to(x)).reshape(3 * k, 1)
        u = torch.addmm(-off, m, x.reshape(-1, 3).T).abs() - self.half_extents.to(x).reshape(
            3 * k, 1
        )  # 3k x N
        u = u.view(k, 3, -1)
        uc = u.clamp_min(0)
        # sum of squares over the middle axis written out: a strided vector_norm over dim 1 was
        # 100x slower; the sqrt is guarded so the gradient is 0 (not NaN) inside the box
        s = uc[:, 0] * uc[:, 0] + uc[:, 1] * uc[:, 1] + uc[:, 2] * uc[:, 2]
        outside = torch.where(s > 1e-30, s.clamp_min(1e-30).sqrt(), torch.zeros_like(s))
        inside = u.amax(1).clamp_max(0)
        return outside + inside

    def per_box(self, x: Tensor) -> Tensor:
        """``... x 3`` -> ``... x k`` signed distance to each box."""
        return self._planes(x).T.reshape(*x.shape[:-1], self.centers.shape[0])

    def __call__(self, x: Tensor) -> Tensor:
        return self._planes(x).amin(0).reshape(x.shape[:-1])


class UnionSDF:
    """The union of obstacles: ``d(x) = min_i d_i(x)``."""

    def __init__(self, *sdfs: SignedDistance) -> None:
        if not sdfs:
            raise ConfigError("UnionSDF needs at least one signed distance function")
        self.sdfs = tuple(sdfs)

    def __call__(self, x: Tensor) -> Tensor:
        out = self.sdfs[0](x)
        for f in self.sdfs[1:]:
            out = torch.minimum(out, f(x))
        return out


class PointCloudSDF:
    """Signed distance to an object seen only as points with outward normals.

    With ``k = 1``: ``d(x) = s * ||x - p*||`` for the nearest cloud point ``p*``, with the sign
    ``s`` of ``(x - p*) . n*``. With ``k > 1``: the Gaussian-weighted mean, over the ``k``
    nearest points, of the signed distances to their tangent planes ``(x - p_i) . n_i``
    (weights ``exp(-||x - p_i||^2 / (2 bandwidth^2))``, bandwidth default: the cloud's median
    nearest-neighbour spacing times 2) — smoother, and exact on flat patches.

    Limits (document them to users): the distance is only as good as the sampling (errors up
    to the point spacing on the surface); the sign is decided by one (or ``k``) normals, so it
    can flip near sharp edges, at thin walls and where the normals are noisy; a partial view
    leaves the unseen side open, so a point behind the object that is nearer to no visible
    point than to the front surface may read as outside; with ``k > 1`` the tangent-plane
    distance underestimates the distance far from curved surfaces. Points farther than
    ``far`` from the cloud's bounding box get the (exact-sign, lower-bound) distance to that
    box instead of a nearest-neighbour search, which is what keeps the collision cost cheap:
    the CHOMP cost is zero beyond its margin anyway.

    Args:
        points: ``n x 3`` cloud points.
        normals: ``n x 3`` outward normals (normalised here).
        k: neighbours used (1 = nearest point).
        bandwidth: Gaussian width for ``k > 1`` (m).
        far: distance from the bounding box beyond which no neighbour search is done
            (``None``: always search).
        chunk: query points per block of the dense search (memory bound).
        use_kdtree: find the neighbours with scipy's ``cKDTree`` (default) instead of a dense
            torch search; either way the distances are computed in torch (differentiable).
    """

    def __init__(
        self,
        points: Tensor,
        normals: Tensor,
        k: int = 1,
        bandwidth: float | None = None,
        far: float | None = None,
        chunk: int = 8192,
        use_kdtree: bool = True,
    ) -> None:
        p = _as(points)
        n = _as(normals, p)
        if p.dim() != 2 or p.shape[-1] != 3 or n.shape != p.shape:
            raise ShapeError(
                f"PointCloudSDF: expected points and normals of shape n x 3, got "
                f"{tuple(p.shape)} and {tuple(n.shape)}"
            )
        if p.shape[0] < 1:
            raise PointCloudError("PointCloudSDF: the point cloud is empty")
        if not bool(torch.isfinite(p).all() and torch.isfinite(n).all()):
            raise PointCloudError("PointCloudSDF: points or normals hold NaN/inf; drop them first")
        nn = n.norm(dim=-1, keepdim=True)
        if bool((nn < 1e-9).any()):
            raise PointCloudError("PointCloudSDF: some normals are zero; estimate normals first")
        if k < 1 or k > p.shape[0]:
            raise ConfigError(f"PointCloudSDF: k must be in 1..{p.shape[0]}, got {k}")
        self.points, self.normals, self.k = p, n / nn, int(k)
        if bandwidth is None and k > 1:
            d = torch.cdist(p, p)
            d.fill_diagonal_(float("inf"))
            spacing = d.amin(-1).median() if p.shape[0] > 1 else torch.tensor(0.01)
            bandwidth = float(2 * spacing.clamp_min(1e-4))
        self.bandwidth = bandwidth
        self.far = far
        self.chunk = int(chunk)
        self.lo, self.hi = p.amin(0), p.amax(0)
        self._tree = None
        if use_kdtree:
            try:
                from scipy.spatial import cKDTree
            except ImportError:  # scipy is a dependency; fall back to dense search anyway
                cKDTree = None  # noqa: N806
            if cKDTree is not None:
                self._tree = cKDTree(p.detach().cpu().numpy())

    def _neighbours(self, x: Tensor) -> Tensor:
        """Indices of the ``k`` nearest cloud points: ``m x 3`` -> ``m x k`` (not differentiable;
        the distances are recomputed from them in torch, so gradients flow through x)."""
        if self._tree is not None:
            _, idx = self._tree.query(x.detach().cpu().numpy(), k=self.k)
            return torch.as_tensor(idx, device=x.device).reshape(x.shape[0], self.k)
        pts = self.points.to(x)
        outs = []
        for s in range(0, x.shape[0], self.chunk):
            xc = x[s : s + self.chunk].detach()
            d2 = xc.square().sum(-1, keepdim=True) - 2 * xc @ pts.T + pts.square().sum(-1)
            outs.append(d2.topk(self.k, dim=-1, largest=False).indices)
        return torch.cat(outs) if outs else torch.zeros(0, self.k, dtype=torch.long)

    def _nearest(self, x: Tensor) -> Tensor:
        pts, nrm = self.points.to(x), self.normals.to(x)
        if x.shape[0] == 0:
            return x.new_zeros(0)
        idx = self._neighbours(x)  # m x k
        diff = x.unsqueeze(-2) - pts[idx]  # m x k x 3
        if self.k == 1:
            diff = diff[:, 0]
            dist = torch.linalg.vector_norm(diff, dim=-1)
            sign = torch.where((diff * nrm[idx[:, 0]]).sum(-1) >= 0, 1.0, -1.0).to(x)
            return sign * dist
        plane = (diff * nrm[idx]).sum(-1)
        w = torch.softmax(-diff.square().sum(-1) / (2 * self.bandwidth**2), dim=-1)
        return (w * plane).sum(-1)

    def box_distance(self, x: Tensor) -> Tensor:
        """``... x 3`` -> ``...`` distance to the cloud's axis-aligned bounding box (0 inside)."""
        lo, hi = self.lo.to(x), self.hi.to(x)
        return torch.linalg.vector_norm(torch.maximum(lo - x, x - hi).clamp_min(0), dim=-1)

    def __call__(self, x: Tensor) -> Tensor:
        _check_points(x)
        shape = x.shape[:-1]
        flat = x.reshape(-1, 3)
        if self.far is None:
            return self._nearest(flat).reshape(shape)
        bd = self.box_distance(flat)
        near = bd <= self.far
        out = bd.clone()
        if bool(near.any()):
            idx = near.nonzero().squeeze(-1)
            out = out.index_put((idx,), self._nearest(flat[idx]))
        return out.reshape(shape)
