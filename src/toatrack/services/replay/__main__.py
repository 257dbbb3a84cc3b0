"""`toatrack replay LOG --anchors NPZ`: publish a recorded flight on Zenoh at real time (or
a multiple), with a fusion process tracking it and a recorder writing the run (see
__init__)."""

from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from ...flights import FlightError, load_flight
from . import end_key, loopback_session, publish, truth_key


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="toatrack replay", description=__doc__)
    p.add_argument("log", type=Path, help="the flight: an SD-card event log or a CSV")
    p.add_argument("--anchors", type=Path, required=True, help="the anchor survey (.npz)")
    p.add_argument("--speed", type=float, default=1.0, help="times real time (default 1)")
    p.add_argument("--start", default="takeoff", help="takeoff (default), log, or seconds")
    p.add_argument("--tracker", default="map", choices=("map", "ekf"))
    p.add_argument("--settings", type=Path, default=None, help="tracker settings file")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--port", type=int, default=None, help="loopback port (default: free)")
    p.add_argument("--out", type=Path, default=Path("runs"))
    p.add_argument("--run", default=None, help="run id (default <flight>-replay)")
    return p


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from ... import messages, pair_messages
    from ...estimators.pair_trackers import make_tracker
    from ...flight_cli import load_settings, parse_sets, start_time

    args = build_parser().parse_args(argv)
    try:
        flight = load_flight(args.log, args.anchors)
        start = start_time(flight, args.start)
        settings = load_settings(args.settings)
        settings.update(parse_sets(args.set))
        make_tracker(args.tracker, flight.anchors, settings)  # a bad setting: said here
        if args.run is not None and not messages.RUN_ID_RE.match(args.run):
            raise ValueError(f"--run {args.run!r}: a run id is 1-64 letters, digits or '-'")
        if not args.speed > 0:
            raise FlightError(f"--speed must be > 0, got {args.speed}")
    except (FlightError, ValueError) as exc:
        print(f"toatrack replay: {exc}", file=sys.stderr)
        return 2
    run = args.run or re.sub(r"[^A-Za-z0-9-]+", "-", f"{flight.name}-replay")[:64]
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = loopback_session(endpoint, listen=True)
    ready: set[str] = set()
    sub = session.declare_subscriber(f"toatrack/{run}/replay/ready/*",
                                     lambda s: ready.add(str(s.key_expr).rsplit("/", 1)[-1]))
    common = ["--connect", endpoint, "--run", run, "--tracker", args.tracker]
    procs = {
        "fusion": subprocess.Popen([sys.executable, "-m", "toatrack.services.fusion.pairs",
                                    *common, "--settings-json", json.dumps(settings)]),
        "recorder": subprocess.Popen([sys.executable, "-m", "toatrack.services.recorder.pairs",
                                      *common, "--out", str(args.out), "--source",
                                      str(args.log), "--anchors", str(args.anchors),
                                      "--start", str(start), "--speed", str(args.speed)])}
    try:
        deadline = time.time() + 60.0
        while (len(ready) < len(procs) and time.time() < deadline
               and all(p.poll() is None for p in procs.values())):
            time.sleep(0.05)
        if len(ready) < len(procs):
            print(f"toatrack replay: {', '.join(sorted(set(procs) - ready))} did not come up",
                  file=sys.stderr)
            return 1
        pub_pair = session.declare_publisher(pair_messages.key(run),
                                             encoding=pair_messages.ENCODING,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        pub_truth = session.declare_publisher(truth_key(run),
                                              encoding=messages.ENCODINGS[messages.EMISSION])

        def put(kind: str, msg: Any, _sent: float) -> None:
            if kind == "tdoa":
                pub_pair.put(pair_messages.encode(msg))
            else:
                pub_truth.put(messages.encode(msg))

        t0 = time.time()
        n = publish(flight, run, start, args.speed, put)
        print(f"replay {run}: {n} pairs in {time.time() - t0:.1f} s "
              f"({n / max(time.time() - t0, 1e-9):.0f} /s) at {args.speed:g}x", flush=True)
        time.sleep(0.2)
        session.put(end_key(run), b"end")
        return _wait(procs, timeout=120.0)
    finally:
        for p in procs.values():  # by their PIDs, also on an error above
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
        sub.undeclare()
        session.close()


def _wait(procs: dict[str, subprocess.Popen], timeout: float) -> int:
    """The recorder's exit status once it has written the run; 1 with one line if fusion
    or the recorder fails or the recorder is not done within `timeout` s."""
    end = time.time() + timeout
    while time.time() < end:
        rec, fus = procs["recorder"].poll(), procs["fusion"].poll()
        if rec is not None:
            return rec or (fus or 0)
        if fus:  # fusion died: the recorder would wait for it forever
            print(f"toatrack replay: fusion exited with {fus} before the end; no run "
                  "written", file=sys.stderr)
            return 1
        time.sleep(0.1)
    print(f"toatrack replay: the recorder did not finish within {timeout:.0f} s",
          file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
