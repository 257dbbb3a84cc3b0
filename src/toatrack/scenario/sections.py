"""The tables of a scenario file, as msgspec Structs: the target's trajectories, the
anchors, mobile sensors, noise, navigation, region, bound, the many-target tables, and
`ScenarioFile`, the whole file. Every field's type, default, bounds and doc is written
once here: msgspec validates the file against these Structs and the JSON Schema
(docs/schemas/scenario.json) is generated from them. Its own module because it is the
file's data, which the loading and the checks build on and the physics reads.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from ..noise_models import UwbNoise


def _doc(text: str, **constraints: Any) -> msgspec.Meta:
    return msgspec.Meta(description=text, **constraints)


class _Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """A table of the scenario file."""


# ------------------------------------------------------------------------------ target
# A vector or a point is written `np.ndarray` here: the file holds a list of numbers,
# `_dec_hook` turns it into a float array (checked finite), `Scenario._check` checks its
# length against the scenario's dimension.


class _Trajectory(_Section, frozen=True, tag_field="trajectory"):
    """The target's path (`trajectory` names the shape; each shape has its own fields)."""

    speed: Annotated[float, _doc("speed along the path (m/s)", gt=0)]

    @property
    def kind(self) -> str:
        return str(type(self).__struct_config__.tag)


class Sinusoid(_Trajectory, tag="sinusoid", frozen=True, kw_only=True):
    """Along `heading` from `start`, with a sinusoidal lateral offset."""

    start: Annotated[np.ndarray, _doc("start position (m)")]
    heading: Annotated[float, _doc("main direction of travel (rad, from +x)")] = 0.0
    amplitude: Annotated[float, _doc("lateral amplitude (m)")] = 0.0
    wavelength: Annotated[float, _doc("along-track period (m)", gt=0)] = 20.0


class Cubic(_Trajectory, tag="cubic", frozen=True, kw_only=True):
    """Along `heading` from `start`, lateral offset L (c3 xi^3 - c1 xi), xi = s/L - 1/2."""

    start: Annotated[np.ndarray, _doc("start position (m)")]
    heading: Annotated[float, _doc("main direction of travel (rad, from +x)")] = 0.0
    cubic_coefficient: Annotated[float, _doc("c3 of the lateral offset")] = 0.0
    cubic_linear: Annotated[float, _doc("c1 of the lateral offset")] = 0.0
    cubic_span: Annotated[float, _doc("L: the along-track length s is normalised by (m)",
                                      gt=0)] = 10.0


class Semicircle(_Trajectory, tag="semicircle", frozen=True, kw_only=True):
    """Counter-clockwise around `center` from `start` (keeps circling after half a turn)."""

    start: Annotated[np.ndarray, _doc("start position (m)")]
    center: Annotated[np.ndarray, _doc("centre of the circle (m); its height in 3-D")]


class Waypoints(_Trajectory, tag="waypoints", frozen=True, kw_only=True):
    """Straight segments through the waypoints at constant speed, then at rest. Optional
    per-segment `speeds` (speed changes) and per-waypoint `pauses` (stops; a waypoint
    that goes back the way it came is a reversal)."""

    waypoints: Annotated[list[np.ndarray], _doc("points to pass (m); the first is the start",
                                                min_length=2)]
    speeds: Annotated[list[Annotated[float, msgspec.Meta(gt=0)]], _doc(
        "speed of each segment (m/s), one per segment; empty: `speed` on every one")] = []
    pauses: Annotated[list[Annotated[float, msgspec.Meta(ge=0)]], _doc(
        "rest at each waypoint (s), one per waypoint (the first: a delayed start); "
        "empty: none")] = []

    @property
    def start(self) -> np.ndarray:
        return self.waypoints[0]


TargetSpec = Sinusoid | Cubic | Semicircle | Waypoints
TRAJECTORIES = ("sinusoid", "cubic", "semicircle", "waypoints")


# ------------------------------------------------------------------------------ sections


class AnchorsSpec(_Section, frozen=True, kw_only=True):
    """The fixed receivers at known positions."""

    positions: Annotated[list[np.ndarray], _doc("anchor positions (m), at least dimension + 1",
                                                min_length=3)]
    disabled: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]],
                        _doc("indices of anchors switched off (their ids shift down)")] = []


class MobileSpec(_Section, frozen=True, kw_only=True):
    """A mobile sensor: where it is deployed and how fast it can go."""

    start: Annotated[np.ndarray, _doc("deployment position (m), known to the estimators")]
    max_speed: Annotated[float, _doc("top speed (m/s)", gt=0)]


DISTRIBUTIONS = ("half-normal", "uniform")


class NoiseSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The TOA noise. `model = "paper"`: eqs. (1)-(3), multipath proportional to distance
    plus sensing noise; `model = "uwb"`: the link model fitted to real UWB hardware, its
    parameters in the `[noise.uwb]` sub-table (noise_models.UwbNoise)."""

    multipath_db: Annotated[Annotated[float, msgspec.Meta(ge=-40, le=200)] | None, _doc(
        "paper model: 1/sigma_p^2 in dB, sigma_p^2 = 10^(-dB/10) the multipath's variance "
        "relative to distance (required there)")] = None
    sensing_db: Annotated[Annotated[float, msgspec.Meta(ge=-40, le=200)] | None, _doc(
        "paper model: 1/sigma_s^2 in dB, sigma_s^2 = 10^(-dB/10) m^2 (required there)")] = None
    distribution: Annotated[Literal["half-normal", "uniform"],
                            _doc("paper model: half-normal multipath + Gaussian sensing (the "
                                 "paper's Gaussian examples), or uniform both of the same "
                                 "variance (Example 5)")] = "half-normal"
    emission_time_std: Annotated[float, _doc("std of the unknown emission time offset (s)",
                                             ge=0)] = 2.0
    model: Annotated[Literal["paper", "uwb"], _doc(
        "\"paper\" (Xu, Ding, Dasgupta 2013) or \"uwb\" (fitted to the UTIL dataset's "
        "DW1000 recordings, see [noise.uwb])")] = "paper"
    uwb: Annotated[UwbNoise | None, _doc("uwb model: its parameters (defaults: the fit)")] = None

    @property
    def sigma_p(self) -> float:
        if self.multipath_db is None:
            raise ValueError(f"the {self.model} noise model has no multipath level sigma_p")
        return float(10.0 ** (-self.multipath_db / 20.0))

    @property
    def sigma_s(self) -> float:
        if self.sensing_db is None:
            raise ValueError(f"the {self.model} noise model has no sensing level sigma_s")
        return float(10.0 ** (-self.sensing_db / 20.0))


NAV_MODES = ("capture", "keep-distance")
NAV_LAWS = ("cubic", "intercept")
DELTA_READINGS = ("los-rotation", "heading-relative")


class NavigationSpec(_Section, frozen=True, kw_only=True):
    """The navigation law (the paper's cubic law (8), or intercept) and the discrete
    controller's safeguards (README, navigation.py)."""

    law: Annotated[Literal["cubic", "intercept"], _doc(
        "\"cubic\": the paper's law (8)/(10); \"intercept\" (capture mode only): full speed "
        "towards the meeting point predicted from the estimate's position, velocity and "
        "covariance, which captures at the physical limit on exact estimates")] = "cubic"
    K: Annotated[float, _doc("gain of psi = sigma + K delta^3")] = 2.0
    mode: Annotated[Literal["capture", "keep-distance"], _doc("capture the target, or "
                                                              "hold `distance` to it")] = "capture"
    distance: Annotated[float, _doc("keep-distance: the range to hold (m)", ge=0)] = 4.0
    capture_radius: Annotated[float, _doc("range at which the target counts as caught (m)",
                                          gt=0)] = 0.5
    delta: Annotated[Literal["los-rotation", "heading-relative"],
                     _doc("reading of delta in eq. (8)")] = "los-rotation"
    range_gain: Annotated[float, _doc("keep-distance: range error corrected per second (1/s)",
                                      ge=0)] = 0.5
    max_lead: Annotated[float, _doc("|K delta^3| is clamped to this (rad)", ge=0,
                                    le=1.5)] = 0.785
    intercept_sigmas: Annotated[float, _doc(
        "intercept: aim within capture_radius less this many standard deviations of the "
        "target estimate along the line of sight (estimators that give a covariance)",
        ge=0)] = 1.0
    intercept_accel: Annotated[float, _doc(
        "intercept: the target's expected acceleration (m/s^2), the process noise of the "
        "navigator's filter on the tracker's velocity (larger: trusts it more; 1000 "
        "leaves it unfiltered; benchmarks/capture.py --set measures it)", gt=0)] = 0.05
    intercept_horizon: Annotated[float, _doc(
        "intercept: the longest prediction of the target trusted (s); a target not "
        "catchable under the prediction is chased towards its position this far ahead",
        gt=0)] = 60.0
    coast_s: Annotated[float, _doc(
        "the navigator service's dead reckoning while no estimate comes (fusion down, "
        "frozen or restarting): it keeps commanding on the last estimate's constant-velocity "
        "prediction and its own commands for at most this long (s of scenario time), then "
        "the mobiles hold their last velocity; 0 turns it off. The offline simulator never "
        "lacks an estimate", ge=0)] = 20.0


class RegionSpec(_Section, frozen=True, kw_only=True):
    """Where the target can plausibly be (a box): trackers check restarts against it.
    Without it, `TrackerSetup.region` is the anchors' bounding box plus a margin
    (estimators/base.py, `default_region`)."""

    lower: Annotated[np.ndarray, _doc("lower corner (m), one number per axis")]
    upper: Annotated[np.ndarray, _doc("upper corner (m), above `lower` on every axis")]


class PcrbSpec(_Section, frozen=True, kw_only=True):
    """The posterior Cramer-Rao bound's motion model."""

    process_noise: Annotated[
        Annotated[float, msgspec.Meta(gt=0)] | Literal["kalman"],
        _doc("CV process noise PSD (m^2/s^3) of the bound; \"kalman\": the Kalman "
             "baseline's (tuned) value")] = "kalman"


# ------------------------------------------------------------------------------ many targets
# (issue 18: the multi-target layer, toatrack.multi; one `[target]` stays the default)


class TargetEntry(_Section, frozen=True, kw_only=True):
    """One target of `[[targets]]`: its path, when it emits, whether its TOAs carry its id."""

    path: Annotated[TargetSpec, _doc("its trajectory ([targets.path], as [target])")]
    period: Annotated[Annotated[float, msgspec.Meta(gt=0)] | None, _doc(
        "seconds between its emissions, a whole multiple of epoch_interval (default: "
        "every epoch)")] = None
    tagged: Annotated[bool, _doc(
        "its TOAs carry its id (an RTLS tag); false: an anonymous emitter, the paper's "
        "setting, whose TOAs the tracker must associate")] = True
    first_epoch: Annotated[int, _doc("epoch of its first emission", ge=0)] = 0
    last_epoch: Annotated[Annotated[int, msgspec.Meta(ge=0)] | None, _doc(
        "epoch of its last emission (default: the run's last)")] = None


class DetectionSpec(_Section, frozen=True, kw_only=True):
    """Missed detections and false TOAs per receiver (the multi-target measurement layer)."""

    probability: Annotated[float, _doc(
        "probability that a receiver hears a target's emission", gt=0, le=1)] = 1.0
    false_toas: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], _doc(
        "[min, max] false TOAs per receiver per epoch (uniform integer)", min_length=2,
        max_length=2)] = msgspec.field(default_factory=lambda: [0, 0])
    window: Annotated[Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)] | None,
                      _doc("[lo, hi] (s, from the epoch's nominal time) where false TOAs fall "
                           "uniformly (default: +-3 emission-time stds, plus the anchors' "
                           "bounding-box diagonal / c)")] = None


