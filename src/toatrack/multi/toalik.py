"""The likelihood of one TOA given a track, for association: the scenario's exact TOA
noise (estimators/likelihood.py) with the track's prediction and its emission offset
integrated out.

A TOA of track t at receiver i, in the distance domain and from the epoch's nominal time,
is rho = b_t + d_i + e: b_t = c (t_emit - T_j) ~ N(0, (c sigma_e)^2) the emission offset,
common to all receivers of that emission, d_i the distance from the predicted position
(variance u_i' P u_i along the line of sight), e the range error of the noise model at d_i.
The offset is integrated out in two steps (`offset_posterior`):

1. without any assignment, the marginal likelihood of b_t over every receiver's TOAs, each
   receiver a mixture (missed, or one of its TOAs, the rest clutter of density lambda),
       L(b) = sum_i log[(1 - Pd) + Pd sum_k g_ik(b) / lambda] + log N(b; 0, (c sigma_e)^2),
   is maximised over b (every row's implied offset is a candidate; the best is refined),
   and its curvature gives N(b_hat, s_b^2);
2. each row's density is then the noise density convolved with N(0, u'Pu + s_b^2)
   (`logpdf`: exact for the paper's skew-normal and uniform-multipath models, whose
   convolution with a Gaussian stays in closed form; a scale-inflated t for the uwb model).

`evidence` is the ratio p(rows | a target emitted) / p(rows | all clutter) of a track's
rows, the offset integrated by Laplace's method: what the existence probability is
updated with.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special

from ..estimators.likelihood import Likelihood, SkewNormal, StudentT, UniformMultipath

_LOG2 = math.log(2.0)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_SQRT12 = math.sqrt(12.0)


def logpdf(lik: Likelihood, e: np.ndarray, d: np.ndarray, extra_var: np.ndarray | float
           ) -> np.ndarray:
    """log density of the range error e at distance d with independent Gaussian variance
    `extra_var` added (prediction and offset uncertainty), vectorised."""
    e = np.asarray(e, dtype=float)
    d = np.asarray(d, dtype=float)
    if isinstance(lik, SkewNormal):
        s2 = lik.sigma_s ** 2 + extra_var
        a = lik.sigma_p * d
        w2 = a * a + s2
        w = np.sqrt(w2)
        lam = a / (np.sqrt(s2) * w)
        return _LOG2 - np.log(w) - _LOG_SQRT_2PI - 0.5 * e * e / w2 + special.log_ndtr(lam * e)
    if isinstance(lik, UniformMultipath):
        s = np.sqrt(lik.sigma_s ** 2 + extra_var)
        A = np.maximum(_SQRT12 * lik.sigma_p * d, 1e-3 * s)
        hi, lo = e / s, (e - A) / s
        diff = np.maximum(special.ndtr(hi) - special.ndtr(lo), 1e-300)
        return np.log(diff) - np.log(A)
    if isinstance(lik, StudentT):
        if lik.gaussian:
            v = lik.std ** 2 + extra_var
            return -0.5 * e * e / v - 0.5 * np.log(v) - _LOG_SQRT_2PI
        nu = lik.dof
        scale = np.sqrt(lik.a ** 2 + np.asarray(extra_var) * (nu - 2.0) / nu)
        return (special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2)
                - 0.5 * math.log(nu * math.pi) - np.log(scale)
                - 0.5 * (nu + 1) * np.log1p((e / scale) ** 2 / nu))
    v = lik.variance(d) + extra_var  # any other model: its first two moments
    r = e - lik.mean(d)
    return -0.5 * r * r / v - 0.5 * np.log(v) - _LOG_SQRT_2PI


def median_error(lik: Likelihood, d: np.ndarray) -> np.ndarray:
    return np.asarray(lik.median(d), dtype=float) * np.ones_like(d)


class OffsetPosterior:
    """N(b_hat, var) of one track's emission offset, its log marginal likelihood ratio."""

    __slots__ = ("b", "var", "log_evidence", "evaluations")

    def __init__(self, b: float, var: float, log_evidence: float, evaluations: int) -> None:
        self.b, self.var, self.log_evidence, self.evaluations = b, var, log_evidence, evaluations


def _mixture(lik: Likelihood, beta: np.ndarray, d: np.ndarray, v: np.ndarray, group: np.ndarray,
             n_groups: int, b: np.ndarray, pd: float, lam: float, prior_var: float
             ) -> np.ndarray:
    """L(b) of the module docstring at each candidate b (C,), rows (R,) in `group`s."""
    lp = logpdf(lik, beta[None, :] - b[:, None], d[None, :], v[None, :])
    g = np.exp(np.minimum(lp, 50.0)) * (pd / lam)
    per = np.zeros((len(b), n_groups))
    np.add.at(per.T, group, g.T)
    return np.log((1.0 - pd) + per).sum(axis=1) - 0.5 * b * b / prior_var


def offset_posterior(lik: Likelihood, beta: np.ndarray, d: np.ndarray, v: np.ndarray,
                     group: np.ndarray, n_groups: int, pd: float, lam: float,
                     prior_var: float, candidates: np.ndarray | None = None
                     ) -> OffsetPosterior | None:
    """The offset of one track from its candidate rows: `beta` = rho - d (implied offsets
    plus noise), `d` distances, `v` prediction variances along each row, `group` the
    receiver index of each row (module docstring, step 1). None without rows."""
    if len(beta) == 0:
        return None
    cand = beta - median_error(lik, d) if candidates is None else candidates
    cand = np.concatenate([cand, [0.0]])
    L = _mixture(lik, beta, d, v, group, n_groups, cand, pd, lam, prior_var)
    best = int(np.argmax(L))
    b0 = float(cand[best])
    width = 2.0 * math.sqrt(float(np.median(lik.variance(d) + v)))

    def neg(b: float) -> float:
        return -float(_mixture(lik, beta, d, v, group, n_groups, np.array([b]), pd, lam,
                               prior_var)[0])

    res = optimize.minimize_scalar(neg, bounds=(b0 - width, b0 + width), method="bounded",
                                   options={"xatol": 1e-3 * width + 1e-9})
    b = float(res.x) if res.fun <= -L[best] else b0
    h = max(1e-3 * width, 1e-6)
    Lb = np.array([b - h, b, b + h])
    f = _mixture(lik, beta, d, v, group, n_groups, Lb, pd, lam, prior_var)
    curv = -(f[0] - 2.0 * f[1] + f[2]) / (h * h)
    var = 1.0 / curv if curv > 1.0 / (100.0 * prior_var) else prior_var
    var = min(var, prior_var)
    log_ev = float(f[1]) + 0.5 * math.log(2.0 * math.pi * var) \
        - 0.5 * math.log(2.0 * math.pi * prior_var)
    return OffsetPosterior(b, var, log_ev, len(cand) + int(res.nfev) + 3)
