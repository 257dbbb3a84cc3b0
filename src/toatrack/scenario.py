"""Scenario files: TOML, validated on load, every error naming the field at fault.

A scenario is everything a run needs: the network (anchors), the target's trajectory,
the mobile sensors, the noise, the estimators' settings, navigation, and the seed. The
paper leaves many of these open; the bundled `example1` .. `example5` write each choice
down with a comment.

    sc = load_scenario("example1", overrides=["noise.multipath_db=14"])

Every field, its type, default, bounds and doc is written once, on the msgspec Structs
below; msgspec validates the file and names the path of what is wrong, and the JSON
Schema of the file (docs/schemas/scenario.json) is generated from the same Structs.

The `[estimator]` table holds `min_anchors` (shared by all estimators) and one sub-table
per estimator family, e.g. `[estimator.sdp]`, `[estimator.kalman]`, each validated by the
settings Struct its estimators declare in the registry (estimator_registry.py), so a
plug-in estimator brings its own table. Files written for the first release's flat keys
(`[estimator] box_halfwidth = 2.0`, `kalman_process_noise = "auto"`, ...) still load: each
flat key is moved to the sub-table its registry entry names (`legacy_keys`).
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import msgspec
import numpy as np

from . import estimator_registry
from .model import anchor_id, mobile_id
from .noise_models import UwbNoise


class ScenarioError(ValueError):
    """A scenario file or override is wrong; the message starts with the field's path."""

    def __init__(self, field_path: str, why: str, source: str = ""):
        self.field = field_path
        self.why = why
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field_path}: {why}")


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


# ------------------------------------------------------------------------------ scenario


class Scenario:
    """A validated scenario: the file's sections plus what is derived from them."""

    def __init__(self, file: ScenarioFile, estimator: Any, source: str, raw: dict):
        self.file = file
        self._estimator = estimator  # the [estimator] section; None: not resolved yet
        self.source = source
        self.raw = raw

    @property
    def estimator(self) -> Any:
        """The [estimator] section (the registry-built Struct), resolved on first use: it
        imports every registered estimator (scipy, Clarabel: ~1.8 CPU s), which a process
        that runs none (an anchor, the target, the recorder) must not pay at start. Those
        that run one (fusion, simulate, launch's plan) read it before they start, so a bad
        [estimator] table is still refused before anything runs."""
        if self._estimator is None:
            self._estimator = _estimator_section(self.file, self.source)
        return self._estimator

    # the file's fields, read-only
    @property
    def name(self) -> str:
        return self.file.name

    @property
    def description(self) -> str:
        return self.file.description

    @property
    def seed(self) -> int:
        return self.file.seed

    @property
    def dimension(self) -> int:
        return int(self.file.dimension)

    @property
    def signal_speed(self) -> float:
        return self.file.signal_speed

    @property
    def epoch_interval(self) -> float:
        return self.file.epoch_interval

    @property
    def epochs(self) -> int:
        return self.file.epochs

    @property
    def target(self) -> TargetSpec:
        """The path of the (first) target."""
        return self.file.target if self.file.target is not None else self.file.targets[0].path

    @property
    def targets(self) -> tuple[TargetEntry, ...]:
        """Every target ([[targets]], or the one [target], tagged, every epoch)."""
        if self.file.targets:
            return tuple(self.file.targets)
        return (TargetEntry(path=self.target),)

    @property
    def multi(self) -> MultiSpec:
        return self.file.multi

    @property
    def noise(self) -> NoiseSpec:
        return self.file.noise

    @property
    def navigation(self) -> NavigationSpec:
        return self.file.navigation

    @property
    def pcrb(self) -> PcrbSpec:
        return self.file.pcrb

    @property
    def region(self) -> RegionSpec | None:
        return self.file.region

    @property
    def mobiles(self) -> tuple[MobileSpec, ...]:
        return tuple(self.file.mobiles)

    @cached_property
    def anchors(self) -> np.ndarray:
        """(N, m) positions of the active anchors (disabled ones removed)."""
        spec = self.file.anchors
        keep = [p for i, p in enumerate(spec.positions) if i not in set(spec.disabled)]
        out = np.array(keep, dtype=float)
        out.setflags(write=False)
        return out

    @property
    def anchor_ids(self) -> list[str]:
        return [anchor_id(i) for i in range(len(self.anchors))]

    @property
    def mobile_ids(self) -> list[str]:
        return [mobile_id(k) for k in range(len(self.mobiles))]

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return {anchor_id(i): self.anchors[i].copy() for i in range(len(self.anchors))}

    def estimator_settings(self, name: str) -> Any:
        """The settings Struct of estimator `name` (its registry entry's table)."""
        info = estimator_registry.get(name)
        return None if info.table is None else getattr(self.estimator, info.table)

    def with_overrides(self, overrides: list[str]) -> Scenario:
        raw = copy.deepcopy(self.raw)
        for item in overrides:
            apply_override(raw, item)
        return parse_scenario(raw, source=self.source, estimators=self._estimator is not None)

    def __repr__(self) -> str:
        return f"Scenario({self.name!r}, source={self.source!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        # the [estimator] section's Struct is built at run time from the registry (and a
        # worker process builds its own): pickle the document, validate it again there
        return (parse_scenario, (self.raw, self.source))


