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


@pytest.mark.parametrize("command_first", [True, False])
def test_fusion_takes_the_command_the_vehicle_executed_by_the_stamps_not_the_order(
        command_first):
    # a frozen or restarted fusion hears a burst: the command for epoch 2 and the
    # mobile's epoch-3 sample in either order; the stamps say whether it was in time
    core = FusionCore(estimator=None, epoch_interval=1.0, mobiles=["mobile/0"])
    core.on_command("mobile/0", 1, [0.1, 0.0], sent=10.0)
    core.on_moved("mobile/0", 2, 11.0)
    if command_first:
        core.on_command("mobile/0", 2, [0.5, 0.5], sent=12.3)
    core.on_moved("mobile/0", 3, 12.0)
    if not command_first:
        core.on_command("mobile/0", 2, [0.5, 0.5], sent=12.3)
    np.testing.assert_allclose(core.controls(3)["mobile/0"], [0.1, 0.0])  # held
    assert core.late_commands == 1
    core.on_command("mobile/0", 3, [0.0, 0.4], sent=12.9)
    core.on_moved("mobile/0", 4, 13.0)
    np.testing.assert_allclose(core.controls(4)["mobile/0"], [0.0, 0.4])  # in time


def test_fusion_takes_the_command_the_mobile_says_it_moved_with():
    # the command for epoch 2 was sent (12.3) before the vehicle moved to epoch 3 (12.5)
    # but reached it after, in flight: the stamps say "in time", the vehicle held
    # epoch 1's; its phi sample says so and fusion believes the vehicle
    core = FusionCore(estimator=None, epoch_interval=1.0, mobiles=["mobile/0"])
    core.on_command("mobile/0", 1, [0.1, 0.0], sent=10.0)
    core.on_command("mobile/0", 2, [0.5, 0.5], sent=12.3)
    core.on_moved("mobile/0", 3, 12.5, applied=1)
    np.testing.assert_allclose(core.controls(3)["mobile/0"], [0.1, 0.0])
    assert core.late_commands == 1
    core.on_moved("mobile/0", 4, 13.5, applied=-1)  # stood still (a restarted vehicle)
    assert "mobile/0" not in core.controls(4)
    core.on_moved("mobile/0", 5, 14.5, applied=4)  # a command fusion never heard:
    core.on_command("mobile/0", 3, [0.0, 0.3], sent=13.0)  # judged by the stamps
    np.testing.assert_allclose(core.controls(5)["mobile/0"], [0.0, 0.3])


def test_the_mobile_reports_the_command_it_moved_with(sc):
    target = TargetEmitter(sc, "r")
    node = MobileNode(sc, 0, "r")

    def command(j):
        node.on_command(messages.CommandMsg(run="r", epoch=j, mobile="mobile/0",
                                            velocity=[0.1 * j, 0.0], speed=0.0, heading=0.0,
                                            mode="capture", range_estimate=1.0))

    applied = []
    for j in range(6):
        applied.append(node.on_target(target.emission(j))[1].applied)
        if j != 2:  # no command at epoch 2: epoch 1's is held over [2, 3]
            command(j)
    assert applied == [-1, 0, 1, 1, 3, 4]
    own, _ = node.on_target(target.emission(5 + 1))
    node.resume(own)  # restarted: it stands still until a command comes
    assert node.on_target(target.emission(8))[1].applied == -1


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


def test_delay_model_distributions_match_their_parameters():
    from scipy import stats

    n = 20000
    # lognormal: base 1 ms + 3 ms * exp(1.2 Z): median 4 ms, 99th percentile 1 + 3 e^(1.2 z99)
    d = DelayModel("lognormal", 1.0, 3.0, 1.2, seed=2)
    x = np.array([d.draw() for _ in range(n)])
    assert x.min() >= 0.001
    assert np.median(x) == pytest.approx(0.004, rel=0.05)
    q99 = 0.001 + 0.003 * np.exp(1.2 * stats.norm.ppf(0.99))
    assert np.percentile(x, 99) == pytest.approx(q99, rel=0.15)
    # exponential: base 1 ms + Exp(mean 3 ms): mean 4 ms, median 1 + 3 ln 2, q99 1 + 3 ln 100
    d = DelayModel("exponential", 1.0, 3.0, seed=3)
    x = np.array([d.draw() for _ in range(n)])
    assert x.min() >= 0.001
    assert np.mean(x) == pytest.approx(0.004, rel=0.03)
    assert np.median(x) == pytest.approx(0.001 + 0.003 * np.log(2), rel=0.05)
    assert np.percentile(x, 99) == pytest.approx(0.001 + 0.003 * np.log(100), rel=0.1)
    assert DelayModel("none", 2.0, seed=0).draw() == pytest.approx(0.002)


