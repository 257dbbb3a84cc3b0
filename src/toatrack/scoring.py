"""The one scorer: truth joined with estimates, epoch by epoch, and the metrics of a run.

`Join` pairs each emitter's estimate with its truth whichever arrives first (the recording's
error series, the recorder's bookkeeping); `score_trace` / `score_run` lay one run out as
per-epoch arrays (`RunScore`, NaN where the data is missing); `summarize_runs` (simulate's
JSON block, over Monte Carlo runs) and `summarize_run` (summary.json, one live run) compute
design.md §6's keys and the extras from those arrays, so the two can only differ where
their data does.

Extras, where the estimates carry them: NEES (e' C^-1 e with the tracker's covariance C: its
mean is the dimension m for a consistent tracker) and the error of the SDP's prior-free fix
beside the tracker's.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from . import metrics
from .model import TARGET_ID, Estimate


class Trace(Protocol):
    """What `score_trace` reads of an offline run: a simulator.RunTrace (not imported: the
    simulator imports this module)."""

    @property
    def truth_target(self) -> np.ndarray: ...  # (E, m)

    @property
    def truth_mobiles(self) -> Mapping[str, np.ndarray]: ...  # id -> (E, m)

    @property
    def estimates(self) -> Sequence[Estimate]: ...  # one per epoch

    @property
    def statuses(self) -> list[str]: ...


@dataclass(frozen=True)
class Scored:
    """One emitter's estimate at one epoch against its truth."""

    epoch: int
    emitter: str
    error_m: float
    nees: float | None = None  # with the tracker's covariance, if it gave one
    sigma_m: float | None = None  # sqrt(trace C): the covariance's 1-sigma radius
    sdp_error_m: float | None = None  # |SDP fix - truth|, if the estimate carried the fix


def estimate_parts(est: Estimate) -> list[tuple[str, np.ndarray, np.ndarray | None,
                                                np.ndarray | None]]:
    """(emitter, position, covariance or None, SDP fix or None) of every emitter estimated."""
    out = [(est.target or TARGET_ID, np.asarray(est.position, dtype=float), est.position_cov,
            est.sdp_position)]
    for k, p in sorted(est.mobiles.items()):
        out.append((k, np.asarray(p, dtype=float), est.mobiles_cov.get(k),
                    est.sdp_mobiles.get(k)))
    return out


def sigma(cov: ArrayLike | None) -> float | None:
    """sqrt(trace C), the covariance's 1-sigma radius; None without a usable covariance."""
    if cov is None:
        return None
    tr = float(np.trace(np.asarray(cov, dtype=float)))
    return math.sqrt(tr) if math.isfinite(tr) and tr >= 0 else None


def score(epoch: int, emitter: str, position: ArrayLike, truth: ArrayLike,
          cov: ArrayLike | None = None, sdp: ArrayLike | None = None) -> Scored:
    """One pair: the error, its NEES and 1-sigma radius (with cov), the SDP fix's error."""
    p = np.asarray(position, dtype=float).ravel()
    t = np.asarray(truth, dtype=float).ravel()[: p.size]
    e = p - t
    sdp_err = None
    if sdp is not None:
        sdp_err = float(np.linalg.norm(np.asarray(sdp, dtype=float).ravel()[: p.size] - t))
    return Scored(int(epoch), emitter, float(np.linalg.norm(e)), metrics.nees(e, cov),
                  sigma(cov), sdp_err)


