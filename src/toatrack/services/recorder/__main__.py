"""`toatrack recorder`: logs every message of the run to Rerun, streams it to a viewer with
--view / --connect, and writes summary.json and summary.png at the end.

Callbacks only enqueue (a bounded inbox, counted when full; a flood on one key is cut by
per-key rate limits first); the main thread logs (RecorderCore), so the .rrd is closed
(complete) from one place after a normal end, SIGTERM or Ctrl-C. It goes ready before it
imports Rerun (its inbox takes the run's messages meanwhile). A restarted recorder
continues the recording in a new segment file, and takes the epochs it was down for from
the publishers' caches (zenoh.ext history). A full disk or another write error ends it
with one line and exit status 74 (the runner does not restart it). The callbacks also keep
the run's recent state (services/state.py), served to services restarted mid-run (a
mobile's last position, fusion's track and missed samples). The run's length comes from
the target (its health reply): --epochs only sets the default until the target answers."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import zenoh

from ... import messages, transport
from ...recording.viewer import DEFAULT_VIEWER_PORT, viewer_url_arg
from .. import base_parser, load
from ..state import RecentStore, history_subscriber, served_keys
from .core import INBOX_SIZE, RecorderCore
from .limits import PER_EPOCH, Handoff, KeyRates
from .storage import EXIT_STORAGE, RESERVE_BYTES, StorageError

POLL_S = 0.5  # health of fusion and the target, and the segment's state into the file
DRAIN_S = 0.25  # the longest a loop round spends on the inbox (a burst waits its turn)


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("recorder", __doc__)
    p.add_argument("--out", type=Path, default=Path("runs"),
                   help="writes OUT/<run>/<run>.rrd, summary.json and summary.png")
    p.add_argument("--epochs", type=int, default=None,
                   help="the run's length until the target says it (default: the scenario's)")
    p.add_argument("--view", action="store_true",
                   help="also stream to the pinned viewer (spawned on 127.0.0.1:--viewer-port,"
                        " or the one already there)")
    p.add_argument("--viewer-port", type=int, default=DEFAULT_VIEWER_PORT)
    p.add_argument("--connect-viewer", dest="viewer_url", default=None, metavar="URL",
                   type=viewer_url_arg,
                   help="also stream to a running viewer, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--inbox", type=int, default=INBOX_SIZE,
                   help="messages queued for the recording before new ones are dropped "
                        "(counted)")
    p.add_argument("--rate-limit", type=float, default=PER_EPOCH, metavar="N",
                   help="messages per key and epoch taken in (a burst of two epoch windows "
                        "allowed); more are dropped and counted per key (0: no limit; "
                        f"default {PER_EPOCH:g})")
    p.add_argument("--reserve-kb", type=int, default=RESERVE_BYTES // 1024, metavar="KB",
                   help="disk space set aside for the end of the recording (its footer, "
                        "summary.json); recording stops cleanly when the disk nears full "
                        f"(default {RESERVE_BYTES // 1024})")
    p.add_argument("--no-png", dest="png", action="store_false",
                   help="do not draw summary.png at the end")
    return p


def rate_limited(cb: Callable[[zenoh.Sample], None], rates: KeyRates | None,
                 counters: messages.DropCounter) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback that drops (and counts) what exceeds its key's rate before
    decoding it."""
    if rates is None:
        return cb

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if rates.allow(key):
            cb(sample)
            return
        counters.drop(messages.kind_of_key(key),
                      messages.InvalidMessage("rate-limited", "over its key's rate"), key)

    return callback


class Fault(SystemExit):
    """A storage fault's one line, logged once the session is closed (main). A SystemExit,
    so that leaving the service's block with it is a planned stop (transport.Service)."""

    def __init__(self, line: str) -> None:
        super().__init__(EXIT_STORAGE)
        self.line = line


def _fail(svc: transport.Service, err: StorageError, core: RecorderCore | None) -> NoReturn:
    """The one line of a storage fault (raised as Fault: main logs it after closing the
    session, so that it is the recorder's last line, the one the runner reports; Zenoh
    logs errors of its own while a session closes), and the exit status the runner does
    not restart."""
    where = ""
    if core is not None and core.finished:
        last = core.last_recorded_epoch
        where = (f": the recording holds epochs up to {last}" if last >= 0
                 else ": nothing recorded")
        where += ("; " + ", ".join(core.unwritten) + " not written" if core.unwritten
                  else "; summary.json written")
    raise Fault(f"recording stopped: {err.line()}{where}")


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except Fault as fault:
        logging.getLogger("toatrack.recorder").error("%s", fault.line)
        return EXIT_STORAGE


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    with transport.Service("recorder", args.id, args,
                           exit_deadline_s=transport.RECORDER_EXIT_DEADLINE_S,
                           parent_death_signal=signal.SIGTERM) as svc:
        epoch_wall_s = sc.epoch_interval / args.speed
        core = RecorderCore(
            svc.run, args.out / svc.run, dimension=sc.dimension, mobiles=sc.mobile_ids,
            capture_radius=sc.navigation.capture_radius,
            epochs=sc.epochs if args.epochs is None else args.epochs,
            anchors=sc.anchor_positions(), counters=svc.counters, scenario=sc.name,
            inbox=args.inbox, log=svc.log, epoch_wall_s=epoch_wall_s,
            lease_s=(args.lease_ms or transport.DEFAULT_LEASE_MS) / 1e3,
            reserve=max(0, args.reserve_kb) * 1024, open_now=False,
            recording={"view": args.view, "viewer_port": args.viewer_port,
                       "connect": args.viewer_url})
        core.rates = KeyRates.per_epoch(epoch_wall_s, args.rate_limit)
        svc.on_stop.append(lambda: setattr(core, "stopping_all", True))
        # started mid-run (a restart): the epoch window starts at the run's epoch before the
        # first message is offered (it would refuse them as far ahead of epoch 0)
        core.summary.latest = max(core.summary.latest, svc.run_epoch(timeout=1.0))
        subs = _declare(svc, core, sc.dimension)
        try:
            core.open()  # Rerun, after going ready: the inbox holds what arrives meanwhile
        except StorageError as err:
            _undeclare(subs)
            return _fail(svc, err, None)
        return _run(svc, core, subs, args.png)


