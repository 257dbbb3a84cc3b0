"""`toatrack replay` through two real Zenoh processes on loopback equals `toatrack track`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from eventlog_writer import write_flight  # noqa: E402

from toatrack.cli import main  # noqa: E402

pytestmark = pytest.mark.integration


def test_replay_equals_offline(tmp_path):
    log, npz, _ = write_flight(tmp_path / "f", seed=6, duration=8.0, rate=200.0, noise=0.05,
                               glitch_every=70)
    assert main(["track", str(log), "--anchors", str(npz), "--out", str(tmp_path / "runs"),
                 "--run", "offline", "--no-png"]) == 0
    assert main(["replay", str(log), "--anchors", str(npz), "--speed", "4",
                 "--out", str(tmp_path / "runs"), "--run", "replayed"]) == 0
    off = json.loads((tmp_path / "runs" / "offline" / "summary.json").read_text())["flight"]
    rep = json.loads((tmp_path / "runs" / "replayed" / "summary.json").read_text())
    assert (tmp_path / "runs" / "replayed" / "replayed.rrd").stat().st_size > 10_000
    assert (tmp_path / "runs" / "replayed" / "summary.png").exists()
    f = rep["flight"]
    assert f["rmse"] == pytest.approx(off["rmse"], abs=1e-9)
    assert f["rejected"] == off["rejected"]
    assert rep["replay"]["pairs"] > 0.6 * f["pairs"]  # the pairs from takeoff on
    assert rep["replay"]["estimate_p50_ms"] is not None
