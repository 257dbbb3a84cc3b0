"""Reliability of the distributed system (issue 7's table), each case with its own command.

Every case runs Example 1 through a real `launch.Runner` (real processes, real Zenoh on
loopback), injects one fault, lets the runner do what it does (its supervision restarts a
dead child per the node table's restart policy), and measures against the goal:

    python benchmarks/reliability.py anchor     # SIGKILL anchor-3: <= 1 degraded epoch
    python benchmarks/reliability.py fusion     # SIGKILL fusion: <= 3 epochs without an
                                                #   estimate, no "ok" estimate > 3 sigma off
    python benchmarks/reliability.py mobile     # SIGKILL mobile-0: no position jump
    python benchmarks/reliability.py recorder   # SIGKILL recorder: 0 epochs missing from
                                                #   disk, summary present
    python benchmarks/reliability.py router     # SIGKILL router: estimates continue
    python benchmarks/reliability.py flood      # 10,000 malformed messages on every key:
                                                #   0 crashes, counts exact
    python benchmarks/reliability.py startup    # launch -> first estimate, parallel start
                                                #   against the former staged start
    python benchmarks/reliability.py full-disk  # --out on a 1 MiB tmpfs (private mount
                                                #   namespace): one line, exit 1, no
                                                #   traceback, files valid, counts true
    python benchmarks/reliability.py insider-flood  # 5,000 valid Toa/s on anchor-3's own
                                                #   key with its certificate: capture kept
    python benchmarks/reliability.py observer   # an observer certificate issued after the
                                                #   launch: every estimate, no put through
    (the recorder case runs twice: with the publishers' caches, zenoh.ext, and with
     TOATRACK_ADVANCED=0, the hand-written store only)
    python benchmarks/reliability.py all --repeats 2

It measures whatever the checked-out code does (the services' restart behaviour, the
recorder's segments, ... are other branches' work): a case that misses its goal says so
in the table instead of failing. Prints a markdown table: median (min-max) over repeats.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import zenoh

from toatrack import messages, transport
from toatrack.launch import Runner
from toatrack.model import TARGET_ID
from toatrack.recording import read_entities

CASES = ("anchor", "fusion", "mobile", "recorder", "router", "flood", "startup", "full-disk",
         "insider-flood", "observer")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make(out: Path, name: str, *, epochs: int = 60, speed: float = 5.0, secure=False,
         **kw) -> Runner:
    return Runner("example1", run_id=f"rel-{name}-{int(time.time() * 1000) % 10**8}",
                  out=out, port=free_port(), speed=speed, epochs=epochs, estimator=None,
                  log=None, anchor_args=["--jitter", "none"], secure=secure, **kw)


def kill_at(r: Runner, name: str, epoch: int, box: dict) -> threading.Thread:
    """A thread that SIGKILLs child `name` once the run reaches `epoch` (the runner's
    main loop, in wait_done, notices and restarts it: this thread only kills)."""

    def go():
        end = time.time() + 120
        while time.time() < end and r.current_epoch() < epoch:
            time.sleep(0.01)
        proc = r.children[name].proc
        box["epoch"] = r.current_epoch()
        box["t"] = time.time()
        os.killpg(proc.pid, signal.SIGKILL)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def finish(r: Runner) -> dict:
    try:
        done = r.wait_done()
    finally:
        r.shutdown()
    return {"completed": done, "failure": r.failure, "incidents": r.incidents}


def back_after(r: Runner, name: str) -> float:
    for inc in r.incidents:
        if inc.get("process") == name and "back_after_s" in inc:
            return inc["back_after_s"]
    return math.nan


def back_epoch(r: Runner, name: str) -> int:
    """The epoch the run was at when the restarted process's tokens were back up."""
    for inc in r.incidents:
        if inc.get("process") == name and "back_at_epoch" in inc:
            return inc["back_at_epoch"]
    return r.epochs


def statuses(r: Runner) -> list[str]:
    return [r.estimates[j].status if j in r.estimates else "missing" for j in range(r.epochs)]


# --------------------------------------------------------------------------- cases


