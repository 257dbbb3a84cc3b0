"""An anchor: hears every emission, measures its TOA (eqs. 1-2) and reports it after a
processing + network delay drawn from a distribution with a tail, so that some samples
miss the fusion deadline as they would in the field."""

from __future__ import annotations

import dataclasses
import heapq
import math
import threading
import time
from typing import Any

import numpy as np

from ... import messages
from ...measurement import MeasurementModel
from ...model import anchor_id
from ...scenario import Scenario

JITTERS = ("none", "lognormal", "exponential")  # the one list (launch --jitter uses it)


def delay_seed(run_seed: int, index: int) -> list[int]:
    """Seed of anchor `index`'s delay RNG: the run's seed (--seed, else the scenario's)
    and the anchor id, apart from the noise streams (a third word tags it)."""
    return [int(run_seed) & 0xFFFFFFFF, int(index), 0xDE1A7]


class DelayModel:
    """Wall-clock delay (s) = base + jitter; jitter lognormal (median `scale`, shape
    `sigma`) or exponential (mean `scale`). Its own RNG: delays never touch the noise."""

    def __init__(self, kind: str = "lognormal", base_ms: float = 1.0, scale_ms: float = 3.0,
                 sigma: float = 1.0, seed: int | list[int] = 0) -> None:
        if kind not in JITTERS:
            raise ValueError(f"jitter must be one of {', '.join(JITTERS)}")
        self.kind, self.base, self.scale, self.sigma = kind, base_ms / 1e3, scale_ms / 1e3, sigma
        self.rng = np.random.default_rng(seed)

    def draw(self) -> float:
        if self.kind == "lognormal" and self.scale > 0:
            j = self.scale * math.exp(self.sigma * self.rng.standard_normal())
        elif self.kind == "exponential" and self.scale > 0:
            j = float(self.rng.exponential(self.scale))
        else:
            j = 0.0
        return max(0.0, self.base + j)


class AnchorSensor:
    """TOA of an emission at this anchor: the same keyed draw as the offline simulator."""

    def __init__(self, sc: Scenario, index: int, run: str, seed: int | None = None) -> None:
        if not 0 <= index < len(sc.anchors):
            raise ValueError(f"anchor index {index} not in 0..{len(sc.anchors) - 1}")
        self.id = anchor_id(index)
        self.position = sc.anchors[index].copy()
        self.run = run
        self.model = MeasurementModel.from_scenario(sc, seed=seed)
        self.window = messages.EPOCH_WINDOW
        self.latest = -1  # the highest epoch measured

    def set_offset_m(self, metres: float) -> None:
        """Every range this anchor measures is `metres` long (a fault the receiver monitor
        must catch: `toatrack anchor --offset ID=M`, MeasurementModel.range_offsets)."""
        self.model = dataclasses.replace(self.model, range_offsets={self.id: float(metres)})

    def check_epoch(self, epoch: int) -> None:
        """Raise InvalidMessage("epoch-out-of-window") for an emission too far ahead of the
        latest one (a spoof: measuring it would only pass it on)."""
        if self.latest < 0:  # the first one sets the reference: a restarted anchor must
            return  # measure epoch 500 too (a spoof ahead of it only rejects other spoofs)
        err = messages.out_of_window(epoch, self.latest + 1, self.window)
        if err is not None:
            raise err

    def warm_up(self) -> None:
        """One throwaway draw: the first one of a process is slow (imports, caches)."""
        self.model.toa(0, self.id, "target/0", self.position, self.position, 0.0)

    def measure(self, em: messages.Emission) -> messages.Toa:
        self.check_epoch(em.epoch)
        self.latest = max(self.latest, em.epoch)
        toa = self.model.toa(em.epoch, self.id, em.emitter, self.position,
                             np.asarray(em.position), em.t_emit)
        return messages.Toa(run=self.run, epoch=em.epoch, receiver=self.id, emitter=em.emitter,
                            toa=toa, receiver_position=[float(v) for v in self.position])


class DelayQueue:
    """Items released at their due wall time; thread-safe. pop_due blocks until the
    earliest item is due, a new item comes (it may be due sooner) or wake() is called."""

    def __init__(self) -> None:
        self._heap: list = []
        self._n = 0
        self._cv = threading.Condition()

    def push(self, due: float, item: Any) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, self._n, item))
            self._n += 1
            self._cv.notify()

    def pop_due(self, timeout: float = 0.05) -> list:
        with self._cv:
            now = time.time()
            if not self._heap or self._heap[0][0] > now:
                wait = timeout if not self._heap else min(timeout, self._heap[0][0] - now)
                self._cv.wait(max(wait, 0.0))
            out, now = [], time.time()
            while self._heap and self._heap[0][0] <= now:
                out.append(heapq.heappop(self._heap)[2])
            return out

    def wake(self) -> None:
        """Wake a waiting pop_due now (a stop request)."""
        with self._cv:
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._heap)
