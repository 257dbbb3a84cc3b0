"""The recorder's storage faults, rate limits and run length, without Zenoh: a write error
ends the recording complete up to its epoch with summary.json saying what is missing and
why (no empty summary.json.tmp), per-key rate limits count what they drop, and the run's
length comes from the target. Real .rrd files; the full disk itself is
tests/integration/test_full_disk.py."""

from __future__ import annotations

import errno
import json
import logging
from pathlib import Path

import pytest

from toatrack import messages
from toatrack.model import TARGET_ID
from toatrack.recording import verify
from toatrack.scenario import load_scenario
from toatrack.services.recorder import RecorderCore
from toatrack.services.recorder.limits import KeyRates
from toatrack.services.recorder.rebuild import summarize_recording
from toatrack.services.recorder.storage import RESERVE_NAME, StorageError, StorageGuard

RUN = "storage-test"
EPOCHS = 30


@pytest.fixture(scope="module")
def sc():
    return load_scenario("example1")


def _core(sc, run_dir: Path, **kw) -> RecorderCore:
    return RecorderCore(RUN, run_dir, dimension=2, mobiles=sc.mobile_ids,
                        capture_radius=sc.navigation.capture_radius, epochs=EPOCHS,
                        anchors=sc.anchor_positions(),
                        counters=messages.DropCounter(logger=logging.getLogger("test")),
                        scenario=sc.name, **kw)


def _epoch(j: int) -> list[messages.Message]:
    sent = 1.7e9 + 0.2 * j
    p = [0.5 * j, 1.0]
    return [messages.Emission(RUN, j, TARGET_ID, 0.2 * j, p, [0.5, 0.0], sent),
            messages.Emission(RUN, j, "mobile/0", 0.2 * j, [j, 0.0], [1.0, 0.0], sent),
            messages.EstimateMsg(RUN, j, TARGET_ID, p, [0.5, 0.0], {"mobile/0": [j, 0.0]},
                                 "wmma", 1, 31, [], "ok", 0.001, 0.01, sent)]


def _feed(core: RecorderCore, epochs) -> None:
    for j in epochs:
        for m in _epoch(j):
            core.handle(m)
            core.counters.ok(m.kind)


def test_a_storage_fault_leaves_a_complete_file_and_a_true_summary(sc, tmp_path):
    run_dir = tmp_path / RUN
    core = _core(sc, run_dir, reserve=64 * 1024)
    assert (run_dir / RESERVE_NAME).stat().st_size == 64 * 1024  # set aside at open
    core.start(-1)
    _feed(core, range(12))
    core.storage.low_water = 1 << 62  # "the disk is full" from now on
    with pytest.raises(StorageError) as exc:
        core.loop_tick()
    assert exc.value.name == "ENOSPC" and "No space left on device" in exc.value.line()
    s = core.finish(fault=exc.value)
    assert not (run_dir / RESERVE_NAME).exists()  # given back for the last writes
    verify(run_dir)  # complete: the footer was written
    assert not (run_dir / "summary.json.tmp").exists()
    assert not (run_dir / "summary.png").exists()  # no picture on a full disk
    assert json.loads((run_dir / "summary.json").read_text()) == json.loads(
        json.dumps(s, default=float))
    rec = s["recording"]
    # the run was 30 epochs: the 18 after the fault are missing, and named
    assert s["epochs"] == EPOCHS and s["epochs_estimated"] == 12
    assert rec["missing"] == {"storage-error": "12-29"} and not rec["complete"]
    assert rec["stop"] == "storage-error" and rec["storage_error"]["error"] == "ENOSPC"
    assert rec["storage_error"]["epoch"] == 12
    assert rec["reason"].startswith("18 of 30 epochs missing")
    # the file alone says the same (toatrack summarize)
    rebuilt, _, _ = summarize_recording(run_dir)
    assert rebuilt["recording"]["missing"] == rec["missing"]
    assert rebuilt["epochs_estimated"] == 12


