"""Algorithm 1: potential grasp locations by ICP against the contact database (eq. 4, 5, 9).

For ``N`` random seed points of the target cloud, the subset ``P_i`` is the cloud's points
within ``subset_scale * r`` of the seed, where ``r`` is the largest radius of the stored
patches of the grasp type (distance from a patch's centroid to its farthest point): the
subsets are "neighbourhoods sized like the patches". Every patch ``C_j`` is aligned onto
every subset ``P_i`` by :func:`~hgrasp_torch.perception.icp.icp` in one batched call (the
subsets are the shared targets), from ``yaw_hypotheses`` initial rotations about the world
z axis with the patch centroid moved onto the subset centroid. The residual of a pair is a
truncated point-to-plane RMSE at the ICP result: each moved patch point contributes its
squared distance to the tangent plane of its nearest cloud point, or ``gate^2`` when that
point is farther than the gate (so a patch that only half overlaps does not look good).
Point-to-plane distances make the ranking reflect shape, not the sampling noise of two
independently sampled clouds (point-to-point residuals of a correct and a wrong placement
on a smooth object differ by less than that noise). ``j* = argmin_j`` over patches and
hypotheses. With ``refine=True`` (default) each subset's winner is then polished by point-to-plane
ICP against the whole cloud (no subset boundary to slide against, no bias from the two
clouds' different sampling) and re-scored there. The estimated contact region of each finger
is the set of cloud points within ``region_radius`` of the moved finger patch (a point near
two fingers' patches goes to the nearer), and the context of eq. 9 is, for each configured
finger, the region's centre (mean of its points) and normal (normalised mean of the cloud
normals there, pointing out of the object): ``s = [x_f1, n_f1, x_f2, n_f2, ...]``, 6 numbers
per finger (12 for the paper's thumb and index).

The cloud is put in a canonical (lexicographic) order before seeds are drawn, so the
result does not depend on the order of the input points (``seeds`` and ``region_masks``
refer to the caller's order).

Degenerate candidates, where a configured finger's region has no points (the moved patch
lies off the observed surface, e.g. behind a partial view), are dropped;
:attr:`GraspCandidates.num_dropped` says how many. A database with no patch of the grasp
type that has all configured fingers gives an empty result (``N = 0`` rows), not an error,
so a learner can simply skip that grasp type.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from hgrasp_torch.environment import FINGERS, GraspType
from hgrasp_torch.exceptions import InputError
from hgrasp_torch.perception.cloud import as_cloud, estimate_normals, knn
from hgrasp_torch.perception.database import ContactDatabase, ContactPatch
from hgrasp_torch.perception.icp import (
    build_target_index,
    icp,
    nearest_neighbors,
    transform_points,
)

__all__ = ["GraspCandidates", "find_grasp_candidates", "context_dim"]


def context_dim(fingers: Sequence[str]) -> int:
    """Length of the context of eq. 9 for these fingers (6 per finger)."""
    return 6 * len(fingers)


@dataclass(frozen=True, eq=False)
class GraspCandidates:
    """Candidates found by :func:`find_grasp_candidates`, ``N`` rows (degenerate ones dropped).

    Attributes:
        contexts: ``N x 6F`` contexts of eq. 9, world frame.
        residuals: ``N`` truncated point-to-plane residual of the best patch (metres).
        patch_index: ``N`` long, j* (index into ``database.patches(grasp_type)``).
        rotation: ``N x 3 x 3`` and translation ``N x 3``: ``R @ x + t`` moves patch j*
            (its stored frame) onto the cloud.
        translation: see ``rotation``.
        centers: ``N x F x 3`` region centres per finger.
        normals: ``N x F x 3`` unit region normals per finger.
        region_masks: ``N x F x n`` bool, which cloud points form each finger's region.
        seeds: ``N`` long, the seed point of each subset.
        fitness: ``N`` ICP inlier fraction of the best pair.
        fingers: the ``F`` configured fingers.
        grasp_type: the grasp type searched.
        num_dropped: candidates dropped because a finger region was empty.
    """

    contexts: Tensor
    residuals: Tensor
    patch_index: Tensor
    rotation: Tensor
    translation: Tensor
    centers: Tensor
    normals: Tensor
    region_masks: Tensor
    seeds: Tensor
    fitness: Tensor
    fingers: tuple[str, ...]
    grasp_type: GraspType
    num_dropped: int

    def __len__(self) -> int:
        return int(self.contexts.shape[0])

    def region(self, i: int, finger: str, cloud: Tensor) -> Tensor:
        """``k x 3`` cloud points of candidate ``i``'s region for ``finger``."""
        return cloud[self.region_masks[i, self.fingers.index(finger)]]


