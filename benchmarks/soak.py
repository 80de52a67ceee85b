"""Soak: one long learning run, interrupted and resumed, watched from outside.

Runs ``hgrasp learn`` with the default configuration for ``--trials`` trials (2,000 by
default) in a child process, interrupts it with SIGINT (a user's Ctrl-C) once
``--interrupt-at`` trials are committed, resumes it with ``hgrasp learn --resume`` to the
end, and samples the learner process's resident memory and the number of committed trials
every ``--sample`` seconds. At the end it checks what a user would read back: the store's
integrity (``PRAGMA integrity_check``), every trial readable, the checkpoints loadable, and
every Rerun recording segment readable by ``rerun rrd verify`` (when the ``rerun`` CLI is on
the PATH).

Writes ``OUT/soak.csv`` (elapsed s, phase, committed trials, resident MiB) and prints, per
block of 100 trials, the resident size at the block's end, the mean wall time per trial
and the mean time of the upper level's selection and update (the parts that grow with the
GPs), as the run store recorded them.

    python benchmarks/soak.py --out /tmp/soak --trials 2000 --interrupt-at 1000 \
        [--set gp.inducing_points=400]
"""

from __future__ import annotations

import argparse
import csv
import os
import pathlib
import shutil
import signal
import sqlite3
import subprocess
import sys
import time


def _rss_mib(pid: int) -> float:
    """Resident set size of ``pid`` and its children (MiB), from /proc."""
    total = 0
    pids = [pid]
    try:
        kids = pathlib.Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        pids += [int(k) for k in kids]
    except OSError:
        pass
    for p in pids:
        try:
            for line in pathlib.Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            continue
    return total / 1024.0


def _committed(db: pathlib.Path) -> int:
    if not db.is_file():
        return 0
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
        try:
            return int(conn.execute("SELECT COUNT(*) FROM trials").fetchone()[0])
        finally:
            conn.close()
    except sqlite3.Error:
        return -1


def _watch(cmd: list[str], run: pathlib.Path, phase: str, t0: float, rows: list,
           sample: float, interrupt_at: int | None, log) -> int:
    # a soak started in the background of a non-interactive shell inherits SIGINT ignored,
    # and Python then installs no KeyboardInterrupt handler: restore the default for the run
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    db = run / "trials.db"
    sent = False
    while proc.poll() is None:
        n = _committed(db)
        rows.append((round(time.perf_counter() - t0, 1), phase, n, round(_rss_mib(proc.pid), 1)))
        if interrupt_at is not None and not sent and n >= interrupt_at:
            proc.send_signal(signal.SIGINT)
            sent = True
        time.sleep(sample)
    return proc.returncode


def _block_table(db: pathlib.Path, rows: list, block: int) -> list[str]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    data = conn.execute("SELECT trial, t_total, t_selection, t_update, success FROM trials "
                        "ORDER BY trial").fetchall()
    conn.close()
    out = [f"{'trials':>11} {'RSS MiB':>8} {'s/trial':>8} {'select ms':>9} {'update ms':>9} "
           f"{'success':>7}"]
    for lo in range(0, len(data), block):
        chunk = data[lo:lo + block]
        hi = lo + len(chunk)
        # the resident size sampled when the block's last trial was committed
        rss = [r[3] for r in rows if r[2] >= hi and r[3] > 0]
        n = len(chunk)
        out.append(f"{lo + 1:>5}-{hi:<5} {rss[0] if rss else float('nan'):8.0f} "
                   f"{sum(c[1] for c in chunk) / n:8.2f} {1e3 * sum(c[2] for c in chunk) / n:9.1f} "
                   f"{1e3 * sum(c[3] for c in chunk) / n:9.1f} "
                   f"{100 * sum(c[4] for c in chunk) / n:6.1f}%")
    return out


def _read_back(run: pathlib.Path) -> list[str]:
    from hgrasp_torch.learning.store import RunStore

    lines = []
    conn = sqlite3.connect(f"file:{run / 'trials.db'}?mode=ro", uri=True)
    lines.append(f"integrity_check: {conn.execute('PRAGMA integrity_check').fetchone()[0]}")
    conn.close()
    with RunStore.open(run) as store:
        trials = store.trials()
        lines.append(f"trials readable: {len(trials)} (indices 0..{len(trials) - 1})")
        for t in (None, *store.checkpoint_trials()):
            store.load_checkpoint(t)
        lines.append(f"checkpoints loadable: init + {len(store.checkpoint_trials())}")
        segments = store.recording_paths()
    rerun = shutil.which("rerun")
    for seg in segments:
        if rerun is None:
            lines.append(f"{seg.name}: {seg.stat().st_size / 2**20:.0f} MiB (no rerun CLI)")
            continue
        res = subprocess.run([rerun, "rrd", "verify", str(seg)], capture_output=True,
                             text=True)
        verdict = "verified" if res.returncode == 0 else \
            f"verify failed: {(res.stderr or res.stdout).strip().splitlines()[-1:]}"
        lines.append(f"{seg.name}: {seg.stat().st_size / 2**20:.0f} MiB, {verdict}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="directory for the run and the CSV")
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--interrupt-at", type=int, default=1000,
                    help="send SIGINT once this many trials are committed (0: never)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample", type=float, default=5.0, help="seconds between samples")
    ap.add_argument("--demos-from", default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="a configuration override of the run "
                    "(as hgrasp learn --set; repeatable)")
    args = ap.parse_args(argv)

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    hgrasp = [sys.executable, "-m", "hgrasp_torch.cli"]
    first = [*hgrasp, "learn", "--out", str(run), "--trials", str(args.trials),
             "--seed", str(args.seed), "--no-progress"]
    if args.demos_from:
        first += ["--demos-from", args.demos_from]
    for kv in args.overrides:
        first += ["--set", kv]
    rows: list = []
    t0 = time.perf_counter()
    os.environ["RERUN_ANALYTICS"] = "off"  # the child processes inherit it
    with open(out / "soak.log", "ab") as log:
        if not (run / "trials.db").exists():
            rc = _watch(first, run, "first", t0, rows, args.sample,
                        args.interrupt_at or None, log)
            print(f"first process exited {rc} after {_committed(run / 'trials.db')} trials",
                  flush=True)
        if _committed(run / "trials.db") < args.trials:
            rc = _watch([*hgrasp, "learn", "--resume", str(run), "--no-progress"], run,
                        "resume", t0, rows, args.sample, None, log)
            print(f"resumed process exited {rc} with {_committed(run / 'trials.db')} trials",
                  flush=True)
    with open(out / "soak.csv", "a", newline="") as f:
        w = csv.writer(f)
        if f.tell() == 0:
            w.writerow(["elapsed_s", "phase", "committed", "rss_mib"])
        w.writerows(rows)
    print(f"wall {time.perf_counter() - t0:.0f} s")
    print("\n".join(_block_table(run / "trials.db", rows, 100)))
    print("\n".join(_read_back(run)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
