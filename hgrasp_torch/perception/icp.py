"""Batched point-to-point ICP in torch, with a spatial index built once per target.

:func:`icp` aligns each source cloud onto its target: it finds ``R, t`` minimising
``sum_i w_i |R x_i + t - y_{c(i)}|^2``, where ``y_{c(i)}`` is the target point nearest to
the moved source point and ``w_i`` rejects correspondences farther than
``max_correspondence_distance`` (Besl & McKay 1992; the rigid fit is Kabsch's SVD). Many
(source, target) pairs run at once; the typical use (Algorithm 1 of the paper) aligns every
stored contact patch against each of a few target subsets, so a batch may name a small set
of ``T`` targets shared by ``B`` pairs through ``target_ids``.

How the nearest neighbours are found (measured in ``benchmarks/bench_icp.py``): a dense
``n x m`` distance matrix per pair and iteration is bandwidth-bound and about 25x too slow
on a CPU. Instead :func:`build_target_index` prepares, once per target (and Algorithm 1
shares each target among all patches),

* a 16-nearest-neighbour graph over the target points, with each point's neighbour list
  stored as one contiguous row ``[-2x, -2y, -2z, |p|^2]`` so a greedy step is one row gather
  and three fused multiply-adds,
* a small local lookup grid around every target point (``5 x 5 x 5`` cells of half the
  target's point spacing; each cell holds the two points nearest to its centre), and
* a coarse grid over the target's bounding box for the very first matches.

Each iteration starts every correspondence from the previous one (warm start): one cell
lookup in the local grid of the current match; queries that moved beyond that grid take
one greedy step on the 8-NN graph; and, once a pair's RMSE changes by less than 5% of the
point spacing per iteration ("settled"), every match takes one greedy step (move to the
nearest of the current match and its neighbours), which makes the matches those of a
brute-force search in practice (the tests and the benchmark check this against brute
force and Open3D). The stopping rule only counts on such checked matches. Pairs that have
stopped leave the working set (their rows are compacted away), so they cost nothing
further; there are no per-pair Python loops. ``matching="fast"`` uses the 8-NN graph for
the check as well (fewer candidates, occasionally a near neighbour instead of the
nearest).

Over-relaxation (after Besl & McKay's accelerated ICP): a rigid update that points the
same way as the previous one is applied ``acceleration`` times (rotation vector and
translation scaled), until the pair's RMSE first rises; with ``acceleration=1`` the
iterates are plain ICP's.

The stopping rule is Open3D's: stop when both the inlier fraction (fitness) and the inlier
RMSE change by less than ``tolerance`` between iterations; ``converged`` is ``False`` for
pairs that hit ``max_iterations`` or had fewer than 3 inliers.

Greedy descent on a k-NN graph finds the exact nearest neighbour for query points close to
a surface sampled without large holes; for points far from the target (outliers beyond the
correspondence gate) it may stop at a local minimum, which only affects correspondences
that are rejected anyway. Pass ``exact=True`` to re-measure the final ``rmse`` and
``fitness`` by brute force (for checking; slow).

Coarse-to-fine (``coarse_points``, default 96): the iterations first run on a fixed
subsample of each source until its stopping rule (at 10x ``tolerance``) is met, then on
all points until the rule is met again; only the final stage's residuals are reported.
Settled pairs skip the check of a match while its point has moved, since its last check,
by less than its distance then to the nearest bisector plane between the match and one of
the match's graph neighbours (the check would keep the match).

``method="point_to_plane"`` replaces the Kabsch fit by one linearised Gauss-Newton step on
the distances to the matched points' tangent planes (target normals required).

Two backends run this algorithm (``backend=``): the torch core, every pair of the batch in
lock step with vectorised tensor operations (any device, float32 by default), and compiled
Numba kernels (:mod:`hgrasp_torch.perception._icp_numba`), one pair at a time in float64 on
the CPU, with Horn's quaternion method where the torch core takes an SVD. ``"auto"`` (the
default) takes the kernels on a CPU: Algorithm 1's screening runs thousands of 16-point
pairs, where the torch core's time goes into per-operation overhead (146 -> 54 ms an
observation, the same candidates; ``benchmarks/bench_candidates.py``). The tests run both
and compare them pair by pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, PointCloudError, ShapeError
from hgrasp_torch.perception.cloud import pad_clouds
from hgrasp_torch.perception.icp_backend import (
    numba_loop,
    use_numba,
)

__all__ = [
    "ICPResult",
    "TargetIndex",
    "build_target_index",
    "icp",
    "nearest_neighbors",
    "transform_points",
]

_K_LOCAL = 16  # neighbours considered when filling a point's local grid
_K_GRAPH = 16  # neighbours per greedy-descent step ("exact" matching)
_K_NEAR = 8  # neighbours per greedy-descent step ("fast" matching)
_G = 5  # local grid cells per axis
_LOCAL_CELL = 0.5  # local cell edge in units of the target's median point spacing
_G0 = 12  # coarse grid cells per axis (first correspondence only)
_FAR_STEPS = 1  # extra greedy steps (8-NN graph) for queries outside their match's local grid
_ACCEL_COS = 0.9  # updates this aligned with the previous one are over-relaxed
_KEEP_STEPS = 1  # greedy steps per iteration for every match of a settled pair
_SETTLE = 0.05  # a pair settles when its RMSE changes by less than this x point spacing
_REFINE_STEPS = 8  # the most greedy steps for the first matches
_COARSE_POINTS = 96  # default coarse-to-fine source size of icp()
_COARSE_TOL = 10.0  # the coarse stage stops at this x tolerance (the fine stage polishes)
_MARGIN_EPS = 2e-3  # x point spacing, subtracted from each match's margin (rounding)
_CHUNK = 1024


class ICPResult(NamedTuple):
    """Result of :func:`icp` for a batch of ``B`` pairs.

    ``R @ x + t`` moves a source point ``x`` onto the target.

    Attributes:
        rotation: ``B x 3 x 3`` rotation (det +1).
        translation: ``B x 3``.
        rmse: ``B`` RMSE of the inlier correspondences at the final transform (Open3D's
            ``inlier_rmse``; 0 when there are none).
        converged: ``B`` bool, the stopping rule was met within ``max_iterations``.
        fitness: ``B`` fraction of the valid source points with a correspondence within
            ``max_correspondence_distance`` (1 when there is no gate).
        iterations: ``B`` long, rigid fits computed.
    """

    rotation: Tensor
    translation: Tensor
    rmse: Tensor
    converged: Tensor
    fitness: Tensor
    iterations: Tensor


def transform_points(points: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """Applies ``R x + t`` to batched points.

    Args:
        points: ``B x n x 3``.
        rotation: ``B x 3 x 3``.
        translation: ``B x 3``.

    Returns:
        ``B x n x 3``.
    """
    # (R X^T)^T: the same products as X R^T, but one GEMM per pair of shape 3 x 3 by 3 x n
    # is about 2x faster than n x 3 by 3 x 3 on a CPU; the copy restores the row-major
    # layout that the callers' reductions over the coordinates are fast on
    out = (rotation @ points.transpose(-1, -2)).transpose(-1, -2).contiguous()
    return out.add_(translation[..., None, :])


@dataclass(frozen=True, eq=False)
class TargetIndex:
    """Spatial index over ``T`` padded target clouds, built by :func:`build_target_index`.

    Coordinates are stored relative to each target's centroid (better float32 precision).

    Attributes:
        points: ``T x m x 3`` padded targets (original coordinates).
        lengths: ``T`` valid points per target.
        centroid: ``T x 3``.
        flat: ``(T * m) x 3`` centred points; row ``t * m + j`` is point ``j`` of target ``t``.
        neighbors: ``(T * m) x (1 + k)`` flat indices of each point and its k nearest
            neighbours (self first; padded with self), ``k = 16``.
        neighbors_near: the first ``1 + 8`` columns of ``neighbors`` ("fast" matching).
        rows: ``(T * m) x 4 x (1 + k)``: for the points of each ``neighbors`` row,
            ``-2x, -2y, -2z`` and ``|p|^2`` (centred coordinates), for greedy descent.
        rows_near: the same for ``neighbors_near``.
        local_table: ``(T * m * G^3) x 2`` flat indices of the two points nearest to each
            local cell's centre.
        local_inv_cell: ``T`` inverse local cell size.
        coarse_lo: ``T x 3`` lower corner of the coarse grid (centred coordinates).
        coarse_inv_cell: ``T x 3`` inverse coarse cell sizes.
        coarse_table: ``(T * G0^3)`` flat index of the nearest point to each coarse cell.
        spacing: ``T`` median nearest-neighbour distance of each target.
        normals: ``(T * m) x 3`` unit target normals (for point-to-plane ICP), or ``None``.
        inv_sep: ``(T * m) x (1 + k)``: ``1 / (2 |p_j - p_i|)`` for the points ``p_j`` of
            each ``neighbors`` row ``i`` (0 for the point itself, padding and duplicates):
            a query's distance to the bisector plane of ``p_i`` and ``p_j`` is its squared
            distance difference times this (how far it may move with ``p_i`` staying
            nearer).
    """

    points: Tensor
    lengths: Tensor
    centroid: Tensor
    flat: Tensor
    neighbors: Tensor
    neighbors_near: Tensor
    rows: Tensor
    rows_near: Tensor
    local_table: Tensor
    local_inv_cell: Tensor
    coarse_lo: Tensor
    coarse_inv_cell: Tensor
    coarse_table: Tensor
    spacing: Tensor
    normals: Tensor | None = None
    inv_sep: Tensor | None = None

    @property
    def num_targets(self) -> int:
        return int(self.points.shape[0])

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def dtype(self) -> torch.dtype:
        return self.points.dtype


def _rows(flat: Tensor, nbr: Tensor) -> Tensor:
    """``[-2x, -2y, -2z, |p|^2]`` of each neighbour list, ``r x 4 x k`` (contiguous)."""
    p = flat[nbr]  # r x k x 3
    return torch.cat([-2.0 * p, p.square().sum(-1, keepdim=True)], -1).transpose(1, 2).contiguous()


def _grid_offsets(g: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    r = torch.arange(g, device=device, dtype=dtype)
    gx, gy, gz = torch.meshgrid(r, r, r, indexing="ij")
    return torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)  # g^3 x 3, x slowest


def build_target_index(
    target: Tensor | Sequence[Any],
    target_lengths: Tensor | Sequence[int] | None = None,
    target_normals: Tensor | Sequence[Any] | None = None,
) -> TargetIndex:
    """Builds the spatial index :func:`icp` uses, once per set of targets.

    Args:
        target: ``T x m x 3`` padded targets (with ``target_lengths``) or a sequence of
            ``m_t x 3`` clouds. Each needs at least 3 points.
        target_lengths: ``T`` valid points per padded target, or ``None`` for full.
        target_normals: normals laid out like ``target`` (needed for point-to-plane ICP).

    Returns:
        A :class:`TargetIndex` on the targets' device and dtype.
    """
    pts, lens = pad_clouds(target, target_lengths, name="target", min_points=3)
    t_count, m, _ = pts.shape
    dev, dt = pts.device, pts.dtype
    ar_m = torch.arange(m, device=dev)
    valid = ar_m[None, :] < lens[:, None]  # T x m
    centroid = (pts * valid[..., None]).sum(1) / lens[:, None].to(dt)
    pc = torch.where(valid[..., None], pts - centroid[:, None, :], torch.zeros((), dtype=dt))
    inf = torch.tensor(float("inf"), dtype=dt, device=dev)
    base = (torch.arange(t_count, device=dev) * m)[:, None, None]  # T x 1 x 1

    # k-NN graph within each target (exact; chunked over targets to bound memory).
    kk = min(_K_LOCAL, m - 1)
    nbr_d = torch.empty(t_count, m, kk, dtype=dt, device=dev)
    nbr_i = torch.empty(t_count, m, kk, dtype=torch.long, device=dev)
    step = max(1, (1 << 22) // max(1, m * m))
    for s in range(0, t_count, step):
        d = torch.cdist(pc[s : s + step], pc[s : s + step]).square_()
        d.masked_fill_(~valid[s : s + step, None, :], inf)
        d.diagonal(dim1=1, dim2=2).fill_(inf)
        v, i = torch.topk(d, kk, dim=2, largest=False, sorted=True)
        nbr_d[s : s + step] = v
        nbr_i[s : s + step] = i
    self_i = ar_m[None, :, None].expand(t_count, m, 1)
    nbr_i = torch.where(torch.isfinite(nbr_d), nbr_i, self_i)
    nbr_i = torch.where(valid[..., None], nbr_i, self_i)
    nn1 = torch.where(valid, nbr_d[..., 0].sqrt(), torch.full((), float("nan"), dtype=dt))
    spacing = torch.nanmedian(nn1, dim=1).values
    good = torch.isfinite(spacing) & (spacing > 0)
    spacing = torch.where(good, spacing, torch.ones_like(spacing))
    cand = torch.cat([self_i, nbr_i], dim=2) + base  # T x m x (1 + kk), flat indices
    flat = pc.reshape(-1, 3).contiguous()
    neighbors = cand[..., : 1 + min(_K_GRAPH, kk)].reshape(t_count * m, -1).contiguous()
    neighbors_near = cand[..., : 1 + min(_K_NEAR, kk)].reshape(t_count * m, -1).contiguous()
    rows = _rows(flat, neighbors)
    rows_near = _rows(flat, neighbors_near)
    sep = (flat[neighbors] - flat[:, None, :]).norm(dim=-1)  # (T * m) x (1 + k)
    inv_sep = torch.where(sep > 0, 0.5 / sep.clamp_min(1e-30), torch.zeros((), dtype=dt))

    nflat = None
    if target_normals is not None:
        nrm, _ = pad_clouds(target_normals, lens if isinstance(target_normals, Tensor) else None,
                            name="target_normals")
        if nrm.shape != pts.shape:
            raise ShapeError(
                f"target_normals: expected the layout of target {tuple(pts.shape)}, got "
                f"{tuple(nrm.shape)}"
            )
        nflat = torch.nn.functional.normalize(nrm.to(dt), dim=-1).reshape(-1, 3).contiguous()

    # Local grids: for each point, the nearest of (itself + its neighbours) to each cell centre.
    cell = _LOCAL_CELL * spacing  # T
    offs = (_grid_offsets(_G, dev, dt) - (_G - 1) / 2.0)  # G^3 x 3, in cells
    cand_flat = cand.reshape(t_count * m, -1)
    cell_flat = cell[:, None].expand(t_count, m).reshape(-1)
    # Padding rows point at themselves (they are never a match); only valid rows are filled.
    # For a point p, a cell centre p + o * cell and a candidate q (d = p - q):
    # |p + o cell - q|^2 = |d|^2 + 2 cell o.d + cell^2 |o|^2, and the last term is the same
    # for every candidate, so one small matmul per chunk ranks them (no cdist of centres).
    local = torch.arange(t_count * m, device=dev)[:, None, None].expand(-1, _G**3, 2).clone()
    rows_valid = valid.reshape(-1).nonzero().squeeze(1)
    for s in range(0, rows_valid.numel(), _CHUNK):
        r = rows_valid[s : s + _CHUNK]
        c = cand_flat[r]  # c x K
        dvec = flat[r, None, :] - flat[c]  # c x K x 3
        score = torch.addmm(  # one GEMM writes the c x K x G^3 scores (no extra passes)
            dvec.square().sum(-1).reshape(-1, 1),
            (dvec * (2.0 * cell_flat[r, None, None])).reshape(-1, 3), offs.T,
        ).view(c.shape[0], c.shape[1], -1)
        a1 = score.min(dim=1, keepdim=True).indices  # (min is faster than argmin here)
        a2 = score.scatter_(1, a1, float("inf")).min(dim=1, keepdim=True).indices
        two = torch.cat([a1, a2], 1).transpose(1, 2)  # c x G^3 x 2: nearest, second nearest
        local[r] = c[:, None, :].expand(-1, _G**3, -1).gather(2, two)
    local_table = local.reshape(-1, 2)

    # Coarse grid over each target's bounding box.
    big = torch.tensor(float("inf"), dtype=dt, device=dev)
    lo = torch.where(valid[..., None], pc, big).amin(1)
    hi = torch.where(valid[..., None], pc, -big).amax(1)
    ext = (hi - lo).clamp_min(1e-9) * (1 + 1e-6)
    csize = ext / _G0
    goffs = _grid_offsets(_G0, dev, dt) + 0.5  # G0^3 x 3
    centres = lo[:, None, :] + goffs[None] * csize[:, None, :]  # T x G0^3 x 3
    # nearest point to each centre c: argmin |p|^2 - 2 c.p (|c|^2 is the same for every p),
    # one batched GEMM; padding points get |p|^2 = inf
    p_sq = torch.where(valid, pc.square().sum(-1), inf)
    d = torch.baddbmm(p_sq[:, None, :], centres, pc.transpose(1, 2), alpha=-2.0)
    coarse_table = (d.min(dim=2).indices + base[:, :, 0]).reshape(-1)
    return TargetIndex(
        points=pts,
        lengths=lens,
        centroid=centroid,
        flat=flat,
        neighbors=neighbors,
        neighbors_near=neighbors_near,
        rows=rows,
        rows_near=rows_near,
        local_table=local_table,
        local_inv_cell=1.0 / cell,
        coarse_lo=lo,
        coarse_inv_cell=1.0 / csize,
        coarse_table=coarse_table,
        spacing=spacing,
        normals=nflat,
        inv_sep=inv_sep,
    )


def _coarse_lookup(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """Flat index of a near point for each query. ``q``: ``b x n x 3``; ``tid``: ``b``."""
    return _coarse_flat(index, q.reshape(-1, 3), tid.repeat_interleave(q.shape[1])).reshape(
        q.shape[:2]
    )


def _coarse_flat(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """As :func:`_coarse_lookup` for ``r x 3`` queries with ``r`` target ids."""
    lo = index.coarse_lo.to(q.dtype).index_select(0, tid)
    inv = index.coarse_inv_cell.to(q.dtype).index_select(0, tid)
    c = ((q - lo) * inv).floor_().clamp_(0, _G0 - 1).to(torch.long)
    lin = (c[:, 0] * _G0 + c[:, 1]) * _G0 + c[:, 2] + tid * _G0**3
    return index.coarse_table.index_select(0, lin)


def _local_step(
    index: TargetIndex, q: Tensor, cur: Tensor, cur_pt: Tensor, inv_cell: Tensor
) -> tuple[Tensor, Tensor]:
    """One warm-started lookup. ``q, cur_pt``: ``b x n x 3``; ``cur``: ``b x n``;
    ``inv_cell``: ``b``. Returns the new flat indices ``b x n`` (the nearer of the cell's
    two stored points) and a ``b x n`` mask of queries outside the local grid (moved too
    far for the lookup to be trusted)."""
    c = (q - cur_pt).mul_(inv_cell[:, None, None]).add_(_G / 2.0).floor_()
    far = (c.amin(-1) < 0) | (c.amax(-1) > _G - 1)
    # cell index (x slowest) by one GEMV on the float cell coordinates (exact integers)
    key = (c.dtype, c.device)
    if key not in _CELL_W:
        _CELL_W[key] = torch.tensor([_G * _G, _G, 1], dtype=c.dtype, device=c.device)
    lin = (c.clamp_(0, _G - 1) @ _CELL_W[key]).to(torch.long).add_(cur * _G**3)
    two = index.local_table.index_select(0, lin.reshape(-1))  # r x 2
    qf = q.reshape(-1, 3)
    d0 = _sqdist(index.flat.index_select(0, two[:, 0]), qf)
    d1 = _sqdist(index.flat.index_select(0, two[:, 1]), qf)
    pick = (d1 < d0).to(torch.long)
    return two.gather(1, pick[:, None]).reshape(lin.shape), far


_CELL_W: dict[tuple[torch.dtype, torch.device], Tensor] = {}


def _greedy(
    index: TargetIndex,
    q: Tensor,
    cur: Tensor,
    steps: int,
    near: bool = False,
    margin: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Greedy descent on the k-NN graph. ``q``: ``r x 3``; ``cur``: ``r``.

    Each step gathers one precomputed row per query, ``[-2x, -2y, -2z, |p|^2]`` of the
    current point and its neighbours (structure of arrays), and ranks them by
    ``|p|^2 - 2 p.q`` (the squared distance less ``|q|^2``): three fused multiply-adds,
    no ``r x k x 3`` difference tensor. After the first step only the queries whose match
    moved take further steps (the others are at a local minimum already).

    With ``margin=True`` (one step only) also returns, per query, how far it may move with
    the returned match staying nearer than every other candidate of that step (its
    distance to the nearest bisector plane; 0 where the match moved, so it is not known to
    be a local minimum yet).
    """
    table = index.neighbors_near if near else index.neighbors
    rows = index.rows_near if near else index.rows
    k1 = table.shape[1]
    flat_nbr = table.reshape(-1)
    q = q.to(rows.dtype)

    def step(qq: Tensor, cc: Tensor, want_margin: bool = False):
        blk = rows.index_select(0, cc)  # r x 4 x (1 + k)
        qx, qy, qz = (c[:, None] for c in qq.unbind(1))
        score = blk[:, 3].addcmul(blk[:, 0], qx).addcmul_(blk[:, 1], qy).addcmul_(blk[:, 2], qz)
        if not want_margin:
            return flat_nbr.index_select(0, cc * k1 + score.min(dim=1).indices), None
        a = score.min(dim=1).indices
        if index.inv_sep is not None:
            # distance to the nearest bisector plane between the match and a neighbour
            inv = index.inv_sep.index_select(0, cc)[:, 1:k1]
            gap = (score[:, 1:] - score[:, :1]).mul_(inv).amin(dim=1)
        else:
            # half the distance difference to the runner-up (a weaker bound)
            s1 = score[:, 0].clone()
            score[:, 0] = float("inf")
            qn = qq.square().sum(1)
            gap = (score.amin(dim=1) + qn).clamp_min_(0).sqrt_()
            gap = gap.sub_((s1 + qn).clamp_min_(0).sqrt_()).mul_(0.5)
        gap.masked_fill_(a != 0, 0.0)  # column 0 is the current point itself
        return flat_nbr.index_select(0, cc * k1 + a), gap

    new, gap = step(q, cur, margin and steps == 1)
    if margin:
        return new, gap if gap is not None else torch.zeros_like(q[:, 0])
    if steps == 1:
        return new
    act = (new != cur).nonzero().squeeze(1)
    cur = new
    for _ in range(1, steps):
        if act.numel() == 0:
            break
        c = cur.index_select(0, act)
        na, _ = step(q.index_select(0, act), c)
        cur.index_copy_(0, act, na)
        act = act[na != c]
    return cur


