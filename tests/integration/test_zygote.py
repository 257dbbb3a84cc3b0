"""The pre-forked start (issue 17 item 3): every service forked from one interpreter that
did the shared imports, each still its own process, session and group, the runner's
child (so it is waited for, restarted and dies with the runner), and each start within
its CPU budget (CPU seconds from the kernel, never wall time)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import free_port, listening_ports, log_of, pid_alive
from .test_runner import assert_nothing_left, child_pids, reap, wait_for_line

pytestmark = pytest.mark.integration

START_CPU_S = 0.3  # each service start (issue 17's goal) ...
HEAVY_START_CPU_S = 0.8  # ... fusion and the recorder
FIGURES: dict[str, float] = {}


def parent_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_forked_services_are_the_runners_children_and_start_within_budget(make_runner):
    r = make_runner(scenario="example1", run_id="forked", speed=5.0, epochs=50, secure=True,
                    start_mode="zygote")
    assert r.start(), log_of(r)
    assert r.zygote is not None and r.zygote.alive(), log_of(r)
    for c in r.children.values():
        assert parent_of(c.proc.pid) == os.getpid(), c.name  # re-parented to the runner
        assert os.getpgid(c.proc.pid) == c.proc.pid, c.name  # its own process group
    starts = {c.name: c.start_cpu_s for c in r.children.values()}
    FIGURES.update({k: v for k, v in starts.items() if v is not None})
    light = {k: v for k, v in starts.items() if k not in ("fusion", "recorder", "router")}
    assert len(light) == 18 and max(light.values()) <= START_CPU_S, light
    assert starts["recorder"] <= HEAVY_START_CPU_S, starts
    # a death is seen and the restart is forked too
    end = time.time() + 60
    while time.time() < end and r.current_epoch() < 5:
        time.sleep(0.05)
    old = r.children["anchor-3"].proc.pid
    os.killpg(old, signal.SIGKILL)
    assert r.wait_done(), (r.failure, log_of(r)[-3000:])
    r.shutdown()
    c = r.children["anchor-3"]
    assert c.restarts == 1 and c.history[0] == old and len(c.history) == 2
    assert "[launch] zygote:" not in log_of(r)  # nothing fell back to a new interpreter
    assert not pid_alive(r.zygote.proc.pid)


@pytest.mark.xfail(reason="fusion's start runs the Kalman process-noise search for the "
                          "default tracker (issue 17 item 2, the lean branch)", strict=False)
def test_fusion_starts_within_its_budget():
    if "fusion" not in FIGURES:
        pytest.skip("needs the run of the test above")
    assert FIGURES["fusion"] <= HEAVY_START_CPU_S, FIGURES


def test_a_killed_runner_leaves_no_forked_service_nor_the_zygote(tmp_path):
    port = free_port()
    log = tmp_path / "cli-zkill" / "launch.log"
    proc = subprocess.Popen([sys.executable, "-m", "toatrack.launch", "example1", "--run-id",
                             "cli-zkill", "--out", str(tmp_path), "--port", str(port),
                             "--quiet", "--epochs", "200", "--start-mode", "zygote"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    pids: set[int] = set()
    try:
        wait_for_line(log, "clock starts", timeout=180)
        pids = child_pids(log)
        assert "zygote ready" in log.read_text() and len(pids) == 22  # 21 + the zygote
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert_nothing_left(pids, port, timeout=20.0)
    finally:
        reap(proc, pids, port)
    assert port not in listening_ports()