def _lexsort(p: Tensor) -> Tensor:
    """Permutation sorting ``n x 3`` points by x, then y, then z."""
    idx = torch.argsort(p[:, 2], stable=True)
    idx = idx[torch.argsort(p[idx, 1], stable=True)]
    return idx[torch.argsort(p[idx, 0], stable=True)]


def _yaw(angles: Tensor) -> Tensor:
    c, s = angles.cos(), angles.sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack(
        [torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)],
        -2,
    )


def _plane_score(
    src: Tensor,
    valid: Tensor,
    lengths: Tensor,
    rot: Tensor,
    trans: Tensor,
    index: Any,
    tid: Tensor,
    targets: Tensor,
    target_normals: Tensor,
    gate: float,
) -> Tensor:
    """Truncated point-to-plane RMSE of moved sources, ``B``.

    ``src``: ``B x P x 3`` (``valid``, ``lengths``), moved by ``rot`` / ``trans``; each
    point's nearest point in target ``tid`` (``targets``, ``target_normals``: ``T x m x 3``)
    gives its distance to that point's tangent plane, or ``gate`` beyond the gate.
    """
    moved = transform_points(src, rot, trans)
    nn_idx, nn_d2 = nearest_neighbors(index, moved, tid)
    n_at = target_normals[tid[:, None], nn_idx]
    p_at = targets[tid[:, None], nn_idx]
    plane = ((moved - p_at) * n_at).sum(-1)
    g2 = torch.full((), gate**2, dtype=moved.dtype, device=moved.device)
    sq = torch.where(valid & (nn_d2 <= gate**2), plane.square(), g2)
    sq = torch.where(valid, sq, torch.zeros_like(g2))
    return (sq.sum(1) / lengths.to(moved.dtype)).sqrt()


def _empty(cloud: Tensor, fingers: tuple[str, ...], g: GraspType, dropped: int) -> GraspCandidates:
    n, f = cloud.shape[0], len(fingers)
    z = lambda *s: torch.zeros(*s, dtype=cloud.dtype, device=cloud.device)  # noqa: E731
    lz = lambda *s: torch.zeros(*s, dtype=torch.long, device=cloud.device)  # noqa: E731
    return GraspCandidates(
        contexts=z(0, 6 * f), residuals=z(0), patch_index=lz(0), rotation=z(0, 3, 3),
        translation=z(0, 3), centers=z(0, f, 3), normals=z(0, f, 3),
        region_masks=torch.zeros(0, f, n, dtype=torch.bool, device=cloud.device),
        seeds=lz(0), fitness=z(0), fingers=fingers, grasp_type=g, num_dropped=dropped,
    )


