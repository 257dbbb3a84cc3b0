"""The offline multi-target closed loop, its scores and the JSON of `simulate`.

Each epoch j: the world's targets that emit and the mobiles (world.MultiWorld); every
receiver's TOAs with missed detections and false ones (measurement.MultiMeasurement); the
tracker (the bank, or the static-fusion baseline) turns them into tracks; the pursuit
policy assigns the mobiles to tracks and the per-track navigators command them; the
mobiles move. Run r uses seed + r for everything, so trackers and policies are compared on
the same draws.

`score_multi` scores a run: GOSPA (p = 2, alpha = 2, the scenario's cut-off) of the
confirmed tracks against the targets alive, each epoch; swaps and breaks of the GOSPA
assignment; cardinality error; hypotheses and association time per epoch; capture of all
targets and the tracks' covariance trace when there are pursuers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..model import EpochData, VelocityCommand
from ..scenario import Scenario
from .gospa import Continuity, gospa
from .measurement import MultiMeasurement
from .pursuit import CaptureLog, Pursuit, PursuitSettings
from .settings import BankSettings
from .tracks import MultiEstimate
from .world import MultiWorld


class MultiTracker(Protocol):
    def step(self, data: EpochData, controls: dict[str, np.ndarray] | None = None,
             expected: list[str] | None = None) -> MultiEstimate: ...


@dataclass
class MultiTrace:
    """Everything that happened in one multi-target run."""

    tracker: str
    seed: int
    dim: int = 2
    truth: list[dict[str, np.ndarray]] = field(default_factory=list)  # alive targets
    truth_mobiles: list[dict[str, np.ndarray]] = field(default_factory=list)
    estimates: list[MultiEstimate] = field(default_factory=list)
    commands: list[dict[str, VelocityCommand]] = field(default_factory=list)
    assignments: list[dict[str, int]] = field(default_factory=list)
    origins: list[list[str]] = field(default_factory=list)


def make_tracker(sc: Scenario, tracker: str, seed: int,
                 settings: BankSettings | None = None) -> MultiTracker:
    """"bank" (the tracker bank; its associator from the settings) or "static"."""
    if tracker == "static":
        from .static import StaticFusionTracker

        return StaticFusionTracker(sc, seed)
    from .bank import TrackerBank

    return TrackerBank(sc, settings, seed)


def simulate_multi(sc: Scenario, tracker: str = "bank", seed: int | None = None,
                   settings: BankSettings | None = None, pursuit: str = "assign",
                   pursuit_settings: PursuitSettings | None = None,
                   epochs: int | None = None, keep_origins: bool = False) -> MultiTrace:
    """One closed-loop run (module docstring)."""
    seed = sc.seed if seed is None else seed
    epochs = sc.epochs if epochs is None else epochs
    world = MultiWorld(sc)
    meas = MultiMeasurement.from_scenario(sc, world.tagged(), seed)
    model = meas.base
    trk = make_tracker(sc, tracker, seed, settings)
    pol = Pursuit(sc, pursuit, pursuit_settings) if sc.mobiles else None
    anchors = sc.anchor_positions()
    expected = sorted(set(anchors) | set(sc.mobile_ids))
    trace = MultiTrace(tracker=tracker, seed=seed, dim=sc.dimension)
    controls: dict[str, np.ndarray] = {}
    for j in range(epochs):
        t = world.epoch_time(j)
        emitters = world.emitters(j)
        emitting = world.emitting(j)
        t_emit = {e: model.emission_time(j, e, t) for e in emitters}
        ep = meas.epoch(j, t, anchors, emitters, t_emit, emitting)
        est = trk.step(ep.data, controls, expected)
        cmds, assignment = pol.commands(est) if pol is not None else ({}, {})
        controls = {**controls, **{k: c.velocity for k, c in cmds.items()}}
        trace.truth.append({k: s[0] for k, s in world.target_states(j).items()})
        trace.truth_mobiles.append({k: v.position.copy() for k, v in world.vehicles.items()})
        trace.estimates.append(est)
        trace.commands.append(cmds)
        trace.assignments.append(assignment)
        if keep_origins:
            trace.origins.append(ep.origins)
        world.advance_mobiles(controls)
    return trace


# --------------------------------------------------------------------------- scores


@dataclass
class MultiScore:
    gospa: np.ndarray  # (E,)
    localisation: np.ndarray  # (E,) sum of d^2 over assigned pairs
    missed: np.ndarray  # (E,) truths unassigned
    false: np.ndarray  # (E,) tracks unassigned
    cardinality_error: np.ndarray  # (E,) |#tracks - #targets|
    pairs: np.ndarray  # (E,) assigned pairs (d < c)
    swaps: int
    breaks: int
    hypotheses: np.ndarray  # (E,)
    association_s: np.ndarray  # (E,) wall: association and birth
    association_cpu_s: np.ndarray  # (E,) thread CPU time of the same
    total_s: np.ndarray  # (E,)
    capture_all: int | None
    cov_trace: np.ndarray  # (E,) mean trace of the confirmed tracks' position covariance


def score_multi(trace: MultiTrace, cutoff: float, capture_radius: float) -> MultiScore:
    E = len(trace.estimates)
    g, loc, mis, fal, card, npair = (np.zeros(E) for _ in range(6))
    tr_cov = np.full(E, np.nan)
    cont = Continuity()
    cap = CaptureLog(capture_radius)
    for j, (est, truth) in enumerate(zip(trace.estimates, trace.truth, strict=True)):
        ids = list(truth)
        Y = np.array([truth[k] for k in ids]).reshape(len(ids), trace.dim)
        conf = est.confirmed
        X = np.array([t.estimate.position for t in conf]).reshape(len(conf), trace.dim)
        r = gospa(X, Y, cutoff)
        g[j], loc[j] = r.distance, r.localisation
        mis[j] = len(Y) - len(r.pairs)
        fal[j] = len(X) - len(r.pairs)
        card[j] = abs(len(X) - len(Y))
        npair[j] = len(r.pairs)
        pairs = {ids[ti]: conf[ei].track for ei, ti in r.pairs}
        cont.add({k: pairs.get(k) for k in ids})
        covs = [np.trace(t.estimate.position_cov) for t in conf
                if t.estimate.position_cov is not None]
        if covs:
            tr_cov[j] = float(np.mean(covs))
        if trace.truth_mobiles:
            cap.add(j, truth, trace.truth_mobiles[j])
    all_ids = sorted({k for t in trace.truth for k in t})
    return MultiScore(g, loc, mis, fal, card, npair, cont.swaps, cont.breaks,
                      np.array([e.hypotheses for e in trace.estimates], float),
                      np.array([e.timings.get("association", 0.0) + e.timings.get("birth", 0.0)
                                for e in trace.estimates]),
                      np.array([e.timings.get("association_cpu", 0.0)
                                + e.timings.get("birth_cpu", 0.0) for e in trace.estimates]),
                      np.array([e.timings.get("total", 0.0) for e in trace.estimates]),
                      cap.all_captured(all_ids) if trace.truth_mobiles and
                      trace.truth_mobiles[0] else None, tr_cov)


def _pct(x: np.ndarray, q: float) -> float | None:
    x = np.asarray(x, float)
    return None if x.size == 0 else float(np.percentile(x, q))


def summarize_multi(scores: list[MultiScore], epochs: int) -> dict:
    """simulate's JSON block of a multi-target study (over runs and epochs)."""
    g = np.stack([s.gospa for s in scores])
    caps = [s.capture_all for s in scores]
    out = {
        "runs": len(scores),
        "gospa_mean_m": float(g.mean()),
        "gospa_by_epoch_m": g.mean(axis=0).tolist(),
        "gospa_run_means_m": g.mean(axis=1).tolist(),
        "localisation_rmse_m": _loc_rmse(scores),
        "missed_per_epoch": float(np.mean([s.missed.mean() for s in scores])),
        "false_per_epoch": float(np.mean([s.false.mean() for s in scores])),
        "cardinality_error_mean": float(np.mean([s.cardinality_error.mean()
                                                 for s in scores])),
        "swaps_total": int(sum(s.swaps for s in scores)),
        "breaks_total": int(sum(s.breaks for s in scores)),
        "runs_without_swap": float(np.mean([s.swaps == 0 for s in scores])),
        "hypotheses_per_epoch": float(np.mean([s.hypotheses.mean() for s in scores])),
        "association_ms_p50": _ms(scores, "association_s", 50),
        "association_ms_p95": _ms(scores, "association_s", 95),
        "association_cpu_ms_p50": _ms(scores, "association_cpu_s", 50),
        "association_cpu_ms_p95": _ms(scores, "association_cpu_s", 95),
        "epoch_ms_p50": _ms(scores, "total_s", 50),
        "capture_all_epoch_mean": None if any(c is None for c in caps) or not caps else
        float(np.mean([float(c) for c in caps if c is not None])),
        "capture_all_rate": float(np.mean([float(c is not None) for c in caps]))
        if caps else 0.0,
        "capture_all_epochs": [c for c in caps],
        "cov_trace_mean_m2": _nanmean([s.cov_trace for s in scores]),
    }
    out["capture_all_epoch_censored_mean"] = float(np.mean(
        [epochs if c is None else c for c in caps])) if caps else None
    return out


def _loc_rmse(scores: list[MultiScore]) -> float | None:
    """RMS distance of the GOSPA-assigned pairs (d < c) over every run and epoch."""
    sq = sum(float(np.sum(s.localisation)) for s in scores)
    k = sum(float(np.sum(s.pairs)) for s in scores)
    return math.sqrt(sq / k) if k else None


def _ms(scores: list[MultiScore], attr: str, q: float) -> float | None:
    x = np.concatenate([getattr(s, attr) for s in scores])
    v = _pct(x, q)
    return None if v is None else 1e3 * v


def _nanmean(xs: list[np.ndarray]) -> float | None:
    x = np.concatenate(xs)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def monte_carlo_multi(sc: Scenario, runs: int, seed: int, tracker: str = "bank",
                      settings: BankSettings | None = None, pursuit: str = "assign",
                      progress: Callable[[int], None] | None = None) -> list[MultiTrace]:
    out = []
    for r in range(runs):
        out.append(simulate_multi(sc, tracker, seed + r, settings, pursuit))
        if progress:
            progress(1)
    return out
