"""The paper's baseline: classic TDOA localisation followed by a Kalman filter ("Kalman").

Per epoch and per emitter (the target and every mobile sensor):

1. **TDOA fix** from the anchors' TOAs of that emitter. The emission time is unknown, so
   only range *differences* carry position information. With r_i = c (toa_i - min_k toa_k)
   (metres; the per-epoch reference keeps the numbers small) the model is

       r_i = |x_i - y| + b,        b = c (t0 - min_k toa_k)  (unknown offset, metres).

   * Closed form (spherical interpolation / Chan's first step): squaring
     (r_i - b)^2 = |x_i - y|^2 gives the linear equations
     2 x_i^T y - 2 r_i b + s = |x_i|^2 - r_i^2 in (y, b, s) with s = |y|^2 - b^2 treated
     as a free unknown; solved by least squares (needs N >= m + 2 anchors). With exactly
     m + 1 anchors the filter's prediction initialises the next step instead.
   * Gauss-Newton on the TOA residuals r_i - |x_i - y| - b over (y, b), a few iterations
     (the full nonlinear LS, i.e. the ML fix if the range errors were i.i.d. Gaussian).
   * Fix covariance R = sigma^2 [(J^T J)^-1]_yy with sigma^2 = RSS / (N - m - 1) from the
     residuals (floored at `fix_variance_floor`); the offset b is marginalised by taking the
     position block of the inverse. The baseline does not know the noise model, so R is
     estimated from the data, not taken from the scenario.

   The classic fix ignores the multipath bias: measured ranges are on average
   (1 + sigma_p sqrt(2/pi)) times too long (NOTES.md). `range_scale` (default 1, i.e. the
   classic baseline) divides the ranges by a known factor if a caller wants a
   bias-corrected variant; it is not what the paper compares against.

2. **Target filter**: constant-velocity Kalman filter, state [pos, vel],
   G = [[I, dT I], [0, I]], Q = q [[dT^3/3 I, dT^2/2 I], [dT^2/2 I, dT I]] (q = process
   noise PSD, m^2/s^3), fed by the fix as a position measurement. Initialised from the first
   successful fix with velocity 0 and velocity std `initial_velocity_std`.

3. **Mobile filters**: the same TDOA fix from the anchors' TOAs of the mobile's own signal,
   and a Kalman filter whose prediction uses the commanded velocity u (a known input):
   pos' = pos + dT u, vel' = u, P' = diag(P_pp, 0) + Q(q_m) with
   q_m = settings.mobile_process_noise. Without a command for a mobile the plain CV
   prediction is used. Initialised at the known deployment position (`mobile_starts`,
   std `initial_mobile_position_std`), or at the first fix if the start is unknown.

The phi samples (target signal heard by a mobile, eq. 3) are NOT used by this baseline:
classic TDOA uses only the fixed anchors.

Fewer than `setup.min_anchors` anchor samples for an emitter, or a failed or
ill-conditioned fix: the filter only predicts. For the target that makes the epoch's status
"predicted" (with a `detail`); a mobile that could only be predicted makes an otherwise good
epoch "degraded". Missing expected receivers are listed in `missing` and make a solved epoch
"degraded". Before the first target fix there is no target state at all: the position and
velocity are NaN with status "predicted".

The process noise q of the target filter comes from `settings.process_noise` (the scenario's
`[estimator.kalman]` table) or, if that is "auto", must be passed in (the registry's scenario
hook does it): `resolve_process_noise(scenario)` returns the
scenario's value or one tuned by `tune_process_noise` (grid search on tuning seeds disjoint
from the evaluation seeds, cached in-process).

Step 1 lives in `tdoa_fix.py`, the filter in `cv_filter.py`, the search in
`kalman_tuning.py`; this module is the tracker, and re-exports their names.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from typing import Annotated, Literal

import msgspec
import numpy as np

from ..model import (
    TARGET_ID,
    EpochData,
    Estimate,
)
from .base import Estimator, TrackerSetup, TrackState, array, epoch_status, mat, vec
from .cv_filter import ConstantVelocityKF, _absorb, cv_model
from .epoch import EpochPreparer, PreparedEpoch
from .kalman_tuning import (
    DEFAULT_Q_GRID,
    DEFAULT_TUNING_SEEDS,
    ENV_CACHE,
    TUNING_CACHE_VERSION,
    TuningRow,
    _Keyed,
    _resolve,
    _scenario_key,
    _tune,
    _tune_cached,
    filter_fixes,
    resolve_process_noise,
    target_fixes,
    tune_process_noise,
    tuning_cache_path,
)
from .registry import EstimatorInfo
from .tdoa_fix import _COND_MAX, TdoaFix, fix_from_samples, tdoa_fix

# the fix, the filter and the search live in their own modules; their names stay here
__all__ = [
    "DEFAULT_Q_GRID", "DEFAULT_TUNING_SEEDS", "ENV_CACHE", "ESTIMATORS", "TUNING_CACHE_VERSION",
    "ConstantVelocityKF", "KalmanSettings", "KalmanTracker", "TdoaFix", "TuningRow",
    "_COND_MAX", "_Keyed", "_absorb", "_resolve", "_scenario_key", "_tune", "_tune_cached",
    "cv_model", "filter_fixes", "fix_from_samples", "resolve_process_noise", "target_fixes",
    "tdoa_fix", "tune_process_noise", "tuning_cache_path",
]


class KalmanSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """[estimator.kalman]: the baseline's filter settings."""

    process_noise: Annotated[
        Annotated[float, msgspec.Meta(gt=0)] | Literal["auto"],
        msgspec.Meta(description="target CV process noise PSD (m^2/s^3); \"auto\": grid "
                     "search on tuning seeds 1000-1009 (tune_process_noise)")] = "auto"
    mobile_process_noise: Annotated[float, msgspec.Meta(
        gt=0, description="mobile CV process noise PSD around the commanded motion "
        "(m^2/s^3)")] = 0.01


