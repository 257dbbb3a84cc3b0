"""`toatrack mobile --id K`: one mobile sensor process."""

from __future__ import annotations

import argparse
import sys
import threading
import time

from ... import messages, transport
from ...model import TARGET_ID
from .. import base_parser, default_wait, load
from ..state import data_publisher, fetch
from . import MobileNode

WAIT_S = 0.5  # the main thread only waits for the stop


def build_parser() -> argparse.ArgumentParser:
    p = base_parser("mobile", __doc__)
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: scenario's)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sc = load(args)
    index = int(args.id)
    with transport.Service("mobile", index, args) as svc:
        node = MobileNode(sc, index, svc.run, seed=args.seed)
        node.model.toa(0, node.id, TARGET_ID, node.vehicle.position, node.vehicle.position, 0.0)
        # data publishers with a cache (services/state.py: zenoh.ext)
        pub_truth = data_publisher(svc.session, svc.keys.truth(node.id),
                                   messages.ENCODINGS[messages.EMISSION], transport.RELIABLE_CC)
        pub_phi = data_publisher(svc.session, svc.keys.toa(node.id, TARGET_ID),
                                 messages.ENCODINGS[messages.TOA], transport.RELIABLE_CC)
        state = {"epoch": -1, "position": node.vehicle.position.tolist(), "held": 0}
        started = threading.Event()  # set once ready (a restart resumes its state first)

        sub_cmd = svc.session.declare_subscriber(
            svc.keys.cmd(node.id),
            transport.receive(svc, messages.COMMAND, sc.dimension,
                              lambda m, _s: node.on_command(m)))

        def on_truth(m: messages.Emission, _s: object) -> None:
            """Move, emit, measure, in the Zenoh callback (no hand-off to another thread):
            the anchors' samples of this sensor's emission are on fusion's critical path, so
            it goes out first, phi after. Raises InvalidMessage for an epoch far ahead."""
            node.check_epoch(m.epoch)
            with early_lock:
                if not started.is_set():
                    early.append(m)
                    return
            emit(m)

        def emit(m: messages.Emission) -> None:
            out = node.on_target(m)
            if out is None:
                return
            own, phi = out
            pub_truth.put(messages.encode(own))
            phi.sent = time.time()
            pub_phi.put(messages.encode(phi))
            state.update(epoch=own.epoch, position=own.position, held=node.held,
                         published_at=time.time())

        early: list[messages.Emission] = []  # heard before ready (a restart mid-run)
        early_lock = threading.Lock()
        sub_truth = svc.session.declare_subscriber(
            svc.keys.truth(TARGET_ID),
            transport.receive(svc, messages.EMISSION, sc.dimension, on_truth))
        svc.wait_for(transport.wait_list(args.wait_for, default_wait(sc, "mobile", index)),
                     args.wait_timeout)
        restart_at = svc.run_epoch()  # > -1 only when (re)started mid-run
        if restart_at >= 0:
            resume(svc, node, sc.dimension, restart_at)
            state.update(position=node.vehicle.position.tolist(),
                         resumed_from=node.resumed_from)
        svc.ready(lambda: dict(state))
        with early_lock:
            started.set()
            pending = sorted(early, key=lambda m: m.epoch)[-1:]  # only the newest matters
        for m in pending:
            try:
                emit(m)
            except messages.InvalidMessage as err:
                svc.counters.drop(messages.EMISSION, err, svc.keys.truth(TARGET_ID))
        while svc.running(WAIT_S):  # the work happens in the callbacks
            pass
        for obj in (sub_cmd, sub_truth, pub_truth, pub_phi):
            obj.undeclare()
    return 0


def resume(svc: transport.Service, node: MobileNode, dim: int, restart_at: int) -> None:
    """Started mid-run: continue from this sensor's last emission, which the run's store
    keeps (services/state.py); without it, from the start position, standing."""
    last = fetch(svc, svc.keys.truth(node.id), messages.EMISSION, dim)
    if last:
        em = max(last, key=lambda m: m.epoch)
        assert isinstance(em, messages.Emission)  # fetch keeps only messages of `kind`
        node.resume(em)
        svc.log.info("restarted at epoch %d: resuming from epoch %d at %s", restart_at,
                     em.epoch, [round(v, 3) for v in em.position])
        return
    svc.log.warning("restarted at epoch %d, but no peer keeps this sensor's last state: "
                    "starting from the start position", restart_at)
    node.epoch = max(node.epoch, restart_at - 1)


if __name__ == "__main__":
    sys.exit(main())
