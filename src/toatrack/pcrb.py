"""Posterior Cramer-Rao bound (PCRB), eqs. (30)-(34), with the measurement information.

Model of the bound
------------------
* Target state S_j = [y_j, y_j'] (position and velocity, 2-D or 3-D), constant-velocity
  dynamics S_{j+1} = G S_j + N_j, N_j ~ N(0, Q), with G, Q of `estimators.kalman.cv_model`
  and the process-noise PSD q = `scenario.pcrb.process_noise` if set, else the Kalman
  baseline's `resolve_process_noise(scenario)` (the scenario's or the tuned value).
* Prior F0 = diag(I / prior_position_std^2, I / prior_velocity_std^2); defaults 10 m and
  1 m/s (an uninformative start; the measurements dominate after one epoch).
* Tichavsky recursion: F_{j+1} = D22 - D21 (F_j + D11)^-1 D12 with D11 = G^T Q^-1 G,
  D12 = D21^T = -G^T Q^-1, D22 = Q^-1 + J_meas_{j+1}. The printed eq. (33) drops J_meas.
  The first epoch's measurement is added to the prior: F_0 = F0 + J_meas_0.
* J_meas is evaluated along the TRUE target trajectory (the scenario's deterministic path),
  i.e. the expectation over the state is replaced by the state on the path. This is the
  usual practice for a known reference trajectory; it is a bound for that path under the CV
  model's process noise.

Measurement information at one epoch
------------------------------------
In the distance domain the TOA of the target signal at receiver i is
r_i = t0 + d_i + e_i with d_i = |x_i - y|, e_i = d_i n_i + eps_i, n_i = sigma_p |N(0, 1)|
(half-normal multipath, proportional to distance) and eps_i ~ N(0, sigma_s^2). The sum of a
half-normal of scale a = d sigma_p and an independent N(0, sigma_s^2) is exactly a
skew-normal: with w = sqrt(a^2 + sigma_s^2) and lambda = a / (sigma_s w),

    f(e; d) = (2 / w) phi(e / w) Phi(lambda e).

Its scale and skewness depend on d, and that dependence counts in the score:
log p(r | d, t0) = g(r - t0 - d; d) with g = log f, so
    score_t0 = -g_e,    score_d = g_d - g_e.
The 2 x 2 Fisher information of one TOA over (d, t0) is E[score score^T], computed by
numerical integration over e (scipy quad_vec) on a grid of d and interpolated
(`FisherTable`; these per-TOA functions live in noise_info.py, re-exported here). The
chain rule d d_i / d y = u_i = (y - x_i) / d_i maps it onto (y, t0);
the receivers are independent given (y, t0). The unknown emission time t0 is a nuisance
with prior N(., (c emission_time_std)^2), independent across epochs: its prior information
is added to the t0 entry and the Schur complement onto y gives the m x m J_y. The state
information is J_meas = blockdiag(J_y, 0).

`kind="gaussian-surrogate"` replaces the density by the Gaussian of the same mean
d sigma_p sqrt(2/pi) and variance d^2 sigma_p^2 (1 - 2/pi) + sigma_s^2 (both depending on
d). It is NOT a lower bound for an estimator that uses the true likelihood (for a given
variance the Gaussian carries the least information) and is offered only as a labelled
comparison. The default and the reported PCRB is `kind="exact"`.

Mobile sensors: the target signal is also heard by each mobile sensor (phi, eq. 3, same
emission time). `mobile_paths` adds those TOAs with the mobile positions taken as KNOWN:
that can only add information, so the result is an optimistic, still valid lower bound for
estimators that also have to estimate the mobiles. Without `mobile_paths` the bound uses the
anchors only (valid for estimators that ignore phi, e.g. the Kalman baseline).

Uniform noise (Example 5): the density has hard edges whose positions depend on d and t0;
the regularity conditions fail and the Fisher information is infinite/undefined. No bound is
computed: `measurement_information` returns None and the PCRB is NaN / None with a note.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .estimators.kalman import cv_model, resolve_process_noise
from .noise_info import FisherTable as FisherTable  # one TOA's information: noise_info.py
from .noise_info import fisher_table, toa_information_exact, toa_information_gaussian
from .noise_info import log_density as log_density
from .noise_info import residual_scores as residual_scores
from .noise_info import toa_scores as toa_scores
from .trajectories import Trajectory

if TYPE_CHECKING:
    from .scenario import Scenario

KINDS = ("exact", "gaussian-surrogate")
# per-TOA information over (d, t0) at distances d, (N, 2, 2): a FisherTable, or a noise
# model's toa_information (None where that model has no Fisher information)
InformationTable = Callable[[np.ndarray], "np.ndarray | None"]

UNIFORM_NOTE = ("PCRB undefined for uniform noise: the TOA density has hard edges whose "
                "location depends on the state, so the Fisher information is infinite "
                "(regularity conditions fail); no bound is reported")


# --------------------------------------------------------------------------- per epoch


def measurement_information(y: np.ndarray, receivers: np.ndarray, *, sigma_p: float,
                            sigma_s: float, t0_std: float, distribution: str = "half-normal",
                            kind: str = "exact", table: InformationTable | None = None
                            ) -> np.ndarray | None:
    """m x m information about the target position y from one epoch's TOAs.

    receivers: (N, m) known receiver positions (anchors, plus mobiles taken as known).
    t0_std: prior std of the emission time in metres (c * emission_time_std); 0 means t0
    known exactly. The (y, t0) information is accumulated, the prior 1/t0_std^2 added to the
    t0 entry and t0 eliminated by the Schur complement. Returns None for uniform noise
    (Fisher information undefined, see the module docstring).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if distribution == "uniform":
        return None
    if distribution != "half-normal":
        raise ValueError(f"no Fisher information for distribution {distribution!r}")
    y = np.asarray(y, dtype=float)
    x = np.asarray(receivers, dtype=float)
    m = y.shape[0]
    diff = y - x
    d = np.linalg.norm(diff, axis=1)
    u = diff / np.maximum(d, 1e-12)[:, None]
    if kind == "gaussian-surrogate":
        info = toa_information_gaussian(d, sigma_p, sigma_s)
    elif table is not None:
        from_table = table(d)
        if from_table is None:  # a noise model with no Fisher information (see bound_note)
            return None
        info = from_table
    else:
        info = np.array([toa_information_exact(float(di), sigma_p, sigma_s) for di in d])
    full = np.zeros((m + 1, m + 1))
    for ui, ii in zip(u, info, strict=True):
        a = np.zeros((m + 1, 2))
        a[:m, 0] = ui
        a[m, 1] = 1.0
        full += a @ ii @ a.T
    if t0_std <= 0.0:
        return full[:m, :m]
    full[m, m] += 1.0 / t0_std**2
    return full[:m, :m] - np.outer(full[:m, m], full[m, :m]) / full[m, m]


