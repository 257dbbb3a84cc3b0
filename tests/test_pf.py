"""The exact-likelihood particle filter `pf`: its emission-time integral against brute
force, seeding, the joint mobile state, recovery from a lost track, the uniform noise of
Example 5, and (slow) its accuracy against the Kalman baseline and over particle counts.

The contract suite (test_estimator_contract.py) checks it too, through the registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from toatrack.estimators import for_scenario
from toatrack.estimators.pf import marginal_loglik
from toatrack.measurement import MeasurementModel
from toatrack.model import TARGET_ID
from toatrack.pcrb import log_density
from toatrack.scenario import load_scenario
from toatrack.simulator import resolve_study, simulate_run
from toatrack.world import World

SP = 10 ** (-16 / 20)  # Example 1: 16 dB multipath, 20 dB sensing
SS = 0.1


def _rows(distribution: str, seed: int = 3, particles: int = 40):
    """(a, d) of particles scattered around a target, with TOAs drawn by `distribution`."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-20, 20, (15, 2))
    y = np.array([-3.0, 2.0])
    d_true = np.linalg.norm(X - y, axis=1)
    if distribution == "half-normal":
        n, eps = np.abs(rng.standard_normal(15)), rng.standard_normal(15)
    else:
        n, eps = rng.uniform(0, math.sqrt(12), 15), rng.uniform(-math.sqrt(3), math.sqrt(3), 15)
    r = 1.3 + d_true * (1 + SP * n) + SS * eps
    Y = y + rng.normal(0, 0.3, (particles, 2))
    D = np.linalg.norm(Y[:, None] - X[None], axis=2)
    return r - D, D


def _brute(a, d, distribution, b_std=2.0):
    """The same integral on a 1 mm grid over [-10, 10] m."""
    b = np.linspace(-10, 10, 20_001)
    prior = -0.5 * (b / b_std) ** 2 - 0.5 * math.log(2 * math.pi * b_std**2)
    out = []
    for ai, di in zip(a, d, strict=True):
        e = ai[None, :] - b[:, None]
        if distribution == "half-normal":
            lf = log_density(e, di[None, :], SP, SS)
        else:
            hs, A = math.sqrt(3) * SS, math.sqrt(12) * SP * di[None, :]
            dens = (np.clip((e + hs) / (2 * hs), 0, 1) - np.clip((e - A + hs) / (2 * hs), 0, 1)) / A
            with np.errstate(divide="ignore"):
                lf = np.log(dens)
        out.append(special.logsumexp(lf.sum(axis=1) + prior) + math.log(b[1] - b[0]))
    return np.array(out)


@pytest.mark.parametrize("distribution,points,tol", [("half-normal", 32, 0.02),
                                                     ("half-normal", 16, 0.15),
                                                     ("uniform", 32, 0.02)])
def test_emission_time_integral_matches_brute_force(distribution, points, tol):
    """The per-particle quadrature over the emission time against a dense grid: the log
    likelihood within `tol`, and its spread over particles (what moves the weights)
    within a fifth of that (measured at 16 points: bias 0.06, spread 0.012)."""
    a, d = _rows(distribution)
    ref = _brute(a, d, distribution)
    got = marginal_loglik(a, d, sigma_p=SP, sigma_s=SS, distribution=distribution,
                          b_mean=0.0, b_std=2.0, points=points)
    ok = np.isfinite(ref)
    assert np.array_equal(ok, np.isfinite(got))
    err = got[ok] - ref[ok]
    assert np.max(np.abs(err)) < tol, np.max(np.abs(err))
    assert np.std(err) < tol / 5, np.std(err)


def _scenario(*overrides):
    return load_scenario("example1", ["epochs=25", "estimator.kalman.process_noise=0.01",
                                      "estimator.pf.particles=400", *overrides])


