"""`toatrack recorder`: logs every message of the run to Rerun and writes summary.json.

Callbacks only enqueue; the main thread logs, so the .rrd is closed (complete) from one
place after a normal end, SIGTERM or Ctrl-C."""

from __future__ import annotations

import json
import queue
import signal
import sys
import time
from pathlib import Path

import zenoh

from ... import messages, transport
from ...recording import RunRecording
from .. import base_parser, load
from . import RunSummary


def build_parser():
    p = base_parser("recorder", __doc__)
    p.add_argument("--out", type=Path, default=Path("runs"),
                   help="writes OUT/<run>/<run>.rrd and OUT/<run>/summary.json")
    p.add_argument("--epochs", type=int, default=None, help="for the summary (default scenario)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    with transport.Service("recorder", args.id, args,
                           exit_deadline_s=transport.RECORDER_EXIT_DEADLINE_S,
                           parent_death_signal=signal.SIGTERM) as svc:
        run_dir = args.out / svc.run
        run_dir.mkdir(parents=True, exist_ok=True)
        rec = RunRecording(svc.run, run_dir / f"{svc.run}.rrd", dimension=sc.dimension,
                           capture_radius=sc.navigation.capture_radius,
                           mobiles=len(sc.mobiles))
        rec.log_anchors(sc.anchor_positions())
        summary = RunSummary(svc.run, sc.mobile_ids, sc.navigation.capture_radius,
                             sc.epochs if args.epochs is None else args.epochs)
        inbox: queue.Queue = queue.Queue()
        fusion_status: dict = {}

        def on_msg(msg, sample) -> None:
            summary.check_epoch(msg.epoch)  # raises: counted by transport.receive
            inbox.put(("msg", msg, time.time()))

        def on_alive(sample: zenoh.Sample) -> None:
            inbox.put(("alive", (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT),
                       time.time()))

        subs = [svc.session.declare_subscriber(svc.keys.all(),
                                               transport.receive(svc, "*", sc.dimension, on_msg)),
                svc.session.liveliness().declare_subscriber(svc.keys.health_all(), on_alive,
                                                            history=True)]

        def handle(item) -> None:
            what, obj, now = item
            if what == "alive":
                key, up = obj
                try:
                    pk = messages.parse_key(key)
                except messages.InvalidMessage:
                    return
                who = f"{pk.service}/{pk.ident}"
                rec.log_event(f"{who} {'joined' if up else 'lost'}",
                              level="INFO" if up else "WARN", wall_time=now)
                return
            msg = obj
            if isinstance(msg, messages.Emission):
                summary.on_truth(msg)
                rec.log_truth(msg.epoch, msg.emitter, msg.position, msg.velocity,
                              wall_time=msg.sent)
            elif isinstance(msg, messages.Toa):
                late = summary.is_late(msg)
                if late:
                    svc.counters.count_late(messages.TOA)
                rec.log_toa(msg.epoch, msg.receiver, msg.emitter, msg.toa, late=late,
                            wall_time=msg.sent)
            elif isinstance(msg, messages.EstimateMsg):
                summary.on_estimate(msg)
                rec.log_estimate(msg.epoch, msg.to_estimate(), latency_s=msg.latency_s,
                                 wall_time=msg.sent)
            elif isinstance(msg, messages.CommandMsg):
                rec.log_command(msg.epoch, msg.to_command(), wall_time=msg.sent)

        def handle_safe(item) -> None:
            """One item; an exception (from the recording, say) is counted as a dropped
            message ("record-error", logged once per kind) and the recorder goes on."""
            try:
                handle(item)
            except Exception as exc:
                what, obj, _now = item
                kind, key = ("health", obj[0]) if what == "alive" else (obj.kind, "")
                svc.counters.error(kind, "record-error", exc, key)

        malformed_seen: dict[str, int] = {}

        def note_malformed() -> None:
            for kind, c in svc.counters.snapshot().items():
                n = c["malformed"] - malformed_seen.get(kind, 0)
                if n > 0:
                    malformed_seen[kind] = c["malformed"]
                    try:
                        rec.log_event(f"{n} malformed {kind} message(s) dropped: "
                                      f"{c['reasons']}", level="WARN")
                    except Exception:  # the recording failed: say so once, go on
                        if not malformed_seen.get("!event-error"):
                            malformed_seen["!event-error"] = 1
                            svc.log.exception("logging an event to the recording failed")

        def write_summary() -> dict:
            extra = {"fusion": fusion_status, "scenario": sc.name,
                     "rrd": str(run_dir / f"{svc.run}.rrd")}
            s = summary.summary(svc.counters.snapshot(), extra)
            tmp = run_dir / "summary.json.tmp"
            tmp.write_text(json.dumps(s, indent=2, default=float))
            tmp.replace(run_dir / "summary.json")
            return s

        svc.ready(lambda: {"estimates": len(summary.estimates),
                           "last_estimate": max(summary.estimates, default=-1)})
        summary.latest = max(summary.latest, svc.run_epoch())  # started mid-run: from there
        next_poll = time.time() + 0.5
        try:
            while svc.running():
                try:
                    handle_safe(inbox.get(timeout=0.05))
                    while True:
                        handle_safe(inbox.get_nowait())
                except queue.Empty:
                    pass
                if time.time() >= next_poll:
                    note_malformed()
                    got = svc.query_health("fusion", timeout=0.3)
                    if got:
                        st = next(iter(got.values()))
                        fusion_status.update({k: st.get(k) for k in
                                              ("late", "late_by_receiver", "estimated",
                                               "degraded", "predicted", "anchors",
                                               "messages", "deadline_ms", "estimator")})
                    next_poll = time.time() + 0.5
            # drain what arrived before the stop
            try:
                while True:
                    handle_safe(inbox.get_nowait())
            except queue.Empty:
                pass
            note_malformed()
        finally:
            for s in subs:
                try:
                    s.undeclare()
                except Exception:
                    pass
            s = write_summary()
            rec.close()
            svc.log.info("summary: %d epochs estimated, written to %s", s["epochs_estimated"],
                         run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
