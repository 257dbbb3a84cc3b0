"""`toatrack fusion`: gathers TOA samples per epoch, estimates, publishes the Estimate.

Anchors are discovered from their samples and their liveliness tokens, never listed."""

from __future__ import annotations

import sys
import threading
import time

import zenoh

from ... import messages, transport
from ...estimators import default_name, for_scenario, names
from ...model import STATUS_OK
from .. import base_parser, default_wait, load
from ..state import data_publisher, fetch
from . import EpochAssembler, FusionCore

IDLE_S = 0.5  # longest wait of the main loop with nothing pending (samples wake it)


def build_parser():
    p = base_parser("fusion", __doc__)
    p.add_argument("--estimator", default=default_name(), choices=names())
    p.add_argument("--deadline-ms", type=float, default=None,
                   help="wait this long after an epoch's first sample "
                        "(default: 40%% of the epoch's wall interval)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    deadline = (args.deadline_ms / 1e3 if args.deadline_ms is not None
                else 0.4 * sc.epoch_interval / args.speed)
    estimator = for_scenario(sc, args.estimator)
    estimator.reset(sc.seed)  # as simulate's run 0: a stochastic estimator stays exact
    with transport.Service("fusion", args.id, args) as svc:
        asm = EpochAssembler(deadline, sc.mobile_ids)
        core = FusionCore(estimator, sc.epoch_interval, sc.mobile_ids,
                          max_speeds={k: m.max_speed
                                      for k, m in zip(sc.mobile_ids, sc.mobiles, strict=True)},
                          signal_speed=sc.signal_speed, dim=sc.dimension)
        FusionCore.warm_up(sc, args.estimator)
        lock = threading.Lock()
        wake = threading.Event()
        # a data publisher with a cache (services/state.py: zenoh.ext)
        pub = data_publisher(svc.session, svc.keys.estimate(),
                             messages.ENCODINGS[messages.ESTIMATE], transport.RELIABLE_CC)
        state = {"estimated": 0, "degraded": 0, "predicted": 0, "last_epoch": -1,
                 "anchors": [], "late": 0, "estimator": args.estimator,
                 "deadline_ms": deadline * 1e3}

        live = {"epoch": -1}  # the newest epoch heard live (the run's present)

        def on_toa(msg: messages.Toa, _s) -> None:
            with lock:
                new = msg.epoch not in asm.pending
                verdict = asm.add(msg.epoch, msg.sample())
                expected = asm.expected_epoch()
                if verdict != "out-of-window":
                    live["epoch"] = max(live["epoch"], msg.epoch)
                # wake the main thread only when there is something for it to do: a new
                # epoch (its deadline to schedule) or a complete one (one wake-up per
                # sample would have it fight the callback threads for the GIL 31x an epoch)
                ready = verdict == "accepted" and (new or asm.complete_now(msg.epoch))
            if verdict == "out-of-window":  # counted by transport.receive
                raise (messages.out_of_window(msg.epoch, expected, asm.window)
                       or messages.InvalidMessage("epoch-out-of-window"))
            if verdict == "late":
                svc.counters.count_late(messages.TOA)
            if verdict == "conflict":
                if asm.conflicts.get(msg.receiver) == 1:
                    svc.log.warning("%s reported from a second position %s: a duplicate "
                                    "anchor id? its samples are refused (the first position "
                                    "stays)", msg.receiver, list(msg.receiver_position or []))
                raise messages.InvalidMessage("duplicate-id", msg.receiver)
            if ready:
                wake.set()

        def on_cmd(msg: messages.CommandMsg, _s) -> None:
            with lock:
                expected = asm.expected_epoch()
                present = live["epoch"]
            err = messages.out_of_window(msg.epoch, expected, asm.window)
            if err is not None:
                raise err
            if msg.epoch < present:
                # issued after the emission of a later epoch was heard: the mobile had moved
                # on and dropped it (a restarted fusion's catch-up estimates make such)
                svc.counters.count_late(messages.COMMAND)
                return
            core.on_command(msg.mobile, msg.epoch, msg.velocity)

        leaving: set[str] = set()  # anchors that announced a planned stop

        def on_alive(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            up = sample.kind == zenoh.SampleKind.PUT
            try:
                pk = messages.parse_key(key)
            except messages.InvalidMessage:
                who = messages.announced_stop(key)
                if who is not None and up:
                    leaving.add(who)
                return
            if pk.service != "anchor":
                return
            who = f"anchor/{pk.ident}"
            if up:
                leaving.discard(who)
                with lock:
                    if asm.discover(who):
                        svc.log.info("discovered %s", who)
            elif who in leaving or not svc.running():
                svc.log.info("%s left (planned stop)", who)
                with lock:
                    asm.forget(who, planned=True)
            else:
                with lock:
                    phantom = asm.forget(who)
                if phantom:  # a token that never came with a sample: nothing to wait for
                    svc.log.warning("%s's token went before any sample from it: forgotten",
                                    who)
                else:
                    svc.log.warning("%s lost (liveliness token gone)", who)

        subs = [
            svc.session.declare_subscriber(
                svc.keys.toa_all(), transport.receive(svc, messages.TOA, sc.dimension, on_toa)),
            svc.session.declare_subscriber(
                svc.keys.cmd_all(), transport.receive(svc, messages.COMMAND, sc.dimension,
                                                      on_cmd)),
            svc.session.liveliness().declare_subscriber(f"{svc.keys.health_all('anchor')}/**",
                                                        on_alive, history=True),
        ]

        def status() -> dict:
            with lock:
                # every anchor that took part (one that left on purpose included)
                state["anchors"] = sorted(asm.anchors | asm.heard)
                state["late"] = asm.late
                state["late_by_receiver"] = dict(asm.late_by_receiver)
                state["pending"] = sorted(asm.pending)
                state["out_of_window"] = asm.out_of_window
                state["duplicate_ids"] = dict(asm.conflicts)
            return dict(state)

        svc.on_stop.append(wake.set)
        svc.wait_for(transport.wait_list(args.wait_for, default_wait(sc, "fusion", args.id)),
                     args.wait_timeout)
        svc.ready(status)
        restart_at = svc.run_epoch()  # > -1 only when (re)started mid-run
        if restart_at >= 0:
            catch_up(svc, sc, asm, core, lock, restart_at)
            wake.set()
        with lock:
            if asm.next_epoch is None:
                asm.start_epoch = max(0, restart_at)
        while svc.running():
            with lock:
                nd = asm.next_due()
            # until a sample comes (wake), the oldest epoch's deadline, or a stop (wake)
            wait = IDLE_S if nd is None else min(IDLE_S, max(0.0, nd - time.time()))
            wake.wait(wait)
            wake.clear()
            with lock:
                closed = asm.due()
            for c in closed:
                try:
                    est = core.estimate(c)
                    latency = 0.0 if c.first_arrival is None else time.time() - c.first_arrival
                    msg = messages.EstimateMsg.from_estimate(svc.run, est, latency)
                    payload = messages.encode(msg)
                    messages.decode(messages.ESTIMATE, payload, svc.run, sc.dimension)
                except messages.InvalidMessage as err:  # e.g. no fix yet: NaN position
                    svc.counters.drop("estimate-out", err, svc.keys.estimate())
                    continue
                except Exception:
                    svc.log.exception("estimator failed on epoch %d", c.epoch)
                    continue
                pub.put(payload)
                state["estimated"] += 1
                state["last_epoch"] = c.epoch
                if est.status != STATUS_OK:
                    state[est.status] = state.get(est.status, 0) + 1
                state["inherited"] = core.inherited
                state["reacquired"] = core.reacquired[-10:]
                if core.gate is not None:
                    state["restart_gate"] = {"started_at": core.gate.started_at,
                                             "how": core.gate.how,
                                             "passed_at": core.gate.passed_at,
                                             "held": core.gate.held,
                                             "reinitialised": core.gate.reinitialised}
        for s in subs:
            s.undeclare()
    return 0


def catch_up(svc, sc, asm: EpochAssembler, core: FusionCore, lock, restart_at: int) -> None:
    """Started mid-run: take the last estimate, the commands and the samples since that
    estimate from the run's store (services/state.py) and queue those epochs, so they are
    estimated in order from that track; without a store, start cold at the run's epoch."""
    dim = sc.dimension
    last = [m for m in fetch(svc, svc.keys.estimate_all(), messages.ESTIMATE, dim)
            if isinstance(m, messages.EstimateMsg)]  # fetch keeps only that kind
    last_est = max(last, key=lambda m: m.epoch) if last else None
    if last_est is not None and last_est.epoch < restart_at - asm.window:
        last_est = None  # too old to go on from: the store keeps no samples that far back
    cmds = [m for m in fetch(svc, svc.keys.cmd_all(), messages.COMMAND, dim,
                             since=0 if last_est is None else max(0, last_est.epoch - 1))
            if isinstance(m, messages.CommandMsg)]
    toas = [] if last_est is None else [
        m for m in fetch(svc, svc.keys.toa_all(), messages.TOA, dim, since=last_est.epoch + 1)
        if isinstance(m, messages.Toa)]
    now = time.time()
    with lock:
        if last_est is not None:
            asm.start_epoch = last_est.epoch + 1
            asm.next_epoch = last_est.epoch + 1
            for t in sorted(toas, key=lambda m: m.epoch):
                asm.add(t.epoch, t.sample(), now)
        else:
            asm.start_epoch = restart_at
            if asm.next_epoch is not None and asm.next_epoch < restart_at:
                asm.next_epoch = restart_at
    core.resume(last_est, cmds, restart_at, sc.signal_speed, dim)
    # the epochs its predecessors estimated (the track it goes on from says so): the runner
    # cross-checks the run's estimates against estimated + inherited
    core.inherited = 0 if last_est is None else last_est.epoch + 1
    if last_est is not None:
        svc.log.info("restarted at epoch %d: resuming from the estimate of epoch %d, %d "
                     "samples and %d commands kept by the run's store", restart_at,
                     last_est.epoch, len(toas), len(cmds))
    else:
        svc.log.warning("restarted at epoch %d with no state from the run's store: starting "
                        "cold (statuses gated until the track agrees with prior-free fixes)",
                        restart_at)


if __name__ == "__main__":
    sys.exit(main())
