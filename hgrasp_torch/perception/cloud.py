"""Point-cloud utilities: validation, normals by local PCA, voxel downsampling, outliers.

Every function takes an ``n x 3`` cloud as a ``torch.Tensor`` (or anything
:func:`torch.as_tensor` accepts, such as a NumPy array) and returns tensors on the cloud's
device. Bad clouds (wrong shape, empty, NaN/inf, too few points) raise
:class:`~hgrasp_torch.exceptions.PointCloudError` or
:class:`~hgrasp_torch.exceptions.ShapeError` with a message that says what was expected,
what came and how to fix it.

Neighbourhood queries here are exact and chunked (``n x chunk`` distance blocks), which is
fine for the clouds a depth camera gives of one object (a few thousand points); the batched
ICP has its own spatial index for the hot loop (:mod:`hgrasp_torch.perception.icp_index`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, PointCloudError, ShapeError

__all__ = [
    "as_cloud",
    "pad_clouds",
    "knn",
    "estimate_normals",
    "orient_normals",
    "voxel_downsample",
    "remove_statistical_outliers",
    "remove_radius_outliers",
    "OutlierResult",
]

_CHUNK = 2048


def as_cloud(
    points: Any,
    name: str = "points",
    min_points: int = 1,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Validates and converts a point cloud.

    Args:
        points: ``n x 3`` tensor or array.
        name: the argument's name, used in error messages.
        min_points: the fewest points the caller can work with.
        dtype: floating dtype of the result; by default the input's floating dtype (float64
            for integer or NumPy float64 input, as given otherwise).
        device: device of the result; by default the input's.

    Returns:
        ``n x 3`` floating tensor.

    Raises:
        ShapeError: not a 2-D array with 3 columns.
        PointCloudError: fewer than ``min_points`` points, or NaN / inf coordinates.
    """
    try:
        t = torch.as_tensor(points, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise InputError(
            f"{name}: expected an n x 3 array of coordinates, got an object of type "
            f"{type(points).__name__} that cannot be converted to a tensor ({exc}); pass a "
            f"torch.Tensor or numpy.ndarray"
        ) from exc
    if t.dim() != 2 or t.shape[-1] != 3:
        raise ShapeError(
            f"{name}: expected an n x 3 point cloud, got shape {tuple(t.shape)}; reshape it "
            f"to (-1, 3) or pass one cloud at a time"
        )
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if dtype is not None:
        t = t.to(dtype)
    n = t.shape[0]
    if n < min_points:
        what = "an empty cloud" if n == 0 else f"{n} point(s)"
        raise PointCloudError(
            f"{name}: expected at least {min_points} point(s), got {what}; check the "
            f"segmentation / crop that produced it or lower the requirement"
        )
    finite = torch.isfinite(t).all(dim=-1)
    if not bool(finite.all()):
        bad = int((~finite).sum())
        raise PointCloudError(
            f"{name}: expected finite coordinates, got {bad} of {n} point(s) with NaN or inf; "
            f"drop them first, e.g. points[torch.isfinite(points).all(-1)]"
        )
    return t


def pad_clouds(
    clouds: Sequence[Any] | Tensor,
    lengths: Tensor | Sequence[int] | None = None,
    name: str = "clouds",
    min_points: int = 1,
) -> tuple[Tensor, Tensor]:
    """Brings a batch of clouds into padded form.

    Args:
        clouds: a ``B x n x 3`` tensor (optionally with ``lengths``), or a sequence of
            ``n_i x 3`` clouds of different sizes.
        lengths: ``B`` number of valid leading points of each padded cloud; only with a
            tensor input. ``None``: every cloud is full.
        name: argument name for error messages.
        min_points: the fewest valid points each cloud must have.

    Returns:
        ``(padded, lengths)``: ``B x n_max x 3`` (padding rows are zero) and ``B`` long.

    Raises:
        ShapeError, PointCloudError: as :func:`as_cloud`, and for lengths that do not fit.
    """
    if isinstance(clouds, Tensor):
        if clouds.dim() != 3 or clouds.shape[-1] != 3:
            raise ShapeError(
                f"{name}: expected a B x n x 3 batch (or a list of n_i x 3 clouds), got shape "
                f"{tuple(clouds.shape)}; add a batch dimension with .unsqueeze(0) for one cloud"
            )
        b, n, _ = clouds.shape
        if b == 0:
            raise PointCloudError(f"{name}: expected at least one cloud, got an empty batch")
        x = clouds if clouds.is_floating_point() else clouds.to(torch.float64)
        if lengths is None:
            lens = torch.full((b,), n, dtype=torch.long, device=x.device)
        else:
            lens = torch.as_tensor(lengths, dtype=torch.long, device=x.device).reshape(-1)
            if lens.shape[0] != b:
                raise ShapeError(
                    f"{name}: expected {b} lengths (one per cloud), got {lens.shape[0]}"
                )
            if bool((lens > n).any()) or bool((lens < 0).any()):
                raise ShapeError(
                    f"{name}: lengths must lie in [0, {n}] for a padded size of {n}, got "
                    f"min {int(lens.min())}, max {int(lens.max())}"
                )
        small = lens < min_points
        if bool(small.any()):
            i = int(small.nonzero()[0])
            raise PointCloudError(
                f"{name}: expected at least {min_points} point(s) per cloud, cloud {i} has "
                f"{int(lens[i])}; drop it from the batch or lower the requirement"
            )
        valid = torch.arange(n, device=x.device)[None, :] < lens[:, None]
        if not bool(torch.isfinite(x[valid]).all()):
            raise PointCloudError(
                f"{name}: expected finite coordinates, got NaN or inf among the valid points; "
                f"remove them before batching"
            )
        x = torch.where(valid[..., None], x, torch.zeros((), dtype=x.dtype, device=x.device))
        return x, lens
    if lengths is not None:
        raise InputError(f"{name}: lengths are only accepted with a padded B x n x 3 tensor")
    items = list(clouds)
    if not items:
        raise PointCloudError(f"{name}: expected at least one cloud, got an empty sequence")
    ts = [as_cloud(c, name=f"{name}[{i}]", min_points=min_points) for i, c in enumerate(items)]
    dtype = torch.promote_types(ts[0].dtype, ts[0].dtype)
    for t in ts[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    device = ts[0].device
    lens = torch.tensor([t.shape[0] for t in ts], dtype=torch.long, device=device)
    n = int(lens.max())
    out = torch.zeros(len(ts), n, 3, dtype=dtype, device=device)
    for i, t in enumerate(ts):
        out[i, : t.shape[0]] = t.to(device=device, dtype=dtype)
    return out, lens


def knn(query: Tensor, points: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Exact k nearest neighbours by chunked brute force.

    Args:
        query: ``q x 3``.
        points: ``n x 3`` with ``n >= k``.
        k: number of neighbours.

    Returns:
        ``(sq_distances, indices)``, each ``q x k``, nearest first.
    """
    if k > points.shape[0]:
        raise PointCloudError(
            f"knn: expected at least k = {k} points, got {points.shape[0]}; lower k"
        )
    ds, ix = [], []
    for s in range(0, query.shape[0], _CHUNK):
        d = torch.cdist(query[s : s + _CHUNK], points).square_()
        v, i = torch.topk(d, k, dim=1, largest=False, sorted=True)
        ds.append(v)
        ix.append(i)
    if not ds:
        return (
            query.new_zeros(0, k),
            torch.zeros(0, k, dtype=torch.long, device=query.device),
        )
    return torch.cat(ds), torch.cat(ix)


def estimate_normals(
    points: Any,
    k: int = 16,
    camera_position: Any | None = None,
    outward: bool = True,
) -> Tensor:
    """Unit normals by local PCA over the k nearest neighbours, oriented consistently.

    The normal of each point is the eigenvector of the smallest eigenvalue of the covariance
    of its ``k`` nearest neighbours (itself included). Orientation: towards
    ``camera_position`` when given (what a depth camera sees faces it), else outwards from
    the cloud's centroid (``outward=True``) or inwards (``outward=False``).

    Args:
        points: ``n x 3`` cloud with ``n >= 3``.
        k: neighbourhood size (clipped to ``n``; at least 3).
        camera_position: ``3`` viewpoint, or ``None``.
        outward: orientation rule when no camera is given.

    Returns:
        ``n x 3`` unit normals, same dtype and device as ``points``.
    """
    p = as_cloud(points, "points", min_points=3)
    if k < 3:
        raise InputError(f"estimate_normals: expected k >= 3 neighbours, got {k}")
    kk = min(k, p.shape[0])
    _, idx = knn(p, p, kk)
    nb = p[idx]  # n x k x 3
    centred = nb - nb.mean(dim=1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred
    _, vecs = torch.linalg.eigh(cov.to(torch.float64))
    normals = vecs[..., 0].to(p.dtype)
    return orient_normals(p, normals, camera_position=camera_position, outward=outward)


def orient_normals(
    points: Any,
    normals: Any,
    camera_position: Any | None = None,
    outward: bool = True,
) -> Tensor:
    """Flips normals so they face ``camera_position`` (or point out of / into the centroid).

    Args:
        points: ``n x 3``.
        normals: ``n x 3`` (need not be unit; returned normalised).
        camera_position: ``3`` viewpoint or ``None``.
        outward: without a camera, orient away from the centroid (else towards it).

    Returns:
        ``n x 3`` unit normals.
    """
    p = as_cloud(points, "points")
    nrm = as_cloud(normals, "normals", dtype=p.dtype, device=p.device)
    if nrm.shape != p.shape:
        raise ShapeError(
            f"normals: expected shape {tuple(p.shape)} like points, got {tuple(nrm.shape)}"
        )
    nrm = torch.nn.functional.normalize(nrm, dim=-1)
    if camera_position is not None:
        cam = torch.as_tensor(camera_position, dtype=p.dtype, device=p.device).reshape(-1)
        if cam.shape[0] != 3 or not bool(torch.isfinite(cam).all()):
            raise ShapeError(
                f"camera_position: expected 3 finite coordinates, got {cam.tolist()}"
            )
        ref = cam[None, :] - p
    else:
        ref = p - p.mean(dim=0, keepdim=True)
        if not outward:
            ref = -ref
    flip = (nrm * ref).sum(-1) < 0
    return torch.where(flip[:, None], -nrm, nrm)


def voxel_downsample(points: Any, voxel_size: float, extra: Tensor | None = None) -> Tensor:
    """Replaces the points in each occupied voxel by their mean.

    Args:
        points: ``n x 3``.
        voxel_size: edge length of the voxels (same unit as the points), ``> 0``.
        extra: optional ``n x d`` per-point attributes averaged the same way (e.g. normals;
            renormalise them afterwards). When given, the result is ``v x (3 + d)``.

    Returns:
        ``v x 3`` (or ``v x (3 + d)``) voxel means, ordered by voxel key; the result does not
        depend on the order of the input points (up to floating-point summation order).
    """
    p = as_cloud(points, "points")
    if not (voxel_size > 0 and torch.isfinite(torch.tensor(float(voxel_size)))):
        raise InputError(f"voxel_downsample: expected voxel_size > 0, got {voxel_size}")
    data = p
    if extra is not None:
        e = torch.as_tensor(extra, dtype=p.dtype, device=p.device)
        if e.dim() != 2 or e.shape[0] != p.shape[0]:
            raise ShapeError(
                f"extra: expected {p.shape[0]} x d attributes, got shape {tuple(e.shape)}"
            )
        data = torch.cat([p, e], dim=1)
    cells = torch.floor(p / voxel_size).to(torch.long)
    cells = cells - cells.min(dim=0).values
    _, inverse = torch.unique(cells, dim=0, return_inverse=True)
    v = int(inverse.max()) + 1
    sums = torch.zeros(v, data.shape[1], dtype=p.dtype, device=p.device)
    sums.index_add_(0, inverse, data)
    counts = torch.bincount(inverse, minlength=v).to(p.dtype)
    return sums / counts[:, None]


class OutlierResult(NamedTuple):
    """A filtered cloud.

    Attributes:
        points: ``k x 3`` the points kept.
        mask: ``n`` bool, which input points were kept.
    """

    points: Tensor
    mask: Tensor


def remove_statistical_outliers(
    points: Any, k: int = 16, std_ratio: float = 2.0
) -> OutlierResult:
    """Drops points whose mean distance to their k neighbours is unusually large.

    A point is kept when its mean neighbour distance is at most
    ``mean + std_ratio * std`` of that statistic over the cloud (as PCL / Open3D do).

    Args:
        points: ``n x 3`` with ``n > k``.
        k: neighbours per point (itself excluded).
        std_ratio: threshold in standard deviations.

    Returns:
        :class:`OutlierResult`.
    """
    p = as_cloud(points, "points", min_points=k + 1)
    d2, _ = knn(p, p, k + 1)
    mean_d = d2[:, 1:].clamp_min(0).sqrt().mean(dim=1)
    thr = mean_d.mean() + std_ratio * mean_d.std()
    mask = mean_d <= thr
    return OutlierResult(p[mask], mask)


def remove_radius_outliers(points: Any, radius: float, min_neighbors: int = 4) -> OutlierResult:
    """Drops points with fewer than ``min_neighbors`` other points within ``radius``.

    Args:
        points: ``n x 3``.
        radius: neighbourhood radius, ``> 0``.
        min_neighbors: the fewest neighbours (itself excluded) a kept point must have.

    Returns:
        :class:`OutlierResult`.
    """
    p = as_cloud(points, "points")
    if not radius > 0:
        raise InputError(f"remove_radius_outliers: expected radius > 0, got {radius}")
    counts = torch.empty(p.shape[0], dtype=torch.long, device=p.device)
    r2 = float(radius) ** 2
    for s in range(0, p.shape[0], _CHUNK):
        d = torch.cdist(p[s : s + _CHUNK], p).square_()
        counts[s : s + _CHUNK] = (d <= r2).sum(dim=1) - 1
    mask = counts >= min_neighbors
    return OutlierResult(p[mask], mask)
