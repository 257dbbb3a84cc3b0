"""What summary.json says: the run's bookkeeping (`RunSummary`, scored by scoring.py), each
recorder process's own segment state (`SegmentState`) and the `recording` block (segments,
stalls, drops, which epochs are missing from disk and why).

The live recorder and the rebuild from the file (rebuild.py) both call `build_summary`, so
a summary rebuilt after a kill has the live one's numbers.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ... import messages
from ...model import TARGET_ID
from ...scoring import RunScore, score_run, summarize_run

SUMMARY = "summary.json"
# how a segment ended: cleanly (the first two), or not (the run's tail is then missing
# from the recording unless a later segment has it)
CLEAN_STOPS = ("end-of-run", "stopped")
STORAGE_ERROR = "storage-error"  # a write error (a full disk, ...) ended the recorder


class RunSummary:
    """Accumulates what the recorder saw; `summary()` gives the launch metrics block."""

    def __init__(self, run: str, mobiles: list[str], capture_radius: float,
                 epochs: int | None = None, dimension: int | None = None) -> None:
        self.run = run
        self.mobiles = list(mobiles)
        self.capture_radius = float(capture_radius)
        self.epochs = epochs
        self.dimension = dimension
        self.truth: dict[str, dict[int, np.ndarray]] = {TARGET_ID: {}}
        self.truth.update({m: {} for m in self.mobiles})
        self.truth_segment: dict[int, int] = {}  # epoch -> segment its target truth is in
        self.estimates: dict[int, messages.EstimateMsg] = {}
        self.late = 0
        self.window = messages.EPOCH_WINDOW
        self.latest = -1  # the highest epoch accepted (of any message)

    def check_epoch(self, epoch: int) -> None:
        """Accept an epoch, or raise InvalidMessage("epoch-out-of-window") if it is too far
        ahead of the latest one seen: a spoofed epoch would otherwise stretch the summary's
        per-epoch loop (and the recording's timeline) to it."""
        err = messages.out_of_window(epoch, self.latest + 1, self.window)
        if err is not None:
            raise err
        if epoch > self.latest:
            self.latest = epoch

    def on_truth(self, em: messages.Emission, segment: int = 0) -> None:
        self.truth.setdefault(em.emitter, {})[em.epoch] = np.asarray(em.position, dtype=float)
        if em.emitter == TARGET_ID:
            self.truth_segment.setdefault(em.epoch, segment)

    def on_estimate(self, est: messages.EstimateMsg) -> None:
        self.estimates[est.epoch] = est

    def is_late(self, toa: messages.Toa) -> bool:
        late = toa.epoch in self.estimates
        self.late += late
        return late

    def truth_at(self, emitter: str, epoch: int) -> np.ndarray | None:
        return self.truth.get(emitter, {}).get(epoch)

    @property
    def last_epoch_seen(self) -> bool:
        """The target's truth of the run's last epoch is here: the run reached its end."""
        return self.epochs is not None and (self.epochs - 1) in self.truth.get(TARGET_ID, {})

    def inside(self, epoch: int) -> bool:
        return epoch >= 0 and (self.epochs is None or epoch < self.epochs)

    def score(self) -> RunScore:
        """The run on epochs 0..epochs-1 (scoring.py); an estimate of an epoch outside the
        run (a forged one, say) is left out and counted as `estimates_outside_run`."""
        dim = self.dimension
        if dim is None:
            dim = len(next(iter(self.estimates.values())).position) if self.estimates else 2
        return score_run(self.truth, {j: e.to_estimate() for j, e in self.estimates.items()},
                         self.mobiles, dim, self.epochs,
                         latency_s={j: e.latency_s for j, e in self.estimates.items()})

    def summary(self, counters: dict | None = None, extra: dict | None = None) -> dict:
        block = summarize_run(self.score(), self.capture_radius)
        # design.md §6 key order first, then the recorder's
        keys = ["target_rmse_m", "mobile_rmse_m", "capture_epoch", "final_range_m",
                "solve_ms_p50", "solve_ms_p95", "latency_ms_p50", "latency_ms_p99",
                "epochs_estimated"]
        out: dict[str, Any] = {k: block.pop(k) for k in keys}
        out["messages"] = {}
        out.update({"run": self.run, "epochs": self.epochs,
                    "epochs_truth": block.pop("epochs_truth"),
                    "status_counts": block.pop("status_counts")})
        out.update(block)
        out["estimates_outside_run"] = sum(not self.inside(j) for j in self.estimates)
        out["messages"] = _messages_block(counters or {}, extra or {})
        out.update(extra or {})
        return out


def _messages_block(counters: dict, extra: dict) -> dict:
    msgs = {}
    for kind, c in counters.items():
        msgs[kind] = {"received": c.get("received", 0), "late": c.get("late", 0),
                      "malformed": c.get("malformed", 0), "reasons": c.get("reasons", {})}
    fusion_late = extra.get("fusion", {}).get("late")
    if fusion_late is not None and messages.TOA in msgs:
        # fusion decides what is late (its deadline); the recorder's own view is kept
        msgs[messages.TOA]["late_at_recorder"] = msgs[messages.TOA]["late"]
        msgs[messages.TOA]["late"] = int(fusion_late)
    for kind in messages.KINDS:
        msgs.setdefault(kind, {"received": 0, "late": 0, "malformed": 0, "reasons": {}})
    return msgs


def merge_counters(snapshots: list[dict]) -> dict:
    """DropCounter snapshots of several recorder processes (segments) added up."""
    out: dict[str, dict] = {}
    for snap in snapshots:
        for kind, c in (snap or {}).items():
            m = out.setdefault(kind, {"received": 0, "late": 0, "malformed": 0, "reasons": {}})
            for k in ("received", "late", "malformed"):
                m[k] += int(c.get(k, 0))
            for why, n in (c.get("reasons") or {}).items():
                m["reasons"][why] = m["reasons"].get(why, 0) + int(n)
    return {k: out[k] for k in sorted(out)}


def epoch_ranges(epochs: Iterable[int]) -> str:
    """[3, 4, 5, 9] -> "3-5,9"."""
    out: list[str] = []
    xs = sorted(set(int(e) for e in epochs))
    i = 0
    while i < len(xs):
        j = i
        while j + 1 < len(xs) and xs[j + 1] == xs[j] + 1:
            j += 1
        out.append(str(xs[i]) if i == j else f"{xs[i]}-{xs[j]}")
        i = j + 1
    return ",".join(out)


# --------------------------------------------------------------------------- segments


@dataclass
class SegmentState:
    """What one recorder process knows about its own segment of the recording; logged at
    recorder/counters every poll and at the end, so a rebuilt summary has it too."""

    index: int
    path: str
    start_epoch: int = -1  # the target's epoch when this recorder started (-1: before it)
    started: float = 0.0
    updated: float = 0.0  # wall time of the last checkpoint
    pid: int = 0
    counters: dict = field(default_factory=dict)  # this process's DropCounter snapshot
    fusion: dict = field(default_factory=dict)  # fusion's health, last poll
    target_epoch: int = -1  # the target's latest emitted epoch, last poll
    target_done: bool = False
    run_epochs: int | None = None  # the run's length, as the target says (its health)
    # {after_epoch, resume_epoch, until_epoch (the last at risk), seconds}
    stalls: list[dict] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # inbox full, per kind
    dropped_epochs: dict[str, list[int]] = field(default_factory=dict)  # truth and estimate
    rate_limited: dict[str, int] = field(default_factory=dict)  # per key, over its rate
    recovered: int = 0  # samples of epochs before it started: from the publishers' caches
    duplicates: dict[str, int] = field(default_factory=dict)  # per kind: an earlier
    # segment had them (a restart's history); counted received, then taken out
    # {"reason": ..., and for a storage error "error", "detail", "epoch"}; None: it did
    # not stop cleanly (killed)
    stop: dict | None = None

    @classmethod
    def from_dict(cls, d: dict) -> SegmentState:
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})


