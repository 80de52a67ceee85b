"""Which scripted grasps hold the soft bag, by the bag's yaw; prints a Markdown table.

The bag ``deformable`` (12 x 8 x 5 cm, Sec. 4.3) is placed at yaws measured from lying
along x (0 deg: its 8 cm width along y, across the closing direction of the recipes' pinch,
whose fingers point along -y) to lying along y (90 deg). At each yaw every variant below is
executed once and judged by the simulated person of ``hgrasp_torch.sim.judges``:

- ``precision +0 / -2 / -3 cm``: the scripted pinch (fingers along -y, as the learned
  policies pinch every object) at the rule's height and lowered 2 or 3 cm, so that the
  fingertips sink in around the bag's centre;
- ``precision aligned -2 cm``: the same pinch lowered 2 cm and turned about the vertical to
  close across the bag's width (fingers along the width axis, the sign nearer -y), where
  the arm can reach it;
- ``power`` and ``medium wrap``: the scripted rules.

A cell is ``yes`` (judged held), the physics outcome otherwise. The bag's yaw is set by
choosing the scene seed whose placement has it (the placement is checked after the reset).

Usage::

    python experiments/bag_feasibility.py [--yaws 0,15,30,45,60,90] [--workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

VARIANTS = ("precision +0 cm", "precision -2 cm", "precision -3 cm", "precision aligned -2 cm",
            "power", "medium wrap")


def _folded(yaw: float) -> float:
    """The bag's yaw (rad) as degrees from lying along x, in [0, 90] (it is symmetric)."""
    d = abs(math.degrees((yaw + math.pi / 2) % math.pi - math.pi / 2))
    return min(d, 180.0 - d)


def seed_for_yaw(target_deg: float, tol: float = 1.5) -> int:
    """A scene seed whose placement gives the bag a yaw within ``tol`` degrees of
    ``target_deg`` (from lying along x), from the simulator's placement draw."""
    import numpy as np

    from hgrasp_torch.sim.config import SceneConfig
    from hgrasp_torch.sim.simulator import draw_placement

    sc = SceneConfig()
    for s in range(1, 100_000):
        _, yaw = draw_placement(np.random.default_rng(s), sc)
        if abs(_folded(yaw) - target_deg) < tol:
            return s
    raise RuntimeError(f"no seed places the bag at {target_deg} deg")


def run_yaw(target_deg: float) -> tuple[float, dict[str, str]]:
    # PyBullet prints each soft body's mesh sizes on standard output: send them to standard
    # error so that standard output is the table alone
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        return _run_yaw(target_deg)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _run_yaw(target_deg: float) -> tuple[float, dict[str, str]]:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.sim import GraspSimulator
    from hgrasp_torch.sim.grasps import scripted_theta
    from hgrasp_torch.sim.judges import SimulatedJudge

    judge = SimulatedJudge()
    seed = seed_for_yaw(target_deg)
    out: dict[str, str] = {}
    with GraspSimulator(objects=["deformable"], seed=0) as sim:
        tool = sim.model.description.tool
        for name in VARIANTS:
            sim.reset("deformable", seed=seed)
            geo = sim.scene.obj.geometry
            got = _folded(geo.yaw)
            if abs(got - target_deg) > 2.0:
                raise RuntimeError(f"seed {seed} placed the bag at {got:.1f} deg, not "
                                   f"{target_deg}: the placement draw has changed")
            g = (GraspType.POWER if name == "power" else GraspType.MEDIUM_WRAP
                 if name == "medium wrap" else GraspType.PRECISION)
            if "aligned" in name:
                width = np.array([-math.sin(geo.yaw), math.cos(geo.yaw), 0.0])
                width = -width if width[1] > 0 else width
                rec = sim.recipes[g]
                rec = dataclasses.replace(rec, approach={**rec.approach,
                                                         "finger_direction": tuple(width)})
                theta = scripted_theta(rec, geo, tool.position, tool.quaternion)
            else:
                theta = sim.scripted_theta(g)
            if g is GraspType.PRECISION:
                dz = float(name.split()[-2]) / 100.0
                theta[[2, 5]] += dz  # the grasp and the via point
            res = sim.execute(theta, g)
            verdict = judge.judge(sim, res, theta, g)
            out[name] = "yes" if verdict.success else res.outcome.value
    return got, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--yaws", default="0,15,30,45,60,90",
                    help="bag yaws (deg from lying along x), comma separated")
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args(argv)
    yaws = [float(y) for y in a.yaws.split(",")]
    if a.workers > 1:
        from multiprocessing import get_context

        with get_context("spawn").Pool(a.workers) as pool:
            rows = pool.map(run_yaw, yaws)
    else:
        rows = [run_yaw(y) for y in yaws]
    print("| bag yaw | " + " | ".join(VARIANTS) + " |")
    print("|---" * (len(VARIANTS) + 1) + "|")
    for got, out in rows:
        print(f"| {got:.0f} deg | " + " | ".join(out[v] for v in VARIANTS) + " |")
    held = sum(v == "yes" for _, out in rows for v in out.values())
    print(f"\n{held} of {len(rows) * len(VARIANTS)} held", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
