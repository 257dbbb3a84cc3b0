"""A validated `Scenario` and how one is made: from a file or a bundled name
(`load_scenario`, `resolve_scenario_path`, `bundled_scenarios`), with "a.b=VALUE"
overrides (`apply_override`, `Scenario.with_overrides`), from a parsed document
(`parse_scenario`, also what a pickled Scenario is rebuilt by in a worker process). The
class and the loader share a module because each needs the other.
"""

from __future__ import annotations

import copy
import tomllib
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .. import estimator_registry
from ..model import anchor_id, mobile_id
from .sections import (
    MobileSpec,
    MultiSpec,
    NavigationSpec,
    NoiseSpec,
    PcrbSpec,
    RegionSpec,
    ScenarioFile,
    TargetEntry,
    TargetSpec,
)
from .validation import (
    ScenarioError,
    _check_finite,
    _check_geometry,
    _convert,
    _estimator_section,
)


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

