"""The event-log reader and the flight loaders, on logs and CSVs these tests write."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from eventlog_writer import ACC, EMPTY, POSE, TDOA, eventlog, record, synthetic_flight, write_flight

from toatrack.eventlog import EventLogError, parse_eventlog, read_eventlog
from toatrack.flights import FlightError, load_anchors, load_flight


def _small() -> bytes:
    return eventlog([record(ACC, 10, 0.1, 0.2, 9.8), record(TDOA, 20, 1, 2, -0.5),
                     record(TDOA, 35, 7, 0, 1.25), record(POSE, 40, 1, 2, 3, 0, 0, 0, 1)])


def test_round_trip_of_every_record():
    log = parse_eventlog(_small())
    assert log.version == 2 and set(log.types) == {0, 1, 6, 9}
    td = log.event("estTDOA")
    assert td["timestamp"].tolist() == [20, 35]
    assert td["idA"].tolist() == [1, 7] and td["idB"].tolist() == [2, 0]
    assert td["distanceDiff"].tolist() == [-0.5, 1.25]
    assert td["idA"].dtype == np.uint8 and td["distanceDiff"].dtype == np.float32
    assert log.event("estAcceleration")["acc.z"][0] == pytest.approx(9.8, rel=1e-6)
    assert log.event("estPose")["locSrv.qw"].tolist() == [1.0]
    assert len(log.event("estAbsoluteHeight")["timestamp"]) == 0  # declared, no record


def test_version_1_has_no_crc():
    body = eventlog([record(TDOA, 5, 0, 1, 0.5)], version=1)
    assert parse_eventlog(body).event("estTDOA")["distanceDiff"].tolist() == [0.5]


@pytest.mark.parametrize("mutate, words", [
    (lambda b: b"\xAB" + b[1:], "wrong magic 0xAB"),
    (lambda b: b[:-7], "CRC mismatch"),
    (lambda b: b[:1] + struct.pack("<H", 9) + b[3:], "unsupported event-log version 9"),
    (lambda b: b"", "empty file"),
    (lambda b: b[:12], "truncated header"),
])
def test_bad_logs_give_one_line(mutate, words):
    with pytest.raises(EventLogError) as exc:
        parse_eventlog(mutate(_small()))
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_flipped_payload_byte_is_a_crc_mismatch():
    b = bytearray(_small())
    b[-10] ^= 0xFF
    with pytest.raises(EventLogError, match="CRC mismatch"):
        parse_eventlog(bytes(b))


def test_truncated_record_with_a_valid_crc():
    """A log cut inside a record (and re-sealed, as a logger that lost power mid-write
    would not: the CRC alone does not catch a writer's bug) names the record."""
    body = (b"".join([_small()[:-4]]))[:-3]
    body += struct.pack("<I", zlib.crc32(body))
    with pytest.raises(EventLogError, match=r"truncated estPose record at byte \d+"):
        parse_eventlog(body)


def test_unknown_event_id():
    body = eventlog([record(TDOA, 1, 0, 1, 0.1), record((42, "x", (("v", "f"),)), 2, 1.0)])
    with pytest.raises(EventLogError, match="unknown event id 42 at byte"):
        parse_eventlog(body)


def test_bad_variable_declaration():
    body = eventlog([], types=[EMPTY, (3, "weird", (("v", "z"),))])
    with pytest.raises(EventLogError, match="bad variable 'v\\(z\\)'"):
        parse_eventlog(body)


def test_read_eventlog_names_the_file(tmp_path):
    p = tmp_path / "bad.log"
    p.write_bytes(b"\x00\x01")
    with pytest.raises(EventLogError, match=f"^{p}: wrong magic"):
        read_eventlog(p)
    with pytest.raises(EventLogError, match="cannot read"):
        read_eventlog(tmp_path / "absent.log")


def test_synthetic_flight_loads_with_its_truth(tmp_path):
    log, npz, truth = write_flight(tmp_path, seed=3, duration=6.0)
    f = load_flight(log, npz)
    assert f.mode == "TDOA2" and len(f.pairs) == len(truth["t"])
    np.testing.assert_allclose(f.pairs.t, truth["t"], atol=1e-6)
    np.testing.assert_allclose(f.pairs.d, truth["d"], atol=1e-5)  # float32 on disk
    # the truth is the tag: the body offset added back (identity attitude)
    np.testing.assert_allclose(f.truth.at(truth["t"]), truth["position"], atol=0.01)  # interpolated
    assert f.truth.takeoff() == pytest.approx(2.0 + 0.25 / 1.45, abs=0.011)  # z > 0.3


def test_unknown_anchor_id_is_refused(tmp_path):
    data, an, _ = synthetic_flight(duration=2.0)
    p = tmp_path / "f.log"
    p.write_bytes(data)
    with pytest.raises(FlightError, match=r"unknown anchor id 7 .* 7 anchors: ids 0-6"):
        load_flight(p, an[:7])


def test_anchor_survey_errors(tmp_path):
    p = tmp_path / "s.npz"
    np.savez(p, other=np.zeros(3))
    with pytest.raises(FlightError, match="no 'an_pos'"):
        load_anchors(p)
    np.savez(p, an_pos=np.zeros((3, 3)))
    with pytest.raises(FlightError, match="N >= 4"):
        load_anchors(p)
    (tmp_path / "t.npz").write_text("no")
    with pytest.raises(FlightError, match="not an anchor survey"):
        load_anchors(tmp_path / "t.npz")


def _csv(path, t, a, b, d, tp, pose):
    """The released layout: columns of unequal length padded with empty cells."""
    cols = {"t_tdoa": t, "idA": a, "idB": b, "tdoa_meas": d, "t_acc": [0.0], "acc_x": [0.0],
            "t_pose": tp}
    cols.update({f"pose_{k}": pose[:, i] for i, k in enumerate(
        ("x", "y", "z", "qx", "qy", "qz", "qw"))})
    n = max(len(v) for v in cols.values())
    lines = [",".join(cols)]
    for i in range(n):
        lines.append(",".join(f"{v[i]:.9g}" if i < len(v) else "" for v in cols.values()))
    path.write_text("\n".join(lines) + "\n")


def test_released_csv_layout(tmp_path):
    _, an, truth = synthetic_flight(seed=1, duration=4.0)
    tp = np.arange(0.0, 4.0, 0.01)
    from eventlog_writer import circle

    from toatrack.flights import TAG_OFFSET
    pose = np.hstack([circle(tp) - TAG_OFFSET, np.tile([0.0, 0, 0, 1], (len(tp), 1))])
    p = tmp_path / "f.csv"
    _csv(p, truth["t"], truth["a"], truth["b"], truth["d"], tp, pose)
    f = load_flight(p, an)
    assert len(f.pairs) == len(truth["t"])
    np.testing.assert_allclose(f.pairs.d, truth["d"], atol=1e-6)
    np.testing.assert_allclose(f.truth.at(truth["t"]), truth["position"], atol=0.01)  # interpolated
    bad = tmp_path / "g.csv"
    bad.write_text("t_tdoa,idA,idB,tdoa_meas\n0.1,0,1,x\n")
    with pytest.raises(FlightError, match="line 2, column tdoa_meas: not a number"):
        load_flight(bad, an)
    (tmp_path / "h.csv").write_text("a,b\n1,2\n")
    with pytest.raises(FlightError, match="not a flight CSV"):
        load_flight(tmp_path / "h.csv", an)