class KalmanTracker(Estimator):
    """Classic TDOA fix + Kalman filter, for the target and for every mobile sensor."""

    name = "kalman"

    def __init__(self, setup: TrackerSetup, process_noise: float | None = None, *,
                 initial_velocity_std: float = 10.0, initial_mobile_position_std: float = 0.1,
                 initial_mobile_velocity_std: float = 1.0, range_scale: float = 1.0,
                 fix_variance_floor: float = 1e-8, gauss_newton_iterations: int = 10):
        super().__init__(setup)
        q = process_noise if process_noise is not None else setup.settings.process_noise
        if q == "auto":
            raise ValueError(
                "KalmanTracker: the scenario's estimator.kalman.process_noise is 'auto' and no "
                "process_noise was given; build it with estimators.make(\"kalman\", scenario) "
                "or pass process_noise=resolve_process_noise(scenario)")
        if not (q > 0 and math.isfinite(q)):
            raise ValueError(f"KalmanTracker: process_noise must be > 0, got {q!r}")
        self.process_noise = float(q)
        self.initial_velocity_std = float(initial_velocity_std)
        self.initial_mobile_position_std = float(initial_mobile_position_std)
        self.initial_mobile_velocity_std = float(initial_mobile_velocity_std)
        self.range_scale = float(range_scale)
        self.fix_variance_floor = float(fix_variance_floor)
        self.gauss_newton_iterations = int(gauss_newton_iterations)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        m = self.setup.dimension
        self._target = ConstantVelocityKF(m, self.process_noise)
        self._mobiles: dict[str, ConstantVelocityKF] = {}
        for k in self.setup.mobile_ids:
            f = ConstantVelocityKF(m, self.setup.settings.mobile_process_noise)
            start = self.setup.mobile_starts.get(k)
            if start is not None:
                f.initialise(start, self.initial_mobile_position_std**2 * np.eye(m),
                             vel_var=self.initial_mobile_velocity_std**2)
            self._mobiles[k] = f
        self._prep = EpochPreparer.for_setup(self.setup)
        self._sigma2: dict[str, float] = {}  # last residual variance per emitter (fallback)

    def export_state(self) -> TrackState:
        """Both filters' means and covariances, and each emitter's residual variance:
        a resume is exact."""
        m, tgt = self.setup.dimension, self._target
        last = self._prep.last_epoch
        filters = {k: {"x": vec(f.x), "P": mat(f.P), "initialised": f.initialised}
                   for k, f in self._mobiles.items()}
        on = {k: f for k, f in self._mobiles.items() if f.initialised}
        return TrackState(
            epoch=-1 if last is None else last, target=self.setup.target or TARGET_ID,
            estimator=self.name, position=vec(tgt.x[:m]) if tgt.initialised else None,
            velocity=vec(tgt.x[m:]) if tgt.initialised else None,
            covariance=mat(tgt.P) if tgt.initialised else None,
            mobiles={k: vec(f.x[:m]) for k, f in on.items()},
            mobiles_cov={k: mat(f.P[:m, :m]) for k, f in on.items()},
            extra={"mobile_filters": filters, "sigma2": dict(self._sigma2)})

    def resume(self, state: TrackState) -> None:
        """Go on from `state`: exactly from a kalman state, else from its generic part
        (a missing covariance: the fix-variance scale of a start)."""
        m = self.setup.dimension
        if state.position is not None:
            y = array(state.position, (m,))
            v = np.zeros(m) if state.velocity is None else array(state.velocity, (m,))
            P = (array(state.covariance, (2 * m, 2 * m)) if state.covariance is not None
                 else np.diag([1.0] * m + [self.initial_velocity_std ** 2] * m))
            self._target.initialise(y, np.eye(m))
            self._target.x, self._target.P = np.concatenate([y, v]), P
        mine = state.extra.get("mobile_filters") if state.estimator == self.name else None
        for k, flt in self._mobiles.items():
            if mine and k in mine:
                f = mine[k]
                flt.x, flt.P = array(f["x"], (2 * m,)), array(f["P"], (2 * m, 2 * m))
                flt.initialised = bool(f["initialised"])
            elif k in state.mobiles:
                cov = (array(state.mobiles_cov[k], (m, m)) if k in state.mobiles_cov
                       else self.initial_mobile_position_std ** 2 * np.eye(m))
                flt.initialise(array(state.mobiles[k], (m,)), cov,
                               vel_var=self.initial_mobile_velocity_std ** 2)
        if state.estimator == self.name:
            self._sigma2 = {str(k): float(v) for k, v in state.extra.get("sigma2", {}).items()}
        self._prep.resume(state.epoch)

    # ---------------------------------------------------------------- helpers

    def _fix(self, prep: PreparedEpoch, emitter: str, flt: ConstantVelocityKF
             ) -> tuple[TdoaFix, int]:
        rows = prep.rows[emitter]
        if not prep.usable[emitter]:
            return TdoaFix(False, detail=f"{len(rows)} anchor samples < min_anchors "
                           f"{self.setup.min_anchors}"), len(rows)
        init = flt.x[: self.setup.dimension] if flt.initialised else None
        ranges = rows.ranges(self.setup.signal_speed) / self.range_scale
        fix = tdoa_fix(rows.positions, ranges, init=init,
                       max_iterations=self.gauss_newton_iterations,
                       fix_variance_floor=self.fix_variance_floor,
                       fallback_variance=self._sigma2.get(emitter, 1.0))
        if fix.ok:
            self._sigma2[emitter] = fix.sigma2
        return fix, len(rows)

    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        t_start = time.perf_counter()
        m = self.setup.dimension
        prep = self._prep.prepare(data, expected)
        dt = prep.dt or 0.0
        controls = controls or {}
        notes: list[str] = []
        n_toa = 0

        # ---- target
        tgt = self._target
        target_id = self.setup.target or TARGET_ID
        if tgt.initialised:
            tgt.predict(dt)
        fix, used = self._fix(prep, target_id, tgt)
        iterations = fix.iterations
        target_ok = fix.ok
        if fix.ok:
            n_toa += used
            _absorb(tgt, fix, self.initial_velocity_std**2)
        else:
            notes.append(f"target: {fix.detail}; predicted")

        # ---- mobile sensors
        mobiles: dict[str, np.ndarray] = {}
        mobile_predicted = []
        for k, flt in self._mobiles.items():
            if flt.initialised:
                u = controls.get(k)
                flt.predict(dt, None if u is None else np.asarray(u, dtype=float))
            mfix, mused = self._fix(prep, k, flt)
            if mfix.ok:
                n_toa += mused
                _absorb(flt, mfix, self.initial_mobile_velocity_std**2)
            else:
                mobile_predicted.append(k)
                notes.append(f"{k}: {mfix.detail}; predicted")
            mobiles[k] = (flt.x[:m].copy() if flt.initialised else np.full(m, np.nan))

        # ---- status
        missing = prep.missing
        if prep.rejected:
            notes.extend(prep.notes(self.setup.min_anchors)[:1])
        if not target_ok and not tgt.initialised:
            notes.append("no target fix yet: no state")
        status = epoch_status(not target_ok, bool(missing or mobile_predicted or prep.rejected))
        if missing:
            notes.append(f"missing {len(missing)} receiver(s)")
        if tgt.initialised:
            position, velocity = tgt.x[:m].copy(), tgt.x[m:].copy()
        else:
            position, velocity = np.full(m, np.nan), np.full(m, np.nan)
        return Estimate(epoch=data.epoch, position=position, velocity=velocity,
                        mobiles=mobiles, estimator=self.name, status=status,
                        iterations=iterations, n_toa=n_toa, missing=missing,
                        solve_s=time.perf_counter() - t_start, solver_s=0.0,
                        target=target_id, detail="; ".join(notes))



ESTIMATORS = [EstimatorInfo(
    name="kalman",
    summary="the paper's baseline: TDOA least-squares fix (closed form + Gauss-Newton) and a "
            "constant-velocity Kalman filter; mobiles use the commanded velocity as a known "
            "input; process noise searched on tuning seeds 1000-1009 when \"auto\"",
    factory=KalmanTracker, table="kalman", settings=KalmanSettings, color="tab:gray",
    rank=20, resolve=_resolve,
    legacy_keys={"kalman_process_noise": "process_noise",
                 "kalman_mobile_process_noise": "mobile_process_noise"},
    noise_free_tolerance_m=1e-6)]
