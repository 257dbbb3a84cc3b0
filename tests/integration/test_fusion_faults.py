"""Faults aimed at fusion itself (issue 15.2, 15.3), real processes in the default secure
mode with the default tracker:

* one well-formed Toa dated 30 epochs ahead, sent on a legitimate anchor's own key (its
  own certificate): fusion's clock comes from a quorum of anchors, so it is dropped as
  ahead of the clock and counted; no epoch is predicted because of it;
* fusion frozen 3 s (SIGSTOP, SIGCONT): the epochs it missed come from the run's store, it
  does not mark every anchor lost when its own link is re-made, the run completes, and it
  stops on SIGTERM within the runner's grace afterwards."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
import zenoh

from toatrack import messages, transport
from toatrack.model import TARGET_ID

from .conftest import KALMAN_TUNED, log_of

pytestmark = pytest.mark.integration


def at_epoch(r, epoch: int, fn) -> threading.Thread:
    def go():
        end = time.time() + 120
        while time.time() < end and r.current_epoch() < epoch:
            time.sleep(0.01)
        fn()

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def statuses(r) -> list[str]:
    return [r.estimates[j].status if j in r.estimates else "missing" for j in range(r.epochs)]


def test_a_future_dated_sample_from_a_real_anchor_predicts_nothing(make_runner):
    r = make_runner(scenario="example1", run_id="future", speed=5.0, epochs=45, secure=True,
                    anchor_args=["--jitter", "none"], overrides=KALMAN_TUNED)
    assert r.start(), log_of(r)
    box: dict = {}

    def forge():
        who = transport.secure_identity(r.secure_dir, "anchor", 3)  # anchor 3's own key
        conf = transport.zenoh_config("client", [r.router], None, secure=who)
        with zenoh.open(conf) as s:
            pub = s.declare_publisher(r.keys.toa("anchor/3", TARGET_ID),
                                      encoding=messages.ENCODINGS[messages.TOA])
            end = time.time() + 10
            while not pub.matching_status.matching and time.time() < end:
                time.sleep(0.02)
            k = r.current_epoch()
            j = k + 30
            pub.put(messages.encode(messages.Toa(
                r.run_id, j, "anchor/3", TARGET_ID, j * r.sc.epoch_interval + 1e-7,
                [float(x) for x in r.sc.anchors[3]], time.time())))
            box["epoch"] = k
            time.sleep(0.5)
            pub.undeclare()

    t = at_epoch(r, 12, forge)
    done = r.wait_done()
    status = r.query_fusion()
    t.join(10)
    r.shutdown()
    assert done and "epoch" in box, (r.failure, log_of(r))
    st = statuses(r)
    k = box["epoch"]
    assert st[k:].count("predicted") == 0 and st.count("missing") == 0, st
    # dropped as ahead of the clock, and counted (health and the message counters)
    assert status["clock"]["ahead"]["dropped"] >= 1, status["clock"]
    assert status["messages"]["toa"]["reasons"].get("ahead-of-clock", 0) >= 1
    assert status["late"] <= 2, status["late_by_receiver"]  # the real samples were on time


def test_a_frozen_fusion_catches_up_and_stops_on_sigterm(make_runner):
    r = make_runner(scenario="example1", run_id="freeze", speed=5.0, epochs=60, secure=True,
                    anchor_args=["--jitter", "none"], overrides=KALMAN_TUNED)
    assert r.start(), log_of(r)
    box: dict = {}

    def freeze():
        pid = r.children["fusion"].proc.pid
        os.killpg(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.killpg(pid, signal.SIGCONT)
        box["cont"] = r.current_epoch()

    t = at_epoch(r, 15, freeze)
    done = r.wait_done()
    status = r.query_fusion()
    t.join(10)
    t0 = time.time()
    r.shutdown()
    log = log_of(r)
    assert done and "cont" in box, (r.failure, log)
    st = statuses(r)
    after = [j for j in range(box["cont"] + 1, r.epochs) if st[j] != "ok"]
    assert len(after) <= 3, ({j: r.estimates[j].detail for j in after if j in r.estimates},
                             log)
    # the epochs of the freeze were estimated, none closed empty or only predicted: their
    # samples were queued by Zenoh or come from the publishers' caches (zenoh.ext), so a
    # 3 s freeze may need nothing from the run's store (`recovered` counts what did)
    odd = {j: s for j, s in enumerate(st) if s in ("missing", "predicted")}
    assert not odd, (odd, box, status, log)
    assert status["stalls"], status  # fusion noticed its own stall
    assert log.count("lost (liveliness token gone)") < len(r.sc.anchors) // 2, log
    # it honoured SIGTERM: exited by itself (status 0) within the runner's grace
    assert "fusion ignored SIGTERM" not in log
    assert r.children["fusion"].proc.returncode == 0, (r.children["fusion"].proc.returncode,
                                                       time.time() - t0)
