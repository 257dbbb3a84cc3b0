"""`toatrack track` on a synthetic flight log the test writes: what it leaves, what `toatrack
runs` lists, and one line with exit 2 for every kind of bad input."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
from eventlog_writer import write_flight

from toatrack.cli import main


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return write_flight(tmp_path_factory.mktemp("flight"), seed=2, duration=8.0, rate=120.0,
                        noise=0.05, glitch_every=60)


def test_track_writes_recording_figure_and_summary(flight, tmp_path, capsys):
    log, npz, _ = flight
    assert main(["track", str(log), "--anchors", str(npz), "--out", str(tmp_path),
                 "--run", "synthetic"]) == 0
    run = tmp_path / "synthetic"
    assert (run / "synthetic.rrd").stat().st_size > 10_000
    assert (run / "summary.png").stat().st_size > 10_000
    s = json.loads((run / "summary.json").read_text())
    f = s["flight"]
    assert f["rmse"] < 0.08 and not f["diverged"] and f["acquisition_s"] < 2.0
    assert f["rejected"]["glitch"] > 0
    assert s["epochs_estimated"] == s["epochs"] > 0
    capsys.readouterr()
    assert main(["runs", str(tmp_path)]) == 0
    listed = capsys.readouterr().out
    assert "synthetic" in listed and "completed" in listed and "pair-map" in listed


def test_recording_holds_the_layout(flight, tmp_path):
    from toatrack.recording import read_static_entities

    log, npz, _ = flight
    assert main(["track", str(log), "--anchors", str(npz), "--out", str(tmp_path),
                 "--run", "r", "--tracker", "ekf", "--no-png"]) == 0
    static = read_static_entities(tmp_path / "r" / "r.rrd")
    assert {"world/anchors", "world/truth/path", "world/estimate/path"} <= static


def _bad_logs(log, tmp_path):
    good = log.read_bytes()
    cut = good[:len(good) // 2]
    sealed = good[:-4][:-5]
    sealed += struct.pack("<I", zlib.crc32(sealed))
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x55
    out = {"truncated": (cut, "CRC mismatch"), "cut-record": (sealed, "truncated"),
           "magic": (b"\x42" + good[1:], "wrong magic 0x42"),
           "crc": (bytes(flipped), "CRC mismatch")}
    paths = {}
    for name, (data, words) in out.items():
        p = tmp_path / f"{name}.log"
        p.write_bytes(data)
        paths[name] = (p, words)
    return paths


def test_bad_logs_exit_2_with_one_line(flight, tmp_path, capsys):
    log, npz, _ = flight
    for _name, (p, words) in _bad_logs(log, tmp_path).items():
        assert main(["track", str(p), "--anchors", str(npz), "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and err.startswith("toatrack track: ") and "\n" not in err
    seven = tmp_path / "seven.npz"
    np.savez(seven, an_pos=np.load(npz)["an_pos"][:7])
    assert main(["track", str(log), "--anchors", str(seven), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown anchor id 7" in err and "\n" not in err
    assert main(["track", str(log), "--anchors", str(npz), "--set", "gate=-1",
                 "--out", str(tmp_path)]) == 2
    assert "gate" in capsys.readouterr().err


def test_replay_refuses_bad_settings_and_run_ids_before_starting_anything(flight, tmp_path,
                                                                        capsys):
    # said in one line with exit 2, before a session or a process exists: a bad setting
    # had killed the replay's fusion with a traceback mid-run and left the replay
    # waiting 120 s; a run id with a '.' had every pair dropped as bad-value
    log, npz, _ = flight
    nested = tmp_path / "nested.json"  # the benchmark's file, keyed by tracker
    nested.write_text(json.dumps({"map": {"gate": 3.0}}))
    for extra, words in ((["--settings", str(nested)], "unknown field"),
                         (["--set", "gate=-1"], "gate"),
                         (["--run", "traj1-x1.5"], "run id")):
        assert main(["replay", str(log), "--anchors", str(npz), "--out", str(tmp_path),
                     *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and err.startswith("toatrack replay: ") and "\n" not in err
    assert not list(tmp_path.glob("*/summary.json"))
