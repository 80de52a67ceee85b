"""Rerun review of a learning run: every trial on a ``trial`` timeline.

The logger takes an explicit :class:`rerun.RecordingStream` (never the global one) and
writes, per trial (``trial`` = its index):

==============================  =========================================================
entity                          what
==============================  =========================================================
``world/table``                 the table top (static box)
``world/object/cloud``          the observed point cloud of the object
``world/obstacles``             obstacle boxes known to the planner
``world/candidates/<type>``     candidate contact centres (one point per candidate: the
                                centroid of its finger contacts), coloured by acquisition
                                value (viridis, low -> high over that trial), labelled by
                                grasp type and value
``world/chosen``                the chosen candidate's finger contact centres and normals
``world/plan/path``             the planned tool path (start -> via -> grasp)
``world/plan/body_points``      body points along the planned path
``world/robot/<link>``          link transforms (URDF link frames, world) through the
                                rollout on ``sim_time``; the root link (not in the trace)
                                at the robot's (fixed) base pose on the same samples
``world/robot/<link>/shape``    the link's visual geometry from the robot's URDF, a static
                                ``Mesh3D`` in the link frame (logged once per recording
                                segment, by :meth:`RerunTrialLogger.log_robot` at setup or
                                else at the first trace), so it moves with the link;
                                a small static box for a link whose visual could not be
                                read (warned once), and for every link when the logger was
                                given no robot
``world/object/body``           the object's pose through the rollout (its cloud moves
                                with it)
``world/object/body/contacts``  contacts at closure and their normals, coloured by finger,
                                in the object's frame (they move with it through the
                                rollout; ``world/contacts`` in the world frame for a
                                trial without a trace)
``world/outcome``               a label above the object: object, grasp type, outcome
                                (green on success, red otherwise)
``camera/rgb``, ``camera/depth``  what the camera saw: its colour and linear depth (m)
                                images around the object (the pixels the point cloud
                                came from), when the environment renders them
``trial/outcome``               a text line: object, grasp type, outcome, R, Q, reason
``trial/summary``               the trial as a Markdown document: object, grasp types
                                offered and chosen, the chosen candidate's predicted
                                return and acquisition value, outcome and reason, R, Q,
                                the collision cost and clearance when recorded
``metrics/R``, ``metrics/Q``    scalars per trial
``metrics/success_rate``        running success rate
``metrics/gp_error``            running mean absolute GP error
``metrics/by_type/<label>``     running success rate of the chosen grasp type's trials
``metrics/by_object/<name>``    running success rate of the object's trials
==============================  =========================================================

Timelines: ``trial`` (sequence) for everything; besides it, each trial is on the timelines
of its object, chosen grasp type and outcome (``object M1``, ``type power``, ``outcome
slipped``: :func:`selection_timelines`), whose sequence is the trial number too, so
choosing ``object M1`` in the time panel and stepping walks through that object's trials
only (``hgrasp review RUN --object M1`` opens the viewer there). The rollout animation also
sits on
``sim_time`` (duration), with trial ``i``'s rollout starting at ``i * slot`` seconds
(``slot`` = 2.5 s by default: the default rollout settings make rollouts of at most
1.8 s, so the timeline has little dead time and rollouts never overlap; a longer rollout
is warned about once).

Layout: :meth:`RerunTrialLogger.log_setup` sends :func:`review_blueprint` with the
recording: a large 3D view framed on the table's work area, beside it the trial's summary,
three tabs of curves (success overall with each grasp type's, with each object's, on a 0-1
axis; R, Q and the GP's error), and the text log, the time panel on ``trial``. The plan and the body
points are hidden in that view (not deleted: tick them on in the viewer's entity tree).
Per-rollout link poses are sent as columns (one ``send_columns`` per link) so a trial costs a
few dozen calls, not thousands.

Robot geometry: ``robot=`` takes a :class:`~hgrasp_torch.viz.robot_meshes.RobotVisuals`, a
robot description (or its name/path), or a URDF path; it is read by ``log_robot()`` (the
run's session calls it at setup) or else at the first trace (see
:mod:`hgrasp_torch.viz.robot_meshes`: meshes merged per link, simplified to at most
``max_triangles`` triangles per link). Rerun's own URDF loader (``rr.urdf.UrdfTree``) is not
used: it logs COLLADA meshes as ``Asset3D`` blobs the viewer does not draw, logs collision
geometry too, and animates links through joint frames, whereas the rollout trace holds
world poses per link.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from hgrasp_torch.environment import GraspType
from hgrasp_torch.geometry import quat_to_matrix_array
from hgrasp_torch.learning.artifacts import TrialArtifacts

__all__ = ["RerunTrialLogger", "open_run_recording", "review_blueprint", "selection_timelines",
           "object_timeline", "type_timeline", "outcome_timeline", "TYPE_COLORS",
           "FINGER_COLORS", "RobotMeshWarning"]

#: Where the review's 3D view looks from and at (world frame, m): the table's work area,
#: where the objects are placed (about 0.6 m in front of the arm's base), seen from the
#: side the arm does not come from, a little above.
EYE_POSITION = (0.78, -0.62, 0.30)
EYE_TARGET = (0.6, 0.0, 0.08)
SUCCESS_COLOR = (40, 190, 70)
FAILURE_COLOR = (220, 50, 50)


def review_blueprint(eye_position: Sequence[float] = EYE_POSITION,
                     look_target: Sequence[float] = EYE_TARGET) -> rrb.Blueprint:
    """The layout a run's recording opens with: one trial's scene large, what was chosen
    and how it ended beside it, the camera's images, the learning curves and the text log
    below that."""
    scene = rrb.Spatial3DView(
        name="scene", origin="world",
        overrides={"world/plan": rrb.EntityBehavior(visible=False)},
        eye_controls=rrb.EyeControls3D(position=list(eye_position),
                                       look_target=list(look_target), eye_up=[0, 0, 1]))
    camera = rrb.Horizontal(rrb.Spatial2DView(origin="camera/rgb", name="camera"),
                            rrb.Spatial2DView(origin="camera/depth", name="depth"))
    def success(name: str, group: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            origin="metrics", name=name,
            contents=["+ $origin/success_rate", f"+ $origin/{group}/**"],
            axis_y=rrb.ScalarAxis(range=(0.0, 1.05), zoom_lock=True),
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightBottom))

    returns = rrb.TimeSeriesView(
        origin="metrics", name="R, Q and GP error",
        contents=["+ $origin/R", "+ $origin/Q", "+ $origin/gp_error"],
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop))
    side = rrb.Vertical(
        rrb.TextDocumentView(origin="trial/summary", name="trial"),
        camera,
        rrb.Tabs(success("success per grasp type", "by_type"),
                 success("success per object", "by_object"), returns, active_tab=0),
        rrb.TextLogView(origin="trial/outcome", name="trials"),
        row_shares=[1.1, 0.7, 1.0, 0.7])
    return rrb.Blueprint(rrb.Horizontal(scene, side, column_shares=[2.6, 1.0]),
                         rrb.TimePanel(timeline="trial", play_state="paused",
                                       state="collapsed"),
                         collapse_panels=True)


def object_timeline(object_name: str) -> str:
    """The timeline of one object's trials."""
    return f"object {object_name}"


