"""Scenario files: TOML, validated on load, every error naming the field at fault.

A scenario is everything a run needs: the network (anchors), the target's trajectory,
the mobile sensors, the noise, the estimator and navigation settings, and the seed.
The paper leaves many of these open; the bundled `example1` .. `example5` write each
choice down with a comment.

    sc = load_scenario("example1", overrides=["noise.multipath_db=14"])
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .model import anchor_id, mobile_id

TRAJECTORIES = ("sinusoid", "cubic", "semicircle", "waypoints")
DISTRIBUTIONS = ("half-normal", "uniform")
NAV_MODES = ("capture", "keep-distance")
DELTA_READINGS = ("los-rotation", "heading-relative")
JOINT_RELAXATIONS = ("paper", "psd")


class ScenarioError(ValueError):
    """A scenario file or override is wrong; the message starts with the field's path."""

    def __init__(self, field_path: str, why: str, source: str = ""):
        self.field = field_path
        self.why = why
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field_path}: {why}")


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class TargetSpec:
    trajectory: str
    start: np.ndarray
    speed: float  # m/s along the path
    heading: float  # rad, main direction of travel (sinusoid, cubic)
    amplitude: float = 0.0  # sinusoid: lateral amplitude (m)
    wavelength: float = 1.0  # sinusoid: along-track period (m)
    cubic_coefficient: float = 0.0  # cubic: lateral offset = c3 * s^3 - c1 * s
    cubic_linear: float = 0.0
    cubic_span: float = 1.0  # cubic: s is normalised by this length (m)
    center: np.ndarray | None = None  # semicircle
    waypoints: np.ndarray | None = None  # waypoints (start is waypoints[0])


@dataclass(frozen=True)
class MobileSpec:
    start: np.ndarray
    max_speed: float  # m/s


@dataclass(frozen=True)
class NoiseSpec:
    multipath_db: float  # 1/sigma_p^2 in dB: sigma_p^2 = 10^(-db/10), relative to distance
    sensing_db: float  # 1/sigma_s^2 in dB: sigma_s^2 = 10^(-db/10), in metres^2
    distribution: str  # "half-normal" (Gaussian family) or "uniform"
    emission_time_std: float  # std of the unknown emission time offset (s)

    @property
    def sigma_p(self) -> float:
        return float(10.0 ** (-self.multipath_db / 20.0))

    @property
    def sigma_s(self) -> float:
        return float(10.0 ** (-self.sensing_db / 20.0))


@dataclass(frozen=True)
class EstimatorSpec:
    box_halfwidth: float  # target prediction box half-width per axis (m); 0 disables
    mobile_box_halfwidth: float  # mobile prediction box half-width per axis (m); 0 disables
    iterations: int  # WMMA solves per epoch
    weight_floor: float  # distances below this (m) are clamped in the weights (28)
    velocity_smoothing: float  # 1 = raw finite difference, smaller = exponential smoothing
    joint_relaxation: str  # "paper" (eq. 23) or "psd" (one joint PSD block)
    min_anchors: int  # fewer anchor samples for an emitter -> no solve for it
    kalman_process_noise: float | None  # target CV process noise PSD (m^2/s^3); None = tuned
    kalman_mobile_process_noise: float  # mobile CV process noise PSD around commanded motion
    linear_box: bool = True  # SDP: add the per-axis linear box a <= y <= b to the RLT rows
    trust_radius: float = 10.0  # SDP: y_s, t_s <= (rho network radii)^2 (compact optimum)
    tiebreak: float = 0.0  # SDP: small weight on the sum of per-block residuals (24 as printed: 0)


@dataclass(frozen=True)
class NavigationSpec:
    law: str
    K: float
    mode: str
    distance: float  # keep-distance: the range to hold (m)
    capture_radius: float  # capture: range at which the target counts as caught (m)
    delta: str  # reading of delta in eq. (8)
    range_gain: float  # keep-distance: 1/s of range error corrected per second
    max_lead: float  # |K delta^3| is clamped to this (rad) so the sensor never turns away


@dataclass(frozen=True)
class PcrbSpec:
    process_noise: float | None  # CV process noise PSD for the bound; None = kalman's


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    seed: int
    dimension: int
    signal_speed: float
    epoch_interval: float
    epochs: int
    anchors: np.ndarray  # (N, m)
    target: TargetSpec
    mobiles: tuple[MobileSpec, ...]
    noise: NoiseSpec
    estimator: EstimatorSpec
    navigation: NavigationSpec
    pcrb: PcrbSpec
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def anchor_ids(self) -> list[str]:
        return [anchor_id(i) for i in range(len(self.anchors))]

    @property
    def mobile_ids(self) -> list[str]:
        return [mobile_id(k) for k in range(len(self.mobiles))]

    def anchor_positions(self) -> dict[str, np.ndarray]:
        return {anchor_id(i): self.anchors[i].copy() for i in range(len(self.anchors))}

    def with_overrides(self, overrides: list[str]) -> Scenario:
        raw = copy.deepcopy(self.raw)
        for item in overrides:
            apply_override(raw, item)
        return parse_scenario(raw, source=self.source)


