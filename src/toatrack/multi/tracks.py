"""The track, the unit of multi-target state, and its predictor/updater: the single-target
tracker (the registry's, `map` by default) run on the TOAs associated to that track.

A track owns one single-target estimator whose target is the track's emitter label
("target/<id>"): the updater hands it an `EpochData` of the TOAs associated to the track
(relabelled to that emitter) plus every mobile's own TOAs, so the estimator's whole
machinery (its SDP start and restarts, gates, link monitor, phi coupling) works per track
unchanged. The predictor reads the estimator's state (its CV prediction of the target) for
association. Tagged targets keep their own id as the track id; anonymous tracks are
numbered from `ANONYMOUS_BASE`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import msgspec
import numpy as np

from ..estimators.base import Estimator, TrackerSetup
from ..estimators.kalman import cv_model
from ..model import EpochData, Estimate
from ..scenario import Scenario

ANONYMOUS_BASE = 1000  # track ids of anonymous emitters start here (tagged: their own index)


@dataclass(frozen=True)
class Prior:
    """A track's prediction at this epoch: target position, its covariance, velocity."""

    position: np.ndarray
    cov: np.ndarray
    velocity: np.ndarray


@dataclass
class Track:
    """One track: id, the estimator that carries its state, existence and history."""

    id: int
    emitter: str  # the estimator's target label, "target/<id>"
    labelled: bool  # its TOAs carry its id
    filter: Estimator
    existence: float
    born: int  # epoch
    confirmed: bool = False
    estimate: Estimate | None = None  # the latest
    updates: int = 0  # epochs with associated TOAs
    last_update: int = -1

    def prior(self, dt: float) -> Prior | None:
        """The estimator's CV prediction of the target dt seconds after its last epoch."""
        return target_prior(self.filter, self.estimate, dt)


@dataclass
class TrackEstimate:
    """One track's output of an epoch."""

    track: int
    estimate: Estimate
    existence: float
    confirmed: bool
    labelled: bool
    n_toa: int  # TOAs associated this epoch


@dataclass
class MultiEstimate:
    """Everything the bank returns for one epoch."""

    epoch: int
    tracks: list[TrackEstimate]
    mobiles: dict[str, np.ndarray]
    mobiles_cov: dict[str, np.ndarray]
    hypotheses: int = 0  # association hypotheses evaluated (pairs or joint events + births)
    counts: dict[str, int] = field(default_factory=dict)  # by kind
    timings: dict[str, float] = field(default_factory=dict)  # s, by stage

    @property
    def confirmed(self) -> list[TrackEstimate]:
        return [t for t in self.tracks if t.confirmed]

    def positions(self) -> np.ndarray:
        """(n, m) positions of the confirmed tracks (the GOSPA estimate set)."""
        c = self.confirmed
        if not c:
            return np.zeros((0, len(next(iter(self.mobiles.values()))) if self.mobiles
                             else 0))
        return np.array([t.estimate.position for t in c])


def target_prior(flt: Estimator, last: Estimate | None, dt: float) -> Prior | None:
    """Prediction of the estimator's target: from its own state where it exposes one
    (`export_state`, the fusion branch's TrackState; or the map tracker's [y, ..., v] and
    P), else from its last Estimate under a CV model."""
    export = getattr(flt, "export_state", None)
    q = _process_noise(flt)
    if callable(export):
        st = export()
        if st is None:
            return None
        y = np.asarray(st.position, float)
        v = np.asarray(st.velocity, float)
        C = np.asarray(st.covariance, float)
        # map exports its covariance times its consistency scale (issue 14: calibrated
        # for the user); association's gates and inflation were tuned on the filter's
        # own, and a fresh track's scale (3) widens its gates enough to take a newborn
        # target's TOAs (tests/test_multi_bank.py: births starved), so gate on the
        # filter's own until the association is re-tuned on calibrated covariances
        k = (st.extra or {}).get("consistency") if st.estimator == "map" else None
        if isinstance(k, list | tuple) and k and isinstance(k[0], int | float) and k[0] > 0:
            C = C / float(k[0])
        return _cv(y, v, C, dt, q)
    x, P, vc = getattr(flt, "x", None), getattr(flt, "P", None), getattr(flt, "vc", None)
    if x is not None and P is not None and vc is not None:
        if not getattr(flt, "has_target", True):
            return None
        m = len(x) - vc
        idx = np.r_[0:m, vc:vc + m]
        return _cv(x[:m], x[vc:], P[np.ix_(idx, idx)], dt, q)
    if last is None or last.position_cov is None:
        return None
    m = len(last.position)
    C = np.zeros((2 * m, 2 * m))
    C[:m, :m] = last.position_cov
    C[m:, m:] = np.eye(m)
    return _cv(np.asarray(last.position), np.asarray(last.velocity), C, dt, q)


def _process_noise(flt: Estimator) -> float:
    q = getattr(getattr(flt, "settings", None), "process_noise", None)
    return float(q) if isinstance(q, int | float) else 0.05


def _cv(y: np.ndarray, v: np.ndarray, C: np.ndarray, dt: float, q: float) -> Prior:
    m = len(y)
    if dt <= 0:
        return Prior(y.copy(), C[:m, :m].copy(), v.copy())
    G, Q = cv_model(m, dt, q)
    s = G @ np.concatenate([y, v])
    Cp = G @ C @ G.T + Q
    return Prior(s[:m], 0.5 * (Cp[:m, :m] + Cp[:m, :m].T), s[m:])


FilterFactory = Callable[[str], Estimator]


def filter_factory(sc: Scenario, name: str, seed: int | None) -> FilterFactory:
    """A factory of the single-target estimator `name` for a given emitter label, set up
    as `estimators.for_scenario` sets it up (its scenario hook applied once)."""
    from ..estimators.registry import get, resolved

    info = get(name)
    rsc = resolved(sc, [name])
    settings = rsc.estimator_settings(name)
    if len(sc.targets or []) > 1 and hasattr(settings, "fit_test"):
        # map's fit test re-starts a track whose rows do not fit it; here the association
        # chose the rows, and a re-start from them can land on another emitter (multi4,
        # seed 11: a track lost at epoch 8); the bank's deleter and birth handle a lost one
        settings = msgspec.structs.replace(settings, fit_test=1.0)
    base = TrackerSetup.from_scenario(rsc, settings)

    def make(emitter: str) -> Estimator:
        flt = info.factory(dataclasses.replace(base, target=emitter))
        flt.reset(seed)
        return flt

    return make


def relabel(data: EpochData, samples: Iterable, emitter: str) -> EpochData:
    """An EpochData of `samples`, the target's ones relabelled to `emitter`."""
    return EpochData(epoch=data.epoch, time=data.time, samples=[
        dataclasses.replace(s, emitter=emitter) if relab else s for s, relab in samples])