def test_delay_seed_follows_the_run_seed_and_the_anchor():
    from toatrack.services.anchor import delay_seed

    def draws(seed, index):
        d = DelayModel("lognormal", 1.0, 3.0, 1.2, seed=delay_seed(seed, index))
        return [d.draw() for _ in range(5)]

    assert draws(7, 3) == draws(7, 3)  # reproducible
    assert draws(7, 3) != draws(8, 3) and draws(7, 3) != draws(7, 4)


def test_queue_releases_in_order():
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


# --------------------------------------------------------------------------- hostile epochs


def test_assembler_refuses_epochs_far_ahead():
    asm = EpochAssembler(0.5, ["mobile/0"], anchors=["anchor/0"])
    # before any sample the window starts at epoch 0: a spoof cannot set next_epoch
    assert asm.add(200000, s("anchor/0"), 1.0) == "out-of-window"
    assert asm.add(200000, s("anchor/9"), 1.0) == "out-of-window"
    assert asm.next_epoch is None and not asm.pending and "anchor/9" not in asm.anchors
    full_epoch(asm, 0, 2.0, anchors=("anchor/0",))
    assert [c.epoch for c in asm.due(2.01)] == [0]
    assert asm.add(1 + asm.window, s("anchor/0"), 3.0) == "accepted"  # at the edge
    assert asm.add(2 + asm.window, s("anchor/0"), 3.0) == "out-of-window"
    assert asm.out_of_window == 3
    # the gap up to the edge closes empty: at most `window` epochs, never 200 000
    closed = asm.due(3.6)
    assert len(closed) == asm.window + 1 and closed[-1].epoch == 1 + asm.window
    # a fusion (re)started mid-run takes its reference from the target's epoch
    late = EpochAssembler(0.5, ["mobile/0"], start_epoch=500)
    assert late.add(520, s("anchor/0"), 1.0) == "accepted" and late.next_epoch == 520


class _OkEstimator:
    """Returns "ok" whatever it gets (the statuses of the real ones are the lead's)."""

    def step(self, data, controls, expected):
        from toatrack.model import Estimate

        return Estimate(epoch=data.epoch, position=np.zeros(2), velocity=np.zeros(2),
                        mobiles={"mobile/0": np.zeros(2)}, estimator="stub",
                        n_toa=len(data.samples), solve_s=0.001)


def test_partially_late_epoch_is_degraded_with_the_missing_pairs():
    asm = EpochAssembler(0.5, ["mobile/0"], anchors=["anchor/0", "anchor/3"])
    core = FusionCore(_OkEstimator(), 1.0, ["mobile/0"])
    full_epoch(asm, 0, 1.0, anchors=("anchor/0", "anchor/3"))
    est = core.estimate(asm.due(1.01)[0])
    assert est.status == "ok" and est.detail == ""
    # epoch 1: anchor/3 heard the target, its sample of mobile/0 is late
    asm.add(1, s("anchor/0"), 2.0)
    asm.add(1, s("anchor/0", "mobile/0"), 2.0)
    asm.add(1, s("anchor/3"), 2.0)
    asm.add(1, s("mobile/0"), 2.0)
    (c,) = asm.due(2.5)
    assert c.missing == []  # per receiver, nobody is missing...
    assert c.missing_pairs == [("anchor/3", "mobile/0")]
    est = core.estimate(c)
    assert est.status == "degraded"  # ...but the epoch is not complete
    assert "late/missing samples: anchor/3<-mobile/0" in est.detail


def test_fusion_controls_are_safe_against_concurrent_commands():
    import threading
    import time

    core = FusionCore(estimator=None, epoch_interval=1.0, mobiles=["mobile/0"])
    stop, errors = threading.Event(), []

    def writer():
        e = 0
        while not stop.is_set():
            core.on_command("mobile/0", e % 400, [0.1, 0.0])  # inserts what controls deletes
            e += 1

    t = threading.Thread(target=writer)
    t.start()
    end, j = time.time() + 0.5, 0
    try:
        while time.time() < end:
            try:
                core.controls(j % 400)
            except RuntimeError as exc:  # dictionary changed size during iteration
                errors.append(exc)
                break
            j += 1
    finally:
        stop.set()
        t.join()
    assert not errors