class Join:
    """Truth and estimates of one run by epoch, in any arrival order.

    `truth()` and `estimate()` return the pairs they complete. `history` bounds the epochs
    kept per emitter (the live recording); None keeps the whole run (summaries)."""

    def __init__(self, history: int | None = None) -> None:
        self.history = history
        self.truths: dict[str, OrderedDict[int, np.ndarray]] = {}
        self.estimates: OrderedDict[int, Estimate] = OrderedDict()

    def _trim(self, d: OrderedDict) -> None:
        if self.history is not None:
            while len(d) > self.history:
                d.popitem(last=False)

    def truth_at(self, emitter: str, epoch: int) -> np.ndarray | None:
        d = self.truths.get(emitter)
        return None if d is None else d.get(epoch)

    def latest_truth(self, emitter: str) -> np.ndarray | None:
        d = self.truths.get(emitter)
        return next(reversed(d.values())) if d else None

    def truth(self, epoch: int, emitter: str, position: ArrayLike) -> list[Scored]:
        epoch = int(epoch)
        p = np.asarray(position, dtype=float).ravel()
        d = self.truths.setdefault(emitter, OrderedDict())
        d[epoch] = p
        d.move_to_end(epoch)
        self._trim(d)
        est = self.estimates.get(epoch)
        if est is None:
            return []
        return [score(epoch, e, pos, p, cov, sdp) for e, pos, cov, sdp in estimate_parts(est)
                if e == emitter]

    def estimate(self, epoch: int, est: Estimate) -> list[Scored]:
        epoch = int(epoch)
        self.estimates[epoch] = est
        self.estimates.move_to_end(epoch)
        self._trim(self.estimates)
        out = []
        for e, pos, cov, sdp in estimate_parts(est):
            t = self.truth_at(e, epoch)
            if t is not None:
                out.append(score(epoch, e, pos, t, cov, sdp))
        return out


# --------------------------------------------------------------------------- one run


@dataclass
class RunScore:
    """One run laid out on epochs 0..E-1; NaN (or False) where the data is missing.

    Squared errors are NaN where an estimate or its truth is missing, and also where the
    estimate itself is not finite (`estimated` tells the two apart)."""

    mobiles: list[str]
    dimension: int
    target_truth: np.ndarray  # (E, m)
    target_est: np.ndarray  # (E, m)
    mobile_truth: np.ndarray  # (E, M, m)
    mobile_est: np.ndarray  # (E, M, m)
    estimated: np.ndarray  # (E,) bool: an estimate of this epoch exists
    target_sq: np.ndarray  # (E,)
    mobile_sq: np.ndarray  # (E, M)
    target_nees: np.ndarray  # (E,)
    mobile_nees: np.ndarray  # (E, M)
    target_sigma: np.ndarray  # (E,) sqrt(trace of the target covariance)
    sdp_target_sq: np.ndarray  # (E,)
    sdp_mobile_sq: np.ndarray  # (E, M)
    solve_s: np.ndarray  # (E,)
    solver_s: np.ndarray  # (E,)
    latency_s: np.ndarray  # (E,)
    statuses: list[str] = field(default_factory=list)  # of the estimates, in epoch order
    rejected: dict[str, int] = field(default_factory=dict)  # TOAs gated out, by reason

    @property
    def epochs(self) -> int:
        return len(self.estimated)

    @property
    def ranges(self) -> np.ndarray:
        """(E, M) true target-to-mobile range."""
        return np.linalg.norm(self.mobile_truth - self.target_truth[:, None, :], axis=2)

    @property
    def closest(self) -> np.ndarray:
        """(E,) the closest mobile's true range (NaN where no pair of truths is known)."""
        r = self.ranges
        if r.shape[1] == 0:
            return np.full(r.shape[0], np.nan)
        ok = np.isfinite(r)
        out = np.where(ok, r, np.inf).min(axis=1)
        out[~ok.any(axis=1)] = np.nan
        return out

    @property
    def last_truth_epoch(self) -> int:
        seen = np.flatnonzero(np.isfinite(self.target_truth).all(axis=1))
        return int(seen[-1]) if seen.size else -1


def _empty(epochs: int, mobiles: int, dim: int) -> dict:
    nan = np.nan
    return dict(
        target_truth=np.full((epochs, dim), nan), target_est=np.full((epochs, dim), nan),
        mobile_truth=np.full((epochs, mobiles, dim), nan),
        mobile_est=np.full((epochs, mobiles, dim), nan),
        estimated=np.zeros(epochs, dtype=bool),
        target_sq=np.full(epochs, nan), mobile_sq=np.full((epochs, mobiles), nan),
        target_nees=np.full(epochs, nan), mobile_nees=np.full((epochs, mobiles), nan),
        target_sigma=np.full(epochs, nan),
        sdp_target_sq=np.full(epochs, nan), sdp_mobile_sq=np.full((epochs, mobiles), nan),
        solve_s=np.full(epochs, nan), solver_s=np.full(epochs, nan),
        latency_s=np.full(epochs, nan),
    )


