"""The TDOA + Kalman baseline (estimators/kalman.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import scenario_3d

from toatrack.estimators.base import TrackerSetup
from toatrack.estimators.kalman import (
    DEFAULT_Q_GRID,
    KalmanTracker,
    cv_model,
    filter_fixes,
    fix_from_samples,
    resolve_process_noise,
    target_fixes,
    tune_process_noise,
)
from toatrack.measurement import MeasurementModel
from toatrack.model import STATUS_DEGRADED, STATUS_OK, STATUS_PREDICTED, TARGET_ID, EpochData
from toatrack.scenario import load_scenario
from toatrack.trajectories import Trajectory

NOISE_FREE = ["noise.multipath_db=200", "noise.sensing_db=200"]




def epoch(sc, model, j, mobile_pos):
    """One epoch's samples (target on its trajectory, mobiles at `mobile_pos`)."""
    t = j * sc.epoch_interval
    y, _ = Trajectory(sc.target).state(t)
    emitters = {TARGET_ID: y, **mobile_pos}
    t_emit = {e: model.emission_time(j, e, t) for e in emitters}
    data = model.epoch_data(j, t, sc.anchor_positions(), emitters, t_emit, TARGET_ID)
    return data, y


@pytest.mark.parametrize("dim", [2, 3])
def test_noise_free_fix_is_exact(dim):
    sc = load_scenario("example1", NOISE_FREE) if dim == 2 else scenario_3d(NOISE_FREE)
    model = MeasurementModel.from_scenario(sc, seed=3)
    tracker = KalmanTracker(TrackerSetup.from_scenario(sc, estimator="kalman"), process_noise=0.01)
    start = sc.mobiles[0].start.copy()
    u = np.zeros(dim)
    u[0], u[1] = 0.3, 0.2
    for j in range(12):
        zpos = start + j * sc.epoch_interval * u
        data, y = epoch(sc, model, j, {"mobile/0": zpos})
        fix, used = fix_from_samples(data.from_emitter(TARGET_ID), sc.signal_speed)
        assert fix.ok and used == len(sc.anchors)
        assert np.linalg.norm(fix.position - y) < 1e-6
        est = tracker.step(data, {"mobile/0": u} if j else {})
        assert est.status == STATUS_OK and est.estimator == "kalman"
        assert np.linalg.norm(est.position - y) < 1e-6
        assert np.linalg.norm(est.mobiles["mobile/0"] - zpos) < 1e-6
        assert est.n_toa == 2 * len(sc.anchors) and est.iterations >= 1


def test_filter_beats_raw_fix_on_straight_line():
    # Constant-velocity target (sinusoid of zero amplitude), nearly Gaussian range noise.
    sc = load_scenario("example1", ["target.amplitude=0.0", "noise.multipath_db=40",
                                    "noise.sensing_db=0", "epochs=40"])
    setup = TrackerSetup.from_scenario(sc, estimator="kalman")
    fix_se, kf_se = [], []
    for seed in range(20):
        model = MeasurementModel.from_scenario(sc, seed=seed)
        tracker = KalmanTracker(setup, process_noise=1e-4)
        for j in range(sc.epochs):
            data, y = epoch(sc, model, j, {"mobile/0": sc.mobiles[0].start})
            fix, _ = fix_from_samples(data.from_emitter(TARGET_ID), sc.signal_speed)
            est = tracker.step(data, {})
            fix_se.append(np.sum((fix.position - y) ** 2))
            kf_se.append(np.sum((est.position - y) ** 2))
    fix_rmse, kf_rmse = np.sqrt(np.mean(fix_se)), np.sqrt(np.mean(kf_se))
    assert kf_rmse < 0.75 * fix_rmse  # measured 0.39 vs 0.63 m, (kf_rmse, fix_rmse)


def test_tracker_matches_tuning_path():
    """The open-loop tuning helpers reproduce the tracker's target estimates exactly."""
    sc = load_scenario("example1", ["epochs=30"])
    q = 0.02
    truth, fixes = target_fixes(sc, seed=5)
    ref = filter_fixes(fixes, sc.dimension, sc.epoch_interval, q)
    model = MeasurementModel.from_scenario(sc, seed=5)
    tracker = KalmanTracker(TrackerSetup.from_scenario(sc, estimator="kalman"), process_noise=q)
    for j in range(sc.epochs):
        data, y = epoch(sc, model, j, {"mobile/0": sc.mobiles[0].start})
        assert np.allclose(y, truth[j])
        est = tracker.step(data, {})
        assert np.allclose(est.position, ref[j], atol=1e-12)


