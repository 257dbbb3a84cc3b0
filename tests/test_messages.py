"""Wire messages without Zenoh: round trips, every kind of invalid input, keys, counters."""

from __future__ import annotations

import logging
import math

import msgpack
import msgspec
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
            d.pop(k, None)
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


@pytest.mark.parametrize("receiver,pos,applied,ok", [
    ("mobile/0", None, 2, True),   # moved from epoch 2 to 3 with epoch 2's command
    ("mobile/0", None, 0, True),   # held epoch 0's
    ("mobile/0", None, -1, True),  # stood still
    ("mobile/0", None, 3, False),  # a command for its own epoch cannot have moved it there
    ("mobile/0", None, -2, False),
    ("mobile/0", None, "2", False),
    ("anchor/2", [4.0, 5.0], 1, False),  # an anchor moves with no command
])
def test_a_mobile_says_which_command_it_moved_with(receiver, pos, applied, ok):
    payload = _mutate(toa(receiver, pos), applied=applied)
    if ok:
        assert m.decode(m.TOA, payload, RUN, 2).applied == applied
    else:
        with pytest.raises(m.InvalidMessage) as exc:
            m.decode(m.TOA, payload, RUN, 2)
        assert exc.value.reason in ("bad-value", "wrong-type")
    assert m.decode(m.TOA, m.encode(toa(receiver, pos)), RUN, 2).applied is msgspec.UNSET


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
    """What receive() uses of a zenoh.ZBytes: its length and its bytes."""

    def __init__(self, data: bytes):
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes):
        import zenoh

        self.key_expr = key
        self.payload = _Payload(data)
        self.encoding = zenoh.Encoding.ZENOH_BYTES  # what a bare put carries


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


# --------------------------------------------------------------------------- schema-first

def _old_encoding(msg) -> bytes:
    """The bytes the hand-written (pre-msgspec) encoder made: every dataclass field in
    declaration order, `v` last (git show 7647649:src/toatrack/messages.py)."""
    d = {f: getattr(msg, f) for f in msg.__struct_fields__ if f not in OPTIONAL_FIELDS}
    d["v"] = 1
    return msgpack.packb(d, use_bin_type=True)


OPTIONAL_ESTIMATE = ("position_cov", "mobiles_cov", "sdp_position", "sdp_mobiles", "rejected")
OPTIONAL_FIELDS = (*OPTIONAL_ESTIMATE, "applied")  # added since, left out when unset


@pytest.mark.parametrize("make", ALL)
def test_old_encoders_bytes_decode_and_the_map_has_the_same_keys(make):
    msg = make()
    assert m.decode(msg.kind, _old_encoding(msg), RUN, 2) == msg
    assert msgpack.unpackb(m.encode(msg)) == msgpack.unpackb(_old_encoding(msg))


def test_wire_constants_match_the_model():
    assert m.STATUSES == ("ok", "degraded", "predicted") == (
        m.model.STATUS_OK, m.model.STATUS_DEGRADED, m.model.STATUS_PREDICTED)
    assert set(m.MESSAGE_TYPES) == set(m.KINDS)
    assert all(m.ENCODINGS[k].startswith("application/vnd.msgpack;toatrack.") for k in m.KINDS)


def tracked(dim=2, **changes):
    """An Estimate with every optional field of a tracker."""
    cov = np.array([[0.5, 0.1, 0.0], [0.1, 0.4, 0.0], [0.0, 0.0, 0.3]])[:dim, :dim]
    kw = dict(epoch=3, position=np.arange(1.0, dim + 1), velocity=np.zeros(dim),
              mobiles={"mobile/0": np.full(dim, -3.0), "mobile/1": np.full(dim, 2.0)},
              estimator="kalman", status="ok", iterations=1, n_toa=30, solve_s=0.01,
              position_cov=cov, mobiles_cov={"mobile/0": 2 * cov},
              sdp_position=np.full(dim, 1.1), sdp_mobiles={"mobile/1": np.full(dim, 2.1)},
              rejected={"gate": 2, "late": 1})
    kw.update(changes)
    return m.EstimateMsg.from_estimate(RUN, Estimate(**kw), latency_s=0.02, sent=1.7e9)


