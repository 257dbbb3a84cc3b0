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
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np

from ..model import (
    TARGET_ID,
    EpochData,
    Estimate,
    ToaSample,
    anchor_id,
)
from .base import Estimator, TrackerSetup, TrackState, array, epoch_status, mat, vec
from .epoch import EpochPreparer, PreparedEpoch
from .registry import EstimatorInfo


class KalmanSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """[estimator.kalman]: the baseline's filter settings."""

    process_noise: Annotated[
        Annotated[float, msgspec.Meta(gt=0)] | Literal["auto"],
        msgspec.Meta(description="target CV process noise PSD (m^2/s^3); \"auto\": grid "
                     "search on tuning seeds 1000-1009 (tune_process_noise)")] = "auto"
    mobile_process_noise: Annotated[float, msgspec.Meta(
        gt=0, description="mobile CV process noise PSD around the commanded motion "
        "(m^2/s^3)")] = 0.01

# Log-spaced grid of target process-noise PSDs (m^2/s^3) searched by tune_process_noise:
# 13 values, 1e-4 .. 10 (ratio 10^(5/12) ~ 2.6 between neighbours).
DEFAULT_Q_GRID: tuple[float, ...] = tuple(float(q) for q in np.logspace(-4.0, 1.0, 13))
DEFAULT_TUNING_SEEDS: tuple[int, ...] = tuple(range(1000, 1010))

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
                     range_scale: float = 1.0, **kwargs) -> tuple[TdoaFix, int]:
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


# --------------------------------------------------------------------------- CV filter


def cv_model(dim: int, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(G, Q) of the constant-velocity model, state [pos (dim), vel (dim)]."""
    eye = np.eye(dim)
    g = np.block([[eye, dt * eye], [np.zeros((dim, dim)), eye]])
    qm = q * np.block([[dt**3 / 3.0 * eye, dt**2 / 2.0 * eye], [dt**2 / 2.0 * eye, dt * eye]])
    return g, qm


class ConstantVelocityKF:
    """Kalman filter on [pos, vel] with position measurements (H = [I 0])."""

    def __init__(self, dim: int, q: float):
        self.dim = dim
        self.q = float(q)
        self.x = np.zeros(2 * dim)  # [pos, vel]; meaningful once initialised
        self.P = np.zeros((2 * dim, 2 * dim))
        self.initialised = False

    def initialise(self, position: np.ndarray, pos_cov: np.ndarray,
                   velocity: np.ndarray | None = None, vel_var: float = 1.0) -> None:
        m = self.dim
        self.x = np.concatenate([np.asarray(position, float),
                                 np.zeros(m) if velocity is None else np.asarray(velocity, float)])
        self.P = np.zeros((2 * m, 2 * m))
        self.P[:m, :m] = pos_cov
        self.P[m:, m:] = vel_var * np.eye(m)
        self.initialised = True

    def predict(self, dt: float, control: np.ndarray | None = None) -> None:
        """CV prediction; with `control` (commanded velocity, known input) the velocity is
        replaced by it: pos' = pos + dt u, vel' = u."""
        if dt <= 0.0:
            return
        m = self.dim
        g, qm = cv_model(m, dt, self.q)
        if control is None:
            self.x = g @ self.x
            self.P = g @ self.P @ g.T + qm
        else:
            u = np.asarray(control, dtype=float)
            gu = np.zeros_like(g)
            gu[:m, :m] = np.eye(m)
            self.x = np.concatenate([self.x[:m] + dt * u, u])
            self.P = gu @ self.P @ gu.T + qm
        self.P = 0.5 * (self.P + self.P.T)

    def update(self, z: np.ndarray, r: np.ndarray) -> None:
        """Position measurement z with covariance r (Joseph form)."""
        m = self.dim
        h = np.hstack([np.eye(m), np.zeros((m, m))])
        s = h @ self.P @ h.T + r
        k = np.linalg.solve(s, h @ self.P).T
        self.x = self.x + k @ (np.asarray(z, float) - self.x[:m])
        ikh = np.eye(2 * m) - k @ h
        self.P = ikh @ self.P @ ikh.T + k @ r @ k.T
        self.P = 0.5 * (self.P + self.P.T)


# --------------------------------------------------------------------------- tracker


def _absorb(flt: ConstantVelocityKF, fix: TdoaFix, vel_var: float) -> None:
    """A good fix updates the filter, or starts it (velocity variance vel_var)."""
    if fix.position is None or fix.covariance is None:
        return
    if flt.initialised:
        flt.update(fix.position, fix.covariance)
    else:
        flt.initialise(fix.position, fix.covariance, vel_var=vel_var)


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


# --------------------------------------------------------------------------- tuning


@dataclass(frozen=True)
class TuningRow:
    q: float
    rmse: float  # target position RMSE (m) over all epochs and tuning seeds


def _hashable(value):
    if isinstance(value, np.ndarray):
        return tuple(np.asarray(value, dtype=float).ravel().tolist()) + (value.shape,)
    if isinstance(value, list | tuple):
        return tuple(_hashable(v) for v in value)
    return value


def _scenario_key(sc) -> tuple:
    """The fields the open-loop target tuning depends on."""
    target = (sc.target.kind,) + tuple((f, _hashable(getattr(sc.target, f)))
                                        for f in sc.target.__struct_fields__)
    return (sc.dimension, float(sc.signal_speed), float(sc.epoch_interval), int(sc.epochs),
            _hashable(sc.anchors), target, sc.noise, int(sc.estimator.min_anchors))


class _Keyed:
    """Carries a scenario into an lru_cache'd function, hashed by its relevant fields."""

    def __init__(self, sc, seeds: tuple[int, ...], grid: tuple[float, ...], progress=None):
        self.sc = sc
        self.key = (_scenario_key(sc), seeds, grid)
        self.progress = progress  # not part of the key: only used on a cache miss

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, _Keyed) and self.key == other.key


