"""`MapTracker`: the epoch loop of the MAP tracker (see toatrack.estimators.map_tracker's
docstring for the method; the decisions are in policies.py, the fit in solver.py)."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import msgspec
import numpy as np

from ...model import EpochData, Estimate
from ..base import Estimator, TrackerSetup, TrackState, array, epoch_status, mat, vec
from ..epoch import EpochPreparer, PreparedEpoch
from ..kalman import tdoa_fix
from ..likelihood import likelihood_for
from ..sdp import SdpTracker
from .policies import (
    ConsistencyScale,
    FitTest,
    InnovationTest,
    LinkDetector,
    ManeuverAdaptation,
    PosteriorGate,
    PredictionGate,
    RestartPolicy,
    count,
)
from .rows import Link, RowBuilder, Rows
from .settings import MapSettings
from .solver import Fit, MapSolver, Prior, inverse
from .state import FilterState, StateLayout


@dataclass(frozen=True, eq=False)
class RobustFit:
    """One epoch's gated MAP: the posterior and what the gates and tests said."""

    x: np.ndarray
    P: np.ndarray
    rejected: dict[str, int]
    suspect: bool  # the lost-track test fired: try a restart
    inliers: int  # rows within the posterior gate
    cost: float  # sum of the rows' truncated squared normal scores at the posterior
    z: np.ndarray  # every row's normal score at the posterior
    keys: tuple[Link, ...]  # the links of those rows
    used: int  # rows in the fit
    nis: float | None  # the target's normalised innovation against the prediction


@dataclass(frozen=True, eq=False)
class Restart:
    """A track re-started from a prior-free fix."""

    fit: RobustFit
    sdp_target: np.ndarray | None
    sdp_mobiles: dict[str, np.ndarray]


