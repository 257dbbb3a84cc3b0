"""The `map` tracker (estimators/map_tracker.py): its likelihoods, accuracy against the
baselines, start and recovery through the SDP, and robustness to missing anchors, NLOS,
glitches and persistent link biases. The registry contract tests run on it as well."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from toatrack.estimators import default_name, for_scenario, get
from toatrack.estimators.likelihood import SkewNormal, StudentT, UniformMultipath
from toatrack.measurement import MeasurementModel
from toatrack.model import TARGET_ID, ToaSample
from toatrack.pcrb import log_density, residual_scores
from toatrack.scenario import ScenarioError, load_scenario
from toatrack.simulator import monte_carlo, resolve_study, simulate_run
from toatrack.world import World

LIKELIHOODS = [SkewNormal(0.158, 0.1), UniformMultipath(0.178, 0.1), StudentT(0.067, 7.0),
               StudentT(0.05)]


# --------------------------------------------------------------------------- likelihoods


def test_skew_normal_is_pcrbs_exact_density():
    e, d = np.linspace(-1.0, 4.0, 11), np.linspace(0.5, 30.0, 11)
    nll, g_e, g_d, h = SkewNormal(0.158, 0.1).terms(e, d)
    ge_ref, gd_ref = residual_scores(e, d, 0.158, 0.1)
    np.testing.assert_allclose(nll, -log_density(e, d, 0.158, 0.1), atol=1e-12)
    np.testing.assert_allclose(g_e, -ge_ref, atol=1e-10)
    np.testing.assert_allclose(g_d, -gd_ref, atol=1e-10)
    assert np.all(h > 0)


@pytest.mark.parametrize("lik", LIKELIHOODS, ids=lambda x: f"{x.name}")
def test_likelihood_normalised_with_consistent_derivatives(lik):
    for d in (0.3, 5.0, 20.0):
        total, _ = integrate.quad(lambda x, d=d: math.exp(-lik.terms(np.array([x]),
                                                                     np.array([d]))[0][0]),
                                  -5.0, 40.0, limit=400, points=[0.0])
        assert total == pytest.approx(1.0, abs=1e-6)
        e, dd, step = np.array([-0.2, 0.1, 0.9, 2.5]), np.full(4, d), 1e-6
        nll, g_e, g_d, h = lik.terms(e, dd)
        np.testing.assert_allclose(
            g_e, (lik.terms(e + step, dd)[0] - lik.terms(e - step, dd)[0]) / 2 / step,
            atol=1e-5)
        np.testing.assert_allclose(
            g_d, (lik.terms(e, dd + step)[0] - lik.terms(e, dd - step)[0]) / 2 / step,
            atol=1e-5)


def test_normal_scores_are_standard_normal_on_the_model_noise():
    rng = np.random.default_rng(3)
    d = rng.uniform(1.0, 30.0, 20000)
    e = d * 0.158 * np.abs(rng.standard_normal(d.size)) + 0.1 * rng.standard_normal(d.size)
    z = SkewNormal(0.158, 0.1).score(e, d)
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1.0) < 0.03
    assert np.mean(np.abs(z) > 4.5) < 1e-3  # the posterior gate rejects (almost) nothing


def test_map_is_the_default_and_its_table_is_checked():
    assert default_name() == "map" and get("map").rank == 0 and get("map").uses_phi
    sc = load_scenario("example1", ["estimator.map.outlier_gate=3.0"])
    assert sc.estimator.map.outlier_gate == 3.0
    # the scenario's [estimator.sdp] reaches the anchoring SDP
    est = for_scenario(load_scenario("hall3d"), "map")
    assert est._sdp.settings.box_halfwidth == load_scenario("hall3d").estimator.sdp.box_halfwidth
    with pytest.raises(ScenarioError, match="outlier_gate"):
        load_scenario("example1", ["estimator.map.outlier_gate=-1"])
    with pytest.raises(ScenarioError, match="estimator.map"):
        load_scenario("example1", ["estimator.map.no_such_field=1"])


# --------------------------------------------------------------------------- helpers


def open_loop(sc, est, epochs, seed=1, target_shift=None, toa_offset=None, drop=0,
              before=None):
    """Run `est` open loop (mobiles parked at their starts) and return (errors (E,),
    estimates). target_shift(j) -> (m,) moves the true target at epoch j;
    toa_offset(j, receiver, emitter) -> metres added to that sample's range; `drop`
    anchors are removed at random each epoch; before(j) is called before each step."""
    world = World(sc)
    mm = MeasurementModel.from_scenario(sc, seed=seed)
    anchors = sc.anchor_positions()
    rng = np.random.default_rng(seed + 101)
    expected = set(anchors) | set(sc.mobile_ids)
    est.reset(seed)
    errs, outs = [], []
    for j in range(epochs):
        t = world.epoch_time(j)
        em = world.emitters(j)
        if target_shift is not None:
            em[TARGET_ID] = em[TARGET_ID] + target_shift(j)
        keep = dict(anchors)
        for a in rng.choice(sorted(anchors), size=drop, replace=False):
            keep.pop(a)
        te = {e: mm.emission_time(j, e, t) for e in em}
        data = mm.epoch_data(j, t, keep, em, te, TARGET_ID)
        if toa_offset is not None:
            data.samples = [ToaSample(s.receiver, s.emitter,
                                      s.toa + toa_offset(j, s.receiver, s.emitter)
                                      / sc.signal_speed, s.receiver_position)
                            for s in data.samples]
        if before is not None:
            before(j)
        out = est.step(data, {}, expected)
        outs.append(out)
        errs.append(float(np.linalg.norm(out.position - em[TARGET_ID])))
    return np.array(errs), outs


def example1(epochs=60):
    return resolve_study(load_scenario("example1", [f"epochs={epochs}"]), ["map"])


# --------------------------------------------------------------------------- start, recovery


def test_no_prior_starts_from_the_sdp_fix():
    sc = example1(20)
    errs, outs = open_loop(sc, for_scenario(sc, "map"), 20)
    # measured: 0.35 m at epoch 0 (the SDP fix refined by one MAP step), <= 0.4 m after
    assert errs[0] < 1.0 and np.all(errs[1:] < 0.8), errs
    assert outs[0].sdp_position is not None and outs[0].position_cov is not None
    assert outs[0].timings["sdp"] > 0 and outs[0].timings["filter"] > 0


def test_a_wrong_sdp_start_loses_to_the_tdoa_fix_that_explains_the_rows():
    # generated corridor, tuning scene 4, run 0 (anchors in two lines 3.4 m apart): the
    # SDP's prior-free fix at epoch 0 is 6.8 m off and its MAP stays there (6.5 m, a
    # reported std of 0.05-0.08 m; NEES 14670); the target's own TDOA fix explains the
    # rows better and is 0.02 m off
    from toatrack.scenes import generate

    sc = resolve_study(generate("corridor", 4).with_overrides(["epochs=1"]), ["map"])
    rows = []
    tr = simulate_run(sc, "map", sc.seed, observe=lambda d, e: rows.append(e))
    assert rows[0].sdp_position is not None
    assert math.dist(rows[0].sdp_position, tr.truth_target[0]) > 5.0  # the trap is there
    assert math.dist(rows[0].position, tr.truth_target[0]) < 0.3


def test_a_prior_10_m_off_is_recovered_through_the_sdp():
    sc = example1(20)
    est = for_scenario(sc, "map")
    y0 = World(sc).target_state(0)[0]
    errs, outs = open_loop(sc, est, 20, before=lambda j: est.start_track(
        y0 + np.array([10.0, 0.0]), 0.5) if j == 0 else None)
    assert "re-started" in outs[0].detail
    assert np.all(errs[:] < 1.0), errs  # measured: the same 0.35 m as without a prior


@pytest.mark.parametrize("seed", [1, 2])
def test_a_5_m_target_jump_is_detected_and_recovered(seed):
    sc = example1(45)
    est = for_scenario(sc, "map")
    restarted = []
    errs, outs = open_loop(sc, est, 45, seed=seed,
                           target_shift=lambda j: np.array([5.0, 0.0]) * (j >= 30))
    restarted = [j for j, o in enumerate(outs) if "re-started" in o.detail]
    assert 30 in restarted and len(restarted) <= 2, restarted
    # measured: 0.59 / 0.41 m at the jump epoch, back to the clean level after it
    assert errs[30] < 1.0 and np.sqrt(np.mean(errs[31:] ** 2)) < 0.5, errs[29:]


def test_3d_nlos_room_does_not_diverge():
    """uwb-room-nlos seed 8: the first (box-free) SDP fix lands in a mirror basin about
    5 m off (the anchors sit at two heights only); before the posterior-gate count fed the
    lost-track test and the TDOA fix was a second restart candidate, the track stayed
    there with 3 rows rejected every epoch (per-run RMSE 16.5 m; Kalman 0.59 m). Since the
    start also weighs the TDOA fix (as a restart does), it starts at 0.2 m (RMSE 0.38 m
    over the run; before: 5 m off for the first epochs, re-started within 5)."""
    sc = resolve_study(load_scenario("uwb-room-nlos", ["epochs=60"]), ["map"])
    tr = simulate_run(sc, "map", seed=8)
    err = np.sqrt(tr.target_sq_err)
    assert float(np.sqrt(np.mean(err[5:] ** 2))) < 0.8, err
    assert err[0] < 1.0 or any("re-started" in e.detail for e in tr.estimates[:5]), err[:5]


# --------------------------------------------------------------------------- robustness


def test_two_anchors_dropped_each_epoch():
    sc = example1(60)
    est = for_scenario(sc, "map")
    whole, _ = open_loop(sc, est, 60)
    dropped, outs = open_loop(sc, est, 60, drop=2)
    assert all(len(o.missing) == 2 and o.status in ("degraded", "predicted") for o in outs)
    # measured: 0.30 -> 0.35 m
    assert np.sqrt(np.mean(dropped ** 2)) < 1.3 * np.sqrt(np.mean(whole ** 2)), (whole, dropped)


def test_a_5_m_nlos_bias_on_one_anchor_for_20_epochs():
    """A model mismatch (+5 m on anchor/5's link of the target, epochs 30-49): no
    divergence, the RMSE stays (measured: 0.298 m against 0.297 m clean, largest error 0.58
    m). At this noise level 5 m on a 20 m link is inside the multipath's own tail (normal
    score about 1.6), so the likelihood absorbs it and the detector need not act."""
    sc = example1(60)
    est = for_scenario(sc, "map")
    clean, _ = open_loop(sc, est, 60)
    bad = ("anchor/5", TARGET_ID)
    flagged = []
    errs, outs = open_loop(
        sc, est, 60, toa_offset=lambda j, r, e: 5.0 if (r, e) == bad and 30 <= j < 50 else 0.0,
        before=lambda j: flagged.append(bad in est.flagged_links))
    assert not any(flagged[:31])  # flagged[j]: the detector's state before epoch j
    assert np.max(errs) < 1.5
    assert np.sqrt(np.mean(errs ** 2)) < 1.15 * np.sqrt(np.mean(clean ** 2))


def uwb_room(*overrides, epochs=80):
    return resolve_study(load_scenario("uwb-room-los-2d", [f"epochs={epochs}", *overrides]),
                         ["map"])


def _event(receiver, start, epochs, offset):
    return (f'noise.uwb.events=[{{receiver="{receiver}", emitter="target/0", '
            f"start_epoch={start}, epochs={epochs}, offset={offset}}}]")


def test_a_300_m_glitch_moves_the_estimate_less_than_its_los_error():
    """Measured: the estimate moves 0.014 m, the LOS error is 0.086 m."""
    clean_sc = uwb_room(epochs=70)
    q = f"estimator.map.process_noise={clean_sc.estimator.map.process_noise}"  # not re-tuned
    clean = simulate_run(clean_sc, "map", seed=3)
    glitch = simulate_run(uwb_room(_event("anchor/2", 50, 1, -300.0), q, epochs=70), "map",
                          seed=3)
    assert glitch.estimates[50].rejected.get("glitch", 0) >= 1
    los_err = float(np.sqrt(np.mean(clean.target_sq_err[10:])))
    moved = float(np.linalg.norm(glitch.estimates[50].position - clean.estimates[50].position))
    assert moved < los_err, (moved, los_err)
    assert np.allclose(glitch.est_target[:50], clean.est_target[:50])  # the same draws


def test_a_persistent_04_m_bias_is_detected_and_not_averaged_in():
    """+0.4 m on anchor/2's link of the target for epochs 40-69 (a wooden shelf): left
    out within 17 epochs (measured: from epoch 56); the error over the event stays near the
    LOS level (measured: 0.056 m against 0.047 m without the bias) and below the Kalman
    baseline's, which averages it in (0.092 m)."""
    bad = ("anchor/2", TARGET_ID)
    sc = uwb_room(_event("anchor/2", 40, 30, 0.4))
    est = for_scenario(sc, "map")
    flagged = []
    trace = simulate_run(sc, "map", seed=4, estimator=est,
                         observe=lambda d, e: flagged.append(bad in est.flagged_links))
    assert all(flagged[57:70]) and not any(flagged[:40])
    q = f"estimator.map.process_noise={sc.estimator.map.process_noise}"
    clean = simulate_run(uwb_room(q), "map", seed=4)
    kalman = simulate_run(resolve_study(sc, ["kalman"]), "kalman", seed=4)
    during = slice(40, 70)
    e_map = float(np.sqrt(np.mean(trace.target_sq_err[during])))
    e_clean = float(np.sqrt(np.mean(clean.target_sq_err[during])))
    e_kalman = float(np.sqrt(np.mean(kalman.target_sq_err[during])))
    assert e_map < 1.5 * e_clean + 0.01, (e_map, e_clean, e_kalman)
    assert e_map < e_kalman, (e_map, e_clean, e_kalman)


