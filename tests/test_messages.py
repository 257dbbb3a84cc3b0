"""Wire messages without Zenoh: round trips, every kind of invalid input, keys, counters."""

from __future__ import annotations

import logging
import math

import msgpack
import numpy as np
import pytest

from toatrack import messages as m
from toatrack.model import Estimate, VelocityCommand

RUN = "test-run-1"


def emission():
    return m.Emission(run=RUN, epoch=3, emitter="target/0", t_emit=3.25, position=[1.0, 2.0],
                      velocity=[0.3, -0.1], sent=1.7e9)


def toa(receiver="anchor/2", pos=(4.0, 5.0)):
    return m.Toa(run=RUN, epoch=3, receiver=receiver, emitter="target/0", toa=12.5,
                 receiver_position=None if pos is None else list(pos), sent=1.7e9)


def estimate():
    est = Estimate(epoch=3, position=np.array([1.0, 2.0]), velocity=np.array([0.1, 0.2]),
                   mobiles={"mobile/0": np.array([-3.0, 4.0])}, estimator="wmma",
                   status="degraded", iterations=2, n_toa=30, missing=["anchor/4"],
                   solve_s=0.01, detail="anchor/4 missing")
    return m.EstimateMsg.from_estimate(RUN, est, latency_s=0.02, sent=1.7e9)


def command():
    cmd = VelocityCommand(mobile="mobile/0", velocity=np.array([0.0, 0.8]), mode="capture",
                          range_estimate=5.0)
    return m.CommandMsg.from_command(RUN, 3, cmd, sent=1.7e9)


ALL = [emission, toa, lambda: toa("mobile/0", None), estimate, command]


@pytest.mark.parametrize("make", ALL)
def test_round_trip(make):
    msg = make()
    back = m.decode(msg.kind, m.encode(msg), RUN, 2)
    assert back == msg
    raw = msgpack.unpackb(m.encode(msg))
    assert raw["v"] == 1 and raw["run"] == RUN and raw["epoch"] == 3 and "sent" in raw


def test_estimate_and_command_convert_back():
    est = estimate().to_estimate()
    assert est.status == "degraded" and est.missing == ["anchor/4"]
    np.testing.assert_allclose(est.mobiles["mobile/0"], [-3.0, 4.0])
    cmd = command()
    assert math.isclose(cmd.speed, 0.8) and math.isclose(cmd.heading, math.pi / 2)
    np.testing.assert_allclose(cmd.to_command().velocity, [0.0, 0.8])


def _mutate(msg, **changes):
    d = msgpack.unpackb(m.encode(msg))
    for k, v in changes.items():
        if v is KeyError:
            del d[k]
        else:
            d[k] = v
    return msgpack.packb(d)


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1\xff\x00 not msgpack", "not-msgpack"),
    (b"", "not-msgpack"),
    (msgpack.packb([1, 2, 3]), "not-a-map"),
    (_mutate(toa(), v=2), "unknown-version"),
    (_mutate(toa(), v=KeyError), "missing-field"),
    (_mutate(toa(), toa=KeyError), "missing-field"),
    (_mutate(toa(), toa="12.5"), "wrong-type"),
    (_mutate(toa(), epoch=1.5), "wrong-type"),
    (_mutate(toa(), epoch=True), "wrong-type"),
    (_mutate(toa(), toa=float("nan")), "not-finite"),
    (_mutate(toa(), toa=float("inf")), "not-finite"),
    (_mutate(toa(), receiver_position=[1.0, float("nan")]), "not-finite"),
    (_mutate(toa(), receiver_position=[1.0, 2.0, 3.0]), "wrong-dimension"),
    (_mutate(toa(), receiver_position=[1.0]), "wrong-dimension"),
    (_mutate(toa(), receiver_position="here"), "wrong-type"),
    (_mutate(toa(), run="other-run"), "wrong-run"),
    (_mutate(toa(), receiver="tower/1"), "bad-value"),
    (_mutate(toa(), epoch=-1), "bad-value"),
])
def test_invalid_toa_rejected_with_reason(payload, reason):
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(m.TOA, payload, RUN, 2)
    assert exc.value.reason == reason


