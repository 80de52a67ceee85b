"""Learning overhead: the share of wall time spent outside physics stepping.

Runs a real learning run (the simulator, the default configuration: REPS + UCB on the six
training objects) and prints the per-phase breakdown of the trials plus the share of time
outside ``stepSimulation``. Target: 25% or less of the trials' wall time.

Two shares are printed:

- per trial: (sum of trial wall times - physics) / sum of trial wall times, where physics
  is what the simulator reports as its stepping time (``RolloutResult.timings["physics"]``);
- whole process: (process wall time - physics) / process wall time, where physics now
  also counts the demonstrations' stepping; this adds setup, the rest of the
  demonstrations, checkpoint and database writes, and the Rerun recording.

Usage::

    python benchmarks/bench_learning_overhead.py              # 400 trials (slow)
    python benchmarks/bench_learning_overhead.py --trials 40  # shorter
    python benchmarks/bench_learning_overhead.py --trials 40 --no-rerun

Nothing is asserted: the figures are printed.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

os.environ.setdefault("RERUN_ANALYTICS", "off")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None, help="YAML configuration (default: defaults)")
    ap.add_argument("--no-rerun", action="store_true", help="do not record RUN/run.rrd")
    ap.add_argument("--out", default=None, help="keep the run here (default: a temp dir)")
    args = ap.parse_args(argv)

    from hgrasp_torch.learning.config import load_config
    from hgrasp_torch.learning.run import RunOptions, phase_breakdown, run_learning
    from hgrasp_torch.learning.store import read_trials

    cfg = load_config(args.config, [f"trials={args.trials}", f"seed={args.seed}",
                                    f"record.rerun={'false' if args.no_rerun else 'true'}"])
    tmp = None
    if args.out:
        out = pathlib.Path(args.out)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="hgrasp-bench-")
        out = pathlib.Path(tmp.name) / "run"
    closers = []

    def recorder(store, config, env):
        if not config.record.rerun:
            return []
        from hgrasp_torch.viz.session import open_run_logger

        logger, close = open_run_logger(store, config, env)
        closers.append(close)
        return [logger]

    t0 = time.perf_counter()
    try:
        summary = run_learning(out, config=cfg, options=RunOptions(progress=True,
                                                                   observer_factory=recorder))
    finally:
        for c in closers:
            c()
    wall = time.perf_counter() - t0
    records = read_trials(out)
    pb = phase_breakdown(records)
    physics = pb.totals["physics"]
    # the demonstrations are rollouts too: their stepping is physics, not overhead
    from hgrasp_torch.learning.run import load_demonstrations

    demo_physics = sum(float(d.result.timings.get("physics", 0.0))
                       for d in load_demonstrations(out))
    print(summary.format())
    print()
    print(f"trials: {len(records)}; Rerun recording: {'off' if args.no_rerun else 'on'}; "
          f"torch threads: {cfg.threads}")
    print(f"share outside physics, per trial:    {100 * pb.overhead_share:5.1f}%  "
          f"(target <= 25%)")
    phys_all = physics + demo_physics
    print(f"share outside physics, whole process: {100 * (wall - phys_all) / wall:5.1f}%  "
          f"({wall:.1f} s wall, {phys_all:.1f} s physics of which demonstrations "
          f"{demo_physics:.1f} s; setup, demonstrations, checkpoints and commits "
          f"{wall - pb.totals['total']:.1f} s)")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
