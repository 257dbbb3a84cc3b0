"""Scoring a track of a recorded flight against its truth (the benchmark's protocol).

Protocol (issue 16): the track starts at takeoff (truth above 0.3 m) from a prior-free
fix; it is scored from takeoff + 3 s to landing (the last time above 0.3 m). Per flight:

* 3-D RMSE, 95th percentile of the 3-D error, x/y/z RMSE (metres), over every output row
  (one per pair) in the window;
* divergence: RMSE > 1 m;
* acquisition: the time from takeoff until the error first falls below 0.5 m and stays
  below 1 m for the next 3 s (None: never);
* NEES: the position's normalised estimation error squared, averaged over one sample per
  second (the errors are correlated over about a second: a CHOICE that makes the samples
  roughly independent); "in band" if that average lies in the two-sided 95 % interval of
  a chi-square with 3N degrees of freedom divided by N (N samples);
* cost: CPU seconds per pair and the real-time factor (flight duration / CPU time).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from .estimators.tdoa_pairs import Output
from .flights import Flight

SETTLE_S = 3.0  # scoring starts this long after takeoff
DIVERGED_M = 1.0
ACQUIRED_M = 0.5


def nees_band(n: int, dim: int = 3, level: float = 0.95) -> tuple[float, float]:
    """The two-sided `level` interval of the mean of n chi-square(dim) samples."""
    lo = stats.chi2.ppf((1 - level) / 2, dim * n) / n
    hi = stats.chi2.ppf(1 - (1 - level) / 2, dim * n) / n
    return float(lo), float(hi)


def acquisition_time(t: np.ndarray, err: np.ndarray, takeoff: float,
                     hold_s: float = SETTLE_S) -> float | None:
    """Seconds from takeoff until err < ACQUIRED_M and then < DIVERGED_M for hold_s."""
    below = np.flatnonzero(err < ACQUIRED_M)
    bad = np.flatnonzero(err >= DIVERGED_M)
    for i in below:
        later_bad = bad[bad > i]
        if later_bad.size == 0 or t[later_bad[0]] > t[i] + hold_s:
            return float(t[i] - takeoff)
    return None


def score(flight: Flight, out: Output, takeoff: float, landing: float) -> dict:
    """Every figure of one tracked flight (module docstring); NaNs as None."""
    if flight.truth is None:
        raise ValueError(f"{flight.name}: no truth to score against")
    t0, t1 = takeoff + SETTLE_S, landing
    truth = flight.truth.at(out.t)
    e = out.position - truth
    err = np.linalg.norm(e, axis=1)
    w = (out.t >= t0) & (out.t <= t1)
    res: dict = {"flight": flight.name, "mode": flight.mode, "pairs": len(flight.pairs),
                 "rate_hz": flight.rate, "takeoff_s": takeoff, "landing_s": landing,
                 "scored_s": max(t1 - t0, 0.0), "rows": int(w.sum())}
    if not w.any():
        res.update(rmse=None, diverged=True)
        return res
    ew = e[w]
    rmse = math.sqrt(float(np.mean(np.sum(ew * ew, 1))))
    xyz = np.sqrt(np.mean(ew * ew, 0))
    # NEES at one sample per second
    tw = out.t[w]
    picks = np.searchsorted(tw, np.arange(tw[0], tw[-1], 1.0))
    nees = []
    for i in picks:
        C = out.covariance[w][i]
        try:
            nees.append(float(ew[i] @ np.linalg.solve(C, ew[i])))
        except np.linalg.LinAlgError:
            nees.append(math.inf)
    nees_mean = float(np.mean(nees)) if nees else math.nan
    lo, hi = nees_band(len(nees)) if nees else (math.nan, math.nan)
    acq = acquisition_time(out.t, err, takeoff)
    duration = float(out.t[-1] - out.start) if len(out.t) else 0.0
    res.update(
        rmse=rmse, p95=float(np.percentile(err[w], 95)), rmse_x=float(xyz[0]),
        rmse_y=float(xyz[1]), rmse_z=float(xyz[2]), max_err=float(err[w].max()),
        diverged=bool(rmse > DIVERGED_M), acquisition_s=acq,
        acquired=acq is not None and acq <= 2.0, nees=nees_mean, nees_band=[lo, hi],
        nees_samples=len(nees), nees_in_band=bool(lo <= nees_mean <= hi),
        cpu_us_per_pair=1e6 * out.cpu_s / max(out.pairs, 1),
        realtime_factor=duration / out.cpu_s if out.cpu_s > 0 else None,
        rejected=dict(out.rejected), restarts=len(out.restarts), used=out.used)
    return res
