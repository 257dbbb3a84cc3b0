"""`RecorderCore`: what the recorder does, without Zenoh.

`offer` (Zenoh callback threads) queues a message into a bounded inbox (counted when
full); `drain`/`handle` (one thread) log it to the recording and the bookkeeping; `finish`
writes summary.json, closes the recording and draws summary.png.

Two steps make it: the constructor is cheap (no Rerun: the recorder goes ready with it and
its inbox already takes messages), `open()` then imports Rerun, reads the earlier segments
back after a restart and opens this one. A restarted recorder never overwrites: it
continues the recording in its next segment (files.next_segment) and takes the earlier
segments' data back first, so its summary covers the whole run (restart.py: what it
needs of its predecessors).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ... import messages
from ...model import TARGET_ID
from . import restart
from .limits import KeyRates
from .storage import RESERVE_BYTES, StorageError, StorageGuard, from_os_error
from .summary import (
    STORAGE_ERROR,
    RunSummary,
    SegmentState,
    build_summary,
    write_png,
    write_summary,
)

if TYPE_CHECKING:
    from ...recording import RunRecording

# a main loop that did not come round for this long was stalled (the poll and the queue
# wait take at most ~0.6 s together)
STALL_S = 2.0
INBOX_SIZE = 50_000  # messages queued between the Zenoh callbacks and the main thread
Item = tuple[str, Any, float]  # ("msg", Message, t) or ("alive", (key, up), t)


class RecorderCore:
    """See the module doc. `open_now=False`: the caller calls `open()` (after going
    ready); until then messages only queue."""

    def __init__(self, run: str, run_dir: Path | str, *, dimension: int, mobiles: list[str],
                 capture_radius: float, epochs: int | None, anchors: dict,
                 counters: messages.DropCounter, scenario: str = "", inbox: int = INBOX_SIZE,
                 log: logging.Logger | None = None, recording: dict | None = None,
                 epoch_wall_s: float = 0.0, lease_s: float = 3.0,
                 reserve: int = RESERVE_BYTES, open_now: bool = True) -> None:
        from ...recording.files import next_segment

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.epoch_wall_s = float(epoch_wall_s)  # an epoch's wall time (interval / speed)
        self.lease_s = float(lease_s)
        self.counters = counters
        self.log = log
        self.info = {"run": run, "scenario": scenario, "epochs": epochs,
                     "dimension": dimension, "mobiles": list(mobiles),
                     "capture_radius": float(capture_radius),
                     "anchors": {a: [float(v) for v in np.asarray(p).ravel()]
                                 for a, p in anchors.items()}}
        self._anchors = anchors
        self._dimension = int(dimension)
        self._capture_radius = float(capture_radius)
        self._recording_kw = dict(recording or {})
        self.summary = RunSummary(run, mobiles, capture_radius, epochs, dimension)
        self.first = self.run_dir / f"{run}.rrd"
        path, index = next_segment(self.first)
        self.previous: list[SegmentState] = []
        self.repaired: list[dict] = []
        self.state = SegmentState(index=index, path=str(path), started=time.time(),
                                  pid=os.getpid())
        self.storage = StorageGuard(self.run_dir, reserve=reserve)
        self.rec: RunRecording | None = None
        self.inbox: queue.Queue[Item] = queue.Queue(maxsize=int(inbox))
        self._drop_lock = threading.Lock()
        self.stopping: set[str] = set()  # services that announced a planned stop
        self.stopping_all = False  # the recorder itself was asked to stop
        self._stalled_after: int | None = None  # a stall waits for the next truth epoch
        self._last_loop: float | None = None
        self._latest_at_tick = -1
        self.finished: dict | None = None
        self.unwritten: list[str] = []  # files `finish` could not write, with why
        self.write_error: StorageError | None = None  # the error that left one unwritten
        self.rates: KeyRates | None = None  # the callbacks' per-key rate limits
        self.known: dict[str, set] = {}  # per kind, what earlier segments hold (a restart)
        if open_now:
            self.open()

    def open(self) -> None:
        """The heavy part: Rerun, the earlier segments back (a restart), the reserve set
        aside, this segment's file. StorageError when the directory cannot be written."""
        from ...recording import RunRecording
        from .rebuild import read_recording

        if self.rec is not None:
            return
        if self.state.index > 0:  # a restart: the earlier segments' data back
            earlier = read_recording(self.first)
            self.previous = earlier.segments[:self.state.index]
            earlier.replay_into(self.summary)
            self.known = earlier.known()  # what the publishers' caches will send again
            self.repaired = self._repair_earlier()
        self.storage.start()
        run = str(self.info["run"])
        try:
            self.rec = RunRecording(run, self.state.path, dimension=self._dimension,
                                    capture_radius=self._capture_radius,
                                    mobiles=len(self.summary.mobiles), info=self.info,
                                    **self._recording_kw)
        except OSError as exc:
            self.storage.release()
            raise from_os_error(exc, self.state.path, "opening the recording") from None
        self.rec.log_anchors(self._anchors)

    def _repair_earlier(self) -> list[dict]:
        return restart.repair_earlier(self.previous)

    def history_age(self, margin_s: float = 3.0) -> float | None:
        """How far back a restarted recorder asks the publishers' caches (restart.py)."""
        return restart.history_age(self.first, self.state.index, margin_s)

    @property
    def looping(self) -> bool:
        """Whether the main loop has come round once (the recording open, stalls watched)."""
        return self._last_loop is not None

    @property
    def recording(self) -> RunRecording:
        if self.rec is None:
            raise RuntimeError("RecorderCore.open() first")
        return self.rec

    @property
    def segments(self) -> list[SegmentState]:
        return [*self.previous, self.state]

    def start(self, run_epoch: int) -> None:
        """The recorder is up: the run's epoch now (the target's, -1 before it emits or
        when it did not answer: a restart then takes the earlier segments' last epoch)."""
        if run_epoch < 0 and self.state.index > 0:
            run_epoch = self.summary.latest
        self.state.start_epoch = int(run_epoch)
        self.summary.latest = max(self.summary.latest, int(run_epoch))
        if self.state.index > 0:
            self.recording.log_event(f"recorder restarted (segment {self.state.index}) at "
                                     f"epoch {run_epoch}", level="WARN",
                                     epoch=max(0, run_epoch))
        self.checkpoint()

    # ------------------------------------------------------------ inbox (callback threads)

    def offer(self, msg: messages.Message, now: float | None = None) -> bool:
        """Queue one message; False (and counted, with its epoch for truth and estimates)
        when the inbox is full. Raises InvalidMessage for an epoch out of the window."""
        self.summary.check_epoch(msg.epoch)
        try:
            self.inbox.put_nowait(("msg", msg, time.time() if now is None else now))
            return True
        except queue.Full:
            self._dropped(msg.kind, msg.epoch)
            return False

    def offer_liveliness(self, key: str, up: bool, now: float | None = None) -> bool:
        try:
            self.inbox.put_nowait(("alive", (key, up), time.time() if now is None else now))
            return True
        except queue.Full:
            self._dropped("health", -1)
            return False

    def dropped_undecoded(self, key: str) -> None:
        """A sample that did not fit the decode queue (limits.Handoff): an inbox drop."""
        self._dropped(messages.kind_of_key(key), -1)

    def _dropped(self, kind: str, epoch: int) -> None:
        with self._drop_lock:
            st = self.state
            first = not st.dropped
            st.dropped[kind] = st.dropped.get(kind, 0) + 1
            if kind in (messages.EMISSION, messages.ESTIMATE):
                st.dropped_epochs.setdefault(kind, []).append(int(epoch))
        if first and self.log is not None:
            self.log.warning("recorder inbox full (%d): dropping messages, counted in "
                             "summary.json recording.dropped", self.inbox.maxsize)

    def drain(self, timeout: float = 0.0, budget_s: float | None = None) -> int:
        """Handle what is queued (waiting up to `timeout` for the first item), for at most
        `budget_s` seconds (None: until it is empty; the main loop bounds it, so that a
        burst, a restart's history say, does not keep it from its health polls); the
        count."""
        n = 0
        end = None if budget_s is None else time.monotonic() + budget_s
        try:
            item = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            while True:
                self.handle_item(item)
                n += 1
                if end is not None and not n % 64 and time.monotonic() > end:
                    break
                item = self.inbox.get_nowait()
        except queue.Empty:
            pass
        return n

    # ------------------------------------------------------------ handling (one thread)

    def handle_item(self, item: Item) -> None:
        """One queued item; an exception (from the recording, say) is counted as a dropped
        message ("record-error", logged once per kind) and the recorder goes on."""
        what, obj, now = item
        try:
            if what == "alive":
                self.on_liveliness(obj[0], obj[1], now)
            else:
                self.handle(obj, now)
        except Exception as exc:
            kind, key = ("health", obj[0]) if what == "alive" else (obj.kind, "")
            self.counters.error(kind, "record-error", exc, key)

    def _identity(self, msg: messages.Message) -> tuple | None:
        return restart.message_identity(msg)

    def _seen_before(self, msg: messages.Message) -> bool:
        """An earlier segment holds this message (a restart's history sends it again)."""
        known = self.known.get(msg.kind)
        return known is not None and self._identity(msg) in known

    def handle(self, msg: messages.Message, now: float | None = None) -> None:
        """One message into the bookkeeping and the recording; one an earlier segment
        holds is counted as a duplicate and left out."""
        rec, rs = self.recording, self.summary
        if self.known and self._seen_before(msg):
            d = self.state.duplicates
            d[msg.kind] = d.get(msg.kind, 0) + 1
            return
        if msg.epoch < self.state.start_epoch:
            self.state.recovered += 1  # from before it started: a publisher's cache
        if msg.epoch > rs.latest:
            rs.latest = msg.epoch
        if isinstance(msg, messages.Emission):
            rs.on_truth(msg, self.state.index)
            rec.log_truth(msg.epoch, msg.emitter, msg.position, msg.velocity,
                          wall_time=msg.sent, message=msg)
            if self._stalled_after is not None and msg.emitter == TARGET_ID \
                    and msg.epoch > self._stalled_after:
                self.state.stalls[-1]["resume_epoch"] = int(msg.epoch)
                self._stalled_after = None
        elif isinstance(msg, messages.Toa):
            # one from a cache's history is not late: it was on time when it was sent
            late = msg.epoch >= self.state.start_epoch and rs.is_late(msg)
            if late:
                self.counters.count_late(messages.TOA)
            rec.log_toa(msg.epoch, msg.receiver, msg.emitter, msg.toa, late=late,
                        wall_time=msg.sent)
        elif isinstance(msg, messages.EstimateMsg):
            rs.on_estimate(msg)
            rec.log_estimate(msg.epoch, msg.to_estimate(), latency_s=msg.latency_s,
                             wall_time=msg.sent, message=msg)
        elif isinstance(msg, messages.CommandMsg):
            rec.log_command(msg.epoch, msg.to_command(), wall_time=msg.sent)

    def planned(self, who: str) -> bool:
        """A service leaving now is a planned stop, not a loss: it announced "stopping", or
        the run is over (the target emitted every epoch), or the recorder is stopping."""
        # services announce it (transport.Service.announce_stopping): a
        # "<health key>/stopping" token before their health token goes, and state
        # "stopping" in their health reply; on_liveliness and note_health read both
        return who in self.stopping or self.stopping_all or self.run_over

    @property
    def run_over(self) -> bool:
        """The target emitted every epoch (its health said "done", or the last epoch's
        truth arrived)."""
        return self.summary.last_epoch_seen or any(st.target_done for st in self.segments)

    def on_liveliness(self, key: str, up: bool, now: float | None = None) -> None:
        try:
            pk = messages.parse_key(key)
        except messages.InvalidMessage:
            leaving = messages.announced_stop(key)
            if leaving is not None and up:
                self.stopping.add(leaving)
            return
        who = f"{pk.service}/{pk.ident}"
        if up:
            self.stopping.discard(who)
            self.recording.log_event(f"{who} joined", level="INFO", wall_time=now)
        elif self.planned(who):
            self.recording.log_event(f"{who} left (planned stop)", level="INFO",
                                     wall_time=now)
        else:
            self.recording.log_event(f"{who} lost", level="WARN", wall_time=now)

    def note_health(self, replies: dict[str, dict]) -> None:
        """Health replies of the run's services: fusion's status, the target's epoch, run
        length and whether it is done, and any service's announced stop."""
        for who, st in replies.items():
            if not isinstance(st, dict):
                continue
            if st.get("state") == "stopping":
                self.stopping.add(who)
            if who.startswith("fusion/"):
                self.state.fusion = {k: st.get(k) for k in
                                     ("late", "late_by_receiver", "estimated", "degraded",
                                      "predicted", "anchors", "messages", "deadline_ms",
                                      "estimator")}
            elif who.startswith("target/"):
                self._note_target(st)

    def _note_target(self, st: dict) -> None:
        e = st.get("epoch")
        if isinstance(e, int) and _epoch_like(e):
            self.state.target_epoch = max(self.state.target_epoch, e)
        n = st.get("epochs")
        if isinstance(n, int) and _epoch_like(n) and n > 0 and n != self.state.run_epochs:
            # the target is the run's clock: its epoch count is the run's length (a
            # recorder started by hand needs no --epochs)
            if self.log is not None and self.summary.epochs not in (None, n):
                self.log.info("the target runs %d epochs (not %s): summarising %d", n,
                              self.summary.epochs, n)
            self.state.run_epochs = n
            self.summary.epochs = n
        if st.get("state") == "done":
            self.state.target_done = True

    def note_malformed(self, seen: dict[str, int]) -> None:
        """An events line for the malformed messages counted since the last call."""
        for kind, c in self.counters.snapshot().items():
            n = c["malformed"] - seen.get(kind, 0)
            if n > 0:
                seen[kind] = c["malformed"]
                self.recording.log_event(f"{n} malformed {kind} message(s) dropped: "
                                         f"{c['reasons']}", level="WARN")

    def loop_tick(self, now_monotonic: float | None = None) -> float | None:
        """Once per main-loop round: the storage check (raises StorageError), and a round
        that came later than STALL_S after the last one is a stall (the process was
        stopped, or starved): logged and remembered with the epoch it came after. Returns
        the stall's length, if any."""
        now = time.monotonic() if now_monotonic is None else now_monotonic
        last, self._last_loop = self._last_loop, now
        # the epoch reached at the last round: after a stall the callback threads may have
        # queued (and seen) later epochs before this thread runs again
        after, self._latest_at_tick = self._latest_at_tick, self.summary.latest
        rec = self.recording
        rec.tick()
        fault = self.storage.check(self.state.path, rec.rows_sent, rec.chunks_sent)
        if fault is not None:
            raise fault
        if last is None or now - last < STALL_S:
            return None
        gap = now - last
        # at risk: the epochs sent while it was stopped and while the links the peers
        # dropped (after a lease) come back, a lease later; the socket buffers may still
        # deliver the first of them (so the first truth after the stall says little)
        until = (int(after) + int(math.ceil((gap + self.lease_s) / self.epoch_wall_s)) + 1
                 if self.epoch_wall_s > 0 else None)
        self.state.stalls.append({"after_epoch": int(after), "resume_epoch": None,
                                  "until_epoch": until, "seconds": round(gap, 3)})
        self._stalled_after = int(after)
        rec.log_event(f"recorder stalled {gap:.1f} s after epoch {after}: epochs sent "
                      "meanwhile may be lost", level="WARN", epoch=max(0, after))
        if self.log is not None:
            self.log.warning("stalled %.1f s after epoch %d", gap, after)
        self.checkpoint()
        rec.flush(timeout_s=2.0)  # on disk now: a kill next must not lose the stall
        return gap

    def checkpoint(self) -> None:
        """This segment's state into the recording (recorder/counters)."""
        from ...recording import layout

        with self._drop_lock:  # the callback threads count drops into it
            self.state.counters = self.counters.snapshot()
            self.state.rate_limited = self.rates.snapshot() if self.rates else {}
            self.state.updated = time.time()
            state = asdict(self.state)
        self.recording.log_blob(layout.COUNTERS, max(0, self.summary.latest), state)

    def build(self, *, rebuilt: bool = False) -> dict:
        return build_summary(self.summary, self.segments, self.info, rebuilt=rebuilt,
                             repaired=self.repaired)

    @property
    def last_recorded_epoch(self) -> int:
        """The last epoch of target truth this segment holds (-1: none)."""
        mine = [j for j, k in self.summary.truth_segment.items() if k == self.state.index]
        return max(mine, default=-1)

    def finish(self, reason: str = "end-of-run", png: bool = True, compact_s: float = 5.0,
               fault: StorageError | None = None) -> dict:
        """The end: the state and stop into the recording, summary.json, the recording
        closed (complete), compacted (`rerun rrd optimize`, at most compact_s; 0: not),
        then summary.png. After a storage fault (`fault`) the reserve is given back, the
        recording closed first (its footer), then summary.json; no compaction, no picture.
        A file that cannot be written is named in `unwritten`. Idempotent."""
        if self.finished is not None:
            return self.finished
        if self.rec is None:  # never opened (a storage fault at start)
            self.finished = {}
            return self.finished
        if fault is not None:
            return self._finish_after_fault(fault)
        self.state.stop = {"reason": reason}
        self.checkpoint()
        s = self.build()
        try:
            write_summary(self.run_dir, s)
        except OSError as exc:  # the disk filled between two checks: the reserve helps
            self.storage.release()
            self.rec.close(stop=self.state.stop)
            self._write_summary_named(s, exc)
            self.finished = s
            return s
        self.rec.close(stop=self.state.stop)
        self.storage.release()
        if compact_s > 0:
            self._compact(compact_s)
        if png:
            write_png(self.run_dir, self.summary, self.info, self.log)
        self.finished = s
        return s

    def _finish_after_fault(self, fault: StorageError) -> dict:
        self.storage.release()  # room for the footer, summary.json and launch.json
        self.state.stop = {"reason": STORAGE_ERROR,
                           **fault.as_dict(max(0, self.last_recorded_epoch + 1))}
        self.checkpoint()
        s = self.build()
        self.recording.close(stop=self.state.stop)
        try:
            write_summary(self.run_dir, s)
        except OSError as exc:
            self._write_summary_named(s, exc)
        self.finished = s
        return s

    def _write_summary_named(self, s: dict, first: OSError) -> None:
        """A second try at summary.json (after the reserve went back); if that fails too,
        its absence is named (never an empty or half file)."""
        try:
            write_summary(self.run_dir, s)
        except OSError as exc:
            err = from_os_error(exc, self.run_dir / "summary.json")
            self.unwritten.append(f"summary.json ({err.name})")
            self.write_error = self.write_error or err
            if self.log is not None:
                self.log.warning("summary.json not written: %s", err.line())

    def _compact(self, compact_s: float) -> None:
        from ...recording import optimize

        try:  # many small live chunks -> few large ones; the original stays on failure
            before = Path(self.state.path).stat().st_size
            optimize(self.state.path, timeout_s=compact_s)
            if self.log is not None:
                self.log.info("recording compacted: %d -> %d bytes", before,
                              Path(self.state.path).stat().st_size)
        except Exception as exc:
            if self.log is not None:
                self.log.warning("recording not compacted: %s", str(exc).splitlines()[0][:200])


def _epoch_like(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x < messages.MAX_EPOCH


__all__ = ["INBOX_SIZE", "STALL_S", "RecorderCore", "StorageError"]
