"""Faults: an anchor killed and restarted; malformed traffic on the toa and cmd keys."""

from __future__ import annotations

import json
import math
import os
import signal
import time

import msgpack
import pytest
import zenoh

from toatrack import messages, transport
from toatrack.recording import read_events

from .conftest import log_of

pytestmark = pytest.mark.integration


def wait_epoch(r, epoch: int, timeout: float = 60.0) -> None:
    end = time.time() + timeout
    while time.time() < end and max(r.estimates, default=-1) < epoch:
        time.sleep(0.05)
    assert max(r.estimates, default=-1) >= epoch, log_of(r)


def test_anchor_killed_then_restarted(make_runner):
    r = make_runner(scenario="example1", run_id="kill-anchor", speed=5.0, epochs=45,
                    estimator="wmma", anchor_args=["--jitter", "none"])
    assert r.start(), log_of(r)
    wait_epoch(r, 8)
    victim = r.children["anchor-3"].proc
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    killed_at = max(r.estimates)
    wait_epoch(r, killed_at + 12)
    assert r.alive("fusion") and r.alive("recorder")
    r.restart("anchor-3")
    assert r.wait_ready(["anchor-3"], 30), log_of(r)
    back_at = max(r.estimates)
    assert r.wait_done(), log_of(r)
    r.shutdown()

    during = [r.estimates[j] for j in range(killed_at + 3, killed_at + 12)]
    assert all(e.status == "degraded" and "anchor/3" in e.missing for e in during)
    after = [r.estimates[j] for j in range(back_at + 4, 45) if j in r.estimates]
    assert after and all("anchor/3" not in e.missing for e in after)
    assert all(e.status == "ok" for e in after)
    assert len(r.estimates) >= 0.95 * 45
    ev = read_events(r.run_dir / "kill-anchor.rrd")
    assert "anchor/3 lost" in ev and ev.count("anchor/3 joined") == 2
    summary = json.loads((r.run_dir / "summary.json").read_text())
    assert summary["status_counts"]["degraded"] >= 9


def garbage(run: str, kind: str) -> list[bytes]:
    good = {"toa": messages.Toa(run, 5, "anchor/1", "target/0", 3.0, [1.0, 2.0], 1.0),
            "cmd": messages.CommandMsg(run, 5, "mobile/0", [0.1, 0.1], 0.14, 0.78,
                                       "capture", 3.0, 1.0)}[kind]
    base = msgpack.unpackb(messages.encode(good))

    def mut(**kw):
        d = dict(base)
        d.update(kw)
        return msgpack.packb(d)

    field = "toa" if kind == "toa" else "speed"
    vec = "receiver_position" if kind == "toa" else "velocity"
    return [os.urandom(40), b"\x00\x01\x02", msgpack.packb(["a", 1]),
            mut(**{field: "fast"}), mut(**{field: math.nan}), mut(**{vec: [math.inf, 0.0]}),
            mut(v=99), mut(**{vec: [1.0, 2.0, 3.0]}), mut(run="someone-else"),
            msgpack.packb({k: v for k, v in base.items() if k != "epoch"})]


FAR = 10**6  # a valid epoch, far beyond any consumer's window


def hostile(run: str) -> list[tuple[str, str, bytes]]:
    """Well-formed messages no service may act on: (kind, key, payload)."""
    keys = messages.Keys(run)

    def toa(epoch, receiver="anchor/1", pos=(1.0, 2.0)):
        return messages.encode(messages.Toa(run, epoch, receiver, "target/0", 3.0,
                                            None if pos is None else list(pos), 1.0))

    at_anchor = keys.toa("anchor/1", "target/0")
    return [
        ("toa", at_anchor, toa(2**40)),  # beyond the wire's bound: bad-value
        ("toa", at_anchor, toa(2**64 - 1)),
        ("toa", at_anchor, toa(FAR)),  # valid but far ahead: epoch-out-of-window
        ("toa", keys.toa("mobile/0", "target/0"), toa(5, "mobile/0")),  # phi with a position
        ("toa", at_anchor, toa(5, pos=None)),  # an anchor without its position
        ("truth", keys.truth("target/0"), messages.encode(messages.Emission(
            run, FAR, "target/0", float(FAR), [1.0, 2.0], [0.0, 0.0], 1.0))),
        ("estimate", keys.estimate(), messages.encode(messages.EstimateMsg(
            run, FAR, "target/0", [1.0, 2.0], [0.0, 0.0], {"mobile/0": [0.0, 0.0]}, "wmma",
            1, 31, [], "ok", 0.0, 0.0, 1.0))),
        ("cmd", keys.cmd("mobile/0"), messages.encode(messages.CommandMsg(
            run, FAR, "mobile/0", [0.1, 0.1], 0.14, 0.78, "capture", 3.0, 1.0))),
    ]