def _segment_bounds(rs: RunSummary) -> tuple[dict[int, int], dict[int, int]]:
    """Per segment, the first and the last epoch of target truth it holds."""
    firsts: dict[int, int] = {}
    lasts: dict[int, int] = {}
    for j2, k in rs.truth_segment.items():
        firsts[k] = min(firsts.get(k, j2), j2)
        lasts[k] = max(lasts.get(k, j2), j2)
    return firsts, lasts


def _stalled(j: int, segs: list[SegmentState]) -> bool:
    for st in segs:
        for stall in st.stalls:
            until, resume = stall.get("until_epoch"), stall.get("resume_epoch")
            if stall["after_epoch"] < j and (
                    j <= until if until is not None else resume is None or j < resume):
                return True
    return False


def _reason_of(j: int, rs: RunSummary, segs: list[SegmentState],
               bounds: tuple[dict[int, int], dict[int, int]]) -> str | None:
    """Why epoch j is not (wholly) on disk, when the recorder is the cause: its inbox was
    full, no recorder ran (between two segments, or before the first), it was stalled (and
    a lease after), a write error ended it, it was killed before writing it. None: not the
    recorder's doing."""
    for st in segs:
        if any(j in e for e in st.dropped_epochs.values()):
            return "inbox-full"
    firsts, lasts = bounds
    for k, st in enumerate(segs):
        first = firsts.get(k, max(st.start_epoch, 0) if st.start_epoch >= 0 else None)
        before = lasts.get(k - 1, -1) if k > 0 else -1
        if first is not None and before < j < first:
            return "recorder-down"  # between two recorder processes (or before the first)
    if _stalled(j, segs):
        return "recorder-stalled"
    last = segs[-1] if segs else None
    if last is not None and j > lasts.get(len(segs) - 1, -1):
        if last.stop is None:
            return "recorder-killed"  # the tail it had not written when it died
        if last.stop.get("reason") == STORAGE_ERROR:
            return STORAGE_ERROR  # the tail after a write error ended it
    return None


