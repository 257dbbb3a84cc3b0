"""`toatrack launch` as a person sees it: under a pseudo-terminal (the live display, the
summary, no WARNING on a normal run; the warning, the restart and exit status 3 when a
service is killed mid-run), through a pipe (plain lines, no control character), from a
working directory holding a module that would shadow a library one; then `toatrack runs`
and `toatrack show --no-viewer` on the runs the test made."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from .conftest import free_port
from .test_runner import assert_nothing_left, child_pids, reap

pytestmark = pytest.mark.integration

COLS, ROWS = 132, 40
CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # anything but \t and \n
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\r")


def screen_text(raw: str) -> str:
    """What the terminal received, without its escape sequences (the words only)."""
    return ANSI.sub("", raw)


# the installed `toatrack` command, as a person runs it (`python -m` would put the working
# directory on the runner's own sys.path)
TOATRACK = str(Path(sys.executable).parent / "toatrack")


def launch_cmd(tmp_path, run_id, port, *extra):
    return [TOATRACK, "launch", "example1", "--run-id", run_id,
            "--out", str(tmp_path / "runs"), "--port", str(port), *extra]


def run_in_pty(cmd, cwd, timeout=150.0, during=None):
    """Run `cmd` on a pseudo-terminal of COLS x ROWS; `during(text_so_far)` is called as
    output arrives. Returns (exit status, everything the terminal received)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLS, 0, 0))
    env = dict(os.environ, TERM="xterm-256color", COLUMNS=str(COLS), LINES=str(ROWS))
    env.pop("NO_COLOR", None)
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=env,
                            start_new_session=True)
    os.close(slave)
    chunks: list[bytes] = []
    end = time.time() + timeout
    try:
        while time.time() < end:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child side closed
                    data = b""
                if not data and proc.poll() is not None:
                    break
                chunks.append(data)
                if during is not None:
                    during(b"".join(chunks).decode(errors="replace"))
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=max(1.0, end - time.time()))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        os.close(master)
    return rc, b"".join(chunks).decode(errors="replace"), proc


def test_pty_launch_shows_the_live_display_and_the_summary_without_warnings(tmp_path):
    port = free_port()
    log = tmp_path / "runs" / "pty-ok" / "launch.log"
    rc, raw, proc = run_in_pty(launch_cmd(tmp_path, "pty-ok", port, "--epochs", "12",
                                          "--speed", "8"), cwd=tmp_path)
    pids = child_pids(log)
    text = screen_text(raw)
    try:
        assert rc == 0, text[-3000:]
        assert "\x1b[" in raw  # drawn in place: cursor and colour sequences
        assert "starting" in text and "services ready" in text  # the start-up display
        assert re.search(r"epoch 12/12", text) and "latency p50" in text  # the live figures
        assert "━" in text  # the progress bar
        summary = json.loads((tmp_path / "runs" / "pty-ok" / "summary.json").read_text())
        assert re.search(rf"epochs estimated\s+{summary['epochs_estimated']}/12", text)
        assert "target RMSE" in text and "capture epoch" in text
        assert "WARNING" not in text, text[-3000:]
        assert "[fusion]" not in text  # service logs stay in launch.log without -v
        assert "[fusion] " in log.read_text()
        # the last lines: the viewer command and the picture
        assert "summary.png" in text.strip().splitlines()[-1]
        assert "rerun " in text.strip().splitlines()[-2]
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)


