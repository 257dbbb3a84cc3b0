"""The Kalman baseline's process-noise search ("auto"): a grid search on tuning seeds
disjoint from the evaluation seeds, run open loop over the target, cached in-process and
in a file in the user's cache directory so a fresh process pays a read, not the search."""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..model import TARGET_ID, ToaSample, anchor_id
from .cv_filter import ConstantVelocityKF, _absorb
from .tdoa_fix import TdoaFix, fix_from_samples

if TYPE_CHECKING:
    from ..scenario import Scenario

Progress = Callable[[int, int, float, float], None]  # (i, n, q, rmse) after each grid value

# Log-spaced grid of target process-noise PSDs (m^2/s^3) searched by tune_process_noise:
# 13 values, 1e-4 .. 10 (ratio 10^(5/12) ~ 2.6 between neighbours).
DEFAULT_Q_GRID: tuple[float, ...] = tuple(float(q) for q in np.logspace(-4.0, 1.0, 13))
DEFAULT_TUNING_SEEDS: tuple[int, ...] = tuple(range(1000, 1010))


@dataclass(frozen=True)
class TuningRow:
    q: float
    rmse: float  # target position RMSE (m) over all epochs and tuning seeds


def _hashable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return tuple(np.asarray(value, dtype=float).ravel().tolist()) + (value.shape,)
    if isinstance(value, list | tuple):
        return tuple(_hashable(v) for v in value)
    return value


def _scenario_key(sc: Scenario) -> tuple:
    """The fields the open-loop target tuning depends on."""
    target = (sc.target.kind,) + tuple((f, _hashable(getattr(sc.target, f)))
                                        for f in sc.target.__struct_fields__)
    return (sc.dimension, float(sc.signal_speed), float(sc.epoch_interval), int(sc.epochs),
            _hashable(sc.anchors), target, sc.noise, int(sc.estimator.min_anchors))


class _Keyed:
    """Carries a scenario into an lru_cache'd function, hashed by its relevant fields."""

    def __init__(self, sc: Scenario, seeds: tuple[int, ...], grid: tuple[float, ...],
                 progress: Progress | None = None) -> None:
        self.sc = sc
        self.key = (_scenario_key(sc), seeds, grid)
        self.progress = progress  # not part of the key: only used on a cache miss

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Keyed) and self.key == other.key


def target_fixes(sc: Scenario, seed: int, range_scale: float = 1.0
                 ) -> tuple[np.ndarray, list[TdoaFix]]:
    """Open-loop target data of one seed: true positions (epochs, m) and the TDOA fixes.

    Samples are drawn exactly as the simulator draws the target's anchor TOAs
    (`MeasurementModel.from_scenario(sc, seed)`, emitter "target/0"). With all anchors
    present (N >= m + 2) the fixes are identical to the tracker's; only the fallback start
    of Gauss-Newton when the closed form is unavailable differs (previous fix here, the
    filter's prediction in the tracker).
    """
    from ..measurement import MeasurementModel
    from ..trajectories import Trajectory

    model = MeasurementModel.from_scenario(sc, seed=seed)
    traj = Trajectory(sc.target)
    anchors = sc.anchors
    ids = [anchor_id(i) for i in range(len(anchors))]
    truth, fixes = [], []
    prev = None
    for j in range(sc.epochs):
        t = j * sc.epoch_interval
        pos, _ = traj.state(t)
        t0 = model.emission_time(j, TARGET_ID, t)
        samples = [ToaSample(ids[i], TARGET_ID, model.toa(j, ids[i], TARGET_ID, anchors[i],
                                                          pos, t0), anchors[i])
                   for i in range(len(anchors))]
        fix, _ = fix_from_samples(samples, sc.signal_speed, range_scale=range_scale, init=prev)
        if fix.ok:
            prev = fix.position
        truth.append(pos)
        fixes.append(fix)
    return np.asarray(truth), fixes


def filter_fixes(fixes: Sequence[TdoaFix], dim: int, dt: float, q: float,
                 initial_velocity_std: float = 10.0) -> np.ndarray:
    """Run the target CV filter over a sequence of fixes (same math as KalmanTracker)."""
    f = ConstantVelocityKF(dim, q)
    out = np.full((len(fixes), dim), np.nan)
    for j, fix in enumerate(fixes):
        if f.initialised and j > 0:
            f.predict(dt)
        if fix.ok:
            _absorb(f, fix, initial_velocity_std**2)
        if f.initialised:
            out[j] = f.x[:dim]
    return out


# bump when the search or what it depends on changes: older cache files are then ignored
TUNING_CACHE_VERSION = 1
ENV_CACHE = "TOATRACK_CACHE"  # "0": no cache file read or written (benchmarks, tests)
_log = logging.getLogger("toatrack.kalman")


