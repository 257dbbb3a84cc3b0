"""The offline closed-loop simulator: world, measurements, estimator, navigator in one process.

Each epoch j:
  1. the world gives the true target y_j and mobiles z_j (world.py);
  2. every anchor hears every emitter and each mobile hears the target (measurement.py);
  3. the estimator turns the samples (and last epoch's commands) into an Estimate;
  4. the navigator turns the Estimate into one velocity command per mobile;
  5. the mobiles move under those commands to z_{j+1}.

The estimator and navigator are the very objects the fusion and navigator services run.
Monte Carlo run r uses seed `seed + r` for every estimator: the noise is a pure function
of (seed, epoch, receiver, emitter), so estimators are compared on identical draws.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from . import metrics
from .estimators import Estimator, for_scenario, get, resolved
from .measurement import MeasurementModel
from .model import TARGET_ID, EpochData, Estimate, VelocityCommand
from .navigation import navigator_for_scenario
from .scenario import Scenario
from .world import World

if TYPE_CHECKING:
    from .recording import RunRecording


@dataclass
class RunTrace:
    """Everything that happened in one closed-loop run."""

    estimator: str
    seed: int
    truth_target: np.ndarray  # (E, m)
    truth_mobiles: dict[str, np.ndarray]  # id -> (E, m)
    estimates: list[Estimate] = field(default_factory=list)
    commands: list[dict[str, VelocityCommand]] = field(default_factory=list)

    @property
    def est_target(self) -> np.ndarray:
        return np.array([e.position for e in self.estimates])

    def est_mobile(self, k: str) -> np.ndarray:
        return np.array([e.mobiles[k] for e in self.estimates])

    @property
    def target_sq_err(self) -> np.ndarray:
        return metrics.squared_errors(self.est_target, self.truth_target)

    @property
    def mobile_sq_err(self) -> np.ndarray:
        """(E, M) squared error of each mobile's estimate."""
        if not self.truth_mobiles:
            return np.zeros((len(self.estimates), 0))
        return np.stack([metrics.squared_errors(self.est_mobile(k), z)
                         for k, z in self.truth_mobiles.items()], axis=1)

    @property
    def ranges(self) -> np.ndarray:
        """(E, M) true target-to-mobile range."""
        if not self.truth_mobiles:
            return np.zeros((len(self.estimates), 0))
        return np.stack([np.linalg.norm(z - self.truth_target, axis=1)
                         for z in self.truth_mobiles.values()], axis=1)

    @property
    def solve_s(self) -> np.ndarray:
        return np.array([e.solve_s for e in self.estimates])

    @property
    def solver_s(self) -> np.ndarray:
        return np.array([e.solver_s for e in self.estimates])

    @property
    def statuses(self) -> list[str]:
        return [e.status for e in self.estimates]


def simulate_run(sc: Scenario, estimator_name: str, seed: int | None = None,
                 estimator: Estimator | None = None, recording: RunRecording | None = None,
                 epochs: int | None = None,
                 observe: Callable[[EpochData, Estimate], None] | None = None,
                 range_offsets: dict[str, float] | None = None) -> RunTrace:
    """One closed-loop run. `recording` (a recording.RunRecording) logs it to Rerun;
    `observe(data, estimate)` is called every epoch (studies that need the samples);
    `range_offsets` (receiver -> metres) is a fault (MeasurementModel.range_offsets)."""
    seed = sc.seed if seed is None else seed
    epochs = sc.epochs if epochs is None else epochs
    world = World(sc)
    model = MeasurementModel.from_scenario(sc, seed=seed)
    if range_offsets:
        model = dataclasses.replace(model, range_offsets=dict(range_offsets))
    est = estimator if estimator is not None else for_scenario(sc, estimator_name)
    est.reset(seed)
    nav = navigator_for_scenario(sc)  # navigation.law: cubic or intercept
    anchors = sc.anchor_positions()
    expected = set(anchors) | set(sc.mobile_ids)
    dim = sc.dimension
    trace = RunTrace(estimator=estimator_name, seed=seed,
                     truth_target=np.zeros((epochs, dim)),
                     truth_mobiles={k: np.zeros((epochs, dim)) for k in sc.mobile_ids})
    if recording is not None:
        recording.log_anchors(anchors)
    controls: dict[str, np.ndarray] = {}
    for j in range(epochs):
        t = world.epoch_time(j)
        y, vy = world.target_state(j)
        emitters = world.emitters(j)
        t_emit = {e: model.emission_time(j, e, t) for e in emitters}
        data = model.epoch_data(j, t, anchors, emitters, t_emit, TARGET_ID)
        estimate = est.step(data, controls, expected)
        if observe is not None:
            observe(data, estimate)
        cmds = nav.commands(estimate)
        # a mobile without a new command holds its last one (as the mobile service does)
        controls = {**controls, **{k: c.velocity for k, c in cmds.items()}}

        trace.truth_target[j] = y
        for k in sc.mobile_ids:
            trace.truth_mobiles[k][j] = emitters[k]
        trace.estimates.append(estimate)
        trace.commands.append(cmds)
        if recording is not None:
            _record_epoch(recording, j, emitters, y, vy, world, data, estimate, cmds)
        world.advance_mobiles(controls)
    return trace


