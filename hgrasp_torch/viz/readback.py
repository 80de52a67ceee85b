"""Reading a run's Rerun recording back with Rerun's own reader (``rerun.chunk.RrdReader``).

Used by the tests and the review notebook to check what a recording holds without a
viewer::

    contents = read_recording(["RUN/run.rrd", "RUN/run.1.rrd"])
    contents.rows["/world/object/cloud"]          # rows logged on that entity
    contents.values("/metrics/R", "Scalars:scalars", index="trial")   # [(trial, value), ...]
    layout = read_blueprint("RUN/run.rrd")        # the layout the recording opens with
    [v.name for v in layout.views]                # ["scene", "trial", "camera", ...]
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import rerun as rr

__all__ = ["BlueprintContents", "BlueprintView", "RecordingContents", "read_blueprint",
           "read_recording"]


@dataclass(frozen=True)
class RecordingContents:
    """What the chunks of one or more ``.rrd`` files hold.

    Attributes:
        rows: entity path -> rows logged on it (over all chunks, static included).
        static: entity paths that hold static data.
        timelines: entity path -> timeline names seen on it.
        chunks: the raw record batches per entity path (pyarrow), for :meth:`values`.
    """

    rows: dict[str, int]
    static: set[str]
    timelines: dict[str, set[str]]
    chunks: dict[str, list[Any]] = field(repr=False)

    @property
    def entity_paths(self) -> list[str]:
        return sorted(self.rows)

    def values(self, entity: str, column: str, index: str = "trial") -> list[tuple[Any, Any]]:
        """``(index value, column value)`` rows of ``entity``, sorted by the index."""
        out = []
        for rb in self.chunks.get(entity, []):
            names = rb.schema.names
            if column not in names or index not in names:
                continue
            idx = rb.column(index).cast("int64").to_pylist() if index == "sim_time" \
                else rb.column(index).to_pylist()
            for i, v in zip(idx, rb.column(column).to_pylist(), strict=True):
                out.append((i, v))
        return sorted(out, key=lambda t: (t[0] is None, t[0]))


def read_recording(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
                   ) -> RecordingContents:
    """Reads every chunk of the recording segment(s) ``paths``."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    rows: dict[str, int] = {}
    static: set[str] = set()
    timelines: dict[str, set[str]] = {}
    chunks: dict[str, list[Any]] = {}
    for p in paths:
        for chunk in rr.chunk.RrdReader(str(p)).stream():
            ent = str(chunk.entity_path)
            rows[ent] = rows.get(ent, 0) + int(chunk.num_rows)
            if chunk.is_static:
                static.add(ent)
            timelines.setdefault(ent, set()).update(chunk.timeline_names)
            chunks.setdefault(ent, []).append(chunk.to_record_batch())
    return RecordingContents(rows, static, timelines, chunks)


@dataclass(frozen=True)
class BlueprintView:
    """One view of a blueprint.

    Attributes:
        kind: Rerun's view class (``"3D"``, ``"2D"``, ``"TimeSeries"``, ``"TextDocument"``,
            ``"TextLog"``, ...).
        name: its display name.
        origin: its space origin (entity path).
        contents: its entity-path queries (``"+ $origin/**"`` lines).
        y_range: the fixed y axis range of a time series view, or ``None``.
        hidden: entity paths the view overrides as not visible.
    """

    kind: str
    name: str
    origin: str
    contents: tuple[str, ...] = ()
    y_range: tuple[float, float] | None = None
    hidden: tuple[str, ...] = ()


@dataclass(frozen=True)
class BlueprintContents:
    """The blueprint(s) an ``.rrd`` file carries: its views and the time panel's timeline."""

    views: tuple[BlueprintView, ...]
    timeline: str | None

    def view(self, name: str) -> BlueprintView:
        """The view named ``name`` (KeyError if there is none)."""
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(f"no view named {name!r}; views: {[v.name for v in self.views]}")


def _first(rb: Any, suffix: str) -> Any:
    for n in rb.schema.names:
        if n.endswith(suffix):
            vals = [v for v in rb.column(n).to_pylist() if v is not None]
            if vals:
                v = vals[-1]
                return v[0] if isinstance(v, list) and len(v) == 1 else v
    return None


def read_blueprint(path: str | os.PathLike[str]) -> BlueprintContents:
    """Reads the blueprint stores of the recording segment ``path`` (the layout the
    recording opens with, as :func:`hgrasp_torch.viz.rerun_logger.review_blueprint`
    sends it). Raises ValueError when the file carries no blueprint."""
    reader = rr.chunk.RrdReader(str(path))
    stores = reader.blueprints()
    if not stores:
        raise ValueError(f"{os.fspath(path)!r} carries no blueprint")
    fields: dict[str, dict[str, Any]] = {}
    hidden: dict[str, list[str]] = {}
    timeline = None
    for store in stores:
        for chunk in reader.stream(store=store):
            ent = str(chunk.entity_path)
            rb = chunk.to_record_batch()
            parts = ent.split("/")
            if ent == "/time_panel":
                timeline = _first(rb, "TimePanelBlueprint:timeline") or timeline
            if len(parts) < 3 or parts[1] != "view":
                continue
            view = "/".join(parts[:3])
            f = fields.setdefault(view, {})
            rest = "/".join(parts[3:])
            if not rest:
                for key in ("class_identifier", "display_name", "space_origin"):
                    val = _first(rb, f"ViewBlueprint:{key}")
                    if val is not None:
                        f[key] = val
            elif rest == "ViewContents":
                f["query"] = _first(rb, "ViewContents:query")
            elif rest == "ScalarAxis":
                f["range"] = _first(rb, "ScalarAxis:range")
            elif rest.startswith("ViewContents/overrides/") and rest.endswith("/visualizers"):
                if _first(rb, "EntityBehavior:visible") is False:
                    target = rest[len("ViewContents/overrides"):-len("/visualizers")]
                    hidden.setdefault(view, []).append(target)
    views = []
    for key, f in fields.items():
        if "class_identifier" not in f:
            continue
        q = f.get("query") or []
        rng = f.get("range")
        views.append(BlueprintView(
            kind=str(f["class_identifier"]), name=str(f.get("display_name", "")),
            origin=str(f.get("space_origin", "")),
            contents=tuple(q if isinstance(q, list) else [q]),
            y_range=None if rng is None else (float(rng[0]), float(rng[1])),
            hidden=tuple(hidden.get(key, ()))))
    return BlueprintContents(views=tuple(sorted(views, key=lambda v: v.name)),
                             timeline=None if timeline is None else str(timeline))
