"""The spatial index of ICP's targets and the nearest-neighbour search on it.

:func:`build_target_index` prepares the index once per set of targets;
:func:`nearest_neighbors` answers one batch of queries with it; the search steps that
:func:`hgrasp_torch.perception.icp.icp` takes at every iteration (a coarse-grid lookup for
the first matches, a local-grid lookup warm-started from the previous match, greedy descent
on the k-NN graph, and brute force for checking) are the public functions below.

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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from hgrasp_torch.exceptions import ShapeError
from hgrasp_torch.perception.cloud import pad_clouds

__all__ = [
    "IndexedTargets",
    "REFINE_STEPS",
    "TargetIndex",
    "brute_force_neighbors",
    "build_target_index",
    "coarse_lookup",
    "greedy_descent",
    "local_lookup",
    "nearest_neighbors",
    "squared_distances",
]

_K_LOCAL = 16  # neighbours considered when filling a point's local grid
_K_GRAPH = 16  # neighbours per greedy-descent step ("exact" matching)
_K_NEAR = 8  # neighbours per greedy-descent step ("fast" matching)
_G = 5  # local grid cells per axis
_LOCAL_CELL = 0.5  # local cell edge in units of the target's median point spacing
_G0 = 12  # coarse grid cells per axis (first correspondence only)
#: the most greedy steps for the first matches (ICP's; nearest_neighbors takes 4x as many)
REFINE_STEPS = 8
_CHUNK = 1024


class IndexedTargets:
    """What every index of ICP targets exposes: its ``T x m x 3`` padded ``points`` and,
    from them, the number of targets, the device and the dtype."""

    points: Tensor

    @property
    def num_targets(self) -> int:
        return int(self.points.shape[0])

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def dtype(self) -> torch.dtype:
        return self.points.dtype


@dataclass(frozen=True, eq=False)
class TargetIndex(IndexedTargets):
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


def coarse_lookup(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """Flat index of a near point for each query. ``q``: ``b x n x 3``; ``tid``: ``b``."""
    return _coarse_flat(index, q.reshape(-1, 3), tid.repeat_interleave(q.shape[1])).reshape(
        q.shape[:2]
    )


def _coarse_flat(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """As :func:`coarse_lookup` for ``r x 3`` queries with ``r`` target ids."""
    lo = index.coarse_lo.to(q.dtype).index_select(0, tid)
    inv = index.coarse_inv_cell.to(q.dtype).index_select(0, tid)
    c = ((q - lo) * inv).floor_().clamp_(0, _G0 - 1).to(torch.long)
    lin = (c[:, 0] * _G0 + c[:, 1]) * _G0 + c[:, 2] + tid * _G0**3
    return index.coarse_table.index_select(0, lin)


def local_lookup(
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
    d0 = squared_distances(index.flat.index_select(0, two[:, 0]), qf)
    d1 = squared_distances(index.flat.index_select(0, two[:, 1]), qf)
    pick = (d1 < d0).to(torch.long)
    return two.gather(1, pick[:, None]).reshape(lin.shape), far


_CELL_W: dict[tuple[torch.dtype, torch.device], Tensor] = {}


def greedy_descent(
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
    cur = coarse_lookup(index, q, tid)
    cur = greedy_descent(index, q.reshape(-1, 3), cur.reshape(-1), 4 * REFINE_STEPS).reshape(b, n)
    d2 = squared_distances(q, index.flat[cur]).to(points.dtype)
    return cur - (tid * index.points.shape[1])[:, None], d2


def brute_force_neighbors(index: TargetIndex, q: Tensor, tid: Tensor) -> Tensor:
    """Exact nearest neighbours by brute force. ``q``: ``b x n x 3``; ``tid``: ``b``."""
    m = index.points.shape[1]
    pc = index.flat.reshape(-1, m, 3)[tid].to(q.dtype)
    d = torch.cdist(q, pc)
    valid = torch.arange(m, device=q.device)[None, :] < index.lengths[tid][:, None]
    d.masked_fill_(~valid[:, None, :], float("inf"))
    return d.argmin(dim=2) + (tid * m)[:, None]


_ONES3: dict[tuple[torch.dtype, torch.device], Tensor] = {}

def squared_distances(a: Tensor, b: Tensor) -> Tensor:
    """Squared distances of matching rows, ``... x 3 -> ...`` (a GEMV is faster than sum)."""
    key = (a.dtype, a.device)
    if key not in _ONES3:
        _ONES3[key] = torch.ones(3, dtype=a.dtype, device=a.device)
    d = a - b
    d.square_()
    return d @ _ONES3[key]
