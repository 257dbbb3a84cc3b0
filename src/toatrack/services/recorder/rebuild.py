"""summary.json (and summary.png) rebuilt from a recording alone, e.g. after the recorder
was killed: `toatrack summarize RUN_DIR|FILE.rrd`, or `rebuild(run_dir)` from the runner.

The recording holds what the summary is made of: the messages in full precision
(recorder/messages/<kind>), each segment's state (recorder/counters: counters, fusion's
health, stalls, drops, how it stopped) and the run's facts (recorder/run). Replaying them
through the live recorder's own bookkeeping gives the live summary's numbers.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from ... import messages
from ...recording import files
from ...recording import layout as L
from .summary import RunSummary, SegmentState, build_summary, write_png, write_summary


@dataclass
class RecordingData:
    """What a recording's segments hold for a summary."""

    paths: list[Path]
    info: dict = field(default_factory=dict)
    segments: list[SegmentState] = field(default_factory=list)
    truths: list[tuple[int, messages.Emission]] = field(default_factory=list)
    estimates: list[messages.EstimateMsg] = field(default_factory=list)
    unreadable: int = 0  # message rows that did not decode
    # what the segments hold, for a restarted recorder's dedupe of the caches' history:
    # (receiver, emitter, epoch) of every TOA, (mobile, epoch) of every command
    toas: set[tuple[str, str, int]] = field(default_factory=set)
    commands: set[tuple[str, int]] = field(default_factory=set)

    def known(self) -> dict[str, set]:
        """Per kind, the identities of the messages on disk (RecorderCore's dedupe)."""
        return {messages.TOA: set(self.toas), messages.COMMAND: set(self.commands),
                messages.EMISSION: {(em.emitter, em.epoch) for _, em in self.truths},
                messages.ESTIMATE: {(e.epoch, e.sent) for e in self.estimates}}

    def replay_into(self, rs: RunSummary) -> None:
        for seg, em in self.truths:
            rs.on_truth(em, seg)
            rs.latest = max(rs.latest, em.epoch)
        for est in self.estimates:
            rs.on_estimate(est)
            rs.latest = max(rs.latest, est.epoch)

    def run_summary(self) -> RunSummary:
        info = self.info
        rs = RunSummary(info.get("run", ""), list(info.get("mobiles", [])),
                        float(info.get("capture_radius") or 0.0), info.get("epochs"),
                        info.get("dimension"))
        self.replay_into(rs)
        return rs


def _readable_copy(seg: Path, tmpdir: Path) -> Path:
    """The segment itself if Rerun reads it, else a repaired copy (the original is left
    alone: another process may still be writing it)."""
    try:
        for _ in files._chunks_one(seg):
            pass
        return seg
    except files.RecordingDamaged as exc:
        copy = tmpdir / seg.name
        proc = subprocess.run([files.rerun_executable(), "rrd", "optimize", str(seg), "-o",
                               str(copy)], capture_output=True, text=True, timeout=300,
                              stdin=subprocess.DEVNULL)
        if proc.returncode != 0 or not copy.exists():
            raise files.RecordingDamaged(
                f"{seg} cannot be read or repaired:\n{proc.stderr}") from exc
        return copy


def _note_rows(data: RecordingData, src: Path) -> None:
    """The TOAs (toa/<receiver>/<emitter>) and commands (world/mobile/<k>/command) of a
    segment, by epoch."""
    for entity, epochs in files.read_entities([src]).items():
        parts = entity.split("/")
        if parts[0] == "toa" and len(parts) == 5:
            receiver, emitter = "/".join(parts[1:3]), "/".join(parts[3:5])
            data.toas.update((receiver, emitter, j) for j in epochs)
        elif entity.startswith("world/mobile/") and entity.endswith("/command"):
            mobile = "/".join(parts[1:3])
            data.commands.update((mobile, j) for j in epochs)


def read_recording(path: files.Where) -> RecordingData:
    """Every segment of the recording at `path` (a segment, the first one, or the run
    directory), a damaged one read through a repaired copy."""
    from rerun.chunk import RrdReader

    segs = files.segments(path)
    data = RecordingData(paths=segs)
    tmp = Path(tempfile.mkdtemp(prefix="toatrack-read-"))
    try:
        for index, seg in enumerate(segs):
            src = _readable_copy(seg, tmp)
            state: SegmentState | None = None
            if not data.info:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    for chunk in RrdReader(str(src)).stream():
                        if chunk.is_static and chunk.entity_path.lstrip("/") == L.RUN_INFO:
                            blobs = chunk.to_record_batch().column(L.BLOB).to_pylist()[-1]
                            data.info = messages.unpack(blobs[-1])
            for _, _, _, blob in files.read_blobs([src], L.COUNTERS):
                state = SegmentState.from_dict(messages.unpack(blob))  # the last one counts
            for _, _, entity, blob in files.read_blobs([src], L.MESSAGES + "/"):
                try:
                    msg = messages.decode(entity.rsplit("/", 1)[1], blob)
                except messages.InvalidMessage:
                    data.unreadable += 1
                    continue
                if isinstance(msg, messages.Emission):
                    data.truths.append((index, msg))
                elif isinstance(msg, messages.EstimateMsg):
                    data.estimates.append(msg)
            _note_rows(data, src)
            if state is None:
                state = SegmentState(index=index, path=str(seg))
            state.index, state.path = index, str(seg)
            data.segments.append(state)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return data


def summarize_recording(path: files.Where, *, repaired: list | None = None
                        ) -> tuple[dict, RunSummary, dict]:
    """(summary, bookkeeping, run facts) from the recording alone; nothing is written."""
    data = read_recording(path)
    rs = data.run_summary()
    s = build_summary(rs, data.segments, data.info, rebuilt=True, repaired=repaired)
    if data.unreadable:
        s["recording"]["unreadable_rows"] = data.unreadable
    return s, rs, data.info


def rebuild(path: Path | str, *, write: bool = True, png: bool = True, repair: bool = True) -> dict:
    """Repair every segment of the recording at `path` (a run directory or an .rrd), rebuild
    summary.json from it and, with `write`, write summary.json and summary.png next to the
    first segment. Returns the summary; its `recording` block says what was repaired
    (`repaired`), whether the recording is complete and, if not, why (`reason`)."""
    segs = files.segments(path)
    if not segs:
        raise FileNotFoundError(f"no recording at {path}")
    repaired = files.repair(segs)["segments"] if repair else []
    s, rs, info = summarize_recording(segs, repaired=repaired)
    if write:
        run_dir = segs[0].parent
        write_summary(run_dir, s)
        if png:
            write_png(run_dir, rs, info)
    return s