@pytest.mark.parametrize("dim", [2, 3])
def test_estimate_optional_fields_round_trip_and_convert_back(dim):
    msg = tracked(dim)
    back = m.decode(m.ESTIMATE, m.encode(msg), RUN, dim)
    assert back == msg
    est = back.to_estimate()
    np.testing.assert_allclose(est.position_cov, tracked(dim).position_cov)
    assert set(est.mobiles_cov) == {"mobile/0"} and est.mobiles_cov["mobile/0"].shape == (dim,
                                                                                         dim)
    np.testing.assert_allclose(est.sdp_position, np.full(dim, 1.1))
    np.testing.assert_allclose(est.sdp_mobiles["mobile/1"], np.full(dim, 2.1))
    assert est.rejected == {"gate": 2, "late": 1}


def test_estimate_without_optional_fields_leaves_them_out_and_old_ones_decode():
    msg = estimate()
    assert not set(OPTIONAL_ESTIMATE) & set(msgpack.unpackb(m.encode(msg)))
    est = m.decode(m.ESTIMATE, _old_encoding(msg), RUN, 2).to_estimate()
    assert est.position_cov is None and est.sdp_position is None
    assert est.mobiles_cov == {} and est.sdp_mobiles == {} and est.rejected == {}
    # null is "absent" too
    back = m.decode(m.ESTIMATE, _mutate(msg, position_cov=None, sdp_position=None), RUN, 2)
    assert back.to_estimate().position_cov is None and back.to_estimate().sdp_position is None


@pytest.mark.parametrize("field,value,reason", [
    ("position_cov", [[1.0, 0.5], [0.2, 1.0]], "bad-value"),  # not symmetric
    ("position_cov", [[-1.0, 0.0], [0.0, 1.0]], "bad-value"),  # negative variance
    ("position_cov", [[1.0, 0.0], [0.0, float("nan")]], "not-finite"),
    ("position_cov", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "wrong-dimension"),
    ("position_cov", [[1.0, 0.0], [0.0, 1.0, 0.0]], "wrong-dimension"),  # not square
    ("position_cov", [[1.0]], "wrong-dimension"),
    ("position_cov", [1.0, 0.0], "wrong-type"),
    ("mobiles_cov", {"anchor/1": [[1.0, 0.0], [0.0, 1.0]]}, "bad-value"),
    ("mobiles_cov", {"mobile/0": [[1.0, 2.0], [3.0, 1.0]]}, "bad-value"),
    ("mobiles_cov", [[1.0, 0.0], [0.0, 1.0]], "wrong-type"),
    ("sdp_position", [1.0, 2.0, 3.0], "wrong-dimension"),
    ("sdp_position", [1.0, float("inf")], "not-finite"),
    ("sdp_mobiles", {"mobile/0": [1.0]}, "wrong-dimension"),
    ("sdp_mobiles", {"target/0": [1.0, 2.0]}, "bad-value"),
    ("rejected", {"gate": -1}, "bad-value"),
    ("rejected", {"gate": 1.5}, "wrong-type"),
    ("rejected", ["gate"], "wrong-type"),
])
def test_invalid_optional_estimate_fields(field, value, reason):
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(m.ESTIMATE, _mutate(tracked(), **{field: value}), RUN, 2)
    assert exc.value.reason == reason


def test_covariance_symmetry_has_a_relative_tolerance():
    big = 1e6
    ok = [[big, big * 1e-3 + 1e-4], [big * 1e-3, big]]  # 1e-4 of 1e6: rounding
    assert m.decode(m.ESTIMATE, _mutate(tracked(), position_cov=ok), RUN, 2)
    bad = [[big, big * 1e-3 + 10.0], [big * 1e-3, big]]  # 1e-5 of the largest entry
    with pytest.raises(m.InvalidMessage):
        m.decode(m.ESTIMATE, _mutate(tracked(), position_cov=bad), RUN, 2)


