"""The cubic navigator with perfect estimates: capture, keep-distance, speed limits."""

import math

import numpy as np
import pytest

from toatrack.model import Estimate
from toatrack.navigation import CubicNavigator, wrap_angle
from toatrack.scenario import load_scenario, parse_scenario
from toatrack.trajectories import Trajectory
from toatrack.world import World


def perfect_loop(sc, epochs=None):
    """Closed loop where the estimate is the truth; returns ranges (E, M) and commands."""
    world = World(sc)
    nav = CubicNavigator(sc.navigation, sc.epoch_interval,
                         {k: m.max_speed for k, m in zip(sc.mobile_ids, sc.mobiles, strict=True)})
    ranges, commands = [], []
    for j in range(epochs or sc.epochs):
        y, v = world.target_state(j)
        em = world.emitters(j)
        mobiles = {k: em[k] for k in sc.mobile_ids}
        ranges.append([np.linalg.norm(z - y) for z in mobiles.values()])
        cmds = nav.commands(Estimate(j, y, v, mobiles, "truth"))
        commands.append(cmds)
        world.advance_mobiles({k: c.velocity for k, c in cmds.items()})
    return np.array(ranges), commands


def peak_target_speed(sc):
    tr = Trajectory(sc.target)
    return max(np.linalg.norm(tr.state(j * sc.epoch_interval)[1]) for j in range(sc.epochs))


@pytest.mark.parametrize("name", ["example1", "example3", "example4"])
@pytest.mark.parametrize("delta", ["los-rotation", "heading-relative"])
def test_capture_within_bound_then_follow(name, delta):
    sc = load_scenario(name, overrides=[f"navigation.delta={delta}"])
    mu = min(m.max_speed for m in sc.mobiles)
    nu = peak_target_speed(sc)
    assert mu > nu
    ranges, _ = perfect_loop(sc)
    closest = ranges.min(axis=1)
    r0 = closest[0]
    # pure pursuit with mu > nu closes at least at mu - nu; the cubic lead must not be slower
    bound = math.ceil(r0 / ((mu - nu) * sc.epoch_interval))
    caught = np.flatnonzero(closest <= sc.navigation.capture_radius)
    assert caught.size, f"never captured (closest {closest.min():.2f} m)"
    assert caught[0] <= bound
    # once caught, the no-overshoot safeguard keeps the sensor on the target
    assert closest[caught[0]:].max() <= sc.navigation.capture_radius


@pytest.mark.parametrize("name, band", [("example2", 0.25), ("example5", 0.25)])
@pytest.mark.parametrize("delta", ["los-rotation", "heading-relative"])
def test_keep_distance_holds_the_range(name, band, delta):
    sc = load_scenario(name, overrides=[f"navigation.delta={delta}"])
    ranges, _ = perfect_loop(sc)
    d = sc.navigation.distance
    settled = ranges[40:]
    assert np.abs(settled - d).max() <= band
    assert abs(ranges[0, 0] - d) > 5 * band  # it really had to get there


def test_paper_law_without_range_correction_holds_the_initial_range():
    """Eq. (10) alone (range_gain = 0) holds r' = 0: started at r = 4 it stays near 4."""
    sc = load_scenario("example2", overrides=["navigation.range_gain=0",
                                              "mobiles.0.start=[-16.0, -3.0]"])
    ranges, _ = perfect_loop(sc)
    assert ranges[0, 0] == pytest.approx(4.0)
    assert np.abs(ranges[:, 0] - 4.0).max() < 1.0
    # ... and does not correct an initial error: started at 8 it stays far from 4
    far = sc.with_overrides(["mobiles.0.start=[-16.0, -7.0]"])
    r_far, _ = perfect_loop(far)
    assert np.abs(r_far[:, 0] - 4.0).min() > 2.0


