"""ops' reliability cases (issue 15), run through benchmarks/reliability.py:

    python benchmarks/reliability.py recorder-caches  # SIGKILL the recorder at epoch 15,
                                                #   150 epochs, secure: with the publishers'
                                                #   caches (zenoh.ext) and without
                                                #   (TOATRACK_ADVANCED=0)
    python benchmarks/reliability.py full-disk  # --out on a 1 MiB tmpfs (private mount
                                                #   namespace): one line, exit 1, no
                                                #   traceback, files valid, counts true
    python benchmarks/reliability.py insider-flood  # 5,000 valid Toa/s on anchor-3's own
                                                #   key with its certificate: capture kept
    python benchmarks/reliability.py observer   # an observer certificate issued after the
                                                #   launch: every estimate, no put through
    python benchmarks/reliability.py insider    # anchor 3 (its own certificate) adds +2 m,
                                                #   +5 m to its range every epoch, against
                                                #   the same run clean: flagged, RMSE kept
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh
from util_reliability import (
    back_after,
    epochs_on_disk,
    finish,
    free_port,
    kill_at,
    make,
    statuses,
)

from toatrack import messages, transport
from toatrack.recording import read_entities

CASES = ("recorder-caches", "full-disk", "insider-flood", "observer", "insider")


def case_recorder_caches(out: Path, advanced: bool = True) -> dict:
    """SIGKILL the recorder at epoch 15 (the runner restarts it); with the publishers'
    caches (zenoh.ext history, the default) or without (TOATRACK_ADVANCED=0: the epochs
    it was down for are lost). 150 epochs: a restart on a loaded host takes 10-20 s."""
    os.environ["TOATRACK_ADVANCED"] = "1" if advanced else "0"
    try:
        r = make(out, "recorder", epochs=150, secure=True)
        assert r.start(), r.failure
        box: dict = {}
        kill_at(r, "recorder", 15, box)
        res = finish(r)
    finally:
        os.environ.pop("TOATRACK_ADVANCED", None)
    on_disk = epochs_on_disk(r)
    missing = len(set(r.estimates) - on_disk)
    summary = r.summary()
    rec = (summary or {}).get("recording", {})
    return {"caches": "zenoh.ext" if advanced else "off",
            "epochs missing from disk": missing, "summary present": int(summary is not None),
            "summary epochs": (summary or {}).get("epochs_estimated"),
            "named missing": rec.get("epochs_missing"), "recovered samples": rec.get("recovered"),
            "down (s)": back_after(r, "recorder"),
            "verdict": r.check_recording(summary) or "complete",
            "completed": int(res["completed"]), "goal": missing == 0 and summary is not None}


def case_full_disk(out: Path, size: str = "1m", epochs: int = 80) -> dict:
    """`toatrack launch --out` on a tmpfs of `size` in a private mount namespace (unshare;
    root or user namespaces): the recorder meets a full disk mid-run."""
    import json
    import shutil

    unshare = shutil.which("unshare")
    assert unshare, "no unshare: the case needs a private mount namespace"
    mnt, copy = out / f"mnt-{time.time_ns()}", out / f"copy-{time.time_ns()}"
    mnt.mkdir()
    launch = [sys.executable, "-m", "toatrack.cli", "launch", "--out", str(mnt / "runs"),
              "--run-id", "full", "--port", str(free_port()), "--epochs", str(epochs),
              "--quiet", "--anchors-per-process", "15"]
    err = out / f"err-{time.time_ns()}"
    script = (f"mount -t tmpfs -o size={size} tmpfs {mnt} && {' '.join(launch)} 2>{err} "
              f">/dev/null; echo $? >{err}.rc; cp -a {mnt}/runs/full {copy}")
    t0 = time.time()
    proc = subprocess.run([unshare, "-m", "--propagation", "private", "sh", "-c", script],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    text = err.read_text()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    summary = json.loads((copy / "summary.json").read_text()) \
        if (copy / "summary.json").exists() else {}
    record = json.loads((copy / "launch.json").read_text()) \
        if (copy / "launch.json").exists() else {}
    rec = summary.get("recording", {})
    on_disk = read_entities(copy).get("world/target/estimate", set())
    true_counts = summary.get("epochs_estimated") == len(on_disk) and \
        rec.get("epochs_expected") == epochs
    files_ok = not list(copy.glob("*.tmp")) and bool(summary) and bool(record)
    rc = int(Path(f"{err}.rc").read_text())
    return {"exit status": rc, "stderr lines": len(lines),
            "tracebacks": text.count("Traceback"),
            "stopped at epoch": (rec.get("storage_error") or {}).get("epoch"),
            "epochs on disk": len(on_disk), "named missing": rec.get("epochs_missing"),
            "summary/launch.json": f"{int(bool(summary))}/{int(bool(record))}",
            "wall (s)": time.time() - t0,
            "goal": rc != 0 and len(lines) <= 2 and "Traceback" not in text and files_ok
            and true_counts}


def case_insider_flood(out: Path, rate_hz: float = 5000.0, seconds: float = 10.0) -> dict:
    """An anchor with a legitimate certificate floods its own key with well-formed Toas
    of the current epoch (secure run); the capture epoch against the run's goal."""
    r = make(out, "insider", epochs=100, secure=True)
    assert r.start(), r.failure
    sent = [0]

    def flood():
        from toatrack import security
        while r.current_epoch() < 10:
            time.sleep(0.02)
        conf = transport.zenoh_config("client", [r.router],
                                      secure=security.Identity(r.secure_dir, "anchor-3"))
        with zenoh.open(conf) as s:
            key = r.keys.toa("anchor/3", "target/0")
            pub = s.declare_publisher(key, encoding=messages.ENCODINGS[messages.TOA])
            end = time.time() + seconds
            period = 1.0 / rate_hz
            nxt = time.time()
            while time.time() < end:
                j = r.current_epoch()
                pub.put(messages.encode(messages.Toa(r.run_id, j, "anchor/3", "target/0",
                                                     float(j), [0.0, 0.0], time.time())))
                sent[0] += 1
                nxt += period
                if nxt > time.time():
                    time.sleep(nxt - time.time())

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    res = finish(r)
    t.join(timeout=5)
    s = r.summary() or {}
    rec = s.get("recording", {})
    limited = sum((rec.get("rate_limited") or {}).values())
    st = statuses(r)
    return {"sent": sent[0], "rate-limited at the recorder": limited,
            "capture epoch": s.get("capture_epoch"), "target RMSE (m)": s.get("target_rmse_m"),
            "ok epochs": st.count("ok"), "completed": int(res["completed"]),
            "goal": s.get("capture_epoch") is not None and limited > 0.9 * sent[0]}


