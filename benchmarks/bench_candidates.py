"""Algorithm 1 per observation: one joint call for all grasp types, exhaustive or screened
(the learner's default), against an exhaustive call per grasp type.

:func:`~hgrasp_torch.perception.find_candidates_by_type` searches the three grasp types in
one call against one spatial index of the cloud, one batched ICP call per stage; the N
seeds are shared, so a type's candidates are those of a call for it alone with the same
generator. The peer, measured in the same run on the same clouds, seeds and databases, is
the same search without screening called once per grasp type. Screening (the default,
``screen_keep=3``): every (patch, yaw) hypothesis first runs 6 ICP iterations on a 16-point
subsample of its patch, and only each subset's 3 best get the full point-to-plane fit.

Clouds: the simulator's camera on the six training objects (two poses each). Databases:
the demonstrations' contact patches (12 scripted demonstrations per grasp type), then
padded to 32 and 64 patches a type with copies turned about z and perturbed by 2 mm
(shape-alike patches, as a long run accumulates them on its symmetric objects).

Printed per database size: CPU time per observation (process time, one torch thread) of
the three, the speed-up against the peer, and the mean truncated point-to-plane residual of
the candidates each returns (lower is better). These run on the default backend (the
compiled kernels on a CPU). A fourth column runs the screened search on the torch core
(``backend="torch"``), the peer of the compiled kernels; the line under the table says
whether the two returned the same candidates. Nothing is asserted.

Usage::

    python benchmarks/bench_candidates.py
    python benchmarks/bench_candidates.py --repeats 3 --candidates 5
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

os.environ.setdefault("RERUN_ANALYTICS", "off")


def _pad(db, per_type: int, seed: int = 0):
    """A copy of ``db`` with every grasp type padded to ``per_type`` patches."""
    import torch

    from hgrasp_torch.perception import ContactDatabase

    out = ContactDatabase(radius=db.radius, max_patches_per_type=max(per_type, 1))
    g = torch.Generator().manual_seed(seed)
    for gt in db.grasp_types:
        base = list(db.patches(gt))
        lst = out._patches.setdefault(gt, [])
        lst.extend(base[:per_type])
        i = 0
        while len(lst) < per_type:
            p = base[i % len(base)]
            i += 1
            a = float(torch.rand(1, generator=g)) * 2 * math.pi
            c, s = math.cos(a), math.sin(a)
            rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
            mid = p.points.mean(0)
            noise = 0.002 * torch.randn(p.points.shape, generator=g, dtype=torch.float64)
            lst.append(dataclasses.replace(
                p, points=(p.points - mid) @ rot.T + mid + noise,
                centers=(p.centers - mid) @ rot.T + mid, normals=p.normals @ rot.T,
                serial=10_000 + i))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--candidates", type=int, default=5, help="N per grasp type (learner: 5)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="+", default=[0, 32, 64],
                    help="patches per type (0: the demonstrations' database as it is)")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.learning.config import load_config
    from hgrasp_torch.learning.learner import HierarchicalLearner
    from hgrasp_torch.learning.run import make_demonstrations, make_environment
    from hgrasp_torch.perception import find_candidates_by_type, find_grasp_candidates

    cfg = load_config(None, ["seed=0"])
    env = make_environment(cfg, seed=0)
    print("demonstrations (36 rollouts) ...", flush=True)
    learner, _ = HierarchicalLearner.from_demonstrations(env, cfg, make_demonstrations(env, cfg))
    db0 = learner.database
    obs = [env.reset(name, seed=100 + i)
           for i, name in enumerate(["P1", "P2", "M1", "M2", "W1", "W2"] * 2)]
    types = list(GraspType)

    def gen(seed):
        return torch.Generator().manual_seed(seed)

    def joint(db, o, seed, **kw):
        return list(find_candidates_by_type(
            o.points, db, args.candidates, types, generator=gen(seed), normals=o.normals,
            camera_position=o.camera_position, **kw).values())

    def torch_core(db, o, seed):
        return joint(db, o, seed, backend="torch")

    def exhaustive(db, o, seed):
        return joint(db, o, seed, screen_keep=None)

    def per_type(db, o, seed):  # the same seeds: the first draw of the same generator
        return [find_grasp_candidates(
            o.points, db, args.candidates, grasp_type=g, generator=gen(seed),
            normals=o.normals, camera_position=o.camera_position, screen_keep=None)
            for g in types]

    print(f"{len(obs)} clouds of {min(len(o.points) for o in obs)}-"
          f"{max(len(o.points) for o in obs)} points; N = {args.candidates} per type; "
          "CPU ms per observation (speed-up vs per type) and mean residual (mm)")
    print(f"{'patches/type':>12} | {'per type (peer)':>18} | {'joint':>22} | "
          f"{'joint, screened':>22} | {'screened, torch core':>26}")
    for size in args.sizes:
        db = db0 if size == 0 else _pad(db0, size)
        label = "/".join(str(len(db.patches(g))) for g in types)
        res, cpu, found = {}, {}, {}
        for name, fn in (("per_type", per_type), ("joint", exhaustive), ("screened", joint),
                         ("torch", torch_core)):
            fn(db, obs[0], 0)  # warm-up (and the kernels' compilation)
            t0 = time.process_time()
            out = []
            for r in range(args.repeats):
                for o in obs:
                    out.extend(fn(db, o, r))
            cpu[name] = (time.process_time() - t0) / (args.repeats * len(obs))
            vals = [c.residuals.numpy() for c in out if len(c)]
            res[name] = 1000 * float(np.concatenate(vals).mean()) if vals else float("nan")
            found[name] = out
        cells = [f"{1000 * cpu['per_type']:8.1f} ms {res['per_type']:5.2f}"]
        for name in ("joint", "screened"):
            cells.append(f"{1000 * cpu[name]:8.1f} ms {cpu['per_type'] / cpu[name]:4.1f}x "
                         f"{res[name]:5.2f}")
        speed = cpu["torch"] / cpu["screened"]
        cells.append(f"{1000 * cpu['torch']:8.1f} ms, compiled {speed:4.2f}x")
        print(f"{label:>12} | {cells[0]:>18} | {cells[1]:>22} | {cells[2]:>22} | {cells[3]:>26}")
        same = [bool(torch.equal(a.patch_index, b.patch_index)
                     and torch.allclose(a.contexts, b.contexts, atol=1e-9))
                for a, b in zip(found["screened"], found["torch"], strict=True)]
        worst = max((float((a.residuals - b.residuals).abs().max()) for a, b in
                     zip(found["screened"], found["torch"], strict=True) if len(a) and
                     a.residuals.shape == b.residuals.shape), default=0.0)
        print(f"{'':>12}   compiled vs torch core: {sum(same)} / {len(same)} candidate sets "
              f"the same (patches, contexts to 1e-9 m); residuals differ by <= {worst:.1e} m")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
