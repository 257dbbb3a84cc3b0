"""What every noise model offers (the `NoiseModel` protocol), the error a bad noise table
raises, and the two helpers the parameter structs share (finite fields, field metadata)."""

from __future__ import annotations

import math
from typing import Any, ClassVar, Protocol

import msgspec
import numpy as np


class NoiseModel(Protocol):
    """What the measurement model, the anchors and the bound need of a noise model."""

    name: ClassVar[str]

    def measured_range(self, seed: int, epoch: int, receiver: str, emitter: str,
                       distance: float) -> float: ...

    def range_error(self, seed: int, epoch: int, receiver: str, emitter: str,
                    distance: float) -> float: ...

    def describe(self) -> str: ...

    def toa_information(self, distances: np.ndarray) -> np.ndarray | None: ...

    def bound_note(self) -> str: ...


class NoiseConfigError(ValueError):
    """A noise table is wrong; `field` is its dotted path (e.g. noise.uwb.jitter_std)."""

    def __init__(self, field_path: str, why: str) -> None:
        self.field = field_path
        self.why = why
        super().__init__(f"{field_path}: {why}")


def _finite(struct: msgspec.Struct) -> None:
    for name in struct.__struct_fields__:
        v = getattr(struct, name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")


def _meta(description: str, **bounds: Any) -> msgspec.Meta:
    return msgspec.Meta(description=description, **bounds)
