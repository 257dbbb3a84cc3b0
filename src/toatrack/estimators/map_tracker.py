"""`map`: an iterated Laplace (MAP) filter with the scenario's exact TOA likelihood,
anchored by the joint WMMA SDP (the default estimator).

State: the target [y, v] (constant velocity) and every mobile sensor's position z_k (it
moves as commanded: z' = z + dT cap(u), a small random walk around it). Each epoch:

1. **Predict** the Gaussian prior N(x_pred, P_pred) (CV model for the target with the
   process noise of the table; "kalman": the tuned value the PCRB uses, times
   `process_noise_scale`).
2. **SDP anchor**: the joint WMMA SDP (sdp.py, in process) solves the epoch with its boxes
   centred on this filter's prediction (`set_track`); its raw fixes go out as
   Estimate.sdp_position / sdp_mobiles. It starts a track (no prior: the first epoch's SDP
   has no box) and re-starts a lost one (below).
3. **Prediction gate**: every row's residual at the prediction (the emitter's offset b by a
   median) is turned into a normal score under the likelihood with the prediction's
   variance along the row added; |score| > `glitch_gate` is rejected ("glitch" if early,
   "outlier" if late). Links the detector (6) flagged are left out ("nlos" / "bias").
4. **MAP**: minimise  0.5 |x - x_pred|^2_{P_pred^-1} + sum_i nll(r_i - b_e - d_i(x); d_i)
   + the emission-time priors of the offsets, over the state and one offset b per emitter,
   by Gauss-Newton (exact gradient of the exact log-likelihood, its log-concave curvature
   as the Hessian, backtracking line search), warm-started from the prediction. The phi rows
   (a mobile's TOA of the target, offset b_target) couple y and z_k. Rows whose normal score
   at the optimum exceeds `outlier_gate` are dropped one at a time and the fit resumed
   ("outlier"). The Hessian at the optimum is the posterior information; its inverse's
   state block (the offsets marginalised) is the posterior covariance.
   **Adaptive process noise**: after the first fit, the target's normalised innovation q
   (data-only fix against the prediction, chi-square with m dof) above its
   `maneuver_quantile` quantile scales the prediction's target block by q / m and the MAP
   is refitted, so a turn the CV model missed is followed rather than fitted as outliers
   (without it the 3-D NLOS room's track overshot every corner by 0.5-1 m at a 0.03 m
   posterior std, and the link detector then flagged the clean links).
5. **Lost track**: when more than `lost_fraction` of an emitter's rows fail a gate (the
   prediction gate or the posterior gate), or its normalised innovation (the data-only
   fix, one Newton step from the MAP, against the prediction) exceeds `innovation_gate`,
   the SDP is re-solved without the target box (a prior-free fix) and the MAP is re-run
   with a diffuse prior from it and from the target's own TDOA fix (the relaxation can
   land in a mirror basin of a nearly planar anchor field); the better re-started track
   is kept if it explains the rows better (truncated squared normal scores lower by
   `restart_margin`), so a jump of the target or a wrong prior is
   recovered at once while a few NLOS links never reset a good track.
6. **Link detector**: an exponential average (weight `bias_memory`) of each link's normal
   score at the posterior; a link whose average exceeds `bias_on` (one-sided: a persistent
   extra range) is left out of the fit until it falls below `bias_off`, so a persistent
   bias is not averaged into the position. At least min_anchors + 1 rows per emitter stay,
   and at most `max_flagged_share` of them are left out.

Every rejected TOA is counted by reason in Estimate.rejected (with the epoch preparation's
own reasons). Estimate.timings holds {"sdp": s, "filter": s}. Deterministic: a pure
function of the inputs and reset().
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Annotated, Literal

import msgspec
import numpy as np
from scipy import stats

from ..model import EpochData, Estimate
from .base import Estimator, TrackerSetup, epoch_status
from .epoch import EpochPreparer, PreparedEpoch
from .kalman import cv_model, tdoa_fix
from .likelihood import likelihood_for
from .registry import EstimatorInfo
from .sdp import SdpSettings, SdpTracker

_M = msgspec.Meta
_SCORE_CLIP = 4.0  # normal scores are clipped here before averaging (a glitch is one vote)


class MapSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """[estimator.map]: the MAP tracker (its SDP anchor's settings in [estimator.map.sdp],
    copied from the scenario's [estimator.sdp] unless given)."""

    process_noise: Annotated[
        Annotated[float, _M(gt=0)] | Literal["kalman"],
        _M(description="target CV process noise PSD (m^2/s^3); \"kalman\": the Kalman "
           "baseline's (tuned) value, the one the PCRB uses, times process_noise_scale")
    ] = "kalman"
    process_noise_scale: Annotated[float, _M(gt=0, description=(
        "with process_noise = \"kalman\": the factor on the Kalman's value (1/3: better "
        "than 1 and 1/9 on tuning seeds 1000-1003 of examples 1 and 4 by 0.3-0.5 dB; the "
        "filter's sharper fixes want a stiffer motion model)"))] = 1.0 / 3.0
    mobile_process_noise: Annotated[float, _M(gt=0, description=(
        "mobile position random walk around the commanded motion (m^2/s)"))] = 1e-4
    initial_position_std: Annotated[float, _M(gt=0, description=(
        "std of a track (re)started from an SDP fix (m)"))] = 2.0
    initial_velocity_std: Annotated[float, _M(gt=0, description=(
        "std of a new track's velocity, 0 mean (m/s)"))] = 1.0
    initial_mobile_std: Annotated[float, _M(gt=0, description=(
        "std of the mobiles' known deployment positions (m)"))] = 0.1
    use_phi: Annotated[bool, _M(description=(
        "use the mobiles' TOAs of the target (phi rows)"))] = True
    iterations: Annotated[int, _M(ge=1, le=100, description=(
        "Gauss-Newton iterations per fit at most"))] = 12
    tolerance: Annotated[float, _M(gt=0, description=(
        "a fit stops when its step is shorter than this (m); that last step is taken "
        "without a new evaluation"))] = 1e-2
    sensing_floor: Annotated[float, _M(gt=0, description=(
        "floor of the sensing std in the likelihood (m): keeps a noise-free scene "
        "well-posed"))] = 1e-4
    glitch_gate: Annotated[float, _M(gt=0, description=(
        "prediction gate: |normal score| of a row's residual at the prediction (its "
        "variance included) above this rejects it"))] = 6.0
    outlier_gate: Annotated[float, _M(gt=0, description=(
        "posterior gate: |normal score| at the MAP above this rejects the row (the worst "
        "first) and the fit resumes"))] = 4.5
    max_rejections: Annotated[int, _M(ge=0, description=(
        "posterior-gate rejections per epoch at most"))] = 3
    lost_fraction: Annotated[float, _M(gt=0, le=1, description=(
        "an emitter whose share of rows failing the prediction or posterior gate exceeds "
        "this is suspected lost: re-started from a prior-free fix (SDP or TDOA) if that "
        "explains more rows"))] = 0.3
    innovation_gate: Annotated[float, _M(gt=0, description=(
        "lost-track test: an emitter whose normalised innovation (the data-only position "
        "fix against the prediction) exceeds this^2 x dimension is suspected lost"))] = 3.5
    maneuver_quantile: Annotated[float, _M(gt=0, le=1, description=(
        "adaptive process noise: when the target's normalised innovation (data-only fix "
        "against the prediction, chi-square with m dof) exceeds this quantile, the "
        "prediction's target covariance is scaled by innovation / m and the MAP refitted "
        "(a turn the CV model missed); 1 turns it off"))] = 0.99
    restart_margin: Annotated[float, _M(ge=0, description=(
        "a suspected track is re-started from a prior-free fix (SDP or TDOA) when that lowers "
        "the rows' truncated squared normal scores by more than this"))] = 8.0
    bias_memory: Annotated[float, _M(gt=0, le=1, description=(
        "link detector: weight of the newest normal score in each link's average"))] = 0.2
    bias_on: Annotated[float, _M(gt=0, description=(
        "link detector: a link whose average normal score exceeds this is left out; 9 "
        "stationary stds of the average at the default memory (1.5 fed back on the 3-D "
        "NLOS room: clean links looked biased next to a pulled track)"))] = 3.0
    flag_early_links: Annotated[bool, _M(description=(
        "link detector: also leave out links with a persistent negative residual "
        "(\"bias\"); off: only a persistent extra range (\"nlos\") is, since a clean link "
        "looks early next to a track that an NLOS link pulls away"))] = False
    max_flagged_share: Annotated[float, _M(ge=0, le=1, description=(
        "link detector: at most this share of an emitter's rows is left out at once (the "
        "links with the largest averages first): a biased track must not talk itself out "
        "of the links that would correct it"))] = 0.25
    bias_off: Annotated[float, _M(ge=0, description=(
        "link detector: a left-out link returns when its average falls below this"))] = 0.5
    sdp: Annotated[SdpSettings, _M(description=(
        "the anchoring WMMA SDP's settings (default: the scenario's [estimator.sdp])"))] = \
        msgspec.field(default_factory=SdpSettings)


class _Rows:
    """One epoch's measurement rows, arranged for the fit (see MapTracker._rows)."""

    __slots__ = ("r", "X", "slot_e", "slot_r", "phi", "bcol", "key", "emitter", "phi_idx",
                 "ridx", "ce", "cr", "sel", "b_mean")

    def __init__(self, r, X, slot_e, slot_r, phi, bcol, key, emitter, nslot, b_mean=None):
        self.b_mean = np.zeros(nslot) if b_mean is None else b_mean  # offsets' prior means
        self.r, self.X, self.slot_e, self.slot_r = r, X, slot_e, slot_r
        self.phi, self.bcol, self.key, self.emitter = phi, bcol, key, emitter
        self.phi_idx = np.flatnonzero(phi)
        m = X.shape[1]
        self.ridx = np.arange(len(r))[:, None]
        self.ce = slot_e[:, None] * m + np.arange(m)[None, :]  # columns of the emitter
        self.cr = np.maximum(slot_r, 0)[:, None] * m + np.arange(m)[None, :]  # phi receiver
        self.sel = np.zeros((len(r), nslot))  # +1 emitter slot, -1 receiver slot (phi)
        self.sel[np.arange(len(r)), slot_e] = 1.0
        self.sel[self.phi_idx, slot_r[self.phi_idx]] = -1.0

    def with_data(self, r: np.ndarray, X: np.ndarray, b_mean: np.ndarray) -> _Rows:
        """The same layout with this epoch's pseudo-ranges, receiver positions and the
        emitters' offset prior means."""
        out = object.__new__(_Rows)
        for name in self.__slots__:
            setattr(out, name, getattr(self, name))
        out.r, out.X, out.b_mean = r, X, b_mean
        return out

    def take(self, keep: np.ndarray) -> _Rows:
        return _Rows(self.r[keep], self.X[keep], self.slot_e[keep], self.slot_r[keep],
                     self.phi[keep], self.bcol[keep], [self.key[i] for i in np.flatnonzero(keep)],
                     self.emitter[keep], self.sel.shape[1], self.b_mean)

    def __len__(self):
        return len(self.r)


class MapTracker(Estimator):
    """See the module docstring."""

    name = "map"

    def __init__(self, setup: TrackerSetup):
        super().__init__(setup)
        S = setup.settings if isinstance(setup.settings, MapSettings) else MapSettings()
        if S.process_noise == "kalman":
            raise ValueError("MapTracker: estimator.map.process_noise is 'kalman' and was not "
                             "resolved; build it with estimators.make(\"map\", scenario)")
        self.settings = S
        self.lik = likelihood_for(setup.noise, S.sensing_floor)
        m = setup.dimension
        self.m = m
        self.mids = tuple(setup.mobile_ids)
        self.nslot = 1 + len(self.mids)  # position slots: target, then mobiles
        # state [y, z_1 .. z_M, v]: the positions contiguous, then the target velocity
        self.ns = m * self.nslot + m
        self.vc = m * self.nslot  # first column of the velocity
        self.emitters = (setup.target, *self.mids)
        self.nv = self.ns + len(self.emitters)  # + one offset per emitter
        self.slot_col = np.arange(self.nslot) * m  # column of each position slot
        self._sdp = SdpTracker(TrackerSetup(
            dimension=m, signal_speed=setup.signal_speed, epoch_interval=setup.epoch_interval,
            mobile_ids=setup.mobile_ids, mobile_starts=setup.mobile_starts, settings=S.sdp,
            min_anchors=setup.min_anchors, noise=setup.noise,
            mobile_max_speeds=setup.mobile_max_speeds, target=setup.target), "wmma")
        c_std = setup.signal_speed * (setup.noise.emission_time_std if setup.noise else 1.0)
        self._b_prec = 1.0 / max(c_std * c_std, 1e-12) if c_std > 0 else 1e12
        self._prep = EpochPreparer.for_setup(setup)
        self._cv_key: tuple | None = None
        self._cv: tuple[np.ndarray, np.ndarray] | None = None
        self._clock = _Stopwatch()
        self._layouts: dict[tuple, _Rows] = {}
        self._eye_m = np.eye(m)
        self.newton_iterations = 0  # diagnostics: Newton steps taken since construction
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, seed: int | None = None) -> None:
        m, S = self.m, self.settings
        self.x = np.zeros(self.ns)
        self.P = np.eye(self.ns)
        for k, mid in enumerate(self.mids):
            c = self.slot_col[k + 1]
            self.x[c:c + m] = self.setup.mobile_starts[mid]
            self.P[c:c + m, c:c + m] = S.initial_mobile_std ** 2 * np.eye(m)
        self.has_target = False
        self._pending: tuple[np.ndarray, float, np.ndarray | None] | None = None
        self._link: dict[tuple[str, str], float] = {}  # link -> average normal score
        self._flagged: set[tuple[str, str]] = set()
        self._prep.reset()
        self._sdp.reset()

    @property
    def flagged_links(self) -> set[tuple[str, str]]:
        """(receiver, emitter) links the detector currently leaves out."""
        return set(self._flagged)

    def start_track(self, position, position_std: float = 0.5, velocity=None,
                    velocity_std: float | None = None) -> None:
        """Start the target's track at a given prior (a hand-over, or a test of a wrong
        prior); applied at the next epoch."""
        self._pending = (np.asarray(position, float).copy(), float(position_std),
                         None if velocity is None else np.asarray(velocity, float).copy())

    # ------------------------------------------------------------------ step

    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        t0 = time.perf_counter()
        clock = _Stopwatch()
        self._clock = clock
        st, S, m = self.setup, self.settings, self.m
        prep = self._prep.prepare(data, expected)
        dT = prep.dt if prep.dt is not None else 0.0
        controls = controls or {}

        # 1. prediction
        clock.start("filter")
        self._predict(dT, controls, prep.dt is None)
        if self._pending is not None:
            y0, std, v0 = self._pending
            self._pending = None
            self._start_target(y0, std, v0)

        # 2. SDP anchor, boxes around this prediction
        clock.start("sdp")
        sdp_est = self._sdp.step(data, controls, expected)
        clock.start("filter")
        sdp_solver_s = sdp_est.solver_s
        sdp_target = sdp_est.sdp_position
        sdp_mobiles = dict(sdp_est.sdp_mobiles)

        notes = prep.notes(st.min_anchors)
        rejected: dict[str, int] = dict(prep.rejected)
        target_usable = prep.usable[st.target]
        if not self.has_target:
            init = sdp_target if sdp_target is not None else self._tdoa_init(prep)
            if init is not None and target_usable:
                self._start_target(init, S.initial_position_std, None)
        rows_all = self._rows(prep)
        restarted = False
        fit = None
        if self.has_target and target_usable or len(rows_all):
            x_pred, P_pred = self.x.copy(), self.P.copy()
            fit = self._robust_fit(rows_all, x_pred, P_pred, prep)
            if fit is not None and fit["suspect"]:
                alt, alt_solver_s = self._restart_candidate(data, controls, expected, prep)
                sdp_solver_s += alt_solver_s
                if alt is not None:
                    if alt["cost"] + S.restart_margin < fit["cost"]:
                        fit = alt
                        restarted = True
                        notes.append("track re-started from the prior-free SDP fix")
                        if alt.get("sdp_target") is not None:
                            sdp_target = alt["sdp_target"]
                            sdp_mobiles = alt["sdp_mobiles"]
            if fit is not None:
                self.x, self.P = fit["x"], fit["P"]
                for why, n in fit["rejected"].items():
                    rejected[why] = rejected.get(why, 0) + n
                self._update_links(fit)
        target_predicted = not (self.has_target and target_usable)
        if not self.has_target:
            notes.append("target: no track yet, reporting the anchor centroid")

        # outputs
        pos = self.x[:m].copy() if self.has_target else self._centroid(prep)
        vel = self.x[self.vc:].copy() if self.has_target else np.zeros(m)
        mobiles, mobiles_cov = {}, {}
        mobile_predicted = False
        for k, mid in enumerate(self.mids):
            c = self.slot_col[k + 1]
            mobiles[mid] = self.x[c:c + m].copy()
            mobiles_cov[mid] = self.P[c:c + m, c:c + m].copy()
            mobile_predicted |= not prep.usable[mid]
        used = 0 if fit is None else fit["used"]
        gated = 0 if fit is None else sum(fit["rejected"].values())
        status = epoch_status(target_predicted, bool(prep.missing or mobile_predicted
                                                     or rejected or gated))
        if gated and fit is not None:
            notes.append("gated: " + ", ".join(f"{n} {why}" for why, n in sorted(
                fit["rejected"].items())))
        clock.stop()
        # the SDP's own track follows the filter (boxes around its prediction next epoch)
        if self.has_target:
            self._sdp.set_track(self.x[:m], self.x[self.vc:], mobiles)
        return Estimate(
            epoch=data.epoch, position=pos, velocity=vel, mobiles=mobiles, estimator=self.name,
            status=status, iterations=1 + int(restarted), n_toa=int(used),
            missing=list(prep.missing), solve_s=time.perf_counter() - t0,
            solver_s=sdp_solver_s, target=st.target, detail="; ".join(notes),
            position_cov=self.P[:m, :m].copy() if self.has_target else None,
            mobiles_cov=mobiles_cov,
            sdp_position=None if sdp_target is None else np.asarray(sdp_target, float).copy(),
            sdp_mobiles={k: np.asarray(v, float).copy() for k, v in sdp_mobiles.items()},
            rejected=rejected, timings=clock.timings())

    # ------------------------------------------------------------------ model

    def _command(self, k: str, controls) -> np.ndarray:
        u = controls.get(k) if controls else None
        if u is None:
            return np.zeros(self.m)
        u = np.asarray(u, float)
        vmax = self.setup.mobile_max_speeds.get(k, 0.0)
        if vmax > 0:
            sp = float(np.sqrt(u @ u))
            if sp > vmax:
                u = u * (vmax / sp)
        return u

    def _mobile_positions(self, shift: float = 0.0, controls=None) -> dict[str, np.ndarray]:
        """Mobile positions of the state (shift * command added: -dT gives last epoch's)."""
        m = self.m
        out = {}
        for k, mid in enumerate(self.mids):
            c = self.slot_col[k + 1]
            z = self.x[c:c + m].copy()
            if shift:
                z = z + shift * self._command(mid, controls)
            out[mid] = z
        return out

    def _predict(self, dT: float, controls, first: bool) -> None:
        if first or dT <= 0.0:
            return
        m, S, vc = self.m, self.settings, self.vc
        F = np.eye(self.ns)
        Q = np.zeros((self.ns, self.ns))
        if self.has_target:
            key = (dT, float(S.process_noise))
            if self._cv_key != key:
                self._cv_key, self._cv = key, cv_model(m, dT, key[1])
            g, q = self._cv
            idx = np.r_[0:m, vc:vc + m]
            F[np.ix_(idx, idx)] = g
            Q[np.ix_(idx, idx)] = q
        for k, mid in enumerate(self.mids):
            c = self.slot_col[k + 1]
            self.x[c:c + m] += dT * self._command(mid, controls)
            Q[c:c + m, c:c + m] = S.mobile_process_noise * dT * np.eye(m)
        self.x[:m] += dT * self.x[vc:]
        self.P = F @ self.P @ F.T + Q
        self.P = 0.5 * (self.P + self.P.T)

    def _start_target(self, y0, std: float, v0) -> None:
        """A new target track: position y0 (std), velocity v0 or 0; no correlation with
        the mobiles."""
        m, S, vc = self.m, self.settings, self.vc
        self.x[:m] = y0
        self.x[vc:] = 0.0 if v0 is None else v0
        for sl in (slice(0, m), slice(vc, vc + m)):
            self.P[sl, :] = 0.0
            self.P[:, sl] = 0.0
        self.P[:m, :m] = std ** 2 * np.eye(m)
        self.P[vc:, vc:] = S.initial_velocity_std ** 2 * np.eye(m)
        self.has_target = True

    def _tdoa_init(self, prep: PreparedEpoch):
        rows = prep.rows[self.setup.target]
        if not prep.usable[self.setup.target]:
            return None
        fix = tdoa_fix(rows.positions, rows.ranges(self.setup.signal_speed))
        return fix.position if fix.ok else None

    def _centroid(self, prep: PreparedEpoch) -> np.ndarray:
        P = [r.positions for r in prep.rows.values() if len(r)]
        return np.concatenate(P).mean(axis=0) if P else np.zeros(self.m)

    def _rows(self, prep: PreparedEpoch) -> _Rows:
        """Every usable row: anchors of each usable emitter, then phi rows (target usable).
        Pseudo-ranges r = c (toa - ref_e), ref_e the emitter's smallest TOA (the target's
        over its anchor rows and the phi samples); the offset prior's mean is then
        c (epoch time - ref_e). The row layout (which receivers, in which order) is cached:
        it rarely changes between epochs."""
        st, m = self.setup, self.m
        c = st.signal_speed
        tgt = st.target
        r, X, layout = [], [], []
        b_mean = np.zeros(len(self.emitters))
        t_ok = prep.usable[tgt] and self.has_target
        for e_i, e in enumerate(self.emitters):
            er = prep.rows[e]
            if not prep.usable[e] or (e == tgt and not t_ok):
                continue
            ref = float(er.toa.min())
            ph: tuple = ()
            if e == tgt and self.settings.use_phi and prep.phi:
                ref = min(ref, min(prep.phi.values()))
                ph = tuple(mid for mid in self.mids if mid in prep.phi)
            b_mean[e_i] = c * (prep.time - ref)
            r.append(c * (er.toa - ref))
            X.append(er.positions)
            if ph:
                r.append(np.array([c * (prep.phi[mid] - ref) for mid in ph]))
                X.append(np.zeros((len(ph), m)))
            layout.append((e_i, er.receivers, ph))
        if not r:
            return _Rows(np.zeros(0), np.zeros((0, m)), np.zeros(0, int), np.zeros(0, int),
                         np.zeros(0, bool), np.zeros(0, int), [], np.zeros(0, int), self.nslot,
                         b_mean)
        key = tuple(layout)
        struct = self._layouts.get(key)
        if struct is None:
            struct = self._layout(layout)
            if len(self._layouts) > 64:
                self._layouts.clear()
            self._layouts[key] = struct
        return struct.with_data(np.concatenate(r), np.concatenate(X), b_mean)

    def _layout(self, layout) -> _Rows:
        """The structure of the rows of `layout` [(emitter index, receivers, phi mobiles)]."""
        tgt = self.setup.target
        se, sr, phi, bcol, key, emit = [], [], [], [], [], []
        for e_i, receivers, ph in layout:
            e = self.emitters[e_i]
            n = len(receivers)
            se += [e_i] * n
            sr += [-1] * n
            phi += [False] * n
            bcol += [self.ns + e_i] * n
            key += [(rid, e) for rid in receivers]
            emit += [e_i] * n
            for mid in ph:
                se.append(0)
                sr.append(1 + self.mids.index(mid))
                phi.append(True)
                bcol.append(self.ns)
                key.append((mid, tgt))
                emit.append(0)
        n = len(se)
        return _Rows(np.zeros(n), np.zeros((n, self.m)), np.array(se), np.array(sr),
                     np.array(phi, bool), np.array(bcol), key, np.array(emit), self.nslot)

    # ------------------------------------------------------------------ the fit

    def _geometry(self, rows: _Rows, x: np.ndarray):
        """Distances d (n,), unit vectors u (n, m) from receiver to emitter."""
        m = self.m
        pos = x[:self.vc].reshape(self.nslot, m)
        diff = pos[rows.slot_e] - rows.X
        ph = rows.phi_idx
        if len(ph):
            diff[ph] = pos[0] - pos[rows.slot_r[ph]]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        u = diff / np.maximum(d, 1e-9)[:, None]
        return d, u

    def _jacobian_d(self, rows: _Rows, u: np.ndarray) -> np.ndarray:
        """d d_i / d (state, offsets): (n, nv)."""
        n = len(rows)
        J = np.zeros((n, self.nv))
        J[rows.ridx, rows.ce] = u
        ph = rows.phi_idx
        if len(ph):
            J[rows.ridx[ph], rows.cr[ph]] = -u[ph]
        return J

    def _jacobian_e(self, rows: _Rows, u: np.ndarray) -> np.ndarray:
        """d e_i / d (state, offsets) for e = r - b - d: (n, nv)."""
        J = -self._jacobian_d(rows, u)
        J[rows.ridx[:, 0], rows.bcol] = -1.0
        return J

    def _row_variance(self, rows: _Rows, u: np.ndarray, C: np.ndarray,
                      Je: np.ndarray | None = None) -> np.ndarray:
        """Variance of each row's residual from the state (and offset) uncertainty C. A phi
        row whose target and mobile (nearly) coincide gets the trace of their relative
        covariance (|y - z| has no direction there)."""
        n = C.shape[0]
        J = (self._jacobian_e(rows, u) if Je is None else Je)[:, :n]
        var = ((J @ C) * J).sum(axis=1)
        m = self.m
        if len(rows.phi_idx):
            dg = np.diag(C)
            ty = float(dg[:m].sum())
            for i in rows.phi_idx:
                c = self.slot_col[rows.slot_r[i]]
                rel = ty + float(dg[c:c + m].sum()) - 2.0 * float(np.trace(C[:m, c:c + m]))
                var[i] = max(var[i], rel)
        return var

    def _offsets_gate(self, rows: _Rows, d: np.ndarray, var: np.ndarray, keep: np.ndarray,
                      b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each emitter's offset at the prediction, and every row's normal score there
        (its variance `var` included): the median over the kept rows of each row's offset
        if its noise were its median, if that leaves them all within the gate; else the
        candidate (each row's offset if its noise were its mean, or zero) with the least
        truncated squared score, refined to the MLE of the rows it puts within the gate."""
        gate = self.settings.glitch_gate
        lik, ns = self.lik, self.ns
        c0 = rows.r - d
        b = b.copy()
        groups = [(e_i, np.flatnonzero((rows.emitter == e_i) & keep))
                  for e_i in np.unique(rows.emitter[keep])]
        for e_i, sel in groups:  # each row's offset if its noise were its median
            b[e_i] = float(np.median(c0[sel] - lik.median(d[sel])))
        z = lik.score(c0 - b[rows.bcol - ns], d, var)
        for e_i, sel in groups:
            if np.all(np.abs(z[sel]) < gate):
                continue
            ce, de, ve = c0[sel], d[sel], var[sel]
            cand = np.concatenate([ce - lik.mean(de), ce])
            zc = lik.score(ce[None, :] - cand[:, None], de[None, :], ve[None, :])
            cost = np.minimum(zc * zc, gate * gate).sum(axis=1)
            best = int(np.argmin(cost))
            inl = np.abs(zc[best]) < gate
            be = float(cand[best])
            if inl.any():
                be = self._offset_mle(ce[inl], de[inl], be)
            b[e_i] = be
            allr = np.flatnonzero(rows.emitter == e_i)
            z[allr] = lik.score(c0[allr] - be, d[allr], var[allr])
        return b, z

    def _offset_mle(self, c: np.ndarray, d: np.ndarray, b: float) -> float:
        """argmin_b sum nll(c - b; d) from b, to a centimetre (convex: Newton steps,
        halved while the sum grows)."""
        lik = self.lik
        f, g_e, _, h = lik.terms(c - b, d)
        f = f.sum()
        for _ in range(4):
            step = float(g_e.sum() / h.sum())
            for _ls in range(6):
                fn, gn, _, hn = lik.terms(c - b - step, d)
                if fn.sum() <= f:
                    break
                step *= 0.5
            else:
                break
            b += step
            f, g_e, h = fn.sum(), gn, hn
            if abs(step) < 1e-2:
                break
        return b

    def _objective(self, rows, xs, b, mu, Lam, bprec):
        d, u = self._geometry(rows, xs)
        e = rows.r - b[rows.bcol - self.ns] - d
        nll, g_e, g_d, h = self.lik.terms(e, d)
        dx = xs - mu
        db = b - rows.b_mean
        F = 0.5 * dx @ Lam @ dx + 0.5 * float(np.sum(bprec * db * db)) + float(nll.sum())
        return F, d, u, e, g_e, g_d, h

    def _fit(self, rows: _Rows, mu, Lam, xs, b, bprec):
        """Gauss-Newton MAP over (state, offsets) from (xs, b): exact gradient, the
        likelihood's curvature in e and the ranges' curvature, backtracking; a step
        shorter than the tolerance is taken without a new evaluation (its residuals
        linearised). Returns (xs, b, H, e, d, u, Je) with H the information at the end."""
        S, ns = self.settings, self.ns
        F, d, u, e, g_e, g_d, h = self._objective(rows, xs, b, mu, Lam, bprec)
        Je = H = None
        for _ in range(S.iterations):
            Je = self._jacobian_e(rows, u)
            grad = Je.T @ g_e
            if g_d.any():
                grad[:ns] -= Je[:, :ns].T @ g_d  # d d / d x = -d e / d x on the state
            grad[:ns] += Lam @ (xs - mu)
            grad[ns:] += bprec * (b - rows.b_mean)
            H = (Je * h[:, None]).T @ Je
            H[:ns, :ns] += Lam
            H[ns:, ns:] += np.diag(bprec)
            step = self._newton_step(rows, H, grad, Je, d, g_d - g_e)
            if step is None:
                break
            self.newton_iterations += 1
            if float(np.sqrt(step[:ns] @ step[:ns])) < S.tolerance:
                xs, b = xs + step[:ns], b + step[ns:]
                e = e + Je @ step
                break
            t = 1.0
            for _ls in range(8):
                xn, bn = xs + t * step[:ns], b + t * step[ns:]
                Fn, dn, un, en, gen, gdn, hn = self._objective(rows, xn, bn, mu, Lam, bprec)
                if Fn <= F + 1e-12 * abs(F):
                    break
                t *= 0.5
            else:
                break
            xs, b, F, d, u, e, g_e, g_d, h = xn, bn, Fn, dn, un, en, gen, gdn, hn
        if H is None:
            Je = self._jacobian_e(rows, u)
            H = (Je * h[:, None]).T @ Je
            H[:ns, :ns] += Lam
            H[ns:, ns:] += np.diag(bprec)
        return xs, b, H, e, d, u, Je

    def _newton_step(self, rows: _Rows, H, grad, Je, d, coef):
        """Newton step with the ranges' curvature sum_i coef_i d^2 d_i / dx^2 added to the
        Gauss-Newton matrix H (coef_i = d nll_i / d d_i), if that stays positive definite;
        else the Gauss-Newton step. d^2 d_i / dx^2 = (S_i^T S_i - D_i^T D_i) / d_i with S_i
        the (emitter - receiver) position selector and D_i = d d_i / dx."""
        nb = self.vc
        w = coef / np.maximum(d, 1e-9)
        Jd = Je[:, :nb]  # = -D_i on the positions (the sign cancels in D^T D)
        Sw = (rows.sel.T * w) @ rows.sel  # slots x slots
        K = np.kron(Sw, self._eye_m) - (Jd * w[:, None]).T @ Jd
        Hn = H.copy()
        Hn[:nb, :nb] += K
        for M in (Hn, H):
            try:
                np.linalg.cholesky(M)
            except np.linalg.LinAlgError:
                continue
            return -np.linalg.solve(M, grad)
        return None

    def _robust_fit(self, rows_all: _Rows, mu, P, prep):
        """Gates, MAP, posterior gate (module docstring, steps 3-4). None if no rows."""
        S, ns = self.settings, self.ns
        rejected: dict[str, int] = {}
        if len(rows_all) == 0:
            return None
        # rows of emitters whose track we hold (the target only once started)
        keep = np.ones(len(rows_all), bool)
        # 6. flagged links out (at least min_anchors + 1 rows and at most max_flagged_share)
        flagged = np.array([k in self._flagged for k in rows_all.key], bool)
        if flagged.any():
            for e_i in np.unique(rows_all.emitter[flagged]):
                sel = rows_all.emitter == e_i
                n_e = int(sel.sum())
                room = min(n_e - (self.setup.min_anchors + 1), int(S.max_flagged_share * n_e))
                cand = np.flatnonzero(sel & flagged)
                if room < len(cand):
                    order = np.argsort([-abs(self._link.get(rows_all.key[i], 0.0)) for i in cand])
                    cand = cand[order[:max(room, 0)]]
                for i in cand:
                    keep[i] = False
                    why = "nlos" if self._link.get(rows_all.key[i], 0.0) > 0 else "bias"
                    rejected[why] = rejected.get(why, 0) + 1
        # 3. prediction gate: scores at the prediction with its variance along each row
        d, u = self._geometry(rows_all, mu)
        var = self._row_variance(rows_all, u, P)
        b, z = self._offsets_gate(rows_all, d, var, keep, np.zeros(len(self.emitters)))
        fail = (np.abs(z) > S.glitch_gate) & keep
        suspect = False
        n_kept = {int(e_i): int(((rows_all.emitter == e_i) & keep).sum())
                  for e_i in np.unique(rows_all.emitter)}
        n_fail = {e_i: int((fail & keep & (rows_all.emitter == e_i)).sum()) for e_i in n_kept}
        # a prediction beyond the gate is a lost track (a restart), not a maneuver
        jumped = any(nf >= 2 and nf > S.lost_fraction * n_kept[e_i]
                     for e_i, nf in n_fail.items())
        for i in np.flatnonzero(fail):
            why = "glitch" if z[i] < 0 else "outlier"
            rejected[why] = rejected.get(why, 0) + 1
        keep &= ~fail
        # 4. MAP, posterior gate (scores with the posterior variance along each row)
        Lam = np.linalg.inv(P)
        Lam = 0.5 * (Lam + Lam.T)
        bprec = np.full(len(self.emitters), self._b_prec)
        rows = rows_all.take(keep)
        xs, bb = mu.copy(), b
        n_out = 0
        inflated = False
        while True:
            xs, bb, H, e_fit, d_fit, u_fit, Je = self._fit(rows, mu, Lam, xs, bb, bprec)
            if not inflated and self.has_target and not jumped:
                inflated = True
                P_new, lost = self._maneuver_inflation(H, Lam, xs, mu, P, rows)
                suspect |= lost
                if P_new is not None:  # the prior was too sharp: refit from the prediction
                    P = P_new
                    Lam = np.linalg.inv(P)
                    Lam = 0.5 * (Lam + Lam.T)
                    xs, bb = mu.copy(), b
                    continue
            C = _inverse(H)
            z_fit = self.lik.score(e_fit, d_fit, self._row_variance(rows, u_fit, C, Je))
            if n_out >= S.max_rejections or len(rows) == 0:
                break
            worst = int(np.argmax(np.abs(z_fit)))
            if abs(z_fit[worst]) <= S.outlier_gate:
                break
            # never below min_anchors rows for an emitter
            e_w = rows.emitter[worst]
            if int((rows.emitter == e_w).sum()) <= self.setup.min_anchors and not rows.phi[worst]:
                break
            sub = np.ones(len(rows), bool)
            sub[worst] = False
            rows = rows.take(sub)
            rejected["outlier"] = rejected.get("outlier", 0) + 1
            n_out += 1
            n_fail[int(e_w)] = n_fail.get(int(e_w), 0) + 1
        # lost track: too many of an emitter's rows fail a gate (prediction or posterior)
        for e_i, nf in n_fail.items():
            if nf >= 2 and nf > S.lost_fraction * n_kept.get(e_i, 0):
                suspect = True
        Pn = C[:ns, :ns]
        Pn = 0.5 * (Pn + Pn.T)
        # scores of every row at the posterior (for the link detector and inlier count)
        if len(rows) == len(rows_all):
            z_raw = z_fit
        else:
            d_all, u_all = self._geometry(rows_all, xs)
            e_all = rows_all.r - bb[rows_all.bcol - ns] - d_all
            z_raw = self.lik.score(e_all, d_all, self._row_variance(rows_all, u_all, C))
        inliers = int((np.abs(z_raw) <= S.outlier_gate).sum())
        cost = float(np.minimum(z_raw * z_raw, S.outlier_gate ** 2).sum())
        if not suspect and len(rows):
            suspect = self._inconsistent(H, Lam, xs, mu, P, rows)
        z_all = np.clip(z_raw, -_SCORE_CLIP, _SCORE_CLIP)
        return {"x": xs, "P": Pn, "rejected": rejected, "suspect": suspect,
                "inliers": inliers, "cost": cost, "z": z_all, "keys": rows_all.key,
                "used": len(rows)}

    def _maneuver_inflation(self, H, Lam, xs, mu, P, rows: _Rows):
        """Adaptive process noise (a fading factor): when the target's normalised
        innovation q (chi-square, m dof, under the motion model) exceeds its
        `maneuver_quantile` quantile, the prediction's target block (position, velocity
        and their cross-covariances) is scaled by q / m, the moment estimate of the
        missing process noise, so a turn the CV model did not predict is followed by
        the data instead of being fitted as outlying rows. Returns (P or None, lost): an
        innovation beyond the lost-track gate is not inflated but left to the restart."""
        S, m, vc = self.settings, self.m, self.vc
        nis = self._innovation_nis(H, Lam, xs, mu, P, rows).get(0)
        if nis is None:
            return None, False
        if nis > S.innovation_gate ** 2 * m:
            return None, True
        if S.maneuver_quantile >= 1.0 or nis <= stats.chi2.ppf(S.maneuver_quantile, m):
            return None, False
        scale = np.ones(self.ns)
        scale[np.r_[0:m, vc:vc + m]] = np.sqrt(nis / m)
        Pn = P * scale[:, None] * scale[None, :]
        return 0.5 * (Pn + Pn.T), False

    def _inconsistent(self, H, Lam, xs, mu, P, rows: _Rows) -> bool:
        """Lost-track test: some emitter's normalised innovation (`_innovation_nis`)
        above `innovation_gate`^2 x (position dimension)."""
        g2 = self.settings.innovation_gate ** 2 * self.m
        return any(v > g2 for v in self._innovation_nis(H, Lam, xs, mu, P, rows).values())

    def _innovation_nis(self, H, Lam, xs, mu, P, rows: _Rows) -> dict[int, float]:
        """Normalised innovation test of each emitter's position: the data-only fix,
        one Newton step from the MAP (x_data - x_map = I_data^-1 Lambda (x_map - mu) on
        the positions, offsets and velocity marginalised), against the prediction:
        nu^T (P_pos + I_data^-1)^-1 nu, per position slot present in the rows."""
        m, ns, nb = self.m, self.ns, self.vc
        Hd = H.copy()
        Hd[:ns, :ns] -= Lam
        pos = np.arange(nb)
        rest = np.arange(nb, H.shape[0])
        try:  # data information on the positions (offsets eliminated; v carries none)
            Ipos = Hd[np.ix_(pos, pos)] - Hd[np.ix_(pos, rest)] @ np.linalg.solve(
                Hd[np.ix_(rest, rest)] + 1e-9 * np.eye(len(rest)), Hd[np.ix_(rest, pos)])
            Ppos = P[:nb, :nb]
            dx = (xs - mu)[:nb]
            nu = dx + np.linalg.solve(Ipos + 1e-9 * np.eye(nb), np.linalg.solve(Ppos, dx))
            Rpos = np.linalg.inv(Ipos + 1e-9 * np.eye(nb))
        except np.linalg.LinAlgError:
            return {}
        out: dict[int, float] = {}
        for sl in set(rows.slot_e.tolist()):
            b = slice(sl * m, (sl + 1) * m)
            Sig = Ppos[b, b] + Rpos[b, b]
            try:
                out[sl] = float(nu[b] @ np.linalg.solve(Sig, nu[b]))
            except np.linalg.LinAlgError:
                continue
        return out

    def _restart_candidate(self, data, controls, expected, prep):
        """The prior-free SDP fix (target box off) and a MAP from it with a diffuse
        prior on the target (module docstring, step 5): (the candidate fit or None when
        there is no prior-free fix, the SDP's solver seconds)."""
        S, m = self.settings, self.m
        mob = self._mobile_positions()
        self._sdp.reset()
        self._sdp.set_track(None, None, mob)
        self._clock.start("sdp")
        est = self._sdp.step(data, controls, expected)
        self._clock.start("filter")
        # two independent prior-free fixes: the SDP's and the target's own TDOA fix (the
        # relaxation can land in a mirror basin of a nearly planar anchor field)
        starts = [] if est.sdp_position is None else [np.asarray(est.sdp_position, float)]
        tdoa = self._tdoa_init(prep)
        if tdoa is not None and np.all(np.isfinite(tdoa)):
            starts.append(np.asarray(tdoa, float))
        saved = (self.x.copy(), self.P.copy())
        alt = None
        for y0 in starts:
            self._start_target(y0, S.initial_position_std, saved[0][self.vc:].copy())
            self.P[self.vc:, self.vc:] = S.initial_velocity_std ** 2 * np.eye(m)
            rows = self._rows(prep)
            cand = self._robust_fit(rows, self.x.copy(), self.P.copy(), prep)
            self.x, self.P = saved[0].copy(), saved[1].copy()
            if cand is not None and (alt is None or cand["cost"] < alt["cost"]):
                alt = cand
        self.x, self.P = saved
        if alt is None:
            return None, est.solver_s
        alt.update(sdp_target=est.sdp_position, sdp_mobiles=dict(est.sdp_mobiles))
        return alt, est.solver_s

    def _update_links(self, fit) -> None:
        """6. Each link's average normal score at the posterior; flag / un-flag."""
        S = self.settings
        a = S.bias_memory
        for key, z in zip(fit["keys"], fit["z"].tolist(), strict=True):
            s = (1.0 - a) * self._link.get(key, 0.0) + a * z
            self._link[key] = s
            if key in self._flagged:
                if abs(s) < S.bias_off:
                    self._flagged.discard(key)
            elif s > S.bias_on or (S.flag_early_links and -s > S.bias_on):
                self._flagged.add(key)


class _Stopwatch:
    """Wall and thread CPU time per stage ("sdp", "filter"); the CPU time is what a
    benchmark on a shared machine should read (timings "<stage>_cpu")."""

    def __init__(self):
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


def _inverse(H: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(H)


# ------------------------------------------------------------------ registry


def _resolve(scenario) -> dict:
    """Scenario hook: the Kalman baseline's tuned process noise if "kalman", and the
    scenario's [estimator.sdp] copied into [estimator.map.sdp] unless that is given."""
    from .kalman import resolve_process_noise

    out: dict = {}
    mine = scenario.estimator.map
    if mine.process_noise == "kalman":
        out["process_noise"] = resolve_process_noise(scenario) * mine.process_noise_scale
    raw_map = (scenario.raw.get("estimator") or {}).get("map") or {}
    if "sdp" not in raw_map:
        base = scenario.estimator.sdp
        default = SdpSettings()
        for f in SdpSettings.__struct_fields__:
            v = getattr(base, f)
            if v != getattr(default, f):
                out[f"sdp.{f}"] = _TomlLiteral(v)
    return out


class _TomlLiteral:
    """A value whose repr is its TOML literal (the registry writes hook values as
    `key=repr(value)` overrides; Python's True is not TOML)."""

    def __init__(self, v):
        self.v = v

    def __repr__(self) -> str:
        if isinstance(self.v, bool):
            return "true" if self.v else "false"
        return repr(self.v)


ESTIMATORS = [EstimatorInfo(
    name="map",
    summary="iterated Laplace (MAP) filter with the exact TOA likelihood over target and "
            "mobiles (phi couples them), gated, link-bias detector, started and recovered "
            "by the joint WMMA SDP solved every epoch",
    factory=MapTracker, table="map", settings=MapSettings, uses_phi=True,
    color="tab:cyan", rank=0, resolve=_resolve, noise_free_tolerance_m=1e-3)]
