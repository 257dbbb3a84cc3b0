"""The contract every registered estimator keeps, parametrised over the registry: a new
estimator (built in or a plug-in) is checked by this file without a line of its own.

    noise-free exactness   where its entry claims a tolerance (noise_free_tolerance_m)
    translation            the whole scene moved by an offset: the estimates move with it
    missing anchors        two anchors dropped at random each epoch: finite estimates,
                           status "degraded", the absent receivers listed
    bad samples            NaN, duplicate and wrong-dimension samples are counted, never raised
    reset / seed           a reused estimator equals a fresh one; a stochastic one depends on
                           the seed only; after a run with a persistently biased link (long
                           enough for a link monitor to flag it) a reset estimator still
                           equals a fresh one
    resume                 a fresh estimator resumed from an exported TrackState (through the
                           wire) goes on as the original (exactly, or within its covariance),
                           a flagged link's memory included
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.stats import chi2

from toatrack import messages
from toatrack.estimators import for_scenario, get, infos, names
from toatrack.estimators.base import TrackState
from toatrack.measurement import MeasurementModel
from toatrack.model import TARGET_ID, EpochData, ToaSample
from toatrack.scenario import load_scenario, parse_scenario
from toatrack.simulator import resolve_study, simulate_run
from toatrack.world import World

EPOCHS = 12
ESTIMATORS = names()


def scenario(*overrides: str, offset: tuple[float, float] | None = None):
    sc = load_scenario("example1", [f"epochs={EPOCHS}", "estimator.kalman.process_noise=0.01",
                                    *overrides])
    if offset is None:
        return sc
    raw = copy.deepcopy(sc.raw)
    o = np.array(offset)
    raw["anchors"]["positions"] = [list(np.array(p) + o) for p in raw["anchors"]["positions"]]
    raw["target"]["start"] = list(np.array(raw["target"]["start"]) + o)
    for m in raw["mobiles"]:
        m["start"] = list(np.array(m["start"]) + o)
    return parse_scenario(raw)


def run(sc, name, seed=0, est=None):
    return simulate_run(resolve_study(sc, [name]), name, seed=seed, estimator=est)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_noise_free_exactness(name):
    tol = get(name).noise_free_tolerance_m
    if tol is None:
        pytest.skip(f"{name} claims no noise-free exactness")
    sc = scenario("noise.multipath_db=200", "noise.sensing_db=200")
    t = run(sc, name)
    err = np.sqrt(t.target_sq_err[2:])
    assert np.all(err < tol), (name, err.max())
    assert np.sqrt(t.mobile_sq_err[2:].max()) < tol


@pytest.mark.parametrize("name", ESTIMATORS)
def test_translation_moves_the_estimates(name):
    a = run(scenario(), name, seed=4)
    b = run(scenario(offset=(1000.0, -250.0)), name, seed=4)
    shift = np.array([1000.0, -250.0])
    # 5 cm: the joint SDPs' optimum is not unique (their docstring), and the solver's path
    # to a point of the optimal face moves with the numbers; a frame bug is metres off
    np.testing.assert_allclose(b.est_target - shift, a.est_target, atol=0.05)
    for k in a.truth_mobiles:
        np.testing.assert_allclose(b.est_mobile(k) - shift, a.est_mobile(k), atol=0.05)


def _epochs(sc, seed, drop=0, epochs=EPOCHS, bias=None):
    """Open-loop epochs of the scenario's target and mobiles at their starts, with `drop`
    anchors removed at random in each; bias = (receiver, emitter, metres) adds a constant
    range to that link in every epoch."""
    world = World(sc)
    mm = MeasurementModel.from_scenario(sc, seed=seed)
    anchors = sc.anchor_positions()
    rng = np.random.default_rng(seed + 77)
    for j in range(epochs):
        t = world.epoch_time(j)
        em = world.emitters(j)
        keep = dict(anchors)
        for a in rng.choice(sorted(anchors), size=drop, replace=False):
            keep.pop(a)
        te = {e: mm.emission_time(j, e, t) for e in em}
        data = mm.epoch_data(j, t, keep, em, te, TARGET_ID)
        if bias is not None:
            r, e, b = bias
            data.samples = [ToaSample(s.receiver, s.emitter, s.toa + b / sc.signal_speed,
                                      s.receiver_position)
                            if (s.receiver, s.emitter) == (r, e) else s for s in data.samples]
        yield data, set(anchors) | set(sc.mobile_ids)


def _open_loop_rmse(sc, name, drop):
    est = for_scenario(sc, name)
    est.reset(0)
    world = World(sc)
    err = []
    for data, expected in _epochs(sc, seed=1, drop=drop):
        out = est.step(data, {}, expected)
        if drop:
            assert len(out.missing) == drop and set(out.missing) <= set(sc.anchor_ids)
            assert out.status in ("degraded", "predicted")
        if data.epoch >= 2:
            assert np.all(np.isfinite(out.position)), (name, data.epoch)
            err.append(np.linalg.norm(out.position - world.target_state(data.epoch)[0]))
    return float(np.sqrt(np.mean(np.square(err))))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_missing_anchors_degrade_gracefully(name):
    """Two of 15 anchors dropped at random each epoch: no divergence (measured: the RMSE
    changes by -16 % .. +23 % across the built-in estimators)."""
    sc = resolve_study(scenario(), [name])
    whole = _open_loop_rmse(sc, name, drop=0)
    dropped = _open_loop_rmse(sc, name, drop=2)
    assert dropped < 1.5 * whole + 0.5, (name, whole, dropped)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_bad_samples_are_not_fatal(name):
    sc = resolve_study(scenario(), [name])
    est = for_scenario(sc, name)
    est.reset(0)
    for data, expected in _epochs(sc, seed=2):
        s0 = data.samples[0]
        data.samples += [ToaSample(s0.receiver, s0.emitter, float("nan"), s0.receiver_position),
                         ToaSample(s0.receiver, s0.emitter, s0.toa + 5.0, s0.receiver_position),
                         ToaSample("anchor/99", TARGET_ID, s0.toa, np.zeros(3))]
        out = est.step(EpochData(data.epoch, data.time, data.samples), {}, expected)
        assert out.status != "ok"
        if data.epoch >= 2:
            assert np.all(np.isfinite(out.position))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_reset_and_seed_determinism(name):
    sc = scenario()
    est = for_scenario(resolve_study(sc, [name]), name)
    first = run(sc, name, seed=5, est=est)
    again = run(sc, name, seed=5, est=est)  # the same object, reset by simulate_run
    fresh = run(sc, name, seed=5)
    np.testing.assert_array_equal(first.est_target, again.est_target)
    np.testing.assert_array_equal(first.est_target, fresh.est_target)
    if get(name).stochastic:
        # the same noise draws (seed of the measurement model), another estimator seed
        other = for_scenario(resolve_study(sc, [name]), name)
        t = simulate_run(resolve_study(sc, [name]), name, seed=5, estimator=other)
        np.testing.assert_array_equal(t.est_target, first.est_target)


BIASED_LINK = ("anchor/5", TARGET_ID, 25.0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_reset_forgets_what_a_biased_link_taught(name):
    """Issue 14.6: 12 clean epochs never exercise a link monitor's memory. Here a first run
    of 40 epochs has +25 m on one link of the target (a link monitor flags it well within
    that); after reset() the same object must run a clean sequence exactly as a fresh
    estimator does (a monitor that kept its flags or averages leaves the link out, or
    corrects it, in the first epochs of the next run)."""
    sc = resolve_study(scenario(), [name])
    est = for_scenario(sc, name)
    est.reset(3)
    for data, expected in _epochs(sc, seed=6, epochs=40, bias=BIASED_LINK):
        est.step(data, {}, expected)
    if hasattr(est, "flagged_links"):  # the test must reach the monitor's memory
        assert BIASED_LINK[:2] in est.flagged_links, (name, est.flagged_links)
    fresh = for_scenario(sc, name)
    outs = []
    for e in (est, fresh):
        e.reset(3)
        outs.append(np.array([e.step(d, {}, x).position
                              for d, x in _epochs(sc, seed=7, epochs=12)]))
    np.testing.assert_array_equal(outs[0], outs[1])


# --------------------------------------------------------------------------- resume

BUILT_IN = {i.name for i in infos() if i.factory.__module__.startswith("toatrack.")}
RESUME_AT = 6


def _wire(state, dim):
    """The state through fusion's wire message and back (what a restarted fusion gets)."""
    from toatrack.services.fusion.track import state_from_message, state_message

    payload = messages.encode(state_message("r", state))
    return state_from_message(messages.decode_sample(messages.Keys("r").state(state.target),
                                                     payload, "r", dim))


