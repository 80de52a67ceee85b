"""The Rerun recording of a run directory (what ``hgrasp learn`` writes).

One recording per run, in segments: every process that runs (or resumes) the run starts a
new one, and so does every ``record.segment_trials``-th trial (Rerun's file sink holds an
index of the file's chunks in memory until it closes the file); ``RUN/run.rrd`` first,
then ``RUN/run.1.rrd``, ``RUN/run.2.rrd``, ... All segments share the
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
from hgrasp_torch.learning.artifacts import TrialArtifacts
from hgrasp_torch.learning.config import LearnConfig
from hgrasp_torch.learning.store import RunStore
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, open_run_recording

__all__ = ["open_run_logger", "SegmentedRunLogger", "repair_cut_segment", "segment_is_whole"]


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


class SegmentedRunLogger:
    """The run's trial logger, writing a new recording segment every ``segment_trials``
    trials (``record.segment_trials``).

    Rerun's file sink keeps an index of every chunk it wrote until the file is closed (the
    segment's footer), about 0.2 MB a trial here: a process that wrote one file for
    thousands of trials grew by that much. Closing a segment writes its footer and frees
    the index; each segment starts with the static scene and the robot's meshes, so it can
    also be opened alone. Call :meth:`close` at the end.
    """

    def __init__(self, store: RunStore, config: LearnConfig, env: Environment | None,
                 segment_trials: int | None = None) -> None:
        self.store = store
        self.config = config
        self.env = env
        self.segment_trials = int(segment_trials or config.record.segment_trials)
        self.recording_id = store.get_meta("recording_id") or f"hgrasp-{store.root.name}"
        self.logger: RerunTrialLogger | None = None
        self._rec: object | None = None
        self._in_segment = 0
        self._open()

    def _open(self) -> None:
        path = self.store.next_recording_path()
        rec = open_run_recording(str(path), self.recording_id)
        logger = RerunTrialLogger(rec, trace_stride=self.config.record.trace_stride,
                                  robot=robot_of(self.env, self.config))
        if self.logger is not None:  # the robot's meshes, read once per process
            logger._visuals = self.logger._visuals
        if self.env is not None:
            logger.log_setup(list(self.env.grasp_types))
        else:
            logger.log_setup()
        if self.config.record.trace:
            logger.log_robot()  # meshes logged now, not inside the segment's first trial
        self.logger, self._rec, self._in_segment = logger, rec, 0

    def __call__(self, art: TrialArtifacts) -> None:
        if self._in_segment >= self.segment_trials:
            self._close_segment()
            self._open()
        assert self.logger is not None
        self.logger(art)
        self._in_segment += 1

    def _close_segment(self) -> None:
        rec = self._rec
        if rec is not None:
            rec.flush()
            rec.disconnect()
        self._rec = None

    def close(self) -> None:
        """Closes the current segment (writes its footer)."""
        self._close_segment()


def open_run_logger(store: RunStore, config: LearnConfig, env: Environment | None = None
                    ) -> tuple[SegmentedRunLogger, Callable[[], None]]:
    """A logger writing the run's next recording segments (a new one every
    ``record.segment_trials`` trials), and a function that closes the last.

    The previous segment, when its process was killed, is repaired first
    (:func:`repair_cut_segment`)."""
    previous = store.recording_paths()
    if previous:
        cut = repair_cut_segment(previous[-1])
        if cut is not None:
            print(f"hgrasp: the recording segment {previous[-1].name} was cut short when its "
                  f"process ended; rewritten from its readable chunks (the original kept as "
                  f"{cut.name})", file=sys.stderr)
    logger = SegmentedRunLogger(store, config, env)
    return logger, logger.close


def robot_of(env: Environment | None, config: LearnConfig) -> object | None:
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
