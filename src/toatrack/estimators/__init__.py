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

        return SdpTracker(setup, variant=name)
    raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(ESTIMATOR_NAMES)}")


__all__ = ["ESTIMATOR_NAMES", "Estimator", "TrackerSetup", "make_estimator"]