def test_mobile_navigator_anchor_and_recorder_refuse_epochs_far_ahead(sc):
    from toatrack.services.navigator import NavigatorCore

    target = TargetEmitter(sc, "r")
    node = MobileNode(sc, 0, "r")
    node.on_target(target.emission(0))
    far = target.emission(0)
    far.epoch = 10**6
    with pytest.raises(messages.InvalidMessage) as exc:
        node.on_target(far)
    assert exc.value.reason == "epoch-out-of-window" and node.epoch == 0
    cmd = messages.CommandMsg("r", 10**6, "mobile/0", [0.0, 0.0], 0.0, 0.0, "capture", 1.0)
    with pytest.raises(messages.InvalidMessage):
        node.on_command(cmd)
    assert node.on_target(target.emission(1)) is not None  # the real run goes on

    anchor = AnchorSensor(sc, 3, "r")
    anchor.measure(target.emission(0))
    with pytest.raises(messages.InvalidMessage):
        anchor.measure(far)
    late_start = target.emission(0)
    late_start.epoch = 500  # an anchor restarted at epoch 500 measures it
    AnchorSensor(sc, 3, "r").measure(late_start)

    nav = NavigatorCore(sc, "r")
    est = messages.EstimateMsg("r", 10**6, "target/0", [0.0, 0.0], [0.0, 0.0],
                               {"mobile/0": [1.0, 1.0]}, "wmma", 1, 31, [], "ok", 0.0, 0.0)
    with pytest.raises(messages.InvalidMessage):
        nav.commands(est)
    assert nav.last_epoch == -1
    est.epoch = 0
    assert nav.commands(est)
    restarted = NavigatorCore(sc, "r")
    restarted.start_epoch = 500  # from the target's health (Service.run_epoch)
    est.epoch = 520
    assert restarted.commands(est)

    rs = RunSummary("r", ["mobile/0"], capture_radius=0.5)
    rs.check_epoch(3)
    with pytest.raises(messages.InvalidMessage):
        rs.check_epoch(4 + rs.window + 1)
    rs.check_epoch(4 + rs.window)


def test_zenoh_config_keeps_what_the_file_sets(tmp_path):
    import json

    from toatrack.transport import DEFAULT_LEASE_MS, config_values, zenoh_config

    f = tmp_path / "client.json5"
    f.write_text("""{
      // a client of some router
      mode: "client",
      connect: { endpoints: ["tcp/127.0.0.1:17999"] },
      transport: { link: { tx: { lease: 4321 } } },
    }""")
    vals = config_values("peer", None, None, f, None)
    assert "mode" not in vals and "connect/endpoints" not in vals
    assert "listen/endpoints" not in vals  # a client does not listen
    assert "transport/link/tx/lease" not in vals
    assert vals["scouting/multicast/enabled"] is False  # the file left it: our default
    conf = zenoh_config("peer", None, None, f, None)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17999"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 4321
    assert json.loads(conf.get_json("connect/retry"))["period_init_ms"] == 50
    # a flag given explicitly wins over the file
    conf = zenoh_config("peer", ["tcp/127.0.0.1:18000"], None, f, 999)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:18000"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 999
    assert json.loads(conf.get_json("mode")) == "client"
    # no file: every default
    conf = zenoh_config("peer")
    assert json.loads(conf.get_json("transport/link/tx/lease")) == DEFAULT_LEASE_MS
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_child_whose_runner_is_gone_exits_at_once():
    import os
    import subprocess
    import sys

    code = "from toatrack import transport; transport.adopt_parent(); print('ran on')"
    env = dict(os.environ, TOATRACK_PARENT_PID="1")  # our parent is not pid 1
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1 and "ran on" not in p.stdout and "is gone" in p.stderr
    env["TOATRACK_PARENT_PID"] = str(os.getpid())
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0 and "ran on" in p.stdout
    # started by hand (no runner): no parent-death signal, no watch
    env.pop("TOATRACK_PARENT_PID")
    code = "from toatrack import transport; print(transport.adopt_parent())"
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == "None"


