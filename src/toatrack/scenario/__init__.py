"""Scenario files: TOML, validated on load, every error naming the field at fault.

A scenario is everything a run needs: the network (anchors), the target's trajectory,
the mobile sensors, the noise, the estimators' settings, navigation, and the seed. The
paper leaves many of these open; the bundled `example1` .. `example5` write each choice
down with a comment.

    sc = load_scenario("example1", overrides=["noise.multipath_db=14"])

Every field, its type, default, bounds and doc is written once, on the msgspec Structs
of `sections`; msgspec validates the file and names the path of what is wrong, and the
JSON Schema of the file (docs/schemas/scenario.json) is generated from the same Structs.

The `[estimator]` table holds `min_anchors` (shared by all estimators) and one sub-table
per estimator family, e.g. `[estimator.sdp]`, `[estimator.kalman]`, each validated by the
settings Struct its estimators declare in the registry (estimator_registry.py), so a
plug-in estimator brings its own table. Files written for the first release's flat keys
(`[estimator] box_halfwidth = 2.0`, `kalman_process_noise = "auto"`, ...) still load: each
flat key is moved to the sub-table its registry entry names (`legacy_keys`).

The parts: `sections` (the file's tables as Structs), `validation` (conversion with
errors that name the field, `ScenarioError`, the cross-field checks, the [estimator]
table), `loading` (`Scenario`, `load_scenario`, overrides, `parse_scenario`), `schema`
(the file's JSON Schema). Everything is re-exported here: `from toatrack.scenario import
load_scenario`.
"""

from .loading import (
    Scenario,
    apply_override,
    bundled_scenarios,
    load_scenario,
    parse_scenario,
    resolve_scenario_path,
)
from .schema import scenario_schema
from .sections import (
    DELTA_READINGS,
    DISTRIBUTIONS,
    NAV_LAWS,
    NAV_MODES,
    TRAJECTORIES,
    AnchorsSpec,
    Cubic,
    DetectionSpec,
    MobileSpec,
    MultiSpec,
    NavigationSpec,
    NoiseSpec,
    PcrbSpec,
    RegionSpec,
    ScenarioFile,
    Semicircle,
    Sinusoid,
    TargetEntry,
    TargetSpec,
    Waypoints,
    _doc,
    _Section,
    _Trajectory,
)
from .validation import (
    _AT,
    ScenarioError,
    _check_finite,
    _check_geometry,
    _check_path,
    _check_region,
    _check_waypoint_lists,
    _choices,
    _convert,
    _dec_hook,
    _dotted,
    _estimator_section,
    _friendly,
    _target_paths,
    _vec,
)

__all__ = [
    "DELTA_READINGS", "DISTRIBUTIONS", "NAV_LAWS", "NAV_MODES", "TRAJECTORIES", "_AT",
    "AnchorsSpec", "Cubic", "DetectionSpec", "MobileSpec", "MultiSpec", "NavigationSpec",
    "NoiseSpec", "PcrbSpec", "RegionSpec", "Scenario", "ScenarioError", "ScenarioFile",
    "Semicircle", "Sinusoid", "TargetEntry", "TargetSpec", "Waypoints", "_Section",
    "_Trajectory", "_check_finite", "_check_geometry", "_check_path", "_check_region",
    "_check_waypoint_lists", "_choices", "_convert", "_dec_hook", "_doc", "_dotted",
    "_estimator_section", "_friendly", "_target_paths", "_vec", "apply_override",
    "bundled_scenarios", "load_scenario", "parse_scenario", "resolve_scenario_path",
    "scenario_schema",
]
