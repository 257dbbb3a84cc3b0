"""Fusion's epoch clock: where the run is now, from fusion's own clock and the scenario's
timing, never from the content of one message.

Epoch j is emitted at t0 + j dT / speed (the target's clock). Fusion does not know t0; it
learns it from a quorum of anchors: each anchor's samples give offsets (arrival - j x wall
interval) = t0 + that sample's delay; per anchor the smallest one seen (t0 is fixed for the
run, so samples late by a stall, a burst or a loaded host never move it), and over anchors
the median, defined once at least `quorum` anchors have reported. One anchor, whatever it
sends (a sample dated 30 epochs ahead says "t0 is 30 intervals earlier"), moves the median
by at most one rank. A restarted fusion seeds it from the samples the run's store kept
(their senders' stamps), until live samples come.

`epoch_at(now)` is then the epoch whose samples arrive now, and `ahead(j, now)` how many
epochs `j` is ahead of that (0 for a sample on time or late), with half an interval of
tolerance for an anchor faster than the median.
"""

from __future__ import annotations

import math
import statistics

TOLERANCE = 0.5  # wall intervals a sample may come before the clock's time of its epoch


class FusionClock:
    """The run's present epoch from a quorum of anchors (see the module docstring)."""

    def __init__(self, wall_interval: float, tolerance: float = TOLERANCE):
        if not wall_interval > 0:
            raise ValueError("the wall interval must be > 0")
        self.wall = float(wall_interval)
        self.tolerance = float(tolerance)
        self._best: dict[str, float] = {}  # per anchor: its smallest offset
        self._t0: float | None = None
        self._dirty = False
        self.quorum = 1  # anchors needed before the clock runs (the assembler sets it)

    def observe(self, anchor: str, epoch: int, when: float) -> None:
        """Anchor `anchor`'s sample of `epoch` arrived (or was stamped) at wall time `when`."""
        off = when - epoch * self.wall
        best = self._best.get(anchor)
        if best is None or off < best:
            self._best[anchor] = off
            self._dirty = True

    @property
    def anchors(self) -> int:
        """Anchors that have reported (the quorum is counted among them)."""
        return len(self._best)

    def t0(self) -> float | None:
        """The median over anchors of their smallest offset; None below the quorum."""
        if len(self._best) < max(1, self.quorum):
            return None
        if self._dirty or self._t0 is None:
            self._t0 = statistics.median(self._best.values())
            self._dirty = False
        return self._t0

    @property
    def running(self) -> bool:
        return self.t0() is not None

    def epoch_at(self, now: float) -> int | None:
        """The epoch whose samples arrive at `now` (None before the quorum)."""
        t0 = self.t0()
        if t0 is None:
            return None
        return math.floor((now - t0) / self.wall + self.tolerance)

    def ahead(self, epoch: int, now: float) -> int:
        """Epochs `epoch` is ahead of the clock at `now` (0: on time or late; 0 too before
        the quorum: nothing to compare with yet)."""
        e = self.epoch_at(now)
        return 0 if e is None else max(0, int(epoch) - e)

    def time_of(self, epoch: int) -> float | None:
        """The wall time the clock expects epoch's first samples (None before quorum)."""
        t0 = self.t0()
        return None if t0 is None else t0 + epoch * self.wall

    def status(self, now: float) -> dict:
        t0 = self.t0()
        return {"epoch": self.epoch_at(now), "anchors": len(self._best),
                "quorum": self.quorum, "t0": t0}
