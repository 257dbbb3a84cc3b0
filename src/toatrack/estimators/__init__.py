"""Estimators selectable by name: make_estimator("wmma", setup)."""

from __future__ import annotations

from .base import Estimator, TrackerSetup

ESTIMATOR_NAMES = ("kalman", "mma", "mma-joint", "wmma", "wmma-separate")


def make_estimator(name: str, setup: TrackerSetup) -> Estimator:
    if name == "kalman":
        from .kalman import KalmanTracker

        return KalmanTracker(setup)
    if name in ("mma", "mma-joint", "wmma", "wmma-separate"):
        from .sdp import SdpTracker

        st = setup.settings
        return SdpTracker(setup, variant=name, linear_box=st.linear_box,
                          trust_radius=st.trust_radius, tiebreak=st.tiebreak)
    raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATOR_NAMES)}")


__all__ = ["ESTIMATOR_NAMES", "Estimator", "TrackerSetup", "for_scenario", "make_estimator"]


def for_scenario(scenario, name: str) -> Estimator:
    """The estimator `name` set up for `scenario` (the Kalman process noise resolved,
    searched on tuning seeds if the scenario says "auto"). Simulator and fusion both
    build their estimators here, so they run the very same object."""
    setup = TrackerSetup.from_scenario(scenario)
    if name == "kalman":
        from .kalman import KalmanTracker, resolve_process_noise

        return KalmanTracker(setup, process_noise=resolve_process_noise(scenario))
    return make_estimator(name, setup)
