"""What a service costs to start: CPU seconds of `-h`, and CPU seconds and wall time of a
real start (a router on a free loopback port, the service connected to it, measured at
its "ready" log line, before it is stopped).

    python benchmarks/startup.py                       # every service, 5 repeats
    python benchmarks/startup.py --services anchor,fusion --repeats 9
    python benchmarks/startup.py --cold                # fusion without the tuning caches

CPU seconds are the process's own user + system time (from /proc at "ready", from
wait4's rusage for `-h`): what 15 anchors starting together on 2 cores pay. Wall time is
printed too but is only comparable side by side on an idle machine. `--cold` points
XDG_CACHE_HOME at an empty directory (the Kalman process-noise cache: a scenario that is
not bundled pays the search once).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SERVICES = ("anchor", "target", "mobile", "navigator", "fusion", "recorder")
# the target goes ready only once a subscriber matches its emissions: -h only
NO_REAL_START = ("target",)
TICKS = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_of(pid: int) -> float:
    """utime + stime of a running process (s)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def help_cpu(service: str, env: dict[str, str]) -> float:
    """CPU seconds of `python -P -m toatrack.services.<service> -h`."""
    proc = subprocess.Popen([sys.executable, "-P", "-m", f"toatrack.services.{service}", "-h"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{service} -h exited {proc.returncode}")
    return usage.ru_utime + usage.ru_stime


def real_start(service: str, port: int, run: str, env: dict[str, str], out: Path,
               timeout: float = 120.0) -> tuple[float, float]:
    """(CPU s, wall s) of one start of `service` up to its "ready" line."""
    argv = [sys.executable, "-P", "-m", f"toatrack.services.{service}", "--id", "0",
            "-e", f"tcp/127.0.0.1:{port}", "--run-id", run, "--wait-for", "",
            "--log-level", "INFO"]
    if service == "recorder":
        argv += ["--out", str(out)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            text=True)
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + timeout
        for line in proc.stderr:
            if " ready: " in line:
                cpu, wall = cpu_of(proc.pid), time.perf_counter() - t0
                return cpu, wall
            if time.monotonic() > deadline:
                break
        raise RuntimeError(f"{service} did not go ready (exit {proc.poll()})")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def spread(xs: list[float]) -> str:
    return f"{statistics.median(xs):.3f} (min {min(xs):.3f}, max {max(xs):.3f}, n {len(xs)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--services", default=",".join(SERVICES))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold", action="store_true",
                    help="an empty XDG_CACHE_HOME for every start")
    ap.add_argument("--no-real", action="store_true", help="only the -h figures")
    args = ap.parse_args(argv)
    services = [s for s in args.services.split(",") if s]
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="toatrack-startup-") as tmp:
        out = Path(tmp) / "runs"
        port = free_port()
        router = None
        if not args.no_real:
            router = subprocess.Popen([sys.executable, "-P", "-m", "toatrack.services.router",
                                       "-l", f"tcp/127.0.0.1:{port}"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      env=env)
            time.sleep(1.0)
        try:
            for service in services:
                h = [help_cpu(service, env) for _ in range(args.repeats)]
                line = f"{service:10s} -h CPU s {spread(h)}"
                if router is not None and service not in NO_REAL_START:
                    cpu, wall = [], []
                    for r in range(args.repeats):
                        run_env = env
                        if args.cold:
                            run_env = {**env, "XDG_CACHE_HOME": tempfile.mkdtemp(dir=tmp)}
                        c, w = real_start(service, port, f"startbench-{os.getpid()}-{r}",
                                          run_env, out)
                        cpu.append(c)
                        wall.append(w)
                    line += f"\n{'':10s} start CPU s {spread(cpu)}\n{'':10s} start wall s " \
                            f"{spread(wall)}"
                print(line, flush=True)
        finally:
            if router is not None:
                router.send_signal(signal.SIGTERM)
                try:
                    router.wait(10)
                except subprocess.TimeoutExpired:
                    router.kill()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