# --------------------------------------------------------------------------- accuracy


@pytest.mark.slow
def test_paired_monte_carlo_beats_kalman_and_wmma():
    """Example 1 (60 epochs), 8 paired runs: measured map 0.28 m, kalman 0.95 m, wmma 1.17
    m (about -10.5 and -12.4 dB). Asserted: at least 6 dB better than each, in total and in
    every run (a method-level margin, not today's ranking)."""
    sc = load_scenario("example1", ["epochs=60"])
    out = monte_carlo(sc, ["map", "kalman", "wmma"], runs=8, seed=0, workers=1)
    rmse = {k: np.sqrt(np.mean([t.target_sq_err for t in v])) for k, v in out.items()}
    assert rmse["map"] < 0.5 * rmse["kalman"], rmse
    assert rmse["map"] < 0.5 * rmse["wmma"], rmse
    for a, b, c in zip(out["map"], out["kalman"], out["wmma"], strict=True):
        e = [np.sqrt(np.mean(t.target_sq_err)) for t in (a, b, c)]
        assert e[0] < 0.7 * min(e[1], e[2]), e


# --------------------------------------------------------------------------- defects (issue 14)


def test_target_under_min_anchors_while_a_mobiles_rows_fail_the_gates():
    """Issue 14.6: the target heard by 3 anchors (< min_anchors = 4) while 6 of the mobile's
    rows are 30 m late: the mobile is suspected lost, there is no target fix to restart
    from, and the restart candidate came back without a cost (KeyError: 'cost'). The
    target is only predicted; the mobile keeps its dead-reckoned track."""
    sc = example1(20)
    est = for_scenario(sc, "map")
    mobile = sc.mobile_ids[0]
    late = {f"anchor/{i}" for i in range(6)}
    heard = {"anchor/0", "anchor/1", "anchor/2"}

    def offset(j, r, e):
        return 30.0 if j == 12 and e == mobile and r in late else 0.0

    world = World(sc)
    mm = MeasurementModel.from_scenario(sc, seed=1)
    anchors = sc.anchor_positions()
    est.reset(1)
    for j in range(14):
        t = world.epoch_time(j)
        em = world.emitters(j)
        te = {e: mm.emission_time(j, e, t) for e in em}
        data = mm.epoch_data(j, t, anchors, em, te, TARGET_ID)
        data.samples = [ToaSample(s.receiver, s.emitter,
                                  s.toa + offset(j, s.receiver, s.emitter) / sc.signal_speed,
                                  s.receiver_position) for s in data.samples
                        if not (j == 12 and s.emitter == TARGET_ID
                                and s.receiver_position is not None and s.receiver not in heard)]
        out = est.step(data, {}, set(anchors) | set(sc.mobile_ids))
        if j == 12:
            assert out.status == "predicted"
            assert np.linalg.norm(out.mobiles[mobile] - em[mobile]) < 0.5
            assert sum(out.rejected.values()) >= 1
        assert np.all(np.isfinite(out.position))