@pytest.mark.parametrize("name", ["example1", "example2", "example3"])
def test_commands_respect_top_speed(name):
    sc = load_scenario(name)
    _, commands = perfect_loop(sc)
    top = {k: m.max_speed for k, m in zip(sc.mobile_ids, sc.mobiles, strict=True)}
    for cmds in commands:
        for k, c in cmds.items():
            assert c.speed <= top[k] + 1e-12
            assert c.mode == sc.navigation.mode


@pytest.mark.parametrize("delta", ["los-rotation", "heading-relative"])
def test_heading_never_leads_the_los_by_more_than_the_clamp(delta):
    """Capture mode, away from the landing step: |psi - sigma| <= max_lead."""
    sc = load_scenario("example1", overrides=[f"navigation.delta={delta}"])
    world = World(sc)
    nav = CubicNavigator.for_scenario(sc)
    worst = 0.0
    for j in range(25):  # before capture, so the no-overshoot step never applies
        y, v = world.target_state(j)
        z = world.vehicles["mobile/0"].position.copy()
        cmd = nav.commands(Estimate(j, y, v, {"mobile/0": z}, "truth"))["mobile/0"]
        sigma = math.atan2(y[1] - z[1], y[0] - z[0])
        worst = max(worst, abs(wrap_angle(cmd.heading - sigma)))
        world.advance_mobiles({"mobile/0": cmd.velocity})
    assert worst <= sc.navigation.max_lead + 1e-9
    assert worst > 0.05  # the law really leads (not plain pursuit)


def test_no_command_from_a_non_finite_estimate():
    """The Kalman baseline has no position before its first fix: no command, the mobile
    holds its velocity, nothing turns NaN."""
    sc = load_scenario("example1")
    nav = CubicNavigator.for_scenario(sc)
    nan = np.full(2, np.nan)
    z = np.array([-16.0, -16.0])
    assert nav.commands(Estimate(0, nan, nan, {"mobile/0": z}, "kalman")) == {}
    assert nav.commands(Estimate(0, np.zeros(2), np.zeros(2), {"mobile/0": nan}, "x")) == {}
    cmd = nav.commands(Estimate(0, np.zeros(2), nan, {"mobile/0": z}, "x"))["mobile/0"]
    assert np.all(np.isfinite(cmd.velocity))
    world = World(sc)
    world.advance_mobiles({})
    assert np.array_equal(world.vehicles["mobile/0"].position, z)


def test_lead_angle_is_cubic_and_clamped():
    sc = load_scenario("example1")
    nav = CubicNavigator(sc.navigation, 1.0, {"mobile/0": 1.0})
    k, lim = sc.navigation.K, sc.navigation.max_lead
    assert nav.lead_angle("mobile/0", 0.3, 0.0) == 0.0  # first call sets the reference LOS
    assert nav.lead_angle("mobile/0", 0.5, 0.0) == pytest.approx(k * 0.2**3)
    assert nav.lead_angle("mobile/0", 0.3 + 1.2, 0.0) == pytest.approx(lim)
    assert nav.lead_angle("mobile/0", 0.3 - 1.2, 0.0) == pytest.approx(-lim)
    rel = CubicNavigator(sc.with_overrides(["navigation.delta=heading-relative"]).navigation,
                         1.0, {"mobile/0": 1.0})
    assert rel.lead_angle("mobile/0", 0.0, 0.4) == pytest.approx(k * 0.4**3)
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)


def test_capture_in_3d():
    import tomllib

    from toatrack.scenario import resolve_scenario_path

    raw = tomllib.loads(resolve_scenario_path("example1").read_text())
    raw["dimension"] = 3
    raw["anchors"]["positions"] = [p + [float(i % 3) * 3.0] for i, p in
                                   enumerate(raw["anchors"]["positions"])]
    raw["target"]["start"] = [-16.0, 1.0, 5.0]
    raw["mobiles"][0]["start"] = [-16.0, -16.0, 0.0]
    sc = parse_scenario(raw)
    ranges, _ = perfect_loop(sc)
    assert ranges[:, 0].min() <= sc.navigation.capture_radius
