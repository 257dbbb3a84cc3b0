"""The particle filter's likelihood of one emission: the TOAs of one emitter at every
particle with its unknown emission time integrated out (skew-normal noise: a few Newton
steps to the integrand's mode, then a trapezoid rule; uniform noise: a midpoint rule on
the exact support). See the `pf` module docstring for the model."""

from __future__ import annotations

import math

import numpy as np
from scipy import special

_LOG_2PI = math.log(2.0 * math.pi)

_TAIL = -30.0  # below: the asymptotic forms (ndtr underflows near -37)
_ONE = 8.3  # Phi(z) = 1 in double precision above (1 - Phi(8.3) < 2^-53)


def _log_ndtr(z: np.ndarray) -> np.ndarray:
    """log Phi(z): log(ndtr) (half the cost of scipy's log_ndtr), log_ndtr in the far
    left tail."""
    z = np.asarray(z, float)
    with np.errstate(divide="ignore"):
        out = np.log(special.ndtr(z))
    tail = z < _TAIL
    if tail.any():
        out[tail] = special.log_ndtr(z[tail])
    return out


def _mills(z: np.ndarray) -> np.ndarray:
    """phi(z) / Phi(z), with its asymptote -z - 1/z ... in the far left tail."""
    z = np.asarray(z, float)
    zc = np.maximum(z, _TAIL)
    out = np.exp(-0.5 * zc * zc) / (math.sqrt(2.0 * math.pi) * special.ndtr(zc))
    tail = z < _TAIL
    if tail.any():
        zt = z[tail]
        out[tail] = -zt / (1.0 - 1.0 / (zt * zt) + 3.0 / zt**4)
    return out