def _none_nan(x: float | None) -> float:
    return np.nan if x is None else float(x)


def _fill(a: dict, j: int, est: Estimate, target_truth: ArrayLike | None,
          mobile_truths: Sequence,
          mobiles: Sequence[str], latency_s: float | None) -> None:
    """Row j of the arrays from one estimate and the truths of its epoch."""
    dim = a["target_est"].shape[1]
    a["estimated"][j] = True
    a["target_est"][j] = np.asarray(est.position, dtype=float).ravel()[:dim]
    a["solve_s"][j] = est.solve_s
    a["solver_s"][j] = est.solver_s
    a["latency_s"][j] = _none_nan(latency_s)
    a["target_sigma"][j] = _none_nan(sigma(est.position_cov))
    if target_truth is not None:
        d = np.asarray(est.position, dtype=float).ravel()[:dim] - target_truth
        a["target_sq"][j] = float(np.sum(d * d))
        sc = score(j, TARGET_ID, est.position, target_truth, est.position_cov, est.sdp_position)
        a["target_nees"][j] = _none_nan(sc.nees)
        if sc.sdp_error_m is not None:
            a["sdp_target_sq"][j] = sc.sdp_error_m ** 2
    for i, (k, z) in enumerate(zip(mobiles, mobile_truths, strict=True)):
        p = est.mobiles.get(k)
        if p is None:
            continue
        a["mobile_est"][j, i] = np.asarray(p, dtype=float).ravel()[:dim]
        if z is None:
            continue
        d = np.asarray(p, dtype=float).ravel()[:dim] - z
        a["mobile_sq"][j, i] = float(np.sum(d * d))
        sc = score(j, k, p, z, est.mobiles_cov.get(k), est.sdp_mobiles.get(k))
        a["mobile_nees"][j, i] = _none_nan(sc.nees)
        if sc.sdp_error_m is not None:
            a["sdp_mobile_sq"][j, i] = sc.sdp_error_m ** 2