def type_timeline(grasp_type: int) -> str:
    """The timeline of the trials that chose one grasp type."""
    return f"type {_type_label(grasp_type)}"


def outcome_timeline(outcome: str) -> str:
    """The timeline of the trials with one outcome."""
    return f"outcome {outcome}"


def selection_timelines(object_name: str, grasp_type: int, outcome: str) -> list[str]:
    """The timelines a trial sits on besides ``trial``: its object's, its chosen grasp
    type's (none when no type was chosen) and its outcome's."""
    names = [object_timeline(object_name)]
    if grasp_type >= 0:
        names.append(type_timeline(grasp_type))
    names.append(outcome_timeline(outcome))
    return names


#: Pixels of margin around the object in the logged camera images.
IMAGE_MARGIN = 12


class RobotMeshWarning(RuntimeWarning):
    """The robot's visual geometry (or part of it) could not be read: boxes are drawn."""


#: RGB per grasp type value.
TYPE_COLORS: dict[int, tuple[int, int, int]] = {
    int(GraspType.PRECISION): (230, 80, 60),
    int(GraspType.POWER): (60, 120, 230),
    int(GraspType.MEDIUM_WRAP): (60, 190, 90),
}

#: RGB per finger name.
FINGER_COLORS: dict[str, tuple[int, int, int]] = {
    "thumb": (240, 60, 60),
    "index": (60, 200, 240),
    "middle": (240, 200, 40),
    "ring": (170, 90, 230),
    "little": (240, 130, 200),
    "palm": (200, 200, 200),
}


