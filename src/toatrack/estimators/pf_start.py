"""The particle filter's start without a prior: a cloud that covers the likelihood.

Why: the first release drew the start around the SDP fix (a Gaussian of 1.5 m) and refit
it to its weighted particles. When the fix was far from the likelihood's mode (a 3-D hall:
16 m off), no particle came near the mode, one particle took all the weight, and the refit
collapsed the cloud onto it: the filter started 14 m off reporting sigma 0.02 m.

Now (`start_cloud`): a uniform scan of the plausible region and the SDP fix give start
points; a local ascent of the log-likelihood from each (a batched compass search) finds
the modes; the proposal is a
mixture of one Gaussian per mode (its Laplace covariance, doubled) and a defensive uniform
component over the region. Importance weights likelihood / proposal under a flat prior
then make the cloud the likelihood's own shape, several modes included, so its covariance
covers its error.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy import special

LogLik = Callable[[np.ndarray], np.ndarray]  # (P, m) positions -> (P,) log-likelihood

_LOG_2PI = math.log(2.0 * math.pi)
DEFENSIVE = 0.1  # the uniform component's share of the proposal
STARTS = 3  # best points of the uniform scan that seed a local ascent (beside the fix)
MODE_WINDOW = 20.0  # modes within this much log-likelihood of the best one are kept


def _ascend(loglik: LogLik, starts: np.ndarray, scale: float, tol: float = 0.005,
            iterations: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of the log-likelihood from every start at once (a compass search: each
    round tries +-step on every axis for every start in one batch, moves to the best
    improvement or halves that start's step). Returns (points, log-likelihoods)."""
    Y = np.array(starts, dtype=float)
    S, m = Y.shape
    f = loglik(Y)
    f = np.where(np.isfinite(f), f, -np.inf)
    step = np.full(S, float(scale))
    dirs = np.vstack([np.eye(m), -np.eye(m)])
    for _ in range(iterations):
        active = step >= tol
        if not active.any():
            break
        cand = Y[active, None, :] + step[active, None, None] * dirs[None]
        fc = loglik(cand.reshape(-1, m)).reshape(-1, len(dirs))
        fc = np.where(np.isfinite(fc), fc, -np.inf)
        k = np.argmax(fc, axis=1)
        best = fc[np.arange(len(k)), k]
        idx = np.flatnonzero(active)
        up = best > f[idx]
        Y[idx[up]] = cand[np.flatnonzero(up), k[up]]
        f[idx[up]] = best[up]
        step[idx[~up]] *= 0.5
    return Y, f


def _laplace_cov(loglik: LogLik, y: np.ndarray, floor: float, cap: float) -> np.ndarray:
    """Inverse of the negative Hessian of the log-likelihood at y (central differences,
    one batch), eigenvalues clipped to [floor^2, cap^2]."""
    m = len(y)
    h = 0.05 * max(floor, 1e-3) + 0.02
    pts = [y]
    for i in range(m):
        for j in range(i, m):
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                p = y.copy()
                p[i] += si * h
                p[j] += sj * h
                pts.append(p)
    v = loglik(np.array(pts))
    H = np.zeros((m, m))
    k = 1
    for i in range(m):
        for j in range(i, m):
            pp, pm, mp, mm = v[k:k + 4]
            H[i, j] = H[j, i] = (pp - pm - mp + mm) / (4.0 * h * h)
            k += 4
    if not np.all(np.isfinite(H)):
        return cap**2 * np.eye(m)
    w, U = np.linalg.eigh(-0.5 * (H + H.T))
    var = np.where(w > 0, 1.0 / np.maximum(w, 1e-300), cap**2)
    var = np.clip(var, floor**2, cap**2)
    return (U * var) @ U.T


def _distinct(points: list[np.ndarray], lls: list[float], sep: float) -> list[int]:
    """Indices of the best points, greedily, none within `sep` of a better one."""
    keep: list[int] = []
    for i in np.argsort(lls)[::-1]:
        if all(np.linalg.norm(points[i] - points[k]) >= sep for k in keep):
            keep.append(int(i))
    return keep


def start_cloud(loglik: LogLik, fix: np.ndarray | None, region: tuple[np.ndarray, np.ndarray],
                n: int, rng: np.random.Generator, spread: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n particles of a start with a flat prior: (positions (n, m), their log-likelihood,
    the log density of the proposal they were drawn from). `spread` (m) is the scale of
    the first ascent steps and the largest Laplace std allowed."""
    lo, hi = (np.asarray(c, float) for c in region)
    m = len(lo)
    scan = lo + rng.random((n, m)) * (hi - lo)
    ll_scan = loglik(scan)
    ok = np.isfinite(ll_scan)
    starts = [scan[i] for i in np.argsort(np.where(ok, ll_scan, -np.inf))[::-1][:STARTS]
              if ok[i]]
    if fix is not None:
        starts.insert(0, np.asarray(fix, float))
    modes: list[np.ndarray] = []
    lls: list[float] = []
    if starts:
        ys, vs = _ascend(loglik, np.array(starts), spread)
        modes = [y for y, v in zip(ys, vs, strict=True) if math.isfinite(v)]
        lls = [float(v) for v in vs if math.isfinite(v)]
    comps: list[tuple[np.ndarray, np.ndarray]] = []
    if modes:
        best = max(lls)
        keep = [i for i in _distinct(modes, lls, 0.5 * spread) if lls[i] >= best - MODE_WINDOW]
        comps = [(modes[i], 2.0 * _laplace_cov(loglik, modes[i], 0.05, 2.0 * spread))
                 for i in keep]
    share = DEFENSIVE if comps else 1.0
    counts = rng.multinomial(n, [share] + [(1.0 - share) / max(len(comps), 1)] * len(comps))
    parts = [lo + rng.random((counts[0], m)) * (hi - lo)]
    for (mu, cov), c in zip(comps, counts[1:], strict=True):
        parts.append(mu + rng.standard_normal((c, m)) @ np.linalg.cholesky(cov).T)
    Y = np.vstack(parts)
    lq = _log_mixture(Y, lo, hi, share, comps)
    return Y, loglik(Y), lq


def _log_mixture(Y: np.ndarray, lo: np.ndarray, hi: np.ndarray, share: float,
                 comps: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """log of the proposal's density: share x uniform(region) + the Gaussians equally."""
    inside = np.all((Y >= lo) & (Y <= hi), axis=1)
    with np.errstate(divide="ignore"):
        terms = [np.where(inside, math.log(share) - float(np.sum(np.log(hi - lo))), -np.inf)]
    for mu, cov in comps:
        L = np.linalg.cholesky(cov)
        u = np.linalg.solve(L, (Y - mu).T).T
        terms.append(math.log((1.0 - share) / len(comps)) - 0.5 * np.sum(u * u, axis=1)
                     - 0.5 * len(mu) * _LOG_2PI - float(np.sum(np.log(np.diag(L)))))
    return special.logsumexp(np.stack(terms), axis=0)
