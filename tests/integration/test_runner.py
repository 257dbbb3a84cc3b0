"""`toatrack launch` as a process: a normal run, SIGTERM mid-run, SIGKILL of the runner."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toatrack.launch.plan import DEFAULT_START_MODE
from toatrack.recording import verify
from toatrack.transport import RECORDER_EXIT_DEADLINE_S

from .conftest import free_port, listening_ports, log_of, pid_alive

pytestmark = pytest.mark.integration


def launch(tmp_path, run_id, *extra):
    port = free_port()
    cmd = [sys.executable, "-m", "toatrack.launch", "example1", "--run-id", run_id,
           "--out", str(tmp_path), "--port", str(port), "--quiet", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    return proc, port


def child_pids(log_path) -> set[int]:
    text = log_path.read_text() if log_path.exists() else ""
    return {int(p) for p in re.findall(r"\(pid (\d+)\)", text)}


def wait_for_line(log_path, needle, timeout=90.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if log_path.exists() and needle in log_path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"no {needle!r} in {log_path}")


def reap(proc, pids, port):
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()
    for p in pids:
        try:
            os.killpg(p, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def assert_nothing_left(pids, port, timeout=10.0):
    end = time.time() + timeout
    while time.time() < end and ([p for p in pids if pid_alive(p)]
                                 or port in listening_ports()):
        time.sleep(0.1)
    assert not [p for p in pids if pid_alive(p)], "orphans left"
    assert port not in listening_ports()


def test_launch_completes_and_prints_the_summary(tmp_path):
    proc, port = launch(tmp_path, "cli-ok", "--epochs", "12", "--speed", "8")
    pids: set[int] = set()
    try:
        out, err = proc.communicate(timeout=120)
        pids = child_pids(tmp_path / "cli-ok" / "launch.log")
        assert proc.returncode == 0, err.decode()[-3000:]
        summary = json.loads((tmp_path / "cli-ok" / "summary.json").read_text())
        assert summary["epochs_estimated"] >= 12 * 0.95
        text = out.decode()
        assert re.search(rf"epochs estimated\s+{summary['epochs_estimated']}/12", text)
        assert "target RMSE" in text and "fusion latency" in text
        assert "progress:" not in err.decode()  # --quiet: no progress display
        verify(tmp_path / "cli-ok" / "cli-ok.rrd")
        log = (tmp_path / "cli-ok" / "launch.log").read_text()
        assert "[fusion] " in log and "[anchor-14] " in log  # prefixed service lines
    finally:
        reap(proc, pids, port)
    assert len(pids) == 21 + (DEFAULT_START_MODE == "zygote")  # and the zygote's
    assert_nothing_left(pids, port)


def test_sigterm_to_the_runner_leaves_a_complete_recording(tmp_path):
    log = tmp_path / "cli-term" / "launch.log"
    proc, port = launch(tmp_path, "cli-term", "--epochs", "200", "--speed", "5")
    pids: set[int] = set()
    try:
        wait_for_line(log, "clock starts")
        time.sleep(2.0)
        pids = child_pids(log)
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
        assert proc.returncode == 1  # stopped before the run completed
        assert "run incomplete: stopped" in err.decode()
        summary = json.loads((tmp_path / "cli-term" / "summary.json").read_text())
        assert 3 <= summary["epochs_estimated"] < 200
        verify(tmp_path / "cli-term" / "cli-term.rrd")
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)


@pytest.mark.parametrize("mode", ["parallel", "zygote"])
def test_sigkill_to_the_runner_leaves_no_orphan(tmp_path, mode):
    log = tmp_path / "cli-kill" / "launch.log"
    proc, port = launch(tmp_path, "cli-kill", "--epochs", "200", "--speed", "5",
                        "--start-mode", mode)
    pids: set[int] = set()
    try:
        wait_for_line(log, "clock starts")
        time.sleep(1.0)
        pids = child_pids(log)  # the services' and, in zygote mode, the zygote's
        assert len(pids) == 21 + (mode == "zygote"), log.read_text()[-3000:]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        # SIGTERM by PDEATHSIG; whatever is stuck then ends at its exit deadline (the
        # recorder's is the longest), at the latest by SIGALRM a second later
        assert_nothing_left(pids, port, timeout=RECORDER_EXIT_DEADLINE_S + 8.0)
        # the children got SIGTERM (PDEATHSIG): the recorder still closed its recording
        end = time.time() + 10
        while time.time() < end and not (tmp_path / "cli-kill" / "summary.json").exists():
            time.sleep(0.1)
        verify(tmp_path / "cli-kill" / "cli-kill.rrd")
    finally:
        reap(proc, pids, port)


class _Proc:
    def __init__(self, rc):
        self.rc, self.pid, self.returncode = rc, 0, rc

    def poll(self):
        return self.rc


def test_completion_needs_all_epochs_the_last_estimate_and_95_percent(tmp_path):
    from toatrack.launch import Runner

    r = Runner("example1", run_id="done-rule", out=tmp_path, epochs=40, log=None)
    try:
        r.children["target"].proc = _Proc(0)
        r.estimates = {j: None for j in range(40)}
        assert r.incomplete() == ""
        r.estimates = {j: None for j in range(1, 40)}  # 39/40 = 97.5 %: still fine
        assert r.incomplete() == ""
        del r.estimates[39]
        assert "last epoch" in r.incomplete()
        r.estimates = {j: None for j in range(37, 40)}  # the last one, but 3/40
        assert "only 3 of 40" in r.incomplete()
        r.estimates = {j: None for j in range(40)}
        r.children["target"].proc = _Proc(1)  # stopped early / never started its clock
        assert "did not emit" in r.incomplete()
        r.children["target"].proc = _Proc(0)
        # fusion's own counters say it never got past epoch 28: the last epoch's Estimate
        # on the wire (forged, in an insecure run) does not complete the run
        r.fusion_status = {"last_epoch": 28, "estimated": 29}
        assert "last epoch" in r.incomplete()
        r.fusion_status = {"last_epoch": 39, "estimated": 37}  # and its count caps ours
        assert "only 37 of 40" in r.incomplete()
        r.fusion_status = {"last_epoch": 39, "estimated": 40}
        assert r.incomplete() == ""
        r.stop.set()
        assert "stopped" in r.incomplete()
    finally:
        r._log_file.close()


def test_target_does_not_start_its_clock_without_its_services():
    port = free_port()  # nobody there
    p = subprocess.run([sys.executable, "-m", "toatrack.services.target", "-e",
                        f"tcp/127.0.0.1:{port}", "--run-id", "alone", "--wait-for", "fusion/0",
                        "--wait-timeout", "1", "--epochs", "3"],
                       capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert p.returncode == 1, p.stderr
    assert "not starting the clock" in p.stderr and "clock starts" not in p.stderr


def test_service_with_a_bad_scenario_says_so_in_one_line():
    p = subprocess.run([sys.executable, "-m", "toatrack.services.anchor", "--id", "0",
                        "--scenario", "no-such-scenario"],
                       capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert p.returncode == 2
    assert p.stderr.startswith("toatrack anchor: bad scenario: ") and "Traceback" not in p.stderr


TOATRACK = str(Path(sys.executable).parent / "toatrack")


def test_sigterm_during_start_up_says_so(tmp_path):
    log = tmp_path / "cli-early" / "launch.log"
    port = free_port()
    proc = subprocess.Popen([TOATRACK, "launch", "--run-id", "cli-early", "--out", str(tmp_path),
                             "--port", str(port), "--epochs", "50"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    pids: set[int] = set()
    try:
        wait_for_line(log, "[router] ")  # the router is up, the rest still starting
        assert "every service ready" not in log.read_text()
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
        pids = child_pids(log)
        assert proc.returncode == 1, err.decode()
        assert "run incomplete: stopped by SIGTERM during start-up (" in err.decode()
        assert "Traceback" not in err.decode()
        rec = json.loads((tmp_path / "cli-early" / "launch.json").read_text())
        assert rec["status"] == "incomplete" and "during start-up" in rec["reason"]
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)


def test_a_forged_last_estimate_does_not_end_the_run(make_runner):
    """Issue 7: one Estimate for the last epoch, from an independent session of an
    insecure run, ended the run at epoch 28 of 60 and blamed the target."""
    import zenoh

    from toatrack import messages, transport

    epochs = 30
    r = make_runner(scenario="example1", run_id="forged-end", speed=6.0, epochs=epochs,
                    estimator="wmma")
    assert r.start(), log_of(r)
    forged = messages.encode(messages.EstimateMsg(
        r.run_id, epochs - 1, "target/0", [1.0, 2.0], [0.0, 0.0], {"mobile/0": [0.0, 0.0]},
        "wmma", 1, 31, [], "ok", 0.0, 0.0, 1.0))
    with zenoh.open(transport.zenoh_config("peer", [r.router], [transport.DEFAULT_LISTEN])) as s:
        end = time.time() + 60
        while time.time() < end and max(r.estimates, default=-1) < 3:
            time.sleep(0.05)
        pub = s.declare_publisher(r.keys.estimate())
        end = time.time() + 5
        while time.time() < end and not pub.matching_status.matching:
            time.sleep(0.05)
        for _ in range(3):
            pub.put(forged)
            time.sleep(0.1)
        assert r.estimates[epochs - 1].sent == 1.0  # it was delivered to the runner
        at = r.current_epoch()
        assert at < epochs - 5
        done = r.wait_done()
        pub.undeclare()
    assert done, (r.failure, log_of(r))
    assert r.current_epoch() == epochs - 1 and r.target_finished()
    assert r.fusion_status["last_epoch"] == epochs - 1
    r.shutdown()


def test_a_killed_recorder_is_restarted_and_the_missing_epochs_are_reported(tmp_path):
    log = tmp_path / "cli-rec" / "launch.log"
    port = free_port()
    proc = subprocess.Popen([TOATRACK, "launch", "--run-id", "cli-rec", "--out", str(tmp_path),
                             "--port", str(port), "--epochs", "50", "--speed", "6"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    pids: set[int] = set()
    try:
        wait_for_line(log, "clock starts")
        time.sleep(2.0)
        m = re.search(r"\[recorder\] .*\(pid (\d+)\)", log.read_text())
        os.kill(int(m.group(1)), signal.SIGKILL)
        out, err = proc.communicate(timeout=180)
        pids = child_pids(log)
        text = out.decode() + err.decode()
        assert "WARNING: recorder died (killed by SIGKILL)" in text and "restarting" in text
        rec = json.loads((tmp_path / "cli-rec" / "launch.json").read_text())
        assert rec["restarts"] == {"recorder": 1}
        path = tmp_path / "cli-rec" / "summary.json"
        summary = json.loads(path.read_text()) if path.exists() else None
        if summary is None:  # the restarted recorder was stopped before it wrote one
            assert proc.returncode == 1 and rec["status"] == "incomplete"
            assert rec["reason"].startswith("no summary.json was written")
            assert "run incomplete: no summary" in err.decode()
        elif summary["epochs_estimated"] < rec["epochs_estimated"]:
            # the recording lost epochs: said, and the run is not "completed"
            assert proc.returncode == 1 and rec["status"] == "incomplete"
            assert "the recording is missing" in rec["reason"]
            assert "run incomplete: the recording is missing" in err.decode()
        else:  # a restarted recorder that loses nothing (a new segment)
            assert proc.returncode == 3 and rec["status"] == "completed"
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)


def test_a_stalled_recorder_is_reported(make_runner):
    r = make_runner(scenario="example1", run_id="rec-stall", speed=5.0, epochs=45,
                    estimator="wmma")
    seen: list[str] = []
    r.on_warning = seen.append
    assert r.start(), log_of(r)
    rec = r.children["recorder"].proc

    def stall():
        end = time.time() + 60
        while time.time() < end and r.current_epoch() < 5:
            time.sleep(0.05)
        os.kill(rec.pid, signal.SIGSTOP)
        time.sleep(4.5)
        os.kill(rec.pid, signal.SIGCONT)

    import threading

    t = threading.Thread(target=stall, daemon=True)
    t.start()
    r.wait_done()
    t.join()
    r.shutdown()
    assert [i for i in r.incidents if i["kind"] == "stalled"], (seen, log_of(r))
    assert any("the recorder is stalled" in w for w in seen)
    assert not [i for i in r.incidents if i["kind"] == "died"]


def test_the_clock_is_never_restarted_and_its_death_ends_the_run(make_runner):
    r = make_runner(scenario="example1", run_id="kill-clock", speed=5.0, epochs=60,
                    estimator="wmma")
    assert r.start(), log_of(r)
    end = time.time() + 60
    while time.time() < end and max(r.estimates, default=-1) < 4:
        time.sleep(0.05)
    os.killpg(r.children["target"].proc.pid, signal.SIGKILL)
    t0 = time.time()
    assert not r.wait_done()
    assert time.time() - t0 < 5  # ended at once, not at the run's deadline
    r.shutdown()
    assert r.failure == ("target died (killed by SIGKILL) and was not restarted (restart "
                         "policy never)"), r.failure
    assert r.children["target"].restarts == 0
    assert [i["process"] for i in r.incidents] == ["target"]
