"""The one interface every estimator implements.

An estimator is a stateful tracker. Each epoch it is handed that epoch's TOA samples
(whatever arrived: receivers may be missing) and the velocity commands the mobile
sensors executed over the previous epoch (known inputs for their prediction), and it
returns an Estimate of the target and of every mobile sensor. Its prior (last estimate,
velocity, prediction box) is its own state. The offline simulator and the fusion service
call it the same way.

A track can be handed over: `export_state()` after an epoch gives a `TrackState` (plain
msgpack-able values: fusion publishes it each epoch) and `resume(state)` on a fresh
estimator of the same setup goes on from it, as the original would have (exactly where the
estimator is deterministic, within its stated covariance where it is not). A restarted
fusion resumes its predecessor's track this way (services/fusion).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from ..model import (
    STATUS_DEGRADED,
    STATUS_OK,
    STATUS_PREDICTED,
    TARGET_ID,
    EpochData,
    Estimate,
    EstimateStatus,
)
from ..scenario import NoiseSpec, Scenario


def missing_receivers(data: EpochData, expected: Iterable[str] | None) -> list[str]:
    """Expected receivers with no sample in this epoch, sorted."""
    if expected is None:
        return []
    return sorted(set(expected) - data.receivers())


def epoch_status(target_predicted: bool, degraded: bool) -> EstimateStatus:
    """One status for the epoch: the target's fate first, then anything less than whole
    (missing receivers, a mobile only predicted, rejected samples, a fallback solve)."""
    if target_predicted:
        return STATUS_PREDICTED
    return STATUS_DEGRADED if degraded else STATUS_OK


REGION_MARGIN_FRACTION = 0.25  # default region: the anchors' box grown by this x its side
REGION_MARGIN_MIN_M = 2.0  # ... and by at least this much (m) on every side


def default_region(anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The anchors' bounding box grown on every side by max(REGION_MARGIN_MIN_M,
    REGION_MARGIN_FRACTION x its largest side): one margin for every axis, so a flat
    layout (anchors at one or two heights, a corridor) still leaves room across it."""
    a = np.asarray(anchors, dtype=float)
    lo, hi = a.min(axis=0), a.max(axis=0)
    margin = max(REGION_MARGIN_MIN_M, REGION_MARGIN_FRACTION * float(np.max(hi - lo)))
    return lo - margin, hi + margin


def scenario_region(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the target's plausible region: the scenario's `[region]`, else
    `default_region` of its active anchors."""
    if sc.region is not None:
        return (np.asarray(sc.region.lower, dtype=float).copy(),
                np.asarray(sc.region.upper, dtype=float).copy())
    return default_region(sc.anchors)


@dataclass(frozen=True)
class TrackerSetup:
    """What an estimator knows before the first epoch (never the truth, never a list of
    anchors: those come with their samples)."""

    dimension: int
    signal_speed: float  # c (m/s); TOAs are scaled by it so the solver sees metres
    epoch_interval: float  # dT (s)
    mobile_ids: tuple[str, ...]
    mobile_starts: dict[str, np.ndarray]  # known deployment positions of the mobiles
    settings: Any  # this estimator's own settings ([estimator.<table>] of the scenario)
    min_anchors: int = 4  # fewer anchor samples of an emitter: it is only predicted
    noise: NoiseSpec | None = None  # the scenario's measurement model (likelihood users)
    mobile_max_speeds: dict[str, float] = field(default_factory=dict)  # m/s, per mobile
    target: str = TARGET_ID
    # (lower, upper) corners of the target's plausible region (scenario_region); None when
    # built without a scenario
    region: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def from_scenario(cls, sc: Scenario, settings: Any = None,
                      estimator: str | None = None) -> TrackerSetup:
        """The setup of `sc`; `settings` given, or those of `estimator` (its table)."""
        if settings is None and estimator is not None:
            settings = sc.estimator_settings(estimator)
        ids = tuple(sc.mobile_ids)
        return cls(dimension=sc.dimension, signal_speed=sc.signal_speed,
                   epoch_interval=sc.epoch_interval, mobile_ids=ids,
                   mobile_starts={k: m.start.copy() for k, m in zip(ids, sc.mobiles, strict=True)},
                   settings=settings, min_anchors=sc.estimator.min_anchors, noise=sc.noise,
                   mobile_max_speeds={k: float(m.max_speed)
                                      for k, m in zip(ids, sc.mobiles, strict=True)},
                   region=scenario_region(sc))


Vec = list[float]
Mat = list[list[float]]


class TrackState(msgspec.Struct, kw_only=True):
    """One estimator's track after epoch `epoch`: what a successor needs to go on from it.

    The generic part (any estimator can start from it): the target's `position`,
    `velocity` and their joint covariance `covariance` ([y, v], 2m x 2m; None when the
    estimator states none), each mobile's position (`mobiles`) and covariance
    (`mobiles_cov`). `position` is None before the estimator has a target track. `extra`
    holds what only `estimator` itself reads (link averages, flagged links, the full
    state, its SDP's track...), as plain msgpack-able values (lists, dicts of str,
    numbers, strings, bools, None)."""

    epoch: int
    target: str = TARGET_ID
    estimator: str = ""
    position: Vec | None = None
    velocity: Vec | None = None
    covariance: Mat | None = None
    mobiles: dict[str, Vec] = msgspec.field(default_factory=dict)
    mobiles_cov: dict[str, Mat] = msgspec.field(default_factory=dict)
    extra: dict[str, Any] = msgspec.field(default_factory=dict)


def vec(x: Any) -> Vec:
    """An array as a list of Python floats (exact: float64 round-trips through msgpack)."""
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


def mat(x: Any) -> Mat:
    return [[float(v) for v in row] for row in np.atleast_2d(np.asarray(x, dtype=float))]


def array(x: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A state value back as a float array; ValueError if it is not finite or not `shape`
    (a resume refuses a state it cannot use rather than run on garbage)."""
    a = np.array(x, dtype=float)
    if shape is not None and a.shape != shape:
        raise ValueError(f"track state: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("track state: non-finite values")
    return a


class Estimator(ABC):
    """Base class: subclasses implement `step` and `reset`, and `export_state` /
    `resume` if their track can be handed over (see the module docstring)."""

    name: str = "?"

    def __init__(self, setup: TrackerSetup):
        self.setup = setup

    @abstractmethod
    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        """Estimate epoch `data.epoch`.

        controls: mobile id -> velocity commanded over the previous epoch (may be empty).
        expected: receivers that should have reported; those absent are listed in
            Estimate.missing and make a successful solve "degraded" instead of "ok".
        """

    @abstractmethod
    def reset(self, seed: int | None = None) -> None:
        """Forget all state (start of a new run). `seed` is the run's seed: a stochastic
        estimator derives its random numbers from it (and the epoch), so it stays paired
        across Monte Carlo runs and exact between the simulator and fusion."""

    def export_state(self) -> TrackState | None:
        """The track after the last `step` (None: this estimator cannot hand it over)."""
        return None

    def resume(self, state: TrackState) -> None:
        """Go on from `state` (exported by an estimator of the same setup) at the next
        `step`; raise ValueError for a state it cannot use (the caller starts cold). Call
        it on a freshly `reset` estimator."""
        raise NotImplementedError(f"{self.name} cannot resume a track")
