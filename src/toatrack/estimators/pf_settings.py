"""The settings of the particle filter (the `[estimator.pf]` table), apart from the
filter so that its table reads on its own."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from .sdp_settings import SdpSettings


class PfSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """[estimator.pf]: the exact-likelihood particle filter."""

    particles: Annotated[int, msgspec.Meta(
        ge=10, le=1_000_000, description="number of particles")] = 2000
    process_noise: Annotated[
        Annotated[float, msgspec.Meta(gt=0)] | Literal["pcrb"],
        msgspec.Meta(description="target CV process noise PSD (m^2/s^3); \"pcrb\": the "
                     "PCRB's (pcrb.process_noise, or the Kalman baseline's tuned value), so "
                     "the filter's motion prior is the bound's")] = "pcrb"
    mobile_process_noise: Annotated[float, msgspec.Meta(
        ge=0, description="random-walk PSD (m^2/s) of each mobile around its commanded "
        "motion; 0 = it moves exactly as commanded (the simulated vehicle) and its own TOAs "
        "are not evaluated")] = 0.0
    initial_velocity_std: Annotated[float, msgspec.Meta(
        gt=0, description="target velocity prior std at a (re)start (m/s), the PCRB's "
        "prior")] = 1.0
    initial_spread: Annotated[float, msgspec.Meta(
        gt=0, description="a (re)start's length scale (m): the first step of its search "
        "for the likelihood's modes, and half the largest std of a proposal component; "
        "the position prior is flat (weights likelihood / proposal)")] = 1.5
    resample_threshold: Annotated[float, msgspec.Meta(
        gt=0, le=1, description="resample (systematic) when the effective sample size "
        "falls below this fraction of the particles")] = 0.5
    quadrature_points: Annotated[int, msgspec.Meta(
        ge=4, le=256, description="nodes of the emission-time quadrature per particle "
        "and emitter (half on each side of the integrand's mode)")] = 16
    newton_steps: Annotated[int, msgspec.Meta(
        ge=1, le=50, description="Newton steps to the mode of the emission-time integrand")
    ] = 4
    gate_chi2: Annotated[float, msgspec.Meta(
        gt=0, description="the SDP fix is outside the cloud when its squared Mahalanobis "
        "distance to the particle mean (particle covariance + sdp_fix_std^2 I) exceeds "
        "this; then the track is tested (see lost_prior)")] = 9.0
    sdp_fix_std: Annotated[float, msgspec.Meta(
        gt=0, description="std assumed for the SDP fix in the gate (m)")] = 1.0
    lost_prior: Annotated[float, msgspec.Meta(
        gt=0, lt=1, description="prior probability per epoch that the track is lost: the "
        "odds of the Bayes factor between the prediction and a fresh start at the SDP fix "
        "(flat over the anchors' bounding box)")] = 1e-3
    lost_epochs: Annotated[int, msgspec.Meta(
        ge=1, description="epochs in a row with the SDP fix outside the gate after which the "
        "filter restarts from it whatever the Bayes factor says")] = 4
    sdp: Annotated[SdpSettings | None, msgspec.Meta(
        description="settings of the WMMA SDP anchor; none: the scenario's "
        "[estimator.sdp] (copied by the scenario hook), else the SDP defaults")] = None
