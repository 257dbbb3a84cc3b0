"""The distributed path of a recorded flight, without Zenoh: what `toatrack replay` sends
and what fusion does with it, as pure cores (the services wrap them).

* `replay_messages(flight, run, start)`: the flight's pairs from `start` on as TdoaPair
  messages with their send times (log time / speed from the first one), and the truth as
  Emission messages on their own key;
* `PairFusionCore`: takes decoded pairs in arrival order, acquires from the first
  `acquire_window` s of them (anchors discovered from the messages: their surveyed
  positions ride on every pair), then tracks in batches on the same log-time grid as
  `tdoa_pairs.run_flight`, so a replay whose pairs all arrive in order gives exactly the
  offline `toatrack track` of the same start (tests/test_pair_fusion.py). A pair out of
  order, of an unknown anchor, or malformed is counted, never raised.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from . import messages
from .estimators.pair_trackers import make_tracker
from .estimators.tdoa_pairs import BATCH_S, PairTracker
from .flights import Flight, Pairs
from .pair_messages import TdoaPair


def replay_messages(flight: Flight, run: str, start: float, speed: float = 1.0,
                    truth_rate: float = 50.0, sent0: float = 1.0
                    ) -> Iterator[tuple[float, str, messages.Emission | TdoaPair]]:
    """(send offset in s, kind, message) in send order: every pair at or after `start`
    and the truth at `truth_rate` Hz (kind "truth"), offsets (t - start) / speed."""
    p = flight.pairs
    i0 = int(np.searchsorted(p.t, start))
    an = flight.anchors.tolist()
    out: list[tuple[float, int, str, messages.Emission | TdoaPair]] = []
    for i in range(i0, len(p)):
        off = (float(p.t[i]) - start) / speed
        a, b = int(p.a[i]), int(p.b[i])
        out.append((off, 1, "tdoa", TdoaPair(run=run, seq=i, t=float(p.t[i]), a=a, b=b,
                                              a_position=an[a], b_position=an[b],
                                              d=float(p.d[i]), sent=sent0 + off)))
    if flight.truth is not None:
        tt = np.arange(start, float(p.t[-1]), 1.0 / truth_rate)
        pos = flight.truth.at(tt)
        for k, (ti, x) in enumerate(zip(tt.tolist(), pos.tolist(), strict=True)):
            off = (ti - start) / speed
            out.append((off, 0, "truth", messages.Emission(
                run=run, epoch=k, emitter="target/0", t_emit=ti, position=x,
                velocity=[0.0] * len(x), sent=sent0 + off)))
    out.sort(key=lambda r: (r[0], r[1]))
    for off, _, kind, msg in out:
        yield off, kind, msg


@dataclass
class TrackRow:
    """One estimate of the pair track (per batch)."""

    t: float
    position: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray


@dataclass
class PairFusionCore:
    """See the module docstring."""

    tracker: str = "map"
    settings: dict = field(default_factory=dict)
    acquire_window: float = 0.5
    batch: float = BATCH_S

    def __post_init__(self) -> None:
        self.anchors: dict[int, list[float]] = {}
        self.counts: dict[str, int] = {}
        self.rows: list[TrackRow] = []
        self._trk: PairTracker | None = None
        self._t0: float | None = None  # the acquisition window's start
        self._win: list[TdoaPair] = []
        self._batch_key: int | None = None
        self._batch: list[TdoaPair] = []
        self._grid0 = 0.0
        self._last_seq = -1

    def _count(self, why: str) -> None:
        self.counts[why] = self.counts.get(why, 0) + 1

    def take(self, msg: TdoaPair) -> list[TrackRow]:
        """One decoded pair, in arrival order; the estimates it completed."""
        if msg.seq <= self._last_seq:
            self._count("out-of-order")
            return []
        self._last_seq = msg.seq
        if self._trk is None:
            return self._acquire(msg)
        return self._add(msg)

    def flush(self) -> list[TrackRow]:
        """The end of the stream: the open batch is estimated."""
        return self._close() if self._trk is not None else []

    # ------------------------------------------------------------------ internals

    def _known(self, msg: TdoaPair) -> None:
        for i, pos in ((msg.a, msg.a_position), (msg.b, msg.b_position)):
            first = self.anchors.setdefault(i, list(pos))
            if not np.allclose(first, pos, atol=1e-6):
                self._count("anchor-moved")

    def _acquire(self, msg: TdoaPair) -> list[TrackRow]:
        self._known(msg)
        if self._t0 is None:
            self._t0 = msg.t
        if msg.t < self._t0 + self.acquire_window:
            self._win.append(msg)
            return []
        n = max(self.anchors) + 1
        if any(i not in self.anchors for i in range(n)):
            self._count("anchor-gap")
        an = np.array([self.anchors.get(i, [math.nan] * 3) for i in range(n)])
        trk = make_tracker(self.tracker, np.nan_to_num(an, nan=1e6), self.settings)
        w = self._win
        pairs = Pairs(np.array([m.t for m in w]), np.array([m.a for m in w]),
                      np.array([m.b for m in w]), np.array([m.d for m in w]))
        if trk.acquire(pairs) is None:  # no fix: the next window
            self._t0 += self.acquire_window
            self._win = [msg] if msg.t < self._t0 + self.acquire_window else []
            return []
        self._trk = trk
        self._grid0 = self._t0 + self.acquire_window
        return self._add(msg)

    def _add(self, msg: TdoaPair) -> list[TrackRow]:
        k = int(math.floor((msg.t - self._grid0) / self.batch)) if self.batch > 0 else msg.seq
        out: list[TrackRow] = []
        if self._batch_key is not None and k != self._batch_key:
            out = self._close()
        self._batch_key = k
        self._batch.append(msg)
        return out

    def _close(self) -> list[TrackRow]:
        trk, b = self._trk, self._batch
        if trk is None or not b:
            return []
        self._batch = []
        trk.update_batch(np.array([m.t for m in b]), np.array([m.a for m in b]),
                         np.array([m.b for m in b]), np.array([m.d for m in b]))
        row = TrackRow(b[-1].t, trk.position(), trk.velocity(), trk.position_cov())
        self.rows.append(row)
        return [row]
