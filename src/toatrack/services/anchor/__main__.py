"""`toatrack anchor --id I` (or `--ids 0-4,7`): anchor processes; each anchor publishes a Toa
per emission heard.

With `--ids` one process hosts several anchors, each with its own Zenoh session, identity
(health key, liveliness token, --secure certificate) and delay stream, exactly as if each
ran alone; they share the process's interpreter and one release thread (the local runner's
`--anchors-per-process`, for networks larger than the host has cores for)."""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import sys
import time
from typing import TYPE_CHECKING, Any

from ... import messages, transport
from .. import base_parser, check_secure, default_wait, load
from ..state import DataPublishers
from . import JITTERS, AnchorSensor, DelayModel, DelayQueue, delay_seed

if TYPE_CHECKING:
    from ...scenario import Scenario

WAIT_S = 0.5  # longest wait in the release loop (a stop wakes it at once)


def parse_ids(text: str) -> list[int]:
    """'1,2,3', '0-4' or '0-4,7' -> sorted distinct anchor indices (argparse type)."""
    out: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an id or a range a-b: {part!r}") from None
        if a < 0 or b < a:
            raise argparse.ArgumentTypeError(f"bad range {part!r} (need 0 <= a <= b)")
        out.update(range(a, b + 1))
    if not out:
        raise argparse.ArgumentTypeError("no ids given")
    return sorted(out)


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("anchor", __doc__)
    p.add_argument("--ids", type=parse_ids, default=None, metavar="IDS",
                   help="host several anchors in this process: '1,2,3', '0-4' or '0-4,7' "
                        "(each its own session and identity; overrides --id)")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: scenario's)")
    p.add_argument("--jitter", choices=JITTERS, default="lognormal")
    p.add_argument("--delay-ms", type=float, default=1.0, help="fixed part of the delay")
    p.add_argument("--jitter-ms", type=float, default=3.0,
                   help="lognormal median / exponential mean of the random part")
    p.add_argument("--jitter-sigma", type=float, default=1.2, help="lognormal shape (tail)")
    p.add_argument("--offset", type=parse_offset, action="append", default=[],
                   metavar="ID=METRES",
                   help="fault injection: anchor ID (if this process hosts it) adds METRES "
                        "to every range it measures, as a bad antenna delay or an insider "
                        "would (repeatable; for the per-link monitor's tests)")
    return p


def parse_offset(text: str) -> tuple[int, float]:
    ident, sep, metres = text.partition("=")
    try:
        if not sep:
            raise ValueError
        value = (int(ident), float(metres))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not ID=METRES") from None
    if not math.isfinite(value[1]):
        raise argparse.ArgumentTypeError(f"{text!r}: METRES must be finite")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    ids = args.ids if args.ids is not None else [int(args.id)]
    args.id = str(ids[0])
    sc = load(args)
    bad = [i for i in ids if not 0 <= i < len(sc.anchors)]
    if bad:
        print(f"toatrack anchor: anchor ids {bad} not in 0..{len(sc.anchors) - 1}",
              file=sys.stderr)
        return 2
    for i in ids[1:]:
        check_secure(args, "anchor", str(i))
    queue = DelayQueue()  # every anchor's samples, released at their due time
    pubs: dict[str, DataPublishers] = {}  # per anchor: its data publishers (zenoh.ext cache)
    with contextlib.ExitStack() as stack:
        anchors = []
        for i in ids:
            svc = stack.enter_context(transport.Service("anchor", i, args))
            anchors.append(start_anchor(svc, sc, args, i, queue))
            pubs[svc.ident] = DataPublishers(svc.session, messages.ENCODINGS[messages.TOA],
                                             transport.RELIABLE_CC)
        for svc, _sensor, _state, _sub in anchors:
            svc.wait_for(transport.wait_list(args.wait_for,
                                             default_wait(sc, "anchor", svc.ident)),
                         args.wait_timeout)
        for svc, _sensor, state, _sub in anchors:
            svc.ready(functools.partial(dict, state))  # a copy of its state per query
        for a in anchors:
            a[0].on_stop.append(queue.wake)
        while all(a[0].running() for a in anchors):
            # blocks until a sample is due, a new one comes or a stop wakes it (no polling)
            for svc, toa, state in queue.pop_due(WAIT_S):
                toa.sent = time.time()
                pubs[svc.ident].put(svc.keys.toa(toa.receiver, toa.emitter),
                                    messages.encode(toa))
                state["published"] += 1
                state["last_epoch"] = max(state["last_epoch"], toa.epoch)
        for a in anchors:
            a[0].stop.set()
            a[3].undeclare()
            pubs[a[0].ident].undeclare()
    return 0


def start_anchor(svc: transport.Service, sc: Scenario, args: argparse.Namespace, index: int,
                 queue: DelayQueue) -> tuple[transport.Service, AnchorSensor, dict, Any]:
    """One anchor of this process: its sensor, delay stream and subscriber."""
    sensor = AnchorSensor(sc, index, svc.run, seed=args.seed)
    for ident, metres in args.offset:
        if ident == index:
            sensor.set_offset_m(metres)
            svc.log.warning("fault injection: every range of %s is %g m long", sensor.id,
                            metres)
    delays = DelayModel(args.jitter, args.delay_ms, args.jitter_ms, args.jitter_sigma,
                        seed=delay_seed(sc.seed if args.seed is None else args.seed, index))
    sensor.warm_up()
    state = {"published": 0, "last_epoch": -1, "position": sensor.position.tolist()}

    def on_emission(em: messages.Emission, _sample: Any) -> None:
        queue.push(time.time() + delays.draw(), (svc, sensor.measure(em), state))

    sub = svc.session.declare_subscriber(
        svc.keys.truth_all(), transport.receive(svc, messages.EMISSION, sc.dimension,
                                                on_emission))
    return svc, sensor, state, sub


if __name__ == "__main__":
    sys.exit(main())