# ------------------------------------------------------------------------------ loading


def bundled_scenarios() -> list[str]:
    root = resources.files("toatrack") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A file path (an existing file, or anything ending in .toml), else a bundled name."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        if not p.is_file():
            raise ScenarioError("scenario", f"no such file: {p}")
        return p
    candidate = resources.files("toatrack") / "scenarios" / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise ScenarioError(
            "scenario",
            f"{name_or_path!r} is neither a file nor a bundled scenario "
            f"({', '.join(bundled_scenarios())})",
        )
    return Path(str(candidate))


def load_scenario(name_or_path: str | Path, overrides: list[str] | None = None, *,
                  estimators: bool = True) -> Scenario:
    """The scenario from a file or a bundled name, `overrides` applied, validated (the
    [estimator] table too unless `estimators` is False: see Scenario.estimator)."""
    path = resolve_scenario_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("file", f"not valid TOML: {exc}", str(path)) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError("file", f"cannot read: {exc}", str(path)) from exc
    for item in overrides or []:
        apply_override(raw, item)
    return parse_scenario(raw, source=str(path), estimators=estimators)


def apply_override(raw: dict, item: str) -> None:
    """Apply "a.b.c=VALUE" (VALUE is a TOML literal, bare words taken as strings). A flat
    estimator key of the first release (`estimator.box_halfwidth`) is set in the sub-table
    it moved to (`estimator.sdp.box_halfwidth`)."""
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(item, "an override reads section.field=value")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    parts = key.split(".")
    if len(parts) == 2 and parts[0] == "estimator":
        moved = estimator_registry.legacy_keys().get(parts[1])
        if moved is not None:
            parts = ["estimator", *moved]
    node: Any = raw
    for part in parts[:-1]:
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
            continue
        if not isinstance(node, dict):
            raise ScenarioError(key, f"{part!r} is not a table")
        node = node.setdefault(part, {})
    last = parts[-1]
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = parsed
    elif isinstance(node, dict):
        node[last] = parsed
    else:
        raise ScenarioError(key, "cannot set a field here")


def parse_scenario(raw: dict, source: str = "", *, estimators: bool = True) -> Scenario:
    """Validate a parsed TOML document (a dict) into a Scenario; `estimators` False
    leaves the [estimator] table to its first use (Scenario.estimator)."""
    raw = copy.deepcopy(raw)
    if not isinstance(raw, dict):
        raise ScenarioError("scenario", "must be a table", source)
    _check_finite(raw, "", source)
    file = _convert(raw, ScenarioFile, "", source)
    _check_geometry(file, source)
    sc = Scenario(file, None, source, raw)
    if estimators:
        sc.estimator  # noqa: B018 - resolved now: a bad [estimator] table is refused here
    return sc


# ------------------------------------------------------------------------------ checks


def _dec_hook(tp: type, obj: Any) -> Any:
    if tp is np.ndarray:
        if not isinstance(obj, list) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in obj):
            raise ValueError(f"must be a list of numbers, got {obj!r}")
        return np.array(obj, dtype=float)
    raise NotImplementedError(f"no decoder for {tp}")


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)


def _dotted(path: str) -> str:
    return path[1:] if path.startswith(".") else path


def _convert(obj: Any, tp: Any, prefix: str, source: str) -> Any:
    """msgspec.convert with its error rewritten as a ScenarioError naming the field."""
    try:
        return msgspec.convert(obj, tp, dec_hook=_dec_hook)
    except msgspec.ValidationError as exc:
        m = _AT.match(str(exc))
        msg, path = (m.group("msg"), _dotted(m.group("path") or "")) if m else (str(exc), "")
        full = ".".join(p for p in (prefix, path) if p)
        unknown = re.match(r"Object contains unknown field `(.+)`", msg)
        missing = re.match(r"Object missing required field `(.+)`", msg)
        if unknown:
            full = ".".join(p for p in (full, unknown.group(1)) if p)
            msg = "unknown field (a typo?)"
        elif missing:
            full = ".".join(p for p in (full, missing.group(1)) if p)
            msg = "is required"
        elif msg.startswith(("Invalid enum value", "Invalid value")):
            choices = _choices(tp, path)
            if choices:
                msg = f"{msg}: must be one of {', '.join(map(str, choices))}"
        raise ScenarioError(full or "scenario", _friendly(msg), source) from None