def _viridis(x: np.ndarray) -> np.ndarray:
    """``n`` values in [0, 1] -> ``n x 3`` uint8 viridis colours (5-stop interpolation)."""
    stops = np.array([
        [68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37],
    ], dtype=float)
    x = np.clip(np.nan_to_num(np.asarray(x, dtype=float), nan=0.0), 0.0, 1.0) * (len(stops) - 1)
    lo = np.floor(x).astype(int).clip(0, len(stops) - 2)
    t = (x - lo)[:, None]
    return (stops[lo] * (1 - t) + stops[lo + 1] * t).astype(np.uint8)


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(n > 0, q / np.where(n > 0, n, 1.0), np.array([1.0, 0, 0, 0]))
    return q[:, [1, 2, 3, 0]]


def _pose_columns(translation: np.ndarray, quaternion_xyzw: np.ndarray) -> list[Any]:
    """The columns of ``rr.Transform3D.columns(translation=..., quaternion=...)``, built
    from the two component batches directly (a third cheaper: a trial sends one per link)."""
    return [
        rr.components.Translation3DBatch(translation).described(
            rr.Transform3D.descriptor_translation()).partition(),
        rr.components.RotationQuatBatch(quaternion_xyzw).described(
            rr.Transform3D.descriptor_quaternion()).partition(),
    ]


def _quat_inverse(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, float)
    q = q / (np.linalg.norm(q) or 1.0)
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _quat_rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    return v @ quat_to_matrix_array(q_wxyz).T