@pytest.mark.parametrize("make,field,value,reason,path", [
    (toa, "receiver_position", [1.0, "x"], "wrong-type", "$.receiver_position[1]"),
    (estimate, "mobiles", {"mobile/0": [1.0, float("nan")]}, "not-finite", "$.mobiles[...][1]"),
    (estimate, "missing", ["anchor/1", "nobody"], "bad-value", "$.missing[1]"),
    (estimate, "mobiles", {"anchor/0": [1.0, 2.0]}, "bad-value", "in `$.mobiles`"),
    (estimate, "iterations", -1, "bad-value", "$.iterations"),
    (command, "mode", 3, "wrong-type", "$.mode"),
    (emission, "run", "no spaces", "bad-value", "$.run"),
    (toa, "v", "1", "unknown-version", "$.v"),
    (toa, "v", True, "unknown-version", "$.v"),
    (toa, "v", 0, "unknown-version", ""),
])
def test_reason_detail_names_the_field_path(make, field, value, reason, path):
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(make().kind, _mutate(make(), **{field: value}), RUN, 2)
    assert exc.value.reason == reason and path in exc.value.detail


@pytest.mark.parametrize("make", ALL)
@pytest.mark.parametrize("sent", [KeyError, 0.0, 0])
def test_an_unstamped_message_is_refused(make, sent):
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(make().kind, _mutate(make(), sent=sent), RUN, 2)
    assert exc.value.reason == "missing-field" and "sent" in exc.value.detail


def test_vectors_of_one_message_share_its_dimension():
    # without the run's dimension, a 3-D velocity beside a 2-D position is still refused
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(m.EMISSION, _mutate(emission(), velocity=[0.0, 0.0, 1.0]), RUN, None)
    assert exc.value.reason == "wrong-dimension"
    d3 = _mutate(emission(), position=[1.0, 2.0, 3.0], velocity=[0.0, 0.0, 1.0])
    assert m.decode(m.EMISSION, d3, RUN, None).position == [1.0, 2.0, 3.0]
    with pytest.raises(m.InvalidMessage):
        m.decode(m.EMISSION, d3, RUN, 2)


def test_not_bytes_and_trailing_bytes_are_not_msgpack():
    truncated = _mutate(toa(), epoch="three")[:-4]  # a wrong type first, then cut short
    for payload in ["a string", 42, None, m.encode(toa()) + b"\x00", b"\x00\x01\x02",
                    truncated]:
        with pytest.raises(m.InvalidMessage) as exc:
            m.decode(m.TOA, payload, RUN, 2)
        assert exc.value.reason == "not-msgpack"
    assert m.decode(m.TOA, memoryview(m.encode(toa())), RUN, 2) == toa()


def _worst_estimates():
    """The largest Estimates fusion makes for 1000 anchors and 3 mobiles in 3-D: every
    anchor missing, or every anchor missing 3 of its 4 emitters (pairs in `detail`)."""
    mobiles = {f"mobile/{k}": np.full(3, 123.456789) for k in range(3)}
    cov = np.eye(3) * 0.123456789
    anchors = [f"anchor/{i}" for i in range(1000)]
    pairs = ", ".join(f"{a}<-{e}" for a in anchors for e in ("target/0", "mobile/0", "mobile/1"))
    for missing, detail in [(anchors, "no fix"), ([], f"late/missing samples: {pairs}")]:
        est = Estimate(epoch=m.MAX_EPOCH - 1, position=np.full(3, 1.23456789),
                       velocity=np.ones(3), mobiles=mobiles, estimator="wmma-separate",
                       status="degraded", iterations=9, n_toa=4000, missing=missing,
                       solve_s=0.1, detail=detail, position_cov=cov,
                       mobiles_cov={k: cov for k in mobiles}, sdp_position=np.ones(3),
                       sdp_mobiles=mobiles, rejected={"gate": 1000, "late": 1000})
        yield m.EstimateMsg.from_estimate("run-20250101-000000", est, 0.1)


def test_payload_size_limit_fits_a_1000_anchor_run_and_drops_more():
    sizes = [len(m.encode(msg)) for msg in _worst_estimates()]
    assert max(sizes) < 0.6 * m.MAX_PAYLOAD_BYTES, sizes
    big = _mutate(toa(), padding="x" * m.MAX_PAYLOAD_BYTES)
    with pytest.raises(m.InvalidMessage) as exc:
        m.decode(m.TOA, big, RUN, 2)
    assert exc.value.reason == "too-large"