def run_length(rs: RunSummary, segs: list[SegmentState]) -> int | None:
    """The run's epoch count: the target's word (its health), else the bookkeeping's."""
    told = [st.run_epochs for st in segs if isinstance(st.run_epochs, int)]
    return told[-1] if told else rs.epochs


def _last_epoch(rs: RunSummary, segs: list[SegmentState], epochs: int | None) -> int:
    """The last epoch the summary accounts for: the run's end when the target reached it,
    or when the last segment did not end cleanly (killed, a write error: what came after is
    not on disk, and the run was meant to go on); else the last epoch the recorder heard of
    (the target's word, or any truth or estimate received, a dropped one too)."""
    target = rs.truth.get(TARGET_ID, {})
    last = max([st.target_epoch for st in segs] + [max(target, default=-1)]
               + [max(e, default=-1) for st in segs for e in st.dropped_epochs.values()])
    unclean = bool(segs) and (segs[-1].stop or {}).get("reason") not in CLEAN_STOPS
    if epochs is not None and (any(st.target_done for st in segs) or unclean
                               or (epochs - 1) in target):
        last = epochs - 1
    if epochs is not None:
        last = min(last, epochs - 1)
    return last


def _missing(rs: RunSummary, segs: list[SegmentState], last: int
             ) -> tuple[dict[str, list[int]], list[int]]:
    target = rs.truth.get(TARGET_ID, {})
    bounds = _segment_bounds(rs)
    by_reason: dict[str, list[int]] = {}
    without: list[int] = []
    for j in range(last + 1):
        has_truth, has_est = j in target, j in rs.estimates
        if has_truth and has_est:
            continue
        why = _reason_of(j, rs, segs, bounds)
        if not has_truth:
            by_reason.setdefault(why or "not-received", []).append(j)
        elif why is not None:
            by_reason.setdefault(why, []).append(j)
        else:
            without.append(j)
    return by_reason, without