def test_pty_launch_with_a_service_killed_mid_run_warns_restarts_and_says_so(tmp_path):
    port = free_port()
    log = tmp_path / "runs" / "pty-kill" / "launch.log"
    killed: dict = {}

    def during(_text):
        if killed or not log.exists():
            return
        text = log.read_text()
        if "clock starts" not in text or "every service ready" not in text:
            return  # mid-run: killed before the runner saw everyone ready is a start failure
        m = re.search(r"\[anchor-3\] .*\(pid (\d+)\)", text)
        if m:
            killed["pid"] = int(m.group(1))
            os.kill(killed["pid"], signal.SIGKILL)

    rc, raw, proc = run_in_pty(launch_cmd(tmp_path, "pty-kill", port, "--epochs", "60",
                                          "--speed", "8"), cwd=tmp_path, during=during)
    pids = child_pids(log)
    text = screen_text(raw)
    try:
        assert killed, text[-3000:]
        assert "WARNING" in text and "anchor-3 died (killed by SIGKILL)" in text, text[-3000:]
        assert "restarting" in text
        assert rc == 3, text[-3000:]  # completed, but a service died
        assert "services died and were restarted" in text
        rec = json.loads((tmp_path / "runs" / "pty-kill" / "launch.json").read_text())
        assert rec["status"] == "completed" and rec["exit_status"] == 3
        assert rec["restarts"] == {"anchor-3": 1}
        died = [i for i in rec["incidents"] if i["kind"] == "died"]
        assert [(i["process"], i["exit"], i["restarted"]) for i in died] == [
            ("anchor-3", "killed by SIGKILL", True)]
        assert "back_after_s" in died[0]  # and it came back
        assert re.search(r"restarts\s+anchor-3 x1", text)
        assert "WARNING: anchor-3 died" in log.read_text()
        assert len([p for p in pids if p == killed["pid"]]) == 1
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)


def test_piped_launch_is_plain_and_the_catalogue_lists_it(tmp_path):
    # a module in the working directory named like one the services import
    (tmp_path / "token.py").write_text("raise SystemExit('token.py from the cwd imported')\n")
    port = free_port()
    proc = subprocess.Popen(launch_cmd(tmp_path, "plain-1", port, "--epochs", "10",
                                       "--speed", "8"), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    pids: set[int] = set()
    try:
        out, err = proc.communicate(timeout=150)
        pids = child_pids(tmp_path / "runs" / "plain-1" / "launch.log")
        text = out.decode() + err.decode()
        assert proc.returncode == 0, text[-3000:]
        assert not CONTROL.search(text), repr(CONTROL.search(text))
        assert "progress: epoch 10/10" in err.decode()
        assert "WARNING" not in text
        summary = json.loads((tmp_path / "runs" / "plain-1" / "summary.json").read_text())
    finally:
        reap(proc, pids, port)
    assert_nothing_left(pids, port)

    # the catalogue: this run, with its figures, and an incomplete one beside it
    bad = tmp_path / "runs" / "stopped-1"
    bad.mkdir()
    (bad / "summary.json").write_text(json.dumps({**summary, "run": "stopped-1",
                                                  "epochs_estimated": 4, "epochs_truth": 4}))
    runs = subprocess.run([TOATRACK, "runs",
                           str(tmp_path / "runs")], capture_output=True, text=True, timeout=60)
    assert runs.returncode == 0, runs.stderr
    line = next(ln for ln in runs.stdout.splitlines() if ln.startswith("plain-1 "))
    cells = line.split()
    # the estimator as the launch ran it (summary.json has fusion's own word only if a
    # health poll reached fusion before this 1.25 s run ended: not always under load)
    launched = json.loads((tmp_path / "runs" / "plain-1" / "launch.json").read_text())
    assert "example1" in cells and launched["estimator"] in cells
    assert summary.get("fusion", {}).get("estimator") in (None, launched["estimator"])
    assert f"{summary['epochs_estimated']}/10" in cells
    assert f"{summary['target_rmse_m']:.3f}" in cells
    assert cells[-1] == "completed"
    stopped = next(ln for ln in runs.stdout.splitlines() if ln.startswith("stopped-1 "))
    assert "incomplete: the target emitted 4 of 10 epochs" in stopped
    show = subprocess.run([TOATRACK, "show", "plain-1", "--dir",
                           str(tmp_path / "runs"), "--no-viewer"],
                          capture_output=True, text=True, timeout=60)
    assert show.returncode == 0, show.stderr
    assert re.search(rf"target RMSE\s+{summary['target_rmse_m']:.3f} m", show.stdout)
    assert re.search(r"status\s+completed", show.stdout)
    assert "rerun " in show.stdout and "summary.png" in show.stdout
