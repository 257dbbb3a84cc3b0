"""Per-TOA log-likelihoods of the scenario's noise model, for Newton-type trackers.

A TOA in the distance domain is r = b + d + e: b the emitter's unknown offset (emission
time x c, minus a reference), d the true distance, e the range error. Each class here gives,
vectorised over rows, the negative log-density of e (which may depend on d) and what a
Gauss-Newton / Fisher-scoring step needs:

    terms(e, d, extra_var) -> (nll, g_e, g_d, h)
        nll = -log f(e; d), g_e = d nll / d e, g_d = d nll / d d (at fixed e, the scale's
        dependence on d), h > 0 the curvature used for d^2 nll / d e^2 (exact where the
        density is log-concave in e, its Fisher information where it is not), with
        `extra_var` (m^2, per row or scalar) of independent Gaussian error added (a
        linearisation's error: the phi rows of a mobile next to the target);
    score(e, d, extra_var) -> the normal score Phi^-1(F(e)) of each residual (a calibrated
        standardised residual for gating, whatever the shape), with `extra_var` (m^2) of
        independent Gaussian uncertainty added (the predicted state's, at the prediction);
    mean(d), variance(d).

Models (`likelihood_for(noise)`):
* `SkewNormal`: the paper's half-normal multipath of scale sigma_p d plus Gaussian sensing
  noise sigma_s: exactly skew-normal (pcrb.py's density; a Gaussian added to the sensing
  keeps it skew-normal, so `score` is exact at the prediction too);
* `UniformMultipath`: Example 5's uniform multipath U[0, sqrt(12) sigma_p d] with the
  uniform sensing noise replaced by a Gaussian of the same variance (the uniform's hard
  edges have no Fisher information and no Newton step; the Gaussian-smoothed trapezoid is
  log-concave and smooth; a CHOICE);
* `StudentT`: the uwb link model's per-sample part: Student-t jitter (Gaussian if the
  scenario's jitter is Gaussian) of the jitter's and the per-link bias's combined std; NLOS
  extra range, reflections and glitches are left to the tracker's gating and link detector.

`sensing_floor` (m) floors the sensing std so a noise-free scenario stays a well-posed
Newton problem (it changes nothing at any realistic noise level).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np
from scipy import special

if TYPE_CHECKING:
    from ..scenario import NoiseSpec

_Var = np.ndarray | float  # an extra Gaussian variance, per row or for all
_Terms = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_SQRT12 = math.sqrt(12.0)
_F_LO, _F_HI = 1e-300, 1.0 - 1e-16  # CDF clip before Phi^-1: scores in about [-37, 8.2]


class Likelihood(Protocol):
    """What the trackers need of a per-TOA likelihood (see the module docstring)."""

    name: str

    def terms(self, e: np.ndarray, d: np.ndarray, extra_var: np.ndarray | float = 0.0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...

    def score(self, e: np.ndarray, d: np.ndarray, extra_var: np.ndarray | float = 0.0
              ) -> np.ndarray: ...

    def mean(self, d: np.ndarray) -> np.ndarray: ...

    def median(self, d: np.ndarray) -> np.ndarray: ...

    def variance(self, d: np.ndarray) -> np.ndarray: ...


def _mills(z: np.ndarray) -> np.ndarray:
    """phi(z) / Phi(z), stable for very negative z."""
    return np.exp(-0.5 * z * z - _LOG_SQRT_2PI - special.log_ndtr(z))


def _normal_score(F: np.ndarray) -> np.ndarray:
    return special.ndtri(np.clip(F, _F_LO, _F_HI))


class SkewNormal:
    """e = d sigma_p |N(0,1)| + N(0, sigma_s^2): f(e) = (2/w) phi(e/w) Phi(lambda e)."""

    name = "skew-normal"

    def __init__(self, sigma_p: float, sigma_s: float, sensing_floor: float = 1e-4) -> None:
        self.sigma_p = float(sigma_p)
        self.sigma_s = max(float(sigma_s), float(sensing_floor))

    def _scale(self, d: np.ndarray, s: _Var) -> _Terms:
        a = self.sigma_p * d
        w2 = a * a + s * s
        w = np.sqrt(w2)
        return a, w2, w, a / (s * w)

    def terms(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> _Terms:
        sp = self.sigma_p
        s = self.sigma_s if np.isscalar(extra_var) and extra_var == 0.0 else np.sqrt(
            self.sigma_s ** 2 + extra_var)
        a = sp * d
        w2 = a * a + s * s
        w = np.sqrt(w2)
        lam = a / (s * w)
        z = lam * e
        lnd = special.log_ndtr(z)
        mills = np.exp(-0.5 * z * z - _LOG_SQRT_2PI - lnd)
        ew = e * e / w2
        nll = np.log(w) + (_LOG_SQRT_2PI - math.log(2.0)) + 0.5 * ew - lnd
        g_e = e / w2 - lam * mills
        h = 1.0 / w2 + lam * lam * mills * (z + mills)
        # d nll / d d at fixed e: d w / d d = d sp^2 / w, d lambda / d d = sp s / w^3
        g_d = (d * sp * sp / w2) * (1.0 - ew) - (sp * s / (w2 * w)) * e * mills
        return nll, g_e, g_d, h

    def median(self, d: np.ndarray) -> np.ndarray:
        """Median of e, approximately: the half-normal's (0.674 sigma_p d) when the
        multipath dominates (the sensing noise's 0 otherwise)."""
        return 0.6745 * self.sigma_p * d

    def score(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> np.ndarray:
        s = np.sqrt(self.sigma_s ** 2 + extra_var)
        a = self.sigma_p * d
        w = np.sqrt(a * a + s * s)
        x = e / w
        F = special.ndtr(x) - 2.0 * special.owens_t(x, a / s)
        return _normal_score(F)

    def mean(self, d: np.ndarray) -> np.ndarray:
        return self.sigma_p * d * math.sqrt(2.0 / math.pi)

    def variance(self, d: np.ndarray) -> np.ndarray:
        a = self.sigma_p * d
        return a * a * (1.0 - 2.0 / math.pi) + self.sigma_s ** 2


def _log_diff_ndtr(hi: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """log(Phi(hi) - Phi(lo)) for hi > lo, stable on both tails."""
    upper = (hi + lo) > 0.0
    # right tail: Phi(hi) - Phi(lo) = Phi(-lo) - Phi(-hi)
    la = np.where(upper, special.log_ndtr(-lo), special.log_ndtr(hi))
    lb = np.where(upper, special.log_ndtr(-hi), special.log_ndtr(lo))
    return la + np.log(-np.expm1(np.minimum(lb - la, -1e-300)))


class UniformMultipath:
    """e = U[0, A] + N(0, s^2), A = sqrt(12) sigma_p d: f(e) = (Phi(e/s) - Phi((e-A)/s)) / A."""

    name = "uniform-multipath"

    def __init__(self, sigma_p: float, sigma_s: float, sensing_floor: float = 1e-4) -> None:
        self.sigma_p = float(sigma_p)
        self.sigma_s = max(float(sigma_s), float(sensing_floor))

    def _A(self, d: np.ndarray) -> np.ndarray:
        return np.maximum(_SQRT12 * self.sigma_p * d, 1e-3 * self.sigma_s)

    def terms(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> _Terms:
        s = self.sigma_s if np.isscalar(extra_var) and extra_var == 0.0 else np.sqrt(
            self.sigma_s ** 2 + extra_var)
        A = self._A(d)
        al, be = e / s, (e - A) / s
        logD = _log_diff_ndtr(al, be)
        nll = np.log(A) - logD
        pa = np.exp(-0.5 * al * al - _LOG_SQRT_2PI - logD)  # phi(al) / D
        pb = np.exp(-0.5 * be * be - _LOG_SQRT_2PI - logD)
        k = (pa - pb) / s  # d log f / d e
        g_e = -k
        h = k * k + (al * pa - be * pb) / (s * s)
        g_A = 1.0 / A - pb / s
        g_d = g_A * _SQRT12 * self.sigma_p
        return nll, g_e, g_d, np.maximum(h, 1e-12 / (s * s + A * A))

    def score(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> np.ndarray:
        s = np.sqrt(self.sigma_s ** 2 + extra_var)
        A = self._A(d)
        al, be = e / s, (e - A) / s

        def psi(x: np.ndarray) -> np.ndarray:
            return x * special.ndtr(x) + np.exp(-0.5 * x * x - _LOG_SQRT_2PI)

        F = (s / A) * (psi(al) - psi(be))
        return _normal_score(F)

    def mean(self, d: np.ndarray) -> np.ndarray:
        return 0.5 * self._A(d)

    def median(self, d: np.ndarray) -> np.ndarray:
        return 0.5 * self._A(d)

    def variance(self, d: np.ndarray) -> np.ndarray:
        A = self._A(d)
        return A * A / 12.0 + self.sigma_s ** 2


class StudentT:
    """Location-scale Student-t of std `std` and `dof` degrees of freedom (inf: Gaussian);
    independent of d. Curvature: the t's Fisher information (its nll is not convex)."""

    name = "student-t"

    def __init__(self, std: float, dof: float = math.inf, sensing_floor: float = 1e-4) -> None:
        self.std = max(float(std), float(sensing_floor))
        self.dof = float(dof)
        nu = self.dof
        self.gaussian = not math.isfinite(nu) or nu > 1e6
        self.a = self.std if self.gaussian else self.std * math.sqrt((nu - 2.0) / nu)
        if self.gaussian:
            self._c = math.log(self.a) + _LOG_SQRT_2PI
            self._h = 1.0 / self.a ** 2
        else:
            self._c = (math.log(self.a) + 0.5 * math.log(nu * math.pi)
                       + special.gammaln(nu / 2.0) - special.gammaln((nu + 1.0) / 2.0))
            self._h = (nu + 1.0) / ((nu + 3.0) * self.a ** 2)

    def terms(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> _Terms:
        e = np.asarray(e, float)
        zero = np.zeros_like(e)
        if not (np.isscalar(extra_var) and extra_var == 0.0):
            return self._terms_wider(e, np.asarray(extra_var, float))
        if self.gaussian:
            a2 = self.a ** 2
            return self._c + 0.5 * e * e / a2, e / a2, zero, np.full_like(e, self._h)
        nu, a2 = self.dof, self.a ** 2
        q = nu * a2 + e * e
        nll = self._c + 0.5 * (nu + 1.0) * np.log1p(e * e / (nu * a2))
        return nll, (nu + 1.0) * e / q, zero, np.full_like(e, self._h)

    def _terms_wider(self, e: np.ndarray, extra_var: _Var) -> _Terms:
        """terms with extra Gaussian variance: the t's scale widened to the summed variance
        (a t convolved with a Gaussian is not a t; its variance and tail are kept)."""
        nu = self.dof
        if self.gaussian:
            a2 = self.a ** 2 + extra_var
            return (0.5 * np.log(a2) + _LOG_SQRT_2PI + 0.5 * e * e / a2, e / a2,
                    np.zeros_like(e), 1.0 / a2 + np.zeros_like(e))
        a2 = self.a ** 2 + extra_var * (nu - 2.0) / nu
        c = self._c + 0.5 * np.log(a2 / self.a ** 2)
        nll = c + 0.5 * (nu + 1.0) * np.log1p(e * e / (nu * a2))
        h = (nu + 1.0) / ((nu + 3.0) * a2)
        return nll, (nu + 1.0) * e / (nu * a2 + e * e), np.zeros_like(e), h + np.zeros_like(e)

    def score(self, e: np.ndarray, d: np.ndarray, extra_var: _Var = 0.0) -> np.ndarray:
        e = np.asarray(e, float)
        if self.gaussian:
            return e / np.sqrt(self.std ** 2 + extra_var)
        scale = np.sqrt(self.a ** 2 + extra_var * (self.dof - 2.0) / self.dof)
        return _normal_score(special.stdtr(self.dof, e / scale))

    def mean(self, d: np.ndarray) -> np.ndarray:
        return np.zeros_like(np.asarray(d, float))

    median = mean

    def variance(self, d: np.ndarray) -> np.ndarray:
        return np.full_like(np.asarray(d, float), self.std ** 2)


def likelihood_for(noise: NoiseSpec | None, sensing_floor: float = 1e-4) -> Likelihood:
    """The per-TOA likelihood of a scenario's NoiseSpec (see the module docstring)."""
    if noise is None:
        raise ValueError("likelihood_for: the tracker needs the scenario's noise model "
                         "(TrackerSetup.noise is None)")
    if noise.model == "paper":
        cls = SkewNormal if noise.distribution == "half-normal" else UniformMultipath
        return cls(noise.sigma_p, noise.sigma_s, sensing_floor)
    if noise.model == "uwb":
        from ..noise_models import UwbNoise

        u = noise.uwb if noise.uwb is not None else UwbNoise()
        std = math.sqrt(u.jitter_std ** 2 + u.bias_std ** 2)
        if u.jitter == "gaussian":
            dof = math.inf
        elif u.jitter == "student-t":
            dof = u.jitter_dof
        else:  # a 2 % tail 3x wider: kurtosis of a t with about 5 dof (a CHOICE)
            dof = 5.0
        return StudentT(std, dof, sensing_floor)
    raise ValueError(f"likelihood_for: no likelihood for noise model {noise.model!r}")
