"""Wall time of one grasp rollout and the share spent stepping physics, per grasp type.

Each rollout is one ``GraspSimulator.execute`` (plan + physics + contacts/quality) of the
scripted theta on the type's own training objects, after a ``reset`` (placement + camera,
reported separately). The target: one rollout in 1 s or less at the settings that grasp
reliably, physics >= 80% of it. Prints the figures, a per-phase breakdown (simulated
seconds, physics wall seconds and cost per step of each phase) and the machine's load
average (the machine is shared: other processes' load is in the wall times); exits 0.

Usage::

    python benchmarks/bench_rollout.py [--rollouts 6] [--seed 0]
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
    ap.add_argument("--rollouts", type=int, default=6, help="rollouts per grasp type")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.sim import GraspSimulator, training_objects

    t0 = time.perf_counter()
    sim = GraspSimulator(seed=a.seed)
    print(f"simulator construction: {time.perf_counter() - t0:.2f} s (robot URDF, recipes)")
    ph = sim.config.physics
    print(f"physics: step {ph.time_step:.5f} s, {ph.solver_iterations} solver iterations, "
          f"cone friction {ph.cone_friction}")
    load0 = os.getloadavg()[0]
    rng = np.random.default_rng(a.seed)
    # warm-up (first IK call builds caches)
    sim.reset("P1", seed=0)
    sim.execute(sim.scripted_theta(GraspType.PRECISION), GraspType.PRECISION)
    print("\n| grasp type | rollouts | success | wall / rollout (s) mean [min, max] | "
          "physics share | plan (s) | sim time (s) | reset+camera (s) |")
    print("|---|---|---|---|---|---|---|---|")
    all_wall, all_phys = [], []
    phases: dict = {}
    for g in GraspType:
        objs = [o.name for o in training_objects(g)]
        walls, phys, plans, resets, succ, simt = [], [], [], [], 0, []
        for i in range(a.rollouts):
            t = time.perf_counter()
            sim.reset(objs[i % len(objs)], seed=int(rng.integers(2**31)))
            resets.append(time.perf_counter() - t)
            th = sim.scripted_theta(g, rng)
            r = sim.execute(th, g)
            walls.append(r.timings["total"])
            phys.append(r.timings["physics"])
            plans.append(r.timings["plan"])
            succ += r.success
            simt.append(r.timings.get("simulated", 0.0))
            ph_g = phases.setdefault(g.label, {})
            for k, v in r.timings.items():
                if k.startswith("simulated."):
                    e = ph_g.setdefault(k[10:], [0.0, 0.0])
                    e[0] += v / a.rollouts
                    e[1] += r.timings.get("physics." + k[10:], 0.0) / a.rollouts
        all_wall += walls
        all_phys += phys
        share = sum(phys) / sum(walls)
        print(f"| {g.label} | {a.rollouts} | {succ}/{a.rollouts} | {statistics.mean(walls):.2f} "
              f"[{min(walls):.2f}, {max(walls):.2f}] | {100 * share:.0f}% | "
              f"{statistics.mean(plans):.3f} | {statistics.mean(simt):.2f} | "
              f"{statistics.mean(resets):.3f} |")
    print(f"\nall: {statistics.mean(all_wall):.2f} s per rollout, physics "
          f"{100 * sum(all_phys) / sum(all_wall):.0f}% of it "
          f"(target <= 1 s, >= 80%; the machine's other load is in these numbers)")
    print(f"load average (1 min) at start {load0:.2f}, at end {os.getloadavg()[0]:.2f} "
          f"({os.cpu_count()} cores)")
    print("\nper phase, mean per rollout: simulated s / physics wall s / ms per step")
    for g, ph_g in phases.items():
        print(f"- {g}: " + ", ".join(
            f"{k} {v[0]:.3f} / {v[1]:.3f} / {1e3 * v[1] / max(v[0] / ph.time_step, 1):.2f}"
            for k, v in ph_g.items()))
    # the cost of one physics step with the hand closed on an object, for reference
    sim.reset("W1", seed=1)
    import pybullet as p

    n = 480
    t = time.perf_counter()
    for _ in range(n):
        p.stepSimulation(physicsClientId=sim.scene.client)
    ms = 1e3 * (time.perf_counter() - t) / n
    print(f"bare stepSimulation (robot + object, no grasp): {ms:.2f}"
          f" ms per step")
    sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
