"""Algorithm 1: potential grasp locations by ICP against the contact database (eq. 4, 5, 9).

For ``N`` random seed points of the target cloud, the subset ``P_i`` is the cloud's points
within ``subset_scale * r`` of the seed, where ``r`` is the largest radius of the grasp
type's stored patches (distance from a patch's centroid to its farthest point): the subsets
are "neighbourhoods sized like the patches". Every patch ``C_j`` is aligned near every
subset from ``yaw_hypotheses`` initial rotations about the world z axis, with the patch
centroid moved onto the subset centroid, by :func:`~hgrasp_torch.perception.icp.icp`
against the whole cloud: the correspondence gate (``database.radius``) keeps the matches in
the patch's neighbourhood, and there is no subset boundary for a patch to slide against
(fitting against the cloud, rather than against the subset and then polishing against the
cloud, needs one spatial index per cloud instead of one per subset, and one ICP stage
less). The residual of a pair is a truncated point-to-plane
RMSE: each moved patch point contributes its squared distance to the tangent plane of its
nearest cloud point, or ``gate^2`` when that point is farther than the gate (so a patch
that only half overlaps the surface does not look good). Point-to-plane distances make the
ranking reflect shape, not the sampling noise of two independently sampled clouds.
``j* = argmin_j`` over patches and hypotheses.

The search is two-stage, so its cost grows with the database only through the cheap
stage: every (patch, yaw) hypothesis first runs a few point-to-point ICP iterations on a
small fixed subsample of the patch (``screen_points``, ``screen_iterations``) and is scored
there; each subset's ``screen_keep`` best continue with point-to-plane ICP on all their
points from the screened pose and are scored again. All grasp types are searched in one
call (:func:`find_candidates_by_type`) with shared seeds and one batched ICP per stage.

The estimated contact region of each finger is the set of cloud points within
``region_radius`` of the moved finger patch (a point near two fingers' patches goes to the
nearer), and the context of eq. 9 is, for each configured finger, the region's centre
(mean of its points) and normal (normalised mean of the cloud normals there, pointing out
of the object): ``s = [x_f1, n_f1, x_f2, n_f2, ...]``, 6 numbers per finger (12 for the
paper's thumb and index).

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

import numpy as np
import torch
from torch import Tensor

from hgrasp_torch.environment import FINGERS, GraspType
from hgrasp_torch.exceptions import InputError
from hgrasp_torch.perception.cloud import as_cloud, estimate_normals, knn
from hgrasp_torch.perception.database import ContactDatabase, ContactPatch
from hgrasp_torch.perception.icp import icp, subsample
from hgrasp_torch.perception.icp_backend import (
    as_f64,
    as_i64,
    index_arrays,
    numba_kernels,
    use_numba,
)
from hgrasp_torch.perception.icp_fit import transform_points
from hgrasp_torch.perception.icp_index import build_target_index, nearest_neighbors

__all__ = ["GraspCandidates", "find_grasp_candidates", "find_candidates_by_type", "context_dim",
           "warm_up"]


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
        fitness: ``N`` ICP inlier fraction of the best pair (NaN where a recovery search
            kept the pose its final stage started from).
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
    target: Tensor,
    target_normals: Tensor,
    gate: float,
    compiled: bool = False,
) -> Tensor:
    """Truncated point-to-plane RMSE of moved sources, ``B``.

    ``src``: ``B x P x 3`` (``valid``, ``lengths``), moved by ``rot`` / ``trans``; each
    valid point's nearest point in the one target of ``index`` (``target``,
    ``target_normals``: ``m x 3``) gives its distance to that point's tangent plane, or
    ``gate`` beyond the gate. Only the valid points are searched (no padding queries).
    ``compiled``: by the Numba kernel (float64; the same graph search).
    """
    if compiled:
        return _plane_score_compiled(src, lengths, rot, trans, index, target, target_normals,
                                     gate)
    moved = transform_points(src, rot, trans)
    row, col = valid.nonzero(as_tuple=True)
    q = moved[row, col]  # (valid points) x 3
    nn_idx, nn_d2 = nearest_neighbors(index, q[None], torch.zeros(1, dtype=torch.long,
                                                                  device=q.device))
    nn_idx, nn_d2 = nn_idx[0], nn_d2[0]
    plane = ((q - target[nn_idx]) * target_normals[nn_idx]).sum(-1)
    sq = torch.where(nn_d2 <= gate**2, plane.square(), torch.full_like(plane, gate**2))
    sse = torch.zeros(src.shape[0], dtype=sq.dtype, device=sq.device).index_add_(0, row, sq)
    return (sse / lengths.to(sq.dtype)).sqrt()


def _plane_score_compiled(src: Tensor, lengths: Tensor, rot: Tensor, trans: Tensor,
                          index: Any, target: Tensor, target_normals: Tensor,
                          gate: float) -> Tensor:
    """:func:`_plane_score` by the compiled kernel."""
    a = index_arrays(index)
    b = src.shape[0]
    out = np.empty(b)
    zeros = np.zeros(b, dtype=np.int64)
    numba_kernels().plane_score_kernel(
        as_f64(src), as_i64(lengths), as_f64(rot), as_f64(trans), a["centroid"], zeros, a["flat"],
        a["nbr"], a["coarse_lo"], a["coarse_inv"], a["coarse_table"], as_f64(target),
        as_f64(target_normals), zeros, float(gate) ** 2, out,
    )
    return torch.from_numpy(out).to(src.dtype)


_SOURCE_CACHE: list[tuple[Any, ...]] = []  # the last call's (key, patches, arrays)


def _sources(patches: list[tuple[int, int, ContactPatch]], fingers: tuple[str, ...],
             dev: torch.device, dt: torch.dtype) -> tuple[Tensor, ...]:
    """The padded source arrays of ``(type slot, index, patch)`` entries: types, lengths,
    ``M x P x 3`` points, finger labels in ``fingers``' order (-1: not configured), the
    padding mask, centroids and each point's distance to its centroid.

    A learner searches the same database trial after trial, so the last call's arrays are
    kept and reused while the patches are the same objects (a database replaces a patch
    object whenever it changes one; the arrays are never written to)."""
    key = (tuple((t, j, id(p)) for t, j, p in patches), fingers, dev, dt)
    if _SOURCE_CACHE and _SOURCE_CACHE[0][0] == key:
        return _SOURCE_CACHE[0][2]
    m_count = len(patches)
    p_type = torch.tensor([t for t, _, _ in patches], device=dev)
    p_len = torch.tensor([p.points.shape[0] for _, _, p in patches], device=dev)
    p_max = int(p_len.max())
    src = torch.zeros(m_count, p_max, 3, dtype=dt, device=dev)
    lab = torch.full((m_count, p_max), -1, dtype=torch.long, device=dev)
    for k, (_, _, p) in enumerate(patches):
        src[k, : p.points.shape[0]] = p.points.to(device=dev, dtype=dt)
        remap = torch.tensor(
            [fingers.index(f) if f in fingers else -1 for f in p.fingers], device=dev
        )
        lab[k, : p.points.shape[0]] = remap[p.labels.to(dev)]
    p_valid = torch.arange(p_max, device=dev)[None, :] < p_len[:, None]
    p_cent = (src * p_valid[..., None]).sum(1) / p_len[:, None].to(dt)
    p_rad = torch.where(p_valid, (src - p_cent[:, None]).norm(dim=-1), torch.zeros((), dtype=dt))
    out = (p_type, p_len, src, lab, p_valid, p_cent, p_rad)
    # the patch objects are held with the key, so their ids cannot be reused meanwhile
    _SOURCE_CACHE[:] = [(key, [p for _, _, p in patches], out)]
    return out


def _region_masks(pc: Tensor, mc: Tensor, usable: Tensor, mlab: Tensor, r_region: float,
                  masks: Tensor) -> None:
    """Fills ``masks`` (``C x F x n``): cloud point ``i`` (``pc``) is in finger ``f``'s
    region of candidate ``c`` when its nearest usable moved patch point (``mc``, ``C x P x
    3``) is within ``r_region`` and labelled ``f``."""
    n, f_count = pc.shape[0], masks.shape[1]
    # |p - m|^2 = |p|^2 + (|m|^2 - 2 p.m): the bracket is one addmm over all candidates'
    # moved points at once (unusable ones get |m|^2 = inf), and |p|^2, the same for every
    # m, is added after the min
    m_sq = mc.square().sum(-1).masked_fill(~usable, float("inf"))  # C x P
    p_sq = pc.square().sum(-1)  # n
    chunk = max(1, (1 << 22) // max(1, n * mc.shape[1]))
    for s in range(0, mc.shape[0], chunk):
        mm = mc[s : s + chunk]
        c = mm.shape[0]
        d = torch.addmm(m_sq[s : s + chunk].reshape(1, -1), pc, mm.reshape(-1, 3).T, alpha=-2.0)
        dmin, arg = d.view(n, c, -1).min(dim=2)  # n x c
        near_lab = mlab[s : s + chunk].gather(1, arg.T)  # c x n
        close = (dmin.T + p_sq) <= r_region**2
        for f in range(f_count):
            masks[s : s + chunk, f] = close & (near_lab == f)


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
    **options: Any,
) -> GraspCandidates:
    """Finds potential grasp locations of one grasp type in a cloud (Algorithm 1).

    The one-type form of :func:`find_candidates_by_type` (same arguments and options, see
    there); a learner that searches several grasp types should call that once instead.

    Returns:
        :class:`GraspCandidates` (possibly with 0 rows; see the module docstring).

    Raises:
        PointCloudError: an empty, non-finite or too small cloud (fewer than 10 points).
        InputError: unknown finger names or bad counts.
    """
    g = GraspType.parse(grasp_type)
    return find_candidates_by_type(
        cloud, database, num_candidates, (g,), fingers, generator, **options
    )[g]


def find_candidates_by_type(
    cloud: Any,
    database: ContactDatabase,
    num_candidates: int,
    grasp_types: Sequence[GraspType | int | str] | None = None,
    fingers: Sequence[str] = ("thumb", "index"),
    generator: torch.Generator | None = None,
    *,
    normals: Any | None = None,
    camera_position: Any | None = None,
    max_correspondence_distance: float | None = None,
    region_radius: float | None = None,
    subset_scale: float = 1.2,
    yaw_hypotheses: int = 4,
    max_iterations: int = 15,
    tolerance: float = 1e-6,
    screen_keep: int | None = 3,
    screen_points: int = 16,
    screen_iterations: int = 6,
    backend: str = "auto",
    recover: bool = False,
) -> dict[GraspType, GraspCandidates]:
    """Algorithm 1 for several grasp types at once: ``N`` candidates per type.

    The ``N`` seed points are shared by all types; each type's subsets are sized by its own
    patches. All types' (subset, patch, yaw) hypotheses run in one batched ICP call per
    stage against one index of the whole cloud (see the module docstring), so index
    building and per-call costs are paid once, not per type.

    Screening (``screen_keep``): when a subset has more than ``screen_keep`` (patch, yaw)
    hypotheses, all of them first run ``screen_iterations`` point-to-point ICP iterations
    on a fixed ``screen_points``-point subsample of each patch and are scored there; only
    each subset's ``screen_keep`` best continue. ``None`` (or 0) runs the final stage on
    every hypothesis (``benchmarks/bench_candidates.py`` compares the two).

    Args:
        cloud: ``n x 3`` target object cloud, world frame (a partial view is fine).
        database: the contact database; patches stored in an object frame are used as shape
            templates (their pose is what ICP estimates).
        num_candidates: ``N`` random subsets (seeds drawn without replacement when possible).
        grasp_types: which patch lists to search (default: every grasp type), distinct.
        fingers: the fingers whose centre and normal form the context, in this order.
        generator: random source for the seeds (seed it for repeatability).
        normals: ``n x 3`` outward normals of ``cloud``; estimated by PCA otherwise
            (oriented towards ``camera_position`` if given, else away from the centroid).
        camera_position: ``3`` viewpoint for orienting estimated normals.
        max_correspondence_distance: ICP gate; default ``database.radius``.
        region_radius: cloud points this close to the moved finger patch form the finger's
            region; default 1.5 x the cloud's median point spacing.
        subset_scale: subset radius in units of the type's largest patch radius.
        yaw_hypotheses: initial rotations about world z per pair (evenly spaced).
        max_iterations, tolerance: of the final point-to-plane ICP stage (:func:`icp`).
        screen_keep, screen_points, screen_iterations: the screening stage (above).
        backend: of the ICP stages and scores (:func:`~hgrasp_torch.perception.icp.icp`):
            ``"auto"`` (compiled on the CPU), ``"torch"`` or ``"numba"``.
        recover: a second search for a cloud on which the search as written kept no
            candidate: each (subset, patch, yaw) hypothesis keeps the pose the final ICP
            stage started from where that scores better than where the stage ended. The
            point-to-plane stage can slide every hypothesis off a cloud of a few planar
            faces (a 2.4 cm box seen with its top and one face: all 15 ended metres away,
            so no finger region held a point); the screened poses were on the surface.

    Returns:
        ``{grasp type: GraspCandidates}`` in the order of ``grasp_types`` (a type without
        usable patches gets 0 rows).

    Raises:
        PointCloudError: an empty, non-finite or too small cloud (fewer than 10 points).
        InputError: unknown finger names, repeated grasp types or bad counts.
    """
    types = [GraspType.parse(t) for t in (tuple(GraspType) if grasp_types is None
                                          else grasp_types)]
    if len(set(types)) != len(types):
        raise InputError(f"grasp_types: expected distinct grasp types, got {types}")
    fingers = tuple(fingers)
    bad = [f for f in fingers if f not in FINGERS]
    if bad or not fingers or len(set(fingers)) != len(fingers):
        raise InputError(
            f"fingers: expected distinct names from {FINGERS}, got {fingers}; e.g. "
            f"('thumb', 'index') as in the paper"
        )
    if int(num_candidates) != num_candidates or num_candidates < 1:
        raise InputError(f"num_candidates: expected an integer >= 1, got {num_candidates}")
    if yaw_hypotheses < 1 or not subset_scale > 0:
        raise InputError(
            f"expected yaw_hypotheses >= 1 and subset_scale > 0, got {yaw_hypotheses}, "
            f"{subset_scale}"
        )
    screen = int(screen_keep or 0)
    if screen < 0 or (screen and (screen_points < 3 or screen_iterations < 1)):
        raise InputError(
            "expected screen_keep >= 0 (or None), screen_points >= 3 and "
            f"screen_iterations >= 1, got {screen_keep}, {screen_points}, {screen_iterations}"
        )
    pts_in = as_cloud(cloud, "cloud", min_points=10)
    dev, dt = pts_in.device, pts_in.dtype
    compiled = use_numba(backend, dev)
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
    found: dict[GraspType, list[tuple[int, ContactPatch]]] = {
        g: [(j, p) for j, p in enumerate(database.patches(g))
            if all(f in p.fingers for f in fingers)]
        for g in types
    }
    active = [g for g in types if found[g]]
    if not active:
        return {g: _empty(pts, fingers, g, 0) for g in types}
    n = pts.shape[0]
    gate = float(
        database.radius if max_correspondence_distance is None else max_correspondence_distance
    )
    d2nn, _ = knn(pts, pts, 2)
    spacing = float(d2nn[:, 1].clamp_min(0).sqrt().median())
    r_region = 1.5 * spacing if region_radius is None else float(region_radius)

    # sources: every active type's patches, padded; finger labels in the configured order
    patches = [(t, j, p) for t, g in enumerate(active) for j, p in found[g]]
    p_type, p_len, src, lab, p_valid, p_cent, p_rad = _sources(patches, fingers, dev, dt)
    p_max = src.shape[1]

    # subsets around random seeds shared by all types, sized per type: group q = t * N + i;
    # a subset fixes where its pairs start (their patch centroid on the subset's centroid)
    n_c, t_count = int(num_candidates), len(active)
    if n_c <= n:
        seeds = torch.randperm(n, generator=generator, device="cpu")[:n_c].to(dev)
    else:
        seeds = torch.randint(n, (n_c,), generator=generator, device="cpu").to(dev)
    d_seed = torch.cdist(pts[seeds], pts)  # N x n
    sub_cent, sub_len = [], []
    for t in range(t_count):
        inside = (d_seed <= subset_scale * float(p_rad[p_type == t].max())).to(dt)
        cnt = inside.sum(1)
        sub_cent.append((inside @ pts) / cnt.clamp_min(1)[:, None])
        sub_len.append(cnt)
    sub_cent, ok_subset = torch.cat(sub_cent), torch.cat(sub_len) >= 3
    # one index of the whole cloud serves every stage: the gate keeps correspondences in
    # the patch's neighbourhood, and no subset boundary biases the fit
    full = build_target_index(pts[None].to(torch.float32),
                              target_normals=nrm[None].to(torch.float32))

    # all pairs (subset i, patch k, yaw h), grouped by q = t * N + i (groups contiguous)
    h_count = int(yaw_hypotheses)
    qq, kk_idx, hh, group = [], [], [], []
    for t in range(t_count):
        ks = (p_type == t).nonzero().squeeze(1)
        per = ks.numel() * h_count
        qq.append(torch.arange(n_c, device=dev).repeat_interleave(per) + t * n_c)
        kk_idx.append(ks.repeat_interleave(h_count).repeat(n_c))
        hh.append(torch.arange(h_count, device=dev).repeat(n_c * ks.numel()))
        group.append(per)
    qq, kk_idx, hh = torch.cat(qq), torch.cat(kk_idx), torch.cat(hh)
    r0 = _yaw(hh.to(dt) * (2 * math.pi / h_count))
    t0 = sub_cent[qq] - (r0 @ p_cent[kk_idx][..., None])[..., 0]

    def best_of(score: Tensor, sizes: list[int], k: int) -> Tensor:
        """Indices of the ``k`` lowest scores in each group (groups contiguous, in order)."""
        out, off = [], 0
        for size in sizes:
            block = score[off : off + n_c * size].reshape(n_c, size)
            top = block.topk(min(k, size), dim=1, largest=False).indices
            out.append((top + off + torch.arange(n_c, device=dev)[:, None] * size).reshape(-1))
            off += n_c * size
        return torch.cat(out)

    def score_of(source: Tensor, lengths: Tensor, rot: Tensor, trans: Tensor) -> Tensor:
        valid = torch.arange(source.shape[1], device=dev)[None, :] < lengths[:, None]
        return _plane_score(source, valid, lengths, rot, trans, full, pts, nrm, gate, compiled)

    zeros = torch.zeros(qq.numel(), dtype=torch.long, device=dev)
    if screen and max(group) > screen:
        sub_src, sub_len = subsample(src, p_len, min(int(screen_points), p_max))
        res0 = icp(
            sub_src[kk_idx], full, max_iterations=int(screen_iterations), tolerance=tolerance,
            max_correspondence_distance=gate, source_lengths=sub_len[kk_idx], target_ids=zeros,
            init_rotation=r0, init_translation=t0, coarse_points=None, backend=backend,
        )
        keep_pairs = best_of(
            score_of(sub_src[kk_idx], sub_len[kk_idx], res0.rotation, res0.translation),
            group, screen,
        )
        kk_idx = kk_idx[keep_pairs]
        r0, t0 = res0.rotation[keep_pairs], res0.translation[keep_pairs]
        group = [min(screen, size) for size in group]
    res = icp(
        src[kk_idx], full, max_iterations=max_iterations, tolerance=tolerance,
        max_correspondence_distance=gate, source_lengths=p_len[kk_idx],
        target_ids=zeros[: kk_idx.numel()], init_rotation=r0, init_translation=t0,
        method="point_to_plane", coarse_points=None, backend=backend,
    )
    score = score_of(src[kk_idx], p_len[kk_idx], res.rotation, res.translation)
    rot_all, trans_all, fit_all = res.rotation, res.translation, res.fitness
    if recover:  # keep the stage's starting pose where it scores better (see recover)
        start = score_of(src[kk_idx], p_len[kk_idx], r0, t0)
        back = start < score
        score = torch.where(back, start, score)
        rot_all = torch.where(back[:, None, None], r0, rot_all)
        trans_all = torch.where(back[:, None], t0, trans_all)
        fit_all = torch.where(back, torch.full_like(fit_all, float("nan")), fit_all)
    pair = best_of(score, group, 1)  # T*N, in group order
    best_score = score[pair]
    kbest = kk_idx[pair]
    rot, trans = rot_all[pair], trans_all[pair]
    fit = fit_all[pair]

    # finger regions: nearest moved patch point of each cloud point, within r_region
    moved = transform_points(src[kbest], rot, trans)  # T*N x P x 3
    mlab = lab[kbest]
    usable = p_valid[kbest] & (mlab >= 0)
    f_count, c_all = len(fingers), kbest.numel()
    masks = torch.zeros(c_all, f_count, n, dtype=torch.bool, device=dev)
    mid = pts.mean(0)
    pc, mc = pts - mid, moved - mid  # coordinates centred on the cloud (less cancellation)
    if compiled:
        numba_kernels().region_masks_kernel(
            as_f64(pc), as_f64(mc), usable.contiguous().numpy(), as_i64(mlab),
            float(r_region) ** 2, masks.numpy(),
        )
    else:
        _region_masks(pc, mc, usable, mlab, r_region, masks)
    counts = masks.sum(2)  # T*N x F
    w = masks.to(dt)
    centers = (w @ pts) / counts.clamp_min(1)[..., None].to(dt)
    normals_c = torch.nn.functional.normalize(w @ nrm, dim=-1)
    keep = (counts > 0).all(1) & ok_subset
    ctx = torch.cat([centers, normals_c], dim=-1).reshape(c_all, 6 * f_count)
    masks_in = torch.zeros_like(masks)
    masks_in[:, :, order] = masks  # back to the caller's point order
    seeds_in = order[seeds]
    orig_j = torch.tensor([j for _, j, _ in patches], device=dev)[kbest]

    out: dict[GraspType, GraspCandidates] = {}
    for g in types:
        if g not in active:
            out[g] = _empty(pts, fingers, g, 0)
            continue
        rows = slice(active.index(g) * n_c, (active.index(g) + 1) * n_c)
        kr = keep[rows]
        dropped = int((~kr).sum())
        if not bool(kr.any()):
            out[g] = _empty(pts, fingers, g, dropped)
            continue
        out[g] = GraspCandidates(
            contexts=ctx[rows][kr],
            residuals=best_score[rows][kr],
            patch_index=orig_j[rows][kr],
            rotation=rot[rows][kr],
            translation=trans[rows][kr],
            centers=centers[rows][kr],
            normals=normals_c[rows][kr],
            region_masks=masks_in[rows][kr],
            seeds=seeds_in[kr],
            fitness=fit[rows][kr],
            fingers=fingers,
            grasp_type=g,
            num_dropped=dropped,
        )
    return out


def warm_up(backend: str = "auto") -> bool:
    """Compiles the ICP kernels now, by one small search on a synthetic sphere (all the
    kernels, through the same calls as a real search), so a learner's first trial does not
    pay the compilation (about 15 s after an install; well under a second once cached).

    Returns:
        whether the compiled kernels are in use (``False``: the torch core, nothing to do).
    """
    if not use_numba(backend, torch.device("cpu")):
        return False
    n = 400
    i = torch.arange(n, dtype=torch.float64) + 0.5
    phi, th = torch.acos(1 - 2 * i / n), math.pi * (1 + 5**0.5) * i
    nrm = torch.stack([phi.sin() * th.cos(), phi.sin() * th.sin(), phi.cos()], 1)
    pts = 0.03 * nrm
    db = ContactDatabase(radius=0.01)
    for g in (GraspType.PRECISION, GraspType.POWER):
        db.add(g, pts, {"thumb": pts[:1], "index": pts[n // 2 : n // 2 + 1]},
               object_normals=nrm)
    find_candidates_by_type(pts, db, 2, (GraspType.PRECISION, GraspType.POWER), normals=nrm,
                            generator=torch.Generator().manual_seed(0), yaw_hypotheses=2,
                            screen_keep=1, backend=backend)
    return True
