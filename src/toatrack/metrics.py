"""Accuracy and timing metrics, one definition for `simulate` JSON and `summary.json`.

RMSE = sqrt(mean over runs and epochs of the squared position error) (design.md §6).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike


def rmse(errors_sq: Sequence[float] | np.ndarray) -> float | None:
    """Root of the mean of squared errors; None when there is nothing to average."""
    a = np.asarray(errors_sq, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return float(math.sqrt(a.mean()))


def squared_errors(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-row squared Euclidean error of (..., m) arrays."""
    d = np.asarray(estimates, dtype=float) - np.asarray(truth, dtype=float)
    return np.sum(d * d, axis=-1)


def capture_epoch(ranges: Sequence[float | None] | np.ndarray, radius: float) -> int | None:
    """First epoch whose true range is within the capture radius, None if never."""
    for j, r in enumerate(ranges):
        if r is not None and np.isfinite(r) and r <= radius:
            return j
    return None


def percentile_ms(seconds: Sequence[float] | np.ndarray, q: float) -> float | None:
    a = np.asarray(seconds, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return float(np.percentile(a, q) * 1e3)


def accuracy_block(target_sq: np.ndarray, mobile_sq: np.ndarray, capture: int | None,
                   final_range: float | None, solve_s: Sequence[float] | np.ndarray) -> dict:
    """The metric keys shared by simulate and launch (design.md §6)."""
    return {
        "target_rmse_m": rmse(target_sq),
        "mobile_rmse_m": rmse(mobile_sq),
        "capture_epoch": capture,
        "final_range_m": None if final_range is None else float(final_range),
        "solve_ms_p50": percentile_ms(solve_s, 50),
        "solve_ms_p95": percentile_ms(solve_s, 95),
    }


def nees(error: ArrayLike, cov: ArrayLike | None) -> float | None:
    """Normalised estimation error squared e' C^-1 e: how many (squared) sigmas of the
    tracker's own covariance the error is. None without a covariance, or with one that is
    not positive definite (an honest tracker never reports that)."""
    if cov is None:
        return None
    c = np.asarray(cov, dtype=float)
    e = np.asarray(error, dtype=float).ravel()
    if c.shape != (e.size, e.size) or not np.all(np.isfinite(c)) or not np.all(np.isfinite(e)):
        return None
    try:
        chol = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        return None
    z = np.linalg.solve(chol, e)
    return float(z @ z)