def _run_to(sc, name, epochs, seed):
    est = for_scenario(resolve_study(sc, [name]), name)
    est.reset(seed)
    for data, expected in epochs:
        est.step(data, {}, expected)
    return est


@pytest.mark.parametrize("gap", [0, 3])
@pytest.mark.parametrize("name", ESTIMATORS)
def test_resumed_estimator_continues_as_the_original(name, gap):
    """A fresh estimator resumed from the original's exported state (through the wire
    message) goes on as the original: exactly where it is deterministic, within the stated
    covariance where it is not (pf draws a new cloud from the state's Gaussians). With a
    gap (a fusion down for `gap` epochs whose samples nobody kept) both skip them."""
    sc = resolve_study(scenario(), [name])
    epochs = list(_epochs(sc, seed=3))
    a = _run_to(sc, name, epochs[:RESUME_AT], 3)
    state = a.export_state()
    if state is None:
        assert name not in BUILT_IN, f"{name} exports no track state"
        pytest.skip(f"{name} cannot hand its track over")
    assert state.epoch == RESUME_AT - 1 and state.position is not None
    b = for_scenario(sc, name)
    b.reset(3)
    b.resume(_wire(state, sc.dimension))
    m = sc.dimension
    for data, expected in epochs[RESUME_AT + gap:]:
        ea, eb = a.step(data, {}, expected), b.step(data, {}, expected)
        assert eb.status == ea.status, (data.epoch, ea.detail, eb.detail)
        if not get(name).stochastic:
            np.testing.assert_allclose(eb.position, ea.position, rtol=0, atol=1e-9)
            for k in ea.mobiles:
                np.testing.assert_allclose(eb.mobiles[k], ea.mobiles[k], rtol=0, atol=1e-9)
            continue
        # the difference against both estimates' stated covariance: chi-square(m) 99.9 %
        d = np.asarray(eb.position) - np.asarray(ea.position)
        cov = np.asarray(ea.position_cov) + np.asarray(eb.position_cov)
        assert float(d @ np.linalg.solve(cov, d)) < chi2.ppf(0.999, m), (data.epoch, d)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_resume_from_another_estimators_state(name):
    """Resumed from another estimator's state (its generic part only: position, velocity,
    covariance, mobiles) three epochs on: no worse than starting cold there (RMSE within
    1.2x + 0.2 m of a cold start's over the remaining epochs)."""
    sc = resolve_study(scenario(), [name, "kalman", "map"])
    epochs = list(_epochs(sc, seed=4))
    world = World(sc)
    source = "kalman" if name != "kalman" else "map"
    state = _run_to(sc, source, epochs[:RESUME_AT], 4).export_state()
    b = for_scenario(sc, name)
    b.reset(4)
    if b.export_state() is None:
        pytest.skip(f"{name} cannot take a track over")
    b.resume(_wire(state, sc.dimension))
    cold = for_scenario(sc, name)
    cold.reset(4)

    def err(est, data, expected):
        out = est.step(data, {}, expected)
        return float(np.linalg.norm(out.position - world.target_state(data.epoch)[0]))

    e_b, e_cold = [], []
    for data, expected in epochs[RESUME_AT + 3:]:
        e_b.append(err(b, data, expected))
        e_cold.append(err(cold, data, expected))
    rmse_b, rmse_cold = (float(np.sqrt(np.mean(np.square(e)))) for e in (e_b, e_cold))
    assert rmse_b <= 1.2 * rmse_cold + 0.2, (source, rmse_b, rmse_cold, e_b)