def case_observer(out: Path) -> dict:
    """A secure run; `toatrack cert observer` after the launch started; the observer
    subscribes (estimates with history, commands), queries health, and puts a forged
    estimate, command, TOA and truth: a witness with the recorder's certificate counts
    what got through."""
    from toatrack import security
    from toatrack.services.state import history_subscriber

    r = make(out, "observer", epochs=60, secure=True)
    assert r.start(), r.failure
    assert security.cert_main(["observer", str(r.run_dir), "--name", "bench"]) == 0
    ident = security.Identity(r.run_dir / "observers" / "bench", "observer-0")
    got: set[int] = set()
    forged: list[str] = []
    mark = 555.5

    def on_est(sample):
        d = msgpack.unpackb(sample.payload.to_bytes())
        if d.get("sent") != mark:
            got.add(int(d["epoch"]))

    def on_any(sample):
        try:
            if msgpack.unpackb(sample.payload.to_bytes()).get("sent") == mark:
                forged.append(str(sample.key_expr))
        except Exception:
            pass

    obs = zenoh.open(transport.zenoh_config("client", [r.router], secure=ident))
    wit = zenoh.open(transport.zenoh_config(
        "client", [r.router], secure=security.Identity(r.secure_dir, "recorder-0")))
    puts = 0
    try:
        subs = [history_subscriber(obs, r.keys.estimate_all(), on_est),
                wit.declare_subscriber(r.keys.all(), on_any)]
        time.sleep(1.0)
        k = r.keys
        for _ in range(20):
            j = r.current_epoch() + 1
            for key, msg in ((k.estimate(), messages.EstimateMsg(
                    r.run_id, j, "target/0", [9.0, 9.0], [0.0, 0.0], {"mobile/0": [0.0, 0.0]},
                    "map", 1, 31, [], "ok", 0.0, 0.0, mark)),
                    (k.toa("anchor/3", "target/0"), messages.Toa(
                        r.run_id, j, "anchor/3", "target/0", 3.0, [1.0, 2.0], mark)),
                    (k.cmd("mobile/0"), messages.CommandMsg(
                        r.run_id, j, "mobile/0", [1.0, 1.0], 1.4, 0.78, "capture", 3.0, mark))):
                obs.put(key, messages.encode(msg))
                puts += 1
            time.sleep(0.1)
        res = finish(r)
        time.sleep(1.0)
        for sub in subs:
            sub.undeclare()
    finally:
        obs.close()
        wit.close()
    return {"estimates received": f"{len(got & set(range(r.epochs)))}/{r.epochs}",
            "puts tried": puts, "puts delivered": len(forged),
            "completed": int(res["completed"]),
            "goal": got >= set(range(r.epochs)) and not forged}


def _insider_run(out: Path, metres: float) -> tuple[dict, dict[int, dict]]:
    r = make(out, f"insider{metres:g}", secure=True,
             anchor_args=("--offset", f"3={metres}") if metres else ())
    assert r.start(), r.failure
    finish(r)
    rejected = {j: dict(e.rejected) for j, e in r.estimates.items()
                if isinstance(e.rejected, dict) and e.rejected}
    return r.summary() or {}, rejected


def case_insider(out: Path, offsets: tuple[float, ...] = (2.0, 5.0)) -> dict:
    """Anchor 3 measures every range `offset` m long (a legitimate insider, or a bad
    antenna delay: `toatrack anchor --offset`), default tracker, secure; against the same
    seed clean. Flagged: the first epoch whose estimate leaves a link out; RMSE ratio."""
    clean, clean_rej = _insider_run(out, 0.0)
    row: dict = {"clean RMSE (m)": clean.get("target_rmse_m"),
                 "clean epochs with a link out": len(clean_rej)}
    ok = True
    for m in offsets:
        s, rej = _insider_run(out, m)
        first = min(rej, default=-1)
        ratio = s.get("target_rmse_m", float("nan")) / clean.get("target_rmse_m", float("nan"))
        row[f"+{m:g} m: flagged at epoch"] = first
        row[f"+{m:g} m: epochs with a link out"] = len(rej)
        row[f"+{m:g} m: RMSE / clean"] = ratio
        row[f"+{m:g} m: capture"] = s.get("capture_epoch")
        if m == 2.0:  # the goal is +2 m's; +5 m is shown beside it
            ok = 0 <= first <= 20 and ratio <= 1.2
    row["clean capture"] = clean.get("capture_epoch")
    row["goal"] = ok
    return row