def _friendly(msg: str) -> str:
    msg = msg.replace("Expected `float | null`", "must be a number").replace(
        "Expected `int | null`", "must be an integer")
    msg = msg.replace("Expected `float`", "must be a number").replace(
        "Expected `int`", "must be an integer").replace("Expected `bool`", "must be true or false")
    return msg.replace("Expected `str`", "must be a string").replace(
        "Expected `object`", "must be a table").replace("Expected `array`", "must be a list")


def _choices(tp: Any, path: str) -> list | None:
    """The allowed values of the Literal (or tagged union) at `path` under type `tp`."""
    node = tp
    for part in re.findall(r"[^.\[\]]+", path):
        if part.isdigit():
            args = [a for a in get_args(node) if a is not type(None)]
            node = args[0] if args else node
            continue
        structs = [a for a in (get_args(node) or (node,)) if isinstance(a, type)
                   and issubclass(a, msgspec.Struct)]
        tags = [str(s.__struct_config__.tag) for s in structs if s.__struct_config__.tag]
        if tags and part == structs[0].__struct_config__.tag_field:
            return tags
        hints = {}
        for s in structs:
            hints.update(get_type_hints(s, include_extras=True))
        if part not in hints:
            return None
        node = hints[part]
        while get_origin(node) is Annotated:
            node = get_args(node)[0]
    values: list = []
    for a in (get_args(node) if get_origin(node) is not Literal else (node,)):
        if get_origin(a) is Literal:
            values += list(get_args(a))
    if get_origin(node) is Literal:
        values = list(get_args(node))
    return values or None


def _check_finite(node: Any, path: str, source: str) -> None:
    """Every float of the file is finite (TOML can spell nan and inf)."""
    if isinstance(node, float) and not math.isfinite(node):
        raise ScenarioError(path or "scenario", "must be finite", source)
    if isinstance(node, dict):
        for k, v in node.items():
            _check_finite(v, f"{path}.{k}" if path else str(k), source)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, float) and not math.isfinite(v):
                raise ScenarioError(path, f"must hold finite numbers, got {node!r}", source)
            _check_finite(v, f"{path}[{i}]", source)


def _vec(value: np.ndarray, dim: int, name: str, source: str) -> None:
    if value.shape != (dim,):
        raise ScenarioError(name, f"must be a list of {dim} numbers, got {value.tolist()!r}",
                            source)


def _check_geometry(f: ScenarioFile, source: str) -> None:
    """What one field alone cannot say: lengths against `dimension`, enough anchors."""
    dim = int(f.dimension)
    a = f.anchors
    if len(a.positions) < dim + 1:
        raise ScenarioError("anchors.positions", f"must be a list of at least {dim + 1} points",
                            source)
    for i, p in enumerate(a.positions):
        _vec(p, dim, f"anchors.positions[{i}]", source)
    if any(i >= len(a.positions) for i in a.disabled):
        raise ScenarioError("anchors.disabled",
                            f"must be a list of anchor indices < {len(a.positions)}", source)
    active = len(a.positions) - len(set(a.disabled))
    if active < dim + 1:
        raise ScenarioError("anchors.disabled", f"leaves {active} anchors, need >= {dim + 1}",
                            source)
    for name, t in _target_paths(f, source):
        _check_path(t, dim, name, source)
    for k, m in enumerate(f.mobiles):
        _vec(m.start, dim, f"mobiles[{k}].start", source)
    if f.region is not None:
        _check_region(f.region, dim, source)
    if f.navigation.law == "intercept" and f.navigation.mode != "capture":
        raise ScenarioError("navigation.law", "\"intercept\" is a capture law: it needs "
                            "mode = \"capture\" (keep-distance uses the cubic law)", source)
    n = f.noise
    if n.model == "paper":
        for key in ("multipath_db", "sensing_db"):
            if getattr(n, key) is None:
                raise ScenarioError(f"noise.{key}", "is required (model = \"paper\")", source)
        if n.uwb is not None:
            raise ScenarioError("noise.uwb", "only with model = \"uwb\"", source)
    else:
        for key in ("multipath_db", "sensing_db"):
            if getattr(n, key) is not None:
                raise ScenarioError(f"noise.{key}", f"only with model = \"paper\" (this "
                                    f"scenario's model is {n.model!r})", source)


def _check_waypoint_lists(t: Waypoints, name: str, source: str) -> None:
    """`speeds` has one entry per segment and `pauses` one per waypoint (or none)."""
    n = len(t.waypoints)
    if t.speeds and len(t.speeds) != n - 1:
        raise ScenarioError(f"{name}.speeds", f"must be a list of {n - 1} speeds (one per "
                            f"segment), got {len(t.speeds)}", source)
    if t.pauses and len(t.pauses) != n:
        raise ScenarioError(f"{name}.pauses", f"must be a list of {n} durations (one per "
                            f"waypoint), got {len(t.pauses)}", source)


