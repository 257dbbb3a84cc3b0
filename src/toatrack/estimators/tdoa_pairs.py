"""The asynchronous TDOA-pair measurement and what every pair tracker shares.

A TOA of unknown emission time is, between two anchors A and B that heard the same
emission, a range difference: the UWB tag of the UTIL flights measures directly

    d = |a_B - x| - |a_A - x| + e_B - e_A + noise        (metres)

at its own timestamp (no epochs: 150-430 pairs per second, one pair at a time). e_i is
anchor i's slowly varying range error: in the air the pair residuals are correlated over
~0.5 s (lag-1 autocorrelation ~0.7 at 60 Hz per pair) and carry per-pair offsets up to
+-0.2 m, so a tracker that treats them as white noise is over-confident.

Here:
* `pair_model(anchors, x, a, b)`: the predicted differences and their Jacobians;
* `window_fix`: the prior-free fix from a window of pairs (robust Gauss-Newton from
  several starts over the anchors' hull, Student-t weights): acquisition without a prior
  and the candidate of a restart;
* `PairTracker`: the interface (`acquire`, `update` one pair, the state), the rejection
  counts by reason (`glitch`: a residual beyond the hard gate, e.g. TDOA3's 150-311 m
  glitches; `outlier`: beyond the soft gate; `self-pair`, `unknown-anchor`: bad input,
  counted, never a crash);
* `run_flight`: the offline driver: acquisition at a start time from the pairs of
  `acquire_window` s, then every later pair in order; one output row per pair.

The trackers: `pair_trackers.PairMap` (robust MAP with per-anchor error states, the
default) and `pair_trackers.PairEkf` (the TDOA-only constant-velocity EKF baseline).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..flights import Pairs

BATCH_S = 0.05  # s: pairs per joint update (0.02 gave the same RMSE on 0425 to 0.5 mm)
REASONS = ("glitch", "outlier", "self-pair", "unknown-anchor", "non-finite", "out-of-order")


def pair_model(anchors: np.ndarray, x: np.ndarray, a: np.ndarray, b: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(h, J): h_i = |a_B - x| - |a_A - x| and its gradient in x (n, m), for rows (a, b)."""
    uA = x[None, :] - anchors[a]
    uB = x[None, :] - anchors[b]
    dA = np.maximum(np.linalg.norm(uA, axis=1), 1e-9)
    dB = np.maximum(np.linalg.norm(uB, axis=1), 1e-9)
    return dB - dA, uB / dB[:, None] - uA / dA[:, None]


@dataclass(frozen=True)
class Fix:
    """A prior-free position fix from a window of pairs."""

    position: np.ndarray
    covariance: np.ndarray  # (m, m)
    cost: float  # mean robust loss per pair (lower: explains the pairs better)
    inliers: float  # share of pairs within 3 robust scales
    scale: float  # robust residual scale (m)


def _t_weights(r: np.ndarray, scale: float, dof: float) -> np.ndarray:
    return (dof + 1.0) / (dof + (r / scale) ** 2)


def robust_cost(anchors: np.ndarray, x: np.ndarray, pairs: Pairs, scale: float,
                dof: float) -> float:
    """Mean Student-t loss of the pairs at position x (scale m, dof): the yardstick of
    window fixes and restarts."""
    h, _ = pair_model(anchors, x, pairs.a, pairs.b)
    r = pairs.d - h
    return float(np.mean(0.5 * (dof + 1.0) * np.log1p((r / scale) ** 2 / dof)))


def _gauss_newton(anchors: np.ndarray, pairs: Pairs, x0: np.ndarray, scale: float,
                  dof: float, iterations: int) -> np.ndarray:
    x = x0.copy()
    for _ in range(iterations):
        h, J = pair_model(anchors, x, pairs.a, pairs.b)
        r = pairs.d - h
        w = np.sqrt(_t_weights(r, scale, dof))
        step, *_ = np.linalg.lstsq(J * w[:, None], r * w, rcond=None)
        n = float(np.linalg.norm(step))
        if n > 2.0:  # a trust region: far starts walk in, they do not jump over the hull
            step *= 2.0 / n
        x = x + step
        if n < 1e-4:
            break
    return x


