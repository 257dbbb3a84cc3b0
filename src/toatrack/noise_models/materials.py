"""The UWB model's vocabulary: the NLOS obstacle materials (and the default table fitted
to UTIL), scripted link offsets, and the per-link state the model reports. Apart from the
model so that its link schedules can use them without importing the model."""

from __future__ import annotations

from typing import Annotated

import msgspec

from ..model import parse_entity
from .interface import _finite, _meta


class Material(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One obstacle material of the NLOS table (per-link values, metres).

    An episode of this material adds one extra range drawn uniformly from
    [extra_min, extra_max] for the whole episode and uses a jitter std drawn uniformly from
    [jitter_std_min, jitter_std_max] (0 means the LOS `jitter_std`); on each sample a
    reflected path adds N(reflection_mean, reflection_std^2) with reflection_probability."""

    name: Annotated[str, _meta("material name (reports and link_state)", min_length=1)]
    weight: Annotated[float, _meta("relative frequency among NLOS episodes", ge=0.0)] = 1.0
    extra_min: Annotated[float, _meta("smallest extra range of an episode (m)", ge=0.0)] = 0.0
    extra_max: Annotated[float, _meta("largest extra range of an episode (m)", ge=0.0)] = 0.0
    jitter_std_min: Annotated[float, _meta(
        "smallest per-link jitter std in an episode (m); 0 = the LOS jitter_std", ge=0.0)] = 0.0
    jitter_std_max: Annotated[float, _meta(
        "largest per-link jitter std in an episode (m); 0 = the LOS jitter_std", ge=0.0)] = 0.0
    reflection_probability: Annotated[float, _meta(
        "per-sample probability of a reflected-path jump", ge=0.0, le=1.0)] = 0.0
    reflection_mean: Annotated[float, _meta("mean of a reflected-path jump (m)")] = 0.0
    reflection_std: Annotated[float, _meta("std of a reflected-path jump (m)", ge=0.0)] = 0.0

    def __post_init__(self) -> None:
        _finite(self)
        if self.extra_max < self.extra_min:
            raise ValueError(f"extra_max ({self.extra_max}) must be >= extra_min "
                             f"({self.extra_min})")
        if (self.jitter_std_min == 0.0) != (self.jitter_std_max == 0.0):
            raise ValueError("jitter_std_min and jitter_std_max must both be 0 (LOS jitter) "
                             "or both > 0")
        if self.jitter_std_max < self.jitter_std_min:
            raise ValueError(f"jitter_std_max ({self.jitter_std_max}) must be >= "
                             f"jitter_std_min ({self.jitter_std_min})")


# The material table of issue 11 (UTIL anTag tests), mapped to the blocked link: in those
# tests only the anchor-1 link is blocked, so the TDOA's extra range is that link's extra
# range (sign flipped: tdoa12 = d2 - d1). Metal's TDOA jitter 0.06-0.13 m holds the blocked
# link and one LOS link: per link sqrt(s^2 - 0.0354^2) = 0.048-0.125 m.
DEFAULT_MATERIALS: tuple[Material, ...] = (
    Material("cardboard", 1.0, 0.0, 0.0),
    Material("foam", 1.0, 0.0, 0.0),
    Material("plastic", 1.0, 0.0, 0.08),
    Material("wooden-cabinet", 1.0, 0.0, 0.20, 0.042, 0.065),
    Material("wooden-shelf", 1.0, 0.04, 0.41),
    Material("metal", 1.0, 0.19, 0.59, 0.048, 0.125, 0.007, 3.6, 0.25),
    Material("metal-blocked", 0.0, 3.95, 3.95, 0.081, 0.081),
)


class ScriptedEvent(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A known offset on one link over an epoch range (tests, what-if scenarios): adds
    `offset` metres to every sample of (receiver, emitter) in [start_epoch, start_epoch +
    epochs), on top of the random model (e.g. offset = -300 for a glitch, +0.4 for NLOS)."""

    receiver: Annotated[str, _meta("receiver id, e.g. anchor/3")]
    emitter: Annotated[str, _meta("emitter id, e.g. target/0")]
    start_epoch: Annotated[int, _meta("first epoch", ge=0)] = 0
    epochs: Annotated[int, _meta("number of epochs", ge=1)] = 1
    offset: Annotated[float, _meta("metres added to the range")] = 0.0

    def __post_init__(self) -> None:
        _finite(self)
        parse_entity(self.receiver)
        parse_entity(self.emitter)


class LinkState(msgspec.Struct, frozen=True):
    """What the model did on one link at one epoch (diagnostics and tests)."""

    stale: bool  # this sample repeats the error of epoch `source_epoch`
    source_epoch: int
    nlos: bool
    material: str  # "" when LOS
    extra: float  # NLOS extra range of the episode (m)
    bias: float  # the link's bias at source_epoch (m)
    glitch: float  # glitch offset (m, <= 0), 0 when none
    reflection: float  # reflected-path jump (m), 0 when none
    scripted: float  # sum of ScriptedEvent offsets (m)
    error: float  # the range error (m)
