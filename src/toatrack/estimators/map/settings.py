"""[estimator.map]: the MAP tracker's settings (one typed table; every field documented).

The policies of the tracker (policies.py) read their own fields of it; the anchoring
SDP's settings are a sub-table copied from the scenario's [estimator.sdp] unless given.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from ..sdp import SdpSettings

_M = msgspec.Meta


class MapSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """[estimator.map]: the MAP tracker (its SDP anchor's settings in [estimator.map.sdp],
    copied from the scenario's [estimator.sdp] unless given)."""

    process_noise: Annotated[
        Annotated[float, _M(gt=0)] | Literal["kalman"],
        _M(description="target CV process noise PSD (m^2/s^3); \"kalman\": the Kalman "
           "baseline's (tuned) value, the one the PCRB uses, times process_noise_scale")
    ] = "kalman"
    process_noise_scale: Annotated[float, _M(gt=0, description=(
        "with process_noise = \"kalman\": the factor on the Kalman's value (1/3: better "
        "than 1 and 1/9 on tuning seeds 1000-1003 of examples 1 and 4 by 0.3-0.5 dB; the "
        "filter's sharper fixes want a stiffer motion model)"))] = 1.0 / 3.0
    mobile_process_noise: Annotated[float, _M(gt=0, description=(
        "mobile position random walk around the commanded motion (m^2/s)"))] = 1e-4
    initial_position_std: Annotated[float, _M(gt=0, description=(
        "std of a track (re)started from an SDP fix (m)"))] = 2.0
    initial_velocity_std: Annotated[float, _M(gt=0, description=(
        "std of a new track's velocity, 0 mean (m/s)"))] = 1.0
    initial_mobile_std: Annotated[float, _M(gt=0, description=(
        "std of the mobiles' known deployment positions (m)"))] = 0.1
    use_phi: Annotated[bool, _M(description=(
        "use the mobiles' TOAs of the target (phi rows)"))] = True
    phi_linearise_ratio: Annotated[float, _M(ge=0, description=(
        "a phi row whose predicted target-mobile distance is below this x the std of "
        "their relative position is statistically linearised under the prediction "
        "(slope and error variance from unscented points) instead of by its Jacobian: a "
        "mobile on the target leaves the direction of y - z undetermined; 0 turns it "
        "off"))] = 3.0
    consistency_memory: Annotated[float, _M(ge=0, le=1, description=(
        "reported covariance: weight of the newest target innovation (NIS / dimension) in "
        "the running consistency scale that multiplies position_cov and the lost-track "
        "and maneuver tests (the fit's curvature under-states the errors of a one-sample "
        "skewed likelihood); 0 turns the scale off (1)"))] = 0.05
    consistency_start: Annotated[float, _M(ge=1, description=(
        "reported covariance: the consistency scale of a fresh or restarted track (its "
        "one-epoch fix's curvature is the least trusted); counts as one innovation"))] = 3.0
    bias_floor: Annotated[bool, _M(description=(
        "reported covariance: add the position error a UWB link's fixed per-run bias "
        "(noise.uwb.bias_std) leaves however long the track averages, bias_std^2 "
        "(U^T U)^-1 over the heard anchors' unit vectors U"))] = True
    iterations: Annotated[int, _M(ge=1, le=100, description=(
        "Gauss-Newton iterations per fit at most"))] = 12
    tolerance: Annotated[float, _M(gt=0, description=(
        "a fit stops when its step is shorter than this (m); that last step is taken "
        "without a new evaluation"))] = 1e-2
    sensing_floor: Annotated[float, _M(gt=0, description=(
        "floor of the sensing std in the likelihood (m): keeps a noise-free scene "
        "well-posed"))] = 1e-4
    glitch_gate: Annotated[float, _M(gt=0, description=(
        "prediction gate: |normal score| of a row's residual at the prediction (its "
        "variance included) above this rejects it"))] = 6.0
    outlier_gate: Annotated[float, _M(gt=0, description=(
        "posterior gate: |normal score| at the MAP above this rejects the row (the worst "
        "first) and the fit resumes"))] = 4.5
    max_rejections: Annotated[int, _M(ge=0, description=(
        "posterior-gate rejections per epoch at most"))] = 3
    lost_fraction: Annotated[float, _M(gt=0, le=1, description=(
        "an emitter whose share of rows failing the prediction or posterior gate exceeds "
        "this is suspected lost: re-started from a prior-free fix (SDP or TDOA) if that "
        "explains more rows"))] = 0.3
    innovation_gate: Annotated[float, _M(gt=0, description=(
        "lost-track test: an emitter whose normalised innovation (the data-only position "
        "fix against the prediction) exceeds this^2 x dimension is suspected lost"))] = 3.5
    maneuver_quantile: Annotated[float, _M(gt=0, le=1, description=(
        "adaptive process noise: when the target's normalised innovation (data-only fix "
        "against the prediction, chi-square with m dof) exceeds this quantile, the "
        "prediction's target covariance is scaled by innovation / m and the MAP refitted "
        "(a turn the CV model missed); 1 turns it off"))] = 0.99
    fit_test: Annotated[float, _M(gt=0, le=1, description=(
        "a fit whose kept rows' truncated squared normal scores at the posterior sum past "
        "their chi-square quantile `fit_test` is suspect: a re-start is tried (a track that "
        "followed its prediction past a manoeuvre, gating the rows that disagree); 1 turns "
        "it off"))] = 0.999
    restart_margin: Annotated[float, _M(ge=0, description=(
        "a suspected track is re-started from a prior-free fix (SDP or TDOA) when that lowers "
        "the rows' truncated squared normal scores by more than this"))] = 8.0
    bias_memory: Annotated[float, _M(gt=0, le=1, description=(
        "link detector: weight of the newest normal score in each link's average"))] = 0.2
    bias_on: Annotated[float, _M(gt=0, description=(
        "link detector: a link whose average normal score exceeds this is left out; 9 "
        "stationary stds of the average at the default memory (1.5 fed back on the 3-D "
        "NLOS room: clean links looked biased next to a pulled track)"))] = 3.0
    flag_early_links: Annotated[bool, _M(description=(
        "link detector: also leave out links with a persistent negative residual "
        "(\"bias\"); off: only a persistent extra range (\"nlos\") is, since a clean link "
        "looks early next to a track that an NLOS link pulls away"))] = False
    max_flagged_share: Annotated[float, _M(ge=0, le=1, description=(
        "link detector: at most this share of an emitter's rows is left out at once (the "
        "links with the largest averages first): a biased track must not talk itself out "
        "of the links that would correct it"))] = 0.25
    bias_off: Annotated[float, _M(ge=0, description=(
        "link detector: a left-out link returns when its average falls below this"))] = 0.5
    receiver_bias_on: Annotated[float, _M(ge=0, description=(
        "receiver monitor: a receiver whose normal scores over the last "
        "`receiver_bias_window` epochs (all its links) sum to more than this x sqrt(count), "
        "a one-sided z-test for a persistent extra range (an insider, a moved anchor, a bad "
        "antenna delay), has its links left out (\"receiver-bias\", within "
        "max_flagged_share) until the sum falls below half of it; 0 turns it off. A +2 m "
        "offset on one of Example 1's anchors is flagged in 12-20 epochs. Off under the uwb "
        "noise model, whose per-link biases and NLOS episodes are persistent by design (on, "
        "it left NLOS links out and raised RMSE up to 1.6x on the UWB rooms)"))] = 4.5
    receiver_bias_window: Annotated[int, _M(ge=2, description=(
        "receiver monitor: epochs of scores it sums"))] = 30
    sdp: Annotated[SdpSettings, _M(description=(
        "the anchoring WMMA SDP's settings (default: the scenario's [estimator.sdp])"))] = \
        msgspec.field(default_factory=SdpSettings)
