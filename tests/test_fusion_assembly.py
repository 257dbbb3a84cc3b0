"""Service library objects without Zenoh: epoch assembly (deadline, expected set, late
samples), fusion controls, mobile kinematics, anchor delays, the recorder's summary."""

from __future__ import annotations

import numpy as np
import pytest

from toatrack import messages
from toatrack.model import ToaSample
from toatrack.scenario import load_scenario
from toatrack.services.anchor import AnchorSensor, DelayModel, DelayQueue
from toatrack.services.fusion import EpochAssembler, FusionCore
from toatrack.services.mobile import MobileNode
from toatrack.services.recorder import RunSummary
from toatrack.services.target import TargetEmitter
from toatrack.world import World


def s(rec, emi="target/0"):
    return ToaSample(rec, emi, 1.0, np.zeros(2) if rec.startswith("anchor") else None)


def full_epoch(asm, j, t, anchors=("anchor/0", "anchor/1")):
    for a in anchors:
        asm.add(j, s(a), t)
        asm.add(j, s(a, "mobile/0"), t)
    asm.add(j, s("mobile/0"), t)


def test_epoch_closes_when_complete_before_deadline():
    asm = EpochAssembler(0.5, ["mobile/0"], anchors=["anchor/0", "anchor/1"])
    full_epoch(asm, 0, 10.0)
    (c,) = asm.due(10.01)
    assert c.reason == "complete" and c.missing == [] and len(c.samples) == 5
    # sorted like the offline simulator: anchors by index, target first, then phi
    assert [(x.receiver, x.emitter) for x in c.samples][:3] == [
        ("anchor/0", "target/0"), ("anchor/0", "mobile/0"), ("anchor/1", "target/0")]


def test_deadline_missing_receivers_and_late_samples():
    asm = EpochAssembler(0.5, ["mobile/0"], anchors=["anchor/0", "anchor/1", "anchor/2"])
    full_epoch(asm, 0, 10.0, anchors=("anchor/0", "anchor/1"))
    assert asm.due(10.4) == []  # anchor/2 still expected, deadline not reached
    (c,) = asm.due(10.5)
    assert c.reason == "deadline" and c.missing == ["anchor/2"]
    assert asm.add(0, s("anchor/2"), 10.6) == "late"
    assert asm.late == 1 and asm.late_by_receiver == {"anchor/2": 1}
    assert asm.add(1, s("anchor/0"), 11.0) == "accepted"
    assert asm.add(1, s("anchor/0"), 11.0) == "duplicate"


def test_anchors_discovered_from_samples_join_the_expected_set():
    asm = EpochAssembler(0.5, ["mobile/0"])
    asm.add(0, s("anchor/7"), 1.0)
    assert asm.expected_receivers() == {"anchor/7", "mobile/0"}
    assert asm.discover("anchor/3") and not asm.discover("anchor/3")


def test_epochs_close_in_order_and_gaps_close_empty():
    asm = EpochAssembler(0.5, ["mobile/0"], anchors=["anchor/0", "anchor/1"])
    asm.add(0, s("anchor/0"), 1.0)  # epoch 0 incomplete
    full_epoch(asm, 1, 1.1)  # epoch 1 complete, must wait for 0
    assert asm.due(1.2) == []
    assert [c.epoch for c in asm.due(1.5)] == [0, 1]
    full_epoch(asm, 3, 2.0)  # nobody reported epoch 2
    closed = asm.due(2.01)
    assert [(c.epoch, c.reason) for c in closed] == [(2, "empty"), (3, "complete")]
    assert closed[0].first_arrival is None and closed[0].missing


def test_fusion_controls_hold_the_last_command():
    core = FusionCore(estimator=None, epoch_interval=1.0, mobiles=["mobile/0"])
    assert core.controls(0) == {}
    core.on_command("mobile/0", 0, [0.1, 0.2])
    np.testing.assert_allclose(core.controls(1)["mobile/0"], [0.1, 0.2])
    np.testing.assert_allclose(core.controls(3)["mobile/0"], [0.1, 0.2])  # 1, 2 late: held
    core.on_command("mobile/0", 2, [0.3, 0.0])
    np.testing.assert_allclose(core.controls(3)["mobile/0"], [0.3, 0.0])


@pytest.fixture(scope="module")
def sc():
    return load_scenario("example1")