class RerunTrialLogger:
    """Logs trials of a learning run to one recording.

    Args:
        recording: where to log (``rr.RecordingStream``; e.g. from
            :func:`open_run_recording`).
        trace_stride: keep every n-th sample of a rollout trace.
        sim_time_slot: seconds of ``sim_time`` reserved per trial.
        link_box: half size (m) of the box drawn for a link without readable geometry.
        robot: the robot whose links to draw: a
            :class:`~hgrasp_torch.viz.robot_meshes.RobotVisuals`, a
            :class:`~hgrasp_torch.kinematics.RobotDescription` or its name/path (a ``.yaml``),
            or a URDF path (``.urdf``, root at the world origin). ``None``: a box per link.
        max_triangles: triangle budget per link mesh (more are simplified).

    Example::

        rec = rr.RecordingStream("hgrasp", recording_id="run-a")
        rec.save("RUN/run.rrd")
        logger = RerunTrialLogger(rec)
        logger.log_setup([GraspType.PRECISION, GraspType.POWER])
        logger(artifacts)          # an observer of the learner: one call per trial
    """

    def __init__(self, recording: rr.RecordingStream, *, trace_stride: int = 8,
                 sim_time_slot: float = 2.5, link_box: float = 0.012, robot: Any = None,
                 max_triangles: int | None = None) -> None:
        self.rec = recording
        self.trace_stride = max(1, int(trace_stride))
        self.slot = float(sim_time_slot)
        self.link_box = float(link_box)
        self.max_triangles = max_triangles
        self._robot_src = robot
        self._visuals: Any = None  # RobotVisuals once read; False when unreadable
        self._links_logged: dict[str, bool] = {}  # link entity -> draws anything
        self._warned_slot = False
        self._selection: list[str] = []  # the trial being logged's selection timelines
        #: flush the sink after every trial, so a killed run's recording holds every trial
        #: the database committed (up to the one being logged)
        self.flush_each_trial = True

    # ------------------------------------------------------------------ static
    def log_setup(self, grasp_types: Iterable[GraspType | int] = tuple(GraspType),
                  table_z: float = 0.0, table_half_extent: Sequence[float] = (0.5, 0.5)) -> None:
        """Static scene parts: table, coordinate system, grasp-type legend."""
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        hx, hy = table_half_extent
        rec.log(
            "world/table",
            rr.Boxes3D(half_sizes=[[hx, hy, 0.005]], centers=[[0.5, 0.0, table_z - 0.005]],
                       colors=[(150, 120, 90)], fill_mode="solid"),
            static=True,
        )
        labels = [rr.AnnotationInfo(id=int(g), label=GraspType(int(g)).label,
                                    color=TYPE_COLORS.get(int(g), (200, 200, 200)))
                  for g in grasp_types]
        rec.log("world/candidates", rr.AnnotationContext(labels), static=True)
        for g in grasp_types:  # a type's success curve in its colour
            rec.log(f"metrics/by_type/{_safe(GraspType(int(g)).label)}", rr.SeriesLines(
                colors=[TYPE_COLORS.get(int(g), (200, 200, 200))],
                names=[GraspType(int(g)).label]), static=True)
        rec.log("metrics/success_rate", rr.SeriesLines(colors=[(235, 235, 235)], names=["all"],
                                                       widths=[2.5]), static=True)
        rec.send_blueprint(review_blueprint(), make_active=True, make_default=True)

    # ------------------------------------------------------------------ per trial
    def __call__(self, art: TrialArtifacts) -> None:
        self.log_trial(art)
        if self.flush_each_trial:
            self.rec.flush(timeout_sec=5.0)

    def log_trial(self, art: TrialArtifacts) -> None:
        """Logs one trial (see the module docstring for the entities)."""
        rec = self.rec
        i = int(art.record.trial)
        rec.set_time("trial", sequence=i)
        rec.set_time("sim_time", duration=i * self.slot)
        self._selection = selection_timelines(art.record.object, int(art.record.grasp_type),
                                              art.record.outcome)
        for name in self._selection:
            rec.set_time(name, sequence=i)
        try:
            self._log_trial_entities(art)
        finally:
            for name in self._selection:
                rec.disable_timeline(name)

    def _log_trial_entities(self, art: TrialArtifacts) -> None:
        rec = self.rec
        obs = art.observation
        if obs is not None and obs.points is not None and len(obs.points):
            rec.log("world/object/cloud", rr.Points3D(np.asarray(obs.points, float),
                                                     colors=[(170, 170, 170)], radii=0.002))
            obstacles = np.asarray(obs.obstacles, dtype=float).reshape(-1, 10)
            if len(obstacles):
                rec.log("world/obstacles", rr.Boxes3D(
                    centers=obstacles[:, :3], half_sizes=obstacles[:, 3:6],
                    quaternions=_xyzw(obstacles[:, 6:10]), colors=[(120, 120, 120)]))
            else:
                rec.log("world/obstacles", rr.Clear(recursive=False))
        else:
            rec.log("world/object/cloud", rr.Clear(recursive=False))
        self._log_images(obs)
        self._log_candidates(art)
        self._log_plan(art)
        self._log_result(art)
        self._log_summary(art)
        self._log_metrics(art)

    def _log_images(self, obs: Any) -> None:
        """The camera's colour and depth images around the object: its pixels with a
        margin, within what the camera rendered."""
        rec = self.rec
        image = getattr(obs, "image", None) if obs is not None else None
        if image is None:
            rec.log("camera", rr.Clear(recursive=True))
            return
        rows, cols = np.flatnonzero(image.mask.any(1)), np.flatnonzero(image.mask.any(0))
        y0, y1, x0, x1 = image.window  # what was rendered; nothing is seen outside it
        if len(rows):
            m = IMAGE_MARGIN
            y0, y1 = max(y0, rows[0] - m), min(y1, rows[-1] + 1 + m)
            x0, x1 = max(x0, cols[0] - m), min(x1, cols[-1] + 1 + m)
        rec.log("camera/rgb", rr.Image(np.ascontiguousarray(image.rgb[y0:y1, x0:x1])))
        rec.log("camera/depth", rr.DepthImage(
            np.ascontiguousarray(image.depth[y0:y1, x0:x1], dtype=np.float32), meter=1.0))

    def _log_candidates(self, art: TrialArtifacts) -> None:
        rec = self.rec
        ctx = np.asarray(art.candidate_contexts, dtype=float)
        nf = len(art.fingers)
        types = np.asarray(art.candidate_types, dtype=int).reshape(-1)
        vals = np.asarray(art.acq_values, dtype=float).reshape(-1)
        if ctx.size == 0 or nf == 0:
            rec.log("world/candidates", rr.Clear(recursive=True))
            rec.log("world/chosen", rr.Clear(recursive=True))
            return
        per = ctx.reshape(len(ctx), nf, 6)
        centres = per[:, :, :3].mean(axis=1)
        finite = np.isfinite(vals)
        if finite.any():
            lo, hi = float(vals[finite].min()), float(vals[finite].max())
            norm = (vals - lo) / (hi - lo) if hi > lo else np.full_like(vals, 0.5)
        else:
            norm = np.zeros_like(vals)
        colors = _viridis(norm)
        for g in np.unique(types):
            m = types == g
            label = _type_label(g, str(int(g)))
            rec.log(
                f"world/candidates/{label}",
                rr.Points3D(centres[m], colors=colors[m], radii=0.005,
                            class_ids=np.full(int(m.sum()), int(g)),
                            labels=[f"{label} U={v:.3g}" for v in vals[m]], show_labels=False),
            )
        for g in TYPE_COLORS:
            if g not in set(types.tolist()):
                rec.log(f"world/candidates/{GraspType(g).label}", rr.Clear(recursive=False))
        if 0 <= art.chosen < len(per):
            c = per[art.chosen]
            g = int(types[art.chosen])
            label = _type_label(g, str(g))
            cols = [FINGER_COLORS.get(f, (255, 255, 255)) for f in art.fingers]
            # one label for the chosen candidate (per-finger labels overlap into a smear)
            rec.log("world/chosen", rr.Points3D(c[:, :3], colors=cols, radii=0.006,
                                                show_labels=False))
            rec.log("world/chosen/label", rr.Points3D(
                [c[:, :3].mean(axis=0) + [0.0, 0.0, 0.03]], radii=0.0, colors=[cols[0]],
                labels=[f"chosen: {label} U={vals[art.chosen]:.3g}"], show_labels=True))
            rec.log("world/chosen/normals", rr.Arrows3D(origins=c[:, :3], vectors=0.03 * c[:, 3:6],
                                                        colors=cols))
        else:
            rec.log("world/chosen", rr.Clear(recursive=True))

    def _log_plan(self, art: TrialArtifacts) -> None:
        rec = self.rec
        if art.plan_path is not None and len(art.plan_path) >= 2:
            rec.log("world/plan/path", rr.LineStrips3D([np.asarray(art.plan_path, float)],
                                                        colors=[(250, 170, 30)], radii=0.002))
        else:
            rec.log("world/plan/path", rr.Clear(recursive=False))
        if art.body_points is not None and np.size(art.body_points):
            pts = np.asarray(art.body_points, float).reshape(-1, 3)
            rec.log("world/plan/body_points",
                    rr.Points3D(pts, colors=[(250, 120, 30)], radii=0.003))
        else:
            rec.log("world/plan/body_points", rr.Clear(recursive=False))

    def _log_result(self, art: TrialArtifacts) -> None:
        rec = self.rec
        r = art.record
        res = art.result
        g = r.grasp_type
        g_label = _type_label(g)
        level = "INFO" if r.success else "WARN"
        text = (f"trial {r.trial}: {r.object} {g_label} -> {r.outcome} R={r.ret:.3f} "
                f"Q={r.quality:.3f}" + (f" ({r.reason})" if r.reason else ""))
        rec.log("trial/outcome", rr.TextLog(text, level=level))
        obs = art.observation
        if obs is not None and obs.points is not None and len(obs.points):
            pts = np.asarray(obs.points, float)
            top = pts.mean(axis=0)
            top[2] = pts[:, 2].max() + 0.10
            rec.log("world/outcome", rr.Points3D(
                [top], radii=0.0, colors=[SUCCESS_COLOR if r.success else FAILURE_COLOR],
                labels=[f"{r.object} · {g_label} · {r.outcome}"], show_labels=True))
        else:
            rec.log("world/outcome", rr.Clear(recursive=False))
        moving = res is not None and res.trace is not None and \
            len(np.asarray(res.trace.object_positions))
        if res is not None and res.contacts is not None and len(res.contacts.points):
            cs = res.contacts
            pts = np.asarray(cs.points, float)
            nrm = np.asarray(cs.normals, float)
            where = "world/contacts"
            if moving:  # in the object's frame, so they go where the object goes
                tr = res.trace
                p0 = np.asarray(tr.object_positions, float)[0]
                q0 = np.asarray(tr.object_quaternions, float)[0]
                q0_inv = _quat_inverse(q0)
                pts, nrm = _quat_rotate(q0_inv, pts - p0), _quat_rotate(q0_inv, nrm)
                where = "world/object/body/contacts"
                rec.log("world/contacts", rr.Clear(recursive=True))
            else:
                rec.log("world/object/body/contacts", rr.Clear(recursive=True))
            cols = [FINGER_COLORS.get(f, (255, 255, 255)) for f in cs.fingers]
            rec.log(where, rr.Points3D(pts, colors=cols, radii=0.004, labels=list(cs.fingers),
                                       show_labels=False))
            rec.log(f"{where}/normals", rr.Arrows3D(origins=pts, vectors=0.02 * nrm,
                                                    colors=cols))
        else:
            rec.log("world/contacts", rr.Clear(recursive=True))
            rec.log("world/object/body/contacts", rr.Clear(recursive=True))
        if res is not None and res.trace is not None:
            self._log_trace(art)

    def _log_summary(self, art: TrialArtifacts) -> None:
        r = art.record
        types = np.asarray(art.candidate_types, dtype=int).reshape(-1)
        offered = ", ".join(f"{GraspType(int(g)).label} {int((types == g).sum())}"
                            for g in np.unique(types) if int(g) in TYPE_COLORS) or "none"
        chosen = _type_label(r.grasp_type)
        verdict = "**success**" if r.success else f"**{r.outcome}**"
        lines = [
            f"## trial {r.trial}: {r.object}",
            "",
            f"- outcome: {verdict}" + (f" — {r.reason}" if r.reason else ""),
            f"- grasp type chosen: **{chosen}** (candidates offered: {offered})",
            f"- predicted return: {_num(r.pred_mean)} ± {_num(r.pred_std)}; acquisition "
            f"value {_num(r.acq_value)}",
            f"- return R = {_num(r.ret)}, quality Q = {_num(r.quality)}, force closure: "
            f"{'yes' if r.force_closure else 'no'}, lifted {100 * float(r.lift_height):.1f} cm",
            f"- running success rate {_num(100 * art.success_rate, '.1f')} %",
        ]
        cost, clear = float(r.collision_cost), float(r.clearance)
        if math.isfinite(cost) or math.isfinite(clear):
            parts = []
            if math.isfinite(cost):
                parts.append(f"collision cost of the chosen approach {cost:.2g}")
            if math.isfinite(clear):
                parts.append(f"planned clearance from the table and boxes {1000 * clear:.1f} mm")
            lines.insert(-1, "- " + "; ".join(parts))
        self.rec.log("trial/summary", rr.TextDocument("\n".join(lines),
                                                      media_type=rr.MediaType.MARKDOWN))

    def _log_trace(self, art: TrialArtifacts) -> None:
        rec = self.rec
        tr = art.result.trace
        k = slice(None, None, self.trace_stride)
        times = np.asarray(tr.times, float)[k]
        if len(times) == 0:
            return
        i = int(art.record.trial)
        if times[-1] - times[0] > self.slot and not self._warned_slot:
            self._warned_slot = True
            warnings.warn(f"a rollout of {times[-1] - times[0]:.2f} s is longer than the "
                          f"recording's sim_time slot of {self.slot:.2f} s: rollouts overlap "
                          "on sim_time (pass a larger sim_time_slot)", RuntimeWarning,
                          stacklevel=2)
        t_abs = i * self.slot + (times - times[0])
        index = [rr.TimeColumn("trial", sequence=np.full(len(times), i)),
                 rr.TimeColumn("sim_time", duration=t_abs),
                 *(rr.TimeColumn(name, sequence=np.full(len(times), i))
                   for name in self._selection)]
        pos = np.asarray(tr.positions, float)[k]
        quat = np.asarray(tr.quaternions, float)[k]
        xyzw = _xyzw(quat).reshape(quat.shape)  # every link at once
        vis = self.robot_visuals()
        for j, name in enumerate(tr.link_names):
            if not self._log_link_shape(name, vis):
                continue  # nothing drawn in this link's frame (a tip or sensor frame)
            rec.send_columns(f"world/robot/{_safe(name)}", indexes=index,
                             columns=_pose_columns(pos[:, j], xyzw[:, j]))
        if vis and vis.root_link and vis.root_fixed and vis.root_link not in tr.link_names:
            # the root link is not in the trace (PyBullet's base): a fixed base stays at the
            # description's base pose
            n = len(times)
            self._log_link_shape(vis.root_link, vis)
            rec.send_columns(
                f"world/robot/{_safe(vis.root_link)}", indexes=index,
                columns=rr.Transform3D.columns(
                    translation=np.tile(vis.root_position, (n, 1)),
                    quaternion=_xyzw(np.tile(vis.root_quaternion, (n, 1)))))
        obs = art.observation
        opos = np.asarray(tr.object_positions, float)[k]
        oq = np.asarray(tr.object_quaternions, float)[k]
        rec.send_columns("world/object/body", indexes=index, columns=rr.Transform3D.columns(
            translation=opos, quaternion=_xyzw(oq)))
        if obs is not None and obs.points is not None and len(obs.points) and len(opos):
            # The cloud in the object's frame at the first trace sample, so it moves with it.
            local = _quat_rotate(_quat_inverse(oq[0]), np.asarray(obs.points, float) - opos[0])
            rec.set_time("sim_time", duration=t_abs[0])
            rec.log("world/object/body/cloud", rr.Points3D(local, colors=[(230, 200, 80)],
                                                           radii=0.0025))

    # ------------------------------------------------------------------ robot geometry
    def robot_visuals(self) -> Any:
        """The robot's :class:`~hgrasp_torch.viz.robot_meshes.RobotVisuals` (read on first
        use), or ``None`` when there is no robot or it could not be read (warned once)."""
        if self._visuals is None:
            self._visuals = False
            if self._robot_src is not None:
                try:
                    self._visuals = _read_visuals(self._robot_src, self.max_triangles)
                except Exception as exc:  # never stop a learning run for its review
                    warnings.warn(f"robot meshes: cannot read the robot's visual geometry "
                                  f"({type(exc).__name__}: {exc}); drawing a box per link",
                                  RobotMeshWarning, stacklevel=2)
                if self._visuals and self._visuals.failures:
                    bad = "; ".join(f"{k}: {v}" for k, v in
                                    sorted(self._visuals.failures.items()))
                    warnings.warn(f"robot meshes: {len(self._visuals.failures)} link(s) drawn "
                                  f"as boxes, their visuals could not be read ({bad})",
                                  RobotMeshWarning, stacklevel=2)
        return self._visuals or None

    def log_robot(self) -> None:
        """Reads the robot's geometry and logs it (static) now, for every URDF link with a
        visual (a free root link excepted: no trace holds its poses), and flushes: done at
        setup, so the first trial's logging stays as cheap as the others (a run killed
        right after committing it still has it in its recording). Without this call the
        geometry is logged at the first trace."""
        vis = self.robot_visuals()
        if vis is None:
            return
        for name in vis.link_names:
            if name not in vis.links and name not in vis.failures:
                continue
            if name == vis.root_link and not vis.root_fixed:
                continue
            self._log_link_shape(name, vis)
        self.rec.flush(timeout_sec=30.0)

    def _log_link_shape(self, name: str, vis: Any) -> bool:
        """Logs link ``name``'s static geometry at ``world/robot/<link>/shape``, once;
        whether the link draws anything (a URDF link without a visual does not)."""
        path = f"world/robot/{_safe(name)}"
        if path in self._links_logged:
            return self._links_logged[path]
        mesh = vis.links.get(name) if vis else None
        draws = mesh is not None or vis is None or name in vis.failures or (
            name not in vis.link_names)
        self._links_logged[path] = draws
        if mesh is not None:
            kw: dict[str, Any] = {}
            if mesh.vertex_colors is not None:
                kw["vertex_colors"] = mesh.vertex_colors
            else:
                kw["albedo_factor"] = mesh.color
            self.rec.log(path + "/shape", rr.Mesh3D(
                vertex_positions=mesh.vertices, triangle_indices=mesh.triangles,
                vertex_normals=mesh.normals, **kw), static=True)
        elif vis is None or name in vis.failures or name not in vis.link_names:
            b = self.link_box
            self.rec.log(path + "/shape", rr.Boxes3D(half_sizes=[[b, b, b]],
                                                     colors=[(200, 200, 210)]), static=True)
        # else: a URDF link without any <visual> (a tip or sensor frame) draws nothing
        return draws

    def _log_metrics(self, art: TrialArtifacts) -> None:
        rec = self.rec
        r = art.record
        rec.log("metrics/R", rr.Scalars(float(r.ret)))
        rec.log("metrics/Q", rr.Scalars(float(r.quality)))
        if math.isfinite(art.success_rate):
            rec.log("metrics/success_rate", rr.Scalars(float(art.success_rate)))
        if math.isfinite(art.gp_error):
            rec.log("metrics/gp_error", rr.Scalars(float(art.gp_error)))
        g = int(r.grasp_type)
        if g >= 0 and math.isfinite(art.type_success_rate):
            rec.log(f"metrics/by_type/{_safe(_type_label(g))}",
                    rr.Scalars(float(art.type_success_rate)))
        if math.isfinite(art.object_success_rate):
            rec.log(f"metrics/by_object/{_safe(r.object or 'unknown')}",
                    rr.Scalars(float(art.object_success_rate)))


