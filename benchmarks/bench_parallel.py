"""Parallel trials against one trial at a time: success per trial and per wall-clock second.

For each seed, runs ``hgrasp learn`` with the defaults (``--trials`` trials, the seed's
demonstrations from ``--demos-from DIR/SEED`` when given, so every q starts from the same
ones) once for each ``q`` of ``--parallel``, one run after another so that they do not share
the cores, and reads back from each run store: the success rate over all trials and over
the last 100, the wall time of the trials (from the first trial's commit to the last's,
setup and demonstrations excluded) and successes per minute of that time.

    python benchmarks/bench_parallel.py --seeds 0 1 --trials 200 --parallel 1 2 \\
        --out /tmp/bench_parallel
"""

from __future__ import annotations

import argparse
import datetime as dt
import pathlib
import sqlite3
import subprocess
import sys
import time


def _read(run: pathlib.Path) -> tuple[list[int], float]:
    with sqlite3.connect(run / "trials.db") as c:
        rows = c.execute("SELECT success, committed_at, t_total FROM trials ORDER BY trial"
                         ).fetchall()
    succ = [int(r[0]) for r in rows]
    t0 = dt.datetime.fromisoformat(rows[0][1]).timestamp() - float(rows[0][2])
    t1 = dt.datetime.fromisoformat(rows[-1][1]).timestamp()
    return succ, t1 - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--parallel", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--demos-from", metavar="DIR", help="DIR/<name>_sSEED or DIR/SEED run "
                    "directories whose demonstrations the runs reuse")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| seed | q | success, all trials | last 100 | trials' wall time (s) | "
             "s / trial | successes / min |", "|---|---|---|---|---|---|---|"]
    for seed in a.seeds:
        for q in a.parallel:
            run = out / f"s{seed}_q{q}"
            if not (run / "trials.db").is_file():
                cmd = [sys.executable, "-m", "hgrasp_torch.cli", "learn", "--seed", str(seed),
                       "--trials", str(a.trials), "--parallel", str(q), "--out", str(run),
                       "--no-progress", "--no-rerun"]
                if a.demos_from:
                    src = next(iter(sorted(pathlib.Path(a.demos_from).glob(f"*_s{seed}"))),
                               pathlib.Path(a.demos_from) / str(seed))
                    cmd += ["--demos-from", str(src)]
                t = time.perf_counter()
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                print(f"seed {seed} q {q}: {time.perf_counter() - t:.0f} s", file=sys.stderr)
            succ, wall = _read(run)
            n = len(succ)
            last = succ[-100:]
            lines.append(f"| {seed} | {q} | {100 * sum(succ) / n:.1f} % | "
                         f"{100 * sum(last) / len(last):.0f} % | {wall:.0f} | {wall / n:.2f} | "
                         f"{60 * sum(succ) / wall:.1f} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