@pytest.mark.parametrize("make,field,value,reason", [
    (command, "velocity", [float("nan"), 0.0], "not-finite"),
    (command, "mode", "ram", "bad-value"),
    (command, "velocity", [0.0, 1.0, 2.0], "wrong-dimension"),
    (command, "speed", None, "wrong-type"),
    (estimate, "status", "great", "bad-value"),
    (estimate, "mobiles", {"mobile/0": [1.0]}, "wrong-dimension"),
    (estimate, "missing", "anchor/1", "wrong-type"),
    (emission, "position", [1.0, float("-inf")], "not-finite"),
    (emission, "emitter", "anchor/1", "bad-value"),
])
def test_invalid_fields_of_other_kinds(make, field, value, reason):
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(make().kind, _mutate(make(), **{field: value}), RUN, 2)
    assert exc.value.reason == reason


def test_keys_build_and_parse():
    k = m.Keys(RUN)
    assert k.toa("anchor/3", "mobile/1") == f"toatrack/{RUN}/toa/anchor/3/mobile/1"
    pk = m.parse_key(k.toa("anchor/3", "mobile/1"))
    assert (pk.kind, pk.entity, pk.emitter) == ("toa", "anchor/3", "mobile/1")
    assert m.parse_key(k.truth("target/0")).entity == "target/0"
    assert m.parse_key(k.cmd("mobile/2")).entity == "mobile/2"
    assert m.parse_key(k.estimate()).entity == "target/0"
    h = m.parse_key(k.health("anchor", 4))
    assert (h.kind, h.service, h.ident) == ("health", "anchor", "4")
    assert k.health_all() == f"toatrack/{RUN}/health/**"
    assert k.health_all("anchor") == f"toatrack/{RUN}/health/anchor/*"
    for bad in ["toatrack", f"toatrack/{RUN}/toa/anchor/x/target/0",
                f"toatrack/{RUN}/toa/mobile/0/mobile/1", "other/r/truth/target/0",
                f"toatrack/{RUN}/cmd/anchor/1", "toatrack/bad_run!/truth/target/0"]:
        with pytest.raises(m.InvalidMessage):
            m.parse_key(bad)
    with pytest.raises(ValueError):
        m.Keys("no spaces")


def test_decode_sample_checks_key_against_body():
    k = m.Keys(RUN)
    assert m.decode_sample(k.toa("anchor/2", "target/0"), m.encode(toa()), RUN, 2).toa == 12.5
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode_sample(k.toa("anchor/5", "target/0"), m.encode(toa()), RUN, 2)
    assert exc.value.reason == "key-mismatch"
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode_sample(m.Keys("other").toa("anchor/2", "target/0"), m.encode(toa()), RUN)
    assert exc.value.reason == "wrong-run"


def test_drop_counter_counts_and_logs_once_per_reason(caplog):
    c = m.DropCounter(service="fusion/0", logger=logging.getLogger("t"))
    with caplog.at_level(logging.WARNING, logger="t"):
        for _ in range(5):
            c.drop("toa", m.InvalidMessage("not-msgpack"), "k")
        c.drop("toa", m.InvalidMessage("not-finite", "toa"), "k")
        c.drop("cmd", m.InvalidMessage("not-msgpack"), "k")
    c.ok("toa")
    c.count_late("toa", 2)
    assert len(caplog.records) == 3
    snap = c.snapshot()
    assert snap["toa"] == {"received": 1, "late": 2, "malformed": 6,
                           "reasons": {"not-msgpack": 5, "not-finite": 1}}
    assert snap["cmd"]["malformed"] == 1 and c.malformed_total("toa") == 6


@pytest.mark.parametrize("epoch,ok", [(0, True), (m.MAX_EPOCH - 1, True), (m.MAX_EPOCH, False),
                                      (2**40, False), (2**64 - 1, False), (-1, False)])
def test_epoch_is_bounded(epoch, ok):
    payload = _mutate(toa(), epoch=epoch)
    if ok:
        assert m.decode(m.TOA, payload, RUN, 2).epoch == epoch
    else:
        with pytest.raises(m.InvalidMessage) as exc:
            m.decode(m.TOA, payload, RUN, 2)
        assert exc.value.reason == "bad-value"


