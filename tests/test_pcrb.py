"""The posterior Cramer-Rao bound (pcrb.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenes import scenario_3d
from scipy import integrate, stats

from toatrack import pcrb as P
from toatrack.estimators.kalman import (
    ConstantVelocityKF,
    cv_model,
    filter_fixes,
    resolve_process_noise,
    target_fixes,
)
from toatrack.scenario import load_scenario
from toatrack.trajectories import Trajectory

SP = 10.0 ** (-16.0 / 20.0)  # example 1: 1/sigma_p^2 = 16 dB
SS = 10.0 ** (-20.0 / 20.0)  # 1/sigma_s^2 = 20 dB




@pytest.mark.parametrize("dim", [2, 3])
def test_recursion_equals_kalman_covariance_linear_gaussian(dim):
    rng = np.random.default_rng(0)
    dt, q = 0.7, 0.3
    g, qm = cv_model(dim, dt, q)
    h = np.hstack([np.eye(dim), np.zeros((dim, dim))])
    rs = []
    for _ in range(25):
        a = rng.standard_normal((dim, dim))
        rs.append(a @ a.T + 0.2 * np.eye(dim))
    j_meas = [h.T @ np.linalg.inv(r) @ h for r in rs]
    f0 = np.diag([1 / 100.0] * dim + [1.0] * dim)
    fs = P.pcrb_recursion(g, qm, j_meas, f0)

    kf = ConstantVelocityKF(dim, q)
    kf.x, kf.P = np.zeros(2 * dim), np.linalg.inv(f0)
    for j, r in enumerate(rs):
        if j:
            kf.predict(dt)
        kf.update(np.zeros(dim), r)
        cov = np.linalg.inv(fs[j])
        assert np.max(np.abs(cov - kf.P)) < 1e-9 * max(1.0, np.max(np.abs(kf.P)))


def test_density_is_the_halfnormal_gaussian_convolution():
    for d in (0.7, 12.0):
        a = d * SP
        for e in (-0.25, 0.0, 0.3, 2.0):
            conv, _ = integrate.quad(
                lambda w, e=e, a=a: 2 * stats.norm.pdf(w, scale=a) * stats.norm.pdf(e - w,
                                                                                    scale=SS),
                0, np.inf, points=None)
            assert math.exp(P.log_density(e, d, SP, SS)) == pytest.approx(conv, rel=1e-7)


def test_scores_match_finite_differences():
    h = 1e-6
    for d in (0.3, 4.0, 25.0):
        for e in (-0.3, 0.05, 1.7):
            g_e, g_d = P.residual_scores(e, d, SP, SS)
            fd_e = (P.log_density(e + h, d, SP, SS) - P.log_density(e - h, d, SP, SS)) / (2 * h)
            fd_d = (P.log_density(e, d + h, SP, SS) - P.log_density(e, d - h, SP, SS)) / (2 * h)
            assert g_e == pytest.approx(fd_e, rel=1e-5, abs=1e-6)
            assert g_d == pytest.approx(fd_d, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("d", [0.5, 3.0, 15.0])
def test_exact_information_vs_monte_carlo(d):
    rng = np.random.default_rng(7)
    n = 1_000_000
    e = d * SP * np.abs(rng.standard_normal(n)) + SS * rng.standard_normal(n)
    s_d, s_t = P.toa_scores(e, d, SP, SS)
    # The score has mean zero (checks the score itself) ...
    assert abs(s_d.mean()) < 5 * s_d.std() / math.sqrt(n)
    assert abs(s_t.mean()) < 5 * s_t.std() / math.sqrt(n)
    # ... and its second moment is the quadrature's Fisher information.
    mc = np.array([[np.mean(s_d * s_d), np.mean(s_d * s_t)], [0.0, np.mean(s_t * s_t)]])
    mc[1, 0] = mc[0, 1]
    exact = P.toa_information_exact(d, SP, SS)
    assert np.allclose(mc, exact, rtol=0.03, atol=0)


def test_table_interpolation():
    tab = P.FisherTable(SP, SS, 40.0)
    ds = np.array([0.0, 0.02, 0.37, 1.3, 4.4, 9.9, 23.0, 39.0, 45.0])
    direct = np.array([P.toa_information_exact(float(d), SP, SS) for d in ds])
    got = tab(ds)
    scale = np.abs(direct).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(got - direct) / scale) < 5e-3


def test_exact_beats_gaussian_surrogate():
    # Location information (t0 entry): the Gaussian is the least informative for a given
    # variance; the exact skew-normal has up to ~17x more at the paper's noise levels.
    ds = [0.0, 0.3, 1.0, 3.0, 10.0, 40.0]
    ratios = []
    for d in ds:
        ex = P.toa_information_exact(d, SP, SS)
        ga = P.toa_information_gaussian(d, SP, SS)
        assert ex[1, 1] >= ga[1, 1] * (1 - 1e-9)
        ratios.append(ex[1, 1] / ga[1, 1])
    assert ratios[0] == pytest.approx(1.0, abs=1e-6)  # d = 0: pure Gaussian sensing noise
    assert ratios[3] > 1.5 and ratios[4] > 4.0 and ratios[5] > 15.0
    # Per TOA the 2x2 difference is NOT positive semidefinite (a small negative eigenvalue:
    # the surrogate's variance ~ d^2 carries a little more "scale" information), but after
    # eliminating t0 the position information is larger at every epoch of example 1.
    sc = load_scenario("example1")
    traj = Trajectory(sc.target)
    for j in range(0, sc.epochs, 9):
        y = traj.state(j * sc.epoch_interval)[0]
        kw = dict(sigma_p=SP, sigma_s=SS, t0_std=2.0)
        ex = P.measurement_information(y, sc.anchors, **kw)
        ga = P.measurement_information(y, sc.anchors, kind="gaussian-surrogate", **kw)
        assert np.linalg.eigvalsh(ex - ga).min() > 0


def test_pcrb_example1_below_kalman_rmse():
    sc = load_scenario("example1")
    exact = P.pcrb_summary(sc)
    surrogate = P.pcrb_summary(sc, "gaussian-surrogate")
    assert exact.rmse.shape == (sc.epochs,)
    assert np.all(np.isfinite(exact.rmse)) and np.all(exact.rmse > 0)
    assert exact.rmse_m == pytest.approx(math.sqrt(np.mean(exact.rmse**2)))
    assert np.all(exact.rmse < surrogate.rmse)
    assert "NOT a lower bound" in surrogate.note
    # The Kalman baseline on evaluation seeds (open loop over the target; it does not
    # depend on the mobiles) stays above the bound, also epoch by epoch on average.
    q = resolve_process_noise(sc)
    err = []
    for seed in range(5):
        truth, fixes = target_fixes(sc, seed)
        est = filter_fixes(fixes, sc.dimension, sc.epoch_interval, q)
        err.append(np.sum((est - truth) ** 2, axis=1))
    kf_rmse = math.sqrt(np.mean(err))
    assert exact.rmse_m < kf_rmse and surrogate.rmse_m < kf_rmse
    assert P.pcrb_rmse_m(sc) == exact.rmse_m
    assert np.array_equal(P.pcrb_rmse(sc), exact.rmse)


def test_mobile_phi_adds_information():
    sc = load_scenario("example1", ["epochs=20"])
    traj = Trajectory(sc.target)
    truth = np.array([traj.state(j * sc.epoch_interval)[0] for j in range(sc.epochs)])
    # a mobile 3 m from the target, known position
    paths = (truth + np.array([3.0, 0.0]))[None]
    base = P.pcrb_rmse(sc, process_noise=0.01)
    with_phi = P.pcrb_rmse(sc, process_noise=0.01, mobile_paths=paths)
    assert np.all(with_phi < base)


def test_uniform_noise_has_no_bound():
    sc = load_scenario("example1", ["noise.distribution=uniform", "epochs=10"])
    res = P.pcrb_summary(sc, process_noise=0.01)
    assert res.rmse_m is None and np.all(np.isnan(res.rmse)) and "undefined" in res.note
    y = sc.anchors.mean(axis=0) + 1.0
    assert P.measurement_information(y, sc.anchors, sigma_p=SP, sigma_s=SS, t0_std=2.0,
                                     distribution="uniform") is None


def test_pcrb_3d_and_process_noise_choice():
    sc = load_scenario("example1", ["pcrb.process_noise=0.05", "epochs=15"])
    assert P.pcrb_summary(sc).process_noise == 0.05
    sc3 = scenario_3d(["pcrb.process_noise=0.05", "epochs=15"])
    r3 = P.pcrb_rmse(sc3)
    assert r3.shape == (15,) and np.all(np.isfinite(r3)) and np.all(r3 > 0)