def test_missing_anchors_degraded_and_too_few_predicted():
    sc = load_scenario("example1")
    setup = TrackerSetup.from_scenario(sc, estimator="kalman")
    model = MeasurementModel.from_scenario(sc, seed=1)
    tracker = KalmanTracker(setup, process_noise=0.01)
    expected = sc.anchor_ids + sc.mobile_ids
    mob = {"mobile/0": sc.mobiles[0].start}
    for j in range(3):
        data, _ = epoch(sc, model, j, mob)
        assert tracker.step(data, {}, expected).status == STATUS_OK

    # Two anchors silent: solved, degraded, missing listed.
    data, _ = epoch(sc, model, 3, mob)
    gone = {"anchor/2", "anchor/7"}
    data.samples = [s for s in data.samples if s.receiver not in gone]
    est = tracker.step(data, {}, expected)
    assert est.status == STATUS_DEGRADED
    assert est.missing == sorted(gone)
    assert est.n_toa == 2 * (len(sc.anchors) - 2)

    # Only 3 anchors hear the target (< min_anchors = 4): prediction only, no exception.
    before_x, before_p = tracker._target.x.copy(), tracker._target.P.copy()
    data, _ = epoch(sc, model, 4, mob)
    keep = {"anchor/0", "anchor/1", "anchor/2"}
    data.samples = [s for s in data.samples
                    if s.emitter != TARGET_ID or s.receiver in keep]
    est = tracker.step(data, {}, expected)
    assert est.status == STATUS_PREDICTED
    assert "min_anchors" in est.detail
    g, qm = cv_model(2, sc.epoch_interval, 0.01)
    assert np.allclose(est.position, (g @ before_x)[:2])
    assert np.allclose(tracker._target.P, g @ before_p @ g.T + qm)

    # The mobile's signal lost entirely: its estimate follows the command, epoch degraded.
    u = np.array([0.5, -0.25])
    before = est.mobiles["mobile/0"].copy()
    data, _ = epoch(sc, model, 5, mob)
    data.samples = [s for s in data.samples if s.emitter != "mobile/0"]
    est = tracker.step(data, {"mobile/0": u}, expected)
    assert est.status == STATUS_DEGRADED and "mobile/0" in est.detail
    assert np.allclose(est.mobiles["mobile/0"], before + sc.epoch_interval * u)


def test_no_data_before_first_fix():
    sc = load_scenario("example1")
    tracker = KalmanTracker(TrackerSetup.from_scenario(sc, estimator="kalman"), process_noise=0.01)
    est = tracker.step(EpochData(epoch=0, time=0.0, samples=[]), {}, sc.anchor_ids)
    assert est.status == STATUS_PREDICTED and np.all(np.isnan(est.position))
    assert np.allclose(est.mobiles["mobile/0"], sc.mobiles[0].start)
    assert len(est.missing) == len(sc.anchors)
    # It recovers at the first usable epoch.
    data, y = epoch(sc, MeasurementModel.from_scenario(sc, seed=2), 1,
                    {"mobile/0": sc.mobiles[0].start})
    est = tracker.step(data, {})
    assert est.status == STATUS_OK and np.linalg.norm(est.position - y) < 5.0


def test_auto_process_noise_needs_a_value():
    sc = load_scenario("example1")  # kalman_process_noise = "auto"
    with pytest.raises(ValueError, match="resolve_process_noise"):
        KalmanTracker(TrackerSetup.from_scenario(sc, estimator="kalman"))
    fixed = load_scenario("example1", ["estimator.kalman.process_noise=0.05"])
    setup = TrackerSetup.from_scenario(fixed, estimator="kalman")
    assert KalmanTracker(setup).process_noise == 0.05
    assert resolve_process_noise(fixed) == 0.05


def test_tuned_q_is_interior_for_example1():
    sc = load_scenario("example1")
    q, table = tune_process_noise(sc)
    qs = [row.q for row in table]
    assert qs == list(DEFAULT_Q_GRID) and len(qs) == 13
    assert qs[0] < q < qs[-1]
    best = min(table, key=lambda r: r.rmse)
    assert best.q == q and np.isfinite(best.rmse)
    # Cached: a second search for the same scenario does not run (its progress callback,
    # called only when the search runs, stays silent) and resolve_process_noise agrees.
    calls = []
    assert tune_process_noise(sc, progress=lambda *a: calls.append(a))[0] == q
    assert calls == [] and resolve_process_noise(sc) == q
    # a scenario that differs where the search depends on it is searched anew
    other = load_scenario("example1", ["epochs=30"])
    tune_process_noise(other, grid=(0.01, 0.1), progress=lambda *a: calls.append(a))
    assert len(calls) == 2


def test_tuning_is_cached_in_a_file_across_processes(tmp_path, monkeypatch):
    """A fresh process (here: the in-process cache cleared) reads the search's result from
    the user's cache directory instead of searching; a malformed file is searched anew and
    rewritten; TOATRACK_CACHE=0 neither reads nor writes."""
    from toatrack.estimators import kalman

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    sc = load_scenario("example1", ["epochs=20"])
    grid = (0.01, 0.1)
    calls: list = []

    def search():
        kalman._tune_cached.cache_clear()
        return tune_process_noise(sc, grid=grid, progress=lambda *a: calls.append(a))

    q, rows = search()
    files = list((tmp_path / "toatrack" / "kalman-q").glob("*.json"))
    assert len(calls) == 2 and len(files) == 1
    assert search() == (q, rows) and len(calls) == 2  # from the file: no search
    files[0].write_text("{not json")
    assert search() == (q, rows) and len(calls) == 4  # searched again ...
    assert search() == (q, rows) and len(calls) == 4  # ... and the file rewritten
    monkeypatch.setenv("TOATRACK_CACHE", "0")
    files[0].unlink()
    search()
    assert len(calls) == 6 and not files[0].exists()