def test_every_attribute_exists_before_the_first_step():
    """Issue 14.6: state set as a side effect of a helper (`_b_mean` was created by
    `_rows`, never in __init__ or reset) is state reset() cannot forget. A step may change
    the tracker's attributes, never create one."""
    sc = example1(4)
    est = for_scenario(sc, "map")
    held = set(vars(est))
    open_loop(sc, est, 4)
    assert set(vars(est)) == held, set(vars(est)) ^ held


# --------------------------------------------------------------------------- calibration (issue 14)


def _generated(family, seed, epochs, *overrides):
    from toatrack.scenes import TUNING_SEEDS, generate

    assert seed in TUNING_SEEDS  # calibration is tested on tuning seeds only
    sc = generate(family, seed).with_overrides([f"epochs={epochs}", *overrides])
    return resolve_study(sc, ["map"])


def test_reported_covariance_is_scaled_to_the_innovations_on_paper_noise():
    """Issue 14: on generated open-field tuning scene 0 (14 anchors, paper noise, 40
    epochs) the curvature's covariance under-stated the errors: target NEES mean 13.6 and
    15.9 on runs 0-1 (dim 2). The consistency scale (running NIS / dim of the target's
    innovation) brings it to measured 3.7 and 8.3; asserted: the mean over both runs below
    3.5 x dim (was 7.4 x dim), and the RMSE no worse than measured before (0.40, 0.31 m)."""
    sc = _generated("open-field", 0, 40)
    nees, rmse = [], []
    for r in range(2):
        tr = simulate_run(sc, "map", seed=sc.seed + r)
        e = tr.target_sq_err
        covs = [o.position_cov for o in tr.estimates]
        err = np.asarray(tr.est_target) - np.asarray(tr.truth_target)
        nees.append(np.mean([v @ np.linalg.solve(C, v) for v, C in zip(err, covs, strict=True)]))
        rmse.append(float(np.sqrt(np.mean(e))))
    assert np.mean(nees) < 3.5 * sc.dimension, nees
    assert rmse[0] < 0.45 and rmse[1] < 0.35, rmse