def tuning_cache_path(keyed: _Keyed) -> Path | None:
    """Where the search's result for this key is kept across processes: a file in the
    user's cache directory ($XDG_CACHE_HOME or ~/.cache, toatrack/kalman-q/), named by a
    digest of the key (the scenario's relevant fields, seeds, grid, cache version)."""
    if os.environ.get(ENV_CACHE) == "0":
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    digest = hashlib.sha256(repr((TUNING_CACHE_VERSION, keyed.key)).encode()).hexdigest()
    return Path(base) / "toatrack" / "kalman-q" / f"{digest[:32]}.json"


@functools.lru_cache(maxsize=64)
def _tune_cached(keyed: _Keyed) -> tuple[float, tuple[TuningRow, ...]]:
    """The search, cached in-process and in a file (tuning_cache_path): a fresh fusion
    or simulate process on a scenario searched before pays a file read, not ~3 CPU s.
    An unreadable or malformed file is ignored (searched again and rewritten); a cache
    that cannot be written is logged once and the result used as is."""
    path = tuning_cache_path(keyed)
    if path is not None:
        try:
            d = json.loads(path.read_text())
            rows = tuple(TuningRow(float(q), float(r)) for q, r in d["rows"])
            return float(d["q"]), rows
        except (OSError, ValueError, KeyError, TypeError):
            pass
    q, rows = _tune(keyed.sc, keyed.key[1], keyed.key[2], keyed.progress)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"q": q, "rows": [[r.q, r.rmse] for r in rows]}))
            tmp.replace(path)
        except OSError as exc:
            _log.warning("kalman tuning cache not written (%s): %s", path, exc)
    return q, rows


def _tune(sc: Scenario, seeds: tuple[int, ...], grid: tuple[float, ...],
          progress: Callable[[int, int, float, float], None] | None
          ) -> tuple[float, tuple[TuningRow, ...]]:
    runs = [target_fixes(sc, s) for s in seeds]
    rows = []
    for i, q in enumerate(grid):
        se, count = 0.0, 0
        for truth, fixes in runs:
            est = filter_fixes(fixes, sc.dimension, sc.epoch_interval, q)
            err = np.sum((est - truth) ** 2, axis=1)
            # An epoch without any state yet (no fix so far) is not scored.
            ok = np.isfinite(err)
            se += float(err[ok].sum())
            count += int(ok.sum())
        rmse = math.sqrt(se / count) if count else math.inf
        rows.append(TuningRow(float(q), rmse))
        if progress is not None:
            progress(i + 1, len(grid), float(q), rmse)
    best = min(rows, key=lambda row: row.rmse)
    return best.q, tuple(rows)


def tune_process_noise(scenario: Scenario, seeds: Iterable[int] = DEFAULT_TUNING_SEEDS,
                       grid: Iterable[float] | None = None,
                       progress: Callable[[int, int, float, float], None] | None = None
                       ) -> tuple[float, list[TuningRow]]:
    """Grid-search the target process noise PSD q of the Kalman baseline.

    For each q in `grid` (default DEFAULT_Q_GRID: 13 log-spaced values 1e-4 .. 10 m^2/s^3)
    the target filter runs over the scenario's true target trajectory with anchor TOAs drawn
    by `MeasurementModel.from_scenario(scenario, seed=s)` for every tuning seed s (default
    1000..1009, disjoint from the evaluation seeds 0..N). The criterion is the target RMSE
    sqrt(mean over seeds and epochs of |y_hat - y|^2). The Kalman target estimate does not
    depend on the mobile sensors, so this runs open loop over the target only; the TDOA fixes
    do not depend on q and are computed once per seed.

    Returns (q_best, table) with table a list of TuningRow(q, rmse) in grid order. Results
    are cached in-process (keyed by the scenario's relevant fields, the seeds and the grid);
    `progress(i, n, q, rmse)` is called after each grid value when the search actually runs
    (not on a cache hit).
    """
    seeds_t = tuple(int(s) for s in seeds)
    grid_t = DEFAULT_Q_GRID if grid is None else tuple(float(q) for q in grid)
    if not grid_t or not seeds_t:
        raise ValueError("tune_process_noise: empty grid or seed list")
    q_best, rows = _tune_cached(_Keyed(scenario, seeds_t, grid_t, progress))
    return q_best, list(rows)


def resolve_process_noise(scenario: Scenario) -> float:
    """The target process noise PSD of the Kalman baseline for `scenario`: the scenario's
    `estimator.kalman.process_noise` if it is a number, else the tuned value (cached)."""
    q = scenario.estimator.kalman.process_noise
    if q != "auto":
        return float(q)
    return tune_process_noise(scenario)[0]


def _resolve(scenario: Scenario) -> dict:
    """Scenario hook: an "auto" process noise is searched once, before a study."""
    if scenario.estimator.kalman.process_noise != "auto":
        return {}
    return {"process_noise": resolve_process_noise(scenario)}
