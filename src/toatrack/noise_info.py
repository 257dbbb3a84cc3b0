"""The information one TOA carries about (d, t0) under the paper's noise: the residual
e = d n + eps (half-normal multipath n = sigma_p |N(0, 1)| proportional to the distance d,
Gaussian sensing eps ~ N(0, sigma_s^2)) is exactly a skew-normal: with w = sqrt(a^2 +
sigma_s^2), a = d sigma_p and lambda = a / (sigma_s w),

    f(e; d) = (2 / w) phi(e / w) Phi(lambda e).

Its scale and skewness depend on d, and that dependence counts in the score:
log p(r | d, t0) = g(r - t0 - d; d) with g = log f, so score_t0 = -g_e and
score_d = g_d - g_e; the 2 x 2 Fisher information over (d, t0) is E[score score^T], by
numerical integration over e (`toa_information_exact`), on a grid of d and interpolated
(`FisherTable`, `fisher_table`), or for a Gaussian of the same d-dependent mean and
variance (`toa_information_gaussian`, NOT a bound: a labelled comparison).

The noise model's `toa_information` (noise_models.PaperNoise) and the bound (pcrb.py, which
re-exports these names) both read it here: it is the noise's physics, below the estimators
the bound imports.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy import integrate, special

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _params(d: ArrayLike, sigma_p: float, sigma_s: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    d = np.asarray(d, dtype=float)
    w2 = d * d * sigma_p**2 + sigma_s**2
    w = np.sqrt(w2)
    lam = d * sigma_p / (sigma_s * w)
    dw = d * sigma_p**2 / w  # d w / d d
    dlam = sigma_p * sigma_s / (w2 * w)  # d lambda / d d
    return w, lam, dw, dlam


def log_density(e: ArrayLike, d: ArrayLike, sigma_p: float, sigma_s: float) -> np.ndarray:
    """log f(e; d) of the residual e = d n + eps (skew-normal, see the module docstring)."""
    w, lam, _, _ = _params(d, sigma_p, sigma_s)
    e = np.asarray(e, dtype=float)
    return (math.log(2.0) - np.log(w) - _LOG_SQRT_2PI - 0.5 * (e / w) ** 2
            + special.log_ndtr(lam * e))


def _mills(z: np.ndarray) -> np.ndarray:
    """phi(z) / Phi(z), stable for very negative z."""
    return np.exp(-0.5 * z * z - _LOG_SQRT_2PI - special.log_ndtr(z))


def residual_scores(e: ArrayLike, d: ArrayLike, sigma_p: float, sigma_s: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(g_e, g_d): partial derivatives of log f(e; d) w.r.t. e and w.r.t. d (at fixed e)."""
    w, lam, dw, dlam = _params(d, sigma_p, sigma_s)
    e = np.asarray(e, dtype=float)
    m = _mills(lam * e)
    g_e = -e / (w * w) + lam * m
    g_d = (dw / w) * ((e / w) ** 2 - 1.0) + dlam * e * m
    return g_e, g_d


def toa_scores(e: ArrayLike, d: ArrayLike, sigma_p: float, sigma_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Scores of log p(r | d, t0) = log f(r - t0 - d; d) w.r.t. (d, t0), at residual e."""
    g_e, g_d = residual_scores(e, d, sigma_p, sigma_s)
    return g_d - g_e, -g_e


def toa_information_exact(d: float, sigma_p: float, sigma_s: float) -> np.ndarray:
    """2 x 2 Fisher information of one TOA over (d, t0), exact density, by quadrature."""
    w = float(_params(d, sigma_p, sigma_s)[0])

    def integrand(e: float) -> np.ndarray:
        s_d, s_t = toa_scores(e, d, sigma_p, sigma_s)
        f = math.exp(float(log_density(e, d, sigma_p, sigma_s)))
        return np.array([s_d * s_d, s_d * s_t, s_t * s_t]) * f

    lo, hi = -14.0 * sigma_s, 14.0 * (w + sigma_s)
    # The left tail has scale sigma_s, the right one scale w: split at the mode region.
    a, _ = integrate.quad_vec(integrand, lo, 0.0, epsabs=0.0, epsrel=1e-10, limit=400)
    b, _ = integrate.quad_vec(integrand, 0.0, hi, epsabs=0.0, epsrel=1e-10, limit=400)
    v = a + b
    return np.array([[v[0], v[1]], [v[1], v[2]]])


def toa_information_gaussian(d: ArrayLike, sigma_p: float, sigma_s: float) -> np.ndarray:
    """Gaussian-surrogate 2 x 2 information over (d, t0): a Gaussian with the residual's
    d-dependent mean and variance. NOT a lower bound (labelled alternative only)."""
    d = np.asarray(d, dtype=float)
    k = math.sqrt(2.0 / math.pi)
    v = d * d * sigma_p**2 * (1.0 - 2.0 / math.pi) + sigma_s**2
    dmean = 1.0 + sigma_p * k  # d E[r] / d d  (E[r] = t0 + d (1 + sigma_p sqrt(2/pi)))
    dv = 2.0 * d * sigma_p**2 * (1.0 - 2.0 / math.pi)
    out = np.empty(d.shape + (2, 2))
    out[..., 0, 0] = dmean**2 / v + dv**2 / (2.0 * v * v)
    out[..., 0, 1] = out[..., 1, 0] = dmean / v
    out[..., 1, 1] = 1.0 / v
    return out


@dataclass
class FisherTable:
    """Exact per-TOA information over (d, t0), precomputed on a grid of d, interpolated.

    The grid is d = 0 plus geometrically spaced values up to d_max; the three independent
    entries are interpolated linearly. Distances beyond d_max are computed directly.
    """

    sigma_p: float
    sigma_s: float
    d_max: float
    points: int = 160
    grid: np.ndarray = field(init=False, repr=False)
    values: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        d_lo = min(1e-3, self.d_max / 10.0)
        self.grid = np.concatenate([[0.0], np.geomspace(d_lo, self.d_max, self.points - 1)])
        self.values = np.array([toa_information_exact(float(d), self.sigma_p, self.sigma_s)
                                for d in self.grid])

    def __call__(self, d: ArrayLike) -> np.ndarray:
        d = np.atleast_1d(np.asarray(d, dtype=float))
        out = np.empty(d.shape + (2, 2))
        for (i, j) in ((0, 0), (0, 1), (1, 1)):
            out[..., i, j] = np.interp(d, self.grid, self.values[:, i, j])
        out[..., 1, 0] = out[..., 0, 1]
        beyond = d > self.d_max
        for idx in np.flatnonzero(beyond):
            out[idx] = toa_information_exact(float(d[idx]), self.sigma_p, self.sigma_s)
        return out


@functools.lru_cache(maxsize=16)
def _cached_table(sigma_p: float, sigma_s: float, d_max: float, points: int) -> FisherTable:
    return FisherTable(sigma_p, sigma_s, d_max, points)


def fisher_table(sigma_p: float, sigma_s: float, d_max: float, points: int = 160
                 ) -> FisherTable:
    """A cached FisherTable covering [0, d_max] (d_max rounded up to a power of 2)."""
    d_round = 2.0 ** math.ceil(math.log2(max(d_max, 1.0)))
    return _cached_table(float(sigma_p), float(sigma_s), d_round, int(points))