# --------------------------------------------------------------------------- recursion


def pcrb_recursion(G: np.ndarray, Q: np.ndarray, J_meas: list[np.ndarray],
                   F0: np.ndarray) -> list[np.ndarray]:
    """Tichavsky's recursion for the posterior information matrices.

    Returns [F_0, ..., F_{n-1}] with F_0 = F0 + J_meas[0] (the prior plus the first epoch's
    measurement) and F_{j+1} = D22 - D21 (F_j + D11)^-1 D12, D11 = G^T Q^-1 G,
    D12 = D21^T = -G^T Q^-1, D22 = Q^-1 + J_meas[j+1].
    """
    qi = np.linalg.inv(Q)
    qi = 0.5 * (qi + qi.T)
    d11 = G.T @ qi @ G
    d12 = -G.T @ qi
    d21 = d12.T
    out = []
    f = F0 + J_meas[0]
    out.append(0.5 * (f + f.T))
    for jm in J_meas[1:]:
        f = qi + jm - d21 @ np.linalg.solve(f + d11, d12)
        f = 0.5 * (f + f.T)
        out.append(f)
    return out


@dataclass
class PcrbResult:
    kind: str
    rmse: np.ndarray  # (epochs,) sqrt(trace of the position block of F_j^-1), metres
    rmse_m: float | None  # sqrt(mean over epochs of the trace); None if undefined
    process_noise: float
    note: str = ""


