"""Epoch assembly: the TOA samples of each epoch, closed when complete or at a deadline.

`EpochAssembler` holds the timing decisions, free of Zenoh so it can be tested on its own:
an epoch closes when every expected (receiver, emitter) pair has reported, or when its
deadline (from its first sample) has passed and the clock says its time has come; epochs
close in order; a sample for a closed epoch is late and counted; an epoch nobody reported
for is closed empty (the estimator then predicts) once a later one is due, so the tracker
advances one epoch at a time as in the offline simulator. Before closing an empty epoch it
asks, once per gap, for the samples the run's store kept (`want_backfill`): a fusion that
was stopped, restarted, or cut off from the router estimates those epochs from them.

With a clock (clock.py) no message moves "now": a sample more than HOLD_EPOCHS ahead of
the clock is dropped and counted ("ahead"), one a little ahead is held until its time,
and the first epoch is taken from the clock, not from whichever sample came first. A sample
more than `window` epochs ahead of the next expected one is refused ("out-of-window")
whatever the clock says.

A second input kind (asynchronous TDOA pairs, say) brings its own assembler with the same
`due` / `next_due` shape (`InputAssembler`) and its own batch type for the core.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ... import messages
from ...model import TARGET_ID, ToaSample, parse_entity
from .clock import FusionClock

HOLD_EPOCHS = 2  # a sample at most this far ahead of the clock is held, beyond: dropped
BACKLOG_EPOCHS = 2  # the first epoch is at most this far behind the clock


def sample_order(s: ToaSample) -> tuple:
    """The offline simulator's order (anchors by index, each hearing the target then the
    mobiles; then the mobiles' phi): the solvers see the same problem, not a permutation
    that arrival order made up."""
    rk, ri = parse_entity(s.receiver)
    ek, ei = parse_entity(s.emitter)
    return (rk != "anchor", ri, ek != "target", ei)


@dataclass
class _Pending:
    first: float  # wall time of the first sample (a stored one: its sender's stamp)
    samples: dict[tuple[str, str], ToaSample] = field(default_factory=dict)
    stored: int = 0  # how many came from the run's store


@dataclass
class ClosedEpoch:
    epoch: int
    samples: list[ToaSample]
    first_arrival: float | None  # None: nobody reported this epoch
    closed_at: float
    expected: set[str]  # receivers expected when it closed
    reason: str  # "complete" | "deadline" | "empty"
    expected_pairs: set[tuple[str, str]] = field(default_factory=set)  # (receiver, emitter)
    stored: int = 0  # samples taken from the run's store (a catch-up)

    @property
    def missing(self) -> list[str]:
        return sorted(self.expected - {s.receiver for s in self.samples})

    @property
    def missing_pairs(self) -> list[tuple[str, str]]:
        """Expected (receiver, emitter) pairs absent, in the solvers' order."""
        have = {(s.receiver, s.emitter) for s in self.samples}
        return sorted(self.expected_pairs - have,
                      key=lambda p: sample_order(ToaSample(p[0], p[1], 0.0, None)))


class InputAssembler(Protocol):
    """What the fusion node asks of an input (TOA epochs today)."""

    def due(self, now: float | None = None) -> list[ClosedEpoch]: ...

    def next_due(self) -> float | None: ...


