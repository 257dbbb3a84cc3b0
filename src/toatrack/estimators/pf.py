"""The exact-likelihood particle filter ("pf"): the accuracy reference of the trackers.

Model (the scenario's own, `setup.noise`):

* state per particle: the target [y, v] under the constant-velocity model with process
  noise PSD q (by default the PCRB's q, so the filter's motion prior is the bound's), and
  every mobile sensor z_k, moved as commanded (z' = z + dT cap(u), the known input) plus
  an optional random walk (`mobile_process_noise`, 0 = exactly as commanded, as the
  simulated vehicle does: then the mobile's own TOAs carry no information and are not
  evaluated);
* one TOA of an emitter at distance d from its receiver, in metres (c = signal speed):
  r = b + d + e, e = d n + eps, with n >= 0 the multipath (half-normal of scale sigma_p,
  or uniform on [0, sqrt(12) sigma_p]) and eps the sensing noise (Gaussian sigma_s, or
  uniform on [-sqrt(3) sigma_s, sqrt(3) sigma_s]): the residual density is the
  skew-normal of pcrb.log_density, or the trapezoid of two uniforms (Example 5);
* b: the unknown emission time of the emitter in this epoch (prior N(c T_j, (c std)^2)),
  shared by every receiver of that emission, the target's anchors and phi rows alike (phi:
  mobile k hears the target at distance |z_k - y|, which couples the mobiles to it). It is
  integrated out per particle and emitter (`marginal_loglik`): the Gaussian factors of the
  skew-normals and the prior combine in closed form into N(b; mu, 1/h), the remaining
  product of normal CDFs is log-concave, so a few Newton steps find the mode of the
  integrand and a trapezoid rule on each side of it (the left side no wider than the
  Gaussian part, the right one no wider than the curvature at the mode) gives the integral;
  uniform noise: the integrand is supported on an interval computed exactly, a midpoint
  rule there.

Start and recovery come from the prior-free joint WMMA SDP (sdp.py's tracker, run every
epoch as a component, its boxes centred on the filter's prediction): the first target fix
starts the particles by importance sampling under a flat position prior (pf_start.py: the
likelihood's modes found from the SDP fix and from a scan of the plausible region, a
mixture proposal on them and a defensive uniform one, weights likelihood / proposal), so
the start's covariance covers its error even when the fix is far off. The filter restarts
the same way when the evidence of the epoch's TOAs under such a fresh start (flat over the
anchors' bounding box) beats the prediction's at the prior odds `lost_prior` (tested when the SDP
fix leaves the cloud's gate, the effective sample size collapses or no particle has a
finite likelihood), or when the fix stays outside the gate for `lost_epochs` epochs.

Random numbers: one generator per epoch keyed by (seed of reset(seed), epoch), so a run is
a pure function of its inputs (paired Monte Carlo, offline == distributed).

The likelihood is in `pf_likelihood.py`, the settings in `pf_settings.py`, the start in
`pf_start.py`; this module is the filter (their names re-exported).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
from scipy import special

from ..model import EpochData, Estimate
from .base import (
    Estimator,
    TrackerSetup,
    TrackState,
    array,
    default_region,
    epoch_status,
    mat,
    vec,
)
from .cv_filter import cv_model
from .epoch import EpochPreparer, PreparedEpoch
from .pf_likelihood import (
    _ONE,
    _TAIL,
    _curvature,
    _log_ndtr,
    _loglik_uniform,
    _mills,
    marginal_loglik,
)
from .pf_settings import PfSettings
from .pf_start import start_cloud
from .registry import EstimatorInfo
from .sdp import SdpSettings, SdpTracker

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = ["ESTIMATORS", "ParticleFilter", "PfSettings", "marginal_loglik", "_ONE", "_TAIL",
           "_curvature", "_log_ndtr", "_loglik_uniform", "_mills"]

_STREAM = 0x5046  # "PF": the keyed stream of this filter's draws


# --------------------------------------------------------------------------- filter


def _systematic(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of a systematic resample of normalised `weights`."""
    n = len(weights)
    c = np.cumsum(weights)
    c[-1] = 1.0
    return np.searchsorted(c, (rng.random() + np.arange(n)) / n)


def _draw(rng: np.random.Generator, mean: np.ndarray, cov: np.ndarray, n: int) -> np.ndarray:
    """n draws of N(mean, cov), cov only positive semi-definite (a mobile moved exactly as
    commanded has none): through its eigen-decomposition, negative rounding clipped."""
    lam, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    root = vecs * np.sqrt(np.clip(lam, 0.0, None))
    return mean[None] + rng.standard_normal((n, len(mean))) @ root.T


