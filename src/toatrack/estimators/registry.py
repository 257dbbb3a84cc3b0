"""The estimator registry (estimator_registry.py, below the scenario that reads it, holds
the entries and re-exported here) and the two steps that build an estimator for a
scenario: `resolved` (every listed estimator's scenario hook applied once) and `make`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..estimator_registry import (
    BUILTIN_PACKAGE,
    ENTRY_POINT_GROUP,
    EstimatorInfo,
    default_name,
    default_study,
    estimator_section_type,
    get,
    infos,
    legacy_keys,
    names,
    register,
)
from .base import Estimator, TrackerSetup

if TYPE_CHECKING:
    from ..scenario import Scenario


def make(name: str, scenario: Scenario) -> Estimator:
    """Estimator `name` set up for `scenario`, its settings from the scenario's table with
    the scenario hook applied (e.g. the Kalman process noise searched if "auto").
    The simulator and fusion both build their estimators here."""
    info = get(name)
    sc = resolved(scenario, [name])
    settings = sc.estimator_settings(name)
    return info.factory(TrackerSetup.from_scenario(sc, settings))


def resolved(scenario: Scenario, estimators: list[str]) -> Scenario:
    """The scenario with every listed estimator's hook applied once (so worker
    processes, which get this scenario, agree and do not repeat a search)."""
    overrides = []
    for name in estimators:
        info = get(name)
        if info.resolve is None or info.table is None:
            continue
        for key, value in info.resolve(scenario).items():
            overrides.append(f"estimator.{info.table}.{key}={value!r}")
    return scenario.with_overrides(overrides) if overrides else scenario


__all__ = ["BUILTIN_PACKAGE", "ENTRY_POINT_GROUP", "EstimatorInfo", "default_name",
           "default_study", "estimator_section_type", "get", "infos", "legacy_keys", "make",
           "names", "register", "resolved"]
