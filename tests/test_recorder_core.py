"""The recorder's core without Zenoh (RecorderCore.handle): summary.json from the one scorer,
summary.png, segments after a restart, the rebuild from the recording alone (after a kill
too), bounded inbox, stalls, the run's epochs only, planned stops. Real .rrd files."""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from toatrack import messages
from toatrack.model import TARGET_ID
from toatrack.recording import read_events, segments, verify
from toatrack.scenario import load_scenario
from toatrack.scoring import score_trace, summarize_runs
from toatrack.services.recorder import RecorderCore
from toatrack.services.recorder.rebuild import rebuild, summarize_recording
from toatrack.simulator import simulate_run

RUN = "core-test"
EPOCHS = 20


@pytest.fixture(scope="module")
def sc():
    return load_scenario("example1").with_overrides([f"epochs={EPOCHS}"])


@pytest.fixture(scope="module")
def trace_and_messages(sc):
    """One offline run (kalman, with a covariance added to its estimates so the NEES is
    scored) and the messages the services would have sent for it, epoch by epoch."""
    data = []
    trace = simulate_run(sc, "kalman", seed=3, observe=lambda d, e: data.append(d))
    rng = np.random.default_rng(1)
    ests = []
    for e in trace.estimates:
        c = np.diag(rng.uniform(0.2, 1.0, 2))
        ests.append(dataclasses.replace(
            e, position_cov=c, mobiles_cov={k: 0.5 * c for k in e.mobiles},
            sdp_position=e.position + rng.normal(0, 0.3, 2),
            rejected={"gate": 1} if e.epoch % 7 == 3 else {}))
    trace.estimates = ests
    per_epoch = []
    for j, est in enumerate(trace.estimates):
        sent = 1.7e9 + 0.2 * j
        msgs: list = [messages.Emission(RUN, j, TARGET_ID, 0.2 * j, trace.truth_target[j].tolist(),
                                        [0.0, 0.0], sent)]
        msgs += [messages.Emission(RUN, j, k, 0.2 * j, z[j].tolist(), [0.0, 0.0], sent)
                 for k, z in trace.truth_mobiles.items()]
        for s in data[j].samples:
            pos = None if s.receiver_position is None else s.receiver_position.tolist()
            msgs.append(messages.Toa(RUN, j, s.receiver, s.emitter, s.toa, pos, sent))
        msgs.append(messages.EstimateMsg.from_estimate(RUN, est, 0.01 + 0.001 * j, sent=sent))
        msgs += [messages.CommandMsg.from_command(RUN, j, c, sent=sent)
                 for c in trace.commands[j].values()]
        # what the recorder receives went over the wire: decode(encode(m))
        per_epoch.append([messages.decode(m.kind, messages.encode(m)) for m in msgs])
    return trace, per_epoch


def _core(sc, run_dir, **kw) -> RecorderCore:
    kw.setdefault("epochs", EPOCHS)
    return RecorderCore(RUN, run_dir, dimension=sc.dimension, mobiles=sc.mobile_ids,
                        capture_radius=sc.navigation.capture_radius,
                        anchors=sc.anchor_positions(),
                        counters=messages.DropCounter(service="recorder/0",
                                                      logger=logging.getLogger("test")),
                        scenario=sc.name, **kw)


def _feed(core: RecorderCore, per_epoch, epochs) -> None:
    for j in epochs:
        for m in per_epoch[j]:
            core.handle(m)
            core.counters.ok(m.kind)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _without_rebuilt(s: dict) -> dict:
    s = json.loads(json.dumps(s, default=float))
    s["recording"] = {k: v for k, v in s["recording"].items() if k not in ("rebuilt",
                                                                            "repaired")}
    return s


SHARED = ("target_rmse_m", "mobile_rmse_m", "capture_epoch", "final_range_m", "solve_ms_p50",
          "solve_ms_p95", "status_counts", "target_nees_mean", "target_nees_within_95",
          "mobile_nees_mean", "sdp_target_rmse_m", "sdp_mobile_rmse_m", "rejected_toa")


