"""Distributed system benchmark: Example 1 through a real launch (21 processes on loopback).

Measures, per real-time factor: fusion latency p50/p99 (an epoch's first TOA sample received
-> its estimate published, from the Estimate messages), achieved epoch throughput, the number
of processes, their total proportional set size (PSS from /proc/<pid>/smaps_rollup, sampled
mid-run: shared libraries counted once, not once per process as RSS does) and the CPU time
all of them used per epoch (from /proc/<pid>/stat, start-up excluded).

    python benchmarks/distributed.py --speeds 5,20,50 --epochs 100
    python benchmarks/distributed.py --speeds 1 --epochs 30 --anchors 200 \
        --anchors-per-process 20          # a 200-anchor network in real time

Prints a markdown table. Uses a free loopback port and a temporary output directory.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from util_reliability import free_port, pss_mb

from toatrack.launch import Runner
from toatrack.scenario import resolve_scenario_path

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pids: list[int]) -> float:
    """utime + stime of the processes (and their reaped children), seconds."""
    total = 0
    for pid in pids:
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += sum(int(v) for v in f[11:15])
        except (FileNotFoundError, ProcessLookupError):
            pass
    return total / TICK


def anchors_scenario(n: int, out: Path) -> Path:
    """Example 1 with `n` anchors on a jittered grid over the same [-20, 20]^2 field."""
    side = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(7)
    g = np.linspace(-19.0, 19.0, side)
    pts = [(x, y) for x in g for y in g][:n]
    pts = [(round(x + rng.uniform(-0.5, 0.5), 3), round(y + rng.uniform(-0.5, 0.5), 3))
           for x, y in pts]
    text = Path(resolve_scenario_path("example1")).read_text()
    block = "positions = [\n" + "".join(f"  [{x}, {y}],\n" for x, y in pts) + "]"
    text = re.sub(r"positions = \[.*?\n\]", block, text, count=1, flags=re.S)
    text = text.replace('name = "example1"', f'name = "example1-{n}-anchors"')
    path = out / f"example1-{n}.toml"
    path.write_text(text)
    return path


def one(speed: float, epochs: int, estimator: str, out: Path, jitter: str,
        scenario: str = "example1", per_process: int = 1) -> dict:
    r = Runner(scenario, run_id=f"bench-{int(speed)}x-{int(time.time())}", out=out,
               port=free_port(), speed=speed, epochs=epochs, estimator=estimator, log=None,
               anchor_args=["--jitter", jitter], anchors_per_process=per_process)
    pss: list[float] = []
    cpu: dict[str, float] = {}
    try:
        t0 = time.time()
        assert r.start(), f"services did not become ready: {r.failure}"
        startup = time.time() - t0
        pids = [c.proc.pid for c in r.children.values()]  # the router is one of them
        cpu["start"] = cpu_s(pids)

        def sample():
            time.sleep(epochs * r.sc.epoch_interval / speed / 2)
            pss.append(pss_mb(pids))

        threading.Thread(target=sample, daemon=True).start()
        r.wait_done()
        cpu["end"] = cpu_s(pids)
    finally:
        r.shutdown()
    est = [r.estimates[j] for j in sorted(r.estimates)]
    lat = np.array([e.latency_s for e in est]) * 1e3
    sent = np.array([e.sent for e in est])
    late = (r.summary() or {}).get("messages", {}).get("toa", {}).get("late")
    return {"speed": speed, "epochs": len(est), "startup_s": startup,
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "eps": (len(est) - 1) / (sent[-1] - sent[0]) if len(est) > 1 else 0.0,
            "procs": len(r.children), "pss": pss[0] if pss else float("nan"),
            "cpu_ms": 1e3 * (cpu.get("end", np.nan) - cpu.get("start", np.nan)) / max(len(est), 1),
            "degraded": sum(e.status != "ok" for e in est), "late": late,
            "anchors": len(r.sc.anchors)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--speeds", default="5,20,50")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--estimator", default="wmma")
    p.add_argument("--jitter", default="lognormal", choices=("none", "lognormal", "exponential"),
                   help="anchors' simulated processing + network delay (none: 0 ms)")
    p.add_argument("--anchors", type=int, default=None,
                   help="Example 1 with this many anchors on a grid (default: its 15)")
    p.add_argument("--anchors-per-process", type=int, default=1,
                   help="anchors hosted per process (toatrack anchor --ids)")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scenario = ("example1" if args.anchors is None
                    else str(anchors_scenario(args.anchors, Path(tmp))))
        for speed in [float(s) for s in args.speeds.split(",")]:
            rows.append(one(speed, args.epochs, args.estimator, Path(tmp), args.jitter,
                            scenario, args.anchors_per_process))
            print(f"  {speed:g}x done", file=sys.stderr)
    delays = ("default anchor delays (1 ms + lognormal median 3 ms, sigma 1.2)"
              if args.jitter == "lognormal" else f"anchor delay jitter: {args.jitter}")
    print(f"Example 1 ({rows[0]['anchors']} anchors, {args.anchors_per_process} per process), "
          f"{args.estimator}, {args.epochs} epochs, {delays}, fusion deadline 40% of an epoch\n")
    print("| speed | fusion latency p50 (ms) | p99 (ms) | epochs/s | epochs estimated "
          "| not ok | late TOA | processes | total PSS (MB) | CPU per epoch (ms) "
          "| startup (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['speed']:g}x | {r['p50']:.1f} | {r['p99']:.1f} | {r['eps']:.1f} | "
              f"{r['epochs']} | {r['degraded']} | {r['late']} | {r['procs']} | "
              f"{r['pss']:.0f} | {r['cpu_ms']:.0f} | {r['startup_s']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
