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
    python benchmarks/reliability.py anchor-freeze   # SIGSTOP anchor-3 3 s: reported within
                                                #   1 s of its deadline, <= 3 degraded
                                                #   epochs after SIGCONT, run completes
    python benchmarks/reliability.py fusion-freeze   # the same for fusion
    python benchmarks/reliability.py future     # one future-dated Toa (+30, +60 epochs) on
                                                #   anchor-3's own key, secure: 0 epochs
                                                #   predicted because of it
    python benchmarks/reliability.py resume     # SIGKILL fusion, default tracker, secure,
                                                #   beside a clean run: <= 3 degraded epochs
                                                #   after it is back, RMSE <= 1.2x clean,
                                                #   capture within 2 epochs, down <= 2 s
    python benchmarks/reliability.py startup    # launch -> first estimate: zygote against
                                                #   parallel (and staged) start, CPU s per
                                                #   service start, total PSS
    python benchmarks/reliability.py startup-load --burners 12   # the same with 12 CPU
                                                #   burners beside it: the default
                                                #   start-up deadline holds
    python benchmarks/reliability.py recorder-caches | full-disk | insider-flood | observer
                                                #   ops' cases: benchmarks/reliability_ops.py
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
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import reliability_ops as ops  # ops' cases (issue 15), beside this file
import zenoh
from util_reliability import (
    at_epoch,
    back_after,
    back_epoch,
    burners,
    epochs_on_disk,
    errors,
    finish,
    kill_at,
    make,
    pss_mb,
    statuses,
    stop_burners,
    table,
    total_cpu,
)

from toatrack import messages, transport
from toatrack.launch import Runner
from toatrack.model import TARGET_ID

CASES = ("anchor", "fusion", "mobile", "recorder", "router", "flood", "anchor-freeze",
         "fusion-freeze", "future", "resume", "startup", "startup-load", *ops.CASES)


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
        err = errors(r, emitter)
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
    off = [v for j, v in errors(r, "mobile/0").items() if j > k]
    return {"position jump (m)": max(jump, 0.0) if jump == jump else jump,
            "max ok mobile error after (m)": max(off, default=math.nan),
            "down (s)": back_after(r, "mobile-0"), "completed": int(res["completed"]),
            "goal": jump <= 1e-6}