# --------------------------------------------------------------------------- loading


def bundled_scenarios() -> list[str]:
    root = resources.files("toatrack") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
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


def load_scenario(name_or_path: str | Path, overrides: list[str] | None = None) -> Scenario:
    path = resolve_scenario_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("file", f"not valid TOML: {exc}", str(path)) from exc
    for item in overrides or []:
        apply_override(raw, item)
    return parse_scenario(raw, source=str(path))


def apply_override(raw: dict, item: str) -> None:
    """Apply "a.b.c=VALUE" (VALUE is a TOML literal, bare words taken as strings)."""
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(item, "an override reads section.field=value")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    node: Any = raw
    parts = key.split(".")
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


class _Reader:
    """Reads typed fields out of a TOML table and names the path of whatever is wrong."""

    def __init__(self, table: Any, path: str, source: str):
        if not isinstance(table, dict):
            raise ScenarioError(path or "scenario", "must be a table", source)
        self.table = table
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, why: str) -> ScenarioError:
        return ScenarioError(self._name(key), why, self.source)

    def has(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self.error(key, "is required")
            return default
        return self.table[key]

    def number(self, key, default=..., *, low=None, high=None, low_open=False) -> float:
        value = self.get(key, default)
        if value is None and default is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, f"must be a number, got {value!r}")
        value = float(value)
        if not np.isfinite(value):
            raise self.error(key, "must be finite")
        if low is not None and (value <= low if low_open else value < low):
            raise self.error(key, f"must be {'>' if low_open else '>='} {low}, got {value}")
        if high is not None and value > high:
            raise self.error(key, f"must be <= {high}, got {value}")
        return value

    def integer(self, key, default=..., *, low=None, high=None) -> int:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {value!r}")
        if low is not None and value < low:
            raise self.error(key, f"must be >= {low}, got {value}")
        if high is not None and value > high:
            raise self.error(key, f"must be <= {high}, got {value}")
        return value

    def boolean(self, key, default=...) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def string(self, key, default=..., *, choices=None) -> str:
        value = self.get(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def vector(self, key, dim: int, default=...) -> np.ndarray:
        value = self.get(key, default)
        return _as_vector(value, dim, self._name(key), self.source)

    def matrix(self, key, dim: int, *, min_rows=1, default=...) -> np.ndarray:
        value = self.get(key, default)
        name = self._name(key)
        if not isinstance(value, list) or len(value) < min_rows:
            raise ScenarioError(name, f"must be a list of at least {min_rows} points", self.source)
        rows = [_as_vector(v, dim, f"{name}[{i}]", self.source) for i, v in enumerate(value)]
        return np.array(rows, dtype=float)

    def table_of(self, key: str, default=...) -> _Reader:
        value = self.get(key, default)
        return _Reader({} if value is None else value, self._name(key), self.source)

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.error(unknown[0], "unknown field (a typo?)")


def _as_vector(value: Any, dim: int, name: str, source: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != dim:
        raise ScenarioError(name, f"must be a list of {dim} numbers, got {value!r}", source)
    for x in value:
        if isinstance(x, bool) or not isinstance(x, int | float) or not np.isfinite(x):
            raise ScenarioError(name, f"must hold finite numbers, got {value!r}", source)
    return np.array(value, dtype=float)


def parse_scenario(raw: dict, source: str = "") -> Scenario:
    top = _Reader(raw, "", source)
    name = top.string("name")
    description = top.string("description", "")
    seed = top.integer("seed", 0, low=0)
    dim = top.integer("dimension", 2)
    if dim not in (2, 3):
        raise top.error("dimension", f"must be 2 or 3, got {dim}")
    c = top.number("signal_speed", 1.0, low=0.0, low_open=True)
    dt = top.number("epoch_interval", 1.0, low=0.0, low_open=True)
    epochs = top.integer("epochs", low=1, high=1_000_000)

    anchors_t = top.table_of("anchors")
    anchors = anchors_t.matrix("positions", dim, min_rows=dim + 1)
    disabled = anchors_t.get("disabled", [])
    if not isinstance(disabled, list) or not all(
        isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(anchors) for i in disabled
    ):
        raise anchors_t.error("disabled", f"must be a list of anchor indices < {len(anchors)}")
    anchors_t.finish()
    if disabled:
        anchors = np.delete(anchors, sorted(set(disabled)), axis=0)
        if len(anchors) < dim + 1:
            raise anchors_t.error("disabled", f"leaves {len(anchors)} anchors, need >= {dim + 1}")

    target = _parse_target(top.table_of("target"), dim)

    mobiles_raw = top.get("mobiles", [])
    if not isinstance(mobiles_raw, list):
        raise top.error("mobiles", "must be an array of tables ([[mobiles]])")
    mobiles = []
    for k, m in enumerate(mobiles_raw):
        r = _Reader(m, f"mobiles[{k}]", source)
        mobiles.append(MobileSpec(start=r.vector("start", dim),
                                  max_speed=r.number("max_speed", low=0.0, low_open=True)))
        r.finish()

    n = top.table_of("noise")
    noise = NoiseSpec(
        multipath_db=n.number("multipath_db", low=-40, high=200),
        sensing_db=n.number("sensing_db", low=-40, high=200),
        distribution=n.string("distribution", "half-normal", choices=DISTRIBUTIONS),
        emission_time_std=n.number("emission_time_std", 2.0, low=0.0),
    )
    n.finish()

    e = top.table_of("estimator", {})
    kpn = e.get("kalman_process_noise", "auto")
    if kpn == "auto":
        kpn_value = None
    else:
        kpn_value = e.number("kalman_process_noise", low=0.0, low_open=True)
    estimator = EstimatorSpec(
        box_halfwidth=e.number("box_halfwidth", 2.0, low=0.0),
        mobile_box_halfwidth=e.number("mobile_box_halfwidth", 1.0, low=0.0),
        iterations=e.integer("iterations", 2, low=1, high=20),
        weight_floor=e.number("weight_floor", 0.5, low=0.0, low_open=True),
        velocity_smoothing=e.number("velocity_smoothing", 0.5, low=0.0, high=1.0, low_open=True),
        joint_relaxation=e.string("joint_relaxation", "paper", choices=JOINT_RELAXATIONS),
        min_anchors=e.integer("min_anchors", dim + 2, low=dim + 1),
        kalman_process_noise=kpn_value,
        kalman_mobile_process_noise=e.number("kalman_mobile_process_noise", 0.01, low=0.0,
                                             low_open=True),
        linear_box=e.boolean("linear_box", True),
        trust_radius=e.number("trust_radius", 10.0, low=1.0),
        tiebreak=e.number("tiebreak", 0.0, low=0.0),
    )
    e.finish()
    if estimator.min_anchors > len(anchors):
        raise e.error("min_anchors", f"is {estimator.min_anchors} but the scenario has only "
                                     f"{len(anchors)} active anchors")

    v = top.table_of("navigation", {})
    navigation = NavigationSpec(
        law=v.string("law", "cubic", choices=("cubic",)),
        K=v.number("K", 2.0),
        mode=v.string("mode", "capture", choices=NAV_MODES),
        distance=v.number("distance", 4.0, low=0.0),
        capture_radius=v.number("capture_radius", 0.5, low=0.0, low_open=True),
        delta=v.string("delta", "los-rotation", choices=DELTA_READINGS),
        range_gain=v.number("range_gain", 0.5, low=0.0),
        max_lead=v.number("max_lead", 0.785, low=0.0, high=1.5),
    )
    v.finish()

    p = top.table_of("pcrb", {})
    pn = p.get("process_noise", "kalman")
    pcrb = PcrbSpec(process_noise=None if pn == "kalman"
                    else p.number("process_noise", low=0.0, low_open=True))
    p.finish()
    top.finish()

    return Scenario(name=name, description=description, seed=seed, dimension=dim,
                    signal_speed=c, epoch_interval=dt, epochs=epochs, anchors=anchors,
                    target=target, mobiles=tuple(mobiles), noise=noise, estimator=estimator,
                    navigation=navigation, pcrb=pcrb, source=source, raw=copy.deepcopy(raw))


def _parse_target(t: _Reader, dim: int) -> TargetSpec:
    kind = t.string("trajectory", choices=TRAJECTORIES)
    speed = t.number("speed", low=0.0, low_open=True)
    if kind == "waypoints":
        wps = t.matrix("waypoints", dim, min_rows=2)
        spec = TargetSpec(trajectory=kind, start=wps[0].copy(), speed=speed, heading=0.0,
                          waypoints=wps)
    elif kind == "semicircle":
        spec = TargetSpec(trajectory=kind, start=t.vector("start", dim), speed=speed,
                          heading=0.0, center=t.vector("center", dim))
        if np.linalg.norm((spec.start - spec.center)[:2]) <= 0:
            raise t.error("center", "must differ from start in x or y "
                                    "(the radius in the horizontal plane would be zero)")
    else:
        spec = TargetSpec(
            trajectory=kind,
            start=t.vector("start", dim),
            speed=speed,
            heading=t.number("heading", 0.0),
            amplitude=t.number("amplitude", 0.0) if kind == "sinusoid" else 0.0,
            wavelength=t.number("wavelength", 20.0, low=0.0, low_open=True)
            if kind == "sinusoid" else 1.0,
            cubic_coefficient=t.number("cubic_coefficient", 0.0) if kind == "cubic" else 0.0,
            cubic_linear=t.number("cubic_linear", 0.0) if kind == "cubic" else 0.0,
            cubic_span=t.number("cubic_span", 10.0, low=0.0, low_open=True)
            if kind == "cubic" else 1.0,
        )
    t.finish()
    return spec
