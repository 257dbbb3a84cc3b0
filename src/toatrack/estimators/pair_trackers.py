"""The two trackers of asynchronous TDOA pairs (tdoa_pairs.py has the measurement).

`PairMap` ("map", the default): a robust MAP filter, one pair at a time at its own
timestamp. State [x, v, e_1 .. e_N]: the tag's position and velocity (constant velocity,
white-acceleration PSD `process_noise`) and every anchor's range error e_i, a first-order
Gauss-Markov process (std `error_std`, correlation time `error_time`): the flights' pair
residuals are correlated over ~0.5 s and offset per pair by up to 0.2 m, which white noise
cannot explain. A pair's residual r = d - (|a_B - x| - |a_A - x| + e_B - e_A) has the
Student-t density of `likelihood.StudentT` (std `noise_std`, `dof`): the update is the MAP
of that likelihood and the Gaussian prior, by iteratively re-weighted least squares (its
weight the t's: the pair's variance grows with its normalised innovation, so the 5-25 %
of pairs more than 0.5 m off pull little), relinearised `iterations` times. A pair whose
innovation exceeds `gate` predicted stds is rejected (`glitch` beyond `glitch_m` metres,
else `outlier`). Lost track: when the share of rejected pairs (an exponential average of
memory `lost_memory` pairs) exceeds `lost_share`, the pairs of the last `restart_window` s
get a prior-free fix; the track restarts there if the fix explains them better (mean
Student-t loss lower by `restart_margin`).

`PairEkf` ("ekf"): the baseline, a TDOA-only constant-velocity EKF: Gaussian pair noise of
std `noise_std`, a chi-square gate of `gate` stds, no error states, no restart.

Both start from the same prior-free window fix. Their defaults were tuned on the 0425
flights of the UTIL dataset only (`benchmarks/util_flights.py --tune`); 0426 and 0607 are
held out.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import msgspec
import numpy as np

from ..flights import Pairs
from .likelihood import StudentT
from .tdoa_pairs import Fix, PairTracker, robust_cost, window_fix

_M = msgspec.Meta


class PairMapSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The robust MAP pair tracker (see the module docstring)."""

    process_noise: Annotated[float, _M(gt=0, description=(
        "white-acceleration PSD of the constant-velocity model (m^2/s^3)"))] = 2.0
    vertical_process_noise: Annotated[float | None, _M(description=(
        "the PSD of the last (vertical) axis if not process_noise (m^2/s^3): a flying "
        "vehicle's vertical accelerations are far gentler than its horizontal ones"))] = None
    noise_std: Annotated[float, _M(gt=0, description=(
        "std of a pair's white residual (m)"))] = 0.15
    dof: Annotated[float, _M(gt=2, description=(
        "Student-t degrees of freedom of the residual"))] = 4.0
    error_std: Annotated[float, _M(ge=0, description=(
        "stationary std of each anchor's range-error state (m); 0: no error states"))] = 0.15
    error_time: Annotated[float, _M(gt=0, description=(
        "correlation time of the anchor error states (s)"))] = 1.0
    gate: Annotated[float, _M(gt=0, description=(
        "a pair whose innovation exceeds this many predicted stds is rejected"))] = 6.0
    glitch_m: Annotated[float, _M(gt=0, description=(
        "a rejected residual beyond this (m) counts as a glitch, else an outlier"))] = 3.0
    initial_velocity_std: Annotated[float, _M(gt=0, description=(
        "std of the velocity of a track started from a fix (m/s), zero mean"))] = 0.5
    initial_position_std: Annotated[float, _M(gt=0, description=(
        "floor of the std of a track started from a fix (m)"))] = 0.2
    lost_share: Annotated[float, _M(gt=0, le=1, description=(
        "lost-track test: average share of rejected pairs above this triggers a "
        "prior-free fix of the recent pairs"))] = 0.5
    lost_memory: Annotated[float, _M(ge=1, description=(
        "memory of that average (pairs)"))] = 50.0
    restart_margin: Annotated[float, _M(ge=0, description=(
        "the fix replaces the track if its mean Student-t loss on the recent pairs is "
        "lower by this (nats per pair)"))] = 0.2
    restart_window: Annotated[float, _M(gt=0, description=(
        "the window of recent pairs a restart is fixed from (s)"))] = 0.5
    acquire_window: Annotated[float, _M(gt=0, description=(
        "the window of pairs the first fix is made from (s)"))] = 0.5
    anchor_offsets: Annotated[tuple[float, ...], _M(description=(
        "a calibration: each anchor's known range offset (m), subtracted from every pair "
        "(d - (o_B - o_A)); empty: none"))] = ()
    anchor_error_std: Annotated[tuple[float, ...], _M(description=(
        "a calibration: each anchor's error-state std (m) instead of error_std; empty: "
        "error_std for all"))] = ()
    covariance_scale: Annotated[float, _M(gt=0, description=(
        "a calibration of the reported position covariance: what position_cov() returns "
        "is the filter's own times this (gates and updates keep the filter's own). A "
        "flight's errors are correlated over about a second (multipath of a moving tag), "
        "which a per-pair noise model does not hold, so the filter's own covariance is "
        "too small; fitted on the tuning flights' NEES (benchmarks/util_flights.py)"))] = 1.0


class PairEkfSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The TDOA-only constant-velocity EKF baseline."""

    process_noise: Annotated[float, _M(gt=0, description=(
        "white-acceleration PSD (m^2/s^3)"))] = 1.0
    noise_std: Annotated[float, _M(gt=0, description="std of a pair (m)")] = 0.4
    covariance_scale: Annotated[float, _M(gt=0, description=(
        "a calibration of the reported position covariance: what position_cov() returns "
        "is the filter's own times this (gates and updates keep the filter's own). A "
        "flight's errors are correlated over about a second (multipath of a moving tag), "
        "which a per-pair noise model does not hold, so the filter's own covariance is "
        "too small; fitted on the tuning flights' NEES (benchmarks/util_flights.py)"))] = 1.0
    gate: Annotated[float, _M(gt=0, description=(
        "chi-square gate: innovation beyond this many predicted stds is rejected"))] = 5.0
    glitch_m: Annotated[float, _M(gt=0, description=(
        "a rejected residual beyond this (m) counts as a glitch, else an outlier"))] = 3.0
    initial_velocity_std: Annotated[float, _M(gt=0, description=(
        "std of the initial velocity (m/s)"))] = 0.5
    initial_position_std: Annotated[float, _M(gt=0, description=(
        "floor of the std of the initial position (m)"))] = 0.2
    acquire_window: Annotated[float, _M(gt=0, description=(
        "the window of pairs the first fix is made from (s)"))] = 0.5


class _CvFilter(PairTracker):
    """The constant-velocity core shared by both: state [x, v, e_1 .. e_k], covariance P.

    Written for few numpy calls per batch (each costs ~1 us idle, 5 us on a loaded core,
    whatever the size of these 6-14-dimensional arrays): the transition and the process
    noise are written into preallocated arrays through flat indices."""

    extra = 0  # error states after [x, v]
    settings: Any  # the subclass's settings Struct (process_noise, ...)

    def _alloc(self) -> None:
        m, k = self.m, self.extra
        n = self.n = 2 * m + k
        self.x = np.zeros(n)
        self.P = np.eye(n)
        self._F = np.eye(n)
        self._Ff = self._F.reshape(-1)
        ip = np.arange(m)
        iv = ip + m
        ie = np.arange(2 * m, n)
        self._f_dt = ip * n + iv  # F[i, m + i] = dt
        self._f_phi = ie * n + ie  # F[e, e] = phi
        self._q_idx = np.concatenate([ip * n + ip, ip * n + iv, iv * n + ip, iv * n + iv,
                                      ie * n + ie])
        self._updates = 0
        q = self.settings.process_noise
        qz = getattr(self.settings, "vertical_process_noise", None)
        self._q_axes = [q] * (m - 1) + [q if qz is None else qz]

    def position(self) -> np.ndarray:
        return self.x[:self.m].copy()

    def velocity(self) -> np.ndarray:
        return self.x[self.m:2 * self.m].copy()

    def position_cov(self) -> np.ndarray:
        """The reported covariance: the filter's own times settings.covariance_scale."""
        m = self.m
        return self.settings.covariance_scale * self.P[:m, :m]

    def _start_cv(self, fix: Fix, pos_std: float, vel_std: float) -> None:
        m = self.m
        self.x[:] = 0.0
        self.x[:m] = fix.position
        self.P[:] = 0.0
        self.P[:m, :m] = fix.covariance + pos_std ** 2 * np.eye(m)
        self.P[m:2 * m, m:2 * m] = vel_std ** 2 * np.eye(m)

    def _predict_cv(self, dt: float, phi: float = 1.0,
                    e_var: list[float] | None = None) -> None:
        k = self.extra
        self._Ff[self._f_dt] = dt
        if k:
            self._Ff[self._f_phi] = phi
        F = self._F
        self.x = F @ self.x
        P = F @ self.P @ F.T
        qs = self._q_axes
        a = [qi * dt ** 3 / 3.0 for qi in qs]
        b = [qi * dt ** 2 / 2.0 for qi in qs]
        P.reshape(-1)[self._q_idx] += np.array(a + b + b + [qi * dt for qi in qs]
                                                + (e_var or [0.0] * k))
        self.P = P

    def _rows(self, tau: np.ndarray, a: np.ndarray, b: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """(h, H): each pair's prediction at its own time t_b - tau (the position moved
        back along the velocity) and its row of the measurement matrix."""
        m, x, an = self.m, self.x, self.anchors
        p = x[:m] - tau[:, None] * x[m:2 * m]
        uA, uB = p - an[a], p - an[b]
        dA = np.sqrt(np.einsum("ij,ij->i", uA, uA))
        dB = np.sqrt(np.einsum("ij,ij->i", uB, uB))
        g = uB / dB[:, None] - uA / dA[:, None]
        H = np.zeros((len(tau), self.n))
        H[:, :m] = g
        H[:, m:2 * m] = -tau[:, None] * g
        return dB - dA, H

    def _joint(self, H: np.ndarray, r: np.ndarray, R: np.ndarray, PHt: np.ndarray,
               S0: np.ndarray) -> None:
        """The joint update of the kept rows: S = H P H^T + diag(R), K = P H^T S^-1."""
        S = S0 + np.diag(R)
        K = np.linalg.solve(S, PHt.T).T
        self.x += K @ r
        self.P -= K @ PHt.T
        self._updates += 1
        if self._updates % 128 == 0:
            self.P = 0.5 * (self.P + self.P.T)

    def _gate(self, r: np.ndarray, s0: np.ndarray, noise_var: float, gate: float,
              glitch_m: float) -> tuple[np.ndarray, list[str | None]]:
        """Rows whose innovation exceeds `gate` predicted stds: (kept mask, reasons)."""
        out = r * r > gate * gate * (s0 + noise_var)
        reasons: list[str | None] = [None] * len(r)
        if not out.any():
            return ~out, reasons
        for i in np.flatnonzero(out).tolist():
            reasons[i] = "glitch" if abs(r[i]) > glitch_m else "outlier"
        return ~out, reasons


class PairMap(_CvFilter):
    """The robust MAP pair tracker (module docstring)."""

    name = "map"

    def __init__(self, anchors: np.ndarray, settings: PairMapSettings | None = None):
        self.settings = S = settings or PairMapSettings()
        self.lik = StudentT(S.noise_std, S.dof)
        n = len(anchors)
        for name in ("anchor_offsets", "anchor_error_std"):
            if getattr(S, name) and len(getattr(S, name)) != n:
                raise ValueError(f"{name}: {len(getattr(S, name))} values for {n} anchors")
        self.extra = n if S.error_std > 0 else 0
        self._offsets = np.asarray(S.anchor_offsets or [0.0] * n, float)
        e_std = np.asarray(S.anchor_error_std or [S.error_std] * n, float)
        self._e_var = (e_std ** 2).tolist()
        super().__init__(anchors, S.acquire_window, S.restart_window)

    def reset(self) -> None:
        super().reset()
        self._alloc()
        self._lost = 0.0
        self._last_restart = -math.inf

    def _fix(self, pairs: Pairs) -> Fix | None:
        return window_fix(self.anchors, pairs, self.lik.a, self.lik.dof)

    def _start(self, fix: Fix) -> None:
        S = self.settings
        self._start_cv(fix, S.initial_position_std, S.initial_velocity_std)
        if self.extra:
            e = np.arange(2 * self.m, self.n)
            self.P[e, e] = self._e_var
        self._lost = 0.0

    def _predict(self, dt: float) -> None:
        S = self.settings
        if self.extra:
            phi = math.exp(-dt / S.error_time)
            self._predict_cv(dt, phi, [v * (1.0 - phi * phi) for v in self._e_var])
        else:
            self._predict_cv(dt)

    def _update_rows(self, tau: np.ndarray, a: np.ndarray, b: np.ndarray, d: np.ndarray
                     ) -> list[str | None]:
        S, m = self.settings, self.m
        nu, s2 = self.lik.dof, self.lik.a ** 2
        h, H = self._rows(tau, a, b)
        d = d - (self._offsets[b] - self._offsets[a])
        if self.extra:
            rows = np.arange(len(tau))
            H[rows, 2 * m + b] = 1.0
            H[rows, 2 * m + a] = -1.0
            h = h + self.x[2 * m + b] - self.x[2 * m + a]
        PHt = self.P @ H.T
        S0 = H @ PHt
        s0 = np.diag(S0)
        r = d - h
        keep, reasons = self._gate(r, s0, s2, S.gate, S.glitch_m)
        n_keep = int(keep.sum())
        if n_keep == len(r):
            self._joint(H, r, s2 * (nu + r * r / (s2 + s0)) / (nu + 1.0), PHt, S0)
        elif n_keep:
            rk = r[keep]
            R = s2 * (nu + rk * rk / (s2 + s0[keep])) / (nu + 1.0)  # the t's IRLS weight
            self._joint(H[keep], rk, R, PHt[:, keep], S0[np.ix_(keep, keep)])
        self._lost_vote(len(r) - n_keep, len(r))
        return reasons

    def _lost_vote(self, rejected: int, of: int) -> None:
        """The lost-track average: `of` votes, `rejected` of them for "rejected" (an
        exponential average over about lost_memory pairs)."""
        S = self.settings
        w = 1.0 - (1.0 - 1.0 / S.lost_memory) ** of
        self._lost += (rejected / of - self._lost) * w
        if self._lost > S.lost_share and self.t is not None \
                and self.t - self._last_restart > S.restart_window:
            self._try_restart()

    def _try_restart(self) -> None:
        """Lost-track test fired: a prior-free fix of the recent pairs replaces the track
        if it explains them better and lies inside the region."""
        S = self.settings
        assert self.t is not None
        self._last_restart = self.t
        recent = self.recent_pairs().window(self.t - S.restart_window, math.inf)
        fix = self._fix(recent)
        if fix is None or not self.in_region(fix.position):
            return
        now = robust_cost(self.anchors, self.x[:self.m], recent, self.lik.a, self.lik.dof)
        if fix.cost < now - S.restart_margin:
            self._start(fix)
            self.restarts.append(self.t)


class PairEkf(_CvFilter):
    """The TDOA-only CV EKF baseline (module docstring)."""

    name = "ekf"

    def __init__(self, anchors: np.ndarray, settings: PairEkfSettings | None = None):
        self.settings = settings or PairEkfSettings()
        super().__init__(anchors, self.settings.acquire_window)

    def reset(self) -> None:
        super().reset()
        self._alloc()

    def _start(self, fix: Fix) -> None:
        S = self.settings
        self._start_cv(fix, S.initial_position_std, S.initial_velocity_std)

    def _predict(self, dt: float) -> None:
        self._predict_cv(dt)

    def _update_rows(self, tau: np.ndarray, a: np.ndarray, b: np.ndarray, d: np.ndarray
                     ) -> list[str | None]:
        S = self.settings
        h, H = self._rows(tau, a, b)
        PHt = self.P @ H.T
        S0 = H @ PHt
        s0 = np.diag(S0)
        r = d - h
        var = S.noise_std ** 2
        keep, reasons = self._gate(r, s0, var, S.gate, S.glitch_m)
        n_keep = int(keep.sum())
        if n_keep == len(r):
            self._joint(H, r, np.full(n_keep, var), PHt, S0)
        elif n_keep:
            self._joint(H[keep], r[keep], np.full(n_keep, var), PHt[:, keep],
                        S0[np.ix_(keep, keep)])
        return reasons


TRACKERS = {"map": (PairMap, PairMapSettings), "ekf": (PairEkf, PairEkfSettings)}


def make_tracker(name: str, anchors: np.ndarray, overrides: dict | None = None) -> PairTracker:
    """Tracker `name` ("map" default, "ekf") with its settings, `overrides` applied
    (field -> value; a wrong field or value: ValueError naming it)."""
    if name not in TRACKERS:
        raise ValueError(f"unknown pair tracker {name!r}; choose from {', '.join(TRACKERS)}")
    cls, settings = TRACKERS[name]
    try:
        s = msgspec.convert(dict(overrides or {}), settings)
    except msgspec.ValidationError as exc:
        raise ValueError(f"tracker {name}: {exc}") from None
    return cls(np.asarray(anchors, float), s)
