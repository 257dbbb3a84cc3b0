"""The MAP tracker's decisions, each a small object with a typed result.

* `PredictionGate`: every row's normal score at the prediction (its variance included);
  rows beyond `glitch_gate` are rejected ("glitch" early, "outlier" late), and an emitter
  with too many of them has jumped (a lost track, not a manoeuvre).
* `PosteriorGate`: the worst row at the MAP beyond `outlier_gate` is dropped, one at a
  time, never below min_anchors rows of an emitter.
* `InnovationTest`: each emitter's normalised innovation (its data-only fix against the
  prediction); above `innovation_gate`^2 x m the track is suspected lost.
* `ManeuverAdaptation`: the target's innovation above its `maneuver_quantile` scales the
  prediction's target block by innovation / m (a fading factor).
* `RestartPolicy`: a re-started track replaces the current one only if it explains the
  rows better by `restart_margin`.
* `LinkDetector`: an exponential average of each link's normal score; a persistent extra
  range leaves the link out ("nlos"; "bias" for a persistent early one if enabled).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
from scipy.special import chdtri  # chi2.ppf(q, m) = chdtri(m, 1 - q); scipy.stats costs 0.7 s

from .rows import Link, Rows
from .settings import MapSettings
from .solver import MapSolver, Prior
from .state import StateLayout

MIN_RECEIVER_SCORES = 10  # the receiver monitor decides on no fewer scores
_SCORE_CLIP = 4.0  # normal scores are clipped here before averaging (a glitch is one vote)


def count(rejected: dict[str, int], why: str, n: int = 1) -> None:
    """Add n rejections for reason `why`."""
    rejected[why] = rejected.get(why, 0) + n


# --------------------------------------------------------------------------- the gates


@dataclass(frozen=True, eq=False)
class GateOutcome:
    """What the prediction gate decided."""

    keep: np.ndarray  # (n,) rows kept
    offsets: np.ndarray  # (E,) each emitter's offset at the prediction
    rejected: dict[str, int]
    kept: dict[int, int]  # emitter index -> rows it had before the gate
    failed: dict[int, int]  # emitter index -> rows that failed it
    jumped: bool  # some emitter's share of failing rows says its track is lost


@dataclass(frozen=True)
class PredictionGate:
    glitch_gate: float
    lost_fraction: float

    def lost(self, failed: int, kept: int) -> bool:
        """Too many of an emitter's rows failed a gate: its track is suspect."""
        return failed >= 2 and failed > self.lost_fraction * kept

    def apply(self, solver: MapSolver, rows: Rows, prior: Prior, keep: np.ndarray
              ) -> GateOutcome:
        b, z = solver.offsets_gate(rows, prior, keep, self.glitch_gate)
        fail = (np.abs(z) > self.glitch_gate) & keep
        kept = {int(e_i): int(((rows.emitter == e_i) & keep).sum())
                for e_i in np.unique(rows.emitter)}
        failed = {e_i: int((fail & (rows.emitter == e_i)).sum()) for e_i in kept}
        jumped = any(self.lost(nf, kept[e_i]) for e_i, nf in failed.items())
        rejected: dict[str, int] = {}
        for i in np.flatnonzero(fail):
            count(rejected, "glitch" if z[i] < 0 else "outlier")
        return GateOutcome(keep & ~fail, b, rejected, kept, failed, jumped)


@dataclass(frozen=True)
class PosteriorGate:
    outlier_gate: float
    max_rejections: int
    min_anchors: int

    def worst(self, z: np.ndarray, rows: Rows, dropped: int) -> int | None:
        """The row to drop next (the largest |score| beyond the gate), or None."""
        if dropped >= self.max_rejections or len(rows) == 0:
            return None
        worst = int(np.argmax(np.abs(z)))
        if abs(z[worst]) <= self.outlier_gate:
            return None
        e_w = rows.emitter[worst]
        if int((rows.emitter == e_w).sum()) <= self.min_anchors and not rows.phi[worst]:
            return None
        return worst


# --------------------------------------------------------------------------- innovations


@dataclass(frozen=True)
class InnovationTest:
    """Normalised innovation of each emitter's position: the data-only fix, one Newton
    step from the MAP (x_data - x_map = I_data^-1 Lambda (x_map - mu) on the positions,
    offsets and velocity marginalised), against the prediction: nu^T (P_pos + I_data^-1)^-1
    nu, per position slot present in the rows."""

    innovation_gate: float
    layout: StateLayout

    def nis(self, H: np.ndarray, Lam: np.ndarray, xs: np.ndarray, mu: np.ndarray,
            P: np.ndarray, rows: Rows) -> dict[int, float]:
        L = self.layout
        m, ns, nb = L.m, L.ns, L.vc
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

    def lost(self, nis: dict[int, float], scale: float = 1.0) -> bool:
        """Some emitter's innovation (over the consistency scale) beyond the gate."""
        g2 = self.innovation_gate ** 2 * self.layout.m * scale
        return any(v > g2 for v in nis.values())


