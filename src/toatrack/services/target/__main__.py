"""`toatrack target`: waits for every service of the run, then publishes the target's
Emission once per epoch on the scenario's clock (times the real-time factor).

Exit status 0 only when every epoch was emitted (1: the services it waits for did not come
up, or it was stopped first): `docker compose up --exit-code-from target` reports it. After
the last epoch it stays up `--linger` seconds so the last estimate gets recorded before
compose's --abort-on-container-exit stops the run."""

from __future__ import annotations

import argparse
import sys
import time

from ... import messages, transport
from ...model import TARGET_ID
from .. import base_parser, default_wait, load
from ..state import data_publisher
from . import TargetEmitter


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("target", __doc__)
    p.add_argument("--epochs", type=int, default=None, help="default: the scenario's")
    p.add_argument("--seed", type=int, default=None, help="default: the scenario's")
    p.add_argument("--linger", type=float, default=None,
                   help="seconds to stay up after the last epoch (default: 2 epochs of wall "
                        "time + fusion's default deadline (0.4 epoch) + 0.5 s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    epochs = sc.epochs if args.epochs is None else args.epochs
    with transport.Service("target", args.id, args) as svc:
        emitter = TargetEmitter(sc, svc.run, seed=args.seed)
        key = svc.keys.truth(emitter.emission(0).emitter)
        pub = svc.session.declare_publisher(key, encoding=messages.ENCODINGS[messages.EMISSION],
                                            congestion_control=transport.RELIABLE_CC)
        # the emissions go out with a cache (services/state.py: zenoh.ext); `pub` above only
        # tells when the run's subscribers match
        data = data_publisher(svc.session, key, messages.ENCODINGS[messages.EMISSION],
                              transport.RELIABLE_CC)
        state = {"epoch": -1, "epochs": epochs}
        if not svc.wait_for(transport.wait_list(args.wait_for, default_wait(sc, "target", args.id)),
                            args.wait_timeout):
            if svc.running():
                svc.log.error("the run's services did not all come up within %.0f s: not "
                              "starting the clock", args.wait_timeout)
            pub.undeclare()
            return 1
        deadline = time.time() + args.wait_timeout
        # zenoh 1.x's stub types Publisher.matching_status as bool; it returns a MatchingStatus
        while (svc.running() and not pub.matching_status.matching  # type: ignore[attr-defined]
               and time.time() < deadline):
            svc.stop.wait(0.02)
        if not pub.matching_status.matching:  # type: ignore[attr-defined]  # stub, see above
            if svc.running():
                svc.log.error("no subscriber matches %s after %.0f s: not starting the clock",
                              svc.keys.truth(TARGET_ID), args.wait_timeout)
            pub.undeclare()
            return 1
        svc.ready(lambda: dict(state))
        clock = transport.EpochClock(sc.epoch_interval, args.speed, t0=time.time() + 0.05)
        linger = (args.linger if args.linger is not None
                  else 2.4 * clock.wall_interval + 0.5)
        svc.log.info("clock starts: %d epochs, %.3f s wall each", epochs, clock.wall_interval)
        done = False
        for j in range(epochs):
            if not clock.sleep_until(j, svc.stop):
                break
            data.put(messages.encode(emitter.emission(j)))
            state["epoch"] = j
        else:
            done = True
            state["state"] = "done"
            svc.log.info("all %d epochs emitted", epochs)
            svc.running(linger)
        data.undeclare()
        pub.undeclare()
    return 0 if done else 1


if __name__ == "__main__":
    sys.exit(main())