def case_recorder(out: Path) -> dict:
    r = make(out, "recorder")
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "recorder", 15, box)
    res = finish(r)
    on_disk = epochs_on_disk(r)
    missing = len(set(r.estimates) - on_disk)
    summary = r.summary()
    return {"epochs missing from disk": missing, "summary present": int(summary is not None),
            "summary epochs": (summary or {}).get("epochs_estimated"),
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


def case_freeze(out: Path, victim: str, seconds: float = 3.0, at: int = 15) -> dict:
    """SIGSTOP `victim` for `seconds` at epoch `at`, then SIGCONT: when the runner reports
    it (after its answer deadline), the epochs not "ok" after SIGCONT, the services marked
    lost meanwhile, whether the run completes and its verdict."""
    r = make(out, f"freeze-{victim}", secure=True)
    assert r.start(), r.failure
    box: dict = {}

    def freeze() -> None:
        pid = r.children[victim].proc.pid
        os.killpg(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.killpg(pid, signal.SIGCONT)
        box["cont_epoch"] = r.current_epoch()

    t = at_epoch(r, at, freeze, box)  # not joined first: the runner supervises meanwhile
    res = finish(r)
    t.join(timeout=60)
    v = r.verdict(r.summary())
    st = statuses(r)
    cont = box.get("cont_epoch", r.epochs)
    after = [j for j in range(cont, r.epochs) if st[j] != "ok"]
    silent = next((i for i in r.incidents if i["kind"] == "silent" and i["process"] == victim),
                  None)
    reported = (r.t_start + silent["t"] - box["t"]) if silent and r.t_start else math.nan
    log = (r.run_dir / "launch.log").read_text().splitlines()
    lost = sum(1 for ln in log if " lost" in ln and victim.replace("-", "/") not in ln)
    cap = (r.summary() or {}).get("capture_epoch")
    return {"reported after (s)": reported, "answer deadline (s)": r.children[victim].spec.answer_s,
            "silent for (s)": silent.get("back_after_s", math.nan) if silent else math.nan,
            "restarted": r.children[victim].restarts, "not ok after SIGCONT": len(after),
            "others marked lost": lost, "capture epoch": -1 if cap is None else cap,
            "completed": int(res["completed"]), "exit": v.code,
            "goal": reported <= r.children[victim].spec.answer_s + 1.0 and len(after) <= 3
            and res["completed"]}


def case_startup(out: Path, mode: str = "parallel", per_process: int = 1,
                 estimator: str | None = None, load: int = 0) -> dict:
    """Launch (the Runner made: keys included) -> every service ready, -> first estimate;
    the CPU seconds each process had spent when it went ready (anchors: the most any
    spent), those of every process by the first estimate (the zygote's included), and
    the total PSS then. `load`: that many CPU burners run beside it."""
    hogs = burners(load)
    try:
        t0 = time.time()
        r = make(out, f"start-{mode}", epochs=8, start_mode=mode,
                 anchors_per_process=per_process, secure=True, estimator=estimator)
        ok = r.start()
        cpu = pss = math.nan
        if ok:
            end = time.time() + 60
            while r.t_first_estimate is None and time.time() < end:
                time.sleep(0.01)
            pids = [p for p in r.pids() if Path(f"/proc/{p}").exists()]
            cpu, pss = total_cpu(pids), pss_mb(pids)
        res = finish(r) if ok else {"completed": False}
    finally:
        stop_burners(hogs)
    starts = {c.name: c.start_cpu_s for c in r.children.values() if c.start_cpu_s is not None}
    anchors = [v for k, v in starts.items() if k.startswith("anchor")]
    first = r.t_first_estimate - t0 if r.t_first_estimate else math.nan
    return {"mode": f"{mode}, {per_process} anchor(s)/process"
                    + (f", {estimator}" if estimator else ""),
            "processes": len(r.children), "ready (s)": (r.t_ready or math.nan) - t0,
            "first estimate (s)": first, "CPU s by then (all)": cpu,
            "start CPU s, anchor (max)": max(anchors, default=math.nan),
            "start CPU s, fusion": starts.get("fusion", math.nan),
            "start CPU s, recorder": starts.get("recorder", math.nan),
            "PSS (MB)": pss, "load average": os.getloadavg()[0],
            "completed": int(res["completed"]), "goal": first <= 3.0}


# ------------------------------------------------------- fusion's faults (issue 15)
# (a future-dated message, a killed fusion with the default tracker; each in the default
# secure mode; a frozen fusion is fusion-freeze above)


# Example 1's tuned Kalman process noise (kalman.tune_process_noise's result): given, the
# services skip the search at start (3+ CPU s in fusion, the lean branch removes it) and
# every value is the one the search gives; the fault cases measure fusion, not that search
TUNED = ["estimator.kalman.process_noise=0.012115276586285889"]


def _run_figures(r: Runner) -> dict:
    """RMSE and capture from the recorder's summary, statuses from what fusion published."""
    s = r.summary() or {}
    st = statuses(r)
    return {"rmse": s.get("target_rmse_m", math.nan), "capture": s.get("capture_epoch"),
            "statuses": st, "completed": not r.failure}


def _fusion_log(r: Runner) -> str:
    try:
        return (r.run_dir / "launch.log").read_text()
    except OSError:
        return ""


def _as_anchor(r: Runner, index: int) -> zenoh.Session:
    """A session with anchor `index`'s own identity (its certificate in secure mode): what
    a legitimate but faulty (or compromised) anchor can publish."""
    who = transport.secure_identity(r.secure_dir, "anchor", index)
    mode = "client" if who is not None else "peer"
    return zenoh.open(transport.zenoh_config(mode, [r.router],
                                             None if who else [transport.DEFAULT_LISTEN],
                                             secure=who))


def case_future(out: Path, ahead: int = 30) -> dict:
    """One well-formed Toa of anchor 3 for epoch k + ahead, sent at epoch k on its own key."""
    r = make(out, f"future{ahead}", secure=True, overrides=TUNED)
    assert r.start(), r.failure
    box: dict = {}

    def inject():
        while r.current_epoch() < 15 and not r.stop.is_set():
            time.sleep(0.01)
        with _as_anchor(r, 3) as s:
            key = r.keys.toa("anchor/3", TARGET_ID)
            pub = s.declare_publisher(key, encoding=messages.ENCODINGS[messages.TOA])
            end = time.time() + 5
            while not pub.matching_status.matching and time.time() < end:
                time.sleep(0.02)
            k = r.current_epoch()
            j = k + ahead
            pos = [float(x) for x in r.sc.anchors[3]]
            pub.put(messages.encode(messages.Toa(r.run_id, j, "anchor/3", TARGET_ID,
                                                 j * r.sc.epoch_interval + 1e-7, pos,
                                                 time.time())))
            box["epoch"] = k
            time.sleep(0.5)
            pub.undeclare()

    t = threading.Thread(target=inject, daemon=True)
    t.start()
    res = finish(r)
    t.join(5)
    f = _run_figures(r)
    k = box.get("epoch", 15)
    st = f["statuses"]
    pred = sum(1 for j in range(k, r.epochs) if st[j] == "predicted")
    late = ((r.summary() or {}).get("messages", {}).get("toa", {}) or {}).get("late")
    clock = (r.fusion_status or {}).get("clock", {})
    return {"ahead": f"+{ahead}", "predicted after it": pred,
            "missing": st.count("missing"), "late TOA": late,
            "counted ahead": (clock.get("ahead") or {}).get("dropped", "-"),
            "RMSE (m)": f["rmse"], "capture": f["capture"],
            "completed": int(res["completed"]), "goal": pred == 0}


def case_resume(out: Path) -> dict:
    """A clean run and one whose fusion is SIGKILLed at epoch 20 (the runner restarts it),
    default tracker, secure; the same seed, so the two differ only by the fault."""
    clean = make(out, "clean", secure=True, overrides=TUNED)
    assert clean.start(), clean.failure
    finish(clean)
    c = _run_figures(clean)
    r = make(out, "resume", secure=True, overrides=TUNED)
    assert r.start(), r.failure
    box: dict = {}
    kill_at(r, "fusion", 20, box)
    res = finish(r)
    f = _run_figures(r)
    back = back_epoch(r, "fusion")
    st = f["statuses"]
    after = sum(1 for j in range(back, r.epochs) if st[j] != "ok")
    ratio = f["rmse"] / c["rmse"] if c["rmse"] else math.nan
    cap = (f["capture"] - c["capture"] if f["capture"] is not None
           and c["capture"] is not None else math.nan)
    down = back_after(r, "fusion")
    return {"estimator": r.estimator, "degraded after back": after,
            "missing": st.count("missing"), "down (s)": down, "RMSE (m)": f["rmse"],
            "clean RMSE (m)": c["rmse"], "RMSE / clean": ratio,
            "capture": f["capture"], "clean capture": c["capture"],
            "capture - clean": cap, "completed": int(res["completed"]),
            "goal": after <= 3 and ratio <= 1.2 and abs(cap) <= 2 and down <= 2.0}


def startup_variants(out: Path, args: argparse.Namespace) -> list[tuple[str, Callable]]:
    load = args.burners if args.case == "startup-load" else 0
    est = args.estimator
    out_v: list[tuple[str, Callable]] = [
        (f"startup {m}" + (f", load +{load}" if load else ""),
         lambda m=m: case_startup(out, m, estimator=est, load=load))
        for m in ("zygote", "parallel") + (("staged",) if args.staged else ())]
    if args.case == "startup" and _has_anchor_groups():
        out_v.append(("startup parallel, 15 anchors/process",
                      lambda: case_startup(out, "parallel", 15, estimator=est)))
    return out_v

def variants(case: str, out: Path, args: argparse.Namespace) -> list[tuple[str, Callable]]:
    if case == "router":
        v: list[tuple[str, Callable]] = [("router", lambda: case_router(out, False))]
        if args.secure or args.case == "all":
            v.append(("router (secure)", lambda: case_router(out, True)))
        return v
    if case == "future":
        return [("future +30", lambda: case_future(out, 30)),
                ("future +60", lambda: case_future(out, 60))]
    if case in ("startup", "startup-load"):
        return startup_variants(out, args)
    if case.endswith("-freeze"):
        victim = {"anchor-freeze": "anchor-3", "fusion-freeze": "fusion"}[case]
        return [(case, lambda: case_freeze(out, victim, args.seconds))]
    if case == "recorder-caches":  # ops: with the publishers' caches, and without
        return [("recorder (zenoh.ext caches)", lambda: ops.case_recorder_caches(out, True)),
                ("recorder (no caches)", lambda: ops.case_recorder_caches(out, False))]
    if case in ops.CASES:
        op = getattr(ops, f"case_{case.replace('-', '_')}")
        return [(case, lambda: op(out))]
    fn = globals()[f"case_{case}"]
    return [(case, lambda: fn(out))]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", choices=(*CASES, "all"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--secure", action="store_true", help="router: also in secure client mode")
    p.add_argument("--seconds", type=float, default=3.0, help="freeze cases: SIGSTOP this long")
    p.add_argument("--burners", type=int, default=12, help="startup-load: CPU burners")
    p.add_argument("--estimator", default=None, help="startup: fusion's (default map)")
    p.add_argument("--staged", action="store_true", help="startup: also the staged start")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep every run's directory (launch.log, recording) under DIR")
    args = p.parse_args(argv)
    cases = CASES if args.case == "all" else (args.case,)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) if args.keep is None else args.keep
        out.mkdir(parents=True, exist_ok=True)
        for case in cases:
            vs = variants(case, out, args)
            rows: dict[str, list[dict]] = {name: [] for name, _ in vs}
            for rep in range(args.repeats):  # interleaved, so the load falls on each alike
                for name, fn in vs:
                    try:
                        rows[name].append(fn())
                    except AssertionError as exc:
                        print(f"  {name} repeat {rep}: {exc}", file=sys.stderr)
                    print(f"  {name} repeat {rep} done (load {os.getloadavg()[0]:.1f})",
                          file=sys.stderr)
            for name, rs in rows.items():
                if rs:
                    print(table(name, rs) + "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