def start_points(anchors: np.ndarray) -> list[np.ndarray]:
    """Starts of the window fix: the anchors' centroid and a 3^m grid inside their
    bounding box (half-way to each face), so a fix never depends on a prior."""
    lo, hi = anchors.min(0), anchors.max(0)
    c = 0.5 * (lo + hi)
    half = 0.25 * (hi - lo)
    m = anchors.shape[1]
    grid = np.stack(np.meshgrid(*[np.array([-1.0, 0.0, 1.0])] * m, indexing="ij"), -1)
    pts = [c + half * g for g in grid.reshape(-1, m)]
    return [anchors.mean(0), *pts]


def window_fix(anchors: np.ndarray, pairs: Pairs, scale: float = 0.25, dof: float = 4.0,
               iterations: int = 15) -> Fix | None:
    """The prior-free fix of a window of pairs (the target assumed still over it): robust
    Gauss-Newton from every start of `start_points`, the lowest Student-t cost kept.
    None if fewer than m + 2 pairs or the geometry is degenerate."""
    m = anchors.shape[1]
    if len(pairs) < m + 2 or len(set(zip(pairs.a.tolist(), pairs.b.tolist(), strict=True))) < m:
        return None
    best: tuple[float, np.ndarray] | None = None
    coarse = max(3, iterations // 3)
    cands = []
    for x0 in start_points(anchors):
        x = _gauss_newton(anchors, pairs, x0, max(scale, 0.5), dof, coarse)
        cands.append((robust_cost(anchors, x, pairs, max(scale, 0.5), dof), x))
    cands.sort(key=lambda c: c[0])
    for _, x0 in cands[:3]:  # refine the three best at the tracker's scale
        x = _gauss_newton(anchors, pairs, x0, scale, dof, iterations)
        c = robust_cost(anchors, x, pairs, scale, dof)
        if best is None or c < best[0]:
            best = (c, x)
    assert best is not None
    cost, x = best
    h, J = pair_model(anchors, x, pairs.a, pairs.b)
    r = pairs.d - h
    robust = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-3)
    w = _t_weights(r, scale, dof)
    info = (J * w[:, None]).T @ J / scale ** 2
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(cov)) or np.linalg.cond(info) > 1e10:
        return None
    return Fix(x, 0.5 * (cov + cov.T), cost, float(np.mean(np.abs(r) < 3.0 * robust)), robust)


@dataclass
class Output:
    """One flight's track: a row per batch of pairs (at the batch's last timestamp)."""

    t: np.ndarray
    position: np.ndarray  # (n, m)
    velocity: np.ndarray
    covariance: np.ndarray  # (n, m, m) of the position
    start: float  # the time the track began (after acquisition)
    acquired_at: float  # the acquisition window's end
    rejected: dict[str, int] = field(default_factory=dict)
    restarts: list[float] = field(default_factory=list)
    used: int = 0
    pairs: int = 0  # pairs offered after acquisition
    cpu_s: float = 0.0  # process CPU time of the whole run (acquisition included)
    wall_s: float = 0.0