class EpochAssembler:
    """Buffers samples per epoch; `due(now)` returns the epochs ready to estimate."""

    def __init__(self, deadline_s: float, mobiles: list[str], target: str = TARGET_ID,
                 anchors: list[str] | None = None, window: int = messages.EPOCH_WINDOW,
                 start_epoch: int = 0, clock: FusionClock | None = None,
                 backfill: bool = False):
        self.deadline = float(deadline_s)
        self.window = int(window)
        self.start_epoch = int(start_epoch)  # the window's reference before any sample
        self.mobiles = list(mobiles)
        self.target = target
        self.clock = clock
        self.anchors: set[str] = set(anchors or [])
        self.pending: dict[int, _Pending] = {}
        self.next_epoch: int | None = None  # the next epoch to close (None: not started)
        self.late = 0
        self.late_by_receiver: dict[str, int] = {}
        self.duplicates = 0
        self.out_of_window = 0
        self.ahead_held = 0  # samples a little ahead of the clock, held until their time
        self.ahead_dropped = 0  # samples too far ahead of the clock, dropped
        self.heard: set[str] = set()  # anchors that delivered at least one sample
        self.mobile_epochs: dict[str, int] = {}  # each mobile's newest epoch (its phi)
        self.positions: dict[str, np.ndarray] = {}  # the position each anchor first reported
        self.conflicts: dict[str, int] = {}  # samples refused: another position, same id
        self.backfill = backfill  # ask for the store's samples before closing a gap empty
        self.backfilled_to = -1  # the store was asked for every epoch up to this one
        self.want_backfill: int | None = None  # ask the store for epochs from this one
        self._sync_quorum()

    # ------------------------------------------------------------ who is expected

    def _sync_quorum(self) -> None:
        if self.clock is not None:
            self.clock.quorum = max(1, (len(self.anchors) + 1) // 2)

    def discover(self, anchor: str) -> bool:
        """An anchor became known (from a sample or its liveliness token); True if new."""
        if anchor in self.anchors:
            return False
        self.anchors.add(anchor)
        self._sync_quorum()
        return True

    def forget(self, anchor: str, planned: bool = False) -> bool:
        """Its liveliness token went. An anchor that announced a planned stop, or one that
        never delivered a sample (a phantom token), is no longer expected; a heard anchor
        lost without notice stays expected, so the epochs it misses say so (degraded, listed
        missing) until it is back. True if it was forgotten."""
        if anchor in self.anchors and (planned or anchor not in self.heard):
            self.anchors.discard(anchor)
            self._sync_quorum()
            return True
        return False

    def position_conflict(self, sample: ToaSample) -> bool:
        """True if `sample` claims a known anchor id from another position (two anchors
        configured with one id, or a forger): refused, the first position stays."""
        pos = sample.receiver_position
        if pos is None or not sample.receiver.startswith("anchor/"):
            return False
        pos = np.asarray(pos, dtype=float)
        first = self.positions.setdefault(sample.receiver, pos)
        if first.shape == pos.shape and np.allclose(first, pos, rtol=0.0, atol=1e-6):
            return False
        self.conflicts[sample.receiver] = self.conflicts.get(sample.receiver, 0) + 1
        return True

    def expected_receivers(self) -> set[str]:
        return set(self.anchors) | set(self.mobiles)

    def expected_pairs(self) -> set[tuple[str, str]]:
        emitters = [self.target, *self.mobiles]
        pairs = {(a, e) for a in self.anchors for e in emitters}
        pairs |= {(m, self.target) for m in self.mobiles}
        return pairs

    def expected_epoch(self) -> int:
        """The next epoch to close (the window's reference)."""
        if self.next_epoch is not None:
            return self.next_epoch
        e = None if self.clock is None else self.clock.epoch_at(time.time())
        return self.start_epoch if e is None else max(self.start_epoch, e - BACKLOG_EPOCHS)

    # ------------------------------------------------------------ samples in

    def add(self, epoch: int, sample: ToaSample, now: float | None = None,
            stamp: float | None = None) -> str:
        """Take one sample: "accepted", "late" (its epoch already closed), "duplicate",
        "out-of-window" (too far ahead: dropped, and its anchor not discovered), "ahead"
        (too far ahead of the clock: dropped) or "conflict" (a known anchor id from another
        position: refused). `stamp`: a sample from the run's store, stamped then by its
        sender (it times the clock and its epoch instead of the arrival; a duplicate or
        late one is ignored, not counted)."""
        now = time.time() if now is None else now
        if epoch > self.expected_epoch() + self.window:
            self.out_of_window += 1
            return "out-of-window"
        ahead = 0 if self.clock is None else self.clock.ahead(epoch, now)
        if ahead > HOLD_EPOCHS:
            self.ahead_dropped += 1
            return "ahead"
        if self.position_conflict(sample):
            return "conflict"
        anchor = sample.receiver.startswith("anchor/")
        if anchor:
            self.discover(sample.receiver)
            self.heard.add(sample.receiver)
        if self.next_epoch is None and self.clock is None:
            self.next_epoch = epoch  # no clock: the first sample starts the epochs
        if self.next_epoch is not None and epoch < self.next_epoch:
            if stamp is not None:
                return "late"
            self.late += 1
            self.late_by_receiver[sample.receiver] = self.late_by_receiver.get(
                sample.receiver, 0) + 1
            return "late"
        when = now if stamp is None else min(stamp, now)
        p = self.pending.setdefault(epoch, _Pending(first=when))
        key = (sample.receiver, sample.emitter)
        if key in p.samples:
            if stamp is None:
                self.duplicates += 1
            return "duplicate"
        p.samples[key] = sample
        p.first = min(p.first, when)
        if stamp is not None:
            p.stored += 1
        if ahead:
            self.ahead_held += 1
        if anchor and self.clock is not None:
            self.clock.observe(sample.receiver, epoch, when)
        elif not anchor and stamp is None:
            self.mobile_epochs[sample.receiver] = max(epoch, self.mobile_epochs.get(
                sample.receiver, -1))
        return "accepted"

    def complete_now(self, epoch: int) -> bool:
        """complete(), cheap while the epoch is short of samples (called per sample)."""
        p = self.pending.get(epoch)
        n = len(self.anchors) * (1 + len(self.mobiles)) + len(self.mobiles)
        return p is not None and len(p.samples) >= n and self.complete(epoch)

    def complete(self, epoch: int) -> bool:
        p = self.pending.get(epoch)
        return p is not None and self.expected_pairs() <= set(p.samples)

    # ------------------------------------------------------------ epochs out

    def _deadline_at(self, epoch: int, p: _Pending) -> float:
        """When `epoch` closes short of samples: its deadline after its first sample, or
        after the time the clock gives it if that is later (a sample early, or ahead of
        its time, does not start the deadline; before the clock runs, none passes)."""
        start = p.first
        if self.clock is not None:
            t = self.clock.time_of(epoch)
            start = float("inf") if t is None else max(start, t)
        return start + self.deadline

    def _ready(self, epoch: int, now: float) -> str | None:
        p = self.pending.get(epoch)
        if p is None:
            return None
        if self.complete(epoch):
            return "complete"
        if now >= self._deadline_at(epoch, p):
            return "deadline"
        return None

    def next_due(self) -> float | None:
        """Wall time at which the oldest pending epoch hits its deadline (None: none
        pending, or none can before the clock runs)."""
        if not self.pending:
            return None
        t = min(self._deadline_at(j, p) for j, p in self.pending.items())
        return None if t == float("inf") else t

    def _start(self, now: float) -> None:
        """With a clock: the first epoch, once the clock runs, from the pending epochs but
        never more than BACKLOG_EPOCHS behind the clock (an old replayed sample must not
        make fusion close dozens of empty epochs); pending epochs too far ahead of the
        clock (taken before it ran) are dropped as ahead."""
        assert self.clock is not None
        e = self.clock.epoch_at(now)
        if e is None or not self.pending:
            return
        for j in [j for j in self.pending if j > e + HOLD_EPOCHS]:
            self.ahead_dropped += len(self.pending.pop(j).samples)
        if not self.pending:
            return
        self.next_epoch = max(self.start_epoch, min(self.pending), e - BACKLOG_EPOCHS)
        for j in [j for j in self.pending if j < self.next_epoch]:
            n = len(self.pending.pop(j).samples)
            self.late += n

    def due(self, now: float | None = None) -> list[ClosedEpoch]:
        now = time.time() if now is None else now
        if self.next_epoch is None and self.clock is not None:
            self._start(now)
        out: list[ClosedEpoch] = []
        while self.next_epoch is not None and self.pending and self.want_backfill is None:
            j = self.next_epoch
            reason = self._ready(j, now)
            if reason is None and j not in self.pending:
                later = min(self.pending)
                if self._ready(later, now) is None:
                    break
                if self.backfill and j > self.backfilled_to:  # a gap: ask the store, once
                    self.want_backfill = j
                    break
                reason = "empty"
            if reason is None:
                break
            p = self.pending.pop(j, None)
            samples = sorted(p.samples.values(), key=sample_order) if p else []
            out.append(ClosedEpoch(epoch=j, samples=samples,
                                   first_arrival=p.first if p else None, closed_at=now,
                                   expected=self.expected_receivers(), reason=reason,
                                   expected_pairs=self.expected_pairs(),
                                   stored=p.stored if p else 0))
            self.next_epoch = j + 1
        return out

    def backfilled(self, upto: int) -> None:
        """The store was asked (and what it had added): epochs up to `upto` close empty
        from now on without asking again."""
        self.backfilled_to = max(self.backfilled_to, int(upto))
        self.want_backfill = None

    def status(self, now: float) -> dict:
        """The counters fusion's health reply shows."""
        clock = {} if self.clock is None else self.clock.status(now)
        clock["ahead"] = {"held": self.ahead_held, "dropped": self.ahead_dropped}
        return {"anchors": sorted(self.anchors | self.heard), "late": self.late,
                "late_by_receiver": dict(self.late_by_receiver),
                "pending": sorted(self.pending), "out_of_window": self.out_of_window,
                "duplicate_ids": dict(self.conflicts), "clock": clock}
