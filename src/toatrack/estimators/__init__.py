"""Estimators, selectable by name through the registry (registry.py).

    est = for_scenario(scenario, "wmma")          # settings from [estimator.sdp]
    est = make_estimator("kalman", setup)         # a TrackerSetup you built yourself
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import Estimator, TrackerSetup
from .registry import (
    EstimatorInfo,
    default_name,
    default_study,
    get,
    infos,
    make,
    names,
    register,
    resolved,
)

if TYPE_CHECKING:
    from ..scenario import Scenario


def make_estimator(name: str, setup: TrackerSetup) -> Estimator:
    """Estimator `name` on a setup whose `settings` is that estimator's settings Struct."""
    return get(name).factory(setup)


def for_scenario(scenario: Scenario, name: str) -> Estimator:
    """Estimator `name` set up for `scenario`: its settings from the scenario's table, the
    scenario hook applied (the Kalman process noise searched on tuning seeds if "auto").
    The simulator and fusion both build their estimators here, so they run the very same
    object."""
    return make(name, scenario)


__all__ = ["Estimator", "EstimatorInfo", "TrackerSetup", "default_name", "default_study",
           "for_scenario", "get", "infos", "make_estimator", "names", "register", "resolved"]
