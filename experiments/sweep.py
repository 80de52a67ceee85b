"""Sweeps over configurations x seeds (the Fig. 4 / Fig. 5 comparisons).

Each job is one ``hgrasp learn --config CFG --seed S --out OUT/<cfg>_s<S>`` in its own process
(one torch thread each), run by a local process pool (default) or by Ray (``--ray``, when
installed: ``pip install -e '.[distributed]'``). A job whose run directory already holds a
run is resumed instead, so an interrupted sweep is continued by running it again. At the end
``hgrasp report`` draws every run of each configuration.

Usage::

    python experiments/sweep.py experiments/fig4_*.yaml --seeds 0 1 2 3 4 --out runs/fig4
    python experiments/sweep.py experiments/fig5_*.yaml --seeds 0 1 2 --out runs/fig5 --jobs 2
    python experiments/sweep.py experiments/fig4_reps_ucb.yaml --seeds 0 --trials 40 --out /tmp/s
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import pathlib
import subprocess
import sys


def _job(config: str, seed: int, out: str, trials: int | None) -> tuple[str, int, str]:
    run = pathlib.Path(out) / f"{pathlib.Path(config).stem}_s{seed}"
    if (run / "trials.db").exists():
        cmd = ["hgrasp", "learn", "--resume", str(run)]
    else:
        cmd = ["hgrasp", "learn", "--config", config, "--seed", str(seed), "--out", str(run)]
    if trials is not None:
        cmd += ["--trials", str(trials)]
    cmd.append("--no-progress")
    env = dict(os.environ, RERUN_ANALYTICS="off", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-3:]
    return str(run), proc.returncode, "\n".join(tail)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("configs", nargs="+")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2)))
    ap.add_argument("--ray", action="store_true", help="run the jobs on Ray instead")
    args = ap.parse_args(argv)
    for c in args.configs:
        if not pathlib.Path(c).is_file():
            print(f"sweep: error: no configuration file {c!r}", file=sys.stderr)
            return 2
    jobs = [(c, s) for c in args.configs for s in args.seeds]
    results = []
    if args.ray:
        try:
            import ray
        except ImportError:
            print("sweep: error: --ray needs ray (pip install -e '.[distributed]')",
                  file=sys.stderr)
            return 2
        ray.init(num_cpus=args.jobs, include_dashboard=False)
        remote = ray.remote(num_cpus=1)(_job)
        results = ray.get([remote.remote(c, s, args.out, args.trials) for c, s in jobs])
    else:
        with cf.ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futs = [pool.submit(_job, c, s, args.out, args.trials) for c, s in jobs]
            for f in cf.as_completed(futs):
                results.append(f.result())
                print(f"{results[-1][0]}: exit {results[-1][1]}\n{results[-1][2]}", flush=True)
    failed = [r for r in results if r[1] != 0]
    for c in args.configs:
        prefix = pathlib.Path(c).stem + "_s"
        runs = [r[0] for r in results
                if pathlib.Path(r[0]).name.startswith(prefix) and r[1] == 0]
        if runs:
            subprocess.run(["hgrasp", "report", *runs, "--out",
                            str(pathlib.Path(args.out) / f"report_{pathlib.Path(c).stem}")])
    print(f"{len(results) - len(failed)} of {len(results)} runs finished")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
