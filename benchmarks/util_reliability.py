"""Helpers of benchmarks/reliability.py: a real run on a free port, a fault at an epoch,
process figures from /proc, and the markdown table (median (min-max) over repeats)."""

from __future__ import annotations

import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from toatrack.launch import Runner
from toatrack.launch.base import cpu_seconds
from toatrack.model import TARGET_ID


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make(out: Path, name: str, *, epochs: int = 60, speed: float = 5.0, secure: bool = False,
         jitter: str | None = "none", estimator: str | None = None,
         anchor_args: tuple[str, ...] = (), **kw: Any) -> Runner:
    """A runner of Example 1 on a free port (jitter "none": the anchors' delays fixed, so
    a normal run has no degraded epoch; None: the default lognormal delays)."""
    args = [*([] if jitter is None else ["--jitter", jitter]), *anchor_args]
    return Runner("example1", run_id=f"rel-{name}-{int(time.time() * 1000) % 10**8}",
                  out=out, port=free_port(), speed=speed, epochs=epochs, estimator=estimator,
                  log=None, anchor_args=args, secure=secure, **kw)


def at_epoch(r: Runner, epoch: int, action: Callable[[], None], box: dict) -> threading.Thread:
    """A thread that runs `action` once the run reaches `epoch` (the runner's main loop,
    in wait_done, does the rest: this thread only injects the fault)."""

    def go() -> None:
        end = time.time() + 300
        while time.time() < end and r.current_epoch() < epoch:
            time.sleep(0.01)
        box["epoch"] = r.current_epoch()
        box["t"] = time.time()
        action()

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def kill_at(r: Runner, name: str, epoch: int, box: dict) -> threading.Thread:
    """SIGKILL child `name` at `epoch` (its restart is the runner's supervision's)."""
    return at_epoch(r, epoch, lambda: os.killpg(r.children[name].proc.pid, signal.SIGKILL),
                    box)


def finish(r: Runner) -> dict:
    try:
        done = r.wait_done()
    finally:
        r.shutdown()
    return {"completed": done, "failure": r.failure, "incidents": r.incidents}


def back_after(r: Runner, name: str) -> float:
    for inc in r.incidents:
        if inc.get("process") == name and "back_after_s" in inc:
            return float(inc["back_after_s"])
    return math.nan


def back_epoch(r: Runner, name: str) -> int:
    """The epoch the run was at when the restarted process's tokens were back up."""
    for inc in r.incidents:
        if inc.get("process") == name and "back_at_epoch" in inc:
            return int(inc["back_at_epoch"])
    return r.epochs


def statuses(r: Runner) -> list[str]:
    return [r.estimates[j].status if j in r.estimates else "missing" for j in range(r.epochs)]


def errors(r: Runner, emitter: str) -> dict[int, float]:
    """Position error of every "ok" estimate of `emitter` (the target or a mobile)."""
    truth = r.truth.get(emitter, {})
    out = {}
    for j, e in r.estimates.items():
        p = e.position if emitter == TARGET_ID else e.mobiles.get(emitter)
        if p is not None and j in truth and e.status == "ok":
            out[j] = math.dist(p, truth[j])
    return out


def epochs_on_disk(r: Runner) -> set[int]:
    """The epochs whose estimate the run's recording holds (every segment; the recording
    repaired first if the recorder left no summary)."""
    from toatrack.recording import read_entities

    if r.summary() is None:
        r.recover_recording()
    on_disk: set[int] = set()
    for rrd in r.run_dir.glob("*.rrd"):
        try:
            on_disk |= read_entities(rrd).get("world/target/estimate", set())
        except Exception:
            pass
    return on_disk


def pss_mb(pids: list[int]) -> float:
    """Summed PSS (shared pages split between the processes that map them)."""
    total = 0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            pass
    return total / 1024.0


def total_cpu(pids: list[int]) -> float:
    return sum(c for c in (cpu_seconds(p) for p in pids) if c is not None)


def burners(n: int) -> list[subprocess.Popen]:
    """n processes that only burn CPU (a loaded machine), stopped by `stop_burners`."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             start_new_session=True) for _ in range(n)]


def stop_burners(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
        p.wait()


# --------------------------------------------------------------------------- report


def spread(values: list) -> str:
    v = [x for x in values if isinstance(x, int | float) and x == x]
    if not v:
        return str(values[0]) if values else "-"
    if all(isinstance(x, int) for x in v) and min(v) == max(v):
        return str(v[0])
    med = statistics.median(v)
    return f"{med:.2f} ({min(v):.2f}-{max(v):.2f})" if len(v) > 1 else f"{med:.2f}"


def table(name: str, rows: list[dict]) -> str:
    keys = [k for k in rows[0] if k != "goal"]
    goal = sum(bool(r["goal"]) for r in rows)
    head = "| case | " + " | ".join(keys) + " | goal met |"
    line = "|---" * (len(keys) + 2) + "|"
    cells = []
    for k in keys:
        vals = [r.get(k) for r in rows]
        cells.append(spread(vals) if not isinstance(vals[0], str) else
                     " / ".join(dict.fromkeys(str(v) for v in vals)))
    return "\n".join([head, line, f"| {name} | " + " | ".join(cells)
                      + f" | {goal}/{len(rows)} |"])