def _type_label(g: int, other: str = "none") -> str:
    """A grasp type's name, or ``other`` for a value that is none of the drawn types."""
    return GraspType(int(g)).label if int(g) in TYPE_COLORS else other


def _num(x: float, fmt: str = ".3g") -> str:
    x = float(x)
    return format(x, fmt) if math.isfinite(x) else "–"


def _read_visuals(src: Any, max_triangles: int | None) -> Any:
    from hgrasp_torch.viz.robot_meshes import (
        DEFAULT_MAX_TRIANGLES,
        RobotVisuals,
        load_robot_visuals,
    )

    mt = DEFAULT_MAX_TRIANGLES if max_triangles is None else int(max_triangles)
    if isinstance(src, RobotVisuals):
        return src
    model_desc = getattr(src, "description", None)  # a RobotModel (or the simulator's model)
    if model_desc is not None and hasattr(model_desc, "urdf_path"):
        src = model_desc
    if hasattr(src, "urdf_path") and hasattr(src, "base_position"):
        return RobotVisuals.from_description(src, max_triangles=mt)
    s = os.fspath(src)
    if s.endswith(".urdf"):
        return load_robot_visuals(s, max_triangles=mt)
    return RobotVisuals.from_description(s, max_triangles=mt)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "link"


def open_run_recording(path: str, recording_id: str, *, application_id: str = "hgrasp"
                       ) -> rr.RecordingStream:
    """A recording stream saving to ``path`` (a segment of the run's recording).

    All segments of a run share ``recording_id``, so the viewer merges them into one
    recording when they are opened together (``rerun RUN/run.rrd RUN/run.1.rrd``).
    """
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.save(path)
    return rec
