"""Missed detections and false TOAs per receiver, on top of `measurement.MeasurementModel`.

Each epoch every receiver hears each emitting target with probability
`[multi.detection] probability` and adds `false_toas = [lo, hi]` false TOAs (a uniform whole
number in [lo, hi]) at times uniform over the clutter window. A TOA of an untagged target,
and every false one, carries the emitter `ANONYMOUS`; a tagged target's carries its id.
The mobiles' own beacons are cooperative: always heard, always labelled (as in the
single-target system).

Every draw is a pure function of (seed, epoch, receiver, emitter), like every other draw of
the project (`noise_models.keyed_rng`), on streams of its own: the TOA of a target at a
receiver is the single-target simulator's TOA of that pair whatever the detection and
clutter draws, so runs with and without ids, with and without clutter, are paired, and one
target with probability 1 and no false TOAs gives `MeasurementModel.epoch_data` exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..measurement import MeasurementModel, keyed_rng
from ..model import EpochData, ToaSample
from ..scenario import DetectionSpec, Scenario
from .world import ANONYMOUS

STREAM_DETECT = 101  # does receiver r hear emitter e at epoch j
STREAM_CLUTTER = 102  # receiver r's false TOAs at epoch j
CLUTTER = "clutter"  # the origin of a false TOA


def clutter_window(sc: Scenario) -> tuple[float, float]:
    """[lo, hi] (s, from the epoch's nominal time) of the false TOAs: the scenario's, or
    +-3 emission-time stds plus the anchors' bounding-box diagonal / c."""
    w = sc.multi.detection.window
    if w is not None:
        return float(w[0]), float(w[1])
    s = 3.0 * sc.noise.emission_time_std
    a = np.asarray(sc.anchors, dtype=float)
    diag = float(np.linalg.norm(a.max(axis=0) - a.min(axis=0)))
    return -s, s + diag / sc.signal_speed


@dataclass(frozen=True)
class ClutterModel:
    """What the trackers are told of the measurement layer (equal settings for all)."""

    detection_probability: float
    false_mean: float  # mean false TOAs per receiver per epoch
    window: tuple[float, float]  # s, from the epoch time
    signal_speed: float

    @classmethod
    def from_scenario(cls, sc: Scenario) -> ClutterModel:
        d = sc.multi.detection
        return cls(d.probability, 0.5 * (d.false_toas[0] + d.false_toas[1]),
                   clutter_window(sc), sc.signal_speed)

    @property
    def density(self) -> float:
        """False TOAs per metre of pseudo-range per receiver (a floor keeps ratios finite)."""
        width = self.signal_speed * (self.window[1] - self.window[0])
        return max(self.false_mean, 0.05) / width


@dataclass
class MultiEpoch:
    """One epoch's samples and, beside them, what the tracker never sees: each sample's true
    origin (a target id, a mobile id, or CLUTTER)."""

    data: EpochData
    origins: list[str]


class MultiMeasurement:
    """Draws one epoch of a multi-target run (see the module docstring)."""

    def __init__(self, base: MeasurementModel, detection: DetectionSpec,
                 window: tuple[float, float], tagged: Mapping[str, bool]):
        self.base = base
        self.pd = float(detection.probability)
        self.false_range = (int(detection.false_toas[0]), int(detection.false_toas[1]))
        self.window = window
        self.tagged = dict(tagged)

    @classmethod
    def from_scenario(cls, sc: Scenario, tagged: Mapping[str, bool],
                      seed: int | None = None) -> MultiMeasurement:
        return cls(MeasurementModel.from_scenario(sc, seed), sc.multi.detection,
                   clutter_window(sc), tagged)

    def heard(self, epoch: int, receiver: str, emitter: str) -> bool:
        if self.pd >= 1.0:
            return True
        rng = keyed_rng(self.base.seed, epoch, STREAM_DETECT, receiver, emitter)
        return bool(rng.random() < self.pd)

    def false_toas(self, epoch: int, receiver: str, time: float) -> np.ndarray:
        lo, hi = self.false_range
        if hi <= 0:
            return np.zeros(0)
        rng = keyed_rng(self.base.seed, epoch, STREAM_CLUTTER, receiver)
        n = int(rng.integers(lo, hi + 1))
        return time + rng.uniform(self.window[0], self.window[1], n)

    def _label(self, emitter: str) -> str:
        return emitter if self.tagged.get(emitter, True) else ANONYMOUS

    def epoch(self, epoch: int, time: float, anchors: Mapping[str, np.ndarray],
              emitters: Mapping[str, np.ndarray], t_emit: Mapping[str, float],
              targets: list[str]) -> MultiEpoch:
        """Every sample of one epoch: each anchor hears the emitting targets (detection
        drawn) and every mobile, then its false TOAs; each mobile hears the targets (phi),
        then its false TOAs. The sample order is MeasurementModel.epoch_data's."""
        m = self.base
        samples: list[ToaSample] = []
        origins: list[str] = []
        tset = set(targets)
        for rid, rpos in anchors.items():
            for eid, epos in emitters.items():
                if eid in tset and not self.heard(epoch, rid, eid):
                    continue
                samples.append(ToaSample(rid, self._label(eid) if eid in tset else eid,
                                         m.toa(epoch, rid, eid, rpos, epos, t_emit[eid]), rpos))
                origins.append(eid)
            self._clutter(epoch, rid, time, rpos, samples, origins)
        for mid, mpos in emitters.items():
            if mid in tset:
                continue
            for tid in targets:
                if not self.heard(epoch, mid, tid):
                    continue
                samples.append(ToaSample(mid, self._label(tid), m.toa(
                    epoch, mid, tid, mpos, emitters[tid], t_emit[tid])))
                origins.append(tid)
            self._clutter(epoch, mid, time, None, samples, origins)
        return MultiEpoch(EpochData(epoch=epoch, time=time, samples=samples), origins)

    def _clutter(self, epoch: int, receiver: str, time: float, rpos: np.ndarray | None,
                 samples: list[ToaSample], origins: list[str]) -> None:
        for t in self.false_toas(epoch, receiver, time):
            samples.append(ToaSample(receiver, ANONYMOUS, float(t), rpos))
            origins.append(CLUTTER)