def nearest_neighbors(
    index: TargetIndex, points: Tensor, target_ids: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Nearest target point of each query point, by the index's graph search.

    Args:
        index: a :class:`TargetIndex` over ``T`` targets.
        points: ``b x n x 3`` query points (original coordinates).
        target_ids: ``b`` target of each row (default ``arange(b)``).

    Returns:
        ``(idx, sq_dist)``: ``b x n`` indices into each target's points (``0 <= idx <
        lengths[t]``) and squared distances.
    """
    b, n, _ = points.shape
    tid = torch.arange(b, device=points.device) if target_ids is None else target_ids
    q = points.to(index.flat.dtype) - index.centroid.to(index.flat.dtype)[tid][:, None, :]
    cur = _coarse_lookup(index, q, tid)
    cur = _greedy(index, q.reshape(-1, 3), cur.reshape(-1), 4 * _REFINE_STEPS).reshape(b, n)
    d2 = _sqdist(q, index.flat[cur]).to(points.dtype)
    return cur - (tid * index.points.shape[1])[:, None], d2


def _brute(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """Exact nearest neighbours by brute force. ``q``: ``b x n x 3``; ``tid``: ``b``."""
    m = index.points.shape[1]
    pc = index.flat.reshape(-1, m, 3)[tid].to(q.dtype)
    d = torch.cdist(q, pc)
    valid = torch.arange(m, device=q.device)[None, :] < index.lengths[tid][:, None]
    d.masked_fill_(~valid[:, None, :], float("inf"))
    return d.argmin(dim=2) + (tid * m)[:, None]


_ONES3: dict[tuple[torch.dtype, torch.device], Tensor] = {}

def _sqdist(a: Tensor, b: Tensor) -> Tensor:
    """Squared distances of matching rows, ``... x 3 -> ...`` (a GEMV is faster than sum)."""
    key = (a.dtype, a.device)
    if key not in _ONES3:
        _ONES3[key] = torch.ones(3, dtype=a.dtype, device=a.device)
    d = a - b
    d.square_()
    return d @ _ONES3[key]


def _metrics(
    d2: Tensor, valid: Tensor, lens: Tensor, gate2: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    inl = valid & (d2 <= gate2)
    cnt = inl.sum(1)
    w = inl.to(d2.dtype)
    sse = (d2 * w).sum(1)
    rmse = (sse / cnt.clamp_min(1).to(d2.dtype)).sqrt()
    fit = cnt.to(d2.dtype) / lens.to(d2.dtype)
    return w, cnt, rmse, fit


def _kabsch(x: Tensor, p: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted rigid fit ``R x + t ~ p``. ``x, p``: ``b x n x 3``; ``w``: ``b x n``."""
    ws = w.sum(1).clamp_min(1e-12)
    xw = x * w[..., None]
    mx = xw.sum(1) / ws[:, None]
    mp = (p * w[..., None]).sum(1) / ws[:, None]
    s = xw.transpose(1, 2) @ p - ws[:, None, None] * mx[:, :, None] * mp[:, None, :]
    r = _kabsch_rotation(s.to(torch.float64)).to(x.dtype)
    t = mp - (r @ mx[..., None])[..., 0]
    return r, t