def case_anchor(out: Path) -> dict:
    r = make(out, "anchor")
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "anchor-3", 15, box)
    res = finish(r)
    back = back_epoch(r, "anchor-3")
    k = box.get("epoch", 0)
    missed = [j for j, e in r.estimates.items() if "anchor/3" in e.missing]
    while_down = sum(1 for j in missed if k <= j <= back)
    after = sum(1 for j in missed if j > back)
    return {"degraded while down": while_down, "degraded after it is back": after,
            "down (s)": back_after(r, "anchor-3"),
            "restarted": int(bool(r.children["anchor-3"].restarts)),
            "completed": int(res["completed"]), "goal": while_down + after <= 1}


def _errors(r: Runner, emitter: str) -> dict[int, float]:
    truth = r.truth.get(emitter, {})
    out = {}
    for j, e in r.estimates.items():
        p = e.position if emitter == TARGET_ID else e.mobiles.get(emitter)
        if p is not None and j in truth and e.status == "ok":
            out[j] = math.dist(p, truth[j])
    return out


def case_fusion(out: Path) -> dict:
    r = make(out, "fusion")
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "fusion", 20, box)
    res = finish(r)
    k = box.get("epoch", 20)
    st = statuses(r)
    gap = sum(1 for j in range(k, r.epochs) if st[j] == "missing")
    worst, n_off = 0.0, 0
    for emitter in [TARGET_ID, *r.sc.mobile_ids]:
        err = _errors(r, emitter)
        before = [v for j, v in err.items() if j < k]
        sigma = math.sqrt(statistics.fmean(v * v for v in before)) if before else math.nan
        after = [v for j, v in err.items() if j >= k]
        off = [v for v in after if v > 3 * sigma]
        n_off += len(off)
        worst = max(worst, max(after, default=0.0) / sigma if sigma == sigma else 0.0)
    return {"epochs without estimate": gap, "ok > 3 sigma": n_off,
            "worst ok error / sigma": worst, "down (s)": back_after(r, "fusion"),
            "completed": int(res["completed"]), "goal": gap <= 3 and n_off == 0}


def case_mobile(out: Path) -> dict:
    r = make(out, "mobile")
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "mobile-0", 15, box)
    res = finish(r)
    truth = r.truth.get("mobile/0", {})
    bound = r.sc.mobiles[0].max_speed * r.sc.epoch_interval
    epochs = sorted(truth)
    # a dead mobile does not move (its state is in its process), so a correct resume is
    # at most one epoch of motion from where it stopped, however long the gap
    jump = 0.0
    for a, b in zip(epochs, epochs[1:], strict=False):
        jump = max(jump, math.dist(truth[a], truth[b]) - bound)
    k = box.get("epoch", 15)
    if not [j for j in epochs if j > k]:
        jump = math.nan  # it never published again: nothing to compare
    off = [v for j, v in _errors(r, "mobile/0").items() if j > k]
    return {"position jump (m)": max(jump, 0.0) if jump == jump else jump,
            "max ok mobile error after (m)": max(off, default=math.nan),
            "down (s)": back_after(r, "mobile-0"), "completed": int(res["completed"]),
            "goal": jump <= 1e-6}


def case_recorder(out: Path, advanced: bool = True) -> dict:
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
    if r.summary() is None:
        r.recover_recording()
    on_disk: set[int] = set()
    for rrd in r.run_dir.glob("*.rrd"):
        try:
            on_disk |= read_entities(rrd).get("world/target/estimate", set())
        except Exception:
            pass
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


def case_router(out: Path, secure: bool = False) -> dict:
    r = make(out, "router-sec" if secure else "router", secure=secure)
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "router", 15, box)
    res = finish(r)
    st = statuses(r)
    k = box.get("epoch", 15)
    tail = st[k:]
    return {"mode": "secure-client" if secure else "insecure",
            "predicted": tail.count("predicted"), "missing": tail.count("missing"),
            "estimates after": sum(s != "missing" for s in tail),
            "down (s)": back_after(r, "router"), "completed": int(res["completed"]),
            "goal": tail[-5:].count("missing") == 0}


