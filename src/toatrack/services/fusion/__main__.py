"""`toatrack fusion`: gathers TOA samples per epoch, estimates, publishes the Estimate and
the track state.

Anchors are discovered from their samples and their liveliness tokens, never listed."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

from ... import transport
from ...estimators import default_name, for_scenario, names
from ...scenario import Scenario
from .. import base_parser, default_wait, load
from .core import FusionCore
from .node import FusionNode

# a stopped fusion that is not gone by then exits hard: inside the runner's grace (5 s)
EXIT_DEADLINE_S = 4.0


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("fusion", __doc__)
    p.add_argument("--estimator", default=default_name(), choices=names())
    p.add_argument("--deadline-ms", type=float, default=None,
                   help="wait this long after an epoch's first sample "
                        "(default: 40%% of the epoch's wall interval)")
    return p


def since_exec() -> float:
    """Wall seconds since this process started (Linux /proc; else 0)."""
    try:
        start = int(open("/proc/self/stat").read().rsplit(")", 1)[1].split()[19])
        up = float(open("/proc/uptime").read().split()[0])
        return up - start / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


class StartTimes:
    """Where fusion's start goes: wall seconds per phase, and the CPU seconds so far."""

    def __init__(self) -> None:
        self.phases: dict[str, float] = {"imports": since_exec()}
        self._t = time.perf_counter()

    def mark(self, phase: str) -> None:
        t = time.perf_counter()
        self.phases[phase] = round(t - self._t, 3)
        self._t = t

    def summary(self) -> dict:
        return {**{k: round(v, 3) for k, v in self.phases.items()},
                "total": round(sum(self.phases.values()), 3),
                "cpu": round(time.process_time(), 3)}


def build_core(sc: Scenario, name: str, times: StartTimes | None = None) -> FusionCore:
    """The estimator, reset as simulate's run 0 (a stochastic estimator stays exact), warmed
    up (the first solve of a process imports and compiles), in its core."""
    estimator = for_scenario(sc, name)
    estimator.reset(sc.seed)
    if times is not None:
        times.mark("estimator")
    FusionCore.warm_up(sc, name)
    if times is not None:
        times.mark("warm-up")
    return FusionCore(estimator, sc.epoch_interval, sc.mobile_ids,
                      max_speeds={k: m.max_speed for k, m in zip(sc.mobile_ids, sc.mobiles,
                                                                 strict=True)},
                      signal_speed=sc.signal_speed, dim=sc.dimension, seed=sc.seed)


def main(argv: list[str] | None = None) -> int:
    times = StartTimes()
    args = build_parser().parse_args(argv)
    sc = load(args)
    times.mark("scenario")
    wall = sc.epoch_interval / args.speed
    deadline = args.deadline_ms / 1e3 if args.deadline_ms is not None else 0.4 * wall
    core = build_core(sc, args.estimator, times)
    with transport.Service("fusion", args.id, args, exit_deadline_s=EXIT_DEADLINE_S) as svc:
        times.mark("session")
        node = FusionNode(svc, sc, core, deadline, wall)
        node.start(transport.wait_list(args.wait_for, default_wait(sc, "fusion", args.id)),
                   args.wait_timeout, times)
        # the loop in a worker: the main thread only waits, so SIGTERM is always handled
        # at once (a put blocked in native code cannot hold it off)
        loop = threading.Thread(target=node.run, name="fusion-loop", daemon=True)
        loop.start()
        while loop.is_alive() and svc.running(0.2):
            pass
        loop.join(timeout=1.0)
        node.close()
        if node.error is not None:  # not a planned stop: the runner restarts it
            raise RuntimeError("fusion's loop failed") from node.error
    return 0


if __name__ == "__main__":
    sys.exit(main())
