"""A secure run observed by a read-only observer certificate issued after the launch
(issue 15.7): real certificates, mutual TLS, the generated policy, the default tracker.

The observer, a Zenoh client with `toatrack cert observer`'s certificate, receives every
estimate (the ones before it joined from fusion's cache: zenoh.ext history), the
commands and the services' health; whatever it puts, on any key, reaches nobody, and it
cannot announce a service."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zenoh

from toatrack import messages, security, transport
from toatrack.services.state import history_subscriber

from .conftest import log_of

pytestmark = pytest.mark.integration

EPOCHS = 40
MARK = 777.777  # the `sent` of every message the observer forges


class Seen:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.estimates: set[int] = set()
        self.commands = 0
        self.forged: set[str] = set()
        self.tokens: set[str] = set()

    def estimate(self, sample: zenoh.Sample) -> None:
        d = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            if d.get("sent") == MARK:
                self.forged.add(str(sample.key_expr))
            else:
                self.estimates.add(int(d["epoch"]))

    def command(self, _sample: zenoh.Sample) -> None:
        with self.lock:
            self.commands += 1

    def any(self, sample: zenoh.Sample) -> None:
        try:
            sent = msgpack.unpackb(sample.payload.to_bytes()).get("sent")
        except Exception:
            sent = None
        if sent == MARK:
            with self.lock:
                self.forged.add(str(sample.key_expr))

    def token(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.tokens.add(str(sample.key_expr))


def forgeries(run: str, epoch: int) -> list[tuple[str, bytes]]:
    k = messages.Keys(run)
    est = messages.EstimateMsg(run, epoch, "target/0", [90.0, 90.0], [0.0, 0.0],
                               {"mobile/0": [0.0, 0.0]}, "map", 1, 31, [], "ok", 0.0, 0.0, MARK)
    cmd = messages.CommandMsg(run, epoch, "mobile/0", [1.0, 1.0], 1.4, 0.78, "capture", 3.0,
                              MARK)
    toa = messages.Toa(run, epoch, "anchor/3", "target/0", 3.0, [1.0, 2.0], MARK)
    truth = messages.Emission(run, epoch, "target/0", float(epoch), [5.0, 5.0], [0.0, 0.0],
                              MARK)
    return [(k.estimate(), messages.encode(est)), (k.cmd("mobile/0"), messages.encode(cmd)),
            (k.toa("anchor/3", "target/0"), messages.encode(toa)),
            (k.truth("target/0"), messages.encode(truth))]


def test_an_observer_issued_after_launch_sees_everything_and_publishes_nothing(make_runner):
    r = make_runner(scenario="example1", run_id="observed", speed=4.0, epochs=EPOCHS,
                    secure=True)
    assert r.start(), log_of(r)
    # issued now, with the router already enforcing its policy
    assert security.cert_main(["observer", str(r.run_dir), "--name", "dash"]) == 0
    obs_dir = r.run_dir / "observers" / "dash"
    k = r.keys
    seen, witness_seen = Seen(), Seen()
    obs = zenoh.open(transport.zenoh_config(
        "client", [r.router], secure=security.Identity(obs_dir, "observer-0")))
    witness = zenoh.open(transport.zenoh_config(  # a second recorder: sees all it may
        "client", [r.router], secure=security.Identity(r.secure_dir, "recorder-0")))
    token = None
    try:
        subs = [history_subscriber(obs, k.estimate_all(), seen.estimate),
                obs.declare_subscriber(k.cmd_all(), seen.command),
                obs.liveliness().declare_subscriber(k.health_all(), seen.token, history=True),
                witness.declare_subscriber(k.all(), witness_seen.any),
                witness.liveliness().declare_subscriber(k.health_all(), witness_seen.token,
                                                        history=True)]
        health = [rep.ok for rep in obs.get(k.health("fusion", 0), timeout=5.0,
                                            consolidation=transport.NO_CONSOLIDATION)
                  if rep.ok is not None]
        # it tries: puts on every kind of key, a service's token and queryable
        token = obs.liveliness().declare_token(k.health("fusion", 1))
        queryable = obs.declare_queryable(k.health("observer", 0), lambda q: None)
        for _ in range(6):
            epoch = max(r.estimates, default=0) + 1
            for key, payload in forgeries(r.run_id, epoch):
                obs.put(key, payload)
            time.sleep(0.2)
        assert r.wait_done(), log_of(r)
        time.sleep(1.0)
        queryable.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        if token is not None:
            token.undeclare()
        obs.close()
        witness.close()
    r.shutdown()
    assert health and messages.unpack(health[0].payload.to_bytes())["service"] == "fusion"
    assert seen.estimates == set(range(EPOCHS)), sorted(set(range(EPOCHS)) - seen.estimates)
    assert set(r.estimates) == set(range(EPOCHS))
    assert seen.commands > 0
    assert f"{k.prefix}/health/fusion/0" in seen.tokens
    # refused: nothing it put reached anyone, its token and queryable were never declared
    # (its own subscribers do see its puts: Zenoh delivers those within the session,
    # without the network, so only the witness and the run's services count)
    assert witness_seen.forged == set(), witness_seen.forged
    assert f"{k.prefix}/health/fusion/1" not in witness_seen.tokens
    assert r.summary()["messages"]["estimate"]["received"] == EPOCHS
