"""The replay's sink: subscribes to a replayed flight, tracks it, writes the run."""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from ... import flight_recording as fr
    from ... import messages, pair_messages
    from ...estimators.tdoa_pairs import Output
    from ...flight_score import score
    from ...flights import load_flight
    from ...pair_fusion import PairFusionCore
    from . import end_key, truth_key

    ap = argparse.ArgumentParser(prog="toatrack.services.replay.sink")
    for flag in ("--connect", "--run", "--out", "--tracker", "--settings-json", "--source",
                 "--anchors", "--start", "--speed"):
        ap.add_argument(flag, required=True)
    args = ap.parse_args(argv)
    run = args.run
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    counts = messages.DropCounter(service="replay-sink/0")
    core = PairFusionCore(args.tracker, json.loads(args.settings_json))
    truth: list[tuple[float, list[float]]] = []
    lat_pair: list[float] = []
    lat_est: list[float] = []

    def on_pair(s: zenoh.Sample) -> None:
        inbox.put((time.time(), bytes(s.payload)))

    def on_truth(s: zenoh.Sample) -> None:
        try:
            m = messages.decode(messages.EMISSION, bytes(s.payload), run)
            assert isinstance(m, messages.Emission)
            truth.append((m.t_emit, list(m.position)))
        except messages.InvalidMessage as exc:
            counts.drop(messages.EMISSION, exc, str(s.key_expr))

    done: list[int] = []
    subs = [session.declare_subscriber(pair_messages.key(run), on_pair),
            session.declare_subscriber(truth_key(run), on_truth),
            session.declare_subscriber(end_key(run), lambda s: done.append(1))]
    time.sleep(0.5)
    session.put(f"toatrack/{run}/replay/ready", b"ready")
    last_sent: dict[int, float] = {}
    cpu = [0.0]  # the tracking's CPU time (this thread's, in core.take)
    while True:
        try:
            arrived, payload = inbox.get(timeout=0.1)
        except queue.Empty:
            if done:
                break
            continue
        try:
            msg = pair_messages.decode(payload, run)
        except messages.InvalidMessage as exc:
            counts.drop(pair_messages.KIND, exc, pair_messages.key(run))
            continue
        lat_pair.append(arrived - msg.sent)
        last_sent[len(core.rows)] = msg.sent
        c0 = time.thread_time()
        rows = core.take(msg)
        cpu[0] += time.thread_time() - c0
        if rows:
            now = time.time()
            lat_est.append(now - last_sent.get(len(core.rows) - 1, msg.sent))
    core.flush()
    for s in subs:
        s.undeclare()
    session.close()
    flight = load_flight(args.source, args.anchors)
    out = Output(np.array([r.t for r in core.rows]), np.array([r.position for r in core.rows]),
                 np.array([r.velocity for r in core.rows]),
                 np.array([r.covariance for r in core.rows]), start=float(args.start),
                 acquired_at=float(args.start), rejected=dict(core._trk.rejected
                                                              if core._trk else {}),
                 used=core._trk.used if core._trk else 0, pairs=len(lat_pair), cpu_s=cpu[0])
    sc: dict = {"flight": flight.name, "tracker": args.tracker}
    up = flight.truth.takeoff() if flight.truth is not None else None
    down = flight.truth.landing() if flight.truth is not None else None
    if up is not None and down is not None and len(out.t):
        sc = score(flight, out, up, down)
        sc["tracker"] = args.tracker
    lat = {"pair_p50_ms": 1e3 * float(np.median(lat_pair)) if lat_pair else None,
           "estimate_p50_ms": 1e3 * float(np.median(lat_est)) if lat_est else None,
           "estimate_p95_ms": 1e3 * float(np.percentile(lat_est, 95)) if lat_est else None,
           "pairs": len(lat_pair), "estimates": len(lat_est), "speed": float(args.speed),
           "dropped": counts.snapshot() if hasattr(counts, "snapshot") else {},
           "fusion_counts": core.counts}
    sc["latency"] = lat
    folder = Path(args.out) / run
    folder.mkdir(parents=True, exist_ok=True)
    tt = np.array([t for t, _ in truth]) if truth else None
    tp = np.array([p for _, p in truth]) if truth else None
    text = fr.summary_text(sc) + (f"\nlatency p50: pair {lat['pair_p50_ms']:.2f} ms, estimate "
                                  f"{lat['estimate_p50_ms']:.2f} ms" if lat_est else "")
    rrd = fr.write_recording(folder / f"{run}.rrd", run, flight.anchors, out.t, out.position,
                             out.covariance, tt, tp, text)
    window = (sc["takeoff_s"] + 3.0, sc["landing_s"]) if "takeoff_s" in sc else None
    fr.summary_png(folder / "summary.png", f"{flight.name}: replay ({args.tracker})",
                   flight.anchors, out.t, out.position, out.covariance, tt, tp, window, text)
    fr.write_summary(folder, fr.catalog_summary(run, flight.name, f"pair-{args.tracker}",
                                                out.t, sc, rrd.name,
                                                {"source": args.source, "replay": lat}))
    print(text)
    print(f"run {run}: {folder}/ (recording {rrd.name}, summary.json, summary.png)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
