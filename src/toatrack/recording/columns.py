"""Rows buffered per entity and written with Rerun's own columnar API (`send_columns`).

A row is one tuple appended to a list (a signal handler that closes the recording mid-call
sees either the whole row or none of it); a flush turns each entity's rows into one
`send_columns` call: time columns for `epoch` (and `time`, the sender's wall clock, for
rows that have one) and the archetype's component columns. Rerun converts a column at
once, so a row costs a list append instead of an archetype's Python conversion.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import rerun as rr

# kind -> builder(values, archetypes) -> component columns
_Builder = Callable[[list, "Archetypes"], Any]


class Archetypes:
    """The spatial archetypes of one dimension."""

    Points: Any
    Strips: Any
    Arrows: Any

    def __init__(self, dim: int) -> None:
        self.dim = dim
        if dim == 3:
            self.Points, self.Strips, self.Arrows = rr.Points3D, rr.LineStrips3D, rr.Arrows3D
        else:
            self.Points, self.Strips, self.Arrows = rr.Points2D, rr.LineStrips2D, rr.Arrows2D


def _scalar(values: list, a: Archetypes) -> Any:
    return rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))


def _point(values: list, a: Archetypes) -> Any:
    return a.Points.columns(positions=np.asarray(values, dtype=np.float32).reshape(-1, a.dim))


def _strip(values: list, a: Archetypes) -> Any:
    return a.Strips.columns(strips=[np.asarray(v, dtype=np.float32) for v in values])


def _arrow(values: list, a: Archetypes) -> Any:
    return a.Arrows.columns(origins=np.asarray([v[0] for v in values], dtype=np.float32),
                            vectors=np.asarray([v[1] for v in values], dtype=np.float32))


def _text(values: list, a: Archetypes) -> Any:
    return rr.TextLog.columns(text=[v[0] for v in values], level=[v[1] for v in values])


def _blob(values: list, a: Archetypes) -> Any:
    return rr.AnyValues.columns(msgpack=list(values))


def _any(values: list, a: Archetypes) -> Any:
    keys = list(values[0])
    cols: dict[str, Any] = {k: [v[k] for v in values] for k in keys}  # one column per key
    return rr.AnyValues.columns(**cols)


def _ellipsoid(values: list, a: Archetypes) -> Any:
    return rr.Ellipsoids3D.columns(centers=np.asarray([v[0] for v in values]),
                                   half_sizes=np.asarray([v[1] for v in values]),
                                   quaternions=np.asarray([v[2] for v in values]))


BUILDERS: dict[str, _Builder] = {"scalar": _scalar, "point": _point, "strip": _strip,
                                 "arrow": _arrow, "text": _text, "blob": _blob, "any": _any,
                                 "ellipsoid": _ellipsoid}


class Columns:
    """Pending rows per (entity, kind, has wall time), sent every `flush_s` seconds or
    `max_rows` rows (math.inf for both: at close only, a whole offline run at once)."""

    def __init__(self, stream: rr.RecordingStream, dim: int, flush_s: float = 1.0,
                 max_rows: float = 4096) -> None:
        self._stream = stream
        self._arch = Archetypes(dim)
        self.flush_s = float(flush_s)
        self.max_rows = max_rows
        self._rows: dict[tuple[str, str, bool], list[tuple]] = {}
        self._n = 0
        self._since = 0.0
        self.sent_rows = 0
        self.sent_calls = 0

    def __len__(self) -> int:
        return self._n

    def add(self, path: str, kind: str, epoch: int, wall: float | None, value: Any) -> None:
        key = (path, kind, wall is not None)
        rows = self._rows.get(key)
        if rows is None:
            rows = self._rows[key] = []
        rows.append((epoch, wall, value))
        if not self._n:
            self._since = time.monotonic()
        self._n += 1
        if self._n >= self.max_rows:
            self.flush()

    def due(self) -> bool:
        return bool(self._n) and (math.isfinite(self.flush_s)
                                  and time.monotonic() - self._since >= self.flush_s)

    def tick(self) -> None:
        """Flush if the oldest pending row is `flush_s` old (the owner calls it when idle)."""
        if self.due():
            self.flush()

    def flush(self) -> None:
        if not self._n:
            return
        pending, self._rows, self._n = self._rows, {}, 0
        for (path, kind, has_wall), rows in pending.items():
            indexes = [rr.TimeColumn("epoch", sequence=np.fromiter(
                (r[0] for r in rows), dtype=np.int64, count=len(rows)))]
            if has_wall:
                indexes.append(rr.TimeColumn("time", timestamp=np.fromiter(
                    (r[1] for r in rows), dtype=np.float64, count=len(rows))))
            self._stream.send_columns(path, indexes=indexes,
                                      columns=BUILDERS[kind]([r[2] for r in rows], self._arch))
            self.sent_rows += len(rows)
            self.sent_calls += 1