def test_mobile_node_matches_world_kinematics(sc):
    target = TargetEmitter(sc, "r")
    node = MobileNode(sc, 0, "r")
    world = World(sc)
    cmds = [np.array([0.3, 0.5]), np.array([2.0, 0.0]), None, np.array([0.0, -0.2])]
    for j in range(5):
        own, phi = node.on_target(target.emission(j))
        np.testing.assert_allclose(own.position, world.vehicles["mobile/0"].position)
        assert phi.receiver == "mobile/0" and phi.receiver_position is None
        if j < len(cmds) and cmds[j] is not None:
            node.on_command(messages.CommandMsg(run="r", epoch=j, mobile="mobile/0",
                                                velocity=list(cmds[j]), speed=0.0,
                                                heading=0.0, mode="capture",
                                                range_estimate=1.0))
        world.advance_mobiles({} if j >= len(cmds) or cmds[j] is None
                              else {"mobile/0": cmds[j]})
    assert node.held == 1  # no command was issued at epoch 2: held over [2, 3]
    assert node.on_target(target.emission(2)) is None  # stale


def test_anchor_sample_is_the_offline_sample(sc):
    from toatrack.measurement import MeasurementModel

    em = TargetEmitter(sc, "r").emission(4)
    toa = AnchorSensor(sc, 3, "r").measure(em)
    model = MeasurementModel.from_scenario(sc)
    assert toa.toa == model.toa(4, "anchor/3", "target/0", sc.anchors[3],
                                np.array(em.position), em.t_emit)


def test_delay_model_has_a_tail_and_queue_releases_in_order():
    d = np.array([DelayModel("lognormal", 1.0, 3.0, 1.2, seed=1).draw() for _ in range(1)])
    assert d[0] >= 0.001
    draws = DelayModel("lognormal", 1.0, 3.0, 1.2, seed=2)
    x = np.array([draws.draw() for _ in range(5000)])
    assert 0.003 < np.median(x) < 0.005 and np.percentile(x, 99.9) > 0.04
    assert DelayModel("none", 2.0, seed=0).draw() == pytest.approx(0.002)
    q = DelayQueue()
    q.push(0.0, "b")
    q.push(-1.0, "a")
    q.push(1e18, "never")
    assert q.pop_due(0.01) == ["a", "b"] and len(q) == 1


def test_run_summary_keys_and_late(sc):
    rs = RunSummary("r", ["mobile/0"], capture_radius=0.5, epochs=2)
    target = TargetEmitter(sc, "r")
    for j in range(2):
        em = target.emission(j)
        rs.on_truth(em)
        rs.on_truth(messages.Emission("r", j, "mobile/0", 0.0, [em.position[0] + 0.4,
                                                                em.position[1]], [0.0, 0.0]))
        rs.on_estimate(messages.EstimateMsg("r", j, "target/0", em.position, [0.0, 0.0],
                                            {"mobile/0": em.position}, "wmma", 2, 31, [],
                                            "ok", 0.01, 0.02))
    assert rs.is_late(messages.Toa("r", 1, "anchor/0", "target/0", 1.0, [0.0, 0.0]))
    out = rs.summary({"toa": {"received": 5, "late": 1, "malformed": 2, "reasons": {}}},
                     {"fusion": {"late": 3}})
    for key in ("target_rmse_m", "mobile_rmse_m", "capture_epoch", "final_range_m",
                "solve_ms_p50", "solve_ms_p95", "latency_ms_p50", "latency_ms_p99",
                "epochs_estimated", "messages"):
        assert key in out
    assert out["target_rmse_m"] == 0.0 and out["mobile_rmse_m"] == pytest.approx(0.4)
    assert out["capture_epoch"] == 0 and out["epochs_estimated"] == 2
    assert out["messages"]["toa"]["late"] == 3 and out["messages"]["cmd"]["received"] == 0


def test_epoch_clock_real_time_factor():
    import threading

    from toatrack.transport import EpochClock

    c = EpochClock(epoch_interval=1.0, speed=5.0, t0=100.0)
    assert c.wall_interval == pytest.approx(0.2)
    assert c.wall_time(10) == pytest.approx(102.0) and c.sim_time(10) == 10.0
    stop = threading.Event()
    stop.set()
    assert EpochClock(1.0, 1.0).sleep_until(100, stop) is False
    with pytest.raises(ValueError):
        EpochClock(1.0, 0.0)


def test_zenoh_config_is_loopback_peer_without_multicast():
    import json

    from toatrack.transport import wait_list, zenoh_config

    conf = zenoh_config("peer", ["tcp/127.0.0.1:17000"], None)
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17000"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is True
    assert json.loads(zenoh_config("router").get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:7447"]
    assert wait_list(None, ["a/0"]) == ["a/0"] and wait_list("", ["a/0"]) == []
    assert wait_list("fusion/0, recorder/0", []) == ["fusion/0", "recorder/0"]
