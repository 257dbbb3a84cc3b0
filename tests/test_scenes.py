"""The scene generator (toatrack.scenes), the `[region]` table and TrackerSetup.region,
and the waypoint paths with stops and speed changes it draws."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from toatrack.estimators.base import (
    REGION_MARGIN_FRACTION,
    REGION_MARGIN_MIN_M,
    TrackerSetup,
    default_region,
)
from toatrack.scenario import ScenarioError, load_scenario, parse_scenario
from toatrack.scenes import (
    EVAL_SEEDS,
    FAMILIES,
    GDOP_LIMIT,
    TUNING_SEEDS,
    SceneError,
    gdop,
    generate,
    main,
    observability,
    to_toml,
)
from toatrack.trajectories import Trajectory

SEEDS = [TUNING_SEEDS[0], TUNING_SEEDS[1], TUNING_SEEDS[2], EVAL_SEEDS[0], EVAL_SEEDS[1]]


def _path(sc) -> np.ndarray:
    traj = Trajectory(sc.target)
    return np.array([traj.state(j * sc.epoch_interval)[0] for j in range(sc.epochs)])


def test_seed_ranges_are_disjoint_and_written_down():
    assert len(TUNING_SEEDS) >= 1000 and len(EVAL_SEEDS) >= 1000
    assert not set(TUNING_SEEDS) & set(EVAL_SEEDS)
    assert {"open-field", "ring", "sparse", "hall3d", "corridor", "l-room"} <= set(FAMILIES)


@pytest.mark.parametrize("family", FAMILIES)
def test_generation_is_a_pure_function_of_family_and_seed(family):
    a, b = generate(family, EVAL_SEEDS[3]), generate(family, EVAL_SEEDS[3])
    assert a.raw == b.raw
    assert generate(family, EVAL_SEEDS[4]).raw != a.raw
    assert a.name == f"{family}-{EVAL_SEEDS[3]}"


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_validates_and_its_target_is_observable(family):
    """A validated Scenario; the target stays inside its region (the given one, else the
    default) at every epoch; the anchors' geometry bounds the GDOP at every epoch; more
    anchors than the estimators' minimum; run seeds away from the Kalman tuning seeds."""
    for seed in SEEDS:
        sc = generate(family, seed)
        obs = observability(sc)
        assert obs.ok, (seed, obs)
        path = _path(sc)
        lo, hi = TrackerSetup.from_scenario(sc, estimator="map").region
        assert np.all((path >= lo) & (path <= hi)), seed
        assert max(gdop(sc.anchors, y) for y in path) <= GDOP_LIMIT[sc.dimension]
        assert len(sc.anchors) >= sc.estimator.min_anchors >= sc.dimension + 2
        assert not 1000 <= sc.seed <= 1009 + 1000
        for m in sc.mobiles:  # faster than the target: capture is possible
            assert m.max_speed > sc.target.speed


def test_family_traits():
    """Sparse has 4-6 anchors; the hall is 3-D with anchors at two heights, the target
    carried at walking height; walled families write their region."""
    for seed in SEEDS:
        assert 4 <= len(generate("sparse", seed).anchors) <= 6
        hall = generate("hall3d", seed)
        z = np.unique(hall.anchors[:, 2])
        assert hall.dimension == 3 and len(z) == 2
        assert z[1] - z[0] > 1.5  # well apart: the vertical axis is resolved
        assert 0.5 < _path(hall)[:, 2].min() and _path(hall)[:, 2].max() < 2.0  # carried
        assert generate("corridor", seed).region is not None
        assert generate("l-room", seed).region is not None
        assert generate("open-field", seed).region is None


def test_the_families_vary_what_the_issue_asks_for():
    """Over 40 scenes: both noise models (the UWB one with NLOS episodes), 0, 1 and 2
    mobiles, capture and keep-distance, stops, speed changes and reversals."""
    scenes = [generate(f, s) for f in FAMILIES for s in EVAL_SEEDS[10:17]]
    models = {sc.noise.model for sc in scenes}
    assert models == {"paper", "uwb"}
    assert any(sc.noise.model == "uwb" and sc.noise.uwb.nlos_start_probability > 0
               for sc in scenes)
    assert {len(sc.mobiles) for sc in scenes} == {0, 1, 2}
    assert {sc.navigation.mode for sc in scenes if sc.mobiles} == {"capture", "keep-distance"}
    wps = [sc.target for sc in scenes if sc.target.kind == "waypoints"]
    assert any(t.pauses for t in wps) and any(t.speeds for t in wps)
    reversals = 0
    for t in wps:
        p = np.array(t.waypoints)[:, :2]
        d = np.diff(p, axis=0)
        cos = np.sum(d[1:] * d[:-1], axis=1) / np.maximum(
            np.linalg.norm(d[1:], axis=1) * np.linalg.norm(d[:-1], axis=1), 1e-9)
        reversals += int(np.sum(cos < -0.99))
    assert reversals > 0


def test_unknown_family_and_bad_seed():
    with pytest.raises(SceneError, match="choose from"):
        generate("moon", 1)
    with pytest.raises(SceneError):
        generate("ring", -1)