def test_bad_scenario_is_one_line_and_status_2(capsys, tmp_path, monkeypatch):
    from toatrack import launch, transport
    from toatrack.services import load
    from toatrack.services.fusion.__main__ import build_parser

    # not in this process: PR_SET_PDEATHSIG on pytest, logging reconfigured
    monkeypatch.setattr(transport, "adopt_parent", lambda: None)
    monkeypatch.setattr(transport, "setup_logging", lambda level="INFO": None)

    args = build_parser().parse_args(["--scenario", "example1", "--set", "noise.nope=1"])
    with pytest.raises(SystemExit) as exc:
        load(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("toatrack fusion: bad scenario: ") and "Traceback" not in err
    assert launch.main(["no-such-scenario", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("toatrack launch: bad scenario: ")


def _offline_epochs(sc, epochs=12):
    """(EpochData, Estimate) of an offline wmma run (the restart tests' material)."""
    from toatrack.simulator import simulate_run

    seen = []
    simulate_run(sc, "wmma", seed=sc.seed, epochs=epochs,
                 observe=lambda d, e: seen.append((d, e)))
    return seen


def _closed(data, sc):
    from toatrack.services.fusion import ClosedEpoch

    expected = set(sc.anchor_positions()) | set(sc.mobile_ids)
    return ClosedEpoch(data.epoch, list(data.samples), 0.0, 0.0, expected, "complete")


def test_restart_gate_holds_ok_until_the_track_agrees(sc):
    from toatrack.services.fusion import RestartGate

    seen = _offline_epochs(sc)
    gate = RestartGate(5, sc.signal_speed, sc.dimension, need=2)
    statuses = []
    for data, est in seen[5:9]:
        e = est.copy() if hasattr(est, "copy") else est
        gate.apply(e, _closed(data, sc))
        statuses.append(e.status)
    assert statuses[:1] == ["degraded"] and gate.open and gate.passed_at == 6
    assert "ok" in statuses[1:]
    # a track 24 m off (a mobile restarted from its start, say) never passes, and is
    # reported for re-initialisation from its prior-free fix after REINIT_EPOCHS epochs
    gate = RestartGate(5, sc.signal_speed, sc.dimension, need=2)
    reinit = {}
    for data, est in seen[5:9]:
        est.mobiles["mobile/0"] = est.mobiles["mobile/0"] + np.array([24.0, 0.0])
        est.status = "ok"
        reinit.update(gate.apply(est, _closed(data, sc)))
        assert est.status == "degraded" and "checking the track" in est.detail
    assert not gate.open and "mobile/0" in reinit


@pytest.mark.parametrize("name", ["wmma", "map"])
def test_fusion_resume_goes_on_from_the_track_state(sc, name):
    """Resumed from epoch 5's exported track state (and the commands), fusion's epochs
    6.. equal those of the fusion that never stopped: the restart is invisible in the
    track. From the last estimate only (the store kept no state), the SDP, whose state is
    its estimate, is as exact."""
    from toatrack.estimators import for_scenario
    from toatrack.services.fusion import state_of_estimate
    from toatrack.simulator import simulate_run

    states, seen = {}, []
    est_off = for_scenario(sc, name)

    def observe(d, e):
        states[d.epoch] = est_off.export_state()
        seen.append((d, e))

    trace = simulate_run(sc, name, seed=sc.seed, epochs=12, estimator=est_off, observe=observe)
    cmds = [messages.CommandMsg("r", j, "mobile/0", list(c["mobile/0"].velocity), 0.0, 0.0,
                                "capture", 0.0, 0.0)
            for j, c in enumerate(trace.commands) if "mobile/0" in c]
    last = messages.EstimateMsg.from_estimate("r", trace.estimates[5], 0.0)
    for state, exact in [(states[5], True), (state_of_estimate(last), False)]:
        if not exact and name != "wmma":
            continue
        estimator = for_scenario(sc, name)
        estimator.reset(sc.seed)
        core = FusionCore(estimator, sc.epoch_interval, sc.mobile_ids,
                          max_speeds={"mobile/0": sc.mobiles[0].max_speed}, seed=sc.seed)
        assert core.resume(state, cmds, 9, exact=exact) is None
        for data, _ in seen[6:12]:
            est = core.estimate(_closed(data, sc))
            off = trace.estimates[data.epoch]
            np.testing.assert_allclose(est.position, off.position, atol=1e-6)
            np.testing.assert_allclose(est.mobiles["mobile/0"], off.mobiles["mobile/0"],
                                       atol=1e-6)


def test_a_state_fusion_cannot_use_starts_it_cold(sc):
    """A track state of the wrong shape (another run's, a bug): resume says why and the
    core starts cold, gated; it never runs on it."""
    from toatrack.estimators import for_scenario
    from toatrack.estimators.base import TrackState

    core = FusionCore(for_scenario(sc, "map"), sc.epoch_interval, sc.mobile_ids, seed=sc.seed)
    why = core.resume(TrackState(epoch=4, estimator="map", position=[0.0, 0.0, 0.0]), [], 9)
    assert why and "could not be resumed" in why
    assert core.gate is not None and core.gate.how == "started cold"


def test_recent_store_keeps_the_newest_per_key_and_serves_since():
    from toatrack.services.state import RecentStore

    st = RecentStore(depth=3)
    keys = messages.Keys("r")
    for j in range(5):
        t = messages.Toa("r", j, "anchor/1", "target/0", float(j), [1.0, 2.0], 1.0)
        assert st.keep(keys.toa("anchor/1", "target/0"), t, messages.encode(t))
    old = messages.Toa("r", 1, "anchor/1", "target/0", 1.0, [1.0, 2.0], 1.0)
    assert not st.keep(keys.toa("anchor/1", "target/0"), old, messages.encode(old))
    newest = st.matching(keys.toa_all())
    assert len(newest) == 1 and messages.decode(messages.TOA, newest[0][1], "r", 2).epoch == 4
    since = st.matching(keys.toa_all(), since=3)
    assert [messages.decode(messages.TOA, p, "r", 2).epoch for _, p, _ in since] == [3, 4]
    assert len(st.matching(keys.toa_all(), since=0)) == 3  # depth
    target = messages.Emission("r", 1, "target/0", 1.0, [0.0, 0.0], [0.0, 0.0], 0.0)
    assert not st.keep(keys.truth("target/0"), target, messages.encode(target))  # never truth


def test_anchor_ids_flag_takes_lists_and_ranges():
    import argparse

    from toatrack.services.anchor.__main__ import parse_ids

    assert parse_ids("1,2,3") == [1, 2, 3]
    assert parse_ids("0-4") == [0, 1, 2, 3, 4]
    assert parse_ids("7,0-2,2") == [0, 1, 2, 7]
    for bad in ("", "a", "3-1", "-2", "1,x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_ids(bad)


# --------------------------------------------------------------------------- who is expected


def test_a_phantom_token_is_forgotten_a_lost_anchor_stays_expected():
    """A token that never came with a sample (a phantom) no longer degrades epochs once it
    goes; a heard anchor lost without notice stays expected (its epochs say it is missing);
    a planned stop is forgotten; an anchor back (token again) is expected again."""
    asm = EpochAssembler(0.5, ["mobile/0"])
    asm.add(0, s("anchor/0"), 1.0)
    assert asm.discover("anchor/9")  # a token only
    assert asm.expected_receivers() == {"anchor/0", "anchor/9", "mobile/0"}
    assert asm.forget("anchor/9")
    assert not asm.forget("anchor/0")  # heard, lost without notice: still expected
    assert asm.expected_receivers() == {"anchor/0", "mobile/0"}
    assert asm.forget("anchor/0", planned=True)
    assert asm.expected_receivers() == {"mobile/0"}
    assert asm.discover("anchor/0") and "anchor/0" in asm.expected_receivers()


def test_a_known_anchor_id_from_another_position_is_refused():
    asm = EpochAssembler(0.5, ["mobile/0"])
    here = ToaSample("anchor/3", "target/0", 1.0, np.array([1.0, 2.0]))
    there = ToaSample("anchor/3", "target/0", 1.5, np.array([1.0, 2.5]))
    assert asm.add(0, here, 1.0) == "accepted"
    assert asm.add(1, there, 2.0) == "conflict"
    assert asm.add(1, here, 2.0) == "accepted"  # the first position stays
    assert asm.conflicts == {"anchor/3": 1}
    assert [x.receiver_position.tolist() for x in asm.pending[1].samples.values()] == [[1.0, 2.0]]


def test_cfg_flag_changes_any_zenoh_setting_and_a_bad_one_is_refused():
    import argparse
    import json

    from toatrack.transport import add_zenoh_args, zenoh_config

    p = argparse.ArgumentParser(exit_on_error=False)
    add_zenoh_args(p)
    args = p.parse_args(["--cfg", "transport/unicast/max_links:2", "--cfg",
                         "scouting/gossip/enabled:false"])
    conf = zenoh_config("peer", None, None, cfg=args.cfg)
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False  # wins over ours
    with pytest.raises(argparse.ArgumentError):
        p.parse_args(["--cfg", "no-colon"])
    with pytest.raises(ValueError, match="--cfg transport/unicast/max_links"):
        zenoh_config("peer", None, None, cfg=[("transport/unicast/max_links", "not json")])