def target_fixes(sc, seed: int, range_scale: float = 1.0
                 ) -> tuple[np.ndarray, list[TdoaFix]]:
    """Open-loop target data of one seed: true positions (epochs, m) and the TDOA fixes.

    Samples are drawn exactly as the simulator draws the target's anchor TOAs
    (`MeasurementModel.from_scenario(sc, seed)`, emitter "target/0"). With all anchors
    present (N >= m + 2) the fixes are identical to the tracker's; only the fallback start
    of Gauss-Newton when the closed form is unavailable differs (previous fix here, the
    filter's prediction in the tracker).
    """
    from ..measurement import MeasurementModel
    from ..trajectories import Trajectory

    model = MeasurementModel.from_scenario(sc, seed=seed)
    traj = Trajectory(sc.target)
    anchors = sc.anchors
    ids = [anchor_id(i) for i in range(len(anchors))]
    truth, fixes = [], []
    prev = None
    for j in range(sc.epochs):
        t = j * sc.epoch_interval
        pos, _ = traj.state(t)
        t0 = model.emission_time(j, TARGET_ID, t)
        samples = [ToaSample(ids[i], TARGET_ID, model.toa(j, ids[i], TARGET_ID, anchors[i],
                                                          pos, t0), anchors[i])
                   for i in range(len(anchors))]
        fix, _ = fix_from_samples(samples, sc.signal_speed, range_scale=range_scale, init=prev)
        if fix.ok:
            prev = fix.position
        truth.append(pos)
        fixes.append(fix)
    return np.asarray(truth), fixes


def filter_fixes(fixes: Sequence[TdoaFix], dim: int, dt: float, q: float,
                 initial_velocity_std: float = 10.0) -> np.ndarray:
    """Run the target CV filter over a sequence of fixes (same math as KalmanTracker)."""
    f = ConstantVelocityKF(dim, q)
    out = np.full((len(fixes), dim), np.nan)
    for j, fix in enumerate(fixes):
        if f.initialised and j > 0:
            f.predict(dt)
        if fix.ok:
            _absorb(f, fix, initial_velocity_std**2)
        if f.initialised:
            out[j] = f.x[:dim]
    return out


@functools.lru_cache(maxsize=64)
def _tune_cached(keyed: _Keyed) -> tuple[float, tuple[TuningRow, ...]]:
    return _tune(keyed.sc, keyed.key[1], keyed.key[2], keyed.progress)


def _tune(sc, seeds: tuple[int, ...], grid: tuple[float, ...],
          progress: Callable[[int, int, float, float], None] | None
          ) -> tuple[float, tuple[TuningRow, ...]]:
    runs = [target_fixes(sc, s) for s in seeds]
    rows = []
    for i, q in enumerate(grid):
        se, count = 0.0, 0
        for truth, fixes in runs:
            est = filter_fixes(fixes, sc.dimension, sc.epoch_interval, q)
            err = np.sum((est - truth) ** 2, axis=1)
            # An epoch without any state yet (no fix so far) is not scored.
            ok = np.isfinite(err)
            se += float(err[ok].sum())
            count += int(ok.sum())
        rmse = math.sqrt(se / count) if count else math.inf
        rows.append(TuningRow(float(q), rmse))
        if progress is not None:
            progress(i + 1, len(grid), float(q), rmse)
    best = min(rows, key=lambda row: row.rmse)
    return best.q, tuple(rows)


def tune_process_noise(scenario, seeds: Iterable[int] = DEFAULT_TUNING_SEEDS,
                       grid: Iterable[float] | None = None,
                       progress: Callable[[int, int, float, float], None] | None = None
                       ) -> tuple[float, list[TuningRow]]:
    """Grid-search the target process noise PSD q of the Kalman baseline.

    For each q in `grid` (default DEFAULT_Q_GRID: 13 log-spaced values 1e-4 .. 10 m^2/s^3)
    the target filter runs over the scenario's true target trajectory with anchor TOAs drawn
    by `MeasurementModel.from_scenario(scenario, seed=s)` for every tuning seed s (default
    1000..1009, disjoint from the evaluation seeds 0..N). The criterion is the target RMSE
    sqrt(mean over seeds and epochs of |y_hat - y|^2). The Kalman target estimate does not
    depend on the mobile sensors, so this runs open loop over the target only; the TDOA fixes
    do not depend on q and are computed once per seed.

    Returns (q_best, table) with table a list of TuningRow(q, rmse) in grid order. Results
    are cached in-process (keyed by the scenario's relevant fields, the seeds and the grid);
    `progress(i, n, q, rmse)` is called after each grid value when the search actually runs
    (not on a cache hit).
    """
    seeds_t = tuple(int(s) for s in seeds)
    grid_t = DEFAULT_Q_GRID if grid is None else tuple(float(q) for q in grid)
    if not grid_t or not seeds_t:
        raise ValueError("tune_process_noise: empty grid or seed list")
    q_best, rows = _tune_cached(_Keyed(scenario, seeds_t, grid_t, progress))
    return q_best, list(rows)


def resolve_process_noise(scenario) -> float:
    """The target process noise PSD of the Kalman baseline for `scenario`: the scenario's
    `estimator.kalman.process_noise` if it is a number, else the tuned value (cached)."""
    q = scenario.estimator.kalman.process_noise
    if q != "auto":
        return float(q)
    return tune_process_noise(scenario)[0]


def _resolve(scenario) -> dict:
    """Scenario hook: an "auto" process noise is searched once, before a study."""
    if scenario.estimator.kalman.process_noise != "auto":
        return {}
    return {"process_noise": resolve_process_noise(scenario)}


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
