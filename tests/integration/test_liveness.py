"""Liveness, not only liveliness (issue 15 item 3): a frozen service is reported by the
runner within a second of its deadline and waited for, one that stays frozen is killed
and restarted, no peer marks the others lost when a frozen one returns, a service notices
its own stall, and every service stops on SIGTERM within its grace."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from toatrack.services.topology import ANSWER_S, HANG_S
from toatrack.transport import EXIT_DEADLINE_S

from .conftest import log_of

pytestmark = pytest.mark.integration

SERVICE = textwrap.dedent("""
    import argparse, sys, time
    from toatrack import transport
    args = argparse.Namespace(run_id="alone", connect=[], listen=["tcp/127.0.0.1:0"])
    with transport.Service("probe", 0, args) as svc:
        svc.ready()
        svc.on_stall.append(lambda gap: print(f"stalled {gap:.1f}", flush=True))
        if sys.argv[1] == "stuck":
            svc.on_stop.append(lambda: time.sleep(60))  # a clean exit that never ends
        print("ready", flush=True)
        while svc.running(0.1):
            pass
""")


def probe(mode: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", SERVICE, mode], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def test_a_stop_stuck_in_its_clean_path_still_ends_within_the_grace():
    proc = probe("stuck")
    try:
        t0 = time.time()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        took = time.time() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert rc != 0 and took < EXIT_DEADLINE_S + 1.5 < 5.0 + 1.5, (rc, took)


def test_a_service_notices_its_own_stall():
    proc = probe("normal")
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.kill(proc.pid, signal.SIGCONT)
        assert proc.stdout is not None
        line = proc.stdout.readline().split()
        assert line[0] == "stalled" and 1.8 <= float(line[1]) < 10, line
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def freeze(pid: int, seconds: float | None, at: dict) -> None:
    os.killpg(pid, signal.SIGSTOP)
    at["t"] = time.time()
    if seconds is not None:
        time.sleep(seconds)
        os.killpg(pid, signal.SIGCONT)


def test_frozen_services_are_reported_waited_for_or_restarted(make_runner):
    # anchor-3 frozen 3 s (reported, waited for); anchor-5 frozen for good (killed at its
    # hang limit and restarted); nobody else is marked lost; the run completes
    r = make_runner(scenario="example1", run_id="frozen", speed=5.0, epochs=110, secure=True)
    assert r.start(), log_of(r)
    end = time.time() + 60
    while time.time() < end and r.current_epoch() < 5:
        time.sleep(0.05)
    short: dict = {}
    long: dict = {}
    threading.Thread(target=freeze, args=(r.children["anchor-3"].proc.pid, 3.0, short),
                     daemon=True).start()
    threading.Thread(target=freeze, args=(r.children["anchor-5"].proc.pid, None, long),
                     daemon=True).start()
    done = r.wait_done()
    r.shutdown()
    log = log_of(r)
    assert done, (r.failure, log[-3000:])
    silent = {i["process"]: i for i in r.incidents if i["kind"] == "silent"}
    assert set(silent) == {"anchor-3", "anchor-5"}, r.incidents
    for name, at in (("anchor-3", short), ("anchor-5", long)):
        reported = r.t_start + silent[name]["t"] - at["t"]
        assert reported <= ANSWER_S + 1.0, (name, reported)
        assert silent[name]["process_state"].startswith("stopped")
    assert 2.5 < silent["anchor-3"]["back_after_s"] < HANG_S and not silent["anchor-3"].get(
        "killed"), silent["anchor-3"]
    hung = [i for i in r.incidents if i["kind"] == "hung"]
    assert [(i["process"], i["restarted"]) for i in hung] == [("anchor-5", True)], hung
    assert r.t_start + hung[0]["t"] - long["t"] <= HANG_S + 1.0
    assert r.children["anchor-5"].restarts == 1 and r.children["anchor-3"].restarts == 0
    # the frozen anchor's return and the other's restart mark no third service lost
    lost = [ln for ln in log.splitlines() if " lost" in ln and "anchor/5" not in ln]
    assert not lost, lost
    assert "ignored SIGTERM" not in log  # every service stopped within its grace
