"""The recorder of a replayed flight (`toatrack replay`):
`python -m toatrack.services.recorder.pairs`.

Subscribes to fusion's estimates of the flight (pair_messages.PairEstimate) and to the
truth, and when fusion says it is done (`replay/fusion-done`, with its counts and
latencies) writes `runs/<run>/`: the Rerun recording (3-D view of anchors, truth and
estimate, errors over time), summary.png and summary.json (`toatrack runs` lists it),
scored like `toatrack track` (flight_score.score over takeoff + 3 s .. landing). A
malformed estimate or truth is counted by reason and dropped.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ... import messages, pair_messages
from ..replay import done_key, loopback_session, ready_key, truth_key


class PairRunLog:
    """What the recorder keeps of a replayed flight (no Zenoh here)."""

    def __init__(self, run: str):
        self.run = run
        self.drops = messages.DropCounter(service="recorder/pairs")
        self.estimates: dict[int, pair_messages.PairEstimate] = {}
        self.truth: list[tuple[float, list[float]]] = []
        self.lat_end: list[float] = []  # estimate arrival - its closing pair's `sent`
        self._lock = threading.Lock()

    def on_estimate(self, arrived: float, payload: bytes) -> None:
        try:
            m = pair_messages.decode_estimate(payload, self.run)
        except messages.InvalidMessage as exc:
            self.drops.drop(pair_messages.ESTIMATE_KIND, exc,
                            pair_messages.estimate_key(self.run))
            return
        with self._lock:
            if m.seq not in self.estimates:  # one per seq: a duplicate is not a second row
                self.estimates[m.seq] = m
                self.lat_end.append(arrived - m.pair_sent)

    def on_truth(self, payload: bytes) -> None:
        try:
            m = messages.decode(messages.EMISSION, payload, self.run)
        except messages.InvalidMessage as exc:
            self.drops.drop(messages.EMISSION, exc, truth_key(self.run))
            return
        assert isinstance(m, messages.Emission)
        with self._lock:
            self.truth.append((m.t_emit, list(m.position)))

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, position, velocity, covariance) of the estimates in order."""
        with self._lock:
            ms = [self.estimates[k] for k in sorted(self.estimates)]
        m = len(ms[0].position) if ms else 3
        return (np.array([e.t for e in ms]), np.array([e.position for e in ms]).reshape(-1, m),
                np.array([e.velocity for e in ms]).reshape(-1, m),
                np.array([e.covariance for e in ms]).reshape(-1, m, m))


def write_run(log: PairRunLog, fusion: dict, out: Path, tracker: str, source: str,
              anchors: str, start: float, speed: float) -> Path:
    """The run's folder: recording, summary.png, summary.json (as `toatrack track`)."""
    from ... import flight_recording as fr
    from ...estimators.tdoa_pairs import Output
    from ...flight_score import score
    from ...flights import load_flight

    flight = load_flight(Path(source), Path(anchors))
    t, pos, vel, cov = log.rows()
    res = Output(t, pos, vel, cov, start=start, acquired_at=start,
                 rejected=dict(fusion.get("rejected", {})), used=int(fusion.get("used", 0)),
                 pairs=int(fusion.get("pairs", 0)), cpu_s=float(fusion.get("cpu_s", 0.0)))
    sc: dict[str, Any] = {"flight": flight.name, "tracker": tracker}
    up = flight.truth.takeoff() if flight.truth is not None else None
    down = flight.truth.landing() if flight.truth is not None else None
    if up is not None and down is not None and len(t):
        sc = score(flight, res, up, down)
        sc["tracker"] = tracker
    lat = {k: fusion.get(k) for k in ("pair_p50_ms", "estimate_p50_ms", "estimate_p95_ms",
                                      "pairs", "estimates", "fusion_counts")}
    lat.update({"speed": speed, "recorded": len(t),
                "end_to_end_p50_ms": 1e3 * float(np.median(log.lat_end)) if log.lat_end
                else None,
                "dropped": {"fusion": fusion.get("dropped", {}),
                            "recorder": log.drops.snapshot()}})
    sc["latency"] = lat
    folder = out / log.run
    folder.mkdir(parents=True, exist_ok=True)
    tt = np.array([x for x, _ in log.truth]) if log.truth else None
    tp = np.array([p for _, p in log.truth]) if log.truth else None
    text = fr.summary_text(sc)
    if lat["estimate_p50_ms"] is not None:
        text += (f"\nlatency p50: pair {lat['pair_p50_ms']:.2f} ms, estimate "
                 f"{lat['estimate_p50_ms']:.2f} ms")
    rrd = fr.write_recording(folder / f"{log.run}.rrd", log.run, flight.anchors, t, pos, cov,
                             tt, tp, text)
    window = (sc["takeoff_s"] + 3.0, sc["landing_s"]) if "takeoff_s" in sc else None
    fr.summary_png(folder / "summary.png", f"{flight.name}: replay ({tracker})",
                   flight.anchors, t, pos, cov, tt, tp, window, text)
    fr.write_summary(folder, fr.catalog_summary(log.run, flight.name, f"pair-{tracker}", t, sc,
                                                rrd.name, {"source": source, "replay": lat}))
    print(text)
    print(f"run {log.run}: {folder}/ (recording {rrd.name}, summary.json, summary.png)")
    return folder


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="toatrack.services.recorder.pairs", description=__doc__)
    for flag in ("--connect", "--run", "--out", "--tracker", "--source", "--anchors",
                 "--start", "--speed"):
        ap.add_argument(flag, required=True)
    ap.add_argument("--timeout", type=float, default=0.0,
                    help="give up after this many seconds without fusion's end (0: never)")
    args = ap.parse_args(argv)
    log = PairRunLog(args.run)
    done: list[dict] = []
    session = loopback_session(args.connect)

    def on_done(s: Any) -> None:
        try:
            done.append(json.loads(bytes(s.payload)))
        except ValueError:
            done.append({})

    subs = [session.declare_subscriber(pair_messages.estimate_key(args.run),
                                       lambda s: log.on_estimate(time.time(),
                                                                 bytes(s.payload))),
            session.declare_subscriber(truth_key(args.run),
                                       lambda s: log.on_truth(bytes(s.payload))),
            session.declare_subscriber(done_key(args.run), on_done)]
    try:
        time.sleep(0.3)
        session.put(ready_key(args.run, "recorder"), b"ready")
        t_end = time.time() + args.timeout if args.timeout > 0 else None
        while not done:
            if t_end is not None and time.time() > t_end:
                print("recorder: fusion never said it was done", file=sys.stderr)
                return 1
            time.sleep(0.05)
        time.sleep(0.3)  # estimates published before "done" still in flight
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    write_run(log, done[0], Path(args.out), args.tracker, args.source, args.anchors,
              float(args.start), float(args.speed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