class MultiSpec(_Section, frozen=True, kw_only=True):
    """`[multi]`: the multi-target layer (measurement, scoring, tracker bank)."""

    detection: DetectionSpec = msgspec.field(default_factory=DetectionSpec)
    gospa_cutoff: Annotated[float, _doc("GOSPA cut-off distance c (m); p = 2, alpha = 2",
                                        gt=0)] = 5.0
    tracker: Annotated[dict[str, Any], _doc(
        "the tracker bank's settings (toatrack.multi.settings.BankSettings)")] = {}


class ScenarioFile(_Section, frozen=True, kw_only=True):
    """The whole file (its JSON Schema is docs/schemas/scenario.json)."""

    name: Annotated[str, _doc("short name")]
    description: Annotated[str, _doc("one line")] = ""
    seed: Annotated[int, _doc("noise seed of run 0 (run r uses seed + r)", ge=0)] = 0
    dimension: Annotated[Literal[2, 3], _doc("2 or 3")] = 2
    signal_speed: Annotated[float, _doc("c (m/s); 1 = the paper's distance domain", gt=0)] = 1.0
    epoch_interval: Annotated[float, _doc("dT between emissions (s)", gt=0)] = 1.0
    epochs: Annotated[int, _doc("epochs per run", ge=1, le=1_000_000)]
    anchors: AnchorsSpec
    target: Annotated[TargetSpec | None, _doc(
        "the target's path (one target); or [[targets]]")] = None
    targets: Annotated[list[TargetEntry], _doc(
        "several targets ([[targets]], instead of [target])")] = []
    multi: MultiSpec = msgspec.field(default_factory=MultiSpec)
    mobiles: Annotated[list[MobileSpec], _doc("mobile sensors ([[mobiles]])")] = []
    noise: NoiseSpec
    estimator: Annotated[dict[str, Any], _doc(
        "min_anchors, and one sub-table per estimator family ([estimator.sdp], "
        "[estimator.kalman], ...): see the estimator registry")] = {}
    navigation: NavigationSpec = msgspec.field(default_factory=NavigationSpec)
    pcrb: PcrbSpec = msgspec.field(default_factory=PcrbSpec)
    region: Annotated[RegionSpec | None, _doc(
        "the target's plausible region (a box); none: the anchors' bounding box plus a "
        "margin")] = None

