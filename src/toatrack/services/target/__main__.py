"""`toatrack target`: waits for every service of the run, then publishes the target's
Emission once per epoch on the scenario's clock (times the real-time factor)."""

from __future__ import annotations

import sys
import time

from ... import messages, transport
from .. import base_parser, everyone, load
from . import TargetEmitter


def build_parser():
    p = base_parser("target", __doc__)
    p.add_argument("--epochs", type=int, default=None, help="default: the scenario's")
    p.add_argument("--seed", type=int, default=None, help="default: the scenario's")
    p.add_argument("--linger", type=float, default=0.0,
                   help="seconds to stay up after the last epoch")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    epochs = sc.epochs if args.epochs is None else args.epochs
    with transport.Service("target", args.id, args) as svc:
        emitter = TargetEmitter(sc, svc.run, seed=args.seed)
        pub = svc.session.declare_publisher(svc.keys.truth(emitter.emission(0).emitter))
        state = {"epoch": -1, "epochs": epochs}
        svc.wait_for(transport.wait_list(args.wait_for, everyone(sc)), args.wait_timeout)
        deadline = time.time() + args.wait_timeout
        while svc.running() and not pub.matching_status.matching and time.time() < deadline:
            svc.stop.wait(0.02)
        svc.ready(lambda: dict(state))
        clock = transport.EpochClock(sc.epoch_interval, args.speed, t0=time.time() + 0.05)
        svc.log.info("clock starts: %d epochs, %.3f s wall each", epochs, clock.wall_interval)
        for j in range(epochs):
            if not clock.sleep_until(j, svc.stop):
                break
            pub.put(messages.encode(emitter.emission(j)))
            state["epoch"] = j
        else:
            state["state"] = "done"
            svc.log.info("all %d epochs emitted", epochs)
            svc.running(args.linger)
        pub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
