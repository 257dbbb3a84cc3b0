"""Fixtures for the integration tests: real processes, real Zenoh sessions, loopback only.

Every runner a test makes is torn down by a finalizer that kills its process groups by
PID, then the test asserts that no process of it is left and its router port is free."""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import pytest

from toatrack.launch import Runner

# Example 1's tuned Kalman process noise (what kalman.tune_process_noise finds for it):
# given as an override, fusion skips the search at start (3+ CPU s, minutes on a loaded
# 2-core host; the lean branch removes it, issue 17.2) and runs the very same settings
KALMAN_TUNED = ["estimator.kalman.process_noise=0.012115276586285889"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pid_alive(pid: int) -> bool:
    """True for a live, non-zombie process (read from /proc, no psutil)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def listening_ports() -> set[int]:
    """TCP ports in LISTEN state on this host (from /proc/net/tcp{,6}, like `ss -ltn`)."""
    ports = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 3 and cols[3] == "0A":
                ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def listening_ports_of(pids: list[int]) -> set[int]:
    """Ports that the given processes still listen on (their socket inodes in /proc)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                try:
                    target = os.readlink(f"/proc/{pid}/fd/{fd}")
                except OSError:
                    continue
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except (FileNotFoundError, PermissionError):
            continue
    ports = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(name).read_text().splitlines()[1:]:
            cols = line.split()
            if len(cols) > 9 and cols[3] == "0A" and cols[9] in inodes:
                ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def kill_everything(runner: Runner) -> None:
    for pid in runner.pids():
        for kill in (os.killpg, os.kill):
            try:
                kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    for c in runner.children.values():
        if c.proc is not None:
            try:
                c.proc.wait(timeout=5)
            except Exception:
                pass


@pytest.fixture
def make_runner(tmp_path):
    """make_runner(**Runner kwargs) -> a Runner on a free port writing under tmp_path."""
    made: list[Runner] = []

    def make(**kw) -> Runner:
        kw.setdefault("out", tmp_path / "runs")
        kw.setdefault("port", free_port())
        kw.setdefault("log", None)
        r = Runner(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        try:
            r.shutdown()
        except Exception:
            pass
        kill_everything(r)
    time.sleep(0.2)
    for r in made:
        left = [p for p in r.pids() if pid_alive(p)]
        assert not left, f"processes left behind: {left}"
        assert r.port not in listening_ports(), f"router port {r.port} still bound"


def log_of(r: Runner) -> str:
    return (r.run_dir / "launch.log").read_text()