@dataclass(frozen=True)
class FitTest:
    """A fit whose kept rows (the links not left out) do not fit it: their truncated squared
    normal scores at the posterior sum past their chi-square `quantile`. The track may
    have followed its own prediction past a manoeuvre, gating the rows that disagree as
    outliers while the innovation of the few it kept stays small (a generated corridor's
    reversal at its end: 4.6 m off over 25 epochs, tuning scene 24); then a re-start is
    tried. 1 turns it off."""

    quantile: float
    gate: float  # the outlier gate (scores are truncated there, as in RobustFit.cost)

    def fails(self, z: np.ndarray, keep: np.ndarray) -> bool:
        n = int(keep.sum())
        if self.quantile >= 1.0 or n == 0:
            return False
        zk = z[keep]
        cost = float(np.minimum(zk * zk, self.gate ** 2).sum())
        return cost > float(chdtri(n, 1.0 - self.quantile))


@dataclass
class ConsistencyScale:
    """How much larger the errors are than the fit's curvature says: an exponential
    average (weight `memory`) of the target's normalised innovation over its dimension,
    winsorised at the lost-track gate, bounded to [lo, hi].

    The Laplace curvature of a sharp-edged (skewed) likelihood at the MAP is close to its
    Fisher information, but one sample per link and epoch is far from that asymptote:
    on Example 1 the errors are 1.9x the curvature's variance, uniformly over the run
    (before and after capture, along and across the track). The filter's weighting is
    left as it is (scaling every information term alike leaves the MAP unchanged); the
    reported covariance and the innovation tests are scaled by this factor."""

    memory: float
    start: float  # the value before any innovation (a fresh track): counts as one
    lo: float
    hi: float
    gate: float  # the lost-track gate (innovation_gate^2): larger innovations are not used
    value: float = 1.0
    samples: int = 0

    @classmethod
    def from_settings(cls, S: MapSettings) -> ConsistencyScale:
        on = S.consistency_memory > 0
        # never below 1: on the UWB families (per-link biases the innovation cannot see)
        # a scale under 1 made the reported covariance sharper still (tuning seeds 0-1:
        # NEES/dim 3.0 -> 5.1 on hall3d with a floor of 0.5)
        return cls(S.consistency_memory, S.consistency_start if on else 1.0,
                   1.0, 50.0 if on else 1.0, S.innovation_gate ** 2)

    def reset(self) -> None:
        self.value = self.start
        self.samples = 0

    def restart(self) -> None:
        """A track (re)started from one epoch's fix: its curvature is the least to be
        trusted; start the estimate again from at least `start`."""
        self.value = max(self.value, self.start)
        self.samples = 0

    def update(self, nis: float | None, m: int) -> None:
        """One more innovation: a running mean at first, then the exponential average."""
        if nis is None or not np.isfinite(nis):
            return
        self.samples += 1
        a = max(self.memory, 1.0 / (self.samples + 1))  # + 1: the start value counts once
        q = min(nis / (m * self.value), self.gate) * self.value
        v = (1.0 - a) * self.value + a * q
        self.value = float(min(max(v, self.lo), self.hi))


@dataclass(frozen=True, eq=False)
class ManeuverOutcome:
    P: np.ndarray | None  # the inflated prediction covariance, or None (not inflated)
    lost: bool  # the innovation is beyond the lost-track gate: left to the restart


@dataclass(frozen=True)
class ManeuverAdaptation:
    """Adaptive process noise (a fading factor): when the target's normalised innovation
    q (chi-square, m dof, under the motion model) exceeds its `quantile`, the prediction's
    target block (position, velocity and their cross-covariances) is scaled by q / m, the
    moment estimate of the missing process noise, so a turn the CV model did not predict is
    followed by the data instead of being fitted as outlying rows. An innovation beyond the
    lost-track gate is not inflated but left to the restart."""

    quantile: float
    test: InnovationTest

    def adapt(self, nis: dict[int, float], P: np.ndarray, consistency: float = 1.0
              ) -> ManeuverOutcome:
        """The innovation is taken over the consistency scale (ConsistencyScale)."""
        L = self.test.layout
        q = nis.get(0)
        if q is None:
            return ManeuverOutcome(None, False)
        q /= consistency
        if q > self.test.innovation_gate ** 2 * L.m:
            return ManeuverOutcome(None, True)
        if self.quantile >= 1.0 or q <= chdtri(L.m, 1.0 - self.quantile):
            return ManeuverOutcome(None, False)
        scale = np.ones(L.ns)
        scale[L.target_block] = np.sqrt(q / L.m)
        Pn = P * scale[:, None] * scale[None, :]
        return ManeuverOutcome(0.5 * (Pn + Pn.T), False)


# --------------------------------------------------------------------------- restart


