"""The TOA measurement model, eqs. (1)-(3), and the one entry point for its draws.

    toa = t_emit + measured_range / c,   measured_range = d + range_error

with d the true distance and t_emit the emission time, unknown to the fusion centre. What
is added to d is the noise model's business (`noise_models`): the paper's model
(multipath d n with n >= 0 proportional to distance, plus sensing noise eps; the default)
or the `uwb` link model fitted to real UWB hardware.

Every random draw is a pure function of (seed, epoch, receiver, emitter): each one comes
from its own `numpy.random.SeedSequence` keyed by those ids (`keyed_rng`). Hence
  * every estimator in a Monte Carlo run sees the same noise (paired comparisons), even
    though their closed loops move the mobile sensors differently;
  * an anchor process that draws its own noise in the distributed system reproduces the
    offline simulator's samples exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .model import EpochData, ToaSample
from .noise_models import (  # noqa: F401  (keyed_rng, unit_draws, STREAM_*: public here)
    STREAM_EMISSION,
    STREAM_TOA,
    NoiseModel,
    keyed_rng,
    noise_model_for,
    unit_draws,
)
from .scenario import NoiseSpec, Scenario


@dataclass(frozen=True)
class MeasurementModel:
    """Draws emission times and TOAs; the same object serves simulator and anchor service.

    `channel` is the noise model of the TOAs; None picks it from `noise` (the paper's
    model for today's NoiseSpec; `noise.model = "uwb"` once the scenario carries it)."""

    seed: int
    noise: NoiseSpec
    signal_speed: float
    channel: NoiseModel | None = None
    # a fault, not noise: metres added to every range a receiver measures (a bad antenna
    # delay, a moved anchor, an insider); `toatrack anchor --offset`, simulate_run's
    range_offsets: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.channel is None:
            object.__setattr__(self, "channel", noise_model_for(self.noise))

    @classmethod
    def from_scenario(cls, sc: Scenario, seed: int | None = None) -> MeasurementModel:
        return cls(seed=sc.seed if seed is None else seed, noise=sc.noise,
                   signal_speed=sc.signal_speed)

    def emission_time(self, epoch: int, emitter: str, epoch_time: float) -> float:
        """t_j0 = T_j + offset, offset ~ N(0, emission_time_std^2)."""
        rng = keyed_rng(self.seed, epoch, STREAM_EMISSION, emitter)
        return float(epoch_time + self.noise.emission_time_std * rng.standard_normal())

    def toa(self, epoch: int, receiver: str, emitter: str, receiver_pos: np.ndarray,
            emitter_pos: np.ndarray, t_emit: float) -> float:
        d = float(np.linalg.norm(np.asarray(receiver_pos) - np.asarray(emitter_pos)))
        assert self.channel is not None  # __post_init__ picks one
        r = self.channel.measured_range(self.seed, epoch, receiver, emitter, d)
        return t_emit + (r + self.range_offsets.get(receiver, 0.0)) / self.signal_speed

    def epoch_data(self, epoch: int, time: float, anchors: dict[str, np.ndarray],
                   emitters: dict[str, np.ndarray], t_emit: dict[str, float],
                   target: str) -> EpochData:
        """Every sample of one epoch: each anchor hears every emitter (eqs. 1-2) and each
        mobile hears the target (phi, eq. 3). `emitters` maps ids to true positions."""
        samples = []
        for rid, rpos in anchors.items():
            for eid, epos in emitters.items():
                samples.append(ToaSample(rid, eid, self.toa(epoch, rid, eid, rpos, epos,
                                                            t_emit[eid]), rpos))
        for eid, epos in emitters.items():
            if eid == target:
                continue
            samples.append(ToaSample(eid, target, self.toa(epoch, eid, target, epos,
                                                           emitters[target], t_emit[target])))
        return EpochData(epoch=epoch, time=time, samples=samples)
