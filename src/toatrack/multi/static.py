"""The baseline: MATLAB-style per-scan static fusion, then GNN on positions.

As in MATLAB's TDOA multi-emitter example (staticDetectionFuser, then trackerGNN): each
epoch on its own, one-TOA-per-receiver tuples (a receiver may contribute none) are formed
over the anchors, each tuple is fused into a position by the spherical intersection (the
closed form, two Gauss-Newton steps) and costed by its likelihood ratio against clutter;
non-conflicting tuples are taken best first (the S-D assignment, greedily); the fused
positions then feed a GNN tracker of constant-velocity Kalman filters (chi-square gate,
linear_sum_assignment; a track confirmed after 2 hits in 3 epochs, deleted after 5
misses: trackerGNN's defaults). It never uses a track's prediction to gate TOAs.

The exhaustive tuple count is (n + 1)^N for n TOAs at each of N receivers (5.5 and 8 here:
3e6); this implementation grows tuples receiver by receiver and prunes each partial tuple
of at least m + 2 TOAs whose fix fails a chi-square gate (and pairs farther apart than the
receivers), at most N - ceil(0.75 N) receivers missing: every partial tuple it evaluates
is counted as a hypothesis.

The same noise likelihood, detection probability and clutter density as the bank (equal
settings); the Kalman filters' process noise is the map tracker's.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import chdtri  # chi2.ppf(q, m) = chdtri(m, 1 - q), without scipy.stats

from ..estimators.kalman import ConstantVelocityKF
from ..estimators.likelihood import likelihood_for
from ..model import EpochData, Estimate
from ..scenario import Scenario
from .birth import _fix_cov, _solve
from .measurement import ClutterModel
from .toalik import logpdf, median_error
from .tracks import ANONYMOUS_BASE, MultiEstimate, TrackEstimate

_CHI2_Q = 0.999


class _GnnTrack:
    def __init__(self, tid: int, kf: ConstantVelocityKF, epoch: int):
        self.id, self.kf, self.born = tid, kf, epoch
        self.hits = [True]
        self.misses = 0
        self.confirmed = False


class StaticFusionTracker:
    """Static fusion + GNN (module docstring)."""

    def __init__(self, sc: Scenario, seed: int | None = None):
        from ..estimators.kalman import resolve_process_noise

        self.sc = sc
        self.m = sc.dimension
        self.lik = likelihood_for(sc.noise)
        self.clutter = ClutterModel.from_scenario(sc)
        self.pd = min(self.clutter.detection_probability, 1.0 - 1e-6)
        self.q = resolve_process_noise(sc) * 1.0
        self.min_frac = 0.75
        self.prior_sd = max(sc.signal_speed * sc.noise.emission_time_std, 1e-3)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.tracks: list[_GnnTrack] = []
        self.next_id = ANONYMOUS_BASE
        self.last_epoch: int | None = None

    # ------------------------------------------------------------------ static fusion

    def fuse(self, positions: np.ndarray, rho_by_recv: list[np.ndarray]
             ) -> tuple[list[tuple[np.ndarray, np.ndarray, list[int]]], int]:
        """Fused positions (position, covariance, row per receiver (-1: none)) of one scan,
        and the number of partial tuples evaluated."""
        N, m = len(positions), self.m
        n_min = max(m + 2, math.ceil(self.min_frac * N))
        width = max([len(r) for r in rho_by_recv] + [1])
        table = np.full((N, width), np.nan)
        for i, r in enumerate(rho_by_recv):
            table[i, :len(r)] = r
        tuples = np.zeros((1, 0), int)  # row index per receiver, -1 missing
        evaluated = 0
        for i in range(N):
            opts = np.arange(-1, len(rho_by_recv[i]))
            T = len(tuples)
            tuples = np.hstack([np.repeat(tuples, len(opts), axis=0),
                                np.tile(opts, T)[:, None]])
            tuples = tuples[(tuples < 0).sum(axis=1) <= N - n_min]
            have = (tuples >= 0).sum(axis=1)
            evaluated += int((have >= 2).sum())
            tuples = tuples[self._consistent(positions, table, tuples, have)]
        return self._select(positions, table, tuples, n_min), evaluated

    @staticmethod
    def _rows(table: np.ndarray, tuples: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(T, k) receiver indices and pseudo-ranges of tuples with exactly k rows."""
        present = tuples >= 0
        recv = np.argsort(~present, axis=1, kind="stable")[:, :k]
        rows = np.take_along_axis(tuples, recv, axis=1)
        return recv, table[recv, rows]

    def _consistent(self, positions: np.ndarray, table: np.ndarray, tuples: np.ndarray,
                    have: np.ndarray) -> np.ndarray:
        """Keep mask: the newest pair within its baseline; fixes within the chi2 gate."""
        out = np.ones(len(tuples), bool)
        m = self.m
        for k in np.unique(have):
            if k < 2:
                continue
            sel = np.flatnonzero(have == k)
            recv, rho = self._rows(table, tuples[sel], int(k))
            P = positions[recv]
            if k < m + 2:
                base = np.linalg.norm(P[:, -1] - P[:, -2], axis=1)
                slack = 3.0 * np.sqrt(np.asarray(self.lik.variance(base), float))
                out[sel] = np.abs(rho[:, -1] - rho[:, -2]) <= base + slack
                continue
            c2, _, _, _ = self._fit(P, rho)
            out[sel] = c2 <= chdtri(k - m - 1, 1.0 - _CHI2_Q)
        return out

    def _fit(self, P: np.ndarray, rho: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Batch spherical intersection: (chi2, y, b, residuals) per tuple."""
        y, b, ok = _solve(P, rho, self.lik)
        d = np.linalg.norm(P - y[:, None, :], axis=2)
        e = rho - b[:, None] - d
        r = e - median_error(self.lik, d)
        c2 = (r * r / np.asarray(self.lik.variance(d), float)).sum(axis=1)
        c2 = np.where(ok & (np.abs(b) <= 5 * self.prior_sd), c2, np.inf)
        return c2, y, b, e

    def _select(self, positions: np.ndarray, table: np.ndarray, tuples: np.ndarray,
                n_min: int) -> list[tuple[np.ndarray, np.ndarray, list[int]]]:
        """Complete tuples best first (greedy S-D assignment) -> fused positions."""
        lam = self.clutter.density
        N = len(positions)
        have = (tuples >= 0).sum(axis=1)
        cands = []
        for k in np.unique(have):
            if k < n_min:
                continue
            sel = np.flatnonzero(have == k)
            recv, rho = self._rows(table, tuples[sel], int(k))
            P = positions[recv]
            c2, y, b, e = self._fit(P, rho)
            d = np.linalg.norm(P - y[:, None, :], axis=2)
            ll = (math.log(self.pd) - math.log(lam) + logpdf(self.lik, e, d, 0.0)).sum(axis=1)
            ll += (N - k) * math.log1p(-self.pd)
            for j in np.flatnonzero(np.isfinite(c2)):
                cands.append((-float(ll[j]), y[j], P[j], tuples[sel[j]]))
        cands.sort(key=lambda c: c[0])
        used: set[tuple[int, int]] = set()
        out = []
        for cost, y, P, t in cands:
            rows = {(int(r), int(t[r])) for r in np.flatnonzero(t >= 0)}
            if cost >= 0 or rows & used:
                continue
            used |= rows
            out.append((y, _fix_cov(self.lik, P, y)[:self.m, :self.m], [int(x) for x in t]))
        return out

    # ------------------------------------------------------------------ GNN on positions

    def step(self, data: EpochData, controls: dict[str, np.ndarray] | None = None,
             expected: list[str] | None = None) -> MultiEstimate:
        import time

        t0, c0 = time.perf_counter(), time.thread_time()
        dt = 0.0 if self.last_epoch is None else \
            (data.epoch - self.last_epoch) * self.sc.epoch_interval
        self.last_epoch = data.epoch
        recv: dict[str, int] = {}
        pos: list[np.ndarray] = []
        rho: list[list[float]] = []
        mids = set(self.sc.mobile_ids)
        for s in data.samples:
            if s.receiver_position is None or s.emitter in mids or not math.isfinite(s.toa):
                continue
            if s.receiver not in recv:
                recv[s.receiver] = len(pos)
                pos.append(np.asarray(s.receiver_position, float))
                rho.append([])
            rho[recv[s.receiver]].append(self.sc.signal_speed * (s.toa - data.time))
        fixes, hyp = self.fuse(np.array(pos).reshape(-1, self.m),
                               [np.array(r) for r in rho]) if pos else ([], 0)
        for tr in self.tracks:
            tr.kf.predict(dt)
        pairs = self._gnn(fixes)
        hyp += len(self.tracks) * len(fixes)
        self._maintain(pairs, fixes, data.epoch)
        t_assoc, c_assoc = time.perf_counter() - t0, time.thread_time() - c0
        out = [TrackEstimate(tr.id, self._estimate(tr, data.epoch), 1.0 if tr.confirmed
                             else 0.5, tr.confirmed, False, 0) for tr in self.tracks]
        return MultiEstimate(epoch=data.epoch, tracks=out, mobiles={}, mobiles_cov={},
                             hypotheses=hyp, counts={"tuples": hyp, "fixes": len(fixes)},
                             timings={"association": t_assoc, "association_cpu": c_assoc,
                                      "total": time.perf_counter() - t0})

    def _gnn(self, fixes: list) -> dict[int, int]:
        """track index -> fix index (Mahalanobis gate, linear_sum_assignment)."""
        if not self.tracks or not fixes:
            return {}
        m = self.m
        gate = chdtri(m, 1.0 - _CHI2_Q)
        C = np.full((len(self.tracks), len(fixes)), 1e9)
        for i, tr in enumerate(self.tracks):
            for j, (y, cov, _) in enumerate(fixes):
                S = tr.kf.P[:m, :m] + cov
                r = y - tr.kf.x[:m]
                d2 = float(r @ np.linalg.solve(S, r))
                if d2 <= gate:
                    C[i, j] = d2 + math.log(np.linalg.det(S))
        a, b = linear_sum_assignment(C)
        return {int(i): int(j) for i, j in zip(a, b, strict=True) if C[i, j] < 1e9}

    def _maintain(self, pairs: dict[int, int], fixes: list, epoch: int) -> None:
        used = set(pairs.values())
        keep = []
        for i, tr in enumerate(self.tracks):
            j = pairs.get(i)
            if j is not None:
                y, cov, _ = fixes[j]
                tr.kf.update(y, cov)
                tr.misses = 0
            else:
                tr.misses += 1
            tr.hits = (tr.hits + [j is not None])[-3:]
            tr.confirmed |= sum(tr.hits) >= 2
            if tr.misses < (5 if tr.confirmed else 2):
                keep.append(tr)
        self.tracks = keep
        for j, (y, cov, _) in enumerate(fixes):
            if j in used:
                continue
            kf = ConstantVelocityKF(self.m, self.q)
            kf.initialise(y, cov, vel_var=1.0)
            self.tracks.append(_GnnTrack(self.next_id, kf, epoch))
            self.next_id += 1

    def _estimate(self, tr: _GnnTrack, epoch: int) -> Estimate:
        m = self.m
        return Estimate(epoch=epoch, position=tr.kf.x[:m].copy(), velocity=tr.kf.x[m:].copy(),
                        mobiles={}, estimator="static-gnn", position_cov=tr.kf.P[:m, :m].copy(),
                        target=f"target/{tr.id}")
