"""The recorder in a real run: stalled (SIGSTOP) and killed then restarted mid-run, and
stopped mid-run; what summary.json and summary.png say afterwards."""

from __future__ import annotations

import json
import os
import signal
import struct
import time

import pytest

from toatrack.plots import RUN_FIGURE_DPI, RUN_FIGURE_SIZE
from toatrack.recording import read_entities, segments, verify
from toatrack.services.recorder.rebuild import summarize_recording

from .conftest import log_of

pytestmark = pytest.mark.integration

EPOCHS = 150
PNG_SIZE = (int(RUN_FIGURE_SIZE[0] * RUN_FIGURE_DPI), int(RUN_FIGURE_SIZE[1] * RUN_FIGURE_DPI))


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def wait_epoch(r, epoch: int, timeout: float = 90.0) -> int:
    end = time.time() + timeout
    while time.time() < end and max(r.estimates, default=-1) < epoch:
        time.sleep(0.05)
    assert max(r.estimates, default=-1) >= epoch, log_of(r)
    return max(r.estimates)


def _comparable(s: dict) -> dict:
    s = json.loads(json.dumps(s, default=float))
    s["recording"] = {k: v for k, v in s["recording"].items()
                      if k not in ("rebuilt", "repaired")}
    return s


def test_recorder_stalled_then_killed_and_restarted(make_runner):
    # 3x (1/3 s an epoch): a restarted recorder (imports, reading the first segment) is
    # back well before the end, even on a loaded 2-core machine
    r = make_runner(scenario="example1", run_id="rec-faults", speed=3.0, epochs=EPOCHS,
                    estimator="wmma", anchor_args=["--jitter", "none"])
    assert r.start(), log_of(r)
    wait_epoch(r, 6)
    # the recorder goes ready before it opens the recording: a stall is its main loop's
    end = time.time() + 60
    while time.time() < end and not (r._query("recorder") or {}).get("looping"):
        time.sleep(0.1)
    assert (r._query("recorder") or {}).get("looping"), log_of(r)
    rec = r.children["recorder"].proc
    os.killpg(rec.pid, signal.SIGSTOP)  # longer than the 3 s lease
    time.sleep(5.0)
    os.killpg(rec.pid, signal.SIGCONT)
    stalled_after = wait_epoch(r, max(r.estimates) + 6)
    time.sleep(1.0)
    os.killpg(rec.pid, signal.SIGKILL)
    rec.wait()
    killed_at = max(r.estimates)
    r.restart("recorder")
    assert r.wait_ready(["recorder"], 30), log_of(r)
    back_at = max(r.estimates)
    assert max(r.estimates) < EPOCHS - 10, "the restart took the rest of the run"
    assert r.wait_done(), log_of(r)
    r.shutdown()

    run_dir = r.run_dir
    assert [p.name for p in segments(run_dir)] == ["rec-faults.rrd", "rec-faults.1.rrd"]
    verify(run_dir)
    s = json.loads((run_dir / "summary.json").read_text())
    rec_block = s["recording"]
    assert rec_block["restarts"] == 1 and rec_block["stop"] == "end-of-run"
    assert [st["seconds"] >= 4.5 for st in rec_block["stalls"]] == [True], rec_block
    assert rec_block["stalls"][0]["after_epoch"] < stalled_after
    # the restarted recorder took the epochs it was down for from the publishers' caches
    # (zenoh.ext history), and recorded once what the first segment already held; what it
    # could not recover is named, with the reason: nothing silently lost
    assert rec_block["recovered"] > 0 and rec_block["duplicates"] > 0, rec_block
    assert set(rec_block["missing"]) <= {"recorder-down", "recorder-stalled",
                                         "recorder-killed"}, rec_block
    assert "recorder-down" not in rec_block["missing"], rec_block
    if rec_block["epochs_missing"]:
        assert rec_block["reason"].startswith(
            f"{rec_block['epochs_missing']} of {EPOCHS} epochs"), rec_block
    else:
        assert rec_block["complete"], rec_block
    without = rec_block["without_estimate"]
    n_without = sum(int(b) - int(a) + 1 for a, _, b in (
        (x.partition("-")[0], 0, x.partition("-")[2] or x.partition("-")[0])
        for x in without.split(",") if x))
    assert s["epochs_estimated"] + rec_block["epochs_missing"] + n_without >= EPOCHS
    # every epoch of the ones it was down for is on disk (recovered, in the second segment)
    on_disk = read_entities(run_dir).get("world/target/estimate", set())
    assert set(range(killed_at, back_at + 1)) <= on_disk, sorted(
        set(range(killed_at, back_at + 1)) - on_disk)
    assert png_size(run_dir / "summary.png") == PNG_SIZE
    rebuilt, _, _ = summarize_recording(run_dir)
    assert _comparable(rebuilt) == _comparable(s)


def test_recorder_stopped_mid_run_leaves_summary_and_png(make_runner):
    r = make_runner(scenario="example1", run_id="rec-term", speed=5.0, epochs=200,
                    estimator="wmma")
    assert r.start(), log_of(r)
    wait_epoch(r, 8)
    r.shutdown()  # SIGTERM to every service, the recorder after the producers
    run_dir = r.run_dir
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["recording"]["stop"] == "stopped" and 8 <= s["epochs_estimated"] < 200
    assert s["recording"]["complete"], s["recording"]  # what was emitted is all on disk
    assert png_size(run_dir / "summary.png") == PNG_SIZE
    verify(run_dir)