def rmse_summary(rmse: np.ndarray) -> float | None:
    """pcrb_rmse_m = sqrt(mean over epochs of trace) from the per-epoch bound; None if NaN."""
    r = np.asarray(rmse, dtype=float)
    if r.size == 0 or not np.all(np.isfinite(r)):
        return None
    return float(math.sqrt(np.mean(r * r)))


def pcrb_summary(scenario: Scenario, kind: str = "exact", *, mobile_paths: np.ndarray | None = None,
                 process_noise: float | None = None, prior_position_std: float = 10.0,
                 prior_velocity_std: float = 1.0, table_points: int = 160) -> PcrbResult:
    """PCRB of the target position along the scenario's true trajectory.

    mobile_paths: optional (K, epochs, m) known mobile positions; adds the phi TOAs (an
    optimistic, still valid bound, see the module docstring). process_noise overrides the
    scenario's choice (scenario.pcrb.process_noise, else resolve_process_noise).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    sc = scenario
    m, n = sc.dimension, sc.epochs
    if process_noise is not None:
        q = float(process_noise)
    elif sc.pcrb.process_noise != "kalman":
        q = float(sc.pcrb.process_noise)
    else:
        q = resolve_process_noise(sc)
    if sc.noise.model == "paper" and sc.noise.distribution == "uniform":
        return PcrbResult(kind, np.full(n, np.nan), None, q, UNIFORM_NOTE)
    traj = Trajectory(sc.target)
    truth = np.array([traj.state(j * sc.epoch_interval)[0] for j in range(n)])
    t0_std = sc.signal_speed * sc.noise.emission_time_std
    paths = None if mobile_paths is None else np.asarray(mobile_paths, dtype=float)
    table: InformationTable | None = None
    note = ""
    if sc.noise.model != "paper":
        # another noise model brings its own per-TOA information (noise_models.py)
        from .noise_models import noise_model_for

        model = noise_model_for(sc.noise)
        note = model.bound_note()
        if kind != "exact" or model.toa_information(np.ones(1)) is None:
            return PcrbResult(kind, np.full(n, np.nan), None, q, note)
        table = model.toa_information
        sp = ss = 1.0  # unused: the model's information replaces the skew-normal table
    else:
        sp, ss = sc.noise.sigma_p, sc.noise.sigma_s
    if kind == "exact" and table is None:
        pts = [sc.anchors] + ([] if paths is None else [paths.reshape(-1, m)])
        allx = np.vstack(pts)
        d_max = float(np.max(np.linalg.norm(truth[:, None, :] - allx[None], axis=2)))
        table = fisher_table(sp, ss, 1.05 * d_max + 1.0, points=table_points)
    j_meas = []
    for j in range(n):
        recv = sc.anchors if paths is None else np.vstack([sc.anchors, paths[:, j, :]])
        jy = measurement_information(truth[j], recv, sigma_p=sp, sigma_s=ss, t0_std=t0_std,
                                     distribution="half-normal" if sc.noise.model != "paper"
                                     else sc.noise.distribution, kind=kind, table=table)
        jm = np.zeros((2 * m, 2 * m))
        jm[:m, :m] = jy
        j_meas.append(jm)
    g, qm = cv_model(m, sc.epoch_interval, q)
    f0 = np.diag([1.0 / prior_position_std**2] * m + [1.0 / prior_velocity_std**2] * m)
    fs = pcrb_recursion(g, qm, j_meas, f0)
    rmse = np.array([math.sqrt(float(np.trace(np.linalg.inv(f)[:m, :m]))) for f in fs])
    if kind != "exact":
        note = ("Gaussian surrogate (same mean and variance): NOT a lower bound, for "
                "comparison only")
    return PcrbResult(kind, rmse, rmse_summary(rmse), q, note)


def pcrb_rmse(scenario: Scenario, kind: str = "exact", **kwargs: Any) -> np.ndarray:
    """Per-epoch PCRB of the target position, shape (epochs,), metres (NaN if undefined)."""
    return pcrb_summary(scenario, kind, **kwargs).rmse


def pcrb_rmse_m(scenario: Scenario, kind: str = "exact", **kwargs: Any) -> float | None:
    """Scalar PCRB sqrt(mean over epochs of trace) for the JSON; None if undefined."""
    return pcrb_summary(scenario, kind, **kwargs).rmse_m