_POLAR_DET = 1e-6  # det(S) / |S|_F^3 at or below this: SVD (reflections, near rank 2)
_POLAR_MAX_IT = 20  # scaled Newton needs about 5-9 iterations at det ratios above 1e-6
_POLAR_TOL = 1e-8  # Frobenius change of the iterate that ends the iterations (the last
# iterate's error is about its square: quadratic convergence)
# cofactors of a 3 x 3 matrix stored as 9 rows (row-major): cof = X[_A] * X[_B] - X[_C] * X[_D]
_COF = torch.tensor([[4, 5, 3, 7, 8, 6, 1, 2, 0], [8, 6, 7, 2, 0, 1, 5, 3, 4],
                     [5, 3, 4, 8, 6, 7, 2, 0, 1], [7, 8, 6, 1, 2, 0, 4, 5, 3]]).reshape(-1)


def _kabsch_rotation(s: Tensor) -> Tensor:
    """The rotation ``R`` maximising ``trace(R S)`` for cross-covariances ``S = sum x p^T``,
    ``b x 3 x 3`` (float64): ``R = V diag(1, 1, d) U^T`` with ``S = U Sigma V^T`` and
    ``d = sign det(V U^T)`` (Kabsch).

    Where ``det S`` is clearly positive, ``R`` is the orthogonal polar factor of ``S^T``,
    computed by Newton's iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling
    ``g = |det X|^(-1/3)`` and the closed-form 3 x 3 inverse (cofactors); the batch is
    stored as 9 rows of ``b`` entries, so each step is a few vectorised elementwise ops
    instead of one LAPACK SVD per matrix. Rows with ``det S <= 1e-6 |S|_F^3`` (a
    reflection is the best orthogonal fit, or the points are nearly planar or collinear,
    where the sign of ``det`` is not resolved) and rows the iteration has not settled on
    take the SVD as before.
    """
    b = s.shape[0]
    x = s.transpose(1, 2).reshape(b, 9)
    x = (x / torch.linalg.vector_norm(x, dim=1, keepdim=True).clamp_min(1e-300)).T  # 9 x b
    cof_idx = _COF.to(x.device)
    cof = x.index_select(0, cof_idx).view(4, 9, b)
    cof = cof[0] * cof[1] - cof[2] * cof[3]
    det = (x[:3] * cof[:3]).sum(0)  # along the first row: the cofactor expansion
    polar = det > _POLAR_DET
    out = torch.empty(b, 3, 3, dtype=s.dtype, device=s.device)
    rows = polar.nonzero().squeeze(1)
    if rows.numel():
        xp = x
        if rows.numel() < b:
            xp, cof, det = x[:, rows], cof[:, rows], det[rows]
        for _ in range(_POLAR_MAX_IT):
            g = det.pow(-1.0 / 3.0)
            nxt = torch.addcmul(xp * (0.5 * g), cof, (0.5 / (g * det)))
            change = (nxt - xp).square_().sum(0)
            xp = nxt
            if float(change.max()) <= _POLAR_TOL**2:
                break
            cof = xp.index_select(0, cof_idx).view(4, 9, -1)
            cof = cof[0] * cof[1] - cof[2] * cof[3]
            det = (xp[:3] * cof[:3]).sum(0)
        ok = change <= _POLAR_TOL**2
        out[rows[ok]] = xp[:, ok].T.reshape(-1, 3, 3)
        polar[rows[~ok]] = False
    rest = (~polar).nonzero().squeeze(1)
    if rest.numel():
        out[rest] = _kabsch_svd(s[rest])
    return out


