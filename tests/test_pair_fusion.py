"""The replayed flight's message kind and the fusion core: replay == offline track."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
import pytest
from eventlog_writer import synthetic_flight

from toatrack import messages
from toatrack.estimators.pair_trackers import make_tracker
from toatrack.estimators.tdoa_pairs import run_flight
from toatrack.flights import from_eventlog
from toatrack.pair_fusion import PairFusionCore, replay_messages
from toatrack.pair_messages import ENCODING, TdoaPair, decode, encode, key, schema

ROOT = Path(__file__).resolve().parents[1]


def _pair(**kw) -> TdoaPair:
    base = dict(run="r1", seq=3, t=1.5, a=0, b=1, a_position=[0.0, 0.0, 0.2],
                b_position=[4.0, 0.0, 3.0], d=-0.25, sent=1.0)
    base.update(kw)
    return TdoaPair(**base)


def test_round_trip_and_refusals():
    m = _pair()
    assert decode(encode(m), run="r1") == m
    assert key("r1") == "toatrack/r1/tdoa/target/0" and ENCODING.endswith("toatrack.tdoa.v1")
    cases = {"wrong-run": (encode(m), "other"),
             "bad-value": (encode(_pair(b=0)), "r1"),
             "missing-field": (encode(_pair(sent=0.0)), "r1"),
             "not-msgpack": (b"\xc1\x00", "r1"),
             "unknown-version": (msgspec.msgpack.encode({**msgspec.to_builtins(m), "v": 7}),
                                 "r1"),
             "not-finite": (msgspec.msgpack.encode({**msgspec.to_builtins(m),
                                                    "d": float("nan")}), "r1")}
    for reason, (payload, run) in cases.items():
        with pytest.raises(messages.InvalidMessage) as exc:
            decode(payload, run=run)
        assert exc.value.reason == reason, reason


def test_committed_schema_is_current():
    text = (ROOT / "docs" / "schemas" / "tdoa.schema.json").read_text()
    assert json.loads(text) == schema()


def test_replay_equals_offline_track(tmp_path):
    data, an, truth = synthetic_flight(seed=4, duration=9.0, rate=150.0, noise=0.05,
                                       glitch_every=50)
    p = tmp_path / "f.log"
    p.write_bytes(data)
    f = from_eventlog(p, an)
    start = 2.3
    sent = list(replay_messages(f, "r1", start, speed=10.0))
    assert all(a[0] <= b[0] for a, b in zip(sent, sent[1:], strict=False))
    assert {k for _, k, _ in sent} == {"tdoa", "truth"}
    core = PairFusionCore()
    for _, kind, msg in sent:
        if kind == "tdoa":
            core.take(decode(encode(msg), run="r1"))  # through the wire format
    core.flush()
    off = run_flight(make_tracker("map", f.anchors), f.pairs, start)
    assert len(core.rows) == len(off.t)
    np.testing.assert_allclose([r.position for r in core.rows], off.position, atol=1e-9)
    np.testing.assert_allclose([r.covariance for r in core.rows], off.covariance, atol=1e-12)
    # a duplicate or an old pair is counted, not tracked
    assert core.take(decode(encode(sent[-1][2] if sent[-1][1] == "tdoa" else sent[-2][2]))) \
        == []
    assert core.counts == {"out-of-order": 1}


def test_fusion_and_recorder_nodes_carry_the_track_and_drop_bad_input(tmp_path):
    # the two processes of `toatrack replay` without Zenoh: fusion's node turns pairs into
    # PairEstimate messages, the recorder's keeps them; the track equals the core's
    from toatrack.pair_messages import PairEstimate, decode_estimate
    from toatrack.services.fusion.pairs import PairFusionNode
    from toatrack.services.recorder.pairs import PairRunLog

    data, an, _ = synthetic_flight(seed=5, duration=6.0, rate=150.0, noise=0.05)
    p = tmp_path / "f.log"
    p.write_bytes(data)
    f = from_eventlog(p, an)
    fusion, log, ref = PairFusionNode("r1", "map", {}), PairRunLog("r1"), PairFusionCore()
    pairs = [m for _, k, m in replay_messages(f, "r1", 1.0) if k == "tdoa"]
    wire = []
    for i, m in enumerate(pairs):
        ref.take(m)
        wire += fusion.on_pair(m.sent + 0.001, encode(m))
        if i == 10:
            assert fusion.on_pair(0.0, b"\xc1") == []  # not msgpack: counted, dropped
    ref.flush()
    wire += fusion.finish()
    assert [e.seq for e in wire] == list(range(len(ref.rows))) and len(wire) > 50
    for e in wire:
        log.on_estimate(e.sent + 0.002, encode(e))
    log.on_estimate(0.0, encode(wire[3]))  # a duplicate is not a second row
    bad = PairEstimate(run="r1", seq=999, t=1.0, position=[0.0, 0.0, 1.0], velocity=[0.0, 0.0],
                       covariance=[[1.0, 0, 0]] * 3, pair_sent=1.0, sent=2.0)
    log.on_estimate(0.0, encode(bad))  # wrong dimension: counted, dropped
    with pytest.raises(messages.InvalidMessage):
        decode_estimate(encode(bad), "r1")
    t, pos, _, cov = log.rows()
    np.testing.assert_allclose(pos, [r.position for r in ref.rows], atol=1e-12)
    np.testing.assert_allclose(cov, [r.covariance for r in ref.rows], atol=1e-12)
    rep = fusion.report()
    assert rep["pairs"] == len(pairs) and rep["estimates"] == len(wire)
    assert rep["dropped"]["tdoa"]["reasons"] == {"not-msgpack": 1}
    assert log.drops.snapshot()["pair-estimate"]["reasons"] == {"wrong-dimension": 1}
    assert rep["pair_p50_ms"] == pytest.approx(1.0, abs=1e-6)