@dataclass(frozen=True)
class RestartPolicy:
    """A re-started track replaces the current one when its rows' truncated squared
    normal scores are lower by more than `margin`."""

    margin: float

    def better(self, candidate_cost: float, current_cost: float) -> bool:
        return candidate_cost + self.margin < current_cost


# --------------------------------------------------------------------------- links


@dataclass
class LinkDetector:
    """Each link's exponential average (weight `memory`) of its normal score at the
    posterior; a link whose average exceeds `on` (one-sided unless `early`) is left out
    until it falls below `off`; at least min_anchors + 1 rows per emitter stay and at most
    `max_share` of them are left out (the largest averages first)."""

    memory: float
    on: float
    off: float
    early: bool
    max_share: float
    min_anchors: int
    receiver_on: float = 0.0  # the receiver monitor (0: off), see MapSettings
    window: int = 30
    average: dict[Link, float] = field(default_factory=dict)
    flagged: set[Link] = field(default_factory=set)
    # receiver monitor: per receiver, its last `window` epochs' (sum of scores, count)
    scores: dict[str, collections.deque[tuple[float, int]]] = field(default_factory=dict)
    biased: set[str] = field(default_factory=set)

    @classmethod
    def from_settings(cls, S: MapSettings, min_anchors: int,
                      receivers: bool = True) -> LinkDetector:
        return cls(S.bias_memory, S.bias_on, S.bias_off, S.flag_early_links,
                   S.max_flagged_share, min_anchors, S.receiver_bias_on if receivers else 0.0,
                   S.receiver_bias_window)

    def reset(self) -> None:
        self.average.clear()
        self.flagged.clear()
        self.scores.clear()
        self.biased.clear()

    def restore_receivers(self, scores: dict, biased: list) -> None:
        """The receiver monitor's state from an exported track (tracker.resume)."""
        self.scores = {str(r): collections.deque(((float(t), int(n)) for t, n in w),
                                                 maxlen=self.window) for r, w in scores.items()}
        self.biased = {str(r) for r in biased}

    def receiver_z(self, receiver: str) -> float:
        """The receiver's one-sided test statistic: its scores' sum / sqrt(count)."""
        w = self.scores.get(receiver)
        n = sum(c for _, c in w) if w else 0
        return sum(t for t, _ in w) / np.sqrt(n) if w and n else 0.0

    def _out(self, key: Link) -> bool:
        return key in self.flagged or key[0] in self.biased

    def leave_out(self, rows: Rows) -> tuple[np.ndarray, dict[str, int]]:
        """(rows kept, rejections by reason) after leaving the flagged links out."""
        keep = np.ones(len(rows), bool)
        rejected: dict[str, int] = {}
        flagged = np.array([self._out(k) for k in rows.key], bool)
        if not flagged.any():
            return keep, rejected
        for e_i in np.unique(rows.emitter[flagged]):
            sel = rows.emitter == e_i
            n_e = int(sel.sum())
            room = min(n_e - (self.min_anchors + 1), int(self.max_share * n_e))
            cand = np.flatnonzero(sel & flagged)
            if room < len(cand):
                order = np.argsort([-abs(self.average.get(rows.key[i], 0.0)) for i in cand])
                cand = cand[order[:max(room, 0)]]
            for i in cand:
                keep[i] = False
                key = rows.key[i]
                count(rejected, "receiver-bias" if key not in self.flagged else
                      "nlos" if self.average.get(key, 0.0) > 0 else "bias")
        return keep, rejected

    def update(self, keys: tuple[Link, ...], z: np.ndarray) -> None:
        """Each link's average of its (clipped) normal score at the posterior; flag /
        un-flag."""
        a = self.memory
        for key, zi in zip(keys, np.clip(z, -_SCORE_CLIP, _SCORE_CLIP).tolist(), strict=True):
            s = (1.0 - a) * self.average.get(key, 0.0) + a * zi
            self.average[key] = s
            if key in self.flagged:
                if abs(s) < self.off:
                    self.flagged.discard(key)
            elif s > self.on or (self.early and -s > self.on):
                self.flagged.add(key)
        if self.receiver_on > 0:
            self._update_receivers(keys, z)

    def _update_receivers(self, keys: tuple[Link, ...], z: np.ndarray) -> None:
        """This epoch's scores into each receiver's window; flag / un-flag receivers."""
        now: dict[str, list[float]] = {}
        for key, zi in zip(keys, np.clip(z, -_SCORE_CLIP, _SCORE_CLIP).tolist(), strict=True):
            now.setdefault(key[0], [0.0, 0])
            now[key[0]][0] += zi
            now[key[0]][1] += 1
        for receiver, (total, n) in now.items():
            w = self.scores.setdefault(receiver, collections.deque(maxlen=self.window))
            w.append((total, int(n)))
            stat = self.receiver_z(receiver)
            if receiver in self.biased:
                if stat < 0.5 * self.receiver_on:
                    self.biased.discard(receiver)
            elif stat > self.receiver_on and sum(c for _, c in w) >= MIN_RECEIVER_SCORES:
                self.biased.add(receiver)
