"""Batched torch ICP (hgrasp_torch.perception.icp) against Open3D's registration_icp.

Workload (Algorithm 1's shape): contact patches of 200-300 points cut from one object's
surface cloud (two finger regions each, as the contact database stores them) are aligned
onto subsets of a second, independently sampled cloud of the same object, moved by a rigid
transform; every patch against every subset (default 20 subsets x 60 patches = 1,200
pairs), from the same initial transform for both (patch centroid onto subset centroid, plus
the true yaw perturbed by up to +-20 degrees), point-to-point, the same correspondence gate
and iteration cap, and Open3D's stopping rule (both use ``tolerance`` as Open3D's
relative_fitness and relative_rmse, which Open3D compares as absolute differences).

Printed: pairs per second of both, the ratio, and the residuals of both on the same pairs
(inlier RMSE, fitness, and the truncated RMSE sqrt(fit * rmse^2 + (1 - fit) * gate^2)
that Algorithm 1 ranks by), and how often ours is worse than Open3D by more than 0.1 mm.

Both wall-clock and CPU (process) time are reported; on a shared machine the CPU time of
a single-threaded run is the steadier measure.

Threads: both sides run with the same thread count (``--threads``, default 1: the machine
is shared; OMP_NUM_THREADS is set before Open3D is imported and torch.set_num_threads is
called). Timings are noisy on a shared machine: each side is timed ``--repeats`` times,
interleaved; the best (lowest) time of each is compared, and the medians are printed too.

``--independent``: the same number of pairs, each with a target of its own (a fresh subset
of the object's second sampling per pair), passed as raw clouds, as a user aligning
independent scans calls ``icp(sources, targets)``; ours builds its index inside the timed
call, as Open3D builds its KD-tree inside ``registration_icp``.

Usage: python benchmarks/bench_icp.py [--subsets 20] [--patches 60] [--threads 1]
       [--matching exact|fast] [--independent]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subsets", type=int, default=20)
    ap.add_argument("--patches", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--gate", type=float, default=0.02)
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matching", default="exact", choices=("exact", "fast"))
    ap.add_argument("--coarse", type=int, default=-1,
                    help="icp's coarse_points (-1: its default; 0: every iteration on all points)")
    ap.add_argument("--independent", action="store_true",
                    help="one target per pair, raw clouds (no shared index)")
    args = ap.parse_args()

    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    try:
        import open3d as o3d

        have_o3d = True
    except Exception as exc:  # noqa: BLE001 - report and fall back
        print(f"Open3D could not be imported ({exc}); comparing against the dense reference")
        have_o3d = False

    from hgrasp_torch.perception import build_target_index, icp, transform_points

    g = torch.Generator().manual_seed(args.seed)

    def surface(n: int) -> torch.Tensor:
        # an asymmetric bumpy object about 5 cm across, uniformly random surface samples
        v = torch.randn(n, 3, generator=g, dtype=torch.float64)
        v = v / v.norm(dim=1, keepdim=True)
        x, y, z = v.unbind(1)
        r = 0.025 * (1 + 0.25 * torch.sin(2 * x + 0.5) * torch.cos(1.5 * y) + 0.15 * z**3
                     + 0.1 * x * y)
        return v * r[:, None]

    def yaw(a: float) -> torch.Tensor:
        c, s = math.cos(a), math.sin(a)
        return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=torch.float64)

    # patches: two finger regions (radius 1 cm) around roughly opposite contacts
    model = surface(4000)
    patches = []
    while len(patches) < args.patches:
        i = int(torch.randint(model.shape[0], (1,), generator=g))
        a = model[i]
        j = int(((model / model.norm(dim=1, keepdim=True)) @ (-a / a.norm())).argmax())
        d = torch.minimum((model - a).norm(dim=1), (model - model[j]).norm(dim=1))
        pts = model[d <= 0.01]
        if 200 <= pts.shape[0] <= 300:
            patches.append(pts)
        elif pts.shape[0] > 300:
            patches.append(pts[torch.randperm(pts.shape[0], generator=g)[:300]])
    # subsets of a second sampling of the object, moved by a rigid transform
    rot_true = yaw(0.7)
    t_true = torch.tensor([0.4, -0.1, 0.05], dtype=torch.float64)
    scene = surface(3000) @ rot_true.T + t_true
    subsets = []
    pr = max(float((p - p.mean(0)).norm(dim=1).max()) for p in patches)
    n_subsets = args.subsets * args.patches if args.independent else args.subsets
    while len(subsets) < n_subsets:
        s = scene[int(torch.randint(scene.shape[0], (1,), generator=g))]
        sub = scene[(scene - s).norm(dim=1) <= 1.2 * pr]
        if sub.shape[0] >= 200:
            subsets.append(sub[torch.randperm(sub.shape[0], generator=g)[:300]])
    if args.independent:  # pair k: its own subset, the patches in turn
        pairs = [(k, k % len(patches)) for k in range(len(subsets))]
    else:
        pairs = [(i, j) for i in range(len(subsets)) for j in range(len(patches))]
    b = len(pairs)
    r0 = torch.empty(b, 3, 3, dtype=torch.float64)
    t0 = torch.empty(b, 3, dtype=torch.float64)
    for k, (i, j) in enumerate(pairs):
        a = 0.7 + math.radians(float(torch.empty(1).uniform_(-20, 20, generator=g)))
        r0[k] = yaw(a)
        t0[k] = subsets[i].mean(0) - r0[k] @ patches[j].mean(0)
    src = torch.zeros(b, 300, 3, dtype=torch.float64)
    src_len = torch.tensor([patches[j].shape[0] for _, j in pairs])
    for k, (_, j) in enumerate(pairs):
        src[k, : patches[j].shape[0]] = patches[j]
    tgt = torch.zeros(len(subsets), 300, 3, dtype=torch.float64)
    tgt_len = torch.tensor([s.shape[0] for s in subsets])
    for i, s in enumerate(subsets):
        tgt[i, : s.shape[0]] = s
    tid = torch.tensor([i for i, _ in pairs])
    print(
        f"workload: {len(subsets)} subsets x {len(patches)} patches = {b} pairs; patch sizes "
        f"{int(src_len.min())}-{int(src_len.max())}, subset sizes {int(tgt_len.min())}-"
        f"{int(tgt_len.max())}; gate {args.gate} m, max {args.iterations} iterations, "
        f"tolerance {args.tolerance}; matching {args.matching!r}; coarse {args.coarse}; "
        f"threads {args.threads} "
        f"(torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads)"
    )

    src32, tgt32 = src.float(), tgt.float()
    r032, t032 = r0.float(), t0.float()

    coarse_kw = {} if args.coarse < 0 else {"coarse_points": args.coarse}

    def run_ours():
        if args.independent:  # raw targets, one a pair: icp builds what it needs
            return icp(
                src32, tgt32, args.iterations, args.tolerance, args.gate,
                source_lengths=src_len, target_lengths=tgt_len, init_rotation=r032,
                init_translation=t032, matching=args.matching, **coarse_kw,
            )
        index = build_target_index(tgt32, tgt_len)  # built once per call, timed
        return icp(
            src32, index, args.iterations, args.tolerance, args.gate,
            source_lengths=src_len, target_ids=tid, init_rotation=r032, init_translation=t032,
            matching=args.matching, **coarse_kw,
        )

    if have_o3d:
        reg = o3d.pipelines.registration
        est = reg.TransformationEstimationPointToPoint()
        crit = reg.ICPConvergenceCriteria(
            relative_fitness=args.tolerance, relative_rmse=args.tolerance,
            max_iteration=args.iterations,
        )
        o_src = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.numpy())) for p in patches]
        o_tgt = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.numpy())) for s in subsets]
        inits = []
        for k in range(b):
            m = np.eye(4)
            m[:3, :3] = r0[k].numpy()
            m[:3, 3] = t0[k].numpy()
            inits.append(m)

        def run_peer():
            out = []
            for k, (i, j) in enumerate(pairs):
                out.append(reg.registration_icp(o_src[j], o_tgt[i], args.gate, inits[k], est, crit))
            return out

        peer_name = f"Open3D {o3d.__version__} registration_icp (point-to-point)"
    else:
        def run_peer():
            # dense brute-force reference with the same stopping rule
            big = torch.zeros(b, 300, 3, dtype=torch.float64)
            return icp(src, tgt[tid], args.iterations, args.tolerance, args.gate,
                       source_lengths=src_len, target_lengths=tgt_len[tid],
                       init_rotation=r0, init_translation=t0, exact=True), big

        peer_name = "reference (labelled): our ICP with brute-force final correspondences"

    t_ours, t_peer, c_ours, c_peer = [], [], [], []
    res = peer = None
    for _ in range(args.repeats):
        t, c = time.perf_counter(), time.process_time()
        res = run_ours()
        t_ours.append(time.perf_counter() - t)
        c_ours.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        peer = run_peer()
        t_peer.append(time.perf_counter() - t)
        c_peer.append(time.process_time() - c)
    assert res is not None and peer is not None

    # residuals of ours, re-measured exactly (brute force) at our final transform
    moved = transform_points(src, res.rotation.double(), res.translation.double())
    d = torch.cdist(moved, tgt[tid])
    valid_t = torch.arange(300)[None, None, :] < tgt_len[tid][:, None, None]
    d = d.masked_fill(~valid_t, float("inf")).min(dim=2).values
    valid_s = torch.arange(300)[None, :] < src_len[:, None]
    inl = valid_s & (d <= args.gate)
    cnt = inl.sum(1).double()
    ours_rmse = ((d.square() * inl).sum(1) / cnt.clamp_min(1)).sqrt()
    ours_fit = cnt / src_len.double()
    if have_o3d:
        peer_rmse = torch.tensor([r.inlier_rmse for r in peer], dtype=torch.float64)
        peer_fit = torch.tensor([r.fitness for r in peer], dtype=torch.float64)
    else:
        peer_rmse, peer_fit = peer[0].rmse.double(), peer[0].fitness.double()

    def trunc(rmse, fit):
        return (fit * rmse.square() + (1 - fit) * args.gate**2).sqrt()

    ours_tr, peer_tr = trunc(ours_rmse, ours_fit), trunc(peer_rmse, peer_fit)
    best_o, best_p = min(t_ours), min(t_peer)
    print(f"peer: {peer_name}")
    print(f"ours : {b / best_o:9.0f} pairs/s  ({best_o / b * 1e3:.3f} ms/pair; all runs "
          f"{', '.join(f'{x:.3f}' for x in t_ours)} s)")
    print(f"peer : {b / best_p:9.0f} pairs/s  ({best_p / b * 1e3:.3f} ms/pair; all runs "
          f"{', '.join(f'{x:.3f}' for x in t_peer)} s)")
    print(f"throughput ratio ours / peer: {best_p / best_o:.2f}x (wall clock)")
    co, cp = min(c_ours), min(c_peer)
    print(f"CPU time (process_time, steadier on a shared machine): ours {co / b * 1e3:.3f} "
          f"ms/pair, peer {cp / b * 1e3:.3f} ms/pair, ratio ours / peer {cp / co:.2f}x")
    med = statistics.median
    print(f"medians of {args.repeats} runs: wall ours {med(t_ours) / b * 1e3:.3f}, peer "
          f"{med(t_peer) / b * 1e3:.3f} ms/pair ({med(t_peer) / med(t_ours):.2f}x); CPU ours "
          f"{med(c_ours) / b * 1e3:.3f}, peer {med(c_peer) / b * 1e3:.3f} ms/pair "
          f"({med(c_peer) / med(c_ours):.2f}x)")
    print(f"inlier RMSE   mean  ours {ours_rmse.mean() * 1e3:.4f} mm, peer "
          f"{peer_rmse.mean() * 1e3:.4f} mm; median ours {ours_rmse.median() * 1e3:.4f}, "
          f"peer {peer_rmse.median() * 1e3:.4f}")
    print(f"fitness       mean  ours {ours_fit.mean():.4f}, peer {peer_fit.mean():.4f}")
    print(f"truncated RMSE mean ours {ours_tr.mean() * 1e3:.4f} mm, peer "
          f"{peer_tr.mean() * 1e3:.4f} mm (ratio {float(ours_tr.mean() / peer_tr.mean()):.3f})")
    worse = int((ours_tr > peer_tr + 1e-4).sum())
    better = int((ours_tr < peer_tr - 1e-4).sum())
    print(f"pairs where ours is worse by > 0.1 mm (truncated RMSE): {worse} of {b}; better: "
          f"{better}")
    if args.independent:
        print(f"converged: ours {res.converged.float().mean():.3f}, mean iterations "
              f"{res.iterations.float().mean():.1f}")
        return 0
    # Algorithm 1 picks the best patch per subset: compare that choice
    o_best = ours_tr.reshape(len(subsets), len(patches)).min(1).values
    p_best = peer_tr.reshape(len(subsets), len(patches)).min(1).values
    print(f"best-patch residual per subset, mean: ours {o_best.mean() * 1e3:.4f} mm, peer "
          f"{p_best.mean() * 1e3:.4f} mm")
    print(f"converged: ours {res.converged.float().mean():.3f}, mean iterations "
          f"{res.iterations.float().mean():.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