def test_a_state_that_does_not_fit_is_refused():
    """A state of another dimension or with non-finite numbers raises ValueError (fusion
    then starts cold), never runs on garbage."""
    sc = resolve_study(scenario(), ["map"])
    for name in sorted(BUILT_IN):
        est = for_scenario(resolve_study(sc, [name]), name)
        est.reset(0)
        bad = TrackState(epoch=3, estimator="other", position=[0.0, 0.0, 0.0],
                         velocity=[0.0, 0.0, 0.0])
        with pytest.raises(ValueError):
            est.resume(bad)
        with pytest.raises(ValueError):
            est.resume(TrackState(epoch=3, estimator="other", position=[math.nan, 0.0]))


@pytest.mark.parametrize("name", [n for n in ESTIMATORS if not get(n).stochastic])
def test_a_resumed_link_monitor_keeps_what_it_learnt(name):
    """The link states travel too: after 40 epochs with a biased link (flagged by a link
    monitor), the resumed estimator goes on exactly as the original, the link still left
    out."""
    sc = resolve_study(scenario(), [name])
    epochs = list(_epochs(sc, seed=6, epochs=48, bias=BIASED_LINK))
    a = _run_to(sc, name, epochs[:40], 3)
    state = a.export_state()
    if state is None:
        pytest.skip(f"{name} cannot hand its track over")
    b = for_scenario(sc, name)
    b.reset(3)
    b.resume(_wire(state, sc.dimension))
    if hasattr(a, "flagged_links"):
        assert BIASED_LINK[:2] in a.flagged_links and b.flagged_links == a.flagged_links
    for data, expected in epochs[40:]:
        ea, eb = a.step(data, {}, expected), b.step(data, {}, expected)
        np.testing.assert_allclose(eb.position, ea.position, rtol=0, atol=1e-9)
        assert eb.rejected == ea.rejected