def _record_epoch(rec: RunRecording, j: int, emitters: dict[str, np.ndarray], y: np.ndarray,
                  vy: np.ndarray, world: World, data: EpochData, estimate: Estimate,
                  cmds: dict[str, VelocityCommand]) -> None:
    """Log one epoch of the offline run with the recorder service's entity layout."""
    rec.log_truth(j, TARGET_ID, y, vy)
    for k, z in emitters.items():
        if k != TARGET_ID:
            rec.log_truth(j, k, z, world.vehicles[k].velocity)
    for s in data.samples:
        rec.log_toa(j, s.receiver, s.emitter, s.toa)
    rec.log_estimate(j, estimate, truth_target=y,
                     truth_mobiles={k: z for k, z in emitters.items() if k != TARGET_ID})
    for c in cmds.values():
        rec.log_command(j, c)


# --------------------------------------------------------------------------- Monte Carlo


def resolve_study(sc: Scenario, estimators: Sequence[str]) -> Scenario:
    """The scenario with every listed estimator's scenario hook applied once (e.g. the
    Kalman process noise searched if "auto"), so worker processes agree."""
    return resolved(sc, list(estimators))


resolve_kalman = resolve_study  # the first release's name


_WORKER_ESTIMATORS: dict = {}


def _run_task(sc: Scenario, name: str, seed: int) -> RunTrace:
    """Worker entry: one run, reusing the compiled estimator of this process."""
    key = (json.dumps(sc.raw, sort_keys=True, default=str), name)
    est = _WORKER_ESTIMATORS.get(key)
    if est is None:
        if len(_WORKER_ESTIMATORS) > 16:
            _WORKER_ESTIMATORS.clear()
        est = _WORKER_ESTIMATORS[key] = for_scenario(sc, name)
    return simulate_run(sc, name, seed=seed, estimator=est)


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))


def monte_carlo(sc: Scenario, estimators: Sequence[str], runs: int, seed: int,
                workers: int | None = None,
                progress: Callable[[int], None] | None = None) -> dict[str, list[RunTrace]]:
    """`runs` closed-loop runs per estimator, seeds seed .. seed+runs-1 (paired)."""
    sc = resolve_study(sc, estimators)
    tasks = [(name, seed + r) for r in range(runs) for name in estimators]
    out: dict[str, list[RunTrace | None]] = {n: [None] * runs for n in estimators}
    workers = default_workers() if workers is None else workers
    if workers <= 1 or len(tasks) == 1:
        for name, s in tasks:
            out[name][s - seed] = _run_task(sc, name, s)
            if progress:
                progress(1)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(_run_task, sc, name, s): (name, s) for name, s in tasks}
            for fut in as_completed(futures):
                name, s = futures[fut]
                out[name][s - seed] = fut.result()
                if progress:
                    progress(1)
    return out  # type: ignore[return-value]


def summarize(traces: list[RunTrace], capture_radius: float,
              keep_distance: float | None = None) -> dict:
    """design.md §6 metrics over runs and epochs, plus per-epoch curves (scoring.py: the
    same scorer as summary.json's).

    keep_distance: in keep-distance mode, the range to hold; adds `range_rms_error_m`, the
    RMS of (true range - distance) over the second half of every run and every mobile.
    `per_run` lists each run's seed, RMSE, NEES mean, 2-sigma coverage and capture epoch.
    """
    from .scoring import score_trace, summarize_runs

    return summarize_runs([score_trace(t) for t in traces], capture_radius, keep_distance,
                          seeds=[t.seed for t in traces])


def uses_phi(name: str) -> bool:
    """The estimator uses the mobiles' TOAs of the target (its PCRB adds them)."""
    return get(name).uses_phi


def pcrb_curve(sc: Scenario, traces: list[RunTrace] | None = None) -> np.ndarray | None:
    """Per-epoch PCRB of the target position (pcrb.py), NaN-free or None.

    Without traces: the anchors' TOAs only. With traces (of an estimator that uses phi):
    each run's true mobile paths are added as known receivers, and the per-run bounds
    are RMS-averaged over the runs. Taking the mobiles as known makes it optimistic, so
    still a lower bound for an estimator that must estimate them too.
    """
    from .pcrb import pcrb_rmse

    if traces is None or not traces[0].truth_mobiles:
        curve = np.asarray(pcrb_rmse(sc), dtype=float)
    else:
        sq = []
        for t in traces:
            paths = np.stack([t.truth_mobiles[k] for k in sc.mobile_ids])
            sq.append(np.asarray(pcrb_rmse(sc, mobile_paths=paths), dtype=float) ** 2)
        curve = np.sqrt(np.mean(sq, axis=0))
    if not np.all(np.isfinite(curve)):
        return None
    return curve
