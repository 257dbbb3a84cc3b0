"""The navigator service's coasting (services/navigator): while fusion is silent it keeps
commanding on a prediction, and the chase survives an outage that a held velocity loses."""

from __future__ import annotations

import numpy as np
import pytest

from toatrack import messages
from toatrack.scenario import load_scenario
from toatrack.services.navigator import GRACE, NavigatorCore
from toatrack.world import World

WALL = 0.2  # 5x


def truth_estimate(world: World, epoch: int) -> messages.EstimateMsg:
    y, v = world.target_state(epoch)
    mobiles = {k: [float(x) for x in veh.position] for k, veh in world.vehicles.items()}
    return messages.EstimateMsg("r", epoch, "target/0", [float(x) for x in y],
                                [float(x) for x in v], mobiles, "truth", 1, 16, [], "ok",
                                0.0, 0.0)


def chase(sc, outage: range, epochs: int = 60) -> tuple[int | None, int]:
    """A closed loop on exact estimates, none delivered during `outage` (wall clock
    simulated: estimate j arrives at j x WALL + 30 ms): the capture epoch, epochs coasted."""
    world = World(sc)
    core = NavigatorCore(sc, "r", WALL)
    pending: dict[int, dict[str, np.ndarray]] = {}
    for j in range(epochs):
        y, _ = world.target_state(j)
        if any(np.linalg.norm(v.position - y) <= sc.navigation.capture_radius
               for v in world.vehicles.values()):
            return j, core.coasted
        for tick in range(20):  # the service's loop, 10 ms apart (it waits 50 ms at most)
            now = j * WALL + tick * 0.01
            cmds = (core.commands(truth_estimate(world, j), now=now)
                    if j not in outage and tick == 3 else core.coast(now))
            for c in cmds:
                pending.setdefault(c.epoch, {})[c.mobile] = np.asarray(c.velocity)
        world.advance_mobiles(pending.pop(j, {}))  # a command for epoch j moves j -> j+1
        pending = {e: c for e, c in pending.items() if e > j}
    return None, core.coasted


@pytest.mark.parametrize("outage", [range(12, 24), range(10, 25)])
def test_coasting_keeps_the_chase_through_a_fusion_outage(outage):
    # exact estimates, deterministic: measured capture 28 clean; 29 / 30 coasting against
    # 33 / 37 on a held velocity (an outage over the capture itself delays both)
    sc = load_scenario("example1")
    clean, coasted = chase(sc, range(0))
    assert clean is not None and coasted == 0  # on time, it never coasts
    cap, coasted = chase(sc, outage)
    held, _ = chase(sc.with_overrides(["navigation.coast_s=0"]), outage)
    assert coasted == len(outage)
    assert cap is not None and cap <= clean + 2, (cap, clean)
    assert held is None or held >= cap + 3, (held, cap)  # holding the velocity loses it


def make_core(coast_s: float = 20.0) -> tuple[NavigatorCore, World]:
    sc = load_scenario("example1").with_overrides([f"navigation.coast_s={coast_s}"])
    return NavigatorCore(sc, "r", WALL), World(sc)


def test_it_coasts_only_when_overdue_and_only_so_long():
    core, world = make_core(coast_s=5.0)
    for j in range(5):
        assert core.commands(truth_estimate(world, j), now=j * WALL + 0.03)
    assert core.coast(now=5 * WALL + 0.03 + (GRACE - 0.1) * WALL) == []  # not yet overdue
    cmds = core.coast(now=5 * WALL + 0.03 + (GRACE + 0.1) * WALL)
    assert [c.epoch for c in cmds] == [5] and core.last_epoch == 5
    assert core.coast(now=5 * WALL + 0.2 + GRACE * WALL) == []  # epoch 6 is not due yet
    for j in range(6, 20):
        core.coast(now=j * WALL + 0.03 + (GRACE + 0.1) * WALL)
    assert core.coasted == 5 and core.last_epoch == 9  # coast_s=5 s at dT=1 s: 5 epochs


def test_the_prediction_moves_the_target_and_the_mobiles():
    core, world = make_core()
    for j in range(5):
        core.commands(truth_estimate(world, j), now=j * WALL + 0.03)
    last = truth_estimate(world, 4)
    u = np.asarray(core._issued[4]["mobile/0"])
    est = core._predicted(6)
    dt = world.scenario.epoch_interval
    assert est.position == pytest.approx(np.asarray(last.position) + 2 * dt * np.asarray(
        last.velocity))
    # epoch 5 had no command issued: the vehicle held epoch 4's
    assert est.mobiles["mobile/0"] == pytest.approx(np.asarray(last.mobiles["mobile/0"])
                                                    + 2 * dt * u)


def test_an_epoch_is_commanded_once_and_a_late_estimate_is_the_next_base():
    # a second command for one epoch races the vehicle's move: fusion, which takes the
    # commands as the mobiles' input, could hold another one than the vehicle executed
    core, world = make_core()
    for j in range(5):
        core.commands(truth_estimate(world, j), now=j * WALL + 0.03)
    for j in range(5, 10):
        assert core.coast(now=j * WALL + 0.03 + (GRACE + 0.1) * WALL)
    assert core.commands(truth_estimate(world, 6), now=10 * WALL) == []  # catching up
    assert core.last_real_epoch == 6 and core.last_epoch == 9
    nxt = core.coast(now=10 * WALL + 0.03 + (GRACE + 0.1) * WALL)
    assert [c.epoch for c in nxt] == [10]
    assert core._predicted(10).position == pytest.approx(
        np.asarray(truth_estimate(world, 6).position)
        + 4 * world.scenario.epoch_interval * np.asarray(truth_estimate(world, 6).velocity))
    assert [c.epoch for c in core.commands(truth_estimate(world, 11), now=11 * WALL)] == [11]


def test_one_message_far_ahead_does_not_move_its_clock():
    core, world = make_core()
    for j in range(10):
        core.commands(truth_estimate(world, j), now=j * WALL + 0.03)
    core.commands(truth_estimate(world, 40), now=10 * WALL)  # arrives 30 epochs "early"
    # the next real epoch is 41; coasting it is not due before its time on the run's clock
    assert core.coast(now=11 * WALL) == []
    assert core.overdue(now=41 * WALL + 0.03 + (GRACE + 0.1) * WALL) == 41