def _sum_per_key(dicts: Iterable[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, n in d.items():
            out[k] = out.get(k, 0) + int(n)
    return dict(sorted(out.items()))


def recording_block(rs: RunSummary, segs: list[SegmentState], *, rebuilt: bool = False,
                    repaired: list | None = None) -> dict:
    """summary.json's `recording`: the segments, how the last one ended, and which epochs
    are missing from disk and why (inbox-full, recorder-down, recorder-stalled,
    recorder-killed, storage-error, not-received). An epoch is missing when its target
    truth is not on disk, or its estimate is not while the recorder was the cause; an epoch
    whose truth is on disk without an estimate otherwise is listed under `without_estimate`
    (fusion may not have published one: its own count is fusion.estimated)."""
    last = _last_epoch(rs, segs, run_length(rs, segs))
    by_reason, without = _missing(rs, segs, last)
    missing = sum(len(v) for v in by_reason.values())
    damaged = [r for r in (repaired or []) if r.get("error")]
    reason = None
    if missing:
        parts = "; ".join(f"{epoch_ranges(js)} {why}" for why, js in sorted(by_reason.items()))
        reason = f"{missing} of {last + 1} epochs missing from the recording ({parts})"
    elif damaged:
        reason = f"{len(damaged)} segment(s) could not be repaired"
    stop = segs[-1].stop if segs else None
    out = {
        "segments": [Path(st.path).name for st in segs],
        "restarts": max(0, len(segs) - 1),
        "stop": (stop or {}).get("reason", "killed"),
        "epochs_expected": last + 1,
        "epochs_missing": missing,
        "missing": {why: epoch_ranges(js) for why, js in sorted(by_reason.items())},
        "without_estimate": epoch_ranges(without),
        "dropped": _sum_per_key(st.dropped for st in segs),
        "rate_limited": _sum_per_key(st.rate_limited for st in segs),
        "recovered": sum(int(st.recovered) for st in segs),
        "duplicates": sum(sum(st.duplicates.values()) for st in segs),
        "stalls": [s for st in segs for s in st.stalls],
        "complete": not missing and not damaged,
        "reason": reason,
        "rebuilt": bool(rebuilt),
        "repaired": list(repaired or []),
    }
    if stop and stop.get("reason") == STORAGE_ERROR:
        out["storage_error"] = {k: v for k, v in stop.items() if k != "reason"}
    return out


def build_summary(rs: RunSummary, segs: list[SegmentState], info: dict, *,
                  rebuilt: bool = False, repaired: list | None = None) -> dict:
    """summary.json from the bookkeeping and the segments' states: the one function both
    the live recorder and the rebuild from the file call."""
    fusion = next((st.fusion for st in reversed(segs) if st.fusion), {})
    told = run_length(rs, segs)
    if told is not None and told != rs.epochs:
        rs.epochs = told  # the target's run length wins over the recorder's default
    extra = {"fusion": fusion, "scenario": info.get("scenario"),
             "rrd": segs[0].path if segs else None,
             "rrd_segments": [st.path for st in segs]}
    counters = merge_counters([st.counters for st in segs])
    for st in segs:  # what a restarted recorder took in twice counts once
        for kind, n in st.duplicates.items():
            if kind in counters:
                counters[kind]["received"] = max(0, counters[kind]["received"] - int(n))
    s = rs.summary(counters, extra)
    s["recording"] = recording_block(rs, segs, rebuilt=rebuilt, repaired=repaired)
    return s


def write_summary(run_dir: Path, summary: dict) -> Path:
    """summary.json, atomically (a reader never sees half a file); on a write error the
    temporary file is removed (no empty summary.json.tmp is left) and the error raised."""
    tmp = run_dir / (SUMMARY + ".tmp")
    try:
        tmp.write_text(json.dumps(summary, indent=2, default=float))
        tmp.replace(run_dir / SUMMARY)
    except OSError:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    return run_dir / SUMMARY


def write_png(run_dir: Path, rs: RunSummary, info: dict,
              log: logging.Logger | None = None) -> Path | None:
    """summary.png (plots.run_figure; matplotlib is imported here, at the end only). A
    failure is logged in one line, never raised: the picture must not cost the run its
    summary."""
    path = run_dir / "summary.png"
    try:
        from ...plots import run_figure

        run_figure(path, rs.score(), info.get("anchors", {}), rs.capture_radius,
                   title=f"{info.get('scenario', '')} run {rs.run}")
        return path
    except OSError as exc:
        if log is not None:
            log.warning("summary.png not written: %s", os.strerror(exc.errno or 0)
                        if exc.errno else exc)
        try:
            path.unlink(missing_ok=True)  # never a half-written picture
        except OSError:
            pass
        return None
    except Exception:
        if log is not None:
            log.exception("summary.png could not be written")
        return None