def test_receive_drops_large_and_foreign_payloads_before_decoding_on_a_real_session():
    """A real in-process Zenoh session (loopback listener, no router): publishers with our
    encoding and bare puts are taken; too large or JSON-encoded payloads are counted."""
    import threading

    import zenoh

    from toatrack import transport

    svc = _Svc()
    k = m.Keys(RUN)
    seen = []
    done = threading.Event()

    def handler(msg, sample):
        seen.append((msg.kind, str(sample.encoding)))

    def on_sample(sample):
        cb(sample)
        if str(sample.key_expr).endswith("mobile/0"):  # the last one
            done.set()

    cb = transport.receive(svc, "*", 2, handler)
    conf = transport.zenoh_config("peer", [], ["tcp/127.0.0.1:0"])
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(k.all(), on_sample)
        pub = s.declare_publisher(k.toa("anchor/2", "target/0"),
                                  encoding=m.ENCODINGS[m.TOA])
        pub.put(m.encode(toa()))
        s.put(k.toa("anchor/2", "target/0"), m.encode(toa()))  # no encoding: taken
        s.put(k.toa("anchor/2", "target/0"), m.encode(toa()),
              encoding=zenoh.Encoding.APPLICATION_JSON)
        s.put(k.truth("target/0"), _mutate(emission(), pad=b"\0" * (m.MAX_PAYLOAD_BYTES + 1)),
              encoding=m.ENCODINGS[m.EMISSION])
        s.put(k.cmd("mobile/0"), m.encode(command()), encoding=m.ENCODINGS[m.COMMAND])
        assert done.wait(5.0)
        sub.undeclare()
    assert seen == [("toa", m.ENCODINGS[m.TOA]), ("toa", "zenoh/bytes"),
                    ("cmd", m.ENCODINGS[m.COMMAND])]
    snap = svc.counters.snapshot()
    assert snap["toa"]["received"] == 2 and snap["toa"]["reasons"] == {"wrong-encoding": 1}
    assert snap["truth"]["reasons"] == {"too-large": 1} and snap["cmd"]["received"] == 1


def test_receive_checks_the_size_without_copying_the_payload():
    class Huge(_Payload):
        def __len__(self) -> int:
            return 5 * 2**20

        def to_bytes(self) -> bytes:
            raise AssertionError("a 5 MiB payload was copied")

    from toatrack.transport import receive

    svc = _Svc()
    sample = _Sample(m.Keys(RUN).toa("anchor/2", "target/0"), b"")
    sample.payload = Huge(b"")
    receive(svc, m.TOA, 2, lambda msg, s: None)(sample)
    assert svc.counters.snapshot()["toa"]["reasons"] == {"too-large": 1}


# --------------------------------------------------------------------------- JSON Schemas

def test_committed_json_schemas_are_current(tmp_path):
    from pathlib import Path

    from toatrack import schemas

    docs = Path(__file__).resolve().parents[1] / "docs" / "schemas"
    assert schemas.stale(docs) == [], "run: python -m toatrack.schemas docs/schemas"
    assert schemas.main(["--check", str(docs)]) == 0
    assert schemas.main(["--check", str(tmp_path)]) == 1  # missing
    assert schemas.main([str(tmp_path)]) == 0 and schemas.main(["--check", str(tmp_path)]) == 0
    (tmp_path / "toa.schema.json").write_text("{}\n")
    assert schemas.main(["--check", str(tmp_path)]) == 1  # stale


@pytest.mark.parametrize("make", [emission, toa, tracked, command])
def test_schema_required_fields_are_what_the_decoder_requires(make):
    from toatrack import schemas

    msg = make()
    schema = schemas.schemas()[f"{msg.kind}.schema.json"]
    assert set(schema["properties"]) == {"v", *msg.__struct_fields__}
    for name in schema["properties"]:
        payload = _mutate(msg, **{name: KeyError})
        if name in schema["required"]:
            with pytest.raises(m.InvalidMessage) as exc:
                m.decode(msg.kind, payload, RUN, 2)
            assert exc.value.reason == "missing-field", name
        else:
            assert m.decode(msg.kind, payload, RUN, 2).kind == msg.kind, name


def test_announced_stop_names_the_service_of_a_stopping_token_only():
    k = m.Keys("run-1")
    assert m.announced_stop(k.health("anchor", 3) + "/stopping") == "anchor/3"
    assert m.announced_stop(k.health("anchor", 3)) is None  # the health token itself
    assert m.announced_stop(k.toa("anchor/3", "target/0") + "/stopping") is None
    assert m.announced_stop("toatrack/run-1/nonsense/stopping") is None