def _declare(svc: transport.Service, core: RecorderCore, dim: int) -> list:
    """The subscribers, the store's queryables and the health reply: the recorder is ready."""
    # the run's recent state no publisher's cache outlives, for services restarted mid-run
    store = RecentStore(prefix=svc.keys.prefix)

    def on_msg(msg: messages.Message, sample: zenoh.Sample) -> None:
        core.offer(msg)  # raises for an epoch out of the window: counted by receive
        store.keep(str(sample.key_expr), msg, sample.payload.to_bytes())

    def on_state_query(query: zenoh.Query) -> None:
        try:
            store.answer(query)
        except Exception:
            svc.log.exception("state query failed")

    def on_alive(sample: zenoh.Sample) -> None:
        core.offer_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    # decoded off Zenoh's threads (limits.Handoff); the rate limits apply before queueing
    handoff = Handoff(transport.receive(svc, "*", dim, on_msg), core.inbox.maxsize,
                      lambda s: core.dropped_undecoded(str(s.key_expr)))
    received = rate_limited(handoff, core.rates, svc.counters)
    # with the publishers' history: a restarted recorder takes the epochs it was down for
    # (what an earlier segment holds is left out: RecorderCore.handle), a stalled one the
    # samples it missed (services/state.py)
    subs: list = [history_subscriber(svc.session, svc.keys.all(), received,
                                     max_age_s=core.history_age()),
                  svc.session.liveliness().declare_subscriber(svc.keys.health_all(), on_alive,
                                                              history=True)]
    subs += [svc.session.declare_queryable(k, on_state_query) for k in served_keys(svc.keys)]
    subs.append(handoff)  # closed after the subscribers: what they queued is offered
    svc.ready(lambda: {"estimates": len(core.summary.estimates),
                       "last_estimate": max(core.summary.estimates, default=-1),
                       "segment": core.state.index, "inbox": core.inbox.qsize() + handoff.pending(),
                       "looping": core.looping,
                       "dropped": dict(core.state.dropped),
                       "rate_limited": sum(core.rates.snapshot().values()) if core.rates
                       else 0,
                       "storage": None if core.storage.fault is None
                       else core.storage.fault.name,
                       "state_replies": store.served})
    return subs


def _undeclare(subs: list) -> None:
    for sub in subs:
        try:
            if isinstance(sub, Handoff):
                sub.close()
            else:
                sub.undeclare()
        except Exception:
            pass


def _run(svc: transport.Service, core: RecorderCore, subs: list, png: bool) -> int:
    core.start(svc.run_epoch(timeout=1.0))  # started mid-run: from there
    malformed_seen: dict[str, int] = {}
    next_poll = time.time() + POLL_S
    reason = "error"
    fault: StorageError | None = None
    try:
        while svc.running():
            core.drain(timeout=0.05, budget_s=DRAIN_S)
            core.loop_tick()
            if time.time() >= next_poll:
                core.note_malformed(malformed_seen)
                replies = svc.query_health("fusion", timeout=0.3)
                replies.update(svc.query_health("target", timeout=0.2))
                core.note_health(replies)
                core.checkpoint()
                next_poll = time.time() + POLL_S
        core.drain()  # what arrived before the stop
        core.note_malformed(malformed_seen)
        core.loop_tick()
        reason = "end-of-run" if core.run_over else "stopped"
    except StorageError as err:
        fault = err
    finally:
        _undeclare(subs)
        if fault is None:
            core.drain()  # what the decode thread offered after the last round
        summary = core.finish(reason, png=png, fault=fault)
    if fault is not None:
        return _fail(svc, fault, core)
    if core.write_error is not None:  # the disk filled at the very end
        return _fail(svc, core.write_error, core)
    svc.log.info("summary: %d epochs estimated, written to %s",
                 summary["epochs_estimated"], core.run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
