"""Reading a run's Rerun recording back with Rerun's own reader (``rerun.chunk.RrdReader``).

Used by the tests and the review notebook to check what a recording holds without a
viewer::

    contents = read_recording(["RUN/run.rrd", "RUN/run.1.rrd"])
    contents.rows["/world/object/cloud"]          # rows logged on that entity
    contents.values("/metrics/R", "Scalars:scalars", index="trial")   # [(trial, value), ...]
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import rerun as rr

__all__ = ["RecordingContents", "read_recording"]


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
