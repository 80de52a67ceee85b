"""The Rerun recording of a run directory (what ``hgrasp learn`` writes).

One recording per run: every process that runs (or resumes) the run writes one segment,
``RUN/run.rrd`` first, then ``RUN/run.1.rrd``, ``RUN/run.2.rrd``, ... All segments share the
run's recording id (``meta.recording_id`` in ``trials.db``), so opening them together
(``hgrasp review RUN`` or ``rerun RUN/run*.rrd``) shows one recording whose ``trial``
timeline runs over the whole run. A segment cut short by ``kill -9`` lacks its footer and
perhaps its last chunk, and Rerun's readers refuse it; the process that resumes the run
repairs the segment before it writes its own (:func:`repair_cut_segment`: the readable
chunks rewritten with ``rerun rrd merge``, the cut original kept beside it as
``run.K.rrd.cut``). The trials a cut segment lost are in the database anyway.

The robot's links are drawn with the visual meshes of the simulator's robot (its combined
URDF), logged once per segment (see :mod:`hgrasp_torch.viz.robot_meshes`).
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys
import warnings
from collections.abc import Callable

from hgrasp_torch.environment import Environment
from hgrasp_torch.learning.config import LearnConfig
from hgrasp_torch.learning.store import RunStore
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, open_run_recording

__all__ = ["open_run_logger", "repair_cut_segment", "segment_is_whole"]


def _rerun_cli() -> list[str]:
    exe = shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun"]


def segment_is_whole(path: str | os.PathLike[str]) -> bool:
    """Whether ``rerun rrd verify`` reads the recording segment ``path`` without error."""
    res = subprocess.run([*_rerun_cli(), "rrd", "verify", str(path)], capture_output=True,
                         text=True, env=dict(os.environ, RERUN_ANALYTICS="off"))
    return res.returncode == 0


def repair_cut_segment(path: str | os.PathLike[str]) -> pathlib.Path | None:
    """Rewrites a recording segment that its process's end cut short (no footer, a torn
    last chunk) from the chunks that still read, so that Rerun's readers accept it again.

    Returns:
        the cut original, kept as ``path.cut``; ``None`` when the segment was whole or
        could not be repaired (then it is left as it was, with a warning).
    """
    path = pathlib.Path(path)
    if segment_is_whole(path):
        return None
    tmp = path.with_name(path.name + ".repair.tmp")
    env = dict(os.environ, RERUN_ANALYTICS="off")
    res = subprocess.run([*_rerun_cli(), "rrd", "merge", str(path), "-o", str(tmp)],
                         capture_output=True, text=True, env=env)
    if res.returncode != 0 or not tmp.is_file() or not segment_is_whole(tmp):
        tmp.unlink(missing_ok=True)
        warnings.warn(f"the recording segment {path} is cut short and could not be "
                      f"repaired ({res.stderr.strip().splitlines()[-1:] or '?'}); review "
                      "may not read it", stacklevel=2)
        return None
    cut = path.with_name(path.name + ".cut")
    os.replace(path, cut)
    os.replace(tmp, path)
    return cut


def open_run_logger(store: RunStore, config: LearnConfig, env: Environment | None = None
                    ) -> tuple[RerunTrialLogger, Callable[[], None]]:
    """A logger writing the run's next recording segment, and a function that closes it.

    The previous segment, when its process was killed, is repaired first
    (:func:`repair_cut_segment`)."""
    previous = store.recording_paths()
    if previous:
        cut = repair_cut_segment(previous[-1])
        if cut is not None:
            print(f"hgrasp: the recording segment {previous[-1].name} was cut short when its "
                  f"process ended; rewritten from its readable chunks (the original kept as "
                  f"{cut.name})", file=sys.stderr)
    path = store.next_recording_path()
    rec_id = store.get_meta("recording_id") or f"hgrasp-{store.root.name}"
    rec = open_run_recording(str(path), rec_id)
    logger = RerunTrialLogger(rec, trace_stride=config.record.trace_stride,
                              robot=_robot_of(env, config))
    types = list(env.grasp_types) if env is not None else None
    if types is not None:
        logger.log_setup(types)
    else:
        logger.log_setup()
    if config.record.trace:
        logger.log_robot()  # meshes read and logged now, not inside the first trial

    def close() -> None:
        rec.flush()
        rec.disconnect()

    return logger, close


def _robot_of(env: Environment | None, config: LearnConfig) -> object | None:
    """What the logger draws the robot from: the simulator's robot model, else the
    configured robot description (the default one when the environment is not given)."""
    model = getattr(env, "model", None)
    if model is not None and hasattr(model, "description"):
        return model
    if config.env.robot:
        return config.env.robot
    if env is None:
        from hgrasp_torch.kinematics.robot import DEFAULT_ROBOT

        return DEFAULT_ROBOT
    return None  # an environment without a robot model: a box per link