def test_toml_round_trip_and_cli(tmp_path, capsys):
    """The file the CLI writes loads as the same scenario, and edits to it take effect."""
    out = tmp_path / "scene.toml"
    assert main(["l-room", "--seed", str(EVAL_SEEDS[2]), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# l-room-")
    sc = load_scenario(out)
    assert sc.raw == generate("l-room", EVAL_SEEDS[2]).raw
    assert to_toml(sc) .count("[anchors]") == 1
    edited = load_scenario(out, overrides=["epochs=7"])
    assert edited.epochs == 7
    assert main([]) == 0
    assert "corridor" in capsys.readouterr().out


def test_a_generated_scene_runs_closed_loop():
    """The simulator takes a generated Scenario as it takes a bundled one."""
    from toatrack.simulator import simulate_run

    sc = generate("sparse", EVAL_SEEDS[0]).with_overrides(["epochs=4",
                                                           "estimator.kalman.process_noise=0.01"])
    tr = simulate_run(sc, "kalman")
    assert len(tr.estimates) == 4 and np.all(np.isfinite(tr.est_target))


# --------------------------------------------------------------------------- region


def test_region_default_is_the_anchor_box_with_its_margin():
    sc = load_scenario("example1")
    lo, hi = TrackerSetup.from_scenario(sc, estimator="map").region
    a = sc.anchors
    side = float(np.max(a.max(axis=0) - a.min(axis=0)))
    margin = max(REGION_MARGIN_MIN_M, REGION_MARGIN_FRACTION * side)
    assert np.allclose(lo, a.min(axis=0) - margin) and np.allclose(hi, a.max(axis=0) + margin)
    # a flat layout keeps the margin across it (one margin for every axis)
    flat = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 0.0]])
    lo, hi = default_region(flat)
    assert hi[1] - lo[1] == pytest.approx(2 * max(REGION_MARGIN_MIN_M, 5.0))


def test_region_given_in_the_scenario():
    raw = copy.deepcopy(load_scenario("example1").raw)
    raw["region"] = {"lower": [-25.0, -22.0], "upper": [25.0, 22.0]}
    sc = parse_scenario(raw)
    lo, hi = TrackerSetup.from_scenario(sc, estimator="kalman").region
    assert lo.tolist() == [-25.0, -22.0] and hi.tolist() == [25.0, 22.0]


@pytest.mark.parametrize("region,field", [
    ({"lower": [0.0, 0.0], "upper": [1.0]}, "region.upper"),
    ({"lower": [0.0, 0.0, 0.0], "upper": [1.0, 1.0]}, "region.lower"),
    ({"lower": [0.0, 5.0], "upper": [1.0, 1.0]}, "region.upper"),
    ({"lower": [0.0, 0.0]}, "region.upper"),
    ({"lower": [0.0, 0.0], "upper": [1.0, 1.0], "margin": 1}, "region.margin"),
])
def test_bad_region_is_named(region, field):
    raw = copy.deepcopy(load_scenario("example1").raw)
    raw["region"] = region
    with pytest.raises(ScenarioError) as info:
        parse_scenario(raw)
    assert info.value.field == field


# --------------------------------------------------------------------------- paths


def _waypoints(**extra):
    raw = copy.deepcopy(load_scenario("example1").raw)
    raw["target"] = {"trajectory": "waypoints", "speed": 1.0,
                     "waypoints": [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]], **extra}
    return parse_scenario(raw)


def test_waypoints_with_stops_and_speed_changes():
    """Rest 2 s at the start and 1 s at the corner; 4 m at 2 m/s, then 3 m at 0.5 m/s."""
    tr = Trajectory(_waypoints(speeds=[2.0, 0.5], pauses=[2.0, 1.0, 0.0]).target)
    expect = {0.0: ([0, 0], [0, 0]), 1.9: ([0, 0], [0, 0]), 3.0: ([2, 0], [2, 0]),
              4.5: ([4, 0], [0, 0]), 7.0: ([4, 1], [0, 0.5]), 20.0: ([4, 3], [0, 0])}
    for t, (p, v) in expect.items():
        pos, vel = tr.state(t)
        assert np.allclose(pos, p) and np.allclose(vel, v), t
    assert tr.duration() == pytest.approx(2 + 2 + 1 + 6)


def test_waypoints_without_the_new_lists_are_unchanged():
    tr = Trajectory(_waypoints().target)
    pos, vel = tr.state(5.0)
    assert np.allclose(pos, [4.0, 1.0]) and np.allclose(vel, [0.0, 1.0])
    assert tr.duration() == pytest.approx(7.0)


@pytest.mark.parametrize("extra,field", [({"speeds": [1.0]}, "target.speeds"),
                                         ({"pauses": [1.0, 0.0]}, "target.pauses"),
                                         ({"speeds": [1.0, -1.0]}, "target.speeds[1]")])
def test_bad_waypoint_lists_are_named(extra, field):
    with pytest.raises(ScenarioError) as info:
        _waypoints(**extra)
    assert info.value.field == field


def test_gdop_of_a_square():
    sq = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    assert gdop(sq, np.zeros(2)) == pytest.approx(1.0)
    assert math.isinf(gdop(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]),
                           np.array([5.0, 0.0]))) or gdop(
        np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), np.array([5.0, 0.0])) > 1e6
