"""`toatrack navigator`: subscribes to estimates, publishes VelocityCommands."""

from __future__ import annotations

import argparse
import queue
import sys

from ... import messages, transport
from ...scenario import NAV_LAWS
from .. import base_parser, default_wait, load
from ..state import data_publisher
from . import NavigatorCore

LOG_AFTER = 3  # epochs coasted in a row before the log says so


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("navigator", __doc__)
    p.add_argument("--law", choices=NAV_LAWS, default=None,
                   help="navigation law, overriding the scenario's navigation.law "
                        "(the same as --set navigation.law=LAW)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.law is not None:  # validated with the scenario (intercept needs capture mode)
        args.overrides = [*args.overrides, f"navigation.law={args.law}"]
    sc = load(args)
    with transport.Service("navigator", args.id, args) as svc:
        core = NavigatorCore(sc, svc.run, sc.epoch_interval / args.speed)
        inbox: queue.Queue = queue.Queue()
        # data publishers with a cache (services/state.py: zenoh.ext)
        pubs = {k: data_publisher(svc.session, svc.keys.cmd(k),
                                  messages.ENCODINGS[messages.COMMAND], transport.RELIABLE_CC)
                for k in sc.mobile_ids}
        state = {"last_epoch": -1, "commands": 0, "coasted": 0}
        def on_estimate(m: messages.EstimateMsg, _s: object) -> None:
            core.check_epoch(m.epoch)  # raises: counted by transport.receive
            inbox.put(m)

        sub = svc.session.declare_subscriber(
            svc.keys.estimate_all(),
            transport.receive(svc, messages.ESTIMATE, sc.dimension, on_estimate))
        svc.wait_for(transport.wait_list(args.wait_for, default_wait(sc, "navigator", args.id)),
                     args.wait_timeout)
        svc.ready(lambda: dict(state))
        core.start_epoch = max(0, svc.run_epoch())  # > 0 only when restarted mid-run
        coasting = False  # said so: LOG_AFTER epochs coasted in a row (one late is not)
        while svc.running():
            try:
                cmds = core.commands(inbox.get(timeout=0.02))  # coast on time
            except queue.Empty:  # no estimate: is the next one overdue?
                cmds = core.coast()
            except messages.InvalidMessage as err:  # far ahead (raced check_epoch)
                svc.counters.drop(messages.ESTIMATE, err, svc.keys.estimate())
                continue
            lag = core.last_epoch - core.last_real_epoch
            if lag >= LOG_AFTER and not coasting:
                svc.log.warning("no estimate since epoch %d: coasting on its prediction",
                                core.last_real_epoch)
            elif lag == 0 and coasting:
                svc.log.info("estimates again from epoch %d (%d epochs coasted in all)",
                             core.last_epoch, core.coasted)
            coasting = lag >= LOG_AFTER or (coasting and lag > 0)
            for cmd in cmds:
                pubs[cmd.mobile].put(messages.encode(cmd))
                state["commands"] += 1
            state.update(last_epoch=core.last_epoch, coasted=core.coasted)
        sub.undeclare()
        for p in pubs.values():
            p.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
