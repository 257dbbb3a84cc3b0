"""After a restart or a re-acquisition: the check a track is held to before its estimates
are "ok" again (`RestartGate`), against prior-free TDOA fixes of the epoch's samples."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ...model import STATUS_DEGRADED, STATUS_OK, Estimate, ToaSample
from .assembler import ClosedEpoch

if TYPE_CHECKING:
    from ...estimators.kalman import TdoaFix

RESUMED_EPOCHS = 1  # resumed from the exported track state: epochs that must agree
RESTART_CONSISTENT_EPOCHS = 2  # resumed from the last estimate only
COLD_CONSISTENT_EPOCHS = 3  # started without a track
GATE_RATIO = 4.0  # track - fix distance over the fix's own sigma that counts as agreeing
GATE_SIGMA_FLOOR_M = 0.25  # a fix is never trusted to better than this
REINIT_EPOCHS = 3  # an emitter disagreeing this many epochs in a row is re-initialised


def prior_free_fixes(samples: list[ToaSample], signal_speed: float, dim: int
                     ) -> dict[str, TdoaFix]:
    """emitter -> TdoaFix from the anchor samples alone (no prior, no box): the check a
    track is held to after a restart. Emitters with too few anchors are left out."""
    from ...estimators.kalman import fix_from_samples

    by: dict[str, list[ToaSample]] = {}
    for smp in samples:
        if smp.receiver_position is not None:
            by.setdefault(smp.emitter, []).append(smp)
    out: dict[str, TdoaFix] = {}
    for e, ss in by.items():
        if len(ss) < dim + 2:
            continue
        fix, _ = fix_from_samples(ss, signal_speed)
        if fix.ok:
            out[e] = fix
    return out


def fix_sigma(fix: TdoaFix) -> float:
    """A fix's position std (m), floored at GATE_SIGMA_FLOOR_M."""
    if fix.covariance is None:
        return GATE_SIGMA_FLOOR_M
    return max(math.sqrt(max(float(np.trace(fix.covariance)), 0.0)), GATE_SIGMA_FLOOR_M)


class RestartGate:
    """After a mid-run (re)start an estimate is "ok" only from the `need`-th epoch in a row
    in which every emitter's track (target and mobiles) is within GATE_RATIO sigma of its
    prior-free TDOA fix; before that a solved epoch is "degraded" with the reason. An
    emitter that disagrees REINIT_EPOCHS epochs in a row is reported for re-initialisation
    from its fix. Once passed, the gate stays open."""

    def __init__(self, started_at: int, signal_speed: float, dim: int, need: int,
                 how: str = "resumed"):
        self.started_at = int(started_at)
        self.signal_speed = float(signal_speed)
        self.dim = int(dim)
        self.need = int(need)
        self.how = how
        self.streak = 0
        self.bad: dict[str, int] = {}
        self.passed_at: int | None = None
        self.held = 0  # estimates it kept from being "ok"
        self.reinitialised: list[tuple[int, str]] = []

    @property
    def open(self) -> bool:
        return self.passed_at is not None

    def ratios(self, est: Estimate, fixes: dict[str, TdoaFix]) -> dict[str, float]:
        out = {}
        for e, fix in fixes.items():
            track = est.position if e == est.target else est.mobiles.get(e)
            if track is None:
                continue
            out[e] = float(np.linalg.norm(np.asarray(track) - fix.position)) / fix_sigma(fix)
        return out

    def apply(self, est: Estimate, closed: ClosedEpoch) -> dict[str, TdoaFix]:
        """Gate one estimate (in place); returns {emitter: fix} to re-initialise."""
        if self.open:
            return {}
        fixes = prior_free_fixes(closed.samples, self.signal_speed, self.dim)
        r = self.ratios(est, fixes)
        agree = bool(r) and est.target in r and all(v <= GATE_RATIO for v in r.values()) \
            and est.status != "predicted"
        self.streak = self.streak + 1 if agree else 0
        reinit = {}
        for e, v in r.items():
            self.bad[e] = self.bad.get(e, 0) + 1 if v > GATE_RATIO else 0
            if self.bad[e] >= REINIT_EPOCHS:
                reinit[e] = fixes[e]
                self.bad[e] = 0
                self.reinitialised.append((closed.epoch, e))
        if self.streak >= self.need:
            self.passed_at = closed.epoch
            return reinit
        if est.status == STATUS_OK:
            est.status = STATUS_DEGRADED
            self.held += 1
        far = ", ".join(f"{e} {v:.1f}" for e, v in sorted(r.items()))
        what = (f"{self.how} at epoch {self.started_at}: checking the track against "
                f"prior-free fixes ({self.streak} of {self.need} epochs agree; sigma off: "
                f"{far or 'no fix'})")
        if reinit:
            what += f"; re-initialised from the fix: {', '.join(sorted(reinit))}"
        est.detail = f"{est.detail}; {what}" if est.detail else what
        return reinit

    def summary(self) -> dict:
        return {"started_at": self.started_at, "how": self.how, "passed_at": self.passed_at,
                "held": self.held, "reinitialised": self.reinitialised}
