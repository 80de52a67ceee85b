"""A trained run's final policies among boxes, with and without the collision cost.

Evaluates the latest state of a run (greedy selection, the policies' mean theta, no
learning: what ``hgrasp eval`` does) on the six training objects with ``--boxes`` boxes
placed around each object (``SceneConfig.obstacle_distance``, the boxes of
``env.obstacles``), once with the collision cost of eq. 23-25 subtracted from the
selection and once without, on the same scenes. Prints, for each, the successes and
outcomes, and how the object's own grasp type's candidates split by their mean approach's
planned clearance from the table and the boxes (``CandidateRecord.clearance``): all clear,
some blocked, all blocked. The cost can only help where some are blocked and some are
not: it moves the choice to a free candidate of the same type.

Usage::

    python experiments/clutter_check.py RUN [--boxes 2] [--distance 0.09 0.14]
        [--poses 10] [--seed 7]
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from dataclasses import replace

os.environ.setdefault("OMP_NUM_THREADS", "1")


def evaluate(run: str, cost: bool, boxes: int, distance: tuple[float, float], poses: int,
             seed: int) -> tuple[list, dict[str, int]]:
    """The evaluation's trial records and the own type's candidate split."""
    import numpy as np

    from hgrasp_torch.learning.config import config_from_store
    from hgrasp_torch.learning.evaluation import evaluate_learner
    from hgrasp_torch.learning.learner import HierarchicalLearner
    from hgrasp_torch.learning.run import limit_threads, make_environment
    from hgrasp_torch.learning.store import RunStore
    from hgrasp_torch.sim import SceneConfig

    with RunStore.open(run) as store:
        config = config_from_store(store.config_yaml)
        _, state = store.final_state()
    config = replace(config, env=replace(config.env, objects="training", obstacles=True,
                                         num_obstacles=boxes),
                     collision=replace(config.collision, enabled=cost),
                     record=replace(config.record, rerun=False))
    limit_threads(1)
    env = make_environment(config, seed=seed, scene=SceneConfig(num_obstacles=boxes,
                                                                obstacle_distance=distance))
    try:
        learner = HierarchicalLearner.from_state_dict(env, config, state)
        _, records = evaluate_learner(learner, sorted(env.objects), poses, seed)
    finally:
        env.close()
    split = collections.Counter()
    for r in records:
        split["executed approach blocked"] += int(r.clearance < 0.0)
        own = np.asarray([c.clearance for c in r.candidates
                          if c.grasp_type == r.own_grasp_type]) < 0.0
        split["no own-type candidate" if own.size == 0 else "all blocked" if own.all()
              else "some blocked" if own.any() else "all clear"] += 1
    return list(records), dict(split)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--boxes", type=int, default=2)
    ap.add_argument("--distance", type=float, nargs=2, default=(0.09, 0.14),
                    metavar=("MIN", "MAX"), help="box centres' distance from the object (m)")
    ap.add_argument("--poses", type=int, default=10, help="scenes per object")
    ap.add_argument("--seed", type=int, default=7, help="seed of the scenes")
    a = ap.parse_args(argv)
    print(f"{a.run}: {a.boxes} boxes at {a.distance[0]:.2f}-{a.distance[1]:.2f} m, "
          f"{a.poses} scenes per object, seed {a.seed}")
    for cost in (False, True):
        records, split = evaluate(a.run, cost, a.boxes, tuple(a.distance), a.poses, a.seed)
        n, s = len(records), sum(r.success for r in records)
        outcomes = collections.Counter(r.outcome for r in records)
        print(f"cost {'on ' if cost else 'off'}: {s} / {n} held; outcomes {dict(outcomes)}; "
              f"own type's candidates {split}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