def query(s, key) -> dict:
    for rep in s.get(key, timeout=2.0, consolidation=transport.NO_CONSOLIDATION):
        if rep.ok is not None:
            return messages.unpack(rep.ok.payload.to_bytes())
    return {}


def test_malformed_traffic_is_counted_and_dropped(make_runner):
    r = make_runner(scenario="example1", run_id="garbage", speed=5.0, epochs=30,
                    estimator="wmma")
    assert r.start(), log_of(r)
    keys = messages.Keys(r.run_id)
    sent = {"toa": 0, "cmd": 0, "truth": 0, "estimate": 0}
    conf = transport.zenoh_config("peer", [r.router], [transport.DEFAULT_LISTEN])
    with zenoh.open(conf) as s:
        time.sleep(0.5)  # links to the other peers
        for _burst in range(5):
            for payload in garbage(r.run_id, "toa"):
                s.put(keys.toa("anchor/1", "target/0"), payload)
                sent["toa"] += 1
            for payload in garbage(r.run_id, "cmd"):
                s.put(keys.cmd("mobile/0"), payload)
                sent["cmd"] += 1
            for kind, key, payload in hostile(r.run_id):
                s.put(key, payload)
                sent[kind] += 1
            time.sleep(0.5)
        health = {name: query(s, keys.health(name, ident)) for name, ident in
                  (("fusion", 0), ("mobile", 0), ("navigator", 0), ("anchor", 1))}
    assert r.wait_done(), log_of(r)
    alive = {n: r.alive(n) for n in r.children}
    r.shutdown()
    assert all(alive.values()), alive  # no service died
    assert len(r.estimates) >= 0.95 * 30 and 29 in r.estimates  # estimates went on
    summary = json.loads((r.run_dir / "summary.json").read_text())
    assert "*" not in summary["messages"]
    for kind in ("toa", "cmd"):
        m = summary["messages"][kind]
        for reason in ("not-msgpack", "not-a-map", "wrong-type", "not-finite",
                       "unknown-version", "wrong-dimension", "wrong-run", "missing-field"):
            assert m["reasons"].get(reason, 0) > 0, (kind, reason, m)
    for kind, n in sent.items():  # the recorder dropped every one of them, and only them
        m = summary["messages"][kind]
        assert m["malformed"] == n, (kind, m)
        assert m["reasons"].get("epoch-out-of-window") == 5, (kind, m)
    assert summary["messages"]["toa"]["reasons"]["bad-value"] == 4 * 5
    # fusion's estimates only, not the spoof
    assert summary["messages"]["estimate"]["received"] == summary["epochs_estimated"] <= 30
    # each consumer dropped and counted what it gets
    fusion = health["fusion"]["messages"]
    assert fusion["toa"]["malformed"] > 0 and fusion["cmd"]["malformed"] > 0
    assert fusion["toa"]["reasons"]["epoch-out-of-window"] == 5
    assert fusion["toa"]["reasons"]["bad-value"] == 4 * 5
    assert fusion["cmd"]["reasons"]["epoch-out-of-window"] == 5
    mobile = health["mobile"]["messages"]
    assert mobile["truth"]["reasons"]["epoch-out-of-window"] == 5
    assert mobile["cmd"]["reasons"]["epoch-out-of-window"] == 5
    assert health["navigator"]["messages"]["estimate"]["reasons"]["epoch-out-of-window"] == 5
    assert health["anchor"]["messages"]["truth"]["reasons"]["epoch-out-of-window"] == 5
    # one log line per (kind, reason) and service, not one per message
    log = log_of(r)
    assert log.count("dropped toa message") <= 8 * 16