def _rejected(estimates: Iterable[Estimate]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in estimates:
        for why, n in e.rejected.items():
            out[why] = out.get(why, 0) + int(n)
    return dict(sorted(out.items()))


def score_trace(trace: Trace) -> RunScore:
    """An offline run (simulator.RunTrace): every epoch has its truth and its estimate."""
    y = np.asarray(trace.truth_target, dtype=float)
    epochs, dim = y.shape
    mobiles = list(trace.truth_mobiles)
    a = _empty(epochs, len(mobiles), dim)
    a["target_truth"][:] = y
    for i, k in enumerate(mobiles):
        a["mobile_truth"][:, i] = trace.truth_mobiles[k]
    for j, est in enumerate(trace.estimates):
        _fill(a, j, est, y[j], [trace.truth_mobiles[k][j] for k in mobiles], mobiles, None)
    return RunScore(mobiles=mobiles, dimension=dim, statuses=trace.statuses,
                    rejected=_rejected(trace.estimates), **a)


def score_run(truths: dict[str, dict[int, np.ndarray]], estimates: dict[int, Estimate],
              mobiles: Sequence[str], dimension: int, epochs: int | None = None,
              latency_s: dict[int, float] | None = None) -> RunScore:
    """A live run: truth per emitter and estimates by epoch, each possibly missing.

    epochs: the run's length; data of epochs outside 0..epochs-1 is left out (None: up to
    the last epoch seen)."""
    if epochs is None:
        seen = [max(d, default=-1) for d in truths.values()] + [max(estimates, default=-1)]
        epochs = max(seen, default=-1) + 1
    mobiles = list(mobiles)
    a = _empty(epochs, len(mobiles), dimension)
    target = truths.get(TARGET_ID, {})
    for j, p in target.items():
        if 0 <= j < epochs:
            a["target_truth"][j] = np.asarray(p, dtype=float).ravel()[:dimension]
    for i, k in enumerate(mobiles):
        for j, p in truths.get(k, {}).items():
            if 0 <= j < epochs:
                a["mobile_truth"][j, i] = np.asarray(p, dtype=float).ravel()[:dimension]
    inside = sorted(j for j in estimates if 0 <= j < epochs)
    lat = latency_s or {}
    for j in inside:
        _fill(a, j, estimates[j], target.get(j), [truths.get(k, {}).get(j) for k in mobiles],
              mobiles, lat.get(j))
    return RunScore(mobiles=mobiles, dimension=dimension,
                    statuses=[estimates[j].status for j in inside],
                    rejected=_rejected(estimates[j] for j in inside), **a)


# --------------------------------------------------------------------------- metrics


def _mean(x: np.ndarray) -> float | None:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def _nan_rms_curve(sq: np.ndarray) -> list[float | None]:
    """Per-epoch RMS over the rows of (rows, E) squared errors, ignoring non-finite
    entries; None where none is finite."""
    out = []
    for col in np.asarray(sq, dtype=float).T:
        ok = col[np.isfinite(col)]
        out.append(float(np.sqrt(ok.mean())) if ok.size else None)
    return out


def _nan_mean_curve(x: np.ndarray) -> list[float | None]:
    out = []
    for col in np.asarray(x, dtype=float).T:
        ok = col[np.isfinite(col)]
        out.append(float(ok.mean()) if ok.size else None)
    return out


def _within(nees: np.ndarray, dim: int, p: float = 0.95) -> float | None:
    """Share of the epochs whose NEES is below the chi-square(dim) p-quantile (p for a
    consistent tracker)."""
    a = np.asarray(nees, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    from scipy.stats import chi2

    return float(np.mean(a <= chi2.ppf(p, dim)))


TWO_SIGMA_NEES = 4.0  # the 2-sigma ellipse: NEES <= 2^2


def two_sigma_expected(dim: int) -> float:
    """Share of a consistent tracker's epochs inside its 2-sigma ellipse: the chi-square
    (dim) probability of NEES <= 4 (0.865 in 2-D, 0.739 in 3-D)."""
    from scipy.stats import chi2

    return float(chi2.cdf(TWO_SIGMA_NEES, dim))


def _within_2sigma(nees: np.ndarray) -> float | None:
    a = np.asarray(nees, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.mean(a <= TWO_SIGMA_NEES)) if a.size else None


def per_run_block(scores: Sequence[RunScore], seeds: Sequence[int],
                  capture_radius: float) -> list[dict]:
    """One row per run (so a diverged run shows without a custom driver): its seed,
    target RMSE, NEES mean, 2-sigma coverage and capture epoch."""
    rows = []
    for s, seed in zip(scores, seeds, strict=True):
        capture = metrics.capture_epoch(s.closest, capture_radius) if s.mobiles else None
        rows.append({"seed": int(seed), "target_rmse_m": metrics.rmse(s.target_sq),
                     "target_nees_mean": _mean(s.target_nees),
                     "target_nees_within_2sigma": _within_2sigma(s.target_nees),
                     "capture_epoch": capture})
    return rows


def consistency_block(scores: Sequence[RunScore]) -> dict:
    """The extras over runs and epochs: NEES of the tracker's covariance and the SDP fix's
    RMSE beside the tracker's (None where no estimate carried them)."""
    dim = scores[0].dimension if scores else 2
    t_nees = np.concatenate([s.target_nees for s in scores]) if scores else np.zeros(0)
    m_nees = (np.concatenate([s.mobile_nees.ravel() for s in scores]) if scores
              else np.zeros(0))
    sdp_t = np.concatenate([s.sdp_target_sq for s in scores]) if scores else np.zeros(0)
    sdp_m = (np.concatenate([s.sdp_mobile_sq.ravel() for s in scores]) if scores
             else np.zeros(0))
    rejected: dict[str, int] = {}
    for s in scores:
        for why, n in s.rejected.items():
            rejected[why] = rejected.get(why, 0) + n
    return {
        "target_nees_mean": _mean(t_nees),
        "target_nees_within_2sigma": _within_2sigma(t_nees),
        "nees_2sigma_expected": two_sigma_expected(dim),
        "target_nees_within_95": _within(t_nees, dim),
        "mobile_nees_mean": _mean(m_nees),
        "nees_dimension": dim,
        "sdp_target_rmse_m": metrics.rmse(sdp_t),
        "sdp_mobile_rmse_m": metrics.rmse(sdp_m),
        "rejected_toa": dict(sorted(rejected.items())),
    }


def summarize_runs(scores: Sequence[RunScore], capture_radius: float,
                   keep_distance: float | None = None,
                   seeds: Sequence[int] | None = None) -> dict:
    """simulate's block: design.md §6 metrics over runs and epochs, plus per-epoch curves.

    keep_distance: in keep-distance mode, the range to hold; adds `range_rms_error_m`, the
    RMS of (true range - distance) over the second half of every run and every mobile.
    seeds: the runs' seeds; adds `per_run` (per_run_block).
    """
    target_sq = np.stack([s.target_sq for s in scores])  # (R, E)
    mobile_sq = np.stack([s.mobile_sq for s in scores])  # (R, E, M)
    captures, finals = [], []
    for s in scores:
        if s.mobiles:
            closest = s.closest
            captures.append(metrics.capture_epoch(closest, capture_radius))
            finals.append(float(closest[-1]))
    caught = sorted(c for c in captures if c is not None)
    # the median run's capture epoch; null when fewer than half of the runs capture
    capture = caught[(len(captures) - 1) // 2] if len(caught) * 2 > len(captures) else None
    solve = np.concatenate([s.solve_s[s.estimated] for s in scores])
    solver = np.concatenate([s.solver_s[s.estimated] for s in scores])
    block = metrics.accuracy_block(target_sq, mobile_sq, capture,
                                   float(np.mean(finals)) if finals else None, solve)
    statuses = [st for s in scores for st in s.statuses]
    if keep_distance is not None and mobile_sq.shape[2]:
        half = np.concatenate([(s.ranges[s.epochs // 2:] - keep_distance).ravel()
                               for s in scores])
        block["range_rms_error_m"] = float(np.sqrt(np.mean(half**2)))
    estimated = np.stack([s.estimated for s in scores])
    block.update({
        "runs": len(scores),
        "capture_rate": (sum(c is not None for c in captures) / len(captures)
                         if captures else None),
        "solver_share": float(solver.sum() / solve.sum()) if solve.sum() > 0 else None,
        "status_counts": {st: statuses.count(st) for st in sorted(set(statuses))},
        "nonfinite_estimates": int(np.sum(estimated & ~np.isfinite(target_sq))),
        "target_rmse_by_epoch_m": _nan_rms_curve(target_sq),
        "mobile_rmse_by_epoch_m": (_nan_rms_curve(mobile_sq.transpose(0, 2, 1).reshape(
            -1, mobile_sq.shape[1])) if mobile_sq.shape[2] else []),
        "range_by_epoch_m": (np.stack([s.ranges.min(axis=1) for s in scores]).mean(axis=0)
                             .tolist() if mobile_sq.shape[2] else []),
    })
    block.update(consistency_block(scores))
    block["target_nees_by_epoch"] = (
        _nan_mean_curve(np.stack([s.target_nees for s in scores]))
        if block["target_nees_mean"] is not None else [])
    block["sdp_target_rmse_by_epoch_m"] = (
        _nan_rms_curve(np.stack([s.sdp_target_sq for s in scores]))
        if block["sdp_target_rmse_m"] is not None else [])
    if seeds is not None:
        block["per_run"] = per_run_block(scores, seeds, capture_radius)
    return block


def summarize_run(s: RunScore, capture_radius: float) -> dict:
    """summary.json's metrics of one live run (design.md §6 and the extras)."""
    closest = s.closest
    last = s.last_truth_epoch
    ranges = closest[: last + 1]
    finite = ranges[np.isfinite(ranges)]
    block = metrics.accuracy_block(s.target_sq, s.mobile_sq,
                                   metrics.capture_epoch(ranges, capture_radius),
                                   float(finite[-1]) if finite.size else None,
                                   s.solve_s[s.estimated])
    block.update({
        "latency_ms_p50": metrics.percentile_ms(s.latency_s[s.estimated], 50),
        "latency_ms_p99": metrics.percentile_ms(s.latency_s[s.estimated], 99),
        "epochs_estimated": int(s.estimated.sum()),
        "epochs_truth": last + 1,
        "status_counts": {st: s.statuses.count(st) for st in sorted(set(s.statuses))},
    })
    block.update(consistency_block([s]))
    return block