def test_the_scorer_gives_the_same_numbers_offline_and_through_the_recorder(
        sc, trace_and_messages, tmp_path):
    trace, per_epoch = trace_and_messages
    offline = summarize_runs([score_trace(trace)], sc.navigation.capture_radius)
    core = _core(sc, tmp_path / RUN)
    core.start(-1)
    _feed(core, per_epoch, range(EPOCHS))
    live = core.finish(png=False)
    for key in SHARED:
        assert live[key] == pytest.approx(offline[key]), key
    assert live["target_nees_mean"] is not None and live["sdp_target_rmse_m"] is not None
    assert live["rejected_toa"] == {"gate": 3}
    assert live["epochs_estimated"] == EPOCHS and live["recording"]["complete"]


def test_finish_writes_summary_and_png_and_the_file_alone_gives_the_same_summary(
        sc, trace_and_messages, tmp_path):
    _, per_epoch = trace_and_messages
    run_dir = tmp_path / RUN
    core = _core(sc, run_dir)
    core.start(-1)
    _feed(core, per_epoch, range(EPOCHS))
    core.note_health({"fusion/0": {"late": 2, "estimator": "kalman", "state": "running"},
                      "target/0": {"epoch": EPOCHS - 1, "state": "done"}})
    live = core.finish()
    assert json.loads((run_dir / "summary.json").read_text()) == json.loads(
        json.dumps(live, default=float))
    from toatrack.plots import RUN_FIGURE_DPI, RUN_FIGURE_SIZE

    assert _png_size(run_dir / "summary.png") == (int(RUN_FIGURE_SIZE[0] * RUN_FIGURE_DPI),
                                                  int(RUN_FIGURE_SIZE[1] * RUN_FIGURE_DPI))
    verify(run_dir)
    rebuilt, _, _ = summarize_recording(run_dir)
    assert rebuilt["recording"]["rebuilt"] is True
    assert _without_rebuilt(rebuilt) == _without_rebuilt(live)
    assert live["fusion"]["late"] == 2 and live["messages"]["toa"]["late"] == 2
    assert live["recording"]["stop"] == "end-of-run"


def test_a_restarted_recorder_continues_in_a_new_segment(sc, trace_and_messages, tmp_path):
    _, per_epoch = trace_and_messages
    run_dir = tmp_path / RUN
    first = _core(sc, run_dir)
    first.start(-1)
    _feed(first, per_epoch, range(10))
    first.checkpoint()
    first.rec.close()  # gone without finishing (as after a kill, but with a whole file)
    size = (run_dir / f"{RUN}.rrd").stat().st_size

    second = _core(sc, run_dir)
    assert Path(second.state.path).name == f"{RUN}.1.rrd"
    second.start(14)
    _feed(second, per_epoch, range(15, EPOCHS))
    live = second.finish(png=False)
    assert (run_dir / f"{RUN}.rrd").stat().st_size == size  # not overwritten
    assert [p.name for p in segments(run_dir)] == [f"{RUN}.rrd", f"{RUN}.1.rrd"]
    rec = live["recording"]
    assert rec["restarts"] == 1 and rec["segments"] == [f"{RUN}.rrd", f"{RUN}.1.rrd"]
    assert live["epochs_estimated"] == 15
    assert rec["missing"] == {"recorder-down": "10-14"} and not rec["complete"]
    assert "5 of 20 epochs missing" in rec["reason"]
    # the counters of both processes add up
    assert live["messages"]["estimate"]["received"] == 15
    rebuilt, _, _ = summarize_recording(run_dir / f"{RUN}.rrd")
    assert _without_rebuilt(rebuilt) == _without_rebuilt(live)
    assert any("recorder restarted (segment 1)" in t for t in read_events(run_dir))


