"""A full disk under a real secure launch (issue 15.4): `--out` on a 1 MiB tmpfs mounted in
a private mount namespace this test makes (`unshare -m`, or `unshare -rm` in a user
namespace where that is allowed); skipped where no mount is possible.

What must hold: one line naming the cause, exit status 1, no traceback; launch.json and
summary.json written (no empty .tmp left); the recording verifies; summary.json's epoch
counts true (what it says is on disk is on disk, the rest named missing: storage-error);
`toatrack summarize` agrees."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from toatrack.recording import read_entities, rerun_executable, verify

from .conftest import free_port

pytestmark = pytest.mark.integration

EPOCHS = 80
SIZE = "1m"


def _unshare() -> list[str] | None:
    """The unshare command that can mount a tmpfs here, or None."""
    exe = shutil.which("unshare")
    if exe is None:
        return None
    for cmd in ([exe, "-m", "--propagation", "private"],
                [exe, "-rm", "--propagation", "private"]):
        probe = subprocess.run([*cmd, "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt "
                                "&& touch /mnt/x"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return cmd
    return None


UNSHARE = _unshare()


@pytest.mark.skipif(UNSHARE is None, reason="cannot mount a tmpfs in a private mount "
                                             "namespace here (needs root or user namespaces)")
def test_a_full_disk_ends_the_run_in_one_line_and_every_file_is_true(tmp_path):
    mnt, copy = tmp_path / "mnt", tmp_path / "copy"
    mnt.mkdir()
    run = "full"
    launch = [sys.executable, "-m", "toatrack.cli", "launch", "--out", str(mnt / "runs"),
              "--run-id", run, "--port", str(free_port()), "--epochs", str(EPOCHS),
              "--quiet", "--anchors-per-process", "15"]
    rrd = mnt / "runs" / run / f"{run}.rrd"
    # inside the namespace: the launch on the small file system, then the evidence copied
    # out (the tmpfs goes with the namespace), and the recording verified in place
    script = (f"mount -t tmpfs -o size={SIZE} tmpfs {mnt} && "
              f"{' '.join(launch)} 2>{tmp_path}/err >{tmp_path}/out; echo $? >{tmp_path}/rc; "
              f"df -k {mnt} >{tmp_path}/df; "
              f"{rerun_executable()} rrd verify {rrd} >{tmp_path}/verify 2>&1; "
              f"echo $? >>{tmp_path}/verify; cp -a {mnt / 'runs' / run} {copy}")
    proc = subprocess.run([*UNSHARE, "sh", "-c", script], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    err = (tmp_path / "err").read_text()
    rc = int((tmp_path / "rc").read_text())
    assert "Traceback" not in err, err
    # a recorder busy with its storage fault may miss a health query on a loaded host: the
    # runner's liveness warning about it is not an error line (seen in 2 of 4 CI runs)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(
        "WARNING: recorder has not answered its health query")]
    cause = [ln for ln in lines if "No space left on device" in ln]
    assert rc == 1, (rc, err)
    assert len(cause) == 1 and len(lines) <= 2, lines  # one line (+ launch.log's, if cut)
    assert "ENOSPC" in cause[0] and "the recorder stopped" in cause[0], cause
    assert (tmp_path / "verify").read_text().strip().endswith("0"), (
        (tmp_path / "verify").read_text())

    assert not list(copy.glob("*.tmp")), list(copy.iterdir())
    record = json.loads((copy / "launch.json").read_text())
    assert record["status"] == "incomplete" and "ENOSPC" in record["reason"], record
    assert any(i["kind"] == "storage-error" for i in record["incidents"]), record
    s = json.loads((copy / "summary.json").read_text())
    rec = s["recording"]
    assert rec["stop"] == "storage-error" and rec["storage_error"]["error"] == "ENOSPC", rec
    assert s["epochs"] == EPOCHS and rec["epochs_expected"] == EPOCHS
    assert not rec["complete"] and "storage-error" in rec["missing"], rec
    # true counts: the estimates it says are on disk are on disk, and nothing more
    verify(copy)
    on_disk = read_entities(copy).get("world/target/estimate", set())
    assert s["epochs_estimated"] == len(on_disk) > 5, (s["epochs_estimated"], len(on_disk))
    assert s["epochs_truth"] + rec["epochs_missing"] >= EPOCHS
    first_missing = int(rec["missing"]["storage-error"].split("-")[0].split(",")[0])
    assert max(on_disk) < first_missing <= rec["storage_error"]["epoch"] + 1
    # and the file alone says the same
    out = subprocess.run([sys.executable, "-m", "toatrack.cli", "summarize", str(copy),
                          "--no-write"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and "storage-error" in out.stdout, out.stdout + out.stderr
    assert Path(copy / "summary.json").exists()
