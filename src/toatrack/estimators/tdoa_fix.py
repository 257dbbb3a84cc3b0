"""The classic TDOA fix of one emitter from its anchors' TOAs: closed form (spherical
interpolation) then Gauss-Newton, with a covariance estimated from the residuals (the
Kalman baseline's step 1; also the multi-target birth's and fusion's gate's fix)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model import ToaSample

_COND_MAX = 1e12  # (J^T J) condition number above which a fix counts as ill-conditioned


# --------------------------------------------------------------------------- TDOA fix


@dataclass
class TdoaFix:
    """Result of one TDOA least-squares fix."""

    ok: bool
    position: np.ndarray | None = None  # (m,)
    covariance: np.ndarray | None = None  # (m, m), position block
    offset: float = 0.0  # b = c (t0 - reference) in metres
    iterations: int = 0  # Gauss-Newton iterations
    residual_rms: float = math.nan  # metres
    sigma2: float = math.nan  # residual variance used for the covariance (m^2)
    detail: str = ""


def tdoa_fix(anchors: np.ndarray, ranges: np.ndarray, *, init: np.ndarray | None = None,
             max_iterations: int = 10, tolerance: float = 1e-10,
             fix_variance_floor: float = 1e-8, fallback_variance: float = 1.0) -> TdoaFix:
    """Locate an emitter of unknown emission time from pseudo-ranges.

    anchors: (N, m) receiver positions; ranges: (N,) r_i = c (toa_i - ref) in metres,
    modelled as |x_i - y| + b with unknown b. `init` (m,) is used to start Gauss-Newton if
    the closed form is unavailable (N = m + 1). `fallback_variance` is sigma^2 when the
    residuals carry no degrees of freedom (N = m + 1).
    """
    x = np.asarray(anchors, dtype=float)
    r = np.asarray(ranges, dtype=float)
    n, m = x.shape
    if n < m + 1:
        return TdoaFix(False, detail=f"{n} anchors, need >= {m + 1}")
    if not np.all(np.isfinite(r)):
        return TdoaFix(False, detail="non-finite TOA")
    # Work relative to the anchor centroid (conditioning of the closed form).
    centre = x.mean(axis=0)
    xc = x - centre
    scale = max(float(np.max(np.linalg.norm(xc, axis=1))), 1e-9)

    if n >= m + 2:
        a = np.hstack([2.0 * xc, -2.0 * r[:, None], np.ones((n, 1))])
        rhs = np.sum(xc * xc, axis=1) - r * r
        sol, _, rank, _ = np.linalg.lstsq(a, rhs, rcond=None)
        if rank < m + 2:
            if init is None:
                return TdoaFix(False, detail="degenerate anchor geometry (closed form rank "
                               f"{rank} < {m + 2})")
            y = np.asarray(init, dtype=float) - centre
            b = float(np.median(r - np.linalg.norm(xc - y, axis=1)))
        else:
            y, b = sol[:m], float(sol[m])
    else:
        if init is None:
            return TdoaFix(False, detail=f"{n} anchors and no prior to start from")
        y = np.asarray(init, dtype=float) - centre
        b = float(np.median(r - np.linalg.norm(xc - y, axis=1)))

    # Gauss-Newton on the residuals r_i - |x_i - y| - b over theta = (y, b).
    iterations = 0
    jac = None
    for _ in range(max_iterations):
        diff = y - xc
        d = np.maximum(np.linalg.norm(diff, axis=1), 1e-12 * scale)
        res = r - d - b
        jac = np.hstack([diff / d[:, None], np.ones((n, 1))])
        step, *_ = np.linalg.lstsq(jac, res, rcond=None)
        if not np.all(np.isfinite(step)):
            return TdoaFix(False, iterations=iterations, detail="Gauss-Newton diverged")
        y = y + step[:m]
        b += float(step[m])
        iterations += 1
        if float(np.linalg.norm(step)) <= tolerance * (scale + abs(b) + 1.0):
            break
    diff = y - xc
    d = np.maximum(np.linalg.norm(diff, axis=1), 1e-12 * scale)
    res = r - d - b
    jac = np.hstack([diff / d[:, None], np.ones((n, 1))])
    jtj = jac.T @ jac
    cond = np.linalg.cond(jtj)
    if not np.isfinite(cond) or cond > _COND_MAX:
        return TdoaFix(False, iterations=iterations,
                       detail=f"ill-conditioned fix (cond {cond:.3g})")
    if not (np.all(np.isfinite(y)) and math.isfinite(b)):
        return TdoaFix(False, iterations=iterations, detail="non-finite fix")
    dof = n - m - 1
    rss = float(res @ res)
    sigma2 = max(rss / dof, fix_variance_floor) if dof > 0 else max(fallback_variance,
                                                                     fix_variance_floor)
    cov = sigma2 * np.linalg.inv(jtj)[:m, :m]
    cov = 0.5 * (cov + cov.T)
    return TdoaFix(True, position=y + centre, covariance=cov, offset=b, iterations=iterations,
                   residual_rms=math.sqrt(rss / n), sigma2=sigma2)


def fix_from_samples(samples: Sequence[ToaSample], signal_speed: float, *,
                     range_scale: float = 1.0, **kwargs: Any) -> tuple[TdoaFix, int]:
    """TDOA fix from the anchor samples of one emitter; returns (fix, anchors used).

    Only samples with a known receiver position (anchors) are used; a receiver appearing
    twice counts once (the first sample).
    """
    seen: set[str] = set()
    pos, toa = [], []
    for s in samples:
        if s.receiver_position is None or s.receiver in seen:
            continue
        seen.add(s.receiver)
        pos.append(np.asarray(s.receiver_position, dtype=float))
        toa.append(float(s.toa))
    if not pos:
        return TdoaFix(False, detail="no anchor samples"), 0
    t = np.asarray(toa)
    ranges = signal_speed * (t - t.min()) / range_scale
    return tdoa_fix(np.vstack(pos), ranges, **kwargs), len(pos)
