"""The targets' spatial index: nearest neighbours against brute force, and the margin by
which a settled match may move without its check being needed."""

from __future__ import annotations

import torch

from hgrasp_torch.perception.icp_index import (
    build_target_index,
    greedy_descent,
    nearest_neighbors,
)


def test_nearest_neighbors_match_brute_force(shapes):
    _, tgt, _, _ = shapes.pairs(3, seed=12)
    g = torch.Generator().manual_seed(0)
    q = tgt[:, :200] + torch.randn(3, 200, 3, generator=g, dtype=torch.float64) * 0.002
    idx, d2 = nearest_neighbors(build_target_index(tgt), q)
    ref_d, ref_i = torch.cdist(q, tgt).min(2)
    assert (idx == ref_i).float().mean() >= 0.995
    assert torch.allclose(d2.clamp_min(0).sqrt(), torch.cdist(q, tgt).gather(2, idx[..., None])[
        ..., 0], atol=1e-7)
    assert float((d2.clamp_min(0).sqrt() - ref_d).max()) < 5e-4


def test_match_margin_is_a_safe_move_bound(shapes):
    # a query that moves by less than the margin keeps its match nearer than all of the
    # match's graph neighbours (so the skipped check would have kept it); a move just
    # beyond it, towards the nearest bisector plane's neighbour, may not
    _, tgt, _, _ = shapes.pairs(2, seed=14)
    index = build_target_index(tgt.float())
    g = torch.Generator().manual_seed(2)
    q = tgt.float()[:, :200] + 0.003 * torch.randn(2, 200, 3, generator=g)
    qc = (q - index.centroid[:, None, :]).reshape(-1, 3)
    cur, _ = nearest_neighbors(index, q)
    cur = (cur + torch.tensor([0, 300])[:, None]).reshape(-1)
    new, gap = greedy_descent(index, qc, cur, 1, margin=True)
    kept = new == cur
    assert kept.float().mean() > 0.95 and bool((gap[~kept] == 0).all())
    assert bool((gap[kept] > 0).all())
    nbr = index.neighbors[cur]  # r x 17, the point itself first
    for scale in (0.98, 0.5):
        step = torch.randn(qc.shape, generator=g)
        step = step / step.norm(dim=1, keepdim=True) * (scale * gap)[:, None]
        d = (qc + step)[:, None, :] - index.flat[nbr]
        d2 = d.square().sum(-1)
        assert bool((d2[kept, 0] <= d2[kept, 1:].min(1).values + 1e-12).all())
    # towards the plane that bounds it, 1.05 x the margin crosses it
    p_i, p_n = index.flat[nbr[:, :1]], index.flat[nbr[:, 1:]]
    s_ = (qc[:, None] - p_n).square().sum(-1) - (qc[:, None] - p_i).square().sum(-1)
    j = (s_ / (2 * (p_n - p_i).norm(dim=-1)).clamp_min(1e-12)).argmin(1)
    u = p_n[torch.arange(len(j)), j] - p_i[:, 0]
    u = u / u.norm(dim=1, keepdim=True)
    moved = qc + 1.05 * gap[:, None] * u
    d2 = (moved[:, None, :] - index.flat[nbr]).square().sum(-1)
    assert bool((d2[kept, 0] > d2[kept, 1:].min(1).values).all())