class PairTracker:
    """A tracker of TDOA pairs (see the module docstring).

    Pairs come one at a time (`update`) or in batches (`update_batch`: the pairs of a short
    interval, e.g. 20 ms, in one joint update at the batch's last timestamp; each row still
    at its own time through the motion model, x(t_i) = x(t_b) - (t_b - t_i) v, the process
    noise over those milliseconds neglected). A batch costs about as much numpy overhead
    as a single pair, which is what makes 400 pairs per second cheap. Subclasses implement
    `_start(fix)`, `_predict(dt)` and `_update_rows(tau, a, b, d) -> reasons` (None for a
    used row)."""

    name = "?"

    def __init__(self, anchors: np.ndarray, acquire_window: float = 0.5,
                 restart_window: float = 1.0, region_margin: float = 2.0):
        self.anchors = np.asarray(anchors, float)
        self.n_anchors, self.m = self.anchors.shape
        self.acquire_window = float(acquire_window)
        self.restart_window = float(restart_window)
        self.region = (self.anchors.min(0) - region_margin, self.anchors.max(0) + region_margin)
        self.reset()

    # ------------------------------------------------------------------ interface

    def reset(self) -> None:
        self.t: float | None = None
        self.started = False
        self.rejected: dict[str, int] = {}
        self.restarts: list[float] = []
        self.used = 0
        self._recent: deque[Pairs] = deque()

    def in_region(self, x: np.ndarray) -> bool:
        """Inside the anchors' bounding box grown by the margin: where a fix may land."""
        return bool(np.all(x >= self.region[0]) and np.all(x <= self.region[1]))

    def acquire(self, pairs: Pairs) -> Fix | None:
        """Start the track from a prior-free fix of `pairs` (its time: the last pair's);
        None (and no track) if they give no fix inside the region."""
        fix = self._fix(pairs)
        if fix is None or not self.in_region(fix.position):
            return None
        self._start(fix)
        self.t = float(pairs.t[-1])
        self.started = True
        return fix

    def update(self, t: float, a: int, b: int, d: float) -> str | None:
        """Take one pair at time t; None if used, else the reason it was rejected."""
        return self.update_batch(np.array([t], float), np.array([a]), np.array([b]),
                                 np.array([d], float))[0]

    def update_batch(self, t: np.ndarray, a: np.ndarray, b: np.ndarray, d: np.ndarray
                     ) -> list[str | None]:
        """Take the pairs of a short interval in one update (class docstring); the reason
        of each row (None: used). Bad rows are counted and left out, never raised."""
        t = np.asarray(t, float)
        a = np.asarray(a, np.int64)
        b = np.asarray(b, np.int64)
        d = np.asarray(d, float)
        bad = self._check(t, a, b, d)
        if not self.started:
            bad = {i: bad.get(i, "not-started") for i in range(len(t))}
        if bad:
            reasons: list[str | None] = [bad.get(i) for i in range(len(t))]
            idx = np.array([i for i in range(len(t)) if i not in bad], np.int64)
            t, a, b, d = t[idx], a[idx], b[idx], d[idx]
        else:
            idx = None
        if len(t):
            assert self.t is not None
            tb = max(float(t.max()), self.t)
            if tb > self.t:
                self._predict(tb - self.t)
                self.t = tb
            self._remember(Pairs(t, a, b, d))
            rows = self._update_rows(tb - t, a, b, d)
            if idx is None:
                reasons = rows
            else:
                for i, why in zip(idx.tolist(), rows, strict=True):
                    reasons[i] = why
        elif idx is None:
            reasons = []
        used = 0
        for why in reasons:
            if why is None:
                used += 1
            else:
                self.rejected[why] = self.rejected.get(why, 0) + 1
        self.used += used
        return reasons

    def position(self) -> np.ndarray:
        raise NotImplementedError

    def velocity(self) -> np.ndarray:
        raise NotImplementedError

    def position_cov(self) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------------ for subclasses

    def _fix(self, pairs: Pairs) -> Fix | None:
        return window_fix(self.anchors, pairs)

    def _start(self, fix: Fix) -> None:
        raise NotImplementedError

    def _predict(self, dt: float) -> None:
        raise NotImplementedError

    def _update_rows(self, tau: np.ndarray, a: np.ndarray, b: np.ndarray, d: np.ndarray
                     ) -> list[str | None]:
        raise NotImplementedError

    def _check(self, t: np.ndarray, a: np.ndarray, b: np.ndarray, d: np.ndarray
               ) -> dict[int, str]:
        """Rows that cannot be used at all, by reason (vectorised; usually none)."""
        n = self.n_anchors
        finite = np.isfinite(t) & np.isfinite(d)
        known = (a >= 0) & (a < n) & (b >= 0) & (b < n)
        late = t < self.t - 1.0 if self.t is not None else np.zeros(len(t), bool)
        if finite.all() and known.all() and not late.any() and (a != b).all():
            return {}
        masks = [("non-finite", ~finite), ("unknown-anchor", ~known), ("self-pair", a == b),
                 ("out-of-order", late)]  # late: more than a second: a stray sample
        out: dict[int, str] = {}
        for why, mask in masks:
            for i in np.flatnonzero(mask).tolist():
                out.setdefault(i, why)
        return out

    def _remember(self, pairs: Pairs) -> None:
        self._recent.append(pairs)
        assert self.t is not None
        while self._recent and self._recent[0].t[-1] < self.t - self.restart_window:
            self._recent.popleft()

    def recent_pairs(self) -> Pairs:
        """The pairs of (about) the last `restart_window` s (a restart's window)."""
        if not self._recent:
            return Pairs(np.zeros(0), np.zeros(0, int), np.zeros(0, int), np.zeros(0))
        parts = list(self._recent)
        return Pairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in "tabd"))


