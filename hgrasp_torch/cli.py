"""The ``hgrasp`` command.

Subcommands::

    hgrasp learn [--config FILE] [--set key=value ...] [--trials N] [--seed S]
                 [--out RUN] [--resume RUN] [--no-rerun] [--no-progress]
    hgrasp eval RUN [--object PATH ...] [--objects SET] [--poses K] [--seed S]
                [--sheet | --contact-sheet PNG] [--rerun] [--json FILE]
    hgrasp report RUN|DIR [...] [--out DIR] [--window W] [--block B]
    hgrasp sweep CONFIG [...] --seeds S [...] --out DIR [--backend local|ray]
                 [--address ADDR] [--workers N] [--trials N] [--set key=value ...]
                 [--dry-run] [--no-report]
    hgrasp check-gp RUN [RUN ...] [--set key=value ...] [--start T] [--block B]
    hgrasp review RUN [--trial N] [--object NAME] [--outcome LABEL] [--type TYPE]
                  [--print-only]
    hgrasp salvage RUN --out NEW

Every error the package raises on purpose (bad configuration, missing assets, a run that
cannot be opened or written) and every fault of the machine (a full disk, a read-only file
system) ends the command with one line on stderr and exit status 2; an interrupted run
(Ctrl-C) exits with 130 and can be resumed with ``--resume``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import pathlib
import shutil
import subprocess
import sys
from collections.abc import Sequence

from hgrasp_torch.exceptions import ConfigError, HGraspError, RunStoreError

__all__ = ["main", "build_parser"]

#: Overall success of the paper's transfer to unseen objects (Table 1), for comparison.
PAPER_UNSEEN_SUCCESS = 90.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hgrasp",
        description="Hierarchical reinforcement learning of multiple grasp types "
                    "(Osa, Peters, Neumann).",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    learn = sub.add_parser("learn", help="run (or resume) a learning run")
    learn.add_argument("--config", metavar="FILE", help="YAML configuration (default: built-in "
                       "defaults = experiments/default.yaml)")
    learn.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="KEY=VALUE", help="override a configuration key, e.g. "
                       "--set policy.method=rwr (repeatable)")
    learn.add_argument("--trials", type=int, help="number of learning trials (default 400)")
    learn.add_argument("--seed", type=int, help="the run's seed (default 0)")
    learn.add_argument("--parallel", type=int, metavar="Q", help="run trials in rounds of Q "
                       "rollouts at once on Q simulators (parallel.trials; default 1)")
    learn.add_argument("--init-from", metavar="RUN", help="start from the final policies, GPs "
                       "and contact database of RUN (with its configuration) instead of "
                       "demonstrations: refine them on other objects or with a judge")
    learn.add_argument("--objects", metavar="SET|NAME", help="the objects of the trials "
                       "(env.objects: training, unseen, unseen_wide, deformable, a name, a "
                       "URDF or mesh path)")
    learn.add_argument("--evaluator", choices=("physics", "sim", "human"),
                       help="who judges each grasp (evaluator.judge): the simulator's return, "
                       "a simulated person's or your yes / no")
    learn.add_argument("--out", metavar="RUN", help="new run directory (default runs/<time>)")
    learn.add_argument("--resume", metavar="RUN", help="continue the run in RUN to its "
                       "configured number of trials (--trials raises the target)")
    learn.add_argument("--demos-from", metavar="RUN", help="reuse the demonstrations of "
                       "another run (RUN/demonstrations.pt) instead of generating them")
    learn.add_argument("--no-rerun", action="store_true", help="do not write RUN/run.rrd")
    learn.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser(
        "eval", help="evaluate a learned policy without learning (Table 1)",
        description="Evaluate the run's final policy on an object set without learning "
                    "(greedy selection, the policy's mean theta) and print, per object, the "
                    "outcomes, the grasp types chosen and offered, and the quality of the "
                    "chosen candidates. <set> in the default output names is the object "
                    "set's name (unseen, unseen_wide, training), a single object file's stem, or "
                    "custom.")
    ev.add_argument("run", metavar="RUN")
    ev.add_argument("--object", dest="objects_paths", action="append", default=[],
                    metavar="PATH", help="a URDF or mesh file to evaluate on (repeatable); "
                    "default: the run's eval.objects (the unseen set)")
    ev.add_argument("--objects", dest="object_set", metavar="SET",
                    help="object set name instead: training (the six of Fig. 3), unseen "
                    "(the ten of Table 1) or unseen_wide (sixteen more shapes, sizes, masses "
                    "and frictions; see hgrasp_torch/sim/objects.py)")
    ev.add_argument("--poses", type=int, help="poses per object (default: eval.poses, 5)")
    ev.add_argument("--seed", type=int, default=12345, help="seed of the evaluation poses")
    sheet = ev.add_mutually_exclusive_group()
    sheet.add_argument("--sheet", action="store_true", help="write a contact sheet: a picture "
                       "of every trial as the rollout left it (rows objects, columns poses, "
                       "captions green for success, red otherwise) to "
                       "RUN/eval_<set>_contact_sheet.png")
    sheet.add_argument("--contact-sheet", metavar="PNG", help="write the contact sheet to PNG "
                       "instead")
    ev.add_argument("--rerun", action="store_true", help="write a Rerun recording of the "
                    "evaluation trials, logged as the learning run logs its trials, to "
                    "RUN/eval_<set>.rrd (replaced if it exists)")
    ev.add_argument("--json", metavar="FILE", help="also write the result (per object and per "
                    "trial) as JSON to FILE")

    rep = sub.add_parser("report", help="learning curves (Fig. 4b, 4c) as PNG and CSV, the "
                         "selection's tables; for several runs, per configuration, the seed "
                         "table and the curves over seeds, and t-tests between "
                         "configurations",
                         description="A RUN is a run directory; a DIR a folder of runs (a "
                         "sweep's --out). Runs named <config>_s<seed> in one folder are one "
                         "configuration; two configurations whose settings differ in exactly "
                         "one key are compared by Welch t-tests of their seeds' success.")
    rep.add_argument("runs", nargs="+", metavar="RUN|DIR")
    rep.add_argument("--out", metavar="DIR", help="output directory (default: RUN/report or "
                     "DIR/report for one argument, ./report for several)")
    rep.add_argument("--window", type=int, default=20, help="moving-average window (trials)")
    rep.add_argument("--block", type=int, default=50, help="trials per row of the selection "
                     "and own-type tables, and per point of the seeds' curve (default 50)")

    chk = sub.add_parser("check-gp", help="offline check of the upper level: refit the return "
                         "models of stored runs with other choices and score their predictions "
                         "and selections, no physics")
    chk.add_argument("runs", nargs="+", metavar="RUN")
    chk.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="KEY=VALUE", help="a modelling choice to check (repeatable): "
                     "gp.mean, gp.ard, gp.input_scale, gp.position_scale, "
                     "gp.direction_scale, gp.descriptor_scale, gp.inducing_points, "
                     "acquisition.variance, acquisition.beta")
    chk.add_argument("--start", type=int, default=0, help="first trial scored (default 0)")
    chk.add_argument("--block", type=int, default=10,
                     help="trials per refit of the models (default 10)")

    rev = sub.add_parser("review", help="open the run's Rerun recording in the viewer")
    rev.add_argument("run", metavar="RUN")
    rev.add_argument("--trial", type=int, metavar="N", help="open the viewer at trial N")
    rev.add_argument("--object", dest="object_name", metavar="NAME", help="the trials of "
                     "this object (listed; the viewer opens at the first, on the object's "
                     "timeline, so that stepping goes to its next trial)")
    rev.add_argument("--outcome", metavar="LABEL", help="the trials with this outcome "
                     "(success, slipped, no_contact, collision, ...)")
    rev.add_argument("--type", dest="grasp_type", metavar="TYPE", help="the trials of this "
                     "grasp type (precision, power, medium_wrap)")
    rev.add_argument("--print-only", action="store_true",
                     help="only print the recording's path(s)")

    sw = sub.add_parser(
        "sweep", help="configurations x seeds as independent runs (local processes or Ray)",
        description="Runs every configuration with every seed, each as its own run "
                    "OUT/<config>_s<seed>. Finished runs are skipped and interrupted ones "
                    "resumed, so a sweep is continued by running it again; one run's failure "
                    "does not stop the others. At the end OUT/report holds the report of "
                    "all runs (see `hgrasp report`).")
    sw.add_argument("configs", nargs="+", metavar="CONFIG", help="YAML configuration files")
    sw.add_argument("--seeds", nargs="+", type=_seed_list, required=True, metavar="S",
                    help="seeds, e.g. --seeds 0 1 2 or --seeds 0-9")
    sw.add_argument("--out", required=True, metavar="DIR", help="the sweep's folder (on a "
                    "Ray cluster: storage every node sees at this path)")
    sw.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="local: processes on this machine (default); ray: one Ray task per "
                    "run")
    sw.add_argument("--address", metavar="ADDR", help="a running Ray cluster (HOST:PORT or "
                    "auto); without it --backend ray starts a local Ray instance")
    sw.add_argument("--workers", type=int, metavar="N", help="runs at once (default: the "
                    "CPUs here; on a cluster: as many as it schedules)")
    sw.add_argument("--trials", type=int, help="trials of every run (default: each "
                    "configuration's own)")
    sw.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a key in every configuration "
                    "(repeatable)")
    sw.add_argument("--dry-run", action="store_true", help="print what each run would do "
                    "and stop")
    sw.add_argument("--no-report", action="store_true", help="do not write OUT/report")

    sal = sub.add_parser("salvage", help="copy the readable trials of a damaged run into a "
                                         "new run that can be resumed")
    sal.add_argument("run", metavar="RUN")
    sal.add_argument("--out", metavar="NEW", required=True, help="the new run directory")
    return p


# ---------------------------------------------------------------------------- learn


def _cmd_learn(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.config import load_config
    from hgrasp_torch.learning.run import RunOptions, run_learning

    if args.resume and (args.config or args.overrides or args.seed is not None or args.out
                        or args.demos_from or args.parallel is not None or args.init_from
                        or args.objects or args.evaluator):
        raise ConfigError("--resume continues a run with its own configuration; only --trials "
                          "may be given with it (not --config, --set, --seed, --out, "
                          "--parallel, --objects, --evaluator, --init-from or --demos-from)")
    if args.init_from and args.config:
        raise ConfigError("--init-from RUN continues with RUN's configuration; change it with "
                          "--set, --objects, --evaluator or --trials, not --config")
    if args.trials is not None and args.trials < 0:
        raise ConfigError(f"--trials: expected a number >= 0, got {args.trials}")
    if args.resume:
        out = pathlib.Path(args.resume)
        config = None
    else:
        overrides = list(args.overrides)
        if args.trials is not None:
            overrides.append(f"trials={args.trials}")
        if args.seed is not None:
            overrides.append(f"seed={args.seed}")
        if args.parallel is not None:
            overrides.append(f"parallel.trials={args.parallel}")
        if args.objects:
            overrides.append(f"env.objects={args.objects}")
        if args.evaluator:
            overrides.append(f"evaluator.judge={args.evaluator}")
        if args.init_from:
            from hgrasp_torch.learning.run import refinement_config

            config = refinement_config(args.init_from, overrides)
        else:
            config = load_config(args.config, overrides)
        if args.out:
            out = pathlib.Path(args.out)
        else:
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            out = pathlib.Path("runs") / f"{config.name}-s{config.seed}-{stamp}"
    observers = []
    closers = []

    def recorder(store, cfg, learner_env):  # called by run_learning once the store is open
        if args.no_rerun or not cfg.record.rerun:
            return []
        from hgrasp_torch.viz.session import open_run_logger

        logger, close = open_run_logger(store, cfg, learner_env)
        closers.append(close)
        return [logger]

    opts = RunOptions(
        progress=not args.no_progress,
        trials=args.trials if args.resume else None,
        observer_factory=recorder,
        demos_from=args.demos_from,
        init_from=args.init_from,
    )
    try:
        summary = run_learning(out, config=config, resume=bool(args.resume), options=opts,
                               observers=observers)
    except BaseException:
        _close_recordings(closers, quiet=True)  # the run's own error is the one to report
        raise
    _close_recordings(closers, quiet=False)
    print(summary.format())
    return 0


def _close_recordings(closers: Sequence, *, quiet: bool) -> None:
    """Closes the run's Rerun recording. A failure to close (the disk filled up) is an
    error of its own after a finished run; after a failed one it is a note on stderr, so
    that it does not hide the fault that stopped the run."""
    for close in closers:
        try:
            close()
        except Exception as exc:  # noqa: BLE001 - Rerun raises RuntimeError from its writer
            msg = (f"the Rerun recording could not be closed ({type(exc).__name__}: {exc}); "
                   "the committed trials are kept")
            if not quiet:
                raise RunStoreError(msg) from None
            print(f"hgrasp learn: note: {msg}", file=sys.stderr)


# ---------------------------------------------------------------------------- eval


def _cmd_eval(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.evaluation import evaluate_run, output_path

    objects: str | tuple[str, ...] | None = None
    if args.objects_paths:
        if args.object_set:
            raise ConfigError("give either --object PATH ... or --objects SET, not both")
        for path in args.objects_paths:
            if not pathlib.Path(path).is_file():
                from hgrasp_torch.exceptions import AssetError

                raise AssetError(f"--object {path!r}: no such file (expected a URDF or mesh)")
        objects = tuple(str(pathlib.Path(p).resolve()) for p in args.objects_paths)
    elif args.object_set:
        objects = args.object_set
    if args.poses is not None and args.poses < 1:
        raise ConfigError(f"--poses: expected a number >= 1, got {args.poses}")
    json_path = output_path(args.json or False, pathlib.Path(), "--json")  # before the trials
    sheet: bool | str = args.contact_sheet if args.contact_sheet else bool(args.sheet)
    result = evaluate_run(args.run, objects=objects, poses=args.poses, seed=args.seed,
                          contact_sheet=sheet, record=bool(args.rerun))
    print(result.format(paper_overall=PAPER_UNSEEN_SUCCESS))
    written = [p for p in (result.contact_sheet, result.recording) if p is not None]
    if json_path is not None:
        import json

        path = json_path
        try:
            path.write_text(json.dumps(result.to_dict(), indent=1, allow_nan=False) + "\n")
        except OSError as exc:
            raise ConfigError(f"--json {args.json!r}: cannot write it ({exc.strerror})") from None
        written.append(path)
    if written:
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


# ---------------------------------------------------------------------------- report


def _cmd_report(args: argparse.Namespace) -> int:
    if args.window < 1:
        raise ConfigError(f"--window: expected a number >= 1, got {args.window}")
    if args.block < 1:
        raise ConfigError(f"--block: expected a number >= 1, got {args.block}")
    from hgrasp_torch.learning.compare import expand_runs

    runs = expand_runs(args.runs)
    if args.out:
        out = pathlib.Path(args.out)
    elif len(args.runs) == 1:  # a run, or a sweep's folder
        out = pathlib.Path(args.runs[0]) / "report"
    else:
        out = pathlib.Path("report")
    _write_report(runs, out, window=args.window, block=args.block)
    return 0


def _write_report(run_dirs: Sequence[pathlib.Path], out: pathlib.Path, *, window: int,
                  block: int) -> None:
    """Prints and writes the report of ``run_dirs``: each run's curves and tables, and
    where there are several, per configuration the seed table, the curves' mean and spread
    and the t-tests between configurations that differ in one setting."""
    from hgrasp_torch.learning.compare import (
        block_curves,
        compare_groups,
        format_tests,
        group_runs,
        write_block_curves_csv,
        write_tests_csv,
    )
    from hgrasp_torch.learning.diagnostics import (
        collision_readback,
        format_collision_rows,
        format_diagnostics,
        format_seed_table,
        has_short_run,
        write_diagnostics_csv,
    )
    from hgrasp_torch.learning.evaluation import writable_folder
    from hgrasp_torch.viz.plots import (
        FIG4_PAPER,
        FIG10_PAPER,
        learning_curves,
        write_report,
        write_seed_band,
    )

    groups = group_runs(run_dirs)
    runs = {label: recs for g in groups for label, recs in g.runs.items()}
    writable_folder(out, "the report's folder (give another with --out)")
    files = write_report(runs, out, window=window)
    written = [files.success_png, files.gp_error_png, files.csv,
               *write_diagnostics_csv(runs, out, block=block)]
    for label, recs in runs.items():
        c = learning_curves(recs, window=window)
        first = c.success[:window].mean() * 100
        last = c.success[-window:].mean() * 100
        print(f"{label}: {len(recs)} trials, success {c.success.mean() * 100:.1f}% overall, "
              f"first {min(window, len(recs))} {first:.1f}%, last "
              f"{min(window, len(recs))} {last:.1f}%")
        if len(runs) == 1:
            print(format_diagnostics(recs, block=block))
    if len(runs) > 1:
        for g in groups:
            if len(groups) > 1:
                print(f"{g.label}:")
            print(format_seed_table(g.rows()))
            pooled = [r for recs in g.runs.values() for r in recs]
            coll = collision_readback(pooled)
            if coll:
                print(f"  the collision readings against the outcome, {len(g.runs)} runs pooled:")
                print("\n".join(format_collision_rows(coll, indent="    ")))
        # a refinement (tens of trials) is read in blocks of 10, beside the paper's Fig. 10(b)
        short = has_short_run(len(recs) for recs in runs.values())
        curves = [block_curves(g, block=10 if short else min(block, 20)) for g in groups]
        paper = ((FIG10_PAPER, "paper (Fig. 10(b))") if short
                 else (FIG4_PAPER, "paper (Fig. 4(b))"))
        written += [write_seed_band(curves, out / "success_over_seeds.png", "success", *paper),
                    write_seed_band(curves, out / "gp_error_over_seeds.png", "gp_error"),
                    write_block_curves_csv(curves, out / "curves_over_seeds.csv")]
        if len(groups) > 1:
            tests = compare_groups(groups)
            print(format_tests(tests))
            written.append(write_tests_csv(tests, out / "t_tests.csv"))
    print("wrote " + ", ".join(str(f) for f in written))


# ---------------------------------------------------------------------------- sweep


def _cmd_sweep(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.sweep import check_backend, plan_sweep, run_sweep

    check_backend(args.backend, args.workers, args.address)
    out = pathlib.Path(args.out)
    seeds = [s for group in args.seeds for s in group]
    plan = plan_sweep(args.configs, seeds, out, trials=args.trials,
                      overrides=args.overrides)
    if args.dry_run:
        for run in plan:
            what = {"start": "start", "resume": f"resume at trial {run.trials_done}",
                    "skip": "skip (finished)"}[run.action]
            print(f"{run.name}: {what}, {run.target} trials"
                  + (f": hgrasp {' '.join(run.argv)}" if run.argv else ""))
        return 0
    result = run_sweep(plan, out, backend=args.backend, workers=args.workers,
                       address=args.address)
    print(result.format())
    if result.run_dirs and not args.no_report:
        _write_report(list(result.run_dirs), out / "report", window=20, block=50)
    return 1 if result.failed else 0


def _seed_list(text: str) -> list[int]:
    """``"3"`` -> [3]; ``"0-9"`` -> [0, ..., 9]."""
    try:
        if "-" in text.strip("-"):
            lo, hi = text.split("-", 1)
            if int(hi) < int(lo):
                raise ValueError
            return list(range(int(lo), int(hi) + 1))
        return [int(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a seed or a range such as 0-9, got "
                                         f"{text!r}") from None


# ---------------------------------------------------------------------------- check-gp


def _cmd_check_gp(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.offline import check_upper_level

    if args.block < 1:
        raise ConfigError(f"--block: expected a number >= 1, got {args.block}")
    for run in args.runs:
        print(check_upper_level(run, args.overrides, start=args.start, block=args.block)
              .format())
    return 0


# ---------------------------------------------------------------------------- review


def _cmd_review(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.store import RunStore

    with RunStore.open(args.run) as store:
        paths = store.recording_paths()
        trials = _review_selection(store, args)
    if not paths:
        raise RunStoreError(f"run {args.run!r} has no Rerun recording (it ran with --no-rerun "
                            "or record.rerun=false)")
    shown = " ".join(str(p) for p in paths)
    if args.print_only:
        print(shown)
        return 0
    exe = shutil.which("rerun")
    if exe is None:
        print(f"hgrasp review: cannot start the Rerun viewer (no `rerun` executable on PATH); "
              f"recording: {shown}", file=sys.stderr)
        return 1
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        print(f"hgrasp review: cannot start the Rerun viewer (no display); open it elsewhere "
              f"with `rerun {shown}` or serve it with `rerun --web-viewer {shown}`",
              file=sys.stderr)
        return 1
    try:
        proc = subprocess.Popen([exe, *map(str, paths)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, start_new_session=True)
    except OSError as exc:
        print(f"hgrasp review: cannot start the Rerun viewer ({exc.strerror}); recording: "
              f"{shown}", file=sys.stderr)
        return 1
    try:
        # a viewer that cannot open a window exits at once; one that runs is still up
        code = proc.wait(timeout=REVIEW_START_WAIT)
    except subprocess.TimeoutExpired:
        print(f"opened {shown} in the Rerun viewer")
        if trials:
            _viewer_to_trial(trials[0], _review_timeline(args))
        return 0
    err = (proc.stderr.read().decode(errors="replace").strip().splitlines() or [""])[-1]
    if code == 0:  # the recording went to a viewer that was already running
        print(f"sent {shown} to the running Rerun viewer")
        return 0
    print(f"hgrasp review: the Rerun viewer exited with status {code} ({err}); recording: "
          f"{shown}", file=sys.stderr)
    return 1


#: Seconds ``hgrasp review`` waits to see the viewer it started stay up.
REVIEW_START_WAIT = 3.0
#: Seconds it then tries to reach the viewer to move its time cursor.
REVIEW_CONNECT_WAIT = 20.0


def _review_selection(store, args: argparse.Namespace) -> list[int]:  # noqa: ANN001
    """The trials ``--trial``, ``--object``, ``--outcome`` and ``--type`` select (all
    given filters at once), printed; empty when none was given."""
    from hgrasp_torch.environment import GraspType

    filters = {k: v for k, v in (("trial", args.trial), ("object", args.object_name),
                                 ("outcome", args.outcome), ("type", args.grasp_type))
               if v is not None}
    if not filters:
        return []
    g = GraspType.parse(args.grasp_type) if args.grasp_type is not None else None
    picked = [r.trial for r in store.trials(candidates=False)
              if (args.trial is None or r.trial == args.trial)
              and (args.object_name is None or r.object == args.object_name)
              and (args.outcome is None or r.outcome == args.outcome)
              and (g is None or r.grasp_type == int(g))]
    what = ", ".join(f"{k} {v}" for k, v in filters.items())
    if not picked:
        raise ConfigError(f"no committed trial of {str(store.root)!r} has {what}")
    listed = ", ".join(map(str, picked[:40])) + (" ..." if len(picked) > 40 else "")
    print(f"{len(picked)} trials with {what}: {listed}")
    return picked


def _review_timeline(args: argparse.Namespace) -> str:
    """The timeline whose steps walk through the selection: the object's, the outcome's or
    the grasp type's when just one of them selects (see ``viz.rerun_logger``), else
    ``trial``."""
    from hgrasp_torch.environment import GraspType
    from hgrasp_torch.viz.rerun_logger import object_timeline, outcome_timeline, type_timeline

    given = [k for k in ("object_name", "outcome", "grasp_type") if getattr(args, k) is not None]
    if args.trial is not None or len(given) != 1:
        return "trial"
    if given == ["object_name"]:
        return object_timeline(args.object_name)
    if given == ["outcome"]:
        return outcome_timeline(args.outcome)
    return type_timeline(int(GraspType.parse(args.grasp_type)))


def _viewer_to_trial(trial: int, timeline: str = "trial") -> None:
    """Moves the running viewer's time cursor to ``trial`` on ``timeline`` (paused)."""
    import time

    from rerun.experimental import ViewerClient

    t0 = time.monotonic()
    while True:
        try:
            ViewerClient().set_time(timeline, sequence=int(trial), play_state="paused")
            steps = "its trials" if timeline != "trial" else "the trials"
            print(f"the viewer is at trial {trial} on the timeline {timeline!r} (the time "
                  f"panel's arrows step through {steps})")
            return
        except Exception as exc:  # noqa: BLE001 - the viewer is still loading the recording
            if time.monotonic() - t0 > REVIEW_CONNECT_WAIT:
                print(f"hgrasp review: note: could not move the viewer to trial {trial} "
                      f"({type(exc).__name__}); drag the time cursor there", file=sys.stderr)
                return
            time.sleep(0.5)


def _cmd_salvage(args: argparse.Namespace) -> int:
    from hgrasp_torch.learning.store import salvage_run

    print(salvage_run(args.run, args.out).format())
    return 0


_COMMANDS = {"learn": _cmd_learn, "eval": _cmd_eval, "report": _cmd_report, "sweep": _cmd_sweep,
             "check-gp": _cmd_check_gp, "review": _cmd_review, "salvage": _cmd_salvage}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hgrasp`` console script; returns the exit status."""
    os.environ.setdefault("RERUN_ANALYTICS", "off")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except HGraspError as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"hgrasp {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout went away (`hgrasp report RUN | head`)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:  # a fault of the machine (disk full, read-only), not of hgrasp
        where = f": {exc.filename}" if exc.filename else ""
        print(f"hgrasp {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        how = ("run the same sweep again" if args.command == "sweep"
               else "`hgrasp learn --resume RUN`")
        print(f"hgrasp {args.command}: interrupted; committed trials are kept "
              f"(continue with {how})", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