def test_seed_determinism_and_reset():
    sc = resolve_study(_scenario(), ["pf"])
    est = for_scenario(sc, "pf")
    a = simulate_run(sc, "pf", seed=3, estimator=est)
    b = simulate_run(sc, "pf", seed=3, estimator=est)  # reused and reset
    np.testing.assert_array_equal(a.est_target, b.est_target)
    other = simulate_run(sc, "pf", seed=4, estimator=est)  # other noise and other draws
    assert not np.array_equal(a.est_target, other.est_target)
    # the same noise, another particle seed: another answer, of the same quality
    est.reset(99)
    world, mm = World(sc), MeasurementModel.from_scenario(sc, seed=3)
    errs = []
    for j in range(sc.epochs):
        em = world.emitters(j)
        t = world.epoch_time(j)
        data = mm.epoch_data(j, t, sc.anchor_positions(), em,
                             {e: mm.emission_time(j, e, t) for e in em}, TARGET_ID)
        out = est.step(data, {}, None)
        errs.append(np.linalg.norm(out.position - em[TARGET_ID]))
    assert not np.allclose(out.position, a.est_target[-1])
    assert out.position_cov is not None and out.position_cov.shape == (2, 2)
    assert np.all(np.linalg.eigvalsh(out.position_cov) > 0)
    assert set(out.timings) == {"sdp", "filter"}
    assert np.sqrt(np.mean(np.square(errs[2:]))) < 1.0


def _open_loop(sc, est, truth_target, truth_mobile, commands, seed=0):
    """Run `est` over epochs whose target is `truth_target[j]` and mobile
    `truth_mobile[j]`, handing it `commands[j]` as the executed velocity; errors."""
    mm = MeasurementModel.from_scenario(sc, seed=seed)
    est.reset(seed)
    out_t, out_m, details = [], [], []
    for j in range(len(truth_target)):
        em = {TARGET_ID: truth_target[j], "mobile/0": truth_mobile[j]}
        t = j * sc.epoch_interval
        data = mm.epoch_data(j, t, sc.anchor_positions(), em,
                             {e: mm.emission_time(j, e, t) for e in em}, TARGET_ID)
        out = est.step(data, {"mobile/0": commands[j]}, None)
        out_t.append(np.linalg.norm(out.position - truth_target[j]))
        out_m.append(np.linalg.norm(out.mobiles["mobile/0"] - truth_mobile[j]))
        details.append(out.detail)
    _open_loop.details = details
    return np.array(out_t), np.array(out_m), out


def test_mobile_state_follows_its_toas_when_the_vehicle_drifts():
    """The commands say 0.3 m/s along x; the vehicle makes 0.4 m/s (a drift of 10 cm per
    epoch). Dead reckoning (mobile_process_noise 0) ends 3 m off; with a random walk the
    mobile's own TOAs (and phi) hold it (measured: 0.62 m mean over the last 10
    epochs, against 2.55 m dead reckoned)."""
    n = 31
    world = World(_scenario())
    target = np.array([world.target_state(j)[0] for j in range(n)])
    mobile = np.array([-16.0, -16.0]) + np.outer(np.arange(n), [0.4, 0.0])
    cmds = [np.array([0.3, 0.0])] * n
    errs = {}
    for q in (0.0, 0.02):
        sc = resolve_study(_scenario(f"estimator.pf.mobile_process_noise={q}"), ["pf"])
        _, errs[q], out = _open_loop(sc, for_scenario(sc, "pf"), target, mobile, cmds)
    assert errs[0.0][-1] > 2.9
    assert errs[0.02][-10:].max() < 1.0, errs[0.02]
    assert errs[0.02][-10:].mean() < 0.4 * errs[0.0][-10:].mean()
    assert out.mobiles_cov and out.mobiles_cov["mobile/0"].shape == (2, 2)