def _garbage(run: str) -> dict[str, tuple[str, list[bytes]]]:
    """Per kind: a key and malformed payloads (each fails validation for its own reason)."""
    keys = messages.Keys(run)
    good = {
        "toa": (keys.toa("anchor/1", "target/0"),
                messages.Toa(run, 5, "anchor/1", "target/0", 3.0, [1.0, 2.0], 1.0)),
        "cmd": (keys.cmd("mobile/0"), messages.CommandMsg(run, 5, "mobile/0", [0.1, 0.1],
                                                          0.14, 0.78, "capture", 3.0, 1.0)),
        "truth": (keys.truth("target/0"), messages.Emission(run, 5, "target/0", 5.0,
                                                            [1.0, 2.0], [0.0, 0.0], 1.0)),
        "estimate": (keys.estimate(), messages.EstimateMsg(
            run, 5, "target/0", [1.0, 2.0], [0.0, 0.0], {"mobile/0": [0.0, 0.0]}, "wmma", 1,
            31, [], "ok", 0.0, 0.0, 1.0)),
    }
    out = {}
    for kind, (key, msg) in good.items():
        base = msgpack.unpackb(messages.encode(msg))

        def mut(base=base, **kw):
            return msgpack.packb({**base, **kw})

        out[kind] = (key, [os.urandom(40), b"\x00\x01", msgpack.packb(["a", 1]),
                           mut(epoch="soon"), mut(sent=float("nan")), mut(v=99),
                           mut(run="someone-else"),
                           msgpack.packb({k: v for k, v in base.items() if k != "epoch"})])
    return out


def case_flood(out: Path, per_key: int = 10_000) -> dict:
    # long enough that the flood (40,000 puts on blocking publishers, which wait for the
    # consumers) ends well before the run does: counted after the run ended is not counted
    r = make(out, "flood", epochs=200)
    assert r.start(), r.failure
    sent: dict[str, int] = {}
    ended_at: list[int] = []

    def flood():
        while r.current_epoch() < 5:
            time.sleep(0.02)
        conf = transport.zenoh_config("peer", [r.router], [transport.DEFAULT_LISTEN])
        with zenoh.open(conf) as s:
            pubs = {}
            for kind, (key, _payloads) in _garbage(r.run_id).items():
                pubs[kind] = s.declare_publisher(key, congestion_control=
                                                 zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)  # links to every peer (a put before is lost)
            g = _garbage(r.run_id)
            for i in range(per_key):
                for kind, (_key, payloads) in g.items():
                    pubs[kind].put(payloads[i % len(payloads)])
                    sent[kind] = sent.get(kind, 0) + 1
                if i % 500 == 0:
                    time.sleep(0.01)
            ended_at.append(r.current_epoch())
            time.sleep(1.0)

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    res = finish(r)
    t.join(timeout=5)
    summary = r.summary() or {}
    msgs = summary.get("messages", {})
    counted = {k: msgs.get(k, {}).get("malformed", 0) for k in sent}
    deaths = sum(1 for i in r.incidents if i.get("kind") == "died")
    exact = all(counted[k] == n for k, n in sent.items())
    return {"sent": sum(sent.values()), "counted by the recorder": sum(counted.values()),
            "per kind (counted/sent)": " ".join(f"{k} {counted[k]}/{n}"
                                                 for k, n in sorted(sent.items())),
            "flood ended at epoch": ended_at[0] if ended_at else "after the run",
            "crashes": deaths, "completed": int(res["completed"]),
            "goal": deaths == 0 and exact}


def _has_anchor_groups() -> bool:
    p = subprocess.run([sys.executable, "-P", "-m", "toatrack.services.anchor", "-h"],
                       capture_output=True, text=True, timeout=60)
    return "--ids" in p.stdout


CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pids: list[int]) -> float:
    """utime + stime of the given (live) processes, from /proc."""
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / CLK_TCK
        except (FileNotFoundError, IndexError, ProcessLookupError):
            pass
    return total


