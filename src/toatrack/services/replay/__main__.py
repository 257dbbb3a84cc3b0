"""`toatrack replay LOG --anchors NPZ`: publish a recorded flight on Zenoh at real time (or
a multiple), with the sink process tracking it and writing the run (see __init__)."""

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
from . import end_key, publish, truth_key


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
    from ...flight_cli import load_settings, parse_sets, start_time

    args = build_parser().parse_args(argv)
    try:
        flight = load_flight(args.log, args.anchors)
        start = start_time(flight, args.start)
        settings = load_settings(args.settings)
        settings.update(parse_sets(args.set))
        if not args.speed > 0:
            raise FlightError(f"--speed must be > 0, got {args.speed}")
    except (FlightError, ValueError) as exc:
        print(f"toatrack replay: {exc}", file=sys.stderr)
        return 2
    run = args.run or re.sub(r"[^A-Za-z0-9-]+", "-", f"{flight.name}-replay")[:64]
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    ready = f"toatrack/{run}/replay/ready"
    got_ready = []
    sub = session.declare_subscriber(ready, lambda s: got_ready.append(1))
    sink = subprocess.Popen([sys.executable, "-m", "toatrack.services.replay.sink",
                             "--connect", endpoint, "--run", run, "--out", str(args.out),
                             "--tracker", args.tracker, "--settings-json", json.dumps(settings),
                             "--source", str(args.log), "--anchors", str(args.anchors),
                             "--start", str(start), "--speed", str(args.speed)])
    try:
        deadline = time.time() + 60.0
        while not got_ready and time.time() < deadline and sink.poll() is None:
            time.sleep(0.05)
        if not got_ready:
            print("toatrack replay: the sink did not come up", file=sys.stderr)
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
        return sink.wait(timeout=120)
    finally:
        if sink.poll() is None:
            sink.terminate()
            sink.wait(timeout=10)
        sub.undeclare()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