def test_a_jump_of_the_target_is_detected_and_recovered():
    """The target jumps 5 m at epoch 12. The Bayes factor between the prediction and a
    fresh start at the SDP fix flags it in that epoch and the filter restarts (measured:
    errors <= 0.41 m from then on); with the rule disabled the cloud drags after the target
    through its velocity (4.1 m at the jump, 0.4-1.9 m for the next 11 epochs)."""
    n = 24
    base = _scenario()
    world = World(base)
    target = np.array([world.target_state(j)[0] for j in range(n)])
    target[12:] += np.array([3.0, 4.0])
    mobile = np.repeat(np.array([[-16.0, -16.0]]), n, axis=0)
    errs, details = {}, {}
    for rule, ov in (("on", []), ("off", ["estimator.pf.lost_prior=1e-300",
                                          "estimator.pf.lost_epochs=1000"])):
        sc = resolve_study(base.with_overrides(ov), ["pf"])
        errs[rule], _, _ = _open_loop(sc, for_scenario(sc, "pf"), target, mobile,
                                      [np.zeros(2)] * n)
        details[rule] = _open_loop.details
    assert errs["on"][3:12].max() < 0.8, errs["on"]
    assert "restarted" in details["on"][12] and not any("restart" in d for d in
                                                      details["on"][1:12])
    assert errs["on"][12:].max() < 0.8, errs["on"]
    assert not any("restart" in d for d in details["off"])
    assert errs["off"][12:16].max() > 1.5, errs["off"]


def test_uniform_noise_runs_and_beats_the_sdp():
    """Example 5's uniform noise (hard edges): finite estimates, and on 2 paired runs the PF
    is under half the WMMA RMSE (measured over 3 runs x 60 epochs: 0.62 m vs 2.14 m)."""
    sc = load_scenario("example5", ["epochs=30", "estimator.pf.particles=1000"])
    rm = {}
    for name in ("pf", "wmma"):
        s = resolve_study(sc, [name])
        sq = [simulate_run(s, name, seed=r).target_sq_err[2:] for r in range(2)]
        assert np.all(np.isfinite(sq))
        rm[name] = float(np.sqrt(np.mean(sq)))
    assert rm["pf"] < 0.5 * rm["wmma"], rm


@pytest.mark.slow
def test_pf_beats_kalman_and_more_particles_do_not_hurt():
    """Example 1, 5 paired closed-loop runs x 35 epochs: PF(1500) at least 6 dB below the
    tuned Kalman baseline (measured: 11 dB on 40 runs x 100 epochs), and PF(1500) no
    worse than PF(300) by more than 3 % (more particles must not hurt)."""
    base = load_scenario("example1", ["epochs=35"])
    rm = {}
    for name, p in (("kalman", None), ("pf", 300), ("pf", 1500)):
        sc = base if p is None else base.with_overrides([f"estimator.pf.particles={p}"])
        s = resolve_study(sc, [name])
        est = for_scenario(s, name)
        sq = [simulate_run(s, name, seed=r, estimator=est).target_sq_err[2:] for r in range(5)]
        rm[(name, p)] = float(np.sqrt(np.mean(sq)))
    gap_db = 20 * math.log10(rm[("kalman", None)] / rm[("pf", 1500)])
    assert gap_db > 6.0, rm
    assert rm[("pf", 1500)] < 1.03 * rm[("pf", 300)], rm


def test_the_start_covers_its_error_when_the_fix_is_far_off():
    """Issue 14: in this generated 3-D hall the first epoch's SDP fix is 16.6 m off; the
    first release drew its start around the fix, one particle took all the weight, and pf
    started 13.8 m off reporting sigma 0.021 m (NEES 9e5). The start now searches the
    likelihood's modes (pf_start.py): its first estimate's NEES stays below the 99.9 %
    chi-square(3) quantile on the run seed of that defect and three more (measured: 0.2-
    2.9 on seeds 0-3, mean 2.2 over seeds 0-11)."""
    from pathlib import Path

    from scipy.stats import chi2

    path = Path(__file__).parent / "data" / "pf-start-hall3d.toml"
    sc = resolve_study(load_scenario(path, ["epochs=1", "estimator.kalman.process_noise=0.01"]),
                       ["pf"])
    est = for_scenario(sc, "pf")
    limit = chi2.ppf(0.999, 3)
    for seed in (sc.seed, 0, 1, 2):
        tr = simulate_run(sc, "pf", seed=seed, estimator=est)
        e = tr.estimates[0]
        d = e.position - tr.truth_target[0]
        nees = float(d @ np.linalg.solve(e.position_cov, d))
        assert nees < limit, (seed, np.linalg.norm(d), np.sqrt(np.trace(e.position_cov)), nees)