KILLED = textwrap.dedent(
    """
    import logging, sys, time
    from toatrack import messages
    from toatrack.scenario import load_scenario
    from toatrack.services.recorder import RecorderCore
    from toatrack.services.target import TargetEmitter

    sc = load_scenario("example1")
    core = RecorderCore("killed", sys.argv[1], dimension=2, mobiles=sc.mobile_ids,
                        capture_radius=0.5, epochs=40, anchors=sc.anchor_positions(),
                        counters=messages.DropCounter(logger=logging.getLogger("k")),
                        scenario=sc.name, recording={"flush_s": 0.05})
    core.start(-1)
    target = TargetEmitter(sc, "killed")
    for j in range(25):
        core.handle(target.emission(j))
        core.note_health({"target/0": {"epoch": j + 5}})
        core.checkpoint()
        core.loop_tick()
        time.sleep(0.02)
    core.rec.flush()
    print("ready", flush=True)
    time.sleep(60)
    """
)


@pytest.mark.integration
def test_after_a_kill_the_file_is_repaired_and_the_summary_rebuilt(tmp_path):
    run_dir = tmp_path / "killed"
    script = tmp_path / "killed.py"
    script.write_text(KILLED)
    proc = subprocess.Popen([sys.executable, str(script), str(run_dir)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (run_dir / "summary.json").exists()
    with pytest.raises(RuntimeError):
        verify(run_dir)  # no footer
    s = rebuild(run_dir)
    rec = s["recording"]
    assert rec["repaired"][0]["repaired"] and rec["stop"] == "killed"
    verify(run_dir)
    assert (run_dir / "summary.json").exists() and (run_dir / "summary.png").exists()
    assert s["epochs_truth"] == 25
    # the target had emitted up to epoch 29 of a 40-epoch run: the recorder did not end
    # cleanly, so nothing says the run stopped early: the whole tail is missing, and why
    # (it said "complete" up to the last epoch it heard of, issue 15)
    assert rec["missing"] == {"recorder-killed": "25-39"}, rec
    assert rec["epochs_expected"] == 40 and not rec["complete"]
    assert json.loads((run_dir / "summary.json").read_text())["recording"]["rebuilt"]


def test_a_full_inbox_drops_and_counts_with_the_epochs(sc, trace_and_messages, tmp_path):
    _, per_epoch = trace_and_messages
    core = _core(sc, tmp_path / RUN, inbox=30)
    core.start(-1)
    offered = [m for j in range(EPOCHS) for m in per_epoch[j]]
    accepted = [core.offer(m) for m in offered[:200]]
    assert accepted.count(True) == 30 and accepted.count(False) == 170
    assert sum(core.state.dropped.values()) == 170
    assert core.drain() == 30
    live = core.finish(png=False)
    rec = live["recording"]
    assert rec["dropped"] == core.state.dropped and not rec["complete"]
    assert set(rec["missing"]) == {"inbox-full"}, rec
    # the epochs whose target truth was dropped are the ones said missing
    lost = sorted({m.epoch for m, ok in zip(offered[:200], accepted, strict=True)
                   if not ok and isinstance(m, messages.Emission) and m.emitter == TARGET_ID})
    assert rec["epochs_missing"] >= len(lost) > 0


def test_a_stall_is_detected_and_names_the_epochs_it_lost(sc, trace_and_messages, tmp_path):
    _, per_epoch = trace_and_messages
    core = _core(sc, tmp_path / RUN, epoch_wall_s=1.0, lease_s=3.0)
    core.start(-1)
    t = time.monotonic()
    core.loop_tick(t)
    _feed(core, per_epoch, range(5))
    core.loop_tick(t + 0.5)
    assert core.loop_tick(t + 4.5) == pytest.approx(4.0)  # SIGSTOPped, say
    # at risk: 4 epochs sent while it was stopped, 3 (a lease) while the links come back,
    # and one: epochs 5..12. 5 and 6 still came out of the socket buffers; 13 is later
    _feed(core, per_epoch, [5, 6, 9, *range(14, EPOCHS)])
    live = core.finish(png=False)
    rec = live["recording"]
    assert rec["missing"] == {"recorder-stalled": "7-8,10-12", "not-received": "13"}
    assert rec["stalls"] == [{"after_epoch": 4, "resume_epoch": 5, "until_epoch": 12,
                              "seconds": 4.0}]
    assert any("recorder stalled 4.0 s after epoch 4" in t for t in read_events(tmp_path / RUN))


def test_epochs_estimated_counts_the_run_s_epochs_only(sc, trace_and_messages, tmp_path):
    """summary.json showed epochs_estimated 61 of 60: every estimate the recorder got was
    counted, one for an epoch past the run's end (a forged one, or a run shorter than the
    recorder was told) too. Now only epochs 0..epochs-1 count."""
    _, per_epoch = trace_and_messages
    core = _core(sc, tmp_path / RUN, epochs=5)
    core.start(-1)
    _feed(core, per_epoch, range(5))
    forged = per_epoch[5][-2]  # an estimate of epoch 5, one past the run
    assert isinstance(forged, messages.EstimateMsg) and forged.epoch == 5
    core.handle(forged)
    live = core.finish(png=False)
    assert live["epochs_estimated"] == 5 and live["epochs"] == 5
    assert live["estimates_outside_run"] == 1
    assert sum(live["status_counts"].values()) == 5


def test_a_planned_stop_is_not_a_loss(sc, tmp_path):
    core = _core(sc, tmp_path / RUN)
    core.start(-1)
    keys = messages.Keys(RUN)
    core.on_liveliness(keys.health("anchor", 3), True)
    core.on_liveliness(keys.health("anchor", 3), False)  # mid-run: a loss
    core.on_liveliness(keys.health("anchor", 4) + "/stopping", True)  # announced
    core.on_liveliness(keys.health("anchor", 4), False)
    core.note_health({"anchor/5": {"state": "stopping"}})
    core.on_liveliness(keys.health("anchor", 5), False)
    core.note_health({"target/0": {"epoch": EPOCHS - 1, "state": "done"}})
    core.on_liveliness(keys.health("anchor", 6), False)  # after the run's end
    core.finish(png=False)
    events = read_events(tmp_path / RUN)
    assert "anchor/3 lost" in events
    for k in (4, 5, 6):
        assert f"anchor/{k} left (planned stop)" in events
    assert not any(t.startswith(("anchor/4 lost", "anchor/5 lost", "anchor/6 lost"))
                   for t in events)


def test_summarize_cli_rebuilds_and_says_why_incomplete(sc, trace_and_messages, tmp_path,
                                                       capsys):
    from toatrack.cli import main

    _, per_epoch = trace_and_messages
    run_dir = tmp_path / RUN
    core = _core(sc, run_dir)
    core.start(-1)
    _feed(core, per_epoch, [j for j in range(EPOCHS) if j != 7])
    core.finish(png=False)
    (run_dir / "summary.json").unlink()
    assert main(["summarize", str(run_dir), "--no-png"]) == 1
    out = capsys.readouterr().out
    assert "INCOMPLETE: 1 of 20 epochs missing from the recording (7 not-received)" in out, out
    assert json.loads((run_dir / "summary.json").read_text())["epochs_estimated"] == 19
    assert main(["summarize", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("toatrack summarize: ") and err.count("\n") == 1, err


def test_handoff_decodes_off_the_callers_thread_in_order_and_counts_what_does_not_fit():
    import threading as _threading

    from toatrack.services.recorder.limits import Handoff

    gate = _threading.Event()
    seen: list[tuple[int, str]] = []
    full: list[int] = []

    def slow(sample: int) -> None:
        gate.wait(5.0)
        seen.append((sample, _threading.current_thread().name))

    h = Handoff(slow, maxsize=3, on_full=full.append)
    for i in range(6):  # the first is taken at once, three wait, two do not fit
        h(i)
        if i == 0:
            for _ in range(100):
                if h.pending() == 0:
                    break
                _threading.Event().wait(0.01)
    assert full == [4, 5] and h.pending() == 3
    gate.set()
    h.close()
    assert [s for s, _ in seen] == [0, 1, 2, 3]
    assert {name for _, name in seen} == {"recorder-decode"}
