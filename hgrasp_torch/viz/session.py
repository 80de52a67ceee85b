"""The Rerun recording of a run directory (what ``hgrasp learn`` writes).

One recording per run: every process that runs (or resumes) the run writes one segment,
``RUN/run.rrd`` first, then ``RUN/run.1.rrd``, ``RUN/run.2.rrd``, ... All segments share the
run's recording id (``meta.recording_id`` in ``trials.db``), so opening them together
(``hgrasp review RUN`` or ``rerun RUN/run*.rrd``) shows one recording whose ``trial``
timeline runs over the whole run. A segment cut short by ``kill -9`` lacks its footer and
perhaps its last chunk; Rerun reads what is there (the trials it holds are in the
database anyway).

The robot's links are drawn with the visual meshes of the simulator's robot (its combined
URDF), logged once per segment (see :mod:`hgrasp_torch.viz.robot_meshes`).
"""

from __future__ import annotations

from collections.abc import Callable

from hgrasp_torch.environment import Environment
from hgrasp_torch.learning.config import LearnConfig
from hgrasp_torch.learning.store import RunStore
from hgrasp_torch.viz.rerun_logger import RerunTrialLogger, open_run_recording

__all__ = ["open_run_logger"]


def open_run_logger(store: RunStore, config: LearnConfig, env: Environment | None = None
                    ) -> tuple[RerunTrialLogger, Callable[[], None]]:
    """A logger writing the run's next recording segment, and a function that closes it."""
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