def _weighted_cov(x: np.ndarray, w: np.ndarray, mean: np.ndarray) -> np.ndarray:
    d = x - mean
    c = (d * w[:, None]).T @ d
    return 0.5 * (c + c.T)


class ParticleFilter(Estimator):
    """The exact-likelihood particle filter (see the module docstring)."""

    name = "pf"

    def __init__(self, setup: TrackerSetup, **overrides: Any) -> None:
        super().__init__(setup)
        S = setup.settings if setup.settings is not None else PfSettings()
        if not isinstance(S, PfSettings):
            raise TypeError(f"ParticleFilter: settings must be PfSettings, got {type(S)!r}")
        if overrides:
            S = msgspec.convert({**msgspec.structs.asdict(S), **overrides}, PfSettings,
                                from_attributes=True)
        if S.process_noise == "pcrb":
            raise ValueError(
                "ParticleFilter: estimator.pf.process_noise is 'pcrb' and was not resolved; "
                "build it with estimators.make(\"pf\", scenario) or give a number")
        noise = setup.noise
        if noise is None or noise.model != "paper":
            raise ValueError("ParticleFilter: needs the paper noise model (noise.model = "
                             "\"paper\" with multipath_db and sensing_db); got "
                             f"{None if noise is None else noise.model!r}")
        self.settings = S
        self.sigma_p = float(noise.sigma_p)
        self.sigma_s = float(noise.sigma_s)
        self.distribution = noise.distribution
        self.b_std = float(setup.signal_speed * noise.emission_time_std)
        self._prep = EpochPreparer.for_setup(setup)
        sdp_setup = TrackerSetup(
            dimension=setup.dimension, signal_speed=setup.signal_speed,
            epoch_interval=setup.epoch_interval, mobile_ids=setup.mobile_ids,
            mobile_starts=setup.mobile_starts, settings=S.sdp or SdpSettings(),
            min_anchors=setup.min_anchors, noise=noise,
            mobile_max_speeds=setup.mobile_max_speeds, target=setup.target,
            region=setup.region)
        self._sdp = SdpTracker(sdp_setup, variant="wmma")
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, seed: int | None = None) -> None:
        st = self.setup
        self._seed = 0 if seed is None else int(seed)
        n, m = self.settings.particles, st.dimension
        self._y: np.ndarray | None = None  # (P, m) target positions; None before a start
        self._v = np.zeros((n, m))
        self._w = np.full(n, 1.0 / n)
        self._z = {k: np.repeat(np.asarray(st.mobile_starts[k], float)[None], n, axis=0)
                   for k in st.mobile_ids}
        self._outside = 0  # epochs in a row with the SDP fix outside the gate
        self._prep.reset()
        self._sdp.reset(seed)

    def export_state(self) -> TrackState:
        """The cloud as a Gaussian (weighted mean and joint covariance of [y, v], each
        mobile's): a resume draws a new cloud from it (the particles would not fit a
        message), so it goes on within the stated covariance, not exactly."""
        w, m = self._w, self.setup.dimension
        mean_z = {k: w @ z for k, z in self._z.items()}
        last = self._prep.last_epoch
        out = TrackState(epoch=-1 if last is None else last, target=self.setup.target,
                         estimator=self.name, mobiles={k: vec(z) for k, z in mean_z.items()},
                         mobiles_cov={k: mat(_weighted_cov(self._z[k], w, mean_z[k]))
                                      for k in mean_z},
                         extra={"seed": self._seed, "outside": self._outside,
                                "sdp": msgspec.structs.asdict(self._sdp.export_state())})
        if self._y is not None:
            yv = np.hstack([self._y, self._v])
            mu = w @ yv
            out.position, out.velocity = vec(mu[:m]), vec(mu[m:])
            out.covariance = mat(_weighted_cov(yv, w, mu))
        return out

    def resume(self, state: TrackState) -> None:
        """A new cloud drawn from the state's Gaussians (keyed by the seed and the state's
        epoch, so a resume is reproducible); no covariance: the initial spread."""
        S, st = self.settings, self.setup
        n, m = S.particles, st.dimension
        ex = state.extra if state.estimator == self.name else {}
        self._seed = int(ex.get("seed", self._seed))
        rng = np.random.default_rng(np.random.SeedSequence(
            [self._seed, max(int(state.epoch), 0), _STREAM, 1]))
        if state.position is not None:
            mu = np.concatenate([array(state.position, (m,)), np.zeros(m)
                                 if state.velocity is None else array(state.velocity, (m,))])
            cov = (array(state.covariance, (2 * m, 2 * m)) if state.covariance is not None
                   else np.diag([S.initial_spread ** 2] * m + [S.initial_velocity_std ** 2] * m))
            yv = _draw(rng, mu, cov, n)
            self._y, self._v = yv[:, :m], yv[:, m:]
        for k in st.mobile_ids:
            if k in state.mobiles:
                cov = (array(state.mobiles_cov[k], (m, m)) if k in state.mobiles_cov
                       else np.zeros((m, m)))
                self._z[k] = _draw(rng, array(state.mobiles[k], (m,)), cov, n)
        self._w = np.full(n, 1.0 / n)
        self._outside = int(ex.get("outside", 0))
        if "sdp" in ex:
            self._sdp.resume(msgspec.convert(ex["sdp"], TrackState))
        else:
            self._sdp.resume(state)
        self._prep.resume(state.epoch)

    def _rng(self, epoch: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self._seed, int(epoch), _STREAM]))

    # ------------------------------------------------------------------ likelihood

    def _target_loglik(self, prep: PreparedEpoch, ys: np.ndarray) -> tuple[np.ndarray, int]:
        """log p(target rows and phi rows | particle) with the target's emission time
        integrated out; also the number of rows used. Positions other than the particles
        (the start's search: any number of rows) see each mobile at its cloud's mean."""
        c = self.setup.signal_speed
        er = prep.rows[prep.target]
        X = er.positions
        toas: list[np.ndarray] = [er.toa]
        dists = [np.linalg.norm(ys[:, None, :] - X[None], axis=2)]
        for k, t in prep.phi.items():
            if k in self._z:
                z = self._z[k] if len(ys) == len(self._z[k]) else self._w @ self._z[k]
                toas.append(np.array([t]))
                dists.append(np.linalg.norm(ys - z, axis=-1).reshape(-1, 1))
        toa = np.concatenate(toas)
        D = np.concatenate(dists, axis=1)
        ref = float(toa.min())
        a = c * (toa - ref)[None] - D
        ll = marginal_loglik(a, D, sigma_p=self.sigma_p, sigma_s=self.sigma_s,
                             distribution=self.distribution, b_mean=c * (prep.time - ref),
                             b_std=self.b_std, points=self.settings.quadrature_points,
                             newton_steps=self.settings.newton_steps)
        return ll, len(toa)

    def _mobile_loglik(self, prep: PreparedEpoch, k: str) -> np.ndarray:
        c = self.setup.signal_speed
        er = prep.rows[k]
        D = np.linalg.norm(self._z[k][:, None, :] - er.positions[None], axis=2)
        ref = float(er.toa.min())
        a = c * (er.toa - ref)[None] - D
        return marginal_loglik(a, D, sigma_p=self.sigma_p, sigma_s=self.sigma_s,
                               distribution=self.distribution, b_mean=c * (prep.time - ref),
                               b_std=self.b_std, points=self.settings.quadrature_points,
                               newton_steps=self.settings.newton_steps)

    # ------------------------------------------------------------------ step

    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        t0 = time.perf_counter()
        sdp_est = self._sdp.step(data, controls, expected)
        t_sdp = time.perf_counter() - t0
        st, S = self.setup, self.settings
        m, n = st.dimension, S.particles
        tgt = st.target
        prep = self._prep.prepare(data, expected)
        notes = prep.notes(st.min_anchors)
        rng = self._rng(data.epoch)
        sdp_fix = sdp_est.sdp_position

        # prediction: the target by the CV model, the mobiles as commanded
        if prep.dt is not None:
            dt = prep.dt
            for k in st.mobile_ids:
                self._z[k] = self._z[k] + dt * self._command(k, controls)
                if S.mobile_process_noise > 0:
                    self._z[k] = self._z[k] + math.sqrt(S.mobile_process_noise * dt) * \
                        rng.standard_normal((n, m))
            if self._y is not None:
                g, q = cv_model(m, dt, float(S.process_noise))
                noise = rng.standard_normal((n, 2 * m)) @ np.linalg.cholesky(q).T
                self._y, self._v = (self._y + dt * self._v + noise[:, :m],
                                    self._v + noise[:, m:])

        with np.errstate(divide="ignore"):  # particles of zero likelihood (uniform)
            logw = np.log(self._w)
        mobile_predicted = False
        for k in st.mobile_ids:
            if not prep.usable[k]:
                mobile_predicted = True
            elif S.mobile_process_noise > 0:
                logw = logw + self._mobile_loglik(prep, k)

        if np.isfinite(logw).any():
            logw_base = logw - special.logsumexp(logw)  # normalised, before the target
        else:
            logw_base = np.full(n, -math.log(n))
        restarted = ""
        n_toa = 0
        target_usable = prep.usable[tgt]
        if target_usable and sdp_fix is not None and self._y is None:
            notes.append("started from the SDP fix")
            self._y, self._v, logw, n_toa = self._fresh_cloud(prep, sdp_fix, rng, logw_base)
        elif target_usable and self._y is not None:
            ll, n_toa = self._target_loglik(prep, self._y)
            logw = logw_base + ll
            if sdp_fix is not None:
                restarted, fresh = self._check_track(prep, sdp_fix, rng, logw_base, logw)
                if restarted:
                    logw = fresh
        if not np.isfinite(logw).any():  # nothing to weigh by: keep the prediction
            logw = logw_base if np.isfinite(logw_base).any() else np.zeros(n)
            notes.append("no finite likelihood: the prediction is kept")
        w = np.exp(logw - logw.max())
        w /= w.sum()

        mean_z = {k: w @ self._z[k] for k in st.mobile_ids}
        mobiles_cov = {k: _weighted_cov(self._z[k], w, mean_z[k]) for k in st.mobile_ids}
        if self._y is not None:
            y = w @ self._y
            cov = _weighted_cov(self._y, w, y)
            v = w @ self._v
        else:
            y = sdp_est.position.copy()
            v = sdp_est.velocity.copy()
            cov = None
        if restarted:
            notes.append(restarted)

        # resample when the effective sample size is low
        ess = 1.0 / float(w @ w)
        if ess < S.resample_threshold * n:
            idx = _systematic(w, rng)
            if self._y is not None:
                self._y, self._v = self._y[idx], self._v[idx]
            for k in st.mobile_ids:
                self._z[k] = self._z[k][idx]
            w = np.full(n, 1.0 / n)
        self._w = w
        # the SDP's next boxes are centred on the filter's prediction
        self._sdp.set_track(y if self._y is not None else None,
                            v if self._y is not None else None, mean_z)

        target_predicted = self._y is None or not target_usable
        status = epoch_status(target_predicted, bool(prep.missing or mobile_predicted
                                                     or prep.rejected or restarted))
        t_all = time.perf_counter() - t0
        return Estimate(
            epoch=data.epoch, position=np.asarray(y, float), velocity=np.asarray(v, float),
            mobiles={k: z.copy() for k, z in mean_z.items()}, estimator=self.name,
            status=status, iterations=sdp_est.iterations, n_toa=n_toa,
            missing=list(prep.missing), solve_s=t_all, solver_s=sdp_est.solver_s, target=tgt,
            detail="; ".join(notes), position_cov=cov,
            mobiles_cov=mobiles_cov if S.mobile_process_noise > 0 else {},
            sdp_position=None if sdp_fix is None else np.asarray(sdp_fix, float).copy(),
            sdp_mobiles=dict(sdp_est.sdp_mobiles), rejected=dict(prep.rejected),
            timings={"sdp": t_sdp, "filter": t_all - t_sdp})

    def _command(self, k: str, controls: Mapping[str, np.ndarray] | None) -> np.ndarray:
        """The velocity mobile k executed over the last epoch: its command, capped at its
        top speed as the vehicle does (none: at rest)."""
        u = controls.get(k) if controls else None
        if u is None:
            return np.zeros(self.setup.dimension)
        u = np.asarray(u, float)
        vmax = self.setup.mobile_max_speeds.get(k, 0.0)
        speed = float(np.sqrt(u @ u))
        return u * (vmax / speed) if vmax > 0 and speed > vmax else u

    def _fresh_cloud(self, prep: PreparedEpoch, fix: np.ndarray, rng: np.random.Generator,
                     logw_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """A start without a prior (pf_start.start_cloud: modes of the likelihood found
        from the SDP fix and a scan of the plausible region, a mixture proposal on them),
        velocities from their prior. Returns (positions, velocities, log weights =
        logw_base + log likelihood - log proposal, rows used)."""
        S = self.settings
        n, m = S.particles, self.setup.dimension
        rows = [0]

        def loglik(Y: np.ndarray) -> np.ndarray:
            ll, rows[0] = self._target_loglik(prep, Y)
            return ll

        region = self.setup.region or default_region(prep.rows[prep.target].positions)
        Y, ll, lq = start_cloud(loglik, fix, region, n, rng, S.initial_spread)
        V = S.initial_velocity_std * rng.standard_normal((n, m))
        return Y, V, logw_base + ll - lq, rows[0]

    def _check_track(self, prep: PreparedEpoch, fix: np.ndarray, rng: np.random.Generator,
                     logw_base: np.ndarray, logw: np.ndarray
                     ) -> tuple[str, np.ndarray | None]:
        """Is the track lost? Cheap screens first (the SDP fix outside the cloud's gate,
        a collapsed effective sample size, no finite likelihood); then a Bayes factor:
        the evidence of this epoch's TOAs under the prediction against a fresh start at
        the SDP fix with a flat prior over the anchors' bounding box, at prior odds
        lost_prior. Restarts (the fresh cloud replaces the particles) when the fresh start
        wins, or when the fix stayed outside the gate for lost_epochs epochs; returns the
        reason ("" if the track is kept) and the fresh cloud's log weights."""
        assert self._y is not None  # called only on a started track
        S = self.settings
        n, m = S.particles, self.setup.dimension
        finite = np.isfinite(logw).any()
        ev_pred = special.logsumexp(logw) if finite else -np.inf
        outside, collapsed = True, True
        if finite:
            w = np.exp(logw - logw.max())
            w /= w.sum()
            y = w @ self._y
            gate = _weighted_cov(self._y, w, y) + S.sdp_fix_std**2 * np.eye(m)
            dev = y - fix
            outside = float(dev @ np.linalg.solve(gate, dev)) > S.gate_chi2
            collapsed = 1.0 / float(w @ w) < 0.01 * n
        self._outside = self._outside + 1 if outside else 0
        if not (outside or collapsed):
            return "", None
        Yf, Vf, fresh, _ = self._fresh_cloud(prep, fix, rng, logw_base)
        X = prep.rows[prep.target].positions
        area = float(np.prod(np.maximum(X.max(axis=0) - X.min(axis=0), 1.0)))
        ev_lost = special.logsumexp(fresh) - math.log(area) if np.isfinite(fresh).any() \
            else -np.inf
        p = S.lost_prior
        if ev_lost + math.log(p) > ev_pred + math.log1p(-p):
            why = (f"track lost (evidence of a fresh start e^{ev_lost - ev_pred:.3g} times "
                   "the prediction's): restarted from the SDP fix")
        elif self._outside >= S.lost_epochs:
            why = (f"the SDP fix was outside the gate for {self._outside} epochs: "
                   "restarted from it")
        else:
            return "", None
        self._y, self._v = Yf, Vf
        self._outside = 0
        return why, fresh


# ------------------------------------------------------------------ registry


class _TomlInline(str):
    """A TOML inline table that the registry's override writer (value!r) keeps as is."""

    def __repr__(self) -> str:
        return str(self)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)


def _resolve(scenario: Scenario) -> dict:
    """Scenario hook: the PCRB's process noise fixed once, and the scenario's SDP settings
    copied into the anchor's (so it solves the same WMMA as the `wmma` estimator)."""
    out: dict = {}
    S = scenario.estimator.pf
    if S.process_noise == "pcrb":
        q = scenario.pcrb.process_noise
        if q == "kalman":
            from .kalman import resolve_process_noise

            q = resolve_process_noise(scenario)
        out["process_noise"] = float(q)
    if S.sdp is None:
        sdp = msgspec.structs.asdict(scenario.estimator.sdp)
        out["sdp"] = _TomlInline("{" + ", ".join(f"{k} = {_toml_value(v)}"
                                                 for k, v in sdp.items()) + "}")
    return out


ESTIMATORS = [EstimatorInfo(
    name="pf",
    summary="exact-likelihood particle filter (skew-normal or uniform TOA noise, emission "
            "time integrated out per particle, target and mobiles, phi), started and "
            "recovered from the joint WMMA SDP fix; the accuracy reference",
    factory=ParticleFilter, table="pf", settings=PfSettings, uses_phi=True, stochastic=True,
    color="tab:brown", rank=40, default_study=False, resolve=_resolve)]