def marginal_loglik(a: np.ndarray, d: np.ndarray, *, sigma_p: float, sigma_s: float,
                    distribution: str, b_mean: float, b_std: float, points: int = 16,
                    newton_steps: int = 4) -> np.ndarray:
    """log of  integral N(b; b_mean, b_std^2) prod_i f(a_i - b; d_i) db  per particle.

    a: (P, N) measured pseudo-range minus distance (r_i - d_i) of each row; d: (P, N)
    distances. f is the residual density of one TOA (half-normal x d + Gaussian, or the
    uniform variant). b_std = 0: b known (= b_mean), no integral."""
    a = np.asarray(a, float)
    d = np.asarray(d, float)
    if distribution == "uniform":
        return _loglik_uniform(a, d, sigma_p, sigma_s, b_mean, b_std, points)
    w2 = d * d * sigma_p**2 + sigma_s**2
    lam = d * sigma_p / (sigma_s * np.sqrt(w2))
    const = np.sum(math.log(2.0) - 0.5 * np.log(w2) - 0.5 * _LOG_2PI, axis=1)
    if b_std <= 0.0:
        e = a - b_mean
        return const + np.sum(-0.5 * e * e / w2 + _log_ndtr(lam * e), axis=1)
    # Gaussian part in b: -0.5 sum (a_i - b)^2 / w_i^2 - 0.5 (b - b_mean)^2 / b_std^2
    iw = 1.0 / w2
    p0 = 1.0 / b_std**2
    h = iw.sum(axis=1) + p0
    mu = (np.sum(a * iw, axis=1) + b_mean * p0) / h
    quad = np.sum(a * a * iw, axis=1) + b_mean * b_mean * p0 - h * mu * mu
    const = const - 0.5 * quad - 0.5 * math.log(2.0 * math.pi * b_std**2)
    # mode of g(b) = -0.5 h (b - mu)^2 + sum log Phi(lam (a - b)) (concave), by Newton
    b = np.minimum(mu, a.min(axis=1))
    for _ in range(newton_steps):
        z = lam * (a - b[:, None])
        m = _mills(z)
        g1 = -h * (b - mu) - np.sum(lam * m, axis=1)
        g2 = -h - np.sum(lam * lam * m * (z + m), axis=1)
        b = b - g1 / g2
    curv = _curvature(a, lam, h, b)
    # right of the mode the curvature only grows: the mode's scale bounds the decay; left
    # of it the curvature falls towards h: take the scale where it is two mode scales out
    s_right = 1.0 / np.sqrt(curv)
    s_left = 1.0 / np.sqrt(_curvature(a, lam, h, b - 2.0 * s_right))
    half = max(points // 2, 2)
    t = np.linspace(0.0, 7.0, half + 1)[1:]  # nodes beyond the mode, in units of the scale
    dt = t[1] - t[0]
    nodes = np.concatenate([b[:, None] - s_left[:, None] * t[::-1],
                            b[:, None], b[:, None] + s_right[:, None] * t], axis=1)
    wts = np.concatenate([np.repeat(s_left[:, None] * dt, half, axis=1),
                          (0.5 * (s_left + s_right) * dt)[:, None],
                          np.repeat(s_right[:, None] * dt, half, axis=1)], axis=1)
    wts[:, 0] *= 0.5
    wts[:, -1] *= 0.5
    # rows whose CDF factor is 1 to double precision at every node add nothing: skip them
    keep = (lam * (a - nodes[:, -1:])).min(axis=0) < _ONE
    lk, ak = lam[:, keep], a[:, keep]
    g = (-0.5 * h[:, None] * (nodes - mu[:, None]) ** 2
         + _log_ndtr(lk[:, None, :] * (ak[:, None, :] - nodes[:, :, None])).sum(axis=2))
    return const + special.logsumexp(g, b=wts, axis=1)


def _curvature(a: np.ndarray, lam: np.ndarray, h: np.ndarray, b: np.ndarray) -> np.ndarray:
    """-g''(b) of the emission-time integrand's log (see marginal_loglik)."""
    z = lam * (a - b[:, None])
    m = _mills(z)
    return h + np.sum(lam * lam * m * (z + m), axis=1)


def _loglik_uniform(a: np.ndarray, d: np.ndarray, sigma_p: float, sigma_s: float,
                    b_mean: float, b_std: float, points: int) -> np.ndarray:
    """The uniform variant: f(e; d) = (F(e) - F(e - A)) / A, A = sqrt(12) sigma_p d, F the
    CDF of U[-hs, hs], hs = sqrt(3) sigma_s; supported on e in [-hs, A + hs]."""
    hs = math.sqrt(3.0) * sigma_s
    A = math.sqrt(12.0) * sigma_p * d

    def logf(e: np.ndarray) -> np.ndarray:  # e (..., N) with A broadcast
        F = np.clip((e + hs) / (2.0 * hs), 0.0, 1.0)
        Fa = np.clip((e - Ae + hs) / (2.0 * hs), 0.0, 1.0)
        small = Ae < 1e-12 * max(hs, 1e-300)
        dens = np.where(small, ((e >= -hs) & (e <= hs)) / (2.0 * hs),
                        (F - Fa) / np.maximum(Ae, 1e-300))
        with np.errstate(divide="ignore"):
            return np.log(dens)

    if b_std <= 0.0:
        Ae = A
        return logf(a - b_mean).sum(axis=1)
    lo = np.max(a - A - hs, axis=1)
    hi = np.min(a + hs, axis=1)
    width = hi - lo
    ok = width > 0
    n = max(points, 2)
    frac = (np.arange(n) + 0.5) / n
    nodes = lo[:, None] + np.where(ok, width, 0.0)[:, None] * frac[None]
    Ae = A[:, None, :]
    lf = logf(a[:, None, :] - nodes[:, :, None]).sum(axis=2)
    lf += -0.5 * ((nodes - b_mean) / b_std) ** 2 - 0.5 * math.log(2.0 * math.pi * b_std**2)
    with np.errstate(divide="ignore"):
        out = special.logsumexp(lf, axis=1) + np.log(np.where(ok, width, 0.0) / n)
    return np.where(ok, out, -np.inf)
