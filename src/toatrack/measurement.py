"""The TOA measurement model, eqs. (1)-(3) of the paper.

    toa = t_emit + d (1 + n) / c + eps / c

with d the true distance, n >= 0 the multipath factor (proportional to distance),
eps the receiver's sensing error (metres) and t_emit the emission time, unknown to
the fusion centre.

Every random draw is a pure function of (seed, epoch, receiver, emitter): each one comes
from its own `numpy.random.SeedSequence` keyed by those ids. Hence
  * every estimator in a Monte Carlo run sees the same noise (paired comparisons), even
    though their closed loops move the mobile sensors differently;
  * an anchor process that draws its own noise in the distributed system reproduces the
    offline simulator's samples exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import EpochData, ToaSample, parse_entity
from .scenario import NoiseSpec, Scenario

_KIND_CODE = {"anchor": 1, "mobile": 2, "target": 3}
STREAM_TOA = 1
STREAM_EMISSION = 2


def _entity_words(entity: str) -> list[int]:
    kind, index = parse_entity(entity)
    return [_KIND_CODE[kind], index]


def keyed_rng(seed: int, epoch: int, stream: int, *entities: str) -> np.random.Generator:
    """A generator that depends on nothing but its key."""
    words = [int(seed), int(epoch), stream]
    for e in entities:
        words += _entity_words(e)
    return np.random.default_rng(np.random.SeedSequence(words))


def unit_draws(distribution: str, rng: np.random.Generator) -> tuple[float, float]:
    """(multipath unit >= 0, sensing unit), each scaled later by its sigma.

    half-normal: |N(0,1)| and N(0,1), the paper's Gaussian examples (NOTES.md).
    uniform: U[0, sqrt 12] and U[-sqrt 3, sqrt 3], unit variance (Example 5).
    """
    if distribution == "half-normal":
        g = rng.standard_normal(2)
        return abs(float(g[0])), float(g[1])
    if distribution == "uniform":
        u = rng.random(2)
        return float(u[0]) * math.sqrt(12.0), (2.0 * float(u[1]) - 1.0) * math.sqrt(3.0)
    raise ValueError(f"unknown noise distribution {distribution!r}")


@dataclass(frozen=True)
class MeasurementModel:
    """Draws emission times and TOAs; the same object serves simulator and anchor service."""

    seed: int
    noise: NoiseSpec
    signal_speed: float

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
        rng = keyed_rng(self.seed, epoch, STREAM_TOA, receiver, emitter)
        m_unit, s_unit = unit_draws(self.noise.distribution, rng)
        d = float(np.linalg.norm(np.asarray(receiver_pos) - np.asarray(emitter_pos)))
        n = self.noise.sigma_p * m_unit
        eps = self.noise.sigma_s * s_unit
        return t_emit + (d * (1.0 + n) + eps) / self.signal_speed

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
