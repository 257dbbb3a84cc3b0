"""The one epoch-preparation step every estimator runs before its own mathematics.

Whatever drives an estimator (the offline simulator or the fusion service) hands it an
`EpochData`: a flat list of TOA samples, some receivers missing, maybe a duplicate or a
malformed one. `EpochPreparer.prepare` turns it into a `PreparedEpoch`:

* per emitter (the target first, then every mobile sensor in the setup's order) the anchor
  rows that heard it: receiver ids, known positions (n, m) and TOAs (n,), in sample order,
  one row per anchor (a receiver's first sample is kept, later ones are counted
  "duplicate");
* the phi samples: each mobile sensor's TOA of the target's signal (eq. 3), one per mobile;
* `usable[e]`: the emitter has at least `min_anchors` anchor rows (fewer: estimators only
  predict it);
* `missing`: the expected receivers that sent nothing at all;
* `rejected`: samples dropped here, by reason (`non-finite`, `wrong-dimension`,
  `duplicate`, `unknown-emitter`, `unknown-receiver`), never a crash;
* `dt`: the one time-step convention, (epoch - previous prepared epoch) x epoch_interval,
  None on the first epoch after a reset.

So the same checks and the same row order hold for every estimator, and an estimator's
own code starts from arrays.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..model import EpochData, ToaSample

if TYPE_CHECKING:
    from .base import TrackerSetup

Reject = Callable[..., None]  # reject(reason, n=1): count samples dropped for `reason`

_RECEIVER = operator.attrgetter("receiver")
_POSITION = operator.attrgetter("receiver_position")
_TOA = operator.attrgetter("toa")
REJECT_REASONS = ("non-finite", "wrong-dimension", "duplicate", "unknown-emitter",
                  "unknown-receiver")


@dataclass(frozen=True)
class EmitterRows:
    """The anchors that heard one emitter in one epoch, one row per anchor."""

    emitter: str
    receivers: tuple[str, ...]
    positions: np.ndarray  # (n, m) known anchor positions
    toa: np.ndarray  # (n,) seconds, common time base

    def __len__(self) -> int:
        return len(self.receivers)

    def ranges(self, signal_speed: float, reference: float | None = None) -> np.ndarray:
        """Pseudo-ranges c (toa - reference) in metres (reference: the smallest TOA)."""
        if len(self.toa) == 0:
            return np.zeros(0)
        ref = float(self.toa.min()) if reference is None else float(reference)
        return signal_speed * (self.toa - ref)


@dataclass
class PreparedEpoch:
    """One epoch, validated and arranged per emitter (see the module docstring)."""

    epoch: int
    time: float
    dt: float | None  # seconds since the previous prepared epoch; None on the first
    target: str
    rows: dict[str, EmitterRows]  # target first, then mobiles in setup order
    phi: dict[str, float]  # mobile id -> its TOA of the target's signal (s)
    usable: dict[str, bool]  # emitter -> at least min_anchors anchor rows
    missing: list[str]  # expected receivers with no sample at all, sorted
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> count

    @property
    def emitters(self) -> list[str]:
        return list(self.rows)

    @property
    def mobiles(self) -> list[str]:
        return [e for e in self.rows if e != self.target]

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())

    def notes(self, min_anchors: int) -> list[str]:
        """Human-readable reasons for a less than whole epoch (for Estimate.detail)."""
        out = []
        if self.rejected:
            out.append("rejected samples: " + ", ".join(
                f"{n} {why}" for why, n in sorted(self.rejected.items())))
        for e, ok in self.usable.items():
            if not ok:
                out.append(f"{e}: {len(self.rows[e])} anchor sample(s) < "
                           f"min_anchors={min_anchors}, predicted")
        if self.missing:
            out.append(f"missing receivers: {', '.join(self.missing)}")
        return out


class EpochPreparer:
    """Stateful only in the previous epoch (for dt); `reset()` forgets it."""

    def __init__(self, dimension: int, target: str, mobiles: Iterable[str],
                 epoch_interval: float, min_anchors: int) -> None:
        self.dimension = int(dimension)
        self.target = target
        self.mobiles = tuple(mobiles)
        self.epoch_interval = float(epoch_interval)
        self.min_anchors = int(min_anchors)
        self._emitters = (target, *self.mobiles)
        self._last_epoch: int | None = None

    @classmethod
    def for_setup(cls, setup: TrackerSetup) -> EpochPreparer:
        return cls(setup.dimension, setup.target, setup.mobile_ids, setup.epoch_interval,
                   setup.min_anchors)

    def reset(self) -> None:
        self._last_epoch = None

    @property
    def last_epoch(self) -> int | None:
        """The epoch prepared last (None after a reset)."""
        return self._last_epoch

    def resume(self, last_epoch: int | None) -> None:
        """Go on after `last_epoch` (a resumed track): the next dt is counted from it."""
        self._last_epoch = None if last_epoch is None or last_epoch < 0 else int(last_epoch)

    def prepare(self, data: EpochData, expected: Iterable[str] | None = None
                ) -> PreparedEpoch:
        tgt = self.target
        emitters = self._emitters
        groups: dict[str, list[ToaSample]] = {e: [] for e in emitters}
        phi: dict[str, float] = {}
        rejected: dict[str, int] = {}

        def reject(why: str, n: int = 1) -> None:
            rejected[why] = rejected.get(why, 0) + n

        mobiles = set(self.mobiles)
        # one pass that only sorts samples by emitter; validation below is vectorised
        # (an epoch of a 1000-anchor network is 2000 samples)
        for s in data.samples:
            g = groups.get(s.emitter)
            if g is None:
                reject("unknown-emitter")
                continue
            if s.receiver_position is not None:
                g.append(s)
                continue
            t = s.toa  # a mobile's TOA: only phi (mobile hears target)
            if s.emitter != tgt or s.receiver not in mobiles:
                reject("unknown-receiver")
            elif not math.isfinite(t):
                reject("non-finite")
            elif s.receiver in phi:
                reject("duplicate")
            else:
                phi[s.receiver] = float(t)

        rec: dict[str, list[str]] = {}
        pos: dict[str, np.ndarray] = {}
        toa: dict[str, np.ndarray] = {}
        for e in emitters:
            g = groups[e]
            rec[e], pos[e], toa[e] = self._validate(
                list(map(_RECEIVER, g)), list(map(_POSITION, g)), list(map(_TOA, g)), reject)

        rows = {e: EmitterRows(e, tuple(rec[e]), pos[e], toa[e]) for e in emitters}
        usable = {e: len(rows[e]) >= self.min_anchors for e in emitters}
        if expected is None:
            missing: list[str] = []
        else:
            have = data.receivers()
            missing = sorted(set(expected) - have)
        dt = None
        if self._last_epoch is not None and data.epoch > self._last_epoch:
            dt = (data.epoch - self._last_epoch) * self.epoch_interval
        self._last_epoch = data.epoch
        return PreparedEpoch(epoch=data.epoch, time=data.time, dt=dt, target=tgt, rows=rows,
                             phi=phi, usable=usable, missing=missing, rejected=rejected)

    def _validate(self, rec: list, pos: list, toa: list, reject: Reject
                  ) -> tuple[list, np.ndarray, np.ndarray]:
        """One emitter's anchor samples, in sample order -> (receivers, (n, m) positions,
        (n,) TOAs) of the valid ones, a receiver's first valid sample kept; the rest counted
        by reason. Whole arrays at once; sample by sample only if some position is not an
        m-vector of numbers."""
        m = self.dimension
        n = len(rec)
        if n == 0:
            return [], np.zeros((0, m)), np.zeros(0)
        try:
            P = np.array(pos, dtype=float)
            T = np.array(toa, dtype=float)
        except (TypeError, ValueError):
            P = None
        if P is None or P.shape != (n, m) or T.shape != (n,):
            return self._validate_each(rec, pos, toa, reject)
        ok = np.isfinite(T) & np.isfinite(P).all(axis=1)
        if not ok.all():
            reject("non-finite", int(n - ok.sum()))
            keep = np.flatnonzero(ok)
            rec = [rec[i] for i in keep]
            P, T = P[keep], T[keep]
        if len(set(rec)) != len(rec):
            seen: set[str] = set()
            first = []
            for i, r in enumerate(rec):
                if r not in seen:
                    seen.add(r)
                    first.append(i)
            reject("duplicate", len(rec) - len(first))
            rec = [rec[i] for i in first]
            P, T = P[first], T[first]
        return rec, P, T

    def _validate_each(self, rec: list, pos: list, toa: list, reject: Reject
                       ) -> tuple[list, np.ndarray, np.ndarray]:
        m = self.dimension
        out_r, out_p, out_t = [], [], []
        seen: set[str] = set()
        for r, p, t in zip(rec, pos, toa, strict=True):
            if not isinstance(p, np.ndarray) or p.dtype != np.float64:
                p = np.asarray(p, dtype=float)
            if p.shape != (m,):
                reject("wrong-dimension")
                continue
            if not math.isfinite(t) or not np.isfinite(p).all():
                reject("non-finite")
                continue
            if r in seen:
                reject("duplicate")
                continue
            seen.add(r)
            out_r.append(r)
            out_p.append(p)
            out_t.append(float(t))
        return (out_r, np.array(out_p) if out_p else np.zeros((0, m)),
                np.array(out_t, dtype=float))
