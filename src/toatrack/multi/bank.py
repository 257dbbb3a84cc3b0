"""The tracker bank: tracks as the unit of state, composed of Stone Soup-like roles.

Each epoch (`TrackerBank.step`):

1. **predictor** (tracks.Track.prior): each track's CV prediction from its estimator;
2. **data associator**: TOAs with a target id go to that id's track (`use_labels`); the
   anonymous ones (no id, or false) are assigned by `associate.associate` (gnn or jpda,
   track-gated on the exact likelihood, offsets integrated out);
3. **updater**: each track's single-target estimator steps on its TOAs (plus the mobiles'
   own), which gives its estimate and covariance; its existence probability is updated
   with the evidence of its TOAs (p(rows | it emitted) / p(rows | clutter), a silent epoch
   allowed with probability `silence`);
4. **deleter**: tracks below `delete` existence go, and the younger of two tracks within
   `merge_gate` of each other;
5. **initiator**: a tagged id without a track starts one (its estimator starts itself from
   its SDP fix, as the single-target tracker does); unassigned anonymous anchor TOAs give
   births (birth.find_births), started at their TDOA fix, their existence from the birth
   prior and their TOAs' evidence.

A track is confirmed once its existence reaches `confirm`, and reported while it is at
least `report`. The mobiles are reported
by the oldest confirmed track's estimator (it estimates them with its target, phi
included), dead-reckoned on the commands when there is no track. One tagged target and no
anonymous TOAs: its estimator sees the epoch's samples exactly as the single-target
simulator hands them, so the bank returns that tracker's estimates bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable

import numpy as np

from ..estimators.likelihood import likelihood_for
from ..model import EpochData, Estimate, ToaSample
from ..scenario import Scenario
from ..world import cap_speed
from .associate import Association, Context, Scan, associate
from .birth import Candidates, find_births
from .measurement import ClutterModel
from .settings import BankSettings, bank_settings
from .tracks import (
    ANONYMOUS_BASE,
    MultiEstimate,
    Prior,
    Track,
    TrackEstimate,
    filter_factory,
    relabel,
)
from .world import ANONYMOUS

_LOG_CAP = 50.0


class TrackerBank:
    """Multi-target tracker over the scenario's single-target estimator (module docstring)."""

    def __init__(self, sc: Scenario, settings: BankSettings | None = None,
                 seed: int | None = None):
        self.sc = sc
        self.settings = settings if settings is not None else bank_settings(sc)
        self.seed = sc.seed if seed is None else seed
        self.make = filter_factory(sc, self.settings.filter, self.seed)
        self.clutter = ClutterModel.from_scenario(sc)
        self.lik = likelihood_for(sc.noise)
        self.m = sc.dimension
        self.mids = tuple(sc.mobile_ids)
        self.max_speed = {k: float(m.max_speed) for k, m in zip(self.mids, sc.mobiles,
                                                                strict=True)}
        a = np.asarray(sc.anchors, float)
        margin = 0.25 * float(np.linalg.norm(a.max(axis=0) - a.min(axis=0)))
        self.region = (a.min(axis=0) - margin, a.max(axis=0) + margin)
        self.prior_var = max((sc.signal_speed * sc.noise.emission_time_std) ** 2, 1e-6)
        self.min_anchors = sc.estimator.min_anchors
        # a TOA without an id is a false one when every target carries its id
        self.anonymous = not self.settings.use_labels or any(not e.tagged for e in sc.targets)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None and seed != self.seed:
            self.seed = seed
            self.make = filter_factory(self.sc, self.settings.filter, seed)
        self.tracks: list[Track] = []
        self.next_id = ANONYMOUS_BASE
        self.last_epoch: int | None = None
        self._candidates: Candidates | None = None  # the last epoch's birth candidates
        self._dt = 0.0
        self.mobiles = {k: np.asarray(m.start, float).copy()
                        for k, m in zip(self.mids, self.sc.mobiles, strict=True)}
        self.mobiles_cov = {k: 0.01 * np.eye(self.m) for k in self.mids}

    # ------------------------------------------------------------------ step

    def step(self, data: EpochData, controls: dict[str, np.ndarray] | None = None,
             expected: Iterable[str] | None = None) -> MultiEstimate:
        t0 = time.perf_counter()
        controls = controls or {}
        expected = None if expected is None else list(expected)
        dt = 0.0 if self.last_epoch is None else \
            (data.epoch - self.last_epoch) * self.sc.epoch_interval
        self.last_epoch = data.epoch
        self._dt = dt
        labelled, anonymous, mobile_rows = self._split(data)
        ctx = self._context()
        scan = self._scan(data, anonymous, dt, controls)
        t1, c1 = time.perf_counter(), time.thread_time()
        anon_ids: dict[int, Prior] = {}
        if len(scan):  # the predictor: only anonymous TOAs need the tracks' predictions
            for t in self.tracks:
                if not (t.labelled and self.settings.use_labels):
                    p = t.prior(dt)
                    if p is not None:
                        anon_ids[t.id] = self._widened(p)
        if len(scan) and anon_ids:
            assoc = associate(ctx, scan, anon_ids)
        else:
            assoc = Association({}, {}, np.arange(len(scan)), 0)
        t_assoc, c_assoc = time.perf_counter() - t1, time.thread_time() - c1
        counts = {"pairs_or_events": assoc.hypotheses, "birth_tuples": 0,
                  "anonymous_toas": len(scan), "dropped_without_id": self._dropped}
        outputs: dict[int, tuple[Estimate, int]] = {}
        for tr in self.tracks:
            if tr.labelled and self.settings.use_labels:
                rows = labelled.get(tr.emitter, [])
                log_ev = _LOG_CAP if rows else self._silent_evidence(data)
                picked = [(i, False) for i in rows]
            else:
                r = assoc.rows.get(tr.id, np.zeros(0, int))
                log_ev = assoc.log_evidence.get(tr.id, self._silent_evidence(data))
                picked = [(int(scan.sample[j]), True) for j in r]
            outputs[tr.id] = self._update(tr, data, picked, mobile_rows, controls, expected)
            tr.existence = self._existence(tr.existence, log_ev)
        self._delete()
        t2, c2 = time.perf_counter(), time.thread_time()
        born = self._births_labelled(data, labelled, mobile_rows, controls, expected, outputs)
        born += self._births_anonymous(self._context(births=True), scan, assoc.unassigned,
                                       data, mobile_rows,
                                       controls, expected, outputs, counts)
        t_birth, c_birth = time.perf_counter() - t2, time.thread_time() - c2
        counts["births"] = born
        for tr in self.tracks:
            tr.confirmed |= tr.existence >= self.settings.confirm
        self._report_mobiles(dt, controls)
        report = self.settings.report
        out = [TrackEstimate(tr.id, outputs[tr.id][0], tr.existence,
                             tr.confirmed and tr.existence >= report, tr.labelled,
                             outputs[tr.id][1])
               for tr in self.tracks if tr.id in outputs]
        hyp = counts["pairs_or_events"] + counts["birth_tuples"]
        return MultiEstimate(epoch=data.epoch, tracks=out, mobiles=dict(self.mobiles),
                             mobiles_cov=dict(self.mobiles_cov), hypotheses=hyp,
                             counts=counts, timings={
                                 "association": t_assoc, "birth": t_birth,
                                 "association_cpu": c_assoc, "birth_cpu": c_birth,
                                 "total": time.perf_counter() - t0})

    # ------------------------------------------------------------------ roles

    def _split(self, data: EpochData) -> tuple[dict[str, list[int]], list[int], list[int]]:
        """Sample indices: labelled target TOAs by emitter, anonymous ones, mobiles' own."""
        mids = set(self.mids)
        labelled: dict[str, list[int]] = {}
        anonymous: list[int] = []
        mobile_rows: list[int] = []
        use = self.settings.use_labels
        for i, s in enumerate(data.samples):
            if s.emitter in mids:
                mobile_rows.append(i)
            elif s.emitter == ANONYMOUS or not use:
                anonymous.append(i)
            else:
                labelled.setdefault(s.emitter, []).append(i)
        self._dropped = 0 if self.anonymous else len(anonymous)
        return labelled, anonymous if self.anonymous else [], mobile_rows

    def _widened(self, p: Prior) -> Prior:
        """The prediction association trusts: the estimator's covariance times
        `prior_inflation`, at least `prior_floor` m^2 per axis (an estimator that took a
        wrong TOA is confident and wrong; the other receivers must be able to correct it)."""
        S = self.settings
        C = S.prior_inflation * p.cov + S.prior_floor * np.eye(self.m)
        return Prior(p.position, C, p.velocity)

    def _context(self, births: bool = False) -> Context:
        """Association judges a track's TOAs against everything else at a receiver: the
        false TOAs and the other tracks' TOAs. A birth is drawn from the TOAs no track
        took, so against the false ones only."""
        n_tracks = 0 if births else len(self.tracks)
        c = self.clutter
        width = c.signal_speed * (c.window[1] - c.window[0])
        mean = c.false_mean + c.detection_probability * max(n_tracks - 1, 0)
        return Context(self.lik, min(c.detection_probability, 1.0 - 1e-6),
                       max(mean, 0.05) / width, self.prior_var, self.settings)

    def _scan(self, data: EpochData, rows: list[int], dt: float,
              controls: dict[str, np.ndarray]) -> Scan:
        """The anonymous rows by receiver; mobiles at their dead-reckoned positions."""
        m = self.m
        if not rows:
            return Scan([], np.zeros((0, m)), np.zeros((0, m, m)), np.zeros(0, bool),
                        np.zeros(0, int), np.zeros(0), np.zeros(0, int))
        mob, mob_cov = self._dead_reckoned(dt, controls)
        receivers: dict[str, int] = {}
        pos: list[np.ndarray] = []
        cov: list[np.ndarray] = []
        anchor: list[bool] = []
        for s in data.samples:  # every receiver heard this epoch, in sample order
            if s.receiver in receivers:
                continue
            if s.receiver_position is not None:
                p, c, a = np.asarray(s.receiver_position, float), np.zeros((m, m)), True
            elif s.receiver in mob:
                p, c, a = mob[s.receiver], mob_cov[s.receiver], False
            else:
                continue
            receivers[s.receiver] = len(pos)
            pos.append(p)
            cov.append(c)
            anchor.append(a)
        keep = [i for i in rows if data.samples[i].receiver in receivers
                and math.isfinite(data.samples[i].toa)]
        rr = np.array([receivers[data.samples[i].receiver] for i in keep], int)
        rho = self.sc.signal_speed * (np.array([data.samples[i].toa for i in keep], float)
                                      - data.time)
        return Scan(list(receivers), np.array(pos).reshape(-1, m),
                    np.array(cov).reshape(-1, m, m), np.array(anchor, bool), rr, rho,
                    np.array(keep, int))

    def _update(self, tr: Track, data: EpochData, picked: list[tuple[int, bool]],
                mobile_rows: list[int], controls: dict[str, np.ndarray],
                expected: list[str] | None) -> tuple[Estimate, int]:
        """Step the track's estimator on its TOAs (in the epoch's sample order)."""
        mine = dict(picked)
        for i in mobile_rows:
            mine.setdefault(i, False)
        order = sorted(mine)
        sub = relabel(data, [(data.samples[i], mine[i]) for i in order], tr.emitter)
        est = tr.filter.step(sub, controls, expected)
        tr.estimate = est
        if picked:
            tr.updates += 1
            tr.last_update = data.epoch
        return est, len(picked)

    def _silent_evidence(self, data: EpochData) -> float:
        pd = self.clutter.detection_probability
        n = len(data.receivers())
        return n * math.log1p(-pd) if pd < 1 else -_LOG_CAP

    def _existence(self, r: float, log_ev: float) -> float:
        S = self.settings
        r = S.survival * r
        lam = math.exp(min(log_ev, _LOG_CAP))
        lam = S.silence + (1.0 - S.silence) * lam
        return r * lam / (r * lam + 1.0 - r)

    def _delete(self) -> None:
        S = self.settings
        keep = [t for t in self.tracks if t.existence >= S.delete]
        alive: list[Track] = []
        for t in sorted(keep, key=lambda t: (t.born, t.id)):  # oldest first
            if not t.labelled and any(self._same(t, o) for o in alive if not o.labelled):
                continue
            alive.append(t)
        self.tracks = sorted(alive, key=lambda t: t.id)

    def _same(self, a: Track, b: Track) -> bool:
        ea, eb = a.estimate, b.estimate
        if ea is None or eb is None or ea.position_cov is None or eb.position_cov is None:
            return False
        dlt = np.asarray(ea.position) - np.asarray(eb.position)
        C = np.asarray(ea.position_cov) + np.asarray(eb.position_cov)
        try:
            return float(dlt @ np.linalg.solve(C, dlt)) < self.settings.merge_gate ** 2
        except np.linalg.LinAlgError:
            return False

    def _births_labelled(self, data: EpochData, labelled: dict[str, list[int]],
                         mobile_rows: list[int], controls: dict[str, np.ndarray],
                         expected: list[str] | None,
                         outputs: dict[int, tuple[Estimate, int]]) -> int:
        if not self.settings.use_labels:
            return 0
        have = {t.emitter for t in self.tracks if t.labelled}
        born = 0
        for emitter, rows in labelled.items():
            kind, _, index = emitter.partition("/")
            if emitter in have or len(rows) < self.min_anchors or kind != "target" \
                    or not index.isdigit() or int(index) >= ANONYMOUS_BASE:
                continue
            tid = int(index)
            tr = Track(tid, emitter, True, self.make(emitter), 1.0 - 1e-6, data.epoch)
            outputs[tid] = self._update(tr, data, [(i, False) for i in rows], mobile_rows,
                                        controls, expected)
            self.tracks.append(tr)
            born += 1
        self.tracks.sort(key=lambda t: t.id)
        return born

    def _births_anonymous(self, ctx: Context, scan: Scan, pool: np.ndarray,
                          data: EpochData, mobile_rows: list[int],
                          controls: dict[str, np.ndarray], expected: list[str] | None,
                          outputs: dict[int, tuple[Estimate, int]],
                          counts: dict[str, int]) -> int:
        if len(pool) == 0:
            self._candidates = None
            return 0
        n_recv = int(scan.is_anchor.sum())
        need = max(self.min_anchors + 1,
                   math.ceil(self.settings.birth_min_fraction * n_recv))
        births, tuples, self._candidates = find_births(ctx, scan, pool, self.m, need,
                                                       self.region, self._candidates, self._dt)
        counts["birth_tuples"] = tuples
        S = self.settings
        for b in births:
            emitter = f"target/{self.next_id}"
            flt = self.make(emitter)
            std = float(np.sqrt(max(np.linalg.eigvalsh(b.cov).max(), 1e-4)))
            flt.start_track(b.position, position_std=min(max(std, 0.2), 5.0))  # type: ignore
            pb = S.birth_probability
            lam = math.exp(min(b.log_evidence, _LOG_CAP))
            tr = Track(self.next_id, emitter, False, flt, pb * lam / (pb * lam + 1 - pb),
                       data.epoch)
            self.next_id += 1
            outputs[tr.id] = self._update(tr, data, [(int(scan.sample[j]), True)
                                                     for j in b.rows], mobile_rows,
                                          controls, expected)
            self.tracks.append(tr)
        return len(births)

    # ------------------------------------------------------------------ mobiles

    def _dead_reckoned(self, dt: float, controls: dict[str, np.ndarray]
                       ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The last reported mobiles moved by their commands over dt."""
        pos, cov = dict(self.mobiles), dict(self.mobiles_cov)
        for k in self.mids:
            u = controls.get(k)
            if u is not None and dt > 0:
                pos[k] = pos[k] + dt * cap_speed(u, self.max_speed[k])
                cov[k] = cov[k] + 1e-4 * dt * np.eye(self.m)
        return pos, cov

    def _report_mobiles(self, dt: float, controls: dict[str, np.ndarray]) -> None:
        """The oldest confirmed track's estimator's mobiles (module docstring), else the
        last ones dead-reckoned."""
        self.mobiles, self.mobiles_cov = self._dead_reckoned(dt, controls) \
            if not any(t.confirmed for t in self.tracks) else (self.mobiles, self.mobiles_cov)
        for tr in sorted(self.tracks, key=lambda t: (t.born, t.id)):
            if tr.confirmed and tr.estimate is not None and tr.estimate.mobiles:
                self.mobiles = {k: np.asarray(v, float).copy()
                                for k, v in tr.estimate.mobiles.items()}
                self.mobiles_cov = {k: np.asarray(v, float).copy()
                                    for k, v in tr.estimate.mobiles_cov.items()}
                for k in self.mids:
                    self.mobiles_cov.setdefault(k, 0.01 * np.eye(self.m))
                return


def estimate_for(tr: TrackEstimate) -> Estimate:
    """A track's Estimate with its target field set to the track's id."""
    return dataclasses.replace(tr.estimate, target=f"target/{tr.track}")


__all__ = ["TrackerBank", "ToaSample", "estimate_for"]
