"""Binary returns from a judge of each grasp (paper Sec. 4.3: a person says yes or no).

On the real robot of the paper's deformable-object experiment the return is not the
analytic quality of eq. 27 but a person's verdict: a constant positive value when the grasp
is judged successful, zero otherwise. This module gives that return to any
:class:`~hgrasp_torch.environment.Environment` without touching the learner:

- :class:`Judge` -- the interface: :meth:`Judge.judge` is called after each rollout and
  returns a :class:`Judgement` (yes or no, the return, a one-line note).
- :class:`SimulatedJudge` -- decides as a person watching the rollout would, from what the
  simulator recorded (the object lifted, held firmly, not sliding in the hand during the
  hold and the shake); soft and rigid objects alike.
- :class:`InteractiveJudge` -- asks a person: renders the grasp, saves it as a PNG, tries
  to open it, prints a one-line summary and reads ``y``/``n`` from standard input.
- :class:`JudgedEnvironment` -- wraps an environment: everything is the wrapped
  environment's, except that each rollout result's return and success are the judge's
  (:class:`JudgedRolloutResult`); the physics outcome stays and the judge's answer is
  added to the reason, so the trial record (``ret``, ``success``, ``outcome``,
  ``reason``) keeps both.

The judges live beside the simulator because both concrete ones read it (the recorded
:class:`~hgrasp_torch.sim.rollout.ObjectTrack`, PyBullet's renderer); the learner only ever
sees an environment. Example::

    env = JudgedEnvironment(GraspSimulator(objects=["deformable"]), SimulatedJudge())
    env.reset("deformable", seed=3)
    res = env.execute(theta, GraspType.PRECISION)
    res.ret, res.success, res.outcome, res.reason   # 1.0/0.0, the judge's; physics; both
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO, runtime_checkable

import numpy as np

from hgrasp_torch.environment import GraspType, Observation, Outcome, RolloutResult
from hgrasp_torch.exceptions import ConfigError, JudgeError

__all__ = [
    "Judgement",
    "Judge",
    "SimulatedJudge",
    "InteractiveJudge",
    "JudgedRolloutResult",
    "JudgedEnvironment",
]

#: Outcomes after which no person would call the grasp a success: nothing was lifted.
_NEVER_HELD = (Outcome.NO_CONTACT, Outcome.COLLISION, Outcome.UNREACHABLE,
               Outcome.PHYSICS_BLOWUP, Outcome.ERROR)


@dataclass(frozen=True)
class Judgement:
    """A judge's answer about one rollout.

    Attributes:
        success: the grasp was judged successful.
        ret: the return the learner gets (the judge's constant on yes, 0 on no).
        note: why, in one line (what the judge saw or the person answered).
    """

    success: bool
    ret: float
    note: str = ""


@runtime_checkable
class Judge(Protocol):
    """Judges a rollout after it ran: ``judge(env, result, theta, grasp_type)``."""

    def judge(self, env: Any, result: RolloutResult, theta: np.ndarray,
              grasp_type: GraspType) -> Judgement:
        """The answer about the rollout that just ran in ``env`` (whose scene is still as
        the rollout left it)."""
        ...


class _BinaryJudge:
    """A yes/no judge: ``success_return`` on yes, 0 on no (paper Sec. 4.3)."""

    def __init__(self, success_return: float = 1.0) -> None:
        if not (isinstance(success_return, (int, float)) and not isinstance(success_return, bool)
                and math.isfinite(success_return) and success_return > 0):
            raise ConfigError(f"a judge's return for a successful grasp must be a finite "
                              f"number > 0, got {success_return!r}")
        self.success_return = float(success_return)

    def _verdict(self, yes: bool, note: str) -> Judgement:
        return Judgement(bool(yes), self.success_return if yes else 0.0, note)


class SimulatedJudge(_BinaryJudge):
    """Says yes or no as a person watching the rollout would.

    The rule (from the environment's ``last_track``, the object and the tool frame at every
    outcome check from the lift on: :class:`~hgrasp_torch.sim.rollout.ObjectTrack`): **yes**
    when all of

    1. the rollout got to the lift with the object in the hand (not ``no_contact``,
       ``collision``, ``unreachable``, ``physics_blowup`` or ``error``) and went past the
       lift (a hold, shake or settle-back was recorded: a grasp that lost the object during
       the lift never gets there);
    2. the object ends at least ``min_rise`` (m) above where it was when the lift began:
       clearly off the table, up in the hand;
    3. it was held firmly: from the end of the lift to the end of the rollout (the hold, the
       shake and the settle-back) its position relative to the tool frame moved by at most
       ``max_slide`` (m): it did not slide in the hand (nor out of it).

    otherwise **no**. Soft bodies are judged by the mean of their nodes, rigid objects by
    their base position: the same rule. Without a track (an environment that records none)
    the judge falls back on the physics: yes when the outcome is ``success`` and the rollout
    reports ``lift_height >= min_rise``.

    Args:
        success_return: the return on yes (the paper's constant positive value).
        min_rise: how far the object must end above its height at the lift's start (m).
        max_slide: the most the object may move in the hand after the lift (m).

    Raises:
        ConfigError: a non-positive or non-finite setting.
    """

    def __init__(self, success_return: float = 1.0, *, min_rise: float = 0.10,
                 max_slide: float = 0.02) -> None:
        super().__init__(success_return)
        for n, v in (("min_rise", min_rise), ("max_slide", max_slide)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"SimulatedJudge {n} must be a finite number > 0, got {v!r}")
        self.min_rise, self.max_slide = float(min_rise), float(max_slide)

    def judge(self, env: Any, result: RolloutResult, theta: np.ndarray,
              grasp_type: GraspType) -> Judgement:
        if result.outcome in _NEVER_HELD:
            return self._verdict(False, f"no: nothing was lifted ({result.outcome.value})")
        track = getattr(env, "last_track", None)
        if track is None or len(track.times) == 0:
            if result.outcome is Outcome.SUCCESS and result.lift_height >= self.min_rise:
                return self._verdict(True, f"yes: lifted {result.lift_height * 100:.1f} cm "
                                           "(no track: the physics outcome)")
            return self._verdict(False, f"no: {result.outcome.value}, lifted "
                                        f"{result.lift_height * 100:.1f} cm (no track)")
        phases = np.asarray(track.phases)
        after = np.flatnonzero(phases != "lift")
        rise = float(track.object_positions[-1, 2] - track.lift_start[0])
        if len(after) == 0:
            return self._verdict(False, f"no: the object was lost during the lift (risen "
                                        f"{rise * 100:.1f} cm)")
        if rise < self.min_rise:
            return self._verdict(False, f"no: the object ends {rise * 100:.1f} cm up (needs "
                                        f"{self.min_rise * 100:.0f} cm)")
        rel = track.relative()
        i0 = max(int(after[0]) - 1, 0)  # the last check of the lift
        slide = float(np.linalg.norm(rel[i0:] - rel[i0], axis=1).max())
        if slide > self.max_slide:
            return self._verdict(False, f"no: the object slid {slide * 100:.1f} cm in the "
                                        f"hand after the lift (at most "
                                        f"{self.max_slide * 100:.0f} cm)")
        return self._verdict(True, f"yes: up {rise * 100:.1f} cm, held (slid "
                                   f"{slide * 100:.1f} cm)")


class InteractiveJudge(_BinaryJudge):
    """Asks a person whether each grasp succeeded.

    After each rollout it renders the grasp as the rollout left it
    (:func:`~hgrasp_torch.sim.render.render_grasp`), saves the picture as a PNG in
    ``image_dir``, tries to open it with ``xdg-open`` (in the background; when there is no
    viewer or no display nothing happens and the run goes on), prints a one-line summary
    (trial, object, grasp type, what the physics says, the picture's path) and asks
    ``grasp successful? [y/n]`` until it reads ``y``/``yes`` or ``n``/``no`` (any case);
    other input is asked again.

    Args:
        success_return: the return on yes.
        input: the stream answers are read from (default: standard input).
        output: the stream questions go to (default: standard output).
        image_dir: where the pictures go (default: a new temporary directory).
        open_images: try to open each picture with ``xdg-open``.
        require_tty: refuse an ``input`` that is not a terminal. Default: ``True`` for
            standard input, ``False`` for a stream given as ``input`` (scripted answers).
        image_size: ``(width, height)`` of the pictures (pixels).

    Raises:
        JudgeError: at creation, when ``input`` is closed or (with ``require_tty``) not a
            terminal: a run with nobody to ask fails at its start, not at its first trial;
            while asking, when the input ends before an answer.
        ConfigError: a non-positive ``success_return``.
    """

    def __init__(self, success_return: float = 1.0, *, input: TextIO | None = None,
                 output: TextIO | None = None, image_dir: str | os.PathLike[str] | None = None,
                 open_images: bool = True, require_tty: bool | None = None,
                 image_size: tuple[int, int] = (640, 480)) -> None:
        super().__init__(success_return)
        self.input = sys.stdin if input is None else input
        self.output = sys.stdout if output is None else output
        if require_tty is None:
            require_tty = input is None
        if self.input is None or getattr(self.input, "closed", False):
            raise JudgeError("the interactive judge needs a terminal to ask on, but standard "
                             "input is closed; run it in a terminal, or use SimulatedJudge")
        if require_tty:
            try:
                tty = bool(self.input.isatty())
            except (ValueError, OSError, AttributeError):
                tty = False
            if not tty:
                raise JudgeError("the interactive judge needs a terminal to ask on, but "
                                 "standard input is not one (a pipe, a file or a batch job); "
                                 "run it in a terminal, or use SimulatedJudge")
        self.image_dir = Path(image_dir) if image_dir is not None else Path(
            tempfile.mkdtemp(prefix="hgrasp_judge_"))
        self.open_images = bool(open_images)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.count = 0
        #: the last picture's path (``None`` when it could not be rendered)
        self.last_image: Path | None = None

    def judge(self, env: Any, result: RolloutResult, theta: np.ndarray,
              grasp_type: GraspType) -> Judgement:
        k = self.count
        self.count += 1
        name = _object_name(env)
        g = GraspType.parse(grasp_type).label
        image = self._save_image(env, k, name, g)
        if image is not None and self.open_images:
            _open_in_viewer(image)
        physics = result.outcome.value + (f": {result.reason}" if result.reason else "")
        self._say(f"trial {k}: {name or 'object'} by {g}; the physics says {physics}; "
                  f"risen {result.lift_height * 100:.1f} cm; "
                  f"{'picture ' + str(image) if image is not None else 'no picture'}")
        yes = self._ask("grasp successful? [y/n] ")
        return self._verdict(yes, "yes (the person)" if yes else "no (the person)")

    # ------------------------------------------------------------------ internals
    def _say(self, line: str) -> None:
        self.output.write(line + "\n")
        self.output.flush()

    def _ask(self, prompt: str) -> bool:
        while True:
            self.output.write(prompt)
            self.output.flush()
            try:
                line = self.input.readline()
            except (ValueError, OSError) as exc:  # closed meanwhile
                raise JudgeError(f"the interactive judge could not read an answer: {exc}"
                                 ) from None
            if line == "":
                raise JudgeError("standard input ended before the interactive judge got an "
                                 "answer (y or n)")
            answer = line.strip().lower()
            if answer in ("y", "yes"):
                return True
            if answer in ("n", "no"):
                return False
            self._say(f"please answer y or n (got {line.strip()!r})")

    def _save_image(self, env: Any, k: int, name: str, g: str) -> Path | None:
        self.last_image = None
        try:
            from hgrasp_torch.sim.render import render_grasp

            rgb = render_grasp(env, *self.image_size)
        except Exception:  # noqa: BLE001 - no scene to render (a real robot): no picture
            return None
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name) or "object"
        path = self.image_dir / f"trial_{k:04d}_{safe}_{g}.png"
        try:
            import matplotlib.image

            self.image_dir.mkdir(parents=True, exist_ok=True)
            matplotlib.image.imsave(path, np.ascontiguousarray(rgb))
        except (OSError, ValueError):
            return None
        self.last_image = path
        return path


def _open_in_viewer(path: Path) -> None:
    """Opens ``path`` with ``xdg-open`` in the background; nothing when there is no
    ``xdg-open`` or no display, or it fails to start."""
    opener = shutil.which("xdg-open")
    if opener is None or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return
    try:
        subprocess.Popen([opener, str(path)], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    except OSError:
        pass


def _object_name(env: Any) -> str:
    """The name of the object in a simulator's scene ("" for other environments)."""
    obj = getattr(getattr(env, "scene", None), "obj", None)
    spec = getattr(obj, "spec", None)
    return str(getattr(spec, "name", "") or "")


@dataclass(frozen=True)
class JudgedRolloutResult(RolloutResult):
    """A rollout result whose return and success are a judge's.

    ``outcome`` stays the physics' (what the simulator or robot saw), ``ret`` is the
    judge's return, :attr:`success` the judge's answer, and ``reason`` the physics' reason
    followed by ``judge: <note>``.

    Attributes:
        judged_success: the judge's answer.
        physics_return: the return the environment gave before the judge's replaced it.
    """

    judged_success: bool = False
    physics_return: float = 0.0

    @property
    def success(self) -> bool:  # the judge's answer, not the physics outcome
        return self.judged_success


class JudgedEnvironment:
    """An environment whose returns and successes come from a judge.

    Everything is delegated to the wrapped environment (``reset``, ``observe``,
    ``grasp_types``, and any other attribute, e.g. a simulator's ``scripted_theta`` or
    ``scene``); :meth:`execute` runs the wrapped environment's rollout, asks ``judge`` and
    returns a :class:`JudgedRolloutResult`. The learner needs no change: it records ``ret``
    and ``success`` (the judge's), ``outcome`` (the physics') and ``reason`` (both).

    Args:
        env: the environment (e.g. a :class:`~hgrasp_torch.sim.GraspSimulator`).
        judge: a :class:`Judge`.

    Raises:
        ConfigError: ``judge`` has no ``judge`` method.
    """

    def __init__(self, env: Any, judge: Judge) -> None:
        if not callable(getattr(judge, "judge", None)):
            raise ConfigError(f"a judge needs a judge(env, result, theta, grasp_type) method, "
                              f"got {type(judge).__name__}")
        self.env = env
        self.judge = judge
        #: the last judgement (``None`` before the first rollout)
        self.last_judgement: Judgement | None = None

    @property
    def grasp_types(self) -> Sequence[GraspType]:
        return self.env.grasp_types

    def reset(self, object_name: str | None = None, seed: int | None = None) -> Observation:
        return self.env.reset(object_name, seed)

    def observe(self) -> Observation:
        return self.env.observe()

    def execute(self, theta: np.ndarray, grasp_type: GraspType | int | str,
                record_trace: bool = False) -> JudgedRolloutResult:
        """The wrapped environment's rollout with the judge's return and success
        (``record_trace`` is passed on when true: the simulator's review trace).

        Raises:
            JudgeError: the judge could not answer (an interactive judge's input ended).
        """
        if record_trace:
            res = self.env.execute(theta, grasp_type, record_trace=True)
        else:
            res = self.env.execute(theta, grasp_type)
        try:
            g = GraspType.parse(grasp_type)
        except (ValueError, TypeError):
            g = grasp_type
        j = self.judge.judge(self.env, res, theta, g)
        self.last_judgement = j
        reason = f"{res.reason}; judge: {j.note}" if res.reason else f"judge: {j.note}"
        fields = {k: v for k, v in res.__dict__.items()
                  if k not in ("judged_success", "physics_return")}
        physics_return = getattr(res, "physics_return", res.ret)
        return JudgedRolloutResult(**{**fields, "ret": float(j.ret), "reason": reason},
                                   judged_success=bool(j.success),
                                   physics_return=float(physics_return))

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if callable(close):
            close()

    def __enter__(self) -> JudgedEnvironment:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __getattr__(self, name: str) -> Any:
        # only called for attributes not found on the wrapper: the environment's
        if name in ("env", "judge"):  # not yet set (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

