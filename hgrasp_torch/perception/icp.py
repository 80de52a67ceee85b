"""Batched point-to-point ICP in torch, with a spatial index built once per target.

:func:`icp` aligns each source cloud onto its target: it finds ``R, t`` minimising
``sum_i w_i |R x_i + t - y_{c(i)}|^2``, where ``y_{c(i)}`` is the target point nearest to
the moved source point and ``w_i`` rejects correspondences farther than
``max_correspondence_distance`` (Besl & McKay 1992; the rigid fit is Kabsch's SVD). Many
(source, target) pairs run at once; the typical use (Algorithm 1 of the paper) aligns every
stored contact patch against each of a few target subsets, so a batch may name a small set
of ``T`` targets shared by ``B`` pairs through ``target_ids``.

The nearest neighbours come from a spatial index built once per target
(:mod:`hgrasp_torch.perception.icp_index`: a k-NN graph, local lookup grids around every
target point and a coarse grid). Its grids pay for themselves when many pairs share a
target; raw targets of at most a few pairs each (independent scans, one target per pair)
get, on the compiled backend, a lighter per-pair index instead
(:func:`hgrasp_torch.perception.icp_backend.pair_index`: the graph, found with a uniform
grid, which also gives exact first matches), about 35x cheaper to build. The rigid fits
(Kabsch, point-to-plane, the rotation updates) are :mod:`hgrasp_torch.perception.icp_fit`;
this module is the driver that iterates them, coarse to fine.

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
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hgrasp_torch.exceptions import InputError, PointCloudError, ShapeError
from hgrasp_torch.perception.cloud import pad_clouds
from hgrasp_torch.perception.icp_backend import (
    PAIRS_PER_TARGET,
    PairIndex,
    numba_loop,
    pair_index,
    use_numba,
)
from hgrasp_torch.perception.icp_fit import (
    kabsch_fit,
    log_so3,
    point_to_plane_step,
    rodrigues,
    transform_points,
)
from hgrasp_torch.perception.icp_index import (
    REFINE_STEPS,
    TargetIndex,
    brute_force_neighbors,
    build_target_index,
    coarse_lookup,
    greedy_descent,
    local_lookup,
    squared_distances,
)

__all__ = ["ICPResult", "icp", "subsample"]

_FAR_STEPS = 1  # extra greedy steps (8-NN graph) for queries outside their match's local grid
_ACCEL_COS = 0.9  # updates this aligned with the previous one are over-relaxed
_KEEP_STEPS = 1  # greedy steps per iteration for every match of a settled pair
_SETTLE = 0.05  # a pair settles when its RMSE changes by less than this x point spacing
_COARSE_POINTS = 96  # default coarse-to-fine source size of icp()
_COARSE_TOL = 10.0  # the coarse stage stops at this x tolerance (the fine stage polishes)
_MARGIN_EPS = 2e-3  # x point spacing, subtracted from each match's margin (rounding)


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
    # built once, shared by both stages
    target = _index_for(target, target_lengths, bsz, backend, x_pad.device, method, exact)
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


def _index_for(
    target: Tensor | Sequence[Any] | TargetIndex | PairIndex,
    target_lengths: Tensor | Sequence[int] | None,
    pairs: int, backend: str, device: torch.device, method: str, exact: bool,
) -> TargetIndex | PairIndex:
    """The index of raw targets: the full :class:`TargetIndex` (shared by many pairs, as in
    Algorithm 1), or on the compiled backend, for targets of at most ``PAIRS_PER_TARGET``
    pairs each, the lighter :class:`~hgrasp_torch.perception.icp_backend.PairIndex` (its
    grids would cost more to build than those pairs save: independent pairs, as a user
    aligning one scan onto one model passes them)."""
    if isinstance(target, (TargetIndex, PairIndex)):
        return target
    count = (target.shape[0] if isinstance(target, Tensor) and target.dim() == 3
             else len(target))
    if (method == "point_to_point" and not exact and count > 0
            and pairs <= PAIRS_PER_TARGET * count and use_numba(backend, device)):
        return pair_index(target, target_lengths)
    return build_target_index(target, target_lengths)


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
    target: Tensor | Sequence[Any] | TargetIndex | PairIndex,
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
    index = _index_for(target, target_lengths, x_pad.shape[0], backend, x_pad.device, method,
                       exact)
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
    cur = coarse_lookup(index, y, ta)
    cur = greedy_descent(index, y.reshape(-1, 3), cur.reshape(-1), REFINE_STEPS).reshape(b, n)
    p = flat[cur]
    w, cnt, rmse, fit = _metrics(squared_distances(y, p), va, la, gate2)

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
            r_new, t_new = point_to_plane_step(y, p, nq, w, ra, tra)  # y: the current moved points
        else:
            r_new, t_new = kabsch_fit(xa, p, w)
        if accel > 1.0:
            # over-relaxation: when the last two updates point the same way, go further
            w_inc = log_so3(r_new @ ra.transpose(1, 2))
            d_t = t_new - tra
            delta = torch.cat([w_inc * radius_a[:, None], d_t], 1)
            cosang = (delta * prev_delta).sum(1) / (
                delta.norm(dim=1) * prev_delta.norm(dim=1)
            ).clamp_min(1e-30)
            boost = (ok & (cosang > _ACCEL_COS) & accel_ok).nonzero().squeeze(1)
            if boost.numel():  # only the boosted rows' rotations are rebuilt
                r_new[boost] = rodrigues(w_inc[boost] * accel) @ ra[boost]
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
            cu, far = local_lookup(index, yu, cu, pu, iu)
            if bool(far.any()):
                # ... queries that moved beyond it continue by greedy descent
                rows = far.reshape(-1).nonzero().squeeze(1)
                qf = yu.reshape(-1, 3).index_select(0, rows)
                cf = greedy_descent(index, qf, cu.reshape(-1).index_select(0, rows), _FAR_STEPS,
                                    True)
                cu = cu.reshape(-1).index_copy(0, rows, cf).reshape(cu.shape)
            cur = cu if uns is None else cur.index_copy(0, uns, cu)
        if all_settled or bool(settled.any()):
            # settled pairs: every match is checked against its graph neighbours (early on,
            # while the residual still drops fast, the lookup suffices), except where the
            # point has moved, since its last check, by less than its distance then to the
            # nearest bisector plane of its match and a neighbour: the check would keep it.
            slack = slack - squared_distances(y, y_prev).sqrt_()
            need = slack < 0
            need &= va
            if not all_settled:
                need &= settled[:, None]
            rows = need.reshape(-1).nonzero().squeeze(1)
            if rows.numel():
                cn, gap = greedy_descent(
                    index, y.reshape(-1, 3).index_select(0, rows),
                    cur.reshape(-1).index_select(0, rows), _KEEP_STEPS, near, margin=True,
                )
                cur = cur.reshape(-1).index_copy(0, rows, cn).reshape(cur.shape)
                gap = gap.sub_(eps_a.repeat_interleave(n).index_select(0, rows))
                slack = slack.reshape(-1).index_copy(0, rows, gap).reshape(slack.shape)
        p = flat.index_select(0, cur.reshape(-1)).reshape(cur.shape[0], n, 3)
        prev_rmse, prev_fit = rmse, fit
        w, cnt, rmse, fit = _metrics(squared_distances(y, p), va, la, gate2)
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
        cur = brute_force_neighbors(index, y, tid)
        d2 = squared_distances(y, flat[cur])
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