def case_startup(out: Path, mode: str = "parallel", per_process: int = 1) -> dict:
    """Launch (the Runner made: keys included) -> every service ready, -> first estimate;
    and the CPU seconds the children had spent by the first estimate (over 2 cores: the
    floor of the start-up time)."""
    t0 = time.time()
    r = make(out, f"start-{mode}", epochs=8, start_mode=mode, anchors_per_process=per_process,
             secure=True)
    ok = r.start()
    cpu = math.nan
    if ok:
        end = time.time() + 30
        while r.t_first_estimate is None and time.time() < end:
            time.sleep(0.01)
        cpu = cpu_seconds([c.proc.pid for c in r.children.values()])
    res = finish(r) if ok else {"completed": False}
    first = r.t_first_estimate - t0 if r.t_first_estimate else math.nan
    ready = r.t_ready - t0 if r.t_ready else math.nan
    clock = r.t_clock - t0 if r.t_clock else math.nan
    return {"mode": f"{mode}, {per_process} anchor(s)/process", "processes": len(r.children),
            "ready (s)": ready, "clock starts (s)": clock, "first estimate (s)": first,
            "children CPU by then (s)": cpu, "load average": os.getloadavg()[0],
            "completed": int(res["completed"]), "goal": first <= 3.0}


# --------------------------------------------------------------------------- ops' cases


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


# --------------------------------------------------------------------------- report


def spread(values) -> str:
    v = [x for x in values if isinstance(x, int | float) and x == x]
    if not v:
        return str(values[0]) if values else "-"
    if all(isinstance(x, int) for x in v) and min(v) == max(v):
        return str(v[0])
    med = statistics.median(v)
    return f"{med:.2f} ({min(v):.2f}-{max(v):.2f})" if len(v) > 1 else f"{med:.2f}"


def table(name: str, rows: list[dict]) -> str:
    keys = [k for k in rows[0] if k != "goal"]
    goal = sum(bool(r["goal"]) for r in rows)
    head = "| case | " + " | ".join(keys) + " | goal met |"
    line = "|---" * (len(keys) + 2) + "|"
    cells = []
    for k in keys:
        vals = [r[k] for r in rows]
        cells.append(spread(vals) if not isinstance(vals[0], str) else
                     " / ".join(dict.fromkeys(str(v) for v in vals)))
    return "\n".join([head, line, f"| {name} | " + " | ".join(cells)
                      + f" | {goal}/{len(rows)} |"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", choices=(*CASES, "all"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--secure", action="store_true", help="router: also in secure client mode")
    args = p.parse_args(argv)
    cases = CASES if args.case == "all" else (args.case,)
    out_tables = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for case in cases:
            variants: list[tuple[str, callable]] = []
            if case == "router":
                variants = [("router", lambda: case_router(out, False))]
                if args.secure or args.case == "all":
                    variants.append(("router (secure)", lambda: case_router(out, True)))
            elif case == "startup":
                variants = [("startup staged", lambda: case_startup(out, "staged")),
                            ("startup parallel", lambda: case_startup(out, "parallel"))]
                if _has_anchor_groups():
                    variants.append(("startup parallel, 15 anchors/process",
                                     lambda: case_startup(out, "parallel", 15)))
            elif case == "recorder":  # ops: with the publishers' caches, and without
                variants = [("recorder (zenoh.ext caches)", lambda: case_recorder(out, True)),
                            ("recorder (no caches)", lambda: case_recorder(out, False))]
            else:
                fn = globals()[f"case_{case.replace('-', '_')}"]
                variants = [(case, lambda fn=fn: fn(out))]
            rows: dict[str, list[dict]] = {name: [] for name, _ in variants}
            for rep in range(args.repeats):  # interleaved, so the load falls on each alike
                for name, fn in variants:
                    try:
                        rows[name].append(fn())
                    except AssertionError as exc:
                        print(f"  {name} repeat {rep}: {exc}", file=sys.stderr)
                    print(f"  {name} repeat {rep} done", file=sys.stderr)
            for name, rs in rows.items():
                if rs:
                    out_tables.append(table(name, rs))
                    print(out_tables[-1] + "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
