"""Recording files: segments, reading back, verify, optimize, repair.

A recording is one or more segment files of one recording id: `<run>.rrd`, then
`<run>.1.rrd`, `<run>.2.rrd`, ... (a restarted recorder never overwrites; it continues in
the next segment). The viewer merges files of one recording id (`rerun DIR/*.rrd`), and
every reader here takes a segment, the first segment (meaning all of them) or the run
directory.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from . import layout as L

Where = Path | str | Iterable[Path | str]  # a recording: its first segment, or segments

_SEGMENT_RE = re.compile(r"^(?P<stem>.+?)(?:\.(?P<n>\d+))?\.rrd$")


class RecordingDamaged(RuntimeError):
    """A segment cannot be read as it is (e.g. truncated by a kill): repair() it first."""


# ------------------------------------------------------------------------------ segments


def _split(path: Path) -> tuple[str, int]:
    m = _SEGMENT_RE.match(path.name)
    if m is None:
        raise ValueError(f"not a recording file (*.rrd): {path}")
    return m["stem"], int(m["n"] or 0)


def segment_path(first: Path | str, index: int) -> Path:
    """Segment `index` of the recording whose first segment is `first` (index 0)."""
    first = Path(first)
    stem, _ = _split(first)
    return first if index == 0 else first.with_name(f"{stem}.{index}.rrd")


def next_segment(first: Path | str) -> tuple[Path, int]:
    """The segment a (re)started recorder writes, and its index: `first` itself when no
    segment of the recording is on disk, else the one after the last."""
    first = Path(first)
    try:
        existing = [_split(p)[1] for p in segments(first)]
    except FileNotFoundError:
        existing = []
    i = max(existing) + 1 if existing else 0
    return segment_path(first, i), i


def segments(path: Where) -> list[Path]:
    """Every segment of a recording, in order: given its first segment (or any segment),
    the run directory (its `<dir name>.rrd` recording, else every *.rrd in it); a list of
    files is taken as it is."""
    if not isinstance(path, (str, Path)):
        return [Path(p) for p in path]
    path = Path(path)
    if path.is_dir():
        own = path / f"{path.name}.rrd"
        if own.exists() or any(path.glob(f"{path.name}.*.rrd")):
            return segments(own)
        files = sorted(path.glob("*.rrd"))
        stems = sorted({_split(f)[0] for f in files})
        return [s for stem in stems for s in segments(path / f"{stem}.rrd")]
    stem, _ = _split(path)
    found = []
    for f in path.parent.glob(f"{glob_escape(stem)}*.rrd"):
        m = _SEGMENT_RE.match(f.name)
        if m is not None and m["stem"] == stem:
            found.append((int(m["n"] or 0), f))
    if not found and not path.exists():
        raise FileNotFoundError(f"no recording at {path}")
    return [f for _, f in sorted(found)]


def glob_escape(s: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", s)


# ------------------------------------------------------------------------------ reading


def _chunks_one(seg: Path) -> Iterator:
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer/manifest": stream() reads it anyway
            reader = RrdReader(str(seg))
        yield from reader.stream()
    except RuntimeError as exc:
        raise RecordingDamaged(
            f"{seg} cannot be read ({exc}); repair it with `toatrack summarize "
            f"{seg.parent}` or toatrack.recording.repair()") from exc


def _chunks(path: Where) -> Iterator[Any]:
    for seg in segments(path):
        yield from _chunks_one(seg)


def read_entities(path: Where, timeline: str = "epoch") -> dict[str, set[int]]:
    """Entity path (no leading "/") -> the set of `timeline` values it has data at, over
    every segment.

    Static-only entities (e.g. `world/anchors`) map to an empty set; internal entities
    (`__properties`) are left out. See read_static_entities for the static ones."""
    out: dict[str, set[int]] = {}
    for chunk in _chunks(path):
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        values = out.setdefault(entity, set())
        if chunk.is_static or timeline not in chunk.timeline_names:
            continue
        col = chunk.to_record_batch().column(timeline)
        values.update(int(v) for v in col.to_pylist() if v is not None)
    return out


def read_static_entities(path: Where) -> set[str]:
    """Entity paths (no leading "/") that hold static data."""
    return {c.entity_path.lstrip("/") for c in _chunks(path)
            if c.is_static and not c.entity_path.lstrip("/").startswith("__")}


def read_events(path: Where) -> list[str]:
    """The lines of the `events` text log, segment by segment, in epoch order."""
    rows = []
    for seg_index, seg in enumerate(segments(path)):
        for chunk in _chunks_one(seg):
            if chunk.entity_path.lstrip("/") == L.EVENTS and not chunk.is_static:
                rb = chunk.to_record_batch()
                for rid, ep, texts in zip(rb.column("rerun.controls.RowId").to_pylist(),
                                          rb.column("epoch").to_pylist(),
                                          rb.column("TextLog:text").to_pylist(), strict=True):
                    for t in texts or []:
                        rows.append((seg_index, ep if ep is not None else -1, rid, t))
    return [r[3] for r in sorted(rows, key=lambda r: r[:3])]


def read_blobs(path: Where, entity: str) -> list[tuple[int, int, str, bytes]]:
    """(segment index, epoch, entity, bytes) of every msgpack row at `entity` (or under it, when it
    ends with "/"), in the order they were logged."""
    prefix = entity.endswith("/")
    rows = []
    for seg_index, seg in enumerate(segments(path)):
        for chunk in _chunks_one(seg):
            e = chunk.entity_path.lstrip("/")
            if not (e.startswith(entity) if prefix else e == entity):
                continue
            rb = chunk.to_record_batch()
            if L.BLOB not in rb.schema.names:
                continue
            epochs = (rb.column("epoch").to_pylist() if "epoch" in rb.schema.names
                      else [None] * rb.num_rows)
            for rid, ep, blobs in zip(rb.column("rerun.controls.RowId").to_pylist(), epochs,
                                      rb.column(L.BLOB).to_pylist(), strict=True):
                for b in blobs or []:
                    rows.append((seg_index, rid, -1 if ep is None else int(ep), e, b))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(r[0], r[2], r[3], r[4]) for r in rows]


# ------------------------------------------------------------------------------ the CLI


def rerun_executable() -> str:
    """The `rerun` CLI of this environment: next to sys.executable, else on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if here.exists():
        return str(here)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no `rerun` executable next to the interpreter or on PATH")
    return found