def batches(t: np.ndarray, start: float, width: float) -> np.ndarray:
    """Boundaries (indices into t, sorted) of consecutive batches of `width` seconds from
    `start` (width 0: one pair per batch)."""
    if len(t) == 0:
        return np.zeros(1, int)
    if width <= 0:
        return np.arange(len(t) + 1)
    k = np.floor((t - start) / width).astype(np.int64)
    cut = np.flatnonzero(np.diff(k)) + 1
    return np.concatenate([[0], cut, [len(t)]])


def run_flight(tracker: PairTracker, pairs: Pairs, start: float,
               window: float | None = None, batch: float = BATCH_S) -> Output:
    """Track `pairs` from time `start`: a prior-free fix of the pairs in [start, start +
    window) (window: the tracker's acquire_window; moved on by a window until a fix
    exists), then every later pair in order, in batches of `batch` seconds (0: one by one).
    The window opens at the first pair at or after `start`. One output row per batch."""
    c0, w0 = time.process_time(), time.perf_counter()
    tracker.reset()
    w = tracker.acquire_window if window is None else float(window)
    i_start = int(np.searchsorted(pairs.t, start))
    if i_start < len(pairs):  # the window opens at the first pair (as a replay's does)
        start = float(pairs.t[i_start])
    t_acq = start
    end = float(pairs.t[-1]) if len(pairs) else start
    while True:
        win = pairs.window(t_acq, t_acq + w)
        if tracker.acquire(win) is not None or t_acq + w > end:
            break
        t_acq += w
    i0 = int(np.searchsorted(pairs.t, t_acq + w))
    rest = Pairs(pairs.t[i0:], pairs.a[i0:], pairs.b[i0:], pairs.d[i0:])
    cuts = batches(rest.t, t_acq + w, batch) if tracker.started else np.zeros(1, int)
    n = len(cuts) - 1
    m = tracker.m
    T, X, V, C = np.empty(n), np.empty((n, m)), np.empty((n, m)), np.empty((n, m, m))
    upd, pos, vel, cov = (tracker.update_batch, tracker.position, tracker.velocity,
                          tracker.position_cov)
    for k in range(n):
        i, j = cuts[k], cuts[k + 1]
        upd(rest.t[i:j], rest.a[i:j], rest.b[i:j], rest.d[i:j])
        T[k] = rest.t[j - 1]
        X[k], V[k], C[k] = pos(), vel(), cov()
    return Output(T, X, V, C, start=start, acquired_at=t_acq + w,
                  rejected=dict(tracker.rejected), restarts=list(tracker.restarts),
                  used=tracker.used, pairs=len(rest), cpu_s=time.process_time() - c0,
                  wall_s=time.perf_counter() - w0)