def test_a_summary_that_cannot_be_written_leaves_no_tmp_and_is_named(sc, tmp_path,
                                                                     monkeypatch):
    run_dir = tmp_path / RUN
    core = _core(sc, run_dir, reserve=0)
    core.start(-1)
    _feed(core, range(5))
    real = Path.write_text

    def full(self, *a, **kw):
        if self.name == "summary.json.tmp":
            real(self, "")  # the empty file a full disk leaves
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, *a, **kw)

    monkeypatch.setattr(Path, "write_text", full)
    core.finish(png=False)
    assert not (run_dir / "summary.json.tmp").exists()
    assert not (run_dir / "summary.json").exists()
    assert core.unwritten == ["summary.json (ENOSPC)"]
    assert core.write_error is not None and core.write_error.name == "ENOSPC"
    verify(run_dir)  # the recording itself is complete


def test_the_guard_reads_the_free_space_and_sizes_the_footer(tmp_path):
    g = StorageGuard(tmp_path, reserve=4096, low_water=0)
    g.start()
    free = g.free_bytes()
    assert free is not None and free > 0
    assert g.check(now=0.0) is None
    g.low_water = free - 1000  # what the footer of 100 chunks needs is more than is left
    assert g.check(chunks=100, now=1.0) is not None
    assert g.fault is not None and g.check(now=2.0) is g.fault  # it stays
    g.release()
    assert not (tmp_path / RESERVE_NAME).exists()


def test_a_recording_that_stops_growing_is_probed(tmp_path, monkeypatch):
    f = tmp_path / "x.rrd"
    f.write_bytes(b"x" * 10)
    g = StorageGuard(tmp_path, reserve=0, low_water=0, stall_s=5.0)
    assert g.check(f, rows_sent=1, now=0.0) is None
    assert g.check(f, rows_sent=50, now=3.0) is None  # rows sent, not written yet
    assert g.check(f, rows_sent=90, now=6.0) is None  # the probe writes fine: no fault
    monkeypatch.setattr(g, "probe", lambda detail="": StorageError(errno.EROFS, f, detail))
    assert g.check(f, rows_sent=120, now=9.0) is None
    err = g.check(f, rows_sent=150, now=12.0)
    assert err is not None and err.name == "EROFS" and "stopped growing" in err.line()


def test_rate_limits_let_the_run_through_and_count_a_flood():
    rates = KeyRates(rate_hz=10.0, burst=5)
    key = "toatrack/x/toa/anchor/3/target/0"
    assert all(rates.allow(key, now=0.0) for _ in range(5))
    assert not rates.allow(key, now=0.0)  # the burst is spent
    assert rates.allow("toatrack/x/toa/anchor/4/target/0", now=0.0)  # per key
    assert rates.allow(key, now=0.1)  # 10 a second come back
    flood = sum(rates.allow(key, now=0.1 + i * 1e-4) for i in range(5000))  # 5,000 in 0.5 s
    assert flood <= 6
    assert rates.snapshot() == {key: 1 + 5000 - flood}
    normal = KeyRates.per_epoch(0.2)  # 5 epochs a second, one message per key and epoch
    assert normal is not None
    assert all(normal.allow(key, now=0.2 * j) for j in range(500))
    assert KeyRates.per_epoch(0.2, per_epoch=0) is None


def test_rate_limited_keys_are_in_the_summary(sc, tmp_path):
    core = _core(sc, tmp_path / RUN, reserve=0)
    core.rates = KeyRates(rate_hz=1.0, burst=1)
    core.start(-1)
    for _ in range(4):
        core.rates.allow("toatrack/x/toa/anchor/3/target/0", now=0.0)
    s = core.finish(png=False)
    assert s["recording"]["rate_limited"] == {"toatrack/x/toa/anchor/3/target/0": 3}


def test_the_run_length_comes_from_the_target(sc, tmp_path):
    """A recorder started by hand summarised a 100-epoch run as 40 missing of the
    scenario's 60 (issue 15): the target's health says how long the run is."""
    core = _core(sc, tmp_path / RUN, reserve=0)
    core.start(-1)
    _feed(core, range(40))
    core.note_health({"target/0": {"epoch": 39, "epochs": 40, "state": "done"}})
    s = core.finish(png=False)
    assert s["epochs"] == 40 and s["recording"]["complete"], s["recording"]
    rebuilt, _, _ = summarize_recording(tmp_path / RUN)
    assert rebuilt["epochs"] == 40 and rebuilt["recording"]["complete"]