def _det3(x: Tensor) -> Tensor:
    """Determinants of ``b x 3 x 3`` matrices (triple product of the columns)."""
    return (x[:, :, 0] * torch.linalg.cross(x[:, :, 1], x[:, :, 2], dim=1)).sum(1)


def _kabsch_svd(s: Tensor) -> Tensor:
    """:func:`_kabsch_rotation` by SVD, for every row."""
    u, _, vh = torch.linalg.svd(s)
    v = vh.transpose(1, 2)
    det = _det3(v @ u.transpose(1, 2))  # +-1
    v = torch.cat([v[..., :2], v[..., 2:] * torch.where(det < 0, -1.0, 1.0)[:, None, None]], -1)
    return v @ u.transpose(1, 2)


def _log_so3(r: Tensor) -> Tensor:
    """Rotation vectors of rotation matrices ``b x 3 x 3`` (angles below pi)."""
    cos = ((r.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    ang = torch.acos(cos)
    v = torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    scale = torch.where(ang > 1e-6, ang / (2 * torch.sin(ang).clamp_min(1e-12)), 0.5)
    return v * scale[:, None]


def _rodrigues(w: Tensor) -> Tensor:
    """Rotation matrices of rotation vectors ``b x 3``: ``cos I + sin K + (1 - cos) a a^T``
    (``K`` the cross-product matrix of the unit axis ``a``; ``K^2 = a a^T - I``)."""
    ang = w.norm(dim=1, keepdim=True)
    axis = w / ang.clamp_min(1e-12)
    x, y, z = axis.unbind(1)
    o = torch.zeros_like(x)
    s, c = ang.sin()[..., None], ang.cos()[..., None]
    k = torch.stack([o, -z, y, z, o, -x, -y, x, o], 1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return (axis[:, :, None] * axis[:, None, :]).mul_(1 - c).add_(k.mul_(s)).add_(eye * c)


def _plane_step(
    y: Tensor, p: Tensor, nq: Tensor, w: Tensor, r: Tensor, t: Tensor
) -> tuple[Tensor, Tensor]:
    """One linearised point-to-plane update of ``(r, t)`` given moved points ``y``, matches
    ``p`` with normals ``nq`` (all ``b x n x 3``) and weights ``w``.

    Works on ``b x 3 x n`` (coordinate-major) copies, so the cross products and residuals
    are contiguous row operations and the normal equations one batched GEMM."""
    res = ((y - p) * nq).sum(-1) * w  # b x n
    y = y.transpose(1, 2).contiguous()
    nt = nq.transpose(1, 2).contiguous()
    y0, y1, y2 = y.unbind(1)
    n0, n1, n2 = nt.unbind(1)
    jac = torch.stack([y1 * n2 - y2 * n1, y2 * n0 - y0 * n2, y0 * n1 - y1 * n0, n0, n1, n2], 1)
    jw = jac * w[:, None, :]  # b x 6 x n
    a = (jw @ jac.transpose(1, 2)).to(torch.float64)
    b = (jw @ res[..., None])[..., 0].to(torch.float64)
    lam = 1e-9 * a.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-18)
    a = a + lam[:, None, None] * torch.eye(6, dtype=torch.float64, device=y.device)
    d = -torch.linalg.solve(a, b).to(y.dtype)
    dr = _rodrigues(d[:, :3])
    return dr @ r, (dr @ t[..., None])[..., 0] + d[:, 3:]


def icp(
    source: Tensor | Sequence[Any],
    target: Tensor | Sequence[Any] | TargetIndex,
    max_iterations: int = 30,
    tolerance: float = 1e-6,
    max_correspondence_distance: float | None = None,
    *,
    source_lengths: Tensor | Sequence[int] | None = None,
    target_lengths: Tensor | Sequence[int] | None = None,
    target_ids: Tensor | Sequence[int] | None = None,
    init_rotation: Tensor | None = None,
    init_translation: Tensor | None = None,
    exact: bool = False,
    dtype: torch.dtype | None = torch.float32,
    matching: str = "exact",
    method: str = "point_to_point",
    acceleration: float = 4.0,
    coarse_points: int | None = _COARSE_POINTS,
    backend: str = "auto",
) -> ICPResult:
    """Aligns each source cloud onto its target by point-to-point ICP, all pairs at once.

    Example::

        res = icp(patches, subsets, max_correspondence_distance=0.01)
        moved = transform_points(patches, res.rotation, res.translation)

    Args:
        source: ``B x n x 3`` padded sources (with ``source_lengths``) or a sequence of
            ``n_b x 3`` clouds; at least 3 points each.
        target: ``B x m x 3`` (or a sequence of ``B`` clouds), one target per pair; or ``T``
            targets shared through ``target_ids``; or a prebuilt :class:`TargetIndex`.
        max_iterations: the most rigid fits per pair.
        tolerance: stop a pair when fitness and inlier RMSE both change by less than this.
        max_correspondence_distance: correspondences farther apart are rejected (outliers);
            ``None`` keeps all.
        source_lengths: ``B`` valid points of each padded source.
        target_lengths: ``T`` valid points of each padded target.
        target_ids: ``B`` long, the target of each pair (``None``: pair ``b`` uses target
            ``b``, so ``T`` must equal ``B``).
        init_rotation: ``B x 3 x 3`` (or ``3 x 3``) initial rotation; identity by default.
        init_translation: ``B x 3`` (or ``3``) initial translation; zero by default.
        exact: measure the final correspondences by brute force instead of graph descent.
        matching: ``"exact"`` (greedy descent on the 16-NN graph: matches agree with a
            brute-force search, residuals with Open3D's) or ``"fast"`` (the 8-NN graph:
            occasionally stuck at a near neighbour; in the benchmark, since matches are
            re-checked only after a move, about 10% faster at a 3.7% higher residual).
        method: ``"point_to_point"`` (Kabsch fit) or ``"point_to_plane"`` (one linearised
            Gauss-Newton step per iteration on the distances to the matched points'
            tangent planes; needs a :class:`TargetIndex` built with ``target_normals``).
            ``rmse`` is the point-to-point inlier RMSE either way.
        acceleration: over-relaxation factor: when a pair's rigid update points the same way
            as its previous one (cosine above 0.9 in (rotation vector x source radius,
            translation)), the update is scaled by this factor, until the pair's RMSE
            first rises. ``1`` gives plain ICP (the iterates of Open3D, step for step);
            the default 4 needed about 20% fewer iterations and reached lower residuals
            in the benchmark.
        coarse_points: coarse-to-fine: the iterations run first on at most this many points
            of each source (a fixed spatial hash picks them, so the choice does not depend
            on point order), until that pair's stopping rule is met on them, then on all
            points from there until the rule (with ``tolerance``) is met again; the coarse
            stage stops at 10x ``tolerance``; ``rmse``, ``fitness`` and the
            stopping rule of the result are those on all points, and ``iterations`` counts
            the rigid fits of both stages (together at most ``max_iterations``). Sources
            with at most this many points run every iteration on all of them, as do all
            sources with ``None`` or 0. The default, 96, cut the benchmark's CPU time by
            about 10% at a 1% lower mean residual (the fine stage starts afresh from a
            good transform), with the same basin of convergence in the tests.
        dtype: working precision (float32 by default: coordinates are centred per cloud,
            so float32 resolves nanometres on objects of centimetres); ``None`` uses the
            inputs' dtype. Results come back in the source's dtype. The ``"numba"``
            backend always works in float64.
        backend: ``"torch"`` (every pair in lock step, vectorised tensor operations; any
            device), ``"numba"`` (the same algorithm compiled, one pair at a time; CPU
            only; see :mod:`hgrasp_torch.perception._icp_numba`) or ``"auto"`` (Numba on
            the CPU, torch elsewhere). On a CPU the compiled loop is several times faster
            for Algorithm 1's many small pairs (``benchmarks/bench_candidates.py``).

    Returns:
        :class:`ICPResult` in the source's dtype, on its device.

    Raises:
        ShapeError: inconsistent batch sizes or shapes.
        PointCloudError: empty, non-finite or too small clouds (fewer than 3 points).
        InputError: bad iteration count, tolerance, gate or target ids.
    """

    kw = dict(
        source_lengths=source_lengths, target_lengths=target_lengths, target_ids=target_ids,
        exact=exact, dtype=dtype, matching=matching, method=method,
        acceleration=acceleration, backend=backend,
    )
    if coarse_points is not None and (
        int(coarse_points) != coarse_points or coarse_points < 0 or 0 < coarse_points < 3
    ):
        raise InputError(f"icp: expected coarse_points >= 3, 0 or None, got {coarse_points}")
    if not coarse_points or int(max_iterations) != max_iterations or max_iterations < 3:
        return _icp_core(
            source, target, max_iterations, tolerance, max_correspondence_distance,
            init_rotation=init_rotation, init_translation=init_translation, **kw,
        )
    if not tolerance >= 0:
        raise InputError(f"icp: expected tolerance >= 0, got {tolerance}")
    x_pad, xl = pad_clouds(source, source_lengths, name="source", min_points=3)
    k = int(coarse_points)
    big = xl > k  # pairs with at most k points run every iteration on all of them
    bsz = x_pad.shape[0]
    try:
        tid = (torch.arange(bsz, device=x_pad.device) if target_ids is None
               else torch.as_tensor(target_ids, device=x_pad.device).reshape(bsz))
        r0 = None if init_rotation is None else torch.as_tensor(init_rotation).expand(bsz, 3, 3)
        t0 = None if init_translation is None else torch.as_tensor(init_translation).expand(bsz, 3)
    except RuntimeError:
        r0 = t0 = tid = None
    if not bool(big.any()) or tid is None or tid.is_floating_point():
        # nothing to coarsen, or malformed ids / initial transforms: the core reports them
        return _icp_core(
            source, target, max_iterations, tolerance, max_correspondence_distance,
            init_rotation=init_rotation, init_translation=init_translation, **kw,
        )
    if not isinstance(target, TargetIndex):
        target = build_target_index(target, target_lengths)  # shared by both stages
    t_count = target.num_targets
    if (target_ids is None and t_count != bsz) or bool(((tid < 0) | (tid >= t_count)).any()):
        return _icp_core(  # raises the core's typed error
            source, target, max_iterations, tolerance, max_correspondence_distance,
            init_rotation=init_rotation, init_translation=init_translation, **kw,
        )
    wdt = x_pad.dtype if dtype is None else dtype

    def part(sel: Tensor | None, coarse: bool) -> ICPResult:
        x, ln, ids = (x_pad, xl, tid) if sel is None else (x_pad[sel], xl[sel], tid[sel])
        ri = None if r0 is None else (r0 if sel is None else r0[sel])
        ti = None if t0 is None else (t0 if sel is None else t0[sel])
        kp = {**kw, "source_lengths": ln, "target_ids": ids}
        if not coarse:
            return _icp_core(x, target, max_iterations, tolerance, max_correspondence_distance,
                             init_rotation=ri, init_translation=ti, **kp)
        sub, sub_len = subsample(x, ln, k)
        first = _icp_core(
            sub, target, int(max_iterations) - 2, _COARSE_TOL * tolerance,
            max_correspondence_distance, init_rotation=ri, init_translation=ti,
            **{**kp, "source_lengths": sub_len, "exact": False},
        )
        second = _icp_core(
            x, target, max_iterations, tolerance, max_correspondence_distance,
            init_rotation=first.rotation.to(wdt), init_translation=first.translation.to(wdt),
            _caps=int(max_iterations) - first.iterations, **kp,
        )
        return second._replace(iterations=first.iterations + second.iterations)

    if bool(big.all()):
        return part(None, True)
    hi, lo = big.nonzero().squeeze(1), (~big).nonzero().squeeze(1)
    res_hi, res_lo = part(hi, True), part(lo, False)
    merged = []
    for a_hi, a_lo in zip(res_hi, res_lo, strict=True):
        out = a_hi.new_empty((bsz, *a_hi.shape[1:]))
        out[hi], out[lo] = a_hi, a_lo
        merged.append(out)
    return ICPResult(*merged)


def subsample(x: Tensor, lens: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """At most ``k`` valid points of each padded cloud ``b x n x 3``, chosen by an integer
    hash of their coordinates (quantised to 1e-5), so independent of point order and the
    same on any device. Returns ``b x k x 3`` and ``b`` lengths."""
    b, n, _ = x.shape
    qv = torch.floor(x.detach().to(torch.float64) * 1e5).to(torch.long)
    h = qv[..., 0] * 73856093 ^ qv[..., 1] * 19349663 ^ qv[..., 2] * 83492791
    h = (h * 2654435761) & 0xFFFFFFFF
    h = h.to(torch.float64)
    valid = torch.arange(n, device=x.device)[None, :] < lens[:, None]
    h = h.masked_fill(~valid, float("inf"))
    idx = torch.topk(h, k, dim=1, largest=False, sorted=False).indices  # b x k
    idx = idx.sort(dim=1).values  # keeps the relative order of the points (cosmetic)
    out = x.gather(1, idx[..., None].expand(b, k, 3))
    return out, lens.clamp_max(k)


def _icp_core(
    source: Tensor | Sequence[Any],
    target: Tensor | Sequence[Any] | TargetIndex,
    max_iterations: int = 30,
    tolerance: float = 1e-6,
    max_correspondence_distance: float | None = None,
    *,
    source_lengths: Tensor | Sequence[int] | None = None,
    target_lengths: Tensor | Sequence[int] | None = None,
    target_ids: Tensor | Sequence[int] | None = None,
    init_rotation: Tensor | None = None,
    init_translation: Tensor | None = None,
    exact: bool = False,
    dtype: torch.dtype | None = torch.float32,
    matching: str = "exact",
    method: str = "point_to_point",
    acceleration: float = 4.0,
    backend: str = "auto",
    _caps: Tensor | None = None,
) -> ICPResult:
    """The body of :func:`icp` (``_caps``: per-pair iteration caps, at most ``max_iterations``)."""
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise InputError(f"icp: expected max_iterations >= 1, got {max_iterations}")
    if not tolerance >= 0:
        raise InputError(f"icp: expected tolerance >= 0, got {tolerance}")
    if max_correspondence_distance is not None and not max_correspondence_distance > 0:
        raise InputError(
            f"icp: expected max_correspondence_distance > 0 or None, got "
            f"{max_correspondence_distance}"
        )
    if not acceleration >= 1.0:
        raise InputError(f"icp: expected acceleration >= 1, got {acceleration}")
    accel = float(acceleration)
    if matching not in ("exact", "fast"):
        raise InputError(f"icp: expected matching 'exact' or 'fast', got {matching!r}")
    near = matching == "fast"
    if method not in ("point_to_point", "point_to_plane"):
        raise InputError(
            f"icp: expected method 'point_to_point' or 'point_to_plane', got {method!r}"
        )
    x_pad, xl = pad_clouds(source, source_lengths, name="source", min_points=3)
    compiled = use_numba(backend, x_pad.device)
    index = (
        target if isinstance(target, TargetIndex) else build_target_index(target, target_lengths)
    )
    plane = method == "point_to_plane"
    if plane and index.normals is None:
        raise InputError(
            "icp: point_to_plane needs target normals; pass a TargetIndex built with "
            "build_target_index(target, lengths, target_normals)"
        )
    if index.device != x_pad.device:
        raise InputError(
            f"icp: source is on {x_pad.device} but target on {index.device}; move both to "
            f"the same device"
        )
    out_dtype = x_pad.dtype
    wdt = torch.promote_types(x_pad.dtype, index.dtype) if dtype is None else dtype
    if compiled:
        wdt = torch.float64
    dev = x_pad.device
    b, n, _ = x_pad.shape
    t_count = index.num_targets
    if target_ids is None:
        if t_count != b:
            raise ShapeError(
                f"icp: {b} sources but {t_count} targets; pass one target per source or "
                f"target_ids (B indices into the targets)"
            )
        tid = torch.arange(b, device=dev)
    else:
        tid = torch.as_tensor(target_ids, device=dev).reshape(-1)
        if tid.is_floating_point() or tid.shape[0] != b:
            raise ShapeError(
                f"icp: expected target_ids of {b} integers, got shape {tuple(tid.shape)} "
                f"and dtype {tid.dtype}"
            )
        tid = tid.to(torch.long)
        if bool(((tid < 0) | (tid >= t_count)).any()):
            raise InputError(
                f"icp: target_ids must lie in [0, {t_count}), got min {int(tid.min())}, "
                f"max {int(tid.max())}"
            )
    r0 = torch.eye(3, dtype=wdt, device=dev).expand(b, 3, 3)
    t0 = torch.zeros(b, 3, dtype=wdt, device=dev)
    if init_rotation is not None:
        r0 = torch.as_tensor(init_rotation, dtype=wdt, device=dev)
        if r0.shape[-2:] != (3, 3) or r0.dim() not in (2, 3):
            raise ShapeError(f"icp: expected init_rotation B x 3 x 3, got {tuple(r0.shape)}")
        r0 = r0.expand(b, 3, 3)
    if init_translation is not None:
        t0 = torch.as_tensor(init_translation, dtype=wdt, device=dev)
        if t0.shape[-1] != 3 or t0.dim() not in (1, 2):
            raise ShapeError(f"icp: expected init_translation B x 3, got {tuple(t0.shape)}")
        t0 = t0.expand(b, 3)
    if not (bool(torch.isfinite(r0).all()) and bool(torch.isfinite(t0).all())):
        # (the kernels index grids by the moved points: they must never see a NaN)
        raise PointCloudError("icp: the initial transform has non-finite values")
    gate2 = float("inf") if max_correspondence_distance is None else float(
        max_correspondence_distance
    ) ** 2

    x = x_pad.to(wdt)
    valid_all = torch.arange(n, device=dev)[None, :] < xl[:, None]
    cx = (x * valid_all[..., None]).sum(1) / xl[:, None].to(wdt)
    xc = torch.where(valid_all[..., None], x - cx[:, None, :], torch.zeros((), dtype=wdt))
    ct = index.centroid.to(wdt)[tid]
    flat = index.flat.to(wdt)
    if flat.dtype != index.flat.dtype and not compiled:
        index = TargetIndex(
            **{
                **index.__dict__,
                "flat": flat,
                "rows": index.rows.to(wdt),
                "rows_near": index.rows_near.to(wdt),
                "inv_sep": None if index.inv_sep is None else index.inv_sep.to(wdt),
            }
        )
    # internal transform maps centred source to centred target: y - ct = R (x - cx) + ti
    ti0 = t0 - ct + (r0 @ cx[..., None])[..., 0]
    caps = (
        torch.full((b,), int(max_iterations), dtype=torch.long, device=dev)
        if _caps is None else _caps.to(dev).clamp(1, int(max_iterations))
    )
    if compiled:
        out_r, out_t, out_rmse, out_fit, out_conv, out_it = numba_loop(
            index, xc, xl, tid, r0, ti0, caps, int(max_iterations), float(tolerance), gate2,
            accel, plane, near,
        )
    else:
        out_r, out_t, out_rmse, out_fit, out_conv, out_it = _torch_loop(
            index, flat, xc, valid_all, xl, tid, r0, ti0, caps, int(max_iterations),
            float(tolerance), gate2, accel, plane, near, wdt,
        )
    return _finish(index, flat, xc, cx, ct, valid_all, xl, tid, out_r, out_t, out_rmse,
                   out_fit, out_conv, out_it, gate2, exact, out_dtype)


def _torch_loop(
    index: TargetIndex, flat: Tensor, xc: Tensor, valid_all: Tensor, xl: Tensor, tid: Tensor,
    r0: Tensor, ti0: Tensor, cap_a: Tensor, max_iterations: int, tolerance: float,
    gate2: float, accel: float, plane: bool, near: bool, wdt: torch.dtype,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The torch core's iterations: every pair in lock step (see the module docstring)."""
    dev = xc.device
    b, n, _ = xc.shape
    out_r = torch.empty(b, 3, 3, dtype=wdt, device=dev)
    out_t = torch.empty(b, 3, dtype=wdt, device=dev)
    out_rmse = torch.zeros(b, dtype=wdt, device=dev)
    out_fit = torch.zeros(b, dtype=wdt, device=dev)
    out_conv = torch.zeros(b, dtype=torch.bool, device=dev)
    out_it = torch.zeros(b, dtype=torch.long, device=dev)

    # working set
    ids = torch.arange(b, device=dev)
    xa, va, la, ta = xc, valid_all, xl, tid
    ra, tra = r0.clone(), ti0.clone()
    inv_cell = index.local_inv_cell.to(wdt)[tid]
    y = transform_points(xa, ra, tra)
    it = torch.zeros(b, dtype=torch.long, device=dev)
    # first matches: coarse grid, then greedy descent on the 16-NN graph
    cur = _coarse_lookup(index, y, ta)
    cur = _greedy(index, y.reshape(-1, 3), cur.reshape(-1), _REFINE_STEPS).reshape(b, n)
    p = flat[cur]
    w, cnt, rmse, fit = _metrics(_sqdist(y, p), va, la, gate2)

    settled = torch.zeros(b, dtype=torch.bool, device=dev)
    spacing_a = index.spacing.to(wdt)[tid]
    prev_delta = torch.zeros(b, 6, dtype=wdt, device=dev)
    accel_ok = torch.ones(b, dtype=torch.bool, device=dev)
    radius_a = (xa.norm(dim=-1) * va).amax(1)  # rotation-to-length scale per source
    # per point: how far it may move before its match must be checked again (settled pairs)
    slack = torch.full((b, n), float("-inf"), dtype=wdt, device=dev)
    eps_a = _MARGIN_EPS * spacing_a  # float32 rounding allowance on the margins
    for _ in range(int(max_iterations)):
        failed = cnt < 3
        ok = ~failed
        if plane:
            nq = index.normals.to(wdt).index_select(0, cur.reshape(-1)).reshape(-1, n, 3)
            r_new, t_new = _plane_step(y, p, nq, w, ra, tra)  # y: the current moved points
        else:
            r_new, t_new = _kabsch(xa, p, w)
        if accel > 1.0:
            # over-relaxation: when the last two updates point the same way, go further
            w_inc = _log_so3(r_new @ ra.transpose(1, 2))
            d_t = t_new - tra
            delta = torch.cat([w_inc * radius_a[:, None], d_t], 1)
            cosang = (delta * prev_delta).sum(1) / (
                delta.norm(dim=1) * prev_delta.norm(dim=1)
            ).clamp_min(1e-30)
            boost = (ok & (cosang > _ACCEL_COS) & accel_ok).nonzero().squeeze(1)
            if boost.numel():  # only the boosted rows' rotations are rebuilt
                r_new[boost] = _rodrigues(w_inc[boost] * accel) @ ra[boost]
                t_new[boost] = tra[boost] + accel * d_t[boost]
            prev_delta = torch.where(ok[:, None], delta, prev_delta)
        y_prev = y
        ra = torch.where(ok[:, None, None], r_new, ra)
        tra = torch.where(ok[:, None], t_new, tra)
        it = it + ok.to(torch.long)
        y = transform_points(xa, ra, tra)
        all_settled = bool(settled.all())
        if not all_settled:
            # unsettled pairs: one lookup in the local grid of the previous match ...
            uns = None if not bool(settled.any()) else (~settled).nonzero().squeeze(1)
            yu, cu, pu, iu = (
                (y, cur, p, inv_cell) if uns is None
                else (y[uns], cur[uns], p[uns], inv_cell[uns])
            )
            cu, far = _local_step(index, yu, cu, pu, iu)
            if bool(far.any()):
                # ... queries that moved beyond it continue by greedy descent
                rows = far.reshape(-1).nonzero().squeeze(1)
                qf = yu.reshape(-1, 3).index_select(0, rows)
                cf = _greedy(index, qf, cu.reshape(-1).index_select(0, rows), _FAR_STEPS, True)
                cu = cu.reshape(-1).index_copy(0, rows, cf).reshape(cu.shape)
            cur = cu if uns is None else cur.index_copy(0, uns, cu)
        if all_settled or bool(settled.any()):
            # settled pairs: every match is checked against its graph neighbours (early on,
            # while the residual still drops fast, the lookup suffices), except where the
            # point has moved, since its last check, by less than its distance then to the
            # nearest bisector plane of its match and a neighbour: the check would keep it.
            slack = slack - _sqdist(y, y_prev).sqrt_()
            need = slack < 0
            need &= va
            if not all_settled:
                need &= settled[:, None]
            rows = need.reshape(-1).nonzero().squeeze(1)
            if rows.numel():
                cn, gap = _greedy(
                    index, y.reshape(-1, 3).index_select(0, rows),
                    cur.reshape(-1).index_select(0, rows), _KEEP_STEPS, near, margin=True,
                )
                cur = cur.reshape(-1).index_copy(0, rows, cn).reshape(cur.shape)
                gap = gap.sub_(eps_a.repeat_interleave(n).index_select(0, rows))
                slack = slack.reshape(-1).index_copy(0, rows, gap).reshape(slack.shape)
        p = flat.index_select(0, cur.reshape(-1)).reshape(cur.shape[0], n, 3)
        prev_rmse, prev_fit = rmse, fit
        w, cnt, rmse, fit = _metrics(_sqdist(y, p), va, la, gate2)
        crit = ((rmse - prev_rmse).abs() < tolerance) & ((fit - prev_fit).abs() < tolerance)
        crit = crit & settled  # the rule counts only on checked matches
        if accel > 1.0:
            accel_ok = accel_ok & ~(rmse > prev_rmse)  # an overshoot ends acceleration
        settled = settled | ((rmse - prev_rmse).abs() < _SETTLE * spacing_a)
        done_conv = crit & ok
        done = done_conv | failed | (ok & (it >= cap_a))
        if bool(done.any()):
            sel = ids[done]
            out_r[sel], out_t[sel], out_rmse[sel], out_fit[sel] = (
                ra[done], tra[done], rmse[done], fit[done]
            )
            out_conv[sel] = done_conv[done]
            out_it[sel] = it[done]
            keep = ~done
            if not bool(keep.any()):
                break
            ids, xa, va, la, ta = ids[keep], xa[keep], va[keep], la[keep], ta[keep]
            ra, tra, cur, p, w, cnt = ra[keep], tra[keep], cur[keep], p[keep], w[keep], cnt[keep]
            rmse, fit, it, inv_cell = rmse[keep], fit[keep], it[keep], inv_cell[keep]
            settled, spacing_a, cap_a = settled[keep], spacing_a[keep], cap_a[keep]
            slack, eps_a, radius_a, y = slack[keep], eps_a[keep], radius_a[keep], y[keep]
            if accel > 1.0:
                prev_delta, accel_ok = prev_delta[keep], accel_ok[keep]
    return out_r, out_t, out_rmse, out_fit, out_conv, out_it


def _finish(
    index: TargetIndex, flat: Tensor, xc: Tensor, cx: Tensor, ct: Tensor, valid_all: Tensor,
    xl: Tensor, tid: Tensor, out_r: Tensor, out_t: Tensor, out_rmse: Tensor, out_fit: Tensor,
    out_conv: Tensor, out_it: Tensor, gate2: float, exact: bool, out_dtype: torch.dtype,
) -> ICPResult:
    """Back to original coordinates (and the brute-force re-measure of ``exact``)."""
    rot = out_r
    # back to original coordinates: t = ti + ct - R cx
    trans = out_t + ct - (rot @ cx[..., None])[..., 0]
    if exact:
        y = transform_points(xc, rot, out_t)
        cur = _brute(index, y, tid)
        d2 = _sqdist(y, flat[cur])
        _, _, out_rmse, out_fit = _metrics(d2, valid_all, xl, gate2)
    if not bool(torch.isfinite(rot).all()):
        raise PointCloudError(
            "icp: the rigid fit produced non-finite values; check for degenerate clouds"
        )
    return ICPResult(
        rotation=rot.to(out_dtype),
        translation=trans.to(out_dtype),
        rmse=out_rmse.to(out_dtype),
        converged=out_conv,
        fitness=out_fit.to(out_dtype),
        iterations=out_it,
    )
