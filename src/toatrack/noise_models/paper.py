"""The paper's noise model, eqs. (1)-(3) of Xu, Ding, Dasgupta (2013): multipath
proportional to distance plus sensing noise, drawn bit-identically to the releases before
the noise models existed."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

import msgspec
import numpy as np

from .draws import STREAM_TOA, keyed_rng, unit_draws
from .interface import _finite, _meta


class PaperNoise(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Eqs. (1)-(3): measured range d (1 + n) + eps, n = sigma_p x unit >= 0, eps = sigma_s x
    unit. One keyed stream (seed, epoch, STREAM_TOA, receiver, emitter) per sample, drawn
    exactly as before this module existed (bit-identical; the reproduction report relies
    on it). Defaults: the paper's Example 1 (16 dB / 20 dB, half-normal)."""

    name: ClassVar[str] = "paper"

    multipath_db: Annotated[float, _meta(
        "1/sigma_p^2 in dB: sigma_p^2 = 10^(-db/10), multipath relative to distance",
        ge=-40.0, le=200.0)] = 16.0
    sensing_db: Annotated[float, _meta(
        "1/sigma_s^2 in dB: sigma_s^2 = 10^(-db/10) m^2, receiver sensing noise",
        ge=-40.0, le=200.0)] = 20.0
    distribution: Annotated[Literal["half-normal", "uniform"], _meta(
        "half-normal |N| multipath + Gaussian sensing, or uniform of the same variance")
    ] = "half-normal"

    def __post_init__(self) -> None:
        _finite(self)

    @classmethod
    def from_spec(cls, spec: Any) -> PaperNoise:
        """From scenario.NoiseSpec (or anything with multipath_db, sensing_db, distribution)."""
        return cls(multipath_db=float(spec.multipath_db), sensing_db=float(spec.sensing_db),
                   distribution=spec.distribution)

    @property
    def sigma_p(self) -> float:
        return float(10.0 ** (-self.multipath_db / 20.0))

    @property
    def sigma_s(self) -> float:
        return float(10.0 ** (-self.sensing_db / 20.0))

    def measured_range(self, seed: int, epoch: int, receiver: str, emitter: str,
                       distance: float) -> float:
        rng = keyed_rng(seed, epoch, STREAM_TOA, receiver, emitter)
        m_unit, s_unit = unit_draws(self.distribution, rng)
        n = self.sigma_p * m_unit
        eps = self.sigma_s * s_unit
        return distance * (1.0 + n) + eps  # the arithmetic of eq. (1), as always

    def range_error(self, seed: int, epoch: int, receiver: str, emitter: str,
                    distance: float) -> float:
        return self.measured_range(seed, epoch, receiver, emitter, distance) - distance

    def describe(self) -> str:
        kind = ("|N(0, s_p^2)|" if self.distribution == "half-normal" else "U[0, s_p sqrt12]")
        return (f"paper: multipath {kind} x d, s_p = {self.sigma_p:.3g} "
                f"({self.multipath_db:g} dB); sensing s_s = {self.sigma_s:.3g} m "
                f"({self.sensing_db:g} dB), {self.distribution}")

    def toa_information(self, distances: np.ndarray) -> np.ndarray | None:
        """Exact per-TOA information over (d, t0) from noise_info's skew-normal quadrature; None
        for uniform noise (hard edges that move with d and t0: no Fisher information)."""
        if self.distribution == "uniform":
            return None
        from .. import noise_info  # lazy: a service start must not pay for scipy
        d = np.atleast_1d(np.asarray(distances, dtype=float))
        if d.size <= 16:  # a few distances: direct quadrature beats building a table
            return np.array([noise_info.toa_information_exact(float(x), self.sigma_p,
                                                              self.sigma_s)
                             for x in d.ravel()]).reshape(d.shape + (2, 2))
        table = noise_info.fisher_table(self.sigma_p, self.sigma_s, float(np.max(d, initial=1.0)))
        return table(d)

    def bound_note(self) -> str:
        if self.distribution == "uniform":
            return ("no bound: uniform noise has hard edges whose position depends on d and "
                    "t0, so the Fisher information is infinite (regularity fails)")
        return "exact skew-normal density (half-normal multipath + Gaussian sensing)"