def test_reported_covariance_keeps_the_fixed_link_bias_floor():
    """A UWB link's bias is drawn once per run; the likelihood takes it as white noise, so
    the filter's covariance shrinks with every epoch while the bias does not average out.
    On the NLOS-free corridor tuning scene 1 with bias_std 0.15 m, the reported position
    covariance stays above bias_std^2 (U^T U)^-1 of the anchors heard (U their unit vectors
    to the estimate) at every epoch; before, it fell below it within a few epochs."""
    sc = _generated("corridor", 1, 25, "noise.uwb.bias_std=0.15")
    anchors = np.asarray(sc.anchors, float)
    tr = simulate_run(sc, "map", seed=sc.seed)
    m = sc.dimension
    for j, o in enumerate(tr.estimates):
        U = np.asarray(tr.est_target[j])[None, :m] - anchors
        U /= np.linalg.norm(U, axis=1)[:, None]
        floor = 0.15 ** 2 * np.linalg.inv(U.T @ U)
        low = np.linalg.eigvalsh(o.position_cov - floor).min()
        assert low > -0.05 * np.linalg.eigvalsh(floor).min(), (j, low)


def test_a_track_that_followed_its_prediction_past_a_reversal_is_re_started():
    # generated corridor, tuning scene 24, run 0: the target reverses at the corridor's
    # end (epoch 65); the track went on along its old velocity, gated the rows that
    # disagreed as outliers and kept an innovation of 1-7 on the rest: 4.6 m off by epoch
    # 88, never re-started. The fit test (the kept rows' scores against their chi-square
    # quantile) re-starts it: measured <= 0.16 m over epochs 60-110
    from toatrack.scenes import generate

    sc = resolve_study(generate("corridor", 24).with_overrides(["epochs=110"]), ["map"])
    tr = simulate_run(sc, "map", sc.seed)
    err = np.sqrt(tr.target_sq_err)
    assert float(err[60:].max()) < 0.5, np.round(err[60:], 2)