@pytest.mark.parametrize("receiver,pos,dim,reason", [
    ("anchor/2", None, 2, "bad-value"),  # an anchor must say where it is
    ("anchor/2", None, None, "bad-value"),
    ("mobile/0", [1.0, 2.0], 2, "bad-value"),  # a mobile's phi carries no position
    ("mobile/0", [1.0, 2.0, 3.0], None, "bad-value"),
    ("anchor/2", [1.0, 2.0, 3.0], 2, "wrong-dimension"),
])
def test_receiver_kind_and_position_agree(receiver, pos, dim, reason):
    payload = _mutate(toa(), receiver=receiver, receiver_position=pos)
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(m.TOA, payload, RUN, dim)
    assert exc.value.reason == reason
    # and through the key, as services decode
    key = m.Keys(RUN).toa(receiver, "target/0")
    with pytest.raises(m.InvalidMessage):
        m.decode_sample(key, payload, RUN, dim)


def test_out_of_window():
    assert m.out_of_window(10 + m.EPOCH_WINDOW, 10) is None
    err = m.out_of_window(11 + m.EPOCH_WINDOW, 10)
    assert err is not None and err.reason == "epoch-out-of-window"
    assert m.out_of_window(m.EPOCH_WINDOW, -1) is None  # nothing seen yet: from epoch 0
    assert m.out_of_window(m.EPOCH_WINDOW + 1, 0) is not None
    assert m.out_of_window(5, 100) is None  # old epochs are the consumer's business


def test_drop_counter_error_logs_once_per_kind_and_exception_type(caplog):
    c = m.DropCounter(service="recorder/0", logger=logging.getLogger("t2"))
    with caplog.at_level(logging.WARNING, logger="t2"):
        for _ in range(4):
            c.error("toa", "record-error", RuntimeError("sink"), "k")
        c.error("toa", "record-error", KeyError("x"), "k")
        c.error("truth", "record-error", RuntimeError("sink"), "k")
    assert len(caplog.records) == 3 and caplog.records[0].exc_info is not None
    snap = c.snapshot()
    assert snap["toa"]["malformed"] == 5 and snap["toa"]["reasons"] == {"record-error": 5}
    assert snap["truth"]["malformed"] == 1


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes):
        self.key_expr = key
        self.payload = _Payload(data)


class _Svc:
    run = RUN

    def __init__(self):
        self.log = logging.getLogger("t3")
        self.counters = m.DropCounter(service="x/0", logger=self.log)


def test_receive_counts_by_key_kind_and_handler_errors_once(caplog):
    from toatrack.transport import receive

    svc = _Svc()
    k = m.Keys(RUN)
    cb_all = receive(svc, "*", 2, lambda msg, s: None)
    cb_all(_Sample(k.toa("anchor/2", "target/0"), b"\xc1 garbage"))
    cb_all(_Sample(k.cmd("mobile/0"), b"\xc1"))
    cb_all(_Sample(k.toa("anchor/2", "target/0"), m.encode(toa())))
    snap = svc.counters.snapshot()
    assert "*" not in snap
    assert snap["toa"]["malformed"] == 1 and snap["toa"]["received"] == 1
    assert snap["cmd"]["malformed"] == 1

    def far(msg, s):
        raise m.InvalidMessage("epoch-out-of-window")

    def broken(msg, s):
        raise ZeroDivisionError("bug")

    receive(svc, m.TOA, 2, far)(_Sample(k.toa("anchor/2", "target/0"), m.encode(toa())))
    cb = receive(svc, m.TOA, 2, broken)
    with caplog.at_level(logging.WARNING, logger="t3"):
        for _ in range(5):
            cb(_Sample(k.toa("anchor/2", "target/0"), m.encode(toa())))
    assert len([r for r in caplog.records if "handler-error" in r.getMessage()]) == 1
    snap = svc.counters.snapshot()["toa"]
    assert snap["reasons"] == {"not-msgpack": 1, "epoch-out-of-window": 1, "handler-error": 5}
    assert snap["received"] == 1  # dropped messages are not counted received