def find_grasp_candidates(
    cloud: Any,
    database: ContactDatabase,
    num_candidates: int,
    grasp_type: GraspType | int | str = GraspType.PRECISION,
    fingers: Sequence[str] = ("thumb", "index"),
    generator: torch.Generator | None = None,
    *,
    normals: Any | None = None,
    camera_position: Any | None = None,
    max_correspondence_distance: float | None = None,
    region_radius: float | None = None,
    subset_scale: float = 1.2,
    max_subset_points: int = 400,
    yaw_hypotheses: int = 4,
    max_iterations: int = 30,
    tolerance: float = 1e-6,
    refine: bool = True,
) -> GraspCandidates:
    """Finds potential grasp locations of one grasp type in a cloud (Algorithm 1).

    Args:
        cloud: ``n x 3`` target object cloud, world frame (a partial view is fine).
        database: the contact database; patches stored in an object frame are used as shape
            templates (their pose is what ICP estimates).
        num_candidates: ``N`` random subsets (seeds drawn without replacement when possible).
        grasp_type: which patch list to search.
        fingers: the fingers whose centre and normal form the context, in this order.
        generator: random source for seeds and subset thinning (seed it for repeatability).
        normals: ``n x 3`` outward normals of ``cloud``; estimated by PCA otherwise
            (oriented towards ``camera_position`` if given, else away from the centroid).
        camera_position: ``3`` viewpoint for orienting estimated normals.
        max_correspondence_distance: ICP gate; default ``database.radius``.
        region_radius: cloud points this close to the moved finger patch form the finger's
            region; default 1.5 x the cloud's median point spacing.
        subset_scale: subset radius in units of the largest patch radius.
        max_subset_points: larger subsets are thinned at random.
        yaw_hypotheses: initial rotations about world z per pair (evenly spaced).
        max_iterations, tolerance: passed to :func:`icp`.
        refine: polish each subset's winner by point-to-plane ICP against the whole cloud
            (one extra batched call of ``N`` pairs) and score it there.

    Returns:
        :class:`GraspCandidates` (possibly with 0 rows; see the module docstring).

    Raises:
        PointCloudError: an empty, non-finite or too small cloud (fewer than 10 points).
        InputError: unknown finger names or bad counts.
    """
    g = GraspType.parse(grasp_type)
    fingers = tuple(fingers)
    bad = [f for f in fingers if f not in FINGERS]
    if bad or not fingers or len(set(fingers)) != len(fingers):
        raise InputError(
            f"fingers: expected distinct names from {FINGERS}, got {fingers}; e.g. "
            f"('thumb', 'index') as in the paper"
        )
    if int(num_candidates) != num_candidates or num_candidates < 1:
        raise InputError(f"num_candidates: expected an integer >= 1, got {num_candidates}")
    if yaw_hypotheses < 1 or max_subset_points < 3 or not subset_scale > 0:
        raise InputError(
            "expected yaw_hypotheses >= 1, max_subset_points >= 3 and subset_scale > 0, got "
            f"{yaw_hypotheses}, {max_subset_points}, {subset_scale}"
        )
    pts_in = as_cloud(cloud, "cloud", min_points=10)
    dev, dt = pts_in.device, pts_in.dtype
    if normals is not None:
        nrm_in = as_cloud(normals, "normals", dtype=dt, device=dev)
        if nrm_in.shape != pts_in.shape:
            raise InputError(
                f"normals: expected shape {tuple(pts_in.shape)} like cloud, got "
                f"{tuple(nrm_in.shape)}"
            )
    # canonical (lexicographic) point order, so results do not depend on the input order
    order = _lexsort(pts_in)
    pts = pts_in[order]
    if normals is None:
        nrm = estimate_normals(pts, camera_position=camera_position)
    else:
        nrm = torch.nn.functional.normalize(nrm_in[order], dim=1)
    patches: list[tuple[int, ContactPatch]] = [
        (j, p) for j, p in enumerate(database.patches(g)) if all(f in p.fingers for f in fingers)
    ]
    if not patches:
        return _empty(pts, fingers, g, 0)
    n = pts.shape[0]
    gate = float(
        database.radius if max_correspondence_distance is None else max_correspondence_distance
    )
    d2nn, _ = knn(pts, pts, 2)
    spacing = float(d2nn[:, 1].clamp_min(0).sqrt().median())
    r_region = 1.5 * spacing if region_radius is None else float(region_radius)

    # sources: the patches, padded; finger label of each point mapped to the configured order
    m_count = len(patches)
    p_len = torch.tensor([p.points.shape[0] for _, p in patches], device=dev)
    p_max = int(p_len.max())
    src = torch.zeros(m_count, p_max, 3, dtype=dt, device=dev)
    lab = torch.full((m_count, p_max), -1, dtype=torch.long, device=dev)
    for k, (_, p) in enumerate(patches):
        src[k, : p.points.shape[0]] = p.points.to(device=dev, dtype=dt)
        remap = torch.tensor(
            [fingers.index(f) if f in fingers else -1 for f in p.fingers], device=dev
        )
        lab[k, : p.points.shape[0]] = remap[p.labels.to(dev)]
    p_valid = torch.arange(p_max, device=dev)[None, :] < p_len[:, None]
    p_cent = (src * p_valid[..., None]).sum(1) / p_len[:, None].to(dt)
    p_rad = torch.where(p_valid, (src - p_cent[:, None]).norm(dim=-1), torch.zeros((), dtype=dt))
    radius = subset_scale * float(p_rad.max())

    # subsets around random seeds
    n_c = int(num_candidates)
    if n_c <= n:
        seeds = torch.randperm(n, generator=generator, device="cpu")[:n_c].to(dev)
    else:
        seeds = torch.randint(n, (n_c,), generator=generator, device="cpu").to(dev)
    d_seed = torch.cdist(pts[seeds], pts)  # N x n
    inside = d_seed <= radius
    # random thinning: keep the max_subset_points inside points with the smallest random key
    keys = torch.rand(n_c, n, generator=generator, device="cpu").to(dev, dt)
    keys = torch.where(inside, keys, torch.full((), 2.0, dtype=dt, device=dev))
    kk = min(max_subset_points, n)
    sub_order = keys.argsort(dim=1)[:, :kk]
    s_len = inside.sum(1).clamp_max(kk)
    ok_subset = s_len >= 3
    s_len = s_len.clamp_min(3)
    tgt = pts[sub_order]  # N x kk x 3 (first s_len valid)
    index = build_target_index(tgt.to(torch.float32), s_len)  # ICP works in float32

    # all pairs (subset i, patch k, yaw h)
    h_count = int(yaw_hypotheses)
    ii = torch.arange(n_c, device=dev).repeat_interleave(m_count * h_count)
    kk_idx = torch.arange(m_count, device=dev).repeat_interleave(h_count).repeat(n_c)
    hh = torch.arange(h_count, device=dev).repeat(n_c * m_count)
    r0 = _yaw(hh.to(dt) * (2 * math.pi / h_count))
    t0 = index.centroid.to(dt)[ii] - (r0 @ p_cent[kk_idx][..., None])[..., 0]
    res = icp(
        src[kk_idx], index, max_iterations=max_iterations, tolerance=tolerance,
        max_correspondence_distance=gate, source_lengths=p_len[kk_idx], target_ids=ii,
        init_rotation=r0, init_translation=t0,
    )
    score = _plane_score(
        src[kk_idx], p_valid[kk_idx], p_len[kk_idx], res.rotation, res.translation, index, ii,
        tgt, nrm[sub_order], gate,
    ).reshape(n_c, m_count * h_count)
    best_score, best = score.min(dim=1)
    pair = torch.arange(n_c, device=dev) * (m_count * h_count) + best
    kbest = kk_idx[pair]
    rot, trans = res.rotation[pair], res.translation[pair]
    fit = res.fitness[pair]
    if refine:
        # polish each winner against the whole cloud (no subset boundary to slide against)
        full = build_target_index(
            pts[None].to(torch.float32), target_normals=nrm[None].to(torch.float32)
        )
        zeros = torch.zeros(n_c, dtype=torch.long, device=dev)
        res2 = icp(
            src[kbest], full, max_iterations=max_iterations, tolerance=tolerance,
            max_correspondence_distance=gate, source_lengths=p_len[kbest], target_ids=zeros,
            init_rotation=rot, init_translation=trans, method="point_to_plane",
        )
        rot, trans, fit = res2.rotation, res2.translation, res2.fitness
        best_score = _plane_score(
            src[kbest], p_valid[kbest], p_len[kbest], rot, trans, full, zeros, pts[None],
            nrm[None], gate,
        )

    # finger regions: nearest moved patch point of each cloud point, within r_region
    moved = transform_points(src[kbest], rot, trans)  # N x P x 3
    mlab = lab[kbest]
    usable = p_valid[kbest] & (mlab >= 0)
    f_count = len(fingers)
    masks = torch.zeros(n_c, f_count, n, dtype=torch.bool, device=dev)
    for s in range(0, n_c, 16):
        d = torch.cdist(pts[None].expand(min(16, n_c - s), n, 3), moved[s : s + 16])
        d = d.masked_fill(~usable[s : s + 16, None, :], float("inf"))
        dmin, arg = d.min(dim=2)  # c x n
        near_lab = mlab[s : s + 16].gather(1, arg)
        close = dmin <= r_region
        for f in range(f_count):
            masks[s : s + 16, f] = close & (near_lab == f)
    counts = masks.sum(2)  # N x F
    w = masks.to(dt)
    centers = (w @ pts) / counts.clamp_min(1)[..., None].to(dt)
    nsum = w @ nrm
    normals_c = torch.nn.functional.normalize(nsum, dim=-1)
    keep = (counts > 0).all(1) & ok_subset
    dropped = int((~keep).sum())
    if not bool(keep.any()):
        return _empty(pts, fingers, g, dropped)
    ctx = torch.cat([centers, normals_c], dim=-1).reshape(n_c, 6 * f_count)
    masks_in = torch.zeros_like(masks)
    masks_in[:, :, order] = masks  # back to the caller's point order
    masks, seeds = masks_in, order[seeds]
    orig_j = torch.tensor([j for j, _ in patches], device=dev)[kbest]
    return GraspCandidates(
        contexts=ctx[keep],
        residuals=best_score[keep],
        patch_index=orig_j[keep],
        rotation=rot[keep],
        translation=trans[keep],
        centers=centers[keep],
        normals=normals_c[keep],
        region_masks=masks[keep],
        seeds=seeds[keep],
        fitness=fit[keep],
        fingers=fingers,
        grasp_type=g,
        num_dropped=dropped,
    )