def _check_region(r: RegionSpec, dim: int, source: str) -> None:
    """Both corners of `dimension` numbers, lower below upper on every axis."""
    _vec(r.lower, dim, "region.lower", source)
    _vec(r.upper, dim, "region.upper", source)
    if not np.all(r.upper > r.lower):
        raise ScenarioError("region.upper", f"must be above region.lower on every axis "
                            f"({r.lower.tolist()} .. {r.upper.tolist()})", source)


def _check_path(t: TargetSpec, dim: int, name: str, source: str) -> None:
    if isinstance(t, Waypoints):
        for i, p in enumerate(t.waypoints):
            _vec(p, dim, f"{name}.waypoints[{i}]", source)
        _check_waypoint_lists(t, name, source)
    else:
        _vec(t.start, dim, f"{name}.start", source)
    if isinstance(t, Semicircle):
        _vec(t.center, dim, f"{name}.center", source)
        if np.linalg.norm((t.start - t.center)[:2]) <= 0:
            raise ScenarioError(f"{name}.center", "must differ from start in x or y (the "
                                "radius in the horizontal plane would be zero)", source)


def _target_paths(f: ScenarioFile, source: str) -> list[tuple[str, TargetSpec]]:
    """[target] or [[targets]] (exactly one of them), each entry's timing checked."""
    w = f.multi.detection.window
    if w is not None and not w[0] < w[1]:
        raise ScenarioError("multi.detection.window", "must be [lo, hi] with lo < hi", source)
    fa = f.multi.detection.false_toas
    if fa[0] > fa[1]:
        raise ScenarioError("multi.detection.false_toas", "must be [min, max], min <= max",
                            source)
    if (f.target is None) == (not f.targets):
        raise ScenarioError("target", "give either [target] or [[targets]]" if f.target is
                            None else "[target] and [[targets]] both given: keep one", source)
    if f.target is not None:
        return [("target", f.target)]
    for k, e in enumerate(f.targets):
        if e.period is not None and abs(e.period / f.epoch_interval
                                        - round(e.period / f.epoch_interval)) > 1e-9:
            raise ScenarioError(f"targets[{k}].period", "must be a whole multiple of "
                                f"epoch_interval ({f.epoch_interval})", source)
        if e.last_epoch is not None and e.last_epoch < e.first_epoch:
            raise ScenarioError(f"targets[{k}].last_epoch", "is before first_epoch", source)
    return [(f"targets[{k}].path", e.path) for k, e in enumerate(f.targets)]


def _estimator_section(f: ScenarioFile, source: str) -> Any:
    """The [estimator] table through the registry's settings Structs (legacy flat keys
    moved to their sub-tables first)."""
    raw = copy.deepcopy(f.estimator)
    for flat, (table, key) in estimator_registry.legacy_keys().items():
        if flat in raw:
            sub = raw.setdefault(table, {})
            if not isinstance(sub, dict):
                continue  # reported by the conversion below
            if key in sub:
                raise ScenarioError(f"estimator.{flat}", f"is also given as "
                                    f"estimator.{table}.{key}: keep one", source)
            sub[key] = raw.pop(flat)
    dim = int(f.dimension)
    raw.setdefault("min_anchors", dim + 2)
    section = _convert(raw, estimator_registry.estimator_section_type(), "estimator", source)
    n = len(f.anchors.positions) - len(set(f.anchors.disabled))
    if section.min_anchors < dim + 1:
        raise ScenarioError("estimator.min_anchors", f"must be >= {dim + 1}, got "
                            f"{section.min_anchors}", source)
    if section.min_anchors > n:
        raise ScenarioError("estimator.min_anchors", f"is {section.min_anchors} but the "
                            f"scenario has only {n} active anchors", source)
    return section


def scenario_schema() -> dict:
    """JSON Schema of a scenario file (the [estimator] table from the registry)."""
    def hook(tp: type) -> dict[str, Any]:
        if tp is np.ndarray:
            return {"type": "array", "items": {"type": "number"}}
        raise NotImplementedError(tp)  # msgspec: an unsupported type

    (schema,), components = msgspec.json.schema_components(
        [ScenarioFile], schema_hook=hook, ref_template="#/$defs/{name}")
    (est,), est_components = msgspec.json.schema_components(
        [estimator_registry.estimator_section_type()], schema_hook=hook,
        ref_template="#/$defs/{name}")
    components.update(est_components)
    components["ScenarioFile"]["properties"]["estimator"] = {
        **est, "description": components["ScenarioFile"]["properties"]["estimator"].get(
            "description", "")}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "toatrack scenario file", **schema, "$defs": components}
