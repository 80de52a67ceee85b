"""Wall time of a soft-body rollout against a rigid one (paper Sec. 4.3's bag of cables).

Alternates, in one process, a rigid rollout (the scripted precision pinch on P1, the
rigid world at 1/480 s) and a soft one (the scripted pinch lowered 2 cm, around the centre
of the ``deformable`` bag, the deformable world at the bag's own 1/960 s step), and the
same soft rollout at the rigid objects' 1/480 s step (``soft@480``: cheaper, but the
pinch does not hold the bag there), each after its ``reset``, so all see the same machine
load. Reports per kind: outcome counts, the
rollout's wall time (``execute``: plan, physics, contacts; mean, min, max), the physics
share, simulated seconds and physics cost per step, and the reset's wall time (placement,
the soft body's settling, the camera); then the soft/rigid ratio of the mean rollout wall
times (the target: 3 or less) and the load average. Exits 0.

Usage::

    python benchmarks/bench_deformable.py [--rollouts 4] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=4, help="rollouts of each kind")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.sim import GraspSimulator, SceneConfig, SimConfig, get_object
    from hgrasp_torch.sim.objects import SoftBodySpec

    g = GraspType.PRECISION
    # one simulator each (the world kind follows the object; separate ones keep each warm)
    lying = SimConfig(scene=SceneConfig(yaw_range=0.0))
    bag = get_object("deformable")
    coarse = bag.with_(soft=SoftBodySpec(time_step=1.0 / 480.0))
    rigid = GraspSimulator(objects=["P1"], seed=a.seed)
    soft = GraspSimulator(objects=[bag], seed=a.seed, config=lying)
    soft480 = GraspSimulator(objects=[coarse], seed=a.seed, config=lying)
    sims = {"rigid": rigid, "soft": soft, "soft@480": soft480}
    rng = np.random.default_rng(a.seed)
    for sim, name in ((rigid, "P1"), (soft, "deformable")):  # warm-up: IK caches
        sim.reset(name, seed=0)
        sim.execute(sim.scripted_theta(g), g)
    load0 = os.getloadavg()[0]
    rows: dict[str, dict[str, list]] = {k: {"wall": [], "phys": [], "sim": [], "reset": [],
                                            "steps": [], "out": []} for k in sims}
    for _ in range(a.rollouts):
        seed = int(rng.integers(2**31))
        for kind, name, dz in (("rigid", "P1", 0.0), ("soft", "deformable", -0.02),
                               ("soft@480", "deformable", -0.02)):
            sim = sims[kind]
            t = time.perf_counter()
            sim.reset(name, seed=seed)
            rows[kind]["reset"].append(time.perf_counter() - t)
            theta = sim.scripted_theta(g)
            theta[[2, 5]] += dz
            t = time.perf_counter()
            res = sim.execute(theta, g)
            rows[kind]["wall"].append(time.perf_counter() - t)
            rows[kind]["phys"].append(res.timings["physics"])
            rows[kind]["sim"].append(res.timings["simulated"])
            rows[kind]["steps"].append(res.timings["simulated"] / sim.scene.time_step)
            rows[kind]["out"].append(res.outcome.value)
    load1 = os.getloadavg()[0]
    print("| kind | step (s) | rollouts | outcomes | rollout wall (s) mean [min, max] | "
          "physics share | simulated (s) | physics / step (ms) | reset (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind, sim in sims.items():
        r = rows[kind]
        outs = ", ".join(f"{o} {r['out'].count(o)}" for o in sorted(set(r["out"])))
        w = r["wall"]
        print(f"| {kind} | 1/{round(1 / sim.scene.time_step)} | {len(w)} | {outs} | "
              f"{statistics.mean(w):.2f} [{min(w):.2f}, {max(w):.2f}] | "
              f"{sum(r['phys']) / sum(w) * 100:.0f}% | {statistics.mean(r['sim']):.2f} | "
              f"{sum(r['phys']) / sum(r['steps']) * 1e3:.2f} | "
              f"{statistics.mean(r['reset']):.2f} |")
    print()
    for kind in ("soft", "soft@480"):
        ratio = statistics.mean(rows[kind]["wall"]) / statistics.mean(rows["rigid"]["wall"])
        per_step = ((sum(rows[kind]["phys"]) / sum(rows[kind]["steps"]))
                    / (sum(rows["rigid"]["phys"]) / sum(rows["rigid"]["steps"])))
        print(f"{kind} / rigid rollout wall time: {ratio:.1f}x (target <= 3x); physics per "
              f"step {per_step:.1f}x")
    print(f"load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores")
    for sim in sims.values():
        sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
