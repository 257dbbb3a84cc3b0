"""Keyed draws: every random number of a noise model is a pure function of (seed, epoch,
stream, entities), so paired Monte Carlo runs, the distributed anchors and the offline
simulator see the same noise whatever order they ask in."""

from __future__ import annotations

import math

import numpy as np

from ..model import parse_entity

_KIND_CODE = {"anchor": 1, "mobile": 2, "target": 3}
STREAM_TOA = 1
STREAM_EMISSION = 2
STREAM_BIAS = 3  # uwb: the per-link bias drawn once per run
STREAM_NLOS = 4  # uwb: a link's NLOS episode schedule, in chunks of episodes
STREAM_GLITCH = 5  # uwb: a link's glitch runs, in blocks of epochs
STREAM_BIAS_DRIFT = 6  # uwb: innovations of the optional bias drift, in blocks of epochs
STREAM_STALE = 7  # uwb: whether an emission's reports are stale (stale_scope = "emission")

_EPISODE_CHUNK = 64  # (LOS, NLOS) sojourn pairs drawn per keyed chunk
_BLOCK = 1024  # epochs per keyed block (glitches, bias drift)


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
