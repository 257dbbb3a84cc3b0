"""services/state.py over real Zenoh on loopback: a data publisher's cache answers `fetch`
(and a history subscriber that comes late), the run's store keeps only its keys, and
TOATRACK_ADVANCED=0 falls back to plain publishers (nothing cached)."""

from __future__ import annotations

import logging
import socket
import time
from types import SimpleNamespace

import pytest
import zenoh

from toatrack import messages, transport
from toatrack.services import state

RUN = "st"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def pair():
    port = _port()
    a = zenoh.open(transport.zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(transport.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    time.sleep(0.5)
    yield a, b
    b.close()
    a.close()


def _svc(session: zenoh.Session) -> SimpleNamespace:
    return SimpleNamespace(session=session, run=RUN, log=logging.getLogger("test"),
                           counters=messages.DropCounter("test"))


def _toa(epoch: int, receiver: str = "anchor/3") -> messages.Toa:
    return messages.Toa(RUN, epoch, receiver, "target/0", 10.0 + epoch, [1.0, 2.0],
                        time.time())


def test_adv_keys():
    assert state.adv_keys("a/b/**") == "a/b/**/@adv/**"
    assert state.adv_keys("a/b") == "a/b/@adv/**"


def test_fetch_takes_the_missed_samples_from_the_publishers_cache(pair, monkeypatch):
    monkeypatch.setenv(state.ENV_ADVANCED, "1")
    a, b = pair
    keys = messages.Keys(RUN)
    pub = state.data_publisher(a, keys.toa("anchor/3", "target/0"),
                               messages.ENCODINGS[messages.TOA])
    for j in range(10):
        pub.put(messages.encode(_toa(j)))
    bad = state.data_publisher(a, keys.toa("anchor/4", "target/0"),
                               messages.ENCODINGS[messages.TOA])
    bad.put(b"\x00not msgpack")  # counted and dropped, never raised
    time.sleep(0.3)
    svc = _svc(b)
    got = state.fetch(svc, keys.toa_all(), messages.TOA, 2, since=6)
    assert [m.epoch for m in got] == [6, 7, 8, 9]
    newest = state.fetch(svc, keys.toa_all(), messages.TOA, 2)
    assert [m.epoch for m in newest] == [9]
    assert svc.counters.snapshot()[messages.TOA]["malformed"] >= 1
    # a subscriber that comes late gets the cache too
    seen: list[int] = []
    sub = state.history_subscriber(
        b, keys.toa("anchor/3", "target/0"),
        lambda s: seen.append(messages.unpack(s.payload.to_bytes())["epoch"]))
    end = time.time() + 5
    while time.time() < end and len(seen) < 10:
        time.sleep(0.05)
    assert sorted(seen) == list(range(10))
    sub.undeclare()
    pub.undeclare()
    bad.undeclare()


def test_without_caches_nothing_is_kept(pair, monkeypatch):
    monkeypatch.setenv(state.ENV_ADVANCED, "0")
    a, b = pair
    keys = messages.Keys(RUN)
    pub = state.data_publisher(a, keys.toa("anchor/3", "target/0"),
                               messages.ENCODINGS[messages.TOA])
    assert isinstance(pub, zenoh.Publisher)
    pub.put(messages.encode(_toa(0)))
    assert state.fetch(_svc(b), keys.toa_all(), messages.TOA, 2, since=0, timeout=0.5) == []
    pub.undeclare()


def test_the_store_keeps_only_what_no_cache_outlives():
    keys = messages.Keys(RUN)
    store = state.RecentStore(prefix=keys.prefix)
    toa = _toa(1)
    assert not store.keep(keys.toa("anchor/3", "target/0"), toa, messages.encode(toa))
    mob = messages.Emission(RUN, 1, "mobile/0", 1.0, [0.0, 0.0], [0.0, 0.0], time.time())
    tgt = messages.Emission(RUN, 1, "target/0", 1.0, [0.0, 0.0], [0.0, 0.0], time.time())
    assert store.keep(keys.truth("mobile/0"), mob, messages.encode(mob))
    assert not store.keep(keys.truth("target/0"), tgt, messages.encode(tgt))  # never truth
    assert not store.keep(keys.truth("mobile/0"), mob, messages.encode(mob))  # not newer
    assert [k for k, _, _ in store.matching(f"{keys.prefix}/**")] == [keys.truth("mobile/0")]
