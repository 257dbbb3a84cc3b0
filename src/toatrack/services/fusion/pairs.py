"""Fusion of a replayed flight (`toatrack replay`): `python -m toatrack.services.fusion.pairs`.

Subscribes to the flight's TDOA pairs (pair_messages.TdoaPair), tracks them with
`pair_fusion.PairFusionCore` (the offline tracker's batches: the same track as `toatrack
track` when every pair arrives in order) and publishes each batch's estimate
(pair_messages.PairEstimate) for the recorder. At the replay's end marker it estimates the
open batch and publishes what the recorder needs of it on `replay/fusion-done` (JSON: the
tracker's counts, the latencies it measured: each pair's arrival - `sent`, each estimate's
publication - its batch's last pair's `sent`), then exits.

A malformed pair is counted by reason and dropped (never raised); a pair out of order is
counted by the core. The replay's processes meet on one loopback endpoint without TLS
(a recorded flight carries no secret, and only its own processes connect).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import numpy as np

from ... import messages, pair_messages
from ...pair_fusion import PairFusionCore, TrackRow
from ..replay import done_key, end_key, loopback_session, ready_key


def _ms(x: list[float], q: float) -> float | None:
    return 1e3 * float(np.percentile(x, q)) if x else None


class PairFusionNode:
    """The core with its wire side (no Zenoh here): decode, track, build estimates."""

    def __init__(self, run: str, tracker: str, settings: dict):
        self.run = run
        self.core = PairFusionCore(tracker, settings)
        self.drops = messages.DropCounter(service="fusion/pairs")
        self.lat_pair: list[float] = []
        self.lat_est: list[float] = []
        self.cpu_s = 0.0  # the tracking's CPU time (core.take / flush)
        self.published = 0
        self._last_sent = 0.0

    def on_pair(self, arrived: float, payload: bytes) -> list[pair_messages.PairEstimate]:
        try:
            msg = pair_messages.decode(payload, self.run)
        except messages.InvalidMessage as exc:
            self.drops.drop(pair_messages.KIND, exc, pair_messages.key(self.run))
            return []
        self.lat_pair.append(arrived - msg.sent)
        self._last_sent = msg.sent  # a batch closes on the next batch's first pair
        c0 = time.thread_time()
        try:
            rows = self.core.take(msg)
        except Exception as exc:  # a tracker's bug: counted, logged once, the pair dropped
            self.drops.error(pair_messages.KIND, "handler-error", exc,
                             pair_messages.key(self.run))
            rows = []
        self.cpu_s += time.thread_time() - c0
        return self._estimates(rows)

    def finish(self) -> list[pair_messages.PairEstimate]:
        c0 = time.thread_time()
        rows = self.core.flush()
        self.cpu_s += time.thread_time() - c0
        return self._estimates(rows)

    def _estimates(self, rows: list[TrackRow]) -> list[pair_messages.PairEstimate]:
        out = []
        for r in rows:
            out.append(pair_messages.PairEstimate(
                run=self.run, seq=self.published, t=float(r.t),
                position=[float(v) for v in r.position],
                velocity=[float(v) for v in r.velocity],
                covariance=[[float(v) for v in row] for row in r.covariance],
                pair_sent=self._last_sent, sent=time.time()))
            self.lat_est.append(out[-1].sent - self._last_sent)
            self.published += 1
        return out

    def report(self) -> dict:
        trk = self.core._trk
        return {"pairs": len(self.lat_pair), "estimates": self.published,
                "pair_p50_ms": _ms(self.lat_pair, 50), "estimate_p50_ms": _ms(self.lat_est, 50),
                "estimate_p95_ms": _ms(self.lat_est, 95), "cpu_s": self.cpu_s,
                "rejected": dict(trk.rejected) if trk else {}, "used": trk.used if trk else 0,
                "fusion_counts": dict(self.core.counts), "dropped": self.drops.snapshot()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="toatrack.services.fusion.pairs", description=__doc__)
    ap.add_argument("--connect", required=True, help="the replay's loopback endpoint")
    ap.add_argument("--run", required=True)
    ap.add_argument("--tracker", default="map", choices=("map", "ekf"))
    ap.add_argument("--settings-json", default="{}", help="the tracker's settings (JSON)")
    args = ap.parse_args(argv)
    node = PairFusionNode(args.run, args.tracker, json.loads(args.settings_json))
    session = loopback_session(args.connect)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    ended: list[int] = []
    pub = session.declare_publisher(pair_messages.estimate_key(args.run),
                                    encoding=pair_messages.ESTIMATE_ENCODING)
    subs = [session.declare_subscriber(pair_messages.key(args.run),
                                       lambda s: inbox.put((time.time(), bytes(s.payload)))),
            session.declare_subscriber(end_key(args.run), lambda s: ended.append(1))]
    try:
        time.sleep(0.3)  # the subscriptions reach the router before "ready"
        session.put(ready_key(args.run, "fusion"), b"ready")
        while True:
            try:
                arrived, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                if ended:
                    break
                continue
            for est in node.on_pair(arrived, payload):
                pub.put(pair_messages.encode(est))
        for est in node.finish():
            pub.put(pair_messages.encode(est))
        session.put(done_key(args.run), json.dumps(node.report()).encode())
        time.sleep(0.2)  # let the last puts leave before the session closes
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