class MapTracker(Estimator):
    """See toatrack.estimators.map_tracker."""

    name = "map"

    def __init__(self, setup: TrackerSetup):
        super().__init__(setup)
        S = setup.settings if isinstance(setup.settings, MapSettings) else MapSettings()
        if S.process_noise == "kalman":
            raise ValueError("MapTracker: estimator.map.process_noise is 'kalman' and was not "
                             "resolved; build it with estimators.make(\"map\", scenario)")
        self.settings = S
        self.q = float(S.process_noise)
        self.layout = StateLayout(setup.dimension, setup.target, tuple(setup.mobile_ids))
        self.m = setup.dimension
        self.mids = self.layout.mobiles
        self.solver = MapSolver(self.layout, likelihood_for(setup.noise, S.sensing_floor),
                                S.iterations, S.tolerance)
        self.rows = RowBuilder(self.layout, setup.signal_speed, S.use_phi)
        self.gate = PredictionGate(S.glitch_gate, S.lost_fraction)
        self.posterior_gate = PosteriorGate(S.outlier_gate, S.max_rejections,
                                            setup.min_anchors)
        self.innovation = InnovationTest(S.innovation_gate, self.layout)
        self.fit_test = FitTest(S.fit_test, S.outlier_gate)
        self.maneuver = ManeuverAdaptation(S.maneuver_quantile, self.innovation)
        self.restart = RestartPolicy(S.restart_margin)
        uwb_model = setup.noise is not None and setup.noise.model == "uwb"
        # the receiver monitor's null (zero-mean, independent scores) is not the uwb model's,
        # whose per-link biases and NLOS episodes are persistent by design (MapSettings)
        self.links = LinkDetector.from_settings(S, setup.min_anchors, receivers=not uwb_model)
        self.consistency = ConsistencyScale.from_settings(S)
        self._bias_var = 0.0
        if S.bias_floor and uwb_model and setup.noise is not None:
            from ...noise_models import UwbNoise

            uwb = setup.noise.uwb if setup.noise.uwb is not None else UwbNoise()
            self._bias_var = float(uwb.bias_std) ** 2
        self._floor: np.ndarray | None = None
        self._sdp = SdpTracker(TrackerSetup(
            dimension=setup.dimension, signal_speed=setup.signal_speed,
            epoch_interval=setup.epoch_interval, mobile_ids=setup.mobile_ids,
            mobile_starts=setup.mobile_starts, settings=S.sdp, min_anchors=setup.min_anchors,
            noise=setup.noise, mobile_max_speeds=setup.mobile_max_speeds,
            target=setup.target), "wmma")
        c_std = setup.signal_speed * (setup.noise.emission_time_std if setup.noise else 1.0)
        b_prec = 1.0 / max(c_std * c_std, 1e-12) if c_std > 0 else 1e12
        self._bprec = np.full(self.layout.nslot, b_prec)
        self._prep = EpochPreparer.for_setup(setup)
        self._clock = _Stopwatch()
        self.state = FilterState.initial(self.layout, setup.mobile_starts,
                                         S.initial_mobile_std)
        self._pending: tuple[np.ndarray, float, np.ndarray | None] | None = None
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, seed: int | None = None) -> None:
        self.state = FilterState.initial(self.layout, self.setup.mobile_starts,
                                         self.settings.initial_mobile_std)
        self._pending = None
        self.links.reset()
        self.consistency.reset()
        self._prep.reset()
        self._sdp.reset()

    @property
    def x(self) -> np.ndarray:
        return self.state.x

    @property
    def P(self) -> np.ndarray:
        return self.state.P

    @property
    def has_target(self) -> bool:
        return self.state.has_target

    @property
    def newton_iterations(self) -> int:
        return self.solver.newton_iterations

    @property
    def flagged_links(self) -> set[Link]:
        """(receiver, emitter) links the detector currently leaves out."""
        return set(self.links.flagged)

    def export_state(self) -> TrackState:
        """The track after the last step; `extra` holds the whole state (so a resume is
        exact): x, P, the link detector's averages and flags, the consistency scale, the
        SDP anchor's track. `covariance` is the reported one (as position_cov: the
        filter's times the consistency scale, plus the bias floor)."""
        s = self.state
        last = self._prep.last_epoch
        on = s.has_target
        return TrackState(
            epoch=-1 if last is None else last, target=self.setup.target, estimator=self.name,
            position=vec(s.position) if on else None, velocity=vec(s.velocity) if on else None,
            covariance=mat(self._reported_cov()) if on else None,
            mobiles={mid: vec(s.mobile(k)) for k, mid in enumerate(self.mids)},
            mobiles_cov={mid: mat(s.mobile_cov(k)) for k, mid in enumerate(self.mids)},
            extra={"x": vec(s.x), "P": mat(s.P), "has_target": on,
                   "links": [[r, e, float(v)] for (r, e), v in self.links.average.items()],
                   "flagged": sorted([r, e] for r, e in self.links.flagged),
                   "receivers": {r: [[t, n] for t, n in w] for r, w in self.links.scores.items()},
                   "biased": sorted(self.links.biased),
                   "consistency": [self.consistency.value, self.consistency.samples],
                   "sdp": msgspec.structs.asdict(self._sdp.export_state())})

    def resume(self, state: TrackState) -> None:
        """Go on from `state`: exactly from a map state (its `extra`), else from the
        generic part (position, velocity, covariance, mobiles; the rest as at a start)."""
        L, S, ex, m = self.layout, self.settings, state.extra, self.m
        s = self.state
        if state.estimator == self.name and "x" in ex:
            x, P = array(ex["x"], (L.ns,)), array(ex["P"], (L.ns, L.ns))
            average = {(str(r), str(e)): float(v) for r, e, v in ex.get("links", [])}
            flagged = {(str(r), str(e)) for r, e in ex.get("flagged", [])}
            self._sdp.resume(msgspec.convert(ex["sdp"], TrackState))
            s.x, s.P, s.has_target = x, P, bool(ex["has_target"])
            self.links.average, self.links.flagged = average, flagged
            self.links.restore_receivers(ex.get("receivers", {}), ex.get("biased", []))
            if "consistency" in ex:
                k, n = ex["consistency"]
                self.consistency.value, self.consistency.samples = float(k), int(n)
            else:
                self.consistency.restart()
        else:
            for k, mid in enumerate(self.mids):
                sl = L.slot(k + 1)
                if mid in state.mobiles:
                    s.x[sl] = array(state.mobiles[mid], (m,))
                if mid in state.mobiles_cov:
                    s.P[sl, sl] = array(state.mobiles_cov[mid], (m, m))
            if state.position is not None:
                v = None if state.velocity is None else array(state.velocity, (m,))
                s.start_target(array(state.position, (m,)), S.initial_position_std, v,
                               S.initial_velocity_std)
                if state.covariance is not None:
                    idx = L.target_block
                    s.P[np.ix_(idx, idx)] = array(state.covariance, (2 * m, 2 * m))
            self._sdp.resume(state)
            self.consistency.restart()  # another estimator's covariance: start again
        self._prep.resume(state.epoch)

    def start_track(self, position: np.ndarray, position_std: float = 0.5,
                    velocity: np.ndarray | None = None,
                    velocity_std: float | None = None) -> None:
        """Start the target's track at a given prior (a hand-over, or a test of a wrong
        prior); applied at the next epoch."""
        self._pending = (np.asarray(position, float).copy(), float(position_std),
                         None if velocity is None else np.asarray(velocity, float).copy())

    # ------------------------------------------------------------------ step

    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        t0 = time.perf_counter()
        clock = self._clock = _Stopwatch()
        st, S = self.setup, self.settings
        prep = self._prep.prepare(data, expected)
        commands = self._commands(controls or {})
        clock.start("filter")
        self.state.predict(prep.dt or 0.0, self.q, commands, S.mobile_process_noise)
        if self._pending is not None:
            y0, std, v0 = self._pending
            self._pending = None
            self.state.start_target(y0, std, v0, S.initial_velocity_std)
        # the SDP anchor, its boxes around this filter's prediction
        clock.start("sdp")
        sdp_est = self._sdp.step(data, controls or {}, expected)
        clock.start("filter")
        solver_s = sdp_est.solver_s
        sdp_target = sdp_est.sdp_position
        sdp_mobiles = dict(sdp_est.sdp_mobiles)
        notes = prep.notes(st.min_anchors)
        rejected = dict(prep.rejected)
        target_usable = prep.usable[st.target]
        started = not self.state.has_target and target_usable and self._start(prep, sdp_target)
        rows_all = self.rows.build(prep, self.state.has_target and target_usable)
        restarted = False
        fit = self._robust_fit(rows_all, self.state) if len(rows_all) else None
        if fit is not None and fit.suspect:
            alt, alt_s = self._restart_candidate(data, controls or {}, expected, prep)
            solver_s += alt_s
            if alt is not None and self.restart.better(alt.fit.cost, fit.cost):
                fit, restarted = alt.fit, True
                self.state.has_target = True
                notes.append("track re-started from the prior-free SDP fix")
                if alt.sdp_target is not None:
                    sdp_target, sdp_mobiles = alt.sdp_target, alt.sdp_mobiles
        if fit is not None:
            self.state.x, self.state.P = fit.x, fit.P
            for why, n in fit.rejected.items():
                count(rejected, why, n)
            self.links.update(fit.keys, fit.z)
            if restarted or started:
                self.consistency.restart()
            elif not fit.suspect:
                self.consistency.update(fit.nis, self.m)
        clock.stop()
        if self.state.has_target:  # the SDP's own track follows the filter
            self._sdp.set_track(self.state.position, self.state.velocity, self.state.mobiles())
        self._update_floor(rows_all)
        return self._estimate(data, prep, fit, rejected, notes, restarted, t0, solver_s,
                              sdp_target, sdp_mobiles)

    def _estimate(self, data: EpochData, prep: PreparedEpoch, fit: RobustFit | None,
                  rejected: dict[str, int], notes: list[str], restarted: bool, t0: float,
                  solver_s: float, sdp_target: np.ndarray | None,
                  sdp_mobiles: dict[str, np.ndarray]) -> Estimate:
        st, m, s = self.setup, self.m, self.state
        target_predicted = not (s.has_target and prep.usable[st.target])
        if not s.has_target:
            notes.append("target: no track yet, reporting the anchor centroid")
        mobiles = s.mobiles()
        mobiles_cov = {mid: s.mobile_cov(k).copy() for k, mid in enumerate(self.mids)}
        mobile_predicted = any(not prep.usable[mid] for mid in self.mids)
        gated = 0 if fit is None else sum(fit.rejected.values())
        status = epoch_status(target_predicted, bool(prep.missing or mobile_predicted
                                                     or rejected or gated))
        if gated and fit is not None:
            notes.append("gated: " + ", ".join(f"{n} {why}" for why, n in sorted(
                fit.rejected.items())))
        return Estimate(
            epoch=data.epoch, position=s.position.copy() if s.has_target
            else self._centroid(prep), velocity=s.velocity.copy() if s.has_target
            else np.zeros(m), mobiles=mobiles, estimator=self.name, status=status,
            iterations=1 + int(restarted), n_toa=0 if fit is None else fit.used,
            missing=list(prep.missing), solve_s=time.perf_counter() - t0,
            solver_s=solver_s, target=st.target, detail="; ".join(notes),
            position_cov=self._reported_cov()[:m, :m] if s.has_target else None,
            mobiles_cov=mobiles_cov,
            sdp_position=None if sdp_target is None else np.asarray(sdp_target, float).copy(),
            sdp_mobiles={k: np.asarray(v, float).copy() for k, v in sdp_mobiles.items()},
            rejected=rejected, timings=self._clock.timings())

    # ------------------------------------------------------------------ helpers

    def _command(self, k: str, controls: dict[str, np.ndarray]) -> np.ndarray:
        """The velocity mobile k executed: its command, capped at its max speed."""
        u = controls.get(k)
        if u is None:
            return np.zeros(self.m)
        u = np.asarray(u, float)
        vmax = self.setup.mobile_max_speeds.get(k, 0.0)
        if vmax > 0:
            sp = float(np.sqrt(u @ u))
            if sp > vmax:
                u = u * (vmax / sp)
        return u

    def _commands(self, controls: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {mid: self._command(mid, controls) for mid in self.mids}

    def _start(self, prep: PreparedEpoch, sdp_target: np.ndarray | None) -> bool:
        """Start the target's track from the SDP's prior-free fix, or from the target's
        own TDOA fix where the SDP has none or where the TDOA fix's MAP explains the rows
        better by the restart's margin: the SDP's can be a wrong local solution (a
        corridor's anchors in two lines: 6.8 m off on a tuning scene). False: no fix."""
        S = self.settings
        starts = [np.asarray(y, float) for y in (sdp_target, self._tdoa_init(prep))
                  if y is not None and np.all(np.isfinite(y))]
        trials = []
        for y0 in starts:
            trial = self.state.copy()
            trial.start_target(y0, S.initial_position_std, None, S.initial_velocity_std)
            trials.append(trial)
        if not trials:
            return False
        if len(trials) > 1 and sdp_target is not None:
            rows = self.rows.build(prep, True)
            cost = [self._robust_fit(rows, t).cost for t in trials]
            if not self.restart.better(cost[1], cost[0]):
                trials.pop()
        self.state = trials[-1]
        return True

    def _tdoa_init(self, prep: PreparedEpoch) -> np.ndarray | None:
        rows = prep.rows[self.setup.target]
        if not prep.usable[self.setup.target]:
            return None
        fix = tdoa_fix(rows.positions, rows.ranges(self.setup.signal_speed))
        return fix.position if fix.ok else None

    def _centroid(self, prep: PreparedEpoch) -> np.ndarray:
        P = [r.positions for r in prep.rows.values() if len(r)]
        return np.concatenate(P).mean(axis=0) if P else np.zeros(self.m)

    # ------------------------------------------------------------------ the robust fit

    def _robust_fit(self, rows_all: Rows, state: FilterState) -> RobustFit:
        """Gates, MAP, posterior gate (module docstring, steps 3-4) from the prediction
        `state`."""
        mu, P = state.x.copy(), state.P.copy()
        keep, rejected = self.links.leave_out(rows_all)
        prior = self._prior(mu, P)
        g = self.gate.apply(self.solver, rows_all, prior, keep)
        for why, n in g.rejected.items():
            count(rejected, why, n)
        failed = dict(g.failed)
        rows = rows_all.take(g.keep)
        fit = self.solver.fit(rows, prior, mu.copy(), g.offsets)
        suspect = False
        nis0: float | None = None
        k = self.consistency.value
        if state.has_target and not g.jumped:
            nis = self.innovation.nis(fit.H, prior.Lam, fit.x, mu, P, rows)
            nis0 = nis.get(0)
            adapt = self.maneuver.adapt(nis, P, k)
            suspect |= adapt.lost
            if adapt.P is not None:  # the prior was too sharp: refit from the prediction
                P = adapt.P
                prior = self._prior(mu, P)
                fit = self.solver.fit(rows, prior, mu.copy(), g.offsets)
        if prior.phi.slots:  # the phi rows re-linearised once under the posterior
            Cp = inverse(fit.H)[:self.layout.ns, :self.layout.ns]
            prior = prior.relinearised(self.layout, fit.x, Cp, self.settings.phi_linearise_ratio)
            fit = self.solver.fit(rows, prior, fit.x, fit.b)
        fit, rows, C, z_fit = self._posterior_gate(fit, rows, prior, rejected, failed)
        suspect |= any(self.gate.lost(nf, g.kept.get(e_i, 0)) for e_i, nf in failed.items())
        ns = self.layout.ns
        Pn = C[:ns, :ns]
        if len(rows) == len(rows_all):
            z_raw = z_fit
        else:  # every row's score at the posterior (the link detector, the inlier count)
            z_raw = self.solver.scores(rows_all, fit.x, fit.b, C, prior)
        gate = self.settings.outlier_gate
        if not suspect and len(rows):
            suspect = self.innovation.lost(self.innovation.nis(fit.H, prior.Lam, fit.x, mu,
                                                               P, rows), k)
        suspect = suspect or self.fit_test.fails(z_raw, keep)
        return RobustFit(fit.x, 0.5 * (Pn + Pn.T), rejected, suspect,
                         int((np.abs(z_raw) <= gate).sum()),
                         float(np.minimum(z_raw * z_raw, gate ** 2).sum()),
                         z_raw, rows_all.key, len(rows), nis0)

    def _reported_cov(self) -> np.ndarray:
        """The target's [y, v] covariance as reported: the filter's times the consistency
        scale, plus the bias floor on the position (_update_floor)."""
        idx = self.layout.target_block
        C = self.consistency.value * self.state.P[np.ix_(idx, idx)]
        if self._floor is not None:
            m = self.m
            C[:m, :m] += self._floor
        return C

    def _update_floor(self, rows: Rows) -> None:
        """The position error the links' fixed biases leave: the likelihood takes a UWB
        link's per-run bias as white noise, so the filter averages it down with time; it
        does not average out. bias_std^2 (U^T U)^-1 over the unit vectors U from the
        anchors heard to the track (None: no UWB bias, or too few anchors)."""
        self._floor = None
        s, m = self.state, self.m
        if self._bias_var <= 0 or not s.has_target or not len(rows):
            return
        sel = (rows.emitter == 0) & ~rows.phi
        if int(sel.sum()) < m:
            return
        U = s.position[None, :] - rows.X[sel]
        U = U / np.maximum(np.linalg.norm(U, axis=1), 1e-9)[:, None]
        G = U.T @ U
        if np.linalg.cond(G) < 1e8:
            self._floor = self._bias_var * np.linalg.inv(G)

    def _prior(self, mu: np.ndarray, P: np.ndarray) -> Prior:
        return Prior.of(self.layout, mu, P, self._bprec, self.settings.phi_linearise_ratio)

    def _posterior_gate(self, fit: Fit, rows: Rows, prior: Prior, rejected: dict[str, int],
                        failed: dict[int, int]) -> tuple[Fit, Rows, np.ndarray, np.ndarray]:
        """Drop the worst row beyond the posterior gate and refit, until none is."""
        dropped = 0
        while True:
            C = inverse(fit.H)
            z = self.solver.fit_scores(rows, fit, C)
            worst = self.posterior_gate.worst(z, rows, dropped)
            if worst is None:
                return fit, rows, C, z
            e_w = int(rows.emitter[worst])
            sub = np.ones(len(rows), bool)
            sub[worst] = False
            rows = rows.take(sub)
            count(rejected, "outlier")
            dropped += 1
            failed[e_w] = failed.get(e_w, 0) + 1
            fit = self.solver.fit(rows, prior, fit.x, fit.b)

    def _restart_candidate(self, data: EpochData, controls: dict[str, np.ndarray],
                           expected: Iterable[str] | None, prep: PreparedEpoch
                           ) -> tuple[Restart | None, float]:
        """The prior-free SDP fix (target box off) and the target's own TDOA fix, each
        refined by a MAP with a diffuse prior on the target: (the one that explains the
        rows best, or None without a prior-free fix; the SDP's solver seconds)."""
        S = self.settings
        self._sdp.reset()
        self._sdp.set_track(None, None, self.state.mobiles())
        self._clock.start("sdp")
        est = self._sdp.step(data, controls, expected)
        self._clock.start("filter")
        starts = [] if est.sdp_position is None else [np.asarray(est.sdp_position, float)]
        tdoa = self._tdoa_init(prep)
        if tdoa is not None and np.all(np.isfinite(tdoa)):
            starts.append(np.asarray(tdoa, float))
        best: RobustFit | None = None
        for y0 in starts:
            trial = self.state.copy()
            trial.start_target(y0, S.initial_position_std, self.state.velocity.copy(),
                               S.initial_velocity_std)
            cand = self._robust_fit(self.rows.build(prep, True), trial)
            if best is None or cand.cost < best.cost:
                best = cand
        if best is None:
            return None, est.solver_s
        return Restart(best, est.sdp_position, dict(est.sdp_mobiles)), est.solver_s


class _Stopwatch:
    """Wall and thread CPU time per stage ("sdp", "filter"); the CPU time is what a
    benchmark on a shared machine should read (timings "<stage>_cpu")."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {"sdp": 0.0, "filter": 0.0}
        self.cpu: dict[str, float] = {"sdp": 0.0, "filter": 0.0}
        self.stage: str | None = None
        self.t = self.c = 0.0

    def start(self, stage: str) -> None:
        self.stop()
        self.stage, self.t, self.c = stage, time.perf_counter(), time.thread_time()

    def stop(self) -> None:
        if self.stage is not None:
            self.wall[self.stage] += time.perf_counter() - self.t
            self.cpu[self.stage] += time.thread_time() - self.c
            self.stage = None

    def timings(self) -> dict[str, float]:
        out = dict(self.wall)
        out.update({f"{k}_cpu": v for k, v in self.cpu.items()})
        return out
