"""Measures the grasp-type x training-object exclusivity matrix and prints a Markdown table.

Each cell: ``--trials`` scripted grasps (the demonstrations' rule with its natural
variation) of one grasp type on one training object, each on a fresh random placement
(+-1 cm, random yaw). A clean matrix has >= 90% on the diagonal blocks (a type on its own
objects) and <= 30% elsewhere (paper Fig. 3: each object is grasped by one type only).
``--finger-direction`` replaces every recipe's approach direction (the world direction of
the palm's +z, ``[0, -1, 0]`` in the grasp file): the same rules from another side.

Usage::

    python experiments/exclusivity_matrix.py --trials 20 [--seed 0] [--workers 2]
        [--robot iiwa_shadow | shadow_hand_free] [--finger-direction 0 1 0]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def run_cell(args: tuple) -> tuple[str, str, list[str], float, float]:
    import dataclasses

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.sim import GraspSimulator

    gname, obj, trials, seed, robot, direction = args
    g = GraspType.parse(gname)
    sim = GraspSimulator(robot=robot, seed=seed)
    if direction is not None:
        r = sim.recipes[g]
        sim.recipes[g] = dataclasses.replace(
            r, approach={**r.approach, "finger_direction": list(direction)})
    rng = np.random.default_rng([seed, int(g), sum(map(ord, obj))])
    outcomes, wall, phys = [], 0.0, 0.0
    for _ in range(trials):
        sim.reset(obj, seed=int(rng.integers(2**31)))
        theta = sim.scripted_theta(g, rng)
        r = sim.execute(theta, g)
        outcomes.append(r.outcome.value)
        wall += r.timings.get("total", 0.0)
        phys += r.timings.get("physics", 0.0)
    sim.close()
    return gname, obj, outcomes, wall, phys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--types", default="precision,medium_wrap,power")
    ap.add_argument("--objects", default="P1,P2,M1,M2,W1,W2")
    ap.add_argument("--robot", default="iiwa_shadow", help="robot description name or path")
    ap.add_argument("--finger-direction", type=float, nargs=3, default=None,
                    metavar=("X", "Y", "Z"), help="every recipe's approach direction (world "
                    "direction of the palm's +z) instead of the grasp file's")
    a = ap.parse_args(argv)
    types = a.types.split(",")
    objects = a.objects.split(",")
    direction = None if a.finger_direction is None else tuple(a.finger_direction)
    jobs = [(g, o, a.trials, a.seed, a.robot, direction) for g in types for o in objects]
    t0 = time.perf_counter()
    if a.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(a.workers) as pool:
            results = pool.map(run_cell, jobs)
    else:
        results = []
        for j in jobs:
            results.append(run_cell(j))
            print(f"  {j[0]:>12s} on {j[1]}: {results[-1][2].count('success')}/{a.trials}",
                  file=sys.stderr, flush=True)
    elapsed = time.perf_counter() - t0
    cell = {(g, o): oc for g, o, oc, _, _ in results}
    wall = sum(r[3] for r in results)
    phys = sum(r[4] for r in results)
    n = sum(len(r[2]) for r in results)
    side = "" if direction is None else f", fingers along {list(direction)}"
    print(f"Exclusivity matrix ({a.robot}{side}): successes out of {a.trials} trials per "
          f"cell (seed {a.seed})\n")
    print("| grasp \\ object | " + " | ".join(objects) + " |")
    print("|---|" + "---|" * len(objects))
    for g in types:
        print(f"| {g} | " + " | ".join(str(cell[(g, o)].count("success")) for o in objects) + " |")
    print("\nFailure outcomes per cell:")
    for g in types:
        for o in objects:
            c = collections.Counter(x for x in cell[(g, o)] if x != "success")
            if c:
                print(f"- {g} on {o}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    print(f"\n{n} rollouts in {elapsed:.0f} s ({a.workers} worker(s)); mean rollout "
          f"{wall / max(n, 1):.2f} s wall, physics {100 * phys / max(wall, 1e-9):.0f}% of it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
