"""Distributed system benchmark: Example 1 through a real launch (21 processes on loopback).

Measures, per real-time factor: fusion latency p50/p99 (an epoch's first TOA sample received
-> its estimate published, from the Estimate messages), achieved epoch throughput, the number
of processes and their total resident memory (VmRSS, sampled mid-run from /proc).

    python benchmarks/distributed.py --speeds 5,20,50 --epochs 100

Prints a markdown table. Uses a free loopback port and a temporary output directory.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from toatrack.launch import Runner


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except FileNotFoundError:
            pass
    return total / 1024.0


def one(speed: float, epochs: int, estimator: str, out: Path, jitter: str) -> dict:
    r = Runner("example1", run_id=f"bench-{int(speed)}x-{int(time.time())}", out=out,
               port=free_port(), speed=speed, epochs=epochs, estimator=estimator, log=None,
               anchor_args=["--jitter", jitter])
    rss: list[float] = []
    try:
        t0 = time.time()
        assert r.start(), "services did not become ready"
        startup = time.time() - t0
        pids = [c.proc.pid for c in r.children.values()]

        def sample():
            time.sleep(epochs * r.sc.epoch_interval / speed / 2)
            rss.append(rss_mb(pids + [r.children["router"].proc.pid]))

        threading.Thread(target=sample, daemon=True).start()
        r.wait_done()
    finally:
        r.shutdown()
    est = [r.estimates[j] for j in sorted(r.estimates)]
    lat = np.array([e.latency_s for e in est]) * 1e3
    sent = np.array([e.sent for e in est])
    late = (r.summary() or {}).get("messages", {}).get("toa", {}).get("late")
    return {"speed": speed, "epochs": len(est), "startup_s": startup,
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "eps": (len(est) - 1) / (sent[-1] - sent[0]) if len(est) > 1 else 0.0,
            "procs": len(r.children) + 1, "rss": rss[0] if rss else float("nan"),
            "degraded": sum(e.status != "ok" for e in est), "late": late}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--speeds", default="5,20,50")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--estimator", default="wmma")
    p.add_argument("--jitter", default="lognormal", choices=("none", "lognormal", "exponential"),
                   help="anchors' simulated processing + network delay (none: 0 ms)")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for speed in [float(s) for s in args.speeds.split(",")]:
            rows.append(one(speed, args.epochs, args.estimator, Path(tmp), args.jitter))
            print(f"  {speed:g}x done", file=sys.stderr)
    delays = ("default anchor delays (1 ms + lognormal median 3 ms, sigma 1.2)"
              if args.jitter == "lognormal" else f"anchor delay jitter: {args.jitter}")
    print(f"Example 1, {args.estimator}, {args.epochs} epochs, {delays}, "
          "fusion deadline 40% of an epoch\n")
    print("| speed | fusion latency p50 (ms) | p99 (ms) | epochs/s | epochs estimated "
          "| not ok | late TOA | processes | total RSS (MB) | startup (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['speed']:g}x | {r['p50']:.1f} | {r['p99']:.1f} | {r['eps']:.1f} | "
              f"{r['epochs']} | {r['degraded']} | {r['late']} | {r['procs']} | "
              f"{r['rss']:.0f} | {r['startup_s']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
