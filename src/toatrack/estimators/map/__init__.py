"""The MAP tracker `map` (the default estimator) as a package: see
toatrack.estimators.map_tracker for the method and the registry entry."""

from __future__ import annotations

from .settings import MapSettings
from .tracker import MapTracker

__all__ = ["MapSettings", "MapTracker"]