def _run(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_executable(), *args], capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)


def optimize(path: Path | str, timeout_s: float = 300.0) -> None:
    """Compact one closed segment in place with `rerun rrd optimize` (many small chunks ->
    few large ones; a footer is added). Atomic: the original stays if anything fails
    (RuntimeError with the tool's output)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".optimizing")
    try:
        proc = _run(["rrd", "optimize", str(path), "-o", str(tmp)], timeout_s)
    except subprocess.TimeoutExpired as exc:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"rerun rrd optimize {path}: still running after {timeout_s:g} s"
                           ) from exc
    if proc.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(
            f"rerun rrd optimize {path} failed (exit {proc.returncode}):\n"
            f"{proc.stdout}{proc.stderr}"
        )
    os.replace(tmp, path)


def verify(path: Where, timeout_s: float = 60.0) -> None:
    """Run `rerun rrd verify` on every segment; raise RuntimeError with its output if it
    fails."""
    for seg in segments(path):
        proc = _run(["rrd", "verify", str(seg)], timeout_s)
        if proc.returncode != 0:
            raise RuntimeError(f"rerun rrd verify {seg} failed (exit {proc.returncode}):\n"
                               f"{proc.stdout}{proc.stderr}")


def repair(path: Where, timeout_s: float = 300.0) -> dict:
    """Make every segment of a recording complete: a segment that fails `rerun rrd verify`
    (no footer, or a last message cut short by a kill) is rewritten by `rerun rrd optimize`,
    which keeps every whole chunk and adds the footer. Atomic per segment.

    Returns {"segments": [{"path", "repaired", "bytes_before", "bytes_after", "error"}]};
    a segment that cannot be repaired keeps its bytes and says why in "error"."""
    out = []
    for seg in segments(path):
        entry: dict = {"path": str(seg), "repaired": False, "bytes_before": seg.stat().st_size,
                       "bytes_after": seg.stat().st_size, "error": None}
        proc = _run(["rrd", "verify", str(seg)], timeout_s)
        if proc.returncode != 0:
            try:
                optimize(seg, timeout_s)
                verify(seg, timeout_s)
                entry["repaired"] = True
                entry["bytes_after"] = seg.stat().st_size
            except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
                entry["error"] = str(exc).strip().splitlines()[0][:300]
        out.append(entry)
    return {"segments": out}
